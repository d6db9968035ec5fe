//! Logging set-up shared by every binary: `tracing`, human-readable by default, JSON on request.

use tracing_subscriber::EnvFilter;

/// Log output format.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum LogFormat {
    /// Human-readable lines on stderr.
    #[default]
    Text,
    /// One JSON object per line on stderr.
    Json,
}

impl std::str::FromStr for LogFormat {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "text" => Ok(LogFormat::Text),
            "json" => Ok(LogFormat::Json),
            o => Err(format!("unknown log format '{o}' (expected text or json)")),
        }
    }
}

/// The `--log-format` flag of every binary (`#[command(flatten)]` it into the CLI).
#[derive(Debug, Clone, Default, clap::Args)]
pub struct LogArgs {
    /// Log format: text (default) or json.
    #[arg(long, global = true)]
    pub log_format: Option<LogFormat>,
}

impl LogArgs {
    /// Installs the global subscriber with this format ([`init`]).
    pub fn init(&self) {
        init(self.log_format)
    }
}

/// Installs the global subscriber. The level comes from `RUST_LOG` (default `info`); the format from
/// `format`, or from `POINTSEEK_LOG_FORMAT=json` when `format` is None. Calling it twice is harmless.
/// Whatever the level, the events that carry secrets are dropped ([`carries_secrets`]).
pub fn init(format: Option<LogFormat>) {
    let format = format
        .unwrap_or_else(|| std::env::var("POINTSEEK_LOG_FORMAT").ok().and_then(|s| s.parse().ok()).unwrap_or_default());
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info"));
    use std::io::IsTerminal;
    use tracing_subscriber::util::SubscriberInitExt;
    let _ = subscriber(format, filter, std::io::stderr, std::io::stderr().is_terminal()).try_init();
}

/// The subscriber [`init`] installs, writing to `writer`: `filter`'s levels, without the events
/// [`carries_secrets`] names.
pub fn subscriber<W>(
    format: LogFormat,
    filter: EnvFilter,
    writer: W,
    ansi: bool,
) -> impl tracing::Subscriber + Send + Sync + 'static
where
    W: for<'w> tracing_subscriber::fmt::MakeWriter<'w> + Send + Sync + 'static,
{
    use tracing_subscriber::filter::{FilterExt, filter_fn};
    use tracing_subscriber::layer::SubscriberExt;
    use tracing_subscriber::{Layer, fmt};
    let filter = filter.and(filter_fn(|meta| !carries_secrets(meta)));
    let layer: Box<dyn Layer<tracing_subscriber::Registry> + Send + Sync> = match format {
        LogFormat::Text => fmt::layer().with_writer(writer).with_ansi(ansi).with_filter(filter).boxed(),
        LogFormat::Json => fmt::layer().json().with_writer(writer).with_filter(filter).boxed(),
    };
    tracing_subscriber::registry().with(layer)
}

/// Whether events like `meta` may carry a secret, so that no level lets them through: Zenoh's
/// debug and trace events of `zenoh::api::session` and `zenoh::api::scouting` print the whole
/// session config, whose `transport/auth/usrpwd/password` is a plain string there (its TLS keys
/// are paths, its base64 ones `secrecy` values).
pub fn carries_secrets(meta: &tracing::Metadata<'_>) -> bool {
    const TARGETS: [&str; 2] = ["zenoh::api::session", "zenoh::api::scouting"];
    *meta.level() > tracing::Level::INFO && TARGETS.iter().any(|t| meta.target().starts_with(t))
}
