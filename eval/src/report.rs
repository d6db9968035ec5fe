//! `report`: the paper's evidence for one or more runs, as figures and a Markdown summary.
//!
//! `report --run-dir DIR [--compare DIR2 …] [--trials N]` writes `DIR/report/`:
//!
//! - `report.md`: trials, seeds, the checkpoints, the config fingerprints, the per-policy returns
//!   with their confidence intervals, the paired verdicts in words and Table 1 — every number taken
//!   from the JSON written beside it (`report.json`, `evaluation/…`);
//! - `fig3_left_learning_curves.{png,svg}`: every run's learning curve, smoothed as in the paper,
//!   one colour per network and one shade per seed, with the baselines' mean returns;
//! - `fig3_right_per_step.{png,svg}`: the paired evaluation of DIR's checkpoint per step;
//! - `fig4_trajectory.{png,svg}`: the trained agent on trial 0 at four moments of the episode;
//! - `fig5_representatives.{png,svg}`: the points FPS and CSS keep at each encoder stage on the same
//!   cloud (the greedy oracle's, half-way through trial 0, so that it holds targets);
//! - `evaluation/<run>/{evaluation.json,trials.csv}`: each run's paired evaluation.
//!
//! Table 1's memory column is measured in a fresh `actor net-memory` process per network.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use serde::{Deserialize, Serialize};

use common::cloud::LABEL_TARGET;
use common::config::Config;

use crate::evaluate::{self, EvalError, Evaluation, Plan, PolicyKind, Source};
use crate::figures::{self, FigureError, RunCurve};
use actor::qpolicy::QPolicy;
use sim::env::Env;
use sim::simulate;

/// Why a report could not be made.
#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    /// An evaluation failed.
    #[error("evaluating {run}: {source}")]
    Eval {
        /// The run directory.
        run: PathBuf,
        /// What failed.
        source: EvalError,
    },
    /// A run directory could not be read.
    #[error("run {run}: {message}")]
    Run {
        /// The run directory.
        run: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// A figure failed.
    #[error(transparent)]
    Figure(#[from] FigureError),
    /// The network failed.
    #[error(transparent)]
    Net(#[from] nets::NetError),
    /// The environment could not be built.
    #[error(transparent)]
    Env(#[from] sim::env::EnvError),
    /// `actor net-memory` failed.
    #[error("measuring {network}: {message}")]
    Memory {
        /// The network.
        network: String,
        /// What went wrong.
        message: String,
    },
    /// An I/O error, with its file.
    #[error(transparent)]
    Io(#[from] common::error::PathIo),
}

/// What to report on.
#[derive(Debug, Clone)]
pub struct Request {
    /// The main run (its checkpoint is Fig. 3 right, 4 and 5).
    pub run_dir: PathBuf,
    /// Runs compared with it in Fig. 3 left and the tables.
    pub compare: Vec<PathBuf>,
    /// Paired trials per policy.
    pub trials: u64,
    /// Evaluation seed.
    pub seed: u64,
    /// Worker processes of each evaluation.
    pub processes: usize,
    /// Output directory (default `run_dir/report`).
    pub out: Option<PathBuf>,
    /// Directory of the `actor` binary.
    pub bin_dir: PathBuf,
    /// The `rl` policy's revisit rule (see [`sim::policy::Revisits`]).
    pub revisits: sim::policy::Revisits,
}

/// One run of the report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunEntry {
    /// Its directory.
    pub run_dir: String,
    /// Short name (the directory's name).
    pub name: String,
    /// Network name.
    pub network: String,
    /// `run.seed`.
    pub seed: u64,
    /// Episodes in `metrics/episodes.csv`.
    pub episodes: usize,
    /// The last value of the smoothed learning curve.
    pub final_smoothed_return: f64,
    /// Mean return of the last 100 episodes.
    pub last100_mean_return: f64,
    /// Its paired evaluation.
    pub evaluation: Evaluation,
    /// Where the evaluation's JSON is, relative to the report directory.
    pub evaluation_json: String,
}

/// What `report.json` holds: every number of `report.md`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReportSummary {
    /// The runs, main first.
    pub runs: Vec<RunEntry>,
    /// Table 1, one row per network configuration.
    pub table1: Vec<nets::bench::Complexity>,
    /// Figures written (relative to the report directory).
    pub figures: Vec<String>,
    /// Fig. 5's counts: (panel caption, points kept, of which on targets).
    pub representatives: Vec<(String, usize, usize)>,
}

/// Makes the report; returns its directory and summary.
pub fn report(req: &Request) -> Result<(PathBuf, ReportSummary), ReportError> {
    let out = req.out.clone().unwrap_or_else(|| req.run_dir.join("report"));
    let io = |path: &Path| common::error::at::<ReportError>(path);
    std::fs::create_dir_all(&out).map_err(io(&out))?;
    let exe = req.bin_dir.join("actor");
    let mut runs = Vec::new();
    let mut sources = Vec::new();
    for dir in std::iter::once(&req.run_dir).chain(&req.compare) {
        let (entry, smoothed, source) = evaluate_run(req, dir, &exe, &out)?;
        runs.push((entry, smoothed));
        sources.push(source);
    }
    let mut figs = fig3(&runs, &out)?;
    let (more, counts) = fig4_fig5(req, &sources[0], &out)?;
    figs.extend(more);
    let summary = ReportSummary {
        runs: runs.into_iter().map(|(r, _)| r).collect(),
        table1: table1(&exe, &sources)?,
        figures: figs.iter().map(|p| p.strip_prefix(&out).unwrap_or(p).display().to_string()).collect(),
        representatives: counts,
    };
    let json = serde_json::to_string_pretty(&summary).expect("summary serializes");
    let p = out.join("report.json");
    common::run::write_atomic(&p, json.as_bytes()).map_err(io(&p))?;
    let p = out.join("report.md");
    common::run::write_atomic(&p, markdown(&summary, req).as_bytes()).map_err(io(&p))?;
    Ok((out, summary))
}

/// Evaluates one run of the report (its newest good checkpoint) and writes its evaluation under
/// `out/evaluation/<name>`; its row, its smoothed learning curve and its checkpoint.
fn evaluate_run(
    req: &Request,
    dir: &Path,
    exe: &Path,
    out: &Path,
) -> Result<(RunEntry, Vec<f64>, Source), ReportError> {
    let bad = |message: String| ReportError::Run { run: dir.to_path_buf(), message };
    let cfg = Config::from_toml_file(&dir.join("config.toml")).map_err(|e| bad(e.to_string()))?;
    let episodes = dir.join("metrics").join("episodes.csv");
    let returns =
        common::metrics::read_column(&episodes, "return").map_err(|e| bad(format!("{}: {e}", episodes.display())))?;
    if returns.is_empty() {
        return Err(bad(format!("{} has no episodes yet", episodes.display())));
    }
    let source = Source::run_dir(dir).map_err(|source| ReportError::Eval { run: dir.to_path_buf(), source })?;
    let name = dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| "run".into());
    tracing::info!(run = %dir.display(), checkpoint = %source.checkpoint.display(), trials = req.trials, "evaluating");
    let plan = Plan {
        trials: req.trials,
        seed: req.seed,
        policies: PolicyKind::ALL.to_vec(),
        lookahead: true,
        revisits: req.revisits,
        epsilon: 0.0,
    };
    let (eval, results) = evaluate::evaluate(exe, Some(&source), &source.cfg, &plan, req.processes, |_| {})
        .map_err(|source| ReportError::Eval { run: dir.to_path_buf(), source })?;
    let rel = format!("evaluation/{name}");
    evaluate::write_outputs(&out.join(&rel), &eval, &results)
        .map_err(|source| ReportError::Eval { run: dir.to_path_buf(), source })?;
    let smoothed = common::stats::smooth(&returns, 0.99);
    let tail = &returns[returns.len().saturating_sub(100)..];
    let entry = RunEntry {
        run_dir: dir.display().to_string(),
        name,
        network: cfg.network.name.to_string(),
        seed: cfg.run.seed,
        episodes: returns.len(),
        final_smoothed_return: *smoothed.last().expect("non-empty"),
        last100_mean_return: common::stats::mean(tail),
        evaluation: eval,
        evaluation_json: format!("{rel}/evaluation.json"),
    };
    Ok((entry, smoothed, source))
}

/// Fig. 3: the learning curves (left; one hue per network, one shade per seed) and the main
/// checkpoint's per-step returns against the baselines (right); the files written.
fn fig3(runs: &[(RunEntry, Vec<f64>)], out: &Path) -> Result<Vec<PathBuf>, ReportError> {
    let mut figs = Vec::new();
    let mut seeds: BTreeMap<String, Vec<u64>> = BTreeMap::new();
    for (r, _) in runs {
        seeds.entry(r.network.clone()).or_default().push(r.seed);
    }
    for v in seeds.values_mut() {
        v.sort();
        v.dedup();
    }
    let curves = runs
        .iter()
        .map(|(r, smoothed)| {
            let shade = seeds[&r.network].iter().position(|s| *s == r.seed).unwrap_or(0);
            RunCurve {
                label: format!("{} seed {} ({})", r.network, r.seed, r.name),
                colour: figures::lighten(figures::network_colour(&r.network), 0.45 * shade.min(2) as f64),
                smoothed: smoothed.clone(),
                points: Vec::new(),
            }
        })
        .collect();
    let main = &runs[0].0.evaluation;
    let baselines = ["greedy", "greedy_authors", "random"]
        .iter()
        .filter_map(|p| {
            main.policies
                .get(*p)
                .map(|s| (format!("{p} policy, {} trials", main.trials), s.mean_return, figures::policy_colour(p)))
        })
        .collect();
    for p in figures::save(
        &figures::LearningCurves { title: figures::LEARNING_CURVES_TITLE.into(), runs: curves, baselines },
        &out.join("fig3_left_learning_curves"),
    )? {
        figs.push(p);
    }
    // Fig. 3 right.
    let per_step = figures::PerStep {
        policies: PolicyKind::ALL.iter().filter_map(|p| main.policies.get(p.name()).map(|s| (p.name(), s))).collect(),
        trials: main.trials,
    };
    for p in figures::save(&per_step, &out.join("fig3_right_per_step"))? {
        figs.push(p);
    }
    Ok(figs)
}

/// Fig. 4 (the trajectory of trial 0 of the main checkpoint) and Fig. 5 (its network's
/// representatives on the greedy oracle's mid-episode cloud); the files written and Fig. 5's counts.
fn fig4_fig5(req: &Request, source: &Source, out: &Path) -> Result<(Vec<PathBuf>, KeptCounts), ReportError> {
    let mut figs = Vec::new();
    let cfg = &source.cfg;
    let (_vs, net) = source.load().map_err(|e| ReportError::Eval { run: req.run_dir.clone(), source: e })?;
    let mut env = actor::labeler::env_from_config(cfg)?;
    let steps = cfg.env.episode_steps;
    let marks: Vec<u32> = (1..=4).map(|k| (steps * k / 4).max(1)).collect();
    let mut moments = Vec::new();
    let mut policy = QPolicy::new(&net, cfg.cloud.max_points, cfg.rainbow.gamma, false, req.revisits);
    let trial_seed = common::seeds::episode_seed(req.seed, 0);
    let r = simulate::run_episode_with(&mut env, &mut policy, 0, trial_seed, |env, _| {
        let s = env.stats().steps;
        if marks.contains(&s) {
            moments.push((
                format!("step {s}: return {:.1}, coverage {:.2}", env.stats().episode_return, env.coverage()),
                env.clone(),
            ));
        }
    });
    if moments.last().map(|(_, e)| e.stats().steps) != Some(r.steps) {
        moments.push((
            format!("end, step {}: return {:.1}, coverage {:.2}", r.steps, r.episode_return, r.final_coverage),
            env.clone(),
        ));
    }
    let traj = figures::Trajectory { moments, fov_deg: cfg.sensor.fov_h_deg, range: cfg.sensor.range_max };
    for p in figures::save(&traj, &out.join("fig4_trajectory"))? {
        figs.push(p);
    }
    // Fig. 5 needs a cloud with targets in it: the greedy oracle's at mid-episode of trial 0 (the
    // same cloud for every checkpoint; the CSS features are the trained network's).
    let mut greedy = sim::policy::GreedyPolicy::new(PolicyKind::Greedy.stream_seed(trial_seed));
    let mut mid = None;
    simulate::run_episode_with(&mut env, &mut greedy, 0, trial_seed, |env, _| {
        if env.stats().steps == (steps / 2).max(1) {
            mid = Some(env.clone());
        }
    });
    let half = mid.unwrap_or(env);
    let (panels, counts) = representatives(&net, &half)?;
    if !panels.is_empty() {
        let obs = half.observation();
        let frame = half.frame();
        let input = (0..obs.num_points)
            .map(|i| {
                let w = frame.to_world([obs.points[3 * i], obs.points[3 * i + 1], obs.points[3 * i + 2]]);
                (w[0], w[1])
            })
            .collect();
        for p in
            figures::save(&figures::Sampling { env: half.clone(), input, panels }, &out.join("fig5_representatives"))?
        {
            figs.push(p);
        }
    }
    Ok((figs, counts))
}

/// Table 1, one row per distinct network configuration among the runs.
fn table1(exe: &Path, sources: &[Source]) -> Result<Vec<nets::bench::Complexity>, ReportError> {
    let mut table1: Vec<nets::bench::Complexity> = Vec::new();
    let mut seen = Vec::new();
    for s in sources {
        let key = toml::to_string(&s.cfg.network).unwrap_or_default();
        if seen.contains(&key) {
            continue;
        }
        seen.push(key);
        table1.push(measure_complexity(exe, s)?);
    }
    Ok(table1)
}

/// Per panel of Fig. 5: its title, the points kept and how many of them lie on targets.
type KeptCounts = Vec<(String, usize, usize)>;

/// Fig. 5's panels for `env`'s current observation: FPS and CSS at each sampling stage, with how
/// many of the kept points lie on targets.
fn representatives(net: &nets::Network, env: &Env) -> Result<(Vec<figures::Representatives>, KeptCounts), ReportError> {
    let (mut obs, mut labels) = (env.observation(), Vec::new());
    env.observe_labels(&mut obs, &mut labels);
    let n = net.points();
    let input = nets::Input::from_flat(&obs.points, &[obs.num_points as u32], n as usize, tch::Device::Cpu)?;
    let frame = env.frame();
    let mut panels = Vec::new();
    let mut counts = Vec::new();
    for (rule, sampling) in [("FPS", nets::Sampling::Fps), ("CSS", nets::Sampling::Css)] {
        net.reseed(0);
        let stages = net.representatives(&input, Some(sampling))?;
        for (k, (pts, mask)) in stages.iter().enumerate() {
            let pts: Vec<f32> = Vec::try_from(pts.view([-1])).map_err(nets::NetError::Torch)?;
            let mask: Vec<f32> = Vec::try_from(mask.view([-1])).map_err(nets::NetError::Torch)?;
            let mut kept = Vec::new();
            for (i, m) in mask.iter().enumerate() {
                if *m == 0.0 {
                    continue;
                }
                let q = [pts[3 * i], pts[3 * i + 1], pts[3 * i + 2]];
                // The kept points are input points: find the label of the one it is.
                let j = (0..obs.num_points)
                    .min_by(|&a, &b| {
                        dist2(&obs.points[3 * a..3 * a + 3], &q).total_cmp(&dist2(&obs.points[3 * b..3 * b + 3], &q))
                    })
                    .unwrap_or(0);
                let w = frame.to_world(q);
                kept.push((w[0], w[1], labels.get(j) == Some(&LABEL_TARGET)));
            }
            let on = kept.iter().filter(|k| k.2).count();
            let caption = format!("{rule}, stage {}: {} kept, {on} on targets", k + 1, kept.len());
            counts.push((caption.clone(), kept.len(), on));
            panels.push(figures::Representatives { caption, kept });
        }
    }
    // Rows FPS, CSS; columns stage 1, 2, …: already in that order.
    Ok((panels, counts))
}

fn dist2(p: &[f32], q: &[f32; 3]) -> f32 {
    (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2)
}

/// Runs `actor net-memory` for `source`'s network in a fresh process.
fn measure_complexity(exe: &Path, source: &Source) -> Result<nets::bench::Complexity, ReportError> {
    let network = source.cfg.network.name.to_string();
    let out = Command::new(exe)
        .args(["net-memory", "--config-file"])
        .arg(&source.config_path)
        .args(["--batch", &source.cfg.rainbow.batch_size.to_string()])
        .output()
        .map_err(|e| ReportError::Memory {
            network: network.clone(),
            message: format!("cannot start {}: {e}", exe.display()),
        })?;
    if !out.status.success() {
        return Err(ReportError::Memory { network, message: String::from_utf8_lossy(&out.stderr).into_owned() });
    }
    serde_json::from_slice(&out.stdout)
        .map_err(|e| ReportError::Memory { network, message: format!("unreadable output: {e}") })
}

/// Formats a number as the report does (so a test can find it in the JSON).
pub fn num(x: f64) -> String {
    if x.is_nan() { "n/a".into() } else { format!("{x:.2}") }
}

/// A p-value as the report writes it.
pub fn pval(p: f64) -> String {
    if p.is_nan() {
        "n/a".into()
    } else if p < 1e-4 {
        format!("{p:.2e}")
    } else {
        format!("{p:.4}")
    }
}

/// The paired verdict in words, e.g. "RL beats greedy by 12.30 ± 4.10 (95 % CI [8.20, 16.40];
/// paired t-test p = 0.0001, Wilcoxon p = 0.0002): significant".
pub fn verdict(a: &str, b: &str, c: &evaluate::PairedSummary) -> String {
    let half = (c.ci95_high - c.ci95_low) / 2.0;
    let (winner, loser, d) =
        if c.mean_difference >= 0.0 { (a, b, c.mean_difference) } else { (b, a, -c.mean_difference) };
    format!(
        "{} beats {} by {} ± {} (95 % CI of {a} − {b}: [{}, {}]; paired t-test p = {}, Wilcoxon p = {}): {}",
        label(winner),
        label(loser),
        num(d),
        num(half),
        num(c.ci95_low),
        num(c.ci95_high),
        pval(c.t_test_p),
        pval(c.wilcoxon_p),
        c.verdict
    )
}

fn label(p: &str) -> &str {
    match p {
        "rl" => "RL",
        "greedy" => "greedy (random ties)",
        "greedy_authors" => "greedy (the authors' first-index ties)",
        "greedy_first" => "greedy (first-index ties, this project's order)",
        other => other,
    }
}

/// A Markdown table: the header, its rule and one line per row.
fn table(header: &[&str], rows: impl IntoIterator<Item = Vec<String>>) -> String {
    let line = |cells: &[String]| format!("| {} |\n", cells.join(" | "));
    let mut t = line(&header.iter().map(|h| h.to_string()).collect::<Vec<_>>());
    t.push_str(&format!("|{}\n", "---|".repeat(header.len())));
    for row in rows {
        t.push_str(&line(&row));
    }
    t
}

/// The cells that open every per-run row: name, network, training seed, episodes.
fn run_cells(r: &RunEntry) -> Vec<String> {
    vec![r.name.clone(), r.network.to_string(), r.seed.to_string(), r.episodes.to_string()]
}

/// The Markdown summary.
pub fn markdown(s: &ReportSummary, req: &Request) -> String {
    let mut m = String::new();
    md_header(&mut m, s);
    md_verdict(&mut m, s);
    md_returns(&mut m, s);
    md_figures(&mut m, s);
    md_complexity(&mut m, s);
    m.push_str(&format!(
        "Made by `report --run-dir {}{} --trials {} --seed {}`.\n",
        req.run_dir.display(),
        req.compare.iter().map(|c| format!(" --compare {}", c.display())).collect::<String>(),
        req.trials,
        req.seed
    ));
    m
}

/// The title, the protocol of the evaluation and the runs compared.
fn md_header(m: &mut String, s: &ReportSummary) {
    let main = &s.runs[0];
    let e = &main.evaluation;
    m.push_str(&format!("# Report: {}\n\n", main.name));
    m.push_str(&format!(
        "Paired evaluation: **{} trials** per policy, evaluation seed **{}** ({} seed), {} steps per trial; trial i of every policy starts from the same scene, targets and start pose. {}; every policy scored by its **{}** return (the agent was paid by {} labels).\n\n",
        e.trials,
        e.seed,
        if common::seeds::is_test(e.seed) { "a test" } else { "a validation or development" },
        e.episode_steps,
        if e.revisits == sim::policy::Revisits::Allow.name() {
            "**Plain greedy** (ε = 0, collision-free), the paper's protocol".to_string()
        } else {
            format!("**Ablation**: the revisit rule `{}` for the agent and the oracle alike", e.revisits)
        },
        e.scored_by,
        e.reward_labels
    ));
    m.push_str(&table(
        &["run", "network", "training seed", "episodes", "checkpoint", "updates", "config fingerprint"],
        s.runs.iter().map(|r| {
            let mut row = run_cells(r);
            row.push(format!("`{}`", r.evaluation.checkpoint.as_deref().unwrap_or("-")));
            row.push(r.evaluation.updates.unwrap_or(0).to_string());
            row.push(format!("`{}`", r.evaluation.config_fingerprint));
            row
        }),
    ));
}

/// Each run against both co-primary oracles (random ties; the authors' first-index ties), the
/// project's first-index oracle and the random policy, and RL's variance against greedy's.
fn md_verdict(m: &mut String, s: &ReportSummary) {
    m.push_str("\n## Verdict\n\n");
    for r in &s.runs {
        // Both co-primary oracles (random ties; the authors' first-index ties), then the rest.
        for (k, a, b) in [
            ("rl_vs_greedy", "rl", "greedy"),
            ("rl_vs_greedy_authors", "rl", "greedy_authors"),
            ("rl_vs_greedy_first", "rl", "greedy_first"),
            ("rl_vs_random", "rl", "random"),
        ] {
            if let Some(c) = r.evaluation.paired.get(k) {
                m.push_str(&format!("- **{}** ({}): {}.\n", r.name, r.network, verdict(a, b, c)));
            }
        }
        if let (Some(rl), Some(g), Some(c)) = (
            r.evaluation.policies.get("rl"),
            r.evaluation.policies.get("greedy"),
            r.evaluation.paired.get("rl_vs_greedy"),
        ) {
            m.push_str(&format!(
                "- **{}** variance: RL's standard deviation {} against greedy's {} (variance ratio {}, Pitman–Morgan p = {}).\n",
                r.name,
                num(rl.std_return),
                num(g.std_return),
                num(c.variance_ratio),
                pval(c.variance_p)
            ));
        }
    }
}

/// Per run, every policy's returns, and the agent's actions and Q diagnostics.
fn md_returns(m: &mut String, s: &ReportSummary) {
    m.push_str("\n## Returns per policy\n\n");
    for r in &s.runs {
        m.push_str(&format!("**{}** (`{}`)\n\n", r.name, r.evaluation_json));
        m.push_str(&table(
            &["policy", "mean return", "std", "95 % CI of the mean", "best", "worst", "coverage", "collisions"],
            PolicyKind::ALL.iter().filter_map(|p| {
                let x = r.evaluation.policies.get(p.name())?;
                Some(vec![
                    p.name().to_string(),
                    num(x.mean_return),
                    num(x.std_return),
                    format!("[{}, {}]", num(x.ci95_low), num(x.ci95_high)),
                    num(x.best_return),
                    num(x.worst_return),
                    num(x.mean_coverage),
                    num(x.mean_collisions),
                ])
            }),
        ));
        m.push('\n');
        if let Some(d) = &r.evaluation.diagnostics {
            let a = d.action_fractions;
            m.push_str(&format!(
                "RL actions: forward {}, backward {}, left {}, right {}, rotate-ccw {}, rotate-cw {}; oracle agreement {}; mean Q of legal moves {}, blocked moves {}, rotations {}.\n\n",
                num(a[0]),
                num(a[1]),
                num(a[2]),
                num(a[3]),
                num(a[4]),
                num(a[5]),
                num(d.oracle_agreement),
                num(d.mean_q_legal_moves),
                num(d.mean_q_blocked_moves),
                num(d.mean_q_rotations)
            ));
        }
    }
}

/// Figs. 3–5 with what they show.
fn md_figures(m: &mut String, s: &ReportSummary) {
    let main = &s.runs[0];
    let e = &main.evaluation;
    m.push_str("## Learning (Fig. 3 left)\n\n![Fig. 3 left](fig3_left_learning_curves.png)\n\n");
    m.push_str(
        "Smoothed as in the paper: C̄₀ = C₀, C̄ₜ₊₁ = 0.99·C̄ₜ + 0.01·Cₜ₊₁, episodes in the order they finished.\n\n",
    );
    m.push_str(&table(
        &["run", "network", "seed", "episodes", "final smoothed return", "mean of the last 100"],
        s.runs.iter().map(|r| {
            let mut row = run_cells(r);
            row.extend([num(r.final_smoothed_return), num(r.last100_mean_return)]);
            row
        }),
    ));
    m.push_str(&format!(
        "\n## Per step (Fig. 3 right)\n\n![Fig. 3 right](fig3_right_per_step.png)\n\nMean cumulative reward of {}'s checkpoint over {} trials per step, the shaded band its 95 % confidence interval, dashed the best and worst trial at each step.\n\n",
        main.name, e.trials
    ));
    m.push_str("## A trajectory (Fig. 4)\n\n![Fig. 4](fig4_trajectory.png)\n\nTrial 0, the trained agent acting greedily: the cloud so far (targets red), the path from the start (green) to the agent (blue) and the sensor's field of view at four moments.\n\n");
    if !s.representatives.is_empty() {
        m.push_str("## Representative points (Fig. 5)\n\n![Fig. 5](fig5_representatives.png)\n\nOn the same cloud (the greedy oracle's, half-way through trial 0, so that it holds targets), the points each encoder stage keeps with FPS and with CSS, with the trained weights:\n\n");
        m.push_str(&table(
            &["panel", "kept", "on targets"],
            s.representatives.iter().map(|(c, k, on)| vec![c.to_string(), k.to_string(), on.to_string()]),
        ));
        m.push('\n');
    }
}

/// Table 1.
fn md_complexity(m: &mut String, s: &ReportSummary) {
    m.push_str("## Complexity (Table 1)\n\n");
    let mib = |b: u64| num(b as f64 / (1024.0 * 1024.0));
    m.push_str(&table(
        &["network", "params", "network size (MiB)", "batch", "forward+backward peak memory (MiB)"],
        s.table1.iter().map(|t| {
            vec![
                t.network.to_string(),
                t.params.to_string(),
                mib(t.param_bytes),
                t.batch.to_string(),
                t.forward_backward_peak_bytes.map(mib).unwrap_or_else(|| "n/a".into()),
            ]
        }),
    ));
    m.push_str("\nMemory is the peak resident memory of one CPU forward+backward above what the process held before it (the paper's GPU memory, less the parameters).\n\n");
}
