//! Running episodes with a baseline policy, their summary, and the PLY / PNG outputs (the PNG
//! top view with the `draw` feature: `save_png`, `render_rgb`).

use common::error::IoAt;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use common::cloud::LABEL_TARGET;
use serde::Serialize;

use crate::env::{EndReason, Env, Step};
use crate::policy::Policy;
use common::seeds::episode_seed;

/// The outcome of one episode.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EpisodeResult {
    /// Episode index.
    pub episode: u64,
    /// The episode's seed.
    pub seed: u64,
    /// Return (sum of rewards, as the config's labeler counts them).
    pub episode_return: f64,
    /// The return under ground-truth labels (equals `episode_return` with oracle labels).
    pub oracle_return: f64,
    /// Legal steps taken.
    pub steps: u32,
    /// Illegal actions attempted.
    pub collisions: u32,
    /// Target points in the final cloud.
    pub final_target_points: usize,
    /// All points in the final cloud.
    pub final_points: usize,
    /// Fraction of the targets' surface voxels seen.
    pub final_coverage: f64,
    /// Steps after which the cloud was over the cap.
    pub overflow_steps: u32,
    /// Largest cloud seen.
    pub max_cloud_points: usize,
    /// Steps taken from a state (pose and cloud) already visited in the episode.
    pub revisit_steps: u32,
    /// Why it ended: time-limit, collision or overflow.
    pub end: String,
}

/// SimulationSummary over episodes (what `actor simulate --json` prints).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SimulationSummary {
    /// Scenario name.
    pub scenario: String,
    /// Policy name.
    pub policy: String,
    /// Episodes run.
    pub episodes: usize,
    /// Run seed.
    pub seed: u64,
    /// Mean return.
    pub mean_return: f64,
    /// Sample standard deviation of the return.
    pub std_return: f64,
    /// Mean target points in the final cloud.
    pub mean_final_target_points: f64,
    /// Mean final point count.
    pub mean_final_points: f64,
    /// Mean fraction of the targets' surface voxels seen at the end.
    pub mean_final_coverage: f64,
    /// Mean collisions attempted per episode.
    pub mean_collisions: f64,
    /// Mean overflow steps per episode.
    pub mean_overflow_steps: f64,
    /// Fraction of all steps after which the cloud was over `cloud.max_points`.
    pub overflow_step_share: f64,
    /// Mean ground-truth target points per final cloud (same as `mean_final_target_points`) over
    /// mean final points: the target share of the cloud.
    pub target_share: f64,
    /// Mean return under ground-truth labels.
    pub mean_oracle_return: f64,
    /// Largest cloud of any episode.
    pub max_cloud_points: usize,
    /// Fraction of steps taken from a state already visited in the episode.
    pub revisit_share: f64,
    /// Environment steps per second of wall time (for greedy, each step includes its six lookaheads).
    pub steps_per_second: f64,
    /// Per-episode results.
    pub per_episode: Vec<EpisodeResult>,
}

/// Why writing an output failed.
#[derive(Debug, thiserror::Error)]
pub enum OutputError {
    /// An I/O error, with its file.
    #[error(transparent)]
    Io(#[from] common::error::PathIo),
    /// The plotting library failed.
    #[error("cannot draw {path}: {message}")]
    Draw {
        /// The file.
        path: PathBuf,
        /// Its message.
        message: String,
    },
}

/// Runs one episode of `policy` from `seed`.
pub fn run_episode(env: &mut Env, policy: &mut dyn Policy, episode: u64, seed: u64) -> EpisodeResult {
    run_episode_with(env, policy, episode, seed, |_, _| {})
}

/// Runs one episode of `policy` from `seed`, calling `on_step` with the environment after each
/// step and that step's transition (through the environment loop, [`crate::agent::run_episode`]),
/// and summarises it.
pub fn run_episode_with(
    env: &mut Env,
    policy: &mut dyn Policy,
    episode: u64,
    seed: u64,
    on_step: impl FnMut(&Env, &Step),
) -> EpisodeResult {
    let Ok(_) = crate::agent::run_episode(env, policy, seed, on_step);
    result(env, episode, seed)
}

/// What the episode `env` just played (from `seed`, number `episode`) came to.
pub fn result(env: &Env, episode: u64, seed: u64) -> EpisodeResult {
    let s = env.stats();
    EpisodeResult {
        episode,
        seed,
        episode_return: s.episode_return,
        oracle_return: s.oracle_return,
        steps: s.steps,
        collisions: s.collisions,
        final_target_points: env.target_points(),
        final_points: env.cloud().len(),
        final_coverage: env.coverage(),
        overflow_steps: s.overflow_steps,
        max_cloud_points: s.max_cloud_points,
        revisit_steps: s.revisit_steps,
        end: match s.end {
            EndReason::Running => "running",
            EndReason::TimeLimit => "time-limit",
            EndReason::Collision => "collision",
            EndReason::Overflow => "overflow",
        }
        .into(),
    }
}

/// Summarises episode results; `seconds` is the wall time they took.
pub fn summarise(
    scenario: &str,
    policy: &str,
    seed: u64,
    results: Vec<EpisodeResult>,
    seconds: f64,
) -> SimulationSummary {
    let n = results.len().max(1) as f64;
    let mean = |f: &dyn Fn(&EpisodeResult) -> f64| results.iter().map(f).sum::<f64>() / n;
    let mean_return = mean(&|r| r.episode_return);
    let var = if results.len() > 1 {
        results.iter().map(|r| (r.episode_return - mean_return).powi(2)).sum::<f64>() / (results.len() - 1) as f64
    } else {
        0.0
    };
    let steps: u64 = results.iter().map(|r| r.steps as u64).sum();
    SimulationSummary {
        scenario: scenario.to_string(),
        policy: policy.to_string(),
        episodes: results.len(),
        seed,
        mean_return,
        std_return: var.sqrt(),
        mean_final_target_points: mean(&|r| r.final_target_points as f64),
        mean_final_points: mean(&|r| r.final_points as f64),
        mean_final_coverage: mean(&|r| r.final_coverage),
        mean_collisions: mean(&|r| r.collisions as f64),
        mean_overflow_steps: mean(&|r| r.overflow_steps as f64),
        overflow_step_share: results.iter().map(|r| r.overflow_steps as f64).sum::<f64>() / (steps.max(1) as f64),
        target_share: mean(&|r| r.final_target_points as f64) / mean(&|r| r.final_points as f64).max(1.0),
        mean_oracle_return: mean(&|r| r.oracle_return),
        max_cloud_points: results.iter().map(|r| r.max_cloud_points).max().unwrap_or(0),
        revisit_share: results.iter().map(|r| r.revisit_steps as f64).sum::<f64>() / (steps.max(1) as f64),
        steps_per_second: if seconds > 0.0 { steps as f64 / seconds } else { 0.0 },
        per_episode: results,
    }
}

/// Runs `episodes` episodes; `after` is called with each finished environment and its result.
pub fn run(
    env: &mut Env,
    policy: &mut dyn Policy,
    episodes: u64,
    seed: u64,
    mut after: impl FnMut(&Env, &EpisodeResult) -> Result<(), OutputError>,
) -> Result<SimulationSummary, OutputError> {
    let t0 = Instant::now();
    let mut results = Vec::with_capacity(episodes as usize);
    for i in 0..episodes {
        let r = run_episode(env, policy, i, episode_seed(seed, i));
        after(env, &r)?;
        results.push(r);
    }
    let secs = t0.elapsed().as_secs_f64();
    let scenario = env.scene().statics.scenario.name.clone();
    Ok(summarise(&scenario, policy.name(), seed, results, secs))
}

/// Writes `bytes` to `path` atomically (a temporary file in the same folder, then a rename).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), OutputError> {
    common::run::write_atomic(path, bytes).map_err(common::error::at(path))
}

/// The final cloud as ASCII PLY (world frame), targets red and background grey.
pub fn ply(env: &Env) -> String {
    let cloud = env.cloud();
    let mut s = String::new();
    let _ = write!(
        s,
        "ply\nformat ascii 1.0\ncomment pointseek final cloud, scenario {}, seed {}, world frame, cells\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nproperty uchar label\nend_header\n",
        env.scene().statics.scenario.name,
        env.seed(),
        cloud.len()
    );
    for (p, &l) in cloud.points().iter().zip(cloud.labels()) {
        let (r, g, b) = if l == LABEL_TARGET { (230, 40, 40) } else { (160, 160, 160) };
        let _ = writeln!(s, "{} {} {} {r} {g} {b} {l}", p[0], p[1], p[2]);
    }
    s
}

/// Writes the final cloud of `env` as `DIR/episode-NNNN.ply`.
pub fn save_ply(env: &Env, dir: &Path, episode: u64) -> Result<PathBuf, OutputError> {
    std::fs::create_dir_all(dir).at(dir)?;
    let path = dir.join(format!("episode-{episode:04}.ply"));
    write_atomic(&path, ply(env).as_bytes())?;
    Ok(path)
}

#[cfg(feature = "draw")]
pub use crate::top_view::{render_rgb, save_png};
