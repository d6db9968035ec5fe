//! The commit protocol of finished episodes: `metrics/episodes.csv` (one row per episode of every
//! actor, numbered run-wide) and each actor's progress file `actors/actor-<id>.json`
//! ([`ActorState`]), written together under the exclusive lock `metrics/episodes.lock`.
//!
//! A row is the commit point: an actor killed after its row and before its progress file finds its
//! row at restart and continues after it ([`EpisodeLog::open`]); one killed before its row replays
//! that episode (same seed). So every episode number appears exactly once, in order. A row left
//! incomplete by a crash in the middle of its write is cut at the next open. Metrics and progress
//! may be lost (a full disk, say), the actor's training data may not: [`EpisodeLog::commit`]
//! returns the writes that failed for the caller to log, and the actor goes on.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use common::metrics::CsvLog;
use common::run::{RunDir, write_atomic};

/// Columns of `metrics/episodes.csv`.
pub const EPISODE_COLUMNS: &[&str] = &[
    "episode",
    "actor",
    "actor_episode",
    "return",
    "length",
    "collisions",
    "epsilon",
    "policy_version",
    "target_points",
    "coverage",
    "overflow_steps",
];

/// Why the episode log could not be opened, or a progress file read.
#[derive(Debug, thiserror::Error)]
pub enum EpisodeLogError {
    /// An I/O error, with its file.
    #[error(transparent)]
    Io(#[from] common::error::PathIo),
    /// The actor's progress file does not parse.
    #[error("actor progress file {path}")]
    State {
        /// The file.
        path: PathBuf,
        /// The error.
        source: serde_json::Error,
    },
}

/// An actor's progress, persisted in the run directory.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ActorState {
    /// Episodes finished.
    pub episodes: u64,
    /// Legal environment steps taken.
    pub env_steps: u64,
    /// Transitions delivered to replay (colliding ones included).
    pub transitions: u64,
    /// Times this actor process was started.
    pub starts: u64,
    /// Seconds (over all starts) simulating: stepping, observing, checking moves.
    #[serde(default)]
    pub env_s: f64,
    /// Seconds computing Q-values (local) or waiting for the inference service (central).
    #[serde(default)]
    pub inference_s: f64,
    /// Seconds in sends to the replay server, of which `window_wait_s` with a full window.
    #[serde(default)]
    pub send_s: f64,
    /// Seconds waiting with `replay.max_in_flight` transitions unacknowledged (the rate limiter).
    #[serde(default)]
    pub window_wait_s: f64,
    /// Weights refused (another network's fingerprint, or a blob that does not import): the
    /// actor kept acting on the weights it had.
    #[serde(default)]
    pub weights_refused: u64,
    /// Acknowledgements from the replay server refused as implausible (more than was sent).
    #[serde(default)]
    pub implausible_acks: u64,
    /// Times the central inference service did not answer within `actors.inference_timeout_ms`
    /// and the actor waited for it, backing off, instead of exiting.
    #[serde(default)]
    pub inference_stalls: u64,
    /// Seconds spent in those waits.
    #[serde(default)]
    pub inference_stall_s: f64,
}

/// The episode log of one actor: the run's `episodes.csv`, its lock and the actor's progress file.
pub struct EpisodeLog {
    csv_path: PathBuf,
    lock_path: PathBuf,
    state_path: PathBuf,
    lock: EpisodeLock,
    csv: CsvLog,
}

impl EpisodeLog {
    /// Opens the log of actor `id` whose progress is `state`: under the lock, cuts a torn last
    /// row and, when `episodes.csv` already has this actor's episode `state.episodes` or later
    /// (the previous process died between its row and its progress file), moves `state` past it
    /// and writes the progress file.
    pub fn open(dir: &RunDir, id: u32, state: &mut ActorState) -> Result<EpisodeLog, EpisodeLogError> {
        let csv_path = dir.metrics().join("episodes.csv");
        let lock_path = dir.metrics().join("episodes.lock");
        let state_path = state_path(dir, id);
        let io = |path: &Path| common::error::at::<EpisodeLogError>(path);
        let lock = EpisodeLock::open(dir).map_err(io(&lock_path))?;
        {
            let _held = lock.hold().map_err(io(&lock_path))?;
            repair_torn_row(&csv_path).map_err(io(&csv_path))?;
            if let Some(last) = last_actor_episode(&csv_path, id).map_err(io(&csv_path))?
                && last >= state.episodes
            {
                tracing::warn!(
                    "actor {id}: episodes.csv already has its episode {last} (the previous process died before saving its progress): continuing after it"
                );
                state.episodes = last + 1;
                write_atomic(&state_path, serde_json::to_string(state).expect("state serializes").as_bytes())
                    .map_err(io(&state_path))?;
            }
        }
        let csv = CsvLog::open(&csv_path, EPISODE_COLUMNS).map_err(io(&csv_path))?;
        Ok(EpisodeLog { csv_path, lock_path, state_path, lock, csv })
    }

    /// Commits one finished episode: under the lock, its row — `fields` are the columns after
    /// `episode` ([`EPISODE_COLUMNS`]) — with the next run-wide episode number (one more than the
    /// last row's), then `state` as the progress file. A missing row leaves no gap in the
    /// numbering (the next row takes the number); a missing progress file makes a restarted
    /// actor continue after its last row. Returns the writes that failed.
    pub fn commit(
        &mut self,
        fields: &[String],
        state: &ActorState,
    ) -> Result<Vec<(PathBuf, std::io::Error)>, EpisodeLogError> {
        let io = |path: &Path| common::error::at::<EpisodeLogError>(path);
        let _held = self.lock.hold().map_err(io(&self.lock_path))?;
        let episode = last_episode_number(&self.csv_path).map_err(io(&self.csv_path))?.map_or(0, |e| e + 1);
        let mut row = vec![episode.to_string()];
        row.extend_from_slice(fields);
        let mut failed = Vec::new();
        if let Err(e) = self.csv.row(&row) {
            failed.push((self.csv_path.clone(), e));
        }
        let json = serde_json::to_string(state).expect("state serializes");
        if let Err(e) = write_atomic(&self.state_path, json.as_bytes()) {
            failed.push((self.state_path.clone(), e));
        }
        Ok(failed)
    }
}

/// The lock that serializes the commits of finished episodes (`metrics/episodes.lock`).
struct EpisodeLock(std::fs::File);

/// Holds [`EpisodeLock`] until dropped.
struct EpisodeLockGuard<'a>(&'a std::fs::File);

impl Drop for EpisodeLockGuard<'_> {
    fn drop(&mut self) {
        let _ = self.0.unlock();
    }
}

impl EpisodeLock {
    fn open(dir: &RunDir) -> std::io::Result<Self> {
        let p = dir.metrics().join("episodes.lock");
        std::fs::OpenOptions::new()
            .create(true)
            .truncate(false)
            .write(true)
            .open(&p)
            .map(EpisodeLock)
            .map_err(|e| std::io::Error::new(e.kind(), format!("{}: {e}", p.display())))
    }
    fn hold(&self) -> std::io::Result<EpisodeLockGuard<'_>> {
        self.0.lock()?;
        Ok(EpisodeLockGuard(&self.0))
    }
}

/// The complete lines at the end of the CSV file at `path` (up to the last 64 KiB).
fn tail_lines(path: &Path) -> std::io::Result<Vec<String>> {
    use std::io::{Read, Seek, SeekFrom};
    let mut f = match std::fs::File::open(path) {
        Ok(f) => f,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(e),
    };
    let len = f.metadata()?.len();
    let start = len.saturating_sub(64 * 1024);
    f.seek(SeekFrom::Start(start))?;
    let mut buf = String::new();
    f.read_to_string(&mut buf)?;
    let mut lines: Vec<String> =
        buf.split_inclusive('\n').filter(|l| l.ends_with('\n')).map(|l| l.trim_end().to_string()).collect();
    if start > 0 && !lines.is_empty() {
        lines.remove(0); // may be the end of a line that began before the window
    }
    Ok(lines)
}

/// The `episode` number of the last row of `episodes.csv` (None: no rows yet).
fn last_episode_number(path: &Path) -> std::io::Result<Option<u64>> {
    Ok(tail_lines(path)?.iter().rev().find_map(|l| l.split(',').next()?.parse().ok()))
}

/// The highest `actor_episode` of actor `id` among the last rows of `episodes.csv`.
fn last_actor_episode(path: &Path, id: u32) -> std::io::Result<Option<u64>> {
    Ok(tail_lines(path)?
        .iter()
        .filter_map(|l| {
            let mut f = l.split(',');
            let (_, a, e) = (f.next()?, f.next()?.parse::<u32>().ok()?, f.next()?.parse::<u64>().ok()?);
            (a == id).then_some(e)
        })
        .max())
}

/// Cuts a row left incomplete by a crash in the middle of its write (no final newline).
fn repair_torn_row(path: &Path) -> std::io::Result<()> {
    let Ok(bytes) = std::fs::read(path) else { return Ok(()) };
    if bytes.is_empty() || bytes.ends_with(b"\n") {
        return Ok(());
    }
    let keep = bytes.iter().rposition(|&b| b == b'\n').map_or(0, |i| i + 1);
    tracing::warn!("{}: removing an incomplete last row ({} bytes)", path.display(), bytes.len() - keep);
    std::fs::OpenOptions::new().write(true).open(path)?.set_len(keep as u64)
}

/// `actors/actor-<id>.json` of a run directory.
pub fn state_path(dir: &RunDir, id: u32) -> PathBuf {
    dir.actor_state_path(id)
}

/// Reads an actor's persisted progress (default when absent).
pub fn load_state(dir: &RunDir, id: u32) -> Result<ActorState, EpisodeLogError> {
    let p = state_path(dir, id);
    match std::fs::read_to_string(&p) {
        Ok(s) => serde_json::from_str(&s).map_err(|source| EpisodeLogError::State { path: p, source }),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(ActorState::default()),
        Err(source) => Err(common::error::PathIo::new(p, source).into()),
    }
}
