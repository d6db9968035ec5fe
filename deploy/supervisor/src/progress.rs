//! The progress line of a run, read from its metrics files (`metrics/episodes.csv` and
//! `metrics/learner.csv`): episodes, updates, ε, mean return of the last 100 episodes, updates/s,
//! env steps/s and the achieved samples-per-insert. On a terminal it is an indicatif bar; otherwise
//! a log line every 30 s. The two rates are taken over the last [`RATE_WINDOW_S`] seconds (updates
//! by the learner's own clock, steps from the episodes that ended), not over the learner's last log
//! interval, which the replay server's rate limiter makes bursty (it showed 0 steps/s in many
//! windows of a healthy run). The episode rows it reads also go to TensorBoard ([`crate::episode_events`]).

use std::collections::VecDeque;
use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::path::PathBuf;
use std::time::{Duration, Instant};

use common::config::Config;
use common::run::RunDir;
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

/// Seconds the progress line's rates are averaged over.
pub const RATE_WINDOW_S: f64 = 60.0;

/// A cumulative count sampled over time, and its rate over the last `span` seconds.
#[derive(Debug)]
struct Window {
    span: f64,
    samples: VecDeque<(f64, f64)>,
}

impl Window {
    fn new(span: f64) -> Window {
        Window { span, samples: VecDeque::new() }
    }
    /// The count was `value` at `t` seconds.
    fn push(&mut self, t: f64, value: f64) {
        if self.samples.back().is_some_and(|&(last, _)| t < last) {
            self.samples.clear(); // a clock that went back: a restarted learner's rows
        }
        self.samples.push_back((t, value));
        // Keep one sample at least `span` old as the baseline.
        while self.samples.len() > 2 && t - self.samples[1].0 >= self.span {
            self.samples.pop_front();
        }
    }
    /// Per second over the window (None before two samples a moment apart).
    fn rate(&self) -> Option<f64> {
        let (&(t0, v0), &(t1, v1)) = (self.samples.front()?, self.samples.back()?);
        (t1 - t0 > 0.5).then(|| (v1 - v0).max(0.0) / (t1 - t0))
    }
}

/// The latest figures of a run.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Snapshot {
    /// Episodes finished (all actors, all incarnations).
    pub episodes: u64,
    /// Mean return of the last 100 episodes.
    pub mean_return: f64,
    /// ε of the newest episode.
    pub epsilon: f64,
    /// Learner updates.
    pub updates: u64,
    /// Learner loss of the newest interval.
    pub loss: f64,
    /// Learner updates per second (over the last [`RATE_WINDOW_S`] s of the learner's clock).
    pub updates_per_second: f64,
    /// Environment steps per second (all actors; the steps of the episodes that ended in the last
    /// [`RATE_WINDOW_S`] s).
    pub env_steps_per_second: f64,
    /// Achieved samples per insert.
    pub samples_per_insert: f64,
}

/// Tails a CSV file: returns complete new lines since the last call.
#[derive(Debug)]
pub struct Tail {
    path: PathBuf,
    offset: u64,
    partial: String,
    header: Option<Vec<String>>,
    inode: u64,
}

impl Tail {
    /// Tails `path` from its start.
    pub fn new(path: PathBuf) -> Tail {
        Tail { path, offset: 0, partial: String::new(), header: None, inode: 0 }
    }

    /// New rows, as column-name → value lookups.
    pub fn rows(&mut self) -> Vec<Vec<(String, String)>> {
        let Ok(mut f) = File::open(&self.path) else { return Vec::new() };
        // A file replaced (a restarted learner rewrites learner.csv without the rows after its
        // checkpoint) or cut shorter is read again from its start.
        if let Ok(m) = f.metadata() {
            use std::os::unix::fs::MetadataExt;
            if (self.inode != 0 && m.ino() != self.inode) || m.len() < self.offset {
                (self.offset, self.header) = (0, None);
                self.partial.clear();
            }
            self.inode = m.ino();
        }
        if f.seek(SeekFrom::Start(self.offset)).is_err() {
            return Vec::new();
        }
        let mut buf = String::new();
        let Ok(n) = f.read_to_string(&mut buf) else { return Vec::new() };
        self.offset += n as u64;
        self.partial.push_str(&buf);
        let mut out = Vec::new();
        while let Some(i) = self.partial.find('\n') {
            let line: String = self.partial.drain(..=i).collect();
            let cells: Vec<String> = line.trim_end().split(',').map(str::to_string).collect();
            match &self.header {
                None => self.header = Some(cells),
                Some(h) => out.push(h.iter().cloned().zip(cells).collect()),
            }
        }
        out
    }
}

fn get(row: &[(String, String)], col: &str) -> Option<f64> {
    row.iter().find(|(k, _)| k == col).and_then(|(_, v)| v.parse().ok())
}

/// Reads a run's metrics and shows them.
pub struct Progress {
    episodes: Tail,
    learner: Tail,
    returns: VecDeque<f64>,
    updates: Window,
    steps: Window,
    /// Steps of every episode read so far.
    steps_total: f64,
    started: Instant,
    snap: Snapshot,
    bar: ProgressBar,
    tty: bool,
    last_log: Instant,
    events: Option<crate::episode_events::EpisodeEvents>,
}

impl Progress {
    /// Progress of the run in `dir`; `show` false draws nothing.
    pub fn new(dir: &RunDir, cfg: &Config, show: bool) -> Progress {
        let total = cfg.rainbow.episodes;
        let bar = ProgressBar::with_draw_target(
            Some(total),
            if show { ProgressDrawTarget::stderr() } else { ProgressDrawTarget::hidden() },
        );
        bar.set_style(
            ProgressStyle::with_template("{elapsed_precise} [{bar:30}] {pos}/{len} episodes  {msg}")
                .expect("template")
                .progress_chars("=> "),
        );
        let tty = show && !bar.is_hidden();
        let events = crate::episode_events::EpisodeEvents::open(dir)
            .map_err(|e| tracing::warn!("episode metrics will not reach TensorBoard: {}: {e}", dir.metrics().display()))
            .ok();
        Progress {
            episodes: Tail::new(dir.metrics().join("episodes.csv")),
            learner: Tail::new(dir.metrics().join("learner.csv")),
            returns: VecDeque::new(),
            updates: Window::new(RATE_WINDOW_S),
            steps: Window::new(RATE_WINDOW_S),
            steps_total: 0.0,
            started: Instant::now(),
            snap: Snapshot::default(),
            bar,
            tty,
            last_log: Instant::now(),
            events,
        }
    }

    /// Reads what is new and redraws; returns the latest figures.
    pub fn tick(&mut self) -> Snapshot {
        let rows = self.episodes.rows();
        if let Some(ev) = self.events.as_mut().filter(|_| !rows.is_empty())
            && let Err(e) = rows.iter().try_for_each(|r| ev.row(r)).and_then(|_| ev.flush())
        {
            tracing::warn!("writing episode events: {e}; TensorBoard will miss the episodes from here on");
            self.events = None;
        }
        for row in rows {
            self.snap.episodes += 1;
            if let Some(r) = get(&row, "return") {
                self.returns.push_back(r);
                if self.returns.len() > 100 {
                    self.returns.pop_front();
                }
            }
            if let Some(e) = get(&row, "epsilon") {
                self.snap.epsilon = e;
            }
            self.steps_total += get(&row, "length").unwrap_or(0.0);
        }
        self.steps.push(self.started.elapsed().as_secs_f64(), self.steps_total);
        if !self.returns.is_empty() {
            self.snap.mean_return = self.returns.iter().sum::<f64>() / self.returns.len() as f64;
        }
        let learner_rows = self.learner.rows();
        for row in &learner_rows {
            if let (Some(t), Some(u)) = (get(row, "wall_seconds"), get(row, "update")) {
                self.updates.push(t, u);
            }
        }
        if let Some(row) = learner_rows.last() {
            let s = &mut self.snap;
            s.updates = get(row, "update").unwrap_or(s.updates as f64) as u64;
            s.loss = get(row, "loss").unwrap_or(s.loss);
            s.samples_per_insert = get(row, "samples_per_insert").unwrap_or(s.samples_per_insert);
            if self.updates.rate().is_none() {
                s.updates_per_second = get(row, "updates_per_second").unwrap_or(s.updates_per_second);
            }
        }
        if let Some(r) = self.updates.rate() {
            self.snap.updates_per_second = r;
        }
        if let Some(r) = self.steps.rate() {
            self.snap.env_steps_per_second = r;
        }
        let s = &self.snap;
        let msg = format!(
            "ε {:.3}  return {:.1}  updates {}  loss {:.4}  {:.1} upd/s  {:.0} steps/s  spi {:.1}",
            s.epsilon,
            s.mean_return,
            s.updates,
            s.loss,
            s.updates_per_second,
            s.env_steps_per_second,
            s.samples_per_insert
        );
        self.bar.set_position(s.episodes);
        self.bar.set_message(msg.clone());
        if !self.tty && self.last_log.elapsed() >= Duration::from_secs(30) {
            self.last_log = Instant::now();
            tracing::info!("episodes {}  {msg}", s.episodes);
        }
        self.snap.clone()
    }

    /// Leaves the last line on screen.
    pub fn finish(&self) {
        self.bar.abandon();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Write;

    /// Issue 46 item 7: the learner's rows come in bursts (its rate limiter), so the rate of its
    /// last interval was often 0; over the window it is the run's rate, never 0 while it moves.
    #[test]
    fn rates_over_the_window_never_show_zero_while_the_run_moves() {
        let mut w = Window::new(60.0);
        assert_eq!(w.rate(), None);
        // 20 updates per second on average: 400 at once every 20 s, nothing in between (a row
        // every second). From the first burst on, the rate is never 0.
        let mut shown = Vec::new();
        for t in 0..300 {
            let u = (t / 20 * 400) as f64;
            w.push(t as f64, u);
            if t >= 20 {
                shown.push(w.rate().unwrap());
            }
        }
        assert!(shown.iter().all(|&r| r > 0.0), "{shown:?}");
        let settled = &shown[60..];
        assert!(settled.iter().all(|&r| (13.0..=27.0).contains(&r)), "{settled:?}");
        // A restarted learner's clock starts again: the window does too.
        w.push(5.0, 10.0);
        assert_eq!(w.rate(), None);
        w.push(10.0, 110.0);
        assert_eq!(w.rate(), Some(20.0));
    }

    #[test]
    fn tail_reads_only_complete_new_rows() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("e.csv");
        let mut f = File::create(&p).unwrap();
        write!(f, "episode,return\n0,1.5\n1,2").unwrap();
        let mut t = Tail::new(p.clone());
        let rows = t.rows();
        assert_eq!(rows.len(), 1);
        assert_eq!(get(&rows[0], "return"), Some(1.5));
        writeln!(f, ".5").unwrap();
        let rows = t.rows();
        assert_eq!(rows.len(), 1);
        assert_eq!(get(&rows[0], "return"), Some(2.5));
        assert!(t.rows().is_empty());
    }
}
