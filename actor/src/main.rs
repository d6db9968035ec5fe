//! `actor`: pointseek's simulator tools (baseline episodes, benchmark) and, later, rollout actors.

use std::io::IsTerminal;
use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand, ValueEnum};
use common::config::ConfigArgs;
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

use actor::env::Env;
use actor::policy::{GreedyPolicy, Policy, RandomPolicy};
use actor::scenario::Scenario;
use actor::simulate;

#[derive(Parser)]
#[command(name = "actor", version, about = "pointseek actor: the active search and coverage simulator and its baselines")]
struct Cli {
    /// Log format: text (default) or json.
    #[arg(long, global = true)]
    log_format: Option<common::logging::LogFormat>,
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

#[derive(Subcommand)]
enum Cmd {
    /// Run episodes with a baseline policy and print per-episode returns (or one JSON summary).
    Simulate {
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
        /// Run seed (episode seeds derive from it).
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Print one JSON object (summary with per-episode results) instead of text.
        #[arg(long)]
        json: bool,
        /// Write each episode's final cloud as PLY into this folder.
        #[arg(long, value_name = "DIR")]
        save_ply: Option<PathBuf>,
        /// Write a top-down PNG of each episode (scene, trajectory, cloud by height) into this folder.
        #[arg(long, value_name = "DIR")]
        save_png: Option<PathBuf>,
    },
    /// Run as rollout actor `--id` of the run in `--run-dir` (started by the supervisor): play
    /// episodes with the newest weights, send transitions to the replay server, until SIGTERM.
    Run {
        /// The run directory (its config.toml is used).
        #[arg(long)]
        run_dir: PathBuf,
        /// Actor id (kept across restarts; selects the RNG stream and, with Ape-X, ε).
        #[arg(long)]
        id: u32,
    },
    /// Learnability probe: train the configured network with the real learner on the one-step
    /// oracle's returns (blocked moves 0) from random episodes; report held-out Q separation and
    /// agreement with the oracle.
    Probe {
        #[command(flatten)]
        config: ConfigArgs,
        /// Training states (a quarter as many are held out).
        #[arg(long, default_value_t = 4000)]
        states: usize,
        /// Learner updates.
        #[arg(long, default_value_t = 1000)]
        updates: u64,
        /// Evaluate every this many updates.
        #[arg(long, default_value_t = 100)]
        every: u64,
        /// Seed of the episodes.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Added to a legal action's return, standing in for the value of going on.
        #[arg(long, default_value_t = 10.0)]
        bonus: f32,
        /// Print one JSON object at the end.
        #[arg(long)]
        json: bool,
    },
    /// Evaluate the newest checkpoint of a run greedily (ε = 0): returns, coverage, action mix.
    Evaluate {
        /// The run directory.
        #[arg(long)]
        run_dir: PathBuf,
        /// Episodes.
        #[arg(long, default_value_t = 20)]
        episodes: u64,
        /// Seed of the first episode.
        #[arg(long, default_value_t = 1_000_000)]
        seed: u64,
    },
    /// Benchmark the sensor against bare parry3d ray casting, the voxel filter and whole steps.
    BenchSim {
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
    },
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    common::logging::init(cli.log_format);
    match cli.cmd {
        Cmd::Simulate { config, scenario, policy, episodes, seed, json, save_ply, save_png } => {
            let mut cfg = config.resolve()?;
            if let Some(s) = scenario {
                cfg.scenario.name = s;
            }
            let sc = Scenario::load(&cfg.scenario.name).with_context(|| format!("--scenario {}", cfg.scenario.name))?;
            let mut env = Env::new(sc, &cfg)?;
            let mut pol: Box<dyn Policy> = match policy {
                PolicyName::Random => Box::new(RandomPolicy::new(seed)),
                PolicyName::Greedy => Box::new(GreedyPolicy::new(seed)),
            };
            tracing::info!(scenario = %cfg.scenario.name, policy = pol.name(), episodes, seed, rays = cfg.sensor.width * cfg.sensor.height, "simulating");
            let bar = ProgressBar::new(episodes);
            if json || !std::io::stderr().is_terminal() {
                bar.set_draw_target(ProgressDrawTarget::hidden());
            }
            bar.set_style(ProgressStyle::with_template("{bar:40} {pos}/{len} episodes  {elapsed} (eta {eta})  {msg}").expect("template"));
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
                    summary.policy, summary.scenario, summary.episodes, summary.mean_return, summary.std_return, summary.mean_final_target_points, summary.mean_final_coverage, summary.steps_per_second
                );
            }
        }
        Cmd::Run { run_dir, id } => {
            let stop = common::run::stop_flag()?;
            let (dir, cfg) = common::run::RunDir::open(&run_dir)?;
            anyhow::ensure!((id as usize) < cfg.actors.count.max(id as usize + 1), "actor id {id} out of range");
            let mut state = actor::rollout::load_state(&dir, id)?;
            state.starts += 1;
            let transport = replay::transport::Ipc::new(&dir.service_prefix(&cfg), &cfg.replay, cfg.cloud.max_points);
            let mut a = actor::rollout::RolloutActor::new(&cfg, id, &transport, state)?;
            let name = format!("actor-{id}");
            dir.mark_ready(&name)?;
            tracing::info!(id, episodes = a.state.episodes, "actor running");
            let r = a.run(&dir, &stop);
            dir.clear_ready(&name);
            r?;
            tracing::info!(id, episodes = a.state.episodes, "actor stopped");
        }
        Cmd::Probe { config, states, updates, every, seed, bonus, json } => {
            let cfg = config.resolve()?;
            if cfg.learner.torch_threads > 0 {
                tch::set_num_threads(cfg.learner.torch_threads as i32);
            }
            if !json {
                println!("{:>7} {:>8} {:>9} {:>9} {:>9} {:>8} {:>8}", "update", "loss", "Q blocked", "Q legal", "|Q-r|", "oracle", "blk last");
            }
            let r = actor::probe::probe(&cfg, states, updates, every, seed, bonus, |p| {
                if !json {
                    println!(
                        "{:>7} {:>8.4} {:>9.2} {:>9.2} {:>9.2} {:>8.3} {:>8.3}",
                        p.updates, p.loss, p.q_blocked, p.q_legal, p.abs_error_legal, p.oracle_agreement, p.blocked_ranked_last
                    );
                }
            })?;
            if json {
                println!("{}", serde_json::to_string_pretty(&r)?);
            } else {
                println!(
                    "blocked fraction of moves {:.3}, chance agreement {:.3}; a point-ahead rule fires on {:.3} of blocked and {:.3} of free moves",
                    r.blocked_fraction, r.chance_agreement, r.rule_fires_blocked, r.rule_fires_free
                );
            }
        }
        Cmd::Evaluate { run_dir, episodes, seed } => {
            let (dir, cfg) = common::run::RunDir::open(&run_dir)?;
            let e = actor::evaluate::evaluate(&cfg, &dir, episodes, seed)?;
            println!("{}", serde_json::to_string_pretty(&e)?);
        }
        Cmd::BenchSim { config, scenario, poses, rounds, json } => {
            let mut cfg = config.resolve()?;
            if let Some(s) = scenario {
                cfg.scenario.name = s;
            }
            anyhow::ensure!(poses >= 1 && rounds >= 1, "--poses and --rounds must be >= 1");
            let sc = Scenario::load(&cfg.scenario.name).with_context(|| format!("--scenario {}", cfg.scenario.name))?;
            let rows = actor::bench::bench(&sc, &cfg, &actor::bench::RESOLUTIONS, poses, rounds)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&rows)?);
            } else {
                print!("{}", actor::bench::table(&rows));
            }
        }
    }
    Ok(())
}
