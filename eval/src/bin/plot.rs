//! `plot`: the learning curve of a run against the random and greedy baselines.
//!
//! `plot --run-dir DIR [--baseline-episodes K]` reads `DIR/metrics/episodes.csv`, runs the
//! baselines with the run's own config (`actor simulate --policy random|greedy --json`), and
//! writes `DIR/figures/learning_curve.{svg,png}` (the returns per episode, their 0.99 EMA as in
//! the paper's Fig. 3 and their trailing 100-episode mean, drawn by `report`'s learning-curve
//! figure) and `DIR/figures/learning_curve.json`.

use std::path::PathBuf;
use std::process::Command;

use anyhow::{Context, Result, bail};
use clap::Parser;
use common::stats::{smooth, trailing_mean};
use eval::figures::{self, LearningCurves, RunCurve};

#[derive(Parser)]
#[command(name = "plot", version, about = "Plot a run's learning curve against the random and greedy baselines")]
struct Cli {
    /// The run directory.
    #[arg(long)]
    run_dir: PathBuf,
    /// Episodes per baseline (0: no baselines).
    #[arg(long, default_value_t = 30)]
    baseline_episodes: u64,
    /// Directory of the actor binary (default: beside this one).
    #[arg(long)]
    bin_dir: Option<PathBuf>,
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    common::logging::init(None);
    let (dir, _cfg) = common::run::RunDir::open(&cli.run_dir)?;
    let csv = dir.metrics().join("episodes.csv");
    let returns = common::metrics::read_column(&csv, "return").with_context(|| format!("reading {}", csv.display()))?;
    if returns.is_empty() {
        bail!("{} has no episodes yet", csv.display());
    }
    let bins = cli
        .bin_dir
        .unwrap_or_else(|| std::env::current_exe().ok().and_then(|p| p.parent().map(Into::into)).unwrap_or_default());
    let mut baselines = Vec::new();
    if cli.baseline_episodes > 0 {
        for policy in ["random", "greedy"] {
            let out = Command::new(bins.join("actor"))
                .args(["simulate", "--config"])
                .arg(dir.config_path())
                .args([
                    "--policy",
                    policy,
                    "--episodes",
                    &cli.baseline_episodes.to_string(),
                    "--seed",
                    "12345",
                    "--json",
                ])
                .output()
                .with_context(|| format!("running actor simulate --policy {policy}"))?;
            if !out.status.success() {
                bail!("actor simulate --policy {policy} failed: {}", String::from_utf8_lossy(&out.stderr));
            }
            let v: serde_json::Value = serde_json::from_slice(&out.stdout).context("actor simulate --json output")?;
            let mean = v["mean_return"].as_f64().context("mean_return in actor simulate output")?;
            baselines.push((policy.to_string(), mean, figures::policy_colour(policy)));
        }
    }
    let title =
        format!("{} — {} episodes", dir.root().file_name().unwrap_or_default().to_string_lossy(), returns.len());
    let (ema, last100) = (smooth(&returns, 0.99), trailing_mean(&returns, 100));
    let run = |label: &str, colour, smoothed: &[f64], points: &[f64]| RunCurve {
        label: label.into(),
        colour,
        smoothed: smoothed.to_vec(),
        points: points.to_vec(),
    };
    let fig = LearningCurves {
        title,
        runs: vec![
            run("return per episode", figures::policy_colour("rl"), &[], &returns),
            run("EMA 0.99 (paper Fig. 3)", figures::policy_colour("rl"), &ema, &[]),
            run("mean of last 100", figures::lighten(figures::policy_colour("rl"), 0.35), &last100, &[]),
        ],
        baselines: baselines.clone(),
    };
    let written = figures::save(&fig, &dir.figures().join("learning_curve"))?;
    let summary = serde_json::json!({
        "episodes": returns.len(),
        "mean_return_last_100": last100.last(),
        "ema_0_99_last": ema.last(),
        "baselines": baselines.iter().map(|b| serde_json::json!({"policy": b.0, "mean_return": b.1})).collect::<Vec<_>>(),
        "figure": dir.figures().join("learning_curve.svg").display().to_string(),
        "figures": written.iter().map(|p| p.display().to_string()).collect::<Vec<_>>(),
    });
    common::run::write_atomic(
        &dir.figures().join("learning_curve.json"),
        serde_json::to_string_pretty(&summary)?.as_bytes(),
    )?;
    println!("{}", serde_json::to_string_pretty(&summary)?);
    Ok(())
}
