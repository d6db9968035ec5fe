//! The episode metrics of a run in TensorBoard: every row of `metrics/episodes.csv` becomes scalars
//! in an event file of `metrics/` (beside the learner's), so the learning curve is the first thing a
//! user sees there.
//!
//! Tags, against the run-wide episode number (1 = the first finished episode, in the order rows were
//! written): `episode/return`, `episode/return_mean100` (trailing mean of the last 100 returns),
//! `episode/coverage`, `episode/length`, `episode/collisions`, `episode/epsilon`. Against wall time:
//! TensorBoard's *relative* and *wall* axes use each event's time (within a second of the episode's
//! end), and `episode_by_seconds/return_mean100` repeats the trailing mean with the seconds since the
//! run directory was created as its step.
//!
//! Resumable: how many rows have been written is kept in `metrics/episode-events.json` (atomically,
//! after the event file is flushed), so a restarted supervisor continues after the last row it wrote
//! instead of writing the run's history a second time.

use std::collections::VecDeque;
use std::path::PathBuf;
use std::time::SystemTime;

use common::metrics::EventWriter;
use common::run::RunDir;
use serde::{Deserialize, Serialize};

/// What `metrics/episode-events.json` holds.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
struct State {
    /// Rows of episodes.csv already written as events.
    rows: u64,
    /// The last 100 returns (for the trailing mean after a restart).
    recent: Vec<f64>,
}

/// Writes episode rows as TensorBoard scalars.
pub struct EpisodeEvents {
    writer: EventWriter,
    state_path: PathBuf,
    seen: u64,
    state: State,
    recent: VecDeque<f64>,
    created: SystemTime,
}

impl EpisodeEvents {
    /// Opens a new event file in `dir`'s metrics folder, continuing after the rows written before.
    pub fn open(dir: &RunDir) -> std::io::Result<EpisodeEvents> {
        let state_path = dir.metrics().join("episode-events.json");
        let state: State = match std::fs::read(&state_path) {
            Ok(b) => serde_json::from_slice(&b).unwrap_or_else(|e| {
                tracing::warn!("{}: {e}; writing the episode events again from the first row", state_path.display());
                State::default()
            }),
            Err(_) => State::default(),
        };
        let created = std::fs::metadata(dir.config_path()).and_then(|m| m.modified()).unwrap_or_else(|_| SystemTime::now());
        let recent = state.recent.iter().copied().collect();
        Ok(EpisodeEvents { writer: EventWriter::create(&dir.metrics(), "episodes")?, state_path, seen: 0, state, recent, created })
    }

    /// Takes one row of episodes.csv (as column → value); rows already written are skipped.
    pub fn row(&mut self, row: &[(String, String)]) -> std::io::Result<()> {
        self.seen += 1;
        if self.seen <= self.state.rows {
            return Ok(());
        }
        let get = |c: &str| row.iter().find(|(k, _)| k == c).and_then(|(_, v)| v.parse::<f64>().ok());
        let step = self.seen as i64;
        if let Some(r) = get("return") {
            self.recent.push_back(r);
            if self.recent.len() > 100 {
                self.recent.pop_front();
            }
            let mean = self.recent.iter().sum::<f64>() / self.recent.len() as f64;
            self.writer.scalar("episode/return", step, r as f32)?;
            self.writer.scalar("episode/return_mean100", step, mean as f32)?;
            let secs = SystemTime::now().duration_since(self.created).map(|d| d.as_secs()).unwrap_or(0);
            self.writer.scalar("episode_by_seconds/return_mean100", secs as i64, mean as f32)?;
        }
        for (col, tag) in [("coverage", "episode/coverage"), ("length", "episode/length"), ("collisions", "episode/collisions"), ("epsilon", "episode/epsilon")] {
            if let Some(v) = get(col) {
                self.writer.scalar(tag, step, v as f32)?;
            }
        }
        self.state.rows = self.seen;
        Ok(())
    }

    /// Flushes the event file, then records how many rows it holds.
    pub fn flush(&mut self) -> std::io::Result<()> {
        self.writer.flush()?;
        self.state.recent = self.recent.iter().copied().collect();
        common::run::write_atomic(&self.state_path, serde_json::to_string(&self.state).expect("state serializes").as_bytes())
    }
}
