//! The replay server's state: [`ReplayState`] (the table, the rate limiter, the sampling RNG and the
//! blocked-time counters — everything a snapshot holds) and the clock the table and the store
//! stamp with. The serving loop (`server.rs`), the snapshot codec (`snapshot.rs`) and the store
//! (`store.rs`) all build on it; it imports none of them.

use std::time::{SystemTime, UNIX_EPOCH};

use common::config::Config;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use transport::wire;

use crate::limiter::RateLimiter;
use crate::stats::{ActorStats, Stats};
use crate::table::{RejectReason, Table, TableConfig};

/// The table, rate limiter, RNG and counters: everything a snapshot holds.
#[derive(Debug, Clone)]
pub struct ReplayState {
    /// The table.
    pub table: Table,
    /// The rate limiter.
    pub limiter: RateLimiter,
    /// The sampling RNG.
    pub rng: ChaCha8Rng,
    /// Seconds inserts were held back.
    pub insert_blocked_s: f64,
    /// Seconds requests waited.
    pub sample_blocked_s: f64,
    /// Requests answered TimedOut.
    pub sample_timeouts: u64,
    /// Priority-update and batch-request messages that did not decode (ignored), since this
    /// process started.
    pub malformed_messages: u64,
}

impl ReplayState {
    /// Counts one malformed message; whether to log it (the 1st, 2nd, 4th, 8th, …: a flood of
    /// them cannot flood the log).
    pub fn count_malformed(&mut self) -> bool {
        self.malformed_messages = self.malformed_messages.saturating_add(1);
        self.malformed_messages.is_power_of_two()
    }
}

impl ReplayState {
    /// An empty state for `cfg` (RNG seeded from `run.seed`).
    pub fn new(cfg: &Config) -> Self {
        let r = &cfg.replay;
        ReplayState {
            table: Table::new(TableConfig::from_config(cfg)),
            limiter: RateLimiter::new(r.samples_per_insert, r.min_size, r.error_buffer),
            rng: ChaCha8Rng::seed_from_u64(cfg.run.seed ^ 0x7265_706c_6179),
            insert_blocked_s: 0.0,
            sample_blocked_s: 0.0,
            sample_timeouts: 0,
            malformed_messages: 0,
        }
    }

    /// Inserts one message if the rate limiter allows (the caller checks `can_insert` first).
    pub fn insert(&mut self, msg: &[u8]) -> Result<wire::ItemKey, RejectReason> {
        self.insert_decoded(wire::decode_transition(msg))
    }

    /// [`ReplayState::insert`] of a message the caller has decoded.
    pub fn insert_decoded(
        &mut self,
        decoded: Result<(wire::TransitionHeader, Vec<wire::ObsView<'_>>), wire::WireError>,
    ) -> Result<wire::ItemKey, RejectReason> {
        let r = self.table.insert_decoded(decoded, now_ms());
        if r.is_ok() {
            self.limiter.on_insert(1);
        }
        r
    }

    /// Stats as of now.
    pub fn stats(&self, transport: &str, uptime_s: f64) -> Stats {
        let t = &self.table;
        let c = t.counters();
        let (sum, min, max) = t.priority_stats();
        let now = now_ms();
        Stats {
            transport: transport.to_string(),
            uptime_s,
            size: t.len(),
            capacity: t.config().capacity,
            observations: t.observations() as u64,
            point_bytes: t.point_bytes() as u64,
            inserts_total: c.inserts,
            sampled_total: c.sampled,
            batches_total: c.batches,
            inserts_per_s: 0.0,
            samples_per_s: 0.0,
            target_samples_per_insert: self.limiter.samples_per_insert,
            achieved_samples_per_insert: self.limiter.achieved_ratio(),
            insert_blocked_s: self.insert_blocked_s,
            sample_blocked_s: self.sample_blocked_s,
            sample_timeouts: self.sample_timeouts,
            malformed_messages: self.malformed_messages,
            priority_sum: sum,
            priority_min: min,
            priority_max: max,
            beta: t.beta(),
            mean_item_age: t.mean_age(),
            policy_version: t.known_version(),
            policy_version_lag: t.mean_version_lag(),
            rejected: RejectReason::ALL.iter().map(|r| (r.name().to_string(), c.rejected[r.index()])).collect(),
            counts: c.counts,
            actors: c
                .actors
                .iter()
                .map(|(&id, a)| {
                    (
                        id,
                        ActorStats {
                            inserts: a.inserts,
                            rejected: a.rejected,
                            gaps: a.gaps,
                            missing: a.missing,
                            restarts: a.restarts,
                            last_seen_s_ago: now.saturating_sub(a.last_seen_ms) as f64 / 1000.0,
                            received_this_incarnation: a.received_this_incarnation,
                            policy_version: a.policy_version,
                            policy_version_lag: t.known_version().saturating_sub(a.policy_version),
                        },
                    )
                })
                .collect(),
            last_snapshot: None,
            hosts: Vec::new(),
            identity_refused: 0,
            expired_hosts: 0,
        }
    }
}

/// Milliseconds since the Unix epoch.
pub fn now_ms() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_millis() as u64).unwrap_or(0)
}
