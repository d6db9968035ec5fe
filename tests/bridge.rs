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
        let ipc = Ipc::new(&dir.service_prefix(cfg), &cfg.replay, cfg.cloud.max_points);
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
