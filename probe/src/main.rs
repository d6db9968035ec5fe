//! `probe`: the learnability probe's command line (see the library's doc): trains the configured
//! network with the real learner on the one-step oracle's returns from random episodes, printing a
//! row per evaluation and a summary (or one JSON object).

use anyhow::Result;
use clap::Parser;
use common::config::ConfigArgs;

/// Learnability probe: train the configured network with the real learner on the one-step
/// oracle's returns (blocked moves 0) from random episodes; report held-out Q separation and
/// agreement with the oracle.
#[derive(Parser)]
#[command(name = "probe", version)]
struct Cli {
    #[command(flatten)]
    log: common::logging::LogArgs,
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
}

fn main() -> Result<()> {
    let Cli { log, config, states, updates, every, seed, bonus, json } = Cli::parse();
    log.init();
    let cfg = config.resolve()?;
    if cfg.learner.torch_threads > 0 {
        tch::set_num_threads(cfg.learner.torch_threads as i32);
    }
    if !json {
        println!(
            "{:>7} {:>8} {:>9} {:>9} {:>9} {:>8} {:>8}",
            "update", "loss", "Q blocked", "Q legal", "|Q-r|", "oracle", "blk last"
        );
    }
    let r = probe::probe(&cfg, states, updates, every, seed, bonus, |p| {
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
    Ok(())
}
