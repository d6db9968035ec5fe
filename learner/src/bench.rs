//! `learner bench-update`: the time of one whole Rainbow update (online and target forward on the
//! next observations, online forward and backward, Adam step) for a resolved config, on synthetic
//! full clouds, at each requested libtorch thread count. This is what bounds a run's updates/s,
//! and so how many updates a fixed wall-clock budget buys.
//!
//! Beside the time, the FLOPs of one update, counted from the shapes of the matrix products it
//! runs ([`nets::flops`]: the three forwards and the online network's backward), give the achieved
//! GFLOP/s, and a plain libtorch matrix product timed at the same thread count in the same run
//! gives the ceiling to read it against.
//!
//! ```no_run
//! let cfg = common::config::Config::default();
//! let report = learner::bench::bench_update(&cfg, &[1, 2], 10).unwrap();
//! println!("{:.1} updates/s at 1 thread", report.rows[0].updates_per_second);
//! ```

use serde::Serialize;
use tch::Device;

use common::config::Config;
use transport::wire::{Batch, ItemKey};

use crate::train::{Learner, TrainError};

/// One thread count's timing.
#[derive(Debug, Clone, Serialize)]
pub struct UpdateTiming {
    /// libtorch intra-op threads.
    pub threads: i32,
    /// Median milliseconds per update.
    pub median_ms: f64,
    /// Fastest update, ms.
    pub min_ms: f64,
    /// 1000 / median.
    pub updates_per_second: f64,
    /// This row's updates/s over the first row's (the baseline of the same run).
    pub speedup: f64,
    /// FLOPs of one update over the median time, in GFLOP/s.
    pub achieved_gflops: f64,
    /// A plain `[n, n] × [n, n]` libtorch matmul at this thread count, GFLOP/s (median of its reps).
    pub matmul_gflops: f64,
    /// `achieved_gflops / matmul_gflops`: the share of the machine's matmul ceiling an update reaches.
    pub fraction_of_matmul: f64,
}

/// The whole benchmark.
#[derive(Debug, Clone, Serialize)]
pub struct UpdateBench {
    /// The network.
    pub net: String,
    /// Parameters of one network.
    pub params: i64,
    /// Batch size.
    pub batch_size: usize,
    /// Points per cloud.
    pub max_points: usize,
    /// FLOPs of one update (forward and backward matrix products; elementwise ops not counted).
    pub flops_per_update: nets::flops::Flops,
    /// Side of the square matmul the ceiling is measured with.
    pub matmul_n: i64,
    /// One row per thread count, in the order asked.
    pub rows: Vec<UpdateTiming>,
}

/// Side of the square matrices of the ceiling measurement: large enough that libtorch's GEMM runs
/// at its best (2·1024³ ≈ 2.1 GFLOP per product), small enough to time in well under a second.
pub const MATMUL_N: i64 = 1024;

/// GFLOP/s of a plain `[n, n] × [n, n]` float matmul at the current thread count: the median of
/// `reps` products after one warm-up.
pub fn matmul_gflops(n: i64, reps: usize) -> f64 {
    let opts = (tch::Kind::Float, Device::Cpu);
    let (a, b) = (tch::Tensor::randn([n, n], opts), tch::Tensor::randn([n, n], opts));
    let _ = a.mm(&b);
    let mut ms: Vec<f64> = (0..reps.max(1))
        .map(|_| {
            let t0 = std::time::Instant::now();
            let c = a.mm(&b);
            let _ = c.double_value(&[0, 0]); // the product is done before the clock stops
            t0.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    ms.sort_by(f64::total_cmp);
    2.0 * (n * n * n) as f64 / (ms[ms.len() / 2] * 1e6)
}

/// A batch of `b` full clouds of uniform random points in a 10 m box around the agent.
pub fn synthetic_batch(cfg: &Config, b: usize, seed: u64) -> Batch {
    let n = cfg.cloud.max_points;
    let mut s = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
    let mut next = move || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        (s >> 40) as f32 / (1u64 << 24) as f32
    };
    let mut cloud = || (0..b * n * 3).map(|_| next() * 10.0 - 5.0).collect::<Vec<f32>>();
    let (obs, next_obs) = (cloud(), cloud());
    Batch {
        keys: (0..b as u32).map(|i| ItemKey { generation: i as u64, slot: i, _pad: 0 }).collect(),
        is_weights: vec![1.0; b],
        probabilities: vec![1.0 / b as f32; b],
        actions: (0..b as u32).map(|i| i % common::action::Action::COUNT as u32).collect(),
        returns: (0..b).map(|i| (i % 7) as f32 * 3.0).collect(),
        discounts: vec![cfg.rainbow.gamma.powi(cfg.rainbow.n_step as i32) as f32; b],
        dones: (0..b).map(|i| i % 5 == 0).collect(),
        policy_versions: vec![0; b],
        actor_ids: vec![0; b],
        obs,
        obs_num_points: vec![n as u32; b],
        next_obs,
        next_num_points: vec![n as u32; b],
        max_points: n,
        beta: 1.0,
        table_size: b as u64,
    }
}

/// Times `reps` updates (after two warm-up updates) at each of `threads` on the CPU.
pub fn bench_update(cfg: &Config, threads: &[i32], reps: usize) -> Result<UpdateBench, TrainError> {
    crate::configure_allocator(cfg);
    let batch = synthetic_batch(cfg, cfg.rainbow.batch_size, cfg.run.seed);
    let mut rows: Vec<UpdateTiming> = Vec::new();
    let mut params = 0;
    let mut flops = nets::flops::Flops::default();
    for &t in threads {
        tch::set_num_threads(t.max(1));
        let mut learner = Learner::new(cfg, Device::Cpu)?;
        params = learner.online_vars().trainable_variables().iter().map(|v| v.numel() as i64).sum();
        // Each update is given the next one's batch, as training does (`Learner::update_ahead`:
        // with `learner.overlap_next` its target forward runs beside this update's backward, and
        // the next update uses it). The second warm-up update is counted: the first also runs
        // its own target forward (the count does not depend on the thread count).
        learner.update_ahead(&batch, Some(&batch))?;
        let (second, counted) = nets::flops::count(|| learner.update_ahead(&batch, Some(&batch)));
        second?;
        flops = counted;
        let mut ms: Vec<f64> = (0..reps.max(1))
            .map(|_| {
                let t0 = std::time::Instant::now();
                learner.update_ahead(&batch, Some(&batch)).map(|_| t0.elapsed().as_secs_f64() * 1e3)
            })
            .collect::<Result<_, _>>()?;
        ms.sort_by(f64::total_cmp);
        let median = ms[ms.len() / 2];
        let ups = 1e3 / median;
        let speedup = rows.first().map_or(1.0, |r| ups / r.updates_per_second);
        let achieved_gflops = flops.total() as f64 / (median * 1e6);
        let matmul_gflops = matmul_gflops(MATMUL_N, 5);
        rows.push(UpdateTiming {
            threads: t.max(1),
            median_ms: median,
            min_ms: ms[0],
            updates_per_second: ups,
            speedup,
            achieved_gflops,
            matmul_gflops,
            fraction_of_matmul: achieved_gflops / matmul_gflops,
        });
    }
    Ok(UpdateBench {
        net: cfg.network.name.to_string(),
        params,
        batch_size: cfg.rainbow.batch_size,
        max_points: cfg.cloud.max_points,
        flops_per_update: flops,
        matmul_n: MATMUL_N,
        rows,
    })
}
