//! The one configuration of a pointseek run.
//!
//! A [`Config`] is resolved in three layers, each overriding the one before:
//!
//! 1. a [`Preset`]: `cpu` (the default; a scaled-down problem that trains on a 2-core laptop) or
//!    `paper` (every value from the paper, Rosynski & Busoniu 2026, §3–5);
//! 2. an optional TOML file holding any subset of the fields (`[sensor]\nwidth = 160`);
//! 3. `--set key=value` overrides of single fields (`--set rainbow.lr=1e-4`), the value parsed as a
//!    TOML value and taken as a string when it does not parse.
//!
//! Unknown keys, wrong types and out-of-range values are rejected with an error that names the
//! field and where it came from (the file, the `--set` argument or the preset).
//!
//! ```
//! use common::config::{Config, Preset};
//! let cfg = Config::resolve(Preset::Cpu, None, &["rainbow.lr=1e-4".to_string()]).unwrap();
//! assert_eq!(cfg.rainbow.lr, 1e-4);
//! assert!(Config::resolve(Preset::Cpu, None, &["rainbow.lr=-1".to_string()]).is_err());
//! ```

mod network;
mod replay;
mod sim;
mod training;
pub mod transport;

use std::fmt;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

pub use network::{Attention, Core, NetworkConfig, NetworkName, Repres, Tail, TailInput};
pub use replay::ReplayConfig;
pub use sim::{
    CloudConfig, EnvConfig, LabelSource, OverflowPolicy, PointOrder, RewardConfig, ScenarioConfig, SensorConfig,
};
pub use training::{
    ActorsConfig, Device, EpsilonMode, InferenceMode, LearnerConfig, LossKind, RainbowConfig, RunConfig,
};
pub use transport::{TransportConfig, TransportKind};

/// A named set of defaults for every field.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Preset {
    /// Scaled down to train on a 2-core CPU in reasonable time (the default).
    #[default]
    Cpu,
    /// Every value as in the paper; needs a large GPU.
    Paper,
}

impl Preset {
    /// All presets, for listings and tests.
    pub const ALL: [Preset; 2] = [Preset::Cpu, Preset::Paper];

    /// The preset's lowercase name, as accepted by `--preset`.
    pub fn name(self) -> &'static str {
        match self {
            Preset::Cpu => "cpu",
            Preset::Paper => "paper",
        }
    }
}

impl std::str::FromStr for Preset {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "cpu" => Ok(Preset::Cpu),
            "paper" => Ok(Preset::Paper),
            other => Err(format!("unknown preset '{other}' (expected cpu or paper)")),
        }
    }
}

impl fmt::Display for Preset {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// Everything a run needs to know; see the section types for each field.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// The preset these values started from (informational; `resolve` sets it).
    #[serde(default)]
    pub preset: Preset,
    /// Which scene the agent searches.
    pub scenario: ScenarioConfig,
    /// The depth sensor.
    pub sensor: SensorConfig,
    /// Point-cloud accumulation, voxel filter and network input size.
    pub cloud: CloudConfig,
    /// Reward of eq. (1).
    pub reward: RewardConfig,
    /// Episodes and transitions.
    pub env: EnvConfig,
    /// The network (`Core-Repres+Tail`) and its sizes.
    pub network: NetworkConfig,
    /// Rainbow hyper-parameters.
    pub rainbow: RainbowConfig,
    /// The prioritized replay server.
    pub replay: ReplayConfig,
    /// The actor processes.
    pub actors: ActorsConfig,
    /// The learner process.
    pub learner: LearnerConfig,
    /// Run directory, naming and the master seed.
    pub run: RunConfig,
    /// How the hosts of a multi-host run are joined (one host: the default, iceoryx2 only).
    #[serde(default)]
    pub transport: TransportConfig,
}

impl Default for Config {
    fn default() -> Self {
        Config::preset(Preset::Cpu)
    }
}

/// The sections and fields every host and process of one run must agree on: what shapes the
/// network and its weights (`network`), and what makes a transition (`scenario`, `sensor`,
/// `cloud`, `reward`, `env`, and the n-step return's `rainbow.n_step` and `rainbow.gamma`). An
/// actor host whose values differ would import weights it cannot use, or feed the learner
/// transitions of another task.
pub const COMPATIBILITY: [&str; 8] =
    ["network", "scenario", "sensor", "cloud", "reward", "env", "rainbow.n_step", "rainbow.gamma"];

impl Config {
    /// The [`COMPATIBILITY`] fields, flattened to `(section.field, value as JSON)` in a fixed
    /// order: what two hosts compare to name the first field they differ in.
    pub fn compatibility(&self) -> Vec<(String, String)> {
        let all = serde_json::to_value(self).expect("a config serializes");
        let mut out = Vec::new();
        for key in COMPATIBILITY {
            let v = key.split('.').fold(&all, |v, k| &v[k]);
            flatten(key, v, &mut out);
        }
        out
    }

    /// A 64-bit fingerprint of the `network` section (FNV-1a of its flattened fields): carried in
    /// every weights message, so an actor never imports weights of a network configured otherwise.
    pub fn network_fingerprint(&self) -> u64 {
        fingerprint(self.compatibility().iter().filter(|(k, _)| k.starts_with("network.")))
    }
}

/// FNV-1a of `field=value;` over `fields`.
fn fingerprint<'a>(fields: impl Iterator<Item = &'a (String, String)>) -> u64 {
    let mut text = String::new();
    for (k, v) in fields {
        text.push_str(k);
        text.push('=');
        text.push_str(v);
        text.push(';');
    }
    crate::run::fnv1a64(text.as_bytes())
}

fn flatten(prefix: &str, v: &serde_json::Value, out: &mut Vec<(String, String)>) {
    match v {
        serde_json::Value::Object(m) => {
            let mut keys: Vec<&String> = m.keys().collect();
            keys.sort();
            for k in keys {
                flatten(&format!("{prefix}.{k}"), &m[k], out);
            }
        }
        v => out.push((prefix.to_string(), v.to_string())),
    }
}

/// The first field where two [`Config::compatibility`] lists differ: `(field, ours, theirs)`,
/// with `(absent)` for a field only one side has.
pub fn first_difference(ours: &[(String, String)], theirs: &[(String, String)]) -> Option<(String, String, String)> {
    let absent = || "(absent)".to_string();
    let theirs_map: std::collections::BTreeMap<&str, &str> =
        theirs.iter().map(|(k, v)| (k.as_str(), v.as_str())).collect();
    for (k, v) in ours {
        match theirs_map.get(k.as_str()) {
            Some(t) if t == v => {}
            Some(t) => return Some((k.clone(), v.clone(), t.to_string())),
            None => return Some((k.clone(), v.clone(), absent())),
        }
    }
    let ours_keys: std::collections::BTreeSet<&str> = ours.iter().map(|(k, _)| k.as_str()).collect();
    theirs.iter().find(|(k, _)| !ours_keys.contains(k.as_str())).map(|(k, v)| (k.clone(), absent(), v.clone()))
}

/// Where a value or an error came from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Origin {
    /// The preset's built-in value.
    Preset(Preset),
    /// A config file.
    File(PathBuf),
    /// A `--set key=value` argument.
    Set(String),
}

impl fmt::Display for Origin {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Origin::Preset(p) => write!(f, "preset '{p}'"),
            Origin::File(p) => write!(f, "file {}", p.display()),
            Origin::Set(s) => write!(f, "--set {s}"),
        }
    }
}

/// One out-of-range or inconsistent value.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Problem {
    /// Dotted field path, e.g. `rainbow.lr`.
    pub field: String,
    /// What is wrong with it.
    pub message: String,
    /// Where the offending value came from.
    pub origin: Origin,
}

impl fmt::Display for Problem {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}: {} (from {})", self.field, self.message, self.origin)
    }
}

/// Why a config could not be resolved.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The config file could not be read.
    #[error("cannot read config file {path}: {source}")]
    Read {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The config file is not valid TOML.
    #[error("config file {path} is not valid TOML: {message}")]
    Syntax {
        /// The file.
        path: PathBuf,
        /// The parser's message, with line and column.
        message: String,
    },
    /// A `--set` argument is not of the form `section.field=value`.
    #[error("--set {arg}: {message}")]
    BadSet {
        /// The argument as given.
        arg: String,
        /// What is wrong.
        message: String,
    },
    /// A key is unknown or a value has the wrong type.
    #[error("config field {field}: {message} (from {origin})")]
    Field {
        /// Dotted field path.
        field: String,
        /// Serde's message (names the expected type or the known fields).
        message: String,
        /// Where the value came from.
        origin: Origin,
    },
    /// Values are out of range or inconsistent with each other.
    #[error("invalid config:\n{}", .0.iter().map(|p| format!("  - {p}")).collect::<Vec<_>>().join("\n"))]
    Invalid(Vec<Problem>),
}

impl ConfigError {
    /// The dotted field paths this error is about (empty for read/syntax errors).
    pub fn fields(&self) -> Vec<String> {
        match self {
            ConfigError::Field { field, .. } => vec![field.clone()],
            ConfigError::Invalid(ps) => ps.iter().map(|p| p.field.clone()).collect(),
            _ => Vec::new(),
        }
    }
}

/// Collects range problems while a config is validated.
#[derive(Debug, Default)]
pub struct Checker {
    problems: Vec<(String, String)>,
}

impl Checker {
    /// Records a problem with `field` unless `ok`.
    pub fn check(&mut self, ok: bool, field: &str, message: impl fmt::Display) {
        if !ok {
            self.problems.push((field.to_string(), message.to_string()));
        }
    }
    /// `value` must be finite and strictly positive.
    pub fn positive(&mut self, field: &str, value: f64) {
        self.check(value.is_finite() && value > 0.0, field, format!("must be > 0, got {value}"));
    }
    /// `value` must be finite and ≥ 0.
    pub fn non_negative(&mut self, field: &str, value: f64) {
        self.check(value.is_finite() && value >= 0.0, field, format!("must be >= 0, got {value}"));
    }
    /// `value` must lie in `[lo, hi]`.
    pub fn within(&mut self, field: &str, value: f64, lo: f64, hi: f64) {
        self.check(
            value.is_finite() && value >= lo && value <= hi,
            field,
            format!("must be in [{lo}, {hi}], got {value}"),
        );
    }
    /// An integer count must be at least `min`.
    pub fn at_least(&mut self, field: &str, value: u64, min: u64) {
        self.check(value >= min, field, format!("must be >= {min}, got {value}"));
    }
}

impl Config {
    /// The preset's values, unvalidated (presets are validated by the tests).
    pub fn preset(preset: Preset) -> Config {
        let paper = preset == Preset::Paper;
        Config {
            preset,
            scenario: ScenarioConfig::new(paper),
            sensor: SensorConfig::new(paper),
            cloud: CloudConfig::new(paper),
            reward: RewardConfig::new(paper),
            env: EnvConfig::new(paper),
            network: NetworkConfig::new(paper),
            rainbow: RainbowConfig::new(paper),
            replay: ReplayConfig::new(paper),
            actors: ActorsConfig::new(paper),
            learner: LearnerConfig::new(paper),
            run: RunConfig::new(paper),
            transport: TransportConfig::default(),
        }
    }

    /// Resolves preset → file → `--set` overrides and validates the result.
    pub fn resolve(preset: Preset, file: Option<&Path>, sets: &[String]) -> Result<Config, ConfigError> {
        let mut value = toml::Value::try_from(Config::preset(preset)).expect("presets serialize");
        let mut origins: Vec<(String, Origin)> = Vec::new();
        if let Some(path) = file {
            let text = std::fs::read_to_string(path)
                .map_err(|source| ConfigError::Read { path: path.to_path_buf(), source })?;
            let overlay: toml::Table = toml::from_str(&text)
                .map_err(|e| ConfigError::Syntax { path: path.to_path_buf(), message: e.to_string() })?;
            let mut keys = Vec::new();
            leaf_keys(&overlay, "", &mut keys);
            origins.extend(keys.into_iter().map(|k| (k, Origin::File(path.to_path_buf()))));
            merge(value.as_table_mut().expect("table"), overlay);
        }
        for arg in sets {
            let (key, raw) = arg.split_once('=').ok_or_else(|| ConfigError::BadSet {
                arg: arg.clone(),
                message: "expected key=value, e.g. rainbow.lr=1e-4".into(),
            })?;
            let key = key.trim();
            if key.is_empty() || key.split('.').any(str::is_empty) {
                return Err(ConfigError::BadSet { arg: arg.clone(), message: "empty key".into() });
            }
            let parsed = parse_value(raw.trim());
            set_path(value.as_table_mut().expect("table"), key, parsed)
                .map_err(|message| ConfigError::BadSet { arg: arg.clone(), message })?;
            origins.retain(|(k, _)| k != key);
            origins.push((key.to_string(), Origin::Set(arg.clone())));
        }
        let origin_of = |field: &str| -> Origin {
            origins
                .iter()
                .rev()
                .find(|(k, _)| field == k || field.starts_with(&format!("{k}.")) || k.starts_with(&format!("{field}.")))
                .map(|(_, o)| o.clone())
                .unwrap_or(Origin::Preset(preset))
        };
        let mut cfg: Config = serde_path_to_error::deserialize(value).map_err(|e| {
            let mut field = e.path().to_string();
            let message = e.inner().to_string().lines().next().unwrap_or_default().trim().to_string();
            // Depending on the deserializer, an unknown key is reported at its parent: add the key.
            if let Some(k) = unknown_key(&message) {
                if field == "." {
                    field = k;
                } else if !field.ends_with(&format!(".{k}")) && field != k {
                    field = format!("{field}.{k}");
                }
            }
            ConfigError::Field { origin: origin_of(&field), field, message }
        })?;
        cfg.preset = preset;
        let problems = cfg.problems();
        if problems.is_empty() {
            Ok(cfg)
        } else {
            Err(ConfigError::Invalid(
                problems
                    .into_iter()
                    .map(|(field, message)| {
                        // A consistency rule names the other field in its message: if that one was
                        // overridden and this one was not, the override is the origin.
                        let mut origin = origin_of(&field);
                        if origin == Origin::Preset(preset)
                            && let Some((_, o)) = origins.iter().rev().find(|(k, _)| message.contains(k.as_str()))
                        {
                            origin = o.clone();
                        }
                        Problem { origin, field, message }
                    })
                    .collect(),
            ))
        }
    }

    /// Validates an already-built config (e.g. one read back from a run directory).
    pub fn validate(&self) -> Result<(), ConfigError> {
        let problems = self.problems();
        if problems.is_empty() {
            return Ok(());
        }
        Err(ConfigError::Invalid(
            problems
                .into_iter()
                .map(|(field, message)| Problem { origin: Origin::Preset(self.preset), field, message })
                .collect(),
        ))
    }

    /// Every range and consistency problem, as (field, message).
    fn problems(&self) -> Vec<(String, String)> {
        let mut c = Checker::default();
        self.scenario.check(&mut c);
        self.sensor.check(&mut c);
        self.cloud.check(&mut c);
        self.reward.check(&mut c);
        self.env.check(&mut c);
        self.network.check(&mut c);
        self.rainbow.check(&mut c);
        self.replay.check(&mut c);
        self.actors.check(&mut c);
        self.learner.check(&mut c);
        self.run.check(&mut c);
        self.transport.check(&mut c);
        // Cross-section rules.
        if let Some(&v0) = self.network.stage_points.first() {
            c.check(
                v0 == self.cloud.max_points,
                "network.stage_points",
                format!("first stage must keep all cloud.max_points = {} points, got {v0}", self.cloud.max_points),
            );
        }
        c.check(
            self.replay.capacity >= self.replay.min_size,
            "replay.min_size",
            format!("must be <= replay.capacity = {}, got {}", self.replay.capacity, self.replay.min_size),
        );
        c.check(
            self.replay.min_size >= self.rainbow.batch_size as u64,
            "replay.min_size",
            format!("must be >= rainbow.batch_size = {}, got {}", self.rainbow.batch_size, self.replay.min_size),
        );
        c.check(
            !(self.actors.inference == InferenceMode::Central && self.transport.is_actor_host()),
            "actors.inference",
            "\"central\" serves the actors of the learner host only; an actor host (transport.connect set) uses \"local\"",
        );
        c.problems
    }

    /// The resolved config as pretty TOML (what `learner config --print` shows and run dirs keep).
    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).expect("config serializes")
    }

    /// Reads a full config written by [`Config::to_toml`] (e.g. a run directory's `config.toml`).
    pub fn from_toml_file(path: &Path) -> Result<Config, ConfigError> {
        let text =
            std::fs::read_to_string(path).map_err(|source| ConfigError::Read { path: path.to_path_buf(), source })?;
        Config::from_toml_str(&text, path)
    }

    /// Parses and validates a full config written by [`Config::to_toml`]; `path` names where the
    /// text came from in errors (e.g. a checkpoint's `config.toml`).
    ///
    /// Files written before `network.actions` was removed (the action count is
    /// [`crate::action::Action::COUNT`], not a setting) still load when it says 6; any other value
    /// is refused, naming the field.
    pub fn from_toml_str(text: &str, path: &Path) -> Result<Config, ConfigError> {
        let mut table: toml::Table = toml::from_str(text)
            .map_err(|e| ConfigError::Syntax { path: path.to_path_buf(), message: e.to_string() })?;
        if let Some(toml::Value::Table(net)) = table.get_mut("network")
            && let Some(v) = net.remove("actions")
            && v.as_integer() != Some(crate::action::Action::COUNT as i64)
        {
            return Err(ConfigError::Field {
                field: "network.actions".into(),
                message: format!(
                    "is no longer a setting: the network has one output per action of the simulator ({}), got {v}",
                    crate::action::Action::COUNT
                ),
                origin: Origin::File(path.to_path_buf()),
            });
        }
        let cfg: Config =
            serde_path_to_error::deserialize(toml::Value::Table(table)).map_err(|e| ConfigError::Field {
                field: e.path().to_string(),
                message: e.inner().to_string(),
                origin: Origin::File(path.to_path_buf()),
            })?;
        cfg.validate()?;
        Ok(cfg)
    }
}

fn unknown_key(message: &str) -> Option<String> {
    let rest = message.strip_prefix("unknown field `")?;
    Some(rest.split('`').next()?.to_string())
}

fn leaf_keys(table: &toml::Table, prefix: &str, out: &mut Vec<String>) {
    for (k, v) in table {
        let key = if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") };
        match v {
            toml::Value::Table(t) => leaf_keys(t, &key, out),
            _ => out.push(key),
        }
    }
}

fn merge(base: &mut toml::Table, overlay: toml::Table) {
    for (k, v) in overlay {
        match (base.get_mut(&k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge(b, o),
            (_, v) => {
                base.insert(k, v);
            }
        }
    }
}

fn parse_value(raw: &str) -> toml::Value {
    // Parse as the right-hand side of a TOML assignment; fall back to a bare string.
    toml::from_str::<toml::Table>(&format!("v = {raw}"))
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(raw.to_string()))
}

fn set_path(table: &mut toml::Table, key: &str, value: toml::Value) -> Result<(), String> {
    let mut parts = key.split('.').peekable();
    let mut cur = table;
    let mut walked = String::new();
    while let Some(part) = parts.next() {
        if !walked.is_empty() {
            walked.push('.');
        }
        walked.push_str(part);
        if parts.peek().is_none() {
            cur.insert(part.to_string(), value);
            return Ok(());
        }
        let entry = cur.entry(part.to_string()).or_insert_with(|| toml::Value::Table(toml::Table::new()));
        cur = match entry {
            toml::Value::Table(t) => t,
            _ => return Err(format!("{walked} is a value, not a section")),
        };
    }
    unreachable!("split yields at least one part")
}

/// The config flags every binary takes: `--preset`, `--config FILE`, `--set key=value`.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct ConfigArgs {
    /// Preset the config starts from: cpu (default) or paper.
    #[arg(long, default_value = "cpu")]
    pub preset: Preset,
    /// TOML file overriding any subset of the preset's fields.
    #[arg(long = "config", value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Override one field, e.g. `--set rainbow.lr=1e-4` (repeatable; applied after the file).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
}

impl ConfigArgs {
    /// Resolves and validates the config these flags describe.
    pub fn resolve(&self) -> Result<Config, ConfigError> {
        Config::resolve(self.preset, self.config.as_deref(), &self.set)
    }
}
