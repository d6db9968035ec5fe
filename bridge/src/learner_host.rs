//! The learner host's bridge: remote transitions in (checked, rate-limited, queued per host),
//! into the replay server as one iceoryx2 actor end; weights and per-host acknowledgements out.
//!
//! Nothing here waits on a remote host: Zenoh's callback only checks a message (its size and rate
//! per host first, [`crate::gate`], then its CRC and signature, under no lock) and appends it to
//! that host's bounded queue (refusing and counting what does not fit), and the forwarding loop
//! hands queued transitions to the replay server round-robin over hosts with a short deadline,
//! so a flood from one host costs that host its own refusals and nobody else anything.

use std::collections::{BTreeMap, HashMap, VecDeque};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, LockResult, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use common::config::Config;
use transport::hosts::{BridgeHost, BridgeHosts, REMOTE_ID_BASE};
use transport::wire;
use transport::{ActorEnd, Transport, TransportError};
use zenoh::Wait;

use crate::envelope::{self, Hello, HostAck, HostStatus, Kind};
pub use crate::gate::MAX_HOSTS;
use crate::gate::{Bucket, Gate, Limits};
use crate::{BridgeError, Keys, zerr};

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
pub(crate) struct Inbox {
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

impl Inbox {
    /// `host`'s password (what messages to and from it are signed with), when the run has them.
    pub(crate) fn password_of(&self, host: &str) -> Option<&[u8]> {
        self.users.as_ref().and_then(|u| u.get(host)).map(Vec::as_slice)
    }
    /// An inbox admitting only the hosts of `users` (name → password), their messages signed.
    pub(crate) fn with_users(users: BTreeMap<String, Vec<u8>>) -> Inbox {
        Inbox { users: Some(users), ..Inbox::default() }
    }
    /// This inbox, checking every actor host's [`Hello`] against `ours`.
    pub(crate) fn checking(self, ours: Hello) -> Inbox {
        Inbox { ours: Some(ours), ..self }
    }
    /// This inbox, refusing transitions whose n-step return or discount `cfg` cannot produce.
    pub(crate) fn bounding(self, cfg: &Config) -> Inbox {
        Inbox { max_return: max_abs_return(cfg), ..self }
    }
}

impl Default for Inbox {
    fn default() -> Self {
        Inbox {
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
/// envelope's CRC and signature (under no lock), then the [`Inbox`] (what a message may change,
/// under one lock held for a few field updates).
pub(crate) struct Door {
    gate: Gate,
    /// The inbox's passwords, read without its lock.
    users: Option<Arc<BTreeMap<String, Vec<u8>>>>,
    inbox: Mutex<Inbox>,
}

impl Door {
    /// The door of `inbox`, holding each host to `limits`.
    pub(crate) fn new(inbox: Inbox, limits: Limits) -> Door {
        let users = inbox.users.clone().map(Arc::new);
        let gate = Gate::new(limits, inbox.users.as_ref().map(|u| u.keys().cloned().collect()));
        Door { gate, users, inbox: Mutex::new(inbox) }
    }
    /// The inbox.
    pub(crate) fn lock(&self) -> LockResult<MutexGuard<'_, Inbox>> {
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
    let passed = if first.len() >= 12 {
        door.gate.pass(host, first, payload.len())
    } else {
        let whole = payload.to_bytes();
        door.gate.pass(host, &whole, whole.len())
    };
    if passed.is_ok() {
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
    // Incarnations only grow (`crate::next_incarnation`): an older one is a message of a process
    // that is gone (a captured one, replayed), refused before it can reset anything. One recorded
    // far in the future is a random incarnation of an older build: any newer message replaces it.
    let legacy = r.incarnation > crate::now_us().saturating_add(LEGACY_INCARNATION_US);
    if e.incarnation < r.incarnation && !legacy {
        return refuse(r, "stale_incarnation");
    }
    if e.incarnation != r.incarnation {
        // A new bridge process on that host: its numbering starts again, and its config is
        // checked again (its hello, not its predecessor's, decides); at most so often.
        if !r.incarnations.take(INCARNATION_RATE, INCARNATION_BURST, Instant::now()) {
            return refuse(r, "incarnation_rate");
        }
        r.incarnation = e.incarnation;
        r.next_seq = 0;
        r.done = 0;
        r.hello = None;
        r.weights_version = 0;
        r.next_status_seq = 0;
        r.next_hello_seq = 0;
    }
    // Every kind is numbered: none is taken twice, nor after a later one.
    let next = match e.kind {
        Kind::Status => Some(&mut r.next_status_seq),
        Kind::Hello => Some(&mut r.next_hello_seq),
        _ => None,
    };
    if let Some(next) = next {
        if e.seq < *next || e.seq == u64::MAX {
            return refuse(r, "out_of_order");
        }
        *next = e.seq + 1;
    }
    match e.kind {
        Kind::Status => {
            if e.payload.len() == std::mem::size_of::<HostStatus>() {
                let s: HostStatus = bytemuck::pod_read_unaligned(e.payload);
                r.stats.dropped_at_host = s.dropped;
                r.weights_version = s.weights_version;
            } else {
                refuse(r, "malformed");
            }
        }
        Kind::Hello => match Hello::decode(e.payload) {
            None => refuse(r, "malformed"),
            Some(theirs) => {
                let verdict = match ours.and_then(|o| o.refusal(&theirs, host)) {
                    Some(why) => Err(why),
                    None => Ok(()),
                };
                if let Err(why) = &verdict
                    && r.hello.as_ref().is_none_or(|h| h.is_ok())
                {
                    tracing::error!("{why}: its transitions are refused");
                }
                r.hello = Some(verdict);
            }
        },
        Kind::Transition => {
            // (An inbox that checks no config, `ours` None, needs no hello.)
            if matches!(r.hello, Some(Err(_))) || (ours.is_some() && r.hello.is_none()) {
                // Refused until its config is checked: incompatible, or no hello of this
                // incarnation yet (a real sender waits for the check; only a crafted one, or a
                // learner-host bridge restarted before it recorded the check, sees this). Its
                // number is seen (so nothing counts as lost later) and it is credited.
                if e.seq >= r.next_seq && e.seq < u64::MAX {
                    r.stats.lost = r.stats.lost.saturating_add(e.seq - r.next_seq);
                    r.done = r.done.saturating_add(e.seq - r.next_seq + 1);
                    r.next_seq = e.seq + 1;
                }
                return refuse(r, if r.hello.is_some() { "incompatible" } else { "no_hello" });
            }
            if e.seq < r.next_seq {
                refuse(r, "out_of_order");
                return;
            }
            if e.seq == u64::MAX {
                // No successor number: a crafted message (a real sender never gets there).
                return refuse(r, "malformed");
            }
            let lost = e.seq - r.next_seq;
            r.stats.lost = r.stats.lost.saturating_add(lost);
            r.done = r.done.saturating_add(lost + 1);
            r.next_seq = e.seq + 1;
            match wire::decode_transition(e.payload) {
                Ok((h, _)) => {
                    let (ret, discount) = (h.n_step_return as f64, h.discount as f64);
                    if !ret.is_finite() || ret.abs() > max_return * (1.0 + 1e-6) {
                        return refuse(r, "return_bound");
                    }
                    if !(0.0..=1.0).contains(&discount) {
                        return refuse(r, "malformed");
                    }
                }
                Err(wire::WireError::Version { .. }) => return refuse(r, "wire_version"),
                Err(_) => return refuse(r, "malformed"),
            }
            if r.queue.len() >= depth {
                return refuse(r, "overflow");
            }
            r.done -= 1; // counted when forwarded
            r.queue.push_back(e.payload.to_vec());
        }
        // Only the learner host sends these.
        Kind::Weights | Kind::Acks | Kind::Refused => refuse(r, "malformed"),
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
        let mut s = Serving::open(self)?;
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
            std::fs::create_dir_all(dir).map_err(|source| BridgeError::Io { path: dir.to_path_buf(), source })?;
        }
        common::run::write_atomic(&self.hosts_file, &json)
            .map_err(|source| BridgeError::Io { path: self.hosts_file.clone(), source })
    }
}

/// What the hosts file says of `inbox` (and `unknown_hosts` messages under names no host has):
/// every host's counters, and the numbering and credit a restarted bridge continues from.
fn hosts_file(inbox: &Inbox, unknown_hosts: u64) -> BridgeHosts {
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
fn expire_hosts(inbox: &mut Inbox, ids: &mut IdMap, after: Duration, now: Instant) -> Vec<String> {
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

/// The weights sender of one actor host: a thread that publishes on the host's own key with
/// `Block` congestion control (Zenoh delivers a large, fragmented weights message whole), so a
/// slow or stopped host holds up only its own thread. It sends the newest message it was handed
/// (versions handed while it was sending are skipped for the newest), and the newest again when
/// asked to ([`HostWeights::resend`]); it ends when dropped, after the send under way.
struct HostWeights {
    slot: Arc<(Mutex<WeightsSlot>, Condvar)>,
}

#[derive(Default)]
struct WeightsSlot {
    /// The newest version handed and its message.
    newest: Option<(u64, Arc<Vec<u8>>)>,
    /// The version last sent, and when its send returned.
    sent: Option<(u64, Instant)>,
    resend: bool,
    stop: bool,
}

impl HostWeights {
    /// Starts `host`'s sender, publishing on `key`; it wraps each weights payload in an envelope
    /// from incarnation `me`, signed with the host's own password when the run has one.
    fn start(
        session: &zenoh::Session,
        key: String,
        host: &str,
        me: u64,
        password: Option<Vec<u8>>,
    ) -> Result<HostWeights, BridgeError> {
        let publisher = session
            .declare_publisher(key)
            .congestion_control(zenoh::qos::CongestionControl::Block)
            .wait()
            .map_err(zerr(format!("declare the weights publisher of {host}")))?;
        let slot: Arc<(Mutex<WeightsSlot>, Condvar)> = Arc::default();
        let s = slot.clone();
        let name = host.to_string();
        let down = envelope::downward(host);
        std::thread::Builder::new()
            .name(format!("weights-{host}"))
            .spawn(move || {
                loop {
                    let (version, message) = {
                        let (lock, cv) = &*s;
                        let mut g = lock.lock().expect("weights slot");
                        loop {
                            if g.stop {
                                return;
                            }
                            let sent = g.sent.map_or(0, |(v, _)| v);
                            if let Some((v, m)) = g.newest.clone()
                                && (v > sent || g.resend)
                            {
                                g.resend = false;
                                break (v, m);
                            }
                            g = cv.wait(g).expect("weights slot");
                        }
                    };
                    let signer = password.as_deref().map(|k| (down.as_str(), k));
                    let message = envelope::encode_signed(Kind::Weights, me, version, &message, signer);
                    if let Err(e) = publisher.put(message).wait() {
                        tracing::warn!(host = %name, "sending weights v{version}: {e}");
                    }
                    s.0.lock().expect("weights slot").sent = Some((version, Instant::now()));
                }
            })
            .expect("spawn a weights sender thread");
        Ok(HostWeights { slot })
    }
    /// The newest version handed to it (0: none).
    fn handed(&self) -> u64 {
        self.slot.0.lock().expect("weights slot").newest.as_ref().map_or(0, |(v, _)| *v)
    }
    /// The version it last sent and when that send returned.
    fn sent(&self) -> Option<(u64, Instant)> {
        self.slot.0.lock().expect("weights slot").sent
    }
    fn hand(&self, version: u64, message: Arc<Vec<u8>>) {
        self.slot.0.lock().expect("weights slot").newest = Some((version, message));
        self.slot.1.notify_one();
    }
    fn resend(&self) {
        self.slot.0.lock().expect("weights slot").resend = true;
        self.slot.1.notify_one();
    }
}

impl Drop for HostWeights {
    fn drop(&mut self) {
        self.slot.0.lock().expect("weights slot").stop = true;
        self.slot.1.notify_one();
    }
}

/// The learner host's bridge while it serves: the Zenoh session with its subscriber and
/// publishers, the replay server's actor end, the id map and what went out last.
struct Serving<T: Transport> {
    session: zenoh::Session,
    keys: Keys,
    inbox: Arc<Door>,
    _sub: zenoh::pubsub::Subscriber<()>,
    /// Each accepted host's weights sender.
    senders: HashMap<String, HostWeights>,
    ack_pubs: HashMap<String, zenoh::pubsub::Publisher<'static>>,
    end: T::Actor,
    /// This bridge's incarnation (the envelopes' sender).
    me: u64,
    ids: IdMap,
    heartbeat: Duration,
    last_beat: Instant,
    weights_version: u64,
    /// The newest weights message of the replay server (each host's sender wraps and signs it).
    weights_message: Option<Arc<Vec<u8>>>,
    /// When the hosts' senders were last looked over.
    last_check: Instant,
    /// How long after a send a host still reporting an older version gets it again.
    republish_after: Duration,
    /// Weights publishes repeated for hosts that had missed them.
    pub(crate) republished: u64,
    acks_seq: u64,
    acks_table: Vec<wire::Ack>,
    acks_dirty: bool,
}

impl<T: Transport> Serving<T> {
    /// Opens the Zenoh session (listening), subscribes to every host's transitions and status
    /// (checked and queued per host by [`admit`]), declares the weights publisher and makes the
    /// replay server's actor end.
    fn open(bridge: &LearnerHost<T>) -> Result<Self, BridgeError> {
        let t = &bridge.cfg.transport;
        let keys = Keys::new(t);
        let host = common::run::host_name(t);
        let secrets = t.secrets(&host)?;
        let mut zc = crate::zenoh_config(t, &secrets, &host)?;
        // Nothing an actor host may send is larger than this: Zenoh drops a bigger message while
        // reassembling it, before it is copied for us (its default is 1 GiB).
        let bound = max_upward_message(&bridge.cfg);
        zc.insert_json5("transport/link/rx/max_message_size", &bound.to_string())
            .map_err(crate::zerr("config transport/link/rx/max_message_size"))?;
        let session = zenoh::open(zc).wait().map_err(crate::zerr("open session"))?;
        let inbox = Arc::new(Door::new(
            if t.dictionary_file.is_empty() {
                Inbox::default()
            } else {
                Inbox::with_users(secrets.users.iter().map(|(u, p)| (u.clone(), p.clone().into_bytes())).collect())
            }
            .checking(Hello::of(&bridge.cfg))
            .bounding(&bridge.cfg),
            Limits::of(&bridge.cfg),
        ));
        let ids = IdMap::restore(&bridge.hosts_file, &inbox, t.max_actors_per_host);
        let (cb_inbox, cb_keys) = (inbox.clone(), keys.clone());
        let sub = session
            .declare_subscriber(keys.up_all())
            .callback(move |s: zenoh::sample::Sample| {
                let key = s.key_expr().as_str();
                match cb_keys.host_of(key) {
                    Some(host) => admit_payload(&cb_inbox, host, s.payload()),
                    None => cb_inbox.gate.count_unknown(1),
                }
            })
            .wait()
            .map_err(zerr("declare subscriber"))?;
        let end = bridge.transport.actor_end()?;
        let heartbeat = Duration::from_millis((t.link_timeout_ms / 5).max(10));
        Ok(Serving {
            session,
            keys,
            inbox,
            _sub: sub,
            senders: HashMap::new(),
            ack_pubs: HashMap::new(),
            end,
            me: crate::incarnation(),
            ids,
            heartbeat,
            last_beat: Instant::now() - heartbeat,
            weights_version: 0,
            weights_message: None,
            last_check: Instant::now(),
            republish_after: Duration::from_millis(t.link_timeout_ms),
            republished: 0,
            acks_seq: 0,
            acks_table: Vec::new(),
            acks_dirty: false,
        })
    }

    /// Hands queued transitions to the replay server, round-robin over hosts, a few each, with
    /// their actor ids mapped; what the server does not take stays queued in order. Whether
    /// any was forwarded.
    fn forward_transitions(&mut self) -> Result<bool, BridgeError> {
        let deadline = Duration::from_millis(50);
        let mut busy = false;
        let work: Vec<(String, Vec<Vec<u8>>)> = {
            let mut g = self.inbox.lock().expect("inbox lock");
            g.hosts
                .iter_mut()
                .filter(|(_, r)| !r.queue.is_empty())
                .map(|(h, r)| (h.clone(), r.queue.drain(..r.queue.len().min(32)).collect()))
                .collect()
        };
        for (host, msgs) in work {
            let mut msgs = VecDeque::from(msgs);
            let (mut sent, mut too_large, mut too_many) = (0u64, 0u64, 0u64);
            let mut new_ids = Vec::new();
            while let Some(mut m) = msgs.pop_front() {
                let local = u32::from_le_bytes(m[8..12].try_into().expect("4 bytes"));
                let Some((global, new)) = self.ids.global(&host, local) else {
                    too_many += 1;
                    continue;
                };
                if new {
                    new_ids.push((local, global));
                }
                m[8..12].copy_from_slice(&global.to_le_bytes());
                match self.end.send_transition(m.len(), &mut |b| b.copy_from_slice(&m), deadline) {
                    Ok(()) => sent += 1,
                    Err(TransportError::Timeout(_)) => {
                        // The replay server is not taking more (its rate limiter): keep the
                        // rest queued, in order, and try again next round.
                        m[8..12].copy_from_slice(&local.to_le_bytes());
                        msgs.push_front(m);
                        break;
                    }
                    // Larger than this host's transitions can be (another cloud.max_points):
                    // refused and counted, never a reason to stop.
                    Err(TransportError::TooLarge { .. }) => too_large += 1,
                    Err(e) => return Err(e.into()),
                }
            }
            let mut g = self.inbox.lock().expect("inbox lock");
            let r = g.hosts.get_mut(&host).expect("host stays");
            // What was not taken goes back to the front, in order, as it came.
            for m in msgs.into_iter().rev() {
                r.queue.push_front(m);
            }
            r.stats.forwarded += sent;
            r.done += sent + too_large + too_many;
            if too_many > 0 {
                *r.stats.refused.entry("too_many_actors".into()).or_default() += too_many;
            }
            if too_large > 0 {
                *r.stats.refused.entry("too_large".into()).or_default() += too_large;
            }
            r.stats.actor_ids.extend(new_ids);
            busy |= sent > 0;
        }
        Ok(busy)
    }

    /// Forgets the hosts silent for `after` ([`expire_hosts`]) and their acknowledgement
    /// publishers.
    fn expire(&mut self, after: Duration) {
        let now = Instant::now();
        let gone = expire_hosts(&mut self.inbox.lock().expect("inbox lock"), &mut self.ids, after, now);
        self.inbox.gate.forget(&gone, after, now);
        for h in gone {
            self.ack_pubs.remove(&h);
            self.senders.remove(&h);
        }
    }

    /// Hands each new weights version to the sender of every accepted host (starting one for a
    /// host accepted since); and, every heartbeat, has a host's sender send the newest again when
    /// the host, still heard from, reports an older version a link timeout after it was sent (it
    /// missed it: its link went down meanwhile). Waits on no host.
    fn forward_weights(&mut self) -> Result<(), BridgeError> {
        let version = &mut self.weights_version;
        let mut fresh = None;
        self.end.newest_weights(&mut |w| {
            if let Ok(h) = wire::decode_weights_header(w)
                && h.version > *version
            {
                *version = h.version;
                fresh = Some(w.to_vec());
            }
        })?;
        if let Some(w) = fresh {
            self.weights_message = Some(Arc::new(w));
        }
        let Some(message) = self.weights_message.clone() else { return Ok(()) };
        let handed = self.senders.values().all(|s| s.handed() == self.weights_version);
        if handed && self.last_check.elapsed() < self.heartbeat {
            return Ok(());
        }
        self.last_check = Instant::now();
        let g = self.inbox.lock().expect("inbox lock");
        let live = self.republish_after * 2;
        for (host, r) in &g.hosts {
            if !matches!(r.hello, Some(Ok(()))) {
                self.senders.remove(host); // refused, or not checked (again) yet
                continue;
            }
            let sender = match self.senders.entry(host.clone()) {
                std::collections::hash_map::Entry::Occupied(e) => e.into_mut(),
                std::collections::hash_map::Entry::Vacant(e) => e.insert(HostWeights::start(
                    &self.session,
                    self.keys.weights_for(host),
                    host,
                    self.me,
                    g.password_of(host).map(<[u8]>::to_vec),
                )?),
            };
            if sender.handed() < self.weights_version {
                sender.hand(self.weights_version, message.clone());
            } else if let Some((sent, at)) = sender.sent()
                && r.weights_version < sent
                && at.elapsed() >= self.republish_after
                && r.touched.is_some_and(|t| t.elapsed() < live)
            {
                sender.resend();
                self.republished += 1;
                tracing::debug!(host = %host, has = r.weights_version, sent, "weights sent again");
            }
        }
        Ok(())
    }

    /// Reads the replay server's acknowledgements and sends each host its own (ids mapped back)
    /// with its credit: when they change, and as a heartbeat.
    fn forward_acks(&mut self) -> Result<(), BridgeError> {
        let (table, dirty) = (&mut self.acks_table, &mut self.acks_dirty);
        self.end.newest_acks(&mut |a| {
            if let Ok(t) = wire::decode_acks(a) {
                *table = t;
                *dirty = true;
            }
        })?;
        if !self.acks_dirty && self.last_beat.elapsed() < self.heartbeat {
            return Ok(());
        }
        let g = self.inbox.lock().expect("inbox lock");
        // Only hosts heard from within a few heartbeats: one that went silent (stopped, gone, or a
        // made-up name that sent once) costs nothing until it speaks again or expires.
        let live = self.heartbeat * 10;
        for (host, r) in &g.hosts {
            if r.incarnation == 0 || r.touched.is_none_or(|t| t.elapsed() > live) {
                continue;
            }
            let down = envelope::downward(host);
            let signer = g.password_of(host).map(|k| (down.as_str(), k));
            let message = match &r.hello {
                Some(Err(why)) => envelope::encode_signed(
                    Kind::Refused,
                    self.me,
                    self.acks_seq,
                    &envelope::encode_refusal(r.incarnation, why),
                    signer,
                ),
                hello => {
                    let back = self.ids.back(host);
                    let table: Vec<wire::Ack> = self
                        .acks_table
                        .iter()
                        .filter_map(|a| back.get(&a.actor_id).map(|&l| wire::Ack { actor_id: l, ..*a }))
                        .collect();
                    let ack = HostAck {
                        incarnation: r.incarnation,
                        done: r.done,
                        hello: matches!(hello, Some(Ok(()))) as u64,
                    };
                    envelope::encode_signed(
                        Kind::Acks,
                        self.me,
                        self.acks_seq,
                        &envelope::encode_host_ack(&ack, &table),
                        signer,
                    )
                }
            };
            if !self.ack_pubs.contains_key(host) {
                let p = self
                    .session
                    .declare_publisher(self.keys.acks(host))
                    .congestion_control(zenoh::qos::CongestionControl::Drop)
                    .wait()
                    .map_err(zerr(format!("declare acks publisher for {host}")))?;
                self.ack_pubs.insert(host.clone(), p);
            }
            let _ = self.ack_pubs[host].put(message).wait();
        }
        self.acks_seq += 1;
        self.acks_dirty = false;
        self.last_beat = Instant::now();
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use common::cloud::PaddedCloud;

    /// Limits of `rate` transitions per second and queues of `depth`, nothing else held back.
    fn lim(rate: f64, depth: usize) -> Limits {
        Limits { rate, control_rate: 1e6, depth, max_transition: 1 << 20 }
    }

    fn transition(actor: u32, seq: u64) -> Vec<u8> {
        let c = PaddedCloud::from_points(&[[1.0, 2.0, 3.0]], 8);
        let h = wire::TransitionHeader::new(actor, 9, seq, seq, seq + 1, 1, 0.5, 0.9, false, 1, None, 8);
        wire::encode_transition(&h, &[(seq, &c), (seq + 1, &c)])
    }

    fn refused(inbox: &Door, host: &str, reason: &str) -> u64 {
        inbox.settle();
        inbox.lock().unwrap().hosts[host].stats.refused.get(reason).copied().unwrap_or(0)
    }

    #[test]
    fn bad_messages_are_refused_and_counted_per_host() {
        let inbox = Door::new(Inbox::default(), lim(1e6, 16));
        let good = envelope::encode(Kind::Transition, 5, 0, &transition(0, 0));
        admit(&inbox, "a", &good);
        let mut crc = envelope::encode(Kind::Transition, 5, 1, &transition(0, 1));
        let n = crc.len();
        crc[n - 1] ^= 1;
        admit(&inbox, "a", &crc);
        admit(&inbox, "a", &crc[..20]);
        let mut version = transition(0, 2);
        version[4] = 99; // the inner message speaks another wire version
        admit(&inbox, "a", &envelope::encode(Kind::Transition, 5, 2, &version));
        admit(&inbox, "a", &envelope::encode(Kind::Transition, 5, 3, b"not a transition"));
        admit(&inbox, "a", &envelope::encode(Kind::Transition, 5, 0, &transition(0, 0))); // replayed
        admit(&inbox, "b", &envelope::encode(Kind::Transition, 6, 0, &transition(0, 0)));
        let g = inbox.lock().unwrap();
        assert_eq!(g.hosts["a"].queue.len(), 1);
        assert_eq!(g.hosts["a"].stats.received, 4, "the two undecodable envelopes are not received");
        assert_eq!(g.hosts["b"].queue.len(), 1, "another host is not affected");
        let undecodable = &g.hosts["a"].stats.undecodable;
        assert_eq!((undecodable.get("crc"), undecodable.get("malformed")), (Some(&1), Some(&1)));
        assert_eq!(g.undecodable, 2);
        drop(g);
        assert_eq!(refused(&inbox, "a", "crc"), 0);
        assert_eq!(refused(&inbox, "a", "malformed"), 1);
        assert_eq!(refused(&inbox, "a", "wire_version"), 1);
        assert_eq!(refused(&inbox, "a", "out_of_order"), 1);
        // The CRC-damaged message's number was never seen: it counts as lost when seq 2 arrives.
        assert_eq!(inbox.lock().unwrap().hosts["a"].stats.lost, 1);
    }

    /// Junk under a host's key (anyone on the network can send it; its signature cannot be
    /// checked) changes nothing of that host: not its counters, not its last-seen time, not its
    /// expiry; nor does it create a host. Counted apart. (Before issue 45 it bumped `received`,
    /// `refused` and the expiry clock, so a silent host under a stream of junk never expired.)
    #[test]
    fn junk_under_a_hosts_key_changes_nothing_of_that_host() {
        for users in [None, Some(BTreeMap::from([("a".to_string(), b"pw-a".to_vec())]))] {
            let authenticated = users.is_some();
            let inbox = Door::new(users.map_or_else(Inbox::default, Inbox::with_users), lim(1e6, 16));
            let msg =
                |seq: u64| envelope::encode_signed(Kind::Transition, 5, seq, &transition(0, seq), Some(("a", b"pw-a")));
            admit(&inbox, "a", &msg(0));
            let t0 = Instant::now();
            let before = {
                let mut g = inbox.lock().unwrap();
                let r = g.hosts.get_mut("a").unwrap();
                r.touched = Some(t0);
                (r.stats.clone(), r.incarnation, r.next_seq, r.done)
            };
            let mut junk = msg(1);
            let n = junk.len();
            junk[n - 1] ^= 1;
            for _ in 0..100 {
                admit(&inbox, "a", &junk);
                admit(&inbox, "a", &junk[..20]);
                admit(&inbox, "a", b"not even an envelope");
                admit(&inbox, "z", &junk);
            }
            let mut g = inbox.lock().unwrap();
            let r = &g.hosts["a"];
            let mut stats = r.stats.clone();
            assert_eq!(stats.undecodable.values().sum::<u64>(), 300, "authenticated {authenticated}");
            stats.undecodable.clear();
            assert_eq!((stats, r.incarnation, r.next_seq, r.done), before, "authenticated {authenticated}");
            assert_eq!(r.touched, Some(t0));
            assert!(!g.hosts.contains_key("z"), "junk made up a host");
            assert_eq!(g.undecodable, if authenticated { 300 } else { 400 }, "z is unknown to the dictionary");
            // Silent apart from the junk (and its one transition forwarded), it expires on time.
            g.hosts.get_mut("a").unwrap().queue.clear();
            let mut ids = IdMap { ids: HashMap::new(), next_id: REMOTE_ID_BASE, per_host: HashMap::new(), cap: 2 };
            assert_eq!(expire_hosts(&mut g, &mut ids, Duration::from_secs(10), t0 + Duration::from_secs(10)), ["a"]);
        }
    }

    fn transition_returning(seq: u64, ret: f32, discount: f32) -> Vec<u8> {
        let c = PaddedCloud::from_points(&[[1.0, 2.0, 3.0]], 8);
        let h = wire::TransitionHeader::new(0, 9, seq, seq, seq + 1, 1, ret, discount, false, 1, None, 8);
        wire::encode_transition(&h, &[(seq, &c), (seq + 1, &c)])
    }

    /// Returns beyond what eq. (1) can pay in n steps under the learner host's config, and
    /// discounts outside [0, 1], are refused and counted per host; the largest legitimate return
    /// gets in. (On main any finite return was trained on.)
    #[test]
    fn returns_beyond_what_eq1_can_pay_are_refused() {
        let cfg = Config::preset(common::config::Preset::Cpu);
        let bound = max_abs_return(&cfg);
        // cpu: 1.25 per point, 64 × 48 rays, 3 steps of γ 0.9.
        let rays = (cfg.sensor.width * cfg.sensor.height) as f64;
        assert!(bound >= 1.25 * rays && bound.is_finite(), "{bound}");
        let inbox = Door::new(Inbox::default().bounding(&cfg), lim(1e6, 16));
        let send = |seq: u64, ret: f32, discount: f32| {
            admit(&inbox, "a", &envelope::encode(Kind::Transition, 5, seq, &transition_returning(seq, ret, discount)))
        };
        send(0, 1e9, 0.9);
        send(1, f32::NAN, 0.9);
        send(2, -(bound as f32) * 1.01, 0.9);
        send(3, (bound as f32) * 0.999, 0.729);
        send(4, 12.5, 0.0);
        send(5, 12.5, 1.5);
        assert_eq!(refused(&inbox, "a", "return_bound"), 3);
        assert_eq!(refused(&inbox, "a", "malformed"), 1);
        assert_eq!(inbox.lock().unwrap().hosts["a"].queue.len(), 2);
    }

    #[test]
    fn a_flood_is_cut_to_the_rate_and_the_queue_is_bounded() {
        let inbox = Door::new(Inbox::default(), lim(100.0, 1000));
        for seq in 0..500 {
            admit(&inbox, "flood", &envelope::encode(Kind::Transition, 1, seq, &transition(0, seq)));
        }
        // One second's burst (100) is admitted at once, the rest refused as a flood.
        let queued = inbox.lock().unwrap().hosts["flood"].queue.len() as u64;
        assert!((100..=110).contains(&queued), "{queued}");
        assert_eq!(refused(&inbox, "flood", "flood"), 500 - queued);
        let inbox = Door::new(Inbox::default(), lim(1e6, 16));
        for seq in 0..50 {
            admit(&inbox, "slow", &envelope::encode(Kind::Transition, 1, seq, &transition(0, seq)));
        }
        assert_eq!(inbox.lock().unwrap().hosts["slow"].queue.len(), 16);
        assert_eq!(refused(&inbox, "slow", "overflow"), 34);
        // Refused transitions are done (credit) as soon as they are refused; queued ones when forwarded.
        assert_eq!(inbox.lock().unwrap().hosts["slow"].done, 34);
    }

    #[test]
    fn a_host_signing_as_another_is_refused_and_changes_nothing_of_that_host() {
        let users: BTreeMap<String, Vec<u8>> =
            [("a".to_string(), b"pw-a".to_vec()), ("b".to_string(), b"pw-b".to_vec())].into();
        let inbox = Door::new(Inbox::with_users(users), lim(1e6, 16));
        let signed = |host: &str, key: &[u8], inc: u64, seq: u64| {
            envelope::encode_signed(Kind::Transition, inc, seq, &transition(0, seq), Some((host, key)))
        };
        for seq in 0..3 {
            admit(&inbox, "a", &signed("a", b"pw-a", 5, seq));
        }
        let before = {
            let g = inbox.lock().unwrap();
            (g.hosts["a"].incarnation, g.hosts["a"].next_seq, g.hosts["a"].done, g.hosts["a"].stats.last_seen_unix_ms)
        };
        // b (authenticated as b) publishes under a's key: signed with its own password, with a's
        // name, and unsigned; a new incarnation would reset a's numbering and credit.
        admit(&inbox, "a", &signed("b", b"pw-b", 99, 0));
        admit(&inbox, "a", &signed("a", b"pw-b", 99, 0));
        admit(&inbox, "a", &envelope::encode(Kind::Transition, 99, 0, &transition(0, 0)));
        // And under a host the dictionary does not know.
        admit(&inbox, "c", &signed("c", b"pw-b", 1, 0));
        let g = inbox.lock().unwrap();
        let a = &g.hosts["a"];
        assert_eq!((a.incarnation, a.next_seq, a.done, a.stats.last_seen_unix_ms), before);
        assert_eq!(a.queue.len(), 3);
        assert_eq!(a.stats.refused.get("identity"), Some(&3));
        assert_eq!(g.identity_refused, 3);
        assert_eq!(inbox.gate.unknown(), 1, "c is no host of the dictionary");
        assert!(!g.hosts.contains_key("c"));
        drop(g);
        admit(&inbox, "b", &signed("b", b"pw-b", 7, 0));
        assert_eq!(inbox.lock().unwrap().hosts["b"].queue.len(), 1, "b under its own name gets in");
    }

    /// Issue 45 item 2: a validly signed message of an older incarnation reset the host's
    /// numbering, credit and hello before any freshness check, so an old captured message
    /// followed by the host's own next one made its transitions count twice. Incarnations now
    /// only grow, an older one is refused before it touches anything, and status and hello
    /// messages are numbered like transitions: the replay admits nothing twice.
    #[test]
    fn a_replayed_message_of_an_older_incarnation_admits_nothing_twice() {
        let users = BTreeMap::from([("a".to_string(), b"pw-a".to_vec())]);
        let inbox = Door::new(Inbox::with_users(users), lim(1e6, 64));
        let signed = |kind: Kind, inc: u64, seq: u64, payload: &[u8]| {
            envelope::encode_signed(kind, inc, seq, payload, Some(("a", b"pw-a")))
        };
        let status = |inc: u64, seq: u64| {
            let s = HostStatus { dropped: seq, buffered: 0, sent: 0, weights_version: 0 };
            signed(Kind::Status, inc, seq, bytemuck::bytes_of(&s))
        };
        // The first process (incarnation 10): five transitions and a status, all captured.
        let captured: Vec<Vec<u8>> =
            (0..5).map(|q| signed(Kind::Transition, 10, q, &transition(0, q))).chain([status(10, 0)]).collect();
        for m in &captured {
            admit(&inbox, "a", m);
        }
        // It restarts as 11 and sends three.
        for q in 0..3 {
            admit(&inbox, "a", &signed(Kind::Transition, 11, q, &transition(0, q)));
        }
        admit(&inbox, "a", &status(11, 0));
        // The captured messages of 10, replayed: refused, and nothing of 11's state moves.
        let before = {
            let g = inbox.lock().unwrap();
            let a = &g.hosts["a"];
            (a.incarnation, a.next_seq, a.done, a.next_status_seq)
        };
        for m in &captured {
            admit(&inbox, "a", m);
        }
        {
            let g = inbox.lock().unwrap();
            let a = &g.hosts["a"];
            assert_eq!((a.incarnation, a.next_seq, a.done, a.next_status_seq), before);
        }
        assert_eq!(refused(&inbox, "a", "stale_incarnation"), 6);
        // 11 goes on: its next transition is taken; its own status replayed is not.
        admit(&inbox, "a", &signed(Kind::Transition, 11, 3, &transition(0, 3)));
        admit(&inbox, "a", &status(11, 1));
        admit(&inbox, "a", &status(11, 0));
        assert_eq!(refused(&inbox, "a", "out_of_order"), 1);
        let g = inbox.lock().unwrap();
        let a = &g.hosts["a"];
        assert_eq!(a.queue.len(), 5 + 3 + 1, "a transition was admitted twice");
        assert_eq!(a.stats.dropped_at_host, 1, "an old status overwrote a newer one");
        assert_eq!((a.incarnation, a.next_seq), (11, 4));
    }

    /// Issue 45 item 1: each new incarnation resets a host's numbering and has its config checked
    /// and full weights sent again, and nothing limited how often; status and hello messages had
    /// no rate at all. Now a host's incarnations are taken [`INCARNATION_BURST`] at once and then
    /// one per 1 / [`INCARNATION_RATE`] seconds, and its control messages at the gate's rate.
    #[test]
    fn a_host_restarting_in_a_loop_or_chattering_is_held_to_a_rate() {
        let inbox = Door::new(Inbox::default(), Limits { control_rate: 50.0, ..lim(1e6, 16) });
        let status =
            |inc: u64, seq: u64| envelope::encode(Kind::Status, inc, seq, bytemuck::bytes_of(&HostStatus::default()));
        for inc in 1..=20 {
            admit(&inbox, "a", &status(inc, 0));
        }
        assert_eq!(refused(&inbox, "a", "incarnation_rate"), 20 - INCARNATION_BURST as u64);
        assert_eq!(inbox.lock().unwrap().hosts["a"].incarnation, INCARNATION_BURST as u64);
        for seq in 1..=200 {
            admit(&inbox, "b", &status(1, seq));
        }
        let taken = inbox.lock().unwrap().hosts["b"].stats.received;
        assert!((50..=52).contains(&taken), "{taken} of 200 statuses at once were read");
        assert_eq!(refused(&inbox, "b", "control_flood"), 200 - taken);
    }

    #[test]
    fn incarnations_grow_across_restarts_and_a_bad_record_is_refused_by_name() {
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("bridge").join("incarnation");
        let a = crate::next_incarnation(&f).unwrap();
        let b = crate::next_incarnation(&f).unwrap();
        assert!(b > a && a > 0);
        assert_eq!(std::fs::read_to_string(&f).unwrap().trim(), b.to_string());
        // A record from the future (a clock set back since): still one more.
        std::fs::write(&f, format!("{}\n", crate::now_us() + 3_600_000_000)).unwrap();
        let c = crate::next_incarnation(&f).unwrap();
        assert!(c > crate::now_us() + 3_000_000_000);
        std::fs::write(&f, "not a number\n").unwrap();
        let e = crate::next_incarnation(&f).unwrap_err().to_string();
        assert!(e.contains(&f.display().to_string()), "{e}");
    }

    #[test]
    fn a_crafted_last_sequence_number_is_refused_without_overflow() {
        let inbox = Door::new(Inbox::default(), lim(1e6, 16));
        admit(&inbox, "a", &envelope::encode(Kind::Transition, 5, u64::MAX - 1, &transition(0, 0)));
        admit(&inbox, "a", &envelope::encode(Kind::Transition, 5, u64::MAX, &transition(0, 0)));
        assert_eq!(refused(&inbox, "a", "malformed"), 1);
    }

    #[test]
    fn made_up_host_names_cannot_grow_memory() {
        let inbox = Door::new(Inbox::default(), lim(1e6, 4));
        let m = envelope::encode(Kind::Transition, 1, 0, &transition(0, 0));
        for i in 0..MAX_HOSTS + 10 {
            admit(&inbox, &format!("h{i}"), &m);
        }
        let g = inbox.lock().unwrap();
        assert_eq!(g.hosts.len(), MAX_HOSTS);
        assert_eq!(inbox.gate.unknown(), 10);
    }

    /// Hands everything queued on to the (imagined) replay server, as `forward_transitions` does.
    fn forward_all(inbox: &Door) {
        for r in inbox.lock().unwrap().hosts.values_mut() {
            let n = r.queue.len() as u64;
            r.queue.clear();
            (r.done, r.stats.forwarded) = (r.done + n, r.stats.forwarded + n);
        }
    }

    #[test]
    fn a_restarted_bridge_continues_each_hosts_numbering_and_credit() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("hosts.json");
        let inbox = Door::new(Inbox::default(), lim(1e6, 16));
        for seq in 0..5 {
            admit(&inbox, "a", &envelope::encode(Kind::Transition, 5, seq, &transition(0, seq)));
        }
        forward_all(&inbox);
        std::fs::write(&file, serde_json::to_vec(&inbox.hosts_file()).unwrap()).unwrap();
        // The bridge restarts: the same host goes on with its next number.
        let restarted = Door::new(Inbox::default(), lim(1e6, 16));
        let _ids = IdMap::restore(&file, &restarted, 16);
        admit(&restarted, "a", &envelope::encode(Kind::Transition, 5, 5, &transition(0, 5)));
        let g = restarted.lock().unwrap();
        let a = &g.hosts["a"];
        assert_eq!(a.stats.lost, 0, "what the host sent before the restart counted as lost");
        assert_eq!((a.done, a.queue.len(), a.stats.forwarded), (5, 1, 5), "the credit did not continue");
        drop(g);
        // A crash loses at most what came after the last write: counted as lost, and credited.
        admit(&restarted, "a", &envelope::encode(Kind::Transition, 5, 8, &transition(0, 8)));
        assert_eq!(restarted.lock().unwrap().hosts["a"].stats.lost, 2);
        assert_eq!(restarted.lock().unwrap().hosts["a"].done, 7);
        // Written with three transitions still queued, then killed: those are credited to
        // the host (a successor never forwards them) and counted lost, so its window stays whole.
        admit(&restarted, "a", &envelope::encode(Kind::Transition, 5, 9, &transition(0, 9)));
        assert_eq!(restarted.lock().unwrap().hosts["a"].queue.len(), 3); // 5, 8 and 9
        std::fs::write(&file, serde_json::to_vec(&restarted.hosts_file()).unwrap()).unwrap();
        let again = Door::new(Inbox::default(), lim(1e6, 16));
        let _ids = IdMap::restore(&file, &again, 16);
        admit(&again, "a", &envelope::encode(Kind::Transition, 5, 10, &transition(0, 10)));
        let g = again.lock().unwrap();
        let a = &g.hosts["a"];
        assert_eq!((a.done, a.next_seq, a.queue.len()), (10, 11, 1), "the queued ones were not credited");
        assert_eq!(a.stats.lost, 5);
    }

    #[test]
    fn hosts_silent_past_the_expiry_are_forgotten_with_their_ids() {
        let inbox = Door::new(Inbox::default(), lim(1e6, 16));
        let mut ids = IdMap::restore(std::path::Path::new("/nonexistent/hosts.json"), &inbox, 2);
        let t0 = Instant::now();
        for h in ["a", "b", "c"] {
            admit(&inbox, h, &envelope::encode(Kind::Transition, 1, 0, &transition(0, 0)));
        }
        forward_all(&inbox);
        // c still has a transition queued: it is not forgotten while it does.
        admit(&inbox, "c", &envelope::encode(Kind::Transition, 1, 1, &transition(0, 1)));
        let (a0, _) = ids.global("a", 0).unwrap();
        assert!(ids.global("a", 1).is_some());
        assert_eq!(ids.global("a", 2), None, "more actors than transport.max_actors_per_host");
        // Ten seconds later, with a 5-second expiry; b was heard from at 8 s.
        let now = t0 + Duration::from_secs(10);
        inbox.lock().unwrap().hosts.get_mut("b").unwrap().touched = Some(t0 + Duration::from_secs(8));
        let gone = expire_hosts(&mut inbox.lock().unwrap(), &mut ids, Duration::from_secs(5), now);
        assert_eq!(gone, ["a"]);
        let g = inbox.lock().unwrap();
        assert_eq!(g.hosts.keys().collect::<Vec<_>>(), ["b", "c"]);
        assert_eq!(hosts_file(&g, 0).expired_hosts, 1);
        drop(g);
        // a comes back: a new host, with new ids (its old streams expire in the server).
        let (again, new) = ids.global("a", 0).unwrap();
        assert!(new && again != a0);
        assert!(ids.global("a", 1).is_some(), "the expired host's actors still counted against its cap");
    }

    #[test]
    fn a_host_whose_hello_differs_is_refused_naming_the_field_and_its_transitions_are_credited() {
        let ours = common::config::Config::default();
        let mut theirs = ours.clone();
        theirs.rainbow.gamma = 0.5;
        let mut fine = ours.clone();
        fine.rainbow.lr = 1.0; // the learner's business only
        let inbox = Door::new(Inbox::default().checking(Hello::of(&ours)), lim(1e6, 16));
        let hello = |cfg: &common::config::Config| envelope::encode(Kind::Hello, 3, 0, &Hello::of(cfg).encode());
        admit(&inbox, "odd", &hello(&theirs));
        admit(&inbox, "ok", &hello(&fine));
        for seq in 0..3 {
            for h in ["odd", "ok"] {
                admit(&inbox, h, &envelope::encode(Kind::Transition, 3, seq, &transition(0, seq)));
            }
        }
        let g = inbox.lock().unwrap();
        let why = g.hosts["odd"].hello.clone().unwrap().unwrap_err();
        let expected = format!("rainbow.gamma is 0.5 on odd and {} on the learner host", ours.rainbow.gamma);
        assert!(why.contains(&expected), "{why}");
        assert_eq!(g.hosts["odd"].queue.len(), 0);
        assert_eq!(g.hosts["odd"].done, 3, "refused transitions are credited");
        assert_eq!(g.hosts["odd"].stats.lost, 0);
        assert_eq!(g.hosts["ok"].hello, Some(Ok(())));
        assert_eq!(g.hosts["ok"].queue.len(), 3);
        drop(g);
        assert_eq!(refused(&inbox, "odd", "incompatible"), 3);
        // A hello that is not one.
        admit(&inbox, "ok", &envelope::encode(Kind::Hello, 3, 1, b"{not json"));
        assert_eq!(refused(&inbox, "ok", "malformed"), 1);
        // A new incarnation of a refused host is checked again: its first message (a status)
        // does not inherit the old verdict, and its own hello decides.
        let status = HostStatus::default();
        admit(&inbox, "odd", &envelope::encode(Kind::Status, 4, 0, bytemuck::bytes_of(&status)));
        assert_eq!(inbox.lock().unwrap().hosts["odd"].hello, None);
        let h = envelope::encode(Kind::Hello, 4, 1, &Hello::of(&fine).encode());
        admit(&inbox, "odd", &h);
        assert_eq!(inbox.lock().unwrap().hosts["odd"].hello, Some(Ok(())));
    }

    /// Issue 45 item 8: transitions were accepted before the host's hello had been checked. Now
    /// a learner host that checks configs refuses them (`no_hello`, credited so the window moves)
    /// until the hello of that incarnation passes; the verdict is kept in the hosts file, so a
    /// restarted learner-host bridge goes on admitting a checked host at once, and a new
    /// incarnation is refused again until its own hello.
    #[test]
    fn transitions_before_the_hosts_hello_are_refused_and_a_checked_host_survives_a_restart() {
        let cfg = common::config::Config::default();
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("hosts.json");
        let inbox = Door::new(Inbox::default().checking(Hello::of(&cfg)), lim(1e6, 16));
        let t = |inc: u64, seq: u64| envelope::encode(Kind::Transition, inc, seq, &transition(0, seq));
        for seq in 0..3 {
            admit(&inbox, "a", &t(5, seq));
        }
        assert_eq!(refused(&inbox, "a", "no_hello"), 3);
        {
            let g = inbox.lock().unwrap();
            assert_eq!((g.hosts["a"].queue.len(), g.hosts["a"].done), (0, 3), "refused, and credited");
        }
        admit(&inbox, "a", &envelope::encode(Kind::Hello, 5, 0, &Hello::of(&cfg).encode()));
        admit(&inbox, "a", &t(5, 3));
        assert_eq!(inbox.lock().unwrap().hosts["a"].queue.len(), 1);
        forward_all(&inbox);
        std::fs::write(&file, serde_json::to_vec(&inbox.hosts_file()).unwrap()).unwrap();
        // Restarted: the same incarnation goes on without a new hello.
        let restarted = Door::new(Inbox::default().checking(Hello::of(&cfg)), lim(1e6, 16));
        let _ids = IdMap::restore(&file, &restarted, 16);
        admit(&restarted, "a", &t(5, 4));
        assert_eq!(restarted.lock().unwrap().hosts["a"].queue.len(), 1, "a checked host was refused after a restart");
        // A new incarnation: refused until its own hello.
        admit(&restarted, "a", &t(6, 0));
        assert_eq!(refused(&restarted, "a", "no_hello"), 4);
    }

    /// Issue 45 item 1 (its log part): the refusal of a hello quoted the peer's value and name
    /// as sent, so a hello could write newlines and escape sequences, or megabytes, into the
    /// learner host's log and the refusal it sends back. Both are now escaped and cut.
    #[test]
    fn a_hellos_refusal_shows_the_peers_strings_escaped_and_cut() {
        let ours = common::config::Config::default();
        let inbox = Door::new(Inbox::default().checking(Hello::of(&ours)), lim(1e6, 16));
        let mut theirs = Hello::of(&ours);
        let evil = format!("0.5\n2026-12-24T00:00:00Z ERROR forged line \u{1b}[31m{}\u{202e}", "x".repeat(40_000));
        for (k, v) in theirs.compatibility.iter_mut() {
            if k == "rainbow.gamma" {
                *v = evil.clone();
            }
        }
        admit(&inbox, "odd", &envelope::encode(Kind::Hello, 3, 0, &theirs.encode()));
        let why = inbox.lock().unwrap().hosts["odd"].hello.clone().unwrap().unwrap_err();
        assert!(why.contains("rainbow.gamma is 0.5\\u{a}2026"), "{why:.300}");
        assert!(!why.contains('\n') && !why.contains('\u{1b}') && !why.contains('\u{202e}'), "{why:.300}");
        assert!(why.len() < 1_000, "the refusal is {} bytes", why.len());
        assert!(why.contains("more characters"), "{why:.300}");
        // A hello larger than any config's is not read at all: the gate refuses it by size.
        let huge = format!("{evil}{}", "x".repeat(crate::gate::MAX_HELLO));
        for (k, v) in theirs.compatibility.iter_mut() {
            if k == "rainbow.gamma" {
                v.clone_from(&huge);
            }
        }
        admit(&inbox, "big", &envelope::encode(Kind::Hello, 3, 0, &theirs.encode()));
        assert_eq!(refused(&inbox, "big", "oversized"), 1);
        assert_eq!(inbox.lock().unwrap().hosts["big"].hello, None);
    }

    #[test]
    fn keys_name_their_host() {
        let k = Keys::new(&common::config::TransportConfig::default());
        assert_eq!(k.host_of(&k.up("node-3")), Some("node-3"));
        assert_eq!(k.host_of("pointseek/up/a/b"), None);
        assert_eq!(k.host_of("pointseek/up/"), None);
        assert_eq!(k.host_of("other/up/a"), None);
    }
}
