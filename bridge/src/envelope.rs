//! The envelope around every message that crosses hosts, and the small control payloads only the
//! bridges exchange.
//!
//! A Zenoh message is one [`Header`] (magic, [`transport::wire::WIRE_VERSION`], kind, CRC-32,
//! sender incarnation, sequence number, payload length, signature) followed by the payload: a
//! transition or weights message of [`transport::wire`] unchanged, or a [`HostAck`] /
//! [`HostStatus`]. The CRC covers the header (with its CRC field zero) and the payload, so a
//! truncated, corrupted or foreign message is refused before anything reads its payload.
//!
//! **Identity**: an actor host signs what it sends ([`encode_signed`]) with HMAC-SHA256 keyed by
//! its password, over its host name, the header (CRC and signature zero) and the payload; the
//! learner host checks the signature against the password its `transport.dictionary_file` holds
//! for the host the key expression names ([`Envelope::signed_by`]), so a peer that authenticated
//! as one host cannot publish as another (nor reset that host's sequence numbers and credit).
//! Unsigned messages (`transport.insecure` runs) carry a zero signature.
//!
//! The learner host is authenticated the same way, with no secret of its own: what it sends one
//! actor host (weights, acknowledgements, a refusal) is signed with *that host's* password over
//! [`downward`]`(host)` in place of the sender's name, so it cannot be replayed upward, nor taken
//! from another host's stream, and a peer that does not hold the host's password (another actor
//! host, say) cannot forge it. An actor host with a password drops whatever does not verify.
//!
//! ```
//! use bridge::envelope::{decode, encode, Kind};
//! let m = encode(Kind::Transition, 7, 3, b"payload");
//! let e = decode(&m).unwrap();
//! assert_eq!((e.kind, e.incarnation, e.seq, e.payload), (Kind::Transition, 7, 3, &b"payload"[..]));
//! let mut bad = m.clone();
//! *bad.last_mut().unwrap() ^= 1;
//! assert!(decode(&bad).is_err());
//! ```

use bytemuck::{Pod, Zeroable};

/// `PSZ2`: a pointseek message between hosts (the second envelope layout, with a signature; the
/// first, `PSZN`, is refused as foreign).
pub const MAGIC: u32 = u32::from_le_bytes(*b"PSZ2");

/// Bytes of a signature (HMAC-SHA256).
pub const SIGNATURE: usize = 32;

type HmacSha256 = hmac::Hmac<sha2::Sha256>;

/// Fixed part of every message between hosts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Pod, Zeroable)]
#[repr(C)]
pub struct Header {
    /// [`MAGIC`].
    pub magic: u32,
    /// [`transport::wire::WIRE_VERSION`] of the sender.
    pub wire_version: u32,
    /// [`Kind`] as a number.
    pub kind: u32,
    /// CRC-32 of this header (with `crc32` = 0) and the payload.
    pub crc32: u32,
    /// The sending bridge process (random per start): sequence numbers restart with it.
    pub incarnation: u64,
    /// Number of this message among the sender's messages of its kind (0, 1, …).
    pub seq: u64,
    /// Payload bytes after the header.
    pub len: u64,
    /// HMAC-SHA256 of the sender's host name, this header (with `crc32` and `signature` zero) and
    /// the payload, keyed by the sender's password; zero when unsigned.
    pub signature: [u8; SIGNATURE],
}

/// What the payload is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    /// A transition message (actor host → learner host).
    Transition = 1,
    /// A weights message (learner host → every actor host).
    Weights = 2,
    /// A [`HostAck`] followed by an acknowledgement table (learner host → one actor host).
    Acks = 3,
    /// A [`HostStatus`] (actor host → learner host, with every heartbeat).
    Status = 4,
    /// A [`Hello`] (actor host → learner host, with every heartbeat until the learner host has
    /// checked it): the fields both hosts' configs must agree on.
    Hello = 5,
    /// Learner host → one actor host: its [`Hello`] does not match the learner host's config;
    /// the payload is the refused incarnation (8 bytes) and the reason in UTF-8, naming the
    /// first differing field ([`encode_refusal`]).
    Refused = 6,
}

impl Kind {
    fn from_u32(v: u32) -> Option<Kind> {
        Some(match v {
            1 => Kind::Transition,
            2 => Kind::Weights,
            3 => Kind::Acks,
            4 => Kind::Status,
            5 => Kind::Hello,
            6 => Kind::Refused,
            _ => return None,
        })
    }
}

/// Why a message between hosts was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum EnvelopeError {
    /// Shorter than a header.
    #[error("message of {0} bytes is shorter than the {1}-byte envelope header")]
    Short(usize, usize),
    /// Not a pointseek message.
    #[error("bad magic {0:#010x} (not a pointseek message)")]
    Magic(u32),
    /// Another wire version.
    #[error("wire version {found}, this build speaks {expected}")]
    Version {
        /// The sender's version.
        found: u32,
        /// Ours.
        expected: u32,
    },
    /// An unknown kind.
    #[error("unknown message kind {0}")]
    Kind(u32),
    /// The payload length does not match the header.
    #[error("header declares {declared} payload bytes, message carries {actual}")]
    Length {
        /// Declared.
        declared: u64,
        /// Present.
        actual: usize,
    },
    /// The CRC does not match (corrupted or tampered on the way).
    #[error("CRC mismatch: header {expected:#010x}, computed {found:#010x}")]
    Crc {
        /// In the header.
        expected: u32,
        /// Computed.
        found: u32,
    },
}

impl EnvelopeError {
    /// The counter a refusal goes to in the per-host stats.
    pub fn reason(&self) -> &'static str {
        match self {
            EnvelopeError::Version { .. } => "wire_version",
            EnvelopeError::Crc { .. } => "crc",
            _ => "malformed",
        }
    }
}

/// A decoded envelope (the payload borrowed from the message).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Envelope<'a> {
    /// The header as received.
    pub header: Header,
    /// What the payload is.
    pub kind: Kind,
    /// The sending process.
    pub incarnation: u64,
    /// Sequence number within the sender's messages of this kind.
    pub seq: u64,
    /// The payload.
    pub payload: &'a [u8],
}

const HEADER: usize = std::mem::size_of::<Header>();

/// The name the learner host signs messages to `host` under: not a host name (`>` is not allowed
/// in one), so no upward message's signature is valid for it.
pub fn downward(host: &str) -> String {
    format!("learner-host>{host}")
}

fn mac(host: &str, key: &[u8], header: &Header, payload: &[u8]) -> HmacSha256 {
    use hmac::{KeyInit, Mac};
    let mut h = *header;
    h.crc32 = 0;
    h.signature = [0; SIGNATURE];
    let mut m = HmacSha256::new_from_slice(key).expect("HMAC takes keys of any length");
    m.update(&(host.len() as u64).to_le_bytes());
    m.update(host.as_bytes());
    m.update(bytemuck::bytes_of(&h));
    m.update(payload);
    m
}

impl Envelope<'_> {
    /// Whether `host`, holding `key`, signed this message (compared in constant time).
    pub fn signed_by(&self, host: &str, key: &[u8]) -> bool {
        use hmac::Mac;
        mac(host, key, &self.header, self.payload).verify_slice(&self.header.signature).is_ok()
    }
}

fn crc(header: &Header, payload: &[u8]) -> u32 {
    let mut h = *header;
    h.crc32 = 0;
    let mut c = crc32fast::Hasher::new();
    c.update(bytemuck::bytes_of(&h));
    c.update(payload);
    c.finalize()
}

/// Wraps `payload`, unsigned.
pub fn encode(kind: Kind, incarnation: u64, seq: u64, payload: &[u8]) -> Vec<u8> {
    encode_signed(kind, incarnation, seq, payload, None)
}

/// Wraps `payload`, signed by `signer` (its host name and password) when given.
pub fn encode_signed(kind: Kind, incarnation: u64, seq: u64, payload: &[u8], signer: Option<(&str, &[u8])>) -> Vec<u8> {
    let mut h = Header {
        magic: MAGIC,
        wire_version: transport::wire::WIRE_VERSION,
        kind: kind as u32,
        crc32: 0,
        incarnation,
        seq,
        len: payload.len() as u64,
        signature: [0; SIGNATURE],
    };
    if let Some((host, key)) = signer {
        use hmac::Mac;
        h.signature = mac(host, key, &h, payload).finalize().into_bytes().into();
    }
    h.crc32 = crc(&h, payload);
    let mut v = Vec::with_capacity(HEADER + payload.len());
    v.extend_from_slice(bytemuck::bytes_of(&h));
    v.extend_from_slice(payload);
    v
}

/// Checks and unwraps a message; never trusts a byte of it.
pub fn decode(msg: &[u8]) -> Result<Envelope<'_>, EnvelopeError> {
    if msg.len() < HEADER {
        return Err(EnvelopeError::Short(msg.len(), HEADER));
    }
    let h: Header = bytemuck::pod_read_unaligned(&msg[..HEADER]);
    if h.magic != MAGIC {
        return Err(EnvelopeError::Magic(h.magic));
    }
    if h.wire_version != transport::wire::WIRE_VERSION {
        return Err(EnvelopeError::Version { found: h.wire_version, expected: transport::wire::WIRE_VERSION });
    }
    let payload = &msg[HEADER..];
    if h.len != payload.len() as u64 {
        return Err(EnvelopeError::Length { declared: h.len, actual: payload.len() });
    }
    let found = crc(&h, payload);
    if found != h.crc32 {
        return Err(EnvelopeError::Crc { expected: h.crc32, found });
    }
    let kind = Kind::from_u32(h.kind).ok_or(EnvelopeError::Kind(h.kind))?;
    Ok(Envelope { header: h, kind, incarnation: h.incarnation, seq: h.seq, payload })
}

/// Learner host → one actor host: how far its transitions have got, then (after this struct)
/// the replay server's acknowledgement table for that host's actors, with their own ids.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Pod, Zeroable)]
#[repr(C)]
pub struct HostAck {
    /// The actor-host bridge incarnation these counts are about (0: none heard yet).
    pub incarnation: u64,
    /// Transitions of that incarnation the learner host is done with (forwarded into the replay
    /// server, refused, or counted lost): the actor host's flow-control credit.
    pub done: u64,
    /// 1 once this learner-host bridge has checked the host's [`Hello`] and found it compatible
    /// (0: not heard yet; the actor host sends it again).
    pub hello: u64,
}

/// Actor host → learner host, with every heartbeat.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Pod, Zeroable)]
#[repr(C)]
pub struct HostStatus {
    /// Transitions dropped from the buffer while the link was down, since the bridge started.
    pub dropped: u64,
    /// Transitions waiting in the buffer.
    pub buffered: u64,
    /// Transitions sent since the bridge started.
    pub sent: u64,
    /// The newest weights version the host has received (0: none): the learner host publishes
    /// the newest weights again for a host that missed them.
    pub weights_version: u64,
}

/// Actor host → learner host: `common::config::Config::compatibility` of the actor host's
/// config, as JSON.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Hello {
    /// `(section.field, value as JSON)` pairs, in the config's order.
    pub compatibility: Vec<(String, String)>,
}

impl Hello {
    /// The message of `cfg`.
    pub fn of(cfg: &common::config::Config) -> Hello {
        Hello { compatibility: cfg.compatibility() }
    }
    /// As a payload.
    pub fn encode(&self) -> Vec<u8> {
        serde_json::to_vec(self).expect("a hello serializes")
    }
    /// From a payload (None: not a hello).
    pub fn decode(payload: &[u8]) -> Option<Hello> {
        serde_json::from_slice(payload).ok()
    }
    /// Why `theirs` (of `host`) cannot join a run of `self`: the first differing field with both
    /// values; None when they agree.
    pub fn refusal(&self, theirs: &Hello, host: &str) -> Option<String> {
        common::config::first_difference(&self.compatibility, &theirs.compatibility).map(|(field, ours, t)| {
            // The field, its value there and the name come from the peer: escaped and cut.
            let (field, t, host) = (crate::shown(&field, 80), crate::shown(&t, 200), crate::shown(host, 80));
            format!(
                "actor host {host} is incompatible with the learner host: {field} is {t} on {host} and {ours} on the learner host (every host of a run must agree on network, scenario, sensor, cloud, reward, env, rainbow.n_step and rainbow.gamma)"
            )
        })
    }
}

/// The payload of a [`Kind::Refused`]: the actor-host incarnation whose hello was refused
/// (a successor with a mended config must not take it for itself), then the reason.
pub fn encode_refusal(incarnation: u64, why: &str) -> Vec<u8> {
    let mut v = incarnation.to_le_bytes().to_vec();
    v.extend_from_slice(why.as_bytes());
    v
}

/// Decodes what [`encode_refusal`] wrote: the incarnation and the reason.
pub fn decode_refusal(payload: &[u8]) -> Option<(u64, String)> {
    let incarnation = u64::from_le_bytes(payload.get(..8)?.try_into().ok()?);
    Some((incarnation, String::from_utf8_lossy(&payload[8..]).into_owned()))
}

/// Encodes a [`HostAck`] and an acknowledgement table.
pub fn encode_host_ack(ack: &HostAck, table: &[transport::wire::Ack]) -> Vec<u8> {
    let mut v = bytemuck::bytes_of(ack).to_vec();
    v.extend_from_slice(&transport::wire::encode_acks(table));
    v
}

/// Decodes what [`encode_host_ack`] wrote.
pub fn decode_host_ack(payload: &[u8]) -> Option<(HostAck, &[u8])> {
    let n = std::mem::size_of::<HostAck>();
    if payload.len() < n {
        return None;
    }
    let a: HostAck = bytemuck::pod_read_unaligned(&payload[..n]);
    let table = &payload[n..];
    transport::wire::decode_acks(table).ok()?;
    Some((a, table))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_corruption_is_refused_with_its_reason() {
        let m = encode(Kind::Weights, 1, 2, &[1, 2, 3, 4]);
        assert_eq!(decode(&m).unwrap().payload, &[1, 2, 3, 4]);
        assert_eq!(decode(&m[..10]).unwrap_err().reason(), "malformed");
        assert_eq!(decode(&m[..m.len() - 1]).unwrap_err(), EnvelopeError::Length { declared: 4, actual: 3 });
        let mut v = m.clone();
        v[4] ^= 0xff; // wire version
        assert_eq!(decode(&v).unwrap_err().reason(), "wire_version");
        let mut c = m.clone();
        c[20] ^= 1; // incarnation bit: CRC
        assert_eq!(decode(&c).unwrap_err().reason(), "crc");
        let mut k = m.clone();
        k[0] ^= 1;
        assert!(matches!(decode(&k).unwrap_err(), EnvelopeError::Magic(_)));
    }

    #[test]
    fn a_signature_binds_the_host_its_password_and_every_byte() {
        let m = encode_signed(Kind::Transition, 7, 3, b"payload", Some(("node-a", b"s3cret")));
        let e = decode(&m).unwrap();
        assert!(e.signed_by("node-a", b"s3cret"));
        assert!(!e.signed_by("node-b", b"s3cret"), "another host name");
        assert!(!e.signed_by("node-a", b"other"), "another password");
        assert!(!decode(&encode(Kind::Transition, 7, 3, b"payload")).unwrap().signed_by("node-a", b"s3cret"));
        // A changed sequence number with a recomputed CRC (what a forger can do) fails the signature.
        let mut h: Header = bytemuck::pod_read_unaligned(&m[..HEADER]);
        h.seq = 0;
        h.crc32 = 0;
        h.crc32 = crc(&h, b"payload");
        let mut forged = bytemuck::bytes_of(&h).to_vec();
        forged.extend_from_slice(b"payload");
        assert!(!decode(&forged).unwrap().signed_by("node-a", b"s3cret"));
    }

    #[test]
    fn a_refusal_names_its_incarnation() {
        let p = encode_refusal(42, "network.features is 32 on a and 16 on the learner host");
        assert_eq!(decode_refusal(&p), Some((42, "network.features is 32 on a and 16 on the learner host".into())));
        assert_eq!(decode_refusal(&p[..7]), None);
    }

    #[test]
    fn host_ack_round_trips() {
        let t = [transport::wire::Ack { actor_id: 3, _pad: 0, incarnation: 9, next_seq: 11 }];
        let p = encode_host_ack(&HostAck { incarnation: 5, done: 40, hello: 1 }, &t);
        let (a, table) = decode_host_ack(&p).unwrap();
        assert_eq!((a.incarnation, a.done), (5, 40));
        assert_eq!(transport::wire::decode_acks(table).unwrap(), t.to_vec());
        assert!(decode_host_ack(&p[..p.len() - 2]).is_none());
    }
}
