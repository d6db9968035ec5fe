//! The paired evaluation of a checkpoint (paper §5, Fig. 3 right): its greedy policy against the
//! one-step greedy oracle and the random policy over the same trials, with confidence intervals and
//! paired significance tests — the instrument every claim about learning is measured with.
//!
//! - **Checkpoints**: a checkpoint directory carries the resolved config it was trained with
//!   (`config.toml`, CRC-checked like its tensors), so a copied-out checkpoint evaluates exactly as
//!   trained. [`Source::checkpoint`] opens one; [`Source::run_dir`] takes a run's newest good one
//!   (falling back past corrupt ones; checkpoints from before the config travelled with them use the
//!   run's `config.toml`). The network is loaded only when every variable is present with its shape.
//! - **Paired trials**: trial `i` of every policy starts from the same scene, targets and start pose:
//!   the environment is reset with [`common::seeds::episode_seed`]`(seed, i)`. The greedy oracle's tie-breaks and the
//!   random policy draw from streams seeded by that trial seed alone, so a trial's result depends on
//!   `--seed` and `i` only, never on how trials are spread over processes.
//! - **One episode loop**: every policy runs through [`sim::simulate::run_episode_with`], the loop
//!   of the baselines; the checkpoint acts through [`QPolicy`]: plain greedy by default (the legal
//!   action of largest Q, the paper's protocol). The revisit rule ([`Revisits::Avoid`]: of the
//!   legal actions least tried from a state the trial was in before, the best) is an ablation, and
//!   the oracle gets the same rule on its own ranking whenever the rl policy does.
//! - **Scoring**: every policy is scored by its **ground-truth-label return** (eq. 1 with the
//!   simulator's labels), whatever labeler paid the agent in training; with `reward.labels =
//!   "discriminator"` the learned-label return and its gap to the true one are reported beside
//!   it (an agent or oracle that profits from the discriminator's mistakes shows a positive gap).
//! - **Processes**: [`run_parallel`] spreads trials over worker processes (`actor evaluate-worker`,
//!   trial `i` to worker `i mod P`), each printing one JSON line per finished trial.
//! - **Statistics** ([`common::stats`]): per policy the mean return with its 95 % CI, best and worst,
//!   mean coverage and collisions, and per step the mean cumulative reward with its CI, best and
//!   worst; per pair (`rl_vs_greedy`, `rl_vs_random`) the mean difference, its CI, the paired
//!   t-test, the Wilcoxon signed-rank test and the verdict, plus the variance ratio with the
//!   Pitman–Morgan test for paired variances (the paper claims RL has lower variance than greedy).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Instant;

use serde::{Deserialize, Serialize};
use tch::{Device, nn::VarStore};

use common::config::{Config, ConfigError};
use common::stats;
use nets::checkpoint::{CONFIG_FILE, CheckpointStore, LoadError, network_fingerprint};

use crate::qpolicy::{QDiagnostics, QPolicy};
use common::seeds::episode_seed;
use sim::env::{Action, Env, EnvError};
use sim::policy::{EpsilonPolicy, GreedyPolicy, Policy, RandomPolicy, Revisits, TieRule};
use sim::simulate;

/// The policies an evaluation can run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum PolicyKind {
    /// The checkpoint's network, greedy in Q (ε = 0), collision-free; plain greedy unless
    /// `--revisits avoid` (see [`Revisits`]).
    Rl,
    /// The one-step oracle: the legal action of largest immediate reward (it sees the next
    /// observation in advance, so no real policy can be built like it), exact ties broken at
    /// random ([`TieRule::Random`]).
    Greedy,
    /// Uniformly random over the legal actions.
    Random,
    /// The one-step oracle with exact ties to the first in this project's action order
    /// ([`TieRule::First`]).
    #[serde(rename = "greedy_first")]
    #[value(name = "greedy_first", alias = "greedy-first")]
    GreedyFirst,
    /// The one-step oracle with exact ties to the first in the authors' ICSTCC-era order, mapped
    /// through the yaw ([`TieRule::Authors`]).
    #[serde(rename = "greedy_authors")]
    #[value(name = "greedy_authors", alias = "greedy-authors")]
    GreedyAuthors,
}

impl PolicyKind {
    /// All policies, in report order.
    pub const ALL: [PolicyKind; 5] =
        [PolicyKind::Rl, PolicyKind::Greedy, PolicyKind::GreedyFirst, PolicyKind::GreedyAuthors, PolicyKind::Random];

    /// The oracles, one per tie rule (random ties first: the stronger, the default).
    pub const ORACLES: [PolicyKind; 3] = [PolicyKind::Greedy, PolicyKind::GreedyFirst, PolicyKind::GreedyAuthors];

    /// The lowercase name used in JSON, CSV and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            PolicyKind::Rl => "rl",
            PolicyKind::Greedy => "greedy",
            PolicyKind::Random => "random",
            PolicyKind::GreedyFirst => "greedy_first",
            PolicyKind::GreedyAuthors => "greedy_authors",
        }
    }

    /// The oracle's tie rule (None for the other policies).
    pub fn ties(self) -> Option<TieRule> {
        match self {
            PolicyKind::Greedy => Some(TieRule::Random),
            PolicyKind::GreedyFirst => Some(TieRule::First),
            PolicyKind::GreedyAuthors => Some(TieRule::Authors),
            PolicyKind::Rl | PolicyKind::Random => None,
        }
    }

    /// The seed of this policy's own random stream in a trial seeded `trial_seed`.
    pub fn stream_seed(self, trial_seed: u64) -> u64 {
        episode_seed(trial_seed, 1 + self as u64)
    }
}

/// Why an evaluation failed.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    /// A checkpoint was refused (missing, corrupt, incompatible).
    #[error(transparent)]
    Checkpoint(#[from] LoadError),
    /// A config (the checkpoint's or the run's) did not parse or validate.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// A checkpoint directory has no config and no run config was given.
    #[error(
        "checkpoint {0} carries no {CONFIG_FILE} (written before checkpoints kept their config): evaluate it with --run-dir of its run"
    )]
    NoConfig(PathBuf),
    /// The checkpoint's tensors do not fit the network its config describes.
    #[error("checkpoint {dir}: file online.safetensors does not fit network {network}: {message}")]
    Mismatch {
        /// The checkpoint.
        dir: PathBuf,
        /// The network name of the config.
        network: String,
        /// What differs.
        message: String,
    },
    /// The environment could not be built.
    #[error(transparent)]
    Env(#[from] EnvError),
    /// The network failed.
    #[error(transparent)]
    Net(#[from] nets::NetError),
    /// A worker process failed.
    #[error("evaluation worker {worker}: {message}")]
    Worker {
        /// Worker index.
        worker: usize,
        /// What went wrong (its stderr's tail).
        message: String,
    },
    /// Bad arguments.
    #[error("{0}")]
    Usage(String),
    /// Writing an output failed.
    #[error("cannot write {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The error.
        source: std::io::Error,
    },
}

/// What is evaluated: a checkpoint directory and the config it was trained with.
#[derive(Debug, Clone)]
pub struct Source {
    /// The checkpoint directory.
    pub checkpoint: PathBuf,
    /// Its config.
    pub cfg: Config,
    /// Where the config came from: the checkpoint's own `config.toml`, or the run's.
    pub config_path: PathBuf,
    /// Learner updates at the checkpoint.
    pub updates: u64,
}

impl Source {
    /// The checkpoint in `dir`, with the config it carries; verified (every file's CRC, the
    /// fingerprint against the config).
    pub fn checkpoint(dir: &Path) -> Result<Source, EvalError> {
        Self::checkpoint_with(dir, None)
    }

    /// The checkpoint in `dir`, with its own config or, when it carries none, `fallback`.
    pub fn checkpoint_with(dir: &Path, fallback: Option<&Path>) -> Result<Source, EvalError> {
        if !dir.join("manifest.json").exists() {
            return Err(LoadError::Manifest {
                dir: dir.to_path_buf(),
                message: "no manifest.json: not a checkpoint directory".into(),
            }
            .into());
        }
        let (cfg, config_path) = match CheckpointStore::read_attachment(dir, CONFIG_FILE)? {
            Some(bytes) => {
                let path = dir.join(CONFIG_FILE);
                let text = String::from_utf8(bytes).map_err(|e| LoadError::Corrupt {
                    dir: dir.to_path_buf(),
                    file: CONFIG_FILE.into(),
                    message: e.to_string(),
                })?;
                (Config::from_toml_str(&text, &path)?, path)
            }
            None => match fallback {
                Some(p) => (Config::from_toml_file(p)?, p.to_path_buf()),
                None => return Err(EvalError::NoConfig(dir.to_path_buf())),
            },
        };
        let m = CheckpointStore::read_manifest(dir)?;
        Ok(Source { checkpoint: dir.to_path_buf(), cfg, config_path, updates: m.updates })
    }

    /// The newest checkpoint of the run in `run_dir` that is intact and fits its config; the ones
    /// skipped on the way are logged.
    pub fn run_dir(run_dir: &Path) -> Result<Source, EvalError> {
        let store = CheckpointStore::new(run_dir, 1);
        if store.list().is_empty() {
            return Err(LoadError::None(store.dir().to_path_buf()).into());
        }
        let mut reasons = Vec::new();
        for checkpoint in Self::in_run(run_dir) {
            match checkpoint {
                Ok(s) => return Ok(s),
                Err(e) => reasons.push(format!("  - {e}")),
            }
        }
        Err(LoadError::NoneUsable { dir: store.dir().to_path_buf(), reasons: reasons.join("\n") }.into())
    }

    /// Every checkpoint of the run in `run_dir`, newest first, each opened with the run's
    /// `config.toml` as fallback and verified; one that fails is logged as skipped.
    pub fn in_run(run_dir: &Path) -> impl Iterator<Item = Result<Source, EvalError>> {
        let run_cfg = run_dir.join("config.toml");
        CheckpointStore::new(run_dir, 1).list().into_iter().map(move |dir| {
            let opened = Self::checkpoint_with(&dir, Some(&run_cfg)).and_then(|s| s.verify().map(|_| s));
            if let Err(e) = &opened {
                tracing::warn!("skipping checkpoint: {e}");
            }
            opened
        })
    }

    /// Checks every file's CRC and the fingerprint without building the network.
    pub fn verify(&self) -> Result<(), EvalError> {
        CheckpointStore::load_dir(&self.checkpoint, &network_fingerprint(&self.cfg))?;
        Ok(())
    }

    /// Loads the online network: every variable of the network the config describes must be in
    /// the checkpoint with its shape, and nothing else, before any is copied.
    pub fn load(&self) -> Result<(VarStore, nets::Network), EvalError> {
        let ckpt = CheckpointStore::load_dir(&self.checkpoint, &network_fingerprint(&self.cfg))?;
        let vs = VarStore::new(Device::Cpu);
        let net = nets::Network::new(&(vs.root() / "net"), &self.cfg.network, self.cfg.run.seed)?;
        ckpt.copy_group_into(&vs, "online").map_err(|e| EvalError::Mismatch {
            dir: self.checkpoint.clone(),
            network: self.cfg.network.name.to_string(),
            message: e.to_string(),
        })?;
        Ok((vs, net))
    }
}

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
    let mut env = crate::labeler::env_from_config(cfg)?;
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
    crate::workers::stream_json_lines(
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

/// One policy's summary (`policies.<name>` in the JSON).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PolicySummary {
    /// Trials.
    pub trials: usize,
    /// Mean return.
    pub mean_return: f64,
    /// Sample standard deviation of the return.
    pub std_return: f64,
    /// Lower bound of the mean's 95 % confidence interval.
    pub ci95_low: f64,
    /// Upper bound of the mean's 95 % confidence interval.
    pub ci95_high: f64,
    /// Best trial's return.
    pub best_return: f64,
    /// Worst trial's return.
    pub worst_return: f64,
    /// Mean final coverage.
    pub mean_coverage: f64,
    /// Mean illegal choices per trial (see [`TrialResult::collisions`]).
    pub mean_collisions: f64,
    /// Mean final target points.
    pub mean_target_points: f64,
    /// Per step `1..=T`: mean cumulative reward.
    pub per_step_mean: Vec<f64>,
    /// Per step: lower bound of its 95 % CI.
    pub per_step_ci95_low: Vec<f64>,
    /// Per step: upper bound of its 95 % CI.
    pub per_step_ci95_high: Vec<f64>,
    /// Per step: the best trial's cumulative reward.
    pub per_step_best: Vec<f64>,
    /// Per step: the worst trial's cumulative reward.
    pub per_step_worst: Vec<f64>,
    /// Every trial's return, in trial order.
    pub returns: Vec<f64>,
    /// Mean return as the config's labeler counts it (equals `mean_return` with oracle labels).
    pub learned_mean_return: f64,
    /// Lower bound of its 95 % confidence interval.
    pub learned_ci95_low: f64,
    /// Upper bound of its 95 % confidence interval.
    pub learned_ci95_high: f64,
    /// `learned_mean_return − mean_return`: how much the labeler's mistakes pay (0 with oracle
    /// labels).
    pub label_gap: f64,
    /// The revisit rule this policy used (`allow`: plain greedy; `avoid`: revisit-free).
    pub revisits: String,
    /// Fraction of steps taken from a state (pose and cloud) already visited in the same trial.
    pub revisit_share: f64,
    /// Fraction of steps where the revisit rule changed the plain greedy choice.
    pub loop_break_share: f64,
    /// The oracle's tie rule (`random`, `first`, `authors`; absent for the other policies).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ties: Option<String>,
    /// Fraction of steps the evaluation ε took.
    #[serde(default)]
    pub epsilon_step_share: f64,
}

/// A paired comparison (`paired.<a>_vs_<b>` in the JSON).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PairedSummary {
    /// Mean of `a − b` over trials.
    pub mean_difference: f64,
    /// Lower bound of its 95 % CI.
    pub ci95_low: f64,
    /// Upper bound of its 95 % CI.
    pub ci95_high: f64,
    /// Paired t statistic.
    pub t_statistic: f64,
    /// Two-sided p-value of the paired t-test.
    pub t_test_p: f64,
    /// Wilcoxon signed-rank statistic.
    pub wilcoxon_statistic: f64,
    /// Two-sided p-value of the Wilcoxon signed-rank test.
    pub wilcoxon_p: f64,
    /// Whether the Wilcoxon p-value is exact.
    pub wilcoxon_exact: bool,
    /// Both p-values below 0.05.
    pub significant: bool,
    /// `significant` or `not significant`.
    pub verdict: String,
    /// Variance of `a`'s returns over variance of `b`'s.
    pub variance_ratio: f64,
    /// Two-sided p-value of the Pitman–Morgan test of equal variances for paired samples.
    pub variance_p: f64,
}

/// The Q-value diagnostics of the `rl` policy, as means.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Diagnostics {
    /// Fraction of steps each action (forward, backward, left, right, rotate-ccw, rotate-cw) was taken.
    pub action_fractions: [f64; Action::COUNT],
    /// Mean Q over the legal moves of every step.
    pub mean_q_legal_moves: f64,
    /// Mean Q over the blocked moves of every step (NaN → null when none was blocked).
    pub mean_q_blocked_moves: f64,
    /// Mean Q over the rotations of every step.
    pub mean_q_rotations: f64,
    /// Fraction of steps whose action earned the largest immediate reward among the legal ones.
    pub oracle_agreement: f64,
    /// Fraction of steps where the oracle's best immediate reward was > 0 and the chosen action
    /// earned nothing.
    pub missed_reward: f64,
    /// Mean Q of the first chosen action of each trial.
    pub first_q: f64,
    /// Mean discounted return (`rainbow.gamma`) each trial earned from its first step.
    pub first_discounted_return: f64,
    /// Fraction of steps taken from a state (pose and cloud) already visited in the same trial:
    /// with plain greedy, a deterministic cycle that lasts until the episode ends.
    #[serde(default)]
    pub revisit_steps: f64,
    /// Fraction of steps where the revisit rule (`revisits = "avoid"`) chose another action than
    /// the plain greedy one.
    #[serde(default)]
    pub loop_breaks: f64,
    /// Fraction of steps from a new state whose highest-Q action was blocked (the collision-free
    /// rule took the next legal one).
    #[serde(default)]
    pub blocked_top_new: f64,
    /// The same fraction over the steps from an already visited state (the cycles).
    #[serde(default)]
    pub blocked_top_revisited: f64,
    /// Mean `max_a Q − max_{legal a} Q` over the steps from a new state: how far the max over
    /// all actions, which a bootstrap target takes, lies above the value of the legal action
    /// the collision-free policy takes.
    #[serde(default)]
    pub blocked_margin_new: f64,
    /// The same mean over the steps from an already visited state.
    #[serde(default)]
    pub blocked_margin_revisited: f64,
}

/// A whole evaluation (what `actor evaluate --json` prints).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Evaluation {
    /// Trials per policy.
    pub trials: u64,
    /// The evaluation seed.
    pub seed: u64,
    /// The checkpoint directory evaluated (absent for baselines only).
    pub checkpoint: Option<String>,
    /// Its learner updates.
    pub updates: Option<u64>,
    /// The network's name.
    pub network: String,
    /// CRC-32 of the resolved config's TOML (`crc32:xxxxxxxx`): two evaluations of the same
    /// fingerprint ran the same problem and network.
    pub config_fingerprint: String,
    /// Steps per trial.
    pub episode_steps: u32,
    /// Who labelled the points of the reward the agent was paid (`oracle` or `discriminator`).
    /// Every return above is scored with ground-truth labels whatever this says; each policy's
    /// `learned_*` fields give the return under these labels.
    pub reward_labels: String,
    /// What the returns are scored by: always `ground-truth labels`.
    pub scored_by: String,
    /// Worker processes used.
    pub processes: usize,
    /// Wall time.
    pub seconds: f64,
    /// The revisit rule of the rl policy and the oracle (`allow`: plain greedy, the headline;
    /// `avoid`: revisit-free, an ablation, see [`Revisits`]); each policy's own is in its summary.
    pub revisits: String,
    /// The evaluation ε applied alike to every policy (0: none, the headline).
    #[serde(default)]
    pub epsilon: f64,
    /// Each oracle's tie rule, by policy name (`greedy`: `random`; `greedy_first`: `first`;
    /// `greedy_authors`: `authors`), for the oracles evaluated.
    #[serde(default)]
    pub oracle_ties: BTreeMap<String, String>,
    /// Per policy.
    pub policies: BTreeMap<String, PolicySummary>,
    /// Paired comparisons of `rl` against the others (and greedy against random).
    pub paired: BTreeMap<String, PairedSummary>,
    /// The `rl` policy's Q diagnostics.
    pub diagnostics: Option<Diagnostics>,
    /// The commit, tree state and machine load it was made with (absent in files written before).
    #[serde(default)]
    pub provenance: Option<common::provenance::Provenance>,
}

/// The fingerprint of a config as [`Evaluation::config_fingerprint`] writes it.
pub fn config_fingerprint(cfg: &Config) -> String {
    format!("crc32:{:08x}", crc32fast::hash(cfg.to_toml().as_bytes()))
}

/// Summarises one policy's trials (in trial order).
pub fn summarise_policy(trials: &[&TrialResult]) -> PolicySummary {
    let returns: Vec<f64> = trials.iter().map(|t| t.episode_return).collect();
    let ci = stats::mean_ci95(&returns);
    let steps = trials.first().map(|t| t.cumulative.len()).unwrap_or(0);
    let (mut m, mut lo, mut hi, mut best, mut worst) = (vec![], vec![], vec![], vec![], vec![]);
    for k in 0..steps {
        let col: Vec<f64> = trials.iter().map(|t| t.cumulative[k]).collect();
        let c = stats::mean_ci95(&col);
        m.push(c.mean);
        lo.push(c.low);
        hi.push(c.high);
        best.push(col.iter().copied().fold(f64::NEG_INFINITY, f64::max));
        worst.push(col.iter().copied().fold(f64::INFINITY, f64::min));
    }
    let mean = |f: &dyn Fn(&TrialResult) -> f64| stats::mean(&trials.iter().map(|t| f(t)).collect::<Vec<_>>());
    let learned = stats::mean_ci95(&trials.iter().map(|t| t.learned_return).collect::<Vec<_>>());
    let total_steps = trials.iter().map(|t| t.steps as f64).sum::<f64>().max(1.0);
    PolicySummary {
        trials: trials.len(),
        mean_return: ci.mean,
        std_return: ci.std,
        ci95_low: ci.low,
        ci95_high: ci.high,
        best_return: returns.iter().copied().fold(f64::NEG_INFINITY, f64::max),
        worst_return: returns.iter().copied().fold(f64::INFINITY, f64::min),
        mean_coverage: mean(&|t| t.coverage),
        mean_collisions: mean(&|t| t.collisions as f64),
        mean_target_points: mean(&|t| t.target_points as f64),
        per_step_mean: m,
        per_step_ci95_low: lo,
        per_step_ci95_high: hi,
        per_step_best: best,
        per_step_worst: worst,
        learned_mean_return: learned.mean,
        learned_ci95_low: learned.low,
        learned_ci95_high: learned.high,
        label_gap: learned.mean - ci.mean,
        revisits: trials.first().map(|t| t.revisits).unwrap_or_default().name().to_string(),
        revisit_share: trials.iter().map(|t| t.revisit_steps as f64).sum::<f64>() / total_steps,
        loop_break_share: trials.iter().map(|t| t.loop_breaks as f64).sum::<f64>() / total_steps,
        ties: trials.first().and_then(|t| t.policy.ties()).map(|r| r.name().to_string()),
        epsilon_step_share: trials.iter().map(|t| t.epsilon_steps as f64).sum::<f64>() / total_steps,
        returns,
    }
}

/// Compares two policies' returns trial by trial.
pub fn compare(a: &PolicySummary, b: &PolicySummary) -> Option<PairedSummary> {
    let p = stats::paired(&a.returns, &b.returns).ok()?;
    let (ratio, vp) = stats::pitman_morgan(&a.returns, &b.returns);
    Some(PairedSummary {
        mean_difference: p.difference.mean,
        ci95_low: p.difference.low,
        ci95_high: p.difference.high,
        t_statistic: p.t,
        t_test_p: p.t_test_p,
        wilcoxon_statistic: p.wilcoxon_t,
        wilcoxon_p: p.wilcoxon_p,
        wilcoxon_exact: p.wilcoxon_exact,
        significant: p.significant,
        verdict: if p.significant { "significant" } else { "not significant" }.into(),
        variance_ratio: ratio,
        variance_p: vp,
    })
}

/// Builds the [`Evaluation`] of `results`.
pub fn summarise(
    source: Option<&Source>,
    cfg: &Config,
    plan: &Plan,
    results: &[TrialResult],
    processes: usize,
    seconds: f64,
) -> Evaluation {
    let mut policies = BTreeMap::new();
    for &p in &plan.policies {
        let mut mine: Vec<&TrialResult> = results.iter().filter(|r| r.policy == p).collect();
        mine.sort_by_key(|r| r.trial);
        policies.insert(p.name().to_string(), summarise_policy(&mine));
    }
    let mut paired = BTreeMap::new();
    let pairs = PolicyKind::ORACLES
        .iter()
        .map(|&o| (PolicyKind::Rl, o))
        .chain([(PolicyKind::Rl, PolicyKind::Random)])
        .chain(PolicyKind::ORACLES.iter().map(|&o| (o, PolicyKind::Random)))
        .chain([(PolicyKind::Greedy, PolicyKind::GreedyFirst), (PolicyKind::Greedy, PolicyKind::GreedyAuthors)]);
    for (a, b) in pairs {
        if let (Some(x), Some(y)) = (policies.get(a.name()), policies.get(b.name()))
            && let Some(c) = compare(x, y)
        {
            paired.insert(format!("{}_vs_{}", a.name(), b.name()), c);
        }
    }
    let diagnostics = plan.policies.contains(&PolicyKind::Rl).then(|| {
        let mut d = QDiagnostics::default();
        for r in results.iter().filter(|r| r.policy == PolicyKind::Rl) {
            if let Some(x) = &r.diagnostics {
                d.merge(x);
            }
        }
        Diagnostics {
            action_fractions: d.action_fractions(),
            mean_q_legal_moves: QDiagnostics::mean(d.q_sums[0]),
            mean_q_blocked_moves: QDiagnostics::mean(d.q_sums[1]),
            mean_q_rotations: QDiagnostics::mean(d.q_sums[2]),
            oracle_agreement: QDiagnostics::mean(d.oracle_agreement),
            missed_reward: QDiagnostics::mean(d.missed_reward),
            first_q: QDiagnostics::mean(d.first_q),
            first_discounted_return: QDiagnostics::mean(d.first_discounted_return),
            revisit_steps: QDiagnostics::mean(d.revisits),
            loop_breaks: QDiagnostics::mean(d.loop_breaks),
            blocked_top_new: QDiagnostics::mean(d.blocked_top[0]),
            blocked_top_revisited: QDiagnostics::mean(d.blocked_top[1]),
            blocked_margin_new: QDiagnostics::mean(d.blocked_margin[0]),
            blocked_margin_revisited: QDiagnostics::mean(d.blocked_margin[1]),
        }
    });
    Evaluation {
        trials: plan.trials,
        seed: plan.seed,
        checkpoint: source.map(|s| s.checkpoint.display().to_string()),
        updates: source.map(|s| s.updates),
        network: cfg.network.name.to_string(),
        config_fingerprint: config_fingerprint(cfg),
        episode_steps: cfg.env.episode_steps,
        reward_labels: match cfg.reward.labels {
            common::config::LabelSource::Oracle => "oracle".into(),
            common::config::LabelSource::Discriminator => "discriminator".into(),
        },
        scored_by: "ground-truth labels".into(),
        processes,
        seconds,
        revisits: plan.revisits.name().to_string(),
        epsilon: plan.epsilon,
        oracle_ties: plan
            .policies
            .iter()
            .filter_map(|p| p.ties().map(|t| (p.name().to_string(), t.name().to_string())))
            .collect(),
        policies,
        paired,
        diagnostics,
        provenance: None,
    }
}

/// Writes `DIR/trials.csv` (one row per policy and trial: return, coverage, collisions, then the
/// cumulative reward after each step) and `DIR/evaluation.json`.
pub fn write_outputs(dir: &Path, eval: &Evaluation, results: &[TrialResult]) -> Result<(), EvalError> {
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| EvalError::Io { path, source }
    };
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
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| EvalError::Io { path, source }
    };
    let mut env = crate::labeler::env_from_config(cfg)?;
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

/// The evaluation as a human-readable table.
pub fn table(eval: &Evaluation) -> String {
    let mut s = String::new();
    if let Some(c) = &eval.checkpoint {
        s.push_str(&format!(
            "checkpoint {c} ({} updates), network {}, config {}\n",
            eval.updates.unwrap_or(0),
            eval.network,
            eval.config_fingerprint
        ));
    }
    s.push_str(&format!(
        "{} paired trials, seed {}, {} steps each, {} processes, {:.1} s\n",
        eval.trials, eval.seed, eval.episode_steps, eval.processes, eval.seconds
    ));
    s.push_str(&format!(
        "{}, returns scored by {} (the agent was paid by {} labels)\n\n",
        match (eval.revisits == Revisits::Allow.name(), eval.epsilon > 0.0) {
            (true, false) => "plain greedy (ε = 0, collision-free)".to_string(),
            (true, true) => format!("ABLATION: evaluation ε = {} for every policy alike", eval.epsilon),
            (false, _) => format!(
                "ABLATION: revisit rule '{}' for rl and the oracle alike, evaluation ε = {}",
                eval.revisits, eval.epsilon
            ),
        },
        eval.scored_by,
        eval.reward_labels
    ));
    s.push_str(&format!(
        "{:<14} {:>9} {:>8} {:>21} {:>8} {:>8} {:>9} {:>10}\n",
        "policy", "mean", "std", "95% CI of the mean", "best", "worst", "coverage", "collisions"
    ));
    for p in PolicyKind::ALL {
        if let Some(x) = eval.policies.get(p.name()) {
            s.push_str(&format!(
                "{:<14} {:>9.2} {:>8.2} {:>21} {:>8.2} {:>8.2} {:>9.3} {:>10.2}\n",
                p.name(),
                x.mean_return,
                x.std_return,
                format!("[{:.2}, {:.2}]", x.ci95_low, x.ci95_high),
                x.best_return,
                x.worst_return,
                x.mean_coverage,
                x.mean_collisions
            ));
        }
    }
    if eval.reward_labels == "discriminator" {
        s.push_str("\nreturns under the discriminator's labels (what the agent was paid; gap = learned − true):\n");
        for p in PolicyKind::ALL {
            if let Some(x) = eval.policies.get(p.name()) {
                s.push_str(&format!(
                    "{:<14} {:>9.2} {:>21}  gap {:+.2}\n",
                    p.name(),
                    x.learned_mean_return,
                    format!("[{:.2}, {:.2}]", x.learned_ci95_low, x.learned_ci95_high),
                    x.label_gap
                ));
            }
        }
    }
    s.push_str("\nrevisited states (share of steps from a state already visited in the trial):");
    for p in PolicyKind::ALL {
        if let Some(x) = eval.policies.get(p.name()) {
            s.push_str(&format!(" {} {:.3}", p.name(), x.revisit_share));
        }
    }
    s.push('\n');
    if !eval.paired.is_empty() {
        s.push('\n');
        for (k, c) in &eval.paired {
            s.push_str(&format!(
                "{k}: difference {:+.2} [{:.2}, {:.2}], t-test p = {:.3e}, Wilcoxon p = {:.3e}: {}; variance ratio {:.2} (p = {:.3e})\n",
                c.mean_difference, c.ci95_low, c.ci95_high, c.t_test_p, c.wilcoxon_p, c.verdict, c.variance_ratio, c.variance_p
            ));
        }
    }
    if let Some(d) = &eval.diagnostics {
        let a = d.action_fractions;
        s.push_str(&format!(
            "\nrl actions: forward {:.3} backward {:.3} left {:.3} right {:.3} rotate-ccw {:.3} rotate-cw {:.3}\n",
            a[0], a[1], a[2], a[3], a[4], a[5]
        ));
        s.push_str(&format!(
            "rl Q: legal moves {:.2}, blocked moves {:.2}, rotations {:.2}; oracle agreement {:.3}, missed reward {:.3}; first Q {:.2} vs discounted return {:.2}\n",
            d.mean_q_legal_moves, d.mean_q_blocked_moves, d.mean_q_rotations, d.oracle_agreement, d.missed_reward, d.first_q, d.first_discounted_return
        ));
        s.push_str(&format!(
            "rl revisits ({}): {:.3} of steps from a state already visited, {:.3} changed by the rule\n",
            eval.revisits, d.revisit_steps, d.loop_breaks
        ));
        s.push_str(&format!(
            "rl blocked best action: {:.3} of steps from new states (max Q above the best legal by {:.2}), {:.3} from visited ones (by {:.2})\n",
            d.blocked_top_new, d.blocked_margin_new, d.blocked_top_revisited, d.blocked_margin_revisited
        ));
    }
    s
}

/// Writes one trial result as a JSON line (the worker protocol).
pub fn write_line(out: &mut impl std::io::Write, r: &TrialResult) -> std::io::Result<()> {
    let mut line = serde_json::to_string(r).expect("trial serializes");
    line.push('\n');
    out.write_all(line.as_bytes())?;
    out.flush()
}

/// Times a whole evaluation: runs it (see [`run_parallel`]) and summarises it.
pub fn evaluate(
    exe: &Path,
    source: Option<&Source>,
    cfg: &Config,
    plan: &Plan,
    processes: usize,
    done: impl FnMut(&TrialResult),
) -> Result<(Evaluation, Vec<TrialResult>), EvalError> {
    if plan.trials < 2 {
        return Err(EvalError::Usage(format!(
            "--trials must be at least 2 for confidence intervals, got {}",
            plan.trials
        )));
    }
    if plan.policies.is_empty() {
        return Err(EvalError::Usage("--policies is empty".into()));
    }
    let t0 = Instant::now();
    let mut prov = common::provenance::Provenance::now(cfg.preset.name(), None, &[], None);
    let results = run_parallel(exe, source, cfg, plan, processes, done)?;
    let mut eval =
        summarise(source, cfg, plan, &results, processes.max(1).min(plan.trials as usize), t0.elapsed().as_secs_f64());
    prov.finish();
    eval.provenance = Some(prov);
    Ok((eval, results))
}
