//! Clients of the replay server: [`ActorClient`] (send transitions, read the newest weights) and
//! [`LearnerClient`] (sample batches, update priorities, publish weights), over any
//! [`Transport`].

use std::collections::VecDeque;
use std::time::{Duration, Instant};

use crate::wire::{
    self, Batch, BatchRequest, BatchStatus, CLIENT_OBS_WINDOW, ItemKey, NStepTransition, PriorityUpdate,
    TransitionHeader, Weights, WireError,
};
use common::cloud::PaddedCloud;
use common::config::Config;

use common::retry::Poller;

use crate::{ActorEnd, LearnerEnd, Transport, TransportError};

/// Why [`ActorClient::send`] failed. The transition was not delivered; sending again is safe.
#[derive(Debug, thiserror::Error)]
pub enum SendError {
    /// A cloud does not have `cloud.max_points` slots.
    #[error("cloud has {got} point slots, the run uses cloud.max_points = {want}")]
    Shape {
        /// Slots in the cloud.
        got: usize,
        /// Configured.
        want: usize,
    },
    /// The server did not take it before the deadline (rate limiter holding actors back, or no server).
    #[error(transparent)]
    Transport(#[from] TransportError),
}

fn same(a: &PaddedCloud, b: &PaddedCloud) -> bool {
    a.num_points == b.num_points && a.real() == b.real()
}

fn digest(c: &PaddedCloud) -> u32 {
    crc32fast::hash(bytemuck::cast_slice(c.real())) ^ c.num_points as u32
}

/// How the client recognises an observation it already sent.
#[derive(Debug)]
enum Known {
    /// By the producer's key ([`NStepTransition::keys`]).
    Key(u64),
    /// By content: a checksum, compared first, and a copy of the points, compared when it matches.
    Content(u32, PaddedCloud),
}

/// How an observation of the transition being sent is recognised.
#[derive(Debug, Clone, Copy)]
enum Probe {
    Key(u64),
    Content(u32),
}

impl Probe {
    fn new(key: Option<u64>, c: &PaddedCloud) -> Probe {
        match key {
            Some(k) => Probe::Key(k),
            None => Probe::Content(digest(c)),
        }
    }

    fn matches(self, known: &Known, c: &PaddedCloud) -> bool {
        match (self, known) {
            (Probe::Key(k), Known::Key(r)) => k == *r,
            (Probe::Content(d), Known::Content(rd, r)) => d == *rd && same(r, c),
            _ => false,
        }
    }

    fn same_as(self, other: Probe, c: &PaddedCloud, other_cloud: &PaddedCloud) -> bool {
        match (self, other) {
            (Probe::Key(a), Probe::Key(b)) => a == b,
            (Probe::Content(a), Probe::Content(b)) => a == b && same(c, other_cloud),
            _ => false,
        }
    }
}

/// The number of `c` if recently sent or already queued in `new`; else a new number (queued).
fn resolve<'c>(
    recent: &VecDeque<(u64, Known)>,
    new: &mut Vec<(u64, Probe, &'c PaddedCloud)>,
    next: &mut u64,
    probe: Probe,
    c: &'c PaddedCloud,
) -> u64 {
    if let Some((s, _)) = recent.iter().rev().find(|(_, k)| probe.matches(k, c)) {
        return *s;
    }
    if let Some((s, _, _)) = new.iter().find(|(_, p, r)| probe.same_as(*p, c, r)) {
        return *s;
    }
    let s = *next;
    *next += 1;
    new.push((s, probe, c));
    s
}

/// Why reading weights failed.
#[derive(Debug, thiserror::Error)]
pub enum WeightsError {
    /// Transport failure.
    #[error(transparent)]
    Transport(#[from] TransportError),
    /// The message is corrupt or of another wire version.
    #[error("weights message: {0}")]
    Wire(#[from] WireError),
}

/// An actor's connection: sends each observation once (dedup over its last
/// [`CLIENT_OBS_WINDOW`] observations), numbers its transitions, stamps its incarnation.
pub struct ActorClient<T: Transport> {
    end: T::Actor,
    actor_id: u32,
    incarnation: u64,
    seq: u64,
    next_obs_seq: u64,
    /// The last [`CLIENT_OBS_WINDOW`] observations sent: their numbers and how to recognise them.
    recent: VecDeque<(u64, Known)>,
    max_points: usize,
    deadline: Duration,
    weights_version: Option<u64>,
    acked: u64,
    max_in_flight: u64,
    server: u128,
    lost: u64,
    server_changes: u64,
    /// Acknowledgements of transitions this client never sent (a next number beyond its own).
    implausible_acks: u64,
    flush_failed: bool,
    /// Time spent waiting for acknowledgements with a full window (the rate limiter holding this
    /// actor back, or a busy server).
    window_wait: Duration,
}

/// Why [`ActorClient::flush`] failed.
#[derive(Debug, thiserror::Error)]
pub enum FlushError {
    /// Transport failure.
    #[error(transparent)]
    Transport(#[from] TransportError),
    /// The server had not acknowledged every sent transition by the deadline.
    #[error("server acknowledged {acked} of {sent} transitions within {deadline:?}")]
    Timeout {
        /// Acknowledged.
        acked: u64,
        /// Sent.
        sent: u64,
        /// The deadline.
        deadline: Duration,
    },
}

impl<T: Transport> Drop for ActorClient<T> {
    fn drop(&mut self) {
        // Not twice: a flush that already timed out (no server) would only delay the exit.
        if self.acked < self.seq
            && !self.flush_failed
            && let Err(e) = self.flush(self.deadline)
        {
            tracing::warn!(actor = self.actor_id, error = %e, "actor client dropped before the server acknowledged everything");
        }
    }
}

impl<T: Transport> ActorClient<T> {
    /// Transitions the server has acknowledged as received (stored or rejected).
    pub fn acked(&mut self) -> Result<u64, TransportError> {
        let mut acks = None;
        self.end.newest_acks(&mut |m| acks = wire::decode_acks(m).ok())?;
        let source = self.end.acks_source();
        if source != self.server {
            if self.server != 0 {
                self.server_replaced();
            }
            self.server = source;
        }
        if let Some(a) =
            acks.and_then(|a| a.into_iter().find(|a| a.actor_id == self.actor_id && a.incarnation == self.incarnation))
        {
            // An acknowledgement comes from another process: one beyond what this client sent
            // (corrupt, or crafted) is refused and counted, never trusted into the window
            // arithmetic below.
            if a.next_seq > self.seq {
                self.implausible_acks += 1;
            } else {
                self.acked = self.acked.max(a.next_seq);
            }
        }
        Ok(self.acked)
    }

    /// A new server (a restarted replay process) now acknowledges: what the old one had not
    /// acknowledged is gone with it, and it holds none of the observations this client would
    /// reference, so the window restarts at the next transition and observations are sent again.
    fn server_replaced(&mut self) {
        let lost = self.seq.saturating_sub(self.acked);
        self.lost += lost;
        self.server_changes += 1;
        tracing::warn!(
            actor = self.actor_id,
            lost,
            "the replay server was replaced: {lost} unacknowledged transition(s) were lost with the old one; continuing with the new one"
        );
        self.acked = self.seq;
        self.recent.clear();
    }

    /// Seconds spent waiting with a full window of unacknowledged transitions
    /// (`replay.max_in_flight`): the rate limiter holding this actor back, or a busy server.
    pub fn window_wait_s(&self) -> f64 {
        self.window_wait.as_secs_f64()
    }

    /// Transitions lost with replay servers that went away before acknowledging them.
    pub fn lost(&self) -> u64 {
        self.lost
    }

    /// Times a new replay server took over from the one this client was sending to.
    pub fn server_changes(&self) -> u64 {
        self.server_changes
    }

    /// Acknowledgements refused because they acknowledged more than this client had sent.
    pub fn implausible_acks(&self) -> u64 {
        self.implausible_acks
    }

    /// Waits until the server has received every transition sent so far (call before exiting:
    /// iceoryx2 discards the samples of a publisher that is gone before the server connected).
    pub fn flush(&mut self, deadline: Duration) -> Result<(), FlushError> {
        let start = Instant::now();
        loop {
            if self.acked()? >= self.seq {
                return Ok(());
            }
            if start.elapsed() >= deadline {
                self.flush_failed = true;
                return Err(FlushError::Timeout { acked: self.acked, sent: self.seq, deadline });
            }
            std::thread::sleep(Duration::from_micros(200));
        }
    }

    /// Connects actor `actor_id` (a fresh random incarnation each time: a restarted actor opens a
    /// new stream). Sends wait at most `replay.deadline_ms`.
    pub fn new(transport: &T, cfg: &Config, actor_id: u32) -> Result<Self, TransportError> {
        Ok(ActorClient {
            end: transport.actor_end()?,
            actor_id,
            incarnation: rand::random::<u64>() | 1,
            seq: 0,
            next_obs_seq: 0,
            recent: VecDeque::new(),
            max_points: cfg.cloud.max_points,
            deadline: Duration::from_millis(cfg.replay.deadline_ms),
            weights_version: None,
            acked: 0,
            max_in_flight: cfg.replay.max_in_flight as u64,
            server: 0,
            lost: 0,
            server_changes: 0,
            implausible_acks: 0,
            flush_failed: false,
            window_wait: Duration::ZERO,
        })
    }

    /// Overrides the send deadline.
    pub fn set_deadline(&mut self, d: Duration) {
        self.deadline = d;
    }

    /// Transitions delivered so far by this client.
    pub fn sent(&self) -> u64 {
        self.seq
    }

    /// This client's incarnation.
    pub fn incarnation(&self) -> u64 {
        self.incarnation
    }

    /// Sends one transition, waiting at most the deadline for room. Observations already sent
    /// recently are referenced, not resent.
    pub fn send(&mut self, t: &NStepTransition<'_>) -> Result<(), SendError> {
        self.send_raw(t, None)
    }

    /// [`ActorClient::send`] with a header hook (tests use it to forge bad messages).
    #[doc(hidden)]
    pub fn send_raw(
        &mut self,
        t: &NStepTransition<'_>,
        tweak: Option<&dyn Fn(&mut TransitionHeader)>,
    ) -> Result<(), SendError> {
        for c in [t.obs, t.next_obs] {
            if c.max_points() != self.max_points {
                return Err(SendError::Shape { got: c.max_points(), want: self.max_points });
            }
        }
        // Wait, within the deadline, until fewer than `replay.max_in_flight` transitions are
        // unacknowledged: actors then take turns when the rate limiter holds inserts back. The
        // acknowledgements are read first in any case, so that a replaced server is noticed
        // before observations are referenced that it never received.
        self.acked()?;
        if self.max_in_flight > 0 && self.seq.saturating_sub(self.acked) >= self.max_in_flight {
            let start = Instant::now();
            // Spin, then yield (the next acknowledgement is ~100 µs away when the server is just
            // busy), then sleep: when the rate limiter holds inserts back the wait is long.
            let mut poll = Poller::new(64, 512, Duration::from_micros(200));
            let waited = loop {
                if self.seq.saturating_sub(self.acked()?) < self.max_in_flight {
                    break Ok(());
                }
                if start.elapsed() >= self.deadline {
                    break Err(SendError::Transport(TransportError::Timeout(self.deadline)));
                }
                poll.wait();
            };
            self.window_wait += start.elapsed();
            waited?;
        }
        let mut next = self.next_obs_seq;
        let mut new: Vec<(u64, Probe, &PaddedCloud)> = Vec::new();
        let o = resolve(&self.recent, &mut new, &mut next, Probe::new(t.keys.map(|k| k.obs), t.obs), t.obs);
        let no =
            resolve(&self.recent, &mut new, &mut next, Probe::new(t.keys.map(|k| k.next_obs), t.next_obs), t.next_obs);
        let inline: Vec<(u64, &PaddedCloud)> = new.iter().map(|&(s, _, c)| (s, c)).collect();
        let mut h = TransitionHeader::new(
            self.actor_id,
            self.incarnation,
            self.seq,
            o,
            no,
            t.action,
            t.n_step_return,
            t.discount,
            t.done,
            t.policy_version,
            t.priority,
            self.max_points as u32,
        );
        if let Some(f) = tweak {
            f(&mut h);
        }
        let ks: Vec<u32> = inline.iter().map(|(_, c)| c.num_points as u32).collect();
        let len = wire::transition_len(&ks);
        match self.end.send_transition(len, &mut |b| wire::write_transition(b, &h, &inline), self.deadline) {
            Ok(()) => {
                self.seq += 1;
                self.next_obs_seq = next;
                for (s, probe, c) in new {
                    let known = match probe {
                        Probe::Key(k) => Known::Key(k),
                        Probe::Content(d) => Known::Content(d, c.clone()),
                    };
                    self.recent.push_back((s, known));
                    while self.recent.len() > CLIENT_OBS_WINDOW {
                        self.recent.pop_front();
                    }
                }
                Ok(())
            }
            // Not delivered: the new observations are not on the server; their numbers are reused.
            Err(e) => Err(e.into()),
        }
    }

    /// The newest weights' header (version, ε) if newer than the last weights returned, without
    /// copying or checking the blob (never blocks): what an actor with central inference reads.
    pub fn newest_weights_header(&mut self) -> Result<Option<wire::WeightsHeader>, WeightsError> {
        self.newest_newer(wire::decode_weights_header)
    }

    /// The newest weights if newer than the last ones returned (never blocks).
    pub fn newest_weights(&mut self) -> Result<Option<Weights>, WeightsError> {
        self.newest_newer(wire::decode_weights)
    }

    /// The newest weights message decoded by `decode`, if its version is newer than the last one
    /// returned; the version is read from the header first, so an old blob is neither copied nor
    /// checksummed.
    fn newest_newer<R>(&mut self, decode: fn(&[u8]) -> Result<R, WireError>) -> Result<Option<R>, WeightsError> {
        let seen = self.weights_version;
        let mut out = None;
        self.end.newest_weights(&mut |m| {
            out = Some(match wire::decode_weights_header(m) {
                Ok(h) if seen.is_some_and(|v| v >= h.version) => Ok(None),
                Ok(h) => decode(m).map(|r| Some((h.version, r))),
                Err(e) => Err(e),
            })
        })?;
        match out.transpose()?.flatten() {
            Some((version, r)) => {
                self.weights_version = Some(version);
                Ok(Some(r))
            }
            None => Ok(None),
        }
    }
}

/// Why [`LearnerClient::sample`] returned no batch.
#[derive(Debug, thiserror::Error)]
pub enum LearnerSampleError {
    /// Sending the request or receiving the response failed.
    #[error(transparent)]
    Transport(#[from] TransportError),
    /// The rate limiter did not allow sampling before the deadline (actors are behind).
    #[error("the server's rate limiter did not allow a batch within the deadline")]
    RateLimited,
    /// No response arrived within the deadline (server gone?).
    #[error("no response within {0:?}")]
    NoResponse(Duration),
    /// The server refused the request (batch size 0 or above `replay.max_batch_size`).
    #[error("the server refused the request (bad batch size)")]
    BadRequest,
    /// The server is shutting down.
    #[error("the server is shutting down")]
    ShuttingDown,
    /// The response is corrupt.
    #[error("batch response: {0}")]
    Wire(#[from] WireError),
}

/// The learner's connection.
pub struct LearnerClient<T: Transport> {
    end: T::Learner,
    next_id: u64,
    version: u64,
    deadline: Duration,
}

impl<T: Transport> LearnerClient<T> {
    /// Connects the learner.
    pub fn new(transport: &T, cfg: &Config) -> Result<Self, TransportError> {
        Ok(LearnerClient {
            end: transport.learner_end()?,
            next_id: 1,
            version: 0,
            deadline: Duration::from_millis(cfg.replay.deadline_ms),
        })
    }

    /// Requests a batch; the server may wait up to `wait` for its rate limiter.
    pub fn sample(&mut self, batch_size: usize, wait: Duration) -> Result<Batch, LearnerSampleError> {
        let mut b = Batch::default();
        self.sample_into(&mut b, batch_size, wait)?;
        Ok(b)
    }

    /// [`LearnerClient::sample`] into `batch`, reusing its buffers (the learner keeps one).
    pub fn sample_into(
        &mut self,
        batch: &mut Batch,
        batch_size: usize,
        wait: Duration,
    ) -> Result<(), LearnerSampleError> {
        let id = self.next_id;
        self.next_id += 1;
        let req = BatchRequest::new(id, batch_size as u32, wait.as_millis().min(u32::MAX as u128) as u32, self.version);
        self.end.send_request(bytemuck::bytes_of(&req), self.deadline)?;
        let limit = wait + self.deadline;
        let start = Instant::now();
        let mut poll = Poller::new(1000, 2000, Duration::from_micros(20));
        loop {
            let mut out = None;
            self.end.recv_response(&mut |m| out = Some(wire::decode_batch_response_into(m, batch)))?;
            if let Some(r) = out {
                let (rid, status) = r?;
                if rid == id {
                    return match status {
                        BatchStatus::Ok => Ok(()),
                        BatchStatus::TimedOut => Err(LearnerSampleError::RateLimited),
                        BatchStatus::BadRequest => Err(LearnerSampleError::BadRequest),
                        BatchStatus::ShuttingDown => Err(LearnerSampleError::ShuttingDown),
                    };
                }
                continue; // a late answer to an abandoned request
            }
            if start.elapsed() >= limit {
                return Err(LearnerSampleError::NoResponse(limit));
            }
            poll.wait();
        }
    }

    /// Sends new raw priorities (before α) for sampled keys; updates for items evicted meanwhile
    /// are dropped and counted by the server.
    pub fn update_priorities(&mut self, keys: &[ItemKey], priorities: &[f64]) -> Result<(), TransportError> {
        assert_eq!(keys.len(), priorities.len(), "one priority per key");
        let u: Vec<PriorityUpdate> =
            keys.iter().zip(priorities).map(|(&key, &priority)| PriorityUpdate { key, priority }).collect();
        for chunk in u.chunks(1024) {
            self.end.send_priorities(&wire::encode_priorities(chunk), self.deadline)?;
        }
        Ok(())
    }

    /// Publishes weights (newest only); actors stamp transitions with `w.version`, which the
    /// server then accepts.
    pub fn publish_weights(&mut self, w: &Weights) -> Result<(), TransportError> {
        self.end.publish_weights(wire::weights_len(w.blob.len()), &mut |b| {
            wire::write_weights(b, w.version, w.learner_step, w.epsilon, w.network, &w.blob)
        })?;
        self.version = self.version.max(w.version);
        Ok(())
    }
}
