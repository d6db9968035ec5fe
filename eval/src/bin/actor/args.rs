//! The `actor` binary's command line: its subcommands and their arguments (clap).

use anyhow::Result;
use clap::{Parser, Subcommand, ValueEnum};
use common::config::ConfigArgs;
use std::path::PathBuf;

#[derive(Parser)]
#[command(
    name = "actor",
    version,
    about = "pointseek actor: the active search and coverage simulator and its baselines"
)]
pub(crate) struct Cli {
    #[command(flatten)]
    pub(crate) log: common::logging::LogArgs,
    #[command(subcommand)]
    pub(crate) cmd: Cmd,
}

#[derive(Clone, Copy, ValueEnum)]
pub(crate) enum PolicyName {
    /// Uniformly random over the legal actions.
    Random,
    /// One-step oracle lookahead over the legal actions.
    Greedy,
}

#[derive(Clone, Copy, ValueEnum)]
pub(crate) enum CollectPolicy {
    /// Uniformly random over the legal actions.
    Random,
}

/// The test-seed flags of every command that plays evaluation trials (`common::seeds`).
#[derive(clap::Args, Clone, Debug, Default)]
pub(crate) struct TestArgs {
    /// Allow a test seed (looked at once per final model); the use is appended to the model's
    /// `test-uses` log (its run directory's, or `models/<name>/test-uses`).
    #[arg(long)]
    pub(crate) test: bool,
    /// Where to log a test-seed use when the command evaluates no model (or to log elsewhere).
    #[arg(long, value_name = "FILE")]
    pub(crate) test_log: Option<PathBuf>,
}

impl TestArgs {
    /// Refuses a test seed without `--test` and logs an accepted use (`common::seeds`) beside the
    /// model the command looks at (`run_dir` or `checkpoint`), or in `--test-log`.
    pub(crate) fn check(
        &self,
        command: &str,
        seed: u64,
        trials: u64,
        model: (Option<&std::path::Path>, Option<&std::path::Path>),
    ) -> Result<(), common::seeds::SeedError> {
        common::seeds::check_and_log(command, seed, self.test, trials, self.test_log.as_deref(), model.0, model.1)
    }
}

#[derive(Subcommand)]
pub(crate) enum Cmd {
    /// Run episodes with a baseline policy and print per-episode returns (or one JSON summary).
    Simulate(SimulateArgs),
    /// Run as rollout actor `--id` of the run in `--run-dir` (started by the supervisor): play
    /// episodes with the newest weights, send transitions to the replay server, until SIGTERM.
    Run(RunArgs),
    /// Paired evaluation of a checkpoint's plain greedy policy (ε = 0, collision-free) against the
    /// greedy oracle and the random policy, every policy scored by its ground-truth-label return:
    /// per-policy means with 95 % CIs, per-step curves, paired t and Wilcoxon tests, and the
    /// Q-value diagnostics (action mix, Q of free/blocked moves, oracle agreement, revisits).
    Evaluate(EvaluateArgs),
    /// One worker of `actor evaluate --processes P` (started by it): runs the given trials and
    /// prints one JSON line per finished trial.
    #[command(hide = true)]
    EvaluateWorker(EvaluateWorkerArgs),
    /// A run's validation curve: the plain greedy policy of evenly spaced checkpoints, each paired
    /// with the greedy oracle on the same validation trials (as `evaluate --policies rl,greedy
    /// --no-lookahead`); a table, CSV, JSON, every checkpoint's evaluation and a PNG/SVG figure.
    Curve(CurveArgs),
    /// Table 1's complexity of a config's network: parameters, their bytes, and the peak memory of
    /// one training forward+backward at the given batch (run in its own process, as `report` does).
    #[command(hide = true)]
    NetMemory(NetMemoryArgs),
    /// Collect ground-truth-labelled clouds along random-policy trajectories (the discriminator's
    /// data, paper §4.5) as safetensors shards with a manifest; resumes an interrupted collection.
    Collect(CollectArgs),
    /// Show where a trained discriminator errs: random episodes in the settings it was trained
    /// with, every step's cloud labelled and compared with the truth; wrong points per cloud and
    /// their distance to the nearest target surface; the final clouds as PLY with the errors coloured.
    InspectDiscriminator(InspectDiscriminatorArgs),
    /// One worker of `actor collect --processes P` (started by it).
    #[command(hide = true)]
    CollectWorker(CollectWorkerArgs),
    /// Benchmark the sensor against bare parry3d ray casting, the voxel filter and whole steps.
    BenchSim(BenchSimArgs),
}

/// The arguments of `actor simulate`.
#[derive(clap::Args)]
pub(crate) struct SimulateArgs {
    #[command(flatten)]
    pub(crate) config: ConfigArgs,
    /// Scenario: three-rooms, one-room or a scenario TOML file (default: the config's).
    #[arg(long)]
    pub(crate) scenario: Option<String>,
    /// Policy.
    #[arg(long, value_enum, default_value = "greedy")]
    pub(crate) policy: PolicyName,
    /// Number of episodes.
    #[arg(long, default_value_t = 10)]
    pub(crate) episodes: u64,
    /// Run seed (episode seeds derive from it as evaluation trials do: a test seed needs --test).
    #[arg(long, default_value_t = 0)]
    pub(crate) seed: u64,
    #[command(flatten)]
    pub(crate) test: TestArgs,
    /// Print one JSON object (summary with per-episode results) instead of text.
    #[arg(long)]
    pub(crate) json: bool,
    /// Write each episode's final cloud as PLY into this folder.
    #[arg(long, value_name = "DIR")]
    pub(crate) save_ply: Option<PathBuf>,
    /// Write a top-down PNG of each episode (scene, trajectory, cloud by height) into this folder.
    #[arg(long, value_name = "DIR")]
    pub(crate) save_png: Option<PathBuf>,
}

/// The arguments of `actor run`.
#[derive(clap::Args)]
pub(crate) struct RunArgs {
    /// The run directory (its config.toml is used).
    #[arg(long)]
    pub(crate) run_dir: PathBuf,
    /// Actor id (kept across restarts; selects the RNG stream and, with Ape-X, ε).
    #[arg(long)]
    pub(crate) id: u32,
}

/// The arguments of `actor evaluate`.
#[derive(clap::Args)]
pub(crate) struct EvaluateArgs {
    /// A checkpoint directory (it carries the config it was trained with).
    #[arg(long, conflicts_with = "run_dir", required_unless_present_any = ["run_dir", "config_only"])]
    pub(crate) checkpoint: Option<PathBuf>,
    /// A run directory: its newest good checkpoint.
    #[arg(long)]
    pub(crate) run_dir: Option<PathBuf>,
    /// Evaluate only the baselines under this config (no checkpoint; `--policies greedy,random`).
    #[arg(long, value_name = "FILE")]
    pub(crate) config_only: Option<PathBuf>,
    /// Paired trials per policy.
    #[arg(long, alias = "episodes", default_value_t = 100)]
    pub(crate) trials: u64,
    /// Evaluation seed: trial i starts from the environment seeded by (seed, i) for every policy.
    /// The default is a validation seed; a test seed needs --test (README "Seeds").
    #[arg(long, default_value_t = common::seeds::VALIDATION_SEEDS[0])]
    pub(crate) seed: u64,
    #[command(flatten)]
    pub(crate) test: TestArgs,
    /// Policies, comma-separated: `rl` (the checkpoint), the one-step oracle by tie rule —
    /// `greedy` (ties at random), `greedy_first` (ties to the first in this project's action
    /// order), `greedy_authors` (ties to the first in the authors' ICSTCC-era order, mapped
    /// through the yaw) — and `random`.
    #[arg(long, value_enum, value_delimiter = ',', default_value = "rl,greedy,greedy_first,greedy_authors,random")]
    pub(crate) policies: Vec<eval::evaluate::PolicyKind>,
    /// Worker processes (default: the number of cores).
    #[arg(long)]
    pub(crate) processes: Option<usize>,
    /// Skip the rl policy's one-step lookahead (oracle agreement), which costs one scan per legal action.
    #[arg(long)]
    pub(crate) no_lookahead: bool,
    /// What the rl policy and the oracle do when back in a state (pose and cloud) they were in
    /// before in the same trial: `allow` (plain greedy, the default and the paper's protocol)
    /// takes the legal action ranked first, repeating an earlier choice and so the cycle that
    /// led back there; `avoid` (an ablation) takes, of the legal actions least tried from that
    /// state, the one ranked first (by Q for rl, by immediate reward for the oracle).
    #[arg(long, value_enum, default_value_t = sim::policy::Revisits::Allow)]
    pub(crate) revisits: sim::policy::Revisits,
    /// Evaluation ε, applied alike to every policy: at each step, with this probability, a
    /// uniformly random legal action instead of the policy's (coins from one stream per trial,
    /// the same for every policy). 0 (the default) is the paper's protocol; more is an ablation.
    #[arg(long, default_value_t = 0.0, value_parser = parse_epsilon)]
    pub(crate) epsilon: f64,
    /// Print the evaluation as JSON.
    #[arg(long)]
    pub(crate) json: bool,
    /// Write trials.csv (every trial's per-step cumulative reward), evaluation.json and trial 0's
    /// final cloud per policy as TensorBoard mesh summaries (DIR/tensorboard) here.
    #[arg(long, value_name = "DIR")]
    pub(crate) out: Option<PathBuf>,
}

/// The arguments of `actor curve`.
#[derive(clap::Args)]
pub(crate) struct CurveArgs {
    /// The run directory (its intact checkpoints; keep enough with `learner.keep_checkpoints`).
    #[arg(long)]
    pub(crate) run_dir: PathBuf,
    /// Paired trials per checkpoint.
    #[arg(long, default_value_t = 50)]
    pub(crate) trials: u64,
    /// Validation seed (test seeds are refused: a curve looks at many checkpoints).
    #[arg(long, default_value_t = common::seeds::VALIDATION_SEEDS[0])]
    pub(crate) seed: u64,
    /// Checkpoints on the curve, at most (evenly spaced; the first and the newest always).
    #[arg(long, default_value_t = 10)]
    pub(crate) points: usize,
    /// Worker processes per evaluation (default: the number of cores).
    #[arg(long)]
    pub(crate) processes: Option<usize>,
    /// Output directory (default: RUN_DIR/curve-SEED).
    #[arg(long, value_name = "DIR")]
    pub(crate) out: Option<PathBuf>,
    /// Print the curve as JSON instead of the table.
    #[arg(long)]
    pub(crate) json: bool,
}

/// The arguments of `actor evaluate-worker`.
#[derive(clap::Args)]
pub(crate) struct EvaluateWorkerArgs {
    /// The checkpoint directory.
    #[arg(long)]
    pub(crate) checkpoint: Option<PathBuf>,
    /// The config to use when the checkpoint carries none (or with no checkpoint).
    #[arg(long)]
    pub(crate) config_file: Option<PathBuf>,
    /// A whole config as TOML text (baselines only).
    #[arg(long)]
    pub(crate) config_toml: Option<String>,
    /// Evaluation seed.
    #[arg(long)]
    pub(crate) seed: u64,
    /// Policies.
    #[arg(long, value_enum, value_delimiter = ',')]
    pub(crate) policies: Vec<eval::evaluate::PolicyKind>,
    /// Trial indices, comma-separated.
    #[arg(long, value_delimiter = ',')]
    pub(crate) trials: Vec<u64>,
    /// See `evaluate --no-lookahead`.
    #[arg(long)]
    pub(crate) no_lookahead: bool,
    /// See `evaluate --revisits`.
    #[arg(long, value_enum, default_value_t = sim::policy::Revisits::Allow)]
    pub(crate) revisits: sim::policy::Revisits,
    /// See `evaluate --epsilon`.
    #[arg(long, default_value_t = 0.0, value_parser = parse_epsilon)]
    pub(crate) epsilon: f64,
}

/// An evaluation ε: a number in [0, 1].
pub(crate) fn parse_epsilon(s: &str) -> Result<f64, String> {
    let e: f64 = s.parse().map_err(|_| format!("'{s}' is not a number"))?;
    if (0.0..=1.0).contains(&e) { Ok(e) } else { Err(format!("{e} is not in [0, 1]")) }
}

/// The arguments of `actor net-memory`.
#[derive(clap::Args)]
pub(crate) struct NetMemoryArgs {
    /// A full config (e.g. a checkpoint's config.toml).
    #[arg(long)]
    pub(crate) config_file: PathBuf,
    /// Batch size.
    #[arg(long)]
    pub(crate) batch: i64,
}

/// The arguments of `actor collect`.
#[derive(clap::Args)]
pub(crate) struct CollectArgs {
    #[command(flatten)]
    pub(crate) config: ConfigArgs,
    /// Episodes (paper: 400 for training, as many again for validation with another seed).
    #[arg(long)]
    pub(crate) episodes: u32,
    /// Steps per episode (paper: 100).
    #[arg(long, default_value_t = 100)]
    pub(crate) steps: u32,
    /// The policy moving the sensor (only random: the data must be representative of exploration).
    #[arg(long, value_enum, default_value = "random")]
    pub(crate) policy: CollectPolicy,
    /// The collection directory (manifest.json and shard-NNNNN.safetensors).
    #[arg(long)]
    pub(crate) out: PathBuf,
    /// Collection seed (episode e is seeded from it and e).
    #[arg(long, default_value_t = 0)]
    pub(crate) seed: u64,
    /// Worker processes (default: the number of cores); the shards do not depend on it.
    #[arg(long)]
    pub(crate) processes: Option<usize>,
    /// Episodes per shard.
    #[arg(long, default_value_t = 10)]
    pub(crate) episodes_per_shard: u32,
    /// Print the manifest's totals as JSON at the end.
    #[arg(long)]
    pub(crate) json: bool,
    /// Abort as a crash would after this many shards are recorded (for tests).
    #[arg(long, hide = true)]
    pub(crate) stop_after_shards: Option<usize>,
}

/// The arguments of `actor inspect-discriminator`.
#[derive(clap::Args)]
pub(crate) struct InspectDiscriminatorArgs {
    /// A train-discriminator run directory (its best checkpoint) or a checkpoint directory.
    #[arg(long)]
    pub(crate) checkpoint: PathBuf,
    /// Random-policy episodes.
    #[arg(long, default_value_t = 10)]
    pub(crate) episodes: u64,
    /// Episode seed (use one the training collections did not use; a test seed needs --test).
    #[arg(long, default_value_t = 2_000_000)]
    pub(crate) seed: u64,
    #[command(flatten)]
    pub(crate) test: TestArgs,
    /// Write each episode's final cloud with its errors coloured into this folder.
    #[arg(long, value_name = "DIR")]
    pub(crate) save_ply: Option<PathBuf>,
    /// Print one JSON object.
    #[arg(long)]
    pub(crate) json: bool,
}

/// The arguments of `actor collect-worker`.
#[derive(clap::Args)]
pub(crate) struct CollectWorkerArgs {
    /// The collection directory (its manifest says what to collect).
    #[arg(long)]
    pub(crate) out: PathBuf,
    /// Shard indices, comma-separated.
    #[arg(long, value_delimiter = ',')]
    pub(crate) shards: Vec<u32>,
}

/// The arguments of `actor bench-sim`.
#[derive(clap::Args)]
pub(crate) struct BenchSimArgs {
    #[command(flatten)]
    pub(crate) config: ConfigArgs,
    /// Scenario: three-rooms, one-room or a scenario TOML file (default: the config's).
    #[arg(long)]
    pub(crate) scenario: Option<String>,
    /// Poses of a random walk scanned per timing round.
    #[arg(long, default_value_t = 24)]
    pub(crate) poses: usize,
    /// Alternating timing rounds (the fastest of each is kept).
    #[arg(long, default_value_t = 5)]
    pub(crate) rounds: usize,
    /// Print a JSON list of rows.
    #[arg(long)]
    pub(crate) json: bool,
}
