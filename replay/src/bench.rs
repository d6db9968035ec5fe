//! `replay bench`: inserts/s over iceoryx2 from 1, 2 and 4 publisher processes against a memcpy
//! of the same bytes (the ceiling, measured in the same run) and against the transport alone (one
//! publisher writing the same messages into iceoryx2, received by a bare loop: what the actor
//! client, the server and the table add), batch-sample latency over iceoryx2 at two table sizes,
//! and priority updates/s.

use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use common::config::{Config, Preset};
use common::run::RunDir;
use rand::SeedableRng;
use replay::Server;
use replay::state::ReplayState;
use serde::Serialize;
use transport::Ipc;
use transport::client::LearnerClient;

#[derive(Serialize)]
struct InsertRow {
    /// Points per cloud of this row's messages.
    points: usize,
    /// Bytes of one transition message (one inline cloud).
    message_bytes: usize,
    publishers: usize,
    /// How the publisher recognises observations it already sent: "key" (the adder's numbers, as
    /// actors send) or "content" (checksum and points, a producer without keys); "raw": the
    /// transport alone — each message written straight into iceoryx2 (no actor client, window or
    /// acknowledgements) and received by a bare loop that checks its header and copies it once
    /// (no server, no table), the floor of the per-message cost.
    recognised_by: &'static str,
    transitions: u64,
    inserts_per_second: f64,
    insert_fraction_of_memcpy: f64,
}

#[derive(Serialize)]
struct LatencyRow {
    items: u64,
    batch: usize,
    samples: usize,
    p50_us: f64,
    p99_us: f64,
}

#[derive(Serialize)]
struct Report {
    points: usize,
    message_bytes: usize,
    memcpy_messages_per_second: f64,
    memcpy_gib_per_second: f64,
    inserts: Vec<InsertRow>,
    sample_latency: Vec<LatencyRow>,
    priority_updates_per_second: f64,
}

fn config(points: usize, capacity: u64) -> Result<Config> {
    let sets = vec![
        format!("cloud.max_points={points}"),
        format!("network.stage_points=[{points}, {}, {}]", points.div_ceil(4), points.div_ceil(16)),
        format!("replay.capacity={capacity}"),
        "replay.min_size=512".into(),
        "replay.samples_per_insert=0".into(),
        "replay.max_batch_size=512".into(),
        "replay.queue_depth=256".into(),
        "replay.snapshot_on_shutdown=false".into(),
        "replay.deadline_ms=10000".into(),
    ];
    Ok(Config::resolve(Preset::Cpu, None, &sets)?)
}

/// memcpy of `len`-byte messages from a 64 MiB ring into another: messages per second.
fn memcpy_rate(len: usize) -> f64 {
    let ring = (64 << 20) / len;
    let src: Vec<u8> = (0..ring * len).map(|i| i as u8).collect();
    let mut dst = vec![0u8; ring * len];
    let mut n = 0usize;
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_millis(800) {
        for _ in 0..1024 {
            let i = n % ring;
            dst[i * len..(i + 1) * len].copy_from_slice(&src[i * len..(i + 1) * len]);
            n += 1;
        }
    }
    std::hint::black_box(&dst);
    n as f64 / t0.elapsed().as_secs_f64()
}

struct Children(Vec<std::process::Child>);

impl Drop for Children {
    fn drop(&mut self) {
        for c in &mut self.0 {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// How a row's publishers send: through the actor client recognising observations by key or by
/// content, or raw (the transport alone, see [`InsertRow::recognised_by`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Via {
    Key,
    Content,
    Raw,
}

impl Via {
    fn name(self) -> &'static str {
        match self {
            Via::Key => "key",
            Via::Content => "content",
            Via::Raw => "raw",
        }
    }
}

/// The receiving end of a raw row: takes `total` messages off the transport, checks each
/// header and copies each message once (as the server copies a new cloud once).
fn receive_raw(t: Ipc, total: u64, ready: std::sync::mpsc::Sender<()>) -> Result<u64> {
    use transport::{ServerEnd, Transport};
    let mut end = t.server_end()?;
    let _ = ready.send(());
    let mut scratch = vec![0u8; 1 << 20];
    let (mut got, mut bad) = (0u64, 0u64);
    let give_up = Instant::now() + Duration::from_secs(120);
    while got < total {
        let any = end.recv_transition(&mut |m| {
            if transport::wire::decode_transition(m).is_err() {
                bad += 1;
            }
            scratch[..m.len()].copy_from_slice(m);
            got += 1;
        })?;
        if !any {
            if Instant::now() > give_up {
                bail!("raw receiver: {got} of {total} messages within 120 s");
            }
            std::hint::spin_loop();
        }
    }
    std::hint::black_box(&scratch);
    if bad > 0 {
        bail!("raw receiver: {bad} of {got} messages did not decode");
    }
    Ok(got)
}

fn inserts(
    exe: &PathBuf,
    root: &std::path::Path,
    points: usize,
    publishers: usize,
    total: u64,
    via: Via,
) -> Result<f64> {
    let dir_path = root.join(format!("ins{publishers}-{points}-{}", via.name()));
    let cfg = config(points, total.max(1000))?;
    let dir = RunDir::create(&dir_path, &cfg)?;
    // The children derive the prefix from the run dir (unique per bench process and run).
    let t = Ipc::new(&dir.service_prefix(&cfg), &cfg.replay, points);
    let per = total / publishers as u64;
    let (server, receiver) = if via == Via::Raw {
        let (tx, rx) = std::sync::mpsc::channel();
        let h = std::thread::Builder::new()
            .name("raw-receiver".into())
            .spawn(move || receive_raw(t, per * publishers as u64, tx))?;
        rx.recv_timeout(Duration::from_secs(30)).context("the raw receiver did not start")?;
        (None, Some(h))
    } else {
        (Some(Server::spawn(&cfg, t, None)?), None)
    };
    let start_at = replay::state::now_ms() + 1500;
    let mut kids = Children(Vec::new());
    for a in 0..publishers {
        kids.0.push(
            Command::new(exe)
                .args(["publish", "--run-dir"])
                .arg(&dir_path)
                .args(["--actor-id", &a.to_string(), "--count", &per.to_string(), "--progress-every", "0", "--full"])
                .args(["--start-at-ms", &start_at.to_string(), "--deadline-s", "120"])
                .args(match via {
                    Via::Key => &[][..],
                    Via::Content => &["--by-content"][..],
                    Via::Raw => &["--raw"][..],
                })
                .stdout(Stdio::piped())
                .spawn()
                .context("spawning a publisher")?,
        );
    }
    let mut worst: f64 = 0.0;
    for c in kids.0.drain(..) {
        let out = c.wait_with_output()?;
        let text = String::from_utf8_lossy(&out.stdout);
        if !out.status.success() {
            bail!("publisher failed: {text}");
        }
        let el: f64 = text
            .split_whitespace()
            .find_map(|w| w.strip_prefix("elapsed_s="))
            .and_then(|v| v.parse().ok())
            .context("publisher printed no elapsed time")?;
        worst = worst.max(el);
    }
    let want = per * publishers as u64;
    let got = match (server, receiver) {
        (Some(server), _) => server.stop()?.table.counters().inserts,
        (None, Some(h)) => h.join().map_err(|_| anyhow::anyhow!("the raw receiver panicked"))??,
        (None, None) => unreachable!("a server or a receiver"),
    };
    if got != want {
        bail!("{} {got} of {want} transitions", if via == Via::Raw { "received" } else { "server stored" });
    }
    Ok(want as f64 / worst)
}

fn pct(v: &mut [f64], p: f64) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).expect("finite"));
    v[((v.len() as f64 - 1.0) * p).round() as usize]
}

fn sampling(root: &std::path::Path, points: usize, items: u64, rows: &mut Vec<LatencyRow>) -> Result<Option<f64>> {
    let cfg = config(points, items)?;
    let dir = RunDir::create(&root.join(format!("smp{items}")), &cfg)?;
    let t = Ipc::new(&dir.service_prefix(&cfg), &cfg.replay, points);
    let mut state = ReplayState::new(&cfg);
    state.table.fill_synthetic(items, 4096, &mut rand_chacha::ChaCha8Rng::seed_from_u64(1));
    state.limiter.on_insert(items);
    let server = Server::spawn_with_state(&cfg, t.clone(), state, None)?;
    let mut l = LearnerClient::new(&t, &cfg)?;
    // As the learner does: one batch whose buffers every sample reuses.
    let mut b = transport::wire::Batch::default();
    for (batch, n) in [(16usize, 2000usize), (512, 200)] {
        for _ in 0..10 {
            l.sample_into(&mut b, batch, Duration::from_secs(5))?;
        }
        let mut lat = Vec::with_capacity(n);
        for _ in 0..n {
            let t0 = Instant::now();
            l.sample_into(&mut b, batch, Duration::from_secs(5))?;
            lat.push(t0.elapsed().as_secs_f64() * 1e6);
            std::hint::black_box(&b);
        }
        rows.push(LatencyRow { items, batch, samples: n, p50_us: pct(&mut lat, 0.5), p99_us: pct(&mut lat, 0.99) });
    }
    // Priority updates: 512 per message, as fast as the server applies them.
    let keys = l.sample(512, Duration::from_secs(5))?.keys;
    let before = server.stats();
    let base = before.counts.updates_applied + before.counts.updates_dropped;
    let msgs = 4000u64;
    let t0 = Instant::now();
    let mut pr = vec![0.0f64; 512];
    for m in 0..msgs {
        for (i, p) in pr.iter_mut().enumerate() {
            *p = ((m as usize * 31 + i) % 97) as f64 * 0.01 + 0.01;
        }
        l.update_priorities(&keys, &pr)?;
    }
    let want = base + msgs * 512;
    let give_up = Instant::now() + Duration::from_secs(60);
    loop {
        let s = server.stats();
        if s.counts.updates_applied + s.counts.updates_dropped >= want {
            break;
        }
        if Instant::now() > give_up {
            bail!("priority updates not applied within 60 s");
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    let rate = (msgs * 512) as f64 / t0.elapsed().as_secs_f64();
    server.stop()?;
    Ok(Some(rate))
}

/// One part of the benchmark, to run alone (e.g. to profile it).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Phase {
    /// Inserts over iceoryx2 from publisher processes (and the memcpy ceiling).
    Inserts,
    /// Batch latency and priority updates.
    Sampling,
}

pub fn run(json: bool, quick: bool, points: usize, only: Option<Phase>) -> Result<()> {
    let exe = std::env::current_exe()?;
    let root = std::env::temp_dir().join(format!("pointseek-replay-bench-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    std::fs::create_dir_all(&root)?;
    let cleanup = scopeguard(root.clone());
    let len = transport::wire::transition_len(&[points as u32]);
    let memcpy = memcpy_rate(len);
    let total: u64 = if quick { 40_000 } else { 200_000 };
    let mut ins = Vec::new();
    let (do_inserts, do_sampling) = (only != Some(Phase::Sampling), only != Some(Phase::Inserts));
    let phases: &[(usize, Via)] =
        if do_inserts { &[(1, Via::Raw), (1, Via::Key), (2, Via::Key), (4, Via::Key), (1, Via::Content)] } else { &[] };
    for &(p, via) in phases {
        let r = inserts(&exe, &root, points, p, total, via)?;
        let recognised_by = via.name();
        ins.push(InsertRow {
            points,
            message_bytes: len,
            publishers: p,
            recognised_by,
            transitions: total / p as u64 * p as u64,
            inserts_per_second: r,
            insert_fraction_of_memcpy: r / memcpy,
        });
        if !json {
            eprintln!("inserts with {p} publisher(s), observations recognised by {recognised_by}: {r:.0}/s");
        }
    }
    // The paper preset's message size (cloud.max_points = 1620), one publisher, against its own memcpy.
    let paper_points = 1620;
    if do_inserts && points != paper_points {
        let plen = transport::wire::transition_len(&[paper_points as u32]);
        let pmem = memcpy_rate(plen);
        let ptotal = total / 2;
        let r = inserts(&exe, &root, paper_points, 1, ptotal, Via::Key)?;
        ins.push(InsertRow {
            points: paper_points,
            message_bytes: plen,
            publishers: 1,
            recognised_by: "key",
            transitions: ptotal,
            inserts_per_second: r,
            insert_fraction_of_memcpy: r / pmem,
        });
        if !json {
            eprintln!("inserts with 1 publisher at {paper_points} points: {r:.0}/s");
        }
    }
    let mut lat = Vec::new();
    let mut upd = 0.0;
    let sizes: &[u64] = match (do_sampling, quick) {
        (false, _) => &[],
        (true, true) => &[10_000, 100_000],
        (true, false) => &[100_000, 1_000_000],
    };
    for (i, &items) in sizes.iter().enumerate() {
        let r = sampling(&root, points, items, &mut lat)?;
        if i == 0 {
            upd = r.unwrap_or(0.0);
        }
    }
    let rep = Report {
        points,
        message_bytes: len,
        memcpy_messages_per_second: memcpy,
        memcpy_gib_per_second: memcpy * len as f64 / (1u64 << 30) as f64,
        inserts: ins,
        sample_latency: lat,
        priority_updates_per_second: upd,
    };
    drop(cleanup);
    if json {
        println!("{}", serde_json::to_string_pretty(&rep)?);
    } else {
        println!("replay bench: {} points per cloud, {} bytes per transition message", rep.points, rep.message_bytes);
        println!(
            "memcpy ceiling: {:.0} messages/s ({:.2} GiB/s)",
            rep.memcpy_messages_per_second, rep.memcpy_gib_per_second
        );
        println!("| points | message bytes | publishers | recognised by | inserts/s | fraction of memcpy |");
        println!("|---|---|---|---|---|---|");
        for r in &rep.inserts {
            println!(
                "| {} | {} | {} | {} | {:.0} | {:.3} |",
                r.points,
                r.message_bytes,
                r.publishers,
                r.recognised_by,
                r.inserts_per_second,
                r.insert_fraction_of_memcpy
            );
        }
        println!("| items | batch | p50 µs | p99 µs |");
        println!("|---|---|---|---|");
        for r in &rep.sample_latency {
            println!("| {} | {} | {:.1} | {:.1} |", r.items, r.batch, r.p50_us, r.p99_us);
        }
        println!("priority updates/s: {:.0}", rep.priority_updates_per_second);
    }
    Ok(())
}

struct Cleanup(PathBuf);

impl Drop for Cleanup {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn scopeguard(p: PathBuf) -> Cleanup {
    Cleanup(p)
}
