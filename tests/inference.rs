//! Integration tests: central inference (`actors.inference = "central"`) — the service's batched
//! answers against the actor's own network on the same weights and observations, over both
//! transports and with several actors asking at once; a missing service and a late answer; and a
//! whole run under the supervisor with the service as a real process.

use common::cloud::PaddedCloud;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use common::config::{Config, Preset};
use learner::inference::InferenceService;
use sim::env::{Action, Env};
use tch::{Device, nn::VarStore};
use transport::client::LearnerClient;
use transport::inference::{InferenceClient, InferenceError};
use transport::wire::{self, InferenceResponse, InferenceStatus, Weights};
use transport::{InProc, InferenceServerEnd, Ipc, Transport};

fn cfg() -> Config {
    let sets: Vec<String> = crate::util::TINY.iter().map(|s| s.to_string()).collect();
    Config::resolve(Preset::Cpu, None, &sets).unwrap()
}

fn ipc(c: &Config) -> Ipc {
    Ipc::new(&format!("pointseek-test/{}", crate::util::unique("infer")), &c.replay, c.cloud.max_points)
}

/// Observations of a few random-action steps of seeded episodes.
fn observations(c: &Config, count: usize, seed: u64) -> Vec<PaddedCloud> {
    let mut env = Env::from_config(c).unwrap();
    let mut out = Vec::new();
    let mut e = 0;
    while out.len() < count {
        env.reset(seed + e);
        e += 1;
        for s in 0..6u64 {
            out.push(env.observation());
            let t = env.step(Action::from_index(((seed + e + s) % Action::COUNT as u64) as usize).expect("an action"));
            if t.episode_over {
                break;
            }
        }
    }
    out.truncate(count);
    out
}

/// A network with seeded weights and its weights message.
fn network(c: &Config, seed: i64, version: u64) -> (VarStore, nets::Network, Weights) {
    let _g = crate::util::torch_seeded(seed);
    let vs = VarStore::new(Device::Cpu);
    let net = nets::Network::new(&(vs.root() / "net"), &c.network, 1).unwrap();
    let blob = nets::export_blob(&vs).unwrap();
    (vs, net, Weights { version, learner_step: 0, epsilon: 0.1, network: c.network_fingerprint(), blob })
}

/// Runs the service on its own thread until the returned flag is set.
fn spawn_service<T: Transport>(t: &T, c: &Config) -> (Arc<AtomicBool>, std::thread::JoinHandle<u64>) {
    let stop = Arc::new(AtomicBool::new(false));
    let (t, c, s) = (t.clone(), c.clone(), stop.clone());
    let h = std::thread::spawn(move || {
        // Building its network draws from libtorch's global generator: under the guard.
        let mut service = {
            let _g = crate::util::torch_seeded(0);
            InferenceService::new(&c, &t).unwrap()
        };
        service.run(&s, None).unwrap().answered
    });
    (stop, h)
}

fn argmax(q: &[f32]) -> usize {
    (0..q.len()).max_by(|&a, &b| q[a].total_cmp(&q[b])).unwrap()
}

fn answers_as_the_local_network<T: Transport>(t: T) {
    let mut c = cfg();
    c.actors.count = 3;
    c.actors.inference_gather_us = 2000;
    let (_vs, net, w) = network(&c, 11, 7);
    let (stop, service) = spawn_service(&t, &c);
    let mut learner = LearnerClient::new(&t, &c).unwrap();
    // Three actors ask at once, each about its own observations; every answer must be the local
    // network's Q-values of that actor's observation, computed with the published version.
    let per_actor: Vec<Vec<PaddedCloud>> = (0..3).map(|a| observations(&c, 12, 100 * a as u64)).collect();
    let expected: Vec<Vec<Vec<f32>>> = per_actor
        .iter()
        .map(|obs| obs.iter().map(|o| net.q_values(&o.points, o.num_points).unwrap()).collect())
        .collect();
    // How many requests were answered NoWeights (before the weights are published).
    let early = Arc::new(AtomicUsize::new(0));
    let handles: Vec<_> = per_actor
        .into_iter()
        .enumerate()
        .map(|(a, obs)| {
            let (t, c, early) = (t.clone(), c.clone(), early.clone());
            std::thread::spawn(move || {
                let mut client = InferenceClient::new(&t, &c, a as u32).unwrap();
                let deadline = Instant::now() + Duration::from_secs(60);
                let mut got = Vec::new();
                for o in &obs {
                    loop {
                        match client.q_values(&o.points, o.num_points) {
                            Ok(ans) => {
                                got.push(ans);
                                break;
                            }
                            // The weights may not have reached the service yet.
                            Err(InferenceError::NoWeights) if Instant::now() < deadline => {
                                early.fetch_add(1, Ordering::Relaxed);
                                std::thread::sleep(Duration::from_millis(10))
                            }
                            Err(e) => panic!("actor {a}: {e}"),
                        }
                    }
                }
                got
            })
        })
        .collect();
    // Published once a client was told NoWeights: the first answers are NoWeights, the rest not.
    let deadline = Instant::now() + Duration::from_secs(60);
    while early.load(Ordering::Relaxed) == 0 {
        assert!(Instant::now() < deadline, "no request reached the service");
        std::thread::sleep(Duration::from_millis(1));
    }
    learner.publish_weights(&w).unwrap();
    for (a, h) in handles.into_iter().enumerate() {
        let got = h.join().unwrap();
        assert_eq!(got.len(), expected[a].len());
        for (i, (ans, q)) in got.iter().zip(&expected[a]).enumerate() {
            assert_eq!(ans.policy_version, 7, "actor {a} observation {i}");
            assert_eq!(argmax(&ans.q), argmax(q), "actor {a} observation {i}: {:?} vs local {:?}", ans.q, q);
            let d = ans.q.iter().zip(q).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
            assert!(d < 1e-4, "actor {a} observation {i}: central {:?} vs local {:?}", ans.q, q);
        }
    }
    stop.store(true, Ordering::Relaxed);
    assert_eq!(service.join().unwrap(), 36);
}

fn no_service_is_a_timeout_naming_the_setting<T: Transport>(t: T) {
    let mut c = cfg();
    c.actors.inference_timeout_ms = 200;
    let o = &observations(&c, 1, 5)[0];
    let mut client = InferenceClient::new(&t, &c, 0).unwrap();
    let t0 = Instant::now();
    let e = client.q_values(&o.points, o.num_points).unwrap_err();
    let waited = t0.elapsed();
    assert!(matches!(e, InferenceError::Timeout(_)), "{e:?}");
    assert!(waited >= Duration::from_millis(150) && waited < Duration::from_secs(5), "{waited:?}");
    let msg = e.to_string();
    assert!(msg.contains("actors.inference_timeout_ms") && msg.contains("does not act on older Q-values"), "{msg}");
}

fn a_late_answer_is_never_used<T: Transport>(t: T) {
    let mut c = cfg();
    c.actors.inference_timeout_ms = 150;
    let obs = observations(&c, 2, 9);
    // A stand-in service that answers request 1 only after the client gave up on it (when its
    // request 2 arrives), then request 2: the client must skip the late answer and return the
    // second.
    let server_t = t.clone();
    let (ready_tx, ready_rx) = std::sync::mpsc::channel();
    let fake = std::thread::spawn(move || {
        let mut end = server_t.inference_server_end().unwrap();
        ready_tx.send(()).unwrap();
        let mut next = || {
            let deadline = Instant::now() + Duration::from_secs(20);
            loop {
                let mut h = None;
                end.recv_request(&mut |m| h = Some(wire::decode_inference_request(m).unwrap().0)).unwrap();
                if let Some(h) = h {
                    return (h.actor_id, h.request_id);
                }
                assert!(Instant::now() < deadline, "no request");
                std::thread::sleep(Duration::from_millis(1));
            }
        };
        let (a1, r1) = next();
        let (a2, r2) = next(); // sent only after the client gave up on request 1
        let late = InferenceResponse::new(a1, r1, InferenceStatus::Ok, 3, &[9.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
        let mut end2 = end;
        end2.send_response(late.as_bytes()).unwrap();
        let fresh = InferenceResponse::new(a2, r2, InferenceStatus::Ok, 4, &[0.0, 5.0, 0.0, 0.0, 0.0, 0.0]);
        end2.send_response(fresh.as_bytes()).unwrap();
        (r1, r2)
    });
    // The service end must exist before the client's first request on the iceoryx2 transport.
    ready_rx.recv_timeout(Duration::from_secs(20)).expect("the stand-in service started");
    let mut client = InferenceClient::new(&t, &c, 4).unwrap();
    let e = client.q_values(&obs[0].points, obs[0].num_points).unwrap_err();
    assert!(matches!(e, InferenceError::Timeout(_)), "{e:?}");
    // The same client, more patient with its second request.
    let mut client2 = client;
    client2.set_timeout(Duration::from_secs(10));
    let ans = client2.q_values(&obs[1].points, obs[1].num_points).unwrap();
    let (r1, r2) = fake.join().unwrap();
    assert!(r2 > r1);
    assert_eq!((ans.q[1], ans.policy_version), (5.0, 4), "the late answer to request {r1} was used: {ans:?}");
    assert!(client2.late >= 1, "late answers counted: {}", client2.late);
}

macro_rules! over_both {
    ($($name:ident),*) => {
        mod inproc {
            use super::*;
            $( #[test] fn $name() { super::$name(InProc::new(&cfg().replay)); } )*
        }
        mod iceoryx2 {
            use super::*;
            $( #[test] fn $name() { super::$name(ipc(&cfg())); } )*
        }
    };
}

over_both!(answers_as_the_local_network, no_service_is_a_timeout_naming_the_setting, a_late_answer_is_never_used);

#[test]
fn a_run_with_central_inference_trains_and_its_actors_use_the_service() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join(crate::util::unique("central"));
    let mut args: Vec<String> = vec!["--actors".into(), "2".into(), "--run-dir".into(), run.display().to_string()];
    for s in crate::util::TINY.iter().chain(&[
        "actors.inference=central",
        "rainbow.epsilon_decay_episodes=4",
        "rainbow.epsilon_end=0.2",
    ]) {
        args.push("--set".into());
        args.push(s.to_string());
    }
    let g = crate::util::supervise(&args);
    crate::util::wait_for("the inference service ready", Duration::from_secs(120), || {
        crate::util::pid_of(&run, "inference").is_some()
    });
    crate::util::wait_for("150 learner updates", Duration::from_secs(240), || crate::util::last_update(&run) >= 150);
    // Episodes acted with recent weights went in: the actors' transitions carry versions > 0.
    let eps = std::fs::read_to_string(run.join("metrics/episodes.csv")).unwrap();
    let col = eps.lines().next().unwrap().split(',').position(|c| c == "policy_version").unwrap();
    assert!(
        eps.lines().skip(1).any(|l| l.split(',').nth(col).and_then(|v| v.parse::<u64>().ok()).unwrap_or(0) > 0),
        "no episode acted with weights: {eps}"
    );
    let status = crate::util::stop(g);
    assert!(status.success(), "supervise exited with {status}");
    let log = std::fs::read_to_string(run.join("logs/inference.log")).unwrap();
    assert!(log.contains("inference service ready"), "{log}");
    let stopped = log.lines().find(|l| l.contains("inference service stopped")).unwrap_or_else(|| panic!("{log}"));
    let answered: u64 = stopped
        .split_whitespace()
        .find_map(|w| w.strip_prefix("answered="))
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("{stopped}"));
    // ~300 steps after ε fell to 0.2 within 4 episodes: most of them asked the service.
    assert!(answered >= 50, "the service answered {answered} requests: {stopped}");
}
