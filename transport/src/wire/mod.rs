//! Wire types exchanged between processes (transitions, batches, priority updates, weights).
//!
//! These are plain Rust structs plus a byte layout: every message is a flat little-endian byte
//! string made of [`bytemuck::Pod`] headers and arrays, so a transport can write it straight into
//! shared memory (iceoryx2 `[u8]` slices, this crate's `Ipc` transport) or any byte stream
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
//! use common::cloud::PaddedCloud;
//! use transport::wire::*;
//! let c = PaddedCloud::from_points(&[[1.0, 2.0, 3.0]], 4);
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
/// Version 3: a weights message carries the fingerprint of its network's config.
pub const WIRE_VERSION: u32 = 3;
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

mod acks;
mod batch;
mod inference;
mod priority;
mod transition;
mod weights;

pub use acks::*;
pub use batch::*;
pub use inference::*;
pub use priority::*;
pub use transition::*;
pub use weights::*;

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
    use common::cloud::PaddedCloud;

    #[test]
    fn batch_roundtrip() {
        let b = Batch {
            keys: vec![ItemKey { generation: 5, slot: 1, _pad: 0 }],
            is_weights: vec![0.5],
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
        let c = PaddedCloud::from_points(&[[0.0; 3]; 3], 2);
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
        write_weights(&mut m, 4, 10, 0.5, 0xfeed, &[1, 2, 3]);
        assert_eq!(decode_weights(&m).unwrap().version, 4);
        assert_eq!(decode_weights(&m).unwrap().network, 0xfeed);
        let last = m.len() - 1;
        m[last] ^= 1;
        assert_eq!(decode_weights(&m), Err(WireError::Checksum));
    }
}
