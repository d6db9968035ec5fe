//! The discriminator's labelled data on disk: a collection directory of safetensors shards and
//! a JSON manifest (what `actor collect` writes and `supervised train-discriminator` reads).
//!
//! ```text
//! DIR/
//!   manifest.json               format, config fingerprint, seed, policy, episodes, steps, points
//!                               per cloud, episodes per shard, and per finished shard its file,
//!                               episodes, clouds, point counts, size and CRC-32
//!   shard-00000.safetensors     episodes [0, k): tensors points f32 [C, n, 3] (agent frame, zero
//!   shard-00001.safetensors     past len), labels u8 [C, n] (1 target, 0 background, 0 past len),
//!   …                           len u32 [C], episode u32 [C], step u32 [C]
//! ```
//!
//! Shard `i` holds episodes `[i·k, (i+1)·k)`, each a function of the collection seed and the
//! episode index alone, so a shard's bytes do not depend on which process wrote it or when. Every
//! file is written to a temporary name and renamed ([`common::run::write_atomic`]); a shard counts
//! as collected only once the manifest lists it, so an interrupted collection resumes with the
//! shards the manifest lacks. On read, every shard is checked against its manifest entry (size,
//! CRC-32) and its contents against the manifest (tensor names, types, shapes, labels 0/1, zero
//! padding): a corrupt shard is refused by name, never used.

use common::error::IoAt;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use serde::{Deserialize, Serialize};

use common::config::Config;

/// `format` of a collection's `manifest.json`.
pub const FORMAT: &str = "pointseek-discriminator-shards-1";
/// The manifest's file name.
pub const MANIFEST: &str = "manifest.json";

/// The clouds of one shard (or of several, concatenated) in memory.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Clouds {
    /// Points per cloud (`cloud.max_points` of the collection).
    pub n: usize,
    /// `[clouds, n, 3]` agent-frame coordinates, row-major, zero past each cloud's `len`.
    pub points: Vec<f32>,
    /// `[clouds, n]` ground-truth labels (1 target, 0 background), zero past `len`.
    pub labels: Vec<u8>,
    /// Real points of each cloud.
    pub len: Vec<u32>,
    /// The episode each cloud comes from.
    pub episode: Vec<u32>,
    /// The step of its episode after which it was observed (0: the initial scan).
    pub step: Vec<u32>,
}

impl Clouds {
    /// An empty set of `n`-point clouds.
    pub fn new(n: usize) -> Clouds {
        Clouds { n, ..Clouds::default() }
    }

    /// Number of clouds.
    pub fn count(&self) -> usize {
        self.len.len()
    }

    /// Appends one cloud: `points` (`n × 3`) and `labels` (`n`), `len` of them real.
    pub fn push(&mut self, points: &[f32], labels: &[u8], len: usize, episode: u32, step: u32) {
        assert_eq!(points.len(), self.n * 3, "points of one cloud");
        assert_eq!(labels.len(), self.n, "labels of one cloud");
        self.points.extend_from_slice(points);
        self.labels.extend(labels.iter().enumerate().map(|(i, &l)| if i < len { l } else { 0 }));
        self.len.push(len as u32);
        self.episode.push(episode);
        self.step.push(step);
    }

    /// The clouds observed after steps `0, k, 2k, …` of their episodes (all of them for `k ≤ 1`).
    pub fn every_kth_step(&self, k: u32) -> Clouds {
        if k <= 1 {
            return self.clone();
        }
        let n = self.n;
        let mut out = Clouds::new(n);
        for c in (0..self.count()).filter(|&c| self.step[c].is_multiple_of(k)) {
            out.points.extend_from_slice(&self.points[c * n * 3..(c + 1) * n * 3]);
            out.labels.extend_from_slice(&self.labels[c * n..(c + 1) * n]);
            out.len.push(self.len[c]);
            out.episode.push(self.episode[c]);
            out.step.push(self.step[c]);
        }
        out
    }

    /// Appends every cloud of `other` (same `n`).
    pub fn append(&mut self, other: &Clouds) {
        assert_eq!(self.n, other.n, "clouds of the same size");
        self.points.extend_from_slice(&other.points);
        self.labels.extend_from_slice(&other.labels);
        self.len.extend_from_slice(&other.len);
        self.episode.extend_from_slice(&other.episode);
        self.step.extend_from_slice(&other.step);
    }

    /// Real points over all clouds.
    pub fn real_points(&self) -> u64 {
        self.len.iter().map(|&l| l as u64).sum()
    }

    /// Real target points over all clouds.
    pub fn target_points(&self) -> u64 {
        let n = self.n;
        self.len
            .iter()
            .enumerate()
            .map(|(c, &l)| self.labels[c * n..c * n + l as usize].iter().filter(|&&x| x == 1).count() as u64)
            .sum()
    }

    /// The shard file's bytes (safetensors; deterministic for the same clouds).
    pub fn to_safetensors(&self) -> Vec<u8> {
        let c = self.count();
        let f32s: Vec<u8> = self.points.iter().flat_map(|v| v.to_le_bytes()).collect();
        let u32s = |v: &[u32]| -> Vec<u8> { v.iter().flat_map(|x| x.to_le_bytes()).collect() };
        let (len, episode, step) = (u32s(&self.len), u32s(&self.episode), u32s(&self.step));
        fn view(dt: Dtype, shape: Vec<usize>, data: &[u8]) -> TensorView<'_> {
            TensorView::new(dt, shape, data).expect("consistent shape")
        }
        let views = vec![
            ("points", view(Dtype::F32, vec![c, self.n, 3], &f32s)),
            ("labels", view(Dtype::U8, vec![c, self.n], &self.labels)),
            ("len", view(Dtype::U32, vec![c], &len)),
            ("episode", view(Dtype::U32, vec![c], &episode)),
            ("step", view(Dtype::U32, vec![c], &step)),
        ];
        // One metadata key only: the header's metadata is a hash map, whose order would vary.
        let meta = std::collections::HashMap::from([("format".to_string(), FORMAT.to_string())]);
        safetensors::tensor::serialize(views, Some(meta)).expect("serializing in memory")
    }

    /// Parses a shard file's bytes, checking names, types, shapes, lengths, labels and padding.
    pub fn from_safetensors(bytes: &[u8], n: usize) -> Result<Clouds, String> {
        let st = SafeTensors::deserialize(bytes).map_err(|e| format!("not a safetensors file: {e}"))?;
        let get = |name: &str, dt: Dtype| {
            let t = st.tensor(name).map_err(|_| format!("lacks the tensor '{name}'"))?;
            if t.dtype() != dt {
                return Err(format!("tensor '{name}' is {:?}, expected {dt:?}", t.dtype()));
            }
            Ok(t)
        };
        let points = get("points", Dtype::F32)?;
        let c = points.shape().first().copied().unwrap_or(0);
        let want = |name: &str, t: &safetensors::tensor::TensorView<'_>, shape: Vec<usize>| {
            if t.shape() != shape.as_slice() {
                return Err(format!("tensor '{name}' has shape {:?}, expected {shape:?}", t.shape()));
            }
            Ok(())
        };
        want("points", &points, vec![c, n, 3])?;
        let labels = get("labels", Dtype::U8)?;
        want("labels", &labels, vec![c, n])?;
        let mut u32s = Vec::new();
        for name in ["len", "episode", "step"] {
            let t = get(name, Dtype::U32)?;
            want(name, &t, vec![c])?;
            u32s.push(t.data().chunks_exact(4).map(|b| u32::from_le_bytes(b.try_into().expect("4 bytes"))).collect());
        }
        let step: Vec<u32> = u32s.pop().expect("step");
        let episode: Vec<u32> = u32s.pop().expect("episode");
        let len: Vec<u32> = u32s.pop().expect("len");
        let out = Clouds {
            n,
            points: points.data().chunks_exact(4).map(|b| f32::from_le_bytes(b.try_into().expect("4 bytes"))).collect(),
            labels: labels.data().to_vec(),
            len,
            episode,
            step,
        };
        for (k, &l) in out.len.iter().enumerate() {
            if l as usize > n {
                return Err(format!("cloud {k} has len {l} > {n} points"));
            }
            let lab = &out.labels[k * n..(k + 1) * n];
            if let Some(i) = lab[..l as usize].iter().position(|&x| x > 1) {
                return Err(format!("cloud {k}, point {i}: label {} (expected 0 or 1)", lab[i]));
            }
            let pad_pts = &out.points[(k * n + l as usize) * 3..(k + 1) * n * 3];
            if lab[l as usize..].iter().any(|&x| x != 0) || pad_pts.iter().any(|&x| x != 0.0) {
                return Err(format!("cloud {k}: padding past len {l} is not zero"));
            }
            if out.points[k * n * 3..(k * n + l as usize) * 3].iter().any(|x| !x.is_finite()) {
                return Err(format!("cloud {k}: a point is not finite"));
            }
        }
        Ok(out)
    }
}

/// One finished shard, as the manifest lists it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ShardEntry {
    /// Shard index (episodes `[index·k, index·k + episodes)`).
    pub index: u32,
    /// File name in the collection directory.
    pub file: String,
    /// Its first episode.
    pub first_episode: u32,
    /// Episodes in it.
    pub episodes: u32,
    /// Clouds in it.
    pub clouds: u64,
    /// Real points over its clouds.
    pub points: u64,
    /// Real target points over its clouds.
    pub target_points: u64,
    /// File size in bytes.
    pub bytes: u64,
    /// CRC-32 of the file.
    pub crc32: u32,
}

/// A collection's `manifest.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    /// [`FORMAT`].
    pub format: String,
    /// The config fields the clouds depend on ([`data_fingerprint`]).
    pub fingerprint: BTreeMap<String, String>,
    /// The collection seed (episode `e` is seeded from it and `e`).
    pub seed: u64,
    /// The policy that moved the sensor (`random`).
    pub policy: String,
    /// Episodes in the whole collection.
    pub episodes: u32,
    /// Steps per episode (`env.episode_steps` of the collection).
    pub steps: u32,
    /// Points per cloud (`cloud.max_points`).
    pub points_per_cloud: usize,
    /// Episodes per shard (the last shard may hold fewer).
    pub episodes_per_shard: u32,
    /// The resolved config of the collection (TOML), for reference.
    pub config: String,
    /// Finished shards, by index.
    pub shards: Vec<ShardEntry>,
}

impl Manifest {
    /// Number of shards of the whole collection.
    pub fn shard_count(&self) -> u32 {
        self.episodes.div_ceil(self.episodes_per_shard.max(1))
    }

    /// Episodes `[first, first + count)` of shard `index`.
    pub fn shard_episodes(&self, index: u32) -> (u32, u32) {
        let first = index * self.episodes_per_shard;
        (first, self.episodes_per_shard.min(self.episodes - first))
    }

    /// Whether every shard is listed.
    pub fn complete(&self) -> bool {
        self.shards.len() as u32 == self.shard_count()
    }

    /// Clouds, real points and real target points over the listed shards.
    pub fn totals(&self) -> (u64, u64, u64) {
        self.shards.iter().fold((0, 0, 0), |(c, p, t), s| (c + s.clouds, p + s.points, t + s.target_points))
    }
}

/// The file name of shard `index`.
pub fn shard_file(index: u32) -> String {
    format!("shard-{index:05}.safetensors")
}

/// The config fields a collection's clouds depend on, and a discriminator's input must match:
/// every field of `scenario`, `sensor` and `cloud`, as `section.field → TOML value`.
pub fn data_fingerprint(cfg: &Config) -> BTreeMap<String, String> {
    let mut f = BTreeMap::new();
    let mut add = |section: &str, v: Result<toml::Value, toml::ser::Error>| {
        if let Ok(toml::Value::Table(t)) = v {
            for (k, v) in t {
                f.insert(format!("{section}.{k}"), v.to_string());
            }
        }
    };
    add("scenario", toml::Value::try_from(&cfg.scenario));
    add("sensor", toml::Value::try_from(&cfg.sensor));
    add("cloud", toml::Value::try_from(&cfg.cloud));
    f
}

/// The first field where fingerprints `a` (named `a_name`) and `b` differ, as a sentence.
pub fn fingerprint_difference(a: &BTreeMap<String, String>, b: &BTreeMap<String, String>) -> Option<(String, String)> {
    let keys: std::collections::BTreeSet<&String> = a.keys().chain(b.keys()).collect();
    keys.into_iter().find(|k| a.get(*k) != b.get(*k)).map(|k| {
        let show = |m: &BTreeMap<String, String>| m.get(k).cloned().unwrap_or_else(|| "<absent>".into());
        (k.clone(), format!("{} != {}", show(a), show(b)))
    })
}

/// Why a collection could not be read or written.
#[derive(Debug, thiserror::Error)]
pub enum ShardError {
    /// The manifest is missing, unreadable or malformed.
    #[error("{path}: {message}")]
    Manifest {
        /// The manifest file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// A shard is missing, truncated, fails its checksum or holds malformed tensors.
    #[error(
        "shard {path} is corrupt: {message} (delete it and rerun actor collect with the same arguments to rewrite it)"
    )]
    Corrupt {
        /// The shard file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// The collection is not finished.
    #[error(
        "{dir}: the collection is incomplete ({done} of {total} shards): rerun actor collect with the same arguments to finish it"
    )]
    Incomplete {
        /// The collection directory.
        dir: PathBuf,
        /// Shards listed.
        done: u32,
        /// Shards expected.
        total: u32,
    },
    /// An I/O error, with its file.
    #[error(transparent)]
    Io(#[from] common::error::PathIo),
}

/// Reads and checks `DIR/manifest.json`.
pub fn read_manifest(dir: &Path) -> Result<Manifest, ShardError> {
    let path = dir.join(MANIFEST);
    let bad = |message: String| ShardError::Manifest { path: path.clone(), message };
    let text = std::fs::read_to_string(&path).map_err(|e| bad(format!("cannot read: {e}")))?;
    let m: Manifest = serde_json::from_str(&text).map_err(|e| bad(format!("not a collection manifest: {e}")))?;
    if m.format != FORMAT {
        return Err(bad(format!("format '{}', this build reads '{FORMAT}'", m.format)));
    }
    if m.episodes_per_shard == 0 || m.points_per_cloud == 0 {
        return Err(bad("episodes_per_shard and points_per_cloud must be at least 1".into()));
    }
    for (k, s) in m.shards.iter().enumerate() {
        if k > 0 && s.index <= m.shards[k - 1].index {
            return Err(bad(format!("shards are not listed in increasing index order at shard {}", s.index)));
        }
        if s.index >= m.shard_count()
            || s.file != shard_file(s.index)
            || m.shard_episodes(s.index) != (s.first_episode, s.episodes)
        {
            return Err(bad(format!("shard entry {} ({}) does not fit the collection", s.index, s.file)));
        }
    }
    Ok(m)
}

/// Writes `DIR/manifest.json` atomically.
pub fn write_manifest(dir: &Path, m: &Manifest) -> Result<(), ShardError> {
    let path = dir.join(MANIFEST);
    let json = serde_json::to_string_pretty(m).expect("manifest serializes");
    common::run::write_atomic(&path, json.as_bytes()).map_err(common::error::at(&path))
}

/// Writes shard `index` of `clouds` into `dir` atomically and returns its manifest entry.
pub fn write_shard(
    dir: &Path,
    index: u32,
    first_episode: u32,
    episodes: u32,
    clouds: &Clouds,
) -> Result<ShardEntry, ShardError> {
    let file = shard_file(index);
    let path = dir.join(&file);
    let bytes = clouds.to_safetensors();
    common::run::write_atomic(&path, &bytes).at(path)?;
    Ok(ShardEntry {
        index,
        file,
        first_episode,
        episodes,
        clouds: clouds.count() as u64,
        points: clouds.real_points(),
        target_points: clouds.target_points(),
        bytes: bytes.len() as u64,
        crc32: crc32fast::hash(&bytes),
    })
}

/// Reads shard `entry` of the collection in `dir`, verified against the manifest `m`.
pub fn read_shard(dir: &Path, m: &Manifest, entry: &ShardEntry) -> Result<Clouds, ShardError> {
    let path = dir.join(&entry.file);
    let corrupt = |message: String| ShardError::Corrupt { path: path.clone(), message };
    let bytes = std::fs::read(&path).map_err(|e| corrupt(format!("cannot read: {e}")))?;
    if bytes.len() as u64 != entry.bytes {
        return Err(corrupt(format!("{} bytes, the manifest says {}", bytes.len(), entry.bytes)));
    }
    let crc = crc32fast::hash(&bytes);
    if crc != entry.crc32 {
        return Err(corrupt(format!("CRC-32 {crc:08x}, the manifest says {:08x}", entry.crc32)));
    }
    let c = Clouds::from_safetensors(&bytes, m.points_per_cloud).map_err(corrupt)?;
    if c.count() as u64 != entry.clouds || c.real_points() != entry.points || c.target_points() != entry.target_points {
        return Err(corrupt("its cloud or point counts differ from the manifest's".into()));
    }
    let (lo, hi) = (entry.first_episode, entry.first_episode + entry.episodes);
    if c.episode.iter().any(|&e| e < lo || e >= hi) {
        return Err(corrupt(format!("holds clouds of episodes outside [{lo}, {hi})")));
    }
    Ok(c)
}

/// A whole, finished collection in memory.
#[derive(Debug, Clone)]
pub struct Collection {
    /// The collection directory.
    pub dir: PathBuf,
    /// Its manifest.
    pub manifest: Manifest,
    /// Every cloud, shard after shard.
    pub clouds: Clouds,
}

impl Collection {
    /// Reads the finished collection in `dir`: every shard verified (refused by name when corrupt).
    /// `progress` sees (shards read, shards).
    pub fn open(dir: &Path, mut progress: impl FnMut(usize, usize)) -> Result<Collection, ShardError> {
        let manifest = read_manifest(dir)?;
        if !manifest.complete() {
            return Err(ShardError::Incomplete {
                dir: dir.to_path_buf(),
                done: manifest.shards.len() as u32,
                total: manifest.shard_count(),
            });
        }
        let mut clouds = Clouds::new(manifest.points_per_cloud);
        for (k, e) in manifest.shards.iter().enumerate() {
            clouds.append(&read_shard(dir, &manifest, e)?);
            progress(k + 1, manifest.shards.len());
        }
        Ok(Collection { dir: dir.to_path_buf(), manifest, clouds })
    }

    /// A one-line description (for logs and fingerprints).
    pub fn describe(&self) -> String {
        let m = &self.manifest;
        let (c, p, t) = m.totals();
        format!(
            "{} episodes × {} steps (seed {}, {} policy): {c} clouds, {p} points, {t} target points ({:.1} %)",
            m.episodes,
            m.steps,
            m.seed,
            m.policy,
            100.0 * t as f64 / p.max(1) as f64
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> Clouds {
        let mut c = Clouds::new(4);
        c.push(&[1., 2., 3., 4., 5., 6., 0., 0., 0., 0., 0., 0.], &[1, 0, 0, 0], 2, 7, 0);
        c.push(&[0.5; 12], &[0, 1, 1, 0], 4, 7, 1);
        c
    }

    #[test]
    fn bytes_round_trip_and_are_deterministic() {
        let c = sample();
        let b = c.to_safetensors();
        assert_eq!(b, c.to_safetensors());
        let back = Clouds::from_safetensors(&b, 4).unwrap();
        assert_eq!(back, c);
        assert_eq!((c.real_points(), c.target_points()), (6, 3));
        assert!(Clouds::from_safetensors(&b, 5).unwrap_err().contains("shape"));
    }

    #[test]
    fn padding_must_be_zero() {
        let mut c = sample();
        c.labels[3] = 1; // a label past len 2
        let e = Clouds::from_safetensors(&c.to_safetensors(), 4).unwrap_err();
        assert!(e.contains("padding"), "{e}");
    }
}
