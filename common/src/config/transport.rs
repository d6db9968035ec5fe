//! Config of how the hosts of a run are joined (ARCHITECTURE.md, "Several hosts").
//!
//! One host is the learner host (replay server, learner, its own actors); any number of actor
//! hosts run actors only. Actors always talk to their own host over iceoryx2; with
//! `kind = "zenoh"` a bridge process on every host carries the actor traffic between hosts over
//! Zenoh (`bridge` crate). Zenoh's scouting (multicast and gossip) is always off: a peer connects
//! to the locators it is given and to nothing else.

use serde::{Deserialize, Serialize};

use super::Checker;

/// How the processes of a run reach each other.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TransportKind {
    /// Every process on one host, over iceoryx2 shared memory.
    #[default]
    Iceoryx2,
    /// Several hosts: iceoryx2 on each host, Zenoh between hosts through one bridge per host.
    Zenoh,
}

/// Multi-host transport: locators, authentication, buffering and admission limits.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TransportConfig {
    /// `iceoryx2` (one host) or `zenoh` (a learner host plus actor hosts).
    pub kind: TransportKind,
    /// Learner host: the Zenoh locators it listens on, e.g. `["tcp/10.0.0.1:7447"]` (only these:
    /// give the address of the interface the actor hosts reach, not 0.0.0.0, to listen on one
    /// network only). Empty on an actor host.
    pub listen: Vec<String>,
    /// Actor host: the learner host's locators to connect to, e.g. `["tcp/10.0.0.1:7447"]`. Empty
    /// on the learner host.
    pub connect: Vec<String>,
    /// This host's name in key expressions and in `replay stats` (empty: the system host name).
    /// Unique per actor host; ASCII letters, digits, '-', '_' and '.'.
    pub host: String,
    /// First segment of every Zenoh key expression (`<namespace>/transitions/<host>`, …): every
    /// host of one run uses the same value, two runs on one network different ones.
    pub namespace: String,
    /// Zenoh user/password authentication, connecting side (actor hosts): the user name (empty:
    /// none). Zenoh's `transport/auth/usrpwd/user`.
    pub user: String,
    /// The password that goes with `user`. Zenoh's `transport/auth/usrpwd/password`.
    pub password: String,
    /// Listening side (learner host): a file of `user:password` lines; when set, a peer that does
    /// not present one of them is refused. Zenoh's `transport/auth/usrpwd/dictionary_file`.
    pub dictionary_file: String,
    /// Actor host: transitions buffered while the learner host is unreachable; when full the
    /// oldest is dropped and counted, so the actors never stop.
    pub buffer: usize,
    /// Actor host: transitions sent and not yet forwarded into the replay server by the learner
    /// host (flow control: while the learner host answers, a slow replay server slows the remote
    /// actors exactly as it slows local ones).
    pub window: usize,
    /// Milliseconds without any message from the learner host after which an actor host counts
    /// the link as down (and buffers with drops instead of waiting). The learner host's bridge
    /// sends a heartbeat every `link_timeout_ms / 5`.
    pub link_timeout_ms: u64,
    /// Learner host: transitions per second admitted from one actor host; more are refused and
    /// counted per host (a flood from one host can neither stall the server nor crowd out the
    /// others).
    pub max_rate_per_host: f64,
}

impl Default for TransportConfig {
    fn default() -> Self {
        TransportConfig {
            kind: TransportKind::Iceoryx2,
            listen: Vec::new(),
            connect: Vec::new(),
            host: String::new(),
            namespace: "pointseek".into(),
            user: String::new(),
            password: String::new(),
            dictionary_file: String::new(),
            buffer: 4096,
            window: 256,
            link_timeout_ms: 1000,
            max_rate_per_host: 20_000.0,
        }
    }
}

fn name_ok(s: &str) -> bool {
    s.chars().all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_' || c == '.')
}

impl TransportConfig {
    /// Whether this host is an actor host (actors and a bridge only).
    pub fn is_actor_host(&self) -> bool {
        self.kind == TransportKind::Zenoh && !self.connect.is_empty()
    }
    /// Whether this host is the learner host of a multi-host run.
    pub fn is_learner_host(&self) -> bool {
        self.kind == TransportKind::Zenoh && !self.listen.is_empty()
    }

    pub(super) fn check(&self, c: &mut Checker) {
        if self.kind == TransportKind::Zenoh {
            c.check(
                self.listen.is_empty() != self.connect.is_empty(),
                "transport.listen",
                format!(
                    "with transport.kind = \"zenoh\" give exactly one of transport.listen (learner host) and \
                     transport.connect (actor host), got listen = {:?}, connect = {:?}",
                    self.listen, self.connect
                ),
            );
        } else {
            c.check(
                self.listen.is_empty() && self.connect.is_empty(),
                "transport.kind",
                "transport.listen / transport.connect need transport.kind = \"zenoh\"",
            );
        }
        for (field, list) in [("transport.listen", &self.listen), ("transport.connect", &self.connect)] {
            for l in list {
                c.check(
                    l.split_once('/').is_some_and(|(proto, addr)| proto == "tcp" && addr.contains(':')),
                    field,
                    format!("'{l}' is not a Zenoh TCP locator such as tcp/10.0.0.1:7447"),
                );
            }
        }
        c.check(
            name_ok(&self.host),
            "transport.host",
            format!("must be ASCII letters, digits, '-', '_' or '.', got '{}'", self.host),
        );
        c.check(
            !self.namespace.is_empty() && name_ok(&self.namespace),
            "transport.namespace",
            format!("must be non-empty ASCII letters, digits, '-', '_' or '.', got '{}'", self.namespace),
        );
        c.check(
            self.user.is_empty() == self.password.is_empty(),
            "transport.password",
            "transport.user and transport.password go together",
        );
        c.at_least("transport.buffer", self.buffer as u64, 1);
        c.at_least("transport.window", self.window as u64, 1);
        c.at_least("transport.link_timeout_ms", self.link_timeout_ms, 50);
        c.positive("transport.max_rate_per_host", self.max_rate_per_host);
    }
}
