//! Helpers shared by the integration-test modules.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// Path of a workspace binary built alongside this test binary (`actor`, `replay`, `learner`).
/// Cargo builds the workspace's binaries before integration tests of the same package only when
/// they are dependencies; the test command builds them first (`cargo build --workspace`).
pub fn bin(name: &str) -> PathBuf {
    let mut dir = std::env::current_exe().expect("test exe path");
    dir.pop(); // deps/
    if dir.ends_with("deps") {
        dir.pop();
    }
    let p = dir.join(name);
    assert!(p.exists(), "binary {} not built: run `cargo build --workspace` first", p.display());
    p
}

/// A name unique to this test process and call, for iceoryx2 services and temp files.
pub fn unique(prefix: &str) -> String {
    use std::sync::atomic::{AtomicU64, Ordering};
    static N: AtomicU64 = AtomicU64::new(0);
    format!("{prefix}-{}-{}", std::process::id(), N.fetch_add(1, Ordering::Relaxed))
}

/// Seeds libtorch's global generator and holds it until the guard drops.
///
/// Tests of this binary run on parallel threads and libtorch has one global CPU generator: a
/// network built while another test seeds or draws from it gets weights that depend on the
/// interleaving, so a seed-dependent assertion flakes. Every test that initialises a network or
/// draws torch random numbers takes this guard first; within it, runs are deterministic.
pub fn torch_seeded(seed: i64) -> std::sync::MutexGuard<'static, ()> {
    static TORCH_RNG: std::sync::Mutex<()> = std::sync::Mutex::new(());
    // A test that panicked while holding the guard does not make the others fail.
    let g = TORCH_RNG.lock().unwrap_or_else(|e| e.into_inner());
    tch::manual_seed(seed);
    g
}

/// The machine as the tests that load it share it, and as the test about latency needs it alone.
///
/// The README's commands start 8-actor and paper-preset runs and its table's benchmarks: those
/// tests take [`machine_in_use`] (shared: they may run beside each other and the rest); the test
/// whose assertions are about latency (the bridge under a flood) takes [`machine_to_itself`]
/// (exclusive), so that the two kinds never run side by side: beside the README's paper-preset run
/// the flood test's p99 once went from ~5 ms to 300 ms.
static MACHINE: std::sync::RwLock<()> = std::sync::RwLock::new(());

/// Shared with the other tests that load the machine; never beside [`machine_to_itself`].
pub fn machine_in_use() -> std::sync::RwLockReadGuard<'static, ()> {
    // A test that panicked while holding the guard does not make the others fail.
    MACHINE.read().unwrap_or_else(|e| e.into_inner())
}

/// No test that loads the machine ([`machine_in_use`]) runs while this is held.
pub fn machine_to_itself() -> std::sync::RwLockWriteGuard<'static, ()> {
    MACHINE.write().unwrap_or_else(|e| e.into_inner())
}

/// A problem small enough to train 200+ updates in well under a minute on 2 cores.
pub const TINY: &[&str] = &[
    "sensor.width=16",
    "sensor.height=12",
    "cloud.max_points=64",
    "cloud.voxel=0.6",
    // The cpu preset's discriminator was trained on the preset's sensor and cloud, not these.
    "reward.labels=oracle",
    "network.features=16",
    "network.stage_points=[64,16,4]",
    "network.knn=8",
    "network.transformers_per_stage=1",
    "network.tail_hidden=16",
    "network.atoms=11",
    "network.v_max=60",
    "env.episode_steps=20",
    "rainbow.batch_size=8",
    "rainbow.n_step=2",
    "rainbow.target_update_every=50",
    "rainbow.epsilon_decay_episodes=20",
    "replay.capacity=4000",
    "replay.min_size=64",
    "replay.samples_per_insert=4",
    "replay.error_buffer=1000",
    "learner.publish_every=10",
    "learner.log_every=10",
    "learner.checkpoint_minutes=10",
    "actors.weight_poll_steps=5",
];

/// Kills the child on drop (a failing test never leaves processes behind).
pub struct Guard(pub Option<Child>);

impl Drop for Guard {
    fn drop(&mut self) {
        if let Some(c) = self.0.as_mut() {
            // SAFETY: kill(2) takes any pid and signal and touches no memory of ours; the pid is our own child's (it may have exited: then the call fails harmlessly).
            unsafe { libc::kill(c.id() as i32, libc::SIGTERM) };
            let deadline = Instant::now() + Duration::from_secs(30);
            while Instant::now() < deadline {
                if let Ok(Some(_)) = c.try_wait() {
                    return;
                }
                std::thread::sleep(Duration::from_millis(100));
            }
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// Starts `supervise` with `args` (no progress bar, generous ready and stop timeouts).
pub fn supervise(args: &[String]) -> Guard {
    let child = Command::new(bin("supervise"))
        .args(args)
        .args(["--no-progress", "--ready-timeout", "120", "--stop-timeout", "60"])
        .env("RUST_LOG", "info")
        .stdin(Stdio::null())
        .spawn()
        .expect("start supervise");
    Guard(Some(child))
}

/// The newest update number in the run's `metrics/learner.csv` (0 before the first row).
pub fn last_update(run: &Path) -> u64 {
    std::fs::read_to_string(run.join("metrics/learner.csv"))
        .ok()
        .and_then(|s| s.lines().last().and_then(|l| l.split(',').next()?.parse().ok()))
        .unwrap_or(0)
}

/// Waits until `f` holds, checking every 200 ms; panics naming `what` after `timeout`.
pub fn wait_for(what: &str, timeout: Duration, mut f: impl FnMut() -> bool) {
    let deadline = Instant::now() + timeout;
    while Instant::now() < deadline {
        if f() {
            return;
        }
        std::thread::sleep(Duration::from_millis(200));
    }
    panic!("timed out after {timeout:?} waiting for {what}");
}

/// The pid in the run's ready marker of `name` (None while it is not ready).
pub fn pid_of(run: &Path, name: &str) -> Option<i32> {
    std::fs::read_to_string(run.join("ready").join(name)).ok()?.trim().parse().ok()
}

/// Stops the supervisor with SIGTERM and returns its exit status (panics after 120 s).
pub fn stop(mut g: Guard) -> std::process::ExitStatus {
    let mut c = g.0.take().unwrap();
    // SAFETY: kill(2) takes any pid and signal and touches no memory of ours; the pid is our own child's (it may have exited: then the call fails harmlessly).
    unsafe { libc::kill(c.id() as i32, libc::SIGTERM) };
    let deadline = Instant::now() + Duration::from_secs(120);
    loop {
        if let Some(s) = c.try_wait().unwrap() {
            return s;
        }
        assert!(Instant::now() < deadline, "supervise did not stop within 120 s of SIGTERM");
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// The newest checkpoint of the run and its manifest.
pub fn manifest(run: &Path) -> (PathBuf, serde_json::Value) {
    let d = nets::checkpoint::CheckpointStore::new(run, 1).list().into_iter().next().expect("a checkpoint");
    let m = serde_json::from_str(&std::fs::read_to_string(d.join("manifest.json")).unwrap()).unwrap();
    (d, m)
}

/// The iceoryx2 services whose names start with `prefix`.
pub fn services_with_prefix(prefix: &str) -> Vec<String> {
    use iceoryx2::prelude::*;
    let mut names = Vec::new();
    ipc::Service::list(iceoryx2::config::Config::global_config(), |d| {
        let n = d.static_details.name().to_string();
        if n.starts_with(prefix) {
            names.push(n);
        }
        CallbackProgression::Continue
    })
    .expect("list iceoryx2 services");
    names
}

/// The run's iceoryx2 service prefix.
pub fn dir_prefix(run: &Path) -> String {
    let (dir, cfg) = common::run::RunDir::open(run).unwrap();
    dir.service_prefix(&cfg)
}

/// Starts `supervise` with `args` and the environment `env`, its output in `out`.
pub fn supervise_env(args: &[String], env: &[(&str, &str)], out: &Path) -> Guard {
    let f = std::fs::File::create(out).unwrap();
    let child = Command::new(bin("supervise"))
        .args(args)
        .args(["--no-progress", "--ready-timeout", "120", "--stop-timeout", "60"])
        .envs(env.iter().copied())
        .env("RUST_LOG", "info")
        .stdin(Stdio::null())
        .stdout(f.try_clone().unwrap())
        .stderr(f)
        .spawn()
        .expect("start supervise");
    Guard(Some(child))
}

/// A free TCP port on loopback (bound and released; for a listener a test starts next).
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}
