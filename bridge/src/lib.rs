//! pointseek's multi-host bridge: one process per host that carries the actors' traffic between
//! hosts over Zenoh, so that actors and the replay server keep talking iceoryx2 shared memory on
//! their own host.
//!
//! - On an **actor host** ([`actor_host`]) the bridge is the local end the actors talk to (the
//!   iceoryx2 relay end: their transitions in, weights and acknowledgements out) and a Zenoh peer
//!   connected to the learner host's locators: it sends the transitions up with flow control and a
//!   bounded buffer for a cut link, and holds the host's one subscription to the weights, which
//!   therefore cross the network once per version per host (again only when the host missed
//!   one).
//! - On the **learner host** ([`learner_host`]) the bridge listens on the locators it is given,
//!   checks every message ([`envelope`]: wire version, CRC, lengths), admits at most
//!   `transport.max_rate_per_host` transitions per second from each host into a bounded queue of
//!   its own, and feeds them to the replay server as one more iceoryx2 actor end, with the
//!   remote actors' ids mapped above [`transport::hosts::REMOTE_ID_BASE`]. It sends each new
//!   weights version to every accepted host, each from a thread of its own, and, per host, the
//!   acknowledgements and flow-control credit. Its
//!   per-host counters go to `<run dir>/bridge/hosts.json`, which `replay stats` merges.
//!
//! Zenoh's scouting (multicast and gossip) is off in every session made here ([`zenoh_config`]):
//! a learner host listens only on its locators, an actor host listens on nothing and connects only
//! to its locators. Security (ARCHITECTURE.md, "Several hosts"): a learner host listening beyond
//! loopback needs `transport.dictionary_file` (Zenoh's user/password authentication, one user per
//! actor host, the user being the host's name) unless `transport.insecure`; every transition is
//! signed with its host's password ([`envelope`]), so a host cannot publish as another; `tls/`
//! locators add mutual TLS (`transport.tls_*`; [`secrets::make`] makes a CA, certificates and
//! passwords for a test cluster). Secrets are read from files (or the environment), never kept in
//! the config.

pub mod actor_host;
pub mod bench;
pub mod envelope;
pub mod gate;
pub mod learner_host;
pub mod secrets;

use common::config::TransportConfig;
pub use common::config::transport::Secrets;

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
    Transport(#[from] transport::TransportError),
    /// This host's secrets could not be read (or an insecure set-up was refused).
    #[error(transparent)]
    Secrets(#[from] common::config::transport::SecretError),
    /// The learner host refused this actor host's config (the reason names the first differing
    /// field). Restarting cannot help: the process exits with [`common::run::EXIT_INCOMPATIBLE`].
    #[error("{0}")]
    Incompatible(String),
    /// An I/O error, with its file.
    #[error(transparent)]
    Io(#[from] common::error::PathIo),
}

pub(crate) fn zerr(what: impl Into<String>) -> impl FnOnce(zenoh::Error) -> BridgeError {
    let what = what.into();
    move |e| BridgeError::Zenoh { what, message: e.to_string() }
}

/// The Zenoh config of a bridge: peer mode, no scouting of any kind, listening only on
/// `transport.listen` (the learner host) or on nothing at all (an actor host), connecting only to
/// `transport.connect` (retrying for ever, so actor hosts may start first); user/password
/// authentication with `secrets`' login (actor host) or `transport.dictionary_file` (learner
/// host); and for `tls/` locators mutual TLS with `transport.tls_ca` / `tls_cert` / `tls_key`
/// (`{host}` replaced by `host`), the learner host's name checked against its certificate.
pub fn zenoh_config(t: &TransportConfig, secrets: &Secrets, host: &str) -> Result<zenoh::Config, BridgeError> {
    let mut c = zenoh::Config::default();
    let json = |v: &[String]| serde_json::to_string(v).expect("strings serialize");
    let string = |v: &str| serde_json::to_string(v).expect("string");
    let mut set = |key: &str, value: String| c.insert_json5(key, &value).map_err(zerr(format!("config {key}")));
    set("mode", "\"peer\"".into())?;
    set("scouting/multicast/enabled", "false".into())?;
    set("scouting/gossip/enabled", "false".into())?;
    set("listen/endpoints", json(&t.listen))?;
    set("connect/endpoints", json(&t.connect))?;
    if let Some((user, password)) = &secrets.login {
        set("transport/auth/usrpwd/user", string(user))?;
        set("transport/auth/usrpwd/password", string(password))?;
    }
    if t.is_learner_host() {
        // A peer that takes nothing for half a link timeout (stopped, or its network gone) has
        // its connection closed rather than holding up the session's other sends for Zenoh's
        // default 5 s: it reconnects when it is back, and is sent the newest weights again.
        let us = t.link_timeout_ms.saturating_mul(1000) / 2;
        set("transport/link/tx/queue/congestion_control/block/wait_before_close", us.to_string())?;
    }
    if t.is_learner_host() && !t.dictionary_file.is_empty() {
        set("transport/auth/usrpwd/dictionary_file", string(&t.dictionary_file))?;
        set("access_control", access_control(&Keys::new(t), secrets.users.keys()).to_string())?;
    }
    if !t.tls_ca.is_empty() {
        let (cert, key) = (TransportConfig::for_host(&t.tls_cert, host), TransportConfig::for_host(&t.tls_key, host));
        set("transport/link/tls/root_ca_certificate", string(&t.tls_ca))?;
        set("transport/link/tls/listen_certificate", string(&cert))?;
        set("transport/link/tls/listen_private_key", string(&key))?;
        set("transport/link/tls/connect_certificate", string(&cert))?;
        set("transport/link/tls/connect_private_key", string(&key))?;
        set("transport/link/tls/enable_mtls", "true".into())?;
        set("transport/link/tls/verify_name_on_connect", "true".into())?;
    }
    Ok(c)
}

/// The learner host's Zenoh access control when actor hosts log in (one user per host, its
/// name): everything is refused but, for each user `h`, its puts under its own upward key
/// ([`Keys::up`]) and its subscriptions to its own weights and acknowledgements, which are the
/// only keys sent to it. So a host cannot publish under another's key (spending that host's
/// budget at the [`gate`], before the signature check could tell them apart), nor receive
/// another's weights (and, by not reading them, hold up that host's sends until Zenoh closes its
/// link, again and again).
pub fn access_control<'a>(keys: &Keys, users: impl IntoIterator<Item = &'a String>) -> serde_json::Value {
    use serde_json::json;
    let mut rules = vec![json!({
        "id": "learner-subscribes-up",
        "messages": ["declare_subscriber"],
        "flows": ["egress"],
        "permission": "allow",
        "key_exprs": [keys.up_all()],
    })];
    let (mut subjects, mut policies) = (Vec::new(), Vec::new());
    for (i, user) in users.into_iter().enumerate() {
        let down = [keys.weights_for(user), keys.acks(user)];
        rules.push(json!({"id": format!("up-{i}"), "messages": ["put"], "flows": ["ingress"],
            "permission": "allow", "key_exprs": [keys.up(user)]}));
        rules.push(json!({"id": format!("subscribe-{i}"), "messages": ["declare_subscriber"],
            "flows": ["ingress"], "permission": "allow", "key_exprs": down}));
        rules.push(json!({"id": format!("down-{i}"), "messages": ["put"], "flows": ["egress"],
            "permission": "allow", "key_exprs": down}));
        subjects.push(json!({"id": format!("host-{i}"), "usernames": [user]}));
        policies.push(json!({
            "rules": ["learner-subscribes-up", format!("up-{i}"), format!("subscribe-{i}"), format!("down-{i}")],
            "subjects": [format!("host-{i}")],
        }));
    }
    json!({"enabled": true, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies})
}

/// Opens a Zenoh session for `t` as `host` with its `secrets`.
pub fn open_session(t: &TransportConfig, secrets: &Secrets, host: &str) -> Result<zenoh::Session, BridgeError> {
    use zenoh::Wait;
    zenoh::open(zenoh_config(t, secrets, host)?).wait().map_err(zerr("open session"))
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
    /// A weights broadcast to every host (`bridge bench` measures one).
    pub fn weights(&self) -> String {
        format!("{}/down/weights", self.ns)
    }
    /// Weights, to one actor host (each host has its own key, publisher and sending thread on
    /// the learner host, so a slow host holds up only its own).
    pub fn weights_for(&self, host: &str) -> String {
        format!("{}/down/weights/{host}", self.ns)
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

/// `s` as it may go into a log or a message when a peer chose it: escaped (no newline, escape
/// sequence or other control character reaches the log) and cut to `max` characters, with what
/// was cut said.
pub fn shown(s: &str, max: usize) -> String {
    let escaped: String = s
        .chars()
        .flat_map(|c| {
            let hidden = c.is_control()
                || matches!(c, '\u{200B}'..='\u{200F}' | '\u{202A}'..='\u{202E}' | '\u{2066}'..='\u{2069}');
            let mut v: Vec<char> = Vec::new();
            if hidden {
                v.extend(c.escape_unicode())
            } else {
                v.push(c)
            }
            v
        })
        .collect();
    let n = escaped.chars().count();
    if n <= max {
        return escaped;
    }
    let head: String = escaped.chars().take(max).collect();
    format!("{head}… ({} more characters)", n - max)
}

/// Microseconds since the Unix epoch.
pub fn now_us() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_micros() as u64).unwrap_or(0)
}

/// The next incarnation of the bridge whose previous one is recorded in `file` (its run
/// directory's `bridge/incarnation`): larger than every earlier one of this host, so the learner
/// host can refuse a message of an older process (a captured one replayed) instead of taking it
/// for a restart. It is the larger of the last one + 1 and the time in microseconds (so a lost
/// run directory still moves on), written atomically before it is used.
pub fn next_incarnation(file: &std::path::Path) -> Result<u64, BridgeError> {
    let io = |e| BridgeError::from(common::error::PathIo::new(file, e));
    let last = match std::fs::read_to_string(file) {
        Ok(t) => t.trim().parse::<u64>().map_err(|e| io(std::io::Error::new(std::io::ErrorKind::InvalidData, e)))?,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => 0,
        Err(e) => return Err(io(e)),
    };
    let next = last.saturating_add(1).max(now_us()).max(1);
    if let Some(d) = file.parent() {
        std::fs::create_dir_all(d).map_err(io)?;
    }
    common::run::write_atomic_private(file, format!("{next}\n").as_bytes()).map_err(io)?;
    Ok(next)
}

/// A random 64-bit incarnation number (never 0): the learner host's own (nothing orders it).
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

    /// Sends on `key` from a peer `t` as `host` with `secrets` for up to `within`; whether anything
    /// arrived.
    fn gets_through(
        t: &TransportConfig,
        secrets: &Secrets,
        host: &str,
        key: &str,
        got: &AtomicU64,
        within: Duration,
    ) -> bool {
        let before = got.load(Ordering::SeqCst);
        let s = open_session(t, secrets, host).unwrap();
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

    fn login(user: &str, password: &str) -> Secrets {
        Secrets { login: Some((user.into(), password.into())), ..Secrets::default() }
    }

    /// A learner-host session listening on `learner` (with its dictionary), counting what arrives
    /// on `key`.
    fn listening(learner: &TransportConfig, key: &str) -> (zenoh::Session, Arc<AtomicU64>) {
        let secrets = learner.secrets("learner").unwrap();
        let server = open_session(learner, &secrets, "learner").unwrap();
        let got = Arc::new(AtomicU64::new(0));
        let g = got.clone();
        server
            .declare_subscriber(key.to_string())
            .callback(move |_| {
                g.fetch_add(1, Ordering::SeqCst);
            })
            .background()
            .wait()
            .unwrap();
        (server, got)
    }

    #[test]
    fn a_peer_without_the_credentials_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let dict = dir.path().join("users.txt");
        common::run::write_atomic_private(&dict, b"actorhost:s3cret\n").unwrap();
        let locator = format!("tcp/127.0.0.1:{}", free_port());
        let learner = TransportConfig {
            kind: TransportKind::Zenoh,
            listen: vec![locator.clone()],
            dictionary_file: dict.display().to_string(),
            ..TransportConfig::default()
        };
        // (The learner host's access control lets a host publish only under its own key.)
        let key = Keys::new(&learner).up("actorhost");
        let (_server, got) = listening(&learner, &key);
        let peer = TransportConfig {
            kind: TransportKind::Zenoh,
            connect: vec![locator.clone()],
            ..TransportConfig::default()
        };
        let through = |s: &Secrets, within| gets_through(&peer, s, "actorhost", &key, &got, within);
        assert!(!through(&Secrets::default(), Duration::from_secs(3)), "no credentials got in");
        assert!(!through(&login("actorhost", "wrong"), Duration::from_secs(3)), "a wrong password got in");
        assert!(through(&login("actorhost", "s3cret"), Duration::from_secs(20)), "the right one was refused");
    }

    #[test]
    fn mutual_tls_admits_only_certificates_of_the_cluster_ca() {
        let dir = tempfile::tempdir().unwrap();
        let (ours, theirs) = (dir.path().join("ours"), dir.path().join("theirs"));
        secrets::make(&ours, "learner", &["127.0.0.1".into()], &["actorhost".into()]).unwrap();
        secrets::make(&theirs, "learner", &["127.0.0.1".into()], &["actorhost".into()]).unwrap();
        let tls = |d: &std::path::Path, t: TransportConfig| TransportConfig {
            tls_ca: d.join("ca.pem").display().to_string(),
            tls_cert: d.join("{host}.pem").display().to_string(),
            tls_key: d.join("{host}.key").display().to_string(),
            ..t
        };
        let locator = format!("tls/127.0.0.1:{}", free_port());
        let learner = tls(
            &ours,
            TransportConfig {
                kind: TransportKind::Zenoh,
                listen: vec![locator.clone()],
                dictionary_file: ours.join("users.txt").display().to_string(),
                ..TransportConfig::default()
            },
        );
        let key = Keys::new(&learner).up("actorhost");
        let (_server, got) = listening(&learner, &key);
        let peer = |d: &std::path::Path| {
            tls(
                d,
                TransportConfig {
                    kind: TransportKind::Zenoh,
                    connect: vec![locator.clone()],
                    ..TransportConfig::default()
                },
            )
        };
        let password = std::fs::read_to_string(ours.join("actorhost.password")).unwrap().trim().to_string();
        let right = login("actorhost", &password);
        // A certificate of another CA (with the right password) gets nothing through.
        let foreign = peer(&theirs);
        assert!(
            !gets_through(&foreign, &right, "actorhost", &key, &got, Duration::from_secs(3)),
            "a foreign certificate got in"
        );
        // The cluster's certificate with a wrong password neither.
        let member = peer(&ours);
        assert!(!gets_through(&member, &login("actorhost", "wrong"), "actorhost", &key, &got, Duration::from_secs(3)));
        // Plain TCP to the TLS port neither.
        let plain = TransportConfig {
            kind: TransportKind::Zenoh,
            connect: vec![locator.replace("tls/", "tcp/")],
            ..TransportConfig::default()
        };
        assert!(!gets_through(&plain, &right, "actorhost", &key, &got, Duration::from_secs(3)));
        assert!(
            gets_through(&member, &right, "actorhost", &key, &got, Duration::from_secs(20)),
            "the cluster's host was refused"
        );
    }

    /// host-b logs in as itself (Zenoh lets it: its password is right) and publishes under
    /// host-a's key, signing with its own password; then host-a publishes as itself. Two layers
    /// stop it, each seen alone: the learner host's access control (Zenoh drops b's messages
    /// under a's key before any callback: none arrives), and, with access control off, the
    /// signature check (they arrive, and are refused and counted as `identity`).
    #[test]
    fn an_authenticated_host_publishing_as_another_is_refused_and_counted() {
        let dir = tempfile::tempdir().unwrap();
        let dict = dir.path().join("users.txt");
        common::run::write_atomic_private(&dict, b"host-a:pw-a\nhost-b:pw-b\n").unwrap();
        for access_control in [true, false] {
            let locator = format!("tcp/127.0.0.1:{}", free_port());
            let ns = format!("ident-{}-{access_control}", std::process::id());
            let learner = TransportConfig {
                kind: TransportKind::Zenoh,
                listen: vec![locator.clone()],
                dictionary_file: dict.display().to_string(),
                namespace: ns.clone(),
                ..TransportConfig::default()
            };
            let secrets = learner.secrets("learner").unwrap();
            let mut zc = zenoh_config(&learner, &secrets, "learner").unwrap();
            if !access_control {
                zc.insert_json5("access_control/enabled", "false").unwrap();
            }
            let server = zenoh::open(zc).wait().unwrap();
            let users = secrets.users.iter().map(|(u, p)| (u.clone(), p.clone().into_bytes())).collect();
            let limits = gate::Limits::of(&Default::default());
            let inbox = Arc::new(learner_host::Door::new(learner_host::HostBook::with_users(users), limits));
            let keys = Keys::new(&learner);
            let arrived = Arc::new(AtomicU64::new(0));
            let (cb_inbox, cb_keys, cb_arrived) = (inbox.clone(), keys.clone(), arrived.clone());
            server
                .declare_subscriber(keys.up_all())
                .callback(move |s| {
                    if let Some(h) = cb_keys.host_of(s.key_expr().as_str()) {
                        cb_arrived.fetch_add(1, Ordering::SeqCst);
                        learner_host::admit(&cb_inbox, h, &s.payload().to_bytes());
                    }
                })
                .background()
                .wait()
                .unwrap();
            let peer = TransportConfig {
                kind: TransportKind::Zenoh,
                connect: vec![locator],
                namespace: ns,
                ..TransportConfig::default()
            };
            let c = common::cloud::PaddedCloud::from_points(&[[1.0, 2.0, 3.0]], 8);
            let h = transport::wire::TransitionHeader::new(0, 9, 0, 0, 1, 1, 0.5, 0.9, false, 1, None, 8);
            let transition = transport::wire::encode_transition(&h, &[(0, &c), (1, &c)]);
            let send = |host: &str, pw: &str, as_host: &str, for_at_most: Duration, until: &dyn Fn() -> bool| {
                let s = open_session(&peer, &login(host, pw), host).unwrap();
                let p = s.declare_publisher(keys.up(as_host)).wait().unwrap();
                let start = Instant::now();
                let mut seq = 0;
                while start.elapsed() < for_at_most && !until() {
                    let m = envelope::encode_signed(
                        envelope::Kind::Transition,
                        77,
                        seq,
                        &transition,
                        Some((host, pw.as_bytes())),
                    );
                    p.put(m).wait().unwrap();
                    seq += 1;
                    std::thread::sleep(Duration::from_millis(50));
                }
            };
            let refused = || inbox.lock().unwrap().identity_refused;
            if access_control {
                send("host-b", "pw-b", "host-a", Duration::from_secs(4), &|| false);
                assert_eq!(arrived.load(Ordering::SeqCst), 0, "Zenoh let host-b publish under host-a's key");
            } else {
                send("host-b", "pw-b", "host-a", Duration::from_secs(20), &|| refused() >= 3);
                assert!(refused() >= 3, "the impersonation was not counted");
            }
            assert!(
                inbox.lock().unwrap().hosts.get("host-a").is_none_or(|r| r.queue.is_empty()),
                "host-b got in as host-a (access control {access_control})"
            );
            let queued = || inbox.lock().unwrap().hosts.get("host-a").map_or(0, |r| r.queue.len());
            send("host-a", "pw-a", "host-a", Duration::from_secs(20), &|| queued() > 0);
            assert!(queued() > 0, "host-a under its own name was refused (access control {access_control})");
        }
    }

    #[test]
    fn every_session_config_has_scouting_off_and_listens_only_where_told() {
        let t = TransportConfig {
            kind: TransportKind::Zenoh,
            connect: vec!["tcp/10.0.0.1:7447".into()],
            ..TransportConfig::default()
        };
        let c = zenoh_config(&t, &Secrets::default(), "h").unwrap();
        assert_eq!(c.get_json("scouting/multicast/enabled").unwrap(), "false");
        assert_eq!(c.get_json("scouting/gossip/enabled").unwrap(), "false");
        assert_eq!(c.get_json("listen/endpoints").unwrap(), "[]");
        assert_eq!(c.get_json("connect/endpoints").unwrap(), r#"["tcp/10.0.0.1:7447"]"#);
    }
}
