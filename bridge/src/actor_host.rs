//! The actor host's bridge: the local actors' iceoryx2 end (transitions in, weights and
//! acknowledgements out) on one side, one Zenoh peer connected to the learner host on the other.
//!
//! Flow control: at most `transport.window` transitions are on their way (sent and not yet
//! reported done by the learner host's credit). While the learner host answers (any message within
//! `transport.link_timeout_ms`) and the window is full, the bridge stops taking transitions, so a
//! busy replay server slows remote actors exactly as it slows local ones. While the link is down
//! the bridge keeps taking them into a buffer of `transport.buffer`, dropping (and counting) the
//! oldest when it is full, so the actors never stop; when the link returns the buffer drains. A
//! window that stays full past twice the link timeout (transitions lost with a broken
//! connection) is written off, so the flow never stalls for good.

use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use common::config::Config;
use transport::{Ipc, IpcRelay};
use zenoh::Wait;

use crate::envelope::{self, Hello, HostStatus, Kind};
use crate::{BridgeError, Keys, zerr};

/// What the two threads of the actor-host bridge share.
#[derive(Debug, Default)]
struct State {
    buffer: VecDeque<Vec<u8>>,
    /// Transitions sent so far.
    sent: u64,
    /// The learner host's credit: transitions of this incarnation it is done with.
    done: u64,
    /// Everything below this count is written off (lost with a broken connection).
    floor: u64,
    /// When `done` last moved (or the window last had room).
    progress: Option<Instant>,
    dropped: u64,
    /// Newest weights and acknowledgement table from the learner host, not yet handed on.
    weights: Option<Vec<u8>>,
    acks: Option<Vec<u8>>,
    /// Last time anything arrived from the learner host.
    heard: Option<Instant>,
    written_off: u64,
    /// The learner host has found this host's [`Hello`] compatible (once): transitions go up
    /// and weights come down only from then on.
    accepted: bool,
    /// Its latest acknowledgement says it has checked the hello (a restarted learner-host
    /// bridge has not: the hello is sent again).
    hello_checked: bool,
    /// The learner host refused this host's config: the reason, naming the field.
    refused: Option<String>,
    /// The newest weights version received.
    weights_version: u64,
    /// Messages on the learner host's keys that it did not sign for this host (dropped).
    unverified: u64,
}

impl State {
    fn in_flight(&self) -> u64 {
        self.sent.saturating_sub(self.done.max(self.floor))
    }
}

/// Counters of an actor-host bridge (logged at exit).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ActorHostSummary {
    /// Transitions sent to the learner host.
    pub sent: u64,
    /// Dropped from the buffer while the link was down.
    pub dropped: u64,
    /// Written off after the window stalled (lost in flight).
    pub written_off: u64,
    /// Still buffered at exit.
    pub buffered: u64,
    /// Messages dropped because the learner host had not signed them for this host.
    pub unverified: u64,
}

/// The actor host's bridge.
pub struct ActorHost {
    cfg: Config,
    ipc: Ipc,
    host: String,
    /// Where its incarnations are recorded (None: ordered by time only).
    incarnation_file: Option<std::path::PathBuf>,
}

impl ActorHost {
    /// A bridge for the actors of `ipc`'s services, named `host` to the learner host.
    pub fn new(cfg: &Config, ipc: Ipc, host: String) -> Self {
        ActorHost { cfg: cfg.clone(), ipc, host, incarnation_file: None }
    }

    /// Records this host's incarnations in `file` (see [`crate::next_incarnation`]); without
    /// one, the time in microseconds orders them.
    pub fn with_incarnation_file(mut self, file: std::path::PathBuf) -> Self {
        self.incarnation_file = Some(file);
        self
    }

    /// Runs until `stop` is set; then sends what is buffered for up to `flush` and returns.
    /// Phases: connect (`Link::open`), the sender thread (`send_loop`), relay rounds on
    /// this thread (`relay_round`), then the flush and the summary.
    pub fn run(
        &self,
        stop: &AtomicBool,
        flush: Duration,
        ready: impl FnOnce(),
    ) -> Result<ActorHostSummary, BridgeError> {
        let t = &self.cfg.transport;
        let me = match &self.incarnation_file {
            Some(f) => crate::next_incarnation(f)?,
            None => crate::now_us().max(1),
        };
        let link = Link::open(&self.cfg, &self.host, me)?;
        let shared = link.shared.clone();
        let sender_stop = Arc::new(AtomicBool::new(false));
        let sender = {
            let (shared, sender_stop, signer, up) = (shared.clone(), sender_stop.clone(), link.signer.clone(), link.up);
            let (window, timeout) = (t.window as u64, Duration::from_millis(t.link_timeout_ms));
            let hello = Hello::of(&self.cfg).encode();
            std::thread::Builder::new()
                .name("bridge-sender".into())
                .spawn(move || send_loop(&shared, &up, &sender_stop, signer, &hello, window, timeout, me))
                .expect("spawn the sender thread")
        };

        // This thread: the local actors' iceoryx2 end.
        let mut relay = self.ipc.relay_end()?;
        ready();
        tracing::info!(host = %self.host, connect = ?t.connect, "actor-host bridge running");
        let (cap, timeout) = (t.buffer, Duration::from_millis(t.link_timeout_ms));
        let mut stopping_since: Option<Instant> = None;
        let mut refused = None;
        loop {
            if let Some(why) = shared.0.lock().expect("state lock").refused.clone() {
                refused = Some(why);
                break;
            }
            if stop.load(Ordering::Relaxed) && stopping_since.is_none() {
                stopping_since = Some(Instant::now());
                sender_stop.store(true, Ordering::Relaxed);
            }
            if stopping_since.is_some_and(|s| s.elapsed() >= flush) || sender.is_finished() {
                break;
            }
            if !relay_round(&mut relay, &shared, cap, timeout)? {
                std::thread::sleep(Duration::from_micros(500));
            }
        }
        sender_stop.store(true, Ordering::Relaxed);
        shared.1.notify_all();
        let st = shared.0.lock().expect("state lock");
        let summary = ActorHostSummary {
            sent: st.sent,
            dropped: st.dropped,
            written_off: st.written_off,
            buffered: st.buffer.len() as u64,
            unverified: st.unverified,
        };
        drop(st);
        if sender.is_finished() {
            sender.join().expect("sender thread")?;
        }
        drop(link.subscribers);
        match refused {
            Some(why) => Err(BridgeError::Incompatible(why)),
            None => Ok(summary),
        }
    }
}

/// The state both threads share, with the condition variable the sender waits on.
type Shared = Arc<(Mutex<State>, Condvar)>;

/// The actor host's connection to the learner host: the Zenoh session, the subscribers of the
/// weights and of this host's acknowledgements (both into [`State`] by [`receive`]), the
/// transitions publisher, and what this host signs with.
struct Link {
    _session: zenoh::Session,
    subscribers: [zenoh::pubsub::Subscriber<()>; 2],
    up: zenoh::pubsub::Publisher<'static>,
    /// This host's name and password (None: messages go unsigned).
    signer: Option<(String, Vec<u8>)>,
    shared: Shared,
}

impl Link {
    /// Connects to the learner host as `host` (incarnation `me`).
    fn open(cfg: &Config, host: &str, me: u64) -> Result<Link, BridgeError> {
        let t = &cfg.transport;
        let keys = Keys::new(t);
        let secrets = t.secrets(host)?;
        let session = crate::open_session(t, &secrets, host)?;
        // What this host signs its messages with: its name and password (none: unsigned).
        let signer: Option<(String, Vec<u8>)> = secrets.login.map(|(_, p)| (host.to_string(), p.into_bytes()));
        // What the learner host signs its messages to this host with (none: unsigned accepted).
        let verifier: Option<Arc<(String, Vec<u8>)>> =
            signer.as_ref().map(|(h, k)| Arc::new((envelope::downward(h), k.clone())));
        let shared: Shared = Arc::new((Mutex::new(State::default()), Condvar::new()));
        let (on_weights, v) = (shared.clone(), verifier.clone());
        let weights_sub = session
            .declare_subscriber(keys.weights_for(host))
            .callback(move |s| receive(&on_weights, s, true, me, v.as_deref()))
            .wait()
            .map_err(zerr("declare weights subscriber"))?;
        let (on_acks, v) = (shared.clone(), verifier);
        let acks_sub = session
            .declare_subscriber(keys.acks(host))
            .callback(move |s| receive(&on_acks, s, false, me, v.as_deref()))
            .wait()
            .map_err(zerr("declare acks subscriber"))?;
        let up = session
            .declare_publisher(keys.up(host))
            .congestion_control(zenoh::qos::CongestionControl::Block)
            .wait()
            .map_err(zerr("declare transitions publisher"))?;
        Ok(Link { _session: session, subscribers: [weights_sub, acks_sub], up, signer, shared })
    }
}

/// A message from the learner host (weights when `is_weights`, else this host's
/// acknowledgements with its credit), checked and kept for the relay thread. With a `verifier`
/// (this host has a password), a message the learner host did not sign for this host is noise:
/// counted (`unverified`), and nothing of this host's state changes, not even the time it last
/// heard from the learner host.
fn receive(shared: &Shared, s: zenoh::sample::Sample, is_weights: bool, me: u64, verifier: Option<&(String, Vec<u8>)>) {
    let bytes = s.payload().to_bytes();
    let Ok(e) = envelope::decode(&bytes) else {
        tracing::warn!("refused a message from the learner host: {:?}", envelope::decode(&bytes).err());
        return;
    };
    let (lock, cv) = &**shared;
    if let Some((name, key)) = verifier
        && !e.signed_by(name, key)
    {
        let mut st = lock.lock().expect("state lock");
        st.unverified += 1;
        if st.unverified.is_power_of_two() {
            tracing::warn!(
                unverified = st.unverified,
                kind = ?e.kind,
                "dropped a message on the learner host's keys that the learner host did not sign for this host"
            );
        }
        return;
    }
    let mut st = lock.lock().expect("state lock");
    st.heard = Some(Instant::now());
    match (e.kind, is_weights) {
        // Weights of a learner host that has not accepted this host's config could not be used.
        (Kind::Weights, true) if st.accepted => {
            if let Ok(h) = transport::wire::decode_weights_header(e.payload) {
                st.weights_version = st.weights_version.max(h.version);
            }
            st.weights = Some(e.payload.to_vec());
        }
        (Kind::Acks, false) => {
            if let Some((a, table)) = envelope::decode_host_ack(e.payload) {
                if a.incarnation == me {
                    if a.done > st.done {
                        st.done = a.done;
                        st.progress = Some(Instant::now());
                    }
                    st.hello_checked = a.hello == 1;
                    st.accepted |= st.hello_checked;
                }
                st.acks = Some(table.to_vec());
            }
        }
        (Kind::Refused, false) => match envelope::decode_refusal(e.payload) {
            Some((incarnation, why)) if incarnation == me => {
                if st.refused.is_none() {
                    tracing::error!("the learner host refused this host: {why}");
                }
                st.refused = Some(why);
            }
            _ => {} // a predecessor's refusal, or not one
        },
        _ => {}
    }
    cv.notify_all();
}

/// The sender thread: the buffer to Zenoh within the window (writing off a window that stalled
/// past twice the link timeout) once the learner host has accepted this host's `hello`, and a
/// status heartbeat five times per link timeout (with the hello while the learner host has not
/// checked it); until `sender_stop` with an empty buffer.
#[allow(clippy::too_many_arguments)]
fn send_loop(
    shared: &Shared,
    up: &zenoh::pubsub::Publisher<'static>,
    sender_stop: &AtomicBool,
    signer: Option<(String, Vec<u8>)>,
    hello: &[u8],
    window: u64,
    timeout: Duration,
    me: u64,
) -> Result<(), BridgeError> {
    let beat = timeout / 5;
    let (mut seq, mut status_seq, mut hello_seq, mut last_beat) = (0u64, 0u64, 0u64, Instant::now() - beat);
    let signer = signer.as_ref().map(|(h, k)| (h.as_str(), k.as_slice()));
    loop {
        let next = {
            let (lock, cv) = &**shared;
            let mut st = lock.lock().expect("state lock");
            loop {
                if st.in_flight() >= window && st.progress.is_some_and(|p| p.elapsed() > 2 * timeout) {
                    // The window stalled: what is in flight was lost with the link.
                    st.written_off += st.in_flight();
                    st.floor = st.sent;
                    st.progress = Some(Instant::now());
                }
                if st.accepted && st.in_flight() < window && !st.buffer.is_empty() {
                    if st.in_flight() == 0 {
                        st.progress = Some(Instant::now());
                    }
                    break st.buffer.pop_front();
                }
                if sender_stop.load(Ordering::Relaxed) || last_beat.elapsed() >= beat {
                    break None;
                }
                st = cv.wait_timeout(st, beat).expect("state lock").0;
            }
        };
        if let Some(m) = next {
            up.put(envelope::encode_signed(Kind::Transition, me, seq, &m, signer))
                .wait()
                .map_err(zerr("send a transition"))?;
            seq += 1;
            shared.0.lock().expect("state lock").sent = seq;
        }
        if last_beat.elapsed() >= beat {
            let (status, checked) = {
                let st = shared.0.lock().expect("state lock");
                let s = HostStatus {
                    dropped: st.dropped,
                    buffered: st.buffer.len() as u64,
                    sent: st.sent,
                    weights_version: st.weights_version,
                };
                (s, st.hello_checked)
            };
            if !checked {
                let _ = up.put(envelope::encode_signed(Kind::Hello, me, hello_seq, hello, signer)).wait();
                hello_seq += 1;
            }
            let _ = up
                .put(envelope::encode_signed(Kind::Status, me, status_seq, bytemuck::bytes_of(&status), signer))
                .wait();
            status_seq += 1;
            last_beat = Instant::now();
        }
        let st = shared.0.lock().expect("state lock");
        // Stopping: done once the buffer is empty, or at once if nothing can be sent.
        if sender_stop.load(Ordering::Relaxed) && (st.buffer.is_empty() || !st.accepted || st.refused.is_some()) {
            return Ok(());
        }
    }
}

/// One round of the relay thread: takes the local actors' transitions into the buffer while
/// there is room (always while the link is down: then the oldest buffered one makes room), and
/// hands the newest weights and acknowledgements to the local actors. Whether anything moved.
fn relay_round(relay: &mut IpcRelay, shared: &Shared, cap: usize, timeout: Duration) -> Result<bool, BridgeError> {
    let mut busy = false;
    let (weights, acks) = {
        let (lock, cv) = &**shared;
        let mut st = lock.lock().expect("state lock");
        let link_up = st.heard.is_some_and(|h| h.elapsed() < timeout);
        // Take the actors' transitions while there is room, or always while the link is
        // down (then the oldest buffered one makes room).
        let mut n = 0;
        while n < 256 && (st.buffer.len() < cap || !link_up) {
            let mut msg = None;
            relay.recv_transition(&mut |m| msg = Some(m.to_vec()))?;
            let Some(m) = msg else { break };
            if st.buffer.len() >= cap {
                st.buffer.pop_front();
                st.dropped += 1;
            }
            st.buffer.push_back(m);
            n += 1;
        }
        if n > 0 {
            cv.notify_all();
            busy = true;
        }
        (st.weights.take(), st.acks.take())
    };
    if let Some(w) = weights {
        relay.publish_weights(&w)?;
        busy = true;
    }
    if let Some(a) = acks {
        relay.publish_acks(&a)?;
    }
    Ok(busy)
}
