//! Issue 46 item 8: the README's commands run as written on the default preset.
//!
//! The command table's synopses name real subcommands and flags (each flag appears in its
//! subcommand's `--help`), and each runs with a small budget. Every command line of the README's
//! shell blocks is run from a fresh working directory, with a small budget, by one of the tests of
//! [`PARTS`] (training and evaluation, the paper preset, several hosts, the benchmarks and the
//! discriminator), which run beside each other: each names its lines exactly as the README writes
//! them and says what it changes to make them small (a `--duration`, a few trials, one epoch;
//! loopback instead of the README's example address). A README line no part runs, or a change
//! that no longer matches its line, fails here, so the next drift fails CI. (The README's Python
//! block runs in `python/tests/test_env.py`.)

use std::collections::BTreeSet;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use crate::util::{bin, free_port, wait_for};

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..").canonicalize().unwrap()
}

fn readme() -> String {
    std::fs::read_to_string(repo().join("README.md")).unwrap()
}

/// The command lines of the README's shell blocks: continuation lines joined, trailing comments
/// (from ` # `) cut.
fn command_lines(readme: &str) -> Vec<String> {
    let starts = ["deploy/", "target/release/", "curl ", "tensorboard ", "pip "];
    let (mut out, mut inside, mut lang, mut pending) = (Vec::new(), false, String::new(), String::new());
    for line in readme.lines() {
        if let Some(rest) = line.strip_prefix("```") {
            inside = !inside;
            lang = rest.trim().to_string();
            continue;
        }
        if !inside || lang == "python" {
            continue;
        }
        let code = line.split(" # ").next().unwrap().trim_end();
        let joined =
            if pending.is_empty() { code.trim_start().to_string() } else { format!("{pending} {}", code.trim()) };
        if let Some(head) = joined.strip_suffix('\\') {
            pending = head.trim_end().to_string();
            continue;
        }
        pending.clear();
        if starts.iter().any(|s| joined.starts_with(s)) {
            out.push(joined);
        }
    }
    out
}

/// The README's command lines one test runs: each must be a line of the README, and the test must
/// run each of them (checked when it drops). Together the tests' parts run every line of the
/// README (`readme_every_command_line_is_run_by_a_test`).
struct Lines {
    part: &'static str,
    left: BTreeSet<&'static str>,
}

impl Lines {
    /// The part `part` of [`PARTS`]; each of its lines must be in the README as written.
    fn of(part: &'static str) -> Lines {
        let readme: BTreeSet<String> = command_lines(&readme()).into_iter().collect();
        let (_, lines) = PARTS.iter().find(|(p, _)| *p == part).expect("a part of PARTS");
        for l in *lines {
            assert!(
                readme.contains(*l),
                "the README no longer has the command line\n  {l}\nupdate tests/readme.rs to what it says now; its lines are:\n  {}",
                readme.iter().cloned().collect::<Vec<_>>().join("\n  ")
            );
        }
        Lines { part, left: lines.iter().copied().collect() }
    }

    /// The line the README writes exactly as `text`, once.
    fn take(&mut self, text: &str) -> String {
        assert!(self.left.remove(text), "`{text}` is not a line of part {} in PARTS, or taken twice", self.part);
        text.to_string()
    }
}

impl Drop for Lines {
    fn drop(&mut self) {
        if !std::thread::panicking() {
            assert!(self.left.is_empty(), "part {} of PARTS does not run its lines {:?}", self.part, self.left);
        }
    }
}

/// What a test of one part of [`PARTS`] works in: its lines, a fresh working directory, and the
/// machine, shared with the other tests that load it (released last).
struct Part {
    lines: Lines,
    dir: tempfile::TempDir,
    _machine: std::sync::RwLockReadGuard<'static, ()>,
}

impl Part {
    fn new(name: &'static str) -> Part {
        let _machine = crate::util::machine_in_use();
        Part { lines: Lines::of(name), dir: tempfile::tempdir().unwrap(), _machine }
    }

    /// `<dir>/runs/`, where the part's runs go.
    fn runs(&self) -> String {
        format!("{}/runs/", self.dir.path().display())
    }
}

/// `line` as this test runs it: the README's `target/release/` binaries are the ones built beside
/// this test, `deploy/` is the repository's, then each `(from, to)` of `small` (each must match).
fn small(line: &str, subs: &[(&str, &str)]) -> String {
    let mut s = line.replace("target/release/", &format!("{}/", bin("actor").parent().unwrap().display()));
    s = s.replacen("deploy/launch.sh", &repo().join("deploy/launch.sh").display().to_string(), 1);
    for (from, to) in subs {
        assert!(s.contains(from), "`{from}` no longer in the README's line `{line}`: update tests/readme.rs");
        s = s.replace(from, to);
    }
    s
}

/// A command line started through bash in `cwd` (its own process group, killed on drop).
struct Shell {
    child: Option<Child>,
    line: String,
    /// Its standard output and standard error.
    logs: [PathBuf; 2],
    started: Instant,
}

impl Shell {
    fn start(cwd: &Path, line: &str) -> Shell {
        let name = crate::util::unique("readme");
        let logs = [cwd.join(format!("{name}.out")), cwd.join(format!("{name}.err"))];
        let child = Command::new("bash")
            .arg("-c")
            .arg(format!("exec {line}"))
            .current_dir(cwd)
            .env("POINTSEEK_BIN_DIR", bin("supervise").parent().unwrap())
            .env("RUST_LOG", "info")
            .env_remove("RUST_BACKTRACE")
            .stdin(Stdio::null())
            .stdout(std::fs::File::create(&logs[0]).unwrap())
            .stderr(std::fs::File::create(&logs[1]).unwrap())
            .process_group(0)
            .spawn()
            .unwrap();
        Shell { child: Some(child), line: line.to_string(), logs, started: Instant::now() }
    }

    /// Its standard output, then its standard error.
    fn output(&self) -> String {
        let [out, err] = &self.logs;
        format!(
            "{}{}",
            std::fs::read_to_string(out).unwrap_or_default(),
            std::fs::read_to_string(err).unwrap_or_default()
        )
    }

    fn stdout(&self) -> String {
        std::fs::read_to_string(&self.logs[0]).unwrap_or_default()
    }

    /// Waits for the command's end (at most `deadline`); its exit success and its output (the
    /// standard output alone on success, everything on failure).
    fn finish(mut self, deadline: Duration) -> (bool, String) {
        let mut c = self.child.take().unwrap();
        let end = Instant::now() + deadline;
        loop {
            if let Some(st) = c.try_wait().unwrap() {
                // Where the test's time goes (shown with --nocapture).
                eprintln!("readme: {:.1} s: {}", self.started.elapsed().as_secs_f64(), self.line);
                return (st.success(), if st.success() { self.stdout() } else { self.output() });
            }
            if Instant::now() > end {
                self.child = Some(c);
                let out = self.output();
                drop(self);
                panic!("still running after {deadline:?}; its output:\n{out}");
            }
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    /// Runs to its end, which must be a success within `deadline`; its output.
    fn ok(self, deadline: Duration) -> String {
        let line = self.line.clone();
        let (ok, out) = self.finish(deadline);
        assert!(ok, "`{line}` failed:\n{out}");
        out
    }
}

impl Drop for Shell {
    fn drop(&mut self) {
        if let Some(c) = self.child.as_mut() {
            // SAFETY: kill(2) on our own child's process group; no memory is touched.
            unsafe { libc::kill(-(c.id() as i32), libc::SIGTERM) };
            let end = Instant::now() + Duration::from_secs(60);
            while Instant::now() < end && !matches!(c.try_wait(), Ok(Some(_))) {
                std::thread::sleep(Duration::from_millis(100));
            }
            // SAFETY: as above.
            unsafe { libc::kill(-(c.id() as i32), libc::SIGKILL) };
            let _ = c.wait();
        }
    }
}

fn run(cwd: &Path, line: &str, deadline_s: u64) -> String {
    Shell::start(cwd, line).ok(Duration::from_secs(deadline_s))
}

/// How the table test runs each synopsis small: its program and subcommand, the arguments it
/// runs with (`None`: a README shell line that the other test runs covers it).
const TABLE_RUNS: &[(&str, Option<&[&str]>)] = &[
    ("actor simulate", Some(&["--policy", "greedy", "--episodes", "1", "--seed", "1", "--json"])),
    ("actor bench-sim", Some(&["--json"])),
    ("learner params", Some(&["--preset", "paper", "--net", "encdec-css-rl", "--json"])),
    // As written it times the paper preset's networks too (10 minutes here).
    ("learner bench-net", Some(&["--no-paper", "--reps", "1", "--net", "classif-css-rl", "--json"])),
    ("replay bench", Some(&["--json", "--only", "sampling"])),
    (
        "bench-system",
        Some(&[
            "--preset",
            "cpu",
            "--actors",
            "1",
            "--inference",
            "local",
            "--seconds",
            "4",
            "--warmup",
            "2",
            "--json",
        ]),
    ),
    ("actor evaluate", None),
    ("actor curve", None),
    ("report", None),
    ("probe", Some(&["--states", "100", "--updates", "10"])),
    ("learner bench-update", Some(&["--threads", "1", "--json"])),
    ("learner info", Some(&[])),
    ("bridge bench", Some(&["--json"])),
    ("actor collect", None),
    ("supervised train-discriminator", None),
    ("actor inspect-discriminator", None),
];

/// The command table: every synopsis names a subcommand whose `--help` lists each of its flags,
/// and runs, small, on the default preset.
#[test]
fn readme_command_table_names_real_subcommands_and_flags_and_each_runs() {
    let _machine = crate::util::machine_in_use();
    let text = readme();
    let with_subcommands = ["actor", "learner", "replay", "bridge", "supervised"];
    let tmp = tempfile::tempdir().unwrap();
    let mut seen = BTreeSet::new();
    for line in text.lines() {
        let Some(rest) = line.strip_prefix("| `") else { continue };
        let Some((synopsis, _)) = rest.split_once("` |") else { continue };
        let words: Vec<&str> = synopsis.split_whitespace().collect();
        let program = words[0];
        if program.ends_with('/') {
            continue; // the crate table
        }
        let mut sub = vec![];
        if with_subcommands.contains(&program) {
            sub.push(words[1]);
        }
        let name = [&[program][..], &sub].concat().join(" ");
        let help = Command::new(bin(program)).args(&sub).arg("--help").output().unwrap();
        let shown = String::from_utf8_lossy(&help.stdout);
        assert!(help.status.success(), "`{name} --help` failed: {}", String::from_utf8_lossy(&help.stderr));
        for w in words.iter().flat_map(|w| w.split(['[', ']', '|', '\\'])) {
            if let Some(flag) = w.strip_prefix("--").filter(|f| !f.is_empty()) {
                let flag = flag.split('=').next().unwrap();
                assert!(
                    [" ", "\n", ","].iter().any(|end| shown.contains(&format!("--{flag}{end}"))),
                    "the README's `{synopsis}` names --{flag}, which `{name}` does not have:\n{shown}"
                );
            }
        }
        let Some((_, how)) = TABLE_RUNS.iter().find(|(n, _)| *n == name) else {
            panic!("the README's table has `{synopsis}`: say in tests/readme.rs TABLE_RUNS how to run it small")
        };
        if let Some(args) = how {
            let t0 = Instant::now();
            let out = Command::new(bin(program))
                .args(&sub)
                .args(*args)
                .current_dir(tmp.path())
                .env_remove("RUST_BACKTRACE")
                .stdin(Stdio::null())
                .output()
                .unwrap();
            assert!(
                out.status.success(),
                "`{name} {}` failed:\n{}",
                args.join(" "),
                String::from_utf8_lossy(&out.stderr)
            );
            eprintln!("readme: {:.1} s: {name} {}", t0.elapsed().as_secs_f64(), args.join(" "));
        }
        seen.insert(name);
    }
    let stale: Vec<_> = TABLE_RUNS.iter().map(|(n, _)| *n).filter(|n| !seen.contains(*n)).collect();
    assert!(stale.is_empty(), "TABLE_RUNS names commands the README's table no longer has: {stale:?}");
}

/// The README's shell command lines, by the test that runs them (each line as written, with a small
/// budget, on the default preset or the preset the line names), in the README's order of use
/// within a test. The parts are independent (each in a directory of its own), so they share the
/// machine with each other.
const PARTS: &[(&str, &[&str])] = &[
    (
        "training",
        &[
            "deploy/launch.sh --actors 8",
            "target/release/replay stats --run-dir runs/NAME [--json] [--watch]",
            "curl http://127.0.0.1:PORT/metrics",
            "tensorboard --logdir runs/NAME/metrics",
            "deploy/test.sh",
            "deploy/launch.sh --actors 2 --duration 1800",
            "deploy/launch.sh --resume runs/20261214-220000",
            "target/release/plot --run-dir runs/NAME",
            "target/release/actor evaluate --run-dir runs/NAME",
            "target/release/actor evaluate --checkpoint models/NAME --json --out DIR",
            "target/release/report --run-dir runs/A --compare runs/B --compare runs/C",
            "target/release/actor curve --run-dir runs/NAME --points 12",
            "pip install ./python",
        ],
    ),
    ("paper", &["deploy/launch.sh --preset paper --actors 8"]),
    (
        "hosts",
        &[
            "target/release/bridge make-secrets --dir secrets --learner learner --learner-name 10.0.0.1 --actor node-a --actor node-b",
            "deploy/launch.sh --role learner-host --listen tls/10.0.0.1:7447 --host learner --actors 2 --run-dir runs/big \
             --set transport.tls_ca=secrets/ca.pem --set 'transport.tls_cert=secrets/{host}.pem' \
             --set 'transport.tls_key=secrets/{host}.key' --set transport.dictionary_file=secrets/users.txt",
            "deploy/launch.sh --role actor-host --connect tls/10.0.0.1:7447 --host node-a --actors 16 --run-dir runs/big-actors \
             --set transport.tls_ca=secrets/ca.pem --set 'transport.tls_cert=secrets/{host}.pem' \
             --set 'transport.tls_key=secrets/{host}.key' --set 'transport.password_file=secrets/{host}.password'",
        ],
    ),
    (
        "benchmarks",
        &[
            "target/release/supervised gen-dataset --task classification --out data/prim-cls --per-class 100 --seed 1",
            "target/release/supervised gen-dataset --task segmentation --out data/prim-seg --per-class 100 --seed 1",
            "target/release/supervised train --task classification --net classif-css-classif --data data/prim-cls --out runs/cls-css --epochs 15 --json",
            "target/release/supervised train --task segmentation --net encdec-css-segm --data data/prim-seg --out runs/seg-encdec --epochs 10",
            "target/release/supervised table runs/*/result.json --out table.md",
            "target/release/actor collect --episodes 400 --steps 100 --seed 1 --out data/disc-train",
            "target/release/actor collect --episodes 400 --steps 100 --seed 2 --out data/disc-val",
            "target/release/supervised train-discriminator --data data/disc-train --val data/disc-val --out runs/discriminator \
             --epochs 6 --stride 4 --val-stride 4 --threads 1 --json",
            "target/release/actor inspect-discriminator --checkpoint runs/discriminator --episodes 10 --save-ply runs/discriminator/ply",
            "deploy/launch.sh --actors 2 --set reward.labels=discriminator --set reward.discriminator=$PWD/runs/discriminator",
            "target/release/learner config --preset paper --print",
            "target/release/learner config --set rainbow.lr=-1",
        ],
    ),
];

/// The parts together run every shell command line of the README, each once.
#[test]
fn readme_every_command_line_is_run_by_a_test() {
    let readme: BTreeSet<String> = command_lines(&readme()).into_iter().collect();
    let mut run = BTreeSet::new();
    for (part, lines) in PARTS {
        for l in *lines {
            assert!(run.insert(l.to_string()), "`{l}` is in two parts (the second: {part})");
        }
    }
    let missing: Vec<_> = readme.difference(&run).collect();
    assert!(
        missing.is_empty(),
        "README command lines no test runs: add them to PARTS in tests/readme.rs:\n{missing:#?}"
    );
    let stale: Vec<_> = run.difference(&readme).collect();
    assert!(stale.is_empty(), "PARTS has lines the README no longer has: {stale:#?}");
}

fn secs(n: u64) -> Duration {
    Duration::from_secs(n)
}

/// Training as the README's first lines start it, its stats and metrics while it runs, the other
/// runs of its section (a laptop run, a resume), then the evaluation of those runs.
#[test]
fn readme_training_and_evaluation_lines_run_as_written() {
    let mut part = Part::new("training");
    let (t, runs) = (part.dir.path(), part.runs());
    let lines = &mut part.lines;

    let l = lines.take("deploy/launch.sh --actors 8");
    let main =
        Shell::start(t, &small(&l, &[("--actors 8", &format!("--actors 8 --run-dir {runs}main --duration 30"))]));
    // The replay server starts first; its stats and metrics are asked for at once, well inside
    // the run's duration (which counts from the supervisor's start, however slow the rest is).
    wait_for("the replay server's endpoint", secs(180), || t.join("runs/main/replay/endpoint").exists());
    let l = lines.take("target/release/replay stats --run-dir runs/NAME [--json] [--watch]");
    let plain = run(t, &small(&l, &[("runs/NAME", "runs/main"), (" [--json] [--watch]", "")]), 60);
    assert!(plain.contains("size"), "{plain}");
    let json = run(t, &small(&l, &[("runs/NAME", "runs/main"), (" [--json] [--watch]", " --json")]), 60);
    let v: serde_json::Value = serde_json::from_str(json.trim()).unwrap_or_else(|e| panic!("{e}: {json}"));
    assert!(v["size"].is_u64(), "{v}");
    let l = lines.take("curl http://127.0.0.1:PORT/metrics");
    let endpoint = std::fs::read_to_string(t.join("runs/main/replay/endpoint")).unwrap();
    let port = endpoint.trim().rsplit(':').next().unwrap().trim_matches('/').to_string();
    let metrics = run(t, &small(&l, &[("PORT", &port)]), 30);
    assert!(metrics.contains("# EOF"), "OpenMetrics text ends with # EOF: {metrics}");
    lines.take("tensorboard --logdir runs/NAME/metrics"); // a server: python/tests reads the event files with TensorBoard's own reader
    main.ok(secs(240));
    let rows = std::fs::read_to_string(t.join("runs/main/metrics/episodes.csv")).unwrap_or_default();
    assert!(rows.lines().count() > 1, "the run trained: episodes.csv has rows\n{rows}");

    lines.take("deploy/test.sh"); // this test runs inside it
    let l = lines.take("deploy/launch.sh --actors 2 --duration 1800");
    run(t, &small(&l, &[("--duration 1800", &format!("--duration 15 --run-dir {runs}laptop"))]), 240);
    let before = crate::util::last_update(&t.join("runs/main"));
    let l = lines.take("deploy/launch.sh --resume runs/20261214-220000");
    run(t, &small(&l, &[("runs/20261214-220000", &format!("{runs}main --duration 15"))]), 240);
    let after = crate::util::last_update(&t.join("runs/main"));
    assert!(after >= before, "a resumed run continues its update count: {before} -> {after}");
    let l = lines.take("target/release/plot --run-dir runs/NAME");
    run(t, &small(&l, &[("runs/NAME", "runs/main --baseline-episodes 2")]), 300);
    assert!(t.join("runs/main/figures/learning_curve.svg").exists());

    let l = lines.take("target/release/actor evaluate --run-dir runs/NAME");
    let out = run(t, &small(&l, &[("runs/NAME", "runs/main --trials 2")]), 300);
    assert!(out.contains("greedy"), "{out}");
    let l = lines.take("target/release/actor evaluate --checkpoint models/NAME --json --out DIR");
    let shipped = repo().join("models/dev/d42-P-s103/checkpoints/ckpt-000000043190");
    let out = run(t, &small(&l, &[("models/NAME", &shipped.display().to_string()), ("DIR", "eval --trials 2")]), 300);
    let v: serde_json::Value = serde_json::from_str(&out).unwrap_or_else(|e| panic!("{e}: {out}"));
    assert!(v["policies"]["rl"]["mean_return"].is_f64(), "{v}");
    std::process::Command::new("cp").args(["-a", "runs/main", "runs/other"]).current_dir(t).status().unwrap();
    let l = lines.take("target/release/report --run-dir runs/A --compare runs/B --compare runs/C");
    run(t, &small(&l, &[("runs/A", "runs/main"), ("runs/B", "runs/laptop"), ("runs/C", "runs/other --trials 2")]), 600);
    assert!(t.join("runs/main/report/report.md").exists());
    let l = lines.take("target/release/actor curve --run-dir runs/NAME --points 12");
    run(t, &small(&l, &[("runs/NAME", "runs/main --trials 2")]), 300);
    lines.take("pip install ./python"); // deploy/test.sh installs the package so and runs python/tests
}

/// The paper preset's launch line, for a few seconds.
#[test]
fn readme_paper_preset_line_runs_as_written() {
    let mut part = Part::new("paper");
    let t = part.dir.path();
    let lines = &mut part.lines;
    let l = lines.take("deploy/launch.sh --preset paper --actors 8");
    let run_dir = t.join("runs/paper");
    run(t, &small(&l, &[("--actors 8", &format!("--actors 8 --run-dir {} --duration 5", run_dir.display()))]), 300);
    assert!(run_dir.join("config.toml").exists());
    std::fs::remove_dir_all(run_dir).unwrap(); // its final checkpoint is 2.5 GB
}

/// Several hosts, on loopback instead of the README's 10.0.0.1, two remote actors instead of 16.
#[test]
fn readme_several_hosts_lines_run_as_written() {
    let mut part = Part::new("hosts");
    let (t, runs) = (part.dir.path(), part.runs());
    let lines = &mut part.lines;
    let l = lines.take(
        "target/release/bridge make-secrets --dir secrets --learner learner --learner-name 10.0.0.1 --actor node-a --actor node-b",
    );
    run(t, &small(&l, &[("10.0.0.1", "127.0.0.1")]), 60);
    let at = format!("127.0.0.1:{}", free_port());
    let secrets = [("secrets/", format!("{}/secrets/", t.display()))];
    let l = lines.take(
        "deploy/launch.sh --role learner-host --listen tls/10.0.0.1:7447 --host learner --actors 2 --run-dir runs/big \
         --set transport.tls_ca=secrets/ca.pem --set 'transport.tls_cert=secrets/{host}.pem' \
         --set 'transport.tls_key=secrets/{host}.key' --set transport.dictionary_file=secrets/users.txt",
    );
    let big = format!("{runs}big --duration 150");
    let mut subs = vec![("10.0.0.1:7447", at.as_str()), ("runs/big", big.as_str())];
    subs.extend(secrets.iter().map(|(a, b)| (*a, b.as_str())));
    let learner_host = Shell::start(t, &small(&l, &subs));
    wait_for("the learner host's bridge", secs(180), || t.join("runs/big/ready/bridge").exists());
    let l = lines.take(
        "deploy/launch.sh --role actor-host --connect tls/10.0.0.1:7447 --host node-a --actors 16 --run-dir runs/big-actors \
         --set transport.tls_ca=secrets/ca.pem --set 'transport.tls_cert=secrets/{host}.pem' \
         --set 'transport.tls_key=secrets/{host}.key' --set 'transport.password_file=secrets/{host}.password'",
    );
    let big_actors = format!("{runs}big-actors --duration 150");
    let mut subs =
        vec![("10.0.0.1:7447", at.as_str()), ("--actors 16", "--actors 2"), ("runs/big-actors", big_actors.as_str())];
    subs.extend(secrets.iter().map(|(a, b)| (*a, b.as_str())));
    let actor_host = Shell::start(t, &small(&l, &subs));
    wait_for("node-a's transitions in the learner host's replay", secs(180), || {
        let out = Command::new(bin("replay"))
            .args(["stats", "--json", "--run-dir"])
            .arg(t.join("runs/big"))
            .output()
            .unwrap();
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap_or_default();
        v["hosts"]
            .as_array()
            .is_some_and(|h| h.iter().any(|h| h["host"] == "node-a" && h["inserts"].as_u64() > Some(0)))
    });
    drop(actor_host);
    drop(learner_host);
}

/// The supervised benchmarks (one epoch each), the discriminator (a little data, one epoch, then a
/// run that uses it) and the config tool.
#[test]
fn readme_benchmark_discriminator_and_config_lines_run_as_written() {
    let mut part = Part::new("benchmarks");
    let (t, runs) = (part.dir.path(), part.runs());
    let lines = &mut part.lines;
    for l in [
        "target/release/supervised gen-dataset --task classification --out data/prim-cls --per-class 100 --seed 1",
        "target/release/supervised gen-dataset --task segmentation --out data/prim-seg --per-class 100 --seed 1",
    ] {
        run(t, &small(&lines.take(l), &[]), 120);
    }
    let l = lines.take(
        "target/release/supervised train --task classification --net classif-css-classif --data data/prim-cls --out runs/cls-css --epochs 15 --json",
    );
    run(t, &small(&l, &[("--epochs 15", "--epochs 1")]), 300);
    let l = lines.take(
        "target/release/supervised train --task segmentation --net encdec-css-segm --data data/prim-seg --out runs/seg-encdec --epochs 10",
    );
    run(t, &small(&l, &[("--epochs 10", "--epochs 1")]), 300);
    let l = lines.take("target/release/supervised table runs/*/result.json --out table.md");
    run(t, &small(&l, &[]), 60);
    assert!(std::fs::read_to_string(t.join("table.md")).unwrap().contains("classif-css-classif"));

    for (l, out) in [
        ("target/release/actor collect --episodes 400 --steps 100 --seed 1 --out data/disc-train", "data/disc-train"),
        ("target/release/actor collect --episodes 400 --steps 100 --seed 2 --out data/disc-val", "data/disc-val"),
    ] {
        run(t, &small(&lines.take(l), &[("--episodes 400 --steps 100", "--episodes 4 --steps 40")]), 300);
        assert!(t.join(out).join("manifest.json").exists());
    }
    let l = lines.take(
        "target/release/supervised train-discriminator --data data/disc-train --val data/disc-val --out runs/discriminator \
         --epochs 6 --stride 4 --val-stride 4 --threads 1 --json",
    );
    run(t, &small(&l, &[("--epochs 6", "--epochs 1")]), 600);
    let l = lines.take("target/release/actor inspect-discriminator --checkpoint runs/discriminator --episodes 10 --save-ply runs/discriminator/ply");
    run(t, &small(&l, &[("--episodes 10", "--episodes 1")]), 300);
    let l = lines.take(
        "deploy/launch.sh --actors 2 --set reward.labels=discriminator --set reward.discriminator=$PWD/runs/discriminator",
    );
    run(t, &small(&l, &[("--actors 2", &format!("--actors 2 --run-dir {runs}disc --duration 15"))]), 240);
    assert!(std::fs::read_to_string(t.join("runs/disc/metrics/episodes.csv")).unwrap().lines().count() > 1);

    let l = lines.take("target/release/learner config --preset paper --print");
    assert!(run(t, &small(&l, &[]), 60).contains("[rainbow]"));
    let l = lines.take("target/release/learner config --set rainbow.lr=-1");
    let (ok, out) = Shell::start(t, &small(&l, &[])).finish(secs(60));
    assert!(!ok && out.contains("rainbow.lr: must be > 0"), "an invalid config is refused, naming the field:\n{out}");
}
