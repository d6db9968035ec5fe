//! Config of the simulator: scenario, sensor, point cloud, reward, episodes (paper §3; ARCHITECTURE.md, step 1).

use serde::{Deserialize, Serialize};

use super::Checker;

/// Which scene the agent searches.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ScenarioConfig {
    /// A built-in scenario (`three-rooms`: the paper's 14×14 scene with three pyramids;
    /// `one-room`: the earlier paper's 12×12 room with two cylinders) or a path to a scenario TOML file.
    pub name: String,
}

impl ScenarioConfig {
    pub(super) fn new(_paper: bool) -> Self {
        ScenarioConfig { name: "three-rooms".into() }
    }
    pub(super) fn check(&self, c: &mut Checker) {
        c.check(!self.name.trim().is_empty(), "scenario.name", "must name a built-in scenario or a file");
    }
}

impl Default for ScenarioConfig {
    fn default() -> Self {
        Self::new(false)
    }
}

/// The Kinect-like depth camera, ray cast against the scene.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SensorConfig {
    /// Rays per row (paper: 640; cpu: 32).
    ///
    /// The cpu preset's 32×24 rays (80° × 64°) cost ~0.1 ms per scan, so simulation is never the
    /// bottleneck of a CPU training run; at 5 cells neighbouring rays are 0.22 cells apart, finer
    /// than the cpu preset's 0.4-cell target voxels, so every visible target voxel in range still
    /// gets a ray and the reward keeps its meaning.
    pub width: u32,
    /// Rows of rays (paper: 380; cpu: 24).
    pub height: u32,
    /// Horizontal field of view in degrees (the authors' code: 80).
    pub fov_h_deg: f32,
    /// Vertical field of view in degrees; when absent it follows from the aspect ratio
    /// (`2·atan(tan(fov_h/2)·height/width)`).
    pub fov_v_deg: Option<f32>,
    /// Closest return, in cells (paper: 0.2).
    pub range_min: f32,
    /// Farthest return, in cells (paper: 5).
    pub range_max: f32,
    /// Sensor elevation above the floor, in cells (paper: 1).
    pub mount_height: f32,
}

impl SensorConfig {
    pub(super) fn new(paper: bool) -> Self {
        let (width, height) = if paper { (640, 380) } else { (32, 24) };
        SensorConfig {
            width,
            height,
            fov_h_deg: 80.0,
            fov_v_deg: None,
            range_min: 0.2,
            range_max: 5.0,
            mount_height: 1.0,
        }
    }
    /// The vertical field of view in degrees, given or derived from the aspect ratio.
    pub fn fov_v(&self) -> f32 {
        self.fov_v_deg.unwrap_or_else(|| {
            let half = (self.fov_h_deg.to_radians() / 2.0).tan() * self.height as f32 / self.width as f32;
            2.0 * half.atan().to_degrees()
        })
    }
    pub(super) fn check(&self, c: &mut Checker) {
        c.at_least("sensor.width", self.width as u64, 1);
        c.at_least("sensor.height", self.height as u64, 1);
        c.check(
            self.fov_h_deg > 0.0 && self.fov_h_deg < 180.0,
            "sensor.fov_h_deg",
            format!("must be in (0, 180), got {}", self.fov_h_deg),
        );
        if let Some(v) = self.fov_v_deg {
            c.check(v > 0.0 && v < 180.0, "sensor.fov_v_deg", format!("must be in (0, 180), got {v}"));
        }
        c.non_negative("sensor.range_min", self.range_min as f64);
        c.check(
            (self.width as u64) * (self.height as u64) <= 16_000_000,
            "sensor.width",
            format!("width × height must be at most 16 M rays, got {}", self.width as u64 * self.height as u64),
        );
        c.check(
            self.range_max.is_finite() && self.range_max > self.range_min,
            "sensor.range_max",
            format!("must be > sensor.range_min = {}, got {}", self.range_min, self.range_max),
        );
        c.positive("sensor.mount_height", self.mount_height as f64);
    }
}

impl Default for SensorConfig {
    fn default() -> Self {
        Self::new(false)
    }
}

/// What to do when the voxel-filtered cloud holds more points than the network takes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum OverflowPolicy {
    /// End the episode (what the authors' code did): the step whose cloud exceeds the cap is
    /// terminal (`done`), its observation holds the nearest `max_points`; counted as an overflow.
    EndEpisode,
    /// Keep the `max_points` points nearest to the agent; the overflow is counted.
    KeepNearest,
    /// Keep a uniform random subset of `max_points` points (seeded); the overflow is counted.
    Subsample,
}

/// The order of the real points in the network's input.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PointOrder {
    /// By increasing distance from the sensor (ties by insertion): slot `i` of the input is the
    /// `i`-th nearest point, so the RL tail, which flattens per-point features (paper §4), sees
    /// the agent's surroundings in the same slots from one step to the next.
    NearestFirst,
    /// In the order the voxel filter first saw the points: a slot's meaning changes with the
    /// trajectory. Measured with the cpu preset: the Q-values of blocked and free moves stayed
    /// equal after 8 900 updates, and the greedy policy collapsed into turning in place.
    Insertion,
}

/// Point-cloud accumulation and the network's input.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CloudConfig {
    /// Voxel leaf size for background points, in cells (paper: 0.24, the filter's one size in the
    /// text; the authors' code used 0.86).
    ///
    /// Measured in this simulator (three rooms, floor returns, 640×380 rays, 1620-point cap):
    /// with 0.24 the cloud passes the cap within 16–86 steps even for a random policy (so with
    /// `overflow = "end-episode"` episodes end early), and a random policy's return (~570)
    /// already exceeds the paper's largest return (515, hence V_max = 530). With 0.86
    /// (`--set cloud.voxel_background=0.86`) episodes run their 100 steps under the cap; a random
    /// policy returns ~340 and the greedy oracle ~650. Neither reproduces the paper's return scale
    /// exactly, so V_max should be re-derived from the returns of the setting used.
    ///
    /// cpu: 1.5. Background points only pay for exploration (weight 0.25 in eq. 1). At 1 cell a
    /// greedy episode's cloud passed the 256-point cap on ~64 of its 100 steps (so the network saw
    /// only the nearest 256 points); at 1.5 the whole cloud fits on ≥ 97 % of steps for the greedy
    /// oracle and on every step for a random policy, at the same network cost. Measured with
    /// `actor simulate --episodes 20 --seed 0 --json` (greedy / random): 1.0: return 197.0 / 91.4,
    /// final points 341 / 178, overflow steps 63.9 / 2.8 per episode; 1.25: 170.3 / 82.3, 256 / 139,
    /// 31.9 / 0; 1.5: 158.6 / 77.6, 209 / 116, 2.75 / 0; 2.0 with 0.5-cell targets: 82.1 / 48.3,
    /// 97 / 62, 0 / 0. The greedy/random ratio stays ~2; returns shrink by ~18 %, well inside
    /// `network.v_max` = 100 (a γ = 0.9 return).
    pub voxel_background: f32,
    /// Voxel leaf size for target points, in cells (paper: 0.24).
    ///
    /// cpu: 0.4, which puts ~220 voxels on the three pyramids' side faces: enough that
    /// scanning a pyramid from each side is rewarded separately.
    pub voxel_target: f32,
    /// Points given to the network, zero-padded up to exactly this many (paper: 1620; cpu: 256;
    /// must equal `network.stage_points[0]`). cpu: with 1.5-cell background voxels a greedy episode
    /// ends with ~210 points and a random one with ~120, so the whole cloud fits on ≥ 97 % of
    /// steps; past the cap the network sees the 256 points nearest to the agent
    /// (`overflow = "keep-nearest"`); the reward always counts the whole cloud. 256 rather
    /// than 512 halves the network's cost, which is what bounds training speed on 2 cores.
    pub max_points: usize,
    /// What happens past `max_points`.
    pub overflow: OverflowPolicy,
    /// The order of the real points in the network's input (both presets: nearest-first; the
    /// paper does not say).
    pub order: PointOrder,
}

impl CloudConfig {
    pub(super) fn new(paper: bool) -> Self {
        if paper {
            CloudConfig {
                voxel_background: 0.24,
                voxel_target: 0.24,
                max_points: 1620,
                overflow: OverflowPolicy::EndEpisode,
                order: PointOrder::NearestFirst,
            }
        } else {
            CloudConfig {
                voxel_background: 1.5,
                voxel_target: 0.4,
                max_points: 256,
                overflow: OverflowPolicy::KeepNearest,
                order: PointOrder::NearestFirst,
            }
        }
    }
    pub(super) fn check(&self, c: &mut Checker) {
        c.positive("cloud.voxel_background", self.voxel_background as f64);
        c.positive("cloud.voxel_target", self.voxel_target as f64);
        c.at_least("cloud.max_points", self.max_points as u64, 1);
        c.check(
            self.voxel_background.max(self.voxel_target) <= 1e4 && self.voxel_background.min(self.voxel_target) >= 1e-3,
            "cloud.voxel_background",
            "voxel leaf sizes must lie in [0.001, 10000] cells (voxel keys hold ±2^20 voxels per axis)",
        );
    }
}

impl Default for CloudConfig {
    fn default() -> Self {
        Self::new(false)
    }
}

/// Who labels points as target or background when the reward is computed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LabelSource {
    /// Ground-truth labels from the simulator.
    Oracle,
    /// The trained discriminator network (EncDec-CSS+Segm).
    Discriminator,
}

/// The reward of eq. (1): `max(0, wT·ΔT̂ + wB·ΔB̂)`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RewardConfig {
    /// Weight of each newly found target point (paper: 1.25).
    pub target_weight: f32,
    /// Weight of each newly found background point (paper: 0.25).
    pub background_weight: f32,
    /// Clamp negative rewards to zero, as eq. (1) does.
    pub clamp_negative: bool,
    /// Who labels points.
    pub labels: LabelSource,
    /// The trained discriminator, used when `labels = "discriminator"`: a `learner
    /// train-discriminator` run directory (its best checkpoint) or one checkpoint directory. It
    /// must have been trained on clouds of this config's `scenario`, `sensor` and `cloud` fields
    /// (checked when an actor or evaluation starts). A relative path is taken from the working
    /// directory of the process that loads it.
    pub discriminator: Option<String>,
}

impl RewardConfig {
    pub(super) fn new(_paper: bool) -> Self {
        RewardConfig {
            target_weight: 1.25,
            background_weight: 0.25,
            clamp_negative: true,
            labels: LabelSource::Oracle,
            discriminator: None,
        }
    }
    pub(super) fn check(&self, c: &mut Checker) {
        c.non_negative("reward.target_weight", self.target_weight as f64);
        c.non_negative("reward.background_weight", self.background_weight as f64);
        c.check(
            self.labels != LabelSource::Discriminator || self.discriminator.is_some(),
            "reward.discriminator",
            "must name a weights file when reward.labels = \"discriminator\"",
        );
    }
}

impl Default for RewardConfig {
    fn default() -> Self {
        Self::new(false)
    }
}

/// Episodes and transitions.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EnvConfig {
    /// Steps per episode (paper: 100).
    pub episode_steps: u32,
    /// Collision-free exploration: store the colliding transition as terminal and continue the
    /// trajectory with another action (paper §4). When false, a collision ends the episode.
    pub collision_free: bool,
    /// Reward of a colliding (illegal, terminal) transition. The sensor does not move, so eq. (1)
    /// gives 0 (the default): a collision is bad only because it ends the return.
    pub collision_reward: f32,
}

impl EnvConfig {
    pub(super) fn new(_paper: bool) -> Self {
        EnvConfig { episode_steps: 100, collision_free: true, collision_reward: 0.0 }
    }
    pub(super) fn check(&self, c: &mut Checker) {
        c.at_least("env.episode_steps", self.episode_steps as u64, 1);
        c.check(
            self.collision_reward.is_finite(),
            "env.collision_reward",
            format!("must be finite, got {}", self.collision_reward),
        );
    }
}

impl Default for EnvConfig {
    fn default() -> Self {
        Self::new(false)
    }
}
