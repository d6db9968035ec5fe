//! `plot`: the learning curve of a run against the random and greedy baselines.
//!
//! `plot --run-dir DIR [--baseline-episodes K]` reads `DIR/metrics/episodes.csv`, runs the
//! baselines with the run's own config (`actor simulate --policy random|greedy --json`), and
//! writes `DIR/figures/learning_curve.svg` and `DIR/figures/learning_curve.json`.

use std::path::PathBuf;
use std::process::Command;

use anyhow::{Context, Result, bail};
use clap::Parser;
use supervisor::curve::{self, Baseline};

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
    let eps = curve::read_episodes(&dir.metrics().join("episodes.csv")).context("reading episodes.csv")?;
    if eps.is_empty() {
        bail!("{} has no episodes yet", dir.metrics().join("episodes.csv").display());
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
            baselines.push(Baseline { label: policy.into(), mean });
        }
    }
    let svg = dir.figures().join("learning_curve.svg");
    let title = format!("{} — {} episodes", dir.root().file_name().unwrap_or_default().to_string_lossy(), eps.len());
    curve::plot(&eps, &baselines, &title, &svg).map_err(anyhow::Error::msg)?;
    let returns: Vec<f64> = eps.iter().map(|e| e.ret).collect();
    let last100 = curve::trailing_mean(&returns, 100).last().copied().unwrap_or(0.0);
    let summary = serde_json::json!({
        "episodes": eps.len(),
        "mean_return_last_100": last100,
        "ema_0_99_last": curve::ema(&returns, 0.99).last(),
        "baselines": baselines.iter().map(|b| serde_json::json!({"policy": b.label, "mean_return": b.mean})).collect::<Vec<_>>(),
        "figure": svg.display().to_string(),
    });
    common::run::write_atomic(
        &dir.figures().join("learning_curve.json"),
        serde_json::to_string_pretty(&summary)?.as_bytes(),
    )?;
    println!("{}", serde_json::to_string_pretty(&summary)?);
    Ok(())
}
