//! Trials: where each starts ([`Start`]), one trial of one policy ([`run_trial`]), a plan's trials
//! in this process ([`run_trials`]) or spread over worker processes ([`run_parallel`], the JSON-line
//! protocol of [`write_line`]).

use std::path::Path;
use std::process::{Command, Stdio};

use serde::{Deserialize, Serialize};

use common::config::Config;

use actor::qpolicy::{QDiagnostics, QPolicy};
use common::seeds::episode_seed;
use sim::env::Env;
use sim::policy::{EpsilonPolicy, GreedyPolicy, Policy, RandomPolicy, Revisits};
use sim::simulate;

use super::{EvalError, PolicyKind, Source};

/// Where trial `i` started (what makes trials paired).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Start {
    /// The start cell.
    pub cell: [u32; 2],
    /// The start yaw in quarter turns.
    pub yaw: u8,
    /// The targets' footprint centres.
    pub targets: Vec<[f32; 2]>,
    /// Points in the first observation.
    pub initial_points: usize,
}

/// One policy's trial.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrialResult {
    /// The policy.
    pub policy: PolicyKind,
    /// Trial index.
    pub trial: u64,
    /// The trial's environment seed.
    pub seed: u64,
    /// The return under ground-truth labels: what every policy is scored by.
    pub episode_return: f64,
    /// The return as the config's labeler counts it (equals `episode_return` with `reward.labels
    /// = "oracle"`; with the discriminator, what the agent would have been paid).
    pub learned_return: f64,
    /// The revisit rule the policy used (`allow` or `avoid`; the random policy has none: `allow`).
    pub revisits: Revisits,
    /// Steps taken from a state (pose and cloud) already visited in the trial.
    pub revisit_steps: u32,
    /// Steps where the revisit rule chose another action than plain greedy.
    pub loop_breaks: u32,
    /// Steps the evaluation ε took (a random legal action instead of the policy's).
    #[serde(default)]
    pub epsilon_steps: u32,
    /// Fraction of the targets' surface voxels seen at the end.
    pub coverage: f64,
    /// Illegal actions the policy chose: for `rl`, steps whose highest-Q action was blocked (the
    /// collision-free rule then took the best legal one); the baselines choose among legal actions.
    pub collisions: u32,
    /// Legal steps taken.
    pub steps: u32,
    /// Target points in the final cloud.
    pub target_points: usize,
    /// The start state.
    pub start: Start,
    /// Cumulative ground-truth-label reward after each step `1..=env.episode_steps` (the last
    /// value repeated when an episode ends early).
    pub cumulative: Vec<f64>,
    /// What the Q-values said (for `rl`).
    pub diagnostics: Option<QDiagnostics>,
}

/// Which stream of a trial seed the evaluation ε's coins come from (the policies' own streams are
/// `1 + kind`, see [`PolicyKind::stream_seed`]).
const EPSILON_STREAM: u64 = 100;

/// Runs trial `trial` of `policy` (the network for `rl`) under `plan`'s seed and rules.
pub fn run_trial(
    env: &mut Env,
    cfg: &Config,
    policy: PolicyKind,
    net: Option<&nets::Network>,
    plan: &Plan,
    trial: u64,
) -> Result<TrialResult, EvalError> {
    let ts = episode_seed(plan.seed, trial);
    let steps = cfg.env.episode_steps as usize;
    let mut cumulative = Vec::with_capacity(steps);
    let mut record = |env: &Env| cumulative.push(env.stats().oracle_return);
    // The evaluation ε's coins: one stream per trial, the same for every policy.
    let coins = episode_seed(ts, EPSILON_STREAM);
    let mut epsilon_steps = 0;
    let mut play = |p: &mut dyn Policy, env: &mut Env, record: &mut dyn FnMut(&Env)| {
        let mut e = EpsilonPolicy::new(p, plan.epsilon, coins);
        let r = simulate::run_episode_with(env, &mut e, trial, ts, |env, _| record(env));
        epsilon_steps = e.random_steps;
        r
    };
    let (r, diagnostics, collisions, loop_breaks) = match policy {
        PolicyKind::Rl => {
            let net = net.ok_or_else(|| EvalError::Usage("the rl policy needs a checkpoint".into()))?;
            let mut q = QPolicy::new(net, cfg.cloud.max_points, cfg.rainbow.gamma, plan.lookahead, plan.revisits);
            let r = play(&mut q, env, &mut record);
            if let Some(e) = q.error.take() {
                return Err(e.into());
            }
            let blocked = q.blocked_choices;
            let breaks = q.diagnostics.loop_breaks.0 as u32;
            (r, Some(q.diagnostics), blocked, breaks)
        }
        PolicyKind::Greedy | PolicyKind::GreedyFirst | PolicyKind::GreedyAuthors => {
            let ties = policy.ties().expect("an oracle");
            let mut p = GreedyPolicy::with_rules(PolicyKind::Greedy.stream_seed(ts), plan.revisits, ties);
            let r = play(&mut p, env, &mut record);
            (r, None, 0, p.loop_breaks())
        }
        PolicyKind::Random => {
            let mut p = RandomPolicy::new(policy.stream_seed(ts));
            (play(&mut p, env, &mut record), None, 0, 0)
        }
    };
    // The start pose is the trajectory's first; the first observation's size comes from a fresh
    // reset (the episode has moved on since).
    let p = env.trajectory()[0];
    let mut fresh = env.clone();
    fresh.reset(ts);
    let start = Start {
        cell: p.cell,
        yaw: p.yaw,
        targets: env.scene().targets.iter().map(|t| t.centre()).collect(),
        initial_points: fresh.cloud().len(),
    };
    let last = cumulative.last().copied().unwrap_or(0.0);
    cumulative.resize(steps, last);
    Ok(TrialResult {
        policy,
        trial,
        seed: ts,
        episode_return: env.stats().oracle_return,
        learned_return: r.episode_return,
        revisits: if policy == PolicyKind::Random { Revisits::Allow } else { plan.revisits },
        revisit_steps: env.stats().revisit_steps,
        loop_breaks,
        epsilon_steps,
        coverage: r.final_coverage,
        collisions: collisions + r.collisions,
        steps: r.steps,
        target_points: r.final_target_points,
        start,
        cumulative,
        diagnostics,
    })
}

/// What to evaluate.
#[derive(Debug, Clone)]
pub struct Plan {
    /// Number of trials per policy.
    pub trials: u64,
    /// The evaluation seed (trial seeds derive from it).
    pub seed: u64,
    /// Which policies.
    pub policies: Vec<PolicyKind>,
    /// Record oracle agreement for `rl` (one scan per legal action per step).
    pub lookahead: bool,
    /// What `rl` and the oracle do on returning to a state they were in before (plain greedy, the
    /// default and the headline, or revisit-free, an ablation).
    pub revisits: Revisits,
    /// The evaluation ε, applied alike to every policy (0, the headline: none; see
    /// [`EpsilonPolicy`]).
    pub epsilon: f64,
}

/// Runs the trials `trials` of every policy of `plan` in this process, calling `done` after each.
pub fn run_trials(
    source: Option<&Source>,
    cfg: &Config,
    plan: &Plan,
    trials: &[u64],
    mut done: impl FnMut(&TrialResult),
) -> Result<Vec<TrialResult>, EvalError> {
    let loaded = match (plan.policies.contains(&PolicyKind::Rl), source) {
        (true, Some(s)) => Some(s.load()?),
        (true, None) => return Err(EvalError::Usage("the rl policy needs a checkpoint".into())),
        (false, _) => None,
    };
    let net = loaded.as_ref().map(|(_, n)| n);
    let mut env = actor::labeler::env_from_config(cfg)?;
    let mut out = Vec::new();
    for &i in trials {
        for &p in &plan.policies {
            let r = run_trial(&mut env, cfg, p, net, plan, i)?;
            done(&r);
            out.push(r);
        }
    }
    Ok(out)
}

/// Runs every trial of `plan` over `processes` worker processes of the `actor` binary `exe`
/// (`actor evaluate-worker`); `processes <= 1` runs them here. `done` sees each finished trial.
pub fn run_parallel(
    exe: &Path,
    source: Option<&Source>,
    cfg: &Config,
    plan: &Plan,
    processes: usize,
    mut done: impl FnMut(&TrialResult),
) -> Result<Vec<TrialResult>, EvalError> {
    let all: Vec<u64> = (0..plan.trials).collect();
    if processes <= 1 || plan.trials <= 1 {
        if source.is_some() && plan.policies.contains(&PolicyKind::Rl) {
            tch::set_num_threads(1);
        }
        return run_trials(source, cfg, plan, &all, done);
    }
    let p = processes.min(plan.trials as usize);
    let policies = plan.policies.iter().map(|p| p.name()).collect::<Vec<_>>().join(",");
    let mut children = Vec::new();
    for w in 0..p {
        let mine: Vec<String> = all.iter().filter(|&&i| i as usize % p == w).map(|i| i.to_string()).collect();
        let mut cmd = Command::new(exe);
        cmd.arg("evaluate-worker").args([
            "--seed",
            &plan.seed.to_string(),
            "--policies",
            &policies,
            "--trials",
            &mine.join(","),
        ]);
        match source {
            Some(s) => {
                cmd.arg("--checkpoint").arg(&s.checkpoint).arg("--config-file").arg(&s.config_path);
            }
            None => {
                cmd.arg("--config-toml").arg(cfg.to_toml());
            }
        }
        if !plan.lookahead {
            cmd.arg("--no-lookahead");
        }
        cmd.args(["--revisits", plan.revisits.name()]);
        cmd.args(["--epsilon", &plan.epsilon.to_string()]);
        cmd.stdout(Stdio::piped()).stderr(Stdio::piped());
        let child = cmd
            .spawn()
            .map_err(|e| EvalError::Worker { worker: w, message: format!("cannot start {}: {e}", exe.display()) })?;
        children.push(child);
    }
    let mut results = Vec::new();
    actor::workers::stream_json_lines(
        children,
        |_, r: TrialResult| {
            done(&r);
            results.push(r);
            Ok(())
        },
        |worker, message| EvalError::Worker { worker, message },
    )?;
    let expected = plan.trials as usize * plan.policies.len();
    if results.len() != expected {
        return Err(EvalError::Worker {
            worker: 0,
            message: format!("{} results for {expected} trials", results.len()),
        });
    }
    results.sort_by_key(|r| (r.policy, r.trial));
    Ok(results)
}

/// Writes one trial result as a JSON line (the worker protocol).
pub fn write_line(out: &mut impl std::io::Write, r: &TrialResult) -> std::io::Result<()> {
    let mut line = serde_json::to_string(r).expect("trial serializes");
    line.push('\n');
    out.write_all(line.as_bytes())?;
    out.flush()
}
