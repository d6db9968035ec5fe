//! What an evaluation writes: `trials.csv` and `evaluation.json` ([`write_outputs`]), and the
//! final clouds of chosen trials as PLY ([`write_final_clouds`]).

use std::path::{Path, PathBuf};

use common::config::Config;

use super::{EvalError, Evaluation, Plan, PolicyKind, Source, TrialResult, run_trial};

/// Writes `DIR/trials.csv` (one row per policy and trial: return, coverage, collisions, then the
/// cumulative reward after each step) and `DIR/evaluation.json`.
pub fn write_outputs(dir: &Path, eval: &Evaluation, results: &[TrialResult]) -> Result<(), EvalError> {
    let io = |path: &Path| common::error::at::<EvalError>(path);
    std::fs::create_dir_all(dir).map_err(io(dir))?;
    let steps = eval.episode_steps as usize;
    let mut csv = String::from("policy,trial,seed,return,coverage,collisions,steps,target_points");
    for k in 1..=steps {
        csv.push_str(&format!(",step_{k}"));
    }
    csv.push('\n');
    let mut sorted: Vec<&TrialResult> = results.iter().collect();
    sorted.sort_by_key(|r| (r.policy, r.trial));
    for r in sorted {
        csv.push_str(&format!(
            "{},{},{},{},{},{},{},{}",
            r.policy.name(),
            r.trial,
            r.seed,
            r.episode_return,
            r.coverage,
            r.collisions,
            r.steps,
            r.target_points
        ));
        for c in &r.cumulative {
            csv.push_str(&format!(",{c}"));
        }
        csv.push('\n');
    }
    let p = dir.join("trials.csv");
    common::run::write_atomic(&p, csv.as_bytes()).map_err(io(&p))?;
    let p = dir.join("evaluation.json");
    let json = serde_json::to_string_pretty(eval).expect("evaluation serializes");
    common::run::write_atomic(&p, json.as_bytes()).map_err(io(&p))?;
    Ok(())
}

/// Writes trial 0's final cloud of each policy of `plan` as a TensorBoard mesh summary into
/// `DIR/tensorboard/` (`final_cloud/<policy>`: the episode's world-frame cloud, targets red and
/// background grey as in the PLY files; `path/<policy>`: the cells visited, green at the start to
/// red at the end, at the sensor's height), replaying trial 0 in this process. `tensorboard
/// --logdir DIR/tensorboard` shows them in the mesh dashboard. Returns the event file's folder.
pub fn write_final_clouds(
    dir: &Path,
    source: Option<&Source>,
    cfg: &Config,
    plan: &Plan,
) -> Result<PathBuf, EvalError> {
    let tb = dir.join("tensorboard");
    let io = |path: &Path| common::error::at::<EvalError>(path);
    let mut env = actor::labeler::env_from_config(cfg)?;
    let loaded = match source {
        Some(s) if plan.policies.contains(&PolicyKind::Rl) => Some(s.load()?),
        _ => None,
    };
    let net = loaded.as_ref().map(|(_, n)| n);
    let mut w = common::metrics::EventWriter::create(&tb, "evaluate").map_err(io(&tb))?;
    for &p in &plan.policies {
        let r = run_trial(&mut env, cfg, p, net, plan, 0)?;
        let c = env.cloud();
        let colours: Vec<[u8; 3]> = c
            .labels()
            .iter()
            .map(|&l| if l == common::cloud::LABEL_TARGET { [230, 40, 40] } else { [160, 160, 160] })
            .collect();
        let what = format!(
            "{} on trial 0 (seed {}): return {:.2}, {} target points of {}",
            p.name(),
            r.seed,
            r.episode_return,
            r.target_points,
            c.len()
        );
        w.mesh(&format!("final_cloud/{}", p.name()), 0, c.points(), &colours, &what).map_err(io(&tb))?;
        let path = env.trajectory();
        let z = cfg.sensor.mount_height;
        let points: Vec<[f32; 3]> = path.iter().map(|q| [q.cell[0] as f32 + 0.5, q.cell[1] as f32 + 0.5, z]).collect();
        let last = path.len().saturating_sub(1).max(1) as f32;
        let colours: Vec<[u8; 3]> = (0..path.len())
            .map(|i| {
                let f = i as f32 / last;
                [(220.0 * f) as u8, (170.0 * (1.0 - f)) as u8, 0]
            })
            .collect();
        w.mesh(&format!("path/{}", p.name()), 0, &points, &colours, &format!("{}: the cells visited", p.name()))
            .map_err(io(&tb))?;
    }
    w.flush().map_err(io(&tb))?;
    Ok(tb)
}
