//! `supervise`: runs one pointseek training run (what `deploy/launch.sh` execs).

use std::path::PathBuf;
use std::time::Duration;

use anyhow::Result;
use clap::Parser;
use common::config::ConfigArgs;

#[derive(Parser)]
#[command(
    name = "supervise",
    version,
    about = "Start replay, learner and N actors; restart any that crashes; stop cleanly on Ctrl-C/SIGTERM"
)]
struct Cli {
    /// Actor processes (default: actors.count of the config).
    #[arg(long)]
    actors: Option<usize>,
    #[command(flatten)]
    config: ConfigArgs,
    /// Run directory of a new run (default: <run.root>/<run.name or a UTC timestamp>).
    #[arg(long, conflicts_with = "resume")]
    run_dir: Option<PathBuf>,
    /// Resume the run in this directory from its newest good checkpoint (its config.toml is used).
    #[arg(long)]
    resume: Option<PathBuf>,
    /// Stop after this many seconds.
    #[arg(long)]
    duration: Option<u64>,
    /// Stop after this many episodes in total.
    #[arg(long)]
    max_episodes: Option<u64>,
    /// The run's budget in learner updates: the learner writes its final checkpoint and a
    /// completion marker, the actors are stopped and the run ends with exit 0 (a learner that
    /// exits without the marker is restarted as a crash). Bound experiments by this, not by time.
    #[arg(long)]
    max_updates: Option<u64>,
    /// Directory of the replay, learner and actor binaries (default: beside this one).
    #[arg(long)]
    bin_dir: Option<PathBuf>,
    /// No progress bar.
    #[arg(long)]
    no_progress: bool,
    /// Seconds each process may take to become ready.
    #[arg(long, default_value_t = 180)]
    ready_timeout: u64,
    /// Seconds each process may take to stop after SIGTERM before it is killed.
    #[arg(long, default_value_t = 120)]
    stop_timeout: u64,
    /// Restarts allowed per process within --restart-window seconds; one more crash stops the run.
    #[arg(long, default_value_t = 5)]
    max_restarts: usize,
    /// The window of --max-restarts, in seconds.
    #[arg(long, default_value_t = 300)]
    restart_window: u64,
    #[command(flatten)]
    log: common::logging::LogArgs,
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    cli.log.init();
    if cli.resume.is_some() && (cli.config.config.is_some() || !cli.config.set.is_empty()) {
        anyhow::bail!("--resume uses the run directory's config.toml: --config and --set cannot be combined with it");
    }
    let actors = match (cli.actors, &cli.resume) {
        (Some(n), _) => n,
        (None, Some(dir)) => common::run::RunDir::open(dir)?.1.actors.count,
        (None, None) => cli.config.resolve()?.actors.count,
    };
    anyhow::ensure!(actors >= 1, "--actors must be at least 1");
    let opts = supervisor::Options {
        actors,
        config: cli.config,
        run_dir: cli.run_dir,
        resume: cli.resume,
        duration: cli.duration.map(Duration::from_secs),
        max_episodes: cli.max_episodes,
        max_updates: cli.max_updates,
        bin_dir: cli.bin_dir,
        progress: !cli.no_progress,
        ready_timeout: Duration::from_secs(cli.ready_timeout),
        stop_timeout: Duration::from_secs(cli.stop_timeout),
        max_restarts: cli.max_restarts,
        restart_window: Duration::from_secs(cli.restart_window),
    };
    let sup = supervisor::Supervisor::start(opts)?;
    let code = sup.run()?;
    std::process::exit(code);
}
