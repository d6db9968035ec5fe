//! The learner host's first check of every message from an actor host: its size and its rate,
//! per host and per kind, before anything that costs in proportion to the message (the CRC, the
//! signature, a copy into a queue) and under no lock another host's messages take.
//!
//! A host's messages pass its own lane (a token bucket for transitions at
//! `transport.max_rate_per_host`, one for control messages (status, hello) at a few times the
//! heartbeat rate, and the largest size each kind can legitimately have); the lanes live in a map
//! that is only read once a host has one, so two hosts' messages contend on nothing but their own
//! lane's mutex. What a lane refuses is counted per host and reason (`oversized`, `flood`,
//! `control_flood`) and merged into the hosts file. A message that passes still has its CRC and
//! signature checked, outside any lock, before the inbox (`learner_host::admit`) sees it.
//!
//! With authentication, the learner host's Zenoh access control ([`crate::zenoh_config`]) lets
//! each actor host publish only under its own key, so a lane's budget is its host's alone.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Mutex, RwLock};
use std::time::{Duration, Instant};

use common::config::Config;
use transport::wire;

use crate::envelope::{self, HostStatus, Kind};

/// Most distinct actor hosts tracked; messages naming further hosts are refused (counted in
/// [`transport::hosts::BridgeHosts::unknown_hosts`]), so a stream of made-up host names cannot
/// grow memory.
pub const MAX_HOSTS: usize = 4096;

/// Largest hello payload (a hello is the compatibility fields of a config: a few kilobytes).
pub const MAX_HELLO: usize = 64 << 10;

/// What the gate lets through per host.
#[derive(Debug, Clone)]
pub struct Limits {
    /// Transitions per second (`transport.max_rate_per_host`), in bursts of one second's worth.
    pub rate: f64,
    /// Control messages (status and hello together) per second, in bursts of one second's worth:
    /// five times what an actor host sends (two per heartbeat, `transport.link_timeout_ms / 5`).
    pub control_rate: f64,
    /// Each host's queue of admitted transitions waiting for the replay server.
    pub depth: usize,
    /// The largest transition envelope: two inline observations of `cloud.max_points` points.
    pub max_transition: usize,
}

impl Limits {
    /// The limits of a learner host running `cfg`.
    pub fn of(cfg: &Config) -> Limits {
        let t = &cfg.transport;
        let beat_ms = (t.link_timeout_ms / 5).max(10) as f64;
        let m = cfg.cloud.max_points as u32;
        Limits {
            rate: t.max_rate_per_host,
            control_rate: 5.0 * 2.0 * 1000.0 / beat_ms,
            depth: (2 * t.window).max(64),
            max_transition: wire::transition_len(&[m, m]) + size_of::<envelope::Header>(),
        }
    }

    /// The largest message of `kind` (by its header's claim; the CRC check later holds it to it).
    fn max_len(&self, kind: u32) -> usize {
        let header = size_of::<envelope::Header>();
        match kind {
            k if k == Kind::Transition as u32 => self.max_transition,
            k if k == Kind::Status as u32 => header + size_of::<HostStatus>(),
            _ => header + MAX_HELLO,
        }
    }
}

/// A token bucket: `rate` per second, at most `burst` saved.
#[derive(Debug, Default)]
pub(crate) struct Bucket {
    tokens: f64,
    filled: Option<Instant>,
}

impl Bucket {
    /// Takes one token if there is one (a new bucket starts full).
    pub(crate) fn take(&mut self, rate: f64, burst: f64, now: Instant) -> bool {
        let dt = self.filled.map_or(f64::INFINITY, |t| now.saturating_duration_since(t).as_secs_f64());
        self.tokens = (self.tokens + dt * rate).min(burst);
        self.filled = Some(now);
        if self.tokens < 1.0 {
            return false;
        }
        self.tokens -= 1.0;
        true
    }
}

/// One host's budget and what its gate refused.
#[derive(Debug, Default)]
struct Lane {
    transitions: Bucket,
    control: Bucket,
    refused: BTreeMap<&'static str, u64>,
    /// When a message last came under its key (for expiry).
    touched: Option<Instant>,
}

/// Why the gate stopped a message.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Stopped {
    /// Under a name no host has (not in the dictionary, or past [`MAX_HOSTS`]).
    Unknown,
    /// Refused and counted in the host's lane.
    Refused,
}

/// The per-host gate (see the module documentation).
#[derive(Debug)]
pub(crate) struct Gate {
    limits: Limits,
    /// With authentication, the hosts that may send (no lane is made for any other name).
    users: Option<BTreeSet<String>>,
    lanes: RwLock<HashMap<String, Mutex<Lane>>>,
    /// Messages under names no host has.
    unknown: AtomicU64,
}

impl Gate {
    /// A gate with `limits`, admitting only `users` when given.
    pub(crate) fn new(limits: Limits, users: Option<BTreeSet<String>>) -> Gate {
        Gate { limits, users, lanes: RwLock::default(), unknown: AtomicU64::new(0) }
    }

    pub(crate) fn limits(&self) -> &Limits {
        &self.limits
    }

    /// Messages stopped under unknown names, and a count to start from (a restarted bridge's).
    pub(crate) fn unknown(&self) -> u64 {
        self.unknown.load(Ordering::Relaxed)
    }
    pub(crate) fn count_unknown(&self, n: u64) {
        self.unknown.fetch_add(n, Ordering::Relaxed);
    }

    /// Lets a message of `len` bytes from `host`, starting with `head`, through, or stops it
    /// (counting why). `head` need only hold the envelope's first 12 bytes (its kind): the
    /// message itself need not have been copied out of Zenoh's buffers yet.
    pub(crate) fn pass(&self, host: &str, head: &[u8], len: usize) -> Result<(), Stopped> {
        if self.users.as_ref().is_some_and(|u| !u.contains(host)) {
            self.count_unknown(1);
            return Err(Stopped::Unknown);
        }
        let now = Instant::now();
        {
            let lanes = self.lanes.read().expect("lanes lock");
            if let Some(lane) = lanes.get(host) {
                return self.check(&mut lane.lock().expect("lane lock"), head, len, now);
            }
        }
        let mut lanes = self.lanes.write().expect("lanes lock");
        if !lanes.contains_key(host) && lanes.len() >= MAX_HOSTS {
            self.count_unknown(1);
            return Err(Stopped::Unknown);
        }
        let lane = lanes.entry(host.to_string()).or_default().get_mut().expect("lane lock");
        self.check(lane, head, len, now)
    }

    fn check(&self, lane: &mut Lane, head: &[u8], len: usize, now: Instant) -> Result<(), Stopped> {
        lane.touched = Some(now);
        // The kind as the header claims it (anything shorter than that is the envelope check's).
        let Some(kind) = head.get(8..12).map(|b| u32::from_le_bytes(b.try_into().expect("4 bytes"))) else {
            return Ok(());
        };
        let l = &self.limits;
        let refuse = |lane: &mut Lane, why: &'static str| {
            *lane.refused.entry(why).or_default() += 1;
            Err(Stopped::Refused)
        };
        if len > l.max_len(kind) {
            return refuse(lane, "oversized");
        }
        if kind == Kind::Transition as u32 {
            if !lane.transitions.take(l.rate, l.rate.max(1.0), now) {
                return refuse(lane, "flood");
            }
        } else if !lane.control.take(l.control_rate, l.control_rate.max(1.0), now) {
            return refuse(lane, "control_flood");
        }
        Ok(())
    }

    /// What each host's lane refused since the last call, by reason (the inbox adds it to the
    /// host's counters).
    pub(crate) fn take_refused(&self) -> BTreeMap<String, BTreeMap<&'static str, u64>> {
        let lanes = self.lanes.read().expect("lanes lock");
        lanes
            .iter()
            .map(|(h, l)| (h.clone(), std::mem::take(&mut l.lock().expect("lane lock").refused)))
            .filter(|(_, r)| !r.is_empty())
            .collect()
    }

    /// Forgets the lanes of `hosts`, and those no message came to for `after`.
    pub(crate) fn forget(&self, hosts: &[String], after: Duration, now: Instant) {
        let mut lanes = self.lanes.write().expect("lanes lock");
        for h in hosts {
            lanes.remove(h);
        }
        lanes.retain(|_, l| {
            l.get_mut().expect("lane lock").touched.is_some_and(|t| now.saturating_duration_since(t) < after)
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn limits(rate: f64, control_rate: f64) -> Limits {
        Limits { rate, control_rate, depth: 16, max_transition: 4096 }
    }

    #[test]
    fn sizes_and_rates_are_held_per_host_and_kind() {
        let gate = Gate::new(limits(100.0, 10.0), None);
        let t = envelope::encode(Kind::Transition, 1, 0, &[0u8; 100]);
        let big = envelope::encode(Kind::Transition, 1, 0, &vec![0u8; 5000]);
        let status = envelope::encode(Kind::Status, 1, 0, bytemuck::bytes_of(&HostStatus::default()));
        let fat_status = envelope::encode(Kind::Status, 1, 0, &[0u8; 100]);
        let hello = envelope::encode(Kind::Hello, 1, 0, &vec![b' '; MAX_HELLO + 1]);
        assert_eq!(gate.pass("a", &big, big.len()), Err(Stopped::Refused));
        assert_eq!(gate.pass("a", &fat_status, fat_status.len()), Err(Stopped::Refused));
        assert_eq!(gate.pass("a", &hello, hello.len()), Err(Stopped::Refused));
        let passed = (0..500).filter(|_| gate.pass("a", &t, t.len()).is_ok()).count();
        assert!((100..=105).contains(&passed), "{passed}");
        let control = (0..100).filter(|_| gate.pass("a", &status, status.len()).is_ok()).count();
        assert!((10..=12).contains(&control), "{control}");
        // Another host has its own budget.
        assert!(gate.pass("b", &t, t.len()).is_ok() && gate.pass("b", &status, status.len()).is_ok());
        let refused = gate.take_refused();
        let r = &refused["a"];
        assert_eq!(r["oversized"], 3);
        assert_eq!(r["flood"], 500 - passed as u64);
        assert_eq!(r["control_flood"], 100 - control as u64);
        assert!(!refused.contains_key("b"));
        assert!(gate.take_refused().is_empty(), "counts are handed over once");
        // Short junk is the envelope check's business; it still costs the host a lane only.
        assert!(gate.pass("a", b"short", 5).is_ok());
    }

    #[test]
    fn unknown_names_get_no_lane() {
        let gate = Gate::new(limits(1e6, 1e6), Some(["a".to_string()].into()));
        let m = envelope::encode(Kind::Status, 1, 0, bytemuck::bytes_of(&HostStatus::default()));
        assert_eq!(gate.pass("z", &m, m.len()), Err(Stopped::Unknown));
        assert!(gate.pass("a", &m, m.len()).is_ok());
        assert_eq!(gate.unknown(), 1);
        let open = Gate::new(limits(1e6, 1e6), None);
        for i in 0..MAX_HOSTS + 3 {
            let _ = open.pass(&format!("h{i}"), &m, m.len());
        }
        assert_eq!(open.unknown(), 3);
        assert_eq!(open.lanes.read().unwrap().len(), MAX_HOSTS);
        open.forget(&["h1".into()], Duration::from_secs(60), Instant::now());
        assert_eq!(open.lanes.read().unwrap().len(), MAX_HOSTS - 1);
        open.forget(&[], Duration::ZERO, Instant::now());
        assert!(open.lanes.read().unwrap().is_empty());
    }

    #[test]
    fn the_limits_of_a_config_take_its_largest_transition() {
        let cfg = Config::preset(common::config::Preset::Cpu);
        let l = Limits::of(&cfg);
        let m = cfg.cloud.max_points as u32;
        assert_eq!(l.max_transition, wire::transition_len(&[m, m]) + size_of::<envelope::Header>());
        assert!(l.max_transition < crate::learner_host::max_upward_message(&cfg));
        // Two control messages per heartbeat of link_timeout_ms / 5, five times over.
        assert_eq!(l.control_rate, 5.0 * 2.0 * 1000.0 / (cfg.transport.link_timeout_ms / 5) as f64);
    }
}
