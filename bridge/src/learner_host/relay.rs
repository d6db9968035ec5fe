//! The learner host's bridge while it serves ([`Relay`]): the Zenoh session with its
//! subscriber (every message through [`super::admit_payload`]), the forwarding of queued
//! transitions to the replay server, and the weights ([`HostWeights`], a sending thread per host)
//! and acknowledgements going down.

use std::collections::{HashMap, VecDeque};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use transport::wire;
use transport::{ActorEnd, Transport, TransportError};
use zenoh::Wait;

use super::{Door, HostBook, IdMap, LearnerHost, admit_payload, expire_hosts, max_upward_message};
use crate::envelope::{self, Hello, HostAck, Kind};
use crate::gate::Limits;
use crate::{BridgeError, Keys, zerr};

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
pub(super) struct Relay<T: Transport> {
    session: zenoh::Session,
    keys: Keys,
    pub(super) inbox: Arc<Door>,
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

impl<T: Transport> Relay<T> {
    /// Opens the Zenoh session (listening), subscribes to every host's transitions and status
    /// (checked and queued per host by [`admit`]), declares the weights publisher and makes the
    /// replay server's actor end.
    pub(super) fn open(bridge: &LearnerHost<T>) -> Result<Self, BridgeError> {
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
                HostBook::default()
            } else {
                HostBook::with_users(secrets.users.iter().map(|(u, p)| (u.clone(), p.clone().into_bytes())).collect())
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
        Ok(Relay {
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
    pub(super) fn forward_transitions(&mut self) -> Result<bool, BridgeError> {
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
    pub(super) fn expire(&mut self, after: Duration) {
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
    pub(super) fn forward_weights(&mut self) -> Result<(), BridgeError> {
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
    pub(super) fn forward_acks(&mut self) -> Result<(), BridgeError> {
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
