//! Snapshots: the table's contents, priorities, keys, counters, rate limiter and RNG in one
//! safetensors file (tensors readable from Python; small state as JSON in the metadata).
//!
//! Writing is atomic: the file is written next to the target under a temporary name, read back
//! and checksummed, fsynced, then renamed over the target — a failed or corrupt write never
//! replaces a good snapshot. Restoring checks the format, the checksum and that the snapshot's
//! shape-defining config (capacity, `cloud.max_points`, actions, wire version) matches the run's,
//! and otherwise refuses with a list of what differs.

use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};

use common::config::Config;
use half::f16;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use serde::{Deserialize, Serialize};

use crate::limiter::RateLimiter;
use crate::state::ReplayState;
use crate::table::{Item, OwnedTableParts, Table, TableConfig, TableCounters};
use common::error::IoAt;

const FORMAT: &str = "pointseek-replay-snapshot-v1";

/// Why a snapshot could not be written or restored.
#[derive(Debug, thiserror::Error)]
pub enum SnapshotError {
    /// An I/O error, with its file.
    #[error(transparent)]
    Io(#[from] common::error::PathIo),
    /// The file is not a valid snapshot (not safetensors, missing tensor, bad checksum).
    #[error("{path} is not a valid replay snapshot: {message}")]
    Corrupt {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// The snapshot was made with a config whose shapes differ from this run's.
    #[error("{path} was written with an incompatible config:\n{}", .diff.join("\n"))]
    Incompatible {
        /// The file.
        path: PathBuf,
        /// One line per differing field: `field: snapshot X, config Y`.
        diff: Vec<String>,
    },
}

/// The config fields that define a snapshot's shapes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct Compat {
    #[serde(rename = "replay.capacity")]
    capacity: u64,
    #[serde(rename = "cloud.max_points")]
    max_points: usize,
    num_actions: u32,
    /// [`TABLE_LAYOUT`]. Stored under the name `wire_version`: until wire version 2 (f16 batch
    /// responses, which left the stored table as it was) the two numbers were the same, so the
    /// snapshots written before still restore.
    #[serde(rename = "wire_version")]
    table_layout: u32,
}

/// Version of the stored table's layout (f16 clouds, items, streams); a snapshot of another is
/// refused. Independent of [`transport::wire::WIRE_VERSION`], which versions the messages.
const TABLE_LAYOUT: u32 = 1;

impl Compat {
    fn of(cfg: &Config) -> Self {
        Compat {
            capacity: cfg.replay.capacity,
            max_points: cfg.cloud.max_points,
            num_actions: common::action::Action::COUNT as u32,
            table_layout: TABLE_LAYOUT,
        }
    }
    fn diff(&self, other: &Compat) -> Vec<String> {
        let a = serde_json::to_value(self).expect("json");
        let b = serde_json::to_value(other).expect("json");
        let (a, b) = (a.as_object().expect("object"), b.as_object().expect("object"));
        a.iter()
            .filter(|(k, v)| b.get(*k) != Some(v))
            .map(|(k, v)| format!("  {k}: snapshot {v}, config {}", b[k]))
            .collect()
    }
}

#[derive(Debug, Serialize, Deserialize)]
struct State {
    counters: TableCounters,
    limiter: RateLimiter,
    known_version: u64,
    size: u64,
    rng_seed: Vec<u8>,
    rng_stream: u64,
    rng_word_pos: String,
    insert_blocked_s: f64,
    sample_blocked_s: f64,
    sample_timeouts: u64,
    /// Each actor stream's (actor, incarnation, next sequence number): after a restore, what an
    /// actor sent after the snapshot shows as the gap it is (`missing`), not as everything before.
    #[serde(default)]
    streams: Vec<(u32, u64, u64)>,
}

/// A [`SnapshotError::Corrupt`] naming `path`.
pub(crate) fn corrupt(path: &Path, message: impl std::fmt::Display) -> SnapshotError {
    SnapshotError::Corrupt { path: path.to_path_buf(), message: message.to_string() }
}

/// Serializes `state` into the bytes of a snapshot file (`path` only names it in errors).
pub fn encode(state: &ReplayState, cfg: &Config, path: &Path) -> Result<Vec<u8>, SnapshotError> {
    let t = state.table.to_parts();
    let cap = state.table.config().capacity as usize;
    let mut occ = vec![0u8; cap];
    let mut generation = vec![0u64; cap];
    let mut obs = vec![0u32; cap];
    let mut next_obs = vec![0u32; cap];
    let mut action = vec![0u32; cap];
    let mut done = vec![0u8; cap];
    let mut ret = vec![0f32; cap];
    let mut disc = vec![0f32; cap];
    let mut version = vec![0u64; cap];
    let mut actor = vec![0u32; cap];
    let mut priority = vec![0f64; cap];
    for (i, it) in t.items.iter().enumerate() {
        if let Some(it) = it {
            occ[i] = 1;
            generation[i] = it.generation;
            obs[i] = it.obs;
            next_obs[i] = it.next_obs;
            action[i] = it.action;
            done[i] = it.done as u8;
            ret[i] = it.n_step_return;
            disc[i] = it.discount;
            version[i] = it.policy_version;
            actor[i] = it.actor_id;
            priority[i] = it.priority;
        }
    }
    let slots = t.obs_num_points.len();
    let n = state.table.config().max_points;
    let points: &[u8] = bytemuck::cast_slice(t.points);
    let tensors: Vec<(&str, Dtype, Vec<usize>, &[u8])> = vec![
        ("points", Dtype::F16, vec![slots, n, 3], points),
        ("obs_num_points", Dtype::U32, vec![slots], bytemuck::cast_slice(t.obs_num_points)),
        ("occupied", Dtype::U8, vec![cap], &occ),
        ("generation", Dtype::U64, vec![cap], bytemuck::cast_slice(&generation)),
        ("obs", Dtype::U32, vec![cap], bytemuck::cast_slice(&obs)),
        ("next_obs", Dtype::U32, vec![cap], bytemuck::cast_slice(&next_obs)),
        ("action", Dtype::U32, vec![cap], bytemuck::cast_slice(&action)),
        ("done", Dtype::U8, vec![cap], &done),
        ("n_step_return", Dtype::F32, vec![cap], bytemuck::cast_slice(&ret)),
        ("discount", Dtype::F32, vec![cap], bytemuck::cast_slice(&disc)),
        ("policy_version", Dtype::U64, vec![cap], bytemuck::cast_slice(&version)),
        ("actor_id", Dtype::U32, vec![cap], bytemuck::cast_slice(&actor)),
        ("priority", Dtype::F64, vec![cap], bytemuck::cast_slice(&priority)),
    ];
    let mut crc = crc32fast::Hasher::new();
    let mut views = Vec::new();
    for (name, dt, shape, data) in &tensors {
        crc.update(name.as_bytes());
        crc.update(data);
        views.push((
            name.to_string(),
            TensorView::new(*dt, shape.clone(), data).map_err(|e| corrupt(path, format!("{name}: {e}")))?,
        ));
    }
    let saved = State {
        counters: t.counters.clone(),
        limiter: state.limiter.clone(),
        known_version: t.known_version,
        size: t.size,
        rng_seed: state.rng.get_seed().to_vec(),
        rng_stream: state.rng.get_stream(),
        rng_word_pos: state.rng.get_word_pos().to_string(),
        insert_blocked_s: state.insert_blocked_s,
        sample_blocked_s: state.sample_blocked_s,
        sample_timeouts: state.sample_timeouts,
        streams: t.streams.clone(),
    };
    let meta: HashMap<String, String> = [
        ("format".to_string(), FORMAT.to_string()),
        ("compat".to_string(), serde_json::to_string(&Compat::of(cfg)).expect("json")),
        ("table_config".to_string(), serde_json::to_string(state.table.config()).expect("json")),
        ("state".to_string(), serde_json::to_string(&saved).expect("json")),
        ("crc32".to_string(), crc.finalize().to_string()),
    ]
    .into_iter()
    .collect();
    let bytes = safetensors::tensor::serialize(views, Some(meta)).map_err(|e| corrupt(path, e))?;
    drop(tensors);
    Ok(bytes)
}

/// Writes `state` to `path` atomically.
pub fn write(state: &ReplayState, cfg: &Config, path: &Path) -> Result<(), SnapshotError> {
    let bytes = encode(state, cfg, path)?;
    let dir = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir).at(dir)?;
    // A full disk or an I/O error, or a file that does not read back and verify: the previous
    // snapshot stays and no partial file is left.
    let write_and_verify = |tmp: &Path| {
        std::fs::File::create(tmp)
            .and_then(|mut f| {
                f.write_all(&bytes)?;
                f.sync_all()
            })
            .at(tmp)?;
        let back = std::fs::read(tmp).at(tmp)?;
        // Decoded in full, as a restore would: not only checksummed.
        decode(&back, tmp, cfg).map(|_| ())
    };
    common::run::write_atomic_with(path, write_and_verify, common::error::at(path))?;
    if let Ok(d) = std::fs::File::open(dir) {
        let _ = d.sync_all();
    }
    Ok(())
}

fn verify<'a>(bytes: &'a [u8], path: &Path) -> Result<SafeTensors<'a>, SnapshotError> {
    let st = SafeTensors::deserialize(bytes).map_err(|e| corrupt(path, e))?;
    let (_, md) = SafeTensors::read_metadata(bytes).map_err(|e| corrupt(path, e))?;
    let meta = md.metadata().clone().unwrap_or_default();
    if meta.get("format").map(String::as_str) != Some(FORMAT) {
        return Err(corrupt(path, format!("format is {:?}, expected {FORMAT}", meta.get("format"))));
    }
    let want: u32 =
        meta.get("crc32").and_then(|s| s.parse().ok()).ok_or_else(|| corrupt(path, "no crc32 in metadata"))?;
    let mut crc = crc32fast::Hasher::new();
    for name in [
        "points",
        "obs_num_points",
        "occupied",
        "generation",
        "obs",
        "next_obs",
        "action",
        "done",
        "n_step_return",
        "discount",
        "policy_version",
        "actor_id",
        "priority",
    ] {
        let t = st.tensor(name).map_err(|e| corrupt(path, format!("tensor {name}: {e}")))?;
        crc.update(name.as_bytes());
        crc.update(t.data());
    }
    if crc.finalize() != want {
        return Err(corrupt(path, "checksum mismatch"));
    }
    Ok(st)
}

fn vec_of<T: bytemuck::Pod>(
    st: &SafeTensors<'_>,
    name: &str,
    len: usize,
    path: &Path,
) -> Result<Vec<T>, SnapshotError> {
    let t = st.tensor(name).map_err(|e| corrupt(path, format!("tensor {name}: {e}")))?;
    let d = t.data();
    if d.len() != len * size_of::<T>() {
        return Err(corrupt(path, format!("tensor {name} has {} bytes, expected {}", d.len(), len * size_of::<T>())));
    }
    let mut v = vec![T::zeroed(); len];
    bytemuck::cast_slice_mut::<T, u8>(&mut v).copy_from_slice(d);
    Ok(v)
}

/// Restores a state from `path`, refusing a snapshot from an incompatible config. Sampling
/// parameters (α, β schedule, prioritized) come from `cfg`; the rate limiter's counters from the
/// snapshot (the server resets them unless configured otherwise).
pub fn restore(path: &Path, cfg: &Config) -> Result<ReplayState, SnapshotError> {
    let bytes = std::fs::read(path).at(path)?;
    decode(&bytes, path, cfg)
}

/// [`restore`] from the bytes of a snapshot file (`path` only names it in errors).
pub fn decode(bytes: &[u8], path: &Path, cfg: &Config) -> Result<ReplayState, SnapshotError> {
    let st = verify(bytes, path)?;
    let (_, md) = SafeTensors::read_metadata(bytes).map_err(|e| corrupt(path, e))?;
    let meta = md.metadata().clone().unwrap_or_default();
    let get = |k: &str| meta.get(k).ok_or_else(|| corrupt(path, format!("metadata {k} missing")));
    let compat: Compat = serde_json::from_str(get("compat")?).map_err(|e| corrupt(path, format!("compat: {e}")))?;
    let diff = compat.diff(&Compat::of(cfg));
    if !diff.is_empty() {
        return Err(SnapshotError::Incompatible { path: path.to_path_buf(), diff });
    }
    let saved: State = serde_json::from_str(get("state")?).map_err(|e| corrupt(path, format!("state: {e}")))?;
    let tcfg = TableConfig::from_config(cfg);
    let cap = tcfg.capacity as usize;
    let n = tcfg.max_points;
    let mut state = ReplayState::new(cfg);
    let npts = st.tensor("obs_num_points").map_err(|e| corrupt(path, e))?.shape().first().copied().unwrap_or(0);
    let points: Vec<u16> = vec_of(&st, "points", npts * n * 3, path)?;
    let obs_num_points: Vec<u32> = vec_of(&st, "obs_num_points", npts, path)?;
    let occ: Vec<u8> = vec_of(&st, "occupied", cap, path)?;
    let generation: Vec<u64> = vec_of(&st, "generation", cap, path)?;
    let obs: Vec<u32> = vec_of(&st, "obs", cap, path)?;
    let next_obs: Vec<u32> = vec_of(&st, "next_obs", cap, path)?;
    let action: Vec<u32> = vec_of(&st, "action", cap, path)?;
    let done: Vec<u8> = vec_of(&st, "done", cap, path)?;
    let ret: Vec<f32> = vec_of(&st, "n_step_return", cap, path)?;
    let disc: Vec<f32> = vec_of(&st, "discount", cap, path)?;
    let version: Vec<u64> = vec_of(&st, "policy_version", cap, path)?;
    let actor: Vec<u32> = vec_of(&st, "actor_id", cap, path)?;
    let priority: Vec<f64> = vec_of(&st, "priority", cap, path)?;
    let items = (0..cap)
        .map(|i| {
            (occ[i] == 1).then(|| Item {
                generation: generation[i],
                obs: obs[i],
                next_obs: next_obs[i],
                action: action[i],
                done: done[i] != 0,
                n_step_return: ret[i],
                discount: disc[i],
                policy_version: version[i],
                actor_id: actor[i],
                priority: priority[i],
            })
        })
        .collect();
    let parts = OwnedTableParts {
        points: points.into_iter().map(f16::from_bits).collect(),
        obs_num_points,
        items,
        counters: saved.counters,
        known_version: saved.known_version,
        size: saved.size,
        streams: saved.streams,
    };
    let table = Table::from_parts(tcfg, parts).map_err(|m| corrupt(path, m))?;
    let seed: [u8; 32] = saved.rng_seed.as_slice().try_into().map_err(|_| corrupt(path, "rng seed length"))?;
    let mut rng = ChaCha8Rng::from_seed(seed);
    rng.set_stream(saved.rng_stream);
    rng.set_word_pos(saved.rng_word_pos.parse().map_err(|_| corrupt(path, "rng word position"))?);
    state.table = table;
    state.limiter = RateLimiter {
        samples_per_insert: cfg.replay.samples_per_insert,
        min_size: cfg.replay.min_size,
        error_buffer: cfg.replay.error_buffer,
        ..saved.limiter
    };
    state.rng = rng;
    state.insert_blocked_s = saved.insert_blocked_s;
    state.sample_blocked_s = saved.sample_blocked_s;
    state.sample_timeouts = saved.sample_timeouts;
    Ok(state)
}
