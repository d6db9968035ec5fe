//! Config of the prioritized replay server (ARCHITECTURE.md, steps 6–9).

use serde::{Deserialize, Serialize};

use super::Checker;

/// The replay server: table size, prioritization, rate limiting, transport and stats.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ReplayConfig {
    /// Transitions held before FIFO eviction (the authors' code: 1.2 M; paper preset sized to memory).
    pub capacity: u64,
    /// Transitions stored before the first sample is served (paper: 200 episodes × 100 steps).
    pub min_size: u64,
    /// Sampled transitions per inserted transition the rate limiter enforces (paper: batch 16 per
    /// environment step = 16). 0 disables the ratio (only `min_size` applies).
    pub samples_per_insert: f64,
    /// Slack of the samples-per-insert ratio, in samples, before a side blocks.
    pub error_buffer: f64,
    /// Prioritized sampling (false: uniform).
    pub prioritized: bool,
    /// Priority exponent α (Rainbow: 0.5).
    pub priority_exponent: f64,
    /// Importance-sampling exponent β at the start (Rainbow: 0.4), annealed to `is_beta_end`.
    pub is_beta_start: f64,
    /// Importance-sampling exponent β at the end of training (1).
    pub is_beta_end: f64,
    /// Initial value of the running maximum priority. Actors send no priority, so every new
    /// transition enters at the largest priority set so far (by the learner's updates), never
    /// below this value, as in PER (Schaul et al. 2016, Alg. 1), Rainbow and the paper's
    /// authors' code. Before the first priority update new data enters at exactly this value.
    /// The running maximum is kept in replay snapshots.
    pub default_priority: f64,
    /// Ceiling of every raw priority the table holds. Priorities come from other processes (the
    /// learner's updates, a transition's optional priority) and PER keeps their running maximum
    /// forever (and in snapshots) as the level new data enters at, so one absurd value from one
    /// sender would make every later insertion dominate sampling. Updates above the ceiling are
    /// clamped to it and counted (`updates_clamped`). The learner's priorities are per-item C51
    /// cross-entropies (`rainbow::priorities`, about ln 51 ≈ 3.9 untrained), far below the default.
    /// A priority sent with a transition may only lower its entry priority: it is clamped to
    /// the running maximum and never raises it (`priorities_clamped`).
    pub max_priority: f64,
    /// Deadline of every blocking call (insert, sample), in milliseconds.
    pub deadline_ms: u64,
    /// Write a snapshot of the contents to the run directory on shutdown.
    pub snapshot_on_shutdown: bool,
    /// Seconds between snapshots while serving (0: only on shutdown). A replay server that
    /// crashes loses at most the transitions of the last interval. Each snapshot copies the table
    /// in memory (the serving thread pauses for the copy only) and writes it on another thread:
    /// about `capacity · (110 + 6 · cloud.max_points · (1 + n_step / episode_steps))` bytes.
    pub snapshot_interval_s: f64,
    /// Least seconds between two snapshots asked for by `POST /snapshot` (`replay snapshot`);
    /// requests sooner are answered 429. A loop of requests can then neither keep the snapshot
    /// writer busy nor rotate the good snapshots out of `keep_snapshots`.
    pub snapshot_request_interval_s: f64,
    /// Snapshots kept in `<run dir>/replay/` (the newest; at least 1). More than one lets a
    /// restore fall back past a snapshot that turns out corrupt.
    pub keep_snapshots: usize,
    /// On restore, reset the rate limiter's counters to the min-size rule (the safe default).
    pub reset_rate_limiter_on_restore: bool,
    /// TCP port of the Prometheus `/metrics` endpoint on 127.0.0.1 (0: pick a free port).
    pub metrics_port: u16,
    /// Prefix of the iceoryx2 service names; the run name is appended so two runs do not collide.
    pub service_prefix: String,
    /// Inserts over which β is annealed from `is_beta_start` to `is_beta_end`; 0: the training
    /// length, `rainbow.episodes × env.episode_steps`.
    pub beta_anneal_inserts: u64,
    /// Largest |coordinate| accepted, in cells. Points are stored as f16, whose spacing is at most
    /// 2^-6 = 0.0156 cells below 32 (0.0078 below 16), under 1/15 of the smallest voxel (0.24):
    /// storing them loses nothing that matters at the voxel size. Larger values are rejected.
    pub max_abs_coord: f32,
    /// Largest batch a request may ask for.
    pub max_batch_size: u32,
    /// Messages buffered per transport queue (iceoryx2 subscriber buffer) before senders block.
    pub queue_depth: u32,
    /// Transitions an actor may have sent but not yet seen acknowledged before its next send
    /// waits. The server drains its publishers in a fixed order, so without this window one actor
    /// could fill the table while the rate limiter holds the others back; with it, actors take
    /// turns in chunks of at most this many transitions. 0 disables the window.
    pub max_in_flight: u32,
    /// Actor streams the table holds at once (each pins up to `wire::OBS_WINDOW` = 16
    /// observations the actor may refer to without resending). Actor ids come from other
    /// processes and, through the bridge, other hosts (up to 4 096 × 4 096 remote ids), so
    /// without a bound every new id would pin memory forever. The table also holds at most
    /// `capacity / 16` streams, so that the windows' observations never outnumber the items.
    /// A new id beyond the bound takes the place of the stream silent longest, if that one has
    /// been silent for `stream_idle_s`, and is refused (`too_many_streams`) otherwise.
    pub max_streams: u32,
    /// Seconds a stream must have been silent before a new actor id may take its place (when
    /// `max_streams` are held). Streams are never expired on time alone: an actor held back by
    /// the rate limiter is silent but alive.
    pub stream_idle_s: f64,
}

impl ReplayConfig {
    pub(super) fn new(paper: bool) -> Self {
        ReplayConfig {
            capacity: if paper { 1_200_000 } else { 50_000 },
            min_size: if paper { 20_000 } else { 1_000 },
            // cpu: each transition is sampled 4 times on average; the learner (≈ 7–10 batch-16
            // updates/s on 2 shared cores) then lets the actors insert ≈ 30–40 transitions/s.
            samples_per_insert: if paper { 16.0 } else { 4.0 },
            error_buffer: if paper { 2_000.0 } else { 1_000.0 },
            prioritized: true,
            priority_exponent: 0.5,
            is_beta_start: 0.4,
            is_beta_end: 1.0,
            default_priority: 1.0,
            max_priority: 1_000.0,
            deadline_ms: 5_000,
            snapshot_on_shutdown: true,
            // cpu: a 50k table is ~100 MB, written in well under a second, every minute;
            // paper: ~4 GB per snapshot, every 10 minutes.
            snapshot_interval_s: if paper { 600.0 } else { 60.0 },
            snapshot_request_interval_s: 30.0,
            keep_snapshots: 2,
            reset_rate_limiter_on_restore: true,
            metrics_port: 0,
            service_prefix: "pointseek".into(),
            beta_anneal_inserts: 0,
            max_abs_coord: 32.0,
            max_batch_size: 1024,
            queue_depth: 256,
            max_in_flight: 32,
            max_streams: 4096,
            stream_idle_s: 600.0,
        }
    }
    pub(super) fn check(&self, c: &mut Checker) {
        c.at_least("replay.capacity", self.capacity, 1);
        c.at_least("replay.min_size", self.min_size, 1);
        c.non_negative("replay.samples_per_insert", self.samples_per_insert);
        c.non_negative("replay.error_buffer", self.error_buffer);
        c.within("replay.priority_exponent", self.priority_exponent, 0.0, 1.0);
        c.within("replay.is_beta_start", self.is_beta_start, 0.0, 1.0);
        c.within("replay.is_beta_end", self.is_beta_end, 0.0, 1.0);
        c.positive("replay.default_priority", self.default_priority);
        c.check(
            self.max_priority.is_finite() && self.max_priority >= self.default_priority,
            "replay.max_priority",
            format!(
                "must be finite and >= replay.default_priority = {}, got {}",
                self.default_priority, self.max_priority
            ),
        );
        c.at_least("replay.deadline_ms", self.deadline_ms, 1);
        c.non_negative("replay.snapshot_interval_s", self.snapshot_interval_s);
        c.non_negative("replay.snapshot_request_interval_s", self.snapshot_request_interval_s);
        c.at_least("replay.keep_snapshots", self.keep_snapshots as u64, 1);
        c.within("replay.max_abs_coord", self.max_abs_coord as f64, 0.001, 32.0);
        c.at_least("replay.max_batch_size", self.max_batch_size as u64, 1);
        c.at_least("replay.max_streams", self.max_streams as u64, 1);
        c.non_negative("replay.stream_idle_s", self.stream_idle_s);
        c.within("replay.queue_depth", self.queue_depth as f64, 2.0, 65536.0);
        c.check(
            self.max_in_flight <= self.queue_depth,
            "replay.max_in_flight",
            format!("must be <= replay.queue_depth = {}, got {}", self.queue_depth, self.max_in_flight),
        );
        // The ratio band must fit a whole batch, or neither side could ever proceed.
        c.check(
            self.samples_per_insert == 0.0
                || 2.0 * self.error_buffer >= self.samples_per_insert + self.max_batch_size as f64,
            "replay.error_buffer",
            format!(
                "must be >= (samples_per_insert + max_batch_size) / 2 = {} so that a batch of max_batch_size can always be sampled, got {}",
                (self.samples_per_insert + self.max_batch_size as f64) / 2.0,
                self.error_buffer
            ),
        );
        c.check(
            self.capacity <= u32::MAX as u64 / 2,
            "replay.capacity",
            format!("must be <= {}, got {}", u32::MAX / 2, self.capacity),
        );
        c.check(
            !self.service_prefix.is_empty()
                && self.service_prefix.chars().all(|ch| ch.is_ascii_alphanumeric() || ch == '-' || ch == '_'),
            "replay.service_prefix",
            format!("must be non-empty ASCII letters, digits, '-' or '_', got '{}'", self.service_prefix),
        );
    }
}

impl Default for ReplayConfig {
    fn default() -> Self {
        Self::new(false)
    }
}
