//! What the table counts: why a transition was refused ([`RejectReason`]), per actor stream
//! ([`ActorCounters`]) and in all ([`TableCounters`], with the [`Counts`] the stats report as they are;
//! persisted in snapshots).

use std::collections::HashMap;

use serde::{Deserialize, Serialize};

/// Why a transition was rejected (each is counted separately).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, thiserror::Error)]
pub enum RejectReason {
    /// The message could not be decoded (truncated, wrong magic, bad counts).
    #[error("malformed message")]
    Malformed,
    /// The message was written by another wire version.
    #[error("unknown wire version")]
    WireVersion,
    /// `max_points` differs from the server's `cloud.max_points`.
    #[error("wrong cloud shape")]
    Shape,
    /// A NaN or infinite value (coordinates, return, discount, priority).
    #[error("NaN or infinite value")]
    NonFinite,
    /// A coordinate beyond `replay.max_abs_coord`.
    #[error("coordinate out of range")]
    CoordinateRange,
    /// Action index ≥ the number of actions.
    #[error("action out of range")]
    ActionRange,
    /// Discount outside [0, 1].
    #[error("discount out of range")]
    DiscountRange,
    /// Negative-zero/NaN-free but otherwise invalid flags (done not 0/1).
    #[error("invalid done flag")]
    BadFlag,
    /// A policy version newer than any the learner has published.
    #[error("unknown policy version")]
    UnknownPolicyVersion,
    /// The transition references an observation the server does not hold for this stream
    /// (never sent, rejected, or older than the observation window).
    #[error("unknown observation")]
    UnknownObservation,
    /// A transition number at or below one already seen on this stream (replayed message).
    #[error("out-of-order or duplicate transition")]
    OutOfOrder,
    /// A transition number that cannot follow the stream's (`u64::MAX`, or further ahead than
    /// `streams::MAX_SEQ_JUMP`): refused without moving the stream.
    #[error("transition number out of range")]
    SequenceRange,
    /// A new actor id while the table holds all the streams it may and none has been idle long
    /// enough to give its place (`replay.max_streams`, `replay.stream_idle_s`).
    #[error("too many actor streams")]
    TooManyStreams,
}

impl RejectReason {
    /// Every reason, in the order of [`RejectReason::index`].
    pub const ALL: [RejectReason; 13] = [
        RejectReason::Malformed,
        RejectReason::WireVersion,
        RejectReason::Shape,
        RejectReason::NonFinite,
        RejectReason::CoordinateRange,
        RejectReason::ActionRange,
        RejectReason::DiscountRange,
        RejectReason::BadFlag,
        RejectReason::UnknownPolicyVersion,
        RejectReason::UnknownObservation,
        RejectReason::OutOfOrder,
        RejectReason::SequenceRange,
        RejectReason::TooManyStreams,
    ];
    /// Position in [`RejectReason::ALL`].
    pub fn index(self) -> usize {
        RejectReason::ALL.iter().position(|&r| r == self).expect("listed")
    }
    /// snake_case name (stats keys, Prometheus labels).
    pub fn name(self) -> &'static str {
        match self {
            RejectReason::Malformed => "malformed",
            RejectReason::WireVersion => "wire_version",
            RejectReason::Shape => "shape",
            RejectReason::NonFinite => "non_finite",
            RejectReason::CoordinateRange => "coordinate_range",
            RejectReason::ActionRange => "action_range",
            RejectReason::DiscountRange => "discount_range",
            RejectReason::BadFlag => "bad_flag",
            RejectReason::UnknownPolicyVersion => "unknown_policy_version",
            RejectReason::UnknownObservation => "unknown_observation",
            RejectReason::OutOfOrder => "out_of_order",
            RejectReason::SequenceRange => "sequence_range",
            RejectReason::TooManyStreams => "too_many_streams",
        }
    }
}

/// Per-actor counters.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ActorCounters {
    /// Transitions stored.
    pub inserts: u64,
    /// Transitions rejected.
    pub rejected: u64,
    /// Gaps in the transition numbering (lost messages, e.g. a publisher killed mid-send).
    pub gaps: u64,
    /// Transitions missing in those gaps.
    pub missing: u64,
    /// Restarts seen (new incarnations).
    pub restarts: u64,
    /// Last message, milliseconds since the Unix epoch.
    pub last_seen_ms: u64,
    /// Current incarnation.
    pub incarnation: u64,
    /// Messages received on the current incarnation (stored or rejected).
    pub received_this_incarnation: u64,
    /// Policy version of the actor's newest stored transition (an actor stuck on an old version
    /// shows here as a growing lag behind the newest published version).
    #[serde(default)]
    pub policy_version: u64,
}

/// The table's counters that [`crate::stats::Stats`] reports as they are (flattened into both, so
/// the snapshot's and the stats' JSON keep the plain field names).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Counts {
    /// Priority updates applied.
    pub updates_applied: u64,
    /// Priority updates dropped because their item was evicted (generation mismatch).
    pub updates_dropped: u64,
    /// Priority updates refused as invalid (NaN, negative, slot out of range).
    pub updates_invalid: u64,
    /// Priority updates above `replay.max_priority`, applied at that ceiling.
    #[serde(default)]
    pub updates_clamped: u64,
    /// Transitions sent with a priority above the running maximum, stored at the maximum (a
    /// sender may lower its transition's entry priority, never raise it).
    #[serde(default)]
    pub priorities_clamped: u64,
    /// Streams that gave their place to a new actor id after `replay.stream_idle_s` of silence.
    #[serde(default)]
    pub streams_expired: u64,
}

/// Counters of the table (persisted in snapshots).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct TableCounters {
    /// Transitions stored, ever (= next generation).
    pub inserts: u64,
    /// Transitions rejected, by [`RejectReason::index`].
    pub rejected: Vec<u64>,
    /// Items sampled, ever.
    pub sampled: u64,
    /// Batches served.
    pub batches: u64,
    /// The priority-update counters, reported by the stats under the same names.
    #[serde(flatten)]
    pub counts: Counts,
    /// Items evicted (FIFO).
    pub evicted: u64,
    /// Per actor id (of the streams held: an expired stream's counters go with it).
    pub actors: HashMap<u32, ActorCounters>,
    /// Largest raw priority ever set by a priority update (at most `replay.max_priority`); 0
    /// before any. A transition enters at the max of this and `replay.default_priority`
    /// (PER/Rainbow: new data at the maximum priority seen so far), or lower if its sender asked
    /// for less; a priority sent with a transition never raises it. Persisted in snapshots so a
    /// restored table keeps inserting at the same level (clamped to the ceiling on restore).
    #[serde(default)]
    pub max_priority: f64,
}
