//! Transports between actors, the server and the learner, behind one trait.
//!
//! Messages are the byte strings of [`common::wire`]. A [`Transport`] is a cheap, cloneable
//! description of where the queues are; each process (thread) makes the end it needs
//! ([`Transport::server_end`], [`Transport::actor_end`], [`Transport::learner_end`]) on the thread
//! that uses it. Implementations:
//!
//! - [`InProc`]: bounded in-memory queues, for tests and single-process runs;
//! - [`Ipc`]: iceoryx2 0.10 shared memory (`[u8]` slice payloads written in place: the actor
//!   encodes a transition straight into the loaned sample). Services, under the run's prefix
//!   `<replay.service_prefix>/<run name>/`: `transitions` (many publishers → server, lossless,
//!   no safe overflow, senders retry until the deadline), `batch_request` and `batch_response`
//!   (a pub/sub pair: learner ↔ server), `priorities` (learner → server, lossless), `weights`
//!   (learner → everyone, history 1, safe overflow: newest only), `acks` (server → actors,
//!   newest only: how far each actor stream has been received, so an actor can flush before it
//!   exits — iceoryx2 discards samples of a publisher that is gone before the subscriber connected).
//!
//! No message is silently dropped: a lossless send either reaches a connected receiver's queue or
//! returns [`TransportError::Timeout`] after its deadline. In particular a publisher whose
//! subscriber has not connected yet (iceoryx2 delivers to nobody then; ARCHITECTURE.md, wire formats) waits for it
//! and retries, instead of counting a delivery to zero receivers as success.

use std::collections::VecDeque;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use common::config::ReplayConfig;

/// Why a transport operation failed.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum TransportError {
    /// The receiver did not take the message before the deadline (queue full, or nobody connected).
    #[error("deadline of {0:?} passed before the message could be delivered")]
    Timeout(Duration),
    /// The message is larger than the queue's maximum.
    #[error("message of {len} bytes exceeds the maximum of {max}")]
    TooLarge {
        /// Message bytes.
        len: usize,
        /// Maximum bytes.
        max: usize,
    },
    /// iceoryx2 reported an error.
    #[error("iceoryx2 {op} on service {service}: {message}")]
    Ipc {
        /// The operation.
        op: &'static str,
        /// The service.
        service: String,
        /// iceoryx2's error, formatted.
        message: String,
    },
}

/// The server's end.
pub trait ServerEnd {
    /// Calls `f` with the next transition message, if any; returns whether there was one.
    fn recv_transition(&mut self, f: &mut dyn FnMut(&[u8])) -> Result<bool, TransportError>;
    /// Whether a transition is waiting (for blocked-time accounting).
    fn has_transition(&mut self) -> bool;
    /// The next batch request, if any.
    fn recv_request(&mut self) -> Result<Option<Vec<u8>>, TransportError>;
    /// Sends a response of `len` bytes written by `fill` (which writes every byte).
    fn send_response(
        &mut self,
        len: usize,
        fill: &mut dyn FnMut(&mut [u8]),
        deadline: Duration,
    ) -> Result<(), TransportError>;
    /// Calls `f` with the next priority update message, if any.
    fn recv_priorities(&mut self, f: &mut dyn FnMut(&[u8])) -> Result<bool, TransportError>;
    /// The newest weights message's header bytes, if one was published since the last call.
    fn newest_weights_version(&mut self) -> Result<Option<u64>, TransportError>;
    /// Publishes the acknowledgement table (newest only).
    fn publish_acks(&mut self, msg: &[u8]) -> Result<(), TransportError>;
}

/// An actor's end.
pub trait ActorEnd {
    /// Sends a transition message of `len` bytes written in place by `fill` (every byte);
    /// waits at most `deadline` for room.
    fn send_transition(
        &mut self,
        len: usize,
        fill: &mut dyn FnMut(&mut [u8]),
        deadline: Duration,
    ) -> Result<(), TransportError>;
    /// Calls `f` with the newest weights message if one arrived since the last call (never blocks).
    fn newest_weights(&mut self, f: &mut dyn FnMut(&[u8])) -> Result<bool, TransportError>;
    /// Calls `f` with the newest acknowledgement table, if one arrived since the last call.
    fn newest_acks(&mut self, f: &mut dyn FnMut(&[u8])) -> Result<bool, TransportError>;
    /// Who sent the newest acknowledgement table received (0: none yet). A server end's identity
    /// changes only when a new server process (or server end) took over: acknowledgements then
    /// restart from what that server received.
    fn acks_source(&self) -> u128;
}

/// The learner's end.
pub trait LearnerEnd {
    /// Sends a batch request.
    fn send_request(&mut self, msg: &[u8], deadline: Duration) -> Result<(), TransportError>;
    /// Calls `f` with the next batch response, if any.
    fn recv_response(&mut self, f: &mut dyn FnMut(&[u8])) -> Result<bool, TransportError>;
    /// Sends priority updates (lossless, with a deadline).
    fn send_priorities(&mut self, msg: &[u8], deadline: Duration) -> Result<(), TransportError>;
    /// Publishes weights (newest only; never blocks on slow readers).
    fn publish_weights(&mut self, len: usize, fill: &mut dyn FnMut(&mut [u8])) -> Result<(), TransportError>;
}

/// A transport: where the queues are. Ends are made on the thread that uses them.
pub trait Transport: Clone + Send + Sync + 'static {
    /// The server's end.
    type Server: ServerEnd;
    /// An actor's end.
    type Actor: ActorEnd;
    /// The learner's end.
    type Learner: LearnerEnd;
    /// Makes the server's end (one per transport).
    fn server_end(&self) -> Result<Self::Server, TransportError>;
    /// Makes an actor's end.
    fn actor_end(&self) -> Result<Self::Actor, TransportError>;
    /// Makes the learner's end.
    fn learner_end(&self) -> Result<Self::Learner, TransportError>;
    /// A human-readable description (logs, stats).
    fn describe(&self) -> String;
}

fn idle(spins: &mut u32) {
    *spins += 1;
    if *spins < 64 {
        std::hint::spin_loop();
    } else if *spins < 256 {
        std::thread::yield_now();
    } else {
        std::thread::sleep(Duration::from_micros(50));
    }
}

// ---------------------------------------------------------------------------------------------
// In-process transport

#[derive(Debug, Default)]
struct Queue {
    q: Mutex<VecDeque<Vec<u8>>>,
}

impl Queue {
    fn push(&self, msg: Vec<u8>, depth: usize, deadline: Duration) -> Result<(), TransportError> {
        let start = Instant::now();
        let mut spins = 0;
        let mut msg = Some(msg);
        loop {
            {
                let mut q = self.q.lock().expect("queue lock");
                if q.len() < depth {
                    q.push_back(msg.take().expect("once"));
                    return Ok(());
                }
            }
            if start.elapsed() >= deadline {
                return Err(TransportError::Timeout(deadline));
            }
            idle(&mut spins);
        }
    }
    fn pop(&self) -> Option<Vec<u8>> {
        self.q.lock().expect("queue lock").pop_front()
    }
    fn is_empty(&self) -> bool {
        self.q.lock().expect("queue lock").is_empty()
    }
}

/// The newest acknowledgement table: (messages so far, the message, the end that published it).
type Newest = (u64, Option<Arc<Vec<u8>>>, u128);

#[derive(Debug, Default)]
struct InProcInner {
    depth: usize,
    transitions: Queue,
    requests: Queue,
    responses: Queue,
    priorities: Queue,
    weights: Mutex<(u64, Option<Arc<Vec<u8>>>)>,
    acks: Mutex<Newest>,
    ends: std::sync::atomic::AtomicU64,
}

/// In-process transport: bounded queues shared by all ends (same semantics as [`Ipc`]).
#[derive(Debug, Clone)]
pub struct InProc {
    inner: Arc<InProcInner>,
}

impl InProc {
    /// Queues of `replay.queue_depth` messages.
    pub fn new(cfg: &ReplayConfig) -> Self {
        InProc { inner: Arc::new(InProcInner { depth: cfg.queue_depth as usize, ..Default::default() }) }
    }
}

/// An end of [`InProc`] (the same type serves every role).
#[derive(Debug)]
pub struct InProcEnd {
    inner: Arc<InProcInner>,
    weights_seen: u64,
    acks_seen: u64,
    id: u128,
    acks_source: u128,
}

impl Transport for InProc {
    type Server = InProcEnd;
    type Actor = InProcEnd;
    type Learner = InProcEnd;
    fn server_end(&self) -> Result<InProcEnd, TransportError> {
        let id = 1 + self.inner.ends.fetch_add(1, std::sync::atomic::Ordering::Relaxed) as u128;
        Ok(InProcEnd { inner: self.inner.clone(), weights_seen: 0, acks_seen: 0, id, acks_source: 0 })
    }
    fn actor_end(&self) -> Result<InProcEnd, TransportError> {
        self.server_end()
    }
    fn learner_end(&self) -> Result<InProcEnd, TransportError> {
        self.server_end()
    }
    fn describe(&self) -> String {
        "in-process queues".into()
    }
}

impl InProcEnd {
    fn newest(&mut self) -> Option<Arc<Vec<u8>>> {
        let w = self.inner.weights.lock().expect("weights lock");
        if w.0 > self.weights_seen {
            self.weights_seen = w.0;
            w.1.clone()
        } else {
            None
        }
    }
}

fn filled(len: usize, fill: &mut dyn FnMut(&mut [u8])) -> Vec<u8> {
    let mut v = vec![0u8; len];
    fill(&mut v);
    v
}

impl ServerEnd for InProcEnd {
    fn recv_transition(&mut self, f: &mut dyn FnMut(&[u8])) -> Result<bool, TransportError> {
        Ok(self.inner.transitions.pop().map(|m| f(&m)).is_some())
    }
    fn has_transition(&mut self) -> bool {
        !self.inner.transitions.is_empty()
    }
    fn recv_request(&mut self) -> Result<Option<Vec<u8>>, TransportError> {
        Ok(self.inner.requests.pop())
    }
    fn send_response(
        &mut self,
        len: usize,
        fill: &mut dyn FnMut(&mut [u8]),
        deadline: Duration,
    ) -> Result<(), TransportError> {
        self.inner.responses.push(filled(len, fill), self.inner.depth, deadline)
    }
    fn recv_priorities(&mut self, f: &mut dyn FnMut(&[u8])) -> Result<bool, TransportError> {
        Ok(self.inner.priorities.pop().map(|m| f(&m)).is_some())
    }
    fn newest_weights_version(&mut self) -> Result<Option<u64>, TransportError> {
        Ok(self.newest().and_then(|w| common::wire::decode_weights_header(&w).ok()).map(|h| h.version))
    }
    fn publish_acks(&mut self, msg: &[u8]) -> Result<(), TransportError> {
        let mut a = self.inner.acks.lock().expect("acks lock");
        a.0 += 1;
        a.1 = Some(Arc::new(msg.to_vec()));
        a.2 = self.id;
        Ok(())
    }
}

impl ActorEnd for InProcEnd {
    fn send_transition(
        &mut self,
        len: usize,
        fill: &mut dyn FnMut(&mut [u8]),
        deadline: Duration,
    ) -> Result<(), TransportError> {
        self.inner.transitions.push(filled(len, fill), self.inner.depth, deadline)
    }
    fn newest_weights(&mut self, f: &mut dyn FnMut(&[u8])) -> Result<bool, TransportError> {
        Ok(self.newest().map(|w| f(&w)).is_some())
    }
    fn newest_acks(&mut self, f: &mut dyn FnMut(&[u8])) -> Result<bool, TransportError> {
        let a = {
            let a = self.inner.acks.lock().expect("acks lock");
            if a.0 > self.acks_seen {
                self.acks_seen = a.0;
                self.acks_source = a.2;
                a.1.clone()
            } else {
                None
            }
        };
        Ok(a.map(|m| f(&m)).is_some())
    }
    fn acks_source(&self) -> u128 {
        self.acks_source
    }
}

impl LearnerEnd for InProcEnd {
    fn send_request(&mut self, msg: &[u8], deadline: Duration) -> Result<(), TransportError> {
        self.inner.requests.push(msg.to_vec(), self.inner.depth, deadline)
    }
    fn recv_response(&mut self, f: &mut dyn FnMut(&[u8])) -> Result<bool, TransportError> {
        Ok(self.inner.responses.pop().map(|m| f(&m)).is_some())
    }
    fn send_priorities(&mut self, msg: &[u8], deadline: Duration) -> Result<(), TransportError> {
        self.inner.priorities.push(msg.to_vec(), self.inner.depth, deadline)
    }
    fn publish_weights(&mut self, len: usize, fill: &mut dyn FnMut(&mut [u8])) -> Result<(), TransportError> {
        let mut w = self.inner.weights.lock().expect("weights lock");
        w.0 += 1;
        w.1 = Some(Arc::new(filled(len, fill)));
        Ok(())
    }
}

// ---------------------------------------------------------------------------------------------
// iceoryx2 transport

pub use ipc_impl::{Ipc, IpcActor, IpcLearner, IpcRelay, IpcServer, cleanup_dead_nodes};

mod ipc_impl {
    use super::*;
    use iceoryx2::port::publisher::Publisher;
    use iceoryx2::port::subscriber::Subscriber;
    use iceoryx2::port::{BackpressureAction, BackpressureInfo};
    use iceoryx2::prelude::*;
    use iceoryx2::service::port_factory::PortFactory as _;
    use iceoryx2::service::port_factory::publish_subscribe::PortFactory;

    type Pub = Publisher<ipc::Service, [u8], ()>;
    type Sub = Subscriber<ipc::Service, [u8], ()>;
    type Factory = PortFactory<ipc::Service, [u8], ()>;

    /// iceoryx2 shared-memory transport under a per-run service prefix.
    #[derive(Debug, Clone)]
    pub struct Ipc {
        prefix: String,
        depth: usize,
        max_transition: usize,
        initial_response: usize,
        deadline: Duration,
    }

    impl Ipc {
        /// Services named `<prefix>/transitions` etc.; `max_points` sizes the transition payload.
        pub fn new(prefix: &str, cfg: &ReplayConfig, max_points: usize) -> Self {
            Ipc {
                prefix: prefix.to_string(),
                depth: cfg.queue_depth as usize,
                max_transition: common::wire::transition_len(&[max_points as u32, max_points as u32]),
                initial_response: common::wire::batch_response_len(32, max_points),
                deadline: Duration::from_millis(cfg.deadline_ms),
            }
        }
        /// The service-name prefix.
        pub fn prefix(&self) -> &str {
            &self.prefix
        }
        fn node(&self) -> Result<Node<ipc::Service>, TransportError> {
            // iceoryx2 warns on stderr that it runs without a config file: expected here.
            static QUIET: std::sync::Once = std::sync::Once::new();
            QUIET.call_once(|| set_log_level_from_env_or(LogLevel::Error));
            let node = NodeBuilder::new()
                .signal_handling_mode(SignalHandlingMode::Disabled)
                .create::<ipc::Service>()
                .map_err(|e| err("create node", &self.prefix, e))?;
            // Resources of processes that died (SIGKILL) are removed when a node is created.
            node.try_cleanup_dead_nodes();
            Ok(node)
        }
        fn service(&self, node: &Node<ipc::Service>, what: &str) -> Result<(Factory, String), TransportError> {
            let name = format!("{}/{what}", self.prefix);
            let sn: ServiceName = name.as_str().try_into().map_err(|e| err("service name", &name, e))?;
            let b = node.service_builder(&sn).publish_subscribe::<[u8]>();
            let b = match what {
                "weights" | "acks" => b.history_size(1).subscriber_max_buffer_size(1).enable_safe_overflow(true),
                "batch_request" | "batch_response" => {
                    b.history_size(0).subscriber_max_buffer_size(16).enable_safe_overflow(false)
                }
                _ => b.history_size(0).subscriber_max_buffer_size(self.depth).enable_safe_overflow(false),
            };
            let f = b
                .max_publishers(256)
                .max_subscribers(256)
                .max_nodes(512)
                .subscriber_max_borrowed_samples(4)
                .open_or_create()
                .map_err(|e| err("open service", &name, e))?;
            Ok((f, name))
        }
        fn publisher(
            &self,
            f: &Factory,
            name: &str,
            initial_len: usize,
            lossless: bool,
        ) -> Result<Pub, TransportError> {
            let deadline = self.deadline;
            let b = f
                .publisher_builder()
                .initial_max_slice_len(initial_len)
                .allocation_strategy(AllocationStrategy::PowerOfTwo);
            let b = if lossless {
                b.backpressure_strategy(BackpressureStrategy::RetryUntilDelivered).set_backpressure_handler(
                    move |info: &BackpressureInfo| {
                        if info.elapsed_time < deadline {
                            BackpressureAction::Retry
                        } else {
                            BackpressureAction::DiscardDataAndFail
                        }
                    },
                )
            } else {
                b.backpressure_strategy(BackpressureStrategy::DiscardData).override_sample_preallocation(|v| v.min(4))
            };
            b.create().map_err(|e| err("create publisher", name, e))
        }
        fn subscriber(&self, f: &Factory, name: &str, buffer: usize) -> Result<Sub, TransportError> {
            f.subscriber_builder().buffer_size(buffer).create().map_err(|e| err("create subscriber", name, e))
        }
    }

    fn err(op: &'static str, service: &str, e: impl std::fmt::Debug) -> TransportError {
        TransportError::Ipc { op, service: service.to_string(), message: format!("{e:?}") }
    }

    /// Removes the iceoryx2 resources of dead processes (what a new node also does); returns
    /// (cleaned, failed).
    pub fn cleanup_dead_nodes() -> Result<(u64, u64), TransportError> {
        set_log_level_from_env_or(LogLevel::Error);
        let node = NodeBuilder::new()
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<ipc::Service>()
            .map_err(|e| err("create node", "-", e))?;
        let s = node.try_cleanup_dead_nodes();
        Ok((s.cleanups, s.failed_cleanups))
    }

    /// Lossless send: waits for a receiver to be connected, retries a delivery to nobody, and
    /// gives up with [`TransportError::Timeout`] at the deadline (the backpressure handler
    /// enforces it while a receiver's queue is full).
    fn send_lossless(
        p: &Pub,
        f: &Factory,
        name: &str,
        len: usize,
        fill: &mut dyn FnMut(&mut [u8]),
        deadline: Duration,
    ) -> Result<(), TransportError> {
        let start = Instant::now();
        let mut spins = 0;
        loop {
            if f.dynamic_config().number_of_subscribers() > 0 {
                let mut s = p.loan_slice_uninit(len).map_err(|e| err("loan", name, e))?;
                let buf = s.payload_mut();
                // SAFETY: `fill` writes every byte of the buffer before it is read (its contract,
                // checked by the wire writers' length assertions); u8 has no invalid values.
                let bytes = unsafe { &mut *(buf as *mut [std::mem::MaybeUninit<u8>] as *mut [u8]) };
                fill(bytes);
                // SAFETY: fully written above.
                let s = unsafe { s.assume_init() };
                match s.send() {
                    Ok(n) if n > 0 => return Ok(()),
                    Ok(_) => {} // no receiver connected at this instant: retry
                    Err(e) => {
                        if start.elapsed() >= deadline {
                            return Err(TransportError::Timeout(deadline));
                        }
                        return Err(err("send", name, e));
                    }
                }
            }
            if start.elapsed() >= deadline {
                return Err(TransportError::Timeout(deadline));
            }
            idle(&mut spins);
        }
    }

    /// Publishes a copy of `msg` (newest-only services: nobody connected is not an error).
    fn publish_copy(p: &Pub, name: &str, msg: &[u8]) -> Result<(), TransportError> {
        let s = p.loan_slice_uninit(msg.len()).map_err(|e| err("loan", name, e))?;
        s.write_from_slice(msg).send().map_err(|e| err("send", name, e))?;
        Ok(())
    }

    fn recv(s: &Sub, name: &str, f: &mut dyn FnMut(&[u8])) -> Result<bool, TransportError> {
        match s.receive().map_err(|e| err("receive", name, e))? {
            Some(sample) => {
                f(sample.payload());
                Ok(true)
            }
            None => Ok(false),
        }
    }

    /// The server's iceoryx2 end.
    pub struct IpcServer {
        _node: Node<ipc::Service>,
        names: [String; 6],
        transitions: Sub,
        requests: Sub,
        responses: Pub,
        responses_f: Factory,
        priorities: Sub,
        weights: Sub,
        acks: Pub,
        _factories: Vec<Factory>,
    }

    impl std::fmt::Debug for IpcServer {
        fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
            write!(f, "IpcServer({})", self.names[0])
        }
    }

    /// An actor's iceoryx2 end.
    pub struct IpcActor {
        _node: Node<ipc::Service>,
        names: [String; 3],
        transitions: Pub,
        transitions_f: Factory,
        weights: Sub,
        _weights_f: Factory,
        acks: Sub,
        _acks_f: Factory,
        acks_source: u128,
    }

    /// The learner's iceoryx2 end.
    pub struct IpcLearner {
        _node: Node<ipc::Service>,
        names: [String; 4],
        requests: Pub,
        requests_f: Factory,
        responses: Sub,
        _responses_f: Factory,
        priorities: Pub,
        priorities_f: Factory,
        weights: Pub,
        _weights_f: Factory,
    }

    /// The actor-facing half of a host's services with no replay server or learner behind it:
    /// what an actor host's bridge uses to take its actors' transitions and to hand them weights
    /// and acknowledgements that arrived from another host.
    pub struct IpcRelay {
        _node: Node<ipc::Service>,
        names: [String; 3],
        transitions: Sub,
        weights: Pub,
        acks: Pub,
        _factories: Vec<Factory>,
    }

    impl std::fmt::Debug for IpcRelay {
        fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
            write!(f, "IpcRelay({})", self.names[0])
        }
    }

    impl Ipc {
        /// Makes the relay end (one per host, in place of the server and the learner).
        pub fn relay_end(&self) -> Result<IpcRelay, TransportError> {
            let node = self.node()?;
            let (tf, tn) = self.service(&node, "transitions")?;
            let (wf, wn) = self.service(&node, "weights")?;
            let (af, an) = self.service(&node, "acks")?;
            Ok(IpcRelay {
                transitions: self.subscriber(&tf, &tn, self.depth)?,
                weights: self.publisher(&wf, &wn, 4096, false)?,
                acks: self.publisher(&af, &an, 4096, false)?,
                _factories: vec![tf, wf, af],
                names: [tn, wn, an],
                _node: node,
            })
        }
    }

    impl IpcRelay {
        /// Calls `f` with the next transition message of a local actor, if any.
        pub fn recv_transition(&mut self, f: &mut dyn FnMut(&[u8])) -> Result<bool, TransportError> {
            recv(&self.transitions, &self.names[0], f)
        }
        /// Publishes a weights message to the local actors (newest only).
        pub fn publish_weights(&mut self, msg: &[u8]) -> Result<(), TransportError> {
            publish_copy(&self.weights, &self.names[1], msg)
        }
        /// Publishes an acknowledgement table to the local actors (newest only).
        pub fn publish_acks(&mut self, msg: &[u8]) -> Result<(), TransportError> {
            publish_copy(&self.acks, &self.names[2], msg)
        }
    }

    impl Transport for Ipc {
        type Server = IpcServer;
        type Actor = IpcActor;
        type Learner = IpcLearner;
        fn server_end(&self) -> Result<IpcServer, TransportError> {
            let node = self.node()?;
            let (tf, tn) = self.service(&node, "transitions")?;
            let (qf, qn) = self.service(&node, "batch_request")?;
            let (rf, rn) = self.service(&node, "batch_response")?;
            let (pf, pn) = self.service(&node, "priorities")?;
            let (wf, wn) = self.service(&node, "weights")?;
            let (af, an) = self.service(&node, "acks")?;
            Ok(IpcServer {
                acks: self.publisher(&af, &an, 4096, false)?,
                transitions: self.subscriber(&tf, &tn, self.depth)?,
                requests: self.subscriber(&qf, &qn, 16)?,
                responses: self.publisher(&rf, &rn, self.initial_response, true)?,
                priorities: self.subscriber(&pf, &pn, self.depth)?,
                weights: self.subscriber(&wf, &wn, 1)?,
                responses_f: rf,
                _factories: vec![tf, qf, pf, wf, af],
                names: [tn, qn, rn, pn, wn, an],
                _node: node,
            })
        }
        fn actor_end(&self) -> Result<IpcActor, TransportError> {
            let node = self.node()?;
            let (tf, tn) = self.service(&node, "transitions")?;
            let (wf, wn) = self.service(&node, "weights")?;
            let (af, an) = self.service(&node, "acks")?;
            Ok(IpcActor {
                transitions: self.publisher(&tf, &tn, self.max_transition, true)?,
                weights: self.subscriber(&wf, &wn, 1)?,
                acks: self.subscriber(&af, &an, 1)?,
                transitions_f: tf,
                _weights_f: wf,
                _acks_f: af,
                acks_source: 0,
                names: [tn, wn, an],
                _node: node,
            })
        }
        fn learner_end(&self) -> Result<IpcLearner, TransportError> {
            let node = self.node()?;
            let (qf, qn) = self.service(&node, "batch_request")?;
            let (rf, rn) = self.service(&node, "batch_response")?;
            let (pf, pn) = self.service(&node, "priorities")?;
            let (wf, wn) = self.service(&node, "weights")?;
            Ok(IpcLearner {
                requests: self.publisher(&qf, &qn, 64, true)?,
                responses: self.subscriber(&rf, &rn, 16)?,
                priorities: self.publisher(&pf, &pn, 16 + 24 * 1024, true)?,
                weights: self.publisher(&wf, &wn, 4096, false)?,
                requests_f: qf,
                _responses_f: rf,
                priorities_f: pf,
                _weights_f: wf,
                names: [qn, rn, pn, wn],
                _node: node,
            })
        }
        fn describe(&self) -> String {
            format!("iceoryx2 services {}/*", self.prefix)
        }
    }

    impl ServerEnd for IpcServer {
        fn recv_transition(&mut self, f: &mut dyn FnMut(&[u8])) -> Result<bool, TransportError> {
            recv(&self.transitions, &self.names[0], f)
        }
        fn has_transition(&mut self) -> bool {
            self.transitions.has_samples().unwrap_or(false)
        }
        fn recv_request(&mut self) -> Result<Option<Vec<u8>>, TransportError> {
            let mut out = None;
            recv(&self.requests, &self.names[1], &mut |b| out = Some(b.to_vec()))?;
            Ok(out)
        }
        fn send_response(
            &mut self,
            len: usize,
            fill: &mut dyn FnMut(&mut [u8]),
            deadline: Duration,
        ) -> Result<(), TransportError> {
            send_lossless(&self.responses, &self.responses_f, &self.names[2], len, fill, deadline)
        }
        fn recv_priorities(&mut self, f: &mut dyn FnMut(&[u8])) -> Result<bool, TransportError> {
            recv(&self.priorities, &self.names[3], f)
        }
        fn newest_weights_version(&mut self) -> Result<Option<u64>, TransportError> {
            let mut v = None;
            while recv(&self.weights, &self.names[4], &mut |b| {
                if let Ok(h) = common::wire::decode_weights_header(b) {
                    v = Some(v.unwrap_or(0).max(h.version));
                }
            })? {}
            Ok(v)
        }
        fn publish_acks(&mut self, msg: &[u8]) -> Result<(), TransportError> {
            publish_copy(&self.acks, &self.names[5], msg)
        }
    }

    impl ActorEnd for IpcActor {
        fn send_transition(
            &mut self,
            len: usize,
            fill: &mut dyn FnMut(&mut [u8]),
            deadline: Duration,
        ) -> Result<(), TransportError> {
            if len > self.transitions.initial_max_slice_len() {
                return Err(TransportError::TooLarge { len, max: self.transitions.initial_max_slice_len() });
            }
            send_lossless(&self.transitions, &self.transitions_f, &self.names[0], len, fill, deadline)
        }
        fn newest_weights(&mut self, f: &mut dyn FnMut(&[u8])) -> Result<bool, TransportError> {
            let mut last = None;
            while let Some(s) = self.weights.receive().map_err(|e| err("receive", &self.names[1], e))? {
                last = Some(s);
            }
            Ok(last.map(|s| f(s.payload())).is_some())
        }
        fn newest_acks(&mut self, f: &mut dyn FnMut(&[u8])) -> Result<bool, TransportError> {
            let mut last = None;
            while let Some(s) = self.acks.receive().map_err(|e| err("receive", &self.names[2], e))? {
                last = Some(s);
            }
            if let Some(s) = &last {
                self.acks_source = s.header().publisher_id().value();
            }
            Ok(last.map(|s| f(s.payload())).is_some())
        }
        fn acks_source(&self) -> u128 {
            self.acks_source
        }
    }

    impl LearnerEnd for IpcLearner {
        fn send_request(&mut self, msg: &[u8], deadline: Duration) -> Result<(), TransportError> {
            send_lossless(
                &self.requests,
                &self.requests_f,
                &self.names[0],
                msg.len(),
                &mut |b| b.copy_from_slice(msg),
                deadline,
            )
        }
        fn recv_response(&mut self, f: &mut dyn FnMut(&[u8])) -> Result<bool, TransportError> {
            recv(&self.responses, &self.names[1], f)
        }
        fn send_priorities(&mut self, msg: &[u8], deadline: Duration) -> Result<(), TransportError> {
            send_lossless(
                &self.priorities,
                &self.priorities_f,
                &self.names[2],
                msg.len(),
                &mut |b| b.copy_from_slice(msg),
                deadline,
            )
        }
        fn publish_weights(&mut self, len: usize, fill: &mut dyn FnMut(&mut [u8])) -> Result<(), TransportError> {
            let mut s = self.weights.loan_slice_uninit(len).map_err(|e| err("loan", &self.names[3], e))?;
            let buf = s.payload_mut();
            // SAFETY: as in send_lossless.
            let bytes = unsafe { &mut *(buf as *mut [std::mem::MaybeUninit<u8>] as *mut [u8]) };
            fill(bytes);
            // SAFETY: fully written above.
            let s = unsafe { s.assume_init() };
            s.send().map_err(|e| err("send", &self.names[3], e))?;
            Ok(())
        }
    }
}
