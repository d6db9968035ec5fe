//! Integration tests: distributed training end to end — replay server, learner and two actors as
//! real processes under the supervisor, an actor killed with SIGKILL and restarted, a clean SIGTERM
//! stop with a final checkpoint, an exact resume, and no shared memory left behind.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use common::config::{Config, Preset};

use crate::util::{TINY, dir_prefix, last_update, manifest, pid_of, services_with_prefix, stop, supervise, wait_for};

#[test]
fn train_kill_an_actor_stop_and_resume_exactly() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join(crate::util::unique("train"));
    let mut args: Vec<String> = vec!["--actors".into(), "2".into(), "--run-dir".into(), run.display().to_string()];
    for s in TINY {
        args.push("--set".into());
        args.push(s.to_string());
    }
    let g = supervise(&args);
    wait_for("both actors ready", Duration::from_secs(120), || {
        pid_of(&run, "actor-0").is_some() && pid_of(&run, "actor-1").is_some()
    });
    wait_for("100 learner updates", Duration::from_secs(240), || last_update(&run) >= 100);
    // Weight sync is visible in `replay stats`: both actors act with recent versions.
    let out =
        Command::new(crate::util::bin("replay")).args(["stats", "--json", "--run-dir"]).arg(&run).output().unwrap();
    assert!(out.status.success(), "replay stats: {}", String::from_utf8_lossy(&out.stderr));
    let stats: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!(stats["policy_version"].as_u64().unwrap() > 1, "{stats}");
    for id in ["0", "1"] {
        let a = &stats["actors"][id];
        assert!(a["inserts"].as_u64().unwrap() > 0, "actor {id}: {a}");
        assert!(a["policy_version"].as_u64().unwrap() > 0, "actor {id} never took weights: {a}");
        assert!(a["policy_version_lag"].as_u64().unwrap() <= replay::stats::STALE_VERSIONS, "actor {id}: {a}");
    }
    // SIGKILL an actor: the supervisor restarts it with the same id (a new pid writes the marker).
    let victim = pid_of(&run, "actor-1").unwrap();
    // SAFETY: kill(2) touches no memory of ours; the pid is the run's actor's, read from its pid file.
    unsafe { libc::kill(victim, libc::SIGKILL) };
    wait_for("actor-1 restarted", Duration::from_secs(60), || pid_of(&run, "actor-1").is_some_and(|p| p != victim));
    wait_for("200 learner updates", Duration::from_secs(240), || last_update(&run) >= 200);
    let status = stop(g);
    assert!(status.success(), "supervise exited with {status}");
    // The run's logs are its own (a secret that reached one would not be readable by others):
    // the directory 0700, every process's log 0600.
    use std::os::unix::fs::PermissionsExt;
    let mode = |p: &Path| std::fs::metadata(p).unwrap().permissions().mode() & 0o777;
    assert_eq!(mode(&run.join("logs")), 0o700);
    for name in ["replay", "learner", "actor-0", "actor-1"] {
        assert_eq!(mode(&run.join(format!("logs/{name}.log"))), 0o600, "logs/{name}.log");
    }

    // The final checkpoint holds ≥ 200 updates and the counters.
    let (ckpt, m) = manifest(&run);
    let updates = m["updates"].as_u64().unwrap();
    assert!(updates >= 200, "final checkpoint at {updates} updates");
    let episodes = m["state"]["episodes"].as_u64().unwrap();
    assert!(episodes > 0, "episodes counted: {m}");
    // Episodes were written by both actors; the restarted one continued its own numbering.
    let eps = std::fs::read_to_string(run.join("metrics/episodes.csv")).unwrap();
    let header = eps.lines().next().unwrap();
    for col in ["episode", "actor", "return", "length", "collisions", "epsilon", "policy_version"] {
        assert!(header.split(',').any(|c| c == col), "episodes.csv lacks {col}: {header}");
    }
    let lh = std::fs::read_to_string(run.join("metrics/learner.csv")).unwrap();
    for col in ["update", "loss", "updates_per_second", "env_steps_per_second", "samples_per_insert"] {
        assert!(lh.lines().next().unwrap().split(',').any(|c| c == col), "learner.csv lacks {col}");
    }
    assert!(
        std::fs::read_dir(run.join("metrics"))
            .unwrap()
            .flatten()
            .any(|e| e.file_name().to_string_lossy().starts_with("events.out.tfevents"))
    );

    // The final checkpoint restores into a fresh learner with its counters (that its weights are
    // the ones the learner published is `final_checkpoint_restores_the_weights_last_published`).
    let (_, cfg) = common::run::RunDir::open(&run).unwrap();
    let store = nets::checkpoint::CheckpointStore::new(&run, cfg.learner.keep_checkpoints);
    let (c, skipped) = store.load_latest(&nets::checkpoint::network_fingerprint(&cfg)).unwrap();
    assert!(skipped.is_empty());
    let rng = crate::util::torch_seeded(1);
    let mut l = learner::train::Learner::new(&cfg, tch::Device::Cpu).unwrap();
    l.restore(&c).unwrap();
    assert_eq!(l.counters.updates, updates);
    assert!(ckpt.exists());
    drop(rng);
    // Secrets never reach a checkpoint (issue 29): its config has no password field at all, and
    // the run's config.toml is its owner's only.
    let ckpt_cfg = std::fs::read_to_string(ckpt.join(nets::checkpoint::CONFIG_FILE)).unwrap();
    assert!(ckpt_cfg.contains("[transport]") && !ckpt_cfg.lines().any(|l| l.trim_start().starts_with("password ")));
    {
        use std::os::unix::fs::PermissionsExt;
        let mode = std::fs::metadata(run.join("config.toml")).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode, 0o600, "the run's config.toml: mode {mode:o}");
    }

    // The checkpoint's greedy policy can be evaluated.
    let out = Command::new(crate::util::bin("actor"))
        .args(["evaluate", "--trials", "2", "--processes", "1", "--json", "--run-dir"])
        .arg(&run)
        .output()
        .unwrap();
    assert!(out.status.success(), "actor evaluate: {}", String::from_utf8_lossy(&out.stderr));
    let ev: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(ev["policies"]["rl"]["returns"].as_array().unwrap().len(), 2);
    assert_eq!(ev["updates"].as_u64().unwrap(), updates, "the newest checkpoint is evaluated");
    let total: f64 =
        ev["diagnostics"]["action_fractions"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).sum();
    assert!((total - 1.0).abs() < 1e-9, "{ev}");

    // Resume: counters continue from the checkpoint.
    let g = supervise(&["--resume".into(), run.display().to_string(), "--actors".into(), "2".into()]);
    wait_for("updates past the checkpoint", Duration::from_secs(240), || last_update(&run) > updates + 20);
    let status = stop(g);
    assert!(status.success(), "resumed supervise exited with {status}");
    let (_, m2) = manifest(&run);
    assert!(m2["updates"].as_u64().unwrap() > updates + 20);
    assert!(m2["state"]["episodes"].as_u64().unwrap() >= episodes);
    assert!(m2["state"]["policy_version"].as_u64().unwrap() > m["state"]["policy_version"].as_u64().unwrap());
    // The first learner row after the resume continues the update count (no restart from 0).
    let rows: Vec<u64> = std::fs::read_to_string(run.join("metrics/learner.csv"))
        .unwrap()
        .lines()
        .skip(1)
        .filter_map(|l| l.split(',').next()?.parse().ok())
        .collect();
    assert!(rows.windows(2).all(|w| w[1] > w[0]), "update column is increasing across the resume: {rows:?}");

    // Nothing is left in shared memory: no iceoryx2 service of this run exists any more.
    let prefix = dir_prefix(&run);
    let leftover = services_with_prefix(&prefix);
    assert!(leftover.is_empty(), "iceoryx2 services left: {leftover:?}");
}

#[test]
fn tiny_config_is_valid() {
    let sets: Vec<String> = TINY.iter().map(|s| s.to_string()).collect();
    Config::resolve(Preset::Cpu, None, &sets).unwrap();
}

#[test]
fn learner_overfits_a_fixed_tiny_replay() {
    let _rng = crate::util::torch_seeded(2);
    let mut sets: Vec<String> = TINY.iter().map(|s| s.to_string()).collect();
    sets.push("rainbow.lr=1e-3".into());
    sets.push("network.dropout=0".into());
    let cfg = Config::resolve(Preset::Cpu, None, &sets).unwrap();
    let mut l = learner::train::Learner::new(&cfg, tch::Device::Cpu).unwrap();
    // A fixed batch of 8 random transitions: clouds of 10..64 real points, fixed actions/returns.
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    let (b, n) = (8usize, cfg.cloud.max_points);
    let mut batch = transport::wire::Batch { max_points: n, ..Default::default() };
    for i in 0..b {
        let k = rng.random_range(10..=n as u32);
        let cloud = |rng: &mut rand_chacha::ChaCha8Rng| {
            let mut v = vec![0f32; n * 3];
            for x in v.iter_mut().take(k as usize * 3) {
                *x = rng.random_range(-5.0..5.0);
            }
            v
        };
        batch.obs.extend(cloud(&mut rng));
        batch.next_obs.extend(cloud(&mut rng));
        batch.obs_num_points.push(k);
        batch.next_num_points.push(k);
        batch.keys.push(transport::wire::ItemKey { generation: i as u64, slot: i as u32, _pad: 0 });
        batch.is_weights.push(1.0);
        batch.probabilities.push(1.0 / b as f32);
        batch.actions.push((i % 6) as u32);
        batch.returns.push(6.0 * i as f32); // exact atoms (Δz = 6): one-hot targets, zero entropy floor
        batch.discounts.push(0.0);
        batch.dones.push(true);
        batch.policy_versions.push(0);
        batch.actor_ids.push(0);
    }
    let losses: Vec<f64> = (0..300).map(|_| l.update(&batch).unwrap().loss()).collect();
    let first: f64 = losses[..20].iter().sum::<f64>() / 20.0;
    let last: f64 = losses[280..].iter().sum::<f64>() / 20.0;
    assert!(last < first * 0.3, "loss {first:.4} -> {last:.4}");
    // It falls steadily: each 50-update window's mean is below the previous one's.
    let means: Vec<f64> = losses.chunks(50).map(|c| c.iter().sum::<f64>() / c.len() as f64).collect();
    assert!(means.windows(2).all(|w| w[1] < w[0]), "window means {means:?}");
    assert_eq!(l.counters.updates, 300);
}

#[test]
fn probe_sees_blocked_moves_in_the_agent_frame_and_trains() {
    // The observation must show what blocks a move where the agent frame says it is: a point
    // less than 1.5 cells ahead in the move's direction fires for nearly every blocked move
    // and for few free ones (a wrong frame convention or a mirrored axis breaks this).
    let _rng = crate::util::torch_seeded(3);
    let sets: Vec<String> = TINY.iter().map(|s| s.to_string()).collect();
    let cfg = Config::resolve(Preset::Cpu, None, &sets).unwrap();
    let r = probe::probe(&cfg, 400, 20, 10, 3, 10.0, |_| {}).unwrap();
    assert!(r.blocked_fraction > 0.05 && r.blocked_fraction < 0.6, "{r:?}");
    assert!(r.rule_fires_blocked > 0.8, "{r:?}");
    assert!(r.rule_fires_free < 0.5 * r.rule_fires_blocked, "{r:?}");
    assert_eq!(r.points.len(), 2);
    assert!(r.points.iter().all(|p| p.loss.is_finite() && p.q_blocked.is_finite() && p.q_legal.is_finite()), "{r:?}");
    assert!(r.chance_agreement > 0.0 && r.chance_agreement <= 1.0);
}

/// Writes an actor's progress file as `actor run` does (the learner reads the episode totals).
fn write_actor_state(run: &Path, id: u32, episodes: u64) {
    let dir = run.join("actors");
    std::fs::create_dir_all(&dir).unwrap();
    let state = serde_json::json!({ "episodes": episodes, "env_steps": episodes * 20, "transitions": episodes * 20, "starts": 1 });
    std::fs::write(dir.join(format!("actor-{id}.json")), state.to_string()).unwrap();
}

#[test]
fn learning_waits_for_learning_starts_episodes() {
    use std::sync::Arc;
    use std::sync::atomic::{AtomicBool, Ordering};
    use transport::InProc;
    use transport::client::{ActorClient, LearnerClient};
    use transport::wire::NStepTransition;
    let mut sets: Vec<String> = TINY.iter().map(|s| s.to_string()).collect();
    sets.push("rainbow.learning_starts_episodes=7".into());
    sets.push("replay.min_size=16".into());
    let cfg = Config::resolve(Preset::Cpu, None, &sets).unwrap();
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("run");
    let dir = common::run::RunDir::create(&run, &cfg).unwrap();
    let t = InProc::new(&cfg.replay);
    let server = replay::Server::spawn(&cfg, t.clone(), None).unwrap();
    // Far more than replay.min_size transitions, but only 3 + 3 of the 7 episodes.
    let mut actor = ActorClient::new(&t, &cfg, 0).unwrap();
    let n = cfg.cloud.max_points;
    let clouds: Vec<common::cloud::PaddedCloud> = (0..41)
        .map(|i| {
            common::cloud::PaddedCloud::from_points(&[[i as f32 * 0.1, 1.0, 0.5], [0.5, -1.0, i as f32 * 0.05]], n)
        })
        .collect();
    for i in 0..40 {
        let tr = NStepTransition {
            obs: &clouds[i],
            next_obs: &clouds[i + 1],
            action: (i % 6) as u32,
            n_step_return: 1.0,
            discount: 0.81,
            done: false,
            policy_version: 0,
            priority: None,
            keys: None,
        };
        actor.send(&tr).unwrap();
    }
    write_actor_state(&run, 0, 3);
    write_actor_state(&run, 1, 3);
    tch::manual_seed(0);
    let mut learner = learner::train::Learner::new(&cfg, tch::Device::Cpu).unwrap();
    let mut client = LearnerClient::new(&t, &cfg).unwrap();
    let limits = learner::train::RunLimits { max_updates: Some(3) };
    // 6 < 7 episodes: no update however long it runs (and the actor is never blocked).
    let stop = Arc::new(AtomicBool::new(false));
    let stopper = {
        let stop = stop.clone();
        std::thread::spawn(move || {
            std::thread::sleep(Duration::from_millis(1500));
            stop.store(true, Ordering::Relaxed);
        })
    };
    learner::train::run(&mut learner, &mut client, &dir, &stop, &limits).unwrap();
    stopper.join().unwrap();
    assert_eq!(learner.counters.updates, 0, "learned before rainbow.learning_starts_episodes");
    assert_eq!(learner.counters.episodes, 6);
    // The seventh episode finishes (the actors go on inserting): learning starts and runs to the
    // update limit.
    for i in 0..40 {
        let tr = NStepTransition {
            obs: &clouds[i + 1],
            next_obs: &clouds[i],
            action: (i % 6) as u32,
            n_step_return: 0.5,
            discount: 0.81,
            done: false,
            policy_version: 0,
            priority: None,
            keys: None,
        };
        actor.send(&tr).unwrap();
    }
    write_actor_state(&run, 1, 4);
    let stop = Arc::new(AtomicBool::new(false));
    let deadline = {
        let stop = stop.clone();
        std::thread::spawn(move || {
            std::thread::sleep(Duration::from_secs(60));
            stop.store(true, Ordering::Relaxed);
        })
    };
    learner::train::run(&mut learner, &mut client, &dir, &stop, &limits).unwrap();
    assert_eq!(learner.counters.updates, 3);
    assert_eq!(learner.counters.episodes, 7);
    drop(deadline); // detached; it only sets a flag nobody reads any more
    server.stop().unwrap();
}

#[test]
fn final_checkpoint_restores_the_weights_last_published() {
    use std::sync::Arc;
    use std::sync::atomic::{AtomicBool, Ordering};
    use transport::InProc;
    use transport::client::{ActorClient, LearnerClient};
    let mut sets: Vec<String> = TINY.iter().map(|s| s.to_string()).collect();
    sets.push("rainbow.learning_starts_episodes=0".into());
    sets.push("replay.min_size=16".into());
    let cfg = Config::resolve(Preset::Cpu, None, &sets).unwrap();
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("run");
    let dir = common::run::RunDir::create(&run, &cfg).unwrap();
    let t = InProc::new(&cfg.replay);
    let server = replay::Server::spawn(&cfg, t.clone(), None).unwrap();
    let mut actor = ActorClient::new(&t, &cfg, 0).unwrap();
    send_synthetic(&mut actor, cfg.cloud.max_points, 80, |i| i as f32 * 0.05);
    write_actor_state(&run, 0, 1);
    let _rng = crate::util::torch_seeded(4);
    let mut learner = learner::train::Learner::new(&cfg, tch::Device::Cpu).unwrap();
    let untrained = nets::export_blob(learner.online_vars()).unwrap();
    let mut client = LearnerClient::new(&t, &cfg).unwrap();
    // Two publishing intervals: the last update publishes, then the run stops and checkpoints.
    let updates = 2 * cfg.learner.publish_every;
    let limits = learner::train::RunLimits { max_updates: Some(updates) };
    let stop = Arc::new(AtomicBool::new(false));
    let deadline = {
        let stop = stop.clone();
        std::thread::spawn(move || {
            std::thread::sleep(Duration::from_secs(60));
            stop.store(true, Ordering::Relaxed);
        })
    };
    learner::train::run(&mut learner, &mut client, &dir, &stop, &limits).unwrap();
    assert_eq!(learner.counters.updates, updates, "the run stopped before its update limit");
    drop(deadline); // detached; it only sets a flag nobody reads any more
    // What an actor sees: the newest weights the learner published.
    let published = actor.newest_weights().unwrap().expect("weights were published");
    assert_eq!(published.learner_step, updates);
    server.stop().unwrap();
    // The final checkpoint, restored into a fresh learner, holds exactly those weights.
    let store = nets::checkpoint::CheckpointStore::new(&run, cfg.learner.keep_checkpoints);
    let (c, skipped) = store.load_latest(&nets::checkpoint::network_fingerprint(&cfg)).unwrap();
    assert!(skipped.is_empty(), "{skipped:?}");
    assert_eq!(c.updates, updates);
    let mut fresh = learner::train::Learner::new(&cfg, tch::Device::Cpu).unwrap();
    assert_ne!(nets::export_blob(fresh.online_vars()).unwrap(), published.blob, "the updates changed nothing");
    assert_ne!(untrained, published.blob, "the updates changed nothing");
    fresh.restore(&c).unwrap();
    assert_eq!(fresh.counters.updates, updates);
    assert!(
        nets::export_blob(fresh.online_vars()).unwrap() == published.blob,
        "the restored online network differs from the weights the learner last published (version {})",
        published.version
    );
}

/// Issue 30: a full disk mid-run killed training: a failed `learner.csv` row ended the learner
/// with an error, before its final checkpoint. Metrics may be lost; training and the final
/// checkpoint may not. `fill` makes the metrics' disk full once the learner has opened its
/// metrics (and before it has data to train on, so every row it writes fails).
fn full_disk_under_the_metrics(fill: impl FnOnce(&Path) + Send + 'static, mount: Option<&str>) {
    use std::sync::Arc;
    use std::sync::atomic::{AtomicBool, Ordering};
    use transport::InProc;
    use transport::client::{ActorClient, LearnerClient};
    let mut sets: Vec<String> = TINY.iter().map(|s| s.to_string()).collect();
    sets.extend(["rainbow.learning_starts_episodes=0", "replay.min_size=16", "learner.log_every=2"].map(String::from));
    let cfg = Config::resolve(Preset::Cpu, None, &sets).unwrap();
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("run");
    let dir = common::run::RunDir::create(&run, &cfg).unwrap();
    /// Unmounts what it mounted, whatever happens.
    struct Mounted(PathBuf);
    impl Drop for Mounted {
        fn drop(&mut self) {
            let _ = Command::new("umount").arg("-l").arg(&self.0).status();
        }
    }
    let _mounted = mount.map(|size| {
        let m = run.join("metrics");
        let ok = Command::new("mount").args(["-t", "tmpfs", "-o", &format!("size={size}"), "tmpfs"]).arg(&m).status();
        assert!(ok.is_ok_and(|s| s.success()), "cannot mount a tmpfs on {} (needs root)", m.display());
        Mounted(m)
    });
    let t = InProc::new(&cfg.replay);
    let server = replay::Server::spawn(&cfg, t.clone(), None).unwrap();
    write_actor_state(&run, 0, 1);
    let _rng = crate::util::torch_seeded(5);
    let mut learner = learner::train::Learner::new(&cfg, tch::Device::Cpu).unwrap();
    let mut client = LearnerClient::new(&t, &cfg).unwrap();
    let updates = 2 * cfg.learner.publish_every;
    let limits = learner::train::RunLimits { max_updates: Some(updates) };
    let stop = Arc::new(AtomicBool::new(false));
    // The replay holds nothing until the disk is full: the learner waits for min_size after it
    // opened its metrics and marked itself ready.
    let feeder = {
        let (t, cfg, run, stop) = (t.clone(), cfg.clone(), run.clone(), stop.clone());
        std::thread::spawn(move || {
            let deadline = Instant::now() + Duration::from_secs(120);
            while !run.join("ready/learner").exists() {
                assert!(Instant::now() < deadline, "the learner never became ready");
                std::thread::sleep(Duration::from_millis(5));
            }
            fill(&run.join("metrics"));
            let mut actor = ActorClient::new(&t, &cfg, 0).unwrap();
            send_synthetic(&mut actor, cfg.cloud.max_points, 40, |_| 0.2);
            // The learner's deadline: it stops by its update limit long before.
            while !stop.load(Ordering::Relaxed) && Instant::now() < deadline {
                std::thread::sleep(Duration::from_millis(20));
            }
            stop.store(true, Ordering::Relaxed);
        })
    };
    let r = learner::train::run(&mut learner, &mut client, &dir, &stop, &limits);
    stop.store(true, Ordering::Relaxed);
    feeder.join().unwrap();
    server.stop().unwrap();
    r.expect("training goes on without its metrics");
    assert_eq!(learner.counters.updates, updates, "the run stopped before its update limit");
    assert!(learner.metric_write_failures >= 1, "no metric write failed: the disk was not full");
    // The final checkpoint (on another disk) was written.
    let store = nets::checkpoint::CheckpointStore::new(&run, cfg.learner.keep_checkpoints);
    let (c, _) = store.load_latest(&nets::checkpoint::network_fingerprint(&cfg)).unwrap();
    assert_eq!(c.updates, updates);
}

/// The full disk of [`full_disk_under_the_metrics`] as `/dev/full` (every write fails with
/// ENOSPC), which `metrics/learner.csv` is pointed at: runs anywhere, without root.
#[test]
fn a_full_disk_under_the_metrics_loses_metrics_not_training() {
    assert!(Path::new("/dev/full").exists(), "this test needs /dev/full");
    full_disk_under_the_metrics(
        |metrics| {
            let csv = metrics.join("learner.csv");
            std::fs::remove_file(&csv).unwrap();
            std::os::unix::fs::symlink("/dev/full", &csv).unwrap();
        },
        None,
    );
}

/// The same on a real full file system: a 256 KiB tmpfs mounted on the run's `metrics/`, filled
/// up once the learner has opened its files (writes through descriptors it holds fail too).
#[test]
#[ignore = "needs root: mounts a small tmpfs on the run's metrics directory (run with --ignored as root)"]
fn a_full_tmpfs_under_the_metrics_loses_metrics_not_training() {
    full_disk_under_the_metrics(
        |metrics| {
            use std::io::Write;
            let mut f = std::fs::File::create(metrics.join("filler")).unwrap();
            let block = vec![0u8; 4096];
            while f.write_all(&block).is_ok() {}
            // The last page of learner.csv has room left on a full tmpfs: fill it too (with
            // lines no reader of this test looks at), so that the learner's next row needs a page.
            let mut csv = std::fs::OpenOptions::new().append(true).open(metrics.join("learner.csv")).unwrap();
            while csv.write_all(b"# filler: the disk is full\n").is_ok() {}
        },
        Some("256k"),
    );
}

/// Sends `count` synthetic transitions of two-point clouds (`n` slots) from `actor`; `z(i)` is the
/// second point's height in cloud `i`.
fn send_synthetic<T: transport::Transport>(
    actor: &mut transport::client::ActorClient<T>,
    n: usize,
    count: usize,
    z: impl Fn(usize) -> f32,
) {
    let clouds: Vec<common::cloud::PaddedCloud> = (0..=count)
        .map(|i| common::cloud::PaddedCloud::from_points(&[[i as f32 * 0.1, 1.0, 0.5], [0.5, -1.0, z(i)]], n))
        .collect();
    for i in 0..count {
        let tr = transport::wire::NStepTransition {
            obs: &clouds[i],
            next_obs: &clouds[i + 1],
            action: (i % 6) as u32,
            n_step_return: (i % 3) as f32,
            discount: 0.81,
            done: i % 7 == 0,
            policy_version: 0,
            priority: None,
            keys: None,
        };
        actor.send(&tr).unwrap();
    }
}

#[test]
fn train_an_actor_refuses_weights_of_another_network_or_a_bad_blob_and_keeps_acting_on_its_own() {
    use std::sync::atomic::AtomicBool;
    use transport::InProc;
    use transport::client::LearnerClient;
    use transport::wire::Weights;
    let sets: Vec<String> = TINY.iter().map(|s| s.to_string()).collect();
    let cfg = Config::resolve(Preset::Cpu, None, &sets).unwrap();
    let t = InProc::new(&cfg.replay);
    let _server = replay::Server::spawn(&cfg, t.clone(), None).unwrap();
    let (mut actor, blob) = {
        let _g = crate::util::torch_seeded(3);
        let actor = actor::rollout::RolloutActor::new(&cfg, 0, &t, actor::episodes::ActorState::default()).unwrap();
        let vs = tch::nn::VarStore::new(tch::Device::Cpu);
        let _net = nets::Network::new(&(vs.root() / "net"), &cfg.network, 1).unwrap();
        (actor, nets::export_blob(&vs).unwrap())
    };
    let mut learner = LearnerClient::new(&t, &cfg).unwrap();
    let ours = cfg.network_fingerprint();
    let stop = AtomicBool::new(false);
    let mut publish_and_play = |version: u64, network: u64, blob: &[u8]| {
        let w = Weights { version, learner_step: version, epsilon: 0.0, network, blob: blob.to_vec() };
        learner.publish_weights(&w).unwrap();
        actor.episode(&stop).unwrap().expect("an episode");
        (actor.policy_version(), actor.state().weights_refused)
    };
    assert_eq!(publish_and_play(1, ours, &blob), (1, 0));
    // Weights of a learner whose network is configured otherwise: refused, version 1 stays.
    assert_eq!(publish_and_play(2, ours ^ 1, &blob), (1, 1));
    // The right fingerprint but a blob that does not import: refused too, and the actor goes on.
    assert_eq!(publish_and_play(3, ours, &blob[..blob.len() - 8]), (1, 2));
    assert_eq!(publish_and_play(4, ours, &blob), (4, 2), "good weights after bad ones are taken");
}
