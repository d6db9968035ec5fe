//! The bridges over loopback, with no network namespaces (so no root needed): the learner host's
//! bridge runs on a thread of this test over the in-process transport (the test publishes the
//! learner's weights into it), and each actor host is a real `bridge run` process (or a real
//! `supervise` of an actor host) with a run directory, and so iceoryx2 services, of its own.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use common::config::{Config, Preset};
use common::run::RunDir;
use transport::client::{ActorClient, LearnerClient};
use transport::wire::Weights;
use transport::{InProc, Ipc};

use crate::util::{Guard, TINY, bin, free_port, supervise_env, unique, wait_for};

fn config(extra: &[String]) -> Config {
    let sets: Vec<String> = TINY.iter().map(|s| s.to_string()).chain(extra.iter().cloned()).collect();
    Config::resolve(Preset::Cpu, None, &sets).unwrap()
}

/// The learner host: its bridge on a thread of this process, listening on `127.0.0.1:port`, fed
/// weights by [`LearnerSide::publish`] through the in-process transport.
struct LearnerSide {
    cfg: Config,
    inproc: InProc,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<Result<(), bridge::BridgeError>>>,
}

impl LearnerSide {
    fn start(dir: &Path, ns: &str, port: u16) -> LearnerSide {
        LearnerSide::start_with(dir, ns, port, &[])
    }

    /// [`LearnerSide::start`] with further `--set`s (a dictionary, say).
    fn start_with(dir: &Path, ns: &str, port: u16, extra: &[String]) -> LearnerSide {
        let mut sets = vec![
            "transport.kind=zenoh".into(),
            format!("transport.listen=[\"tcp/127.0.0.1:{port}\"]"),
            format!("transport.namespace={ns}"),
            "transport.host=learner".into(),
        ];
        sets.extend(extra.iter().cloned());
        let cfg = config(&sets);
        let inproc = InProc::new(&cfg.replay);
        let stop = Arc::new(AtomicBool::new(false));
        let (c, t, s, hosts) = (cfg.clone(), inproc.clone(), stop.clone(), dir.join("learner-hosts.json"));
        let (tx, rx) = std::sync::mpsc::channel();
        let thread = std::thread::spawn(move || {
            bridge::learner_host::LearnerHost::new(&c, t, hosts).run(&s, || tx.send(()).unwrap())
        });
        rx.recv_timeout(Duration::from_secs(30)).expect("the learner-host bridge did not get ready");
        LearnerSide { cfg, inproc, stop, thread: Some(thread) }
    }

    /// Publishes weights versions 1, 2, … of `bytes` bytes every `every` until `stop`; the newest
    /// version published is in `newest`.
    fn publish(&self, bytes: usize, every: Duration, stop: Arc<AtomicBool>, newest: Arc<AtomicU64>) -> JoinHandle<()> {
        let mut client = LearnerClient::new(&self.inproc, &self.cfg).unwrap();
        let network = self.cfg.network_fingerprint();
        std::thread::spawn(move || {
            let mut version = 0;
            while !stop.load(Ordering::Relaxed) {
                version += 1;
                let blob = vec![(version % 251) as u8; bytes];
                client
                    .publish_weights(&Weights { version, learner_step: version, epsilon: 0.1, network, blob })
                    .unwrap();
                newest.store(version, Ordering::SeqCst);
                std::thread::sleep(every);
            }
        })
    }
}

impl Drop for LearnerSide {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let r = t.join().expect("learner-host bridge thread");
            if !std::thread::panicking() {
                r.expect("learner-host bridge");
            }
        }
    }
}

/// An actor host's run directory (its own iceoryx2 services), connecting to `port` as `host`.
fn actor_host_run(dir: &Path, ns: &str, port: u16, host: &str, extra: &[&str]) -> (PathBuf, Config) {
    let mut sets = vec![
        "transport.kind=zenoh".to_string(),
        format!("transport.connect=[\"tcp/127.0.0.1:{port}\"]"),
        format!("transport.namespace={ns}"),
        format!("transport.host={host}"),
    ];
    sets.extend(extra.iter().map(|s| s.to_string()));
    let cfg = config(&sets);
    let root = dir.join(host);
    RunDir::create(&root, &cfg).unwrap();
    (root, cfg)
}

/// Starts `bridge run` for the run at `root`, its output in `root/bridge.out`.
fn bridge_run(root: &Path) -> Guard {
    bridge_run_logging(root, "info")
}

/// [`bridge_run`] with `RUST_LOG` at `level`.
fn bridge_run_logging(root: &Path, level: &str) -> Guard {
    let out = std::fs::File::create(root.join("bridge.out")).unwrap();
    let child = Command::new(bin("bridge"))
        .args(["run", "--flush-s", "1", "--run-dir"])
        .arg(root)
        .env("RUST_LOG", level)
        .stdin(Stdio::null())
        .stdout(out.try_clone().unwrap())
        .stderr(out)
        .spawn()
        .expect("start bridge run");
    Guard(Some(child))
}

/// What a local actor of the actor host at `root` sees: the newest weights version its bridge
/// handed on.
struct Observer {
    client: ActorClient<Ipc>,
    newest: u64,
}

impl Observer {
    fn of(root: &Path, cfg: &Config) -> Observer {
        let (dir, _) = RunDir::open(root).unwrap();
        let ipc = Ipc::of_run(&dir, cfg);
        Observer { client: ActorClient::new(&ipc, cfg, 0).unwrap(), newest: 0 }
    }
    fn poll(&mut self) -> u64 {
        if let Ok(Some(h)) = self.client.newest_weights_header() {
            self.newest = self.newest.max(h.version);
        }
        self.newest
    }
}

fn signal(g: &Guard, sig: i32) {
    let pid = g.0.as_ref().unwrap().id() as i32;
    // SAFETY: kill(2) takes any pid and signal and touches no memory of ours; the pid is our own child's.
    assert_eq!(unsafe { libc::kill(pid, sig) }, 0);
}

#[test]
fn bridge_a_stopped_actor_host_never_holds_up_the_others_and_catches_up_when_it_returns() {
    let tmp = tempfile::tempdir().unwrap();
    let (ns, port) = (unique("br-stop"), free_port());
    let learner = LearnerSide::start(tmp.path(), &ns, port);
    let (stop_pub, newest) = (Arc::new(AtomicBool::new(false)), Arc::new(AtomicU64::new(0)));
    // 2 MB of weights ten times a second: a peer that stops reading fills its link's queues and
    // socket buffers within about a second.
    let publisher = learner.publish(2 << 20, Duration::from_millis(100), stop_pub.clone(), newest.clone());
    let (root_a, cfg_a) = actor_host_run(tmp.path(), &ns, port, "host-a", &[]);
    let (root_b, cfg_b) = actor_host_run(tmp.path(), &ns, port, "host-b", &[]);
    let (a, b) = (bridge_run(&root_a), bridge_run(&root_b));
    let log = |root: &Path| std::fs::read_to_string(root.join("bridge.out")).unwrap_or_default();
    wait_for("both actor hosts' ready markers", Duration::from_secs(60), || {
        crate::util::pid_of(&root_a, "bridge").is_some() && crate::util::pid_of(&root_b, "bridge").is_some()
    });
    let (mut seen_a, mut seen_b) = (Observer::of(&root_a, &cfg_a), Observer::of(&root_b, &cfg_b));
    wait_for("weights on both actor hosts", Duration::from_secs(60), || seen_a.poll() > 0 && seen_b.poll() > 0);

    // Host A stops (SIGSTOP: its process holds its connection and reads nothing). Host B must go
    // on receiving every few hundred milliseconds.
    signal(&a, libc::SIGSTOP);
    let (start, mut last_change, mut worst) = (Instant::now(), Instant::now(), Duration::ZERO);
    let (mut v, first) = (seen_b.poll(), seen_b.poll());
    while start.elapsed() < Duration::from_secs(8) {
        let now = seen_b.poll();
        if now > v {
            worst = worst.max(last_change.elapsed());
            (v, last_change) = (now, Instant::now());
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    worst = worst.max(last_change.elapsed());
    eprintln!(
        "host B while host A was stopped for 8 s: versions {first} -> {v} (published {}), longest wait {worst:?}",
        newest.load(Ordering::SeqCst)
    );
    assert!(
        worst < Duration::from_millis(3500),
        "host B waited {worst:?} for new weights while host A was stopped (the learner host blocked on A)\n{}",
        log(&root_b)
    );
    assert!(v >= first + 40, "host B got {} versions in 8 s at 10 per second", v - first);

    // No more versions; A returns and must catch up to the last one (it missed it while stopped:
    // the learner host publishes it again for a host that reports an older version).
    stop_pub.store(true, Ordering::SeqCst);
    publisher.join().unwrap();
    let last = newest.load(Ordering::SeqCst);
    signal(&a, libc::SIGCONT);
    wait_for("host A to catch up to the last weights", Duration::from_secs(40), || seen_a.poll() == last);
    wait_for("host B to have the last weights", Duration::from_secs(20), || seen_b.poll() == last);
    drop((a, b));
    drop(learner);
}

#[test]
fn bridge_an_actor_host_with_another_network_is_refused_at_connect_naming_the_field() {
    let tmp = tempfile::tempdir().unwrap();
    let (ns, port) = (unique("br-compat"), free_port());
    let learner = LearnerSide::start(tmp.path(), &ns, port);
    let (stop_pub, newest) = (Arc::new(AtomicBool::new(false)), Arc::new(AtomicU64::new(0)));
    let publisher = learner.publish(4096, Duration::from_millis(200), stop_pub.clone(), newest);
    // The same task, but a network of 32 features where the learner host's has 16: its weights
    // could not be imported. Supervised, as `deploy/launch.sh` runs an actor host.
    let root = tmp.path().join("odd-host");
    let mut args: Vec<String> = vec!["--actors".into(), "1".into(), "--run-dir".into(), root.display().to_string()];
    for s in TINY.iter().map(|s| s.to_string()).chain([
        "transport.kind=zenoh".into(),
        format!("transport.connect=[\"tcp/127.0.0.1:{port}\"]"),
        format!("transport.namespace={ns}"),
        "transport.host=odd-host".into(),
        "network.features=32".into(),
    ]) {
        args.extend(["--set".into(), s]);
    }
    let out = tmp.path().join("supervise.out");
    let mut child = supervise_env(&args, &[], &out).0.take().unwrap();
    let deadline = Instant::now() + Duration::from_secs(90);
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            panic!("the actor host kept running: {}", std::fs::read_to_string(&out).unwrap_or_default());
        }
        std::thread::sleep(Duration::from_millis(200));
    };
    let said = std::fs::read_to_string(&out).unwrap();
    let bridge_log = std::fs::read_to_string(root.join("logs/bridge.log")).unwrap_or_default();
    assert!(!status.success(), "{said}");
    assert!(said.contains("refused the run's configuration"), "{said}");
    assert!(
        bridge_log.contains("network.features is 32 on odd-host and 16 on the learner host"),
        "the refusal does not name the field: {bridge_log}"
    );
    assert!(!said.contains("restarting it"), "the refused bridge was restarted: {said}");
    stop_pub.store(true, Ordering::SeqCst);
    publisher.join().unwrap();
    drop(learner);
}

/// At debug level Zenoh prints its whole session config, where the actor host's password is a
/// plain string (`transport/auth/usrpwd/password`): the binaries' subscriber drops those events
/// whatever `RUST_LOG` says, while Zenoh's other debug events still reach the log.
#[test]
fn bridge_an_actor_hosts_password_never_reaches_its_log_even_at_debug_level() {
    let tmp = tempfile::tempdir().unwrap();
    let port = free_port();
    let secret = format!("never-logged-{}", unique("pw"));
    let password = tmp.path().join("actorhost.password");
    std::fs::write(&password, format!("{secret}\n")).unwrap();
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(&password, std::fs::Permissions::from_mode(0o600)).unwrap();
    let pw = format!("transport.password_file={}", password.display());
    let (root, _cfg) = actor_host_run(tmp.path(), &unique("pwlog"), port, "actorhost", &[&pw]);
    let g = bridge_run_logging(&root, "debug");
    let log = || std::fs::read_to_string(root.join("bridge.out")).unwrap_or_default();
    // Nothing listens on the port: the session opens and keeps trying to connect.
    wait_for("Zenoh's debug events in the bridge's log", Duration::from_secs(60), || {
        log().lines().any(|l| l.contains("DEBUG") && l.contains("zenoh"))
    });
    std::thread::sleep(Duration::from_secs(1));
    drop(g);
    let text = log();
    assert!(!text.contains(&secret), "the password is in the bridge's debug log:\n{text}");
}

/// Issue 45 item 3: what the learner host sends down (weights, acknowledgements, refusals) was
/// unsigned and trusted, so any peer an actor host has a link to (one in the path of a `tcp/`
/// link, a Zenoh router between the hosts, or a peer it was pointed at: here a second locator in
/// its `transport.connect`) could stop it for good with a refusal naming its incarnation, which
/// every upward header shows. Now the learner host signs what it sends a host with that host's
/// own password, and an actor host drops what does not verify. The rogue here holds the users
/// file (as every Slurm task can read it) and forges refusals to host a (unsigned, signed as b, and signed with b's key under
/// a's downward name) ten times a second for 5 s: host a keeps running and keeps getting weights.
#[test]
fn bridge_a_forged_refusal_from_another_host_does_not_stop_an_actor_host() {
    use bridge::envelope::{self, Kind};
    use zenoh::Wait;
    let tmp = tempfile::tempdir().unwrap();
    let (ns, port, rogue_port) = (unique("br-forge"), free_port(), free_port());
    let users = tmp.path().join("users.txt");
    common::run::write_atomic_private(&users, b"host-a:pw-a\nhost-b:pw-b\n").unwrap();
    let pw = |h: &str, p: &str| {
        let f = tmp.path().join(format!("{h}.password"));
        common::run::write_atomic_private(&f, format!("{p}\n").as_bytes()).unwrap();
        format!("transport.password_file={}", f.display())
    };
    let learner =
        LearnerSide::start_with(tmp.path(), &ns, port, &[format!("transport.dictionary_file={}", users.display())]);
    let (stop_pub, newest) = (Arc::new(AtomicBool::new(false)), Arc::new(AtomicU64::new(0)));
    let publisher = learner.publish(4096, Duration::from_millis(100), stop_pub.clone(), newest);
    // The rogue listens where host a also connects.
    let rogue_cfg = config(&[
        "transport.kind=zenoh".into(),
        format!("transport.listen=[\"tcp/127.0.0.1:{rogue_port}\"]"),
        format!("transport.namespace={ns}"),
        "transport.host=rogue".into(),
        format!("transport.dictionary_file={}", users.display()),
    ]);
    let rogue_secrets = rogue_cfg.transport.secrets("rogue").unwrap();
    let rogue_zenoh = bridge::zenoh_config(&rogue_cfg.transport, &rogue_secrets, "rogue").unwrap();
    let rogue = zenoh::open(rogue_zenoh).wait().unwrap();
    let keys = bridge::Keys::new(&rogue_cfg.transport);
    let (tx, rx) = std::sync::mpsc::channel();
    let _spy = rogue
        .declare_subscriber(keys.up("host-a"))
        .callback(move |s| {
            if let Ok(e) = envelope::decode(&s.payload().to_bytes()) {
                let _ = tx.send(e.incarnation);
            }
        })
        .wait()
        .unwrap();
    let connect = format!("transport.connect=[\"tcp/127.0.0.1:{port}\", \"tcp/127.0.0.1:{rogue_port}\"]");
    let (root_a, cfg_a) = actor_host_run(tmp.path(), &ns, port, "host-a", &[&pw("host-a", "pw-a"), &connect]);
    let mut a = bridge_run(&root_a);
    let log = || std::fs::read_to_string(root_a.join("bridge.out")).unwrap_or_default();
    let mut seen = Observer::of(&root_a, &cfg_a);
    wait_for("weights on host a", Duration::from_secs(60), || seen.poll() > 0);
    let incarnation = rx
        .recv_timeout(Duration::from_secs(30))
        .unwrap_or_else(|_| panic!("host a's traffic does not reach the rogue:\n{}", log()));
    let refusal = envelope::encode_refusal(incarnation, "network.features is 99 on host-a and 16 on the learner host");
    let down_a = envelope::downward("host-a");
    let forged = [
        envelope::encode(Kind::Refused, 1, 0, &refusal),
        envelope::encode_signed(Kind::Refused, 1, 0, &refusal, Some(("host-b", b"pw-b"))),
        envelope::encode_signed(Kind::Refused, 1, 0, &refusal, Some((down_a.as_str(), b"pw-b"))),
    ];
    let before = seen.poll();
    let until = Instant::now() + Duration::from_secs(5);
    while Instant::now() < until {
        for m in &forged {
            rogue.put(keys.acks("host-a"), m.clone()).wait().unwrap();
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    std::thread::sleep(Duration::from_secs(1));
    let alive = a.0.as_mut().unwrap().try_wait().unwrap().is_none();
    assert!(alive, "host a's bridge stopped on a forged refusal:\n{}", log());
    assert!(!log().contains("refused this host"), "host a believed the forged refusal:\n{}", log());
    assert!(log().contains("did not sign for this host"), "the forged messages were not counted:\n{}", log());
    wait_for("new weights on host a after the forging", Duration::from_secs(30), || seen.poll() > before + 5);
    stop_pub.store(true, Ordering::SeqCst);
    publisher.join().unwrap();
    drop(_spy);
    drop(rogue);
    drop(a);
    drop(learner);
}

/// Issue 45 item 1, the size bound: the learner host's Zenoh session took messages up to Zenoh's
/// 1 GiB default, each copied whole before any check. Now it reassembles nothing larger than the
/// largest legitimate upward message (`max_upward_message`: two full clouds in an envelope, at
/// least 1 MiB): a 16 MiB message from a peer is dropped by Zenoh and never reaches the inbox,
/// while the peer's next, normal message does.
#[test]
fn bridge_the_learner_host_drops_a_message_larger_than_any_host_sends() {
    use bridge::envelope::{self, HostStatus, Kind};
    use zenoh::Wait;
    let tmp = tempfile::tempdir().unwrap();
    let (ns, port) = (unique("br-big"), free_port());
    let learner = LearnerSide::start(tmp.path(), &ns, port);
    let bound = bridge::learner_host::max_upward_message(&learner.cfg);
    assert!(bound < 16 << 20, "the bound {bound} is not below the test's message");
    let (_root, peer_cfg) = actor_host_run(tmp.path(), &ns, port, "big", &[]);
    let peer = zenoh::open(bridge::zenoh_config(&peer_cfg.transport, &bridge::Secrets::default(), "big").unwrap())
        .wait()
        .unwrap();
    let keys = bridge::Keys::new(&peer_cfg.transport);
    let hosts_file = tmp.path().join("learner-hosts.json");
    let received = || {
        transport::hosts::BridgeHosts::read(&hosts_file)
            .and_then(|f| f.hosts.into_iter().find(|h| h.host == "big"))
            .map(|h| (h.received, h.refused.values().sum::<u64>()))
    };
    // Until the link is up, what is published goes nowhere: send small statuses until one counts.
    let status = |seq: u64| {
        let s = HostStatus { dropped: 0, buffered: 0, sent: 0, weights_version: 0 };
        envelope::encode(Kind::Status, 1, seq, bytemuck::bytes_of(&s))
    };
    let mut seq = 0;
    wait_for("the peer's first status at the learner host", Duration::from_secs(30), || {
        peer.put(keys.up("big"), status(seq)).wait().unwrap();
        seq += 1;
        std::thread::sleep(Duration::from_millis(200));
        received().is_some_and(|(r, _)| r > 0)
    });
    std::thread::sleep(Duration::from_millis(1500));
    let (before, refused_before) = received().unwrap();
    let huge = envelope::encode(Kind::Status, 1, seq, &vec![7u8; 16 << 20]);
    peer.put(keys.up("big"), huge).wait().unwrap();
    // Statuses after it until one counts (under load the first may be lost with the dropped one).
    seq += 1;
    wait_for("a status after the huge message", Duration::from_secs(60), || {
        peer.put(keys.up("big"), status(seq)).wait().unwrap();
        seq += 1;
        std::thread::sleep(Duration::from_millis(200));
        received().is_some_and(|(r, _)| r > before)
    });
    std::thread::sleep(Duration::from_millis(1500));
    // (Statuses of the wait above may still arrive late under load, so `received` only has to
    // move; the huge message, had it arrived, is a malformed status: refused and counted.)
    let (after, refused_after) = received().unwrap();
    assert!(after > before, "the peer's status after the huge message did not arrive");
    assert_eq!(refused_after, refused_before, "the 16 MiB message reached the inbox (refused there)");
    drop(peer);
    drop(learner);
}

/// VmRSS of process `pid` in bytes.
fn rss_of(pid: i32) -> u64 {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_default();
    s.lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<u64>().ok())
        .map_or(0, |kb| kb * 1024)
}

/// Issue 45 item 1: one authenticated host could stall the learner host's bridge for the others.
/// Every message was copied, CRC- and HMAC-checked under the one inbox lock before any size or
/// rate check; status and hello had no rate, nor had new incarnations (each resets the host and
/// has full weights sent again); and any host could subscribe to every host's weights and, by
/// not reading them, hold up their sends until Zenoh closed its link, again and again.
///
/// Here the learner host is a real `bridge run` (authenticated, over this run directory's
/// iceoryx2 services: this test is its replay server and its learner, publishing 2 MB weights
/// ten times a second). Host a sends transitions at 200 per second and stamps each; host b
/// (logged in with its own valid password, signing what it sends) for 20 s sends messages as
/// large as Zenoh lets through, status and hello messages 1 000 per second each with a new
/// incarnation every tenth, and subscribes to everything under the run's downward keys with a
/// callback that never returns (so it stops reading). At least three quarters of what host a
/// sends during the flood must get in, with a p99 admission latency (its publish to the replay
/// server's receive) under 1 s (printed: 3-5 ms on a quiet machine), it must keep getting
/// weights (at least half the versions published), and the bridge's RSS must grow by less than
/// 64 MiB.
///
/// On the code before (9e23f45): host a's p99 was 894 ms, 1 112 of its ~3 900 transitions got in
/// during the flood, and 29 of 200 weights versions reached it (longest wait 1.0 s). After:
/// p99 3.3 ms, all of them, 199 versions, longest wait 107 ms.
#[test]
fn bridge_a_flooding_host_slows_neither_another_hosts_transitions_nor_its_weights() {
    use bridge::envelope::{self, Hello, HostStatus, Kind};
    use common::cloud::PaddedCloud;
    use transport::{ServerEnd, Transport, wire};
    use zenoh::Wait;
    let _alone = crate::util::machine_to_itself();
    let tmp = tempfile::tempdir().unwrap();
    let (ns, port) = (unique("br-flood"), free_port());
    let users = tmp.path().join("users.txt");
    common::run::write_atomic_private(&users, b"host-a:pw-a\nhost-b:pw-b\n").unwrap();
    let cfg = config(&[
        "transport.kind=zenoh".into(),
        format!("transport.listen=[\"tcp/127.0.0.1:{port}\"]"),
        format!("transport.namespace={ns}"),
        "transport.host=learner".into(),
        format!("transport.dictionary_file={}", users.display()),
    ]);
    let root = tmp.path().join("learner");
    RunDir::create(&root, &cfg).unwrap();
    let (dir, _) = RunDir::open(&root).unwrap();
    let ipc = Ipc::of_run(&dir, &cfg);
    let mut server = ipc.server_end().unwrap();
    let bridge = bridge_run(&root);
    let log = || std::fs::read_to_string(root.join("bridge.out")).unwrap_or_default();
    wait_for("the learner-host bridge's ready marker", Duration::from_secs(60), || {
        crate::util::pid_of(&root, "bridge").is_some()
    });
    let pid = bridge.0.as_ref().unwrap().id() as i32;

    let stop = Arc::new(AtomicBool::new(false));
    // The learner: 2 MB of weights ten times a second.
    let network = cfg.network_fingerprint();
    let weights = {
        let (stop, ipc, cfg) = (stop.clone(), ipc.clone(), cfg.clone());
        std::thread::spawn(move || {
            let mut learner = LearnerClient::new(&ipc, &cfg).unwrap();
            let mut version = 0;
            while !stop.load(Ordering::Relaxed) {
                version += 1;
                let blob = vec![(version % 251) as u8; 2 << 20];
                learner
                    .publish_weights(&Weights { version, learner_step: version, epsilon: 0.1, network, blob })
                    .unwrap();
                std::thread::sleep(Duration::from_millis(100));
            }
        })
    };
    let peer = |host: &str, pw: &str| {
        let f = tmp.path().join(format!("{host}.password"));
        common::run::write_atomic_private(&f, format!("{pw}\n").as_bytes()).unwrap();
        let c = config(&[
            "transport.kind=zenoh".into(),
            format!("transport.connect=[\"tcp/127.0.0.1:{port}\"]"),
            format!("transport.namespace={ns}"),
            format!("transport.host={host}"),
            format!("transport.password_file={}", f.display()),
        ]);
        let secrets = c.transport.secrets(host).unwrap();
        zenoh::open(bridge::zenoh_config(&c.transport, &secrets, host).unwrap()).wait().unwrap()
    };
    let keys = bridge::Keys::new(&cfg.transport);
    let hello = Hello::of(&cfg).encode();

    // Host a: a hello and a status every 200 ms (as a bridge does), a transition every 5 ms,
    // each stamped with when it was published; and the times its weights arrive.
    let a = peer("host-a", "pw-a");
    let a_weights = Arc::new(std::sync::Mutex::new(Vec::<Instant>::new()));
    let aw = a_weights.clone();
    let _a_sub = a
        .declare_subscriber(keys.weights_for("host-a"))
        .callback(move |_| aw.lock().unwrap().push(Instant::now()))
        .wait()
        .unwrap();
    let sent_at = Arc::new(std::sync::Mutex::new(Vec::<Instant>::new()));
    let a_thread = {
        let (stop, sent_at, keys, hello) = (stop.clone(), sent_at.clone(), keys.clone(), hello.clone());
        std::thread::spawn(move || {
            let up = a.declare_publisher(keys.up("host-a")).wait().unwrap();
            let signer = Some(("host-a", &b"pw-a"[..]));
            let cloud = PaddedCloud::from_points(&[[1.0, 2.0, 3.0]; 64], 64);
            let (me, mut seq, mut beat, mut last_beat) =
                (bridge::now_us(), 0u64, 0u64, Instant::now() - Duration::from_secs(1));
            while !stop.load(Ordering::Relaxed) {
                if last_beat.elapsed() >= Duration::from_millis(200) {
                    let s = HostStatus { dropped: 0, buffered: 0, sent: seq, weights_version: 0 };
                    up.put(envelope::encode_signed(Kind::Hello, me, beat, &hello, signer)).wait().unwrap();
                    up.put(envelope::encode_signed(Kind::Status, me, beat, bytemuck::bytes_of(&s), signer))
                        .wait()
                        .unwrap();
                    (beat, last_beat) = (beat + 1, Instant::now());
                }
                let h = wire::TransitionHeader::new(0, 1, seq, 2 * seq, 2 * seq + 1, 1, 0.5, 0.9, false, 1, None, 64);
                let m = wire::encode_transition(&h, &[(2 * seq, &cloud), (2 * seq + 1, &cloud)]);
                let m = envelope::encode_signed(Kind::Transition, me, seq, &m, signer);
                sent_at.lock().unwrap().push(Instant::now());
                up.put(m).wait().unwrap();
                seq += 1;
                std::thread::sleep(Duration::from_millis(5));
            }
            drop(up);
            a
        })
    };
    // The replay server's side: when each of a's transitions arrives, and how long after it left.
    let mut arrivals: Vec<(Instant, Duration)> = Vec::new();
    let mut receive_for = |d: Duration, arrivals: &mut Vec<(Instant, Duration)>| {
        let until = Instant::now() + d;
        while Instant::now() < until {
            let mut got = None;
            if server.recv_transition(&mut |m| got = wire::decode_transition(m).ok().map(|(h, _)| h.seq)).unwrap() {
                let now = Instant::now();
                let seq = got.expect("a transition from the bridge decodes") as usize;
                let at = sent_at.lock().unwrap()[seq];
                arrivals.push((now, now - at));
            } else {
                std::thread::sleep(Duration::from_micros(200));
            }
        }
    };
    wait_for("host a's first transition at the replay server", Duration::from_secs(60), || {
        receive_for(Duration::from_millis(200), &mut arrivals);
        !arrivals.is_empty()
    });
    receive_for(Duration::from_secs(3), &mut arrivals);
    let quiet: Vec<Duration> = arrivals.iter().map(|a| a.1).collect();
    let rss_before = rss_of(pid);

    // Host b floods for 20 s.
    let b = Arc::new(peer("host-b", "pw-b"));
    let release = Arc::new(AtomicBool::new(false));
    let hold = release.clone();
    let _b_sub = b
        .declare_subscriber(format!("{ns}/down/**"))
        .callback(move |_| {
            while !hold.load(Ordering::Relaxed) {
                std::thread::sleep(Duration::from_millis(10));
            }
        })
        .wait()
        .unwrap();
    let flood_start = Instant::now();
    let flood_for = Duration::from_secs(20);
    let bound = bridge::learner_host::max_upward_message(&cfg);
    let signer_b = Some(("host-b", &b"pw-b"[..]));
    let large = {
        let b = b.clone();
        let big = envelope::encode_signed(Kind::Transition, bridge::now_us(), 0, &vec![7u8; bound - 4096], signer_b);
        std::thread::spawn(move || {
            let up = b.declare_publisher(keys.up("host-b")).wait().unwrap();
            let mut n = 0u64;
            while flood_start.elapsed() < flood_for {
                up.put(big.clone()).wait().unwrap();
                n += 1;
                std::thread::sleep(Duration::from_millis(10));
            }
            n
        })
    };
    let chatter = {
        let (b, keys) = (b.clone(), bridge::Keys::new(&cfg.transport));
        std::thread::spawn(move || {
            let up = b.declare_publisher(keys.up("host-b")).wait().unwrap();
            let (mut inc, mut seq, mut n) = (bridge::now_us(), 0u64, 0u64);
            let s = HostStatus::default();
            while flood_start.elapsed() < flood_for {
                // 1 000 of each kind per second: a millisecond's worth at a time.
                let due = (flood_start.elapsed().as_secs_f64() * 1000.0) as u64;
                while n < due {
                    if n % 10 == 0 {
                        (inc, seq) = (inc + 1, 0);
                    }
                    up.put(envelope::encode_signed(Kind::Hello, inc, seq, &hello, signer_b)).wait().unwrap();
                    up.put(envelope::encode_signed(Kind::Status, inc, seq, bytemuck::bytes_of(&s), signer_b))
                        .wait()
                        .unwrap();
                    (seq, n) = (seq + 1, n + 1);
                }
                std::thread::sleep(Duration::from_millis(1));
            }
            n
        })
    };
    let mut rss_max = rss_before;
    let mark = arrivals.len();
    while flood_start.elapsed() < flood_for {
        receive_for(Duration::from_millis(200), &mut arrivals);
        rss_max = rss_max.max(rss_of(pid));
    }
    let (large_sent, chatter_sent) = (large.join().unwrap(), chatter.join().unwrap());
    let flooded: Vec<Duration> = arrivals[mark..].iter().map(|a| a.1).collect();
    let weights_seen: Vec<Instant> = a_weights.lock().unwrap().iter().copied().filter(|t| *t >= flood_start).collect();
    release.store(true, Ordering::SeqCst);
    stop.store(true, Ordering::SeqCst);
    let a = a_thread.join().unwrap();
    weights.join().unwrap();

    let p99 = |v: &[Duration]| {
        let mut v = v.to_vec();
        v.sort();
        v[(v.len() * 99 / 100).min(v.len() - 1)]
    };
    let mut gaps: Vec<Duration> = weights_seen.windows(2).map(|w| w[1] - w[0]).collect();
    gaps.push(weights_seen.first().map_or(flood_for, |t| *t - flood_start));
    let worst_gap = gaps.iter().max().copied().unwrap_or(flood_for);
    let hosts = transport::hosts::BridgeHosts::read(&common::run::bridge_hosts_path(&root));
    let refused_b = hosts
        .as_ref()
        .and_then(|f| f.hosts.iter().find(|h| h.host == "host-b"))
        .map(|h| h.refused.clone())
        .unwrap_or_default();
    let grown = rss_max.saturating_sub(rss_before) as f64 / (1 << 20) as f64;
    eprintln!(
        "host a: {} transitions before the flood, p99 {:?}; {} during it, p99 {:?}, max {:?}; its weights during \
         the flood: {} arrivals, longest wait {worst_gap:?}; host b sent {large_sent} messages of {bound} bytes and \
         {chatter_sent} each of hello and status; its refusals {refused_b:?}; bridge RSS {:.1} -> {:.1} MiB",
        quiet.len(),
        p99(&quiet),
        flooded.len(),
        p99(&flooded),
        flooded.iter().max().unwrap(),
        weights_seen.len(),
        rss_before as f64 / (1 << 20) as f64,
        rss_max as f64 / (1 << 20) as f64,
    );
    // What the flood must not do is keep a's transitions out (the code before let 1 112 of ~3 900
    // in) or hold them up for long. The latency itself is the machine's as much as the bridge's:
    // beside a training run on the 2 cores a's p99 went from 3-5 ms to 309 ms with every
    // transition admitted, so it is bounded loosely (a stall takes seconds), and printed.
    let sent_during =
        sent_at.lock().unwrap().iter().filter(|t| **t >= flood_start && **t - flood_start < flood_for).count();
    assert!(
        flooded.len() * 4 >= sent_during * 3,
        "host a got {} of its {sent_during} transitions in through 20 s of flood\n{}",
        flooded.len(),
        log()
    );
    assert!(p99(&flooded) < Duration::from_secs(1), "host a's p99 admission latency under the flood");
    // 200 versions were published during the flood (29 reached a on the old code). The longest
    // wait is printed, not bounded: on a loaded machine this process itself (a's receiver beside
    // b's senders and other tests) can fall half a link timeout behind, and Zenoh then closes
    // and reopens a's link — a's own slowness, not b's doing (4.3 s once, beside a training run).
    assert!(weights_seen.len() >= 100, "host a got {} weights messages during the flood", weights_seen.len());
    assert!(grown < 64.0, "the bridge grew by {grown:.1} MiB");
    for why in ["oversized", "control_flood", "incarnation_rate"] {
        assert!(refused_b.get(why).is_some_and(|&n| n > 0), "host b's {why} was not refused: {refused_b:?}");
    }
    drop((a, b, _a_sub, _b_sub));
    drop(bridge);
}
