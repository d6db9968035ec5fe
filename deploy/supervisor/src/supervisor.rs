//! [`Supervisor`]: starting, watching, restarting and stopping a run's processes.

use std::path::{Path, PathBuf};
use std::process::Child;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use common::config::Config;
use common::run::RunDir;

use crate::*;

/// A supervised child.
struct Proc {
    name: String,
    /// Arguments of a restart (the learner resumes, the replay server restores).
    restart_args: Vec<String>,
    bin: PathBuf,
    child: Child,
    restarts: Vec<Instant>,
    /// Restarted at this time, not ready again yet (the exit status that caused it).
    down: Option<(Instant, String)>,
    total_restarts: u64,
    /// Exited; to be restarted at this time ([`restart_delay`]).
    restart_due: Option<Instant>,
}

/// The wait before restarting a process that has been restarted `recent` times within the
/// restart window: none for the first crash, then 1 s, doubling up to 30 s, so that a process
/// that keeps crashing (a peer that is away for a while) does not burn its restart budget in a
/// few seconds.
pub fn restart_delay(recent: usize) -> Duration {
    match recent {
        0 => Duration::ZERO,
        n => Duration::from_secs(1 << (n - 1).min(5)).min(Duration::from_secs(30)),
    }
}

/// A running launch.
pub struct Supervisor {
    opts: Options,
    dir: RunDir,
    cfg: Config,
    bins: PathBuf,
    replay: Option<Proc>,
    learner: Option<Proc>,
    /// The central inference service (`actors.inference = "central"`: `learner infer`).
    inference: Option<Proc>,
    /// The multi-host bridge (`transport.kind = "zenoh"`).
    bridge: Option<Proc>,
    actors: Vec<Proc>,
    stop: Arc<AtomicBool>,
    started: Instant,
    /// Written at the start and at the end with the load over the run.
    provenance: common::provenance::Provenance,
    run_lock: lock::RunLock,
}

impl Supervisor {
    /// Creates (or opens, on resume) the run directory and starts every process.
    pub fn start(opts: Options) -> Result<Supervisor, LaunchError> {
        let stop = common::run::stop_flag().expect("register SIGINT/SIGTERM handlers");
        let (dir, cfg, resuming, run_lock) = open_run(&opts)?;
        let bins = match &opts.bin_dir {
            Some(b) => b.clone(),
            None => std::env::current_exe().ok().and_then(|p| p.parent().map(Path::to_path_buf)).unwrap_or_default(),
        };
        if cfg.transport.kind == common::config::TransportKind::Zenoh && resuming {
            cfg.transport.secrets(&common::run::host_name(&cfg.transport))?;
        }
        check_binaries(&bins, &cfg)?;
        // Leftovers of a crashed earlier run (dead iceoryx2 nodes) are removed before we start.
        if let Err(e) = cleanup_shared_memory(&bins) {
            tracing::warn!("shared-memory cleanup before the start: {e}");
        }
        for name in ["replay", "learner", "inference", "bridge"] {
            dir.clear_ready(name);
        }
        let provenance = provenance_of(&opts, &dir, &cfg, resuming);
        provenance
            .write(&dir.provenance_path())
            .map_err(common::error::at::<common::run::RunDirError>(&dir.provenance_path()))?;
        let mut sup = Supervisor {
            opts,
            dir,
            cfg,
            bins,
            replay: None,
            learner: None,
            inference: None,
            bridge: None,
            actors: Vec::new(),
            stop,
            started: Instant::now(),
            provenance,
            run_lock,
        };
        let run_dir = sup.dir.root().display().to_string();
        tracing::info!("run directory: {run_dir}");
        eprintln!("run directory: {run_dir}");
        eprintln!("watch it with: target/release/replay stats --run-dir {run_dir} --watch");
        eprintln!(
            "               tensorboard --logdir {run_dir}/metrics   (or target/release/plot --run-dir {run_dir})"
        );
        sup.start_processes(resuming)?;
        Ok(sup)
    }

    /// Starts the run's processes in order, each ready before the next: the replay server and
    /// the learner (not on an actor host), the inference service (central inference), the bridge
    /// (multi-host), the actors. On a resume the server restores and the learner resumes.
    fn start_processes(&mut self, resuming: bool) -> Result<(), LaunchError> {
        let run_dir = self.dir.root().display().to_string();
        let actor_host = self.cfg.transport.is_actor_host();
        let replay_args = vec!["serve".to_string(), "--run-dir".into(), run_dir.clone()];
        let mut learner_args = vec!["train".to_string(), "--run-dir".into(), run_dir.clone()];
        if let Some(n) = self.opts.max_updates {
            learner_args.extend(["--max-updates".into(), n.to_string()]);
        }
        let with = |mut v: Vec<String>, flag: &str| {
            v.push(flag.into());
            v
        };
        let (replay_restart, learner_restart) =
            (with(replay_args.clone(), "--restore"), with(learner_args.clone(), "--resume"));
        let (replay_first, learner_first) =
            if resuming { (replay_restart.clone(), learner_restart.clone()) } else { (replay_args, learner_args) };
        if !actor_host {
            self.replay = Some(self.spawn("replay", "replay", replay_first, replay_restart)?);
            self.wait_ready("replay")?;
            // A marker left by an earlier session (an earlier budget) says nothing about this one.
            self.dir.clear_complete();
            self.learner = Some(self.spawn("learner", "learner", learner_first, learner_restart)?);
            self.wait_ready("learner")?;
        }
        if !actor_host && self.cfg.actors.inference == common::config::InferenceMode::Central {
            let args = vec!["infer".to_string(), "--run-dir".into(), run_dir.clone()];
            self.inference = Some(self.spawn("inference", "learner", args.clone(), args)?);
            self.wait_ready("inference")?;
        }
        if self.cfg.transport.kind == common::config::TransportKind::Zenoh {
            // Learner host: remote transitions in, weights out. Actor host: the local end of the
            // actors, connected to the learner host (ARCHITECTURE.md, "Several hosts").
            let args = vec!["run".to_string(), "--run-dir".into(), run_dir.clone()];
            self.bridge = Some(self.spawn("bridge", "bridge", args.clone(), args)?);
            self.wait_ready("bridge")?;
        }
        for i in 0..self.opts.actors {
            let args = vec!["run".into(), "--run-dir".into(), run_dir.clone(), "--id".into(), i.to_string()];
            let a = self.spawn(&format!("actor-{i}"), "actor", args.clone(), args)?;
            self.actors.push(a);
        }
        Ok(())
    }

    /// The run directory.
    pub fn run_dir(&self) -> &RunDir {
        &self.dir
    }

    fn spawn(&self, name: &str, bin: &str, args: Vec<String>, restart_args: Vec<String>) -> Result<Proc, LaunchError> {
        let bin = self.bins.join(bin);
        let lock_fd = (common::run::RUN_LOCK_FD_ENV, self.run_lock.fd().to_string());
        let child = spawn_child_with(&bin, &args, &self.dir.logs().join(format!("{name}.log")), &[lock_fd])
            .map_err(|source| LaunchError::Spawn { name: name.into(), source })?;
        tracing::info!("started {name} (pid {})", child.id());
        Ok(Proc {
            name: name.into(),
            restart_args,
            bin,
            child,
            restarts: Vec::new(),
            down: None,
            total_restarts: 0,
            restart_due: None,
        })
    }

    fn wait_ready(&mut self, name: &str) -> Result<(), LaunchError> {
        let deadline = Instant::now() + self.opts.ready_timeout;
        let log = self.dir.logs().join(format!("{name}.log"));
        loop {
            let proc = match name {
                "replay" => self.replay.as_mut(),
                "bridge" => self.bridge.as_mut(),
                "inference" => self.inference.as_mut(),
                _ => self.learner.as_mut(),
            }
            .expect("spawned");
            if let Ok(Some(status)) = proc.child.try_wait() {
                self.shutdown();
                // A bridge can be refused by the learner host before it is ready as well as after.
                let why = if status.code() == Some(common::run::EXIT_INCOMPATIBLE) {
                    format!("exited with {status}: it refused the run's configuration, which a restart cannot mend")
                } else {
                    format!("exited with {status}")
                };
                return Err(LaunchError::NotReady { name: name.into(), why, log });
            }
            if self.dir.ready_path(name).exists() {
                tracing::info!("{name} is ready");
                return Ok(());
            }
            if Instant::now() > deadline || self.stop.load(Ordering::Relaxed) {
                self.shutdown();
                let why = if Instant::now() > deadline {
                    format!("no ready marker after {:?}", self.opts.ready_timeout)
                } else {
                    "interrupted".into()
                };
                return Err(LaunchError::NotReady { name: name.into(), why, log });
            }
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    /// Watches the processes until a stop is asked for or due; returns the exit code.
    pub fn run(mut self) -> Result<i32, LaunchError> {
        let mut progress = progress::Progress::new(&self.dir, &self.cfg, self.opts.progress);
        let mut code = 0;
        let mut last_load = Instant::now();
        loop {
            if last_load.elapsed() >= Duration::from_secs(10) {
                self.provenance.load.sample();
                last_load = Instant::now();
            }
            if self.stop.load(Ordering::Relaxed) {
                tracing::info!("stop requested");
                break;
            }
            if let Some(d) = self.opts.duration
                && self.started.elapsed() >= d
            {
                tracing::info!("duration of {d:?} reached");
                break;
            }
            let p = progress.tick();
            if let Some(max) = self.opts.max_episodes
                && p.episodes >= max
            {
                tracing::info!("{max} episodes reached");
                break;
            }
            // The learner ending by itself with success and its completion marker means
            // training is complete (its budget or rainbow.episodes); any other exit of any
            // process, a learner's exit 0 without the marker included, is a crash: it is
            // restarted (within its budget).
            if let Some(l) = self.learner.as_mut()
                && l.restart_due.is_none()
                && let Ok(Some(status)) = l.child.try_wait()
            {
                match self.dir.completion() {
                    Some(c) if status.success() && completes(&c, self.opts.max_updates, self.cfg.rainbow.episodes) => {
                        tracing::info!(
                            updates = c.updates,
                            episodes = c.episodes,
                            "learner finished training ({}): final checkpoint {}",
                            c.reason,
                            c.checkpoint
                        );
                        eprintln!(
                            "training complete ({}): {} updates, final checkpoint {}",
                            c.reason, c.updates, c.checkpoint
                        );
                        self.learner = None;
                        break;
                    }
                    // supervise_all below restarts it (a reaped `Child` reports the same status again).
                    _ => tracing::warn!("learner exited with {status} without the completion marker: a crash"),
                }
            }
            if let Err(e) = self.supervise_all() {
                tracing::error!("{e}");
                eprintln!("supervise: {e}");
                code = 1;
                break;
            }
            std::thread::sleep(Duration::from_millis(200));
        }
        progress.finish();
        self.shutdown();
        self.provenance.finish();
        if let Err(e) = self.provenance.write(&self.dir.provenance_path()) {
            tracing::warn!("{}: {e}", self.dir.provenance_path().display());
        }
        let root = self.dir.root().display().to_string();
        eprintln!("run directory: {root}");
        eprintln!("resume with:   deploy/launch.sh --resume {root} --actors {}", self.opts.actors);
        Ok(code)
    }

    /// Restarts every child that exited; notes the ones that are ready again. An error when a
    /// child used up its restarts (or cannot be started again).
    fn supervise_all(&mut self) -> Result<(), String> {
        let (window, max) = (self.opts.restart_window, self.opts.max_restarts);
        let stopping = &self.stop;
        let dir = &self.dir;
        let lock_fd = [(common::run::RUN_LOCK_FD_ENV, self.run_lock.fd().to_string())];
        let procs = self
            .replay
            .iter_mut()
            .chain(self.learner.iter_mut())
            .chain(self.inference.iter_mut())
            .chain(self.bridge.iter_mut())
            .chain(self.actors.iter_mut());
        for p in procs {
            if stopping.load(Ordering::Relaxed) {
                return Ok(());
            }
            let log = dir.logs().join(format!("{}.log", p.name));
            if let Some((since, why)) = &p.down {
                // Ready again: its marker names the new process.
                let marker =
                    std::fs::read_to_string(dir.ready_path(&p.name)).ok().and_then(|s| s.trim().parse::<u32>().ok());
                if marker == Some(p.child.id()) {
                    let downtime = since.elapsed().as_secs_f64();
                    tracing::info!(
                        "{} is ready again {downtime:.1} s after its restart (its restart number {})",
                        p.name,
                        p.total_restarts
                    );
                    record_restart(dir, &p.name, why, p.total_restarts, downtime);
                    p.down = None;
                }
            }
            let now = Instant::now();
            if let Some(due) = p.restart_due {
                if now < due {
                    continue;
                }
            } else {
                let Ok(Some(status)) = p.child.try_wait() else { continue };
                if status.code() == Some(common::run::EXIT_INCOMPATIBLE) {
                    return Err(format!(
                        "{} exited with {status}: it refused the run's configuration, which a restart cannot mend; stopping the run (see its log {})",
                        p.name,
                        log.display()
                    ));
                }
                p.restarts.retain(|t| now.duration_since(*t) < window);
                if p.restarts.len() >= max {
                    return Err(format!(
                        "{} exited with {status} after {} restarts within {window:?}: giving up and stopping the run (see its log {})",
                        p.name,
                        p.restarts.len(),
                        log.display()
                    ));
                }
                let delay = restart_delay(p.restarts.len());
                tracing::warn!(
                    "{} (pid {}) exited with {status}: restarting it in {:.0} s (see {})",
                    p.name,
                    p.child.id(),
                    delay.as_secs_f64(),
                    log.display()
                );
                dir.clear_ready(&p.name);
                if p.down.is_none() {
                    p.down = Some((now, status.to_string()));
                }
                p.restart_due = Some(now + delay);
                if !delay.is_zero() {
                    continue;
                }
            }
            p.restart_due = None;
            // What the dead process left in shared memory goes before its successor connects.
            if let Err(e) = cleanup_shared_memory(&self.bins) {
                tracing::warn!("shared-memory cleanup before restarting {}: {e}", p.name);
            }
            let child = spawn_child_with(&p.bin, &p.restart_args, &log, &lock_fd)
                .map_err(|e| format!("restarting {}: {e} (see {})", p.name, log.display()))?;
            tracing::info!("restarted {} (pid {})", p.name, child.id());
            p.child = child;
            p.restarts.push(now);
            p.total_restarts += 1;
        }
        Ok(())
    }

    /// Stops every child in order: actors, learner (final checkpoint), replay (snapshot); then removes
    /// what dead processes left in shared memory.
    fn shutdown(&mut self) {
        let t = self.opts.stop_timeout;
        let mut actors = std::mem::take(&mut self.actors);
        stop_all(&mut actors, Duration::from_secs(20).min(t));
        // The bridge after the actors (an actor host's bridge sends what they left in its buffer).
        if let Some(mut b) = self.bridge.take() {
            stop_all(std::slice::from_mut(&mut b), Duration::from_secs(20).min(t));
        }
        if let Some(mut i) = self.inference.take() {
            stop_all(std::slice::from_mut(&mut i), Duration::from_secs(20).min(t));
        }
        if let Some(mut l) = self.learner.take() {
            stop_all(std::slice::from_mut(&mut l), t);
        }
        if let Some(mut r) = self.replay.take() {
            stop_all(std::slice::from_mut(&mut r), t);
        }
        match cleanup_shared_memory(&self.bins) {
            Ok((cleaned, failed)) if cleaned + failed > 0 => {
                tracing::info!("cleaned {cleaned} dead iceoryx2 node(s), {failed} failed")
            }
            Ok(_) => {}
            Err(e) => tracing::warn!("shared-memory cleanup: {e}"),
        }
        for name in ["replay", "learner", "inference", "bridge"] {
            self.dir.clear_ready(name);
        }
    }
}

fn stop_all(procs: &mut [Proc], timeout: Duration) {
    for p in procs.iter_mut() {
        if let Ok(None) = p.child.try_wait() {
            // SAFETY: kill(2) takes any pid and signal and touches no memory of ours; the pid is our own child's (it may have exited: then the call fails harmlessly).
            unsafe { libc::kill(p.child.id() as i32, libc::SIGTERM) };
        }
    }
    let deadline = Instant::now() + timeout;
    for p in procs.iter_mut() {
        loop {
            match p.child.try_wait() {
                Ok(Some(status)) => {
                    tracing::info!("{} stopped ({status})", p.name);
                    break;
                }
                Ok(None) if Instant::now() < deadline => std::thread::sleep(Duration::from_millis(50)),
                _ => {
                    tracing::warn!("{} did not stop within {timeout:?}: killing it", p.name);
                    let _ = p.child.kill();
                    let _ = p.child.wait();
                    break;
                }
            }
        }
    }
}

/// The run directory of `opts`, locked before anything in it is read or written: the one to
/// resume (`--resume`; its actor count bounds `--actors`), or a new one created from the resolved
/// config. Also whether it is a resume.
fn open_run(opts: &Options) -> Result<(RunDir, Config, bool, lock::RunLock), LaunchError> {
    if let Some(root) = &opts.resume {
        // Locked before anything else is read or written: a run in use is not touched.
        let run_lock = lock::RunLock::acquire(root, Duration::from_secs(60))?;
        let (dir, cfg) = RunDir::open(root)?;
        if opts.actors > cfg.actors.count {
            return Err(LaunchError::TooManyActors { asked: opts.actors, count: cfg.actors.count, run: root.clone() });
        }
        return Ok((dir, cfg, true, run_lock));
    }
    let mut cfg = opts.config.resolve()?;
    cfg.actors.count = opts.actors;
    let root = match &opts.run_dir {
        Some(r) => r.clone(),
        None => {
            let name = if cfg.run.name.is_empty() { timestamp_name() } else { cfg.run.name.clone() };
            Path::new(&cfg.run.root).join(name)
        }
    };
    // A multi-host set-up that would be open, or secrets that cannot be read, are refused
    // before anything is written.
    if cfg.transport.kind == common::config::TransportKind::Zenoh {
        cfg.transport.secrets(&common::run::host_name(&cfg.transport))?;
    }
    let run_lock = lock::RunLock::acquire(&root, Duration::ZERO)?;
    Ok((RunDir::create(&root, &cfg)?, cfg, false, run_lock))
}

/// Refuses a start whose binaries (those this host's processes need) are not in `bins`.
fn check_binaries(bins: &Path, cfg: &Config) -> Result<(), LaunchError> {
    let multi_host = cfg.transport.kind == common::config::TransportKind::Zenoh;
    let needed: &[&str] = match (multi_host, cfg.transport.is_actor_host()) {
        (_, true) => &["actor", "bridge"],
        (true, false) => &["replay", "learner", "actor", "bridge"],
        (false, _) => &["replay", "learner", "actor"],
    };
    match needed.iter().map(|b| bins.join(b)).find(|b| !b.exists()) {
        Some(missing) => Err(LaunchError::MissingBinary(missing)),
        None => Ok(()),
    }
}

/// The run's provenance for this session: a new one, or on a resume the run's own (how it was
/// started), with a warning when the code differs; the load sampled now.
fn provenance_of(opts: &Options, dir: &RunDir, cfg: &Config, resuming: bool) -> common::provenance::Provenance {
    let c = &opts.config;
    let fresh = common::provenance::Provenance::now(cfg.preset.name(), c.config.as_deref(), &c.set, opts.max_updates);
    let mut p = match (resuming, common::provenance::Provenance::read(&dir.provenance_path())) {
        (true, Some(mut old)) => {
            // A resume keeps how the run was started; the code it runs now may differ.
            if old.git != fresh.git {
                tracing::warn!(
                    "resuming a run started at commit {} (dirty: {}) with commit {} (dirty: {})",
                    old.git.commit,
                    old.git.dirty,
                    fresh.git.commit,
                    fresh.git.dirty
                );
            }
            old.max_updates = opts.max_updates.or(old.max_updates);
            old.ended_unix = None;
            old
        }
        _ => fresh,
    };
    p.load.sample();
    p
}
