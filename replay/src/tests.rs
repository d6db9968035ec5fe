//! Unit tests of the table and, generic over the transport, of the server and clients.

use common::cloud::PaddedCloud;
use std::time::{Duration, Instant};

use common::config::Config;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use transport::wire::{self, ItemKey, PriorityUpdate, TransitionHeader, Weights};

use crate::server::{Server, SnapshotOptions};
use crate::state::ReplayState;
use crate::table::{RejectReason, Table, TableConfig};
use transport::client::{ActorClient, LearnerClient, LearnerSampleError, SendError};
use transport::wire::NStepTransition;
use transport::{ActorEnd, InProc, Ipc, Transport, TransportError};

const N: usize = 8;

fn cfg(capacity: u64) -> Config {
    let mut c = Config::default();
    c.cloud.max_points = N;
    c.network.stage_points[0] = N;
    c.replay.capacity = capacity;
    c.replay.min_size = 1;
    c.replay.samples_per_insert = 0.0;
    c.replay.error_buffer = 100.0;
    c.replay.deadline_ms = 2_000;
    c.replay.max_batch_size = 512;
    c.replay.queue_depth = 64;
    c
}

fn cloud(i: usize) -> PaddedCloud {
    let pts: Vec<[f32; 3]> = (0..(i % N) + 1).map(|j| [i as f32 * 0.01, j as f32 * 0.5, 1.0]).collect();
    PaddedCloud::from_points(&pts, N)
}

/// What f16 storage gives back; within 2^-11 relative, i.e. < 0.008 cells below 16.
fn f16_rounded(c: &PaddedCloud) -> Vec<f32> {
    let r: Vec<f32> = c.points.iter().map(|&x| half::f16::from_f32(x).to_f32()).collect();
    assert!(r.iter().zip(&c.points).all(|(a, b)| (a - b).abs() <= b.abs() / 2048.0));
    r
}

fn tr<'a>(o: &'a PaddedCloud, no: &'a PaddedCloud, p: Option<f32>) -> NStepTransition<'a> {
    NStepTransition {
        obs: o,
        next_obs: no,
        action: 2,
        n_step_return: 1.5,
        discount: 0.97,
        done: false,
        policy_version: 0,
        priority: p,
        keys: None,
    }
}

/// Fills a table directly (no transport) with `k` transitions of priorities `prio(i)` (each set
/// by a priority update right after its insert: a priority sent with a transition may only lower
/// its entry priority).
fn filled_table(c: &Config, k: usize, prio: impl Fn(usize) -> f32) -> Table {
    let mut t = Table::new(TableConfig::from_config(c));
    for i in 0..k {
        let key = push(&mut t, i, None);
        t.update_priorities(&[PriorityUpdate { key, priority: prio(i) as f64 }]);
    }
    t
}

/// Inserts transition `i` of actor 0's chained stream (obs i → i + 1), with `prio` or none.
fn push(t: &mut Table, i: usize, prio: Option<f32>) -> ItemKey {
    push_obs(t, i, prio, i == 0)
}

/// [`push`], sending observation i too when `both` (the first message, or after a restore: a
/// snapshot keeps stored items, not the streams' pending observations).
fn push_obs(t: &mut Table, i: usize, prio: Option<f32>, both: bool) -> ItemKey {
    let h = TransitionHeader::new(0, 1, i as u64, i as u64, i as u64 + 1, 1, 0.0, 0.9, false, 0, prio, N as u32);
    let (c0, c1) = (cloud(i), cloud(i + 1));
    let new: Vec<(u64, &PaddedCloud)> =
        if both { vec![(i as u64, &c0), (i as u64 + 1, &c1)] } else { vec![(i as u64 + 1, &c1)] };
    t.insert_message(&wire::encode_transition(&h, &new), 0).expect("valid")
}

#[test]
fn new_transitions_enter_at_the_running_max_priority_and_it_survives_a_snapshot() {
    let mut c = cfg(16);
    c.replay.default_priority = 1.0;
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("replay/snapshot.safetensors");
    let mut state = ReplayState::new(&c);
    // Before any update: the configured initial maximum.
    let k0 = push(&mut state.table, 0, None);
    let k1 = push(&mut state.table, 1, None);
    assert_eq!(state.table.priority(k0), Some(1.0));
    assert_eq!(state.table.insert_priority(), 1.0);
    // The learner raises one priority to 3.5 and lowers another: fresh data now enters at 3.5.
    state
        .table
        .update_priorities(&[PriorityUpdate { key: k0, priority: 3.5 }, PriorityUpdate { key: k1, priority: 0.2 }]);
    let k2 = push(&mut state.table, 2, None);
    assert_eq!(state.table.priority(k2), Some(3.5));
    // Lowering every priority again does not lower the running maximum (PER: max over all i < t).
    state
        .table
        .update_priorities(&[PriorityUpdate { key: k0, priority: 0.5 }, PriorityUpdate { key: k2, priority: 0.5 }]);
    let k3 = push(&mut state.table, 3, None);
    assert_eq!(state.table.priority(k3), Some(3.5));
    // A priority sent with a transition may lower its entry priority, not raise it (nor the max).
    let k4 = push(&mut state.table, 4, Some(6.0));
    assert_eq!(state.table.priority(k4), Some(3.5));
    assert_eq!(state.table.counters().counts.priorities_clamped, 1);
    let k5 = push(&mut state.table, 5, Some(0.25));
    assert_eq!(state.table.priority(k5), Some(0.25));
    assert_eq!(state.table.insert_priority(), 3.5);
    state.table.update_priorities(&[PriorityUpdate { key: k5, priority: 6.0 }]);
    // The maximum is part of the snapshot: a restored table inserts at the same level.
    crate::snapshot::write(&state, &c, &path).unwrap();
    let mut back = crate::snapshot::restore(&path, &c).unwrap();
    assert_eq!(back.table.insert_priority(), 6.0);
    let k6 = push_obs(&mut back.table, 6, None, true);
    assert_eq!(back.table.priority(k6), Some(6.0));
    let (_, _, max_leaf) = back.table.priority_stats();
    assert!((max_leaf - 6.0f64.powf(c.replay.priority_exponent)).abs() < 1e-9);
}

/// Issue 30: a sender's priority raised the running maximum, forever and into snapshots.
#[test]
fn sent_priorities_cannot_raise_the_running_maximum_and_updates_are_capped() {
    let mut c = cfg(16);
    c.replay.default_priority = 1.0;
    c.replay.max_priority = 50.0;
    let mut state = ReplayState::new(&c);
    // A poisoned transition asks for an enormous (finite) priority: stored at the running max.
    let k0 = push(&mut state.table, 0, Some(1e30));
    assert_eq!(state.table.priority(k0), Some(1.0));
    assert_eq!(state.table.insert_priority(), 1.0);
    let k1 = push(&mut state.table, 1, None);
    assert_eq!(state.table.priority(k1), Some(1.0));
    // A priority update above the ceiling is applied at the ceiling, and counted.
    let (applied, _, invalid) = state.table.update_priorities(&[PriorityUpdate { key: k1, priority: f32::MAX as f64 }]);
    assert_eq!((applied, invalid), (1, 0));
    assert_eq!(state.table.priority(k1), Some(50.0));
    assert_eq!(state.table.insert_priority(), 50.0);
    assert_eq!(state.table.counters().counts.updates_clamped, 1);
    assert_eq!(state.table.counters().counts.priorities_clamped, 1);
    // A snapshot written under a higher ceiling restores under today's.
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("snap.safetensors");
    crate::snapshot::write(&state, &c, &path).unwrap();
    let mut lower = c.clone();
    lower.replay.max_priority = 10.0;
    let back = crate::snapshot::restore(&path, &lower).unwrap();
    assert_eq!(back.table.insert_priority(), 10.0);
    assert_eq!(back.table.priority(k1), Some(10.0));
}

#[test]
fn sampling_frequencies_match_priorities_chi_square() {
    let mut c = cfg(16);
    c.replay.priority_exponent = 0.5;
    let prios = [1.0f32, 4.0, 9.0, 16.0, 0.25, 2.25, 36.0, 1.0];
    let mut t = filled_table(&c, prios.len(), |i| prios[i]);
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let draws = 200_000usize;
    let mut counts = vec![0usize; prios.len()];
    for _ in 0..draws / 500 {
        for k in t.sample(500, &mut rng).unwrap().keys {
            counts[k.slot as usize] += 1;
        }
    }
    let w: Vec<f64> = prios.iter().map(|&p| (p as f64).sqrt()).collect();
    let total: f64 = w.iter().sum();
    let chi2: f64 = counts
        .iter()
        .zip(&w)
        .map(|(&o, &wi)| {
            let e = draws as f64 * wi / total;
            (o as f64 - e).powi(2) / e
        })
        .sum();
    // 7 degrees of freedom: P(chi2 > 24.3) = 0.001.
    assert!(chi2 < 24.3, "chi-square {chi2} too large: counts {counts:?}");
    // And uniform sampling really is uniform.
    c.replay.prioritized = false;
    let mut u = filled_table(&c, prios.len(), |i| prios[i]);
    let mut counts = vec![0usize; prios.len()];
    for _ in 0..draws / 500 {
        for k in u.sample(500, &mut rng).unwrap().keys {
            counts[k.slot as usize] += 1;
        }
    }
    let e = draws as f64 / prios.len() as f64;
    let chi2: f64 = counts.iter().map(|&o| (o as f64 - e).powi(2) / e).sum();
    assert!(chi2 < 24.3, "uniform chi-square {chi2}: {counts:?}");
}

#[test]
fn importance_weights_are_correct() {
    let mut c = cfg(8);
    c.replay.priority_exponent = 1.0;
    c.replay.is_beta_start = 0.5;
    c.replay.is_beta_end = 1.0;
    c.replay.beta_anneal_inserts = 8; // 4 inserts: β = 0.75
    let prios = [1.0f32, 2.0, 3.0, 4.0];
    let mut t = filled_table(&c, 4, |i| prios[i]);
    assert!((t.beta() - 0.75).abs() < 1e-12);
    let b = t.sample(64, &mut ChaCha8Rng::seed_from_u64(1)).unwrap();
    for (k, (&w, &p)) in b.keys.iter().zip(b.is_weights.iter().zip(&b.probabilities)) {
        let pi = prios[k.slot as usize] as f64 / 10.0;
        assert!((p as f64 - pi).abs() < 1e-6);
        let max_w = (4.0 * 0.1f64).powf(-0.75);
        let want = (4.0 * pi).powf(-0.75) / max_w;
        assert!((w as f64 - want).abs() < 1e-5, "slot {} weight {w} want {want}", k.slot);
    }
    assert!(b.is_weights.iter().all(|&w| w <= 1.0 + 1e-6));
    // Annealed to the end value and capped there.
    let t2 = filled_table(&c, 8, |_| 1.0);
    assert_eq!(t2.beta(), 1.0);
}

#[test]
fn stale_priority_updates_are_dropped_and_counted() {
    let c = cfg(4);
    let mut t = filled_table(&c, 4, |_| 1.0);
    let b = t.sample(4, &mut ChaCha8Rng::seed_from_u64(0)).unwrap();
    let old: ItemKey = b.keys[0];
    // Evict everything by inserting 4 more (a new table of 8 inserts into capacity 4).
    let mut t = filled_table(&c, 8, |_| 1.0);
    let slot_occupant = ItemKey { generation: old.generation + 4, slot: old.slot, _pad: 0 };
    let before = t.priority(slot_occupant).unwrap();
    let (applied, dropped, invalid) = t.update_priorities(&[
        PriorityUpdate { key: old, priority: 100.0 },
        PriorityUpdate { key: slot_occupant, priority: 5.0 },
        PriorityUpdate { key: ItemKey { generation: 0, slot: 99, _pad: 0 }, priority: 1.0 },
        PriorityUpdate { key: slot_occupant, priority: f64::NAN },
    ]);
    assert_eq!((applied, dropped, invalid), (1, 1, 2));
    assert_eq!(before, 1.0);
    assert_eq!(t.priority(slot_occupant), Some(5.0));
    assert_eq!(t.priority(old), None);
    assert_eq!(t.counters().counts.updates_dropped, 1);
}

#[test]
fn observations_are_stored_once_and_freed_on_eviction() {
    let c = cfg(4);
    let t = filled_table(&c, 4, |_| 1.0);
    // 4 chained transitions share 5 observations (plus none pending beyond the window).
    assert_eq!(t.observations(), 5);
    let t = filled_table(&c, 40, |_| 1.0);
    // Capacity 4: 4 items referencing 5 observations, plus the stream's window (16 newest).
    assert!(t.observations() <= 5 + wire::OBS_WINDOW as usize, "{}", t.observations());
    assert_eq!(t.len(), 4);
    assert_eq!(t.counters().evicted, 36);
}

#[test]
fn snapshot_restore_gives_identical_sampling() {
    let mut c = cfg(32);
    c.replay.samples_per_insert = 2.0;
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("replay/snapshot.safetensors");
    let mut state = ReplayState::new(&c);
    state.table = filled_table(&c, 50, |i| (i % 7) as f32 + 0.5);
    state.table.update_priorities(&[PriorityUpdate {
        key: ItemKey { generation: 45, slot: 45 % 32, _pad: 0 },
        priority: 9.0,
    }]);
    state.limiter.on_insert(50);
    crate::snapshot::write(&state, &c, &path).unwrap();
    let mut back = crate::snapshot::restore(&path, &c).unwrap();
    assert_eq!(back.table.len(), state.table.len());
    assert_eq!(back.table.counters(), state.table.counters());
    assert_eq!(back.limiter, state.limiter);
    for _ in 0..5 {
        let a = state.table.sample(16, &mut state.rng).unwrap();
        let b = back.table.sample(16, &mut back.rng).unwrap();
        assert_eq!(a, b);
    }
    // Incompatible config: refused with a diff naming the field.
    let mut other = c.clone();
    other.replay.capacity = 64;
    let e = crate::snapshot::restore(&path, &other).unwrap_err().to_string();
    assert!(e.contains("replay.capacity: snapshot 32, config 64"), "{e}");
    // A corrupt file is refused, and a failed write leaves the good snapshot in place.
    let mut bytes = std::fs::read(&path).unwrap();
    let good = bytes.clone();
    let last = bytes.len() - 3;
    bytes[last] ^= 0xff;
    let bad = dir.path().join("bad.safetensors");
    std::fs::write(&bad, &bytes).unwrap();
    assert!(crate::snapshot::restore(&bad, &c).unwrap_err().to_string().contains("checksum"));
    std::fs::write(&bad, b"not a snapshot").unwrap();
    assert!(crate::snapshot::restore(&bad, &c).is_err());
    assert_eq!(std::fs::read(&path).unwrap(), good);
}

// ---- the same suite over both transports ---------------------------------------------------

fn ipc(c: &Config) -> Ipc {
    use std::sync::atomic::{AtomicU64, Ordering};
    static K: AtomicU64 = AtomicU64::new(0);
    Ipc::new(&format!("pointseek-test/{}-{}", std::process::id(), K.fetch_add(1, Ordering::Relaxed)), &c.replay, N)
}

fn roundtrip<T: Transport>(t: T, c: &Config) {
    let server = Server::spawn(c, t.clone(), None).unwrap();
    let mut actor = ActorClient::new(&t, c, 3).unwrap();
    let clouds: Vec<PaddedCloud> = (0..30).map(cloud).collect();
    for i in 0..20 {
        actor.send(&tr(&clouds[i], &clouds[i + 3], Some(1.0 + i as f32))).unwrap();
    }
    let mut learner = LearnerClient::new(&t, c).unwrap();
    let b = learner.sample(16, Duration::from_secs(5)).unwrap();
    assert_eq!(b.len(), 16);
    for i in 0..16 {
        let g = b.keys[i].generation as usize;
        let n = N * 3;
        assert_eq!(&b.obs[i * n..(i + 1) * n], &f16_rounded(&clouds[g]), "obs of item {g}");
        assert_eq!(&b.next_obs[i * n..(i + 1) * n], &f16_rounded(&clouds[g + 3]));
        assert_eq!(b.obs_num_points[i] as usize, clouds[g].num_points);
        assert_eq!(b.actions[i], 2);
        assert_eq!(b.actor_ids[i], 3);
    }
    learner.update_priorities(&b.keys, &[0.5; 16]).unwrap();
    // Weights: newest only, and the new version becomes acceptable.
    learner
        .publish_weights(&Weights { version: 1, learner_step: 1, epsilon: 0.3, network: 0, blob: vec![1, 2, 3] })
        .unwrap();
    learner
        .publish_weights(&Weights { version: 2, learner_step: 2, epsilon: 0.2, network: 0, blob: vec![4; 100] })
        .unwrap();
    let deadline = Instant::now() + Duration::from_secs(5);
    let w = loop {
        if let Some(w) = actor.newest_weights().unwrap()
            && w.version == 2
        {
            break w;
        }
        assert!(Instant::now() < deadline, "no weights");
        std::thread::sleep(Duration::from_millis(1));
    };
    assert_eq!(w.blob, vec![4; 100]);
    assert!(actor.newest_weights().unwrap().is_none());
    let mut t2 = tr(&clouds[20], &clouds[23], None);
    t2.policy_version = 2;
    actor.send(&t2).unwrap();
    let state = server.stop().unwrap();
    assert_eq!(state.table.len(), 21);
    assert_eq!(state.table.rejected_total(), 0);
    // 20 transitions over 23 + 1 observations, each sent once.
    assert_eq!(state.table.observations(), 24);
    assert_eq!(state.table.counters().counts.updates_applied, 16);
    assert_eq!(state.table.counters().actors[&3].inserts, 21);
}

/// Transitions that name their observations by key (as the adder's do): each observation is sent
/// and stored once, a transition to itself carries one, and what is sampled is what was sent.
fn keyed_observations_are_sent_once<T: Transport>(t: T, c: &Config) {
    use transport::wire::ObsKeys;
    let server = Server::spawn(c, t.clone(), None).unwrap();
    let mut actor = ActorClient::new(&t, c, 4).unwrap();
    let clouds: Vec<PaddedCloud> = (0..30).map(cloud).collect();
    for i in 0..20 {
        let mut x = tr(&clouds[i], &clouds[i + 3], Some(1.0));
        x.keys = Some(ObsKeys { obs: 100 + i as u64, next_obs: 103 + i as u64 });
        actor.send(&x).unwrap();
    }
    let mut x = tr(&clouds[25], &clouds[25], Some(1.0));
    x.keys = Some(ObsKeys { obs: 125, next_obs: 125 });
    actor.send(&x).unwrap();
    let mut learner = LearnerClient::new(&t, c).unwrap();
    let b = learner.sample(16, Duration::from_secs(5)).unwrap();
    let n = N * 3;
    for i in 0..16 {
        let g = b.keys[i].generation as usize;
        let (o, no) = if g == 20 { (25, 25) } else { (g, g + 3) };
        assert_eq!(&b.obs[i * n..(i + 1) * n], &f16_rounded(&clouds[o]), "obs of item {g}");
        assert_eq!(&b.next_obs[i * n..(i + 1) * n], &f16_rounded(&clouds[no]), "next obs of item {g}");
    }
    let state = server.stop().unwrap();
    assert_eq!(state.table.len(), 21);
    assert_eq!(state.table.rejected_total(), 0);
    // Observations 0..23 once each, and observation 25 once for the transition to itself.
    assert_eq!(state.table.observations(), 24);
}

fn validation<T: Transport>(t: T, c: &Config) {
    let server = Server::spawn(c, t.clone(), None).unwrap();
    let mut actor = ActorClient::new(&t, c, 1).unwrap();
    let good = cloud(1);
    let good2 = cloud(2);
    let mut nan = cloud(3);
    nan.points[0] = f32::NAN;
    let mut far = cloud(4);
    far.points[1] = 1e4;
    let mut inf = cloud(5);
    inf.points[2] = f32::INFINITY;
    actor.send(&tr(&good, &good2, None)).unwrap();
    type Forge = Box<dyn Fn(&mut TransitionHeader)>;
    let bad: Vec<(RejectReason, Forge)> = vec![
        (RejectReason::ActionRange, Box::new(|h| h.action = 6)),
        (RejectReason::NonFinite, Box::new(|h| h.n_step_return = f32::NAN)),
        (RejectReason::NonFinite, Box::new(|h| h.priority = f32::INFINITY)),
        (RejectReason::DiscountRange, Box::new(|h| h.discount = 1.5)),
        (RejectReason::BadFlag, Box::new(|h| h.done = 7)),
        (RejectReason::UnknownPolicyVersion, Box::new(|h| h.policy_version = 99)),
        (RejectReason::Shape, Box::new(|h| h.max_points = N as u32 + 1)),
        (RejectReason::UnknownObservation, Box::new(|h| h.next_obs_seq = 1000)),
        (RejectReason::WireVersion, Box::new(|h| h.wire_version = 99)),
        (RejectReason::Malformed, Box::new(|h| h.magic = 1)),
    ];
    for (_, f) in &bad {
        actor.send_raw(&tr(&good, &good2, None), Some(f.as_ref())).unwrap();
    }
    actor.send(&tr(&nan, &good, None)).unwrap();
    actor.send(&tr(&good, &far, None)).unwrap();
    actor.send(&tr(&inf, &good, None)).unwrap();
    // Raw garbage straight onto the transport: must not crash the server.
    let mut end = t.actor_end().unwrap();
    end.send_transition(3, &mut |b| b.copy_from_slice(&[1, 2, 3]), Duration::from_secs(2)).unwrap();
    end.send_transition(0, &mut |_| {}, Duration::from_secs(2)).unwrap();
    // A valid message cut short, and one claiming more inline observations than it carries.
    let h = TransitionHeader::new(1, actor.incarnation(), 99, 0, 1, 0, 0.0, 0.9, false, 0, None, N as u32);
    let full = wire::encode_transition(&h, &[(50, &good)]);
    end.send_transition(full.len() - 4, &mut |b| b.copy_from_slice(&full[..full.len() - 4]), Duration::from_secs(2))
        .unwrap();
    let mut lying = wire::encode_transition(&h, &[]);
    lying[12] = 2;
    end.send_transition(lying.len(), &mut |b| b.copy_from_slice(&lying), Duration::from_secs(2)).unwrap();
    // Client-side shape check.
    let small = PaddedCloud::from_points(&[[0.0; 3]], N - 1);
    assert!(matches!(actor.send(&tr(&small, &good, None)), Err(SendError::Shape { .. })));
    actor.send(&tr(&good2, &good, None)).unwrap();
    let deadline = Instant::now() + Duration::from_secs(5);
    while server.stats().inserts_total < 2 {
        assert!(Instant::now() < deadline);
        std::thread::sleep(Duration::from_millis(5));
    }
    let state = server.stop().unwrap();
    assert_eq!(state.table.len(), 2, "only the two good transitions are stored");
    let r = &state.table.counters().rejected;
    let mut want = vec![0u64; RejectReason::ALL.len()];
    for (reason, _) in &bad {
        want[reason.index()] += 1;
    }
    want[RejectReason::NonFinite.index()] += 2; // nan and inf clouds
    want[RejectReason::CoordinateRange.index()] += 1;
    want[RejectReason::Malformed.index()] += 4; // raw garbage, truncated, lying count
    // The wire-version and bad-magic forgeries still carry stream numbers the server never
    // parsed, so no gap is invented from them.
    assert_eq!(r, &want, "rejected by reason ({:?})", RejectReason::ALL);
}

/// The server's stats once `pred` holds of them (they are refreshed every 100 ms); panics naming
/// `what` after 10 s.
fn stats_when(server: &Server, what: &str, pred: impl Fn(&crate::stats::Stats) -> bool) -> crate::stats::Stats {
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        let s = server.stats();
        if pred(&s) {
            return s;
        }
        assert!(Instant::now() < deadline, "stats never showed {what}: {s:?}");
        std::thread::sleep(Duration::from_millis(5));
    }
}

fn rate_limited<T: Transport>(t: T, c: &Config) {
    let mut c = c.clone();
    c.replay.min_size = 10;
    c.replay.samples_per_insert = 4.0;
    c.replay.error_buffer = 20.0;
    let server = Server::spawn(&c, t.clone(), None).unwrap();
    let mut actor = ActorClient::new(&t, &c, 0).unwrap();
    actor.set_deadline(Duration::from_millis(300));
    let mut learner = LearnerClient::new(&t, &c).unwrap();
    // Before min_size: sampling times out (rather than hanging).
    let t0 = Instant::now();
    assert!(matches!(learner.sample(4, Duration::from_millis(200)), Err(LearnerSampleError::RateLimited)));
    assert!(t0.elapsed() < Duration::from_secs(3));
    let clouds: Vec<PaddedCloud> = (0..200).map(cloud).collect();
    // Insert until the limiter holds the actor back: the send times out at its deadline.
    let mut sent = 0;
    let err = loop {
        match actor.send(&tr(&clouds[sent % 190], &clouds[sent % 190 + 1], None)) {
            Ok(()) => sent += 1,
            Err(e) => break e,
        }
        assert!(sent < 10_000, "never blocked");
    };
    assert!(matches!(err, SendError::Transport(TransportError::Timeout(_))), "{err}");
    // Stats are refreshed every 100 ms: wait for the ones that saw the inserts held back.
    let s = stats_when(&server, "inserts held back", |s| s.insert_blocked_s > 0.0);
    let diff = s.inserts_total as f64 * 4.0 - s.sampled_total as f64;
    assert!(diff <= 4.0 * 10.0 + 20.0, "ratio outside its buffer: diff {diff}");
    assert!(s.insert_blocked_s > 0.0);
    // Sample as much as allowed: the limiter stops us within the buffer.
    let mut sampled = 0u64;
    while learner.sample(4, Duration::from_millis(100)).is_ok() {
        sampled += 4;
        assert!(sampled < 10_000);
    }
    let s = stats_when(&server, "every sample counted", |s| s.sampled_total >= sampled && s.sample_timeouts >= 2);
    let diff = s.inserts_total as f64 * 4.0 - s.sampled_total as f64;
    assert!((20.0..24.0).contains(&diff), "diff {diff} outside [40 - 20, 40 - 20 + batch)");
    assert!(s.sample_timeouts >= 2);
    server.stop().unwrap();
}

fn restart_is_a_new_stream<T: Transport>(t: T, c: &Config) {
    let server = Server::spawn(c, t.clone(), None).unwrap();
    let clouds: Vec<PaddedCloud> = (0..10).map(cloud).collect();
    {
        let mut a = ActorClient::new(&t, c, 5).unwrap();
        for i in 0..4 {
            a.send(&tr(&clouds[i], &clouds[i + 1], None)).unwrap();
        }
    }
    let mut a = ActorClient::new(&t, c, 5).unwrap();
    for i in 0..3 {
        a.send(&tr(&clouds[i], &clouds[i + 1], None)).unwrap();
    }
    let state = server.stop().unwrap();
    let ac = &state.table.counters().actors[&5];
    assert_eq!((ac.inserts, ac.restarts, ac.gaps, ac.rejected), (7, 1, 0, 0));
}

macro_rules! over_both {
    ($($name:ident),*) => {
        mod inproc {
            use super::*;
            $( #[test] fn $name() { let c = cfg(64); super::$name(InProc::new(&c.replay), &c); } )*
        }
        mod iceoryx2 {
            use super::*;
            $( #[test] fn $name() { let c = cfg(64); super::$name(ipc(&c), &c); } )*
        }
    };
}

over_both!(roundtrip, keyed_observations_are_sent_once, validation, rate_limited, restart_is_a_new_stream);

#[test]
fn shutdown_snapshot_and_restore_through_the_server() {
    let mut c = cfg(64);
    c.replay.min_size = 5;
    let dir = tempfile::tempdir().unwrap();
    let snap =
        SnapshotOptions { dir: dir.path().join("replay"), restore: false, on_shutdown: true, interval: None, keep: 2 };
    let t = InProc::new(&c.replay);
    let server = Server::spawn(&c, t.clone(), Some(snap.clone())).unwrap();
    let mut a = ActorClient::new(&t, &c, 0).unwrap();
    let clouds: Vec<PaddedCloud> = (0..12).map(cloud).collect();
    for i in 0..10 {
        a.send(&tr(&clouds[i], &clouds[i + 1], None)).unwrap();
    }
    let deadline = Instant::now() + Duration::from_secs(5);
    while server.stats().inserts_total < 10 {
        assert!(Instant::now() < deadline);
        std::thread::sleep(Duration::from_millis(5));
    }
    let p = server.shared().request_snapshot(Duration::from_secs(5)).unwrap();
    assert_eq!(p, snap.dir.join("snap-00000001"));
    assert!(p.join("manifest.json").exists() && p.join(crate::store::TABLE_FILE).exists());
    server.stop().unwrap();
    let t = InProc::new(&c.replay);
    let server = Server::spawn(&c, t.clone(), Some(SnapshotOptions { restore: true, ..snap })).unwrap();
    let mut l = LearnerClient::new(&t, &c).unwrap();
    let b = l.sample(8, Duration::from_secs(2)).unwrap();
    assert_eq!(b.table_size, 10);
    server.stop().unwrap();
}

#[test]
fn periodic_snapshots_keep_the_last_k_and_restore_falls_back_past_a_corrupt_one() {
    use crate::store::SnapshotStore;
    let mut c = cfg(64);
    c.replay.min_size = 5;
    let dir = tempfile::tempdir().unwrap();
    let sdir = dir.path().join("replay");
    let snap = SnapshotOptions {
        dir: sdir.clone(),
        restore: false,
        on_shutdown: false,
        interval: Some(Duration::from_millis(30)),
        keep: 2,
    };
    // What a server killed mid-snapshot left (pid 1 is not this test): the next snapshot removes it.
    std::fs::create_dir_all(sdir.join(".tmp-snap-00000007-1")).unwrap();
    let t = InProc::new(&c.replay);
    let server = Server::spawn(&c, t.clone(), Some(snap.clone())).unwrap();
    let mut a = ActorClient::new(&t, &c, 0).unwrap();
    let clouds: Vec<PaddedCloud> = (0..12).map(cloud).collect();
    let store = SnapshotStore::new(&sdir, 2);
    let inserts_of = |d: &std::path::Path| SnapshotStore::read_dir(d).unwrap().0.inserts;
    for i in 0..10 {
        a.send(&tr(&clouds[i], &clouds[i + 1], None)).unwrap();
        // Each transition is in a snapshot before the next is sent.
        let deadline = Instant::now() + Duration::from_secs(10);
        while store.list().first().is_none_or(|d| inserts_of(d) < i as u64 + 1) {
            assert!(Instant::now() < deadline, "no snapshot with {} inserts", i + 1);
            std::thread::sleep(Duration::from_millis(5));
        }
    }
    server.stop().unwrap();
    // Only the newest 2 are kept, no temporary directory is left, and the newest holds all 10.
    let list = store.list();
    assert_eq!(list.len(), 2, "{list:?}");
    assert_eq!(std::fs::read_dir(&sdir).unwrap().count(), 2);
    let loaded = store.load_latest(&c).unwrap();
    assert_eq!(loaded.state.as_ref().unwrap().table.len(), 10);
    assert_eq!(loaded.from.as_ref(), Some(&list[0]));
    // A corrupt newest snapshot is refused by name and the previous one is used.
    let older = inserts_of(&list[1]);
    let f = list[0].join(crate::store::TABLE_FILE);
    let mut bytes = std::fs::read(&f).unwrap();
    let k = bytes.len() / 2;
    bytes[k] ^= 0x40;
    std::fs::write(&f, bytes).unwrap();
    let loaded = store.load_latest(&c).unwrap();
    assert_eq!(loaded.from.as_ref(), Some(&list[1]));
    assert_eq!(loaded.state.unwrap().table.counters().inserts, older);
    assert_eq!(loaded.refused.len(), 1);
    let why = loaded.refused[0].to_string();
    assert!(why.contains(&f.display().to_string()) && why.contains("checksum"), "{why}");
    // A truncated manifest of the other one too: nothing usable, start empty, both reported.
    std::fs::write(list[1].join("manifest.json"), "{").unwrap();
    let loaded = store.load_latest(&c).unwrap();
    assert!(loaded.state.is_none() && loaded.refused.len() == 2);
    // An incompatible config is an error naming the field, not an empty start.
    let mut other = c.clone();
    other.replay.capacity = 128;
    let server_dir = dir.path().join("replay2");
    let t2 = InProc::new(&c.replay);
    let s2 = Server::spawn(
        &c,
        t2,
        Some(SnapshotOptions { dir: server_dir.clone(), restore: false, on_shutdown: true, interval: None, keep: 2 }),
    )
    .unwrap();
    s2.stop().unwrap();
    let e = SnapshotStore::new(&server_dir, 2).load_latest(&other).unwrap_err().to_string();
    assert!(e.contains("replay.capacity: snapshot 64, config 128"), "{e}");
    // No snapshot at all: a restoring server starts empty.
    let t3 = InProc::new(&c.replay);
    let empty =
        SnapshotOptions { dir: dir.path().join("none"), restore: true, on_shutdown: false, interval: None, keep: 2 };
    let s3 = Server::spawn(&c, t3, Some(empty)).unwrap();
    assert_eq!(s3.stop().unwrap().table.len(), 0);
}

/// A transition of actor `actor` (its first: both observations sent) at time `now_ms`.
fn first_of(t: &mut Table, actor: u32, now_ms: u64) -> Result<ItemKey, RejectReason> {
    let h = TransitionHeader::new(actor, 1, 0, 0, 1, 1, 0.0, 0.9, false, 0, None, N as u32);
    // Coordinates within `replay.max_abs_coord` (cloud(i) puts x at i / 100).
    let (c0, c1) = (cloud(actor as usize % 64), cloud(actor as usize % 64 + 1));
    t.insert_message(&wire::encode_transition(&h, &[(0, &c0), (1, &c1)]), now_ms)
}

/// Issue 30: every new actor id got a stream pinning up to 16 observations, never removed, so a
/// flood of ids grew the table's memory without bound whatever its capacity.
#[test]
fn a_flood_of_actor_ids_is_bounded_by_the_capacity_and_idle_streams_give_their_place() {
    let mut c = cfg(64);
    c.replay.stream_idle_s = 1.0;
    let mut t = Table::new(TableConfig::from_config(&c));
    let ids = 5_000u32;
    for a in 0..ids {
        let _ = first_of(&mut t, 1_000_000 + a, 10_000);
    }
    // Capacity 64: at most 64 items (2 observations each) plus 64 / 16 = 4 streams' windows.
    let bound = 2 * 64 + 64;
    assert!(t.observations() <= bound, "{} observations held for capacity 64 after {ids} ids", t.observations());
    assert!(t.counters().actors.len() <= 4, "{} actors' counters kept", t.counters().actors.len());
    assert_eq!(t.streams(), 4);
    let refused = t.counters().rejected[RejectReason::TooManyStreams.index()];
    assert_eq!(refused, ids as u64 - 4);
    // A stream silent for `stream_idle_s` gives its place to a new id; the others stay.
    assert_eq!(first_of(&mut t, 7, 10_999), Err(RejectReason::TooManyStreams));
    first_of(&mut t, 7, 11_000).expect("the stream silent longest gave its place");
    assert_eq!((t.streams(), t.counters().counts.streams_expired), (4, 1));
    assert!(t.counters().actors.contains_key(&7));
    assert!(t.observations() <= bound);
}

/// Issue 30: a snapshot that does not decode was written "successfully" (the read-back only
/// compared its bytes with the manifest) and then restored as an empty table, the good one
/// pruned. The read-back now decodes it in full: the write fails and the previous one stays.
#[test]
fn a_snapshot_that_does_not_decode_fails_its_write_and_the_previous_one_stays() {
    use crate::store::SnapshotStore;
    let c = cfg(16);
    let dir = tempfile::tempdir().unwrap();
    let store = SnapshotStore::new(&dir.path().join("replay"), 1);
    let mut state = ReplayState::new(&c);
    for i in 0..5 {
        push(&mut state.table, i, None);
    }
    let good = store.save(&state, &c).unwrap();
    let restores_the_good_one = |store: &SnapshotStore| {
        assert_eq!(store.list(), vec![good.clone()], "the previous snapshot stays, nothing else");
        let loaded = store.load_latest(&c).unwrap();
        assert_eq!(loaded.from.as_deref(), Some(good.as_path()));
        assert_eq!(loaded.state.expect("restored").table.len(), 5);
    };
    // State that encodes but does not decode (JSON writes a non-finite number as null).
    let mut bad = ReplayState::new(&c);
    bad.table = state.table.clone();
    bad.insert_blocked_s = f64::INFINITY;
    let e = store.save(&bad, &c).expect_err("a snapshot no restore can read must not be written");
    assert!(e.to_string().contains("read-back"), "{e}");
    restores_the_good_one(&store);
    // Counters of ~320 000 actors (as a build without a bound on streams could gather): a
    // metadata header past safetensors' 100 MB limit (which safetensors 0.8 refuses to encode).
    let huge = crate::table::ActorCounters {
        inserts: u64::MAX,
        rejected: u64::MAX,
        gaps: u64::MAX,
        missing: u64::MAX,
        restarts: u64::MAX,
        last_seen_ms: u64::MAX,
        incarnation: u64::MAX,
        received_this_incarnation: u64::MAX,
        policy_version: u64::MAX,
    };
    for a in 0..320_000u32 {
        state.table.counters.actors.insert(4_000_000_000 - a, huge.clone());
    }
    let e = store.save(&state, &c).expect_err("a header past the limit must not be written");
    assert!(e.to_string().contains("header too large"), "{e}");
    restores_the_good_one(&store);
}

/// Issue 30: a crafted transition number of `u64::MAX` overflowed `seq + 1` (a panic in debug
/// builds, a wrapped stream in release), and a huge jump poisoned the stream for its actor.
#[test]
fn crafted_sequence_numbers_are_refused_and_counted_without_moving_the_stream() {
    let c = cfg(64);
    let mut t = Table::new(TableConfig::from_config(&c));
    let send = |t: &mut Table, seq: u64, obs: u64| {
        let h = TransitionHeader::new(3, 1, seq, obs, obs + 1, 1, 0.0, 0.9, false, 0, None, N as u32);
        let (c0, c1) = (cloud(obs as usize), cloud(obs as usize + 1));
        t.insert_message(&wire::encode_transition(&h, &[(obs, &c0), (obs + 1, &c1)]), 0)
    };
    send(&mut t, 0, 0).unwrap();
    assert_eq!(send(&mut t, u64::MAX, 2), Err(RejectReason::SequenceRange));
    assert_eq!(send(&mut t, 1 << 40, 4), Err(RejectReason::SequenceRange));
    // The stream did not move: the actor's next transition is taken as the next one.
    send(&mut t, 1, 6).unwrap();
    let a = &t.counters().actors[&3];
    assert_eq!((a.inserts, a.gaps, a.missing), (2, 0, 0));
    assert_eq!(t.counters().rejected[RejectReason::SequenceRange.index()], 2);
    assert_eq!(t.acks()[0].next_seq, 2);
    // Observation numbers at the top of the range do not overflow the window either.
    let h = TransitionHeader::new(3, 1, 2, u64::MAX - 1, u64::MAX, 1, 0.0, 0.9, false, 0, None, N as u32);
    let (c0, c1) = (cloud(1), cloud(2));
    t.insert_message(&wire::encode_transition(&h, &[(u64::MAX - 1, &c0), (u64::MAX, &c1)]), 0).unwrap();
}

/// Issue 30: an acknowledgement beyond what the actor sent (`next_seq = u64::MAX`) underflowed
/// `seq - acked` (a panic in debug builds); it is refused and counted instead.
#[test]
fn an_acknowledgement_of_more_than_was_sent_is_refused_and_counted() {
    use transport::ServerEnd;
    let c = cfg(64);
    let t = InProc::new(&c.replay);
    let mut server = t.server_end().unwrap();
    let mut a = ActorClient::new(&t, &c, 0).unwrap();
    let ack = wire::Ack { actor_id: 0, _pad: 0, incarnation: a.incarnation(), next_seq: u64::MAX };
    server.publish_acks(&wire::encode_acks(&[ack])).unwrap();
    assert_eq!(a.acked().unwrap(), 0);
    assert_eq!(a.implausible_acks(), 1);
    let (o, no) = (cloud(0), cloud(1));
    a.send(&tr(&o, &no, None)).unwrap();
    assert_eq!(a.lost(), 0);
}

/// A manifest names the snapshot's table file; a corrupt or crafted one must not lead the reader
/// out of the snapshot's directory (found while fuzzing the manifests, issue 30).
#[test]
fn a_snapshot_manifest_naming_a_file_elsewhere_is_refused() {
    use crate::store::SnapshotStore;
    let c = cfg(16);
    let dir = tempfile::tempdir().unwrap();
    let mut state = ReplayState::new(&c);
    push(&mut state.table, 0, None);
    let snap = SnapshotStore::new(&dir.path().join("replay"), 1).save(&state, &c).unwrap();
    std::fs::copy(snap.join(crate::store::TABLE_FILE), dir.path().join("elsewhere")).unwrap();
    let m = std::fs::read_to_string(snap.join("manifest.json")).unwrap();
    for name in ["../../elsewhere", "/etc/hostname", "..", ""] {
        let crafted = m.replace(crate::store::TABLE_FILE, name);
        std::fs::write(snap.join("manifest.json"), crafted).unwrap();
        let e = SnapshotStore::load_dir(&snap, &c).map(|_| ()).unwrap_err().to_string();
        assert!(e.contains("is not a file name"), "{name}: {e}");
    }
}

/// Issue 30: two runs whose directories share a name (`…/a/run`, `…/b/run`) shared every
/// iceoryx2 service, so their actors, tables and weights mixed. Each now reaches its own server.
#[test]
fn two_runs_in_directories_of_the_same_name_do_not_share_services() {
    use common::run::RunDir;
    let mut c = cfg(64);
    c.replay.service_prefix = format!("pointseek-test-{}-samename", std::process::id());
    let tmp = tempfile::tempdir().unwrap();
    let (a, b) = (
        RunDir::create(&tmp.path().join("a").join("run"), &c).unwrap(),
        RunDir::create(&tmp.path().join("b").join("run"), &c).unwrap(),
    );
    let (ta, tb) = (Ipc::new(&a.service_prefix(&c), &c.replay, N), Ipc::new(&b.service_prefix(&c), &c.replay, N));
    let (sa, sb) = (Server::spawn(&c, ta.clone(), None).unwrap(), Server::spawn(&c, tb.clone(), None).unwrap());
    let clouds: Vec<PaddedCloud> = (0..8).map(cloud).collect();
    for (t, id) in [(&ta, 3), (&tb, 9)] {
        let mut actor = ActorClient::new(t, &c, id).unwrap();
        for i in 0..5 {
            actor.send(&tr(&clouds[i], &clouds[i + 1], None)).unwrap();
        }
        actor.flush(Duration::from_secs(5)).unwrap();
    }
    let deadline = Instant::now() + Duration::from_secs(10);
    while sa.stats().inserts_total < 5 || sb.stats().inserts_total < 5 {
        assert!(Instant::now() < deadline, "the servers did not get their own run's transitions");
        std::thread::sleep(Duration::from_millis(5));
    }
    let (ma, mb) = (sa.stats(), sb.stats());
    assert_eq!(ma.actors.keys().copied().collect::<Vec<_>>(), vec![3], "run a's server heard: {:?}", ma.actors.keys());
    assert_eq!(mb.actors.keys().copied().collect::<Vec<_>>(), vec![9], "run b's server heard: {:?}", mb.actors.keys());
    assert_eq!((ma.inserts_total, mb.inserts_total), (5, 5));
    sa.stop().unwrap();
    sb.stop().unwrap();
}
