//! pointseek's multi-host bridge: one process per host that carries the actors' traffic between
//! hosts over Zenoh, so that actors and the replay server keep talking iceoryx2 shared memory on
//! their own host.
//!
//! - On an **actor host** ([`actor_host`]) the bridge is the local end the actors talk to (the
//!   iceoryx2 relay end: their transitions in, weights and acknowledgements out) and a Zenoh peer
//!   connected to the learner host's locators: it sends the transitions up with flow control and a
//!   bounded buffer for a cut link, and holds the host's one subscription to the weights, which
//!   therefore cross the network once per version per host.
//! - On the **learner host** ([`learner_host`]) the bridge listens on the locators it is given,
//!   checks every message ([`envelope`]: wire version, CRC, lengths), admits at most
//!   `transport.max_rate_per_host` transitions per second from each host into a bounded queue of
//!   its own, and feeds them to the replay server as one more iceoryx2 actor end, with the
//!   remote actors' ids mapped above [`replay::stats::REMOTE_ID_BASE`]. It publishes each new
//!   weights version once and, per host, the acknowledgements and flow-control credit. Its
//!   per-host counters go to `<run dir>/bridge/hosts.json`, which `replay stats` merges.
//!
//! Zenoh's scouting (multicast and gossip) is off in every session made here ([`zenoh_config`]):
//! a learner host listens only on its locators, an actor host listens on nothing and connects only
//! to its locators. User/password authentication is the `transport.user` / `transport.password` /
//! `transport.dictionary_file` fields.

pub mod actor_host;
pub mod bench;
pub mod envelope;
pub mod learner_host;

use common::config::TransportConfig;

/// Why the bridge failed.
#[derive(Debug, thiserror::Error)]
pub enum BridgeError {
    /// The Zenoh session or one of its entities could not be made.
    #[error("zenoh {what}: {message}")]
    Zenoh {
        /// What was being done.
        what: String,
        /// Zenoh's error.
        message: String,
    },
    /// The local iceoryx2 services failed.
    #[error(transparent)]
    Transport(#[from] replay::transport::TransportError),
    /// A run-directory file could not be written.
    #[error("writing {path}: {source}")]
    Io {
        /// The file.
        path: std::path::PathBuf,
        /// The error.
        source: std::io::Error,
    },
}

pub(crate) fn zerr(what: impl Into<String>) -> impl FnOnce(zenoh::Error) -> BridgeError {
    let what = what.into();
    move |e| BridgeError::Zenoh { what, message: e.to_string() }
}

/// The Zenoh config of a bridge: peer mode, no scouting of any kind, listening only on
/// `transport.listen` (the learner host) or on nothing at all (an actor host), connecting only to
/// `transport.connect` (retrying for ever, so actor hosts may start first), and user/password
/// authentication when it is configured.
pub fn zenoh_config(t: &TransportConfig) -> Result<zenoh::Config, BridgeError> {
    let mut c = zenoh::Config::default();
    let json = |v: &[String]| serde_json::to_string(v).expect("strings serialize");
    let mut set =
        |key: &str, value: String| c.insert_json5(key, &value).map_err(zerr(format!("config {key} = {value}")));
    set("mode", "\"peer\"".into())?;
    set("scouting/multicast/enabled", "false".into())?;
    set("scouting/gossip/enabled", "false".into())?;
    set("listen/endpoints", json(&t.listen))?;
    set("connect/endpoints", json(&t.connect))?;
    if !t.user.is_empty() {
        set("transport/auth/usrpwd/user", serde_json::to_string(&t.user).expect("string"))?;
        set("transport/auth/usrpwd/password", serde_json::to_string(&t.password).expect("string"))?;
    }
    if !t.dictionary_file.is_empty() {
        set("transport/auth/usrpwd/dictionary_file", serde_json::to_string(&t.dictionary_file).expect("string"))?;
    }
    Ok(c)
}

/// Opens a Zenoh session for `t`.
pub fn open_session(t: &TransportConfig) -> Result<zenoh::Session, BridgeError> {
    use zenoh::Wait;
    zenoh::open(zenoh_config(t)?).wait().map_err(zerr("open session"))
}

/// Key expressions of one run's namespace.
#[derive(Debug, Clone)]
pub struct Keys {
    pub(crate) ns: String,
}

impl Keys {
    /// Keys under `transport.namespace`.
    pub fn new(t: &TransportConfig) -> Keys {
        Keys { ns: t.namespace.clone() }
    }
    /// Everything an actor host sends (transitions and status).
    pub fn up(&self, host: &str) -> String {
        format!("{}/up/{host}", self.ns)
    }
    /// What the learner host subscribes to: every actor host's `up`.
    pub fn up_all(&self) -> String {
        format!("{}/up/*", self.ns)
    }
    /// Weights, to every actor host.
    pub fn weights(&self) -> String {
        format!("{}/down/weights", self.ns)
    }
    /// Acknowledgements and credit, to one actor host.
    pub fn acks(&self, host: &str) -> String {
        format!("{}/down/acks/{host}", self.ns)
    }
    /// The host a key of [`Keys::up_all`] names.
    pub fn host_of<'a>(&self, key: &'a str) -> Option<&'a str> {
        key.strip_prefix(&self.ns)?.strip_prefix("/up/").filter(|h| !h.is_empty() && !h.contains('/'))
    }
}

/// A random 64-bit incarnation number (never 0).
pub fn incarnation() -> u64 {
    use std::hash::{BuildHasher, Hasher};
    let mut h = std::collections::hash_map::RandomState::new().build_hasher();
    h.write_u128(std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap_or_default().as_nanos());
    h.write_u32(std::process::id());
    h.finish().max(1)
}

/// Unix time in milliseconds.
pub fn now_ms() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_millis() as u64).unwrap_or(0)
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;
    use std::sync::atomic::{AtomicU64, Ordering};
    use std::time::{Duration, Instant};

    use common::config::{TransportConfig, TransportKind};
    use zenoh::Wait;

    use super::*;

    fn free_port() -> u16 {
        std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
    }

    /// Sends on `key` from a peer with `t`'s credentials for up to `within`; whether anything arrived.
    fn gets_through(t: &TransportConfig, key: &str, got: &AtomicU64, within: Duration) -> bool {
        let before = got.load(Ordering::SeqCst);
        let s = open_session(t).unwrap();
        let p = s.declare_publisher(key.to_string()).wait().unwrap();
        let start = Instant::now();
        while start.elapsed() < within {
            p.put(b"hello".to_vec()).wait().unwrap();
            if got.load(Ordering::SeqCst) > before {
                return true;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        false
    }

    #[test]
    fn a_peer_without_the_credentials_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let dict = dir.path().join("users.txt");
        std::fs::write(&dict, "actorhost:s3cret\n").unwrap();
        let locator = format!("tcp/127.0.0.1:{}", free_port());
        let learner = TransportConfig {
            kind: TransportKind::Zenoh,
            listen: vec![locator.clone()],
            dictionary_file: dict.display().to_string(),
            ..TransportConfig::default()
        };
        let server = open_session(&learner).unwrap();
        let got = Arc::new(AtomicU64::new(0));
        let g = got.clone();
        let key = format!("auth-test-{}/x", std::process::id());
        let _sub = server
            .declare_subscriber(key.clone())
            .callback(move |_| {
                g.fetch_add(1, Ordering::SeqCst);
            })
            .wait()
            .unwrap();
        let peer = |user: &str, password: &str| TransportConfig {
            kind: TransportKind::Zenoh,
            connect: vec![locator.clone()],
            user: user.into(),
            password: password.into(),
            ..TransportConfig::default()
        };
        assert!(!gets_through(&peer("", ""), &key, &got, Duration::from_secs(3)), "no credentials got in");
        assert!(
            !gets_through(&peer("actorhost", "wrong"), &key, &got, Duration::from_secs(3)),
            "a wrong password got in"
        );
        assert!(
            gets_through(&peer("actorhost", "s3cret"), &key, &got, Duration::from_secs(20)),
            "the right one was refused"
        );
    }

    #[test]
    fn every_session_config_has_scouting_off_and_listens_only_where_told() {
        let t = TransportConfig {
            kind: TransportKind::Zenoh,
            connect: vec!["tcp/10.0.0.1:7447".into()],
            ..TransportConfig::default()
        };
        let c = zenoh_config(&t).unwrap();
        assert_eq!(c.get_json("scouting/multicast/enabled").unwrap(), "false");
        assert_eq!(c.get_json("scouting/gossip/enabled").unwrap(), "false");
        assert_eq!(c.get_json("listen/endpoints").unwrap(), "[]");
        assert_eq!(c.get_json("connect/endpoints").unwrap(), r#"["tcp/10.0.0.1:7447"]"#);
    }
}
