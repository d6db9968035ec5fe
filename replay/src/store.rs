//! The snapshots of one run: `replay/snap-<sequence, 8 digits>/`, each a directory holding the
//! table as one safetensors file ([`crate::snapshot`]'s format) and a `manifest.json` that lists
//! the file with its size and CRC-32, the table's insert count and size, and when it was written.
//!
//! Like the learner's checkpoints: a snapshot is written into a temporary directory, fsynced, read
//! back and decoded in full (as a restore would), then renamed into place, so a crash or a full disk mid-write leaves no half
//! snapshot under a real name (and the temporary directory is removed on failure); the newest
//! `keep` are kept, older ones are deleted only after the new one is in place. On restore, the
//! snapshots are tried newest first; one that is unreadable, truncated, fails a checksum or was
//! written by an incompatible config is refused by name and the next older one is tried. A run
//! without any snapshot (a replay server killed before its first one) starts empty, with a
//! warning that says so. The single-file `replay/snapshot.safetensors` of older runs is read as
//! the oldest candidate.

use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};

use common::config::Config;
use serde::{Deserialize, Serialize};

use crate::snapshot::{self, SnapshotError, corrupt};
use crate::state::ReplayState;
use common::error::IoAt;

/// Format version of a snapshot's `manifest.json`.
pub const MANIFEST_FORMAT: u32 = 1;
/// The table file inside a snapshot directory.
pub const TABLE_FILE: &str = "table.safetensors";
/// The single snapshot file of runs made before snapshot directories existed.
pub const LEGACY_FILE: &str = "snapshot.safetensors";

/// The manifest of one snapshot.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    /// [`MANIFEST_FORMAT`].
    pub format: u32,
    /// Milliseconds since the Unix epoch when the table was copied.
    pub created_unix_ms: u64,
    /// Transitions inserted over the run when the table was copied.
    pub inserts: u64,
    /// Items in the table.
    pub size: u64,
    /// The table file.
    pub file: String,
    /// Its size in bytes.
    pub bytes: u64,
    /// Its CRC-32.
    pub crc32: u32,
}

/// What [`SnapshotStore::load_latest`] found.
#[derive(Debug)]
pub struct Loaded {
    /// The restored state, or None when there is no usable snapshot (start empty).
    pub state: Option<ReplayState>,
    /// The snapshot it came from.
    pub from: Option<PathBuf>,
    /// Snapshots refused on the way (newer than the one used), with the reason.
    pub refused: Vec<SnapshotError>,
}

/// The snapshots of one run directory.
#[derive(Debug, Clone)]
pub struct SnapshotStore {
    dir: PathBuf,
    keep: usize,
}

impl SnapshotStore {
    /// Snapshots under `dir` (`<run dir>/replay`), keeping the newest `keep` (at least 1).
    pub fn new(dir: &Path, keep: usize) -> SnapshotStore {
        SnapshotStore { dir: dir.to_path_buf(), keep: keep.max(1) }
    }

    /// The directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Snapshot directories, newest first.
    pub fn list(&self) -> Vec<PathBuf> {
        common::run::numbered_dirs(&self.dir, "snap-")
    }

    fn next_sequence(&self) -> u64 {
        self.list()
            .first()
            .and_then(|p| p.file_name()?.to_str()?.strip_prefix("snap-")?.parse::<u64>().ok())
            .map_or(1, |n| n + 1)
    }

    /// Writes `state` as a new snapshot and prunes old ones; returns its directory.
    pub fn save(&self, state: &ReplayState, cfg: &Config) -> Result<PathBuf, SnapshotError> {
        common::run::remove_stale_temporaries(&self.dir, ".tmp-snap-");
        let seq = self.next_sequence();
        let final_dir = self.dir.join(format!("snap-{seq:08}"));
        let tmp = self.dir.join(format!(".tmp-snap-{seq:08}-{}", std::process::id()));
        let r = self.write_into(state, cfg, &tmp, &final_dir);
        if r.is_err() {
            // Whatever failed (full disk, I/O error, bad read-back), nothing half written stays.
            let _ = fs::remove_dir_all(&tmp);
            return r.map(|_| final_dir);
        }
        if let Ok(d) = fs::File::open(&self.dir) {
            let _ = d.sync_all();
        }
        for old in self.list().into_iter().skip(self.keep) {
            let _ = fs::remove_dir_all(old);
        }
        Ok(final_dir)
    }

    fn write_into(&self, state: &ReplayState, cfg: &Config, tmp: &Path, final_dir: &Path) -> Result<(), SnapshotError> {
        fs::create_dir_all(&self.dir).at(&self.dir)?;
        let _ = fs::remove_dir_all(tmp);
        fs::create_dir_all(tmp).at(tmp)?;
        let table = tmp.join(TABLE_FILE);
        let bytes = snapshot::encode(state, cfg, &final_dir.join(TABLE_FILE))?;
        let mut f = fs::File::create(&table).at(&table)?;
        f.write_all(&bytes).at(&table)?;
        f.sync_all().at(&table)?;
        drop(f);
        // Tests only: the table is written, the manifest not yet (see the function).
        common::run::fault_pause("snapshot", &self.dir, "snap-");
        let manifest = Manifest {
            format: MANIFEST_FORMAT,
            created_unix_ms: crate::state::now_ms(),
            inserts: state.table.counters().inserts,
            size: state.table.len(),
            file: TABLE_FILE.into(),
            bytes: bytes.len() as u64,
            crc32: crc32fast::hash(&bytes),
        };
        drop(bytes);
        let mpath = tmp.join("manifest.json");
        let mut f = fs::File::create(&mpath).at(&mpath)?;
        f.write_all(serde_json::to_string_pretty(&manifest).expect("manifest serializes").as_bytes()).at(&mpath)?;
        f.sync_all().at(&mpath)?;
        drop(f);
        // Read back what is on disk and decode it in full, as a restore would, before it can
        // replace anything: a file that verifies byte for byte can still be one no restore reads
        // (e.g. a header beyond safetensors' limit of 100 MB, which restored as an empty table).
        Self::load_dir(tmp, cfg).map_err(|e| corrupt(tmp, format!("read-back after writing failed: {e}")))?;
        fs::rename(tmp, final_dir).map_err(common::error::at(final_dir))
    }

    /// Reads and verifies the manifest and table file of the snapshot in `dir` (no decoding).
    pub fn read_dir(dir: &Path) -> Result<(Manifest, Vec<u8>), SnapshotError> {
        let mpath = dir.join("manifest.json");
        let text = fs::read_to_string(&mpath).map_err(|e| corrupt(&mpath, e))?;
        let m: Manifest = serde_json::from_str(&text).map_err(|e| corrupt(&mpath, e))?;
        if m.format != MANIFEST_FORMAT {
            return Err(corrupt(&mpath, format!("format {} (this build reads {MANIFEST_FORMAT})", m.format)));
        }
        if !common::run::is_plain_file_name(&m.file) {
            return Err(corrupt(&mpath, format!("file: {:?} is not a file name in the snapshot", m.file)));
        }
        let path = dir.join(&m.file);
        let bytes = fs::read(&path).map_err(|e| corrupt(&path, e))?;
        if bytes.len() as u64 != m.bytes {
            return Err(corrupt(&path, format!("{} bytes, the manifest says {}", bytes.len(), m.bytes)));
        }
        if crc32fast::hash(&bytes) != m.crc32 {
            return Err(corrupt(&path, "checksum mismatch against the manifest"));
        }
        Ok((m, bytes))
    }

    /// Reads, verifies and decodes the snapshot in `dir`.
    pub fn load_dir(dir: &Path, cfg: &Config) -> Result<(Manifest, ReplayState), SnapshotError> {
        let (m, bytes) = Self::read_dir(dir)?;
        let state = snapshot::decode(&bytes, &dir.join(&m.file), cfg)?;
        if state.table.counters().inserts != m.inserts || state.table.len() != m.size {
            return Err(corrupt(
                dir,
                format!(
                    "table has {} inserts and {} items, the manifest says {} and {}",
                    state.table.counters().inserts,
                    state.table.len(),
                    m.inserts,
                    m.size
                ),
            ));
        }
        Ok((m, state))
    }

    /// The newest snapshot that verifies and fits `cfg`. Refused ones are reported; with none at
    /// all, or only corrupt ones, the result holds no state (start empty). A snapshot written by an
    /// incompatible config is an error when no good one remains (the config is what is wrong).
    pub fn load_latest(&self, cfg: &Config) -> Result<Loaded, SnapshotError> {
        let mut refused = Vec::new();
        for dir in self.list() {
            match Self::load_dir(&dir, cfg) {
                Ok((_, state)) => {
                    return Ok(Loaded { state: Some(state), from: Some(dir), refused });
                }
                Err(e) => {
                    tracing::warn!("refusing replay snapshot {}: {e}", dir.display());
                    refused.push(e);
                }
            }
        }
        let legacy = self.dir.join(LEGACY_FILE);
        if legacy.exists() {
            match snapshot::restore(&legacy, cfg) {
                Ok(state) => {
                    return Ok(Loaded { state: Some(state), from: Some(legacy), refused });
                }
                Err(e) => {
                    tracing::warn!("refusing replay snapshot {}: {e}", legacy.display());
                    refused.push(e);
                }
            }
        }
        if let Some(i) = refused.iter().position(|e| matches!(e, SnapshotError::Incompatible { .. })) {
            return Err(refused.swap_remove(i));
        }
        Ok(Loaded { state: None, from: None, refused })
    }
}

/// One stored item of a table, for checks that compare tables (tests, the soak run).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ItemSummary {
    /// Insert number over the run.
    pub generation: u64,
    /// The actor that sent it.
    pub actor_id: u32,
    /// Its action.
    pub action: u32,
    /// Its n-step return.
    pub n_step_return: f32,
    /// Its policy version.
    pub policy_version: u64,
}

/// The items of `state`'s table, by generation.
pub fn items(state: &ReplayState) -> Vec<ItemSummary> {
    let mut v: Vec<ItemSummary> = state
        .table
        .items
        .iter()
        .flatten()
        .map(|it| ItemSummary {
            generation: it.generation,
            actor_id: it.actor_id,
            action: it.action,
            n_step_return: it.n_step_return,
            policy_version: it.policy_version,
        })
        .collect();
    v.sort_by_key(|i| i.generation);
    v
}
