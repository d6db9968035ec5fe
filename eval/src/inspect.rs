//! `actor inspect-discriminator`: where a trained discriminator errs.
//!
//! Random-policy episodes (seeded as `actor collect` seeds them) run in the scenario, sensor and
//! cloud settings the discriminator was trained with (its checkpoint's `config.toml`); after every
//! step the whole cloud is labelled by the discriminator, exactly as the learned reward labels it,
//! and compared with the ground truth. Reported: wrong points per cloud (false targets: background
//! called target; missed targets: target called background), and for the wrong points their
//! distance to the nearest target surface — errors hugging a target's silhouette, its base or the
//! floor around it are a different failure from false targets far from any. `--save-ply DIR`
//! writes each episode's final cloud, coloured: true targets red, background grey, false targets
//! yellow, missed targets blue.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use common::cloud::LABEL_TARGET;
use parry3d::math::Vec3;
use serde::Serialize;

use actor::collect::POLICY_SALT;
use actor::labeler::DiscriminatorLabeler;
use common::seeds::episode_seed;
use sim::agent::{Act, Actor, Flow, run_episode};
use sim::env::{Env, Step};
use sim::policy::{Policy, RandomPolicy};
use sim::simulate::{self, OutputError};

/// Upper edges (cells) of the distance bins of the wrong points; the last bin is open.
pub const DISTANCE_BINS: [f32; 6] = [0.1, 0.25, 0.5, 1.0, 2.0, 4.0];

/// What an inspection found.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Inspection {
    /// The checkpoint inspected.
    pub checkpoint: PathBuf,
    /// Episodes run.
    pub episodes: u64,
    /// Their seed.
    pub seed: u64,
    /// Clouds labelled (every step's whole cloud).
    pub clouds: u64,
    /// Points labelled over all clouds.
    pub points: u64,
    /// Fraction labelled right.
    pub accuracy: f64,
    /// Mean background points called target per cloud.
    pub false_targets_per_cloud: f64,
    /// Mean target points called background per cloud.
    pub missed_targets_per_cloud: f64,
    /// Wrong points by distance to the nearest target surface: `DISTANCE_BINS` upper edges, then
    /// the open bin (counts over all clouds).
    pub wrong_by_distance: Vec<u64>,
    /// Median distance of a wrong point to the nearest target surface (cells).
    pub median_wrong_distance: f64,
    /// Per episode: the final cloud's wrong points.
    pub final_wrong: Vec<u64>,
    /// PLY files written.
    pub ply: Vec<PathBuf>,
}

/// The distance (cells) from `p` (world) to the nearest target surface of `env`'s scene
/// (infinite when it has no target).
pub fn target_distance(env: &Env, p: [f32; 3]) -> f32 {
    let scene = env.scene();
    scene
        .compound
        .shapes()
        .iter()
        .zip(&scene.part_labels)
        .filter(|(_, l)| **l == LABEL_TARGET)
        .map(|((pose, shape), _)| shape.distance_to_point(pose, Vec3::from_array(p), false).abs())
        .fold(f32::INFINITY, f32::min)
}

/// The final cloud of `env` as ASCII PLY coloured by agreement of `pred` with the truth.
pub fn error_ply(env: &Env, pred: &[u8]) -> String {
    let cloud = env.cloud();
    let mut s = String::new();
    let _ = write!(
        s,
        "ply\nformat ascii 1.0\ncomment pointseek discriminator errors, seed {}, world frame, cells: red target, grey background, yellow false target, blue missed target\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nproperty uchar label\nproperty uchar predicted\nend_header\n",
        env.seed(),
        cloud.len()
    );
    for ((p, &l), &q) in cloud.points().iter().zip(cloud.labels()).zip(pred) {
        let (r, g, b) = match (l == LABEL_TARGET, q == LABEL_TARGET) {
            (true, true) => (230, 40, 40),
            (false, false) => (160, 160, 160),
            (false, true) => (250, 210, 0),
            (true, false) => (30, 90, 250),
        };
        let _ = writeln!(s, "{} {} {} {r} {g} {b} {l} {q}", p[0], p[1], p[2]);
    }
    s
}

/// The inspection's actor in the environment loop: the random policy, and the discriminator's
/// labels of every cloud it sees (the first and the one after each step) against the truth.
struct Inspector<'a> {
    disc: &'a DiscriminatorLabeler,
    policy: RandomPolicy,
    clouds: u64,
    points: u64,
    false_t: u64,
    missed: u64,
    bins: Vec<u64>,
    distances: Vec<f32>,
    /// Wrong points of the newest cloud.
    wrong: u64,
    /// The discriminator's labels of the newest cloud.
    last: Vec<u8>,
}

impl Inspector<'_> {
    /// Labels `env`'s cloud and counts what the discriminator got wrong.
    fn label(&mut self, env: &Env) -> Result<(), InspectError> {
        let pred = self.disc.labels(env.cloud(), &env.frame())?;
        let mut wrong = 0u64;
        for ((p, &l), &q) in env.cloud().points().iter().zip(env.cloud().labels()).zip(&pred) {
            if l == q {
                continue;
            }
            wrong += 1;
            if q == LABEL_TARGET {
                self.false_t += 1
            } else {
                self.missed += 1
            }
            let d = target_distance(env, *p);
            self.bins[DISTANCE_BINS.iter().position(|&edge| d <= edge).unwrap_or(DISTANCE_BINS.len())] += 1;
            self.distances.push(d);
        }
        self.clouds += 1;
        self.points += pred.len() as u64;
        self.wrong = wrong;
        self.last = pred;
        Ok(())
    }
}

impl Actor for Inspector<'_> {
    type Error = InspectError;
    fn observe_first(&mut self, env: &Env, _seed: u64) -> Result<(), InspectError> {
        self.label(env)
    }
    fn act(&mut self, env: &mut Env) -> Result<Act, InspectError> {
        Ok(Act::Took(self.policy.step(env)))
    }
    fn observe(&mut self, env: &Env, _t: &Step) -> Result<Flow, InspectError> {
        self.label(env)?;
        Ok(Flow::Continue)
    }
}

/// Runs the inspection: `episodes` random episodes seeded by `seed` in `env` (built from the
/// discriminator's config, oracle rewards), labelled by `disc`; PLY files into `save_ply`.
/// `progress` sees each finished episode.
pub fn inspect(
    env: &mut Env,
    disc: &DiscriminatorLabeler,
    episodes: u64,
    seed: u64,
    save_ply: Option<&Path>,
    mut progress: impl FnMut(u64),
) -> Result<Inspection, InspectError> {
    let mut i = Inspector {
        disc,
        policy: RandomPolicy::new(0),
        clouds: 0,
        points: 0,
        false_t: 0,
        missed: 0,
        bins: vec![0u64; DISTANCE_BINS.len() + 1],
        distances: Vec::new(),
        wrong: 0,
        last: Vec::new(),
    };
    let (mut final_wrong, mut ply) = (Vec::new(), Vec::new());
    for e in 0..episodes {
        i.policy = RandomPolicy::new(episode_seed(seed ^ POLICY_SALT, e));
        run_episode(env, &mut i, episode_seed(seed, e), |_, _| {})?;
        final_wrong.push(i.wrong);
        let last = &i.last;
        if let Some(dir) = save_ply {
            std::fs::create_dir_all(dir).map_err(common::error::at::<OutputError>(dir))?;
            let path = dir.join(format!("episode-{e:04}-errors.ply"));
            simulate::write_atomic(&path, error_ply(env, last).as_bytes())?;
            ply.push(path);
        }
        progress(e + 1);
    }
    let Inspector { clouds, points, false_t, missed, bins, mut distances, .. } = i;
    distances.sort_by(f32::total_cmp);
    let median = distances.get(distances.len() / 2).map(|&d| d as f64).unwrap_or(f64::NAN);
    let per = |x: u64| if clouds == 0 { 0.0 } else { x as f64 / clouds as f64 };
    Ok(Inspection {
        checkpoint: disc.model().checkpoint.clone(),
        episodes,
        seed,
        clouds,
        points,
        accuracy: if points == 0 { 1.0 } else { 1.0 - (false_t + missed) as f64 / points as f64 },
        false_targets_per_cloud: per(false_t),
        missed_targets_per_cloud: per(missed),
        wrong_by_distance: bins,
        median_wrong_distance: median,
        final_wrong,
        ply,
    })
}

/// The inspection as text.
pub fn table(r: &Inspection) -> String {
    let mut s = format!(
        "discriminator {}: {} episodes (seed {}), {} clouds, {} points\naccuracy {:.4} %, per cloud {:.2} false targets + {:.2} missed targets = {:.2} wrong points\n",
        r.checkpoint.display(),
        r.episodes,
        r.seed,
        r.clouds,
        r.points,
        100.0 * r.accuracy,
        r.false_targets_per_cloud,
        r.missed_targets_per_cloud,
        r.false_targets_per_cloud + r.missed_targets_per_cloud
    );
    let total: u64 = r.wrong_by_distance.iter().sum();
    s.push_str(&format!(
        "wrong points by distance to the nearest target surface (cells), median {:.2}:\n",
        r.median_wrong_distance
    ));
    let mut lo = 0.0;
    for (k, &c) in r.wrong_by_distance.iter().enumerate() {
        let label = match DISTANCE_BINS.get(k) {
            Some(&hi) => format!("({lo:.2}, {hi:.2}]"),
            None => format!("> {lo:.2}"),
        };
        s.push_str(&format!("  {label:<14} {c:>8}  {:>5.1} %\n", 100.0 * c as f64 / total.max(1) as f64));
        lo = DISTANCE_BINS.get(k).copied().unwrap_or(lo);
    }
    for p in &r.ply {
        s.push_str(&format!("wrote {}\n", p.display()));
    }
    s
}

/// Why an inspection failed.
#[derive(Debug, thiserror::Error)]
pub enum InspectError {
    /// The discriminator failed.
    #[error(transparent)]
    Model(#[from] nets::discriminator::model::ModelError),
    /// An output could not be written.
    #[error(transparent)]
    Output(#[from] OutputError),
}
