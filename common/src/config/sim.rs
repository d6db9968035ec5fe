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
    /// Voxel leaf size, in cells, for every point (paper §3.1: one filter, 0.24 cells).
    ///
    /// One leaf and no label in the voxel key (`common::cloud::VoxelCloud`), so the observation
    /// is label-blind: two scenes that differ only in which objects are targets give the same
    /// network inputs. (Until the protocol issue the cpu preset filtered background at 1.5 cells
    /// and targets at 0.4, which made targets ~4× denser per axis and so visible to the network by
    /// density alone.)
    ///
    /// paper: **0.45**, not the paper's 0.24. The paper's 0.24-cell filter, its 1 620-point cap
    /// ("an upper bound") and Table 1's network (whose size follows from 1 620 points) cannot all
    /// hold in this simulator: at 0.24 cells and 640 × 380 rays the cloud passes 1 620 points
    /// within 16–86 steps, so `overflow = "end-episode"` cuts episodes short, and a random policy's
    /// return (~570) is above V_max = 530. The leaf gives way, so that the cap stays an upper
    /// bound for whole 100-step episodes and Table 1's network and V_max stay the paper's.
    /// Measured with `actor simulate --preset paper --episodes 5 --seed 0 --json --set
    /// cloud.voxel=L --set cloud.overflow=keep-nearest` (random / greedy oracle; mean final
    /// points, largest cloud, final target points, share of steps over 1 620, mean and largest
    /// return):
    ///
    /// | leaf | points | largest | targets | over the cap | return | largest return |
    /// |---|---|---|---|---|---|---|
    /// | 0.4 | 900 / 1369 | 1024 / **1623** | 77.8 / 132.2 | 0 / 0.028 | 273.1 / 444.6 | 316.8 / 530.2 |
    /// | **0.45** | 752 / 1221 | 850 / 1354 | 91.0 / 149.2 | 0 / 0 | 251.3 / 427.0 | 289.5 / 489.5 |
    /// | 0.5 | 694 / – | 789 / – | 51.6 / – | 0 / – | 203.3 / – | 237.2 / – |
    ///
    /// At 0.45 no step of either policy passes the cap and the largest return (489.5, the oracle)
    /// stays below V_max = 530, as the paper's largest (515) did.
    ///
    /// cpu: 0.75, with `max_points` = 512: the smallest cap at which the whole cloud fits on every
    /// step of both a random and a greedy-oracle episode, and the greedy oracle's final cloud
    /// holds ≥ 40 target points. Measured with `actor simulate --episodes 20 --seed 0 --json`
    /// (`--set cloud.voxel=L --set cloud.max_points=C`), random / greedy oracle, mean final points,
    /// largest cloud, final target points, share of steps over the cap:
    ///
    /// | leaf | cap | points | largest | targets | over the cap | return |
    /// |---|---|---|---|---|---|---|
    /// | 0.6 | 768 | 369 / 667 | 545 / 782 | 36.0 / 74.2 | 0 / 0.085 | 115.0 / 227.7 |
    /// | 0.7 | 512 | 252 / 492 | 380 / 569 | 25.8 / 58.4 | 0 / 0.294 | 79.5 / 172.4 |
    /// | 0.7 | 768 | 252 / 492 | 380 / 569 | 25.8 / 58.4 | 0 / 0 | 79.5 / 172.4 |
    /// | **0.75** | **512** | 229 / 408 | 337 / 481 | 23.7 / **49.5** | **0 / 0** | 72.4 / 142.9 |
    /// | 0.75 | 384 | 229 / 408 | 337 / 481 | 23.7 / 49.5 | 0 / 0.350 | 72.4 / 142.9 |
    /// | 0.8 | 384 | 204 / 339 | 295 / 422 | 18.6 / 35.1 | 0 / 0.195 | 61.6 / 111.7 |
    /// | 1.0 | 384 | 135 / 254 | 207 / 303 | 10.4 / 20.4 | 0 / 0 | 39.2 / 79.0 |
    ///
    /// Targets are ~12 % of the greedy oracle's final cloud (49.5 of 408), as they are of the
    /// scene's visible surface; the greedy oracle doubles the random return, as before.
    pub voxel: f32,
    /// Points given to the network, zero-padded up to exactly this many (paper: 1620, kept; must equal
    /// `network.stage_points[0]`). Past the cap the `overflow` policy decides; the reward always
    /// counts the whole cloud.
    ///
    /// cpu: 512 (see `voxel`: no step of a random or greedy-oracle episode passes it at 0.75
    /// cells; the largest cloud seen in 20 oracle episodes held 481 points).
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
                voxel: 0.45,
                max_points: 1620,
                overflow: OverflowPolicy::EndEpisode,
                order: PointOrder::NearestFirst,
            }
        } else {
            CloudConfig {
                voxel: 0.75,
                max_points: 512,
                overflow: OverflowPolicy::KeepNearest,
                order: PointOrder::NearestFirst,
            }
        }
    }
    pub(super) fn check(&self, c: &mut Checker) {
        c.positive("cloud.voxel", self.voxel as f64);
        c.at_least("cloud.max_points", self.max_points as u64, 1);
        c.check(
            (1e-3..=1e4).contains(&self.voxel),
            "cloud.voxel",
            "the voxel leaf size must lie in [0.001, 10000] cells (voxel keys hold ±2^20 voxels per axis)",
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
    /// Who labels points (paper: the discriminator, §4.5; cpu: the discriminator too). Evaluation
    /// scores every policy by ground-truth labels whatever this says.
    pub labels: LabelSource,
    /// The trained discriminator, used when `labels = "discriminator"`: a `learner
    /// train-discriminator` run directory (its best checkpoint) or one checkpoint directory. It
    /// must have been trained on clouds of this config's `scenario`, `sensor` and `cloud` fields
    /// (checked when an actor or evaluation starts). A relative path is taken from the working
    /// directory of the process that loads it or, when nothing is there, from the source tree the
    /// binaries were built in.
    ///
    /// cpu: `models/discriminator-cpu`, EncDec-CSS+Segm at the cpu preset's sizes trained on
    /// label-blind clouds of random trajectories (docs/experiments.md, "Discriminators"). The
    /// paper preset has none shipped (`reward.labels = "oracle"` until one is trained: a 0.45-cell
    /// cloud at 640 × 380 rays takes a GPU to collect and train on in reasonable time). Absent
    /// from a file means none, whatever the preset.
    #[serde(default)]
    pub discriminator: Option<String>,
}

impl RewardConfig {
    pub(super) fn new(paper: bool) -> Self {
        RewardConfig {
            target_weight: 1.25,
            background_weight: 0.25,
            clamp_negative: true,
            labels: if paper { LabelSource::Oracle } else { LabelSource::Discriminator },
            discriminator: (!paper).then(|| "models/discriminator-cpu".to_string()),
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
