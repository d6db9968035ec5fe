//! `report`: the paper's figures and a Markdown summary of one or more runs (see
//! [`eval::report`]).

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Parser;

#[derive(Parser)]
#[command(
    name = "report",
    version,
    about = "Write a run's report: paired evaluation, Fig. 3 left/right, Fig. 4, Fig. 5, Table 1 and report.md"
)]
struct Cli {
    /// The main run directory (its newest good checkpoint is evaluated and drawn).
    #[arg(long)]
    run_dir: PathBuf,
    /// Further runs for the learning curves and the tables (repeatable).
    #[arg(long)]
    compare: Vec<PathBuf>,
    /// Paired trials per policy.
    #[arg(long, default_value_t = 100)]
    trials: u64,
    /// Evaluation seed (default a validation seed; a test seed needs --test, README "Seeds").
    #[arg(long, default_value_t = common::seeds::VALIDATION_SEEDS[0])]
    seed: u64,
    /// Allow a test seed (looked at once per final model); each run's use is appended to its
    /// run directory's `test-uses` log.
    #[arg(long)]
    test: bool,
    /// Worker processes per evaluation (default: the number of cores).
    #[arg(long)]
    processes: Option<usize>,
    /// Output directory (default: RUN_DIR/report).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Directory of the actor binary (default: beside this one).
    #[arg(long)]
    bin_dir: Option<PathBuf>,
    /// What the rl policy and the oracle do on returning to a state they were in before (see
    /// `actor evaluate --revisits`; default plain greedy, the paper's protocol).
    #[arg(long, value_enum, default_value_t = sim::policy::Revisits::Allow)]
    revisits: sim::policy::Revisits,
    #[command(flatten)]
    log: common::logging::LogArgs,
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    cli.log.init();
    let bin_dir = match cli.bin_dir {
        Some(d) => d,
        None => std::env::current_exe().context("locating this binary")?.parent().map(Into::into).unwrap_or_default(),
    };
    for dir in std::iter::once(&cli.run_dir).chain(&cli.compare) {
        common::seeds::check_and_log("report", cli.seed, cli.test, cli.trials, None, Some(dir), None)?;
    }
    let processes = cli.processes.unwrap_or_else(|| std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1));
    let req = eval::report::Request {
        run_dir: cli.run_dir,
        compare: cli.compare,
        trials: cli.trials,
        seed: cli.seed,
        processes,
        out: cli.out,
        bin_dir,
        revisits: cli.revisits,
    };
    let (dir, summary) = eval::report::report(&req)?;
    for r in &summary.runs {
        if let Some(c) = r.evaluation.paired.get("rl_vs_greedy") {
            println!("{}: {}", r.name, eval::report::verdict("rl", "greedy", c));
        }
    }
    println!("report: {}", dir.join("report.md").display());
    Ok(())
}
