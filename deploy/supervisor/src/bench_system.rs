//! `bench-system`: the whole system's throughput and where each role's time goes. It runs a real
//! run (`supervise` with the given preset, actors, inference mode and `--set` flags, in a
//! temporary run directory), lets it warm up, then measures over `--seconds`:
//!
//! - env steps/s (the actors' progress files), learner updates/s (`metrics/learner.csv`) and the
//!   achieved samples-per-insert (`replay stats --json`);
//! - for each role, the share of the wall time spent working, waiting on the rate limiter,
//!   waiting on the transport, and idle, beside its CPU share (`/proc/<pid>/stat`):
//!   - actors: working = simulating (+ the network, with local inference); limiter = waiting with a
//!     full window of unacknowledged transitions; transport = the rest of the sends (+ waiting for
//!     the inference service, with central inference);
//!   - learner: working = updates; limiter = the replay server holding its batch request back;
//!     transport = the rest of the time it waits for batches;
//!   - replay server: working = its CPU share; limiter = the share of the time it held inserts back;
//!   - inference service: working = its forwards (with the mean batch).
//!
//! `--inference both` measures local and central inference one after the other in the same
//! invocation and prints the ratio of their env steps/s.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use clap::{Parser, ValueEnum};
use serde::Serialize;

#[derive(Parser)]
#[command(name = "bench-system", version, about = "pointseek system benchmark: throughput and each role's time")]
struct Cli {
    #[command(flatten)]
    log: common::logging::LogArgs,
    /// Preset of the run.
    #[arg(long, default_value = "cpu")]
    preset: String,
    /// Actor processes.
    #[arg(long, default_value_t = 8)]
    actors: usize,
    /// Inference mode(s) to measure.
    #[arg(long, value_enum, default_value_t = Mode::Local)]
    inference: Mode,
    /// Measured seconds (after the warm-up).
    #[arg(long, default_value_t = 60)]
    seconds: u64,
    /// Warm-up seconds before the measurement (start-up, ε decay, learning start).
    #[arg(long, default_value_t = 30)]
    warmup: u64,
    /// Config overrides, as for `supervise` (e.g. replay.samples_per_insert=0).
    #[arg(long = "set")]
    set: Vec<String>,
    /// Keep the run directories under this directory (default: a temporary one, removed).
    #[arg(long)]
    keep: Option<PathBuf>,
    /// Print one JSON object.
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum Mode {
    Local,
    Central,
    Both,
}

/// One role's time over the measured window, as fractions of the wall time.
#[derive(Debug, Clone, Default, Serialize)]
struct Share {
    role: String,
    processes: usize,
    working: f64,
    limiter: f64,
    transport: f64,
    idle: f64,
    cpu: f64,
}

#[derive(Debug, Clone, Serialize)]
struct ModeReport {
    inference: String,
    seconds: f64,
    env_steps_per_second: f64,
    updates_per_second: f64,
    inserts_per_second: f64,
    achieved_samples_per_insert: f64,
    inference_mean_batch: Option<f64>,
    roles: Vec<Share>,
}

#[derive(Debug, Clone, Serialize)]
struct Report {
    preset: String,
    actors: usize,
    set: Vec<String>,
    modes: Vec<ModeReport>,
    central_over_local_env_steps: Option<f64>,
}

/// What the files and processes say at one moment.
#[derive(Debug, Clone, Default)]
struct Snapshot {
    at: Option<Instant>,
    actors: ActorTotals,
    learner_update: u64,
    learner_sample_s: f64,
    learner_update_s: f64,
    inserts: u64,
    sampled: u64,
    insert_blocked_s: f64,
    sample_blocked_s: f64,
    inference: Option<(u64, u64, f64)>,
    cpu: BTreeMap<String, f64>,
    /// The pid each running role's ready marker names.
    pids: BTreeMap<String, u32>,
}

#[derive(Debug, Clone, Default)]
struct ActorTotals {
    env_steps: u64,
    env_s: f64,
    inference_s: f64,
    send_s: f64,
    window_wait_s: f64,
}

fn num(v: &serde_json::Value, k: &str) -> f64 {
    v.get(k).and_then(|x| x.as_f64()).unwrap_or(0.0)
}

/// CPU seconds (user + system) of `pid` so far.
fn cpu_seconds(pid: u32) -> Option<f64> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // Fields after the command name (which may hold spaces) start after the last ')'.
    let rest = &s[s.rfind(')')? + 2..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    let (utime, stime): (f64, f64) = (f.get(11)?.parse().ok()?, f.get(12)?.parse().ok()?);
    // SAFETY: sysconf(3) only returns a number.
    let tck = unsafe { libc::sysconf(libc::_SC_CLK_TCK) } as f64;
    Some((utime + stime) / tck)
}

/// The last `n` lines of a log (empty when it cannot be read).
fn log_tail(path: &Path, n: usize) -> String {
    let text = std::fs::read_to_string(path).unwrap_or_default();
    let lines: Vec<&str> = text.lines().collect();
    lines[lines.len().saturating_sub(n)..].join("\n")
}

fn snapshot(run: &Path, bins: &Path, actors: usize) -> Result<Snapshot> {
    let mut s = Snapshot { at: Some(Instant::now()), ..Default::default() };
    for i in 0..actors {
        let p = run.join("actors").join(format!("actor-{i}.json"));
        if let Ok(text) = std::fs::read_to_string(&p) {
            let v: serde_json::Value = serde_json::from_str(&text).with_context(|| format!("{}", p.display()))?;
            let a = &mut s.actors;
            a.env_steps += num(&v, "env_steps") as u64;
            a.env_s += num(&v, "env_s");
            a.inference_s += num(&v, "inference_s");
            a.send_s += num(&v, "send_s");
            a.window_wait_s += num(&v, "window_wait_s");
        }
    }
    // learner.csv: cumulative sample and update seconds from the per-interval means.
    if let Ok(text) = std::fs::read_to_string(run.join("metrics/learner.csv")) {
        let mut lines = text.lines();
        let header: Vec<&str> = lines.next().unwrap_or("").split(',').collect();
        let col = |name: &str| header.iter().position(|c| *c == name);
        if let (Some(u), Some(sm), Some(um)) = (col("update"), col("sample_ms"), col("update_ms")) {
            let mut prev = 0u64;
            for l in lines {
                let f: Vec<&str> = l.split(',').collect();
                let (Some(upd), Some(smv), Some(umv)) = (
                    f.get(u).and_then(|v| v.parse::<u64>().ok()),
                    f.get(sm).and_then(|v| v.parse::<f64>().ok()),
                    f.get(um).and_then(|v| v.parse::<f64>().ok()),
                ) else {
                    continue;
                };
                let n = upd.saturating_sub(prev) as f64;
                s.learner_sample_s += n * smv / 1e3;
                s.learner_update_s += n * umv / 1e3;
                s.learner_update = upd;
                prev = upd;
            }
        }
    }
    let out = Command::new(bins.join("replay"))
        .args(["stats", "--json", "--run-dir"])
        .arg(run)
        .stderr(Stdio::null())
        .output()
        .context("running replay stats")?;
    if out.status.success() {
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).context("replay stats --json")?;
        s.inserts = num(&v, "inserts_total") as u64;
        s.sampled = num(&v, "sampled_total") as u64;
        s.insert_blocked_s = num(&v, "insert_blocked_s");
        s.sample_blocked_s = num(&v, "sample_blocked_s");
    }
    if let Ok(text) = std::fs::read_to_string(run.join("metrics/inference.json")) {
        let v: serde_json::Value = serde_json::from_str(&text).unwrap_or_default();
        s.inference = Some((num(&v, "answered") as u64, num(&v, "batches") as u64, num(&v, "forward_s")));
    }
    let mut names: Vec<String> = vec!["replay".into(), "learner".into(), "inference".into()];
    names.extend((0..actors).map(|i| format!("actor-{i}")));
    for n in names {
        let pid = std::fs::read_to_string(run.join("ready").join(&n)).ok().and_then(|p| p.trim().parse::<u32>().ok());
        if let Some((pid, c)) = pid.and_then(|p| Some((p, cpu_seconds(p)?))) {
            s.pids.insert(n.clone(), pid);
            s.cpu.insert(n, c);
        }
    }
    Ok(s)
}

fn measure(cli: &Cli, bins: &Path, root: &Path, mode: Mode) -> Result<ModeReport> {
    let name = if mode == Mode::Central { "central" } else { "local" };
    let run = root.join(format!("bench-system-{name}-{}", std::process::id()));
    let args = supervise_args(cli, &run, name);
    let log = std::fs::File::create(root.join(format!("bench-system-{name}.log")))?;
    let mut child = Command::new(bins.join("supervise"))
        .args(&args)
        .stdin(Stdio::null())
        .stdout(log.try_clone()?)
        .stderr(log)
        .spawn()
        .context("starting supervise")?;
    wait_up(&mut child, &run, cli.actors, root)?;
    std::thread::sleep(Duration::from_secs(cli.warmup));
    let a = snapshot(&run, bins, cli.actors)?;
    std::thread::sleep(Duration::from_secs(cli.seconds));
    let b = snapshot(&run, bins, cli.actors)?;
    // The figures hold only if the run was up for the whole window, each role the same process.
    let died = child.try_wait()?;
    // SAFETY: kill(2) takes any pid and signal and touches no memory of ours; the pid is our own child's (it may have exited: then the call fails harmlessly).
    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
    let st = child.wait()?;
    let log = root.join(format!("bench-system-{name}.log"));
    check_unbroken(&a, &b, died, &run, &log, name)?;
    if !st.success() {
        tracing::warn!("supervise exited with {st} after the measurement (see {})", log.display());
    }
    Ok(mode_report(&a, &b, mode, name, cli.actors))
}

/// The supervisor's arguments for the measured run of `name` inference in `run`.
fn supervise_args(cli: &Cli, run: &Path, name: &str) -> Vec<String> {
    let mut args: Vec<String> = vec![
        "--preset".into(),
        cli.preset.clone(),
        "--actors".into(),
        cli.actors.to_string(),
        "--run-dir".into(),
        run.display().to_string(),
        // Counted from the supervisor's start, so it covers the start-up (up to 300 s, below) as
        // well; the run is stopped with SIGTERM once the window is measured.
        "--duration".into(),
        (300 + cli.warmup + cli.seconds + 60).to_string(),
        "--no-progress".into(),
        "--set".into(),
        format!("actors.inference={name}"),
    ];
    for s in &cli.set {
        args.push("--set".into());
        args.push(s.clone());
    }
    args
}

/// Waits (at most 300 s) until the learner and every actor of `run` are ready.
fn wait_up(child: &mut std::process::Child, run: &Path, actors: usize, root: &Path) -> Result<()> {
    let started = Instant::now();
    let ready = |n: &str| run.join("ready").join(n).exists();
    while !(ready("learner") && (0..actors).all(|i| ready(&format!("actor-{i}")))) {
        if let Some(st) = child.try_wait()? {
            bail!("supervise exited with {st} before the run was up (see {})", root.display());
        }
        if started.elapsed() > Duration::from_secs(300) {
            let _ = child.kill();
            bail!("the run was not up within 300 s");
        }
        std::thread::sleep(Duration::from_millis(200));
    }
    Ok(())
}

/// Refuses the window's figures unless the run was up for all of it, each role the same
/// process in both snapshots; the error names what broke and ends the logs that say why.
fn check_unbroken(
    a: &Snapshot,
    b: &Snapshot,
    died: Option<std::process::ExitStatus>,
    run: &Path,
    log: &Path,
    name: &str,
) -> Result<()> {
    let mut broken: Vec<String> = a
        .pids
        .iter()
        .filter(|(role, pid)| b.pids.get(*role) != Some(pid))
        .map(|(role, pid)| match b.pids.get(role) {
            Some(new) => format!("{role} was restarted (pid {pid} -> {new})"),
            None => format!("{role} (pid {pid}) was gone"),
        })
        .collect();
    if let Some(st) = died {
        broken.insert(0, format!("supervise exited with {st}"));
    }
    if !broken.is_empty() {
        let mut why = format!("the end of the supervisor's log ({}):\n{}", log.display(), log_tail(log, 8));
        for role in a.pids.keys().filter(|r| b.pids.get(*r) != a.pids.get(*r)) {
            let l = run.join("logs").join(format!("{role}.log"));
            why.push_str(&format!("\nthe end of {}:\n{}", l.display(), log_tail(&l, 4)));
        }
        bail!(
            "{name} inference: the run broke during the measured window, so no figures are reported: {} \
             (--keep DIR keeps the run directories); {why}",
            broken.join("; ")
        );
    }
    Ok(())
}

/// The figures of the window between snapshots `a` and `b` of a `mode` run with `actors` actors.
fn mode_report(a: &Snapshot, b: &Snapshot, mode: Mode, name: &str, actors: usize) -> ModeReport {
    let wall = b.at.expect("set").duration_since(a.at.expect("set")).as_secs_f64();
    let n = actors as f64;
    let cpu = |role: &str| -> (f64, usize) {
        let keys: Vec<&String> = b.cpu.keys().filter(|k| *k == role || k.starts_with(&format!("{role}-"))).collect();
        let total: f64 = keys.iter().map(|k| b.cpu[*k] - a.cpu.get(*k).copied().unwrap_or(b.cpu[*k])).sum();
        (total / wall / keys.len().max(1) as f64, keys.len())
    };
    let share = |role: &str, working: f64, limiter: f64, transport: f64| {
        let (c, procs) = cpu(role);
        Share {
            role: role.into(),
            processes: procs,
            working,
            limiter,
            transport,
            idle: (1.0 - working - limiter - transport).max(0.0),
            cpu: c,
        }
    };
    let (da, db) = (&a.actors, &b.actors);
    let env_s = (db.env_s - da.env_s) / wall / n;
    let inf_s = (db.inference_s - da.inference_s) / wall / n;
    let win_s = (db.window_wait_s - da.window_wait_s) / wall / n;
    let send_s = (db.send_s - da.send_s) / wall / n;
    let actor = if mode == Mode::Central {
        share("actor", env_s, win_s, (send_s - win_s).max(0.0) + inf_s)
    } else {
        share("actor", env_s + inf_s, win_s, (send_s - win_s).max(0.0))
    };
    let limited = (b.sample_blocked_s - a.sample_blocked_s) / wall;
    let sampling = (b.learner_sample_s - a.learner_sample_s) / wall;
    let learner =
        share("learner", (b.learner_update_s - a.learner_update_s) / wall, limited, (sampling - limited).max(0.0));
    let replay_cpu = cpu("replay").0;
    let replay = share("replay", replay_cpu, (b.insert_blocked_s - a.insert_blocked_s) / wall, 0.0);
    let mut roles = vec![actor, learner, replay];
    let mut mean_batch = None;
    if let (Some(x), Some(y)) = (a.inference, b.inference) {
        let batches = y.1.saturating_sub(x.1);
        mean_batch = (batches > 0).then(|| y.0.saturating_sub(x.0) as f64 / batches as f64);
        roles.push(share("inference", (y.2 - x.2) / wall, 0.0, 0.0));
    }
    let inserts = b.inserts.saturating_sub(a.inserts);
    ModeReport {
        inference: name.into(),
        seconds: wall,
        env_steps_per_second: db.env_steps.saturating_sub(da.env_steps) as f64 / wall,
        updates_per_second: b.learner_update.saturating_sub(a.learner_update) as f64 / wall,
        inserts_per_second: inserts as f64 / wall,
        achieved_samples_per_insert: if inserts > 0 {
            b.sampled.saturating_sub(a.sampled) as f64 / inserts as f64
        } else {
            0.0
        },
        inference_mean_batch: mean_batch,
        roles,
    }
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    cli.log.init();
    let bins = std::env::current_exe()?.parent().map(Path::to_path_buf).context("the binaries' directory")?;
    let tmp;
    let root = match &cli.keep {
        Some(k) => {
            std::fs::create_dir_all(k)?;
            k.clone()
        }
        None => {
            tmp = TempRoot::new()?;
            tmp.0.clone()
        }
    };
    let modes = match cli.inference {
        Mode::Both => vec![Mode::Local, Mode::Central],
        m => vec![m],
    };
    let mut reports = Vec::new();
    for m in modes {
        if !cli.json {
            eprintln!(
                "bench-system: {m:?} inference, {} actors, {} s warm-up + {} s …",
                cli.actors, cli.warmup, cli.seconds
            );
        }
        reports.push(measure(&cli, &bins, &root, m)?);
    }
    let ratio = match reports.as_slice() {
        [l, c] if l.env_steps_per_second > 0.0 => Some(c.env_steps_per_second / l.env_steps_per_second),
        _ => None,
    };
    let report = Report {
        preset: cli.preset.clone(),
        actors: cli.actors,
        set: cli.set.clone(),
        modes: reports,
        central_over_local_env_steps: ratio,
    };
    if cli.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(());
    }
    println!("bench-system: preset {}, {} actors, set {:?}", report.preset, report.actors, report.set);
    println!("| inference | env steps/s | updates/s | inserts/s | samples/insert | mean batch |");
    println!("|---|---|---|---|---|---|");
    for m in &report.modes {
        println!(
            "| {} | {:.1} | {:.1} | {:.1} | {:.2} | {} |",
            m.inference,
            m.env_steps_per_second,
            m.updates_per_second,
            m.inserts_per_second,
            m.achieved_samples_per_insert,
            m.inference_mean_batch.map(|b| format!("{b:.2}")).unwrap_or_else(|| "-".into())
        );
    }
    println!("| inference | role | processes | working | limiter | transport | idle | cpu |");
    println!("|---|---|---|---|---|---|---|---|");
    for m in &report.modes {
        for r in &m.roles {
            println!(
                "| {} | {} | {} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} |",
                m.inference, r.role, r.processes, r.working, r.limiter, r.transport, r.idle, r.cpu
            );
        }
    }
    if let Some(r) = ratio {
        println!("central / local env steps/s: {r:.2}");
    }
    Ok(())
}

/// A temporary directory removed on drop.
struct TempRoot(PathBuf);

impl TempRoot {
    fn new() -> Result<TempRoot> {
        let p = std::env::temp_dir().join(format!("pointseek-bench-system-{}", std::process::id()));
        std::fs::create_dir_all(&p)?;
        Ok(TempRoot(p))
    }
}

impl Drop for TempRoot {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}
