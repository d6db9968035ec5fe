//! The serving loop ([`serve`]): one round after another, each one method per phase (see the
//! module docs of [`super`]), and the per-actor queues ([`Inbox`]) transitions wait in.

use crate::state::ReplayState;
use crate::table::Table;
use common::config::Config;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};
use transport::ServerEnd;
use transport::wire::{self, BatchRequest, BatchStatus};

use super::periodic::Periodic;
use super::{ServerError, Shared, SnapshotOptions, WaitingRequest};

/// Publishes the table's acknowledgements now.
pub(super) fn publish_acks<E: ServerEnd>(
    end: &mut E,
    table: &Table,
    unacked: &mut u32,
    last_acks: &mut Instant,
) -> Result<(), ServerError> {
    end.publish_acks(&wire::encode_acks(&table.acks()))?;
    *unacked = 0;
    *last_acks = Instant::now();
    Ok(())
}

/// Sends a status without items (`batch` empty), or an Ok response whose clouds are the f16
/// bytes of the store slots `slots` names (item i: `slots[i]`), copied from `table` straight into
/// the loaned message.
pub(super) fn respond(
    end: &mut dyn ServerEnd,
    id: u64,
    status: BatchStatus,
    batch: &wire::Batch,
    clouds: Option<(&Table, &[(u32, u32)])>,
    deadline: Duration,
) {
    let len = if status == BatchStatus::Ok {
        wire::batch_response_len(batch.len(), batch.max_points)
    } else {
        size_of::<wire::BatchResponseHeader>()
    };
    let sent = end.send_response(
        len,
        &mut |b| {
            wire::write_batch_response_with(b, id, status, batch, &mut |obs, next| {
                let Some((table, slots)) = clouds else { return };
                let k = batch.max_points * 6;
                for (i, &(o, no)) in slots.iter().enumerate() {
                    obs[i * k..(i + 1) * k].copy_from_slice(table.cloud_f16(o));
                    next[i * k..(i + 1) * k].copy_from_slice(table.cloud_f16(no));
                }
            })
        },
        deadline,
    );
    if let Err(e) = sent {
        tracing::warn!(error = %e, "could not deliver a batch response");
    }
}

/// How long new acknowledgements wait at most before they are published. An actor keeps at most
/// `replay.max_in_flight` transitions unacknowledged, so if acknowledgements came only at this
/// interval one actor's insert rate would be bounded by `max_in_flight / (ACK_INTERVAL + its
/// polling delay)` (at 1 ms and 32 that was ~30 000/s, the single-publisher ceiling `replay
/// bench` once measured); they are therefore also published as soon as half a window's worth
/// of transitions was handled (`Serving::ack_every`).
const ACK_INTERVAL: Duration = Duration::from_micros(100);

/// Transitions received but not yet inserted, one queue per actor, served round-robin.
///
/// iceoryx2's subscriber serves its publishers in a fixed order, so while the rate limiter holds
/// inserts back, taking messages straight from it would let the first-connected actor fill the
/// table and starve the others. The server therefore drains the transport into these queues and
/// inserts from them in turn. They stay small because each actor keeps at most
/// `replay.max_in_flight` transitions unacknowledged (acknowledged = inserted or rejected); the
/// `cap` bounds them against a client that ignores its window.
#[derive(Debug, Default)]
struct Inbox {
    queues: std::collections::BTreeMap<u32, std::collections::VecDeque<Vec<u8>>>,
    len: usize,
    next_actor: u32,
}

impl Inbox {
    fn push(&mut self, actor: u32, m: Vec<u8>) {
        self.queues.entry(actor).or_default().push_back(m);
        self.len += 1;
    }
    /// The next message in round-robin order over actors.
    fn pop(&mut self) -> Option<Vec<u8>> {
        let actor = self
            .queues
            .range(self.next_actor..)
            .chain(self.queues.range(..self.next_actor))
            .find(|(_, q)| !q.is_empty())
            .map(|(&a, _)| a)?;
        let m = self.queues.get_mut(&actor)?.pop_front()?;
        self.len -= 1;
        self.next_actor = actor.wrapping_add(1);
        Some(m)
    }
}

/// Serves until `shared` is told to stop; returns the state.
pub fn serve<E: ServerEnd>(
    state: ReplayState,
    end: E,
    cfg: &Config,
    transport: &str,
    shared: &Shared,
    snapshot: Option<SnapshotOptions>,
) -> Result<ReplayState, ServerError> {
    let now = Instant::now();
    let c = state.table.counters();
    let last_counts = (now, c.inserts, c.sampled);
    Serving {
        periodic: Periodic::new(snapshot.as_ref()),
        state,
        end,
        cfg,
        transport,
        shared,
        snapshot,
        deadline: Duration::from_millis(cfg.replay.deadline_ms),
        start: now,
        waiting: None,
        batch: wire::Batch::default(),
        slots: Vec::new(),
        inbox: Inbox::default(),
        last_snapshot: None,
        unacked: 0,
        ack_every: (cfg.replay.max_in_flight / 2).max(1),
        last_acks: now,
        last_stats: now - Duration::from_secs(1),
        last_counts,
        rates: (0.0, 0.0),
        idle: common::retry::Poller::new(0, 200, Duration::from_micros(20)),
    }
    .run()
}

/// The serving loop's state, with one method per phase of a round (module docs): weights version,
/// priority updates, batch requests, receiving transitions, inserting them, acknowledgements,
/// snapshots, stats, idling; and the drain at shutdown.
struct Serving<'a, E: ServerEnd> {
    state: ReplayState,
    end: E,
    cfg: &'a Config,
    transport: &'a str,
    shared: &'a Shared,
    snapshot: Option<SnapshotOptions>,
    /// `replay.deadline_ms`: how long a response or the shutdown drain may take.
    deadline: Duration,
    start: Instant,
    /// The batch request the rate limiter cannot serve yet.
    waiting: Option<WaitingRequest>,
    /// Every batch is drawn into this one (its buffers are reused), without its clouds: those are
    /// copied from the store into the response, by the store slots in `slots`.
    batch: wire::Batch,
    slots: Vec<(u32, u32)>,
    inbox: Inbox,
    periodic: Periodic,
    last_snapshot: Option<String>,
    /// Transitions handled (stored or rejected) since the acknowledgements were last published,
    /// and when that was.
    unacked: u32,
    last_acks: Instant,
    /// Handled transitions that publish the acknowledgements at once: half of
    /// `replay.max_in_flight`, so that an actor's window never runs dry waiting for the interval.
    ack_every: u32,
    /// When stats were last published, and the counters the rates are measured from.
    last_stats: Instant,
    last_counts: (Instant, u64, u64),
    rates: (f64, f64),
    /// How the loop waits after rounds with nothing to do.
    idle: common::retry::Poller,
}

impl<E: ServerEnd> Serving<'_, E> {
    fn run(mut self) -> Result<ReplayState, ServerError> {
        // Announce this server: a client that saw another server's acknowledgements learns from the
        // change of publisher that its unacknowledged transitions are gone (see `ActorClient`).
        self.end.publish_acks(&wire::encode_acks(&self.state.table.acks()))?;
        let mut last_round = Instant::now();
        while !self.shared.stop.load(Ordering::SeqCst) {
            let now = Instant::now();
            let dt = now.duration_since(last_round).as_secs_f64();
            last_round = now;
            self.follow_weights()?;
            let mut busy = self.priorities()?;
            busy |= self.requests(dt)?;
            busy |= self.receive()?;
            busy |= self.insert_round(dt)?;
            self.publish_acks()?;
            self.snapshot_requests();
            self.periodic.tick(&self.state, self.cfg, &mut self.last_snapshot);
            self.publish_stats();
            self.idle(busy);
        }
        self.shutdown()
    }

    /// The newest published weights version: transitions acted with it are not from the future.
    fn follow_weights(&mut self) -> Result<(), ServerError> {
        if let Some(v) = self.end.newest_weights_version()? {
            self.state.table.set_known_version(v);
        }
        Ok(())
    }

    /// Applies up to 64 priority-update messages.
    fn priorities(&mut self) -> Result<bool, ServerError> {
        let mut busy = false;
        for _ in 0..64 {
            let state = &mut self.state;
            let mut got = false;
            self.end.recv_priorities(&mut |m| {
                got = true;
                match wire::decode_priorities(m) {
                    Ok(u) => {
                        state.table.update_priorities(&u);
                    }
                    Err(e) => {
                        if state.count_malformed() {
                            tracing::warn!(error = %e, count = state.malformed_messages, "malformed priority update message ignored");
                        }
                    }
                }
            })?;
            if !got {
                break;
            }
            busy = true;
        }
        Ok(busy)
    }

    /// Takes a batch request when none is waiting; answers the waiting one when the rate limiter
    /// allows, or `TimedOut` at its deadline.
    fn requests(&mut self, dt: f64) -> Result<bool, ServerError> {
        let mut busy = false;
        if self.waiting.is_none()
            && let Some(m) = self.end.recv_request()?
        {
            busy = true;
            match BatchRequest::decode(&m) {
                Ok(req) => {
                    self.state.table.set_known_version(req.learner_version);
                    if req.batch_size == 0 || req.batch_size > self.cfg.replay.max_batch_size {
                        self.respond(req.request_id, BatchStatus::BadRequest, &wire::Batch::default());
                    } else {
                        self.waiting = Some(WaitingRequest { req, since: Instant::now() });
                    }
                }
                Err(e) => {
                    if self.state.count_malformed() {
                        tracing::warn!(error = %e, count = self.state.malformed_messages, "malformed batch request ignored");
                    }
                }
            }
        }
        let Some(p) = self.waiting.take() else { return Ok(busy) };
        let b = p.req.batch_size as u64;
        if self.state.limiter.can_sample(b, self.state.table.len()) {
            match self.state.table.sample_slots_into(&mut self.batch, &mut self.slots, b as usize, &mut self.state.rng)
            {
                Ok(()) => {
                    self.state.limiter.on_sample(b);
                    let clouds = Some((&self.state.table, &self.slots[..]));
                    respond(&mut self.end, p.req.request_id, BatchStatus::Ok, &self.batch, clouds, self.deadline);
                }
                Err(_) => self.respond(p.req.request_id, BatchStatus::BadRequest, &wire::Batch::default()),
            }
            busy = true;
        } else if p.since.elapsed() >= Duration::from_millis(p.req.deadline_ms as u64) {
            self.state.sample_timeouts += 1;
            self.respond(p.req.request_id, BatchStatus::TimedOut, &wire::Batch::default());
            busy = true;
        } else {
            self.state.sample_blocked_s += dt;
            self.waiting = Some(p);
        }
        Ok(busy)
    }

    fn respond(&mut self, id: u64, status: BatchStatus, batch: &wire::Batch) {
        respond(&mut self.end, id, status, batch, None, self.deadline);
    }

    /// Drains the transport (up to a bound): each message is decoded once, in place; it is stored
    /// at once when nothing is queued and the rate limiter allows, else copied into its actor's
    /// queue for [`Serving::insert_round`]. A message that does not decode is rejected and
    /// counted at once (no rate limit applies to a rejection).
    fn receive(&mut self) -> Result<bool, ServerError> {
        let mut busy = false;
        let cap = (self.cfg.replay.queue_depth as usize * 4).max(1024);
        let Serving { end, state, inbox, unacked, last_acks, ack_every, .. } = self;
        while inbox.len < cap {
            let got = end.recv_transition(&mut |m| match wire::decode_transition(m) {
                // Nothing queued and the limiter allows it: store straight from the transport's
                // buffer (shared memory), without a copy. Queued messages go first otherwise, and
                // one from a version the server has not seen yet waits for a look at the weights.
                Ok((h, obs))
                    if inbox.len == 0
                        && state.limiter.can_insert(1)
                        && h.policy_version <= state.table.known_version() =>
                {
                    let _ = state.insert_decoded(Ok((h, obs)));
                    *unacked += 1;
                }
                Ok((h, _)) => inbox.push(h.actor_id, m.to_vec()),
                // Not decodable: rejected and counted at once (no rate limit applies).
                Err(e) => {
                    let _ = state.insert_decoded(Err(e));
                    *unacked += 1;
                }
            })?;
            if !got {
                break;
            }
            busy = true;
            if *unacked >= *ack_every {
                publish_acks(end, &state.table, unacked, last_acks)?;
            }
        }
        Ok(busy)
    }

    /// Inserts up to 256 queued transitions round-robin over actors while the rate limiter allows.
    fn insert_round(&mut self, dt: f64) -> Result<bool, ServerError> {
        let mut inserted = 0;
        while inserted < 256 && self.inbox.len > 0 {
            if !self.state.limiter.can_insert(1) {
                self.state.insert_blocked_s += dt;
                break;
            }
            let m = self.inbox.pop().expect("inbox not empty");
            self.insert(&m)?;
            inserted += 1;
            self.unacked += 1;
        }
        Ok(inserted > 0)
    }

    /// Stores or rejects one message (decoded here, once). One from an unknown (newer) policy
    /// version is judged again after a look at the newest weights, which may have been published
    /// after this round's look.
    fn insert(&mut self, m: &[u8]) -> Result<(), ServerError> {
        let decoded = wire::decode_transition(m);
        if let Ok((h, _)) = &decoded
            && h.policy_version > self.state.table.known_version()
        {
            self.follow_weights()?;
        }
        let _ = self.state.insert_decoded(decoded);
        Ok(())
    }

    /// Publishes the acknowledgements when some are new: every [`ACK_INTERVAL`] at most, or at
    /// once after half an actor's window (`replay.max_in_flight / 2` transitions) was handled.
    fn publish_acks(&mut self) -> Result<(), ServerError> {
        if self.unacked > 0 && (self.unacked >= self.ack_every || self.last_acks.elapsed() >= ACK_INTERVAL) {
            publish_acks(&mut self.end, &self.state.table, &mut self.unacked, &mut self.last_acks)?;
        }
        Ok(())
    }

    /// Starts the snapshot a `POST /snapshot` (or `replay snapshot`) asked for on the background
    /// writer; a request that finds a write in flight waits for it to end (so that its snapshot
    /// holds everything inserted before the request) and then gets a write of its own.
    fn snapshot_requests(&mut self) {
        if self.periodic.writer.is_some() {
            return;
        }
        let Some(tx) = self.shared.snapshot_request.lock().expect("lock").take() else { return };
        if self.snapshot.is_none() {
            let _ = tx.send(Err("this server has no snapshot directory".to_string()));
            return;
        }
        self.periodic.start(&self.state, self.cfg, Some(tx));
    }

    /// Publishes the stats every 100 ms (rates measured over ≥ 1 s).
    fn publish_stats(&mut self) {
        if self.last_stats.elapsed() < Duration::from_millis(100) {
            return;
        }
        self.last_stats = Instant::now();
        let c = self.state.table.counters();
        let el = self.last_counts.0.elapsed().as_secs_f64();
        if el >= 1.0 {
            self.rates = ((c.inserts - self.last_counts.1) as f64 / el, (c.sampled - self.last_counts.2) as f64 / el);
            self.last_counts = (Instant::now(), c.inserts, c.sampled);
        }
        let mut s = self.state.stats(self.transport, self.start.elapsed().as_secs_f64());
        s.inserts_per_s = self.rates.0;
        s.samples_per_s = self.rates.1;
        s.last_snapshot = self.last_snapshot.clone();
        *self.shared.stats.lock().expect("stats lock") = s;
    }

    /// Yields, then sleeps, after rounds with nothing to do.
    fn idle(&mut self, busy: bool) {
        if busy {
            self.idle.reset();
        } else {
            self.idle.wait();
        }
    }

    /// Drains what actors already delivered (ignoring the rate limiter: nothing is lost), answers
    /// a waiting request `ShuttingDown`, writes the shutdown snapshot and the final stats.
    fn shutdown(mut self) -> Result<ReplayState, ServerError> {
        let drain_until = Instant::now() + self.deadline;
        while let Some(m) = self.inbox.pop() {
            self.insert(&m)?;
        }
        while Instant::now() < drain_until {
            let mut msg = None;
            if !self.end.recv_transition(&mut |m| msg = Some(m.to_vec()))? {
                break;
            }
            self.insert(&msg.expect("received"))?;
        }
        self.end.publish_acks(&wire::encode_acks(&self.state.table.acks()))?;
        let table = &mut self.state.table;
        while Instant::now() < drain_until
            && self.end.recv_priorities(&mut |m| {
                if let Ok(u) = wire::decode_priorities(m) {
                    table.update_priorities(&u);
                }
            })?
        {}
        if let Some(p) = self.waiting.take() {
            self.respond(p.req.request_id, BatchStatus::ShuttingDown, &wire::Batch::default());
        }
        self.periodic.wait(&mut self.last_snapshot);
        if let Some(s) = self.snapshot.as_ref().filter(|s| s.on_shutdown) {
            let p = s.store().save(&self.state, self.cfg)?;
            tracing::info!(path = %p.display(), size = self.state.table.len(), inserts = self.state.table.counters().inserts, "wrote replay snapshot on shutdown");
            self.last_snapshot = Some(p.display().to_string());
        }
        let mut s = self.state.stats(self.transport, self.start.elapsed().as_secs_f64());
        s.last_snapshot = self.last_snapshot.take();
        *self.shared.stats.lock().expect("stats lock") = s;
        Ok(self.state)
    }
}
