//! Where a result came from: the commit, whether the tree was dirty, the preset and overrides,
//! and how loaded the machine was (issue 26 §5). Every run directory (`provenance.json`),
//! checkpoint (its `provenance.json` attachment) and evaluation JSON (`provenance`) records one.
//!
//! The commit is read at run time from the git work tree the binaries were built from
//! (`git rev-parse HEAD`, `git status --porcelain --untracked-files=no`), or taken from the
//! environment (`POINTSEEK_COMMIT`, and `POINTSEEK_DIRTY=1`) where the binaries run without their
//! source, e.g. in a container image. A binary built from a dirty tree that was committed later
//! reads as clean: rebuild before a final run.

use std::path::Path;
use std::process::{Command, Stdio};

use serde::{Deserialize, Serialize};

/// The git state of the source tree.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct GitState {
    /// The commit (40 hex digits), or `unknown`.
    pub commit: String,
    /// Whether tracked files differ from the commit.
    pub dirty: bool,
}

/// The git state of the tree these binaries were built from (see the module docs).
pub fn git_state() -> GitState {
    if let Ok(c) = std::env::var("POINTSEEK_COMMIT")
        && !c.trim().is_empty()
    {
        return GitState {
            commit: c.trim().to_string(),
            dirty: std::env::var("POINTSEEK_DIRTY").is_ok_and(|d| d == "1"),
        };
    }
    // This crate's manifest directory is `<repo>/common`.
    let repo = Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap_or(Path::new("."));
    let git = |args: &[&str]| -> Option<String> {
        let out = Command::new("git")
            .arg("-C")
            .arg(repo)
            .args(args)
            .stdin(Stdio::null())
            .stderr(Stdio::null())
            .output()
            .ok()?;
        out.status.success().then(|| String::from_utf8_lossy(&out.stdout).into_owned())
    };
    match git(&["rev-parse", "HEAD"]) {
        Some(c) => GitState {
            commit: c.trim().to_string(),
            dirty: git(&["status", "--porcelain", "--untracked-files=no"]).is_some_and(|s| !s.trim().is_empty()),
        },
        None => GitState { commit: "unknown".into(), dirty: false },
    }
}

/// The 1-minute load average (`/proc/loadavg`), if readable.
pub fn load_average() -> Option<f64> {
    std::fs::read_to_string("/proc/loadavg").ok()?.split_whitespace().next()?.parse().ok()
}

/// Running mean of load-average samples.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct LoadSamples {
    /// Samples taken.
    pub samples: u64,
    /// Their mean (1-minute load average).
    pub mean: f64,
    /// The largest.
    pub max: f64,
}

impl LoadSamples {
    /// Adds the current load average (nothing when unreadable).
    pub fn sample(&mut self) {
        if let Some(l) = load_average() {
            self.add(l);
        }
    }

    /// Adds one value.
    pub fn add(&mut self, l: f64) {
        self.samples += 1;
        self.mean += (l - self.mean) / self.samples as f64;
        self.max = self.max.max(l);
    }
}

/// The provenance of a run, a checkpoint or an evaluation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Provenance {
    /// The commit and dirtiness of the source tree.
    pub git: GitState,
    /// The package version of the binaries.
    pub version: String,
    /// The preset the config started from.
    pub preset: String,
    /// The config file given, if any (its file name only: no machine paths).
    pub config_file: Option<String>,
    /// The `--set` overrides, in order (secrets are never passed this way: see the transport docs).
    pub overrides: Vec<String>,
    /// The update budget of the run (`--max-updates`), if any.
    pub max_updates: Option<u64>,
    /// Cores available to the process.
    pub cores: usize,
    /// Seconds since the Unix epoch when it started.
    pub started_unix: u64,
    /// Seconds since the Unix epoch when it ended (absent while it runs).
    pub ended_unix: Option<u64>,
    /// The machine's load over the run (sampled while it ran).
    pub load: LoadSamples,
}

impl Provenance {
    /// A provenance starting now, for a config resolved from `preset`, `config_file` and `overrides`.
    pub fn now(preset: &str, config_file: Option<&Path>, overrides: &[String], max_updates: Option<u64>) -> Self {
        let mut load = LoadSamples::default();
        load.sample();
        Provenance {
            git: git_state(),
            version: env!("CARGO_PKG_VERSION").to_string(),
            preset: preset.to_string(),
            config_file: config_file.map(|p| p.file_name().unwrap_or(p.as_os_str()).to_string_lossy().into_owned()),
            overrides: overrides.iter().filter(|s| !is_secret(s)).cloned().collect(),
            max_updates,
            cores: std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1),
            started_unix: unix_now(),
            ended_unix: None,
            load,
        }
    }

    /// Marks the end now, with a last load sample.
    pub fn finish(&mut self) {
        self.load.sample();
        self.ended_unix = Some(unix_now());
    }

    /// Reads `path` (None when missing or unreadable).
    pub fn read(path: &Path) -> Option<Provenance> {
        serde_json::from_slice(&std::fs::read(path).ok()?).ok()
    }

    /// Writes it to `path` atomically.
    pub fn write(&self, path: &Path) -> std::io::Result<()> {
        crate::run::write_atomic(path, serde_json::to_string_pretty(self).expect("serializes").as_bytes())
    }
}

/// Whether a `--set` override carries a secret (never recorded).
fn is_secret(set: &str) -> bool {
    let key = set.split('=').next().unwrap_or("").to_ascii_lowercase();
    key.contains("password") || key.contains("secret") || key.contains("token")
}

/// Seconds since the Unix epoch.
pub fn unix_now() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn load_mean_and_secrets() {
        let mut l = LoadSamples::default();
        for v in [1.0, 2.0, 3.0] {
            l.add(v);
        }
        assert_eq!((l.samples, l.mean, l.max), (3, 2.0, 3.0));
        let p = Provenance::now("cpu", None, &["rainbow.lr=1e-4".into(), "transport.password=x".into()], Some(5));
        assert_eq!(p.overrides, vec!["rainbow.lr=1e-4".to_string()]);
        assert_eq!(p.max_updates, Some(5));
    }
}
