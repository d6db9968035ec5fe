//! `actor`: pointseek's simulator tools (baseline episodes, benchmark), the rollout actor, and the
//! paired evaluation of checkpoints.

use std::io::IsTerminal;

use anyhow::{Context, Result};
use clap::Parser;
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

use sim::env::Env;
use sim::policy::{GreedyPolicy, Policy, RandomPolicy};
use sim::scenario::Scenario;
use sim::simulate;

mod args;

use args::{
    BenchSimArgs, Cli, Cmd, CollectArgs, CollectPolicy, CollectWorkerArgs, CurveArgs, EvaluateArgs, EvaluateWorkerArgs,
    InspectDiscriminatorArgs, NetMemoryArgs, PolicyName, RunArgs, SimulateArgs,
};

fn main() -> Result<()> {
    let cli = Cli::parse();
    cli.log.init();
    match cli.cmd {
        Cmd::Simulate(a) => simulate(a),
        Cmd::Run(a) => run(a),
        Cmd::Evaluate(a) => evaluate(a),
        Cmd::EvaluateWorker(a) => evaluate_worker(a),
        Cmd::Curve(a) => curve(a),
        Cmd::NetMemory(a) => net_memory(a),
        Cmd::Collect(a) => collect(a),
        Cmd::InspectDiscriminator(a) => inspect_discriminator(a),
        Cmd::CollectWorker(a) => collect_worker(a),
        Cmd::BenchSim(a) => bench_sim(a),
    }
}

fn simulate(args: SimulateArgs) -> Result<()> {
    let SimulateArgs { config, scenario, policy, episodes, seed, test, json, save_ply, save_png } = args;
    test.check("actor simulate", seed, episodes, (None, None))?;
    let mut cfg = config.resolve()?;
    if let Some(s) = scenario {
        cfg.scenario.name = s;
    }
    let sc = Scenario::load(&cfg.scenario.name).with_context(|| format!("--scenario {}", cfg.scenario.name))?;
    let mut env = actor::labeler::env_for(sc, &cfg)?;
    let mut pol: Box<dyn Policy> = match policy {
        PolicyName::Random => Box::new(RandomPolicy::new(seed)),
        PolicyName::Greedy => Box::new(GreedyPolicy::new(seed)),
    };
    tracing::info!(scenario = %cfg.scenario.name, policy = pol.name(), episodes, seed, rays = cfg.sensor.width * cfg.sensor.height, "simulating");
    let bar = ProgressBar::new(episodes);
    if json || !std::io::stderr().is_terminal() {
        bar.set_draw_target(ProgressDrawTarget::hidden());
    }
    bar.set_style(
        ProgressStyle::with_template("{bar:40} {pos}/{len} episodes  {elapsed} (eta {eta})  {msg}").expect("template"),
    );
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
            summary.policy,
            summary.scenario,
            summary.episodes,
            summary.mean_return,
            summary.std_return,
            summary.mean_final_target_points,
            summary.mean_final_coverage,
            summary.steps_per_second
        );
    }
    Ok(())
}

fn run(args: RunArgs) -> Result<()> {
    let RunArgs { run_dir, id } = args;
    let stop = common::run::stop_flag()?;
    let (dir, cfg) = common::run::RunDir::open(&run_dir)?;
    let _lock = dir.hold_lock()?;
    anyhow::ensure!(
        (id as usize) < cfg.actors.count,
        "actor id {id} out of range: the run has actors.count = {} (ids 0 to {})",
        cfg.actors.count,
        cfg.actors.count.saturating_sub(1)
    );
    let mut state = actor::episodes::load_state(&dir, id)?;
    state.starts += 1;
    let transport = transport::Ipc::of_run(&dir, &cfg);
    let mut a = actor::rollout::RolloutActor::new(&cfg, id, &transport, state)?;
    let name = format!("actor-{id}");
    dir.mark_ready(&name)?;
    tracing::info!(id, episodes = a.state().episodes, "actor running");
    let r = a.run(&dir, &stop);
    dir.clear_ready(&name);
    r?;
    tracing::info!(id, episodes = a.state().episodes, "actor stopped");
    Ok(())
}

fn evaluate(args: EvaluateArgs) -> Result<()> {
    let EvaluateArgs {
        checkpoint,
        run_dir,
        config_only,
        trials,
        seed,
        test,
        policies,
        processes,
        no_lookahead,
        revisits,
        epsilon,
        json,
        out,
    } = args;
    use eval::evaluate::{self, Plan, PolicyKind, Source};
    test.check("actor evaluate", seed, trials, (run_dir.as_deref(), checkpoint.as_deref()))?;
    let source = match (&checkpoint, &run_dir) {
        (Some(c), _) => Some(Source::checkpoint(c)?),
        (None, Some(r)) => Some(Source::run_dir(r)?),
        (None, None) => None,
    };
    let cfg = match (&source, &config_only) {
        (Some(s), _) => s.cfg.clone(),
        (None, Some(f)) => common::config::Config::from_toml_file(f)?,
        (None, None) => anyhow::bail!("give --checkpoint DIR, --run-dir DIR or --config-only FILE"),
    };
    if source.is_none() && policies.contains(&PolicyKind::Rl) {
        anyhow::bail!(
            "--policies rl needs --checkpoint or --run-dir (with --config-only use --policies greedy,random)"
        );
    }
    let plan = Plan { trials, seed, policies, lookahead: !no_lookahead, revisits, epsilon };
    let processes = processes.unwrap_or_else(|| std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1));
    anyhow::ensure!(processes >= 1, "--processes must be at least 1");
    if let Some(s) = &source {
        tracing::info!(checkpoint = %s.checkpoint.display(), updates = s.updates, network = %s.cfg.network.name, trials, processes, "evaluating");
    }
    let bar = ProgressBar::new(trials * plan.policies.len() as u64);
    if !std::io::stderr().is_terminal() {
        bar.set_draw_target(ProgressDrawTarget::hidden());
    }
    bar.set_style(
        ProgressStyle::with_template("{bar:40} {pos}/{len} trials  {elapsed} (eta {eta})  {msg}").expect("template"),
    );
    let exe = std::env::current_exe().context("locating the actor binary")?;
    let (eval, results) = evaluate::evaluate(&exe, source.as_ref(), &cfg, &plan, processes, |r| {
        bar.set_message(format!("{} trial {} return {:.1}", r.policy.name(), r.trial, r.episode_return));
        bar.inc(1);
    })?;
    bar.finish_and_clear();
    if let Some(dir) = &out {
        evaluate::write_outputs(dir, &eval, &results)?;
        let tb = evaluate::write_final_clouds(dir, source.as_ref(), &cfg, &plan)?;
        tracing::info!(dir = %dir.display(), tensorboard = %tb.display(), "wrote trials.csv, evaluation.json and trial 0's final clouds (mesh summaries)");
    }
    if json {
        println!("{}", serde_json::to_string_pretty(&eval)?);
    } else {
        print!("{}", evaluate::table(&eval));
    }
    Ok(())
}

fn curve(args: CurveArgs) -> Result<()> {
    let CurveArgs { run_dir, trials, seed, points, processes, out, json } = args;
    let processes = processes.unwrap_or_else(|| std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1));
    anyhow::ensure!(processes >= 1, "--processes must be at least 1");
    let plan = eval::curve::CurvePlan { trials, seed, points, processes };
    let bar = ProgressBar::new(0);
    if !std::io::stderr().is_terminal() {
        bar.set_draw_target(ProgressDrawTarget::hidden());
    }
    bar.set_style(
        ProgressStyle::with_template("{bar:40} {pos}/{len} trials  {elapsed} (eta {eta})  {msg}").expect("template"),
    );
    let exe = std::env::current_exe().context("locating the actor binary")?;
    let (curve, evals) = eval::curve::run(&exe, &run_dir, &plan, |k, total, r| {
        bar.set_length(total as u64 * trials);
        let what = if k == 0 { "oracle".to_string() } else { format!("checkpoint {k} of {}", total - 1) };
        bar.set_message(format!("{what}: trial {} return {:.1}", r.trial, r.episode_return));
        bar.inc(1);
    })?;
    bar.finish_and_clear();
    let dir = out.unwrap_or_else(|| run_dir.join(format!("curve-{seed}")));
    let figures = eval::curve::write(&dir, &curve, &evals)?;
    tracing::info!(dir = %dir.display(), figure = %figures[0].display(), "wrote validation_curve.{{csv,json,png,svg}} and evaluations/");
    if json {
        println!("{}", serde_json::to_string_pretty(&curve)?);
    } else {
        print!("{}", eval::curve::table(&curve));
    }
    Ok(())
}

fn evaluate_worker(args: EvaluateWorkerArgs) -> Result<()> {
    let EvaluateWorkerArgs {
        checkpoint,
        config_file,
        config_toml,
        seed,
        policies,
        trials,
        no_lookahead,
        revisits,
        epsilon,
    } = args;
    use eval::evaluate::{self, Plan, Source};
    tch::set_num_threads(1);
    let source = match &checkpoint {
        Some(c) => Some(Source::checkpoint_with(c, config_file.as_deref())?),
        None => None,
    };
    let cfg = match (&source, &config_file, &config_toml) {
        (Some(s), _, _) => s.cfg.clone(),
        (None, Some(f), _) => common::config::Config::from_toml_file(f)?,
        (None, None, Some(t)) => common::config::Config::from_toml_str(t, std::path::Path::new("--config-toml"))?,
        (None, None, None) => {
            anyhow::bail!("evaluate-worker needs --checkpoint, --config-file or --config-toml")
        }
    };
    let plan = Plan { trials: trials.len() as u64, seed, policies, lookahead: !no_lookahead, revisits, epsilon };
    let mut stdout = std::io::stdout().lock();
    let mut err = None;
    evaluate::run_trials(source.as_ref(), &cfg, &plan, &trials, |r| {
        if let Err(e) = evaluate::write_line(&mut stdout, r) {
            err.get_or_insert(e);
        }
    })?;
    if let Some(e) = err {
        return Err(e).context("writing results to stdout");
    }
    Ok(())
}

fn net_memory(args: NetMemoryArgs) -> Result<()> {
    let NetMemoryArgs { config_file, batch } = args;
    let cfg = common::config::Config::from_toml_file(&config_file)?;
    anyhow::ensure!(batch >= 1, "--batch must be at least 1, got {batch}");
    tch::set_num_threads(1);
    let c = nets::bench::complexity(&cfg.network, batch)?;
    println!("{}", serde_json::to_string(&c)?);
    Ok(())
}

fn collect(args: CollectArgs) -> Result<()> {
    let CollectArgs {
        config,
        episodes,
        steps,
        policy: CollectPolicy::Random,
        out,
        seed,
        processes,
        episodes_per_shard,
        json,
        stop_after_shards,
    } = args;
    let cfg = config.resolve()?;
    let plan = actor::collect::CollectPlan { episodes, steps, seed, episodes_per_shard };
    let processes = processes.unwrap_or_else(|| std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1));
    let bar = ProgressBar::new(episodes as u64);
    if !std::io::stderr().is_terminal() {
        bar.set_draw_target(ProgressDrawTarget::hidden());
    }
    bar.set_style(
        ProgressStyle::with_template("{bar:40} {pos}/{len} episodes  {elapsed} (eta {eta})  {msg}").expect("template"),
    );
    let exe = std::env::current_exe().context("locating the actor binary")?;
    let fresh = actor::collect::new_manifest(&cfg, &plan);
    let m = actor::collect::run(&exe, &out, fresh, processes, stop_after_shards, |_, m| {
        let done: u32 = m.shards.iter().map(|s| s.episodes).sum();
        bar.set_position(done as u64);
        bar.set_message(format!("{} of {} shards", m.shards.len(), m.shard_count()));
    })?;
    bar.finish_and_clear();
    let (clouds, points, targets) = m.totals();
    if json {
        let v = serde_json::json!({
            "out": out, "episodes": m.episodes, "steps": m.steps, "seed": m.seed, "shards": m.shards.len(),
            "clouds": clouds, "points": points, "target_points": targets,
            "target_fraction": targets as f64 / points.max(1) as f64,
        });
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        println!(
            "{}: {} episodes x {} steps (seed {}), {} shards, {clouds} clouds, {points} points, {targets} target points ({:.2} %)",
            out.display(),
            m.episodes,
            m.steps,
            m.seed,
            m.shards.len(),
            100.0 * targets as f64 / points.max(1) as f64
        );
    }
    Ok(())
}

fn inspect_discriminator(args: InspectDiscriminatorArgs) -> Result<()> {
    let InspectDiscriminatorArgs { checkpoint, episodes, seed, test, save_ply, json } = args;
    test.check("actor inspect-discriminator", seed, episodes, (None, Some(&checkpoint)))?;
    tch::set_num_threads(1);
    let dir = nets::discriminator::model::resolve_checkpoint(&checkpoint)?;
    let bytes = nets::checkpoint::CheckpointStore::read_attachment(&dir, nets::checkpoint::CONFIG_FILE)?
        .with_context(|| format!("{}: the checkpoint carries no config.toml", dir.display()))?;
    let mut cfg = common::config::Config::from_toml_str(
        &String::from_utf8(bytes).context("config.toml is not UTF-8")?,
        &dir.join(nets::checkpoint::CONFIG_FILE),
    )?;
    cfg.reward.labels = common::config::LabelSource::Oracle;
    let disc = actor::labeler::DiscriminatorLabeler::load(&dir, &cfg)?;
    let mut env = Env::from_config(&cfg)?;
    let bar = ProgressBar::new(episodes);
    if json || !std::io::stderr().is_terminal() {
        bar.set_draw_target(ProgressDrawTarget::hidden());
    }
    bar.set_style(
        ProgressStyle::with_template("{bar:40} {pos}/{len} episodes  {elapsed} (eta {eta})").expect("template"),
    );
    let r = eval::inspect::inspect(&mut env, &disc, episodes, seed, save_ply.as_deref(), |e| bar.set_position(e))?;
    bar.finish_and_clear();
    if json {
        println!("{}", serde_json::to_string_pretty(&r)?);
    } else {
        print!("{}", eval::inspect::table(&r));
    }
    Ok(())
}

fn collect_worker(args: CollectWorkerArgs) -> Result<()> {
    let CollectWorkerArgs { out, shards } = args;
    actor::collect::worker(&out, &shards, &mut std::io::stdout().lock())?;
    Ok(())
}

fn bench_sim(args: BenchSimArgs) -> Result<()> {
    let BenchSimArgs { config, scenario, poses, rounds, json } = args;
    let mut cfg = config.resolve()?;
    if let Some(s) = scenario {
        cfg.scenario.name = s;
    }
    anyhow::ensure!(poses >= 1 && rounds >= 1, "--poses and --rounds must be >= 1");
    let sc = Scenario::load(&cfg.scenario.name).with_context(|| format!("--scenario {}", cfg.scenario.name))?;
    let rows = sim::bench::bench(&sc, &cfg, &sim::bench::RESOLUTIONS, poses, rounds)?;
    if json {
        println!("{}", serde_json::to_string_pretty(&rows)?);
    } else {
        print!("{}", sim::bench::table(&rows));
    }
    Ok(())
}
