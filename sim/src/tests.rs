//! The simulator's tests: scenes, the sensor and cloud, the environment's dynamics and reward,
//! the baselines (no libtorch: `cargo test -p pointseek-sim` runs them).

use common::cloud::PaddedCloud;

use crate::env::{Action, Env};
use crate::policy::{GreedyPolicy, Policy, RandomPolicy};
use crate::scenario::{Scenario, ScenarioError};
use common::cloud::{AgentFrame, LABEL_BACKGROUND, LABEL_TARGET, VoxelCloud, voxel_filter, voxel_key};
use common::config::{Config, OverflowPolicy, Preset};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// The cpu preset with ground-truth labels in the reward (these tests are about the simulator;
/// the preset's discriminator is tested in `discriminator.rs`).
fn cpu() -> Config {
    let mut c = Config::preset(Preset::Cpu);
    c.reward.labels = common::config::LabelSource::Oracle;
    c
}

fn three_rooms(cfg: &Config) -> Env {
    Env::new(Scenario::builtin("three-rooms").unwrap(), cfg).unwrap()
}

const BASE: &str = r#"
name = "t"
size = [8, 8]
[[walls]]
from = [0.0, 0.0]
to = [8.0, 1.0]
[[walls]]
from = [0.0, 7.0]
to = [8.0, 8.0]
[[walls]]
from = [0.0, 1.0]
to = [1.0, 7.0]
[[walls]]
from = [7.0, 1.0]
to = [8.0, 7.0]
"#;

fn parse(extra: &str) -> Result<Scenario, ScenarioError> {
    Scenario::parse(&format!("{BASE}{extra}"), "test.toml")
}

#[test]
fn builtin_scenarios_load_and_have_the_papers_dimensions() {
    let s = Scenario::builtin("three-rooms").unwrap();
    assert_eq!(s.size, [14, 14]);
    assert_eq!(s.free_cells().len(), 144, "12×12 free interior");
    assert_eq!(s.target_count(), 3);
    let o = Scenario::builtin("one-room").unwrap();
    assert_eq!(o.target_count(), 2);
    assert!(matches!(Scenario::load("no-such-scene"), Err(ScenarioError::UnknownBuiltin(_))));
}

#[test]
fn scenario_validation_errors_name_the_problem() {
    parse("").expect("the base scene is valid");
    // Overlapping fixed targets.
    let e = parse("[[targets]]\nshape = \"pyramid\"\nwidth = 2.0\nheight = 2.0\nat = [[2, 2], [3, 3]]\n").unwrap_err();
    assert!(matches!(e, ScenarioError::TargetsOverlap { .. }), "{e}");
    assert!(e.to_string().contains("targets[0].at[0]") && e.to_string().contains("targets[0].at[1]"), "{e}");
    // A target on a wall.
    let e = parse("[[targets]]\nshape = \"pyramid\"\nwidth = 2.0\nheight = 2.0\nat = [[0, 3]]\n").unwrap_err();
    assert!(matches!(e, ScenarioError::TargetOutside { ref field, .. } if field == "targets[0].at[0]"), "{e}");
    // A target leaving the scene.
    let e = parse("[[targets]]\nshape = \"cylinder\"\nwidth = 0.8\nheight = 1.5\nat = [[8, 3]]\n").unwrap_err();
    assert!(matches!(e, ScenarioError::TargetOutside { .. }), "{e}");
    // A random range that leaves the scene.
    let e = parse("[[targets]]\nshape = \"pyramid\"\nwidth = 2.0\nheight = 2.0\ncount = 1\ncells = [[2, 7], [2, 4]]\n")
        .unwrap_err();
    assert!(e.to_string().contains("targets[0].cells"), "{e}");
    // A wall without a doorway: unreachable room.
    let e = parse("[[walls]]\nfrom = [3.95, 1.0]\nto = [4.05, 7.0]\n").unwrap_err();
    assert!(matches!(e, ScenarioError::Unreachable { regions: 2, with_targets: false, .. }), "{e}");
    // With a doorway it is fine.
    parse("[[walls]]\nfrom = [3.95, 1.0]\nto = [4.05, 5.0]\n").unwrap();
    // ... unless a fixed target blocks the doorway.
    let e = parse("[[walls]]\nfrom = [3.95, 1.0]\nto = [4.05, 5.0]\n[[targets]]\nshape = \"cylinder\"\nwidth = 0.8\nheight = 1.5\nat = [[4, 5], [4, 6]]\n").unwrap_err();
    assert!(matches!(e, ScenarioError::Unreachable { with_targets: true, .. }), "{e}");
    // Unknown field and wrong type name the field and the file.
    let e = parse("[[walls]]\nfrom = [1.0, 1.0]\nto = [2.0, 2.0]\nheigth = 3.0\n").unwrap_err();
    assert!(e.to_string().contains("test.toml") && e.to_string().contains("heigth"), "{e}");
    let e = Scenario::parse("name = \"x\"\nsize = \"big\"\n", "bad.toml").unwrap_err();
    assert!(e.to_string().contains("bad.toml") && e.to_string().contains("size"), "{e}");
    // Degenerate wall.
    let e = parse("[[walls]]\nfrom = [3.0, 3.0]\nto = [2.0, 4.0]\n").unwrap_err();
    assert!(e.to_string().contains("walls[4].to"), "{e}");
    // Missing file names the file.
    let e = Scenario::from_file(std::path::Path::new("does/not/exist.toml")).unwrap_err();
    assert!(e.to_string().contains("does/not/exist.toml"), "{e}");
}

/// Issue 30: coordinates near `u32::MAX` overflowed `cell + footprint` (a panic in debug builds);
/// each is now an error naming the file and the field.
#[test]
fn scenario_with_huge_coordinates_is_an_error_naming_the_file_and_field() {
    let dir = tempfile::tempdir().unwrap();
    let max = u32::MAX;
    let cases = [
        (
            format!("[[targets]]\nshape = \"pyramid\"\nwidth = 2.0\nheight = 2.0\nat = [[{max}, 3]]\n"),
            "targets[0].at[0]",
        ),
        (
            format!("[[targets]]\nshape = \"pyramid\"\nwidth = 2.0\nheight = 2.0\nat = [[3, {max}]]\n"),
            "targets[0].at[0]",
        ),
        (
            format!(
                "[[targets]]\nshape = \"cylinder\"\nwidth = 0.8\nheight = 1.5\ncount = 1\ncells = [[2, {max}], [2, 4]]\n"
            ),
            "targets[0].cells",
        ),
        (
            format!(
                "[[targets]]\nshape = \"cylinder\"\nwidth = 0.8\nheight = 1.5\ncount = 1\ncells = [[2, 4], [{max}, {max}]]\n"
            ),
            "targets[0].cells",
        ),
        (
            "[[targets]]\nshape = \"cylinder\"\nwidth = 0.8\nheight = 1e30\nat = [[3, 3]]\n".to_string(),
            "targets[0].height",
        ),
        ("[[walls]]\nfrom = [2.0, 2.0]\nto = [3.0, 3.0]\nheight = 3e38\n".to_string(), "walls[4].height"),
        ("[[walls]]\nfrom = [2.0, 2.0]\nto = [3e38, 3.0]\n".to_string(), "walls[4]"),
        (
            "[[targets]]\nshape = \"cylinder\"\nwidth = 0.8\nheight = 1.5\nat = [[3, 99999999999]]\n".to_string(),
            "targets[0].at",
        ),
    ];
    for (i, (extra, field)) in cases.iter().enumerate() {
        let path = dir.path().join(format!("huge-{i}.toml"));
        std::fs::write(&path, format!("{BASE}{extra}")).unwrap();
        let r = std::panic::catch_unwind(|| Scenario::from_file(&path));
        let e = r.unwrap_or_else(|_| panic!("case {i} ({field}) panicked")).expect_err(field).to_string();
        assert!(e.contains(&path.display().to_string()) && e.contains(field), "case {i}: {e}");
    }
}

fn random_cloud(rng: &mut ChaCha8Rng, n: usize) -> (Vec<[f32; 3]>, Vec<u8>) {
    let pts = (0..n)
        .map(|_| [rng.random_range(-3.0..3.0f32), rng.random_range(-3.0..3.0f32), rng.random_range(0.0..2.0f32)])
        .collect();
    let labels = (0..n).map(|_| rng.random_range(0..2u8)).collect();
    (pts, labels)
}

fn as_set(p: &[[f32; 3]], l: &[u8]) -> Vec<(u8, [u32; 3])> {
    let mut v: Vec<_> = p.iter().zip(l).map(|(p, &l)| (l, [p[0].to_bits(), p[1].to_bits(), p[2].to_bits()])).collect();
    v.sort();
    v
}

#[test]
fn voxel_filter_one_point_per_voxel_idempotent_order_independent() {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let leaf = 0.5;
    let (pts, labels) = random_cloud(&mut rng, 5000);
    let (fp, fl) = voxel_filter(&pts, &labels, leaf);
    assert!(fp.len() < pts.len() && !fp.is_empty());
    let mut keys: Vec<u64> = fp.iter().map(|p| voxel_key(*p, leaf)).collect();
    let n = keys.len();
    keys.sort_unstable();
    keys.dedup();
    assert_eq!(keys.len(), n, "two points in one voxel");
    // Every input voxel is represented.
    let mut in_keys: Vec<u64> = pts.iter().map(|p| voxel_key(*p, leaf)).collect();
    in_keys.sort_unstable();
    in_keys.dedup();
    assert_eq!(in_keys, keys);
    // Idempotent.
    let (gp, gl) = voxel_filter(&fp, &fl, leaf);
    assert_eq!(as_set(&gp, &gl), as_set(&fp, &fl));
    // Order-independent (ties are broken by coordinates, so exactly).
    let mut idx: Vec<usize> = (0..pts.len()).collect();
    idx.shuffle(&mut rng);
    let sp: Vec<_> = idx.iter().map(|&i| pts[i]).collect();
    let sl: Vec<_> = idx.iter().map(|&i| labels[i]).collect();
    let (hp, hl) = voxel_filter(&sp, &sl, leaf);
    assert_eq!(as_set(&hp, &hl), as_set(&fp, &fl));
    // Incremental = batch: inserting in two halves gives the same cloud.
    let mut c = VoxelCloud::new(leaf);
    c.extend(&pts[..2500], &labels[..2500]);
    c.extend(&pts[2500..], &labels[2500..]);
    assert_eq!(as_set(c.points(), c.labels()), as_set(&fp, &fl));
    assert_eq!(c.count(LABEL_TARGET) + c.count(LABEL_BACKGROUND), c.len());
    // One grid for every label: the same voxel holds one point, whatever the labels.
    let (p2, _) = voxel_filter(&[[0.1, 0.1, 0.1], [0.12, 0.1, 0.1], [0.1, 0.1, 0.1]], &[0, 0, 1], leaf);
    assert_eq!(p2.len(), 1);
}

#[test]
fn agent_frame_round_trip_and_agent_at_origin_facing_x() {
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    for k in 0..4 {
        let f = AgentFrame::from_quarter_turns([3.5, 4.5, 1.0], k);
        for _ in 0..100 {
            let p = [rng.random_range(0.0..14.0f32), rng.random_range(0.0..14.0f32), rng.random_range(0.0..2.0f32)];
            let q = f.to_world(f.to_agent(p));
            for a in 0..3 {
                assert!((q[a] - p[a]).abs() < 1e-5, "round trip {p:?} -> {q:?}");
            }
        }
        assert_eq!(f.to_agent(f.origin), [0.0, 0.0, 0.0]);
        // One cell along the yaw is +x in the agent frame.
        let (dx, dy) = [(1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0)][k as usize];
        assert_eq!(f.to_agent([3.5 + dx, 4.5 + dy, 1.0]), [1.0, 0.0, 0.0]);
    }
    let f = AgentFrame::from_yaw([1.0, 2.0, 0.5], 0.7);
    let p = [4.0, -1.0, 2.0];
    let q = f.to_world(f.to_agent(p));
    assert!((q[0] - p[0]).abs() < 1e-5 && (q[1] - p[1]).abs() < 1e-5 && (q[2] - p[2]).abs() < 1e-6);

    // In the environment: the observation is the cloud in the frame of the current pose, and the
    // sensor looks along +x (every point of the first scan is in front of the agent).
    let cfg = cpu();
    let mut env = three_rooms(&cfg);
    for seed in 0..5 {
        env.reset(seed);
        let obs = env.observation();
        assert!(obs.num_points > 0);
        for i in 0..obs.num_points {
            assert!(obs.points[i * 3] > 0.0, "first-scan point behind the agent");
        }
        // The same points as the cloud (under the cap here), in the agent frame, nearest first.
        let frame = env.frame();
        let world = env.cloud().points();
        assert_eq!(obs.num_points, world.len());
        let key = |q: &[f32]| (q[0].to_bits(), q[1].to_bits(), q[2].to_bits());
        let mut expect: Vec<_> = world.iter().map(|&p| frame.to_agent(p)).map(|q| key(&q)).collect();
        let mut got: Vec<_> = obs.points[..obs.num_points * 3].chunks(3).map(key).collect();
        expect.sort_unstable();
        got.sort_unstable();
        assert_eq!(got, expect);
        let d: Vec<f32> =
            obs.points[..obs.num_points * 3].chunks(3).map(|q| q[0] * q[0] + q[1] * q[1] + q[2] * q[2]).collect();
        assert!(d.windows(2).all(|w| w[0] <= w[1]), "observation not nearest-first");
    }
}

#[test]
fn collisions_never_move_the_agent() {
    let cfg = cpu();
    let mut env = three_rooms(&cfg);
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let mut collisions = 0;
    for ep in 0..5 {
        env.reset(ep);
        while !env.is_over() {
            let a = Action::ALL[rng.random_range(0..6)];
            let (pose, n, ret) = (env.pose(), env.cloud().len(), env.stats().episode_return);
            let legal = env.is_legal(a);
            assert_eq!(env.collision_step(a).is_some(), !legal);
            let t = env.step(a);
            if !legal {
                collisions += 1;
                assert!(t.collided && t.done && !t.episode_over, "collision-free exploration continues");
                assert_eq!(t.reward, cfg.env.collision_reward);
                assert_eq!(env.pose(), pose);
                assert_eq!(env.cloud().len(), n);
                assert_eq!(env.stats().episode_return, ret);
            } else {
                assert!(!t.collided);
                assert!(env.scene().standable(env.pose().cell[0] as i64, env.pose().cell[1] as i64));
            }
        }
        assert_eq!(env.stats().steps, cfg.env.episode_steps);
    }
    assert!(collisions > 0 && env.stats().collisions > 0);
    // Without collision-free exploration, a collision ends the episode.
    let mut cfg2 = cpu();
    cfg2.env.collision_free = false;
    let mut env = three_rooms(&cfg2);
    let mut ended = false;
    for _ in 0..1000 {
        let illegal = Action::ALL.into_iter().find(|&a| !env.is_legal(a));
        if let Some(a) = illegal {
            let t = env.step(a);
            assert!(t.episode_over && env.is_over());
            ended = true;
            break;
        }
        env.step(Action::Forward); // legal here: no action was illegal
    }
    assert!(ended, "walking forward must eventually face a wall");
}

fn rollout(env: &mut Env, seed: u64) -> (Vec<f32>, Vec<(PaddedCloud, Vec<u8>)>) {
    env.reset(seed);
    let mut p = RandomPolicy::new(seed);
    let mut rewards = Vec::new();
    let labelled = |env: &Env| {
        let (mut o, mut l) = (env.observation(), Vec::new());
        env.observe_labels(&mut o, &mut l);
        (o, l)
    };
    let mut obs = vec![labelled(env)];
    while !env.is_over() {
        rewards.push(p.step(env).reward);
        obs.push(labelled(env));
    }
    (rewards, obs)
}

/// The observation is label-blind (issue 26): the three-room scene with its pyramids as targets
/// and the same scene with one, then all of them relabelled as background distractors give
/// bit-identical network inputs step by step for the same actions, while the rewards, the
/// ground-truth labels and the target counts differ.
#[test]
fn relabelling_targets_leaves_the_network_inputs_unchanged() {
    let cfg = cpu();
    let text = crate::scenario::THREE_ROOMS_TOML;
    assert!(text.contains("count = 3"), "the built-in three-room scenario places its pyramids in one group");
    // One group of three pyramids → one distractor group and one target group drawn in the same
    // order (the placement stream does not read the flag), or every pyramid a distractor.
    let split = text.replace("count = 3", "count = 1\ntarget = false")
        + "\n[[targets]]\nshape = \"pyramid\"\nwidth = 2.0\nheight = 2.0\ncount = 2\ncells = [[2, 10], [2, 10]]\n";
    let whole = text.replace("count = 3", "count = 1")
        + "\n[[targets]]\nshape = \"pyramid\"\nwidth = 2.0\nheight = 2.0\ncount = 2\ncells = [[2, 10], [2, 10]]\n";
    let none =
        whole.replace("count = 1", "count = 1\ntarget = false").replace("count = 2", "count = 2\ntarget = false");
    let scenes: Vec<Scenario> =
        [&whole, &split, &none].iter().map(|t| Scenario::parse(t, "relabel-test").unwrap()).collect();
    assert_eq!(scenes.iter().map(|s| s.target_count()).collect::<Vec<_>>(), vec![3, 2, 0]);
    let mut envs: Vec<Env> = scenes.into_iter().map(|s| Env::new(s, &cfg).unwrap()).collect();
    let mut rng = ChaCha8Rng::seed_from_u64(26);
    let mut returns = [0.0f64; 3];
    for seed in [3u64, 11, 2026] {
        for e in &mut envs {
            e.reset(seed);
        }
        let placed: Vec<Vec<[u32; 2]>> =
            envs.iter().map(|e| e.scene().targets.iter().map(|t| t.cell).collect()).collect();
        assert!(placed.iter().all(|p| *p == placed[0]), "same placements: {placed:?}");
        let mut steps = 0;
        while !envs[0].is_over() {
            let obs: Vec<PaddedCloud> = envs.iter().map(|e| e.observation()).collect();
            for o in &obs[1..] {
                assert_eq!(o.num_points, obs[0].num_points, "seed {seed} step {steps}");
                assert!(o.points.iter().zip(&obs[0].points).all(|(a, b)| a.to_bits() == b.to_bits()));
            }
            let legal = envs[0].legal_actions();
            assert!(envs.iter().all(|e| e.legal_actions() == legal));
            let a = legal[rng.random_range(0..legal.len())];
            for (k, e) in envs.iter_mut().enumerate() {
                returns[k] += e.step(a).reward as f64;
            }
            steps += 1;
        }
        assert!(envs.iter().all(|e| e.is_over()));
        assert_eq!(envs[2].target_points(), 0, "no targets, no target points");
        assert_eq!(envs[0].cloud().len(), envs[2].cloud().len());
    }
    assert!(envs[0].target_points() > 0);
    assert!(returns[0] > returns[1] && returns[1] > returns[2], "the reward reads the labels: {returns:?}");
}

#[test]
fn same_seed_same_episode_bit_for_bit() {
    let cfg = cpu();
    let mut a = three_rooms(&cfg);
    let mut b = three_rooms(&cfg);
    b.reset(99); // a different history must not matter
    let (ra, oa) = rollout(&mut a, 42);
    let (rb, ob) = rollout(&mut b, 42);
    assert_eq!(ra.iter().map(|r| r.to_bits()).collect::<Vec<_>>(), rb.iter().map(|r| r.to_bits()).collect::<Vec<_>>());
    assert_eq!(oa.len(), ob.len());
    for ((x, xl), (y, yl)) in oa.iter().zip(&ob) {
        assert_eq!(x.num_points, y.num_points);
        assert!(x.points.iter().zip(&y.points).all(|(p, q)| p.to_bits() == q.to_bits()));
        assert_eq!(xl, yl);
    }
    assert_eq!(a.scene().targets, b.scene().targets);
    let (rc, _) = rollout(&mut b, 43);
    assert_ne!(ra, rc, "another seed gives another episode");
    // A clone continues identically.
    a.reset(5);
    let mut c = a.clone();
    for act in [Action::RotateCcw, Action::Forward, Action::RotateCw, Action::Left] {
        assert_eq!(a.step(act), c.step(act));
    }
    assert_eq!(a.observation(), c.observation());
}

#[test]
fn greedy_reward_is_at_least_every_other_legal_action() {
    let cfg = cpu();
    let mut env = three_rooms(&cfg);
    let mut g = GreedyPolicy::new(1);
    for seed in 0..3 {
        env.reset(seed);
        while !env.is_over() {
            let others: Vec<f32> = Action::ALL
                .into_iter()
                .filter(|&a| env.is_legal(a))
                .map(|a| {
                    let mut c = env.clone();
                    c.step(a).reward
                })
                .collect();
            let t = g.step(&mut env);
            assert!(!t.collided);
            for r in &others {
                assert!(t.reward >= *r, "greedy took {} but another action gives {r}", t.reward);
            }
        }
    }
}

#[test]
fn greedy_beats_random() {
    let cfg = cpu();
    let mut env = three_rooms(&cfg);
    let mean = |p: &mut dyn Policy, env: &mut Env| {
        let s = crate::simulate::run(env, p, 6, 11, |_, _| Ok(())).unwrap();
        s.mean_return
    };
    let g = mean(&mut GreedyPolicy::new(11), &mut env);
    let r = mean(&mut RandomPolicy::new(11), &mut env);
    assert!(g > 1.3 * r, "greedy {g} vs random {r}");
}

#[test]
fn reward_is_eq1_and_coverage_grows() {
    let cfg = cpu();
    let mut env = three_rooms(&cfg);
    env.reset(8);
    let mut p = RandomPolicy::new(8);
    let mut last_cov = env.coverage();
    while !env.is_over() {
        let before = env.counts();
        let t = p.step(&mut env);
        let after = env.counts();
        let raw = 1.25 * (after.targets as f32 - before.targets as f32)
            + 0.25 * (after.background as f32 - before.background as f32);
        assert_eq!(t.reward, raw.max(0.0));
        assert_eq!(after.targets, env.target_points());
        let cov = env.coverage();
        assert!((0.0..=1.0).contains(&cov) && cov >= last_cov);
        last_cov = cov;
    }
    assert!(last_cov > 0.0 || env.target_points() == 0);
}

#[test]
fn observation_is_capped_padded_and_overflow_counted() {
    let mut cfg = cpu();
    cfg.cloud.max_points = 64;
    for policy in [OverflowPolicy::KeepNearest, OverflowPolicy::Subsample, OverflowPolicy::EndEpisode] {
        cfg.cloud.overflow = policy;
        let mut env = three_rooms(&cfg);
        env.reset(4);
        let mut p = GreedyPolicy::new(4);
        let mut last = None;
        while !env.is_over() {
            last = Some(p.step(&mut env));
        }
        let t = last.unwrap();
        let (mut obs, mut labels) = (env.observation(), Vec::new());
        env.observe_labels(&mut obs, &mut labels);
        assert_eq!(obs, env.observation(), "the labels are a separate output");
        assert_eq!(obs.points.len(), 64 * 3);
        assert_eq!(obs.num_points, 64.min(env.cloud().len()));
        assert!(obs.points[obs.num_points * 3..].iter().all(|&v| v == 0.0));
        assert!(env.stats().overflow_steps > 0, "{policy:?}: 64 points must overflow");
        if policy == OverflowPolicy::EndEpisode {
            assert!(t.done && t.overflowed && env.stats().overflow_steps == 1);
            assert!(env.stats().steps < cfg.env.episode_steps);
        } else {
            assert!(t.truncated && !t.done);
        }
        // Labels of the observation are the ground truth of the chosen points.
        let frame = env.frame();
        for (q, &label) in obs.points.chunks_exact(3).zip(&labels).take(obs.num_points) {
            let w = frame.to_world([q[0], q[1], q[2]]);
            let j = env
                .cloud()
                .points()
                .iter()
                .position(|p| (0..3).all(|a| (p[a] - w[a]).abs() < 1e-4))
                .expect("observed point in cloud");
            assert_eq!(label, env.cloud().labels()[j]);
        }
    }
}

#[test]
fn one_room_runs() {
    let cfg = cpu();
    let mut env = Env::new(Scenario::builtin("one-room").unwrap(), &cfg).unwrap();
    let s = crate::simulate::run(&mut env, &mut GreedyPolicy::new(0), 2, 0, |_, _| Ok(())).unwrap();
    assert!(s.mean_final_target_points > 0.0);
}

/// Regression: seed 2024 with the cpu preset on three-rooms, random policy seeded 2024. If the
/// simulator changes on purpose, update these numbers and say why in the commit.
#[test]
fn regression_fixed_seed_point_count_and_return() {
    // Pinned to the one 0.75-cell leaf these numbers were recorded with (the label-blind filter
    // of issue 26): this test guards the simulator, not the preset.
    let mut cfg = cpu();
    cfg.cloud.voxel = 0.75;
    let mut env = three_rooms(&cfg);
    let (rewards, _) = rollout(&mut env, 2024);
    let ret: f64 = rewards.iter().map(|&r| r as f64).sum();
    eprintln!("regression: points {} targets {} return {ret}", env.cloud().len(), env.target_points());
    assert_eq!((env.cloud().len(), env.target_points()), REGRESSION_POINTS);
    assert!((ret - REGRESSION_RETURN).abs() < 1e-9, "return {ret}");
}
const REGRESSION_POINTS: (usize, usize) = (316, 46);
const REGRESSION_RETURN: f64 = 109.0;

/// The sensor's benchmark as the README gives it, on the default preset (whose reward is the
/// discriminator's): it scans, pays no reward, so it needs no discriminator.
#[test]
fn thin_walls_block_moves_except_through_doorways() {
    let cfg = cpu();
    let env = three_rooms(&cfg);
    let s = env.scene();
    // West/east wall on x = 7 with a doorway for y in [3, 5]: cells 3 and 4 pass.
    for y in 1..13u32 {
        let blocked_wall = !(3..5).contains(&y);
        let through = s.statics.scenario.wall_between(6, y, 0);
        assert_eq!(through, blocked_wall, "x=6→7 at y={y}");
    }
    // East rooms split on y = 7 with a doorway for x in [9, 11]: cells 9 and 10 pass.
    for x in 7..13u32 {
        assert_eq!(s.statics.scenario.wall_between(x, 6, 1), !(9..11).contains(&x), "y=6→7 at x={x}");
    }
    // The outer walls: leaving the interior is always blocked.
    for i in 1..13u32 {
        assert!(
            s.move_blocked(1, i, 2) && s.move_blocked(12, i, 0) && s.move_blocked(i, 1, 3) && s.move_blocked(i, 12, 1)
        );
    }
    // Target footprints are not standable.
    for t in &s.targets {
        for dy in 0..t.footprint {
            for dx in 0..t.footprint {
                assert!(!s.standable((t.cell[0] + dx) as i64, (t.cell[1] + dy) as i64));
            }
        }
    }
}
