//! `transport`: how pointseek's processes talk (ARCHITECTURE.md, wire formats). Every process of a
//! run links this crate: the replay server, the actors, the learner, the inference service and
//! the bridge.
//!
//! - [`wire`]: the messages' byte layouts, one module per message, every decoder checking what it
//!   reads;
//! - the seam, here: the error, the ends' traits and [`Transport`]; the implementations in
//!   `inproc.rs` and `ipc.rs`;
//! - [`client`]: [`client::ActorClient`] and [`client::LearnerClient`], what actors and the learner
//!   code against; [`inference`]: [`inference::InferenceClient`], an actor's side of central
//!   inference (the service runs the network, so it lives in the learner crate);
//! - [`hosts`]: what the learner host's bridge tells the replay server about the actor hosts.
//!
//! Messages are the byte strings of [`wire`]. A [`Transport`] is a cheap, cloneable
//! description of where the queues are; each process (thread) makes the end it needs
//! ([`Transport::server_end`], [`Transport::actor_end`], [`Transport::learner_end`]) on the thread
//! that uses it. Implementations:
//!
//! - [`InProc`]: bounded in-memory queues, for tests and single-process runs;
//! - [`Ipc`]: iceoryx2 0.10 shared memory (`[u8]` slice payloads written in place: the actor
//!   encodes a transition straight into the loaned sample). Services, under the run's prefix
//!   `<replay.service_prefix>-<run name>-<hash of the run's canonical path>/`: `transitions` (many publishers → server, lossless,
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

use std::time::Duration;

pub mod client;
pub mod hosts;
pub mod inference;
mod inproc;
mod ipc;
pub mod wire;

pub use inproc::{InProc, InProcEnd};
pub use ipc::{
    Ipc, IpcActor, IpcInferenceClient, IpcInferenceServer, IpcLearner, IpcRelay, IpcServer, Service,
    cleanup_dead_nodes, ensure_private_dir, user_root,
};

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
    /// This user's iceoryx2 root directory cannot be used (see [`user_root`]).
    #[error("iceoryx2 root {path}: {message}")]
    IpcRoot {
        /// The directory.
        path: String,
        /// What is wrong with it.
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

/// The central inference service's end (`actors.inference = "central"`).
pub trait InferenceServerEnd {
    /// Calls `f` with the next inference request, if any.
    fn recv_request(&mut self, f: &mut dyn FnMut(&[u8])) -> Result<bool, TransportError>;
    /// Publishes a response to every client (each keeps those addressed to it); never blocks: a
    /// client that does not read loses its oldest unread responses, not the others theirs.
    fn send_response(&mut self, msg: &[u8]) -> Result<(), TransportError>;
    /// Calls `f` with the newest weights message if one arrived since the last call.
    fn newest_weights(&mut self, f: &mut dyn FnMut(&[u8])) -> Result<bool, TransportError>;
}

/// An actor's end of central inference.
pub trait InferenceClientEnd {
    /// Sends a request of `len` bytes written in place by `fill`; waits at most `deadline` for
    /// room (and for the service to be connected).
    fn send_request(
        &mut self,
        len: usize,
        fill: &mut dyn FnMut(&mut [u8]),
        deadline: Duration,
    ) -> Result<(), TransportError>;
    /// Calls `f` with the next response published since this end was made, if any (addressed to
    /// any client: the caller keeps its own).
    fn recv_response(&mut self, f: &mut dyn FnMut(&[u8])) -> Result<bool, TransportError>;
}

/// A transport: where the queues are. Ends are made on the thread that uses them.
pub trait Transport: Clone + Send + Sync + 'static {
    /// The server's end.
    type Server: ServerEnd;
    /// An actor's end.
    type Actor: ActorEnd;
    /// The learner's end.
    type Learner: LearnerEnd;
    /// The central inference service's end.
    type InferenceServer: InferenceServerEnd;
    /// An actor's end of central inference.
    type InferenceClient: InferenceClientEnd;
    /// Makes the server's end (one per transport).
    fn server_end(&self) -> Result<Self::Server, TransportError>;
    /// Makes an actor's end.
    fn actor_end(&self) -> Result<Self::Actor, TransportError>;
    /// Makes the learner's end.
    fn learner_end(&self) -> Result<Self::Learner, TransportError>;
    /// Makes the inference service's end (one per transport).
    fn inference_server_end(&self) -> Result<Self::InferenceServer, TransportError>;
    /// Makes an actor's inference end; it receives the responses published after it was made.
    fn inference_client_end(&self) -> Result<Self::InferenceClient, TransportError>;
    /// A human-readable description (logs, stats).
    fn describe(&self) -> String;
}

/// How a sender waiting for room (or for a subscriber) polls.
pub(crate) fn sender_poller() -> common::retry::Poller {
    common::retry::Poller::new(64, 256, Duration::from_micros(50))
}
