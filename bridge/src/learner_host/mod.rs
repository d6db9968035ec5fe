//! The learner host's bridge: remote transitions in (checked, rate-limited, queued per host),
//! into the replay server as one iceoryx2 actor end; weights and per-host acknowledgements out.
//!
//! Nothing here waits on a remote host: Zenoh's callback only checks a message (its size and rate
//! per host first, [`crate::gate`], then its CRC and signature, under no lock) and appends it to
//! that host's bounded queue (refusing and counting what does not fit), and the forwarding loop
//! hands queued transitions to the replay server round-robin over hosts with a short deadline,
//! so a flood from one host costs that host its own refusals and nobody else anything.

use common::error::IoAt;
use std::collections::{BTreeMap, HashMap, VecDeque};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, LockResult, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use common::config::Config;
use transport::Transport;
use transport::hosts::{BridgeHost, BridgeHosts, REMOTE_ID_BASE};
use transport::wire;

use crate::BridgeError;
use crate::envelope::{self, Hello, HostStatus, Kind};
pub use crate::gate::MAX_HOSTS;
use crate::gate::{Bucket, Gate, Limits};

/// New incarnations (bridge processes) taken from one host per second, in bursts of
/// [`INCARNATION_BURST`]: each resets the host's numbering and has its config checked and full
/// weights sent again, so a host that restarts (or claims to) in a loop is refused
/// (`incarnation_rate`) between them. A real restart takes seconds.
pub const INCARNATION_RATE: f64 = 0.1;
/// See [`INCARNATION_RATE`].
pub const INCARNATION_BURST: f64 = 4.0;

/// One remote host.
#[derive(Debug, Default)]
pub(crate) struct Remote {
    /// Its bridge's incarnation (sequence numbers restart with it).
    incarnation: u64,
    /// Next expected transition sequence number of that incarnation.
    next_seq: u64,
    /// Transitions of that incarnation disposed of (forwarded, refused or lost).
    done: u64,
    pub(crate) queue: VecDeque<Vec<u8>>,
    /// New incarnations taken ([`INCARNATION_RATE`]).
    incarnations: Bucket,
    /// When any message (admitted or refused) last came from it, or when it was restored: what
    /// [`expire_hosts`] measures from.
    touched: Option<Instant>,
    /// What its [`Hello`] said: None before one was heard, else `Ok` (compatible) or the reason
    /// it was refused (its transitions are then refused as `incompatible`, and it is sent the
    /// reason instead of acknowledgements).
    hello: Option<Result<(), String>>,
    /// The newest weights version it reported having.
    weights_version: u64,
    /// Next expected sequence numbers of that incarnation's status and hello messages.
    next_status_seq: u64,
    next_hello_seq: u64,
    stats: BridgeHost,
}

#[derive(Debug)]
pub(crate) struct HostBook {
    pub(crate) hosts: BTreeMap<String, Remote>,
    /// Every actor host's password (`transport.dictionary_file`): when set, only these hosts are
    /// admitted and each message must be signed by the host its key names.
    users: Option<BTreeMap<String, Vec<u8>>>,
    /// Messages refused because they were not signed by the host their key names.
    pub(crate) identity_refused: u64,
    /// Hosts forgotten by [`expire_hosts`].
    expired_hosts: u64,
    /// Messages whose envelope did not decode, under any key (see [`admit`]).
    undecodable: u64,
    /// This host's [`Hello`]: what every actor host's must match (None: any is accepted).
    ours: Option<Hello>,
    /// The largest n-step return magnitude eq. (1) can pay under this host's config
    /// ([`max_abs_return`]); a transition beyond it is refused (`return_bound`).
    max_return: f64,
}

impl HostBook {
    /// `host`'s password (what messages to and from it are signed with), when the run has them.
    pub(crate) fn password_of(&self, host: &str) -> Option<&[u8]> {
        self.users.as_ref().and_then(|u| u.get(host)).map(Vec::as_slice)
    }
    /// An inbox admitting only the hosts of `users` (name → password), their messages signed.
    pub(crate) fn with_users(users: BTreeMap<String, Vec<u8>>) -> HostBook {
        HostBook { users: Some(users), ..HostBook::default() }
    }
    /// This inbox, checking every actor host's [`Hello`] against `ours`.
    pub(crate) fn checking(self, ours: Hello) -> HostBook {
        HostBook { ours: Some(ours), ..self }
    }
    /// This inbox, refusing transitions whose n-step return or discount `cfg` cannot produce.
    pub(crate) fn bounding(self, cfg: &Config) -> HostBook {
        HostBook { max_return: max_abs_return(cfg), ..self }
    }
}

impl Default for HostBook {
    fn default() -> Self {
        HostBook {
            hosts: BTreeMap::new(),
            users: None,
            identity_refused: 0,
            expired_hosts: 0,
            undecodable: 0,
            ours: None,
            max_return: f64::INFINITY,
        }
    }
}

/// The largest magnitude of an n-step return (`rainbow.n_step`, `rainbow.gamma`) under `cfg`: a
/// scan adds at most one point per ray (`sensor.width · sensor.height`), each paid at most the
/// larger reward weight of eq. (1), and a collision pays `env.collision_reward`; so one step pays
/// at most `max(|w_T|, |w_B|) · rays + |collision_reward|` in magnitude, and n steps that times
/// `1 + γ + … + γ^(n−1)`. (A remote host's actors run the same config: its hello is checked.)
pub fn max_abs_return(cfg: &Config) -> f64 {
    let r = &cfg.reward;
    let rays = cfg.sensor.width as f64 * cfg.sensor.height as f64;
    let step =
        (r.target_weight.abs().max(r.background_weight.abs()) as f64) * rays + cfg.env.collision_reward.abs() as f64;
    let g = cfg.rainbow.gamma;
    let sum: f64 = (0..cfg.rainbow.n_step).map(|k| g.powi(k as i32)).sum();
    step * sum.max(1.0)
}

/// How far in the future (µs) a recorded incarnation must lie to be a random one of an older
/// build rather than a time-ordered one: a day.
const LEGACY_INCARNATION_US: u64 = 86_400_000_000;

/// The largest message an actor host legitimately sends the learner host, in bytes, with room
/// to spare: an envelope around a transition of two full clouds (`cloud.max_points` each), or a
/// hello or status (a few kilobytes), and never under 1 MiB.
pub fn max_upward_message(cfg: &Config) -> usize {
    let m = cfg.cloud.max_points as u32;
    let transition = wire::transition_len(&[m, m]) + std::mem::size_of::<envelope::Header>();
    (2 * transition).max(1 << 20)
}

fn refuse(r: &mut Remote, reason: &str) {
    *r.stats.refused.entry(reason.to_string()).or_default() += 1;
}

/// Where messages from actor hosts come in: the per-host [`Gate`] (size and rate, before anything
/// that costs in proportion to a message, and under no lock another host takes), then the
/// envelope's CRC and signature (under no lock), then the [`HostBook`] (what a message may change,
/// under one lock held for a few field updates).
pub(crate) struct Door {
    gate: Gate,
    /// The inbox's passwords, read without its lock.
    users: Option<Arc<BTreeMap<String, Vec<u8>>>>,
    inbox: Mutex<HostBook>,
}

impl Door {
    /// The door of `inbox`, holding each host to `limits`.
    pub(crate) fn new(inbox: HostBook, limits: Limits) -> Door {
        let users = inbox.users.clone().map(Arc::new);
        let gate = Gate::new(limits, inbox.users.as_ref().map(|u| u.keys().cloned().collect()));
        Door { gate, users, inbox: Mutex::new(inbox) }
    }
    /// The inbox.
    pub(crate) fn lock(&self) -> LockResult<MutexGuard<'_, HostBook>> {
        self.inbox.lock()
    }
    /// Adds what the gate refused since the last call to the hosts' counters (a host only the
    /// gate has seen gets a row, its first sighting now).
    pub(crate) fn settle(&self) {
        let refused = self.gate.take_refused();
        if refused.is_empty() {
            return;
        }
        let mut g = self.lock().expect("inbox lock");
        for (host, counts) in refused {
            if !g.hosts.contains_key(&host) && g.hosts.len() >= MAX_HOSTS {
                continue;
            }
            let r = g.hosts.entry(host.clone()).or_default();
            r.stats.host = host;
            r.touched.get_or_insert_with(Instant::now);
            for (why, n) in counts {
                *r.stats.refused.entry(why.to_string()).or_default() += n;
            }
        }
    }
    /// What the hosts file says now ([`hosts_file`]), with the gate's refusals settled.
    pub(crate) fn hosts_file(&self) -> BridgeHosts {
        self.settle();
        hosts_file(&self.lock().expect("inbox lock"), self.gate.unknown())
    }
}

/// Checks one message from `host` and queues it; runs on Zenoh's callback thread, never blocks.
///
/// The [`Gate`] comes first: a message over its kind's size, or beyond its host's rate, is
/// refused and counted there, unread; so is one under a name no host has. With authentication,
/// nothing about a host changes (not even its last-seen time) unless the
/// message is signed with that host's password: a message signed by another is refused and
/// counted (`identity` per host, and in [`BridgeHosts::identity_refused`]). A message whose
/// envelope does not decode (bad CRC, length
/// or wire version) cannot be held to anyone — its signature cannot even be checked — so it
/// changes no host's state either: it neither creates a host nor counts as received nor keeps
/// one from expiring; it is counted apart, by reason, under the key it came on
/// (`undecodable` per host, and in [`BridgeHosts::undecodable`]).
pub(crate) fn admit(door: &Door, host: &str, msg: &[u8]) {
    if door.gate.pass(host, msg, msg.len()).is_ok() {
        admit_passed(door, host, msg);
    }
}

/// [`admit`] of a Zenoh payload: the gate sees its length and first bytes before it is copied
/// out of Zenoh's buffers (a large message arrives in fragments, and would be copied whole).
pub(crate) fn admit_payload(door: &Door, host: &str, payload: &zenoh::bytes::ZBytes) {
    let first = payload.slices().next().unwrap_or_default();
    if first.len() < 12 {
        // Too short a first fragment to read the kind from: copied once, then as any message.
        return admit(door, host, &payload.to_bytes());
    }
    if door.gate.pass(host, first, payload.len()).is_ok() {
        admit_passed(door, host, &payload.to_bytes());
    }
}

/// [`admit`] after the gate.
fn admit_passed(door: &Door, host: &str, msg: &[u8]) {
    let decoded = envelope::decode(msg);
    let signed = match (&door.users, &decoded) {
        (Some(users), Ok(e)) => e.signed_by(host, &users[host]),
        _ => true,
    };
    let depth = door.gate.limits().depth;
    let mut inbox = door.inbox.lock().expect("inbox lock");
    let inbox = &mut *inbox;
    let (ours, max_return) = (inbox.ours.as_ref(), inbox.max_return);
    let e = match decoded {
        Ok(e) => e,
        Err(err) => {
            inbox.undecodable += 1;
            if let Some(r) = inbox.hosts.get_mut(host) {
                *r.stats.undecodable.entry(err.reason().to_string()).or_default() += 1;
            }
            tracing::debug!(host = crate::shown(host, 80), "undecodable: {err}");
            return;
        }
    };
    if !signed {
        tracing::debug!(host = crate::shown(host, 80), "refused: not signed by the host its key names");
        inbox.identity_refused += 1;
        let r = inbox.hosts.entry(host.to_string()).or_default();
        r.stats.host = host.to_string();
        r.stats.received += 1;
        r.touched.get_or_insert_with(Instant::now);
        return refuse(r, "identity");
    }
    if !inbox.hosts.contains_key(host) && inbox.hosts.len() >= MAX_HOSTS {
        door.gate.count_unknown(1);
        return;
    }
    let r = inbox.hosts.entry(host.to_string()).or_default();
    r.stats.host = host.to_string();
    r.stats.received += 1;
    r.touched = Some(Instant::now());
    r.stats.last_seen_unix_ms = crate::now_ms();
    let admitted = r.take_incarnation(e.incarnation).and_then(|()| r.take_seq(e.kind, e.seq)).and_then(|()| {
        match e.kind {
            Kind::Status => r.admit_status(e.payload),
            Kind::Hello => r.admit_hello(e.payload, ours, host),
            Kind::Transition => r.admit_transition(&e, ours.is_some(), max_return, depth),
            // Only the learner host sends these.
            Kind::Weights | Kind::Acks | Kind::Refused => Err("malformed"),
        }
    });
    if let Err(why) = admitted {
        refuse(r, why);
    }
}

/// What a signed message from a host may change of its [`Remote`], one kind at a time; each
/// `Err` is the reason it was refused (counted by [`refuse`]).
impl Remote {
    /// Takes the message's bridge incarnation. Incarnations only grow (`crate::next_incarnation`):
    /// an older one is a message of a process that is gone (a captured one, replayed), refused
    /// before it can reset anything. One recorded far in the future is a random incarnation of an
    /// older build: any newer message replaces it. A new one (a new bridge process on that host)
    /// starts its numbering again and has its config checked again (its hello, not its
    /// predecessor's, decides); at most so often.
    fn take_incarnation(&mut self, incarnation: u64) -> Result<(), &'static str> {
        let legacy = self.incarnation > crate::now_us().saturating_add(LEGACY_INCARNATION_US);
        if incarnation < self.incarnation && !legacy {
            return Err("stale_incarnation");
        }
        if incarnation != self.incarnation {
            if !self.incarnations.take(INCARNATION_RATE, INCARNATION_BURST, Instant::now()) {
                return Err("incarnation_rate");
            }
            self.incarnation = incarnation;
            self.next_seq = 0;
            self.done = 0;
            self.hello = None;
            self.weights_version = 0;
            self.next_status_seq = 0;
            self.next_hello_seq = 0;
        }
        Ok(())
    }

    /// Every kind is numbered: none is taken twice, nor after a later one (transitions are
    /// numbered in [`Remote::admit_transition`], which credits the gaps).
    fn take_seq(&mut self, kind: Kind, seq: u64) -> Result<(), &'static str> {
        let next = match kind {
            Kind::Status => &mut self.next_status_seq,
            Kind::Hello => &mut self.next_hello_seq,
            _ => return Ok(()),
        };
        if seq < *next || seq == u64::MAX {
            return Err("out_of_order");
        }
        *next = seq + 1;
        Ok(())
    }

    /// A status: what the host dropped and the newest weights it has.
    fn admit_status(&mut self, payload: &[u8]) -> Result<(), &'static str> {
        if payload.len() != std::mem::size_of::<HostStatus>() {
            return Err("malformed");
        }
        let s: HostStatus = bytemuck::pod_read_unaligned(payload);
        self.stats.dropped_at_host = s.dropped;
        self.weights_version = s.weights_version;
        Ok(())
    }

    /// A hello: its config checked against `ours` (logged once when it turns incompatible).
    fn admit_hello(&mut self, payload: &[u8], ours: Option<&Hello>, host: &str) -> Result<(), &'static str> {
        let theirs = Hello::decode(payload).ok_or("malformed")?;
        let verdict = match ours.and_then(|o| o.refusal(&theirs, host)) {
            Some(why) => Err(why),
            None => Ok(()),
        };
        if let Err(why) = &verdict
            && self.hello.as_ref().is_none_or(|h| h.is_ok())
        {
            tracing::error!("{why}: its transitions are refused");
        }
        self.hello = Some(verdict);
        Ok(())
    }

    /// A transition: queued for the local replay server when its host's config was checked
    /// (`checks_config`: a hello is needed), its number is new, its return and discount are in
    /// bounds and the host's queue (`depth`) has room.
    fn admit_transition(
        &mut self,
        e: &envelope::Envelope<'_>,
        checks_config: bool,
        max_return: f64,
        depth: usize,
    ) -> Result<(), &'static str> {
        // (An inbox that checks no config needs no hello.)
        if matches!(self.hello, Some(Err(_))) || (checks_config && self.hello.is_none()) {
            // Refused until its config is checked: incompatible, or no hello of this
            // incarnation yet (a real sender waits for the check; only a crafted one, or a
            // learner-host bridge restarted before it recorded the check, sees this). Its
            // number is seen (so nothing counts as lost later) and it is credited.
            if e.seq >= self.next_seq && e.seq < u64::MAX {
                self.stats.lost = self.stats.lost.saturating_add(e.seq - self.next_seq);
                self.done = self.done.saturating_add(e.seq - self.next_seq + 1);
                self.next_seq = e.seq + 1;
            }
            return Err(if self.hello.is_some() { "incompatible" } else { "no_hello" });
        }
        if e.seq < self.next_seq {
            return Err("out_of_order");
        }
        if e.seq == u64::MAX {
            // No successor number: a crafted message (a real sender never gets there).
            return Err("malformed");
        }
        let lost = e.seq - self.next_seq;
        self.stats.lost = self.stats.lost.saturating_add(lost);
        self.done = self.done.saturating_add(lost + 1);
        self.next_seq = e.seq + 1;
        match wire::decode_transition(e.payload) {
            Ok((h, _)) => {
                let (ret, discount) = (h.n_step_return as f64, h.discount as f64);
                if !ret.is_finite() || ret.abs() > max_return * (1.0 + 1e-6) {
                    return Err("return_bound");
                }
                if !(0.0..=1.0).contains(&discount) {
                    return Err("malformed");
                }
            }
            Err(wire::WireError::Version { .. }) => return Err("wire_version"),
            Err(_) => return Err("malformed"),
        }
        if self.queue.len() >= depth {
            return Err("overflow");
        }
        self.done -= 1; // counted when forwarded
        self.queue.push_back(e.payload.to_vec());
        Ok(())
    }
}

/// The learner host's bridge.
pub struct LearnerHost<T: Transport> {
    cfg: Config,
    transport: T,
    hosts_file: PathBuf,
}

impl<T: Transport> LearnerHost<T> {
    /// A bridge feeding `transport`'s replay server; per-host counters go to `hosts_file`.
    pub fn new(cfg: &Config, transport: T, hosts_file: PathBuf) -> Self {
        LearnerHost { cfg: cfg.clone(), transport, hosts_file }
    }

    /// Runs until `stop` is set. `ready` is called once the Zenoh session listens and the local
    /// end exists.
    pub fn run(&self, stop: &AtomicBool, ready: impl FnOnce()) -> Result<(), BridgeError> {
        let mut s = Relay::open(self)?;
        ready();
        tracing::info!(listen = ?self.cfg.transport.listen, "learner-host bridge listening");
        let mut last_write = Instant::now();
        while !stop.load(Ordering::Relaxed) {
            let busy = s.forward_transitions()?;
            s.forward_weights()?;
            s.forward_acks()?;
            if last_write.elapsed() >= Duration::from_secs(1) {
                s.expire(Duration::from_secs(self.cfg.transport.host_expiry_s));
                self.write_hosts(&s.inbox)?;
                last_write = Instant::now();
            }
            if !busy {
                std::thread::sleep(Duration::from_micros(500));
            }
        }
        // What is still queued is not forwarded by this process: refused (`stopped`) and given
        // as credit, so the numbering a successor continues from is exact.
        for r in s.inbox.lock().expect("inbox lock").hosts.values_mut() {
            let n = r.queue.len() as u64;
            if n > 0 {
                r.queue.clear();
                r.done += n;
                *r.stats.refused.entry("stopped".into()).or_default() += n;
            }
        }
        self.write_hosts(&s.inbox)?;
        Ok(())
    }

    fn write_hosts(&self, door: &Door) -> Result<(), BridgeError> {
        let file = door.hosts_file();
        let json = serde_json::to_vec_pretty(&file).expect("serializes");
        if let Some(dir) = self.hosts_file.parent() {
            std::fs::create_dir_all(dir).at(dir)?;
        }
        common::run::write_atomic(&self.hosts_file, &json).map_err(common::error::at(&self.hosts_file))
    }
}

/// What the hosts file says of `inbox` (and `unknown_hosts` messages under names no host has):
/// every host's counters, and the numbering and credit a restarted bridge continues from.
fn hosts_file(inbox: &HostBook, unknown_hosts: u64) -> BridgeHosts {
    let hosts = inbox
        .hosts
        .values()
        .map(|r| {
            let mut h = r.stats.clone();
            h.actor_ids.sort_unstable();
            h.actor_ids.dedup();
            let queued = r.queue.len() as u64;
            (h.incarnation, h.next_seq, h.done, h.queued) = (r.incarnation, r.next_seq, r.done + queued, queued);
            h.hello_ok = matches!(r.hello, Some(Ok(())));
            h
        })
        .collect();
    BridgeHosts {
        written_unix_ms: crate::now_ms(),
        hosts,
        unknown_hosts,
        identity_refused: inbox.identity_refused,
        undecodable: inbox.undecodable,
        expired_hosts: inbox.expired_hosts,
    }
}

/// Forgets the hosts of `inbox` that sent nothing for `after` before `now` (and have nothing
/// queued), with their actor ids in `ids`; their names.
fn expire_hosts(inbox: &mut HostBook, ids: &mut IdMap, after: Duration, now: Instant) -> Vec<String> {
    let gone: Vec<String> = inbox
        .hosts
        .iter()
        .filter(|(_, r)| r.queue.is_empty() && r.touched.is_none_or(|t| now.saturating_duration_since(t) >= after))
        .map(|(h, _)| h.clone())
        .collect();
    for h in &gone {
        inbox.hosts.remove(h);
        ids.forget(h);
        inbox.expired_hosts += 1;
        tracing::info!(host = crate::shown(h, 80), "actor host expired: no message for {after:?}");
    }
    gone
}

/// Remote actors' ids in this replay server: `(host, id on that host)` → id from
/// [`REMOTE_ID_BASE`] up, at most `transport.max_actors_per_host` per host. It survives bridge
/// restarts (read back from the previous bridge's hosts file).
#[derive(Debug)]
struct IdMap {
    ids: HashMap<(String, u32), u32>,
    next_id: u32,
    per_host: HashMap<String, usize>,
    /// `transport.max_actors_per_host`.
    cap: usize,
}

impl IdMap {
    /// The map the previous bridge wrote to `hosts_file` (empty when there is none), and its
    /// per-host counters, numbering and credit into `inbox`.
    fn restore(hosts_file: &std::path::Path, door: &Door, cap: usize) -> IdMap {
        let mut m = IdMap { ids: HashMap::new(), next_id: REMOTE_ID_BASE, per_host: HashMap::new(), cap };
        if let Some(prev) = BridgeHosts::read(hosts_file) {
            door.gate.count_unknown(prev.unknown_hosts);
            let mut g = door.lock().expect("inbox lock");
            (g.identity_refused, g.expired_hosts, g.undecodable) =
                (prev.identity_refused, prev.expired_hosts, prev.undecodable);
            for h in prev.hosts {
                for &(local, global) in &h.actor_ids {
                    m.ids.insert((h.host.clone(), local), global);
                    *m.per_host.entry(h.host.clone()).or_default() += 1;
                    m.next_id = m.next_id.max(global.saturating_add(1));
                }
                let r = g.hosts.entry(h.host.clone()).or_default();
                (r.incarnation, r.next_seq, r.done) = (h.incarnation, h.next_seq, h.done);
                if h.hello_ok {
                    r.hello = Some(Ok(()));
                }
                r.touched = Some(Instant::now());
                r.stats = h;
                // What the previous bridge had queued died with it (credited in `done` already).
                r.stats.lost = r.stats.lost.saturating_add(r.stats.queued);
                r.stats.queued = 0;
            }
        }
        m
    }

    /// The id of `host`'s actor `local` here, and whether it is new; None when the host has
    /// `cap` actors already (or the id range is used up).
    fn global(&mut self, host: &str, local: u32) -> Option<(u32, bool)> {
        let key = (host.to_string(), local);
        if let Some(&g) = self.ids.get(&key) {
            return Some((g, false));
        }
        if *self.per_host.get(host).unwrap_or(&0) >= self.cap || self.next_id == u32::MAX {
            return None;
        }
        *self.per_host.entry(host.to_string()).or_default() += 1;
        let g = self.next_id;
        self.ids.insert(key, g);
        self.next_id += 1;
        Some((g, true))
    }

    /// Drops `host`'s ids (an expired host that comes back gets new ones).
    fn forget(&mut self, host: &str) {
        self.ids.retain(|(h, _), _| h != host);
        self.per_host.remove(host);
    }

    /// `host`'s actors: id here → id on that host.
    fn back(&self, host: &str) -> HashMap<u32, u32> {
        self.ids.iter().filter(|((h, _), _)| h == host).map(|((_, l), g)| (*g, *l)).collect()
    }
}

mod relay;
#[cfg(test)]
mod tests;

use relay::Relay;
