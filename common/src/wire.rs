//! Wire types exchanged between processes (transitions, batches, priority updates, weights).
//!
//! These are plain Rust structs plus a byte layout: every message is a flat little-endian byte
//! string made of [`bytemuck::Pod`] headers and arrays, so a transport can write it straight into
//! shared memory (iceoryx2 `[u8]` slices, see the `replay` crate) or any byte stream
//! without another serialization step. Readers never trust a message: every decoder checks the
//! magic, the [`WIRE_VERSION`], every length, and returns a [`WireError`] naming what is wrong.
//!
//! ## Observation dedup on the wire
//!
//! An actor assembling n-step transitions sends each observation once. Each actor stream is
//! identified by `(actor_id, incarnation)` — the incarnation is a fresh random number every time
//! an actor process starts, so a SIGKILL'd and restarted actor opens a new stream. Observations of a
//! stream are numbered (`obs_seq`); a [`TransitionHeader`] references its observation and next
//! observation by number and carries inline (0, 1 or 2) the observations the server has not yet
//! been sent. The server keeps the last [`OBS_WINDOW`] observations of every stream, so a sender
//! may reference any of its last [`CLIENT_OBS_WINDOW`] (< `OBS_WINDOW`) observations without
//! resending. Only the `num_points` real points go on the wire; padding is implicit zeros.
//!
//! ```
//! use common::wire::*;
//! let c = Cloud::from_points(&[[1.0, 2.0, 3.0]], 4);
//! let t = TransitionHeader::new(7, 1, 0, 0, 1, 2, 0.5, 0.99, false, 3, Some(1.0), 4);
//! let msg = encode_transition(&t, &[(0, &c), (1, &c)]);
//! let (h, obs) = decode_transition(&msg).unwrap();
//! assert_eq!(h.actor_id, 7);
//! assert_eq!(obs.len(), 2);
//! assert_eq!(obs[0].to_vec(), vec![1.0, 2.0, 3.0]);
//! ```

use bytemuck::{Pod, Zeroable};

/// Version of the byte layout below; a message of another version is rejected and counted.
/// Version 2: a batch response carries its clouds as f16, as the replay table stores them.
pub const WIRE_VERSION: u32 = 2;
/// Observations of a stream the server keeps referencable after they arrive.
pub const OBS_WINDOW: u64 = 16;
/// Observations a sender may reference without resending them (must stay below [`OBS_WINDOW`]).
pub const CLIENT_OBS_WINDOW: usize = 8;

/// Magic number of a transition message (`PSTR`).
pub const MAGIC_TRANSITION: u32 = u32::from_le_bytes(*b"PSTR");
/// Magic number of a batch request (`PSBQ`).
pub const MAGIC_REQUEST: u32 = u32::from_le_bytes(*b"PSBQ");
/// Magic number of a batch response (`PSBR`).
pub const MAGIC_RESPONSE: u32 = u32::from_le_bytes(*b"PSBR");
/// Magic number of a priority update message (`PSPU`).
pub const MAGIC_PRIORITY: u32 = u32::from_le_bytes(*b"PSPU");
/// Magic number of an acknowledgement message (`PSAK`).
pub const MAGIC_ACKS: u32 = u32::from_le_bytes(*b"PSAK");
/// Magic number of a weights message (`PSWT`).
pub const MAGIC_WEIGHTS: u32 = u32::from_le_bytes(*b"PSWT");
/// Magic number of an inference request (`PSIQ`).
pub const MAGIC_INFER_REQUEST: u32 = u32::from_le_bytes(*b"PSIQ");
/// Magic number of an inference response (`PSIR`).
pub const MAGIC_INFER_RESPONSE: u32 = u32::from_le_bytes(*b"PSIR");

/// Why a message could not be decoded.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum WireError {
    /// The message is shorter than its headers say.
    #[error("message too short: {what} needs {need} bytes, {have} left")]
    TooShort {
        /// The part being read.
        what: &'static str,
        /// Bytes needed.
        need: usize,
        /// Bytes available.
        have: usize,
    },
    /// The message does not start with the expected magic number (wrong service or garbage).
    #[error("bad magic {found:#010x}, expected {expected:#010x}")]
    BadMagic {
        /// Found magic.
        found: u32,
        /// Expected magic.
        expected: u32,
    },
    /// The message was written by another version of the wire layout.
    #[error("wire version {found}, this build speaks {WIRE_VERSION}")]
    Version {
        /// Found version.
        found: u32,
    },
    /// Bytes are left over after the last field.
    #[error("{0} trailing bytes")]
    Trailing(usize),
    /// A count field is inconsistent (e.g. more real points than `max_points`).
    #[error("inconsistent field {field}: {message}")]
    Field {
        /// The field.
        field: &'static str,
        /// What is wrong.
        message: String,
    },
    /// The weights blob does not match its checksum.
    #[error("weights blob checksum mismatch")]
    Checksum,
}

/// A padded point cloud in the agent's frame: exactly `max_points` points, the first `num_points`
/// real (the padding mask is "index < num_points"), the rest zeros.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Cloud {
    /// `max_points * 3` coordinates (x, y, z per point), in cells.
    pub points: Vec<f32>,
    /// Real points; the mask is `i < num_points`.
    pub num_points: u32,
}

impl Cloud {
    /// A cloud of `max_points` slots holding `real` (truncated to `max_points`), zero-padded.
    pub fn from_points(real: &[[f32; 3]], max_points: usize) -> Cloud {
        let k = real.len().min(max_points);
        let mut points = vec![0.0; max_points * 3];
        for (i, p) in real[..k].iter().enumerate() {
            points[3 * i..3 * i + 3].copy_from_slice(p);
        }
        Cloud { points, num_points: k as u32 }
    }
    /// Number of point slots (`points.len() / 3`).
    pub fn max_points(&self) -> usize {
        self.points.len() / 3
    }
    /// The real points' coordinates (`num_points * 3` values).
    pub fn real(&self) -> &[f32] {
        &self.points[..(self.num_points as usize * 3).min(self.points.len())]
    }
}

/// Key of a stored item: its slot and the generation (global insert number) of its occupant.
/// A priority update whose generation no longer matches the slot's occupant is dropped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Pod, Zeroable)]
#[repr(C)]
pub struct ItemKey {
    /// Insert number of the item (unique over the server's life, restored with snapshots).
    pub generation: u64,
    /// Slot in the table.
    pub slot: u32,
    /// Zero.
    pub _pad: u32,
}

/// One n-step transition as its producer (the actor's n-step adder) hands it to the replay client:
/// the observation at t, the one n steps later, the action at t and the discounted return between.
/// The client turns it into a [`TransitionHeader`] message, sending each observation once.
#[derive(Debug, Clone, Copy)]
pub struct NStepTransition<'a> {
    /// Observation at t (padded to `cloud.max_points`).
    pub obs: &'a Cloud,
    /// Observation at t + n (or the terminal one).
    pub next_obs: &'a Cloud,
    /// Action taken at t.
    pub action: u32,
    /// n-step discounted return.
    pub n_step_return: f32,
    /// Bootstrap discount γ^n.
    pub discount: f32,
    /// Episode ended within the n steps.
    pub done: bool,
    /// Policy version that chose the action.
    pub policy_version: u64,
    /// Initial priority (None: the server's default).
    pub priority: Option<f32>,
    /// The producer's names of `obs` and `next_obs`, if it has them (the adder numbers its
    /// observations): equal keys promise equal clouds, so the client finds what it already sent
    /// by key. `None`: the client compares checksums and points instead (slower: it reads each
    /// cloud twice more and keeps copies).
    pub keys: Option<ObsKeys>,
}

/// A producer's names of a transition's two observations (see [`NStepTransition::keys`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ObsKeys {
    /// Key of the observation at t.
    pub obs: u64,
    /// Key of the observation n steps later (equal to `obs` for a transition to itself).
    pub next_obs: u64,
}

/// Fixed part of a transition message; followed by `new_obs` × ([`ObsHeader`] + real points).
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable)]
#[repr(C)]
pub struct TransitionHeader {
    /// [`MAGIC_TRANSITION`].
    pub magic: u32,
    /// [`WIRE_VERSION`].
    pub wire_version: u32,
    /// The actor (kept across restarts).
    pub actor_id: u32,
    /// Observations carried inline after this header (0..=2).
    pub new_obs: u32,
    /// Random per actor process start: (actor_id, incarnation) names the stream.
    pub incarnation: u64,
    /// Transition number within the stream (0, 1, …): a jump is a gap.
    pub seq: u64,
    /// Observation number of the observation (within the stream).
    pub obs_seq: u64,
    /// Observation number of the next observation (n steps later).
    pub next_obs_seq: u64,
    /// Policy (weights) version the action was chosen with.
    pub policy_version: u64,
    /// Action index, `< Action::COUNT` ([`crate::action::Action`]).
    pub action: u32,
    /// 1 if the episode ended within the n steps (next observation is terminal), else 0.
    pub done: u32,
    /// n-step discounted return.
    pub n_step_return: f32,
    /// Discount to apply to the bootstrap value (γ^n, 0 if done is folded in by the actor).
    pub discount: f32,
    /// Initial priority (Ape-X: actor-side); negative: use the server's default.
    pub priority: f32,
    /// `cloud.max_points` the sender was configured with (shape check).
    pub max_points: u32,
}

impl TransitionHeader {
    /// A header with magic, version and `new_obs = 0` filled in.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        actor_id: u32,
        incarnation: u64,
        seq: u64,
        obs_seq: u64,
        next_obs_seq: u64,
        action: u32,
        n_step_return: f32,
        discount: f32,
        done: bool,
        policy_version: u64,
        priority: Option<f32>,
        max_points: u32,
    ) -> Self {
        TransitionHeader {
            magic: MAGIC_TRANSITION,
            wire_version: WIRE_VERSION,
            actor_id,
            new_obs: 0,
            incarnation,
            seq,
            obs_seq,
            next_obs_seq,
            policy_version,
            action,
            done: done as u32,
            n_step_return,
            discount,
            priority: priority.unwrap_or(-1.0),
            max_points,
        }
    }
}

/// Header of one inline observation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Pod, Zeroable)]
#[repr(C)]
pub struct ObsHeader {
    /// Observation number within the stream.
    pub seq: u64,
    /// Real points that follow (× 3 f32).
    pub num_points: u32,
    /// Zero.
    pub _pad: u32,
}

/// An inline observation as decoded: borrows the message (no copy of the points).
#[derive(Debug, Clone, PartialEq)]
pub struct ObsView<'a> {
    /// Observation number within the stream.
    pub seq: u64,
    /// Real points.
    pub num_points: u32,
    /// `num_points * 3` little-endian f32, possibly unaligned.
    pub bytes: &'a [u8],
}

impl ObsView<'_> {
    /// The coordinates, in order (x, y, z per point).
    pub fn coords(&self) -> impl Iterator<Item = f32> + '_ {
        self.bytes.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    }
    /// The coordinates copied into a vector.
    pub fn to_vec(&self) -> Vec<f32> {
        let mut v = Vec::new();
        self.copy_into(&mut v);
        v
    }
    /// The coordinates copied into `out` (cleared first): one copy of the bytes on a
    /// little-endian machine, whatever their alignment.
    pub fn copy_into(&self, out: &mut Vec<f32>) {
        out.clear();
        if cfg!(target_endian = "little") {
            let k = self.bytes.len() / 4;
            out.resize(k, 0.0);
            bytemuck::cast_slice_mut::<f32, u8>(out).copy_from_slice(&self.bytes[..k * 4]);
        } else {
            out.extend(self.coords());
        }
    }
}

/// Size in bytes of a transition message carrying `obs` inline observations of these point counts.
pub fn transition_len(obs_points: &[u32]) -> usize {
    size_of::<TransitionHeader>() + obs_points.iter().map(|&k| size_of::<ObsHeader>() + 12 * k as usize).sum::<usize>()
}

/// Writes a transition message into `out`, which must be exactly [`transition_len`] bytes; every
/// byte is written. `obs` are the inline observations (number, cloud).
pub fn write_transition(out: &mut [u8], header: &TransitionHeader, obs: &[(u64, &Cloud)]) {
    let mut h = *header;
    h.new_obs = obs.len() as u32;
    let mut w = Writer { buf: out, at: 0 };
    w.put(bytemuck::bytes_of(&h));
    for (seq, c) in obs {
        let oh = ObsHeader { seq: *seq, num_points: c.num_points, _pad: 0 };
        w.put(bytemuck::bytes_of(&oh));
        w.put(bytemuck::cast_slice(c.real()));
    }
    assert_eq!(w.at, w.buf.len(), "write_transition: buffer length mismatch");
}

/// Encodes a transition message into a new vector.
pub fn encode_transition(header: &TransitionHeader, obs: &[(u64, &Cloud)]) -> Vec<u8> {
    let ks: Vec<u32> = obs.iter().map(|(_, c)| c.num_points).collect();
    let mut v = vec![0u8; transition_len(&ks)];
    write_transition(&mut v, header, obs);
    v
}

/// Decodes a transition message (checks magic, version and lengths; not the values).
pub fn decode_transition(msg: &[u8]) -> Result<(TransitionHeader, Vec<ObsView<'_>>), WireError> {
    let mut r = Reader { buf: msg, at: 0 };
    let h = decode_transition_header(msg)?;
    r.at = size_of::<TransitionHeader>();
    if h.new_obs > 2 {
        return Err(WireError::Field { field: "new_obs", message: format!("{} > 2", h.new_obs) });
    }
    let mut obs = Vec::with_capacity(h.new_obs as usize);
    for _ in 0..h.new_obs {
        let oh: ObsHeader = r.pod("observation header")?;
        if oh.num_points > h.max_points {
            return Err(WireError::Field {
                field: "num_points",
                message: format!("{} real points > max_points {}", oh.num_points, h.max_points),
            });
        }
        let bytes = r.take("observation points", (oh.num_points as usize).saturating_mul(12))?;
        obs.push(ObsView { seq: oh.seq, num_points: oh.num_points, bytes });
    }
    r.finish()?;
    Ok((h, obs))
}

/// The fixed part of a transition message only (magic and wire version checked), e.g. to route
/// it by actor before [`decode_transition`] reads the rest.
pub fn decode_transition_header(msg: &[u8]) -> Result<TransitionHeader, WireError> {
    let mut r = Reader { buf: msg, at: 0 };
    let h: TransitionHeader = r.pod("transition header")?;
    check_magic(h.magic, MAGIC_TRANSITION, h.wire_version)?;
    Ok(h)
}

/// A request for one batch.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Pod, Zeroable)]
#[repr(C)]
pub struct BatchRequest {
    /// [`MAGIC_REQUEST`].
    pub magic: u32,
    /// [`WIRE_VERSION`].
    pub wire_version: u32,
    /// Echoed in the response.
    pub request_id: u64,
    /// The learner's current policy version (the newest version actors may use).
    pub learner_version: u64,
    /// Items wanted.
    pub batch_size: u32,
    /// How long the server may wait for the rate limiter before answering `TimedOut`, in ms.
    pub deadline_ms: u32,
}

impl BatchRequest {
    /// A request with magic and version set.
    pub fn new(request_id: u64, batch_size: u32, deadline_ms: u32, learner_version: u64) -> Self {
        BatchRequest {
            magic: MAGIC_REQUEST,
            wire_version: WIRE_VERSION,
            request_id,
            learner_version,
            batch_size,
            deadline_ms,
        }
    }
    /// Decodes and checks a request.
    pub fn decode(msg: &[u8]) -> Result<Self, WireError> {
        let mut r = Reader { buf: msg, at: 0 };
        let q: BatchRequest = r.pod("batch request")?;
        check_magic(q.magic, MAGIC_REQUEST, q.wire_version)?;
        r.finish()?;
        Ok(q)
    }
}

/// Outcome of a batch request.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum BatchStatus {
    /// The batch follows.
    Ok = 0,
    /// The rate limiter did not allow sampling before the request's deadline.
    TimedOut = 1,
    /// The request was invalid (batch size 0 or above the server's maximum).
    BadRequest = 2,
    /// The server is shutting down.
    ShuttingDown = 3,
}

/// Fixed part of a batch response.
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable)]
#[repr(C)]
pub struct BatchResponseHeader {
    /// [`MAGIC_RESPONSE`].
    pub magic: u32,
    /// [`WIRE_VERSION`].
    pub wire_version: u32,
    /// The request's id.
    pub request_id: u64,
    /// A [`BatchStatus`] as u32.
    pub status: u32,
    /// Items in the batch (0 unless Ok).
    pub batch_size: u32,
    /// Point slots per cloud.
    pub max_points: u32,
    /// The IS exponent β used for the weights.
    pub beta: f32,
    /// Items in the table when sampled.
    pub table_size: u64,
}

/// A sampled batch, as the learner uses it. Arrays have `batch_size` entries; clouds
/// `batch_size * max_points * 3` floats, zero-padded, with `*_num_points` the mask lengths.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Batch {
    /// Keys to address priority updates.
    pub keys: Vec<ItemKey>,
    /// Normalised importance-sampling weights (max over the table = 1; all 1 when uniform).
    pub weights: Vec<f32>,
    /// Sampling probabilities.
    pub probabilities: Vec<f32>,
    /// Actions.
    pub actions: Vec<u32>,
    /// n-step returns.
    pub returns: Vec<f32>,
    /// Bootstrap discounts.
    pub discounts: Vec<f32>,
    /// Done flags.
    pub dones: Vec<bool>,
    /// Policy versions the actions were taken with.
    pub policy_versions: Vec<u64>,
    /// Actor ids.
    pub actor_ids: Vec<u32>,
    /// Observations, `[B, max_points, 3]` flattened.
    pub obs: Vec<f32>,
    /// Real points of each observation.
    pub obs_num_points: Vec<u32>,
    /// Next observations, `[B, max_points, 3]` flattened.
    pub next_obs: Vec<f32>,
    /// Real points of each next observation.
    pub next_num_points: Vec<u32>,
    /// Point slots per cloud.
    pub max_points: usize,
    /// β used for the weights.
    pub beta: f32,
    /// Items in the table when sampled.
    pub table_size: u64,
}

impl Batch {
    /// Items in the batch.
    pub fn len(&self) -> usize {
        self.keys.len()
    }
    /// Whether the batch is empty.
    pub fn is_empty(&self) -> bool {
        self.keys.is_empty()
    }
}

/// Bytes of an Ok response with `b` items of `n` point slots (clouds as f16).
pub fn batch_response_len(b: usize, n: usize) -> usize {
    size_of::<BatchResponseHeader>() + b * (16 + 8 + 8 + 4 * 8) + 2 * b * n * 6
}

/// Writes a response (Ok with `batch`, or a status without items) into `out`, which must be
/// exactly [`batch_response_len`]`(batch.len(), batch.max_points)` bytes for Ok, or the header
/// size otherwise. The clouds are `batch.obs` / `batch.next_obs` rounded to f16.
pub fn write_batch_response(out: &mut [u8], request_id: u64, status: BatchStatus, batch: &Batch) {
    write_batch_response_with(out, request_id, status, batch, &mut |obs, next| {
        f16_into(&batch.obs, obs);
        f16_into(&batch.next_obs, next);
    })
}

/// `src` as little-endian f16 bytes into `dst` (`2 * src.len()` bytes).
fn f16_into(src: &[f32], dst: &mut [u8]) {
    for (d, &v) in dst.chunks_exact_mut(2).zip(src) {
        d.copy_from_slice(&half::f16::from_f32(v).to_le_bytes());
    }
}

/// [`write_batch_response`] whose clouds `clouds(obs, next_obs)` writes: into each section,
/// item i's `max_points * 3` coordinates as little-endian f16 at byte `i * max_points * 6`
/// (the replay server copies them straight from its f16 store); `batch`'s own `obs` and
/// `next_obs` are not read.
pub fn write_batch_response_with(
    out: &mut [u8],
    request_id: u64,
    status: BatchStatus,
    batch: &Batch,
    clouds: &mut dyn FnMut(&mut [u8], &mut [u8]),
) {
    let b = if status == BatchStatus::Ok { batch.len() } else { 0 };
    let h = BatchResponseHeader {
        magic: MAGIC_RESPONSE,
        wire_version: WIRE_VERSION,
        request_id,
        status: status as u32,
        batch_size: b as u32,
        max_points: batch.max_points as u32,
        beta: batch.beta,
        table_size: batch.table_size,
    };
    let mut w = Writer { buf: out, at: 0 };
    w.put(bytemuck::bytes_of(&h));
    if b > 0 {
        w.put(bytemuck::cast_slice(&batch.keys));
        w.put(bytemuck::cast_slice(&batch.policy_versions));
        for &d in &batch.dones {
            w.put(&(d as u32).to_le_bytes());
        }
        for _ in 0..b {
            w.put(&[0; 4]); // dones padding
        }
        w.put(bytemuck::cast_slice(&batch.weights));
        w.put(bytemuck::cast_slice(&batch.probabilities));
        w.put(bytemuck::cast_slice(&batch.actions));
        w.put(bytemuck::cast_slice(&batch.returns));
        w.put(bytemuck::cast_slice(&batch.discounts));
        w.put(bytemuck::cast_slice(&batch.actor_ids));
        w.put(bytemuck::cast_slice(&batch.obs_num_points));
        w.put(bytemuck::cast_slice(&batch.next_num_points));
        let section = b * batch.max_points * 6;
        let rest = &mut w.buf[w.at..];
        assert_eq!(rest.len(), 2 * section, "write_batch_response: buffer length mismatch");
        let (obs, next) = rest.split_at_mut(section);
        clouds(obs, next);
        w.at += 2 * section;
    }
    assert_eq!(w.at, w.buf.len(), "write_batch_response: buffer length mismatch");
}

/// Decodes a response into (request id, status, batch).
pub fn decode_batch_response(msg: &[u8]) -> Result<(u64, BatchStatus, Batch), WireError> {
    let mut batch = Batch::default();
    let (id, status) = decode_batch_response_into(msg, &mut batch)?;
    Ok((id, status, batch))
}

/// [`decode_batch_response`] into `batch`, reusing its buffers (a learner drawing batches of one
/// size allocates, and faults in, its observation arrays once). On an error `batch` holds partial
/// contents.
pub fn decode_batch_response_into(msg: &[u8], batch: &mut Batch) -> Result<(u64, BatchStatus), WireError> {
    let mut r = Reader { buf: msg, at: 0 };
    let h: BatchResponseHeader = r.pod("batch response header")?;
    check_magic(h.magic, MAGIC_RESPONSE, h.wire_version)?;
    let status = match h.status {
        0 => BatchStatus::Ok,
        1 => BatchStatus::TimedOut,
        2 => BatchStatus::BadRequest,
        3 => BatchStatus::ShuttingDown,
        s => return Err(WireError::Field { field: "status", message: format!("unknown status {s}") }),
    };
    let b = h.batch_size as usize;
    let n = h.max_points as usize;
    batch.max_points = n;
    batch.beta = h.beta;
    batch.table_size = h.table_size;
    r.array_into("keys", b, &mut batch.keys)?;
    r.array_into("policy_versions", b, &mut batch.policy_versions)?;
    let dones = r.take("dones", b.saturating_mul(size_of::<u32>()))?;
    batch.dones.clear();
    batch.dones.extend(dones.chunks_exact(4).map(|d| d != [0; 4]));
    r.take("dones padding", b.saturating_mul(size_of::<u32>()))?;
    r.array_into("weights", b, &mut batch.weights)?;
    r.array_into("probabilities", b, &mut batch.probabilities)?;
    r.array_into("actions", b, &mut batch.actions)?;
    r.array_into("returns", b, &mut batch.returns)?;
    r.array_into("discounts", b, &mut batch.discounts)?;
    r.array_into("actor_ids", b, &mut batch.actor_ids)?;
    r.array_into("obs_num_points", b, &mut batch.obs_num_points)?;
    r.array_into("next_num_points", b, &mut batch.next_num_points)?;
    // Both counts come from the message: a product that overflows cannot be present.
    let section = b.checked_mul(n).and_then(|k| k.checked_mul(6)).ok_or_else(|| WireError::Field {
        field: "max_points",
        message: format!("batch_size {b} × max_points {n} overflows"),
    })?;
    f32_from_f16(r.take("obs", section)?, &mut batch.obs);
    f32_from_f16(r.take("next_obs", section)?, &mut batch.next_obs);
    r.finish()?;
    Ok((h.request_id, status))
}

/// Little-endian f16 bytes converted into `out` (resized to `bytes.len() / 2`): with
/// [`crate::f16::to_f32`] when the bytes are 2-aligned (as in a message), one value at a time
/// otherwise.
fn f32_from_f16(bytes: &[u8], out: &mut Vec<f32>) {
    out.resize(bytes.len() / 2, 0.0);
    match bytemuck::try_cast_slice::<u8, half::f16>(bytes) {
        Ok(h) if cfg!(target_endian = "little") => crate::f16::to_f32(h, out),
        _ => {
            for (o, b) in out.iter_mut().zip(bytes.chunks_exact(2)) {
                *o = half::f16::from_le_bytes([b[0], b[1]]).to_f32();
            }
        }
    }
}

/// One priority update.
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable)]
#[repr(C)]
pub struct PriorityUpdate {
    /// The item, as sampled.
    pub key: ItemKey,
    /// New (raw, before α) priority, e.g. |TD error| + ε; must be finite and ≥ 0.
    pub priority: f64,
}

/// Header of a priority update message; followed by `count` [`PriorityUpdate`]s.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Pod, Zeroable)]
#[repr(C)]
pub struct PriorityHeader {
    /// [`MAGIC_PRIORITY`].
    pub magic: u32,
    /// [`WIRE_VERSION`].
    pub wire_version: u32,
    /// Updates that follow.
    pub count: u32,
    /// Zero.
    pub _pad: u32,
}

/// Encodes priority updates.
pub fn encode_priorities(updates: &[PriorityUpdate]) -> Vec<u8> {
    let h = PriorityHeader { magic: MAGIC_PRIORITY, wire_version: WIRE_VERSION, count: updates.len() as u32, _pad: 0 };
    let mut v = Vec::with_capacity(16 + 24 * updates.len());
    v.extend_from_slice(bytemuck::bytes_of(&h));
    v.extend_from_slice(bytemuck::cast_slice(updates));
    v
}

/// Decodes priority updates.
pub fn decode_priorities(msg: &[u8]) -> Result<Vec<PriorityUpdate>, WireError> {
    let mut r = Reader { buf: msg, at: 0 };
    let h: PriorityHeader = r.pod("priority header")?;
    check_magic(h.magic, MAGIC_PRIORITY, h.wire_version)?;
    let u = r.array("priority updates", h.count as usize)?;
    r.finish()?;
    Ok(u)
}

/// Header of a weights broadcast; followed by `blob_len` bytes made by the `nets` crate.
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable)]
#[repr(C)]
pub struct WeightsHeader {
    /// [`MAGIC_WEIGHTS`].
    pub magic: u32,
    /// [`WIRE_VERSION`].
    pub wire_version: u32,
    /// Policy version (monotone; actors stamp transitions with it).
    pub version: u64,
    /// Learner updates done so far.
    pub learner_step: u64,
    /// Length of the blob.
    pub blob_len: u64,
    /// Exploration ε for the global schedule (negative: actors use their own).
    pub epsilon: f32,
    /// CRC32 of the blob.
    pub crc32: u32,
}

/// Weights as the learner publishes them and actors read them.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Weights {
    /// Policy version.
    pub version: u64,
    /// Learner updates done so far.
    pub learner_step: u64,
    /// ε of the global schedule, or negative.
    pub epsilon: f32,
    /// Serialized network weights (format owned by `nets`).
    pub blob: Vec<u8>,
}

/// Bytes of a weights message with a blob of `blob_len` bytes.
pub fn weights_len(blob_len: usize) -> usize {
    size_of::<WeightsHeader>() + blob_len
}

/// Writes a weights message into `out` (exactly [`weights_len`] bytes).
pub fn write_weights(out: &mut [u8], version: u64, learner_step: u64, epsilon: f32, blob: &[u8]) {
    let h = WeightsHeader {
        magic: MAGIC_WEIGHTS,
        wire_version: WIRE_VERSION,
        version,
        learner_step,
        blob_len: blob.len() as u64,
        epsilon,
        crc32: crc32fast::hash(blob),
    };
    let mut w = Writer { buf: out, at: 0 };
    w.put(bytemuck::bytes_of(&h));
    w.put(blob);
    assert_eq!(w.at, w.buf.len(), "write_weights: buffer length mismatch");
}

/// Reads only the header of a weights message (cheap: for the server's version tracking).
pub fn decode_weights_header(msg: &[u8]) -> Result<WeightsHeader, WireError> {
    let mut r = Reader { buf: msg, at: 0 };
    let h: WeightsHeader = r.pod("weights header")?;
    check_magic(h.magic, MAGIC_WEIGHTS, h.wire_version)?;
    Ok(h)
}

/// Decodes and checksums a weights message.
pub fn decode_weights(msg: &[u8]) -> Result<Weights, WireError> {
    let h = decode_weights_header(msg)?;
    let body = &msg[size_of::<WeightsHeader>()..];
    if body.len() as u64 != h.blob_len {
        return Err(WireError::Field {
            field: "blob_len",
            message: format!("{} != {} bytes present", h.blob_len, body.len()),
        });
    }
    if crc32fast::hash(body) != h.crc32 {
        return Err(WireError::Checksum);
    }
    Ok(Weights { version: h.version, learner_step: h.learner_step, epsilon: h.epsilon, blob: body.to_vec() })
}

/// The server's acknowledgement of one actor stream: every transition numbered below
/// `next_seq` of this incarnation has been received (stored or rejected, never lost).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Pod, Zeroable)]
#[repr(C)]
pub struct Ack {
    /// Actor id.
    pub actor_id: u32,
    /// Zero.
    pub _pad: u32,
    /// The stream's incarnation.
    pub incarnation: u64,
    /// One past the highest transition number received.
    pub next_seq: u64,
}

/// Encodes acknowledgements (the server publishes them newest-only).
pub fn encode_acks(acks: &[Ack]) -> Vec<u8> {
    let h = PriorityHeader { magic: MAGIC_ACKS, wire_version: WIRE_VERSION, count: acks.len() as u32, _pad: 0 };
    let mut v = Vec::with_capacity(16 + 24 * acks.len());
    v.extend_from_slice(bytemuck::bytes_of(&h));
    v.extend_from_slice(bytemuck::cast_slice(acks));
    v
}

/// Decodes acknowledgements.
pub fn decode_acks(msg: &[u8]) -> Result<Vec<Ack>, WireError> {
    let mut r = Reader { buf: msg, at: 0 };
    let h: PriorityHeader = r.pod("acks header")?;
    check_magic(h.magic, MAGIC_ACKS, h.wire_version)?;
    let a = r.array("acks", h.count as usize)?;
    r.finish()?;
    Ok(a)
}

/// Header of an inference request (actor → inference service); followed by `num_points`
/// points as `[f32; 3]` (agent frame; the service pads to `max_points` with zeros).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Pod, Zeroable)]
#[repr(C)]
pub struct InferenceRequestHeader {
    /// [`MAGIC_INFER_REQUEST`].
    pub magic: u32,
    /// [`WIRE_VERSION`].
    pub wire_version: u32,
    /// The asking actor (responses are addressed to it).
    pub actor_id: u32,
    /// Real points that follow.
    pub num_points: u32,
    /// Point slots of the network's input (`cloud.max_points`), checked by the service.
    pub max_points: u32,
    /// Padding (zero).
    pub _pad: u32,
    /// The actor's request number: a response to an older one is never used for a newer one.
    pub request_id: u64,
}

/// How an inference request was answered.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum InferenceStatus {
    /// Q-values follow, computed with the weights of `policy_version`.
    Ok = 0,
    /// The service has no weights yet (the learner has published none).
    NoWeights = 1,
    /// The request was malformed or does not fit the network (wrong `max_points`, too many points).
    BadRequest = 2,
}

/// An inference response (service → actors), one fixed-size message per request.
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable)]
#[repr(C)]
pub struct InferenceResponse {
    /// [`MAGIC_INFER_RESPONSE`].
    pub magic: u32,
    /// [`WIRE_VERSION`].
    pub wire_version: u32,
    /// The actor it answers.
    pub actor_id: u32,
    /// An [`InferenceStatus`].
    pub status: u32,
    /// The request it answers.
    pub request_id: u64,
    /// The weights version the Q-values were computed with (the action's policy version).
    pub policy_version: u64,
    /// Q-values, one per action ([`crate::action::Action::COUNT`]).
    pub q: [f32; crate::action::Action::COUNT],
    /// Padding (zero).
    pub _pad: [u32; 2],
}

/// Bytes of an inference request with `k` points.
pub fn inference_request_len(k: usize) -> usize {
    size_of::<InferenceRequestHeader>() + k * 12
}

/// Writes an inference request into `out` ([`inference_request_len`]`(len)` bytes): the first
/// `len` points of the padded observation `points` (`max_points · 3` floats).
pub fn write_inference_request(out: &mut [u8], actor_id: u32, request_id: u64, points: &[f32], len: usize) {
    let h = InferenceRequestHeader {
        magic: MAGIC_INFER_REQUEST,
        wire_version: WIRE_VERSION,
        actor_id,
        num_points: len as u32,
        max_points: (points.len() / 3) as u32,
        _pad: 0,
        request_id,
    };
    let mut w = Writer { buf: out, at: 0 };
    w.put(bytemuck::bytes_of(&h));
    w.put(bytemuck::cast_slice(&points[..len * 3]));
}

/// Decodes an inference request: its header and its real points (`num_points · 3` floats, read in
/// place).
pub fn decode_inference_request(msg: &[u8]) -> Result<(InferenceRequestHeader, ObsView<'_>), WireError> {
    let mut r = Reader { buf: msg, at: 0 };
    let h: InferenceRequestHeader = r.pod("inference request header")?;
    check_magic(h.magic, MAGIC_INFER_REQUEST, h.wire_version)?;
    if h.num_points > h.max_points {
        return Err(WireError::Field {
            field: "num_points",
            message: format!("{} points exceed max_points = {}", h.num_points, h.max_points),
        });
    }
    let bytes = r.take("inference request points", (h.num_points as usize).saturating_mul(12))?;
    r.finish()?;
    Ok((h, ObsView { seq: h.request_id, num_points: h.num_points, bytes }))
}

impl InferenceResponse {
    /// A response to `actor_id`'s request `request_id`.
    pub fn new(actor_id: u32, request_id: u64, status: InferenceStatus, policy_version: u64, q: &[f32]) -> Self {
        let mut r = InferenceResponse {
            magic: MAGIC_INFER_RESPONSE,
            wire_version: WIRE_VERSION,
            actor_id,
            status: status as u32,
            request_id,
            policy_version,
            q: [0.0; crate::action::Action::COUNT],
            _pad: [0; 2],
        };
        let n = q.len().min(r.q.len());
        r.q[..n].copy_from_slice(&q[..n]);
        r
    }

    /// The message's bytes.
    pub fn as_bytes(&self) -> &[u8] {
        bytemuck::bytes_of(self)
    }

    /// Decodes (and checks) a response.
    pub fn decode(msg: &[u8]) -> Result<(InferenceResponse, InferenceStatus), WireError> {
        let mut r = Reader { buf: msg, at: 0 };
        let h: InferenceResponse = r.pod("inference response")?;
        check_magic(h.magic, MAGIC_INFER_RESPONSE, h.wire_version)?;
        r.finish()?;
        let status = match h.status {
            0 => InferenceStatus::Ok,
            1 => InferenceStatus::NoWeights,
            2 => InferenceStatus::BadRequest,
            s => return Err(WireError::Field { field: "status", message: format!("unknown inference status {s}") }),
        };
        Ok((h, status))
    }
}

fn check_magic(found: u32, expected: u32, version: u32) -> Result<(), WireError> {
    if found != expected {
        return Err(WireError::BadMagic { found, expected });
    }
    if version != WIRE_VERSION {
        return Err(WireError::Version { found: version });
    }
    Ok(())
}

struct Writer<'a> {
    buf: &'a mut [u8],
    at: usize,
}

impl Writer<'_> {
    fn put(&mut self, bytes: &[u8]) {
        self.buf[self.at..self.at + bytes.len()].copy_from_slice(bytes);
        self.at += bytes.len();
    }
}

struct Reader<'a> {
    buf: &'a [u8],
    at: usize,
}

impl<'a> Reader<'a> {
    fn take(&mut self, what: &'static str, n: usize) -> Result<&'a [u8], WireError> {
        let have = self.buf.len() - self.at;
        if n > have {
            return Err(WireError::TooShort { what, need: n, have });
        }
        let s = &self.buf[self.at..self.at + n];
        self.at += n;
        Ok(s)
    }
    fn pod<T: Pod>(&mut self, what: &'static str) -> Result<T, WireError> {
        Ok(bytemuck::pod_read_unaligned(self.take(what, size_of::<T>())?))
    }
    fn array<T: Pod>(&mut self, what: &'static str, n: usize) -> Result<Vec<T>, WireError> {
        let bytes = self.take(what, n.saturating_mul(size_of::<T>()))?;
        let mut v = vec![T::zeroed(); n];
        bytemuck::cast_slice_mut::<T, u8>(&mut v).copy_from_slice(bytes);
        Ok(v)
    }
    /// `n` values into `v` (resized to `n`, its allocation reused).
    fn array_into<T: Pod>(&mut self, what: &'static str, n: usize, v: &mut Vec<T>) -> Result<(), WireError> {
        let bytes = self.take(what, n.saturating_mul(size_of::<T>()))?;
        v.resize(n, T::zeroed());
        bytemuck::cast_slice_mut::<T, u8>(v).copy_from_slice(bytes);
        Ok(())
    }
    fn finish(&self) -> Result<(), WireError> {
        match self.buf.len() - self.at {
            0 => Ok(()),
            n => Err(WireError::Trailing(n)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn batch_roundtrip() {
        let b = Batch {
            keys: vec![ItemKey { generation: 5, slot: 1, _pad: 0 }],
            weights: vec![0.5],
            probabilities: vec![0.1],
            actions: vec![3],
            returns: vec![1.5],
            discounts: vec![0.97],
            dones: vec![true],
            policy_versions: vec![9],
            actor_ids: vec![2],
            obs: vec![1.0; 6],
            obs_num_points: vec![1],
            next_obs: vec![2.0; 6],
            next_num_points: vec![2],
            max_points: 2,
            beta: 0.4,
            table_size: 10,
        };
        let mut out = vec![0u8; batch_response_len(1, 2)];
        write_batch_response(&mut out, 77, BatchStatus::Ok, &b);
        let (id, st, d) = decode_batch_response(&out).unwrap();
        assert_eq!((id, st), (77, BatchStatus::Ok));
        assert_eq!(d, b);
        assert!(decode_batch_response(&out[..out.len() - 1]).is_err());
        // Clouds travel as f16: what arrives is each coordinate rounded to f16, whichever way the
        // sender wrote them.
        let mut r = b.clone();
        r.obs = vec![0.1, -3.3, 1e-3, 7.77, 100.5, 0.0];
        let mut a = vec![0u8; batch_response_len(1, 2)];
        write_batch_response(&mut a, 1, BatchStatus::Ok, &r);
        let mut c = vec![0u8; batch_response_len(1, 2)];
        write_batch_response_with(&mut c, 1, BatchStatus::Ok, &r, &mut |o, n| {
            for (k, v) in r.obs.iter().enumerate() {
                o[2 * k..2 * k + 2].copy_from_slice(&half::f16::from_f32(*v).to_le_bytes());
            }
            n.copy_from_slice(&a[a.len() - n.len()..]);
        });
        assert_eq!(a, c);
        let (_, _, d) = decode_batch_response(&a).unwrap();
        let want: Vec<f32> = r.obs.iter().map(|&v| half::f16::from_f32(v).to_f32()).collect();
        assert_eq!(d.obs, want);
        assert!(d.obs.iter().zip(&r.obs).all(|(x, y)| (x - y).abs() <= y.abs() / 1024.0));
        // An odd offset (a copy of the message out of place) decodes the same.
        let mut shifted = vec![0u8; a.len() + 1];
        shifted[1..].copy_from_slice(&a);
        assert_eq!(decode_batch_response(&shifted[1..]).unwrap().2, d);
    }

    #[test]
    fn transition_rejects_garbage() {
        let c = Cloud::from_points(&[[0.0; 3]; 3], 2);
        assert_eq!(c.num_points, 2);
        let t = TransitionHeader::new(1, 1, 0, 0, 1, 0, 0.0, 0.9, false, 0, None, 2);
        let mut m = encode_transition(&t, &[(0, &c)]);
        assert!(decode_transition(&m).is_ok());
        m.push(0);
        assert_eq!(decode_transition(&m), Err(WireError::Trailing(1)));
        m[4] = 9;
        assert!(matches!(decode_transition(&m), Err(WireError::Version { .. })));
        assert!(matches!(decode_transition(&[1, 2, 3]), Err(WireError::TooShort { .. })));
    }

    #[test]
    fn weights_checksum() {
        let mut m = vec![0u8; weights_len(3)];
        write_weights(&mut m, 4, 10, 0.5, &[1, 2, 3]);
        assert_eq!(decode_weights(&m).unwrap().version, 4);
        let last = m.len() - 1;
        m[last] ^= 1;
        assert_eq!(decode_weights(&m), Err(WireError::Checksum));
    }
}
