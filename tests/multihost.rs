//! Two hosts in two network namespaces joined by a veth pair (link-local 169.254.77.1/.2, nothing
//! else reachable, no multicast: Zenoh's scouting is off): the learner host trains with one local
//! actor, the actor host sends two remote actors' transitions over Zenoh through the bridges, with
//! the secure set-up of the README (mutual TLS, the actor host's password from a 0600 file, its
//! messages signed); the link is cut for 5 s and the remote actors resume by themselves. Needs root
//! (network namespaces); skips with a message where they cannot be made.

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Duration;

use crate::util::{Guard, TINY, last_update, pid_of, stop, wait_for};

const ADDR_A: &str = "169.254.77.1";
const ADDR_B: &str = "169.254.77.2";

/// Two namespaces and the veth between them; removed on drop.
struct Netns {
    a: String,
    b: String,
    veth_a: String,
}

fn ip(args: &[&str]) -> Result<(), String> {
    let out = Command::new("ip").args(args).output().map_err(|e| format!("ip {}: {e}", args.join(" ")))?;
    if out.status.success() {
        Ok(())
    } else {
        Err(format!("ip {}: {}", args.join(" "), String::from_utf8_lossy(&out.stderr).trim()))
    }
}

impl Netns {
    fn make() -> Result<Netns, String> {
        let tag = std::process::id() % 100_000;
        let n = Netns { a: format!("ps-mh-a-{tag}"), b: format!("ps-mh-b-{tag}"), veth_a: format!("psmh{tag}a") };
        let veth_b = format!("psmh{tag}b");
        ip(&["netns", "add", &n.a])?;
        ip(&["netns", "add", &n.b])?;
        ip(&["link", "add", &n.veth_a, "type", "veth", "peer", "name", &veth_b])?;
        ip(&["link", "set", &n.veth_a, "netns", &n.a])?;
        ip(&["link", "set", &veth_b, "netns", &n.b])?;
        ip(&["-n", &n.a, "addr", "add", &format!("{ADDR_A}/30"), "dev", &n.veth_a])?;
        ip(&["-n", &n.b, "addr", "add", &format!("{ADDR_B}/30"), "dev", &veth_b])?;
        for (ns, dev) in [(&n.a, n.veth_a.as_str()), (&n.b, veth_b.as_str())] {
            ip(&["-n", ns, "link", "set", dev, "up"])?;
            ip(&["-n", ns, "link", "set", "lo", "up"])?; // the replay server's stats endpoint
        }
        Ok(n)
    }
    fn link(&self, up: bool) {
        ip(&["-n", &self.a, "link", "set", &self.veth_a, if up { "up" } else { "down" }]).unwrap();
    }
}

impl Drop for Netns {
    fn drop(&mut self) {
        let _ = ip(&["netns", "del", &self.a]); // takes the veth pair with it
        let _ = ip(&["netns", "del", &self.b]);
    }
}

fn host_args(run: &Path, actors: usize, extra: &[String]) -> Vec<String> {
    let mut args: Vec<String> =
        vec!["--actors".into(), actors.to_string(), "--run-dir".into(), run.display().to_string()];
    for s in TINY.iter().map(|s| s.to_string()).chain(extra.iter().cloned()) {
        args.push("--set".into());
        args.push(s);
    }
    args
}

fn supervise_in(ns: &str, args: &[String], log: &Path) -> Guard {
    let log = std::fs::File::create(log).unwrap();
    let child = Command::new("ip")
        .args(["netns", "exec", ns])
        .arg(crate::util::bin("supervise"))
        .args(args)
        .args(["--no-progress", "--ready-timeout", "120", "--stop-timeout", "60"])
        .env("RUST_LOG", "info")
        .stdin(Stdio::null())
        .stdout(log.try_clone().unwrap())
        .stderr(log)
        .spawn()
        .expect("start supervise");
    Guard(Some(child))
}

fn stats_in(ns: &str, run: &Path) -> serde_json::Value {
    let out = Command::new("ip")
        .args(["netns", "exec", ns])
        .arg(crate::util::bin("replay"))
        .args(["stats", "--json", "--run-dir"])
        .arg(run)
        .output()
        .unwrap();
    assert!(out.status.success(), "replay stats: {}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).unwrap()
}

fn host(stats: &serde_json::Value, remote: bool) -> &serde_json::Value {
    stats["hosts"].as_array().unwrap().iter().find(|h| h["remote"] == remote).unwrap_or_else(|| panic!("{stats}"))
}

#[test]
#[ignore = "needs root: makes network namespaces (deploy/test.sh includes it when run as root)"]
fn multihost_remote_actors_train_through_zenoh_and_survive_a_cut_link() {
    let net = Netns::make().unwrap_or_else(|e| panic!("cannot make network namespaces ({e}): run this test as root"));
    let tmp = tempfile::tempdir().unwrap();
    let ns_key = crate::util::unique("mh");
    let (run_a, run_b) = (tmp.path().join(format!("{ns_key}-learner")), tmp.path().join(format!("{ns_key}-actors")));
    let locator = format!("tls/{ADDR_A}:7447");
    let secrets = tmp.path().join("secrets");
    let made = Command::new(crate::util::bin("bridge"))
        .args(["make-secrets", "--dir"])
        .arg(&secrets)
        .args(["--learner", "learner", "--learner-name", ADDR_A, "--actor", "actorhost"])
        .output()
        .expect("bridge make-secrets");
    assert!(made.status.success(), "make-secrets: {}", String::from_utf8_lossy(&made.stderr));
    let s = |f: &str| secrets.join(f).display().to_string();
    let common = |v: &mut Vec<String>| {
        v.push(format!("transport.namespace={ns_key}"));
        v.push("transport.kind=zenoh".into());
        v.push(format!("transport.tls_ca={}", s("ca.pem")));
        v.push(format!("transport.tls_cert={}", s("{host}.pem")));
        v.push(format!("transport.tls_key={}", s("{host}.key")));
    };
    let mut a_extra = vec![
        format!("transport.listen=[\"{locator}\"]"),
        "transport.host=learner".into(),
        format!("transport.dictionary_file={}", s("users.txt")),
    ];
    common(&mut a_extra);
    let mut b_extra = vec![
        format!("transport.connect=[\"{locator}\"]"),
        "transport.host=actorhost".into(),
        format!("transport.password_file={}", s("{host}.password")),
    ];
    common(&mut b_extra);
    let ga = supervise_in(&net.a, &host_args(&run_a, 1, &a_extra), &tmp.path().join("a.log"));
    wait_for("the learner host's bridge", Duration::from_secs(120), || pid_of(&run_a, "bridge").is_some());
    let gb = supervise_in(&net.b, &host_args(&run_b, 2, &b_extra), &tmp.path().join("b.log"));
    let logs = || {
        format!(
            "learner host:\n{}\nactor host:\n{}\nbridge (actor host):\n{}",
            std::fs::read_to_string(tmp.path().join("a.log")).unwrap_or_default(),
            std::fs::read_to_string(tmp.path().join("b.log")).unwrap_or_default(),
            std::fs::read_to_string(run_b.join("logs/bridge.log")).unwrap_or_default()
        )
    };
    wait_for("100 learner updates", Duration::from_secs(300), || last_update(&run_a) >= 100);
    // The host rows come from the bridge's hosts file, written about once a second, while the
    // per-actor counters come from the replay server itself: a remote actor can have inserts
    // before its host's row names it. Wait for the rows, not only the inserts.
    wait_for("both remote actors in their host's row, with inserts", Duration::from_secs(120), || {
        let s = stats_in(&net.a, &run_a);
        let row = |remote: bool| s["hosts"].as_array().and_then(|h| h.iter().find(|h| h["remote"] == remote).cloned());
        matches!((row(false), row(true)), (Some(l), Some(r))
            if r["inserts"].as_u64() > Some(50) && r["actors"] == 2 && l["actors"] == 1)
    });
    let s = stats_in(&net.a, &run_a);
    let (local, remote) = (host(&s, false), host(&s, true));
    assert_eq!(s["hosts"].as_array().unwrap().len(), 2, "{s}");
    assert_eq!(remote["host"], "actorhost", "{s}");
    assert_eq!(remote["actors"], 2, "{s}\n{}", logs());
    assert!(local["inserts"].as_u64().unwrap() > 0, "{s}");
    assert_eq!(local["actors"], 1, "{s}");
    assert!(remote["policy_lag"].as_u64().unwrap() <= replay::stats::STALE_VERSIONS, "remote actors take weights: {s}");
    assert_eq!(s["identity_refused"], 0, "every message was signed by its host: {s}");

    // Cut the link for 5 s.
    let before = remote["inserts"].as_u64().unwrap();
    net.link(false);
    std::thread::sleep(Duration::from_secs(5));
    let during = host(&stats_in(&net.a, &run_a), true)["inserts"].as_u64().unwrap();
    net.link(true);
    wait_for("remote actors to resume", Duration::from_secs(90), || {
        host(&stats_in(&net.a, &run_a), true)["inserts"].as_u64().unwrap() > during + 50
    });
    let s = stats_in(&net.a, &run_a);
    let remote = host(&s, true);
    let missing: u64 = remote["actor_ids"]
        .as_array()
        .unwrap()
        .iter()
        .map(|id| s["actors"][id.as_u64().unwrap().to_string()]["missing"].as_u64().unwrap_or(0))
        .sum();
    eprintln!(
        "link cut: remote inserts {before} before, {during} after 5 s down; then {}; lost on the wire {}, \
         dropped at the actor host {}, missing in actor streams {missing}, refused {}",
        remote["inserts"], remote["lost"], remote["dropped_at_host"], remote["refused"]
    );
    // Only what was in flight may be lost: at most the flow-control window.
    let window = common::config::TransportConfig::default().window as u64;
    assert!(remote["lost"].as_u64().unwrap() <= window, "{s}");
    assert!(missing <= window, "{s}");
    assert_eq!(remote["dropped_at_host"], 0, "a 5 s cut fits the actor host's buffer: {s}");
    assert!(last_update(&run_a) > 100);
    assert!(stop(gb).success(), "actor host: {}", logs());
    assert!(stop(ga).success(), "learner host: {}", logs());
}
