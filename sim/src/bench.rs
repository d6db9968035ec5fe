//! `actor bench-sim`: the sensor's cost per ray against the ray-casting ceiling measured in the same
//! run, the voxel filter's cost per scan, and whole environment steps per second, on one core.
//!
//! The ceiling casts exactly the sensor's rays (same origins, directions, range and scene) with
//! parry3d's composite-shape ray cast and nothing else (the rays are precomputed, the results only
//! summed). For each pose of a random walk the sensor and the ceiling are timed back to back, in
//! thread CPU time, over several rounds; the fastest timing per pose and side is kept, so both
//! sides see the same machine state and bursts of load on a shared machine hit neither alone.

use std::hint::black_box;

use common::cloud::VoxelCloud;
use common::config::Config;
use parry3d::math::Vec3;
use parry3d::query::Ray;
use parry3d::shape::CompositeShapeRef;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::env::{Env, EnvError, Pose};
use crate::scenario::Scenario;
use crate::sensor::DepthSensor;

/// CPU time consumed by the calling thread, in seconds (immune to time spent descheduled, which on
/// a shared machine otherwise dominates the noise).
pub fn thread_cpu_seconds() -> f64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: clock_gettime writes into the valid timespec we pass.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    assert_eq!(rc, 0, "clock_gettime(CLOCK_THREAD_CPUTIME_ID) failed");
    ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9
}

/// One resolution's figures.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct BenchRow {
    /// Resolution as `WxH`.
    pub rays: String,
    /// Rays per scan.
    pub rays_per_scan: usize,
    /// Sensor scan cost per ray (ns).
    pub sensor_ns_per_ray: f64,
    /// Bare parry3d ray casting of the same rays, per ray (ns).
    pub raycast_ceiling_ns_per_ray: f64,
    /// sensor / ceiling.
    pub sensor_over_ceiling: f64,
    /// Voxel-filtering one scan into the accumulated cloud (µs).
    pub voxel_filter_us: f64,
    /// Mean returns per scan.
    pub returns_per_scan: f64,
    /// Whole `Env::step` calls per second on one core (random legal actions; resets not timed).
    pub env_steps_per_second: f64,
}

/// The resolutions the issue asks for.
pub const RESOLUTIONS: [(u32, u32); 3] = [(640, 380), (160, 120), (64, 48)];

/// Benchmarks `scenario` with `cfg`'s settings at each resolution. `poses` is how many poses of a
/// random walk are scanned per round, `rounds` how many alternating rounds are timed.
pub fn bench(
    scenario: &Scenario,
    cfg: &Config,
    resolutions: &[(u32, u32)],
    poses: usize,
    rounds: usize,
) -> Result<Vec<BenchRow>, EnvError> {
    let mut rows = Vec::new();
    for &(w, h) in resolutions {
        let mut cfg = cfg.clone();
        cfg.sensor.width = w;
        cfg.sensor.height = h;
        // The benchmark scans and pays no reward: ground-truth labels, whatever labeler the
        // config's reward names (a discriminator needs libtorch, which this crate does not link).
        cfg.reward.labels = common::config::LabelSource::Oracle;
        let mut env = Env::new(scenario.clone(), &cfg)?;
        env.reset(12345);
        // A random walk of poses in one episode.
        let mut rng = ChaCha8Rng::seed_from_u64(99);
        let walk = random_walk(&env, poses, &mut rng);
        let sensor = DepthSensor::new(&cfg.sensor);
        let total_rays = (walk.len() * sensor.rays()) as f64;
        let (best_sensor, best_ceiling, returns) = time_scans(&env, &cfg, &sensor, &walk, rounds);
        let best_voxel = time_voxel_filter(&env, &cfg, &sensor, &walk, rounds);
        let steps_per_second = time_steps(&mut env, &mut rng);
        let sensor_ns = best_sensor * 1e9 / total_rays;
        let ceiling_ns = best_ceiling * 1e9 / total_rays;
        rows.push(BenchRow {
            rays: format!("{w}x{h}"),
            rays_per_scan: sensor.rays(),
            sensor_ns_per_ray: sensor_ns,
            raycast_ceiling_ns_per_ray: ceiling_ns,
            sensor_over_ceiling: sensor_ns / ceiling_ns,
            voxel_filter_us: best_voxel * 1e6 / walk.len() as f64,
            returns_per_scan: returns as f64 / walk.len() as f64,
            env_steps_per_second: steps_per_second,
        });
    }
    Ok(rows)
}

/// Up to `poses` poses of a random legal walk from `env`'s start, in one episode.
fn random_walk(env: &Env, poses: usize, rng: &mut ChaCha8Rng) -> Vec<Pose> {
    let mut walk: Vec<Pose> = vec![env.pose()];
    let mut walker = env.clone();
    while walk.len() < poses && !walker.is_over() {
        let legal = walker.legal_actions();
        walker.step(legal[rng.random_range(0..legal.len())]);
        walk.push(walker.pose());
    }
    walk
}

/// Per pose of `walk`, the fastest of `rounds` interleaved timings (thread CPU time) of the
/// sensor's scan and of the ceiling (parry's ray cast of the same rays, precomputed), so that
/// bursts of load from other processes hit neither side alone: their sums over the walk, and
/// the returns of the last round.
fn time_scans(env: &Env, cfg: &Config, sensor: &DepthSensor, walk: &[Pose], rounds: usize) -> (f64, f64, usize) {
    let scene = env.scene();
    let mh = cfg.sensor.mount_height;
    let rays: Vec<Vec<Ray>> = walk
        .iter()
        .map(|p| {
            let o = Vec3::from_array(p.sensor_position(mh));
            sensor.directions().iter().map(|&d| Ray::new(o, DepthSensor::rotate(d, p.yaw))).collect()
        })
        .collect();
    let rmax = cfg.sensor.range_max;
    let (mut pts, mut labels) = (Vec::new(), Vec::new());
    let mut best_sensor = vec![f64::INFINITY; walk.len()];
    let mut best_ceiling = vec![f64::INFINITY; walk.len()];
    let shape = CompositeShapeRef(&scene.compound);
    let mut returns = 0usize;
    for _ in 0..rounds {
        returns = 0;
        for (i, p) in walk.iter().enumerate() {
            pts.clear();
            labels.clear();
            let t = thread_cpu_seconds();
            returns += sensor.scan(scene, Vec3::from_array(p.sensor_position(mh)), p.yaw, &mut pts, &mut labels);
            black_box(&pts);
            best_sensor[i] = best_sensor[i].min(thread_cpu_seconds() - t);
            let t = thread_cpu_seconds();
            let mut acc = 0.0f32;
            for r in &rays[i] {
                if let Some((_, toi)) = shape.cast_local_ray(r, rmax, true) {
                    acc += toi;
                }
            }
            black_box(acc);
            best_ceiling[i] = best_ceiling[i].min(thread_cpu_seconds() - t);
        }
    }
    (best_sensor.iter().sum(), best_ceiling.iter().sum(), returns)
}

/// The voxel filter: the walk's scans accumulated into one cloud, as an episode does; the
/// fastest of `rounds` (thread CPU seconds).
fn time_voxel_filter(env: &Env, cfg: &Config, sensor: &DepthSensor, walk: &[Pose], rounds: usize) -> f64 {
    let mh = cfg.sensor.mount_height;
    let scans: Vec<(Vec<[f32; 3]>, Vec<u8>)> = walk
        .iter()
        .map(|p| {
            let (mut a, mut b) = (Vec::new(), Vec::new());
            sensor.scan(env.scene(), Vec3::from_array(p.sensor_position(mh)), p.yaw, &mut a, &mut b);
            (a, b)
        })
        .collect();
    let mut best_voxel = f64::INFINITY;
    for _ in 0..rounds {
        let mut cloud = VoxelCloud::new(cfg.cloud.voxel);
        let t = thread_cpu_seconds();
        for (a, b) in &scans {
            cloud.extend(a, b);
        }
        black_box(cloud.len());
        best_voxel = best_voxel.min(thread_cpu_seconds() - t);
    }
    best_voxel
}

/// Whole `Env::step` calls per second of thread CPU time, random legal actions, at least 30
/// steps and 0.5 s (resets, one per episode, are not timed).
fn time_steps(env: &mut Env, rng: &mut ChaCha8Rng) -> f64 {
    let (mut steps, mut seed, mut timed) = (0u64, 0u64, 0.0f64);
    env.reset(seed);
    while timed < 0.5 || steps < 30 {
        if env.is_over() {
            seed += 1;
            env.reset(seed);
        }
        let legal = env.legal_actions();
        let a = legal[rng.random_range(0..legal.len())];
        let t = thread_cpu_seconds();
        black_box(env.step(a));
        timed += thread_cpu_seconds() - t;
        steps += 1;
    }
    steps as f64 / timed
}

/// The rows as an aligned text table.
pub fn table(rows: &[BenchRow]) -> String {
    let mut s = format!(
        "{:>9} {:>8} {:>12} {:>13} {:>8} {:>12} {:>9} {:>12}\n",
        "rays", "per-scan", "sensor ns/r", "ceiling ns/r", "ratio", "voxel us/sc", "returns", "env steps/s"
    );
    for r in rows {
        s += &format!(
            "{:>9} {:>8} {:>12.1} {:>13.1} {:>8.3} {:>12.1} {:>9.0} {:>12.1}\n",
            r.rays,
            r.rays_per_scan,
            r.sensor_ns_per_ray,
            r.raycast_ceiling_ns_per_ray,
            r.sensor_over_ceiling,
            r.voxel_filter_us,
            r.returns_per_scan,
            r.env_steps_per_second
        );
    }
    s
}
