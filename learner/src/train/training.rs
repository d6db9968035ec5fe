//! The training loop ([`run`]): sample, update, send priorities, publish weights, write metrics,
//! checkpoint; opening and resuming a learner ([`open`]).

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use common::config::Config;
use common::metrics::{CsvLog, EventWriter};
use common::retry::Backoff;
use common::run::RunDir;
use transport::Transport;
use transport::client::{LearnerClient, LearnerSampleError};

use nets::checkpoint::{CheckpointStore, LoadError, network_fingerprint};

use super::update::Learner;
use super::*;
use common::error::IoAt;

/// The checkpoint attachment recording where it came from ([`common::provenance::Provenance`]:
/// the run's commit, preset, overrides and budget, with the load when it was written).
pub const PROVENANCE_FILE: &str = "provenance.json";

/// Limits of a [`run`].
#[derive(Debug, Clone, Default)]
pub struct RunLimits {
    /// Stop after this many updates in total.
    pub max_updates: Option<u64>,
}

/// Trains until `stop` is set, `limits` are reached or `rainbow.episodes` are done; checkpoints at
/// the end. Marks the learner ready in the run directory once the first weights are published.
/// When a budget is reached (not on a stop), the completion marker ([`RunDir::mark_complete`]) is
/// written after the final checkpoint: the supervisor ends a run only on it.
pub fn run<T: Transport>(
    learner: &mut Learner,
    client: &mut LearnerClient<T>,
    dir: &RunDir,
    stop: &Arc<AtomicBool>,
    limits: &RunLimits,
) -> Result<(), TrainError> {
    dir.clear_complete();
    let mut t = Training::open(learner, client, dir, stop)?;
    t.publish()?;
    dir.mark_ready("learner").at(dir.root().join("ready"))?;
    tracing::info!(updates = t.learner.counters.updates, version = t.learner.counters.policy_version, "learner ready");
    if !t.started {
        t.learner.observe_actors(dir);
        tracing::info!(
            episodes = t.learner.counters.episodes,
            "learning starts after {} episodes (rainbow.learning_starts_episodes) and {} stored transitions (replay.min_size)",
            t.cfg.rainbow.learning_starts_episodes,
            t.cfg.replay.min_size
        );
    }
    let mut reason = None;
    while !stop.load(Ordering::Relaxed) {
        if limits.max_updates.is_some_and(|m| t.learner.counters.updates >= m) {
            tracing::info!("reached {} updates (--max-updates): training complete", t.learner.counters.updates);
            reason = Some("max-updates");
            break;
        }
        if t.learner.counters.episodes >= t.cfg.rainbow.episodes {
            tracing::info!("reached rainbow.episodes = {}: training complete", t.cfg.rainbow.episodes);
            reason = Some("episodes");
            break;
        }
        let flow = if t.started { t.step()? } else { t.warm_up()? };
        if flow == Flow::Stop {
            break;
        }
    }
    let (updates, episodes) = (t.learner.counters.updates, t.learner.counters.episodes);
    let ckpt = t.finish()?;
    if let Some(reason) = reason {
        let c = common::run::Completion {
            reason: reason.into(),
            updates,
            episodes,
            checkpoint: ckpt.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default(),
        };
        dir.mark_complete(&c).at(dir.complete_path())?;
        tracing::info!(updates, "wrote the completion marker {}", dir.complete_path().display());
    }
    Ok(())
}

/// What the loop does after one phase.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Flow {
    /// Go on.
    Continue,
    /// The replay server is shutting down because the run is: stop.
    Stop,
}

/// Means over a logging interval.
#[derive(Debug, Default)]
pub(super) struct Interval {
    /// The sum of each update's `[loss, mean Q, gradient norm]` in f64, kept on the learner's
    /// device and read once, when the interval is logged (none before its first update).
    pub(super) sums: Option<Tensor>,
    pub(super) updates: u64,
    /// Seconds spent waiting for batches (including rate-limited waits) and updating.
    pub(super) sample_s: f64,
    pub(super) update_s: f64,
}

/// One training session's state ([`run`]), with one method per phase: warming up until learning
/// starts, one update, the interval's metrics, checkpoints, weights.
pub(super) struct Training<'a, T: Transport> {
    pub(super) learner: &'a mut Learner,
    pub(super) client: &'a mut LearnerClient<T>,
    pub(super) dir: &'a RunDir,
    pub(super) stop: &'a AtomicBool,
    pub(super) cfg: Config,
    pub(super) csv_path: std::path::PathBuf,
    pub(super) csv: CsvLog,
    pub(super) events: EventWriter,
    pub(super) store: CheckpointStore,
    pub(super) session_start: Instant,
    pub(super) wall_before: f64,
    pub(super) last_ckpt: Instant,
    /// Start of the logging interval: when, at which update, at which env step.
    pub(super) interval_start: (Instant, u64, u64),
    pub(super) interval: Interval,
    /// How long one batch request may wait.
    pub(super) wait: Duration,
    /// Learning has started (`rainbow.learning_starts_episodes` episodes and `replay.min_size`
    /// transitions); a resumed run that already updated has started.
    pub(super) started: bool,
    pub(super) last_observed: Instant,
    pub(super) outage: Outage,
    /// Every batch is received into this one (its buffers are reused).
    pub(super) batch: transport::wire::Batch,
    /// With `learner.overlap_next`: the batch of the next update, sampled before this update's
    /// priorities are sent ([`Learner::update_ahead`]); valid when `have_ahead`.
    pub(super) ahead: transport::wire::Batch,
    pub(super) have_ahead: bool,
}

impl<'a, T: Transport> Training<'a, T> {
    pub(super) fn open(
        learner: &'a mut Learner,
        client: &'a mut LearnerClient<T>,
        dir: &'a RunDir,
        stop: &'a AtomicBool,
    ) -> Result<Self, TrainError> {
        let cfg = learner.cfg.clone();
        let csv_path = dir.metrics().join("learner.csv");
        // Rows written after the checkpoint this session starts from describe updates that are
        // redone now: they are dropped so that the `update` column stays increasing.
        match common::metrics::drop_rows_after(&csv_path, learner.counters.updates) {
            Ok(0) => {}
            Ok(n) => tracing::warn!(
                "dropped {n} row(s) of {} written after update {} (lost with the previous learner)",
                csv_path.display(),
                learner.counters.updates
            ),
            Err(e) => return Err(common::error::PathIo::new(&csv_path, e).into()),
        }
        let csv = CsvLog::open(&csv_path, LEARNER_COLUMNS).at(&csv_path)?;
        let metrics_dir = dir.metrics();
        let mut events = EventWriter::create(&metrics_dir, "learner").at(&metrics_dir)?;
        // TensorBoard then purges the steps after this one that an earlier session wrote.
        events.session_start(learner.counters.updates as i64).at(&metrics_dir)?;
        let now = Instant::now();
        Ok(Training {
            store: CheckpointStore::new(dir.root(), cfg.learner.keep_checkpoints),
            wait: Duration::from_millis(cfg.replay.deadline_ms.min(1000)),
            session_start: now,
            wall_before: learner.counters.wall_seconds,
            last_ckpt: now,
            interval_start: (now, learner.counters.updates, learner.counters.env_steps),
            interval: Interval::default(),
            started: learner.counters.updates > 0,
            last_observed: now,
            outage: Outage::default(),
            batch: transport::wire::Batch::default(),
            ahead: transport::wire::Batch::default(),
            have_ahead: false,
            learner,
            client,
            dir,
            stop,
            cfg,
            csv_path,
            csv,
            events,
        })
    }

    /// Publishes the current weights (ε and the actors' progress refreshed first).
    pub(super) fn publish(&mut self) -> Result<(), TrainError> {
        self.learner.observe_actors(self.dir);
        let w = self.learner.weights()?;
        // Recorded before the weights go out, so that a restarted learner continues past them.
        // When it cannot be recorded (a full disk), these weights are not published (a restarted
        // learner could reuse their version); training goes on and a later publish catches up.
        if let Err(e) = record_published_version(self.dir, w.version) {
            self.learner.publishes_skipped += 1;
            tracing::warn!(
                skipped = self.learner.publishes_skipped,
                "weights version {} not published: {}: {e}",
                w.version,
                published_path(self.dir).display()
            );
            return Ok(());
        }
        if let Err(e) = self.client.publish_weights(&w) {
            tracing::warn!("publishing weights version {}: {e}", w.version);
        }
        Ok(())
    }

    /// A failed batch request: stop if the server is shutting down with the run; wait with a
    /// backoff for a server that is away (crashed and being restarted by the supervisor: the
    /// transport reconnects to the next one by itself); other errors end training.
    pub(super) fn sample_failed(&mut self, e: LearnerSampleError) -> Result<Flow, TrainError> {
        match e {
            LearnerSampleError::RateLimited => {
                self.outage.over();
                Ok(Flow::Continue)
            }
            LearnerSampleError::ShuttingDown if self.stop.load(Ordering::Relaxed) => {
                tracing::info!("replay server is shutting down");
                Ok(Flow::Stop)
            }
            e @ (LearnerSampleError::NoResponse(_)
            | LearnerSampleError::Transport(_)
            | LearnerSampleError::ShuttingDown) => {
                self.publish()?;
                self.outage.wait(&e.to_string(), self.stop)?;
                Ok(Flow::Continue)
            }
            e => Err(TrainError::Sample(e)),
        }
    }

    /// Before learning starts: keep ε and the weights fresh. With a samples-per-insert ratio the
    /// learner still draws (and discards) batches, as the paper's agent collects its first 200
    /// episodes without updating, so that the rate limiter never holds the actors back before
    /// learning can start; without one it just waits.
    pub(super) fn warm_up(&mut self) -> Result<Flow, TrainError> {
        if self.learner.counters.episodes >= self.cfg.rainbow.learning_starts_episodes {
            return self.step();
        }
        if self.last_observed.elapsed() >= Duration::from_millis(250) {
            self.publish()?;
            self.last_observed = Instant::now();
            if self.learner.counters.episodes >= self.cfg.rainbow.learning_starts_episodes {
                return Ok(Flow::Continue);
            }
        }
        if self.cfg.replay.samples_per_insert > 0.0 {
            match self.client.sample_into(&mut self.batch, self.cfg.rainbow.batch_size, self.wait) {
                Ok(()) => self.outage.over(),
                Err(e) => return self.sample_failed(e),
            }
        } else {
            std::thread::sleep(Duration::from_millis(50));
        }
        Ok(Flow::Continue)
    }

    /// One batch, one Rainbow update, its priorities; weights and metrics when due.
    pub(super) fn step(&mut self) -> Result<Flow, TrainError> {
        let t_sample = Instant::now();
        let sampled = if std::mem::take(&mut self.have_ahead) {
            std::mem::swap(&mut self.batch, &mut self.ahead);
            Ok(())
        } else {
            self.client.sample_into(&mut self.batch, self.cfg.rainbow.batch_size, self.wait)
        };
        self.interval.sample_s += t_sample.elapsed().as_secs_f64();
        match sampled {
            Ok(()) => self.outage.over(),
            Err(LearnerSampleError::RateLimited) => {
                self.outage.over();
                // Not enough data yet or the ratio holds us back: keep the weights and ε fresh.
                if self.learner.counters.updates.is_multiple_of(self.cfg.learner.publish_every) {
                    self.publish()?;
                }
                return Ok(Flow::Continue);
            }
            Err(e) => return self.sample_failed(e),
        }
        let batch = &self.batch;
        if !self.started {
            self.started = true;
            tracing::info!(
                episodes = self.learner.counters.episodes,
                table_size = batch.table_size,
                "learning starts: {} episodes done (rainbow.learning_starts_episodes = {}), {} transitions stored (replay.min_size = {})",
                self.learner.counters.episodes,
                self.cfg.rainbow.learning_starts_episodes,
                batch.table_size,
                self.cfg.replay.min_size
            );
        }
        if self.cfg.learner.overlap_next {
            // The next update's batch now, without waiting: when the rate limiter holds it back
            // (or the server does not answer) the next step samples as usual and reports.
            let t_ahead = Instant::now();
            let sampled = self.client.sample_into(&mut self.ahead, self.cfg.rainbow.batch_size, Duration::ZERO);
            if let Err(e) = &sampled {
                tracing::debug!("no batch sampled ahead: {e}");
            }
            self.have_ahead = sampled.is_ok();
            self.interval.sample_s += t_ahead.elapsed().as_secs_f64();
        }
        let batch = &self.batch;
        let t_update = Instant::now();
        let s = self.learner.update_ahead(batch, self.have_ahead.then_some(&self.ahead))?;
        // The one read to the host per update (the update itself reads nothing back).
        if let Err(e) = self.client.update_priorities(&batch.keys, &s.priorities()) {
            tracing::warn!("priority update not delivered: {e}");
        }
        let i = &mut self.interval;
        i.update_s += t_update.elapsed().as_secs_f64();
        let scalars = s.scalars();
        i.sums = Some(match i.sums.take() {
            Some(sum) => sum + scalars,
            None => scalars,
        });
        i.updates += 1;
        let u = self.learner.counters.updates;
        if u.is_multiple_of(self.cfg.learner.publish_every) {
            self.publish()?;
        }
        if u.is_multiple_of(self.cfg.learner.log_every) {
            self.log_interval()?;
        }
        self.periodic_checkpoint();
        Ok(Flow::Continue)
    }

    /// Logs and counts a failed metric write (the first, then every 100th, at warning level).
    pub(super) fn metric_write_failed(&mut self, path: &std::path::Path, e: &std::io::Error) {
        self.learner.metric_write_failures += 1;
        let n = self.learner.metric_write_failures;
        if n == 1 || n.is_multiple_of(100) {
            tracing::warn!(failures = n, "metrics not written, training goes on: {}: {e}", path.display());
        }
    }

    /// Writes the interval's means to `metrics/learner.csv` and TensorBoard, and starts the next.
    pub(super) fn log_interval(&mut self) -> Result<(), TrainError> {
        let i = std::mem::take(&mut self.interval);
        if i.updates == 0 {
            return Ok(());
        }
        let c = &self.learner.counters;
        let u = c.updates;
        let n = i.updates as f64;
        let dt = self.interval_start.0.elapsed().as_secs_f64().max(1e-9);
        let ups = (u - self.interval_start.1) as f64 / dt;
        let sps = c.env_steps.saturating_sub(self.interval_start.2) as f64 / dt;
        let spi = (u * self.cfg.rainbow.batch_size as u64) as f64 / c.transitions.max(1) as f64;
        let wall = self.wall_before + self.session_start.elapsed().as_secs_f64();
        let sums = i.sums.as_ref().map(|t| Vec::<f64>::try_from(t.to_device(tch::Device::Cpu)).expect("3 sums"));
        let [loss, q, g] = match sums.as_deref() {
            Some(&[l, q, g]) => [l / n, q / n, g / n],
            _ => [f64::NAN; 3],
        };
        // Metrics may be lost (a full disk, say), training may not: a failed write is logged and
        // counted, and the loop goes on.
        let row = self.csv.row(&[
            u.to_string(),
            format!("{loss:.6}"),
            format!("{q:.4}"),
            format!("{g:.4}"),
            format!("{ups:.2}"),
            format!("{sps:.1}"),
            format!("{spi:.3}"),
            format!("{:.4}", self.learner.epsilon().max(0.0)),
            c.episodes.to_string(),
            c.policy_version.to_string(),
            format!("{wall:.1}"),
            format!("{:.2}", 1e3 * i.sample_s / n),
            format!("{:.2}", 1e3 * i.update_s / n),
            format!("{:.3e}", self.cfg.rainbow.lr_at(u)),
        ]);
        if let Err(e) = row {
            self.metric_write_failed(&self.csv_path.clone(), &e);
        }
        let metrics_dir = self.dir.metrics();
        let mut events = Ok(());
        for (tag, v) in [
            ("loss", loss),
            ("mean_q", q),
            ("grad_norm", g),
            ("updates_per_second", ups),
            ("env_steps_per_second", sps),
            ("samples_per_insert", spi),
        ] {
            events = events.and(self.events.scalar(&format!("learner/{tag}"), u as i64, v as f32));
        }
        if let Err(e) = events.and(self.events.flush()) {
            self.metric_write_failed(&metrics_dir, &e);
        }
        tracing::debug!(update = u, loss, mean_q = q, ups, "learner interval");
        self.interval_start = (Instant::now(), u, self.learner.counters.env_steps);
        Ok(())
    }

    /// A checkpoint every `learner.checkpoint_minutes`. A failure (full disk, I/O error) leaves the
    /// previous checkpoints intact: training goes on and tries again at the next interval (the
    /// final checkpoint's failure is an error).
    pub(super) fn periodic_checkpoint(&mut self) {
        if self.last_ckpt.elapsed() < Duration::from_secs_f64(self.cfg.learner.checkpoint_minutes * 60.0) {
            return;
        }
        self.learner.counters.wall_seconds = self.wall_before + self.session_start.elapsed().as_secs_f64();
        let t = Instant::now();
        match self.store.save(&self.learner.checkpoint(None)) {
            Ok(p) => {
                tracing::info!(ms = format!("{:.0}", t.elapsed().as_secs_f64() * 1e3), "checkpoint {}", p.display())
            }
            Err(e) => tracing::error!("periodic checkpoint failed, the previous one is kept: {e}"),
        }
        self.last_ckpt = Instant::now();
    }

    /// The final checkpoint (naming the replay snapshot written on shutdown, if any).
    /// The final checkpoint; returns its directory.
    pub(super) fn finish(self) -> Result<std::path::PathBuf, TrainError> {
        self.learner.observe_actors(self.dir);
        self.learner.counters.wall_seconds = self.wall_before + self.session_start.elapsed().as_secs_f64();
        let snapshot = self.cfg.replay.snapshot_on_shutdown.then(|| "replay".to_string());
        let t = Instant::now();
        let p = self.store.save(&self.learner.checkpoint(snapshot))?;
        tracing::info!(
            updates = self.learner.counters.updates,
            ms = format!("{:.0}", t.elapsed().as_secs_f64() * 1e3),
            "final checkpoint {}",
            p.display()
        );
        self.dir.clear_ready("learner");
        Ok(p)
    }
}

/// Builds a learner for the run in `dir`, restoring its newest good checkpoint when `resume`.
pub fn open(dir: &RunDir, cfg: &Config, resume: bool) -> Result<Learner, TrainError> {
    let dev = device(cfg)?;
    crate::configure_allocator(cfg);
    if cfg.learner.torch_threads > 0 {
        tch::set_num_threads(cfg.learner.torch_threads as i32);
    }
    let mut learner = Learner::new(cfg, dev)?;
    if let Some(p) = common::provenance::Provenance::read(&dir.provenance_path()) {
        learner.provenance = p;
    }
    if resume {
        let store = CheckpointStore::new(dir.root(), cfg.learner.keep_checkpoints);
        match store.load_latest(&network_fingerprint(cfg)) {
            Ok((ckpt, skipped)) => {
                for s in &skipped {
                    tracing::warn!("refused checkpoint: {s}");
                }
                learner.restore(&ckpt)?;
                tracing::info!(updates = learner.counters.updates, episodes = learner.counters.episodes, "resumed");
                continue_published_versions(dir, &mut learner);
            }
            Err(LoadError::None(_)) => {
                tracing::warn!("--resume: no checkpoint yet in {}, starting fresh", store.dir().display());
                continue_published_versions(dir, &mut learner);
            }
            Err(e) => return Err(e.into()),
        }
    }
    Ok(learner)
}

/// `<run dir>/learner.json`: the newest policy version any learner of the run published.
pub fn published_path(dir: &RunDir) -> std::path::PathBuf {
    dir.root().join("learner.json")
}

/// Records `version` as published (a temporary file and a rename; no fsync: it must survive the
/// learner's crash, not the machine's).
pub(super) fn record_published_version(dir: &RunDir, version: u64) -> std::io::Result<()> {
    let text = format!("{{\"policy_version\": {version}}}\n");
    common::run::write_atomic_with(&published_path(dir), |tmp| std::fs::write(tmp, &text), |e| e)
}

/// After a restore: a learner that crashed after its checkpoint had published newer versions,
/// which the actors hold and stamp their transitions with; the next version must be newer still
/// (actors ignore older ones, and the policy version never goes backwards).
pub(super) fn continue_published_versions(dir: &RunDir, learner: &mut Learner) {
    let path = published_path(dir);
    let Ok(text) = std::fs::read_to_string(&path) else { return };
    match serde_json::from_str::<serde_json::Value>(&text).ok().and_then(|v| v["policy_version"].as_u64()) {
        Some(v) if v > learner.counters.policy_version => {
            tracing::info!(
                checkpoint = learner.counters.policy_version,
                published = v,
                "policy versions continue after the newest published one"
            );
            learner.counters.policy_version = v;
        }
        Some(_) => {}
        None => tracing::warn!("{}: unreadable, ignored ({text:?})", path.display()),
    }
}

/// A replay outage seen by the learner: retries with an exponential backoff (0.1 s doubling to
/// 2 s), a warning when it starts and every 30 s, and a note when it ends.
#[derive(Debug)]
pub(super) struct Outage {
    pub(super) backoff: Backoff,
    pub(super) warned: Option<Instant>,
}

impl Default for Outage {
    fn default() -> Self {
        Outage { backoff: Backoff::new(Duration::from_millis(100), Duration::from_secs(2)), warned: None }
    }
}

impl Outage {
    pub(super) fn wait(&mut self, why: &str, stop: &AtomicBool) -> Result<(), TrainError> {
        if self.warned.is_none_or(|w| w.elapsed() >= Duration::from_secs(30)) {
            let secs = self.backoff.failing_since().map_or(0.0, |s| s.elapsed().as_secs_f64());
            tracing::warn!("replay server unavailable for {secs:.0} s ({why}): retrying");
            self.warned = Some(Instant::now());
        }
        self.backoff.sleep(stop);
        Ok(())
    }
    pub(super) fn over(&mut self) {
        if let Some(lasted) = self.backoff.reset() {
            tracing::info!("replay server back after {:.1} s", lasted.as_secs_f64());
        }
        self.warned = None;
    }
}
