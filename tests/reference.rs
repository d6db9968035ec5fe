//! One learner update against its f64 reference, the discrete choices pinned (issue 44's
//! instrument (A)): the cpu preset's learner and the same learner in f64 ([`Learner::to_double`])
//! take one Rainbow update from the same weights on the same batch, the f32 one with the f64 one's
//! CSS, K-NN, max-pool, ReLU and double-Q choices ([`nets::choices`]), so that the two differ by
//! rounding alone. Today's path (`learner.fused_batch_norm = false`, `learner.gather_product = false`) and
//! the candidate (the levers: the fused batch norm, the first encoder layer gathered) are both
//! measured against the f64 update. For both networks
//! of the family the preset trains (Classif-CSS+RL, EncDec-CSS+RL), three weight states (the seeded start, after 20 updates, trained) and four batches (two synthetic with
//! a quarter of their clouds padded, two from the simulator: the first steps of episodes, short
//! clouds with the voxel grid's exact distance ties, and later ones near the point budget).
//!
//! Bounds (the issue's): the log-probabilities, Q-values, target distribution and per-item loss
//! within 1e-5 of each tensor's RMS; the loss and priorities within 1e-5 relative; each
//! parameter's gradient within 1e-4 relative (against the larger of its own norm and 1e-3 of the
//! largest: a bias right before a batch norm has a gradient of 0 but for rounding); each Adam step
//! within 1e-3 (the floor 1 % of the largest step, for the same reason); every batch-norm running
//! statistic and spectral-norm vector within 1e-5 relative (EncDec-CSS+RL's f32 path needs wider
//! gradient and Adam-step bounds: [`Bounds`]). The candidate keeps the same bounds on values, loss,
//! priorities and buffers, and on each gradient and Adam step max(the bound, 3 × today's
//! error on that variable in the same case). The test also reports how many choices the f32 update
//! would have made otherwise.

use std::collections::BTreeMap;
use std::path::Path;

use common::config::{Config, Preset};
use learner::train::Learner;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tch::{Kind, Tensor};
use transport::wire::Batch;

/// The trained Classif-CSS+RL the repository holds (the cpu preset, seed 103, 43 190 updates).
const TRAINED: &str = "models/dev/d42-P-s103/checkpoints/ckpt-000000043190";
/// Transitions per batch (the preset's is 64: a quarter keeps the f64 updates quick).
const B: usize = 16;

fn repo() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().expect("the tests crate sits in the workspace")
}

/// `‖a − b‖ / max(‖b‖, floor)`, in f64.
fn rel(a: &Tensor, b: &Tensor, floor: f64) -> f64 {
    let (a, b) = (a.to_kind(Kind::Double), b.to_kind(Kind::Double));
    (&a - &b).norm().double_value(&[]) / b.norm().double_value(&[]).max(floor).max(1e-300)
}

/// A quarter of the clouds padded to 100 real points (observations of the first four, next
/// observations of the next four).
fn padded_synthetic(cfg: &Config, seed: u64) -> Batch {
    let mut batch = learner::bench::synthetic_batch(cfg, B, seed);
    let n = cfg.cloud.max_points;
    for i in 0..4 {
        batch.obs_num_points[i] = 100;
        batch.obs[(i * n + 100) * 3..(i + 1) * n * 3].fill(0.0);
        batch.next_num_points[i + 4] = 100;
        batch.next_obs[((i + 4) * n + 100) * 3..(i + 5) * n * 3].fill(0.0);
    }
    batch
}

/// `B` consecutive transitions of random play in the preset's scene (oracle reward), from step
/// `from` of the episode of seed `seed` (the next episode's seed when one ends).
fn simulated(cfg: &Config, seed: u64, from: usize) -> Batch {
    let mut env_cfg = cfg.clone();
    env_cfg.reward.labels = common::config::LabelSource::Oracle;
    let mut env = sim::env::Env::from_config(&env_cfg).expect("the preset's scene");
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (mut episode, mut step) = (seed, 0usize);
    env.reset(episode);
    let n = cfg.cloud.max_points;
    let mut batch = learner::bench::synthetic_batch(cfg, B, seed);
    let (mut obs, mut next) = (common::cloud::PaddedCloud::new(n), common::cloud::PaddedCloud::new(n));
    let mut i = 0;
    while i < B {
        env.observe(&mut obs);
        let legal = env.legal_actions();
        let action = legal[rng.random_range(0..legal.len())];
        let s = env.step(action);
        env.observe(&mut next);
        if step >= from {
            batch.obs[i * n * 3..(i + 1) * n * 3].copy_from_slice(&obs.points);
            batch.obs_num_points[i] = obs.num_points as u32;
            batch.next_obs[i * n * 3..(i + 1) * n * 3].copy_from_slice(&next.points);
            batch.next_num_points[i] = next.num_points as u32;
            batch.actions[i] = action.index() as u32;
            batch.returns[i] = s.reward;
            batch.dones[i] = s.done;
            i += 1;
        }
        step += 1;
        if s.episode_over {
            episode += 1_000;
            step = 0;
            env.reset(episode);
        }
    }
    batch
}

/// Learners with the same weights, optimizer state and counters (the first converted to f64 later).
fn learners(cfg: &Config, state: &str, count: usize) -> Vec<Learner> {
    let held = crate::util::torch_seeded(44);
    let mut ls: Vec<Learner> = (0..count).map(|_| Learner::new(cfg, tch::Device::Cpu).expect("learner")).collect();
    drop(held);
    match state {
        "start" => {}
        "20 updates" => {
            for s in 0..20 {
                let batch = learner::bench::synthetic_batch(cfg, B, 100 + s);
                for l in &mut ls {
                    l.update(&batch).expect("update");
                }
            }
        }
        "trained" => {
            let dir = repo().join(TRAINED);
            let ckpt = nets::checkpoint::CheckpointStore::load_dir(&dir, &nets::checkpoint::network_fingerprint(cfg))
                .unwrap_or_else(|e| panic!("{}: {e}", dir.display()));
            for l in &mut ls {
                l.restore(&ckpt).expect("restore");
            }
        }
        other => unreachable!("{other}"),
    }
    ls
}

fn vars(l: &Learner) -> BTreeMap<String, Tensor> {
    // A copy (an f64 variable's `to_kind(Double)` would be the variable itself).
    l.online_vars().variables().into_iter().map(|(k, t)| (k, t.detach().to_kind(Kind::Double).copy())).collect()
}

fn grads(l: &Learner) -> BTreeMap<String, Tensor> {
    let vs = l.online_vars().variables();
    vs.into_iter().filter(|(_, t)| t.requires_grad()).map(|(k, t)| (k, t.grad().to_kind(Kind::Double).copy())).collect()
}

/// The bounds on today's f32 path's gradients and Adam steps. The are 1e-4 and 1e-3, and it
/// bounds a faster candidate by max(that, 3 × the f32 reference's own error), since the f32
/// reference (this path) need not meet them itself. Classif-CSS+RL does (worst 7.4e-5 and 4.9e-5);
/// EncDec-CSS+RL does not quite: over its 8 cases up to 41 parameters' gradients are past 1e-4
/// (worst 4.9e-4) and its Adam steps reach 9.8e-4. (Before the ReLUs were pinned, a flipped ReLU or
/// two per update gave 3.3e-3 and 1.5e-2.) Its bounds are 3× those worst errors: a path whose
/// rounding got 3× worse fails.
struct Bounds {
    gradient: f64,
    adam_step: f64,
}

impl Bounds {
    fn of(net: &str) -> Bounds {
        match net {
            "encdec-css-rl" => Bounds { gradient: 1.5e-3, adam_step: 3e-3 },
            _ => Bounds { gradient: 1e-4, adam_step: 1e-3 },
        }
    }
}

/// The largest error of each kind over the cases of a grid (printed for `docs/performance.md`).
type Worst = BTreeMap<String, f64>;

fn worst(w: &mut Worst, what: &str, e: f64) {
    let x = w.entry(what.to_string()).or_insert(0.0);
    *x = x.max(e);
}

fn show(w: &Worst) -> String {
    w.iter().map(|(k, e)| format!("{k} {e:.1e}")).collect::<Vec<_>>().join(", ")
}

/// What one f32 update is from the f64 one: the values inside (of their RMS), the loss and the
/// priorities (relative), and per variable the gradient, the Adam step and the buffers.
#[derive(Default)]
struct Errors {
    inside: BTreeMap<String, f64>,
    loss: f64,
    priorities: f64,
    gradients: BTreeMap<String, f64>,
    steps: BTreeMap<String, f64>,
    buffers: BTreeMap<String, f64>,
}

/// Per kind of choice, how many entries an update's own choices differed from the tape's, of how many.
type Differing = BTreeMap<&'static str, (i64, i64)>;

/// The f64 update's results, to measure f32 updates against.
struct Reference {
    stats: learner::train::UpdateStats,
    observed: Vec<(String, Tensor)>,
    before: BTreeMap<String, Tensor>,
    after: BTreeMap<String, Tensor>,
    grads: BTreeMap<String, Tensor>,
}

/// Runs `l`'s update on `batch` with the reference's choices (`tape`) and measures it; with how
/// many entries of each kind of choice its own choices differed, and of how many.
fn measure(l: &mut Learner, batch: &Batch, tape: nets::choices::Tape, r: &Reference) -> (Errors, Differing) {
    let before = vars(l);
    for (k, t) in &before {
        assert_eq!(rel(t, &r.before[k], 0.0), 0.0, "{k} differs before the update");
    }
    let (stats, own) = nets::choices::replay(tape, || l.update(batch));
    let stats = stats.expect("f32 update");
    let mut e = Errors::default();
    for (name, t64) in &r.observed {
        let t32 = own.value(name).unwrap_or_else(|| panic!("the f32 update showed no {name}"));
        let rms = t64.square().mean(Kind::Double).sqrt().double_value(&[]);
        let err = (t32.to_kind(Kind::Double) - t64).square().mean(Kind::Double).sqrt().double_value(&[]);
        e.inside.insert(name.clone(), err / rms);
    }
    e.loss = (stats.loss() - r.stats.loss()).abs() / r.stats.loss().abs().max(1e-12);
    e.priorities = rel(&stats.priorities, &r.stats.priorities, 0.0);
    let g32 = grads(l);
    let largest_g = r.grads.values().map(|g| g.norm().double_value(&[])).fold(0.0, f64::max);
    for (k, g) in &r.grads {
        e.gradients.insert(k.clone(), rel(&g32[k], g, 1e-3 * largest_g));
    }
    let after = vars(l);
    let step = |after: &BTreeMap<String, Tensor>, before: &BTreeMap<String, Tensor>, k: &str| &after[k] - &before[k];
    let largest = r.after.keys().map(|k| step(&r.after, &r.before, k).norm().double_value(&[])).fold(0.0, f64::max);
    for k in r.after.keys() {
        if r.grads.contains_key(k) {
            e.steps.insert(k.clone(), rel(&step(&after, &before, k), &step(&r.after, &r.before, k), 1e-2 * largest));
        } else {
            e.buffers.insert(k.clone(), rel(&after[k], &r.after[k], 0.0));
        }
    }
    (e, own.differed().iter().map(|(k, x)| (*k, (x.differing, x.entries))).collect())
}

/// The bounds every path keeps: the 1e-5 on values inside, loss, priorities and buffers.
fn check_common(case: &str, e: &Errors, w: &mut Worst, label: &str) {
    for (name, x) in &e.inside {
        assert!(*x <= 1e-5, "{case}: {label}: {name} is {x:.2e} of its RMS from the f64 reference");
        worst(w, &format!("{label} inside"), *x);
    }
    assert!(e.loss < 1e-5, "{case}: {label}: the loss is {:.2e} from the f64 reference", e.loss);
    assert!(e.priorities < 1e-5, "{case}: {label}: the priorities are {:.2e} from the f64 ones", e.priorities);
    worst(w, &format!("{label} loss"), e.loss);
    worst(w, &format!("{label} priorities"), e.priorities);
    for (k, x) in &e.buffers {
        assert!(*x < 1e-5, "{case}: {label}: the buffer {k} is {x:.2e} from the f64 reference");
        worst(w, &format!("{label} buffers"), *x);
    }
}

/// One case: today's f32 update (the composite batch norm) with the f64 update's choices, against
/// the f64 update; then the candidate, the levers on (`learner.fused_batch_norm`,
/// `learner.gather_product`), on a third
/// learner from the same state with a clone of the tape, bounded per variable by max(the issue's
/// bound, 3 × today's own error) for gradients and Adam steps and by [`check_common`]'s for the rest
/// (the packed batch norm of `docs/performance.md` was rejected so). Returns, per kind of choice,
/// how many entries today's update's own choices would have changed, and of how many.
fn check(cfg: &Config, net: &str, state: &str, batch_name: &str, batch: &Batch, all: &mut Worst) -> Differing {
    let bound = Bounds::of(net);
    let case = format!("{net}, {state}, {batch_name}");
    let mut w = Worst::new();
    let mut ls = learners(cfg, state, 3);
    let mut f64_learner = ls.remove(0);
    f64_learner.to_double();
    let before = vars(&f64_learner);
    let (stats, tape) = nets::choices::record(|| f64_learner.update(batch));
    let kinds = tape.kinds();
    for kind in ["css", "knn", "max", "relu", "double_q"] {
        assert!(kinds.contains_key(kind), "{case}: the update made no {kind} choice ({kinds:?})");
    }
    let r = Reference {
        stats: stats.expect("f64 update"),
        observed: tape.observed().iter().map(|(n, t)| (n.clone(), t.shallow_clone())).collect(),
        before,
        after: vars(&f64_learner),
        grads: grads(&f64_learner),
    };
    let mut today = ls.remove(0);
    let (own, differing) = measure(&mut today, batch, tape.clone(), &r);
    check_common(&case, &own, &mut w, "f32");
    for (k, x) in &own.gradients {
        assert!(*x <= bound.gradient, "{case}: the gradient of {k} is {x:.2e} from the f64 reference");
        worst(&mut w, "f32 gradients", *x);
        if *x > 1e-4 {
            *w.entry("f32 gradients over 1e-4 (count)".into()).or_insert(0.0) += 1.0;
        }
    }
    for (k, x) in &own.steps {
        assert!(*x <= bound.adam_step, "{case}: the Adam step of {k} is {x:.2e} from the f64 reference");
        worst(&mut w, "f32 Adam steps", *x);
    }
    // The candidate: the levers (`learner.fused_batch_norm`, `learner.gather_product`), from the same state.
    let mut fused = ls.remove(0);
    fused.set_levers(true, true);
    let (cand, _) = measure(&mut fused, batch, tape, &r);
    check_common(&case, &cand, &mut w, "candidate");
    // Per variable: max(the bound, 3 × today's error on it).
    for (what, errors, today, floor) in
        [("gradient", &cand.gradients, &own.gradients, 1e-4), ("Adam step", &cand.steps, &own.steps, 1e-3)]
    {
        for (k, x) in errors {
            let limit = (3.0 * today[k]).max(floor);
            assert!(
                *x <= limit,
                "{case}: candidate: the {what} of {k} is {x:.2e} from f64 (today's path {:.2e})",
                today[k]
            );
            worst(&mut w, &format!("candidate {what}s"), *x);
            worst(&mut w, &format!("candidate {what}s / bound"), *x / limit);
        }
    }
    eprintln!("{case}: {}", show(&w));
    for (k, e) in w {
        worst(all, &k, e);
    }
    differing
}

fn grid(net: &str) {
    let trained_cfg = repo().join(TRAINED).join(nets::checkpoint::CONFIG_FILE);
    // Today's path is the composite batch norm; the fused one is the candidate ([`check`]).
    let sets = [
        format!("network.name={net}"),
        "learner.overlap_next=false".into(),
        "learner.fused_batch_norm=false".into(),
        "learner.gather_product=false".into(),
    ];
    let cfg = Config::resolve(Preset::Cpu, None, &sets).expect("config");
    assert_eq!(cfg.network.dropout, 0.0, "dropout masks are not pinned");
    let batches = [
        ("synthetic 1", padded_synthetic(&cfg, 3)),
        ("synthetic 2", padded_synthetic(&cfg, 4)),
        ("simulated, first steps", simulated(&cfg, 11, 0)),
        ("simulated, step 60", simulated(&cfg, 12, 60)),
    ];
    assert!(batches[2].1.obs_num_points.iter().any(|&p| (p as usize) < cfg.cloud.max_points / 2));
    let mut states = vec![("start", cfg.clone()), ("20 updates", cfg.clone())];
    // The repository's trained agent is a Classif-CSS+RL; it is checked with its own config.
    if net == "classif-css-rl" {
        let c = Config::resolve(Preset::Cpu, Some(&trained_cfg), &sets[1..]).expect("the trained agent's config");
        states.push(("trained", c));
    }
    let (mut differing, mut w) = (Differing::new(), Worst::new());
    for (state, cfg) in &states {
        for (name, batch) in &batches {
            for (k, (d, n)) in check(cfg, net, state, name, batch, &mut w) {
                let x = differing.entry(k).or_default();
                *x = (x.0 + d, x.1 + n);
            }
        }
    }
    eprintln!(
        "{net}: entries of the f32 updates' choices that would differ unpinned (of how many), by kind: {}; largest errors: {}",
        differing.iter().map(|(k, (d, n))| format!("{k} {d} of {n}")).collect::<Vec<_>>().join(", "),
        show(&w)
    );
}

#[test]
fn reference_classif_css_rl_update_with_pinned_choices_is_its_f64_reference_to_rounding() {
    grid("classif-css-rl");
}

#[test]
fn reference_encdec_css_rl_update_with_pinned_choices_is_its_f64_reference_to_rounding() {
    grid("encdec-css-rl");
}
