//! What the server reports: the stats snapshot, rendered as text, JSON or Prometheus.

use std::collections::BTreeMap;
use std::fmt::Write;

use serde::{Deserialize, Serialize};
use transport::hosts::{BridgeHosts, REMOTE_ID_BASE};

use crate::table::Counts;

/// A per-actor policy-version lag above this many versions is flagged `STALE WEIGHTS` by
/// `replay stats` (actors take new weights every `actors.weight_poll_steps` steps, so a healthy
/// lag stays within a few versions).
pub const STALE_VERSIONS: u64 = 20;

/// Per-actor view.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ActorStats {
    /// Transitions stored.
    pub inserts: u64,
    /// Transitions rejected.
    pub rejected: u64,
    /// Gaps in the transition numbering (lost messages).
    pub gaps: u64,
    /// Transitions missing in gaps.
    pub missing: u64,
    /// Restarts (new incarnations).
    pub restarts: u64,
    /// Seconds since the last message.
    pub last_seen_s_ago: f64,
    /// Messages received from the current incarnation.
    pub received_this_incarnation: u64,
    /// Policy version of the actor's newest stored transition.
    #[serde(default)]
    pub policy_version: u64,
    /// Newest published version minus `policy_version`: an actor whose weight sync silently
    /// failed shows a lag that keeps growing.
    #[serde(default)]
    pub policy_version_lag: u64,
}

/// One stats snapshot (what `replay stats --json` prints).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Stats {
    /// Transport in use.
    pub transport: String,
    /// Seconds since the server started.
    pub uptime_s: f64,
    /// Items held.
    pub size: u64,
    /// Capacity.
    pub capacity: u64,
    /// Observations held (deduplicated).
    pub observations: u64,
    /// Bytes of point storage.
    pub point_bytes: u64,
    /// Inserts ever.
    pub inserts_total: u64,
    /// Sampled items ever.
    pub sampled_total: u64,
    /// Batches served.
    pub batches_total: u64,
    /// Inserts per second (last interval).
    pub inserts_per_s: f64,
    /// Sampled items per second (last interval).
    pub samples_per_s: f64,
    /// Target samples per insert.
    pub target_samples_per_insert: f64,
    /// Achieved samples per insert since the rate limiter's last reset.
    pub achieved_samples_per_insert: f64,
    /// Seconds inserts were held back by the rate limiter.
    pub insert_blocked_s: f64,
    /// Seconds batch requests waited for the rate limiter.
    pub sample_blocked_s: f64,
    /// Batch requests answered TimedOut.
    pub sample_timeouts: u64,
    /// Priority-update and batch-request messages that did not decode (ignored).
    #[serde(default)]
    pub malformed_messages: u64,
    /// Sum of priorities (after α).
    pub priority_sum: f64,
    /// Min priority (after α).
    pub priority_min: f64,
    /// Max priority (after α).
    pub priority_max: f64,
    /// Current IS exponent β.
    pub beta: f64,
    /// Mean item age, in inserts.
    pub mean_item_age: f64,
    /// Newest known policy version.
    pub policy_version: u64,
    /// Known version minus mean stored version.
    pub policy_version_lag: f64,
    /// Rejected transitions by reason.
    pub rejected: BTreeMap<String, u64>,
    /// The table's priority-update and stream counters (flattened: the JSON keeps their names).
    #[serde(flatten)]
    pub counts: Counts,
    /// Per actor id.
    pub actors: BTreeMap<u32, ActorStats>,
    /// Last snapshot written (path), if any.
    pub last_snapshot: Option<String>,
    /// One entry per host: this (learner) host's own actors, then every actor host whose
    /// transitions arrive through the bridge (`transport.kind = "zenoh"`).
    #[serde(default)]
    pub hosts: Vec<HostStats>,
    /// Messages the learner host's bridge refused because they were not signed by the host their
    /// key names ([`BridgeHosts::identity_refused`]).
    #[serde(default)]
    pub identity_refused: u64,
    /// Actor hosts the learner host's bridge forgot after `transport.host_expiry_s` of silence
    /// ([`BridgeHosts::expired_hosts`]).
    #[serde(default)]
    pub expired_hosts: u64,
}

/// One host of a run, as `replay stats` shows it.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct HostStats {
    /// The host's name (`transport.host`, or its system host name).
    pub host: String,
    /// Whether its actors reach the server through the bridge (another host).
    pub remote: bool,
    /// Actors seen from this host.
    pub actors: usize,
    /// Their ids in this server (remote actors get ids from [`REMOTE_ID_BASE`] up).
    pub actor_ids: Vec<u32>,
    /// Transitions stored from this host.
    pub inserts: u64,
    /// Transitions refused: by the server (malformed, out of order, …) plus, for a remote host, by
    /// the bridge (wire version, CRC, malformed envelope, flood, overflow).
    pub rejected: u64,
    /// Largest policy-version lag of its actors.
    pub policy_lag: u64,
    /// Remote host: messages received by the bridge.
    #[serde(default)]
    pub received: u64,
    /// Remote host: the bridge's refusals by reason.
    #[serde(default)]
    pub refused: BTreeMap<String, u64>,
    /// Remote host: messages under its key whose envelope did not decode, by reason (anyone
    /// could have sent them: not in `received`, `refused` or `rejected`).
    #[serde(default)]
    pub undecodable: BTreeMap<String, u64>,
    /// Remote host: transitions missing in the bridge's sequence numbering (lost on the wire).
    #[serde(default)]
    pub lost: u64,
    /// Remote host: transitions the actor host dropped from its buffer while the link was down
    /// (as it last reported).
    #[serde(default)]
    pub dropped_at_host: u64,
    /// Remote host: seconds since its last message.
    #[serde(default)]
    pub last_seen_s_ago: f64,
}

impl Stats {
    /// Fills [`Stats::hosts`]: `local_host`'s own actors (ids below [`REMOTE_ID_BASE`]) and every
    /// host of the bridge's file.
    pub fn merge_hosts(&mut self, local_host: &str, bridge: Option<&BridgeHosts>, now_unix_ms: u64) {
        let local: Vec<u32> = self.actors.keys().copied().filter(|&id| id < REMOTE_ID_BASE).collect();
        let mut hosts = vec![self.host_entry(local_host, false, local)];
        for b in bridge.map(|b| b.hosts.as_slice()).unwrap_or_default() {
            let mut h = self.host_entry(&b.host, true, b.actor_ids.iter().map(|&(_, g)| g).collect());
            h.received = b.received;
            h.refused = b.refused.clone();
            h.undecodable = b.undecodable.clone();
            h.rejected += b.refused.values().sum::<u64>();
            h.lost = b.lost;
            h.dropped_at_host = b.dropped_at_host;
            h.last_seen_s_ago = now_unix_ms.saturating_sub(b.last_seen_unix_ms) as f64 / 1e3;
            hosts.push(h);
        }
        self.hosts = hosts;
        self.identity_refused = bridge.map_or(0, |b| b.identity_refused);
        self.expired_hosts = bridge.map_or(0, |b| b.expired_hosts);
    }

    fn host_entry(&self, host: &str, remote: bool, ids: Vec<u32>) -> HostStats {
        let of = |id: &u32| self.actors.get(id);
        HostStats {
            host: host.to_string(),
            remote,
            actors: ids.len(),
            inserts: ids.iter().filter_map(of).map(|a| a.inserts).sum(),
            rejected: ids.iter().filter_map(of).map(|a| a.rejected).sum(),
            policy_lag: ids.iter().filter_map(of).map(|a| a.policy_version_lag).max().unwrap_or(0),
            actor_ids: ids,
            ..HostStats::default()
        }
    }

    /// Total rejected.
    pub fn rejected_total(&self) -> u64 {
        self.rejected.values().sum()
    }

    /// Human-readable table.
    pub fn render_text(&self) -> String {
        let mut s = String::new();
        let _ = writeln!(s, "replay server ({}), up {:.0} s", self.transport, self.uptime_s);
        let _ = writeln!(
            s,
            "  size               {} / {} ({} observations, {:.1} MiB points)",
            self.size,
            self.capacity,
            self.observations,
            self.point_bytes as f64 / 1048576.0
        );
        let _ = writeln!(s, "  inserts/s          {:.1}   (total {})", self.inserts_per_s, self.inserts_total);
        let _ = writeln!(
            s,
            "  samples/s          {:.1}   (total {}, {} batches)",
            self.samples_per_s, self.sampled_total, self.batches_total
        );
        let _ = writeln!(
            s,
            "  samples/insert     {:.3} achieved, {:.3} target",
            self.achieved_samples_per_insert, self.target_samples_per_insert
        );
        let _ = writeln!(
            s,
            "  blocked            insert {:.2} s, sample {:.2} s ({} timeouts)",
            self.insert_blocked_s, self.sample_blocked_s, self.sample_timeouts
        );
        let _ = writeln!(
            s,
            "  priority (^α)      sum {:.4} min {:.4} max {:.4}, β {:.3}",
            self.priority_sum, self.priority_min, self.priority_max, self.beta
        );
        let _ = writeln!(
            s,
            "  item age           {:.1} inserts; policy v{} lag {:.2}",
            self.mean_item_age, self.policy_version, self.policy_version_lag
        );
        let _ = writeln!(
            s,
            "  rejected           {} {:?}",
            self.rejected_total(),
            self.rejected.iter().filter(|(_, v)| **v > 0).collect::<BTreeMap<_, _>>()
        );
        let _ = writeln!(
            s,
            "  priority updates   {} applied, {} dropped (evicted), {} invalid, {} clamped; {} sent priorities clamped",
            self.counts.updates_applied,
            self.counts.updates_dropped,
            self.counts.updates_invalid,
            self.counts.updates_clamped,
            self.counts.priorities_clamped
        );
        if self.malformed_messages > 0 {
            let _ = writeln!(
                s,
                "  malformed          {} priority or batch-request messages ignored",
                self.malformed_messages
            );
        }
        if self.counts.streams_expired > 0 || self.expired_hosts > 0 {
            let _ = writeln!(
                s,
                "  expired            {} idle actor streams, {} silent actor hosts",
                self.counts.streams_expired, self.expired_hosts
            );
        }
        for (id, a) in &self.actors {
            let _ = writeln!(
                s,
                "  actor {id:<4} inserts {:<9} rejected {:<6} gaps {} (missing {}) restarts {} last seen {:.1} s ago, policy v{} (lag {}){}",
                a.inserts,
                a.rejected,
                a.gaps,
                a.missing,
                a.restarts,
                a.last_seen_s_ago,
                a.policy_version,
                a.policy_version_lag,
                if a.policy_version_lag > STALE_VERSIONS { "  STALE WEIGHTS" } else { "" }
            );
        }
        if self.hosts.len() > 1 {
            for h in &self.hosts {
                let _ = writeln!(
                    s,
                    "  host {:<16} {} actors {:<3} inserts {:<9} rejected {:<6} policy lag {}{}",
                    h.host,
                    if h.remote { "remote" } else { "local " },
                    h.actors,
                    h.inserts,
                    h.rejected,
                    h.policy_lag,
                    if h.remote {
                        format!(
                            "  received {} lost {} dropped at host {} last seen {:.1} s ago {:?}",
                            h.received,
                            h.lost,
                            h.dropped_at_host,
                            h.last_seen_s_ago,
                            h.refused.iter().filter(|(_, v)| **v > 0).collect::<BTreeMap<_, _>>()
                        )
                    } else {
                        String::new()
                    }
                );
            }
        }
        if self.identity_refused > 0 {
            let _ = writeln!(
                s,
                "  IDENTITY REFUSED   {} messages not signed by the host their key names (see the bridge's log)",
                self.identity_refused
            );
        }
        if let Some(p) = &self.last_snapshot {
            let _ = writeln!(s, "  last snapshot      {p}");
        }
        s
    }
}
