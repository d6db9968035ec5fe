//! Weight broadcasts (learner → actors): the header and the blob made by the `nets` crate.

#[allow(unused_imports)]
use super::*;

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
    /// The fingerprint of the publishing learner's `network` config
    /// (`common::config::Config::network_fingerprint`): an actor whose own differs refuses these
    /// weights and keeps the ones it has.
    pub network: u64,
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
    /// The fingerprint of the network config the weights belong to (see [`WeightsHeader::network`]).
    pub network: u64,
    /// Serialized network weights (format owned by `nets`).
    pub blob: Vec<u8>,
}

/// Bytes of a weights message with a blob of `blob_len` bytes.
pub fn weights_len(blob_len: usize) -> usize {
    size_of::<WeightsHeader>() + blob_len
}

/// Writes a weights message into `out` (exactly [`weights_len`] bytes).
pub fn write_weights(out: &mut [u8], version: u64, learner_step: u64, epsilon: f32, network: u64, blob: &[u8]) {
    let h = WeightsHeader {
        network,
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
    Ok(Weights {
        version: h.version,
        learner_step: h.learner_step,
        epsilon: h.epsilon,
        network: h.network,
        blob: body.to_vec(),
    })
}
