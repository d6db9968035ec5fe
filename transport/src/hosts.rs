//! What the learner host's bridge tells the replay server about the actor hosts: the file it writes
//! (`<run dir>/bridge/hosts.json`) and the id range of remote actors.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

/// Actor ids the learner host's bridge gives remote actors start here (local actors' ids are
/// below `actors.count`).
pub const REMOTE_ID_BASE: u32 = 1_000_000;

/// What the learner host's bridge writes to `<run dir>/bridge/hosts.json` (atomically, every
/// second) for the server's stats to merge.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct BridgeHosts {
    /// Unix time of the write, in milliseconds.
    pub written_unix_ms: u64,
    /// Every actor host seen since the run began (the id map is kept across bridge restarts).
    pub hosts: Vec<BridgeHost>,
    /// Messages refused because their key named no usable host (or one host too many).
    #[serde(default)]
    pub unknown_hosts: u64,
    /// Messages refused because they were not signed by the host their key names (a peer
    /// publishing as another host, or one the learner host's `transport.dictionary_file` lacks).
    #[serde(default)]
    pub identity_refused: u64,
    /// Hosts forgotten after `transport.host_expiry_s` without a message.
    #[serde(default)]
    pub expired_hosts: u64,
    /// Messages whose envelope did not decode (bad CRC, length or wire version), under any key:
    /// they change no host's state (see [`BridgeHost::undecodable`]).
    #[serde(default)]
    pub undecodable: u64,
}

/// One actor host as the learner host's bridge sees it.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct BridgeHost {
    /// Its name (the last segment of its key expressions).
    pub host: String,
    /// Its actors: (id on that host, id in this server).
    pub actor_ids: Vec<(u32, u32)>,
    /// Messages received.
    pub received: u64,
    /// Transitions forwarded into the replay server.
    pub forwarded: u64,
    /// Refusals by reason (`malformed`, `flood`, `overflow`, `identity`, …) of messages that
    /// decoded.
    pub refused: BTreeMap<String, u64>,
    /// Messages under its key whose envelope did not decode, by reason (`wire_version`, `crc`,
    /// `malformed`): anyone could have sent them, so they are neither `received` nor refused,
    /// and they do not keep the host from expiring.
    #[serde(default)]
    pub undecodable: BTreeMap<String, u64>,
    /// Transitions missing in the envelope sequence numbers.
    pub lost: u64,
    /// Transitions the host reported dropping from its buffer while the link was down.
    pub dropped_at_host: u64,
    /// Unix time of its last message, in milliseconds.
    pub last_seen_unix_ms: u64,
    /// Its bridge's incarnation (0: none seen yet). This and the next two fields are what a
    /// restarted learner-host bridge continues from, so it does not count everything the host
    /// sent before as lost.
    #[serde(default)]
    pub incarnation: u64,
    /// The next transition sequence number expected of that incarnation.
    #[serde(default)]
    pub next_seq: u64,
    /// Transitions of that incarnation disposed of (forwarded, refused or lost): the host's
    /// credit. It includes those queued at the time of writing ([`BridgeHost::queued`]): a
    /// successor would never forward them.
    #[serde(default)]
    pub done: u64,
    /// Transitions queued, not yet forwarded, when the file was written: lost if the bridge dies
    /// before the next write (a successor counts them as `lost`).
    #[serde(default)]
    pub queued: u64,
    /// The learner host found that incarnation's hello compatible: a restarted learner-host
    /// bridge goes on admitting its transitions without waiting for a new hello.
    #[serde(default)]
    pub hello_ok: bool,
}

impl BridgeHosts {
    /// Reads the bridge's file; `None` when there is none (a one-host run) or it is unreadable.
    pub fn read(path: &std::path::Path) -> Option<BridgeHosts> {
        serde_json::from_str(&std::fs::read_to_string(path).ok()?).ok()
    }
}
