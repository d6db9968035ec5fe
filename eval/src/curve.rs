//! The validation curve of a training run (`actor curve`): its plain greedy policy at several of
//! its checkpoints, each paired with the one-step greedy oracle on the same validation trials —
//! how the policy that would ship improved with updates (issue 27: each shipped model comes with
//! its validation curve). The training curve (`plot`, Fig. 3 left) shows ε-greedy returns instead,
//! which loops broken by ε make look better than the policy is.
//!
//! - **Checkpoints**: every intact checkpoint of the run (CRC and fingerprint checked; a bad one is
//!   skipped with a warning), sorted by updates; `points` of them evenly spaced in that order, the
//!   first and the newest always among them. A run keeps `learner.keep_checkpoints` of them (one
//!   every `learner.checkpoint_minutes`): a run meant for a curve sets it high enough.
//! - **Evaluation**: the oracle's trials are played once; each checkpoint's plain greedy trials
//!   (no lookahead) are paired with them and summarised by [`evaluate::summarise`], so each point
//!   is, number for number, what `actor evaluate --checkpoint C --policies rl,greedy
//!   --no-lookahead` prints for that checkpoint.
//! - **Seeds**: validation seeds only. A curve looks at many checkpoints, and a test seed is looked
//!   at once per final model (`common::seeds`).
//! - **Outputs** (`--out`, default `RUN_DIR/curve-<seed>`): `validation_curve.csv` (one row per
//!   checkpoint), `validation_curve.json` ([`Curve`]), `validation_curve.{png,svg}` and every
//!   checkpoint's evaluation as `evaluations/ckpt-<updates>.json`; each file written atomically.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::evaluate::{self, EvalError, Evaluation, PairedSummary, Plan, PolicyKind, Source, TrialResult};
use crate::figures::{self, FigureError};
use sim::policy::Revisits;

/// Why a curve could not be made.
#[derive(Debug, thiserror::Error)]
pub enum CurveError {
    /// An evaluation failed.
    #[error(transparent)]
    Eval(#[from] EvalError),
    /// The figure could not be written.
    #[error(transparent)]
    Figure(#[from] FigureError),
    /// The run has no usable checkpoint.
    #[error("run {dir}: no intact checkpoint in {dir}/checkpoints{reasons}")]
    NoCheckpoints {
        /// The run directory.
        dir: PathBuf,
        /// Why each checkpoint was skipped, one per line (empty when there was none).
        reasons: String,
    },
    /// Two checkpoints of the run carry different configs (another problem or network).
    #[error("run {dir}: checkpoints {a} and {b} carry different configs ({fa} and {fb}); a curve needs one config")]
    MixedConfigs {
        /// The run directory.
        dir: PathBuf,
        /// The first checkpoint.
        a: PathBuf,
        /// Its config fingerprint.
        fa: String,
        /// The other checkpoint.
        b: PathBuf,
        /// Its config fingerprint.
        fb: String,
    },
    /// Bad arguments (a test seed, fewer than 2 trials or points).
    #[error("{0}")]
    Usage(String),
    /// An I/O error, with its file.
    #[error(transparent)]
    Io(#[from] common::error::PathIo),
}

/// What to evaluate.
#[derive(Debug, Clone)]
pub struct CurvePlan {
    /// Paired trials per checkpoint (and for the oracle).
    pub trials: u64,
    /// The validation seed.
    pub seed: u64,
    /// How many checkpoints, at most.
    pub points: usize,
    /// Worker processes per evaluation.
    pub processes: usize,
}

/// The oracle's result on the curve's trials.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OracleLine {
    /// Mean true-label return.
    pub mean_return: f64,
    /// Lower bound of its 95 % CI.
    pub ci95_low: f64,
    /// Upper bound of its 95 % CI.
    pub ci95_high: f64,
    /// Fraction of its steps from an already visited state.
    pub revisit_share: f64,
}

/// One checkpoint on the curve.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CurvePoint {
    /// Learner updates at the checkpoint.
    pub updates: u64,
    /// The checkpoint directory.
    pub checkpoint: String,
    /// Plain greedy's mean true-label return.
    pub mean_return: f64,
    /// Lower bound of its 95 % CI.
    pub ci95_low: f64,
    /// Upper bound of its 95 % CI.
    pub ci95_high: f64,
    /// Its mean return under the labels that paid it (equal with oracle labels).
    pub learned_mean_return: f64,
    /// Fraction of its steps from a state already visited in the same trial.
    pub revisit_share: f64,
    /// Fraction of its steps that rotate (either way).
    pub rotation_share: f64,
    /// Mean illegal choices per trial (collision-free: replaced by the next legal action).
    pub mean_collisions: f64,
    /// Paired against the oracle on the same trials (`paired.rl_vs_greedy`).
    pub rl_vs_greedy: PairedSummary,
}

/// A run's validation curve (`validation_curve.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Curve {
    /// The run directory.
    pub run_dir: String,
    /// The validation seed.
    pub seed: u64,
    /// Paired trials per point.
    pub trials: u64,
    /// The network's name.
    pub network: String,
    /// The run's config fingerprint (as [`Evaluation::config_fingerprint`]).
    pub config_fingerprint: String,
    /// Intact checkpoints the run had; `points` holds the chosen ones.
    pub checkpoints_available: usize,
    /// The oracle on the same trials.
    pub oracle: OracleLine,
    /// One per chosen checkpoint, by increasing updates.
    pub points: Vec<CurvePoint>,
    /// The commit, tree state and machine load it was made with.
    pub provenance: Option<common::provenance::Provenance>,
}

/// Indices of `points` of `n` items evenly spaced, the first and the last included (all of them
/// when `n <= points`).
pub fn spaced(n: usize, points: usize) -> Vec<usize> {
    if n <= points || points < 2 {
        return if points == 1 && n > 0 { vec![n - 1] } else { (0..n).collect() };
    }
    let mut out: Vec<usize> = (0..points).map(|k| (k * (n - 1) + (points - 1) / 2) / (points - 1)).collect();
    out.dedup();
    out
}

/// The run's intact checkpoints, by increasing updates, and the reasons others were skipped.
pub fn checkpoints(run_dir: &Path) -> (Vec<Source>, Vec<String>) {
    let mut good = Vec::new();
    let mut skipped = Vec::new();
    for checkpoint in Source::in_run(run_dir) {
        match checkpoint {
            Ok(s) => good.push(s),
            Err(e) => skipped.push(format!("  - {e}")),
        }
    }
    good.sort_by_key(|s| s.updates);
    (good, skipped)
}

/// Evaluates the chosen checkpoints of the run in `run_dir` (see the module doc); `progress` sees
/// each finished trial with the index of the evaluation it belongs to (0: the oracle, k: the k-th
/// checkpoint) and the number of evaluations.
pub fn run(
    exe: &Path,
    run_dir: &Path,
    plan: &CurvePlan,
    mut progress: impl FnMut(usize, usize, &TrialResult),
) -> Result<(Curve, Vec<Evaluation>), CurveError> {
    if common::seeds::is_test(plan.seed) {
        return Err(CurveError::Usage(format!(
            "seed {} is a test seed: a curve looks at many checkpoints, and a test seed is looked at once per final model (use a validation seed, e.g. {})",
            plan.seed,
            common::seeds::VALIDATION_SEEDS[0]
        )));
    }
    if plan.trials < 2 {
        return Err(CurveError::Usage(format!("--trials must be at least 2, got {}", plan.trials)));
    }
    if plan.points < 2 {
        return Err(CurveError::Usage(format!("--points must be at least 2, got {}", plan.points)));
    }
    let (all, skipped) = checkpoints(run_dir);
    if all.is_empty() {
        return Err(CurveError::NoCheckpoints {
            dir: run_dir.to_path_buf(),
            reasons: if skipped.is_empty() { String::new() } else { format!(":\n{}", skipped.join("\n")) },
        });
    }
    let chosen: Vec<&Source> = spaced(all.len(), plan.points).into_iter().map(|i| &all[i]).collect();
    let first = chosen[0];
    let fp = evaluate::config_fingerprint(&first.cfg);
    for s in &chosen[1..] {
        let f = evaluate::config_fingerprint(&s.cfg);
        if f != fp {
            return Err(CurveError::MixedConfigs {
                dir: run_dir.to_path_buf(),
                a: first.checkpoint.clone(),
                fa: fp,
                b: s.checkpoint.clone(),
                fb: f,
            });
        }
    }
    let cfg = &first.cfg;
    let mut prov = common::provenance::Provenance::now(cfg.preset.name(), None, &[], None);
    let base = Plan {
        trials: plan.trials,
        seed: plan.seed,
        policies: vec![],
        lookahead: false,
        revisits: Revisits::Allow,
        epsilon: 0.0,
    };
    let total = chosen.len() + 1;
    let oracle_plan = Plan { policies: vec![PolicyKind::Greedy], ..base.clone() };
    let oracle = evaluate::run_parallel(exe, None, cfg, &oracle_plan, plan.processes, |r| progress(0, total, r))?;
    let both = Plan { policies: vec![PolicyKind::Rl, PolicyKind::Greedy], ..base.clone() };
    let rl_plan = Plan { policies: vec![PolicyKind::Rl], ..base };
    let mut evals = Vec::new();
    let mut points = Vec::new();
    for (k, s) in chosen.iter().enumerate() {
        let t = std::time::Instant::now();
        let mut results =
            evaluate::run_parallel(exe, Some(s), cfg, &rl_plan, plan.processes, |r| progress(k + 1, total, r))?;
        results.extend(oracle.iter().cloned());
        results.sort_by_key(|r| (r.policy, r.trial));
        let workers = plan.processes.max(1).min(plan.trials as usize);
        let eval = evaluate::summarise(Some(s), cfg, &both, &results, workers, t.elapsed().as_secs_f64());
        let rl = &eval.policies[PolicyKind::Rl.name()];
        let rotation_share =
            eval.diagnostics.as_ref().map_or(f64::NAN, |d| d.action_fractions[4] + d.action_fractions[5]);
        let paired = eval.paired.get("rl_vs_greedy").cloned().ok_or_else(|| {
            CurveError::Usage(format!("{}: no paired comparison (fewer than 2 trials?)", s.checkpoint.display()))
        })?;
        points.push(CurvePoint {
            updates: s.updates,
            checkpoint: s.checkpoint.display().to_string(),
            mean_return: rl.mean_return,
            ci95_low: rl.ci95_low,
            ci95_high: rl.ci95_high,
            learned_mean_return: rl.learned_mean_return,
            revisit_share: rl.revisit_share,
            rotation_share,
            mean_collisions: rl.mean_collisions,
            rl_vs_greedy: paired,
        });
        evals.push(eval);
    }
    let g = evals[0].policies[PolicyKind::Greedy.name()].clone();
    prov.finish();
    let curve = Curve {
        run_dir: run_dir.display().to_string(),
        seed: plan.seed,
        trials: plan.trials,
        network: cfg.network.name.to_string(),
        config_fingerprint: fp,
        checkpoints_available: all.len(),
        oracle: OracleLine {
            mean_return: g.mean_return,
            ci95_low: g.ci95_low,
            ci95_high: g.ci95_high,
            revisit_share: g.revisit_share,
        },
        points,
        provenance: Some(prov),
    };
    Ok((curve, evals))
}

/// The curve as CSV: one row per checkpoint.
pub fn csv(curve: &Curve) -> String {
    let mut s = String::from(
        "updates,mean_return,ci95_low,ci95_high,learned_mean_return,oracle_mean_return,rl_minus_oracle,diff_ci95_low,diff_ci95_high,t_test_p,wilcoxon_p,variance_ratio,revisit_share,rotation_share,mean_collisions,checkpoint\n",
    );
    for p in &curve.points {
        let d = &p.rl_vs_greedy;
        s.push_str(&format!(
            "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}\n",
            p.updates,
            p.mean_return,
            p.ci95_low,
            p.ci95_high,
            p.learned_mean_return,
            curve.oracle.mean_return,
            d.mean_difference,
            d.ci95_low,
            d.ci95_high,
            d.t_test_p,
            d.wilcoxon_p,
            d.variance_ratio,
            p.revisit_share,
            p.rotation_share,
            p.mean_collisions,
            p.checkpoint
        ));
    }
    s
}

/// A table for the terminal.
pub fn table(curve: &Curve) -> String {
    let mut s = format!(
        "validation curve of {} ({}), seed {}, {} paired trials per point; oracle {:.1} [{:.1}, {:.1}]\n",
        curve.run_dir,
        curve.network,
        curve.seed,
        curve.trials,
        curve.oracle.mean_return,
        curve.oracle.ci95_low,
        curve.oracle.ci95_high
    );
    s.push_str(&format!(
        "{:>9}  {:>22}  {:>26}  {:>9}  {:>8}  {:>9}\n",
        "updates", "plain greedy [95% CI]", "rl − oracle [95% CI]", "p (t)", "revisits", "rotations"
    ));
    for p in &curve.points {
        let d = &p.rl_vs_greedy;
        s.push_str(&format!(
            "{:>9}  {:>7.1} [{:>5.1}, {:>5.1}]  {:>+7.1} [{:>+6.1}, {:>+6.1}]  {:>9.2e}  {:>7.1}%  {:>8.1}%\n",
            p.updates,
            p.mean_return,
            p.ci95_low,
            p.ci95_high,
            d.mean_difference,
            d.ci95_low,
            d.ci95_high,
            d.t_test_p,
            100.0 * p.revisit_share,
            100.0 * p.rotation_share
        ));
    }
    s
}

/// Writes the curve's files into `dir` (see the module doc); returns the figure's paths.
pub fn write(dir: &Path, curve: &Curve, evals: &[Evaluation]) -> Result<Vec<PathBuf>, CurveError> {
    let io = |path: &Path| common::error::at::<CurveError>(path);
    let each = dir.join("evaluations");
    std::fs::create_dir_all(&each).map_err(io(&each))?;
    for e in evals {
        let p = each.join(format!("ckpt-{:012}.json", e.updates.unwrap_or(0)));
        let json = serde_json::to_string_pretty(e).expect("evaluation serializes");
        common::run::write_atomic(&p, json.as_bytes()).map_err(io(&p))?;
    }
    let p = dir.join("validation_curve.csv");
    common::run::write_atomic(&p, csv(curve).as_bytes()).map_err(io(&p))?;
    let p = dir.join("validation_curve.json");
    let json = serde_json::to_string_pretty(curve).expect("curve serializes");
    common::run::write_atomic(&p, json.as_bytes()).map_err(io(&p))?;
    Ok(figures::save(&figures::ValidationCurve { curve }, &dir.join("validation_curve"))?)
}

#[cfg(test)]
mod tests {
    use super::spaced;

    #[test]
    fn spaced_keeps_the_ends_and_spreads_the_rest() {
        assert_eq!(spaced(0, 5), Vec::<usize>::new());
        assert_eq!(spaced(3, 5), vec![0, 1, 2]);
        assert_eq!(spaced(5, 5), vec![0, 1, 2, 3, 4]);
        assert_eq!(spaced(10, 2), vec![0, 9]);
        assert_eq!(spaced(11, 3), vec![0, 5, 10]);
        assert_eq!(spaced(60, 10), vec![0, 7, 13, 20, 26, 33, 39, 46, 52, 59]);
        for n in 1..80 {
            for p in 2..12 {
                let s = spaced(n, p);
                assert_eq!(s.len(), n.min(p), "n {n} p {p}: {s:?}");
                assert_eq!(s[0], 0);
                assert_eq!(*s.last().unwrap(), n - 1);
                assert!(s.windows(2).all(|w| w[0] < w[1]), "n {n} p {p}: {s:?}");
            }
        }
    }
}
