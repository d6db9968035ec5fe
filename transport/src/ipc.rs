//! The iceoryx2 transport: one service per [`Service`] under the run's prefix, `[u8]` slice
//! payloads written in place (an actor encodes a transition straight into the loaned sample).
//! Each end holds its ports as [`In`] (a subscriber) and [`Out`] (a publisher), each knowing its
//! service's name for errors; lossless sends wait for a subscriber and retry until their deadline.

use std::time::{Duration, Instant};

use common::config::ReplayConfig;

use super::{
    ActorEnd, InferenceClientEnd, InferenceServerEnd, LearnerEnd, ServerEnd, Transport, TransportError, sender_poller,
};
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
    max_request: usize,
    initial_response: usize,
    deadline: Duration,
}

impl Ipc {
    /// The services of the run in `dir` under its config `cfg`: what every process of a run opens.
    pub fn of_run(dir: &common::run::RunDir, cfg: &common::config::Config) -> Self {
        Ipc::new(&dir.service_prefix(cfg), &cfg.replay, cfg.cloud.max_points)
    }

    /// Services named `<prefix>/transitions` etc.; `max_points` sizes the transition payload.
    pub fn new(prefix: &str, cfg: &ReplayConfig, max_points: usize) -> Self {
        Ipc {
            prefix: prefix.to_string(),
            depth: cfg.queue_depth as usize,
            max_transition: crate::wire::transition_len(&[max_points as u32, max_points as u32]),
            max_request: crate::wire::inference_request_len(max_points),
            initial_response: crate::wire::batch_response_len(32, max_points),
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
            .config(user_config()?)
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<ipc::Service>()
            .map_err(|e| err("create node", &self.prefix, e))?;
        // Resources of processes that died (SIGKILL) are removed when a node is created.
        node.try_cleanup_dead_nodes();
        Ok(node)
    }
    fn service(&self, node: &Node<ipc::Service>, service: Service) -> Result<(Factory, String), TransportError> {
        let name = format!("{}/{}", self.prefix, service.suffix());
        let sn: ServiceName = name.as_str().try_into().map_err(|e| err("service name", &name, e))?;
        let b = node.service_builder(&sn).publish_subscribe::<[u8]>();
        let b = match service {
            Service::Weights | Service::Acks => {
                b.history_size(1).subscriber_max_buffer_size(1).enable_safe_overflow(true)
            }
            Service::BatchRequest => b.history_size(0).subscriber_max_buffer_size(16).enable_safe_overflow(false),
            // The learner has one request out at a time and reads its answer at once; another
            // subscriber that never reads (a stuck or foreign process) loses its oldest instead of
            // holding up every answer until the deadline.
            Service::BatchResponse => {
                b.history_size(0).subscriber_max_buffer_size(RESPONSES_HELD).enable_safe_overflow(true)
            }
            Service::Transitions | Service::Priorities | Service::InferenceRequest => {
                b.history_size(0).subscriber_max_buffer_size(self.depth).enable_safe_overflow(false)
            }
            // Every actor reads every response (and keeps its own): a slow one loses its oldest.
            Service::InferenceResponse => {
                b.history_size(0).subscriber_max_buffer_size(RESPONSE_BUFFER).enable_safe_overflow(true)
            }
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
    /// A publisher on `service` whose samples start at `initial_len` bytes; `lossless`: retry a
    /// full receiver until the deadline, else drop (newest-only services).
    fn output(
        &self,
        node: &Node<ipc::Service>,
        service: Service,
        initial_len: usize,
        lossless: bool,
    ) -> Result<Out, TransportError> {
        let (f, name) = self.service(node, service)?;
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
        } else if service == Service::BatchResponse {
            // Samples for a few subscribers' buffers and borrows (a batch is large: never one per
            // possible subscriber).
            b.backpressure_strategy(BackpressureStrategy::DiscardData)
                .override_sample_preallocation(|v| v.min(4 * (RESPONSES_HELD + 4) + 2))
        } else {
            b.backpressure_strategy(BackpressureStrategy::DiscardData).override_sample_preallocation(|v| v.min(4))
        };
        let port = b.create().map_err(|e| err("create publisher", &name, e))?;
        Ok(Out { port, factory: f, name })
    }
    /// A subscriber on `service` holding up to `buffer` samples.
    fn input(&self, node: &Node<ipc::Service>, service: Service, buffer: usize) -> Result<In, TransportError> {
        let (f, name) = self.service(node, service)?;
        let port =
            f.subscriber_builder().buffer_size(buffer).create().map_err(|e| err("create subscriber", &name, e))?;
        Ok(In { port, _factory: f, name })
    }
}

/// Inference responses an actor's subscriber holds (every actor reads every response; the
/// oldest go first when it does not read). An actor taken off the CPU right after its request
/// loses its own answer once this many others' answers arrive after it, and then fails on its
/// timeout: with 64 (~90 ms of answers at the ~700/s of eight actors) that happened within a
/// minute of `bench-system --actors 8 --inference central` with the rate limiter off on two
/// cores. 256 is ~0.4 s there; the publisher preallocates this many 64-byte samples per possible
/// subscriber.
const RESPONSE_BUFFER: usize = 256;

/// Batch responses a learner's subscriber holds: it has one request out at a time.
const RESPONSES_HELD: usize = 2;

/// The services of a run, each named `<prefix>/<suffix>`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Service {
    /// Actors → server, many publishers, lossless.
    Transitions,
    /// Learner → server, lossless.
    BatchRequest,
    /// Server → learner, lossless.
    BatchResponse,
    /// Learner → server, lossless.
    Priorities,
    /// Learner → everyone, history 1, safe overflow: newest only.
    Weights,
    /// Server → actors, newest only: how far each actor stream has been received.
    Acks,
    /// Actors → the central inference service, many publishers, lossless.
    InferenceRequest,
    /// The inference service → every actor, safe overflow (never blocks the service).
    InferenceResponse,
}

impl Service {
    /// The last part of the service's name.
    pub fn suffix(self) -> &'static str {
        match self {
            Service::Transitions => "transitions",
            Service::BatchRequest => "batch_request",
            Service::BatchResponse => "batch_response",
            Service::Priorities => "priorities",
            Service::Weights => "weights",
            Service::Acks => "acks",
            Service::InferenceRequest => "inference_request",
            Service::InferenceResponse => "inference_response",
        }
    }
}

/// A subscriber and the name of its service (the port factory is kept alive with it).
struct In {
    port: Sub,
    _factory: Factory,
    name: String,
}

impl In {
    /// Calls `f` with the next sample, if any; returns whether there was one.
    fn recv(&self, f: &mut dyn FnMut(&[u8])) -> Result<bool, TransportError> {
        match self.port.receive().map_err(|e| err("receive", &self.name, e))? {
            Some(sample) => {
                f(sample.payload());
                Ok(true)
            }
            None => Ok(false),
        }
    }

    /// The newest sample waiting, the older ones dropped (newest-only services).
    fn newest(&self) -> Result<Option<iceoryx2::sample::Sample<ipc::Service, [u8], ()>>, TransportError> {
        let mut last = None;
        while let Some(s) = self.port.receive().map_err(|e| err("receive", &self.name, e))? {
            last = Some(s);
        }
        Ok(last)
    }
}

/// A publisher, its service's port factory (which tells whether anyone subscribed) and its name.
struct Out {
    port: Pub,
    factory: Factory,
    name: String,
}

fn err(op: &'static str, service: &str, e: impl std::fmt::Debug) -> TransportError {
    TransportError::Ipc { op, service: service.to_string(), message: format!("{e:?}") }
}

/// The iceoryx2 root directory of the user this process runs as: `/tmp/iceoryx2-<uid>/`.
///
/// iceoryx2's default root, `/tmp/iceoryx2/`, is one directory for every user of a machine
/// (created 0750 by whoever comes first, so the others either cannot use it or share node and
/// service records with its owner's group), and its default `/dev/shm` prefix `iox2_` lets two
/// users' segments of the same service name collide. Every pointseek process uses this root
/// instead (0700, this user's own) and the prefix `iox2_<uid>_`.
pub fn user_root() -> std::path::PathBuf {
    // SAFETY: geteuid has no preconditions and cannot fail.
    let uid = unsafe { libc::geteuid() };
    std::path::PathBuf::from(format!("/tmp/iceoryx2-{uid}"))
}

/// Makes `dir` (0700) if it is missing and checks that it is a real directory (not a link)
/// owned by `uid` that no other user can write to or list: one made by someone else (a
/// neighbour squatting the name) is refused, not used.
pub fn ensure_private_dir(dir: &std::path::Path, uid: u32) -> Result<(), TransportError> {
    use std::os::unix::fs::{DirBuilderExt, MetadataExt, PermissionsExt};
    let fail = |message: String| TransportError::IpcRoot { path: dir.display().to_string(), message };
    match std::fs::DirBuilder::new().mode(0o700).create(dir) {
        Ok(()) => {}
        Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {}
        Err(e) => return Err(fail(format!("cannot create it: {e}"))),
    }
    let meta = std::fs::symlink_metadata(dir).map_err(|e| fail(format!("cannot stat it: {e}")))?;
    if !meta.file_type().is_dir() {
        return Err(fail("it is not a directory (a link or a file is not used)".into()));
    }
    if meta.uid() != uid {
        return Err(fail(format!(
            "it belongs to uid {}, not to this user (uid {uid}): remove it or ask its owner",
            meta.uid()
        )));
    }
    let mode = meta.permissions().mode() & 0o777;
    if mode & 0o077 != 0 {
        // Ours: tighten it (a directory made by an older build or by hand).
        std::fs::set_permissions(dir, std::fs::Permissions::from_mode(0o700))
            .map_err(|e| fail(format!("its mode is {mode:o} and cannot be made 0700: {e}")))?;
    }
    Ok(())
}

/// The iceoryx2 config every node of this process is made with: [`user_root`] and the
/// per-user prefix; checked once per process.
fn user_config() -> Result<&'static iceoryx2::config::Config, TransportError> {
    static CONFIG: std::sync::OnceLock<Result<iceoryx2::config::Config, TransportError>> = std::sync::OnceLock::new();
    CONFIG
        .get_or_init(|| {
            // SAFETY: geteuid has no preconditions and cannot fail.
            let uid = unsafe { libc::geteuid() };
            let root = user_root();
            ensure_private_dir(&root, uid)?;
            let bad = |message: String| TransportError::IpcRoot { path: root.display().to_string(), message };
            let mut cfg = iceoryx2::config::Config::global_config().clone();
            let path = iceoryx2::prelude::Path::new(format!("{}/", root.display()).as_bytes())
                .map_err(|e| bad(format!("not an iceoryx2 path: {e:?}")))?;
            cfg.global.set_root_path(&path);
            cfg.global.prefix = iceoryx2::prelude::FileName::new(format!("iox2_{uid}_").as_bytes())
                .map_err(|e| bad(format!("not an iceoryx2 file prefix: {e:?}")))?;
            Ok(cfg)
        })
        .as_ref()
        .map_err(Clone::clone)
}

/// Removes the iceoryx2 resources of dead processes (what a new node also does); returns
/// (cleaned, failed).
pub fn cleanup_dead_nodes() -> Result<(u64, u64), TransportError> {
    set_log_level_from_env_or(LogLevel::Error);
    let node = NodeBuilder::new()
        .config(user_config()?)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(|e| err("create node", "-", e))?;
    let s = node.try_cleanup_dead_nodes();
    Ok((s.cleanups, s.failed_cleanups))
}

impl Out {
    /// Lossless send: waits for a receiver to be connected, retries a delivery to nobody, and
    /// gives up with [`TransportError::Timeout`] at the deadline (the backpressure handler
    /// enforces it while a receiver's queue is full).
    fn send_lossless(
        &self,
        len: usize,
        fill: &mut dyn FnMut(&mut [u8]),
        deadline: Duration,
    ) -> Result<(), TransportError> {
        let (p, f, name) = (&self.port, &self.factory, self.name.as_str());
        let start = Instant::now();
        let mut poll = sender_poller();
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
            poll.wait();
        }
    }

    /// Publishes a copy of `msg` (newest-only services: nobody connected is not an error).
    fn publish_copy(&self, msg: &[u8]) -> Result<(), TransportError> {
        let s = self.port.loan_slice_uninit(msg.len()).map_err(|e| err("loan", &self.name, e))?;
        s.write_from_slice(msg).send().map_err(|e| err("send", &self.name, e))?;
        Ok(())
    }
}

/// The server's iceoryx2 end.
pub struct IpcServer {
    _node: Node<ipc::Service>,
    transitions: In,
    requests: In,
    responses: Out,
    priorities: In,
    weights: In,
    acks: Out,
}

impl std::fmt::Debug for IpcServer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "IpcServer({})", self.transitions.name)
    }
}

/// An actor's iceoryx2 end.
pub struct IpcActor {
    _node: Node<ipc::Service>,
    transitions: Out,
    weights: In,
    acks: In,
    acks_source: u128,
}

/// The learner's iceoryx2 end.
pub struct IpcLearner {
    _node: Node<ipc::Service>,
    requests: Out,
    responses: In,
    priorities: Out,
    weights: Out,
}

/// The central inference service's iceoryx2 end.
pub struct IpcInferenceServer {
    _node: Node<ipc::Service>,
    requests: In,
    responses: Out,
    weights: In,
}

/// An actor's iceoryx2 end of central inference.
pub struct IpcInferenceClient {
    _node: Node<ipc::Service>,
    requests: Out,
    responses: In,
}

/// The actor-facing half of a host's services with no replay server or learner behind it:
/// what an actor host's bridge uses to take its actors' transitions and to hand them weights
/// and acknowledgements that arrived from another host.
pub struct IpcRelay {
    _node: Node<ipc::Service>,
    transitions: In,
    weights: Out,
    acks: Out,
}

impl std::fmt::Debug for IpcRelay {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "IpcRelay({})", self.transitions.name)
    }
}

impl Ipc {
    /// Makes the relay end (one per host, in place of the server and the learner).
    pub fn relay_end(&self) -> Result<IpcRelay, TransportError> {
        let node = self.node()?;
        Ok(IpcRelay {
            transitions: self.input(&node, Service::Transitions, self.depth)?,
            weights: self.output(&node, Service::Weights, 4096, false)?,
            acks: self.output(&node, Service::Acks, 4096, false)?,
            _node: node,
        })
    }
}

impl IpcRelay {
    /// Calls `f` with the next transition message of a local actor, if any.
    pub fn recv_transition(&mut self, f: &mut dyn FnMut(&[u8])) -> Result<bool, TransportError> {
        self.transitions.recv(f)
    }
    /// Publishes a weights message to the local actors (newest only).
    pub fn publish_weights(&mut self, msg: &[u8]) -> Result<(), TransportError> {
        self.weights.publish_copy(msg)
    }
    /// Publishes an acknowledgement table to the local actors (newest only).
    pub fn publish_acks(&mut self, msg: &[u8]) -> Result<(), TransportError> {
        self.acks.publish_copy(msg)
    }
}

impl Transport for Ipc {
    type Server = IpcServer;
    type Actor = IpcActor;
    type Learner = IpcLearner;
    type InferenceServer = IpcInferenceServer;
    type InferenceClient = IpcInferenceClient;
    fn inference_server_end(&self) -> Result<IpcInferenceServer, TransportError> {
        let node = self.node()?;
        // Fixed-size responses, and samples preallocated for every subscriber's full buffer (the
        // newest-only publishers' 4 would run out: up to RESPONSE_BUFFER per actor are in flight).
        let (f, name) = self.service(&node, Service::InferenceResponse)?;
        let port = f
            .publisher_builder()
            .initial_max_slice_len(size_of::<crate::wire::InferenceResponse>())
            .allocation_strategy(AllocationStrategy::Static)
            .backpressure_strategy(BackpressureStrategy::DiscardData)
            .create()
            .map_err(|e| err("create publisher", &name, e))?;
        Ok(IpcInferenceServer {
            requests: self.input(&node, Service::InferenceRequest, self.depth)?,
            responses: Out { port, factory: f, name },
            weights: self.input(&node, Service::Weights, 1)?,
            _node: node,
        })
    }
    fn inference_client_end(&self) -> Result<IpcInferenceClient, TransportError> {
        let node = self.node()?;
        Ok(IpcInferenceClient {
            requests: self.output(&node, Service::InferenceRequest, self.max_request, true)?,
            responses: self.input(&node, Service::InferenceResponse, RESPONSE_BUFFER)?,
            _node: node,
        })
    }
    fn server_end(&self) -> Result<IpcServer, TransportError> {
        let node = self.node()?;
        Ok(IpcServer {
            acks: self.output(&node, Service::Acks, 4096, false)?,
            transitions: self.input(&node, Service::Transitions, self.depth)?,
            requests: self.input(&node, Service::BatchRequest, 16)?,
            responses: self.output(&node, Service::BatchResponse, self.initial_response, false)?,
            priorities: self.input(&node, Service::Priorities, self.depth)?,
            weights: self.input(&node, Service::Weights, 1)?,
            _node: node,
        })
    }
    fn actor_end(&self) -> Result<IpcActor, TransportError> {
        let node = self.node()?;
        Ok(IpcActor {
            transitions: self.output(&node, Service::Transitions, self.max_transition, true)?,
            weights: self.input(&node, Service::Weights, 1)?,
            acks: self.input(&node, Service::Acks, 1)?,
            acks_source: 0,
            _node: node,
        })
    }
    fn learner_end(&self) -> Result<IpcLearner, TransportError> {
        let node = self.node()?;
        Ok(IpcLearner {
            requests: self.output(&node, Service::BatchRequest, 64, true)?,
            responses: self.input(&node, Service::BatchResponse, RESPONSES_HELD)?,
            priorities: self.output(&node, Service::Priorities, 16 + 24 * 1024, true)?,
            weights: self.output(&node, Service::Weights, 4096, false)?,
            _node: node,
        })
    }
    fn describe(&self) -> String {
        format!("iceoryx2 services {}/*", self.prefix)
    }
}

impl ServerEnd for IpcServer {
    fn recv_transition(&mut self, f: &mut dyn FnMut(&[u8])) -> Result<bool, TransportError> {
        self.transitions.recv(f)
    }
    fn has_transition(&mut self) -> bool {
        self.transitions.port.has_samples().unwrap_or(false)
    }
    fn recv_request(&mut self) -> Result<Option<Vec<u8>>, TransportError> {
        let mut out = None;
        self.requests.recv(&mut |b| out = Some(b.to_vec()))?;
        Ok(out)
    }
    fn send_response(
        &mut self,
        len: usize,
        fill: &mut dyn FnMut(&mut [u8]),
        deadline: Duration,
    ) -> Result<(), TransportError> {
        self.responses.send_lossless(len, fill, deadline)
    }
    fn recv_priorities(&mut self, f: &mut dyn FnMut(&[u8])) -> Result<bool, TransportError> {
        self.priorities.recv(f)
    }
    fn newest_weights_version(&mut self) -> Result<Option<u64>, TransportError> {
        let mut v = None;
        while self.weights.recv(&mut |b| {
            if let Ok(h) = crate::wire::decode_weights_header(b) {
                v = Some(v.unwrap_or(0).max(h.version));
            }
        })? {}
        Ok(v)
    }
    fn publish_acks(&mut self, msg: &[u8]) -> Result<(), TransportError> {
        self.acks.publish_copy(msg)
    }
}

impl ActorEnd for IpcActor {
    fn send_transition(
        &mut self,
        len: usize,
        fill: &mut dyn FnMut(&mut [u8]),
        deadline: Duration,
    ) -> Result<(), TransportError> {
        let max = self.transitions.port.initial_max_slice_len();
        if len > max {
            return Err(TransportError::TooLarge { len, max });
        }
        self.transitions.send_lossless(len, fill, deadline)
    }
    fn newest_weights(&mut self, f: &mut dyn FnMut(&[u8])) -> Result<bool, TransportError> {
        Ok(self.weights.newest()?.map(|s| f(s.payload())).is_some())
    }
    fn newest_acks(&mut self, f: &mut dyn FnMut(&[u8])) -> Result<bool, TransportError> {
        let last = self.acks.newest()?;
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
        self.requests.send_lossless(msg.len(), &mut |b| b.copy_from_slice(msg), deadline)
    }
    fn recv_response(&mut self, f: &mut dyn FnMut(&[u8])) -> Result<bool, TransportError> {
        self.responses.recv(f)
    }
    fn send_priorities(&mut self, msg: &[u8], deadline: Duration) -> Result<(), TransportError> {
        self.priorities.send_lossless(msg.len(), &mut |b| b.copy_from_slice(msg), deadline)
    }
    fn publish_weights(&mut self, len: usize, fill: &mut dyn FnMut(&mut [u8])) -> Result<(), TransportError> {
        let name = &self.weights.name;
        let mut s = self.weights.port.loan_slice_uninit(len).map_err(|e| err("loan", name, e))?;
        let buf = s.payload_mut();
        // SAFETY: as in `Out::send_lossless`.
        let bytes = unsafe { &mut *(buf as *mut [std::mem::MaybeUninit<u8>] as *mut [u8]) };
        fill(bytes);
        // SAFETY: fully written above.
        let s = unsafe { s.assume_init() };
        s.send().map_err(|e| err("send", name, e))?;
        Ok(())
    }
}

impl InferenceServerEnd for IpcInferenceServer {
    fn recv_request(&mut self, f: &mut dyn FnMut(&[u8])) -> Result<bool, TransportError> {
        self.requests.recv(f)
    }
    fn send_response(&mut self, msg: &[u8]) -> Result<(), TransportError> {
        self.responses.publish_copy(msg)
    }
    fn newest_weights(&mut self, f: &mut dyn FnMut(&[u8])) -> Result<bool, TransportError> {
        Ok(self.weights.newest()?.map(|s| f(s.payload())).is_some())
    }
}

impl InferenceClientEnd for IpcInferenceClient {
    fn send_request(
        &mut self,
        len: usize,
        fill: &mut dyn FnMut(&mut [u8]),
        deadline: Duration,
    ) -> Result<(), TransportError> {
        let max = self.requests.port.initial_max_slice_len();
        if len > max {
            return Err(TransportError::TooLarge { len, max });
        }
        self.requests.send_lossless(len, fill, deadline)
    }
    fn recv_response(&mut self, f: &mut dyn FnMut(&[u8])) -> Result<bool, TransportError> {
        self.responses.recv(f)
    }
}
