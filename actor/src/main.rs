//! `actor`: pointseek's simulator tools (baseline episodes, benchmark), the rollout actor, and the
//! paired evaluation of checkpoints.

use std::io::IsTerminal;
use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand, ValueEnum};
use common::config::ConfigArgs;
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

use sim::env::Env;
use sim::policy::{GreedyPolicy, Policy, RandomPolicy};
use sim::scenario::Scenario;
use sim::simulate;

#[derive(Parser)]
#[command(
    name = "actor",
    version,
    about = "pointseek actor: the active search and coverage simulator and its baselines"
)]
struct Cli {
    #[command(flatten)]
    log: common::logging::LogArgs,
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Clone, Copy, ValueEnum)]
enum PolicyName {
    /// Uniformly random over the legal actions.
    Random,
    /// One-step oracle lookahead over the legal actions.
    Greedy,
}

#[derive(Clone, Copy, ValueEnum)]
enum CollectPolicy {
    /// Uniformly random over the legal actions.
    Random,
}

/// The test-seed flags of every command that plays evaluation trials (`common::seeds`).
#[derive(clap::Args, Clone, Debug, Default)]
struct TestArgs {
    /// Allow a test seed (looked at once per final model); the use is appended to the model's
    /// `test-uses` log (its run directory's, or `models/<name>/test-uses`).
    #[arg(long)]
    test: bool,
    /// Where to log a test-seed use when the command evaluates no model (or to log elsewhere).
    #[arg(long, value_name = "FILE")]
    test_log: Option<PathBuf>,
}

impl TestArgs {
    /// Refuses a test seed without `--test` and logs an accepted use (`common::seeds`) beside the
    /// model the command looks at (`run_dir` or `checkpoint`), or in `--test-log`.
    fn check(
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
enum Cmd {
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
struct SimulateArgs {
    #[command(flatten)]
    config: ConfigArgs,
    /// Scenario: three-rooms, one-room or a scenario TOML file (default: the config's).
    #[arg(long)]
    scenario: Option<String>,
    /// Policy.
    #[arg(long, value_enum, default_value = "greedy")]
    policy: PolicyName,
    /// Number of episodes.
    #[arg(long, default_value_t = 10)]
    episodes: u64,
    /// Run seed (episode seeds derive from it as evaluation trials do: a test seed needs --test).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[command(flatten)]
    test: TestArgs,
    /// Print one JSON object (summary with per-episode results) instead of text.
    #[arg(long)]
    json: bool,
    /// Write each episode's final cloud as PLY into this folder.
    #[arg(long, value_name = "DIR")]
    save_ply: Option<PathBuf>,
    /// Write a top-down PNG of each episode (scene, trajectory, cloud by height) into this folder.
    #[arg(long, value_name = "DIR")]
    save_png: Option<PathBuf>,
}

/// The arguments of `actor run`.
#[derive(clap::Args)]
struct RunArgs {
    /// The run directory (its config.toml is used).
    #[arg(long)]
    run_dir: PathBuf,
    /// Actor id (kept across restarts; selects the RNG stream and, with Ape-X, ε).
    #[arg(long)]
    id: u32,
}

/// The arguments of `actor evaluate`.
#[derive(clap::Args)]
struct EvaluateArgs {
    /// A checkpoint directory (it carries the config it was trained with).
    #[arg(long, conflicts_with = "run_dir", required_unless_present_any = ["run_dir", "config_only"])]
    checkpoint: Option<PathBuf>,
    /// A run directory: its newest good checkpoint.
    #[arg(long)]
    run_dir: Option<PathBuf>,
    /// Evaluate only the baselines under this config (no checkpoint; `--policies greedy,random`).
    #[arg(long, value_name = "FILE")]
    config_only: Option<PathBuf>,
    /// Paired trials per policy.
    #[arg(long, alias = "episodes", default_value_t = 100)]
    trials: u64,
    /// Evaluation seed: trial i starts from the environment seeded by (seed, i) for every policy.
    /// The default is a validation seed; a test seed needs --test (README "Seeds").
    #[arg(long, default_value_t = common::seeds::VALIDATION_SEEDS[0])]
    seed: u64,
    #[command(flatten)]
    test: TestArgs,
    /// Policies, comma-separated: `rl` (the checkpoint), the one-step oracle by tie rule —
    /// `greedy` (ties at random), `greedy_first` (ties to the first in this project's action
    /// order), `greedy_authors` (ties to the first in the authors' ICSTCC-era order, mapped
    /// through the yaw) — and `random`.
    #[arg(long, value_enum, value_delimiter = ',', default_value = "rl,greedy,greedy_first,greedy_authors,random")]
    policies: Vec<actor::evaluate::PolicyKind>,
    /// Worker processes (default: the number of cores).
    #[arg(long)]
    processes: Option<usize>,
    /// Skip the rl policy's one-step lookahead (oracle agreement), which costs one scan per legal action.
    #[arg(long)]
    no_lookahead: bool,
    /// What the rl policy and the oracle do when back in a state (pose and cloud) they were in
    /// before in the same trial: `allow` (plain greedy, the default and the paper's protocol)
    /// takes the legal action ranked first, repeating an earlier choice and so the cycle that
    /// led back there; `avoid` (an ablation) takes, of the legal actions least tried from that
    /// state, the one ranked first (by Q for rl, by immediate reward for the oracle).
    #[arg(long, value_enum, default_value_t = sim::policy::Revisits::Allow)]
    revisits: sim::policy::Revisits,
    /// Evaluation ε, applied alike to every policy: at each step, with this probability, a
    /// uniformly random legal action instead of the policy's (coins from one stream per trial,
    /// the same for every policy). 0 (the default) is the paper's protocol; more is an ablation.
    #[arg(long, default_value_t = 0.0, value_parser = parse_epsilon)]
    epsilon: f64,
    /// Print the evaluation as JSON.
    #[arg(long)]
    json: bool,
    /// Write trials.csv (every trial's per-step cumulative reward), evaluation.json and trial 0's
    /// final cloud per policy as TensorBoard mesh summaries (DIR/tensorboard) here.
    #[arg(long, value_name = "DIR")]
    out: Option<PathBuf>,
}

/// The arguments of `actor curve`.
#[derive(clap::Args)]
struct CurveArgs {
    /// The run directory (its intact checkpoints; keep enough with `learner.keep_checkpoints`).
    #[arg(long)]
    run_dir: PathBuf,
    /// Paired trials per checkpoint.
    #[arg(long, default_value_t = 50)]
    trials: u64,
    /// Validation seed (test seeds are refused: a curve looks at many checkpoints).
    #[arg(long, default_value_t = common::seeds::VALIDATION_SEEDS[0])]
    seed: u64,
    /// Checkpoints on the curve, at most (evenly spaced; the first and the newest always).
    #[arg(long, default_value_t = 10)]
    points: usize,
    /// Worker processes per evaluation (default: the number of cores).
    #[arg(long)]
    processes: Option<usize>,
    /// Output directory (default: RUN_DIR/curve-SEED).
    #[arg(long, value_name = "DIR")]
    out: Option<PathBuf>,
    /// Print the curve as JSON instead of the table.
    #[arg(long)]
    json: bool,
}

/// The arguments of `actor evaluate-worker`.
#[derive(clap::Args)]
struct EvaluateWorkerArgs {
    /// The checkpoint directory.
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    /// The config to use when the checkpoint carries none (or with no checkpoint).
    #[arg(long)]
    config_file: Option<PathBuf>,
    /// A whole config as TOML text (baselines only).
    #[arg(long)]
    config_toml: Option<String>,
    /// Evaluation seed.
    #[arg(long)]
    seed: u64,
    /// Policies.
    #[arg(long, value_enum, value_delimiter = ',')]
    policies: Vec<actor::evaluate::PolicyKind>,
    /// Trial indices, comma-separated.
    #[arg(long, value_delimiter = ',')]
    trials: Vec<u64>,
    /// See `evaluate --no-lookahead`.
    #[arg(long)]
    no_lookahead: bool,
    /// See `evaluate --revisits`.
    #[arg(long, value_enum, default_value_t = sim::policy::Revisits::Allow)]
    revisits: sim::policy::Revisits,
    /// See `evaluate --epsilon`.
    #[arg(long, default_value_t = 0.0, value_parser = parse_epsilon)]
    epsilon: f64,
}

/// An evaluation ε: a number in [0, 1].
fn parse_epsilon(s: &str) -> Result<f64, String> {
    let e: f64 = s.parse().map_err(|_| format!("'{s}' is not a number"))?;
    if (0.0..=1.0).contains(&e) { Ok(e) } else { Err(format!("{e} is not in [0, 1]")) }
}

/// The arguments of `actor net-memory`.
#[derive(clap::Args)]
struct NetMemoryArgs {
    /// A full config (e.g. a checkpoint's config.toml).
    #[arg(long)]
    config_file: PathBuf,
    /// Batch size.
    #[arg(long)]
    batch: i64,
}

/// The arguments of `actor collect`.
#[derive(clap::Args)]
struct CollectArgs {
    #[command(flatten)]
    config: ConfigArgs,
    /// Episodes (paper: 400 for training, as many again for validation with another seed).
    #[arg(long)]
    episodes: u32,
    /// Steps per episode (paper: 100).
    #[arg(long, default_value_t = 100)]
    steps: u32,
    /// The policy moving the sensor (only random: the data must be representative of exploration).
    #[arg(long, value_enum, default_value = "random")]
    policy: CollectPolicy,
    /// The collection directory (manifest.json and shard-NNNNN.safetensors).
    #[arg(long)]
    out: PathBuf,
    /// Collection seed (episode e is seeded from it and e).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Worker processes (default: the number of cores); the shards do not depend on it.
    #[arg(long)]
    processes: Option<usize>,
    /// Episodes per shard.
    #[arg(long, default_value_t = 10)]
    episodes_per_shard: u32,
    /// Print the manifest's totals as JSON at the end.
    #[arg(long)]
    json: bool,
    /// Abort as a crash would after this many shards are recorded (for tests).
    #[arg(long, hide = true)]
    stop_after_shards: Option<usize>,
}

/// The arguments of `actor inspect-discriminator`.
#[derive(clap::Args)]
struct InspectDiscriminatorArgs {
    /// A train-discriminator run directory (its best checkpoint) or a checkpoint directory.
    #[arg(long)]
    checkpoint: PathBuf,
    /// Random-policy episodes.
    #[arg(long, default_value_t = 10)]
    episodes: u64,
    /// Episode seed (use one the training collections did not use; a test seed needs --test).
    #[arg(long, default_value_t = 2_000_000)]
    seed: u64,
    #[command(flatten)]
    test: TestArgs,
    /// Write each episode's final cloud with its errors coloured into this folder.
    #[arg(long, value_name = "DIR")]
    save_ply: Option<PathBuf>,
    /// Print one JSON object.
    #[arg(long)]
    json: bool,
}

/// The arguments of `actor collect-worker`.
#[derive(clap::Args)]
struct CollectWorkerArgs {
    /// The collection directory (its manifest says what to collect).
    #[arg(long)]
    out: PathBuf,
    /// Shard indices, comma-separated.
    #[arg(long, value_delimiter = ',')]
    shards: Vec<u32>,
}

/// The arguments of `actor bench-sim`.
#[derive(clap::Args)]
struct BenchSimArgs {
    #[command(flatten)]
    config: ConfigArgs,
    /// Scenario: three-rooms, one-room or a scenario TOML file (default: the config's).
    #[arg(long)]
    scenario: Option<String>,
    /// Poses of a random walk scanned per timing round.
    #[arg(long, default_value_t = 24)]
    poses: usize,
    /// Alternating timing rounds (the fastest of each is kept).
    #[arg(long, default_value_t = 5)]
    rounds: usize,
    /// Print a JSON list of rows.
    #[arg(long)]
    json: bool,
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    cli.log.init();
    match cli.cmd {
        Cmd::Simulate(a) => simulate(a),
        Cmd::Run(a) => run(a),
        Cmd::Evaluate(a) => evaluate(a),
        Cmd::EvaluateWorker(a) => evaluate_worker(a),
        Cmd::Curve(a) => curve(a),
        Cmd::NetMemory(a) => net_memory(a),
        Cmd::Collect(a) => collect(a),
        Cmd::InspectDiscriminator(a) => inspect_discriminator(a),
        Cmd::CollectWorker(a) => collect_worker(a),
        Cmd::BenchSim(a) => bench_sim(a),
    }
}

fn simulate(args: SimulateArgs) -> Result<()> {
    let SimulateArgs { config, scenario, policy, episodes, seed, test, json, save_ply, save_png } = args;
    test.check("actor simulate", seed, episodes, (None, None))?;
    let mut cfg = config.resolve()?;
    if let Some(s) = scenario {
        cfg.scenario.name = s;
    }
    let sc = Scenario::load(&cfg.scenario.name).with_context(|| format!("--scenario {}", cfg.scenario.name))?;
    let mut env = actor::labeler::env_for(sc, &cfg)?;
    let mut pol: Box<dyn Policy> = match policy {
        PolicyName::Random => Box::new(RandomPolicy::new(seed)),
        PolicyName::Greedy => Box::new(GreedyPolicy::new(seed)),
    };
    tracing::info!(scenario = %cfg.scenario.name, policy = pol.name(), episodes, seed, rays = cfg.sensor.width * cfg.sensor.height, "simulating");
    let bar = ProgressBar::new(episodes);
    if json || !std::io::stderr().is_terminal() {
        bar.set_draw_target(ProgressDrawTarget::hidden());
    }
    bar.set_style(
        ProgressStyle::with_template("{bar:40} {pos}/{len} episodes  {elapsed} (eta {eta})  {msg}").expect("template"),
    );
    let summary = simulate::run(&mut env, pol.as_mut(), episodes, seed, |env, r| {
        if let Some(dir) = &save_ply {
            simulate::save_ply(env, dir, r.episode)?;
        }
        if let Some(dir) = &save_png {
            simulate::save_png(env, dir, r.episode)?;
        }
        if !json {
            bar.suspend(|| {
                println!(
                    "episode {:>4}  return {:>8.2}  steps {:>3}  collisions {:>3}  target points {:>5}  points {:>5}  coverage {:.3}  end {}",
                    r.episode, r.episode_return, r.steps, r.collisions, r.final_target_points, r.final_points, r.final_coverage, r.end
                )
            });
        }
        bar.inc(1);
        Ok(())
    })?;
    bar.finish_and_clear();
    if json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        println!(
            "{} on {}: {} episodes, mean return {:.2} ± {:.2} (std), mean final target points {:.1}, mean coverage {:.3}, {:.1} steps/s",
            summary.policy,
            summary.scenario,
            summary.episodes,
            summary.mean_return,
            summary.std_return,
            summary.mean_final_target_points,
            summary.mean_final_coverage,
            summary.steps_per_second
        );
    }
    Ok(())
}

fn run(args: RunArgs) -> Result<()> {
    let RunArgs { run_dir, id } = args;
    let stop = common::run::stop_flag()?;
    let (dir, cfg) = common::run::RunDir::open(&run_dir)?;
    let _lock = dir.hold_lock()?;
    anyhow::ensure!(
        (id as usize) < cfg.actors.count,
        "actor id {id} out of range: the run has actors.count = {} (ids 0 to {})",
        cfg.actors.count,
        cfg.actors.count.saturating_sub(1)
    );
    let mut state = actor::episodes::load_state(&dir, id)?;
    state.starts += 1;
    let transport = transport::Ipc::of_run(&dir, &cfg);
    let mut a = actor::rollout::RolloutActor::new(&cfg, id, &transport, state)?;
    let name = format!("actor-{id}");
    dir.mark_ready(&name)?;
    tracing::info!(id, episodes = a.state().episodes, "actor running");
    let r = a.run(&dir, &stop);
    dir.clear_ready(&name);
    r?;
    tracing::info!(id, episodes = a.state().episodes, "actor stopped");
    Ok(())
}

fn evaluate(args: EvaluateArgs) -> Result<()> {
    let EvaluateArgs {
        checkpoint,
        run_dir,
        config_only,
        trials,
        seed,
        test,
        policies,
        processes,
        no_lookahead,
        revisits,
        epsilon,
        json,
        out,
    } = args;
    use actor::evaluate::{self, Plan, PolicyKind, Source};
    test.check("actor evaluate", seed, trials, (run_dir.as_deref(), checkpoint.as_deref()))?;
    let source = match (&checkpoint, &run_dir) {
        (Some(c), _) => Some(Source::checkpoint(c)?),
        (None, Some(r)) => Some(Source::run_dir(r)?),
        (None, None) => None,
    };
    let cfg = match (&source, &config_only) {
        (Some(s), _) => s.cfg.clone(),
        (None, Some(f)) => common::config::Config::from_toml_file(f)?,
        (None, None) => anyhow::bail!("give --checkpoint DIR, --run-dir DIR or --config-only FILE"),
    };
    if source.is_none() && policies.contains(&PolicyKind::Rl) {
        anyhow::bail!(
            "--policies rl needs --checkpoint or --run-dir (with --config-only use --policies greedy,random)"
        );
    }
    let plan = Plan { trials, seed, policies, lookahead: !no_lookahead, revisits, epsilon };
    let processes = processes.unwrap_or_else(|| std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1));
    anyhow::ensure!(processes >= 1, "--processes must be at least 1");
    if let Some(s) = &source {
        tracing::info!(checkpoint = %s.checkpoint.display(), updates = s.updates, network = %s.cfg.network.name, trials, processes, "evaluating");
    }
    let bar = ProgressBar::new(trials * plan.policies.len() as u64);
    if !std::io::stderr().is_terminal() {
        bar.set_draw_target(ProgressDrawTarget::hidden());
    }
    bar.set_style(
        ProgressStyle::with_template("{bar:40} {pos}/{len} trials  {elapsed} (eta {eta})  {msg}").expect("template"),
    );
    let exe = std::env::current_exe().context("locating the actor binary")?;
    let (eval, results) = evaluate::evaluate(&exe, source.as_ref(), &cfg, &plan, processes, |r| {
        bar.set_message(format!("{} trial {} return {:.1}", r.policy.name(), r.trial, r.episode_return));
        bar.inc(1);
    })?;
    bar.finish_and_clear();
    if let Some(dir) = &out {
        evaluate::write_outputs(dir, &eval, &results)?;
        let tb = evaluate::write_final_clouds(dir, source.as_ref(), &cfg, &plan)?;
        tracing::info!(dir = %dir.display(), tensorboard = %tb.display(), "wrote trials.csv, evaluation.json and trial 0's final clouds (mesh summaries)");
    }
    if json {
        println!("{}", serde_json::to_string_pretty(&eval)?);
    } else {
        print!("{}", evaluate::table(&eval));
    }
    Ok(())
}

fn curve(args: CurveArgs) -> Result<()> {
    let CurveArgs { run_dir, trials, seed, points, processes, out, json } = args;
    let processes = processes.unwrap_or_else(|| std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1));
    anyhow::ensure!(processes >= 1, "--processes must be at least 1");
    let plan = actor::curve::CurvePlan { trials, seed, points, processes };
    let bar = ProgressBar::new(0);
    if !std::io::stderr().is_terminal() {
        bar.set_draw_target(ProgressDrawTarget::hidden());
    }
    bar.set_style(
        ProgressStyle::with_template("{bar:40} {pos}/{len} trials  {elapsed} (eta {eta})  {msg}").expect("template"),
    );
    let exe = std::env::current_exe().context("locating the actor binary")?;
    let (curve, evals) = actor::curve::run(&exe, &run_dir, &plan, |k, total, r| {
        bar.set_length(total as u64 * trials);
        let what = if k == 0 { "oracle".to_string() } else { format!("checkpoint {k} of {}", total - 1) };
        bar.set_message(format!("{what}: trial {} return {:.1}", r.trial, r.episode_return));
        bar.inc(1);
    })?;
    bar.finish_and_clear();
    let dir = out.unwrap_or_else(|| run_dir.join(format!("curve-{seed}")));
    let figures = actor::curve::write(&dir, &curve, &evals)?;
    tracing::info!(dir = %dir.display(), figure = %figures[0].display(), "wrote validation_curve.{{csv,json,png,svg}} and evaluations/");
    if json {
        println!("{}", serde_json::to_string_pretty(&curve)?);
    } else {
        print!("{}", actor::curve::table(&curve));
    }
    Ok(())
}

fn evaluate_worker(args: EvaluateWorkerArgs) -> Result<()> {
    let EvaluateWorkerArgs {
        checkpoint,
        config_file,
        config_toml,
        seed,
        policies,
        trials,
        no_lookahead,
        revisits,
        epsilon,
    } = args;
    use actor::evaluate::{self, Plan, Source};
    tch::set_num_threads(1);
    let source = match &checkpoint {
        Some(c) => Some(Source::checkpoint_with(c, config_file.as_deref())?),
        None => None,
    };
    let cfg = match (&source, &config_file, &config_toml) {
        (Some(s), _, _) => s.cfg.clone(),
        (None, Some(f), _) => common::config::Config::from_toml_file(f)?,
        (None, None, Some(t)) => common::config::Config::from_toml_str(t, std::path::Path::new("--config-toml"))?,
        (None, None, None) => {
            anyhow::bail!("evaluate-worker needs --checkpoint, --config-file or --config-toml")
        }
    };
    let plan = Plan { trials: trials.len() as u64, seed, policies, lookahead: !no_lookahead, revisits, epsilon };
    let mut stdout = std::io::stdout().lock();
    let mut err = None;
    evaluate::run_trials(source.as_ref(), &cfg, &plan, &trials, |r| {
        if let Err(e) = evaluate::write_line(&mut stdout, r) {
            err.get_or_insert(e);
        }
    })?;
    if let Some(e) = err {
        return Err(e).context("writing results to stdout");
    }
    Ok(())
}

fn net_memory(args: NetMemoryArgs) -> Result<()> {
    let NetMemoryArgs { config_file, batch } = args;
    let cfg = common::config::Config::from_toml_file(&config_file)?;
    anyhow::ensure!(batch >= 1, "--batch must be at least 1, got {batch}");
    tch::set_num_threads(1);
    let c = nets::bench::complexity(&cfg.network, batch)?;
    println!("{}", serde_json::to_string(&c)?);
    Ok(())
}

fn collect(args: CollectArgs) -> Result<()> {
    let CollectArgs {
        config,
        episodes,
        steps,
        policy: CollectPolicy::Random,
        out,
        seed,
        processes,
        episodes_per_shard,
        json,
        stop_after_shards,
    } = args;
    let cfg = config.resolve()?;
    let plan = actor::collect::CollectPlan { episodes, steps, seed, episodes_per_shard };
    let processes = processes.unwrap_or_else(|| std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1));
    let bar = ProgressBar::new(episodes as u64);
    if !std::io::stderr().is_terminal() {
        bar.set_draw_target(ProgressDrawTarget::hidden());
    }
    bar.set_style(
        ProgressStyle::with_template("{bar:40} {pos}/{len} episodes  {elapsed} (eta {eta})  {msg}").expect("template"),
    );
    let exe = std::env::current_exe().context("locating the actor binary")?;
    let fresh = actor::collect::new_manifest(&cfg, &plan);
    let m = actor::collect::run(&exe, &out, fresh, processes, stop_after_shards, |_, m| {
        let done: u32 = m.shards.iter().map(|s| s.episodes).sum();
        bar.set_position(done as u64);
        bar.set_message(format!("{} of {} shards", m.shards.len(), m.shard_count()));
    })?;
    bar.finish_and_clear();
    let (clouds, points, targets) = m.totals();
    if json {
        let v = serde_json::json!({
            "out": out, "episodes": m.episodes, "steps": m.steps, "seed": m.seed, "shards": m.shards.len(),
            "clouds": clouds, "points": points, "target_points": targets,
            "target_fraction": targets as f64 / points.max(1) as f64,
        });
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        println!(
            "{}: {} episodes x {} steps (seed {}), {} shards, {clouds} clouds, {points} points, {targets} target points ({:.2} %)",
            out.display(),
            m.episodes,
            m.steps,
            m.seed,
            m.shards.len(),
            100.0 * targets as f64 / points.max(1) as f64
        );
    }
    Ok(())
}

fn inspect_discriminator(args: InspectDiscriminatorArgs) -> Result<()> {
    let InspectDiscriminatorArgs { checkpoint, episodes, seed, test, save_ply, json } = args;
    test.check("actor inspect-discriminator", seed, episodes, (None, Some(&checkpoint)))?;
    tch::set_num_threads(1);
    let dir = nets::discriminator::model::resolve_checkpoint(&checkpoint)?;
    let bytes = nets::checkpoint::CheckpointStore::read_attachment(&dir, nets::checkpoint::CONFIG_FILE)?
        .with_context(|| format!("{}: the checkpoint carries no config.toml", dir.display()))?;
    let mut cfg = common::config::Config::from_toml_str(
        &String::from_utf8(bytes).context("config.toml is not UTF-8")?,
        &dir.join(nets::checkpoint::CONFIG_FILE),
    )?;
    cfg.reward.labels = common::config::LabelSource::Oracle;
    let disc = actor::labeler::DiscriminatorLabeler::load(&dir, &cfg)?;
    let mut env = Env::from_config(&cfg)?;
    let bar = ProgressBar::new(episodes);
    if json || !std::io::stderr().is_terminal() {
        bar.set_draw_target(ProgressDrawTarget::hidden());
    }
    bar.set_style(
        ProgressStyle::with_template("{bar:40} {pos}/{len} episodes  {elapsed} (eta {eta})").expect("template"),
    );
    let r = actor::inspect::inspect(&mut env, &disc, episodes, seed, save_ply.as_deref(), |e| bar.set_position(e))?;
    bar.finish_and_clear();
    if json {
        println!("{}", serde_json::to_string_pretty(&r)?);
    } else {
        print!("{}", actor::inspect::table(&r));
    }
    Ok(())
}

fn collect_worker(args: CollectWorkerArgs) -> Result<()> {
    let CollectWorkerArgs { out, shards } = args;
    actor::collect::worker(&out, &shards, &mut std::io::stdout().lock())?;
    Ok(())
}

fn bench_sim(args: BenchSimArgs) -> Result<()> {
    let BenchSimArgs { config, scenario, poses, rounds, json } = args;
    let mut cfg = config.resolve()?;
    if let Some(s) = scenario {
        cfg.scenario.name = s;
    }
    anyhow::ensure!(poses >= 1 && rounds >= 1, "--poses and --rounds must be >= 1");
    let sc = Scenario::load(&cfg.scenario.name).with_context(|| format!("--scenario {}", cfg.scenario.name))?;
    let rows = sim::bench::bench(&sc, &cfg, &sim::bench::RESOLUTIONS, poses, rounds)?;
    if json {
        println!("{}", serde_json::to_string_pretty(&rows)?);
    } else {
        print!("{}", sim::bench::table(&rows));
    }
    Ok(())
}
