//! The chaos envelope of the update (issue 44's instrument (B), `learner chaos`): how far training
//! runs drift apart when only rounding differs. The update is chaotic at rounding level (CSS, K-NN
//! and the double-Q argmax are discrete choices), so a faster update cannot be bitwise the old one;
//! what it must not do is drift further than rounding alone makes the old one drift.
//!
//! Per stream (a fixed sequence of synthetic batches), the reference R (the config as given), a
//! rounding-only perturbation R′ (the same, its start scaled entry by entry by 1 ± 2⁻²⁴, half an f32
//! ulp, signs seeded: another thread count is no perturbation here, libtorch's CPU reductions gave
//! bitwise the same runs with one thread and two) and, if given, a candidate C (the config with the
//! candidate's overrides) train from the same seeded start on the same batches. At the checkpoints
//! (20, 50, 100, 200 updates by default) each is compared with R: the relative distance of the
//! online weights, the relative gap of the update's loss, and on held-out observations the share
//! of greedy actions that agree and the RMS of the Q-value difference. C passes where its median
//! weight distance over streams is at most 1.5× R′'s and its largest at most 2× R′'s, at every
//! checkpoint.

use serde::Serialize;
use tch::{Kind, Tensor};

use common::config::Config;

use crate::bench::synthetic_batch;
use crate::train::{Learner, TrainError};

/// What `learner chaos` runs.
#[derive(Debug, Clone)]
pub struct ChaosSpec {
    /// Batch streams (each its own batches; the same start).
    pub streams: u64,
    /// Updates after which the runs are compared, ascending (the last is the length of a run).
    pub checkpoints: Vec<u64>,
    /// Transitions per batch.
    pub batch: usize,
    /// Held-out observations for the greedy-action and Q comparisons.
    pub held_out: usize,
}

impl Default for ChaosSpec {
    fn default() -> Self {
        ChaosSpec { streams: 8, checkpoints: vec![20, 50, 100, 200], batch: 32, held_out: 64 }
    }
}

/// One run compared with R at one checkpoint, on one stream.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Drift {
    /// `‖θ − θ_R‖ / ‖θ_R‖` over the online network's variables.
    pub weight_distance: f64,
    /// `|loss − loss_R| / |loss_R|` of the update that reached the checkpoint.
    pub loss_gap: f64,
    /// Share of held-out observations whose greedy action is R's.
    pub greedy_agreement: f64,
    /// RMS of the Q-value difference to R on the held-out observations.
    pub q_rmse: f64,
}

/// The drift of one run (R′ or C) at one checkpoint: per stream, and the weight distance's median
/// and maximum over streams.
#[derive(Debug, Clone, Serialize)]
pub struct CheckpointDrift {
    /// Updates.
    pub updates: u64,
    /// Per stream.
    pub streams: Vec<Drift>,
    /// Median weight distance over streams.
    pub median_weight_distance: f64,
    /// Largest weight distance over streams.
    pub max_weight_distance: f64,
    /// Median loss gap, greedy agreement and Q RMSE over streams.
    pub median_loss_gap: f64,
    /// See [`CheckpointDrift::median_loss_gap`].
    pub median_greedy_agreement: f64,
    /// See [`CheckpointDrift::median_loss_gap`].
    pub median_q_rmse: f64,
}

/// The result of `learner chaos`.
#[derive(Debug, Clone, Serialize)]
pub struct ChaosReport {
    /// The network.
    pub net: String,
    /// Batch streams.
    pub streams: u64,
    /// Transitions per batch.
    pub batch: usize,
    /// Held-out observations.
    pub held_out: usize,
    /// R′ (the half-ulp perturbed start) against R, per checkpoint.
    pub rounding: Vec<CheckpointDrift>,
    /// The candidate's overrides, when one ran.
    pub candidate: Option<Vec<String>>,
    /// C against R, per checkpoint.
    pub candidate_drift: Vec<CheckpointDrift>,
    /// Whether C stays inside the envelope (median ≤ 1.5× R′'s, maximum ≤ 2× R′'s at every
    /// checkpoint); `None` without a candidate.
    pub candidate_passes: Option<bool>,
}

/// What one run leaves at each checkpoint.
struct Snapshot {
    weights: Tensor,
    loss: f64,
    q: Tensor,
}

/// Scales every entry of every variable by 1 ± 2⁻²⁴ (signs from `seed`, the same for the online and
/// target networks, so the target stays a copy).
fn perturb(l: &Learner, seed: i64) {
    tch::no_grad(|| {
        for vs in [l.online_vars(), l.target_vars()] {
            let vars: std::collections::BTreeMap<String, Tensor> = vs.variables().into_iter().collect();
            // xorshift64: the same signs for both networks' variable of one name.
            let mut x = (seed as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
            for t in vars.values() {
                let signs: Vec<f64> = (0..t.numel())
                    .map(|_| {
                        x ^= x << 13;
                        x ^= x >> 7;
                        x ^= x << 17;
                        if x >> 63 == 1 { 1.0 } else { -1.0 }
                    })
                    .collect();
                let f = Tensor::from_slice(&signs).reshape(t.size()) * 2f64.powi(-24) + 1.0;
                let mut t = t.shallow_clone();
                let _ = t.g_mul_(&f.to_kind(t.kind()).to_device(t.device()));
            }
        }
    });
}

fn run(
    cfg: &Config,
    perturbed: bool,
    stream: u64,
    spec: &ChaosSpec,
    held: &transport::wire::Batch,
) -> Result<Vec<Snapshot>, TrainError> {
    let mut l = Learner::new(cfg, tch::Device::Cpu)?;
    if perturbed {
        perturb(&l, 7_919 * (stream as i64 + 1));
    }
    let obs = l.inputs(&held.obs, &held.obs_num_points, held.len())?;
    let last = spec.checkpoints.last().copied().unwrap_or(0);
    let mut out = Vec::with_capacity(spec.checkpoints.len());
    for u in 1..=last {
        let batch = synthetic_batch(cfg, spec.batch, stream.wrapping_mul(1_000_003).wrapping_add(u));
        let stats = l.update(&batch)?;
        if spec.checkpoints.contains(&u) {
            let weights = Tensor::cat(
                &l.online_vars()
                    .variables()
                    .into_iter()
                    .collect::<std::collections::BTreeMap<_, _>>()
                    .values()
                    .map(|t| t.detach().to_kind(Kind::Double).reshape([-1]))
                    .collect::<Vec<_>>(),
                0,
            );
            let q = Tensor::from_slice2(&l.q_values(&obs)?).to_kind(Kind::Double);
            out.push(Snapshot { weights, loss: stats.loss(), q });
        }
    }
    Ok(out)
}

fn drift(x: &Snapshot, r: &Snapshot) -> Drift {
    let norm = |t: &Tensor| t.norm().double_value(&[]);
    let agree = x.q.argmax(-1, false).eq_tensor(&r.q.argmax(-1, false)).to_kind(Kind::Double).mean(Kind::Double);
    Drift {
        weight_distance: norm(&(&x.weights - &r.weights)) / norm(&r.weights).max(1e-300),
        loss_gap: (x.loss - r.loss).abs() / r.loss.abs().max(1e-12),
        greedy_agreement: agree.double_value(&[]),
        q_rmse: (&x.q - &r.q).square().mean(Kind::Double).sqrt().double_value(&[]),
    }
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    let n = v.len();
    if n == 0 {
        0.0
    } else if n % 2 == 1 {
        v[n / 2]
    } else {
        (v[n / 2 - 1] + v[n / 2]) / 2.0
    }
}

fn summarise(updates: u64, streams: Vec<Drift>) -> CheckpointDrift {
    let col = |f: fn(&Drift) -> f64| streams.iter().map(f).collect::<Vec<f64>>();
    CheckpointDrift {
        updates,
        median_weight_distance: median(col(|d| d.weight_distance)),
        max_weight_distance: col(|d| d.weight_distance).into_iter().fold(0.0, f64::max),
        median_loss_gap: median(col(|d| d.loss_gap)),
        median_greedy_agreement: median(col(|d| d.greedy_agreement)),
        median_q_rmse: median(col(|d| d.q_rmse)),
        streams,
    }
}

/// Runs the envelope for `cfg` (and `candidate`, a config with its overrides, if given), calling
/// `progress` after each run.
pub fn chaos(
    cfg: &Config,
    candidate: Option<(&Config, Vec<String>)>,
    spec: &ChaosSpec,
    mut progress: impl FnMut(),
) -> Result<ChaosReport, TrainError> {
    if spec.checkpoints.is_empty() || spec.checkpoints.windows(2).any(|w| w[0] >= w[1]) || spec.checkpoints[0] == 0 {
        return Err(TrainError::Batch(format!("checkpoints must ascend from 1: {:?}", spec.checkpoints)));
    }
    let held = synthetic_batch(cfg, spec.held_out, u64::MAX / 3);
    let (mut rounding, mut cand) = (vec![Vec::new(); spec.checkpoints.len()], vec![Vec::new(); spec.checkpoints.len()]);
    for s in 0..spec.streams {
        let r = run(cfg, false, s, spec, &held)?;
        progress();
        let r2 = run(cfg, true, s, spec, &held)?;
        progress();
        for (i, (x, y)) in r2.iter().zip(&r).enumerate() {
            rounding[i].push(drift(x, y));
        }
        if let Some((c, _)) = &candidate {
            let rc = run(c, false, s, spec, &held)?;
            progress();
            for (i, (x, y)) in rc.iter().zip(&r).enumerate() {
                cand[i].push(drift(x, y));
            }
        }
    }
    let rounding: Vec<CheckpointDrift> = spec.checkpoints.iter().zip(rounding).map(|(&u, d)| summarise(u, d)).collect();
    let candidate_drift: Vec<CheckpointDrift> = if candidate.is_some() {
        spec.checkpoints.iter().zip(cand).map(|(&u, d)| summarise(u, d)).collect()
    } else {
        Vec::new()
    };
    let candidate_passes = candidate.as_ref().map(|_| {
        candidate_drift.iter().zip(&rounding).all(|(c, r)| {
            c.median_weight_distance <= 1.5 * r.median_weight_distance
                && c.max_weight_distance <= 2.0 * r.max_weight_distance
        })
    });
    Ok(ChaosReport {
        net: cfg.network.name.to_string(),
        streams: spec.streams,
        batch: spec.batch,
        held_out: spec.held_out,
        rounding,
        candidate: candidate.map(|(_, sets)| sets),
        candidate_drift,
        candidate_passes,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use common::config::Preset;

    #[test]
    fn rounding_drifts_and_a_candidate_with_the_same_maths_does_not() {
        let _torch = crate::torch_test_lock();
        let sets = ["learner.overlap_next=false".to_string()];
        let cfg = Config::resolve(Preset::Cpu, None, &sets).expect("config");
        // A candidate whose override does not touch the maths: its runs are R's, bit for bit.
        let same =
            Config::resolve(Preset::Cpu, None, &[sets[0].clone(), "learner.log_every=7".into()]).expect("config");
        let spec = ChaosSpec { streams: 1, checkpoints: vec![1, 3], batch: 4, held_out: 4 };
        let mut runs = 0;
        let r = chaos(&cfg, Some((&same, vec!["learner.log_every=7".into()])), &spec, || runs += 1).expect("chaos");
        assert_eq!(runs, 3);
        assert_eq!(r.rounding.len(), 2);
        let last = &r.rounding[1];
        assert!(last.max_weight_distance > 0.0 && last.max_weight_distance < 1e-2, "{last:?}");
        assert!(r.candidate_drift.iter().all(|c| c.max_weight_distance == 0.0 && c.median_q_rmse == 0.0));
        assert_eq!(r.candidate_passes, Some(true));
        let bad = ChaosSpec { checkpoints: vec![3, 1], ..spec };
        assert!(chaos(&cfg, None, &bad, || ()).is_err());
    }
}
