//! Integration tests: the paired evaluation (`actor evaluate`) and the report (`report`) on a small
//! fixture run — paired trials start identically, results do not depend on the number of worker
//! processes, bad checkpoints are refused by name, and the Markdown's numbers are the JSON's; and
//! the validation curve (`actor curve`), each of whose points is a checkpoint's paired evaluation.

use std::path::{Path, PathBuf};
use std::process::Command;

use common::config::{Config, Preset};
use common::metrics::CsvLog;
use eval::evaluate::{self, Plan, PolicyKind, Source};

/// A run directory with the tiny config, one checkpoint of a freshly initialised (seeded) learner,
/// and an episodes.csv of `episodes` rows with returns rising from 10 (a fixture: the numbers only
/// need to be known).
fn fixture(name: &str, episodes: usize, sets: &[&str]) -> (tempfile::TempDir, PathBuf, Config) {
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join(name);
    let mut all: Vec<String> = crate::util::TINY.iter().map(|s| s.to_string()).collect();
    all.push("run.seed=3".into());
    all.extend(sets.iter().map(|s| s.to_string()));
    let cfg = Config::resolve(Preset::Cpu, None, &all).unwrap();
    let dir = common::run::RunDir::create(&run, &cfg).unwrap();
    let l = learner::train::Learner::new(&cfg, tch::Device::Cpu).unwrap();
    nets::checkpoint::CheckpointStore::new(&run, 3).save(&l.checkpoint(None)).unwrap();
    let mut csv = CsvLog::open(&dir.metrics().join("episodes.csv"), actor::episodes::EPISODE_COLUMNS).unwrap();
    for e in 0..episodes {
        let r = 10.0 + e as f64 * 0.5;
        let row = [
            e.to_string(),
            "0".into(),
            e.to_string(),
            format!("{r}"),
            "20".into(),
            "0".into(),
            "1".into(),
            "1".into(),
            "3".into(),
            "0.1".into(),
            "0".into(),
        ];
        csv.row(&row).unwrap();
    }
    (tmp, run, cfg)
}

fn checkpoint_dir(run: &Path) -> PathBuf {
    nets::checkpoint::CheckpointStore::new(run, 1).list().into_iter().next().expect("a checkpoint")
}

fn evaluate_json(args: &[&str], extra: &[&Path]) -> Result<serde_json::Value, String> {
    let out = Command::new(crate::util::bin("actor")).arg("evaluate").args(args).args(extra).output().unwrap();
    if !out.status.success() {
        return Err(String::from_utf8_lossy(&out.stderr).into_owned());
    }
    Ok(serde_json::from_slice(&out.stdout).unwrap())
}

#[test]
fn paired_trials_start_identically_for_every_policy() {
    let (_tmp, run, cfg) = fixture("fixture-run", 5, &[]);
    let source = Source::checkpoint(&checkpoint_dir(&run)).unwrap();
    assert_eq!(source.cfg, cfg, "the checkpoint carries the run's config");
    let plan = Plan {
        trials: 4,
        seed: 77,
        policies: PolicyKind::ALL.to_vec(),
        lookahead: true,
        revisits: Default::default(),
        epsilon: 0.0,
    };
    let results = evaluate::run_trials(Some(&source), &cfg, &plan, &[0, 1, 2, 3], |_| {}).unwrap();
    let n = PolicyKind::ALL.len();
    assert_eq!(results.len(), 4 * n);
    let mut env = sim::env::Env::from_config(&cfg).unwrap();
    for i in 0..4u64 {
        let of: Vec<_> = results.iter().filter(|r| r.trial == i).collect();
        assert_eq!(of.len(), n);
        for r in &of {
            assert_eq!(r.start, of[0].start, "trial {i}: {:?} starts elsewhere than {:?}", r.policy, of[0].policy);
            assert_eq!(r.seed, common::seeds::episode_seed(77, i));
            assert_eq!(r.cumulative.len(), cfg.env.episode_steps as usize);
        }
        // And it is the environment's own start for that seed.
        env.reset(common::seeds::episode_seed(77, i));
        assert_eq!(of[0].start.cell, env.pose().cell);
        assert_eq!(of[0].start.yaw, env.pose().yaw);
        assert_eq!(of[0].start.initial_points, env.cloud().len());
    }
    let starts: std::collections::BTreeSet<String> = results.iter().map(|r| format!("{:?}", r.start)).collect();
    assert!(starts.len() > 1, "different trials start differently");
    // The oracle earns the largest first reward of all legal actions, so its first step is never
    // below the random policy's first step on the same start.
    for i in 0..4u64 {
        let first = |p: PolicyKind| results.iter().find(|r| r.trial == i && r.policy == p).unwrap().cumulative[0];
        for oracle in PolicyKind::ORACLES {
            assert!(first(oracle) >= first(PolicyKind::Random), "trial {i}: {oracle:?}");
            // Every tie rule takes a best first step: the same first reward.
            assert_eq!(first(oracle), first(PolicyKind::Greedy), "trial {i}: {oracle:?}");
        }
    }
}

#[test]
fn the_revisit_rule_takes_the_least_tried_action_of_a_repeated_state() {
    use actor::qpolicy::QPolicy;
    use sim::policy::{Policy, Revisits};
    use std::collections::HashMap;
    let (_tmp, run, cfg) = fixture("fixture-run", 5, &[]);
    let source = Source::checkpoint(&checkpoint_dir(&run)).unwrap();
    let (_vs, net) = source.load().unwrap();
    let mut env = sim::env::Env::from_config(&cfg).unwrap();
    let key = |e: &sim::env::Env| (e.pose().cell, e.pose().yaw, e.cloud().len());
    let mut totals = HashMap::new();
    for revisits in [Revisits::Allow, Revisits::Avoid] {
        let mut policy = QPolicy::new(&net, cfg.cloud.max_points, cfg.rainbow.gamma, false, revisits);
        let (mut revisit_steps, mut steps) = (0u64, 0u64);
        // Per split (new state, visited state): steps whose best action by Q is blocked, and the
        // sum of max Q − best legal Q, recomputed here from the network's own Q-values.
        let (mut blocked_top, mut margin) = ([(0.0f64, 0u64); 2], [(0.0f64, 0u64); 2]);
        let mut obs = common::cloud::PaddedCloud::new(cfg.cloud.max_points);
        for trial in 0..6u64 {
            env.reset(common::seeds::episode_seed(77, trial));
            let mut tried: HashMap<_, [u16; 6]> = HashMap::new();
            while !env.is_over() {
                let (k, legal) = (key(&env), env.legal_mask());
                env.observe(&mut obs);
                let q = net.q_values(&obs.points, obs.num_points).unwrap();
                let t = policy.step(&mut env);
                let n = tried.entry(k).or_default();
                let split = n.iter().any(|&c| c > 0) as usize;
                let top = (0..6).max_by(|&a, &b| q[a].total_cmp(&q[b]).then(b.cmp(&a))).unwrap();
                let best_legal = (0..6).filter(|&i| legal[i]).map(|i| q[i]).fold(f32::NEG_INFINITY, f32::max);
                blocked_top[split].0 += (!legal[top]) as u8 as f64;
                blocked_top[split].1 += 1;
                margin[split].0 += (q[top] - best_legal) as f64;
                margin[split].1 += 1;
                revisit_steps += split as u64;
                steps += 1;
                let a = t.action.index();
                assert!(legal[a], "{revisits:?}: an illegal action was taken");
                if revisits == Revisits::Avoid {
                    let least = (0..6).filter(|&i| legal[i]).map(|i| n[i]).min().unwrap();
                    assert_eq!(
                        n[a], least,
                        "trial {trial}: action {a} taken again from {k:?} while {n:?} (legal {legal:?})"
                    );
                }
                n[a] += 1;
            }
        }
        let d = &policy.diagnostics;
        assert_eq!(d.revisits, (revisit_steps as f64, steps), "{revisits:?}: the diagnostics count the revisits");
        assert_eq!(d.blocked_top, blocked_top, "{revisits:?}: steps whose best action by Q is blocked");
        for (split, (got, want)) in d.blocked_margin.iter().zip(&margin).enumerate() {
            assert_eq!(got.1, want.1);
            assert!(
                (got.0 - want.0).abs() < 1e-6 * (1.0 + want.0.abs()),
                "{revisits:?} split {split}: margin {got:?} against {want:?}"
            );
            assert!(want.0 >= 0.0, "the best of all actions is never below the best legal one");
        }
        assert!(
            blocked_top[0].0 + blocked_top[1].0 > 0.0,
            "the fixture's network ranks a blocked move first somewhere"
        );
        if revisits == Revisits::Allow {
            assert_eq!(d.loop_breaks.0, 0.0, "plain greedy never breaks a loop");
        }
        totals.insert(revisits.name(), (revisit_steps, d.loop_breaks.0));
    }
    // Under the rule, every loop break happened at a revisited state.
    let (revisited, breaks) = totals["avoid"];
    assert!(breaks <= revisited as f64, "{totals:?}");
}

/// With the revisit rule the oracle, like the rl policy, takes on a return to a state only an
/// action least tried from there (the best by immediate reward among them); until its first
/// return to a state it plays exactly as plain greedy does.
#[test]
fn the_oracle_gets_the_same_revisit_rule() {
    use sim::policy::{GreedyPolicy, Policy, Revisits};
    use std::collections::HashMap;
    // The cpu preset's 100-step episodes: the oracle comes back to states in them.
    let mut cfg = Config::preset(Preset::Cpu);
    cfg.reward.labels = common::config::LabelSource::Oracle;
    let mut env = sim::env::Env::from_config(&cfg).unwrap();
    let mut revisited_states = 0;
    for trial in 0..4u64 {
        let seed = common::seeds::episode_seed(77, trial);
        let stream = PolicyKind::Greedy.stream_seed(seed);
        // Plain greedy's trajectory.
        env.reset(seed);
        let mut plain = GreedyPolicy::new(stream);
        let mut plain_actions = Vec::new();
        while !env.is_over() {
            plain_actions.push(plain.step(&mut env).action);
        }
        // The rule's.
        env.reset(seed);
        let mut rule = GreedyPolicy::with_revisits(stream, Revisits::Avoid);
        let mut tried: HashMap<_, [u16; 6]> = HashMap::new();
        let mut diverged = false;
        let mut k = 0;
        while !env.is_over() {
            let (state, legal) = (env.state(), env.legal_mask());
            let n = tried.entry(state).or_default();
            let seen = n.iter().any(|&c| c > 0);
            revisited_states += seen as usize;
            diverged |= seen;
            let t = rule.step(&mut env);
            let a = t.action.index();
            assert!(legal[a]);
            let least = (0..6).filter(|&i| legal[i]).map(|i| n[i]).min().unwrap();
            assert_eq!(n[a], least, "trial {trial}: oracle took {a} again from {state:?} while {n:?}");
            if !diverged {
                assert_eq!(t.action, plain_actions[k], "trial {trial} step {k}: before any return it is plain greedy");
            }
            n[a] += 1;
            k += 1;
        }
    }
    assert!(revisited_states > 0, "the oracle returns to states (its ties are random), so the rule acts");
}

#[test]
fn results_depend_on_the_seed_only_not_on_processes() {
    let (tmp, run, _cfg) = fixture("fixture-run", 5, &[]);
    let ckpt = checkpoint_dir(&run);
    let d1 = tmp.path().join("p1");
    let d2 = tmp.path().join("p2");
    let a = evaluate_json(
        &["--trials", "5", "--seed", "9", "--processes", "1", "--json", "--checkpoint"],
        &[&ckpt, Path::new("--out"), &d1],
    )
    .unwrap();
    let b = evaluate_json(
        &["--trials", "5", "--seed", "9", "--processes", "2", "--json", "--checkpoint"],
        &[&ckpt, Path::new("--out"), &d2],
    )
    .unwrap();
    assert_eq!(a["policies"], b["policies"], "per-policy results differ between 1 and 2 processes");
    assert_eq!(a["paired"], b["paired"]);
    assert_eq!(a["diagnostics"], b["diagnostics"]);
    assert_eq!(
        std::fs::read_to_string(d1.join("trials.csv")).unwrap(),
        std::fs::read_to_string(d2.join("trials.csv")).unwrap()
    );
    for key in ["trials", "seed", "checkpoint"] {
        assert!(!a[key].is_null(), "{key} missing");
    }
    assert_eq!(a["trials"], 5);
    assert_eq!(a["revisits"], "allow", "plain greedy unless asked (the paper's protocol)");
    assert_eq!(a["scored_by"], "ground-truth labels");
    assert_eq!(a["diagnostics"]["loop_breaks"], 0.0, "plain greedy breaks no loop");
    for p in ["rl", "greedy", "random"] {
        assert_eq!(a["policies"][p]["revisits"], "allow", "{p}");
        assert!(a["policies"][p]["revisit_share"].is_number(), "{p}");
        assert_eq!(a["policies"][p]["label_gap"], 0.0, "{p}: oracle labels, no gap");
    }
    assert!(a["provenance"]["git"]["commit"].is_string() && a["provenance"]["load"]["samples"].as_u64() >= Some(1));
    // The revisit rule is an ablation given to the oracle as well; the random policy has none.
    let avoid = evaluate_json(
        &["--trials", "5", "--seed", "9", "--processes", "1", "--revisits", "avoid", "--json", "--checkpoint"],
        &[&ckpt],
    )
    .unwrap();
    assert_eq!(avoid["revisits"], "avoid");
    assert_eq!(avoid["policies"]["rl"]["revisits"], "avoid");
    assert_eq!(avoid["policies"]["greedy"]["revisits"], "avoid", "the oracle gets the same rule");
    assert_eq!(avoid["policies"]["random"]["revisits"], "allow");
    assert_eq!(avoid["policies"]["random"], a["policies"]["random"], "the random policy does not depend on the rule");
    assert!(avoid["diagnostics"]["revisit_steps"].is_number() && avoid["diagnostics"]["loop_breaks"].is_number());
    for p in ["rl", "greedy", "random"] {
        let s = &a["policies"][p];
        for k in ["mean_return", "std_return", "ci95_low", "ci95_high", "best_return", "worst_return", "mean_coverage"]
        {
            assert!(s[k].is_number(), "policies.{p}.{k}: {}", s[k]);
        }
        for k in ["per_step_mean", "per_step_ci95_low", "per_step_ci95_high", "per_step_best", "per_step_worst"] {
            assert_eq!(s[k].as_array().unwrap().len(), 20, "policies.{p}.{k}");
        }
        let (lo, m, hi) =
            (s["ci95_low"].as_f64().unwrap(), s["mean_return"].as_f64().unwrap(), s["ci95_high"].as_f64().unwrap());
        assert!(lo <= m && m <= hi);
        // The last per-step mean is the mean return.
        let last = s["per_step_mean"].as_array().unwrap().last().unwrap().as_f64().unwrap();
        assert!((last - m).abs() < 1e-9, "{p}: {last} vs {m}");
    }
    for k in ["rl_vs_greedy", "rl_vs_random"] {
        let c = &a["paired"][k];
        for f in ["mean_difference", "ci95_low", "ci95_high", "t_test_p", "wilcoxon_p"] {
            assert!(c[f].is_number(), "paired.{k}.{f}");
        }
        assert!(c["significant"].is_boolean());
    }
    // The CSV has one row per policy and trial, with the per-step cumulative reward.
    let csv = std::fs::read_to_string(d1.join("trials.csv")).unwrap();
    let mut lines = csv.lines();
    assert_eq!(lines.next().unwrap().split(',').count(), 8 + 20);
    assert_eq!(lines.count(), 5 * 5, "five trials of each of the five policies");
    // Every oracle's tie rule is recorded, and each is compared with rl and random.
    assert_eq!(
        a["oracle_ties"],
        serde_json::json!({"greedy": "random", "greedy_first": "first", "greedy_authors": "authors"})
    );
    for (p, ties) in [("greedy", "random"), ("greedy_first", "first"), ("greedy_authors", "authors")] {
        assert_eq!(a["policies"][p]["ties"], ties, "{p}");
        assert_eq!(a["policies"][p]["epsilon_step_share"], 0.0, "{p}");
        for k in [format!("rl_vs_{p}"), format!("{p}_vs_random")] {
            assert!(a["paired"][&k]["mean_difference"].is_number(), "paired.{k}");
        }
    }
    assert!(a["policies"]["rl"]["ties"].is_null() && a["policies"]["random"]["ties"].is_null());
    assert_eq!(a["epsilon"], 0.0, "no evaluation ε unless asked (the paper's protocol)");
    // An evaluation ε, alike for every policy: recorded, taken by every policy, and a trial's
    // result still depends on the seed only.
    let eps = |processes: &str| {
        evaluate_json(
            &["--trials", "5", "--seed", "9", "--epsilon", "0.2", "--processes", processes, "--json", "--checkpoint"],
            &[&ckpt],
        )
        .unwrap()
    };
    let (e1, e2) = (eps("1"), eps("2"));
    assert_eq!(e1["policies"], e2["policies"], "under ε, per-policy results differ between 1 and 2 processes");
    assert_eq!(e1["epsilon"], 0.2);
    for p in ["rl", "greedy", "greedy_first", "greedy_authors", "random"] {
        let share = e1["policies"][p]["epsilon_step_share"].as_f64().unwrap();
        assert!(share > 0.0 && share < 0.6, "{p}: {share} of its steps random at ε 0.2");
    }
    assert_ne!(e1["policies"]["greedy_first"]["returns"], a["policies"]["greedy_first"]["returns"]);
    let bad = evaluate_json(&["--trials", "2", "--epsilon", "1.5", "--checkpoint"], &[&ckpt]).unwrap_err();
    assert!(bad.contains("--epsilon") && bad.contains("1.5"), "{bad}");
    // Another seed gives other trials.
    let c = evaluate_json(&["--trials", "5", "--seed", "10", "--processes", "1", "--json", "--checkpoint"], &[&ckpt])
        .unwrap();
    assert_ne!(a["policies"]["random"]["returns"], c["policies"]["random"]["returns"]);
}

#[test]
fn bad_checkpoints_are_refused_by_name() {
    let (tmp, run, cfg) = fixture("fixture-run", 5, &[]);
    let good = checkpoint_dir(&run);
    // Copied out of its run, it still evaluates (the config travels with it).
    let copy = tmp.path().join("copied-ckpt");
    std::fs::create_dir_all(&copy).unwrap();
    for e in std::fs::read_dir(&good).unwrap().flatten() {
        std::fs::copy(e.path(), copy.join(e.file_name())).unwrap();
    }
    let ok =
        evaluate_json(&["--trials", "2", "--processes", "1", "--policies", "rl", "--json", "--checkpoint"], &[&copy])
            .unwrap();
    assert_eq!(ok["network"], cfg.network.name.to_string());
    // Missing.
    let e = evaluate_json(&["--trials", "2", "--checkpoint"], &[&tmp.path().join("nope")]).unwrap_err();
    assert!(e.contains("nope") && e.contains("manifest.json"), "{e}");
    // Corrupt: one flipped byte in the weights.
    let bad = tmp.path().join("corrupt-ckpt");
    std::fs::create_dir_all(&bad).unwrap();
    for e in std::fs::read_dir(&good).unwrap().flatten() {
        std::fs::copy(e.path(), bad.join(e.file_name())).unwrap();
    }
    let w = bad.join("online.safetensors");
    let mut bytes = std::fs::read(&w).unwrap();
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0x40;
    std::fs::write(&w, bytes).unwrap();
    let e = evaluate_json(&["--trials", "2", "--processes", "1", "--checkpoint"], &[&bad]).unwrap_err();
    assert!(e.contains("corrupt-ckpt") && e.contains("online.safetensors") && e.contains("checksum"), "{e}");
    // Built for another network: the tensors of 16 features under a config that says 8 (with a
    // valid manifest and CRCs) are refused, naming the field that differs.
    let other = Config::resolve(
        Preset::Cpu,
        None,
        &crate::util::TINY.iter().map(|s| s.to_string()).chain(["network.features=8".to_string()]).collect::<Vec<_>>(),
    )
    .unwrap();
    let l = learner::train::Learner::new(&cfg, tch::Device::Cpu).unwrap();
    let mut c = l.checkpoint(None);
    c.attachments = vec![(nets::checkpoint::CONFIG_FILE.into(), other.to_toml().into_bytes())];
    let store_dir = tmp.path().join("mismatch");
    let saved = nets::checkpoint::CheckpointStore::new(&store_dir, 1).save(&c).unwrap();
    let e = evaluate_json(&["--trials", "2", "--processes", "1", "--checkpoint"], &[&saved]).unwrap_err();
    assert!(e.contains("network.features") && e.contains("incompatible"), "{e}");
    // And when even the fingerprint agrees but a tensor has another shape, nothing is loaded.
    c.fingerprint = nets::checkpoint::network_fingerprint(&other);
    let saved = nets::checkpoint::CheckpointStore::new(&tmp.path().join("mismatch2"), 1).save(&c).unwrap();
    let err = Source::checkpoint(&saved).unwrap().load().unwrap_err().to_string();
    assert!(err.contains("online.safetensors") && err.contains("shape"), "{err}");
}

/// Parses `| name | a | b | …` rows of a Markdown table into cells.
fn table_rows<'a>(md: &'a str, first: &str) -> Vec<Vec<&'a str>> {
    md.lines()
        .filter(|l| l.starts_with(&format!("| {first} ")))
        .map(|l| l.trim_matches('|').split('|').map(str::trim).collect())
        .collect()
}

#[test]
fn report_writes_every_figure_and_its_numbers_are_the_jsons() {
    let (tmp, run, _cfg) = fixture("fixture-run", 150, &[]);
    let (_tmp2, run2, _) =
        fixture("segm-run", 120, &["network.name=segm-rl", "network.stage_points=[64]", "run.seed=4"]);
    let out = tmp.path().join("report");
    let st = Command::new(crate::util::bin("report"))
        .args(["--trials", "6", "--processes", "1", "--seed", "5", "--run-dir"])
        .arg(&run)
        .arg("--compare")
        .arg(&run2)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(st.status.success(), "report: {}", String::from_utf8_lossy(&st.stderr));
    for f in ["fig3_left_learning_curves", "fig3_right_per_step", "fig4_trajectory", "fig5_representatives"] {
        for ext in ["png", "svg"] {
            let p = out.join(format!("{f}.{ext}"));
            let len = std::fs::metadata(&p).unwrap_or_else(|_| panic!("{} missing", p.display())).len();
            assert!(len > 1000, "{} is only {len} bytes", p.display());
        }
    }
    let png = std::fs::read(out.join("fig4_trajectory.png")).unwrap();
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
    let svg = std::fs::read_to_string(out.join("fig3_left_learning_curves.svg")).unwrap();
    assert!(svg.contains("<svg") && svg.contains("episode"), "axis label in the SVG");
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    let eval: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("evaluation/fixture-run/evaluation.json")).unwrap())
            .unwrap();
    assert_eq!(json["runs"][0]["evaluation"], eval, "report.json holds the evaluation it wrote beside it");
    assert!(md.contains("**6 trials**") && md.contains("evaluation seed **5**"), "{md}");
    assert!(md.contains(eval["config_fingerprint"].as_str().unwrap()));
    assert!(md.contains(eval["checkpoint"].as_str().unwrap()));
    // Per-policy rows: the first table after the main run's heading.
    let close = |cell: &str, v: &serde_json::Value| {
        let x: f64 = cell.parse().unwrap_or_else(|_| panic!("cell {cell:?} is not a number"));
        (x - v.as_f64().unwrap()).abs() <= 0.005 + 1e-9
    };
    for p in ["rl", "greedy", "random"] {
        let rows = table_rows(&md, p);
        assert_eq!(rows.len(), 2, "one row per run for {p}: {rows:?}");
        let s = &eval["policies"][p];
        let r = &rows[0];
        assert!(close(r[1], &s["mean_return"]) && close(r[2], &s["std_return"]), "{p}: {r:?} vs {s}");
        let ci: Vec<&str> = r[3].trim_matches(|c| c == '[' || c == ']').split(", ").collect();
        assert!(close(ci[0], &s["ci95_low"]) && close(ci[1], &s["ci95_high"]), "{p}: {r:?}");
        assert!(close(r[4], &s["best_return"]) && close(r[5], &s["worst_return"]) && close(r[6], &s["mean_coverage"]));
    }
    // The verdict sentence carries the paired numbers.
    let c = &eval["paired"]["rl_vs_greedy"];
    let line = md
        .lines()
        .find(|l| l.contains("**fixture-run**") && l.contains("greedy") && l.contains("beats"))
        .expect("verdict line");
    let d = c["mean_difference"].as_f64().unwrap().abs();
    assert!(line.contains(&eval::report::num(d)), "{line}");
    assert!(
        line.contains(&format!(
            "[{}, {}]",
            eval::report::num(c["ci95_low"].as_f64().unwrap()),
            eval::report::num(c["ci95_high"].as_f64().unwrap())
        )),
        "{line}"
    );
    assert!(
        line.contains(&eval::report::pval(c["t_test_p"].as_f64().unwrap()))
            && line.contains(&eval::report::pval(c["wilcoxon_p"].as_f64().unwrap()))
    );
    assert!(line.ends_with(&format!("{}.", c["verdict"].as_str().unwrap())), "{line}");
    // And against the other co-primary oracle, the authors' first-index ties.
    assert!(
        md.lines().any(|l| l.contains("**fixture-run**")
            && l.contains("the authors' first-index ties")
            && l.contains("beats")),
        "no verdict against the authors' oracle"
    );
    // Learning-curve table: the smoothed value by hand (returns 10 + 0.5·e).
    let returns: Vec<f64> = (0..150).map(|e| 10.0 + e as f64 * 0.5).collect();
    let smoothed = common::stats::smooth(&returns, 0.99);
    let row = table_rows(&md, "fixture-run").into_iter().find(|r| r.len() == 6).expect("learning row");
    assert!(close(row[4], &serde_json::json!(smoothed[149])), "{row:?}");
    assert!(close(row[5], &serde_json::json!(common::stats::mean(&returns[50..]))), "{row:?}");
    // Table 1 has both networks.
    assert_eq!(json["table1"].as_array().unwrap().len(), 2);
    for t in json["table1"].as_array().unwrap() {
        assert!(md.contains(&format!("| {} | {} |", t["network"].as_str().unwrap(), t["params"])), "{t}");
    }
}

/// Test seeds are refused without `--test` by every command that plays evaluation trials, and
/// each use with `--test` is appended to the log kept with the model (issue 26 §6).
#[test]
fn test_seeds_need_test_and_every_use_is_logged() {
    use common::seeds::{TEST_SEEDS, read_uses};
    let (tmp, run, _cfg) = fixture("fixture-run", 5, &[]);
    let ckpt = checkpoint_dir(&run);
    let test_seed = TEST_SEEDS[0].to_string();
    let actor = |args: &[&str]| Command::new(crate::util::bin("actor")).args(args).output().unwrap();
    let refused = |out: &std::process::Output, what: &str| {
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{what}: a test seed was accepted without --test");
        assert!(err.contains("test seed") && err.contains("--test"), "{what}: {err}");
    };
    let c = ckpt.display().to_string();
    refused(&actor(&["evaluate", "--trials", "2", "--seed", &test_seed, "--checkpoint", &c]), "actor evaluate");
    refused(&actor(&["simulate", "--episodes", "1", "--seed", &test_seed]), "actor simulate");
    refused(&actor(&["inspect-discriminator", "--episodes", "1", "--seed", &test_seed, "--checkpoint", &c]), "inspect");
    let report = Command::new(crate::util::bin("report"))
        .args(["--trials", "2", "--seed", &test_seed, "--run-dir"])
        .arg(&run)
        .output()
        .unwrap();
    refused(&report, "report");
    assert!(read_uses(&run.join("test-uses")).unwrap().is_empty(), "a refused use is not logged");
    // --test with a validation seed is a mistake too.
    let out = actor(&["evaluate", "--trials", "2", "--seed", "1000000", "--test", "--checkpoint", &c]);
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("not a test seed"));
    // Accepted with --test and logged in the run of the checkpoint, once per use.
    for n in 1..=2 {
        let out = actor(&["evaluate", "--trials", "2", "--seed", &test_seed, "--test", "--json", "--checkpoint", &c]);
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let uses = read_uses(&run.join("test-uses")).unwrap();
        assert_eq!(uses.len(), n);
        let u = &uses[n - 1];
        assert_eq!((u.command.as_str(), u.seed, u.trials), ("actor evaluate", TEST_SEEDS[0], 2));
        assert_eq!(u.model.as_deref(), ckpt.file_name().and_then(|f| f.to_str()));
    }
    // A command that evaluates no model needs --test-log.
    let out = actor(&["simulate", "--episodes", "1", "--seed", &test_seed, "--test"]);
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("--test-log"));
    let log = tmp.path().join("sim-test-uses");
    let l = log.display().to_string();
    let out = actor(&["simulate", "--episodes", "1", "--seed", &test_seed, "--test", "--test-log", &l, "--json"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert_eq!(read_uses(&log).unwrap().len(), 1);
}

#[test]
fn a_validation_curve_is_each_checkpoints_paired_evaluation_and_skips_a_corrupt_one() {
    let (tmp, run, cfg) = fixture("curve-run", 5, &[]);
    // Four more checkpoints with other weights, as if saved at 100..400 updates; then a corrupt one
    // at 500 (the curve skips it, with a warning).
    let store = nets::checkpoint::CheckpointStore::new(&run, 10);
    for k in 1..=5u64 {
        // The learner draws from libtorch's global generator: hold the guard so no other test sees it.
        let l = {
            let _g = crate::util::torch_seeded(0);
            learner::train::Learner::new(&cfg, tch::Device::Cpu).unwrap()
        };
        let mut ckpt = l.checkpoint(None);
        ckpt.updates = 100 * k;
        // The same config (a curve refuses mixed ones), other weights: the online network scaled.
        for (group, tensors) in ckpt.groups.iter_mut() {
            if group == "online" {
                for (_, t) in tensors.iter_mut() {
                    *t = &*t * (1.0 + 0.25 * k as f64);
                }
            }
        }
        store.save(&ckpt).unwrap();
    }
    let bad = run.join("checkpoints/ckpt-000000000500/online.safetensors");
    let mut bytes = std::fs::read(&bad).unwrap();
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0xff;
    std::fs::write(&bad, bytes).unwrap();
    let out_dir = tmp.path().join("curve");
    let out = Command::new(crate::util::bin("actor"))
        .args(["curve", "--trials", "3", "--seed", "9", "--points", "3", "--processes", "2", "--json", "--run-dir"])
        .arg(&run)
        .arg("--out")
        .arg(&out_dir)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(
        err.contains("skipping checkpoint") && err.contains("ckpt-000000000500"),
        "the corrupt one is named: {err}"
    );
    let curve: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(curve["checkpoints_available"], 5);
    let points = curve["points"].as_array().unwrap();
    let updates: Vec<u64> = points.iter().map(|p| p["updates"].as_u64().unwrap()).collect();
    assert_eq!(updates, vec![0, 200, 400], "evenly spaced, the first and the newest intact one included");
    // Each point is what `actor evaluate --policies rl,greedy --no-lookahead` gives its checkpoint.
    let mut qs = Vec::new();
    for p in points {
        let ckpt = PathBuf::from(p["checkpoint"].as_str().unwrap());
        let e = evaluate_json(
            &[
                "--trials",
                "3",
                "--seed",
                "9",
                "--policies",
                "rl,greedy",
                "--no-lookahead",
                "--processes",
                "1",
                "--json",
            ],
            &[Path::new("--checkpoint"), &ckpt],
        )
        .unwrap();
        let rl = &e["policies"]["rl"];
        assert_eq!(p["mean_return"], rl["mean_return"]);
        assert_eq!((&p["ci95_low"], &p["ci95_high"]), (&rl["ci95_low"], &rl["ci95_high"]));
        assert_eq!(p["revisit_share"], rl["revisit_share"]);
        assert_eq!(p["rl_vs_greedy"], e["paired"]["rl_vs_greedy"]);
        assert_eq!(curve["oracle"]["mean_return"], e["policies"]["greedy"]["mean_return"]);
        let saved: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(
                out_dir.join(format!("evaluations/ckpt-{:012}.json", p["updates"].as_u64().unwrap())),
            )
            .unwrap(),
        )
        .unwrap();
        for k in ["policies", "paired", "diagnostics", "updates", "config_fingerprint"] {
            assert_eq!(saved[k], e[k], "evaluations/…json: {k}");
        }
        qs.push(saved["diagnostics"]["mean_q_legal_moves"].as_f64().unwrap());
    }
    // Each point is its own checkpoint's: differently initialised networks give other Q-values.
    assert!(qs.windows(2).all(|w| w[0] != w[1]), "{qs:?}");
    let csv = std::fs::read_to_string(out_dir.join("validation_curve.csv")).unwrap();
    let rows: Vec<&str> = csv.lines().collect();
    assert_eq!(rows.len(), 4, "{csv}");
    assert!(rows[0].starts_with("updates,mean_return,") && rows[2].starts_with("200,"), "{csv}");
    let png = std::fs::read(out_dir.join("validation_curve.png")).unwrap();
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
    let svg = std::fs::read_to_string(out_dir.join("validation_curve.svg")).unwrap();
    assert!(svg.contains("<svg") && svg.contains("greedy oracle"), "the SVG carries its legend");
    // A test seed is refused, and so is a run without a checkpoint.
    let out = Command::new(crate::util::bin("actor"))
        .args(["curve", "--trials", "3", "--seed", &common::seeds::TEST_SEEDS[0].to_string(), "--run-dir"])
        .arg(&run)
        .output()
        .unwrap();
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("is a test seed"));
    // A checkpoint that carries another config (here another run.seed) does not join the curve.
    let mut other = cfg.clone();
    other.run.seed = 4;
    let l = {
        let _g = crate::util::torch_seeded(0);
        learner::train::Learner::new(&other, tch::Device::Cpu).unwrap()
    };
    let mut ckpt = l.checkpoint(None);
    ckpt.updates = 600;
    store.save(&ckpt).unwrap();
    let out = Command::new(crate::util::bin("actor"))
        .args(["curve", "--trials", "3", "--seed", "9", "--points", "3", "--processes", "1", "--run-dir"])
        .arg(&run)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("carry different configs") && err.contains("ckpt-000000000600"),
        "{err}"
    );
    let empty = tmp.path().join("empty-run");
    std::fs::create_dir_all(&empty).unwrap();
    let out = Command::new(crate::util::bin("actor")).args(["curve", "--run-dir"]).arg(&empty).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("no intact checkpoint"), "{err}");
}
