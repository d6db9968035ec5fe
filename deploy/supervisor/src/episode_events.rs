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
        let created =
            std::fs::metadata(dir.config_path()).and_then(|m| m.modified()).unwrap_or_else(|_| SystemTime::now());
        let recent = state.recent.iter().copied().collect();
        Ok(EpisodeEvents {
            writer: EventWriter::create(&dir.metrics(), "episodes")?,
            state_path,
            seen: 0,
            state,
            recent,
            created,
        })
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
        for (col, tag) in [
            ("coverage", "episode/coverage"),
            ("length", "episode/length"),
            ("collisions", "episode/collisions"),
            ("epsilon", "episode/epsilon"),
        ] {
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
        common::run::write_atomic(
            &self.state_path,
            serde_json::to_string(&self.state).expect("state serializes").as_bytes(),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The tags of every scalar record in the event files of `dir` (TFRecord framing: u64 length,
    /// u32 CRC, data, u32 CRC; the tag is the first string of the summary value).
    fn tags(dir: &std::path::Path) -> Vec<String> {
        let mut out = Vec::new();
        let mut files: Vec<_> = std::fs::read_dir(dir)
            .unwrap()
            .flatten()
            .map(|e| e.path())
            .filter(|p| p.to_string_lossy().contains("tfevents"))
            .collect();
        files.sort();
        for f in files {
            let b = std::fs::read(f).unwrap();
            let mut i = 0;
            while i + 12 <= b.len() {
                let len = u64::from_le_bytes(b[i..i + 8].try_into().unwrap()) as usize;
                let data = &b[i + 12..i + 12 + len];
                let text = String::from_utf8_lossy(data);
                if let Some(start) = text.find("episode") {
                    out.push(
                        text[start..]
                            .chars()
                            .take_while(|c| c.is_ascii_alphanumeric() || *c == '/' || *c == '_')
                            .collect(),
                    );
                }
                i += 12 + len + 4;
            }
        }
        out
    }

    #[test]
    fn every_row_once_across_a_restart() {
        let d = tempfile::tempdir().unwrap();
        let run = d.path().join("run");
        let dir = RunDir::create(&run, &common::config::Config::default()).unwrap();
        let row = |r: f64| {
            vec![
                ("return".to_string(), r.to_string()),
                ("coverage".to_string(), "0.5".to_string()),
                ("length".into(), "100".into()),
                ("collisions".into(), "1".into()),
                ("epsilon".into(), "0.3".into()),
            ]
        };
        let mut ev = EpisodeEvents::open(&dir).unwrap();
        for r in [1.0, 2.0, 3.0] {
            ev.row(&row(r)).unwrap();
        }
        ev.flush().unwrap();
        drop(ev);
        std::thread::sleep(std::time::Duration::from_millis(1100)); // a new event file name
        // A restarted supervisor reads episodes.csv from its first row again.
        let mut ev = EpisodeEvents::open(&dir).unwrap();
        for r in [1.0, 2.0, 3.0, 4.0, 5.0] {
            ev.row(&row(r)).unwrap();
        }
        ev.flush().unwrap();
        let t = tags(&dir.metrics());
        assert_eq!(t.iter().filter(|t| *t == "episode/return").count(), 5, "{t:?}");
        assert_eq!(t.iter().filter(|t| *t == "episode/return_mean100").count(), 5);
        for tag in [
            "episode/coverage",
            "episode/length",
            "episode/collisions",
            "episode/epsilon",
            "episode_by_seconds/return_mean100",
        ] {
            assert_eq!(t.iter().filter(|x| *x == tag).count(), 5, "{tag}: {t:?}");
        }
        // The trailing mean continues across the restart: after 1..5 it is 3.
        assert_eq!(ev.recent.iter().sum::<f64>() / ev.recent.len() as f64, 3.0);
    }
}
