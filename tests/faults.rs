//! Fault injection, with real processes: for each role (actor, learner, replay server, supervisor)
//! a short run under the supervisor (the tiny config of `train.rs`, snapshots every second,
//! checkpoints every 3 s) is SIGKILLed at a seeded random moment, brought back by the supervisor
//! (or by `--resume` for the supervisor itself), and stopped with SIGTERM. Then: the supervisor
//! exited 0; `episodes.csv` has every episode number exactly once and each actor's own episodes in
//! order; the learner's `update` column is increasing across the restart; a replay server that was
//! killed came back with everything its last snapshot held, and the final snapshot still holds it;
//! no iceoryx2 service of the run is left in shared memory. Also: a bad environment (a read-only
//! run directory, a full disk) gives an error naming the path and never leaves a partial
//! checkpoint or snapshot in place of a good one.

use common::cloud::PaddedCloud;
use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use rand::{Rng, SeedableRng};

use crate::util::{Guard, TINY, dir_prefix, last_update, pid_of, services_with_prefix, stop, supervise, wait_for};

/// On top of `TINY`: frequent snapshots and checkpoints, all snapshots kept, no eviction.
const FAULTS: &[&str] = &[
    "replay.snapshot_interval_s=1",
    "replay.keep_snapshots=1000",
    "learner.checkpoint_minutes=0.05",
    "replay.capacity=20000",
];

fn new_run(role: &str) -> (tempfile::TempDir, PathBuf, Vec<String>) {
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join(crate::util::unique(&format!("fault-{role}")));
    let mut args: Vec<String> = vec!["--actors".into(), "2".into(), "--run-dir".into(), run.display().to_string()];
    for s in TINY.iter().chain(FAULTS) {
        args.push("--set".into());
        args.push(s.to_string());
    }
    (tmp, run, args)
}

/// Waits a seeded random 0–3 s: the moment of the kill.
fn random_moment(seed: u64) {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    std::thread::sleep(Duration::from_millis(rng.random_range(0..3000)));
}

fn kill9(pid: i32) {
    assert!(pid > 1);
    // SAFETY: sending a signal to a process this test started (through the supervisor).
    assert_eq!(unsafe { libc::kill(pid, libc::SIGKILL) }, 0, "kill -9 {pid}");
}

/// The process exists and is not a zombie waiting to be reaped.
fn alive(pid: i32) -> bool {
    let Ok(stat) = std::fs::read_to_string(format!("/proc/{pid}/stat")) else {
        return false;
    };
    // The state follows the command name in parentheses.
    stat.rsplit(')').next().and_then(|r| r.split_whitespace().next()).is_some_and(|st| st != "Z" && st != "X")
}

/// Column `col` of every row of a CSV file.
fn column(path: &Path, col: &str) -> Vec<String> {
    let text = std::fs::read_to_string(path).unwrap_or_default();
    let mut lines = text.lines();
    let Some(head) = lines.next() else {
        return Vec::new();
    };
    let i = head.split(',').position(|c| c == col).unwrap_or_else(|| panic!("{} has no column {col}", path.display()));
    lines.map(|l| l.split(',').nth(i).unwrap_or_default().to_string()).collect()
}

fn snapshots(run: &Path) -> Vec<PathBuf> {
    replay::store::SnapshotStore::new(&run.join("replay"), 1).list()
}

fn snapshot_items(cfg: &common::config::Config, dir: &Path) -> Vec<replay::store::ItemSummary> {
    let (_, state) = replay::store::SnapshotStore::load_dir(dir, cfg).unwrap_or_else(|e| panic!("{e}"));
    replay::store::items(&state)
}

/// The checks every fault run ends with.
fn check_run(run: &Path) {
    // Every episode number exactly once (0..n), and each actor's episodes in order, none twice.
    let eps: Vec<u64> =
        column(&run.join("metrics/episodes.csv"), "episode").iter().map(|e| e.parse().unwrap()).collect();
    assert!(eps.len() >= 2, "episodes: {eps:?}");
    let mut sorted = eps.clone();
    sorted.sort_unstable();
    assert_eq!(
        sorted,
        (0..eps.len() as u64).collect::<Vec<_>>(),
        "episode numbers are not 0..{} exactly once: {eps:?}",
        eps.len()
    );
    assert_eq!(eps, sorted, "episode numbers are written in order");
    let actors = column(&run.join("metrics/episodes.csv"), "actor");
    let own = column(&run.join("metrics/episodes.csv"), "actor_episode");
    for a in ["0", "1"] {
        let mine: Vec<u64> =
            actors.iter().zip(&own).filter(|(x, _)| x.as_str() == a).map(|(_, e)| e.parse().unwrap()).collect();
        assert_eq!(mine, (0..mine.len() as u64).collect::<Vec<_>>(), "actor {a}'s own episode numbers");
    }
    // The learner's update column increases across every restart.
    let updates: Vec<u64> =
        column(&run.join("metrics/learner.csv"), "update").iter().map(|u| u.parse().unwrap()).collect();
    assert!(!updates.is_empty());
    assert!(updates.windows(2).all(|w| w[1] > w[0]), "learner.csv update column: {updates:?}");
    // Nothing of the run is left in shared memory.
    let left = services_with_prefix(&dir_prefix(run));
    assert!(left.is_empty(), "iceoryx2 services left: {left:?}");
    // No half-written checkpoint or snapshot.
    for sub in ["checkpoints", "replay"] {
        for e in std::fs::read_dir(run.join(sub)).unwrap().flatten() {
            let n = e.file_name().to_string_lossy().to_string();
            assert!(!n.starts_with(".tmp"), "{sub}/{n} left behind");
        }
    }
}

fn restarts_logged(run: &Path, process: &str) -> Vec<f64> {
    let procs = column(&run.join("logs/restarts.csv"), "process");
    let down = column(&run.join("logs/restarts.csv"), "downtime_s");
    procs.iter().zip(down).filter(|(p, _)| p.as_str() == process).map(|(_, d)| d.parse().unwrap()).collect()
}

fn stop_ok(g: Guard) {
    let status = stop(g);
    assert!(status.success(), "supervise exited with {status}");
}

#[test]
fn faults_actor_sigkill_is_restarted_and_episodes_stay_exact() {
    let (_tmp, run, args) = new_run("actor");
    let g = supervise(&args);
    wait_for("both actors ready", Duration::from_secs(120), || {
        pid_of(&run, "actor-0").is_some() && pid_of(&run, "actor-1").is_some()
    });
    wait_for("4 episodes", Duration::from_secs(120), || {
        column(&run.join("metrics/episodes.csv"), "episode").len() >= 4
    });
    for (k, name) in ["actor-1", "actor-0", "actor-1"].iter().enumerate() {
        random_moment(10 + k as u64);
        let victim = pid_of(&run, name).unwrap();
        kill9(victim);
        wait_for("the actor restarted", Duration::from_secs(60), || pid_of(&run, name).is_some_and(|p| p != victim));
    }
    let n = column(&run.join("metrics/episodes.csv"), "episode").len();
    wait_for("more episodes after the restarts", Duration::from_secs(120), || {
        column(&run.join("metrics/episodes.csv"), "episode").len() >= n + 4
    });
    stop_ok(g);
    check_run(&run);
    assert_eq!(restarts_logged(&run, "actor-1").len(), 2);
    assert_eq!(restarts_logged(&run, "actor-0").len(), 1);
}

/// The newest policy version the learners of a run published (`learner.json`).
fn published_version(run: &Path) -> u64 {
    let text = std::fs::read_to_string(run.join("learner.json")).unwrap_or_default();
    serde_json::from_str::<serde_json::Value>(&text).ok().and_then(|v| v["policy_version"].as_u64()).unwrap_or(0)
}

fn checkpoints(run: &Path) -> Vec<PathBuf> {
    nets::checkpoint::CheckpointStore::new(run, 1).list()
}

#[test]
fn faults_learner_sigkill_resumes_from_its_checkpoint_and_versions_continue() {
    let (_tmp, run, args) = new_run("learner");
    let g = supervise(&args);
    wait_for("the learner ready", Duration::from_secs(120), || pid_of(&run, "learner").is_some());
    wait_for("a checkpoint and 60 updates", Duration::from_secs(180), || {
        !checkpoints(&run).is_empty() && last_update(&run) >= 60
    });
    random_moment(20);
    let victim = pid_of(&run, "learner").unwrap();
    kill9(victim);
    let (version, updates) = (published_version(&run), last_update(&run));
    let episodes = column(&run.join("metrics/episodes.csv"), "episode").len() as u64;
    wait_for("the learner restarted", Duration::from_secs(120), || {
        pid_of(&run, "learner").is_some_and(|p| p != victim)
    });
    wait_for("updates past those before the kill", Duration::from_secs(180), || last_update(&run) >= updates + 30);
    stop_ok(g);
    check_run(&run);
    // Policy versions and the ε position continue past what the killed learner had reached.
    let (_, m) = crate::util::manifest(&run);
    assert!(
        m["state"]["policy_version"].as_u64().unwrap() > version,
        "version {} after {version}: {m}",
        m["state"]["policy_version"]
    );
    assert!(m["state"]["episodes"].as_u64().unwrap() >= episodes, "{m}");
    let restarts = restarts_logged(&run, "learner");
    assert_eq!(restarts.len(), 1, "{restarts:?}");
    let log = std::fs::read_to_string(run.join("logs/learner.log")).unwrap();
    assert!(log.contains("resumed"), "the restarted learner did not resume: {log}");
}

fn replay_inserts(run: &Path) -> Option<u64> {
    let out = Command::new(crate::util::bin("replay")).args(["stats", "--json", "--run-dir"]).arg(run).output().ok()?;
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).ok()?;
    v["inserts_total"].as_u64()
}

#[test]
fn faults_replay_sigkill_restores_its_last_snapshot_and_the_others_reconnect() {
    let (_tmp, run, args) = new_run("replay");
    let g = supervise(&args);
    wait_for("both actors ready", Duration::from_secs(120), || {
        pid_of(&run, "actor-0").is_some() && pid_of(&run, "actor-1").is_some()
    });
    let snap_inserts = |d: &Path| replay::store::SnapshotStore::read_dir(d).map(|(m, _)| m.inserts).unwrap_or(0);
    wait_for("a snapshot with 100 transitions", Duration::from_secs(180), || {
        snapshots(&run).first().is_some_and(|d| snap_inserts(d) >= 100)
    });
    random_moment(30);
    let live = replay_inserts(&run).unwrap_or(0);
    let last = snapshots(&run)[0].clone();
    let victim = pid_of(&run, "replay").unwrap();
    kill9(victim);
    let updates = last_update(&run);
    let before = snap_inserts(&last);
    wait_for("the replay server restarted", Duration::from_secs(120), || {
        pid_of(&run, "replay").is_some_and(|p| p != victim)
    });
    let restored = replay_inserts(&run).expect("stats of the new server");
    assert!(
        restored >= before,
        "the new server has {restored} inserts, its last snapshot {} had {before}",
        last.display()
    );
    eprintln!(
        "replay killed with {live} inserts, last snapshot {before}, restored {restored}: lost {}",
        live.saturating_sub(restored)
    );
    // Actors and learner reconnect by themselves.
    wait_for("new inserts", Duration::from_secs(120), || replay_inserts(&run).is_some_and(|i| i >= restored + 50));
    wait_for("learner updates after the restart", Duration::from_secs(180), || last_update(&run) >= updates + 30);
    stop_ok(g);
    check_run(&run);
    // The final snapshot holds everything that was in the last snapshot before the kill.
    let (_, cfg) = common::run::RunDir::open(&run).unwrap();
    let newest = snapshots(&run)[0].clone();
    let (a, b) = (snapshot_items(&cfg, &last), snapshot_items(&cfg, &newest));
    assert!(
        a.len() as u64 >= before.min(cfg.replay.capacity) && b.len() > a.len(),
        "{} then {} items",
        a.len(),
        b.len()
    );
    let have: BTreeSet<(u64, u32, u32, u32)> =
        b.iter().map(|i| (i.generation, i.actor_id, i.action, i.n_step_return.to_bits())).collect();
    for i in &a {
        assert!(
            have.contains(&(i.generation, i.actor_id, i.action, i.n_step_return.to_bits())),
            "{i:?} of {} is missing from {}",
            last.display(),
            newest.display()
        );
    }
    assert_eq!(restarts_logged(&run, "replay").len(), 1);
    let log = std::fs::read_to_string(run.join("logs/replay.log")).unwrap();
    assert!(log.contains("restored replay snapshot"), "{log}");
}

#[test]
fn faults_supervisor_sigkill_leaves_no_process_and_resume_works() {
    let (_tmp, run, args) = new_run("supervisor");
    let mut g = supervise(&args);
    wait_for("everything ready", Duration::from_secs(120), || {
        ["replay", "learner", "actor-0", "actor-1"].iter().all(|n| pid_of(&run, n).is_some())
    });
    wait_for("50 updates", Duration::from_secs(180), || last_update(&run) >= 50);
    let pids: Vec<i32> = ["replay", "learner", "actor-0", "actor-1"].iter().map(|n| pid_of(&run, n).unwrap()).collect();
    random_moment(40);
    let mut sup = g.0.take().unwrap();
    kill9(sup.id() as i32);
    sup.wait().unwrap();
    let t = Instant::now();
    let mut exits = vec![None; pids.len()];
    wait_for("every child gone", Duration::from_secs(30), || {
        for (i, &p) in pids.iter().enumerate() {
            if exits[i].is_none() && !alive(p) {
                exits[i] = Some(t.elapsed().as_secs_f64());
            }
        }
        exits.iter().all(Option::is_some)
    });
    let gone = t.elapsed();
    eprintln!("children of the killed supervisor (replay, learner, actor-0, actor-1) exited after {exits:.1?} s");
    assert!(gone < Duration::from_secs(15), "children outlived the supervisor by {gone:?}");
    let updates = last_update(&run);
    let resume = vec!["--resume".to_string(), run.display().to_string(), "--actors".into(), "2".into()];
    let g = supervise(&resume);
    let pid = g.0.as_ref().unwrap().id();
    wait_for("updates after the resume", Duration::from_secs(180), || last_update(&run) >= updates + 20);
    // A second launch on the run in use is refused, naming the running supervisor.
    let out = Command::new(crate::util::bin("supervise")).args(&resume).arg("--no-progress").output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "a second supervisor started on a run in use: {err}");
    assert!(err.contains(&format!("in use by the supervisor with pid {pid}")), "{err}");
    stop_ok(g);
    check_run(&run);
}

/// A tmpfs mounted for one test (unmounted on drop); None where mounting is not possible.
struct Mount(PathBuf);

impl Mount {
    fn tmpfs(dir: &Path, opts: &str) -> Option<Mount> {
        std::fs::create_dir_all(dir).unwrap();
        let out = Command::new("mount").args(["-t", "tmpfs", "-o", opts, "tmpfs"]).arg(dir).output();
        match out {
            Ok(o) if o.status.success() => Some(Mount(dir.to_path_buf())),
            Ok(o) => {
                eprintln!(
                    "SKIPPED: cannot mount a tmpfs ({opts}) at {}: {}",
                    dir.display(),
                    String::from_utf8_lossy(&o.stderr).trim()
                );
                None
            }
            Err(e) => {
                eprintln!("SKIPPED: cannot run mount: {e}");
                None
            }
        }
    }
}

impl Drop for Mount {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg("-l").arg(&self.0).status();
    }
}

#[test]
fn faults_read_only_run_directory_is_a_clear_error() {
    let tmp = tempfile::tempdir().unwrap();
    let ro = tmp.path().join("ro");
    // root ignores permission bits: a read-only mount is what stops it.
    // SAFETY: geteuid(2) only returns a number and cannot fail.
    let _mount = if unsafe { libc::geteuid() } == 0 {
        match Mount::tmpfs(&ro, "ro,size=1m") {
            Some(m) => Some(m),
            None => return,
        }
    } else {
        std::fs::create_dir_all(&ro).unwrap();
        std::fs::set_permissions(&ro, std::os::unix::fs::PermissionsExt::from_mode(0o555)).unwrap();
        None
    };
    let run = ro.join("run");
    let mut args: Vec<String> =
        vec!["--actors".into(), "1".into(), "--no-progress".into(), "--run-dir".into(), run.display().to_string()];
    for s in TINY {
        args.push("--set".into());
        args.push(s.to_string());
    }
    let out = Command::new(crate::util::bin("supervise")).args(&args).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        err.contains(&run.display().to_string())
            && (err.contains("Read-only file system") || err.contains("Permission denied")),
        "{err}"
    );
}

#[test]
fn faults_full_disk_never_replaces_a_good_checkpoint_or_snapshot() {
    use transport::client::ActorClient;
    use transport::wire::NStepTransition;
    let tmp = tempfile::tempdir().unwrap();
    let disk = tmp.path().join("disk");
    let Some(_mount) = Mount::tmpfs(&disk, "size=2m") else {
        return;
    };
    let mut sets: Vec<String> = TINY.iter().map(|s| s.to_string()).collect();
    sets.extend(["replay.capacity=20000", "replay.min_size=8", "replay.samples_per_insert=0"].map(String::from));
    let cfg = common::config::Config::resolve(common::config::Preset::Cpu, None, &sets).unwrap();
    let no_tmp = |d: &Path| {
        std::fs::read_dir(d).unwrap().flatten().all(|e| !e.file_name().to_string_lossy().starts_with(".tmp"))
    };

    // Replay: a first snapshot fits, a second one (5000 distinct observations more) does not.
    let t = transport::InProc::new(&cfg.replay);
    let server = replay::Server::spawn(&cfg, t.clone(), None).unwrap();
    let mut actor = ActorClient::new(&t, &cfg, 0).unwrap();
    let n = cfg.cloud.max_points;
    let cloud = |i: usize| {
        PaddedCloud::from_points(
            &[[(i % 50) as f32 * 0.25, (i / 50 % 50) as f32 * 0.25, (i / 2500) as f32 * 0.25 + 0.1]],
            n,
        )
    };
    let send = |actor: &mut ActorClient<_>, i: usize| {
        let (o, no) = (cloud(i), cloud(i + 1));
        actor
            .send(&NStepTransition {
                obs: &o,
                next_obs: &no,
                action: 1,
                n_step_return: 0.5,
                discount: 0.9,
                done: false,
                policy_version: 0,
                priority: None,
                keys: None,
            })
            .unwrap()
    };
    for i in 0..100 {
        send(&mut actor, i);
    }
    actor.flush(Duration::from_secs(10)).unwrap();
    let store = replay::store::SnapshotStore::new(&disk.join("replay"), 3);
    let state = server.stop().unwrap();
    let first = store.save(&state, &cfg).unwrap();
    let server = replay::Server::spawn_with_state(&cfg, t.clone(), state, None).unwrap();
    for i in 100..5100 {
        send(&mut actor, 2 * i);
    }
    actor.flush(Duration::from_secs(30)).unwrap();
    drop(actor);
    let state = server.stop().unwrap();
    let err = store.save(&state, &cfg).unwrap_err().to_string();
    assert!(err.contains(&disk.display().to_string()) && err.contains("No space left"), "{err}");
    assert_eq!(store.list(), vec![first.clone()]);
    assert!(no_tmp(store.dir()), "a partial snapshot was left in {}", store.dir().display());
    let loaded = store.load_latest(&cfg).unwrap();
    assert_eq!(loaded.state.unwrap().table.len(), 100);
    std::fs::remove_dir_all(store.dir()).unwrap();

    // Learner: a small checkpoint fits, a 4 MB one does not.
    let ckpts = nets::checkpoint::CheckpointStore::new(&disk, 3);
    let ckpt = |updates: u64, numel: i64| nets::checkpoint::Checkpoint {
        updates,
        groups: vec![(
            "online".into(),
            vec![("w".into(), tch::Tensor::ones([numel], (tch::Kind::Float, tch::Device::Cpu)))],
        )],
        fingerprint: Default::default(),
        state: serde_json::json!({ "updates": updates }),
        replay_snapshot: None,
        attachments: Vec::new(),
    };
    let good = ckpts.save(&ckpt(10, 1000)).unwrap();
    let err = ckpts.save(&ckpt(20, 1 << 20)).unwrap_err().to_string();
    assert!(err.contains(&disk.display().to_string()) && err.contains("No space left"), "{err}");
    assert_eq!(ckpts.list(), vec![good]);
    assert!(no_tmp(ckpts.dir()), "a partial checkpoint was left in {}", ckpts.dir().display());
    assert_eq!(ckpts.load_latest(&Default::default()).unwrap().0.updates, 10);
}

#[test]
fn faults_a_process_that_keeps_crashing_stops_the_run_naming_it_and_its_log() {
    let (tmp, run, mut args) = new_run("budget");
    args.extend(
        [
            "--max-restarts",
            "1",
            "--restart-window",
            "600",
            "--no-progress",
            "--ready-timeout",
            "120",
            "--stop-timeout",
            "60",
        ]
        .map(String::from),
    );
    let err_path = tmp.path().join("supervise.err");
    let child = Command::new(crate::util::bin("supervise"))
        .args(&args)
        .stdin(std::process::Stdio::null())
        .stderr(std::fs::File::create(&err_path).unwrap())
        .spawn()
        .unwrap();
    let mut g = Guard(Some(child));
    wait_for("actor-0 ready", Duration::from_secs(120), || pid_of(&run, "actor-0").is_some());
    wait_for("2 episodes", Duration::from_secs(120), || {
        column(&run.join("metrics/episodes.csv"), "episode").len() >= 2
    });
    let first = pid_of(&run, "actor-0").unwrap();
    kill9(first);
    wait_for("actor-0 restarted", Duration::from_secs(60), || pid_of(&run, "actor-0").is_some_and(|p| p != first));
    kill9(pid_of(&run, "actor-0").unwrap());
    // The second crash within the window exceeds the budget of 1: a clean stop with exit 1.
    let mut c = g.0.take().unwrap();
    let deadline = Instant::now() + Duration::from_secs(120);
    let status = loop {
        if let Some(s) = c.try_wait().unwrap() {
            break s;
        }
        assert!(Instant::now() < deadline, "the supervisor did not stop after the budget was used up");
        std::thread::sleep(Duration::from_millis(100));
    };
    assert_eq!(status.code(), Some(1), "{status}");
    let err = std::fs::read_to_string(&err_path).unwrap();
    let log = run.join("logs/actor-0.log");
    assert!(
        err.contains("actor-0 exited with signal: 9")
            && err.contains("after 1 restarts")
            && err.contains(&log.display().to_string()),
        "{err}"
    );
    // The others were stopped in order: the learner's final checkpoint and the replay snapshot exist.
    assert!(!checkpoints(&run).is_empty() && !snapshots(&run).is_empty());
    check_run(&run);
}

/// `--max-updates N` is a run's budget (issue 26 §5): the learner stops at exactly N updates,
/// writes its final checkpoint and the completion marker, and the supervisor ends the run with
/// exit 0. A learner that exits without the marker — here a SIGTERM, after which it exits 0 with a
/// final checkpoint — is a crash: it is restarted and continues to the same budget. The run's
/// provenance records the budget, the commit and the load.
#[test]
fn faults_max_updates_ends_the_run_and_a_learner_gone_without_the_marker_is_restarted() {
    let (_tmp, run, mut args) = new_run("budget");
    args.extend(["--max-updates".into(), "400".into()]);
    let mut g = supervise(&args);
    wait_for("the learner ready", Duration::from_secs(120), || pid_of(&run, "learner").is_some());
    wait_for("40 updates", Duration::from_secs(180), || last_update(&run) >= 40);
    let victim = pid_of(&run, "learner").unwrap();
    assert!(last_update(&run) < 400, "the budget was reached before the test could stop the learner");
    // (learner.csv lags the learner by up to `learner.log_every` updates: the budget leaves
    // hundreds of updates of margin before the learner could finish on its own.)
    // SAFETY: a signal to a process of this test's run.
    assert_eq!(unsafe { libc::kill(victim, libc::SIGTERM) }, 0);
    let mut child = g.0.take().unwrap();
    let deadline = Instant::now() + Duration::from_secs(300);
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        assert!(Instant::now() < deadline, "the run did not end by its budget within 300 s");
        std::thread::sleep(Duration::from_millis(200));
    };
    assert!(status.success(), "supervise exited with {status}");
    assert_eq!(restarts_logged(&run, "learner").len(), 1, "the learner's exit without the marker was a crash");
    let c: common::run::Completion =
        serde_json::from_str(&std::fs::read_to_string(run.join("complete.json")).unwrap()).unwrap();
    assert_eq!((c.reason.as_str(), c.updates), ("max-updates", 400));
    let (dir, m) = crate::util::manifest(&run);
    assert_eq!(m["updates"].as_u64(), Some(400), "{m}");
    assert_eq!(dir.file_name().unwrap().to_string_lossy(), c.checkpoint);
    let p = common::provenance::Provenance::read(&run.join("provenance.json")).expect("provenance.json");
    assert_eq!(p.max_updates, Some(400));
    assert!(p.ended_unix.is_some() && p.load.samples >= 1 && !p.git.commit.is_empty(), "{p:?}");
    assert!(p.overrides.iter().any(|o| o == "replay.snapshot_interval_s=1"), "{:?}", p.overrides);
    let ck: common::provenance::Provenance =
        serde_json::from_slice(&std::fs::read(dir.join("provenance.json")).unwrap()).unwrap();
    assert_eq!(ck.max_updates, Some(400));
    check_run(&run);
}

/// Every process of a run, started on its own while a supervisor holds the run (its exclusive
/// lock), refuses it naming the lock, before it touches the run's services or files.
#[test]
fn faults_every_role_refuses_a_run_a_supervisor_holds() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join(crate::util::unique("held"));
    let dir = common::run::RunDir::create(&run, &common::config::Config::default()).unwrap();
    // The supervisor's exclusive lock, as another process's open file description holds it.
    let sup =
        std::fs::OpenOptions::new().create(true).truncate(false).read(true).write(true).open(dir.lock_path()).unwrap();
    sup.try_lock().unwrap();
    std::fs::write(dir.lock_path(), "4242\n").unwrap();
    let run_arg = run.display().to_string();
    let roles: [(&str, Vec<&str>); 5] = [
        ("replay", vec!["serve", "--run-dir", &run_arg]),
        ("learner", vec!["train", "--run-dir", &run_arg]),
        ("learner", vec!["infer", "--run-dir", &run_arg]),
        ("actor", vec!["run", "--run-dir", &run_arg, "--id", "0"]),
        ("bridge", vec!["run", "--run-dir", &run_arg]),
    ];
    for (bin, args) in roles {
        let mut child = Command::new(crate::util::bin(bin))
            .args(&args)
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        let deadline = Instant::now() + Duration::from_secs(60);
        let status = loop {
            if let Some(s) = child.try_wait().unwrap() {
                break s;
            }
            if Instant::now() > deadline {
                let _ = child.kill();
                panic!("{bin} {args:?} did not refuse the held run within 60 s");
            }
            std::thread::sleep(Duration::from_millis(20));
        };
        let mut err = String::new();
        std::io::Read::read_to_string(child.stderr.as_mut().unwrap(), &mut err).unwrap();
        assert!(!status.success(), "{bin} {args:?} ran on a held run");
        assert!(err.contains("in use by a supervisor") && err.contains("4242"), "{bin} {args:?}: {err}");
    }
    assert!(!run.join("ready").exists() || std::fs::read_dir(run.join("ready")).unwrap().next().is_none());
}

/// The pid a writer paused in the middle of a write left in `dir`'s marker ([`common::run::fault_pause`]).
fn paused_in(dir: &Path, kind: &str) -> Option<i32> {
    std::fs::read_to_string(dir.join(format!("fault-paused-{kind}"))).ok()?.trim().parse().ok()
}

/// The partial write (temporary directory) of process `pid` in `dir`, if any.
fn partial_of(dir: &Path, prefix: &str, pid: i32) -> Option<PathBuf> {
    std::fs::read_dir(dir).ok()?.flatten().map(|e| e.path()).find(|p| {
        p.file_name().unwrap().to_string_lossy().starts_with(prefix)
            && p.to_string_lossy().ends_with(&format!("-{pid}"))
    })
}

/// The learner and the replay server are each killed in the middle of a write (a checkpoint,
/// a snapshot): their data files written, their manifests not yet, found by the marker the
/// writer leaves when it pauses there, not by timing. The restarted learner resumes from the
/// previous checkpoint and the restarted server restores the previous snapshot; the partial
/// writes are removed; every checkpoint and snapshot left loads.
#[test]
fn faults_kills_inside_a_checkpoint_write_and_a_snapshot_write_lose_only_that_write() {
    let (tmp, run, args) = new_run("midwrite");
    let g = crate::util::supervise_env(
        &args,
        &[(common::run::FAULT_PAUSE_ENV, "checkpoint,snapshot")],
        &tmp.path().join("out"),
    );
    let (ckpt_dir, snap_dir) = (run.join("checkpoints"), run.join("replay"));
    wait_for("the learner paused inside its second checkpoint write", Duration::from_secs(240), || {
        paused_in(&ckpt_dir, "checkpoint").is_some()
    });
    let learner = paused_in(&ckpt_dir, "checkpoint").unwrap();
    let partial = partial_of(&ckpt_dir, ".tmp-ckpt-", learner).expect("the partial checkpoint");
    assert!(!partial.join("manifest.json").exists() && partial.join("online.safetensors").exists());
    let good = checkpoints(&run);
    let updates = last_update(&run);
    kill9(learner);
    wait_for("the learner restarted", Duration::from_secs(120), || {
        pid_of(&run, "learner").is_some_and(|p| p != learner)
    });
    wait_for("updates past those before the kill", Duration::from_secs(180), || last_update(&run) >= updates + 20);
    wait_for("the partial checkpoint removed by the next write", Duration::from_secs(60), || !partial.exists());
    // The next write removes the partial before it writes its own files, so wait for it to end.
    wait_for("a checkpoint written after the restart", Duration::from_secs(120), || {
        let now = checkpoints(&run);
        now.len() > good.len() || now.iter().any(|c| !good.contains(c))
    });

    wait_for("the replay server paused inside a snapshot write", Duration::from_secs(240), || {
        paused_in(&snap_dir, "snapshot").is_some()
    });
    let server = paused_in(&snap_dir, "snapshot").unwrap();
    let partial = partial_of(&snap_dir, ".tmp-snap-", server).expect("the partial snapshot");
    assert!(!partial.join("manifest.json").exists());
    let last = snapshots(&run)[0].clone();
    let (_, cfg) = common::run::RunDir::open(&run).unwrap();
    let held = snapshot_items(&cfg, &last).len();
    kill9(server);
    wait_for("the replay server restarted", Duration::from_secs(120), || {
        pid_of(&run, "replay").is_some_and(|p| p != server)
    });
    let restored = replay_inserts(&run).expect("stats of the new server");
    wait_for("new inserts", Duration::from_secs(120), || replay_inserts(&run).is_some_and(|i| i >= restored + 50));
    wait_for("the partial snapshot removed by the next write", Duration::from_secs(60), || !partial.exists());
    stop_ok(g);
    check_run(&run);
    let log = std::fs::read_to_string(run.join("logs/replay.log")).unwrap();
    // The server restored the newest complete snapshot, the one before the write it died in.
    assert!(
        log.lines().any(|l| l.contains("restored replay snapshot") && l.contains(&last.display().to_string())),
        "not restored from {}: {log}",
        last.display()
    );
    assert!(
        snapshot_items(&cfg, &snapshots(&run)[0]).len() >= held,
        "the final snapshot lost what the last good one held"
    );
    for c in checkpoints(&run) {
        nets::checkpoint::CheckpointStore::read_manifest(&c).unwrap_or_else(|e| panic!("{}: {e}", c.display()));
    }
    for s in snapshots(&run) {
        replay::store::SnapshotStore::read_dir(&s).unwrap_or_else(|e| panic!("{}: {e}", s.display()));
    }
    let log = std::fs::read_to_string(run.join("logs/learner.log")).unwrap();
    assert!(log.contains("resumed"), "the restarted learner did not resume: {log}");
    assert_eq!((restarts_logged(&run, "learner").len(), restarts_logged(&run, "replay").len()), (1, 1));
}

/// The central inference service stopped for 20 s (SIGSTOP: alive, answering nothing) and then
/// killed: the actors wait for it (backing off) instead of exiting, so no actor is restarted and
/// the run goes on; the killed service is restarted by the supervisor.
#[test]
fn faults_an_inference_service_stopped_for_20_s_or_killed_costs_the_actors_time_not_their_process() {
    let (tmp, run, mut args) = new_run("inference");
    args.extend(["--set".into(), "actors.inference=central".into()]);
    let out = tmp.path().join("out");
    let g = crate::util::supervise_env(&args, &[], &out);
    wait_for("the inference service and both actors ready", Duration::from_secs(120), || {
        ["inference", "actor-0", "actor-1"].iter().all(|n| pid_of(&run, n).is_some())
    });
    let episodes = || column(&run.join("metrics/episodes.csv"), "episode").len();
    wait_for("4 episodes", Duration::from_secs(120), || episodes() >= 4);
    let actors = (pid_of(&run, "actor-0").unwrap(), pid_of(&run, "actor-1").unwrap());
    let service = pid_of(&run, "inference").unwrap();
    // SAFETY: signals to a process of this test's run.
    assert_eq!(unsafe { libc::kill(service, libc::SIGSTOP) }, 0);
    std::thread::sleep(Duration::from_secs(20));
    // SAFETY: as above.
    assert_eq!(unsafe { libc::kill(service, libc::SIGCONT) }, 0);
    let after_stop = episodes();
    wait_for("episodes after the stop", Duration::from_secs(120), || episodes() >= after_stop + 4);
    assert_eq!((pid_of(&run, "actor-0").unwrap(), pid_of(&run, "actor-1").unwrap()), actors, "an actor was restarted");
    kill9(service);
    wait_for("the inference service restarted", Duration::from_secs(120), || {
        pid_of(&run, "inference").is_some_and(|p| p != service)
    });
    let after_kill = episodes();
    wait_for("episodes after the kill", Duration::from_secs(120), || episodes() >= after_kill + 4);
    assert_eq!((pid_of(&run, "actor-0").unwrap(), pid_of(&run, "actor-1").unwrap()), actors, "an actor was restarted");
    stop_ok(g);
    check_run(&run);
    let (dir, _) = common::run::RunDir::open(&run).unwrap();
    let stalls: Vec<actor::episodes::ActorState> = (0..2)
        .map(|i| serde_json::from_str(&std::fs::read_to_string(dir.actor_state_path(i)).unwrap()).unwrap())
        .collect();
    eprintln!(
        "inference stopped 20 s then killed: stalls {:?}, waited {:?} s",
        stalls.iter().map(|s| s.inference_stalls).collect::<Vec<_>>(),
        stalls.iter().map(|s| s.inference_stall_s).collect::<Vec<_>>()
    );
    assert!(stalls.iter().all(|s| s.inference_stalls >= 1 && s.inference_stall_s >= 5.0), "{stalls:?}");
    assert!(restarts_logged(&run, "actor-0").is_empty() && restarts_logged(&run, "actor-1").is_empty());
    assert_eq!(restarts_logged(&run, "inference").len(), 1);
}

/// A learner host and an actor host on loopback (two supervisors, two run directories): the
/// learner host's bridge and then the actor host's are SIGKILLed; each is restarted by its
/// supervisor, the remote actors' transitions resume, and the learner host's restarted bridge
/// continues the host's numbering (what it had counted stays counted, nothing is lost but what
/// was in flight).
#[test]
fn faults_bridge_sigkill_on_either_host_is_restarted_and_the_remote_actors_resume() {
    let tmp = tempfile::tempdir().unwrap();
    let ns = crate::util::unique("fault-bridge");
    let port = crate::util::free_port();
    let (run_a, run_b) = (tmp.path().join(format!("{ns}-learner")), tmp.path().join(format!("{ns}-actors")));
    let host_args = |run: &Path, actors: usize, extra: &[String]| {
        let mut args: Vec<String> =
            vec!["--actors".into(), actors.to_string(), "--run-dir".into(), run.display().to_string()];
        for s in TINY.iter().chain(FAULTS).map(|s| s.to_string()).chain(extra.iter().cloned()) {
            args.extend(["--set".into(), s]);
        }
        args
    };
    let common = [format!("transport.namespace={ns}"), "transport.kind=zenoh".into()];
    let mut a = vec![format!("transport.listen=[\"tcp/127.0.0.1:{port}\"]"), "transport.host=learner".into()];
    let mut b = vec![format!("transport.connect=[\"tcp/127.0.0.1:{port}\"]"), "transport.host=actorhost".into()];
    a.extend(common.clone());
    b.extend(common);
    let ga = crate::util::supervise_env(&host_args(&run_a, 1, &a), &[], &tmp.path().join("a.out"));
    wait_for("the learner host's bridge", Duration::from_secs(120), || pid_of(&run_a, "bridge").is_some());
    let gb = crate::util::supervise_env(&host_args(&run_b, 1, &b), &[], &tmp.path().join("b.out"));
    let hosts_file = common::run::bridge_hosts_path(&run_a);
    let remote = || {
        transport::hosts::BridgeHosts::read(&hosts_file)
            .and_then(|f| f.hosts.into_iter().find(|h| h.host == "actorhost"))
            .unwrap_or_default()
    };
    wait_for("600 remote transitions", Duration::from_secs(240), || remote().forwarded >= 600);

    // The learner host's bridge.
    let victim = pid_of(&run_a, "bridge").unwrap();
    let before = remote();
    kill9(victim);
    wait_for("the learner host's bridge restarted", Duration::from_secs(120), || {
        pid_of(&run_a, "bridge").is_some_and(|p| p != victim)
    });
    wait_for("remote transitions after its restart", Duration::from_secs(120), || {
        remote().forwarded >= before.forwarded + 200
    });
    let after = remote();
    eprintln!(
        "learner-host bridge killed after {} forwarded ({} lost): now {} forwarded, {} lost",
        before.forwarded, before.lost, after.forwarded, after.lost
    );
    // What arrived after the killed bridge's last write (once a second) counts as lost; main
    // counted everything the host had sent before (625 of 619 here).
    assert!(
        after.lost - before.lost < before.forwarded / 2,
        "the restarted bridge counted {} transitions lost (the host had sent {} before): it did not continue the numbering",
        after.lost - before.lost,
        before.forwarded
    );
    assert_eq!(after.incarnation, before.incarnation, "the actor host's bridge did not change");

    // The actor host's bridge.
    let victim = pid_of(&run_b, "bridge").unwrap();
    kill9(victim);
    wait_for("the actor host's bridge restarted", Duration::from_secs(120), || {
        pid_of(&run_b, "bridge").is_some_and(|p| p != victim)
    });
    let mid = remote();
    wait_for("remote transitions from its successor", Duration::from_secs(120), || {
        let r = remote();
        r.incarnation != mid.incarnation && r.forwarded >= mid.forwarded + 200
    });
    assert!(
        stop(gb).success(),
        "actor host: {}",
        std::fs::read_to_string(tmp.path().join("b.out")).unwrap_or_default()
    );
    assert!(
        stop(ga).success(),
        "learner host: {}",
        std::fs::read_to_string(tmp.path().join("a.out")).unwrap_or_default()
    );
    assert_eq!(restarts_logged(&run_a, "bridge").len(), 1);
    assert_eq!(restarts_logged(&run_b, "bridge").len(), 1);
    let left = services_with_prefix(&dir_prefix(&run_b));
    assert!(left.is_empty(), "iceoryx2 services of the actor host left: {left:?}");
}

/// A running learner host (supervised: replay server, learner, one actor, the bridge listening on
/// loopback) is sent malformed and flooding messages by a process that is not one of its own:
/// over iceoryx2 to the replay server (random bytes and damaged transitions, transitions from
/// thousands of made-up actors, undecodable priority updates and batch requests) and over Zenoh
/// to the bridge (random bytes, damaged envelopes, a burst far above the host's rate, thousands of
/// made-up host names). Everything is refused and counted, no process dies or panics, and the
/// learner goes on training.
#[test]
fn faults_malformed_and_flooding_messages_to_a_running_server_and_bridge_are_refused_and_counted() {
    use rand::RngCore;
    use transport::{ActorEnd, LearnerEnd, Transport};
    use zenoh::Wait;
    let (tmp, run, mut args) = new_run("flood");
    let ns = crate::util::unique("flood");
    let port = crate::util::free_port();
    args.truncate(1); // "--actors": one actor
    args.extend(["1".into(), "--run-dir".into(), run.display().to_string()]);
    for s in TINY.iter().chain(FAULTS).map(|s| s.to_string()).chain([
        format!("transport.namespace={ns}"),
        "transport.kind=zenoh".into(),
        format!("transport.listen=[\"tcp/127.0.0.1:{port}\"]"),
        "transport.max_rate_per_host=500".into(),
    ]) {
        args.extend(["--set".into(), s]);
    }
    let g = crate::util::supervise_env(&args, &[], &tmp.path().join("out"));
    wait_for("the bridge and the actor", Duration::from_secs(120), || {
        pid_of(&run, "bridge").is_some() && pid_of(&run, "actor-0").is_some()
    });
    wait_for("30 updates", Duration::from_secs(180), || last_update(&run) >= 30);
    let pids: Vec<i32> = ["replay", "learner", "bridge", "actor-0"].iter().map(|n| pid_of(&run, n).unwrap()).collect();
    let stats = || -> serde_json::Value {
        let out =
            Command::new(crate::util::bin("replay")).args(["stats", "--json", "--run-dir"]).arg(&run).output().unwrap();
        serde_json::from_slice(&out.stdout).unwrap_or_default()
    };
    let rejected = |s: &serde_json::Value| {
        s["rejected"].as_object().map_or(0, |m| m.values().filter_map(|v| v.as_u64()).sum::<u64>())
    };
    let before = stats();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(30);

    // The replay server, over iceoryx2.
    let (_, cfg) = common::run::RunDir::open(&run).unwrap();
    let ipc = transport::Ipc::new(&dir_prefix(&run), &cfg.replay, cfg.cloud.max_points);
    let mut end = ipc.actor_end().unwrap();
    let cloud = PaddedCloud::from_points(&[[1.0, 2.0, 0.5]], cfg.cloud.max_points);
    let good = |actor: u32, seq: u64| {
        let h = transport::wire::TransitionHeader::new(
            actor,
            9,
            seq,
            seq,
            seq + 1,
            1,
            0.5,
            0.9,
            false,
            0,
            None,
            cfg.cloud.max_points as u32,
        );
        transport::wire::encode_transition(&h, &[(seq, &cloud), (seq + 1, &cloud)])
    };
    let mut send = |m: &[u8]| {
        let _ = end.send_transition(m.len(), &mut |b| b.copy_from_slice(m), Duration::from_millis(20));
    };
    let mut sent_bad = 0;
    for i in 0..300 {
        let mut m = good(50_000 + i % 7, i as u64);
        match i % 3 {
            0 => rng.fill_bytes(&mut m),                   // noise
            1 => m[rng.random_range(0..64)] ^= 0xff,       // a damaged header
            _ => m.truncate(rng.random_range(1..m.len())), // cut short
        }
        send(&m);
        sent_bad += 1;
    }
    let t0 = Instant::now();
    for id in 0..1500u32 {
        send(&good(100_000 + id, 0)); // a stream per made-up actor
    }
    eprintln!("flood: iceoryx2 transitions sent in {:.1} s", t0.elapsed().as_secs_f64());
    let mut learner = ipc.learner_end().unwrap();
    for i in 0..200 {
        let mut junk = vec![0u8; 1 + i % 300];
        rng.fill_bytes(&mut junk);
        let _ = learner.send_priorities(&junk, Duration::from_millis(20));
        let _ = learner.send_request(&junk, Duration::from_millis(20));
    }

    // The bridge, over Zenoh, from a peer that is none of the run's hosts.
    let peer = common::config::TransportConfig {
        kind: common::config::TransportKind::Zenoh,
        connect: vec![format!("tcp/127.0.0.1:{port}")],
        namespace: ns.clone(),
        ..Default::default()
    };
    let session = bridge::open_session(&peer, &Default::default(), "evil").unwrap();
    let t_zenoh = Instant::now();
    let keys = bridge::Keys::new(&peer);
    let up = session.declare_publisher(keys.up("evil")).wait().unwrap();
    // A hello with the run's config first, as a real actor host sends, so that the flood below
    // meets the token bucket.
    let hello = bridge::envelope::Hello::of(&cfg).encode();
    up.put(bridge::envelope::encode(bridge::envelope::Kind::Hello, 7, 0, &hello)).wait().unwrap();
    std::thread::sleep(Duration::from_millis(500));
    for i in 0..300u64 {
        let mut m = bridge::envelope::encode(bridge::envelope::Kind::Transition, 7, i, &good(0, i));
        match i % 3 {
            0 => rng.fill_bytes(&mut m),
            1 => *m.last_mut().unwrap() ^= 1, // CRC
            _ => m.truncate(20),
        }
        up.put(m).wait().unwrap();
    }
    for i in 0..5000u64 {
        up.put(bridge::envelope::encode(bridge::envelope::Kind::Transition, 7, 1000 + i, &good(0, i))).wait().unwrap();
    }
    let burst_s = t_zenoh.elapsed().as_secs_f64();
    let m = bridge::envelope::encode(bridge::envelope::Kind::Transition, 7, 0, &good(0, 0));
    // Blocking, not dropping when the link's queue is full (Zenoh's default for a put): on a
    // loaded machine dropped puts left fewer names than the bound to refuse.
    for h in 0..5000 {
        session
            .put(keys.up(&format!("made-up-{h}")), m.clone())
            .congestion_control(zenoh::qos::CongestionControl::Block)
            .wait()
            .unwrap();
    }
    eprintln!("flood: everything sent after {:.1} s", t0.elapsed().as_secs_f64());
    let hosts_file = common::run::bridge_hosts_path(&run);
    let evil = || {
        transport::hosts::BridgeHosts::read(&hosts_file)
            .and_then(|f| f.hosts.into_iter().find(|h| h.host == "evil"))
            .unwrap_or_default()
    };
    wait_for("the bridge's refusals counted", Duration::from_secs(60), || {
        // The 300 damaged envelopes are counted apart (anyone could have sent them; they came
        // before the host's first good message, so they made no host of it), the flood refused.
        let undecodable = transport::hosts::BridgeHosts::read(&hosts_file).map_or(0, |f| f.undecodable);
        undecodable > 0 && evil().refused.get("flood").copied().unwrap_or(0) > 0
    });
    wait_for("the server's refusals counted", Duration::from_secs(60), || {
        let s = stats();
        rejected(&s) >= rejected(&before) + sent_bad / 2 && s["malformed_messages"].as_u64().unwrap_or(0) >= 200
    });
    eprintln!("flood: refusals counted after {:.1} s", t0.elapsed().as_secs_f64());
    let updates = last_update(&run);
    // (A subscriber that never reads used to hold up every batch response for its deadline: 30
    // updates then took about 100 s.)
    wait_for("training to go on", Duration::from_secs(60), || last_update(&run) >= updates + 30);
    wait_for("made-up host names beyond the bound refused", Duration::from_secs(60), || {
        transport::hosts::BridgeHosts::read(&hosts_file).is_some_and(|f| f.unknown_hosts > 0)
    });
    let after = stats();
    let e = evil();
    let file = transport::hosts::BridgeHosts::read(&hosts_file).unwrap();
    eprintln!(
        "flood: server rejected {} more ({:?}), {} malformed priority/request messages, {} streams; bridge refused {:?} of host evil, {} hosts tracked, {} messages of untracked hosts",
        rejected(&after) - rejected(&before),
        after["rejected"],
        after["malformed_messages"],
        after["actors"].as_object().map_or(0, |a| a.len()),
        e.refused,
        file.hosts.len(),
        file.unknown_hosts
    );
    assert!(file.hosts.len() <= bridge::learner_host::MAX_HOSTS);
    assert!(file.unknown_hosts > 0, "made-up host names beyond the bound were not refused");
    // The token bucket: a second's burst, then 500 per second while the burst was being sent.
    let bound = 500.0 * (burst_s + 1.0) + 64.0;
    assert!((e.forwarded as f64) <= bound, "the flood got through ({bound:.0} allowed in {burst_s:.1} s): {e:?}");
    let now: Vec<Option<i32>> = ["replay", "learner", "bridge", "actor-0"].iter().map(|n| pid_of(&run, n)).collect();
    assert_eq!(now, pids.iter().map(|p| Some(*p)).collect::<Vec<_>>(), "a process of the run was restarted");
    drop((up, session, end, learner));
    stop_ok(g);
    for log in ["replay", "learner", "bridge", "actor-0"] {
        let text = std::fs::read_to_string(run.join(format!("logs/{log}.log"))).unwrap_or_default();
        assert!(!text.contains("panicked"), "{log} panicked: {text}");
    }
}
