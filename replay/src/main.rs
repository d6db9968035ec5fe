//! `replay`: the replay server process and its tools.
//!
//! - `replay serve --run-dir DIR [--restore]`: serve the run's iceoryx2 services until SIGTERM/SIGINT
//!   (snapshots every `replay.snapshot_interval_s` and on shutdown when `replay.snapshot_on_shutdown`,
//!   into `<run dir>/replay/snap-<n>/`, the newest `replay.keep_snapshots` kept);
//! - `replay stats [--json] [--watch] --run-dir DIR | --addr HOST:PORT`: what the server is doing;
//! - `replay snapshot --run-dir DIR`: write a snapshot now;
//! - `replay bench [--json]`: throughput and latency against a memcpy ceiling.

mod bench;
mod loadgen;

use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::time::Duration;

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand};
use common::config::{Config, ConfigArgs};
use common::run::RunDir;
use replay::server::SnapshotOptions;
use replay::stats::Stats;
use transport::Ipc;

#[derive(Parser)]
#[command(name = "replay", about = "pointseek's prioritized replay server")]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(clap::Args, Clone)]
struct RunArgs {
    /// The run directory (its config.toml is used; created from the config flags if missing).
    #[arg(long)]
    run_dir: PathBuf,
    #[command(flatten)]
    config: ConfigArgs,
}

impl RunArgs {
    fn open(&self) -> Result<(RunDir, Config)> {
        if self.run_dir.join("config.toml").exists() {
            Ok(RunDir::open(&self.run_dir)?)
        } else {
            let cfg = self.config.resolve()?;
            Ok((RunDir::create(&self.run_dir, &cfg)?, cfg))
        }
    }
}

fn transport(dir: &RunDir, cfg: &Config) -> Ipc {
    Ipc::of_run(dir, cfg)
}

#[derive(Subcommand)]
enum Cmd {
    /// Serve until SIGTERM/SIGINT.
    Serve {
        #[command(flatten)]
        run: RunArgs,
        /// Restore the contents from the newest good snapshot in `<run dir>/replay/` (a corrupt
        /// one is refused by name and the previous one used; with none, start empty and say so).
        #[arg(long)]
        restore: bool,
        /// Keep the rate limiter's counters from the snapshot instead of resetting them.
        #[arg(long)]
        keep_rate_limiter: bool,
    },
    /// Show what a running server is doing.
    Stats {
        /// Run directory of the server (reads the endpoint address from it).
        #[arg(long, conflicts_with = "addr")]
        run_dir: Option<PathBuf>,
        /// Address of the metrics endpoint (host:port).
        #[arg(long)]
        addr: Option<String>,
        /// Print JSON.
        #[arg(long)]
        json: bool,
        /// Refresh every second until interrupted.
        #[arg(long)]
        watch: bool,
    },
    /// Ask a running server to write a snapshot now.
    Snapshot {
        /// Run directory of the server.
        #[arg(long)]
        run_dir: PathBuf,
    },
    /// Remove what dead processes left in iceoryx2's shared memory (their nodes and the ports they
    /// held); prints `cleaned N failed M`. The supervisor runs it before starting and after
    /// stopping a run, and before restarting a crashed process.
    Cleanup {
        /// Print JSON (`{"cleaned": N, "failed": M}`).
        #[arg(long)]
        json: bool,
    },
    /// Benchmark: inserts/s over iceoryx2 (1, 2, 4 publisher processes) vs memcpy, sampling
    /// latency, priority updates/s.
    Bench {
        /// Print JSON.
        #[arg(long)]
        json: bool,
        /// Smaller sizes (10^4 and 10^5 items) for a quick look.
        #[arg(long)]
        quick: bool,
        /// cloud.max_points of the benchmark messages.
        #[arg(long, default_value_t = 512)]
        points: usize,
        /// Run one phase only (e.g. under `perf record`): `inserts` or `sampling` (default: both).
        #[arg(long, value_enum)]
        only: Option<bench::Phase>,
    },
    /// (internal) A publisher process: send synthetic transitions as one actor.
    #[command(hide = true)]
    Publish(loadgen::PublishArgs),
    /// (internal) A sampler process: request batches and send priority updates.
    #[command(hide = true)]
    Sample {
        #[command(flatten)]
        run: RunArgs,
        #[arg(long, default_value_t = 16)]
        batch: usize,
        /// Stop after this many batches.
        #[arg(long)]
        batches: u64,
        /// Give up after this many seconds.
        #[arg(long, default_value_t = 120)]
        deadline_s: u64,
    },
}

fn endpoint_path(dir: &Path) -> PathBuf {
    dir.join("replay").join("endpoint")
}

fn main() -> Result<()> {
    common::logging::init(None);
    let cli = Cli::parse();
    match cli.cmd {
        Cmd::Serve { run, restore, keep_rate_limiter } => serve(&run, restore, keep_rate_limiter),
        Cmd::Stats { run_dir, addr, json, watch } => {
            let addr = match (addr, run_dir) {
                (Some(a), _) => a,
                (None, Some(d)) => read_endpoint(&d)?,
                (None, None) => bail!("give --run-dir DIR or --addr HOST:PORT"),
            };
            loop {
                let body = replay::metrics::http(&addr, "GET", "/stats.json", Duration::from_secs(5), None)
                    .with_context(|| format!("no replay server answering at {addr}"))?;
                let s: Stats = serde_json::from_str(&body).context("stats endpoint sent invalid JSON")?;
                if json {
                    println!("{}", serde_json::to_string_pretty(&s)?);
                } else {
                    if watch {
                        print!("\x1b[2J\x1b[H");
                    }
                    print!("{}", s.render_text());
                }
                if !watch {
                    return Ok(());
                }
                std::thread::sleep(Duration::from_secs(1));
            }
        }
        Cmd::Snapshot { run_dir } => {
            let addr = read_endpoint(&run_dir)?;
            let token_path = replay::metrics::snapshot_token_path(&run_dir);
            let token = std::fs::read_to_string(&token_path).with_context(|| {
                format!("reading the snapshot token {} (written by the running replay server)", token_path.display())
            })?;
            let body = replay::metrics::http(&addr, "POST", "/snapshot", Duration::from_secs(600), Some(token.trim()))
                .with_context(|| format!("snapshot request to {addr} failed"))?;
            println!("snapshot written: {}", body.trim());
            Ok(())
        }
        Cmd::Cleanup { json } => {
            let (cleaned, failed) = transport::cleanup_dead_nodes().context("cleaning up dead iceoryx2 nodes")?;
            if json {
                println!("{}", serde_json::json!({ "cleaned": cleaned, "failed": failed }));
            } else {
                println!("cleaned {cleaned} failed {failed}");
            }
            Ok(())
        }
        Cmd::Bench { json, quick, points, only } => bench::run(json, quick, points, only),
        Cmd::Publish(args) => loadgen::publish(&args),
        Cmd::Sample { run, batch, batches, deadline_s } => loadgen::sample(&run, batch, batches, deadline_s),
    }
}

fn read_endpoint(dir: &Path) -> Result<String> {
    let p = endpoint_path(dir);
    let s = std::fs::read_to_string(&p)
        .with_context(|| format!("cannot read {} (is `replay serve` running for this run?)", p.display()))?;
    Ok(s.trim().to_string())
}

fn serve(run: &RunArgs, restore: bool, keep_rate_limiter: bool) -> Result<()> {
    let stop = common::run::stop_flag()?;
    let (dir, mut cfg) = run.open()?;
    let _lock = dir.hold_lock()?;
    if keep_rate_limiter {
        cfg.replay.reset_rate_limiter_on_restore = false;
    }
    let t = transport(&dir, &cfg);
    let snap = SnapshotOptions::from_config(&cfg, dir.replay(), restore);
    let server = replay::Server::spawn(&cfg, t.clone(), Some(snap)).context("starting the replay server")?;
    server.shared().set_hosts(common::run::host_name(&cfg.transport), common::run::bridge_hosts_path(dir.root()));
    // The token of POST /snapshot: new at every start, readable by the run's owner only.
    let token = common::run::new_token();
    let token_path = replay::metrics::snapshot_token_path(dir.root());
    common::run::write_atomic_private(&token_path, format!("{token}\n").as_bytes())
        .with_context(|| format!("writing {}", token_path.display()))?;
    server.shared().set_snapshot_token(token);
    let metrics = replay::metrics::serve(cfg.replay.metrics_port, server.shared())?;
    common::run::write_atomic(&endpoint_path(dir.root()), format!("{}\n", metrics.addr).as_bytes())?;
    dir.mark_ready("replay")?;
    let est_gib = cfg.replay.capacity as f64 * (110.0 + 6.0 * cfg.cloud.max_points as f64) / (1u64 << 30) as f64;
    tracing::info!(
        transport = %t.prefix(),
        metrics = %metrics.addr,
        capacity = cfg.replay.capacity,
        full_table_gib = format!("{est_gib:.2}"),
        "replay server ready"
    );
    println!("replay: ready services={} metrics=http://{}/metrics", t.prefix(), metrics.addr);
    while !stop.load(Ordering::SeqCst) {
        std::thread::sleep(Duration::from_millis(20));
    }
    tracing::info!("replay server shutting down");
    dir.clear_ready("replay");
    let state = server.stop().context("stopping the replay server")?;
    let c = state.table.counters();
    println!(
        "replay: stopped size={} inserts={} rejected={} sampled={} updates_dropped={}",
        state.table.len(),
        c.inserts,
        state.table.rejected_total(),
        c.sampled,
        c.counts.updates_dropped
    );
    let _ = std::fs::remove_file(endpoint_path(dir.root()));
    Ok(())
}
