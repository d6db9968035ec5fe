//! `learner`: the pointseek learner process and its tools.

use anyhow::Result;
use clap::{Parser, Subcommand};
use common::config::ConfigArgs;

#[derive(Parser)]
#[command(name = "learner", version = nets::VERSION_LINE, about = "pointseek learner: Rainbow updates, checkpoints, weight broadcast")]
struct Cli {
    #[command(flatten)]
    log: common::logging::LogArgs,
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Print the tch/libtorch versions, the threads libtorch uses and whether CUDA is usable.
    Info(InfoArgs),
    /// Resolve a config (preset → file → --set) and validate it.
    Config(ConfigCmdArgs),
    /// Build a network with the resolved config's sizes and print its parameter count and size.
    Params(ParamsArgs),
    /// Train: sample batches from the run's replay server, update, publish weights, checkpoint.
    /// Stops on SIGTERM/SIGINT with a final checkpoint.
    Train(TrainArgs),
    /// Central inference (`actors.inference = "central"`): answer the run's actors' observations
    /// with batched forwards of the newest weights until SIGTERM/SIGINT (the supervisor starts it).
    Infer(InferArgs),
    /// Time one whole Rainbow update (3 forwards, 1 backward, Adam) for the resolved config on
    /// synthetic full clouds, at each thread count; prints a table (or JSON) with speedups over
    /// the first thread count.
    BenchUpdate(BenchUpdateArgs),
    /// Time forward and forward+backward of each RL variant (cpu and paper presets, batch 16 and 1)
    /// and FPS vs CSS at the paper's sizes, on this machine's CPU.
    BenchNet(BenchNetArgs),
    /// The chaos envelope of the update (issue 44's instrument B): per batch stream, how far a
    /// run from a start perturbed by half an f32 ulp (rounding only) and a candidate config drift
    /// from the reference; weight distance, loss gap, greedy agreement and Q RMSE.
    Chaos(ChaosArgs),
}

/// The arguments of `learner chaos`.
#[derive(clap::Args)]
struct ChaosArgs {
    #[command(flatten)]
    config: ConfigArgs,
    /// Batch streams.
    #[arg(long, default_value_t = 8)]
    streams: u64,
    /// Updates at which the runs are compared (comma-separated, ascending; the last is the run's length).
    #[arg(long, value_delimiter = ',', default_values_t = [20, 50, 100, 200])]
    at: Vec<u64>,
    /// Transitions per batch.
    #[arg(long, default_value_t = 32)]
    batch: usize,
    /// Held-out observations for the greedy-action and Q comparisons.
    #[arg(long, default_value_t = 64)]
    held_out: usize,
    /// The candidate: the config with this override too (repeatable, e.g. `--candidate
    /// learner.some_lever=true`). Without one, only the rounding envelope is measured.
    #[arg(long = "candidate", value_name = "KEY=VALUE")]
    candidate: Vec<String>,
    /// Print one JSON object.
    #[arg(long)]
    json: bool,
}

/// The arguments of `learner info`.
#[derive(clap::Args)]
struct InfoArgs {
    /// Print one JSON object.
    #[arg(long)]
    json: bool,
}

/// The arguments of `learner config`.
#[derive(clap::Args)]
struct ConfigCmdArgs {
    #[command(flatten)]
    config: ConfigArgs,
    /// Print the resolved config as TOML.
    #[arg(long)]
    print: bool,
}

/// The arguments of `learner params`.
#[derive(clap::Args)]
struct ParamsArgs {
    #[command(flatten)]
    config: ConfigArgs,
    /// The network (`Core-Repres+Tail`, e.g. encdec-css-rl, segm-rl); default: the config's.
    #[arg(long)]
    net: Option<common::config::NetworkName>,
    /// Print one JSON object with the fields net, params and mib.
    #[arg(long)]
    json: bool,
}

/// The arguments of `learner train`.
#[derive(clap::Args)]
struct TrainArgs {
    /// The run directory (its config.toml is used).
    #[arg(long)]
    run_dir: std::path::PathBuf,
    /// Continue from the newest good checkpoint in the run directory.
    #[arg(long)]
    resume: bool,
    /// Stop after this many updates in total.
    #[arg(long)]
    max_updates: Option<u64>,
}

/// The arguments of `learner infer`.
#[derive(clap::Args)]
struct InferArgs {
    /// The run directory (its config.toml is used).
    #[arg(long)]
    run_dir: std::path::PathBuf,
}

/// The arguments of `learner bench-update`.
#[derive(clap::Args)]
struct BenchUpdateArgs {
    #[command(flatten)]
    config: ConfigArgs,
    /// libtorch CPU thread counts to time (repeatable; the first is the baseline).
    #[arg(long = "threads", default_values_t = [1, 2])]
    threads: Vec<i32>,
    /// Timed updates per thread count (after two warm-up updates).
    #[arg(long, default_value_t = 20)]
    reps: usize,
    /// Print one JSON object.
    #[arg(long)]
    json: bool,
}

/// The arguments of `learner bench-net`.
#[derive(clap::Args)]
struct BenchNetArgs {
    /// Repetitions per measurement with the cpu preset (after one warm-up).
    #[arg(long, default_value_t = 10)]
    reps: usize,
    /// Repetitions per measurement with the paper preset.
    #[arg(long, default_value_t = 2)]
    paper_reps: usize,
    /// Skip the paper-preset networks (they need several GB of memory and minutes).
    #[arg(long)]
    no_paper: bool,
    /// Time only these RL networks (repeatable); default: encdec-css-rl, encdec-fps-rl, segm-rl,
    /// classif-css-rl, classif-fps-rl.
    #[arg(long = "net")]
    nets: Vec<common::config::NetworkName>,
    /// libtorch CPU threads (default: libtorch's choice).
    #[arg(long)]
    threads: Option<i32>,
    /// Print one JSON object.
    #[arg(long)]
    json: bool,
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    cli.log.init();
    match cli.cmd {
        Cmd::Info(a) => info(a),
        Cmd::Config(a) => config(a),
        Cmd::Params(a) => params(a),
        Cmd::Train(a) => train(a),
        Cmd::Infer(a) => infer(a),
        Cmd::BenchUpdate(a) => bench_update(a),
        Cmd::BenchNet(a) => bench_net(a),
        Cmd::Chaos(a) => chaos(a),
    }
}

fn info(args: InfoArgs) -> Result<()> {
    let InfoArgs { json } = args;
    let info = learner::TorchInfo::probe();
    if json {
        println!("{}", serde_json::to_string_pretty(&info)?);
    } else {
        println!("{info}");
    }
    Ok(())
}

fn config(args: ConfigCmdArgs) -> Result<()> {
    let ConfigCmdArgs { config, print } = args;
    let cfg = config.resolve()?;
    if print {
        print!("{}", cfg.to_toml());
    } else {
        println!("config ok (preset {}, network {})", cfg.preset, cfg.network.name);
    }
    Ok(())
}

fn params(args: ParamsArgs) -> Result<()> {
    let ParamsArgs { config, net, json } = args;
    let cfg = config.resolve()?;
    let name = net.unwrap_or(cfg.network.name);
    let (report, count) = nets::bench::params(&cfg.network, name)?;
    if json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        println!(
            "{}: {} parameters ({:.1} M), {:.1} MiB with {} buffer elements (preset {})",
            report.net,
            report.params,
            report.params as f64 / 1e6,
            report.mib,
            count.elements - count.params,
            cfg.preset.name()
        );
    }
    Ok(())
}

fn train(args: TrainArgs) -> Result<()> {
    let TrainArgs { run_dir, resume, max_updates } = args;
    let stop = common::run::stop_flag()?;
    let (dir, cfg) = common::run::RunDir::open(&run_dir)?;
    let _lock = dir.hold_lock()?;
    let mut learner = learner::train::open(&dir, &cfg, resume)?;
    let transport = transport::Ipc::of_run(&dir, &cfg);
    let mut client = transport::client::LearnerClient::new(&transport, &cfg)?;
    let limits = learner::train::RunLimits { max_updates };
    learner::train::run(&mut learner, &mut client, &dir, &stop, &limits)?;
    Ok(())
}

fn infer(args: InferArgs) -> Result<()> {
    let InferArgs { run_dir } = args;
    let stop = common::run::stop_flag()?;
    let (dir, cfg) = common::run::RunDir::open(&run_dir)?;
    let _lock = dir.hold_lock()?;
    learner::configure_allocator(&cfg);
    let transport = transport::Ipc::of_run(&dir, &cfg);
    let mut service = learner::inference::InferenceService::new(&cfg, &transport)?;
    tracing::info!(
        device = ?service.device(),
        max_batch = cfg.actors.inference_batch(),
        gather_us = cfg.actors.inference_gather_us,
        "inference service ready"
    );
    dir.mark_ready("inference")?;
    let r = service.run(&stop, Some(&dir.metrics().join("inference.json")));
    dir.clear_ready("inference");
    let s = r?;
    tracing::info!(
        answered = s.answered,
        batches = s.batches,
        mean_batch = s.mean_batch(),
        "inference service stopped"
    );
    Ok(())
}

fn chaos(args: ChaosArgs) -> Result<()> {
    use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
    use std::io::IsTerminal;
    let ChaosArgs { config, streams, at, batch, held_out, candidate, json } = args;
    let cfg = config.resolve()?;
    let cand_cfg = if candidate.is_empty() {
        None
    } else {
        let mut sets = config.set.clone();
        sets.extend(candidate.iter().cloned());
        Some(common::config::Config::resolve(config.preset, config.config.as_deref(), &sets)?)
    };
    let spec = learner::chaos::ChaosSpec { streams, checkpoints: at, batch, held_out };
    let runs = streams * if cand_cfg.is_some() { 3 } else { 2 };
    let bar = ProgressBar::new(runs);
    if !std::io::stderr().is_terminal() {
        bar.set_draw_target(ProgressDrawTarget::hidden());
    }
    bar.set_style(ProgressStyle::with_template("{bar:40} {pos}/{len} runs  {elapsed} (eta {eta})").expect("template"));
    let r = learner::chaos::chaos(&cfg, cand_cfg.as_ref().map(|c| (c, candidate.clone())), &spec, || bar.inc(1))?;
    bar.finish_and_clear();
    if json {
        println!("{}", serde_json::to_string_pretty(&r)?);
        return Ok(());
    }
    println!("{}: {} streams, batch {}, {} held-out observations", r.net, r.streams, r.batch, r.held_out);
    let table = |label: &str, rows: &[learner::chaos::CheckpointDrift]| {
        println!("{label}");
        println!(
            "{:>8} {:>14} {:>14} {:>12} {:>12} {:>10}",
            "updates", "weights (med)", "weights (max)", "loss gap", "greedy agr.", "Q RMSE"
        );
        for c in rows {
            println!(
                "{:>8} {:>14.3e} {:>14.3e} {:>12.3e} {:>12.3} {:>10.3e}",
                c.updates,
                c.median_weight_distance,
                c.max_weight_distance,
                c.median_loss_gap,
                c.median_greedy_agreement,
                c.median_q_rmse
            );
        }
    };
    table("R' (its start perturbed by half an ulp) against R, medians over streams but the max column:", &r.rounding);
    if let Some(sets) = &r.candidate {
        table(&format!("the candidate ({}) against R:", sets.join(" ")), &r.candidate_drift);
        let pass = r.candidate_passes.unwrap_or(false);
        println!(
            "candidate {}: median weight distance <= 1.5x R''s and max <= 2x R''s at every checkpoint",
            if pass { "passes" } else { "FAILS" }
        );
    }
    Ok(())
}

fn bench_update(args: BenchUpdateArgs) -> Result<()> {
    let BenchUpdateArgs { config, threads, reps, json } = args;
    let cfg = config.resolve()?;
    let r = learner::bench::bench_update(&cfg, &threads, reps)?;
    if json {
        println!("{}", serde_json::to_string_pretty(&r)?);
    } else {
        println!("{} ({} params), batch {}, {} points per cloud", r.net, r.params, r.batch_size, r.max_points);
        let f = &r.flops_per_update;
        println!(
            "one update: {:.3} GFLOP ({:.3} forward, {:.3} backward; matrix products only)",
            f.total() as f64 / 1e9,
            f.forward as f64 / 1e9,
            f.backward as f64 / 1e9
        );
        println!(
            "{:>8} {:>10} {:>10} {:>10} {:>8} {:>10} {:>12} {:>9}",
            "threads",
            "median ms",
            "min ms",
            "updates/s",
            "speedup",
            "GFLOP/s",
            format!("matmul{}", r.matmul_n),
            "fraction"
        );
        for row in &r.rows {
            println!(
                "{:>8} {:>10.1} {:>10.1} {:>10.2} {:>8.2} {:>10.2} {:>12.2} {:>9.3}",
                row.threads,
                row.median_ms,
                row.min_ms,
                row.updates_per_second,
                row.speedup,
                row.achieved_gflops,
                row.matmul_gflops,
                row.fraction_of_matmul
            );
        }
    }
    Ok(())
}

fn bench_net(args: BenchNetArgs) -> Result<()> {
    let BenchNetArgs { reps, paper_reps, no_paper, nets: only, threads, json } = args;
    if let Some(t) = threads {
        tch::set_num_threads(t);
    }
    let report = nets::bench::run(reps, paper_reps, !no_paper, &only, |line| {
        if !json {
            println!("{line}");
        }
    })?;
    if json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    }
    Ok(())
}
