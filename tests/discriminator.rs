//! Integration tests: the discriminator pipeline with the real binaries — `actor collect` is
//! deterministic for a seed whatever `--processes` is and resumes an interrupted collection
//! without duplicates; shards round-trip and a corrupt one is refused by name; the metrics and
//! the loss ignore padding; `supervised train-discriminator` trains a discriminator that the learned
//! reward (`reward.labels = "discriminator"`) and `actor inspect-discriminator` use, and a
//! missing or mismatched one is refused at start naming the file and the field.

use std::io::Read;
use std::path::Path;
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

use common::config::{Config, Preset};
use nets::discriminator::shards::{self, Collection};
use supervised::discriminator::metrics::Confusion;

use crate::util::bin;

/// The tiny problem of the process tests, as `--set` arguments.
fn tiny_sets() -> Vec<String> {
    crate::util::TINY.iter().flat_map(|s| ["--set".to_string(), s.to_string()]).collect()
}

/// Runs `cmd` to completion within `limit` (killed and failed past it).
fn run_within(cmd: &mut Command, limit: Duration) -> Output {
    let mut child = cmd.stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().expect("spawn");
    let (mut so, mut se) = (child.stdout.take().unwrap(), child.stderr.take().unwrap());
    let out_t = std::thread::spawn(move || {
        let mut v = Vec::new();
        let _ = so.read_to_end(&mut v);
        v
    });
    let err_t = std::thread::spawn(move || {
        let mut v = Vec::new();
        let _ = se.read_to_end(&mut v);
        v
    });
    let deadline = Instant::now() + limit;
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            let _ = child.wait();
            panic!("{cmd:?} ran past {limit:?}");
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    Output { status, stdout: out_t.join().unwrap(), stderr: err_t.join().unwrap() }
}

fn ok(cmd: &mut Command) -> String {
    let out = run_within(cmd, Duration::from_secs(300));
    assert!(out.status.success(), "{cmd:?} failed:\n{}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8(out.stdout).unwrap()
}

fn collect(out: &Path, seed: u64, processes: usize, extra: &[&str]) -> Command {
    let mut c = Command::new(bin("actor"));
    c.args(["collect", "--episodes", "6", "--steps", "8", "--episodes-per-shard", "2", "--json"])
        .args(["--seed", &seed.to_string(), "--processes", &processes.to_string(), "--out"])
        .arg(out)
        .args(tiny_sets())
        .args(extra);
    c
}

/// Every file of `dir` (name → bytes), sorted by name.
fn files(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut v: Vec<(String, Vec<u8>)> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap())
        .map(|e| (e.file_name().to_string_lossy().into_owned(), std::fs::read(e.path()).unwrap()))
        .collect();
    v.sort();
    v
}

#[test]
fn collection_is_deterministic_for_a_seed_and_resumes_without_duplicates() {
    let t = tempfile::tempdir().unwrap();
    let (a, b, c) = (t.path().join("a"), t.path().join("b"), t.path().join("c"));
    let summary: serde_json::Value = serde_json::from_str(&ok(&mut collect(&a, 5, 1, &[]))).unwrap();
    assert_eq!(summary["shards"], 3);
    // 6 episodes of 8 steps, the initial scan and one cloud per step.
    assert_eq!(summary["clouds"], 6 * 9);
    ok(&mut collect(&b, 5, 2, &[]));
    let fa = files(&a);
    assert_eq!(fa.len(), 4, "manifest and three shards: {:?}", fa.iter().map(|f| &f.0).collect::<Vec<_>>());
    assert_eq!(fa, files(&b), "the same seed gives the same bytes with 1 and 2 processes");
    // Another seed gives other clouds.
    let d = t.path().join("d");
    ok(&mut collect(&d, 6, 1, &[]));
    assert_ne!(files(&d)[1].1, fa[1].1);

    // Interrupted (aborted as a crash would) after one recorded shard, with a stray temporary file.
    let out = run_within(&mut collect(&c, 5, 2, &["--stop-after-shards", "1"]), Duration::from_secs(300));
    assert!(!out.status.success(), "the interrupted collection must not exit 0");
    let m = shards::read_manifest(&c).unwrap();
    assert_eq!(m.shards.len(), 1, "one shard recorded before the crash");
    std::fs::write(c.join(".tmp-1-shard-00002.safetensors"), b"half a shard").unwrap();
    // The same arguments resume it; other arguments are refused naming the field.
    let out = run_within(&mut collect(&c, 9, 1, &[]), Duration::from_secs(60));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("seed"), "{err}");
    ok(&mut collect(&c, 5, 1, &[]));
    assert_eq!(files(&c), fa, "the resumed collection equals the uninterrupted one, byte for byte");
    let m = shards::read_manifest(&c).unwrap();
    let idx: Vec<u32> = m.shards.iter().map(|s| s.index).collect();
    assert_eq!(idx, vec![0, 1, 2], "every shard once");
    let coll = Collection::open(&c, |_, _| {}).unwrap();
    let mut seen: Vec<(u32, u32)> = coll.clouds.episode.iter().copied().zip(coll.clouds.step.iter().copied()).collect();
    let n = seen.len();
    seen.sort();
    seen.dedup();
    assert_eq!(seen.len(), n, "no (episode, step) twice");
    assert_eq!(n, 6 * 9);
}

#[test]
fn shards_round_trip_and_a_corrupt_shard_is_refused_by_name() {
    let t = tempfile::tempdir().unwrap();
    let a = t.path().join("a");
    ok(&mut collect(&a, 7, 1, &[]));
    let coll = Collection::open(&a, |_, _| {}).unwrap();
    let m = &coll.manifest;
    let (clouds, points, targets) = m.totals();
    assert_eq!(
        (coll.clouds.count() as u64, coll.clouds.real_points(), coll.clouds.target_points()),
        (clouds, points, targets)
    );
    assert!(targets > 0 && targets < points, "both classes occur: {targets} of {points}");
    // A shard read back serializes to its file's bytes.
    let first = shards::read_shard(&a, m, &m.shards[0]).unwrap();
    assert_eq!(first.to_safetensors(), std::fs::read(a.join(&m.shards[0].file)).unwrap());
    // The clouds are the simulator's observations: episode 0's first cloud is its first scan.
    let cfg = Config::from_toml_str(&m.config, Path::new("config")).unwrap();
    let mut env = sim::env::Env::from_config(&cfg).unwrap();
    env.reset(common::seeds::episode_seed(7, 0));
    let (mut obs, mut labels) = (env.observation(), Vec::new());
    env.observe_labels(&mut obs, &mut labels);
    assert_eq!(&first.points[..cfg.cloud.max_points * 3], &obs.points[..]);
    assert_eq!(&first.labels[..cfg.cloud.max_points], &labels[..]);

    // One flipped byte in shard 1: refused by name, by the reader and by the trainer.
    let bad = t.path().join("bad");
    std::fs::create_dir_all(&bad).unwrap();
    for (name, bytes) in files(&a) {
        std::fs::write(bad.join(name), bytes).unwrap();
    }
    let f = bad.join(shards::shard_file(1));
    let mut bytes = std::fs::read(&f).unwrap();
    let k = bytes.len() - 5;
    bytes[k] ^= 0x40;
    std::fs::write(&f, &bytes).unwrap();
    let e = Collection::open(&bad, |_, _| {}).unwrap_err().to_string();
    assert!(e.contains("shard-00001.safetensors") && e.contains("CRC-32"), "{e}");
    let out = run_within(
        Command::new(bin("supervised"))
            .args(["train-discriminator", "--epochs", "1", "--data"])
            .arg(&bad)
            .arg("--val")
            .arg(&a)
            .arg("--out")
            .arg(t.path().join("run"))
            .args(tiny_sets()),
        Duration::from_secs(120),
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("shard-00001.safetensors"), "{err}");
    // A collection of another problem is refused naming the field.
    let out = run_within(
        Command::new(bin("supervised"))
            .args(["train-discriminator", "--epochs", "1", "--data"])
            .arg(&a)
            .arg("--val")
            .arg(&a)
            .arg("--out")
            .arg(t.path().join("run2"))
            .args(tiny_sets())
            .args(["--set", "sensor.width=20"]),
        Duration::from_secs(120),
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("sensor.width"), "{err}");
}

#[test]
fn metrics_and_loss_ignore_padding() {
    // Hand-computed: two clouds of n = 4 with 3 and 2 real points; past len the predictions are
    // wrong on purpose and must not count.
    let truth = [1u8, 0, 0, 0, 1, 1, 0, 0];
    let pred = [1u8, 1, 0, 1, 0, 1, 1, 1];
    let mut c = Confusion::default();
    c.add(&pred, &truth, &[3, 2], 4);
    assert_eq!(c.counts, [[1, 1], [1, 2]]);
    assert!((c.accuracy() - 0.6).abs() < 1e-12);
    assert!((c.iou(1) - 0.5).abs() < 1e-12 && (c.iou(0) - 1.0 / 3.0).abs() < 1e-12);
    assert!((c.wrong_per_cloud() - 1.0).abs() < 1e-12);
    // The loss's labels: −100 (ignored) on every padded point.
    let mut clouds = shards::Clouds::new(4);
    clouds.push(&[0.5; 12], &truth[..4], 3, 0, 0);
    clouds.push(&[0.25; 12], &truth[4..], 2, 0, 1);
    let (input, labels) = supervised::discriminator::train::batch(&clouds, &[0, 1], tch::Device::Cpu).unwrap();
    assert_eq!(labels, vec![1, 0, 0, -100, 1, 1, -100, -100]);
    assert_eq!(Vec::<f32>::try_from(input.mask.reshape([-1])).unwrap(), vec![1., 1., 1., 0., 1., 1., 0., 0.]);
}

fn train(data: &Path, val: &Path, out: &Path) -> Command {
    let mut c = Command::new(bin("supervised"));
    c.args(["train-discriminator", "--epochs", "2", "--batch-size", "8", "--threads", "1", "--seed", "1", "--json"])
        .arg("--data")
        .arg(data)
        .arg("--val")
        .arg(val)
        .arg("--out")
        .arg(out)
        .args(tiny_sets());
    c
}

#[test]
fn a_trained_discriminator_labels_the_reward_and_shows_its_errors() {
    let t = tempfile::tempdir().unwrap();
    let (data, val, run) = (t.path().join("train"), t.path().join("val"), t.path().join("disc"));
    ok(&mut collect(&data, 11, 2, &[]));
    ok(&mut collect(&val, 12, 2, &[]));
    let r: serde_json::Value = serde_json::from_str(&ok(&mut train(&data, &val, &run))).unwrap();
    for k in ["val_accuracy", "target_iou", "background_iou", "wrong_points_per_cloud", "seconds"] {
        assert!(r[k].as_f64().is_some_and(f64::is_finite), "{k} in {r}");
    }
    assert_eq!(r["epochs"], 2);
    assert!(run.join("metrics/epochs.csv").is_file() && run.join("best/checkpoints").is_dir());
    let csv = std::fs::read_to_string(run.join("metrics/epochs.csv")).unwrap();
    assert!(csv.lines().next().unwrap().contains("target_iou") && csv.lines().count() == 3, "{csv}");

    // The learned reward: the environment labels with the discriminator, eq. (1)'s guard holds,
    // and the oracle-label return is kept beside it.
    let sets: Vec<String> = crate::util::TINY
        .iter()
        .map(|s| s.to_string())
        .chain(["reward.labels=discriminator".to_string(), format!("reward.discriminator={}", run.display())])
        .collect();
    let cfg = Config::resolve(Preset::Cpu, None, &sets).unwrap();
    let mut env = actor::labeler::env_from_config(&cfg).unwrap();
    assert_eq!(env.labeler().name(), "discriminator");
    let mut policy = sim::policy::RandomPolicy::new(3);
    // Each point is labelled once, when it enters the cloud: old points keep their labels.
    let mut before: Vec<u8> = Vec::new();
    let res = sim::simulate::run_episode_with(&mut env, &mut policy, 0, 99, |e, tr| {
        assert!(tr.reward >= 0.0);
        let now = e.learned_labels();
        assert_eq!(now.len(), e.cloud().len());
        assert_eq!(&now[..before.len()], &before[..], "a label of an old point changed");
        before = now.to_vec();
    });
    assert_eq!(res.steps, cfg.env.episode_steps);
    let counts = env.counts();
    assert_eq!(counts.targets + counts.background, env.cloud().len());
    let oracle = env.oracle_counts();
    assert_eq!(oracle.targets, env.target_points());
    // The same episode under oracle labels earns exactly the oracle-label return.
    let mut o_cfg = cfg.clone();
    o_cfg.reward.labels = common::config::LabelSource::Oracle;
    let mut o_env = actor::labeler::env_from_config(&o_cfg).unwrap();
    let mut policy = sim::policy::RandomPolicy::new(3);
    let o_res = sim::simulate::run_episode_with(&mut o_env, &mut policy, 0, 99, |_, _| {});
    assert_eq!(o_res.episode_return, env.stats().oracle_return);
    assert_eq!(o_env.stats().oracle_return, o_res.episode_return);

    // Evaluation scores every policy by the true-label return, and the oracle maximises the
    // true one-step reward: under the learned reward it plays exactly as under oracle labels,
    // while its learned-label return (what it would be paid) is reported beside.
    use eval::evaluate::{Plan, PolicyKind, run_trials};
    let plan = Plan {
        trials: 3,
        seed: 41,
        policies: vec![PolicyKind::Greedy, PolicyKind::Random],
        lookahead: false,
        revisits: Default::default(),
        epsilon: 0.0,
    };
    let learned = run_trials(None, &cfg, &plan, &[0, 1, 2], |_| {}).unwrap();
    let truth = run_trials(None, &o_cfg, &plan, &[0, 1, 2], |_| {}).unwrap();
    for (l, o) in learned.iter().zip(&truth) {
        assert_eq!((l.policy, l.trial), (o.policy, o.trial));
        assert_eq!(l.episode_return, o.episode_return, "{:?} trial {}: scored by the truth", l.policy, l.trial);
        assert_eq!(l.cumulative, o.cumulative);
        assert_eq!(o.learned_return, o.episode_return, "oracle labels: no gap");
    }

    // A real process with the learned reward: `actor simulate`; then refusals at start.
    let sim = |extra: &[String]| {
        let mut c = Command::new(bin("actor"));
        c.args(["simulate", "--policy", "random", "--episodes", "1", "--json"]).args(tiny_sets()).args(extra);
        c
    };
    let with = |p: &Path| {
        vec![
            "--set".into(),
            "reward.labels=discriminator".into(),
            "--set".into(),
            format!("reward.discriminator={}", p.display()),
        ]
    };
    let s: serde_json::Value = serde_json::from_str(&ok(&mut sim(&with(&run)))).unwrap();
    assert_eq!(s["episodes"], 1);
    let missing = t.path().join("no-such-discriminator");
    let out = run_within(&mut sim(&with(&missing)), Duration::from_secs(60));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("no-such-discriminator") && err.contains("reward.discriminator"),
        "{err}"
    );
    let mut other = with(&run);
    other.extend(["--set".into(), "cloud.voxel=0.55".into()]);
    let out = run_within(&mut sim(&other), Duration::from_secs(60));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("cloud.voxel") && err.contains("ckpt-"), "{err}");

    // Inspection: PLY files with the errors coloured and the error distances.
    let ply = t.path().join("ply");
    let v: serde_json::Value = serde_json::from_str(&ok(Command::new(bin("actor"))
        .args(["inspect-discriminator", "--episodes", "2", "--json", "--checkpoint"])
        .arg(&run)
        .arg("--save-ply")
        .arg(&ply)))
    .unwrap();
    // The discriminator's own config sets the episodes: 20 steps (TINY), 21 clouds each.
    assert_eq!(v["clouds"], 2 * 21);
    let bins: u64 = v["wrong_by_distance"].as_array().unwrap().iter().map(|x| x.as_u64().unwrap()).sum();
    let acc = v["accuracy"].as_f64().unwrap();
    let points = v["points"].as_f64().unwrap();
    assert!(((1.0 - acc) * points - bins as f64).abs() < 0.5, "every wrong point is binned: {v}");
    let text = std::fs::read_to_string(ply.join("episode-0000-errors.ply")).unwrap();
    assert!(text.starts_with("ply\n") && text.contains("property uchar predicted"));
}
