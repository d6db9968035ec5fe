//! The update against its f64 reference (issue 44's instrument, its first part): the learner of
//! the cpu preset converted to f64 ([`Learner::to_double`]) and the same learner in f32 take one
//! Rainbow update from the same weights on the same batch (some clouds padded), for both networks
//! of the cpu preset. The f32 update must be the f64 one up to f32 rounding: the loss and the
//! priorities within 1e-5 relative, the gradient norm within 1e-4 (the bound on
//! gradients), every batch-norm running statistic and spectral-norm vector within 1e-5, and every
//! parameter's Adam step within 1e-3 (measured against the larger of its own size and 1 % of the
//! largest step: a bias right before a batch norm has a gradient of 0 but for rounding). The
//! discrete choices (CSS, K-NN, the double-Q argmax) are not pinned yet: on this batch f32 and f64
//! make the same ones, which the loss's agreement shows; pinning them is the next step.

use std::collections::BTreeMap;

use tch::{Kind, Tensor};

use common::config::{Config, Preset};

use crate::bench::synthetic_batch;
use crate::train::Learner;

/// `‖a − b‖ / max(‖b‖, floor)`, in f64.
fn rel(a: &Tensor, b: &Tensor, floor: f64) -> f64 {
    let (a, b) = (a.to_kind(Kind::Double), b.to_kind(Kind::Double));
    (&a - &b).norm().double_value(&[]) / b.norm().double_value(&[]).max(floor).max(1e-300)
}

fn vars(l: &Learner) -> BTreeMap<String, Tensor> {
    // A copy (an f64 variable's `to_kind(Double)` would be the variable itself).
    l.online_vars().variables().into_iter().map(|(k, t)| (k, t.detach().to_kind(Kind::Double).copy())).collect()
}

fn check(net: &str) {
    let cfg = Config::resolve(Preset::Cpu, None, &[format!("network.name={net}"), "learner.overlap_next=false".into()])
        .expect("config");
    let mut batch = synthetic_batch(&cfg, 16, 3);
    // A quarter of the clouds padded: 100 real points, zeros after them.
    let n = cfg.cloud.max_points;
    for i in 0..4 {
        batch.obs_num_points[i] = 100;
        batch.obs[(i * n + 100) * 3..(i + 1) * n * 3].fill(0.0);
        batch.next_num_points[i + 4] = 100;
        batch.next_obs[((i + 4) * n + 100) * 3..(i + 5) * n * 3].fill(0.0);
    }
    // `Learner::new` seeds libtorch's global generator: the two are built under one lock.
    static SEEDED: std::sync::Mutex<()> = std::sync::Mutex::new(());
    let held = SEEDED.lock().unwrap_or_else(|e| e.into_inner());
    let mut f32_learner = Learner::new(&cfg, tch::Device::Cpu).expect("learner");
    let mut f64_learner = Learner::new(&cfg, tch::Device::Cpu).expect("learner");
    drop(held);
    f64_learner.to_double();
    let (before32, before64) = (vars(&f32_learner), vars(&f64_learner));
    for (k, t) in &before32 {
        assert_eq!(rel(t, &before64[k], 0.0), 0.0, "{net}: {k} differs before the update");
    }
    let a = f32_learner.update(&batch).expect("f32 update");
    let b = f64_learner.update(&batch).expect("f64 update");
    let scalar = |x: f64, y: f64| (x - y).abs() / y.abs().max(1e-12);
    assert!(scalar(a.loss, b.loss) < 1e-5, "{net}: loss {} against the f64 {}", a.loss, b.loss);
    assert!(scalar(a.grad_norm, b.grad_norm) < 1e-4, "{net}: grad norm {} against {}", a.grad_norm, b.grad_norm);
    let (pa, pb) = (Tensor::from_slice(&a.priorities), Tensor::from_slice(&b.priorities));
    assert!(rel(&pa, &pb, 0.0) < 1e-5, "{net}: priorities {:.2e} from the f64 ones", rel(&pa, &pb, 0.0));
    let (after32, after64) = (vars(&f32_learner), vars(&f64_learner));
    let trainable: BTreeMap<String, bool> =
        f64_learner.online_vars().variables().into_iter().map(|(k, t)| (k, t.requires_grad())).collect();
    let step = |after: &BTreeMap<String, Tensor>, before: &BTreeMap<String, Tensor>, k: &str| &after[k] - &before[k];
    let largest = after64.keys().map(|k| step(&after64, &before64, k).norm().double_value(&[])).fold(0.0, f64::max);
    for k in after64.keys() {
        if trainable[k] {
            let e = rel(&step(&after32, &before32, k), &step(&after64, &before64, k), 1e-2 * largest);
            assert!(e < 1e-3, "{net}: the Adam step of {k} is {e:.2e} from the f64 reference");
        } else {
            let e = rel(&after32[k], &after64[k], 0.0);
            assert!(e < 1e-5, "{net}: the buffer {k} is {e:.2e} from the f64 reference");
        }
    }
}

#[test]
fn classif_css_rl_update_is_its_f64_reference_to_f32_rounding() {
    check("classif-css-rl");
}

#[test]
fn encdec_css_rl_update_is_its_f64_reference_to_f32_rounding() {
    check("encdec-css-rl");
}
