//! `learner`: the pointseek learner process and its tools.

use anyhow::Result;
use clap::{Parser, Subcommand};
use common::config::ConfigArgs;

#[derive(Parser)]
#[command(name = "learner", version = learner::VERSION_LINE, about = "pointseek learner: Rainbow updates, checkpoints, weight broadcast")]
struct Cli {
    /// Log format: text (default) or json.
    #[arg(long, global = true)]
    log_format: Option<common::logging::LogFormat>,
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Print the tch/libtorch versions, the threads libtorch uses and whether CUDA is usable.
    Info {
        /// Print one JSON object.
        #[arg(long)]
        json: bool,
    },
    /// Resolve a config (preset → file → --set) and validate it.
    Config {
        #[command(flatten)]
        config: ConfigArgs,
        /// Print the resolved config as TOML.
        #[arg(long)]
        print: bool,
    },
    /// Build a network with the resolved config's sizes and print its parameter count and size.
    Params {
        #[command(flatten)]
        config: ConfigArgs,
        /// The network (`Core-Repres+Tail`, e.g. encdec-css-rl, segm-rl); default: the config's.
        #[arg(long)]
        net: Option<common::config::NetworkName>,
        /// Print one JSON object with the fields net, params and mib.
        #[arg(long)]
        json: bool,
    },
    /// Train: sample batches from the run's replay server, update, publish weights, checkpoint.
    /// Stops on SIGTERM/SIGINT with a final checkpoint.
    Train {
        /// The run directory (its config.toml is used).
        #[arg(long)]
        run_dir: std::path::PathBuf,
        /// Continue from the newest good checkpoint in the run directory.
        #[arg(long)]
        resume: bool,
        /// Stop after this many updates in total.
        #[arg(long)]
        max_updates: Option<u64>,
    },
    /// Time one whole Rainbow update (3 forwards, 1 backward, Adam) for the resolved config on
    /// synthetic full clouds, at each thread count; prints a table (or JSON) with speedups over
    /// the first thread count.
    BenchUpdate {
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
    },
    /// Time forward and forward+backward of each RL variant (cpu and paper presets, batch 16 and 1)
    /// and FPS vs CSS at the paper's sizes, on this machine's CPU.
    BenchNet {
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
    },
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    common::logging::init(cli.log_format);
    match cli.cmd {
        Cmd::Info { json } => {
            let info = learner::TorchInfo::probe();
            if json {
                println!("{}", serde_json::to_string_pretty(&info)?);
            } else {
                println!("{info}");
            }
        }
        Cmd::Config { config, print } => {
            let cfg = config.resolve()?;
            if print {
                print!("{}", cfg.to_toml());
            } else {
                println!("config ok (preset {}, network {})", cfg.preset, cfg.network.name);
            }
        }
        Cmd::Params { config, net, json } => {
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
        }
        Cmd::Train { run_dir, resume, max_updates } => {
            let stop = common::run::stop_flag()?;
            let (dir, cfg) = common::run::RunDir::open(&run_dir)?;
            let mut learner = learner::train::open(&dir, &cfg, resume)?;
            let transport = replay::transport::Ipc::new(&dir.service_prefix(&cfg), &cfg.replay, cfg.cloud.max_points);
            let mut client = replay::client::LearnerClient::new(&transport, &cfg)?;
            let limits = learner::train::RunLimits { max_updates };
            learner::train::run(&mut learner, &mut client, &dir, &stop, &limits)?;
        }
        Cmd::BenchUpdate { config, threads, reps, json } => {
            let cfg = config.resolve()?;
            let r = learner::bench::bench_update(&cfg, &threads, reps)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&r)?);
            } else {
                println!("{} ({} params), batch {}, {} points per cloud", r.net, r.params, r.batch_size, r.max_points);
                println!("{:>8} {:>10} {:>10} {:>10} {:>8}", "threads", "median ms", "min ms", "updates/s", "speedup");
                for row in &r.rows {
                    println!("{:>8} {:>10.1} {:>10.1} {:>10.2} {:>8.2}", row.threads, row.median_ms, row.min_ms, row.updates_per_second, row.speedup);
                }
            }
        }
        Cmd::BenchNet { reps, paper_reps, no_paper, nets: only, threads, json } => {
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
        }
    }
    Ok(())
}
