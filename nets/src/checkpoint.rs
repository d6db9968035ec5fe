//! Checkpoints: atomic, self-checking, keep-the-last-K, with fallback to the newest good one.
//!
//! A checkpoint is a directory `checkpoints/ckpt-<updates, 12 digits>/` holding one safetensors file
//! per tensor group (`online`, `target`, `optimizer`, …) and a `manifest.json` that lists every file
//! with its size and CRC-32, the training state (counters, ε position, RNG seeds: any JSON the caller
//! gives), a fingerprint of what makes a checkpoint compatible (the network's config), and the name
//! of the replay snapshot taken with it, and any attached files (the run's resolved `config.toml`, so
//! that a checkpoint copied out of its run still says how it was trained). It is written into a temporary directory, flushed, and
//! renamed into place, so a crash mid-write leaves no half checkpoint under a real name; old
//! checkpoints beyond `keep` are deleted only after the new one is in place.
//!
//! On load, checkpoints are tried newest first; one whose manifest is unreadable, whose files are
//! missing or fail their checksum, or whose fingerprint differs is reported and skipped, and the
//! next older good one is used.
//!
//! It lives in `nets` because both sides read checkpoints: the learner writes and resumes them,
//! the actor's `evaluate` and the discriminator labeller load a network from them
//! ([`Checkpoint::copy_group_into`], [`network_fingerprint`]).

use std::collections::BTreeMap;
use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use tch::Tensor;
use tch::nn::VarStore;

use common::config::Config;

/// Format version of `manifest.json`.
pub const MANIFEST_FORMAT: u32 = 1;

/// One file of a checkpoint.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct FileEntry {
    /// File name inside the checkpoint directory.
    pub name: String,
    /// Size in bytes.
    pub bytes: u64,
    /// CRC-32 of the contents.
    pub crc32: u32,
}

/// The manifest of one checkpoint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    /// [`MANIFEST_FORMAT`].
    pub format: u32,
    /// Learner updates at the time of the checkpoint (also in the directory name).
    pub updates: u64,
    /// Seconds since the Unix epoch when it was written.
    pub created_unix: u64,
    /// What must match for a resume (e.g. the network config as TOML), as key → value.
    pub fingerprint: BTreeMap<String, String>,
    /// The caller's training state (counters, ε position, RNG seeds).
    pub state: serde_json::Value,
    /// The replay snapshot written with this checkpoint, relative to the run directory.
    pub replay_snapshot: Option<String>,
    /// Tensor groups → their file.
    pub files: Vec<FileEntry>,
}

/// A checkpoint in memory.
#[derive(Debug)]
pub struct Checkpoint {
    /// Learner updates.
    pub updates: u64,
    /// Tensor groups (`online`, `target`, `optimizer`), each a list of named tensors.
    pub groups: Vec<(String, Vec<(String, Tensor)>)>,
    /// What must match on resume.
    pub fingerprint: BTreeMap<String, String>,
    /// Training state.
    pub state: serde_json::Value,
    /// Replay snapshot path relative to the run directory, if one was taken.
    pub replay_snapshot: Option<String>,
    /// Other files kept in the checkpoint directory, checked like the tensor groups: name → bytes
    /// (the learner attaches [`CONFIG_FILE`]).
    pub attachments: Vec<(String, Vec<u8>)>,
}

/// The attachment holding the resolved config the checkpoint was trained with (TOML).
pub const CONFIG_FILE: &str = "config.toml";

/// Why a checkpoint could not be written.
#[derive(Debug, thiserror::Error)]
pub enum SaveError {
    /// An I/O error, with its file.
    #[error(transparent)]
    Io(#[from] common::error::PathIo),
    /// libtorch could not serialize a tensor group.
    #[error("writing tensor group {group} in {dir}: {message}")]
    Tensor {
        /// The checkpoint directory.
        dir: PathBuf,
        /// The group.
        group: String,
        /// libtorch's message.
        message: String,
    },
}

/// Why one checkpoint was refused on load.
#[derive(Debug, thiserror::Error)]
pub enum LoadError {
    /// No checkpoint directory exists.
    #[error("no checkpoints in {0}")]
    None(PathBuf),
    /// The manifest is missing or not valid JSON of the expected format.
    #[error("checkpoint {dir}: bad manifest: {message}")]
    Manifest {
        /// The checkpoint.
        dir: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// A file is missing, truncated or fails its checksum.
    #[error("checkpoint {dir}: file {file} is corrupt: {message}")]
    Corrupt {
        /// The checkpoint.
        dir: PathBuf,
        /// The file.
        file: String,
        /// What is wrong.
        message: String,
    },
    /// The checkpoint was written by an incompatible config.
    #[error("checkpoint {dir} is incompatible with this config:\n{diff}")]
    Incompatible {
        /// The checkpoint.
        dir: PathBuf,
        /// `key: checkpoint value != current value` lines.
        diff: String,
    },
    /// The checkpoints directory exists but cannot be listed (permissions, not a directory, an
    /// I/O error): never taken for an empty one.
    #[error("cannot read the checkpoints directory {dir}: {source}")]
    Unreadable {
        /// The checkpoints directory.
        dir: PathBuf,
        /// The error.
        source: std::io::Error,
    },
    /// Every checkpoint was refused.
    #[error("no usable checkpoint in {dir}:\n{reasons}")]
    NoneUsable {
        /// The checkpoints directory.
        dir: PathBuf,
        /// Why each was refused.
        reasons: String,
    },
}

/// The checkpoints of one run directory.
#[derive(Debug, Clone)]
pub struct CheckpointStore {
    dir: PathBuf,
    keep: usize,
}

/// Fingerprint entries of checkpoints written before a config field was removed, with the one value
/// the field could take: `network.actions` became the simulator's fixed action count
/// ([`common::action::Action::COUNT`]).
const RETIRED: &[(&str, &str)] = &[("network.actions", "6")];

impl CheckpointStore {
    /// Checkpoints under `run_dir/checkpoints`, keeping the newest `keep` (at least 1).
    pub fn new(run_dir: &Path, keep: usize) -> CheckpointStore {
        CheckpointStore { dir: run_dir.join("checkpoints"), keep: keep.max(1) }
    }

    /// The checkpoints directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Checkpoint directories, newest first.
    pub fn list(&self) -> Vec<PathBuf> {
        common::run::numbered_dirs(&self.dir, "ckpt-")
    }

    /// Writes `ckpt` atomically and prunes old checkpoints; returns its directory.
    pub fn save(&self, ckpt: &Checkpoint) -> Result<PathBuf, SaveError> {
        let io = |dir: &Path| common::error::at::<SaveError>(dir);
        fs::create_dir_all(&self.dir).map_err(io(&self.dir))?;
        let final_dir = self.dir.join(format!("ckpt-{:012}", ckpt.updates));
        common::run::remove_stale_temporaries(&self.dir, ".tmp-ckpt-");
        let tmp = self.dir.join(format!(".tmp-ckpt-{:012}-{}", ckpt.updates, std::process::id()));
        let _ = fs::remove_dir_all(&tmp);
        // Any failure below (a full disk, an I/O error) removes the partial directory.
        let mut partial = RemoveOnDrop(Some(tmp.clone()));
        fs::create_dir_all(&tmp).map_err(io(&tmp))?;
        let mut files = Vec::new();
        for (group, tensors) in &ckpt.groups {
            let name = format!("{group}.safetensors");
            let path = tmp.join(&name);
            let named: Vec<(&str, &Tensor)> = tensors.iter().map(|(n, t)| (n.as_str(), t)).collect();
            Tensor::write_safetensors(&named, &path).map_err(|e| SaveError::Tensor {
                dir: tmp.clone(),
                group: group.clone(),
                message: e.to_string(),
            })?;
            let bytes = fs::read(&path).map_err(io(&path))?;
            fs::File::open(&path).and_then(|f| f.sync_all()).map_err(io(&path))?;
            files.push(FileEntry { name, bytes: bytes.len() as u64, crc32: crc32fast::hash(&bytes) });
        }
        for (name, bytes) in &ckpt.attachments {
            let path = tmp.join(name);
            let mut f = fs::File::create(&path).map_err(io(&path))?;
            f.write_all(bytes).map_err(io(&path))?;
            f.sync_all().map_err(io(&path))?;
            files.push(FileEntry { name: name.clone(), bytes: bytes.len() as u64, crc32: crc32fast::hash(bytes) });
        }
        // Tests only: the data is written, the manifest not yet (see the function).
        common::run::fault_pause("checkpoint", &self.dir, "ckpt-");
        let manifest = Manifest {
            format: MANIFEST_FORMAT,
            updates: ckpt.updates,
            created_unix: std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map(|d| d.as_secs())
                .unwrap_or(0),
            fingerprint: ckpt.fingerprint.clone(),
            state: ckpt.state.clone(),
            replay_snapshot: ckpt.replay_snapshot.clone(),
            files,
        };
        let mpath = tmp.join("manifest.json");
        let mut f = fs::File::create(&mpath).map_err(io(&mpath))?;
        f.write_all(serde_json::to_string_pretty(&manifest).expect("manifest serializes").as_bytes())
            .map_err(io(&mpath))?;
        f.sync_all().map_err(io(&mpath))?;
        if final_dir.exists() {
            // Same update count written twice (e.g. a final checkpoint right after a periodic one).
            fs::remove_dir_all(&final_dir).map_err(io(&final_dir))?;
        }
        fs::rename(&tmp, &final_dir).map_err(io(&final_dir))?;
        partial.0 = None;
        if let Ok(d) = fs::File::open(&self.dir) {
            let _ = d.sync_all();
        }
        for old in self.list().into_iter().skip(self.keep) {
            let _ = fs::remove_dir_all(old);
        }
        Ok(final_dir)
    }

    /// Reads and verifies the checkpoint in `dir` against `fingerprint`.
    pub fn load_dir(dir: &Path, fingerprint: &BTreeMap<String, String>) -> Result<Checkpoint, LoadError> {
        let m = Self::read_manifest(dir)?;
        let mut diff = String::new();
        let keys: std::collections::BTreeSet<&String> = m.fingerprint.keys().chain(fingerprint.keys()).collect();
        for k in keys {
            let (mut a, b) = (m.fingerprint.get(k), fingerprint.get(k));
            // A retired field with the only value it could have had is no difference.
            if b.is_none() && RETIRED.iter().any(|(rk, rv)| rk == k && a.is_some_and(|v| v == rv)) {
                a = None;
            }
            if a != b {
                diff.push_str(&format!(
                    "  {k}: checkpoint {} != current {}\n",
                    a.map(String::as_str).unwrap_or("<absent>"),
                    b.map(String::as_str).unwrap_or("<absent>")
                ));
            }
        }
        if !diff.is_empty() {
            return Err(LoadError::Incompatible { dir: dir.to_path_buf(), diff });
        }
        let mut groups = Vec::new();
        let mut attachments = Vec::new();
        for f in &m.files {
            let bytes = Self::read_verified(dir, f)?;
            match f.name.strip_suffix(".safetensors") {
                Some(group) => {
                    let corrupt =
                        |message: String| LoadError::Corrupt { dir: dir.to_path_buf(), file: f.name.clone(), message };
                    let tensors = Tensor::read_safetensors(dir.join(&f.name)).map_err(|e| corrupt(e.to_string()))?;
                    groups.push((group.to_string(), tensors));
                }
                None => attachments.push((f.name.clone(), bytes)),
            }
        }
        Ok(Checkpoint {
            updates: m.updates,
            groups,
            fingerprint: m.fingerprint,
            state: m.state,
            replay_snapshot: m.replay_snapshot,
            attachments,
        })
    }

    /// The manifest of the checkpoint in `dir`, checked for its format only.
    pub fn read_manifest(dir: &Path) -> Result<Manifest, LoadError> {
        let bad = |message: String| LoadError::Manifest { dir: dir.to_path_buf(), message };
        let path = dir.join("manifest.json");
        let text = fs::read_to_string(&path).map_err(|e| bad(format!("{}: {e}", path.display())))?;
        let m: Manifest = serde_json::from_str(&text).map_err(|e| bad(format!("{}: {e}", path.display())))?;
        if m.format != MANIFEST_FORMAT {
            return Err(bad(format!("format {} (this build reads {MANIFEST_FORMAT})", m.format)));
        }
        if let Some(f) = m.files.iter().find(|f| !common::run::is_plain_file_name(&f.name)) {
            return Err(bad(format!("{}: files: {:?} is not a file name in the checkpoint", path.display(), f.name)));
        }
        Ok(m)
    }

    /// One attachment of the checkpoint in `dir` (e.g. [`CONFIG_FILE`]), verified against its
    /// manifest entry; `Ok(None)` when the checkpoint has none of that name.
    pub fn read_attachment(dir: &Path, name: &str) -> Result<Option<Vec<u8>>, LoadError> {
        let m = Self::read_manifest(dir)?;
        match m.files.iter().find(|f| f.name == name) {
            Some(f) => Self::read_verified(dir, f).map(Some),
            None => Ok(None),
        }
    }

    /// The bytes of `f`, checked for size and CRC-32.
    fn read_verified(dir: &Path, f: &FileEntry) -> Result<Vec<u8>, LoadError> {
        let corrupt = |message: String| LoadError::Corrupt { dir: dir.to_path_buf(), file: f.name.clone(), message };
        let bytes = fs::read(dir.join(&f.name)).map_err(|e| corrupt(e.to_string()))?;
        if bytes.len() as u64 != f.bytes {
            return Err(corrupt(format!("{} bytes, manifest says {}", bytes.len(), f.bytes)));
        }
        if crc32fast::hash(&bytes) != f.crc32 {
            return Err(corrupt("checksum mismatch".into()));
        }
        Ok(bytes)
    }

    /// The newest checkpoint that loads and matches `fingerprint`, with the reasons older-than-it
    /// (newer) ones were skipped. `Err(None)` when there are no checkpoints at all.
    pub fn load_latest(
        &self,
        fingerprint: &BTreeMap<String, String>,
    ) -> Result<(Checkpoint, Vec<LoadError>), LoadError> {
        let list = common::run::try_numbered_dirs(&self.dir, "ckpt-")
            .map_err(|source| LoadError::Unreadable { dir: self.dir.clone(), source })?;
        if list.is_empty() {
            return Err(LoadError::None(self.dir.clone()));
        }
        let mut skipped = Vec::new();
        for dir in list {
            match Self::load_dir(&dir, fingerprint) {
                Ok(c) => return Ok((c, skipped)),
                Err(e) => {
                    tracing::warn!("skipping checkpoint: {e}");
                    skipped.push(e);
                }
            }
        }
        let reasons = skipped.iter().map(|e| format!("  - {e}")).collect::<Vec<_>>().join("\n");
        Err(LoadError::NoneUsable { dir: self.dir.clone(), reasons })
    }
}

/// Removes a directory when dropped, unless disarmed (`.0 = None`).
struct RemoveOnDrop(Option<PathBuf>);

impl Drop for RemoveOnDrop {
    fn drop(&mut self) {
        if let Some(p) = self.0.take() {
            let _ = fs::remove_dir_all(p);
        }
    }
}

/// One fingerprint entry per `network` field, `network.<field> → TOML value`, so that a refusal
/// names the fields that differ.
pub fn network_fields(cfg: &Config) -> BTreeMap<String, String> {
    match toml::Value::try_from(&cfg.network) {
        Ok(toml::Value::Table(t)) => t.into_iter().map(|(k, v)| (format!("network.{k}"), v.to_string())).collect(),
        _ => BTreeMap::from([("network".to_string(), format!("{:?}", cfg.network))]),
    }
}

/// What makes a Rainbow checkpoint fit a config: [`network_fields`], `cloud.max_points` and
/// `cloud.order`.
pub fn network_fingerprint(cfg: &Config) -> BTreeMap<String, String> {
    let mut f = network_fields(cfg);
    f.insert("cloud.max_points".to_string(), cfg.cloud.max_points.to_string());
    f.insert("cloud.order".to_string(), format!("{:?}", cfg.cloud.order));
    f
}

/// Why a tensor group does not fit a network's variables.
#[derive(Debug, thiserror::Error)]
pub enum GroupError {
    /// The checkpoint has no such group.
    #[error("the checkpoint has no {0} group")]
    Missing(String),
    /// Variables are missing, extra or of another shape (the first five, and how many more).
    #[error("{0}")]
    Mismatch(String),
    /// Copying failed in libtorch.
    #[error(transparent)]
    Torch(#[from] tch::TchError),
}

impl Checkpoint {
    /// The tensors of `group`, if present.
    pub fn group(&self, group: &str) -> Option<&[(String, Tensor)]> {
        self.groups.iter().find(|(g, _)| g == group).map(|(_, t)| t.as_slice())
    }

    /// Copies the tensors of `group` into `vs`: every variable of `vs` must be in the group with
    /// its shape, and the group must hold nothing else, before any is copied.
    pub fn copy_group_into(&self, vs: &VarStore, group: &str) -> Result<(), GroupError> {
        let saved: BTreeMap<&str, &Tensor> = self
            .group(group)
            .ok_or_else(|| GroupError::Missing(group.to_string()))?
            .iter()
            .map(|(n, t)| (n.as_str(), t))
            .collect();
        let vars = vs.variables();
        let mut problems = Vec::new();
        for (name, v) in &vars {
            match saved.get(name.as_str()) {
                None => problems.push(format!("variable {name} is missing")),
                Some(t) if t.size() != v.size() => {
                    problems.push(format!("variable {name} has shape {:?}, the network's is {:?}", t.size(), v.size()))
                }
                Some(_) => {}
            }
        }
        for name in saved.keys() {
            if !vars.contains_key(*name) {
                problems.push(format!("variable {name} is not in the network"));
            }
        }
        if !problems.is_empty() {
            let more = if problems.len() > 5 { format!(" (and {} more)", problems.len() - 5) } else { String::new() };
            return Err(GroupError::Mismatch(format!(
                "{group}: {}{more}",
                problems[..problems.len().min(5)].join("; ")
            )));
        }
        let _g = tch::no_grad_guard();
        for (name, v) in &vars {
            v.shallow_clone().f_copy_(&saved[name.as_str()].f_to_device(v.device())?)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, Kind};

    /// Issue 30: a checkpoints directory that exists but cannot be listed was taken for an empty
    /// one, so `--resume` started fresh (and then dropped every row of learner.csv).
    #[test]
    fn an_unreadable_checkpoints_directory_is_an_error_naming_it_not_a_fresh_start() {
        let t = tempfile::tempdir().unwrap();
        let store = CheckpointStore::new(t.path(), 2);
        // Missing: no checkpoint yet (a fresh start is right).
        assert!(matches!(store.load_latest(&BTreeMap::new()), Err(LoadError::None(_))));
        // Present but not listable (a file where the directory should be: permissions do not stop
        // root, which the tests may run as).
        std::fs::write(t.path().join("checkpoints"), b"not a directory").unwrap();
        match store.load_latest(&BTreeMap::new()) {
            Err(e @ LoadError::Unreadable { .. }) => {
                assert!(e.to_string().contains(&store.dir().display().to_string()), "{e}")
            }
            Err(e) => panic!("expected Unreadable, got {e}"),
            Ok(_) => panic!("expected Unreadable, got a checkpoint"),
        }
    }

    fn ckpt(updates: u64, fp: &str) -> Checkpoint {
        let t = Tensor::arange(6, (Kind::Float, Device::Cpu)).view([2, 3]) * updates as f64;
        Checkpoint {
            updates,
            groups: vec![
                ("online".into(), vec![("w".into(), t.copy())]),
                ("optimizer".into(), vec![("step".into(), Tensor::from(updates as i64))]),
            ],
            fingerprint: BTreeMap::from([("network".to_string(), fp.to_string())]),
            state: serde_json::json!({ "episodes": updates * 2 }),
            replay_snapshot: None,
            attachments: vec![(CONFIG_FILE.to_string(), format!("# updates {updates}\n").into_bytes())],
        }
    }

    #[test]
    fn a_retired_field_with_its_only_value_is_no_difference() {
        let run = tempfile::tempdir().unwrap();
        let store = CheckpointStore::new(run.path(), 3);
        let now = BTreeMap::from([("network".to_string(), "a".to_string())]);
        for (updates, actions) in [(1, "6"), (2, "4")] {
            let mut c = ckpt(updates, "a");
            c.fingerprint.insert("network.actions".into(), actions.into());
            store.save(&c).unwrap();
        }
        let dirs = store.list();
        let err = CheckpointStore::load_dir(&dirs[0], &now).unwrap_err();
        assert!(err.to_string().contains("network.actions: checkpoint 4 != current <absent>"), "{err}");
        assert_eq!(CheckpointStore::load_dir(&dirs[1], &now).unwrap().updates, 1);
    }

    #[test]
    fn save_load_keep_and_fall_back_past_corruption() {
        let run = tempfile::tempdir().unwrap();
        let store = CheckpointStore::new(run.path(), 2);
        let fp = BTreeMap::from([("network".to_string(), "a".to_string())]);
        for u in [10, 20, 30] {
            store.save(&ckpt(u, "a")).unwrap();
        }
        assert_eq!(store.list().len(), 2, "keeps the last 2");
        let (c, skipped) = store.load_latest(&fp).unwrap();
        assert_eq!((c.updates, skipped.len()), (30, 0));
        assert_eq!(c.attachments, vec![(CONFIG_FILE.to_string(), b"# updates 30\n".to_vec())]);
        assert_eq!(
            CheckpointStore::read_attachment(&store.list()[0], CONFIG_FILE).unwrap().unwrap(),
            b"# updates 30\n"
        );
        assert_eq!(CheckpointStore::read_attachment(&store.list()[0], "absent.toml").unwrap(), None);
        assert_eq!(c.state["episodes"], 60);
        let w = &c.group("online").unwrap()[0].1;
        assert_eq!(w.double_value(&[1, 2]), 150.0);
        // Corrupt the newest: flip a byte → the previous good one is used and the reason reported.
        let newest = store.list()[0].join("online.safetensors");
        let mut bytes = fs::read(&newest).unwrap();
        let last = bytes.len() - 1;
        bytes[last] ^= 0xff;
        fs::write(&newest, bytes).unwrap();
        let (c, skipped) = store.load_latest(&fp).unwrap();
        assert_eq!(c.updates, 20);
        assert!(matches!(skipped[0], LoadError::Corrupt { .. }), "{}", skipped[0]);
        // An incompatible fingerprint is refused with a diff.
        let other = BTreeMap::from([("network".to_string(), "b".to_string())]);
        let err = store.load_latest(&other).unwrap_err();
        assert!(err.to_string().contains("network: checkpoint a != current b"), "{err}");
        // A leftover temporary directory (crash mid-write) is never taken for a checkpoint.
        fs::create_dir_all(store.dir().join(".tmp-ckpt-000000000040-1")).unwrap();
        assert_eq!(store.load_latest(&fp).unwrap().0.updates, 20);
        // The next save removes what the dead writer (pid 1 is not this test) left.
        store.save(&ckpt(25, "a")).unwrap();
        assert!(!store.dir().join(".tmp-ckpt-000000000040-1").exists());
        assert_eq!(store.load_latest(&fp).unwrap().0.updates, 25);
        // Truncated manifest.
        fs::write(store.list()[1].join("manifest.json"), "{").unwrap();
        assert!(matches!(store.load_latest(&fp), Err(LoadError::NoneUsable { .. })));
    }
}
