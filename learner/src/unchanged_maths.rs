//! The update's maths held fixed while its speed changes (issue 28): from the same weights,
//! optimizer state and batches, 20 Rainbow updates of the cpu preset's networks (Classif-CSS+RL and
//! EncDec-CSS+RL at cpu sizes) must give the same online and target weights, Adam moments and step,
//! batch-norm running statistics, spectral-norm vectors, losses, gradient norms and priorities as
//! the learner of the commit the fixtures were written with, to within 1e-4 relative. Each test
//! runs the 20 updates twice, with `learner.overlap_next` off and on (two threads; each update
//! given the next one's batch), and the two must also be bitwise equal.
//!
//! The fixtures (`testdata/unchanged-maths-<net>.json`) hold, for every tensor of the learner's
//! checkpoint groups (`online`, `target`, `optimizer`), its element count, L1 and L2 norms, sum and
//! up to [`SAMPLES`] elements at a fixed stride, and every update's loss, gradient norm and
//! priorities. They are written by running this test with `POINTSEEK_WRITE_FIXTURES=1` on a commit
//! whose maths is the reference (only ever before a speed change, never to make a failing test pass),
//! with one thread and [`PINNED`] numerics; which commit and machine wrote them is in
//! `docs/performance.md` ("Unchanged maths").
//!
//! **Pinned numerics.** The update is chaotic at rounding level, so the fixtures reproduce only
//! where every floating-point operation is the same: one thread, and the same instruction set in
//! libtorch's kernels and in MKL's BLAS, which otherwise both pick the fastest path of the CPU
//! they run on (fixtures written on the previous machine failed on an AVX2 AMD EPYC by the sixth
//! update). Each test therefore runs the updates in a child process of this test binary with
//! [`PINNED`] set before libtorch loads: `ATEN_CPU_CAPABILITY=default` (ATen's baseline kernels),
//! `MKL_CBWR=COMPATIBLE` (MKL's conditional numerical reproducibility, the same results on every
//! x86-64 CPU), oneDNN held to SSE4.1, one OpenMP and one MKL thread.

use std::path::PathBuf;

use serde::{Deserialize, Serialize};
use tch::{Kind, Tensor};

use common::config::{Config, Preset};

use crate::bench::synthetic_batch;
use crate::train::Learner;

/// Updates per fixture.
const UPDATES: usize = 20;
/// Elements sampled per tensor.
const SAMPLES: i64 = 24;
/// Relative tolerance.
const RTOL: f64 = 1e-4;

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
struct TensorDigest {
    name: String,
    numel: i64,
    l1: f64,
    l2: f64,
    sum: f64,
    /// Stored as f32 (the tensors' own precision) to keep the fixture small.
    samples: Vec<f32>,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
struct Fixture {
    net: String,
    updates: usize,
    losses: Vec<f64>,
    grad_norms: Vec<f64>,
    priorities: Vec<Vec<f64>>,
    tensors: Vec<TensorDigest>,
}

fn digest(name: String, t: &Tensor) -> TensorDigest {
    let flat = t.detach().to_kind(Kind::Double).reshape([-1]);
    let numel = flat.numel() as i64;
    let stride = (numel / SAMPLES).max(1);
    let idx = Tensor::arange_start_step(0, numel, stride, (Kind::Int64, flat.device()));
    TensorDigest {
        name,
        numel,
        l1: flat.abs().sum(Kind::Double).double_value(&[]),
        l2: flat.square().sum(Kind::Double).sqrt().double_value(&[]),
        sum: flat.sum(Kind::Double).double_value(&[]),
        samples: Vec::<f32>::try_from(flat.index_select(0, &idx).to_kind(Kind::Float)).expect("samples"),
    }
}

/// The cpu preset with `network.name = net`, a target copy every 7 updates (so that 20 updates
/// copy it twice), the run's seed, the next observations' forwards beside the training forward or
/// before it (`learner.overlap_next`), and the composite batch norm and the inputs gathered: the
/// levers `learner.fused_batch_norm` and `learner.gather_product` round otherwise, so they are
/// checked against the f64 reference (`tests/reference.rs`) instead, and what stays bitwise stays
/// checked here.
fn config(net: &str, overlap: bool, extra: &[&str]) -> Config {
    let mut sets = vec![
        format!("network.name={net}"),
        "rainbow.target_update_every=7".to_string(),
        format!("learner.overlap_next={overlap}"),
        "learner.fused_batch_norm=false".to_string(),
        "learner.gather_product=false".to_string(),
    ];
    sets.extend(extra.iter().map(|s| s.to_string()));
    Config::resolve(Preset::Cpu, None, &sets).expect("config")
}

/// Batch `k` of the run: synthetic clouds with some padded (fewer real points, zeros past them),
/// so that the masked statistics see padding.
fn batch(cfg: &Config, k: usize) -> transport::wire::Batch {
    let mut b = synthetic_batch(cfg, cfg.rainbow.batch_size, 1000 + k as u64);
    let n = cfg.cloud.max_points;
    for i in 0..b.len() {
        let real = if (i + k).is_multiple_of(3) { n - 37 * (1 + (i + k) % 5) } else { n };
        b.obs_num_points[i] = real as u32;
        b.obs[(i * n + real) * 3..(i + 1) * n * 3].fill(0.0);
        let real_next = if (i + 2 * k).is_multiple_of(4) { n / 2 + i } else { n };
        b.next_num_points[i] = real_next as u32;
        b.next_obs[(i * n + real_next) * 3..(i + 1) * n * 3].fill(0.0);
        b.is_weights[i] = 0.4 + 0.6 * ((i * 7 + k) % 10) as f32 / 10.0;
    }
    b
}

fn run(net: &str, overlap: bool) -> Fixture {
    run_with(net, overlap, &[], 1, None)
}

/// The 20 updates of `net` (with the `extra` overrides) at `threads` intra-op threads; with the
/// overlap, update `wrong_ahead` is handed a batch other than the next one as its ahead batch.
fn run_with(net: &str, overlap: bool, extra: &[&str], threads: i32, wrong_ahead: Option<usize>) -> Fixture {
    let _torch = crate::torch_test_lock();
    // One intra-op thread: libtorch's parallel reductions split by the thread count, so the
    // rounding (and, the update being chaotic at rounding level, the result) would otherwise
    // depend on the machine's cores. The fixtures are written with one thread too.
    tch::set_num_threads(threads);
    let cfg = config(net, overlap, extra);
    let mut learner = Learner::new(&cfg, tch::Device::Cpu).expect("learner");
    let (mut losses, mut grad_norms, mut priorities) = (Vec::new(), Vec::new(), Vec::new());
    let batches: Vec<_> = (0..UPDATES).map(|k| batch(&cfg, k)).collect();
    for k in 0..UPDATES {
        // With the overlap, each update is also given the next one's batch, as training does
        // (its target forward runs beside this update's backward).
        let ahead = match overlap {
            false => None,
            true if wrong_ahead == Some(k) => batches.get(k + 2),
            true => batches.get(k + 1),
        };
        let s = learner.update_ahead(&batches[k], ahead).expect("update");
        losses.push(s.loss());
        grad_norms.push(s.grad_norm());
        priorities.push(s.priorities());
    }
    let ckpt = learner.checkpoint(None);
    let tensors =
        ckpt.groups.iter().flat_map(|(g, ts)| ts.iter().map(move |(n, t)| digest(format!("{g}/{n}"), t))).collect();
    Fixture { net: net.to_string(), updates: UPDATES, losses, grad_norms, priorities, tensors }
}

fn fixture_path(net: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("src/testdata").join(format!("unchanged-maths-{net}.json"))
}

/// `got` within `RTOL` of `want` relative to `scale` (at least `want`'s own magnitude).
fn close(got: f64, want: f64, scale: f64) -> bool {
    (got - want).abs() <= RTOL * scale.max(want.abs()) + 1e-12
}

/// Every difference beyond the tolerance, one line each.
fn differences(got: &Fixture, want: &Fixture) -> Vec<String> {
    let mut out = Vec::new();
    if got.updates != want.updates || got.tensors.len() != want.tensors.len() {
        out.push(format!(
            "{} updates and {} tensors, the fixture has {} and {}",
            got.updates,
            got.tensors.len(),
            want.updates,
            want.tensors.len()
        ));
        return out;
    }
    let series = |what: &str, a: &[f64], b: &[f64], out: &mut Vec<String>| {
        // Relative to each value, or to 1 % of the series' largest (a priority near zero).
        let scale = b.iter().fold(0f64, |m, x| m.max(x.abs()));
        for (i, (x, y)) in a.iter().zip(b).enumerate() {
            if !close(*x, *y, scale * 1e-2) {
                out.push(format!("{what}[{i}]: {x} vs {y}"));
            }
        }
        if a.len() != b.len() {
            out.push(format!("{what}: {} values vs {}", a.len(), b.len()));
        }
    };
    series("loss", &got.losses, &want.losses, &mut out);
    series("grad_norm", &got.grad_norms, &want.grad_norms, &mut out);
    for (k, (a, b)) in got.priorities.iter().zip(&want.priorities).enumerate() {
        series(&format!("priorities of update {k}"), a, b, &mut out);
    }
    for (a, b) in got.tensors.iter().zip(&want.tensors) {
        if a.name != b.name || a.numel != b.numel {
            out.push(format!("tensor {} ({}) vs {} ({})", a.name, a.numel, b.name, b.numel));
            continue;
        }
        // Elements are compared relative to the tensor's RMS (an element near zero has no
        // meaningful relative error of its own); the norms relative to themselves.
        let rms = b.l2 / (b.numel.max(1) as f64).sqrt();
        for (what, x, y, scale) in [("l1", a.l1, b.l1, 0.0), ("l2", a.l2, b.l2, 0.0), ("sum", a.sum, b.sum, b.l1)] {
            if !close(x, y, scale) {
                out.push(format!("{} {what}: {x} vs {y}", a.name));
            }
        }
        for (i, (x, y)) in a.samples.iter().zip(&b.samples).enumerate() {
            if !close(*x as f64, *y as f64, rms) {
                out.push(format!("{} sample {i}: {x} vs {y} (rms {rms})", a.name));
            }
        }
    }
    out
}

/// Both orders of the forwards (`learner.overlap_next` off, then on) against the fixture.
fn check(net: &str) {
    let path = fixture_path(net);
    if std::env::var_os("POINTSEEK_WRITE_FIXTURES").is_some() {
        let got = run(net, false);
        std::fs::create_dir_all(path.parent().expect("dir")).expect("testdata dir");
        std::fs::write(&path, serde_json::to_string(&got).expect("json")).expect("write fixture");
        return;
    }
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let want: Fixture = serde_json::from_str(&text).expect("fixture parses");
    let mut runs = Vec::new();
    for overlap in [false, true] {
        let got = run(net, overlap);
        let diffs = differences(&got, &want);
        assert!(
            diffs.is_empty(),
            "{net} (learner.overlap_next = {overlap}): 20 updates no longer give the fixture's state ({} differences):\n{}",
            diffs.len(),
            diffs.iter().take(40).cloned().collect::<Vec<_>>().join("\n")
        );
        runs.push(got);
    }
    // The overlap moves work between threads and changes no operation: bitwise the same state.
    assert!(runs[0] == runs[1], "{net}: the overlapped update is not bitwise the sequential one");
    // The comparison can fail: the state before the last update is far from the fixture.
    let mut perturbed = want.clone();
    perturbed.tensors[0].samples[0] += (10.0 * RTOL * (perturbed.tensors[0].l2 + 1.0)) as f32;
    perturbed.losses[UPDATES - 1] *= 1.0 + 10.0 * RTOL;
    assert_eq!(differences(&perturbed, &want).len(), 2, "the comparison sees a perturbation of 10x its tolerance");
}

/// The environment the updates run in (module docs, "Pinned numerics").
pub const PINNED: [(&str, &str); 7] = [
    ("ATEN_CPU_CAPABILITY", "default"),
    ("MKL_CBWR", "COMPATIBLE"),
    ("ONEDNN_MAX_CPU_ISA", "SSE41"),
    ("DNNL_MAX_CPU_ISA", "SSE41"),
    ("OMP_NUM_THREADS", "1"),
    ("MKL_NUM_THREADS", "1"),
    ("MKL_DYNAMIC", "FALSE"),
];

/// Set in the child process that does the work.
const CHILD: &str = "POINTSEEK_UNCHANGED_MATHS_CHILD";

/// In the child (its environment pinned): the check. In the test process: runs this test alone in
/// a child process of the same binary with [`PINNED`] set, and passes or fails with it.
fn check_pinned(net: &str, test: &str) {
    if std::env::var_os(CHILD).is_some() {
        return check(net);
    }
    let exe = std::env::current_exe().expect("the test binary");
    let mut cmd = std::process::Command::new(exe);
    cmd.args(["--exact", &format!("unchanged_maths::{test}"), "--nocapture", "--test-threads=1"]).env(CHILD, "1");
    for (k, v) in PINNED {
        cmd.env(k, v);
    }
    let out = cmd.output().expect("run the pinned child");
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "{net} (pinned numerics, child process):\n{text}");
    assert!(text.contains("1 passed"), "the child ran no test:\n{text}");
}

/// The overlap where the fixtures do not reach: a network that samples by FPS (the online forward
/// over the next observations stays first; no target forward ahead), dropout (libtorch's
/// generator, drawn by the training forward only), two intra-op threads, and an update handed the
/// wrong batch ahead (its work is not used). Off and on must be bitwise equal.
fn overlap_is_bitwise_sequential_beyond_the_fixtures() {
    let extra = ["network.dropout=0.5"];
    for (net, threads) in [("encdec-fps-rl", 1), ("classif-css-rl", 2)] {
        let off = run_with(net, false, &extra, threads, None);
        let on = run_with(net, true, &extra, threads, Some(4));
        assert!(off == on, "{net} at {threads} thread(s): the overlapped updates differ from the sequential ones");
        assert!(off.losses.iter().all(|l| l.is_finite()) && off.losses[0] != off.losses[UPDATES - 1]);
    }
}

#[test]
fn overlapped_updates_are_bitwise_sequential_with_fps_dropout_two_threads_and_a_wrong_ahead_batch() {
    if std::env::var_os(CHILD).is_some() {
        return overlap_is_bitwise_sequential_beyond_the_fixtures();
    }
    check_pinned(
        "(beyond the fixtures)",
        "overlapped_updates_are_bitwise_sequential_with_fps_dropout_two_threads_and_a_wrong_ahead_batch",
    );
}

#[test]
fn classif_css_rl_20_updates_match_the_fixture() {
    check_pinned("classif-css-rl", "classif_css_rl_20_updates_match_the_fixture");
}

#[test]
fn encdec_css_rl_20_updates_match_the_fixture() {
    check_pinned("encdec-css-rl", "encdec_css_rl_20_updates_match_the_fixture");
}
