//! The launcher behind `deploy/launch.sh`: starts the replay server, the learner and N actors of one
//! run as child processes, waits until each is ready, and on Ctrl-C/SIGTERM (or when
//! `--duration`/`--max-episodes` is reached) stops them in order — actors first, then the learner
//! (final checkpoint), then the replay server (snapshot) — and removes what they left in shared
//! memory.
//!
//! With `actors.inference = "central"` it starts the inference service (`learner infer`, named
//! `inference`) after the learner and before the actors, stops it after the actors, and restarts
//! it like the others. With `transport.kind = "zenoh"` it also starts the host's bridge (`bridge run`) after the learner
//! and before the actors, and stops it right after the actors; on an actor host
//! (`transport.connect` set) it starts only the bridge and the actors.
//!
//! Supervision: any child that dies is restarted while the others keep running — an actor with the
//! same id (it continues its episode stream), the learner from its newest good checkpoint
//! (`train --resume`), the replay server from its newest good snapshot (`serve --restore`); the
//! others reconnect to the new process by themselves. Each process may be restarted at most
//! `max_restarts` times within `restart_window`; one more crash stops the run (exit 1) with a
//! message naming it and its log. Every restart is logged, and recorded in `logs/restarts.csv`
//! with the time until the new process was ready again.
//!
//! The run directory is locked (`flock` of `supervisor.lock`, which holds the supervisor's pid)
//! for as long as the supervisor or any of its children lives: a second launch on it is refused
//! with the running supervisor's pid. Children get a parent-death signal (SIGTERM), so a
//! supervisor that is killed leaves none behind for longer than their clean stop takes.
//!
//! It owns no training state: everything lives in the run directory ([`common::run::RunDir`]), so a
//! stopped run resumes with `--resume DIR`. It must not link libtorch.
//!
//! ```no_run
//! use supervisor::{Options, Supervisor};
//! let opts = Options { actors: 2, ..Options::default() };
//! let code = Supervisor::start(opts).and_then(|s| s.run()).unwrap();
//! std::process::exit(code);
//! ```

pub mod episode_events;
pub mod lock;
pub mod progress;
mod supervisor;

pub use supervisor::Supervisor;

use std::fs::OpenOptions;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use common::config::ConfigArgs;
use common::run::RunDir;

/// What to launch.
#[derive(Debug, Clone)]
pub struct Options {
    /// Actor processes.
    pub actors: usize,
    /// Config flags (ignored on resume, where the run directory's config is used).
    pub config: ConfigArgs,
    /// Run directory of a new run (default: `<run.root>/<run.name or a timestamp>`).
    pub run_dir: Option<PathBuf>,
    /// Run directory to resume.
    pub resume: Option<PathBuf>,
    /// Stop after this long.
    pub duration: Option<Duration>,
    /// Stop after this many episodes in total (counted over the run, resumes included).
    pub max_episodes: Option<u64>,
    /// The run's budget in learner updates (`learner train --max-updates`, kept across restarts
    /// and resumes): the learner writes its final checkpoint and the completion marker, and the
    /// run ends with exit 0. A learner that exits without the marker is a crash and is restarted.
    pub max_updates: Option<u64>,
    /// Directory holding the `replay`, `learner` and `actor` binaries (default: beside this one).
    pub bin_dir: Option<PathBuf>,
    /// Show a progress line.
    pub progress: bool,
    /// Deadline for each process to become ready.
    pub ready_timeout: Duration,
    /// Deadline for each process to exit after SIGTERM before it is killed.
    pub stop_timeout: Duration,
    /// Restarts allowed per process within `restart_window`; one more crash stops the run.
    pub max_restarts: usize,
    /// The window of `max_restarts`.
    pub restart_window: Duration,
}

impl Default for Options {
    fn default() -> Self {
        Options {
            actors: 8,
            config: ConfigArgs::default(),
            run_dir: None,
            resume: None,
            duration: None,
            max_episodes: None,
            max_updates: None,
            bin_dir: None,
            progress: true,
            ready_timeout: Duration::from_secs(180),
            stop_timeout: Duration::from_secs(120),
            max_restarts: 5,
            restart_window: Duration::from_secs(300),
        }
    }
}

/// Why a launch failed.
#[derive(Debug, thiserror::Error)]
pub enum LaunchError {
    /// The config or the run directory is unusable.
    #[error(transparent)]
    RunDir(#[from] common::run::RunDirError),
    /// The config could not be resolved.
    #[error(transparent)]
    Config(#[from] common::config::ConfigError),
    /// This host's secrets cannot be read, or the multi-host set-up would be open.
    #[error(transparent)]
    Secrets(#[from] common::config::transport::SecretError),
    /// A binary is missing.
    #[error("binary {0} not found (build with `cargo build --release --workspace`)")]
    MissingBinary(PathBuf),
    /// A process could not be started.
    #[error("starting {name}: {source}")]
    Spawn {
        /// The process.
        name: String,
        /// The error.
        source: std::io::Error,
    },
    /// The run directory is in use by another supervisor (or its processes).
    #[error(transparent)]
    Lock(#[from] lock::LockError),
    /// A process exited or timed out before it was ready.
    #[error("{name} did not become ready: {why} (see {log})")]
    NotReady {
        /// The process.
        name: String,
        /// What happened.
        why: String,
        /// Its log file.
        log: PathBuf,
    },
    /// `--resume` asked for more actors than the run was created with.
    #[error(
        "--actors {asked}: the run in {run} was created with actors.count = {count} (actor ids run below it; \
         Ape-X ε is spread over that many actors); resume it with --actors {count} or fewer"
    )]
    TooManyActors {
        /// Actors asked for.
        asked: usize,
        /// The run's `actors.count`.
        count: usize,
        /// The run directory.
        run: PathBuf,
    },
}

/// Whether the learner's completion marker `c` is that of this run's budget: `--max-updates`
/// reached (`max_updates`), or `rainbow.episodes` done. Anything else (a marker of another
/// budget, or one that does not say it reached its own) is no completion: the learner's exit
/// is a crash, whatever its status (a learner stopped by SIGTERM exits 0 without one).
pub fn completes(c: &common::run::Completion, max_updates: Option<u64>, episodes: u64) -> bool {
    match c.reason.as_str() {
        "max-updates" => max_updates.is_some_and(|m| c.updates >= m),
        "episodes" => c.episodes >= episodes,
        _ => false,
    }
}

/// Removes what dead processes left in iceoryx2's shared memory by running `replay cleanup` (the
/// crate that owns the transport owns its cleanup; the supervisor links neither iceoryx2 nor
/// tokio). Returns the nodes cleaned and those that failed; gives up after 10 s.
pub fn cleanup_shared_memory(bins: &Path) -> Result<(u64, u64), String> {
    let bin = bins.join("replay");
    let mut child = Command::new(&bin)
        .args(["cleanup", "--json"])
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .map_err(|e| format!("{}: {e}", bin.display()))?;
    let deadline = Instant::now() + Duration::from_secs(10);
    let status = loop {
        match child.try_wait() {
            Ok(Some(s)) => break s,
            Ok(None) if Instant::now() < deadline => std::thread::sleep(Duration::from_millis(20)),
            Ok(None) => {
                let _ = child.kill();
                let _ = child.wait();
                return Err(format!("{} cleanup did not finish in 10 s", bin.display()));
            }
            Err(e) => return Err(format!("{}: {e}", bin.display())),
        }
    };
    let out = child.wait_with_output().map_err(|e| format!("{}: {e}", bin.display()))?;
    if !status.success() {
        return Err(format!("{} cleanup: {status}: {}", bin.display(), String::from_utf8_lossy(&out.stderr).trim()));
    }
    let v: serde_json::Value =
        serde_json::from_slice(&out.stdout).map_err(|e| format!("{} cleanup printed no JSON: {e}", bin.display()))?;
    Ok((v["cleaned"].as_u64().unwrap_or(0), v["failed"].as_u64().unwrap_or(0)))
}

/// Starts `bin args` with stdout and stderr appended to `log`, in its own process group (so a
/// terminal's Ctrl-C reaches only the supervisor, which stops children in order), and with a
/// parent-death signal, so children never outlive a supervisor that was killed.
pub fn spawn_child(bin: &Path, args: &[String], log: &Path) -> std::io::Result<Child> {
    spawn_child_with(bin, args, log, &[])
}

/// [`spawn_child`] with extra environment variables (the supervisor names its run lock's
/// descriptor to its children, [`common::run::RUN_LOCK_FD_ENV`]).
pub fn spawn_child_with(bin: &Path, args: &[String], log: &Path, env: &[(&str, String)]) -> std::io::Result<Child> {
    // 0600, an existing log too: a process's log is its own user's (issue 45 item 9).
    use std::os::unix::fs::{OpenOptionsExt, PermissionsExt};
    let named = |e: std::io::Error| std::io::Error::new(e.kind(), format!("{}: {e}", log.display()));
    let out = OpenOptions::new().create(true).append(true).mode(0o600).open(log).map_err(named)?;
    out.set_permissions(std::fs::Permissions::from_mode(0o600)).map_err(named)?;
    let err = out.try_clone()?;
    let mut cmd = Command::new(bin);
    cmd.args(args).stdin(Stdio::null()).stdout(out).stderr(err).process_group(0);
    for (k, v) in env {
        cmd.env(k, v);
    }
    let parent = std::process::id() as libc::pid_t;
    // SAFETY: prctl and getppid are async-signal-safe; nothing is allocated between fork and exec.
    unsafe {
        cmd.pre_exec(move || {
            if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            // The supervisor may have died between the fork and the prctl: then no signal would
            // ever come, so do not start at all.
            if libc::getppid() != parent {
                return Err(std::io::Error::from_raw_os_error(libc::ESRCH));
            }
            Ok(())
        });
    }
    cmd.spawn()
}

/// Appends one restart to `logs/restarts.csv` (time, process, why, its restart count, seconds
/// until it was ready again).
fn record_restart(dir: &RunDir, name: &str, why: &str, count: u64, downtime_s: f64) {
    let path = dir.logs().join("restarts.csv");
    let now =
        std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs_f64()).unwrap_or(0.0);
    let r = common::metrics::CsvLog::open(&path, &["unix_time", "process", "exit", "restart", "downtime_s"]).and_then(
        |mut c| {
            c.row(&[
                format!("{now:.1}"),
                name.to_string(),
                why.replace(',', ";"),
                count.to_string(),
                format!("{downtime_s:.2}"),
            ])
        },
    );
    if let Err(e) = r {
        tracing::warn!("{}: {e}", path.display());
    }
}

fn timestamp_name() -> String {
    let secs = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0);
    // UTC date-time from the epoch seconds (civil-from-days), e.g. 20261214-201503.
    let days = (secs / 86_400) as i64;
    let rem = secs % 86_400;
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + if m <= 2 { 1 } else { 0 };
    format!("{y:04}{m:02}{d:02}-{:02}{:02}{:02}", rem / 3600, (rem % 3600) / 60, rem % 60)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_the_marker_of_this_runs_budget_completes_it() {
        let c = |reason: &str, updates, episodes| common::run::Completion {
            reason: reason.into(),
            updates,
            episodes,
            checkpoint: "ckpt-000000000400".into(),
        };
        assert!(completes(&c("max-updates", 400, 3), Some(400), 1_000));
        // A marker of an earlier, smaller budget, or of a budget this run was not given.
        assert!(!completes(&c("max-updates", 400, 3), Some(800), 1_000));
        assert!(!completes(&c("max-updates", 400, 3), None, 1_000));
        assert!(completes(&c("episodes", 900, 1_000), None, 1_000));
        assert!(!completes(&c("episodes", 900, 999), None, 1_000));
        assert!(!completes(&c("stopped", 900, 1_000), None, 1_000));
    }
}
