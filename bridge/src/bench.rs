//! `bridge bench`: the multi-host wire in figures, over loopback TCP between two processes —
//! bytes per transition and per weights broadcast on the wire, transitions per second from one
//! actor host (a sender process streaming real transition messages through the envelope, as an
//! actor host's bridge does), and the learner host's CPU time per remote transition (this
//! process: Zenoh's receive path plus [`crate::learner_host`]'s admission: envelope and CRC
//! check, transition decode, rate limit, queue; the iceoryx2 forwarding that follows is what
//! `replay bench` measures).

use common::cloud::PaddedCloud;
use common::error::IoAt;
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use common::config::{TransportConfig, TransportKind};
use serde::Serialize;
use transport::wire;
use zenoh::Wait;

use crate::envelope::{self, Kind};
use crate::gate::Limits;
use crate::learner_host::{Door, HostBook, admit};
use crate::{BridgeError, Keys, zerr};

/// What `bridge bench --json` prints.
#[derive(Debug, Serialize)]
pub struct Report {
    /// Real points per observation of the transitions sent.
    pub points: usize,
    /// Transitions the sender sent.
    pub transitions: u64,
    /// Of those, received and admitted by this (learner-host) side.
    pub admitted: u64,
    /// Bytes of one transition message (one new observation inline, the common case).
    pub transition_bytes: usize,
    /// Bytes on the wire per transition: the message plus the envelope (Zenoh's own framing, a
    /// few bytes per message, not included).
    pub wire_bytes_per_transition: usize,
    /// Transitions per second from the one sender (received side).
    pub transitions_per_second: f64,
    /// MB/s of transition payload.
    pub megabytes_per_second: f64,
    /// CPU microseconds of the learner-host side per admitted transition (the signature check
    /// included: the benchmark's transitions are signed, as in a secure run).
    pub learner_host_cpu_us_per_transition: f64,
    /// Of which the signature check alone (HMAC-SHA256 over the envelope), timed in-process on
    /// the same messages: microseconds per transition.
    pub verify_us_per_transition: f64,
    /// What signing costs the actor host, microseconds per transition (in-process).
    pub sign_us_per_transition: f64,
    /// Bytes of one weights broadcast on the wire (envelope included), for `weights_params` f32.
    pub weights_wire_bytes: usize,
    /// Parameters of the weights broadcast measured.
    pub weights_params: usize,
    /// Milliseconds per weights broadcast, send to receipt (median of the repetitions).
    pub weights_ms: f64,
}

fn cpu_seconds() -> f64 {
    // SAFETY: rusage is plain old data, for which all-zero bytes are a valid value.
    let mut u: libc::rusage = unsafe { std::mem::zeroed() };
    // SAFETY: getrusage writes only the struct it is given, which lives for the call.
    unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut u) };
    let t = |v: libc::timeval| v.tv_sec as f64 + v.tv_usec as f64 * 1e-6;
    t(u.ru_utime) + t(u.ru_stime)
}

/// One transition message with one new observation of `points` points (as most are).
pub fn sample_transition(points: usize, seq: u64) -> Vec<u8> {
    let pts: Vec<[f32; 3]> = (0..points).map(|i| [i as f32 * 0.01, 1.0, 2.0]).collect();
    let c = PaddedCloud::from_points(&pts, points);
    let h = wire::TransitionHeader::new(0, 1, seq, seq, seq + 1, 2, 1.5, 0.81, false, 3, None, points as u32);
    wire::encode_transition(&h, &[(seq + 1, &c)])
}

fn session(listen: Option<String>, connect: Option<String>) -> Result<zenoh::Session, BridgeError> {
    let t = TransportConfig {
        kind: TransportKind::Zenoh,
        listen: listen.into_iter().collect(),
        connect: connect.into_iter().collect(),
        namespace: format!("pointseek-bench-{}", std::process::id()),
        ..TransportConfig::default()
    };
    crate::open_session(&t, &crate::Secrets::default(), "bench")
}

/// The host name and password the benchmark's transitions are signed with.
const BENCH_SIGNER: (&str, &[u8]) = ("bench", b"bench-password");

/// The sender process: `count` transitions to `<ns>/up/bench`, then `weights` broadcasts received.
pub fn send(connect: &str, ns: &str, count: u64, points: usize) -> Result<(), BridgeError> {
    let s = session(None, Some(connect.to_string()))?;
    let keys = Keys { ns: ns.to_string() };
    let up = s
        .declare_publisher(keys.up("bench"))
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .wait()
        .map_err(zerr("declare publisher"))?;
    // Wait for the receiver to be matched, so the first messages are not sent to nobody.
    let start = Instant::now();
    while !up.matching_status().wait().map_err(zerr("matching status"))?.matching() {
        if start.elapsed() > Duration::from_secs(30) {
            return Err(BridgeError::Zenoh { what: "bench".into(), message: "no receiver within 30 s".into() });
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let me = crate::incarnation();
    let msgs: Vec<Vec<u8>> = (0..64).map(|i| sample_transition(points, i)).collect();
    for seq in 0..count {
        let m = envelope::encode_signed(Kind::Transition, me, seq, &msgs[(seq % 64) as usize], Some(BENCH_SIGNER));
        up.put(m).wait().map_err(zerr("put"))?;
    }
    // Echo weights back (one subscriber, one publisher) so the parent can time a broadcast.
    let echo = s.declare_publisher(format!("{ns}/bench/echo")).wait().map_err(zerr("declare echo"))?;
    let _w = s
        .declare_subscriber(keys.weights())
        .callback(move |smp| {
            let _ = echo.put(smp.payload().to_bytes().len().to_le_bytes().to_vec()).wait();
        })
        .wait()
        .map_err(zerr("declare weights subscriber"))?;
    std::thread::sleep(Duration::from_secs(20)); // the parent kills us when done
    Ok(())
}

/// Runs the benchmark; `exe` is this binary (the sender is started as `exe bench-send …`).
pub fn run(exe: &std::path::Path, seconds: f64, points: usize, weights_params: usize) -> Result<Report, BridgeError> {
    let port =
        std::net::TcpListener::bind("127.0.0.1:0").and_then(|l| l.local_addr()).map(|a| a.port()).at("127.0.0.1:0")?;
    let locator = format!("tcp/127.0.0.1:{port}");
    let ns = format!("pointseek-bench-{}", std::process::id());
    let s = session(Some(locator.clone()), None)?;
    let keys = Keys { ns: ns.clone() };
    // Signed and checked as in a secure run (the signature's cost is part of the figures).
    let users = [(BENCH_SIGNER.0.to_string(), BENCH_SIGNER.1.to_vec())].into();
    // No limit of the gate's stops what the bench measures.
    let unlimited = Limits { rate: 1e9, control_rate: 1e9, depth: 1 << 20, max_transition: usize::MAX };
    let inbox = Arc::new(Door::new(HostBook::with_users(users), unlimited));
    let admitted = Arc::new(AtomicU64::new(0));
    let (cb_inbox, cb_keys) = (inbox.clone(), keys.clone());
    let (first, last) = (Arc::new(Mutex::new(None::<Instant>)), Arc::new(Mutex::new(None::<Instant>)));
    let (f2, l2) = (first.clone(), last.clone());
    let _sub = s
        .declare_subscriber(keys.up_all())
        .callback(move |smp| {
            let now = Instant::now();
            f2.lock().expect("lock").get_or_insert(now);
            *l2.lock().expect("lock") = Some(now);
            if let Some(h) = cb_keys.host_of(smp.key_expr().as_str()) {
                admit(&cb_inbox, h, &smp.payload().to_bytes());
            }
        })
        .wait()
        .map_err(zerr("declare subscriber"))?;
    // The forwarding loop's part: empty the queues (as the iceoryx2 hand-off would).
    let drain = drain_queues(inbox.clone(), admitted.clone(), seconds);
    // Size the run: ~`seconds` at ~60 k/s would be too many for slow machines; send in one go.
    let count = ((seconds * 40_000.0) as u64).max(1000);
    let cpu0 = cpu_seconds();
    let mut child = Command::new(exe)
        .args(["bench-send", "--connect", &locator, "--namespace", &ns, "--count", &count.to_string()])
        .args(["--points", &points.to_string()])
        .stdin(Stdio::null())
        .spawn()
        .at(exe)?;
    let deadline = Instant::now() + Duration::from_secs_f64(seconds * 10.0 + 60.0);
    while admitted.load(Ordering::Relaxed) < count && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(5));
    }
    let cpu = cpu_seconds() - cpu0;
    let n = admitted.load(Ordering::Relaxed);
    let span = match (*first.lock().expect("lock"), *last.lock().expect("lock")) {
        (Some(a), Some(b)) => b.duration_since(a).as_secs_f64().max(1e-6),
        _ => f64::NAN,
    };
    let (mut times, weights_wire_bytes) = weights_round_trips(&s, &ns, &keys, weights_params)?;
    times.sort_by(f64::total_cmp);
    let _ = child.kill();
    let _ = child.wait();
    admitted.store(u64::MAX, Ordering::Relaxed);
    let _ = drain.join();
    let tb = sample_transition(points, 0).len();
    let (sign_us, verify_us) = signature_costs(points);
    Ok(Report {
        verify_us_per_transition: verify_us,
        sign_us_per_transition: sign_us,
        points,
        transitions: count,
        admitted: n,
        transition_bytes: tb,
        wire_bytes_per_transition: tb + std::mem::size_of::<envelope::Header>(),
        transitions_per_second: n as f64 / span,
        megabytes_per_second: n as f64 * tb as f64 / span / 1e6,
        learner_host_cpu_us_per_transition: cpu / n.max(1) as f64 * 1e6,
        weights_wire_bytes,
        weights_params,
        weights_ms: times.get(times.len() / 2).copied().unwrap_or(f64::NAN),
    })
}

/// The forwarding loop's part: empties the queues (as the iceoryx2 hand-off would), counting
/// into `admitted`, until it is set to `u64::MAX` or a deadline past the benchmark's passes.
fn drain_queues(inbox: Arc<Door>, admitted: Arc<AtomicU64>, seconds: f64) -> std::thread::JoinHandle<()> {
    std::thread::spawn(move || {
        let t = Instant::now();
        while t.elapsed() < Duration::from_secs_f64(seconds * 4.0 + 60.0) {
            let n: usize = inbox.lock().expect("lock").hosts.values_mut().map(|r| r.queue.drain(..).count()).sum();
            admitted.fetch_add(n as u64, Ordering::Relaxed);
            if n == 0 {
                std::thread::sleep(Duration::from_micros(200));
            }
            if admitted.load(Ordering::Relaxed) == u64::MAX {
                break;
            }
        }
    })
}

/// Weights of `weights_params` parameters published 15 times on session `s`, each timed until
/// the sender's echo arrives: the times in ms (those that arrived), and the message's size.
fn weights_round_trips(
    s: &zenoh::Session,
    ns: &str,
    keys: &Keys,
    weights_params: usize,
) -> Result<(Vec<f64>, usize), BridgeError> {
    let echoes = Arc::new(AtomicU64::new(0));
    let e2 = echoes.clone();
    let _echo = s
        .declare_subscriber(format!("{ns}/bench/echo"))
        .callback(move |_| {
            e2.fetch_add(1, Ordering::SeqCst);
        })
        .wait()
        .map_err(zerr("declare echo subscriber"))?;
    let weights_pub = s.declare_publisher(keys.weights()).wait().map_err(zerr("declare weights publisher"))?;
    let blob = vec![0u8; 4 * weights_params];
    let mut w = vec![0u8; wire::weights_len(blob.len())];
    wire::write_weights(&mut w, 1, 1, 0.05, 0, &blob);
    let msg = envelope::encode(Kind::Weights, 1, 0, &w);
    let mut times = Vec::new();
    for _ in 0..15 {
        let before = echoes.load(Ordering::SeqCst);
        let t = Instant::now();
        weights_pub.put(msg.clone()).wait().map_err(zerr("put weights"))?;
        while echoes.load(Ordering::SeqCst) == before && t.elapsed() < Duration::from_secs(10) {
            std::thread::sleep(Duration::from_micros(100));
        }
        if echoes.load(Ordering::SeqCst) > before {
            times.push(t.elapsed().as_secs_f64() * 1e3);
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    Ok((times, msg.len()))
}

/// The signature's share: the same messages signed and checked in-process, µs per transition
/// (sign, verify beyond decoding).
fn signature_costs(points: usize) -> (f64, f64) {
    let msgs: Vec<Vec<u8>> = (0..64).map(|i| sample_transition(points, i)).collect();
    let n = 2000u64;
    let t = Instant::now();
    let signed: Vec<Vec<u8>> = (0..n)
        .map(|i| envelope::encode_signed(Kind::Transition, 1, i, &msgs[(i % 64) as usize], Some(BENCH_SIGNER)))
        .collect();
    let sign = t.elapsed().as_secs_f64() * 1e6 / n as f64;
    let t = Instant::now();
    let ok = signed
        .iter()
        .filter(|m| envelope::decode(m).is_ok_and(|e| e.signed_by(BENCH_SIGNER.0, BENCH_SIGNER.1)))
        .count();
    let decode_and_verify = t.elapsed().as_secs_f64() * 1e6 / n as f64;
    let t = Instant::now();
    let decoded = signed.iter().filter(|m| envelope::decode(m).is_ok()).count();
    let decode = t.elapsed().as_secs_f64() * 1e6 / n as f64;
    assert_eq!((ok, decoded), (n as usize, n as usize), "every signed message verifies");
    (sign, (decode_and_verify - decode).max(0.0))
}
