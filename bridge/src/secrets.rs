//! `bridge make-secrets`: everything a test cluster's secure multi-host run needs, made in one
//! directory — a certificate authority, a certificate and key per host for mutual TLS, a random
//! password per actor host and the learner host's dictionary of them.
//!
//! ```text
//! DIR/ca.pem              the CA certificate every host trusts (transport.tls_ca)
//! DIR/ca.key              the CA's key (0600; keep it off the cluster, it signs new hosts)
//! DIR/<host>.pem          a host's certificate (transport.tls_cert = "DIR/{host}.pem")
//! DIR/<host>.key          its key (0600; transport.tls_key = "DIR/{host}.key")
//! DIR/<actor>.password    an actor host's password (0600; transport.password_file = "DIR/{host}.password")
//! DIR/users.txt           the learner host's `actor:password` lines (0600; transport.dictionary_file)
//! ```
//!
//! The learner host's certificate names the addresses actor hosts connect to (`--learner-name`:
//! DNS names or IP addresses), which Zenoh checks on connect; every certificate serves as client
//! and server (mutual TLS). Certificates are valid from last year to two years ahead. A directory
//! that already holds a CA is refused (nothing is overwritten); files are written atomically,
//! secret ones created 0600.

use common::error::IoAt;
use std::path::{Path, PathBuf};

use rcgen::{
    BasicConstraints, CertificateParams, DistinguishedName, DnType, ExtendedKeyUsagePurpose, IsCa, Issuer, KeyPair,
    KeyUsagePurpose,
};

/// Why the secrets could not be made.
#[derive(Debug, thiserror::Error)]
pub enum MakeSecretsError {
    /// The directory already holds a CA.
    #[error("{0} already holds ca.pem: pick an empty directory (nothing is overwritten)")]
    Exists(PathBuf),
    /// A host name is not usable as a file and user name.
    #[error("host name '{0}' must be non-empty ASCII letters, digits, '-', '_' or '.' (it is a user and file name)")]
    Name(String),
    /// A name is given twice.
    #[error("host name '{0}' is given twice")]
    Duplicate(String),
    /// Certificate generation failed.
    #[error("making the certificate of {what}: {source}")]
    Cert {
        /// Which certificate.
        what: String,
        /// rcgen's error.
        source: rcgen::Error,
    },
    /// An I/O error, with its file.
    #[error(transparent)]
    Io(#[from] common::error::PathIo),
}

fn validity(p: &mut CertificateParams) {
    let years = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs() / 31_556_952)
        .unwrap_or(56) as i32;
    p.not_before = rcgen::date_time_ymd(1970 + years - 1, 1, 1);
    p.not_after = rcgen::date_time_ymd(1970 + years + 2, 1, 1);
}

fn cert_err(what: &str) -> impl FnOnce(rcgen::Error) -> MakeSecretsError + '_ {
    move |source| MakeSecretsError::Cert { what: what.to_string(), source }
}

/// Makes the secrets of a cluster with the learner host `learner` (its certificate naming
/// `learner_names`, plus `learner` itself) and the actor hosts `actors`, in `dir`; returns the
/// files written.
pub fn make(
    dir: &Path,
    learner: &str,
    learner_names: &[String],
    actors: &[String],
) -> Result<Vec<PathBuf>, MakeSecretsError> {
    let mut seen = std::collections::BTreeSet::new();
    for h in std::iter::once(&learner.to_string()).chain(actors) {
        if h.is_empty() || !common::config::transport::name_ok(h) {
            return Err(MakeSecretsError::Name(h.clone()));
        }
        if !seen.insert(h.clone()) {
            return Err(MakeSecretsError::Duplicate(h.clone()));
        }
    }
    if dir.join("ca.pem").exists() {
        return Err(MakeSecretsError::Exists(dir.to_path_buf()));
    }
    std::fs::create_dir_all(dir).at(dir)?;
    let mut written = Vec::new();
    let mut write = |name: &str, bytes: &[u8], private: bool| -> Result<(), MakeSecretsError> {
        let path = dir.join(name);
        let r = if private {
            common::run::write_atomic_private(&path, bytes)
        } else {
            common::run::write_atomic(&path, bytes)
        };
        r.at(&path)?;
        written.push(path);
        Ok(())
    };

    let ca_key = KeyPair::generate().map_err(cert_err("the CA"))?;
    let mut ca = CertificateParams::default();
    ca.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    ca.key_usages = vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::CrlSign, KeyUsagePurpose::DigitalSignature];
    ca.distinguished_name = DistinguishedName::new();
    ca.distinguished_name.push(DnType::CommonName, "pointseek test cluster CA");
    validity(&mut ca);
    let ca_cert = ca.self_signed(&ca_key).map_err(cert_err("the CA"))?;
    write("ca.key", ca_key.serialize_pem().as_bytes(), true)?;
    write("ca.pem", ca_cert.pem().as_bytes(), false)?;
    let issuer = Issuer::new(ca, ca_key);

    let host_cert = |host: &str, names: Vec<String>| -> Result<(String, String), MakeSecretsError> {
        let key = KeyPair::generate().map_err(cert_err(host))?;
        let mut p = CertificateParams::new(names).map_err(cert_err(host))?;
        p.distinguished_name = DistinguishedName::new();
        p.distinguished_name.push(DnType::CommonName, host);
        p.key_usages = vec![KeyUsagePurpose::DigitalSignature, KeyUsagePurpose::KeyEncipherment];
        p.extended_key_usages = vec![ExtendedKeyUsagePurpose::ServerAuth, ExtendedKeyUsagePurpose::ClientAuth];
        validity(&mut p);
        let cert = p.signed_by(&key, &issuer).map_err(cert_err(host))?;
        Ok((key.serialize_pem(), cert.pem()))
    };
    let mut names: Vec<String> = vec![learner.to_string()];
    names.extend(learner_names.iter().filter(|n| n.as_str() != learner).cloned());
    let mut hosts: Vec<(&str, Vec<String>)> = vec![(learner, names)];
    hosts.extend(actors.iter().map(|a| (a.as_str(), vec![a.clone()])));
    for (host, names) in hosts {
        let (key, cert) = host_cert(host, names)?;
        write(&format!("{host}.key"), key.as_bytes(), true)?;
        write(&format!("{host}.pem"), cert.as_bytes(), false)?;
    }
    let mut users = String::new();
    for a in actors {
        let pw = common::run::new_token(); // 128 bits from the OS-seeded CSPRNG
        users.push_str(&format!("{a}:{pw}\n"));
        write(&format!("{a}.password"), format!("{pw}\n").as_bytes(), true)?;
    }
    write("users.txt", users.as_bytes(), true)?;
    Ok(written)
}

#[cfg(test)]
mod tests {
    use std::os::unix::fs::PermissionsExt;

    use super::*;

    #[test]
    fn secrets_are_private_and_every_actor_has_a_distinct_password() {
        let t = tempfile::tempdir().unwrap();
        let files = make(t.path(), "learner", &["127.0.0.1".into()], &["a".into(), "b".into()]).unwrap();
        for f in &files {
            let mode = std::fs::metadata(f).unwrap().permissions().mode() & 0o777;
            let name = f.file_name().unwrap().to_string_lossy().into_owned();
            let secret = name.ends_with(".key") || name.ends_with(".password") || name == "users.txt";
            assert_eq!(mode & 0o077 == 0, secret, "{name}: mode {mode:o}");
        }
        let users = std::fs::read_to_string(t.path().join("users.txt")).unwrap();
        let pw: Vec<&str> = users.lines().map(|l| l.split_once(':').unwrap().1).collect();
        assert_eq!(pw.len(), 2);
        assert_ne!(pw[0], pw[1]);
        assert_eq!(std::fs::read_to_string(t.path().join("a.password")).unwrap().trim(), pw[0]);
        assert!(matches!(make(t.path(), "learner", &[], &[]), Err(MakeSecretsError::Exists(_))));
        let t2 = tempfile::tempdir().unwrap();
        assert!(matches!(make(t2.path(), "l", &[], &["a".into(), "a".into()]), Err(MakeSecretsError::Duplicate(_))));
        assert!(matches!(make(t2.path(), "l", &[], &["a/b".into()]), Err(MakeSecretsError::Name(_))));
    }
}
