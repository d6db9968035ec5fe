//! Config of how the hosts of a run are joined (ARCHITECTURE.md, "Several hosts").
//!
//! One host is the learner host (replay server, learner, its own actors); any number of actor
//! hosts run actors only. Actors always talk to their own host over iceoryx2; with
//! `kind = "zenoh"` a bridge process on every host carries the actor traffic between hosts over
//! Zenoh (`bridge` crate). Zenoh's scouting (multicast and gossip) is always off: a peer connects
//! to the locators it is given and to nothing else.

use serde::{Deserialize, Serialize};

use super::Checker;

/// The environment variable an actor host's password is read from when `transport.password_file`
/// is empty.
pub const PASSWORD_ENV: &str = "POINTSEEK_ZENOH_PASSWORD";

/// A Zenoh locator this project accepts: `tcp/<host>:<port>` or `tls/<host>:<port>`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Locator<'a> {
    /// `tls/` (else `tcp/`).
    pub tls: bool,
    /// The host part (a name, an IPv4 address, or an IPv6 one without its brackets).
    pub host: &'a str,
    /// Whether `host` is `localhost` or a loopback address (only this machine can reach it).
    pub loopback: bool,
}

impl<'a> Locator<'a> {
    /// Parses `tcp/10.0.0.1:7447`, `tls/learner:7447`, `tcp/[::1]:7447`; None for anything else.
    pub fn parse(l: &'a str) -> Option<Locator<'a>> {
        let (proto, addr) = l.split_once('/')?;
        let tls = match proto {
            "tcp" => false,
            "tls" => true,
            _ => return None,
        };
        let (host, port) = addr.rsplit_once(':')?;
        port.parse::<u16>().ok()?;
        let host = host.strip_prefix('[').and_then(|h| h.strip_suffix(']')).unwrap_or(host);
        if host.is_empty() {
            return None;
        }
        let loopback = host == "localhost" || host.parse::<std::net::IpAddr>().is_ok_and(|ip| ip.is_loopback());
        Some(Locator { tls, host, loopback })
    }
}

/// Why a host's secrets could not be read.
#[derive(Debug, thiserror::Error)]
pub enum SecretError {
    /// A secret file could not be read.
    #[error("{field} = {path}: {source}")]
    Read {
        /// The config field naming the file.
        field: &'static str,
        /// The file.
        path: std::path::PathBuf,
        /// The error.
        source: std::io::Error,
    },
    /// A secret file is readable by group or others.
    #[error("{field} = {path} is readable by group or others (mode {mode:o}): chmod 600 it")]
    Exposed {
        /// The config field naming the file.
        field: &'static str,
        /// The file.
        path: std::path::PathBuf,
        /// Its permission bits.
        mode: u32,
    },
    /// A secret file that someone other than this user or root could have written or swapped.
    #[error("{field} = {path}: {problem}, so another user could have written or swapped it")]
    Untrusted {
        /// The config field naming the file.
        field: &'static str,
        /// The file.
        path: std::path::PathBuf,
        /// Which owner or mode is wrong.
        problem: String,
    },
    /// A secret file is empty or malformed.
    #[error("{field} = {path}: {problem}")]
    Malformed {
        /// The config field naming the file.
        field: &'static str,
        /// The file.
        path: std::path::PathBuf,
        /// What is wrong.
        problem: String,
    },
    /// An actor host connecting beyond loopback has no password.
    #[error(
        "transport.connect {0:?} is beyond loopback and this host has no password: set transport.password_file \
         (or the environment variable {PASSWORD_ENV}), or transport.insecure = true on purpose"
    )]
    NoPassword(Vec<String>),
}

/// The secrets of one host, read from the files (or environment) its config names; never written
/// anywhere.
#[derive(Clone, Default, PartialEq, Eq)]
pub struct Secrets {
    /// Actor host: its user name (the host name) and password.
    pub login: Option<(String, String)>,
    /// Learner host: every actor host's password, by user (host) name.
    pub users: std::collections::BTreeMap<String, String>,
}

impl std::fmt::Debug for Secrets {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Secrets")
            .field("login", &self.login.as_ref().map(|(u, _)| u))
            .field("users", &self.users.keys().collect::<Vec<_>>())
            .finish()
    }
}

/// Reads a secret file after [`check_secret_file`].
fn read_secret(field: &'static str, path: &str) -> Result<String, SecretError> {
    let path = std::path::PathBuf::from(path);
    check_secret_file(field, &path)?;
    std::fs::read_to_string(&path).map_err(|source| SecretError::Read { field, path, source })
}

/// Whether a file or directory owned by `uid` is one only this user or root could have made.
fn trusted_owner(uid: u32) -> bool {
    // SAFETY: geteuid has no preconditions and cannot fail.
    uid == 0 || uid == unsafe { libc::geteuid() }
}

/// The groups this process is in (effective and supplementary).
fn own_groups() -> Vec<u32> {
    // SAFETY: getegid cannot fail; getgroups(0, null) returns the count, then fills `n` entries.
    unsafe {
        let mut g = vec![libc::getegid()];
        let n = libc::getgroups(0, std::ptr::null_mut());
        if n > 0 {
            let mut v = vec![0 as libc::gid_t; n as usize];
            let m = libc::getgroups(n, v.as_mut_ptr());
            if m > 0 {
                g.extend_from_slice(&v[..m as usize]);
            }
        }
        g
    }
}

/// Checks that a secret file can be trusted and is kept private: it resolves to a regular file
/// owned by this user or root; no one else can read it (others: nothing; group: read only, and
/// only for a root-owned file whose group this process is in, which is how Kubernetes projects a
/// Secret with `fsGroup`: root-owned, 0440, behind `..data` symlinks); and no one else could
/// have written it or swapped it: every link on the way belongs to this user or root, and every
/// directory on the way (the given path's and the resolved one's) belongs to this user or root
/// and is writable by no one else, unless it is sticky (as `/tmp` and Kubernetes' secret volumes
/// are), where others cannot replace what is not theirs.
pub fn check_secret_file(field: &'static str, path: &std::path::Path) -> Result<(), SecretError> {
    use std::os::unix::fs::MetadataExt;
    let read_err = |p: &std::path::Path, source| SecretError::Read { field, path: p.to_path_buf(), source };
    let untrusted = |problem: String| SecretError::Untrusted { field, path: path.to_path_buf(), problem };
    let abs = if path.is_absolute() {
        path.to_path_buf()
    } else {
        std::env::current_dir().map_err(|e| read_err(path, e))?.join(path)
    };
    let dir_ok = |d: &std::path::Path, m: &std::fs::Metadata| -> Result<(), SecretError> {
        if !trusted_owner(m.uid()) {
            return Err(untrusted(format!("the directory {} belongs to uid {}", d.display(), m.uid())));
        }
        if m.mode() & 0o022 != 0 && m.mode() & 0o1000 == 0 {
            return Err(untrusted(format!(
                "the directory {} is writable by group or others (mode {:o}, not sticky)",
                d.display(),
                m.mode() & 0o7777
            )));
        }
        Ok(())
    };
    // The path as given: every link and directory on it.
    let mut cur = std::path::PathBuf::new();
    for c in abs.components() {
        cur.push(c);
        let m = std::fs::symlink_metadata(&cur).map_err(|e| read_err(&cur, e))?;
        if m.file_type().is_symlink() {
            if !trusted_owner(m.uid()) {
                return Err(untrusted(format!("the link {} belongs to uid {}", cur.display(), m.uid())));
            }
        } else if m.is_dir() && cur != abs {
            dir_ok(&cur, &m)?;
        }
    }
    // Where it resolves to: every directory above the file, and the file itself.
    let real = std::fs::canonicalize(&abs).map_err(|e| read_err(&abs, e))?;
    for d in real.ancestors().skip(1) {
        let m = std::fs::metadata(d).map_err(|e| read_err(d, e))?;
        dir_ok(d, &m)?;
    }
    let m = std::fs::metadata(&real).map_err(|e| read_err(&real, e))?;
    if !m.is_file() {
        return Err(SecretError::Malformed { field, path: path.to_path_buf(), problem: "not a regular file".into() });
    }
    if !trusted_owner(m.uid()) {
        return Err(untrusted(format!("it belongs to uid {}", m.uid())));
    }
    let mode = m.mode() & 0o777;
    let group_ok = mode & 0o070 == 0 || (mode & 0o030 == 0 && m.uid() == 0 && own_groups().contains(&m.gid()));
    if mode & 0o007 != 0 || !group_ok {
        return Err(SecretError::Exposed { field, path: path.to_path_buf(), mode });
    }
    Ok(())
}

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
    /// Zenoh user/password authentication, connecting side (actor hosts): the user name; empty:
    /// the host name ([`crate::run::host_name`]). It must be the host name when both are given: the
    /// learner host accepts transitions under `<namespace>/up/<host>` only when they are signed
    /// with that user's password (ARCHITECTURE.md, "Several hosts": identity). Zenoh's
    /// `transport/auth/usrpwd/user`.
    pub user: String,
    /// Never set: a secret in the config would be copied into the run's `config.toml`, every
    /// checkpoint and `ps` (a non-empty value is refused, naming [`TransportConfig::password_file`]
    /// and [`PASSWORD_ENV`]). Read only so that configs of earlier versions (`password = ""`)
    /// still load; never written.
    #[serde(skip_serializing)]
    pub password: String,
    /// Connecting side (actor hosts): a file holding this host's password (its first line; the
    /// file must not be readable by group or others). `{host}` is replaced by the host name, so
    /// one config serves every host of a cluster (`/etc/pointseek-auth/{host}.password`). The
    /// environment variable [`PASSWORD_ENV`] is used when this is empty.
    pub password_file: String,
    /// Listening side (learner host): a file of `user:password` lines, one per actor host (the
    /// user is the host's name); when set, a peer that does not present one of them is refused
    /// (Zenoh's `transport/auth/usrpwd/dictionary_file`), and every transition must be signed with
    /// its host's password. Must not be readable by group or others.
    pub dictionary_file: String,
    /// TLS (`tls/` locators, mutual authentication): the PEM file of the certificate authority
    /// every host's certificate must be signed by (`bridge make-secrets` makes one for a test
    /// cluster). Zenoh's `transport/link/tls/root_ca_certificate`.
    pub tls_ca: String,
    /// TLS: this host's certificate (PEM, signed by [`TransportConfig::tls_ca`]; the learner
    /// host's names the address actor hosts connect to). `{host}` is replaced by the host name.
    pub tls_cert: String,
    /// TLS: this host's private key (PEM; not readable by group or others). `{host}` is replaced
    /// by the host name.
    pub tls_key: String,
    /// Accept a multi-host run that anyone who reaches the learner host's port could join: a
    /// non-loopback `listen` without `dictionary_file`, or a non-loopback `connect` without a
    /// password. Off by default; set it on purpose, on a network you control.
    pub insecure: bool,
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
    /// Learner host: distinct actors (ids) one actor host may have; transitions of further ones
    /// are refused and counted (`too_many_actors`), so one host cannot fill the replay server's
    /// streams with made-up ids.
    pub max_actors_per_host: usize,
    /// Learner host: seconds after its last message at which an actor host is forgotten (its
    /// queue, sequence numbers, acknowledgement publisher and actor ids), so hosts that are gone
    /// neither hold memory nor count against the number of hosts; one that comes back later is
    /// a new host.
    pub host_expiry_s: u64,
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
            password_file: String::new(),
            dictionary_file: String::new(),
            tls_ca: String::new(),
            tls_cert: String::new(),
            tls_key: String::new(),
            insecure: false,
            buffer: 4096,
            window: 256,
            link_timeout_ms: 1000,
            max_rate_per_host: 20_000.0,
            max_actors_per_host: 256,
            host_expiry_s: 600,
        }
    }
}

/// Whether `s` is usable as a host, user, namespace or file name: ASCII letters, digits, '-',
/// '_' and '.' only (empty allowed: callers that need a name check that apart).
pub fn name_ok(s: &str) -> bool {
    s.chars().all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_' || c == '.')
}

impl TransportConfig {
    /// `path` with `{host}` replaced by `host`.
    pub fn for_host(path: &str, host: &str) -> String {
        path.replace("{host}", host)
    }

    /// This host's secrets: on an actor host its login (user = the host name `host`, the password
    /// from `password_file` or [`PASSWORD_ENV`]); on a learner host the users of
    /// `dictionary_file`. Refuses an actor host that connects beyond loopback without a password
    /// unless `insecure`, and secret files (the password file, the dictionary, the TLS key) that
    /// group or others may read.
    pub fn secrets(&self, host: &str) -> Result<Secrets, SecretError> {
        let mut s = Secrets::default();
        if self.is_actor_host() {
            let password = if !self.password_file.is_empty() {
                let path = Self::for_host(&self.password_file, host);
                let text = read_secret("transport.password_file", &path)?;
                let line = text.lines().next().unwrap_or("").trim().to_string();
                if line.is_empty() {
                    return Err(SecretError::Malformed {
                        field: "transport.password_file",
                        path: path.into(),
                        problem: "the first line (the password) is empty".into(),
                    });
                }
                Some(line)
            } else {
                std::env::var(PASSWORD_ENV).ok().filter(|p| !p.is_empty())
            };
            let user = if self.user.is_empty() { host.to_string() } else { self.user.clone() };
            match password {
                Some(p) => s.login = Some((user, p)),
                None => {
                    let open: Vec<String> = self
                        .connect
                        .iter()
                        .filter(|l| Locator::parse(l).is_some_and(|l| !l.loopback))
                        .cloned()
                        .collect();
                    if !open.is_empty() && !self.insecure {
                        return Err(SecretError::NoPassword(open));
                    }
                }
            }
        }
        if self.kind == TransportKind::Zenoh && !self.tls_key.is_empty() {
            // Zenoh reads the key itself; we only refuse one that others may read.
            read_secret("transport.tls_key", &Self::for_host(&self.tls_key, host))?;
        }
        if self.is_learner_host() && !self.dictionary_file.is_empty() {
            let field = "transport.dictionary_file";
            let text = read_secret(field, &self.dictionary_file)?;
            for (i, line) in text.lines().enumerate() {
                let line = line.trim();
                if line.is_empty() || line.starts_with('#') {
                    continue;
                }
                let malformed = |problem: String| SecretError::Malformed {
                    field,
                    path: self.dictionary_file.clone().into(),
                    problem: format!("line {}: {problem}", i + 1),
                };
                let (u, p) = line.split_once(':').ok_or_else(|| malformed("not `user:password`".into()))?;
                if u.is_empty() || p.is_empty() || !name_ok(u) {
                    return Err(malformed(format!("user '{u}' must be a host name and the password non-empty")));
                }
                if s.users.insert(u.to_string(), p.to_string()).is_some() {
                    return Err(malformed(format!("user '{u}' appears twice")));
                }
            }
            if s.users.is_empty() {
                return Err(SecretError::Malformed {
                    field,
                    path: self.dictionary_file.clone().into(),
                    problem: "no `user:password` line".into(),
                });
            }
        }
        Ok(s)
    }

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
                    Locator::parse(l).is_some(),
                    field,
                    format!("'{l}' is not a Zenoh TCP or TLS locator such as tcp/10.0.0.1:7447 or tls/learner:7447"),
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
            name_ok(&self.user),
            "transport.user",
            format!("must be ASCII letters, digits, '-', '_' or '.', got '{}'", self.user),
        );
        c.check(
            self.user.is_empty() || self.host.is_empty() || self.user == self.host,
            "transport.user",
            format!(
                "is the host's identity and must equal transport.host (or be empty), got user '{}' and host '{}'",
                self.user, self.host
            ),
        );
        c.check(
            self.password.is_empty(),
            "transport.password",
            format!(
                "a secret is never kept in the config (it would be copied into the run's config.toml, every \
                 checkpoint, and `ps` for a --set): put it in a file named by transport.password_file, or in \
                 the environment variable {PASSWORD_ENV}"
            ),
        );
        let tls = self.listen.iter().chain(&self.connect).any(|l| Locator::parse(l).is_some_and(|l| l.tls));
        let tls_files = [
            ("transport.tls_ca", &self.tls_ca),
            ("transport.tls_cert", &self.tls_cert),
            ("transport.tls_key", &self.tls_key),
        ];
        for (field, v) in tls_files {
            c.check(
                !tls || !v.is_empty(),
                field,
                "tls/ locators need transport.tls_ca, transport.tls_cert and transport.tls_key (mutual TLS: \
                 `bridge make-secrets` makes them for a test cluster)",
            );
            c.check(
                tls || v.is_empty() || self.kind != TransportKind::Zenoh,
                field,
                "is set but no locator of transport.listen / transport.connect is a tls/ one",
            );
        }
        if self.is_learner_host() && !self.insecure && self.dictionary_file.is_empty() {
            let open: Vec<&String> =
                self.listen.iter().filter(|l| Locator::parse(l).is_some_and(|l| !l.loopback)).collect();
            c.check(
                open.is_empty(),
                "transport.listen",
                format!(
                    "listening on {open:?} beyond loopback without authentication would let anyone who reaches \
                     the port train this learner: set transport.dictionary_file (a `user:password` line per \
                     actor host; with tls/ locators for encryption), or transport.insecure = true on purpose"
                ),
            );
        }
        c.at_least("transport.buffer", self.buffer as u64, 1);
        c.at_least("transport.window", self.window as u64, 1);
        c.at_least("transport.link_timeout_ms", self.link_timeout_ms, 50);
        c.positive("transport.max_rate_per_host", self.max_rate_per_host);
        c.within("transport.max_actors_per_host", self.max_actors_per_host as f64, 1.0, 65_536.0);
        c.at_least("transport.host_expiry_s", self.host_expiry_s, 1);
    }
}
