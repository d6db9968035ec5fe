//! Integration tests: replay. Real processes through iceoryx2: the `replay` server, two publisher
//! processes (one SIGKILLed midway and restarted) and a sampler, 10^5 transitions, every one
//! accounted for.

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc::{Receiver, channel};
use std::time::{Duration, Instant};

use crate::util::{bin, unique};

/// Children killed on drop (test failure included).
struct Procs(Vec<Child>);

impl Drop for Procs {
    fn drop(&mut self) {
        for c in &mut self.0 {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// Starts `replay <args>` with piped stdout; returns the child's index and a line receiver.
fn start(procs: &mut Procs, args: &[String]) -> (usize, Receiver<String>) {
    let mut c = Command::new(bin("replay"))
        .args(args)
        .env("RUST_LOG", "warn")
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("spawn replay");
    let out = c.stdout.take().expect("stdout");
    let (tx, rx) = channel();
    std::thread::spawn(move || {
        for line in BufReader::new(out).lines().map_while(Result::ok) {
            if tx.send(line).is_err() {
                break;
            }
        }
    });
    procs.0.push(c);
    (procs.0.len() - 1, rx)
}

/// Starts `replay serve` on the run directory `rd` with `--set` overrides `sets`; returns once it
/// is ready, with the child's index and its line receiver.
fn serve(procs: &mut Procs, rd: &str, sets: &[String]) -> (usize, Receiver<String>) {
    let mut args = vec!["serve".to_string(), "--run-dir".into(), rd.to_string()];
    for s in sets {
        args.push("--set".into());
        args.push(s.clone());
    }
    let (server, out) = start(procs, &args);
    wait_line(&out, "replay: ready", Duration::from_secs(30));
    (server, out)
}

/// Waits for a line starting with `prefix`; returns it.
fn wait_line(rx: &Receiver<String>, prefix: &str, within: Duration) -> String {
    let end = Instant::now() + within;
    loop {
        let left = end.saturating_duration_since(Instant::now());
        match rx.recv_timeout(left) {
            Ok(l) if l.starts_with(prefix) => return l,
            Ok(_) => {}
            Err(e) => panic!("no line starting with '{prefix}' within {within:?}: {e}"),
        }
    }
}

fn wait_exit(procs: &mut Procs, i: usize, within: Duration) -> std::process::ExitStatus {
    let end = Instant::now() + within;
    loop {
        if let Some(s) = procs.0[i].try_wait().expect("wait") {
            return s;
        }
        assert!(Instant::now() < end, "process {i} did not exit within {within:?}");
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn field(line: &str, key: &str) -> u64 {
    line.split_whitespace()
        .find_map(|w| w.strip_prefix(&format!("{key}=")))
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no {key}= in '{line}'"))
}

#[test]
fn multi_process_sigkill_every_transition_accounted_for() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let run_dir = tmp.path().join(unique("replay-mp"));
    let rd = run_dir.to_string_lossy().to_string();
    let prefix = unique("ps-test").replace('.', "_");
    let mut procs = Procs(Vec::new());
    let sets = [
        "cloud.max_points=64".to_string(),
        "network.stage_points=[64, 16, 4]".into(),
        "replay.capacity=20000".into(),
        "replay.min_size=64".into(),
        "replay.samples_per_insert=0".into(),
        "replay.deadline_ms=5000".into(),
        format!("replay.service_prefix=\"{prefix}\""),
    ];
    let (server, server_out) = serve(&mut procs, &rd, &sets);
    let run = |extra: &[&str]| -> Vec<String> {
        let mut v: Vec<String> = extra.iter().map(|s| s.to_string()).collect();
        v.insert(1, "--run-dir".into());
        v.insert(2, rd.clone());
        v
    };
    const PER: u64 = 50_000;
    // Publisher A: actor 0, 50 000 transitions, every 1000th has a NaN return (rejected).
    let (a, a_out) = start(
        &mut procs,
        &run(&[
            "publish",
            "--actor-id",
            "0",
            "--count",
            "50000",
            "--bad-every",
            "1000",
            "--progress-every",
            "5000",
            "--pace-us",
            "20",
            "--deadline-s",
            "90",
        ]),
    );
    // Publisher B: actor 1, paced so it is still running when it is killed.
    let (b1, b1_out) = start(
        &mut procs,
        &run(&[
            "publish",
            "--actor-id",
            "1",
            "--count",
            "50000",
            "--progress-every",
            "1000",
            "--pace-us",
            "20",
            "--deadline-s",
            "90",
        ]),
    );
    // The sampler: batches of 32 with priority updates while the publishers run.
    let (smp, smp_out) =
        start(&mut procs, &run(&["sample", "--batch", "32", "--batches", "300", "--deadline-s", "90"]));
    // Kill B with SIGKILL once it has sent 10 000 (and keep the last count it reported).
    let mut reported = 0u64;
    while reported < 10_000 {
        let l = wait_line(&b1_out, "sent ", Duration::from_secs(60));
        reported = l["sent ".len()..].parse().expect("count");
    }
    // SAFETY: sending a signal to our own child.
    unsafe { libc::kill(procs.0[b1].id() as i32, libc::SIGKILL) };
    let st = wait_exit(&mut procs, b1, Duration::from_secs(10));
    assert!(!st.success());
    // Any count it printed after the one we read is a lower bound too.
    while let Ok(l) = b1_out.try_recv() {
        if let Some(n) = l.strip_prefix("sent ") {
            reported = n.parse().expect("count");
        }
    }
    // Restart actor 1 (same id, new process) for the rest.
    let rest = PER - reported;
    let (b2, b2_out) = start(
        &mut procs,
        &run(&[
            "publish",
            "--actor-id",
            "1",
            "--count",
            &rest.to_string(),
            "--progress-every",
            "0",
            "--deadline-s",
            "90",
        ]),
    );
    let a_done = wait_line(&a_out, "done", Duration::from_secs(90));
    let b2_done = wait_line(&b2_out, "done", Duration::from_secs(90));
    let s_done = wait_line(&smp_out, "done", Duration::from_secs(90));
    for i in [a, b2, smp] {
        assert!(wait_exit(&mut procs, i, Duration::from_secs(30)).success(), "process {i} failed");
    }
    assert_eq!(field(&a_done, "sent"), PER);
    assert_eq!(field(&a_done, "bad"), 50);
    assert_eq!(field(&b2_done, "sent"), rest);
    assert_eq!(field(&s_done, "batches"), 300);

    // Ask the running server (another process, as a user would from another terminal). Its stats
    // are refreshed every 100 ms: wait until they include the flushed publishers' last messages.
    let stats = || -> serde_json::Value {
        let out = Command::new(bin("replay")).args(["stats", "--json", "--run-dir", &rd]).output().expect("stats");
        assert!(out.status.success(), "stats failed: {}", String::from_utf8_lossy(&out.stderr));
        serde_json::from_slice(&out.stdout).expect("stats json")
    };
    let settle = Instant::now() + Duration::from_secs(10);
    let mut s = stats();
    while s["actors"]["1"]["received_this_incarnation"].as_u64() != Some(rest)
        || s["actors"]["0"]["inserts"].as_u64().unwrap_or(0) + s["actors"]["0"]["rejected"].as_u64().unwrap_or(0) < PER
    {
        if Instant::now() > settle {
            break; // the assertions below report what is missing
        }
        std::thread::sleep(Duration::from_millis(50));
        s = stats();
    }
    let a0 = &s["actors"]["0"];
    let a1 = &s["actors"]["1"];
    let num = |v: &serde_json::Value| v.as_u64().unwrap_or_else(|| panic!("not a number: {v}"));
    // Actor 0: every transition stored or counted as rejected, nothing lost, nothing invented.
    assert_eq!(num(&a0["inserts"]) + num(&a0["rejected"]), PER);
    assert_eq!(num(&a0["rejected"]), 50);
    assert_eq!((num(&a0["gaps"]), num(&a0["restarts"])), (0, 0));
    // Actor 1: the killed process's transitions up to its last report all arrived (no hole
    // inside a stream), the restart is a new stream, and everything after it arrived.
    assert_eq!(num(&a1["restarts"]), 1);
    assert_eq!(num(&a1["gaps"]), 0);
    assert_eq!(num(&a1["rejected"]), 0);
    assert_eq!(num(&a1["received_this_incarnation"]), rest);
    let from_killed = num(&a1["inserts"]) - rest;
    assert!(
        from_killed >= reported && from_killed <= PER,
        "killed publisher: {from_killed} received, {reported} reported"
    );
    // Server-wide: stored + rejected = everything received.
    let rejected: u64 = s["rejected"].as_object().expect("rejected").values().map(num).sum();
    assert_eq!(rejected, 50);
    assert_eq!(num(&s["inserts_total"]), num(&a0["inserts"]) + num(&a1["inserts"]));
    assert_eq!(num(&s["size"]), 20_000, "capacity reached, FIFO eviction");
    assert!(num(&s["sampled_total"]) >= 300 * 32);
    assert!(num(&s["updates_applied"]) + num(&s["updates_dropped"]) >= 299 * 32);

    // Metrics endpoint and clean shutdown (SIGTERM: snapshot, exit 0).
    let addr = std::fs::read_to_string(run_dir.join("replay/endpoint")).expect("endpoint");
    let metrics =
        replay::metrics::http(addr.trim(), "GET", "/metrics", Duration::from_secs(5), None).expect("GET /metrics");
    // OpenMetrics: levels are gauges, what only grows is a counter exposed as `*_total`.
    assert!(metrics.contains("# TYPE pointseek_replay_size gauge\npointseek_replay_size 20000"), "{metrics}");
    assert!(metrics.contains("# TYPE pointseek_replay_inserts counter\npointseek_replay_inserts_total "), "{metrics}");
    assert!(metrics.contains("pointseek_replay_rejected_total{reason=\"non_finite\"} 50"), "{metrics}");
    assert!(metrics.ends_with("# EOF\n"), "{metrics}");
    assert!(replay::metrics::http(addr.trim(), "GET", "/nothing", Duration::from_secs(5), None).is_err());
    // SAFETY: signalling our own child.
    unsafe { libc::kill(procs.0[server].id() as i32, libc::SIGTERM) };
    let stopped = wait_line(&server_out, "replay: stopped", Duration::from_secs(30));
    assert!(wait_exit(&mut procs, server, Duration::from_secs(30)).success());
    assert_eq!(field(&stopped, "size"), 20_000);
    // The shutdown snapshot holds the whole table.
    let newest =
        replay::store::SnapshotStore::new(&run_dir.join("replay"), 1).list().into_iter().next().expect("a snapshot");
    assert_eq!(replay::store::SnapshotStore::read_dir(&newest).unwrap().0.size, 20_000);
    assert!(!run_dir.join("replay/endpoint").exists());
    // The SIGKILLed publisher's iceoryx2 resources: removed when later nodes were created.
    let (_, failed) = transport::cleanup_dead_nodes().expect("cleanup");
    assert_eq!(failed, 0);
}

#[test]
fn snapshot_from_another_config_is_refused_with_a_diff() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let run_dir = tmp.path().join(unique("replay-snap"));
    let rd = run_dir.to_string_lossy().to_string();
    let prefix = unique("ps-snap");
    let mut procs = Procs(Vec::new());
    let base = |cap: &str| {
        vec![
            "serve".to_string(),
            "--run-dir".into(),
            rd.clone(),
            "--set".into(),
            format!("replay.capacity={cap}"),
            "--set".into(),
            format!("replay.service_prefix=\"{prefix}\""),
            "--set".into(),
            "replay.samples_per_insert=0".into(),
        ]
    };
    let (srv, out) = start(&mut procs, &base("5000"));
    wait_line(&out, "replay: ready", Duration::from_secs(30));
    let (p, p_out) = start(
        &mut procs,
        &[
            "publish".into(),
            "--run-dir".into(),
            rd.clone(),
            "--actor-id".into(),
            "0".into(),
            "--count".into(),
            "1500".into(),
            "--progress-every".into(),
            "0".into(),
        ],
    );
    wait_line(&p_out, "done", Duration::from_secs(60));
    assert!(wait_exit(&mut procs, p, Duration::from_secs(10)).success());
    // SAFETY: signalling our own child.
    unsafe { libc::kill(procs.0[srv].id() as i32, libc::SIGTERM) };
    assert!(wait_exit(&mut procs, srv, Duration::from_secs(30)).success());
    // Change the capacity in the run's config and try to restore: refused, naming the field.
    let cfg_path = run_dir.join("config.toml");
    let text = std::fs::read_to_string(&cfg_path).unwrap().replace("capacity = 5000", "capacity = 6000");
    std::fs::write(&cfg_path, text).unwrap();
    let o = Command::new(bin("replay"))
        .args(["serve", "--restore", "--run-dir", &rd])
        .env("RUST_BACKTRACE", "0")
        .output()
        .expect("serve");
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("replay.capacity: snapshot 5000, config 6000"), "{err}");
}

/// `POST /snapshot` (issue 29): refused without the run's token (kept 0600 in the run directory),
/// written by the background writer so inserts go on during the write (measured: the inserts
/// counter moves while the request is in flight), and rate-limited (429).
#[test]
fn snapshot_requests_need_the_token_are_rate_limited_and_leave_inserts_running() {
    use std::os::unix::fs::PermissionsExt;
    let tmp = tempfile::tempdir().expect("tempdir");
    let run_dir = tmp.path().join(unique("replay-snapreq"));
    let rd = run_dir.to_string_lossy().to_string();
    let prefix = unique("ps-snap").replace('.', "_");
    let mut procs = Procs(Vec::new());
    // A table big enough that its write takes a while: 40 000 full clouds of 512 points.
    let sets = [
        "cloud.max_points=512".to_string(),
        "replay.capacity=40000".into(),
        "replay.min_size=64".into(),
        "replay.samples_per_insert=0".into(),
        "replay.snapshot_interval_s=0".into(),
        "replay.snapshot_request_interval_s=30".into(),
        "replay.snapshot_on_shutdown=false".into(),
        format!("replay.service_prefix=\"{prefix}\""),
    ];
    let _server = serve(&mut procs, &rd, &sets);
    let pubargs: Vec<String> = [
        "publish",
        "--run-dir",
        &rd,
        "--actor-id",
        "0",
        "--count",
        "10000000",
        "--full",
        "--progress-every",
        "1000000",
        "--deadline-s",
        "240",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    let _publisher = start(&mut procs, &pubargs);
    let addr = std::fs::read_to_string(run_dir.join("replay/endpoint")).expect("endpoint").trim().to_string();
    let stats = || -> serde_json::Value {
        let body = replay::metrics::http(&addr, "GET", "/stats.json", Duration::from_secs(5), None).expect("stats");
        serde_json::from_str(&body).expect("json")
    };
    let inserts = |s: &serde_json::Value| s["inserts_total"].as_u64().expect("inserts_total");
    let full = Instant::now() + Duration::from_secs(180);
    while stats()["size"].as_u64() < Some(40_000) {
        assert!(Instant::now() < full, "the table did not fill: {}", stats());
        std::thread::sleep(Duration::from_millis(100));
    }
    let token_path = replay::metrics::snapshot_token_path(&run_dir);
    let mode = std::fs::metadata(&token_path).expect("token file").permissions().mode() & 0o777;
    assert_eq!(mode, 0o600, "token mode {mode:o}");
    let token = std::fs::read_to_string(&token_path).unwrap().trim().to_string();
    let post =
        |bearer: Option<&str>| replay::metrics::http(&addr, "POST", "/snapshot", Duration::from_secs(300), bearer);
    for bad in [None, Some("0123456789abcdef0123456789abcdef"), Some("")] {
        let err = post(bad).expect_err("a snapshot without the token").to_string();
        assert!(err.contains("HTTP 401"), "{bad:?}: {err}");
    }
    assert!(replay::store::SnapshotStore::new(&run_dir.join("replay"), 2).list().is_empty(), "a refused request wrote");
    // With the token: sample the inserts counter while the request is in flight.
    let done = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let epoch = Instant::now();
    let sampler = {
        let (done, addr) = (done.clone(), addr.clone());
        std::thread::spawn(move || {
            let mut v = Vec::new();
            let t0 = epoch;
            while !done.load(std::sync::atomic::Ordering::SeqCst) {
                if let Ok(b) = replay::metrics::http(&addr, "GET", "/stats.json", Duration::from_secs(5), None) {
                    let s: serde_json::Value = serde_json::from_str(&b).unwrap();
                    v.push((t0.elapsed().as_secs_f64(), s["inserts_total"].as_u64().unwrap()));
                }
                std::thread::sleep(Duration::from_millis(10));
            }
            v
        })
    };
    // Measure once inserts are flowing and the sampler has its first value.
    let first = inserts(&stats());
    let flowing = Instant::now() + Duration::from_secs(60);
    while inserts(&stats()) <= first {
        assert!(Instant::now() < flowing, "no inserts before the request");
        std::thread::sleep(Duration::from_millis(10));
    }
    let before = inserts(&stats());
    let t_req = Instant::now();
    let r0 = t_req.duration_since(epoch).as_secs_f64();
    let path = post(Some(&token)).expect("a snapshot with the token");
    let took = t_req.elapsed().as_secs_f64();
    let after = inserts(&stats());
    done.store(true, std::sync::atomic::Ordering::SeqCst);
    let samples = sampler.join().unwrap();
    assert!(std::path::Path::new(path.trim()).is_dir(), "{path}");
    // The counter's value a tenth and nine tenths into the request: a write on the serving thread
    // freezes it for the whole write (stats are published by that thread).
    let at = |frac: f64| {
        let t = r0 + frac * took;
        samples.iter().rev().find(|(ts, _)| *ts <= t).map(|&(_, n)| n).unwrap_or(before)
    };
    eprintln!(
        "snapshot request took {took:.2} s; inserts {before} before, {} at 10 %, {} at 90 %, {after} after",
        at(0.1),
        at(0.9)
    );
    assert!(took > 0.05, "the write was too quick to tell ({took} s)");
    assert!(at(0.9) > at(0.1), "no inserts while the snapshot was written: {samples:?}");
    // A second request at once is refused with 429 (one per replay.snapshot_request_interval_s).
    let err = post(Some(&token)).expect_err("a second request within the interval").to_string();
    assert!(err.contains("HTTP 429"), "{err}");
    assert_eq!(replay::store::SnapshotStore::new(&run_dir.join("replay"), 2).list().len(), 1);
}

/// Files under `dir` (recursively) whose bytes contain `needle`.
fn files_naming(dir: &std::path::Path, needle: &str) -> Vec<std::path::PathBuf> {
    let mut out = Vec::new();
    let Ok(entries) = std::fs::read_dir(dir) else { return out };
    for e in entries.flatten() {
        let p = e.path();
        if p.is_dir() {
            out.extend(files_naming(&p, needle));
        } else if std::fs::read(&p).is_ok_and(|b| b.windows(needle.len()).any(|w| w == needle.as_bytes())) {
            out.push(p);
        }
    }
    out
}

/// Issue 45 item 7: iceoryx2's default root `/tmp/iceoryx2/` is one directory for every user of
/// a node (0750, made by whoever came first). pointseek's services now live under the user's own
/// root (`/tmp/iceoryx2-<uid>/`, 0700), with a per-user `/dev/shm` prefix; a root that is a link,
/// or that belongs to someone else, is refused rather than used; one of ours that is too open
/// is tightened.
#[test]
fn iceoryx2_services_live_under_the_users_own_root() {
    use std::os::unix::fs::{MetadataExt, PermissionsExt};
    let c = common::config::Config::resolve(common::config::Preset::Cpu, None, &[]).unwrap();
    let prefix = format!("pointseek-test/{}", unique("root"));
    let ipc = transport::Ipc::new(&prefix, &c.replay, c.cloud.max_points);
    let server = transport::Transport::server_end(&ipc).unwrap();
    let root = transport::user_root();
    // SAFETY: geteuid has no preconditions.
    let uid = unsafe { libc::geteuid() };
    assert_eq!(root, std::path::PathBuf::from(format!("/tmp/iceoryx2-{uid}")));
    let meta = std::fs::symlink_metadata(&root).unwrap();
    assert!(meta.is_dir());
    assert_eq!(meta.uid(), uid);
    assert_eq!(meta.permissions().mode() & 0o777, 0o700, "{}", root.display());
    let ours = files_naming(&root.join("services"), &prefix);
    assert!(!ours.is_empty(), "no service record of {prefix} under {}", root.display());
    let shared = files_naming(std::path::Path::new("/tmp/iceoryx2/services"), &prefix);
    assert!(shared.is_empty(), "service records in the shared root: {shared:?}");
    let shm: Vec<_> = std::fs::read_dir("/dev/shm")
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with("iox2_"))
        .collect();
    assert!(shm.iter().any(|n| n.starts_with(&format!("iox2_{uid}_"))), "no segment with this user's prefix: {shm:?}");
    drop(server);

    let tmp = tempfile::tempdir().unwrap();
    // Ours but too open: tightened.
    let open = tmp.path().join("open");
    std::fs::create_dir(&open).unwrap();
    std::fs::set_permissions(&open, std::fs::Permissions::from_mode(0o755)).unwrap();
    transport::ensure_private_dir(&open, uid).unwrap();
    assert_eq!(std::fs::metadata(&open).unwrap().permissions().mode() & 0o777, 0o700);
    // A link to a directory of ours: refused.
    let link = tmp.path().join("link");
    std::os::unix::fs::symlink(&open, &link).unwrap();
    let e = transport::ensure_private_dir(&link, uid).unwrap_err().to_string();
    assert!(e.contains("not a directory") && e.contains("link"), "{e}");
    // Somebody else's (made by another user before us): refused, and left as it was.
    if uid == 0 {
        let theirs = tmp.path().join("theirs");
        std::fs::create_dir(&theirs).unwrap();
        std::fs::set_permissions(&theirs, std::fs::Permissions::from_mode(0o777)).unwrap();
        std::os::unix::fs::chown(&theirs, Some(65534), Some(65534)).unwrap();
        let e = transport::ensure_private_dir(&theirs, uid).unwrap_err().to_string();
        assert!(e.contains("belongs to uid 65534") && e.contains(&*theirs.to_string_lossy()), "{e}");
        assert_eq!(std::fs::metadata(&theirs).unwrap().permissions().mode() & 0o777, 0o777);
    } else {
        let e = transport::ensure_private_dir(std::path::Path::new("/"), uid).unwrap_err().to_string();
        assert!(e.contains("belongs to uid 0"), "{e}");
    }
}

/// Resident memory of process `pid` in bytes, and its thread count.
fn rss_and_threads(pid: u32) -> (u64, usize) {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_default();
    let field = |name: &str| {
        status
            .lines()
            .find_map(|l| l.strip_prefix(name))
            .and_then(|v| v.split_whitespace().next())
            .and_then(|v| v.parse::<u64>().ok())
            .unwrap_or(0)
    };
    (field("VmRSS:") * 1024, field("Threads:") as usize)
}

/// Issue 45 item 7: the stats endpoint (tiny_http as shipped) had no read timeout, grew a header
/// line without limit and started a thread per pending connection, so `head -c 1G /dev/zero | nc
/// 127.0.0.1 PORT` grew the server by as much. A real `replay serve` under a bounded loopback
/// flood for 12 s (16 connections each pushing an endless header line, reconnecting when cut;
/// 200 connections that open and send nothing, reopened when closed) grows by less than 64 MiB,
/// keeps its thread count, answers every scrape during the flood, and answers at once after it.
#[test]
fn the_stats_endpoint_survives_a_loopback_flood() {
    use std::io::{Read, Write};
    use std::net::TcpStream;
    use std::sync::Arc;
    use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
    let tmp = tempfile::tempdir().expect("tempdir");
    let run_dir = tmp.path().join(unique("replay-flood"));
    let rd = run_dir.to_string_lossy().to_string();
    let prefix = unique("ps-flood").replace('.', "_");
    let mut procs = Procs(Vec::new());
    let sets = [
        "replay.snapshot_interval_s=0".to_string(),
        "replay.snapshot_on_shutdown=false".into(),
        format!("replay.service_prefix=\"{prefix}\""),
    ];
    let (srv, _out) = serve(&mut procs, &rd, &sets);
    let pid = procs.0[srv].id();
    let addr = std::fs::read_to_string(run_dir.join("replay/endpoint")).expect("endpoint").trim().to_string();
    let scrape = |within: Duration| -> Result<Duration, String> {
        let t = Instant::now();
        let body = replay::metrics::http(&addr, "GET", "/metrics", within, None).map_err(|e| e.to_string())?;
        if !body.contains("# EOF") {
            return Err(format!("not OpenMetrics: {body:.80}"));
        }
        Ok(t.elapsed())
    };
    for _ in 0..5 {
        scrape(Duration::from_secs(5)).expect("a scrape before the flood");
    }
    let (rss0, threads0) = rss_and_threads(pid);
    let stop = Arc::new(AtomicBool::new(false));
    let offered = Arc::new(AtomicU64::new(0));
    let mut attackers = Vec::new();
    let sock: std::net::SocketAddr = addr.parse().expect("endpoint address");
    for _ in 0..16 {
        let (stop, offered, addr) = (stop.clone(), offered.clone(), sock);
        attackers.push(std::thread::spawn(move || {
            let chunk = vec![b'a'; 64 * 1024];
            while !stop.load(Ordering::SeqCst) {
                let Ok(mut s) = TcpStream::connect_timeout(&addr, Duration::from_millis(200)) else {
                    std::thread::sleep(Duration::from_millis(5));
                    continue;
                };
                let _ = s.set_write_timeout(Some(Duration::from_millis(500)));
                if s.write_all(b"GET /metrics HTTP/1.1\r\nHost: x\r\nX-Flood: ").is_err() {
                    continue;
                }
                // At most 64 MiB per connection, until the server cuts it or the flood ends.
                for _ in 0..1024 {
                    if stop.load(Ordering::SeqCst) || s.write_all(&chunk).is_err() {
                        break;
                    }
                    offered.fetch_add(chunk.len() as u64, Ordering::Relaxed);
                }
            }
        }));
    }
    {
        let (stop, addr) = (stop.clone(), sock);
        attackers.push(std::thread::spawn(move || {
            let mut held: Vec<TcpStream> = Vec::new();
            while !stop.load(Ordering::SeqCst) {
                // Drop the ones the server closed (a read of 0 bytes or a reset), reopen to 200.
                held.retain_mut(|s| {
                    let _ = s.set_nonblocking(true);
                    let mut b = [0u8; 512];
                    match s.read(&mut b) {
                        // Closed (0 bytes), or answered (a timeout reply): done with it.
                        Ok(_n) => false,
                        Err(e) => e.kind() == std::io::ErrorKind::WouldBlock,
                    }
                });
                while held.len() < 200 {
                    match TcpStream::connect_timeout(&addr, Duration::from_millis(200)) {
                        Ok(s) => held.push(s),
                        Err(_) => break,
                    }
                }
                std::thread::sleep(Duration::from_millis(50));
            }
        }));
    }
    let flood_end = Instant::now() + Duration::from_secs(12);
    let (mut during, mut rss_max, mut threads_max) = (Vec::new(), rss0, threads0);
    while Instant::now() < flood_end {
        match scrape(Duration::from_secs(30)) {
            Ok(d) => during.push(d),
            Err(e) => panic!("a scrape during the flood failed after {} answered: {e}", during.len()),
        }
        let (r, t) = rss_and_threads(pid);
        (rss_max, threads_max) = (rss_max.max(r), threads_max.max(t));
        std::thread::sleep(Duration::from_millis(100));
    }
    let (r, t) = rss_and_threads(pid);
    (rss_max, threads_max) = (rss_max.max(r), threads_max.max(t));
    stop.store(true, Ordering::SeqCst);
    for a in attackers {
        a.join().unwrap();
    }
    let after: Vec<Duration> =
        (0..5).map(|_| scrape(Duration::from_secs(10)).expect("a scrape after the flood")).collect();
    during.sort();
    let ms = |d: &Duration| d.as_secs_f64() * 1e3;
    eprintln!(
        "flood: {:.0} MiB written by the header flood; rss {:.1} -> max {:.1} MiB; threads {threads0} -> max {threads_max}; \
         {} scrapes during: p50 {:.1} ms, max {:.1} ms; after: max {:.1} ms",
        offered.load(Ordering::Relaxed) as f64 / 1048576.0,
        rss0 as f64 / 1048576.0,
        rss_max as f64 / 1048576.0,
        during.len(),
        ms(&during[during.len() / 2]),
        ms(during.last().unwrap()),
        after.iter().map(ms).fold(0.0, f64::max),
    );
    assert!(!during.is_empty());
    assert!(rss_max < rss0 + 64 * 1024 * 1024, "the server grew from {rss0} to {rss_max} bytes");
    assert!(threads_max <= threads0 + 2, "threads {threads0} -> {threads_max}");
    assert!(after.iter().all(|d| *d < Duration::from_secs(1)), "after the flood: {after:?}");
}
