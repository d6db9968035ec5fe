//! `actor collect`: ground-truth-labelled clouds along random-policy trajectories, the
//! discriminator's training and validation data (paper §4.5: "the agent was run with a random
//! policy and the resulting point clouds were collected and labeled with the ground-truth
//! classes"; §5: 400 episodes × 100 steps, as many again for validation).
//!
//! - **What is kept**: every observation of every episode — the initial scan and the cloud after
//!   each step — exactly as the network sees it ([`Env::observe`]: agent frame, capped at
//!   `cloud.max_points`, zero-padded), with its ground-truth labels.
//! - **Determinism**: episode `e` resets the simulator with `episode_seed(seed, e)` and moves by
//!   a random policy seeded with `episode_seed(seed ^ POLICY_SALT, e)`; shard `i` holds episodes
//!   `[i·k, (i+1)·k)`. A shard is therefore a function of the seed, the config and its index only,
//!   and the same seed gives the same shards byte for byte whatever `--processes` is.
//! - **Processes**: with `--processes P > 1` the shards still to do are dealt round-robin to `P`
//!   worker processes (`actor collect-worker`), which write their shards themselves and print one
//!   JSON line per shard; this process records each in the manifest as it arrives.
//! - **Resume**: the manifest is rewritten atomically after every finished shard; a rerun with the
//!   same arguments verifies the shards it lists (size and CRC-32; a bad one is collected again),
//!   removes leftover temporary files and collects only the missing shards. A rerun with other
//!   arguments is refused naming the first that differs.

use common::cloud::PaddedCloud;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use common::config::{Config, LabelSource};
use nets::discriminator::shards::{self, Clouds, Manifest, ShardEntry, ShardError};

use common::seeds::episode_seed;
use sim::agent::{Act, Actor, Flow, run_episode};
use sim::env::{Env, EnvError, Step};
use sim::policy::{Policy, RandomPolicy};

/// Mixed into the collection seed for the random policy's streams (so that they differ from the
/// environment's).
pub const POLICY_SALT: u64 = 0x636f_6c6c_6563_7421;

/// What to collect.
#[derive(Debug, Clone)]
pub struct CollectPlan {
    /// Episodes in all.
    pub episodes: u32,
    /// Steps per episode (sets `env.episode_steps`).
    pub steps: u32,
    /// Collection seed.
    pub seed: u64,
    /// Episodes per shard.
    pub episodes_per_shard: u32,
}

/// Why a collection failed.
#[derive(Debug, thiserror::Error)]
pub enum CollectError {
    /// A shard or the manifest could not be read or written.
    #[error(transparent)]
    Shard(#[from] ShardError),
    /// The simulator could not be built.
    #[error(transparent)]
    Env(#[from] EnvError),
    /// The output directory holds a different collection.
    #[error(
        "{dir} holds a collection with {field} = {theirs}, not {ours}: use another --out, or the same arguments to resume it"
    )]
    Different {
        /// The directory.
        dir: PathBuf,
        /// The manifest field.
        field: String,
        /// Its value there.
        theirs: String,
        /// The value asked for.
        ours: String,
    },
    /// Bad arguments.
    #[error("{0}")]
    Usage(String),
    /// A worker process failed.
    #[error("collect worker {worker}: {message}")]
    Worker {
        /// Worker index.
        worker: usize,
        /// What went wrong.
        message: String,
    },
}

/// The config a collection runs with: `cfg` with `env.episode_steps = steps` and ground-truth
/// labels (the reward is not used; the labels are the simulator's).
pub fn collection_config(cfg: &Config, steps: u32) -> Config {
    let mut c = cfg.clone();
    c.env.episode_steps = steps;
    c.reward.labels = LabelSource::Oracle;
    c.reward.discriminator = None;
    c
}

/// The manifest of a new collection (no shards yet).
pub fn new_manifest(cfg: &Config, plan: &CollectPlan) -> Manifest {
    let cfg = collection_config(cfg, plan.steps);
    Manifest {
        format: shards::FORMAT.into(),
        fingerprint: shards::data_fingerprint(&cfg),
        seed: plan.seed,
        policy: "random".into(),
        episodes: plan.episodes,
        steps: plan.steps,
        points_per_cloud: cfg.cloud.max_points,
        episodes_per_shard: plan.episodes_per_shard,
        config: cfg.to_toml(),
        shards: Vec::new(),
    }
}

/// The collection's actor in the environment loop: the random policy, and every cloud it sees
/// (the first and the one after each legal step) with its ground-truth labels.
struct Collector {
    policy: RandomPolicy,
    clouds: Clouds,
    obs: PaddedCloud,
    labels: Vec<u8>,
    episode: u32,
}

impl Actor for Collector {
    type Error = std::convert::Infallible;
    fn observe_first(&mut self, env: &Env, _seed: u64) -> Result<(), Self::Error> {
        env.observe_labels(&mut self.obs, &mut self.labels);
        self.clouds.push(&self.obs.points, &self.labels, self.obs.num_points, self.episode, 0);
        Ok(())
    }
    fn act(&mut self, env: &mut Env) -> Result<Act, Self::Error> {
        Ok(Act::Took(self.policy.step(env)))
    }
    fn observe(&mut self, env: &Env, t: &Step) -> Result<Flow, Self::Error> {
        if !t.collided {
            env.observe_labels(&mut self.obs, &mut self.labels);
            self.clouds.push(&self.obs.points, &self.labels, self.obs.num_points, self.episode, env.stats().steps);
        }
        Ok(Flow::Continue)
    }
}

/// Collects episodes `[first, first + count)` of the collection `m` into memory.
pub fn collect_episodes(m: &Manifest, first: u32, count: u32) -> Result<Clouds, CollectError> {
    let cfg = Config::from_toml_str(&m.config, Path::new("manifest.json:config"))
        .map_err(|e| CollectError::Usage(format!("the manifest's config: {e}")))?;
    let mut env = Env::from_config(&cfg)?;
    let mut c = Collector {
        policy: RandomPolicy::new(0),
        clouds: Clouds::new(m.points_per_cloud),
        obs: PaddedCloud::new(m.points_per_cloud),
        labels: Vec::new(),
        episode: 0,
    };
    for e in first..first + count {
        c.policy = RandomPolicy::new(episode_seed(m.seed ^ POLICY_SALT, e as u64));
        c.episode = e;
        let Ok(_) = run_episode(&mut env, &mut c, episode_seed(m.seed, e as u64), |_, _| {});
    }
    let clouds = c.clouds;
    Ok(clouds)
}

/// Collects shard `index` of `m` and writes it into `dir`.
pub fn collect_shard(dir: &Path, m: &Manifest, index: u32) -> Result<ShardEntry, CollectError> {
    let (first, count) = m.shard_episodes(index);
    let clouds = collect_episodes(m, first, count)?;
    Ok(shards::write_shard(dir, index, first, count, &clouds)?)
}

/// Opens (or starts) the collection in `dir`: the manifest to continue and the shards to collect.
pub fn prepare(dir: &Path, fresh: Manifest) -> Result<(Manifest, Vec<u32>), CollectError> {
    std::fs::create_dir_all(dir).map_err(common::error::at::<ShardError>(dir))?;
    let mut m = if dir.join(shards::MANIFEST).exists() {
        let old = shards::read_manifest(dir)?;
        let differs = |field: &str, theirs: String, ours: String| {
            (theirs != ours).then(|| CollectError::Different {
                dir: dir.to_path_buf(),
                field: field.into(),
                theirs,
                ours,
            })
        };
        let checks = [
            differs("seed", old.seed.to_string(), fresh.seed.to_string()),
            differs("episodes", old.episodes.to_string(), fresh.episodes.to_string()),
            differs("steps", old.steps.to_string(), fresh.steps.to_string()),
            differs("episodes_per_shard", old.episodes_per_shard.to_string(), fresh.episodes_per_shard.to_string()),
            differs("policy", old.policy.clone(), fresh.policy.clone()),
            shards::fingerprint_difference(&old.fingerprint, &fresh.fingerprint).map(|(field, diff)| {
                CollectError::Different { dir: dir.to_path_buf(), field, theirs: diff, ours: "(see left)".into() }
            }),
        ];
        if let Some(e) = checks.into_iter().flatten().next() {
            return Err(e);
        }
        let mut kept = Vec::new();
        for e in &old.shards {
            match shards::read_shard(dir, &old, e) {
                Ok(_) => kept.push(e.clone()),
                Err(err) => tracing::warn!("collecting shard {} again: {err}", e.index),
            }
        }
        Manifest { shards: kept, ..fresh }
    } else {
        fresh
    };
    // Temporary files of an interrupted write.
    if let Ok(rd) = std::fs::read_dir(dir) {
        for f in rd.flatten() {
            if f.file_name().to_string_lossy().starts_with(".tmp-") {
                let _ = std::fs::remove_file(f.path());
            }
        }
    }
    shards::write_manifest(dir, &m)?;
    let done: std::collections::BTreeSet<u32> = m.shards.iter().map(|s| s.index).collect();
    let todo: Vec<u32> = (0..m.shard_count()).filter(|i| !done.contains(i)).collect();
    m.shards.sort_by_key(|s| s.index);
    Ok((m, todo))
}

/// Records `entry` in `m` and rewrites the manifest.
fn record(dir: &Path, m: &mut Manifest, entry: ShardEntry) -> Result<(), CollectError> {
    m.shards.retain(|s| s.index != entry.index);
    m.shards.push(entry);
    m.shards.sort_by_key(|s| s.index);
    shards::write_manifest(dir, m)?;
    Ok(())
}

/// Runs (or resumes) the collection `fresh` in `dir` over `processes` processes (`exe` is the
/// `actor` binary, for the workers). `done` sees each recorded shard with the manifest so far.
/// `stop_after` (tests) aborts the process, as a crash would, once that many shards were
/// recorded in this session.
pub fn run(
    exe: &Path,
    dir: &Path,
    fresh: Manifest,
    processes: usize,
    stop_after: Option<usize>,
    mut done: impl FnMut(&ShardEntry, &Manifest),
) -> Result<Manifest, CollectError> {
    if fresh.episodes == 0 || fresh.steps == 0 || fresh.episodes_per_shard == 0 {
        return Err(CollectError::Usage("--episodes, --steps and --episodes-per-shard must be at least 1".into()));
    }
    let (mut m, todo) = prepare(dir, fresh)?;
    if !todo.is_empty() {
        tracing::info!(shards = todo.len(), of = m.shard_count(), processes, "collecting");
    }
    let mut recorded = 0usize;
    let mut after = |m: &mut Manifest, e: ShardEntry| -> Result<(), CollectError> {
        record(dir, m, e.clone())?;
        done(&e, m);
        recorded += 1;
        if stop_after.is_some_and(|s| recorded >= s) {
            tracing::warn!("--stop-after-shards {recorded}: aborting as a crash would");
            std::process::abort();
        }
        Ok(())
    };
    let p = processes.max(1).min(todo.len().max(1));
    if p <= 1 {
        for &i in &todo {
            let e = collect_shard(dir, &m, i)?;
            after(&mut m, e)?;
        }
        return Ok(m);
    }
    let mut children = Vec::new();
    for w in 0..p {
        let mine: Vec<String> = todo.iter().skip(w).step_by(p).map(|i| i.to_string()).collect();
        let child = Command::new(exe)
            .arg("collect-worker")
            .arg("--out")
            .arg(dir)
            .arg("--shards")
            .arg(mine.join(","))
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .map_err(|e| CollectError::Worker { worker: w, message: format!("cannot start {}: {e}", exe.display()) })?;
        children.push(child);
    }
    crate::workers::stream_json_lines(
        children,
        |_, e: ShardEntry| after(&mut m, e),
        |worker, message| CollectError::Worker { worker, message },
    )?;
    if !m.complete() {
        return Err(CollectError::Worker {
            worker: 0,
            message: format!("{} of {} shards recorded", m.shards.len(), m.shard_count()),
        });
    }
    Ok(m)
}

/// The worker of `actor collect --processes P`: collects `shard_list` of the collection in `dir`
/// (its manifest says what), printing each shard's manifest entry as one JSON line.
pub fn worker(dir: &Path, shard_list: &[u32], out: &mut impl Write) -> Result<(), CollectError> {
    let m = shards::read_manifest(dir)?;
    for &i in shard_list {
        if i >= m.shard_count() {
            return Err(CollectError::Usage(format!("shard {i} is outside the collection's {}", m.shard_count())));
        }
        let e = collect_shard(dir, &m, i)?;
        writeln!(out, "{}", serde_json::to_string(&e).expect("entry serializes"))
            .and_then(|_| out.flush())
            .map_err(common::error::at::<ShardError>(Path::new("<stdout>")))?;
    }
    Ok(())
}
