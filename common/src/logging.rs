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
pub fn init(format: Option<LogFormat>) {
    let format = format
        .unwrap_or_else(|| std::env::var("POINTSEEK_LOG_FORMAT").ok().and_then(|s| s.parse().ok()).unwrap_or_default());
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info"));
    use std::io::IsTerminal;
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal());
    let _ = match format {
        LogFormat::Text => builder.try_init(),
        LogFormat::Json => builder.json().try_init(),
    };
}
