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
//!   of the baselines; the checkpoint acts through [`QPolicy`](actor::qpolicy::QPolicy): plain greedy by default (the legal
//!   action of largest Q, the paper's protocol). The revisit rule ([`Revisits::Avoid`](sim::policy::Revisits::Avoid): of the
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

use std::path::{Path, PathBuf};
use std::time::Instant;

use serde::{Deserialize, Serialize};
use tch::{Device, nn::VarStore};

use common::config::{Config, ConfigError};
use nets::checkpoint::{CONFIG_FILE, CheckpointStore, LoadError, network_fingerprint};

use common::seeds::episode_seed;
use sim::env::EnvError;
use sim::policy::TieRule;
mod output;
mod summary;
mod trials;

pub use output::{write_final_clouds, write_outputs};
pub use summary::{
    Diagnostics, Evaluation, PairedSummary, PolicySummary, compare, config_fingerprint, summarise, summarise_policy,
    table,
};
pub use trials::{Plan, Start, TrialResult, run_parallel, run_trial, run_trials, write_line};

/// The policies an evaluation can run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum PolicyKind {
    /// The checkpoint's network, greedy in Q (ε = 0), collision-free; plain greedy unless
    /// `--revisits avoid` (see [`Revisits`](sim::policy::Revisits)).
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
    /// An I/O error, with its file.
    #[error(transparent)]
    Io(#[from] common::error::PathIo),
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
