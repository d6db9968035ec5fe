//! Fuzzing of every decoder that reads bytes from another process or from a file (issue 30): the
//! wire formats (`transport::wire`, and the replay table that consumes transitions), the bridge's
//! envelope (`bridge::envelope::decode`), scenario and config TOML, and the manifests of
//! checkpoints and replay snapshots (with the snapshot's table file).
//!
//! `cargo fuzz` needs a nightly toolchain, so these are property tests on stable: proptest with a
//! fixed seed and a fixed number of cases (CI cannot flake, and a failure reproduces), over two
//! kinds of input per target: structured values (every header field drawn at random, then
//! encoded), and mutations of valid encodings (bit flips, truncations, extensions, and
//! overwrites of aligned words with edge values, which hit every length and count field).
//! Nothing may panic (a panic fails the case) or hang (each target runs on a thread with a
//! deadline). Each target prints how many inputs it tried: `fuzz: <target>: <n> inputs`.

use common::cloud::PaddedCloud;
use std::collections::BTreeMap;
use std::path::Path;
use std::sync::mpsc;
use std::time::Duration;

use common::config::Config;
use proptest::prelude::*;
use proptest::test_runner::{Config as PtConfig, RngAlgorithm, TestRng, TestRunner};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use transport::wire::{self, TransitionHeader};

/// The seed of every target (a failure names the case; the same seed replays it).
const SEED: [u8; 32] = *b"pointseek-issue-30-fuzz-seed-v1!";

/// Runs `test` on `cases` inputs drawn from `strategy` on a thread of its own, with a deadline;
/// returns how many inputs were tried (and prints it).
fn fuzz<S>(name: &'static str, cases: u32, strategy: S, test: impl Fn(S::Value) + Send + 'static) -> u32
where
    S: Strategy + Send + 'static,
    S::Value: std::fmt::Debug,
{
    let (tx, rx) = mpsc::channel();
    let worker = std::thread::Builder::new()
        .name(format!("fuzz-{name}"))
        .spawn(move || {
            let cfg = PtConfig {
                cases,
                failure_persistence: None,
                // Shrinking a failure is worth little here and could take long: the case is named.
                max_shrink_iters: 0,
                ..PtConfig::default()
            };
            let mut runner = TestRunner::new_with_rng(cfg, TestRng::from_seed(RngAlgorithm::ChaCha, &SEED));
            let tried = std::sync::atomic::AtomicU32::new(0);
            let r = runner.run(&strategy, |v| {
                tried.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                let caught = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| test(v)));
                prop_assert!(caught.is_ok(), "the decoder panicked");
                Ok(())
            });
            let _ = tx.send((r.map_err(|e| e.to_string()), tried.into_inner()));
        })
        .expect("spawn a fuzz thread");
    // Generous for 2 shared states in a debug build; the targets take well under a second each.
    let (r, tried) = rx.recv_timeout(Duration::from_secs(120)).unwrap_or_else(|_| panic!("fuzz {name}: hung"));
    worker.join().expect("fuzz thread");
    if let Err(e) = r {
        panic!("fuzz {name}: {e}");
    }
    println!("fuzz: {name}: {tried} inputs");
    tried
}

/// Interesting values for a length, count or number field.
const EDGES: [u64; 10] = [0, 1, 2, 3, 0x7f, 0xffff, 0x7fff_ffff, 0xffff_ffff, 0x7fff_ffff_ffff_ffff, u64::MAX];

/// One deterministic mutation of `valid`, chosen by `seed`: bit flips, a truncation, an
/// extension, an overwritten aligned u32 or u64 (edge values or random), or several of these.
fn mutate(valid: &[u8], seed: u64) -> Vec<u8> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut m = valid.to_vec();
    for _ in 0..rng.random_range(1..=3) {
        match rng.random_range(0..6) {
            0 if !m.is_empty() => {
                for _ in 0..rng.random_range(1..=8) {
                    let i = rng.random_range(0..m.len());
                    m[i] ^= 1 << rng.random_range(0..8);
                }
            }
            1 => {
                let keep = rng.random_range(0..=m.len());
                m.truncate(keep);
            }
            2 => {
                let extra = rng.random_range(1..64);
                m.extend((0..extra).map(|_| rng.random::<u8>()));
            }
            3 | 4 if m.len() >= 4 => {
                let wide = rng.random_bool(0.5) && m.len() >= 8;
                let w = if wide { 8 } else { 4 };
                let i = rng.random_range(0..=(m.len() - w) / 4) * 4;
                let v = if rng.random_bool(0.7) { EDGES[rng.random_range(0..EDGES.len())] } else { rng.random() };
                let v = if rng.random_bool(0.2) { v.wrapping_add(rng.random_range(0..3)).wrapping_sub(1) } else { v };
                m[i..i + w].copy_from_slice(&v.to_le_bytes()[..w]);
            }
            _ if !m.is_empty() => {
                let i = rng.random_range(0..m.len());
                m[i] = rng.random();
            }
            _ => m.push(rng.random()),
        }
    }
    m
}

fn cloud(points: usize, max_points: usize, scale: f32) -> PaddedCloud {
    let pts: Vec<[f32; 3]> = (0..points).map(|j| [j as f32 * 0.25 * scale, 1.0, -0.5 * scale]).collect();
    PaddedCloud::from_points(&pts, max_points)
}

/// A few valid messages of every wire format (the seeds of the mutations).
fn valid_wire_messages() -> Vec<Vec<u8>> {
    let (a, b) = (cloud(3, 8, 1.0), cloud(8, 8, 2.0));
    let h = TransitionHeader::new(4, 7, 0, 0, 1, 2, 1.5, 0.97, false, 0, None, 8);
    let mut v = vec![
        wire::encode_transition(&h, &[(0, &a), (1, &b)]),
        wire::encode_transition(&h, &[(1, &b)]),
        wire::encode_transition(&h, &[]),
        bytemuck::bytes_of(&wire::BatchRequest::new(9, 16, 500, 3)).to_vec(),
        wire::encode_priorities(&[
            wire::PriorityUpdate { key: wire::ItemKey { generation: 5, slot: 1, _pad: 0 }, priority: 0.5 },
            wire::PriorityUpdate { key: wire::ItemKey { generation: 6, slot: 2, _pad: 0 }, priority: 2.0 },
        ]),
        wire::encode_acks(&[wire::Ack { actor_id: 1, _pad: 0, incarnation: 3, next_seq: 10 }]),
        wire::InferenceResponse::new(1, 2, wire::InferenceStatus::Ok, 3, &[0.5; 6]).as_bytes().to_vec(),
    ];
    let blob = vec![7u8; 40];
    let mut w = vec![0u8; wire::weights_len(blob.len())];
    wire::write_weights(&mut w, 3, 100, 0.1, 0x5eed, &blob);
    v.push(w);
    let pts: Vec<f32> = (0..12).map(|i| i as f32 * 0.1).collect();
    let mut r = vec![0u8; wire::inference_request_len(4)];
    wire::write_inference_request(&mut r, 2, 5, &pts, 4);
    v.push(r);
    let batch = wire::Batch {
        keys: vec![wire::ItemKey { generation: 5, slot: 1, _pad: 0 }; 2],
        is_weights: vec![0.5; 2],
        probabilities: vec![0.1; 2],
        actions: vec![3; 2],
        returns: vec![1.5; 2],
        discounts: vec![0.97; 2],
        dones: vec![true, false],
        policy_versions: vec![9; 2],
        actor_ids: vec![2; 2],
        obs: vec![1.0; 2 * 4 * 3],
        obs_num_points: vec![1, 4],
        next_obs: vec![2.0; 2 * 4 * 3],
        next_num_points: vec![2, 3],
        max_points: 4,
        beta: 0.4,
        table_size: 10,
    };
    let mut out = vec![0u8; wire::batch_response_len(2, 4)];
    wire::write_batch_response(&mut out, 11, wire::BatchStatus::Ok, &batch);
    v.push(out);
    v
}

/// Every wire decoder on `msg` (each must return, not panic).
fn decode_all(msg: &[u8]) {
    let _ = wire::decode_transition_header(msg);
    if let Ok((h, obs)) = wire::decode_transition(msg) {
        // What a decoded message promises: the views hold their points.
        for o in &obs {
            assert!(o.num_points <= h.max_points);
            let mut c = Vec::new();
            o.copy_into(&mut c);
            assert_eq!(c.len(), o.num_points as usize * 3);
        }
    }
    let _ = wire::BatchRequest::decode(msg);
    let mut batch = wire::Batch::default();
    if wire::decode_batch_response_into(msg, &mut batch).is_ok() {
        assert_eq!(batch.obs.len(), batch.keys.len() * batch.max_points * 3);
    }
    let _ = wire::decode_priorities(msg);
    let _ = wire::decode_weights_header(msg);
    let _ = wire::decode_weights(msg);
    let _ = wire::decode_acks(msg);
    let _ = wire::decode_inference_request(msg);
    let _ = wire::InferenceResponse::decode(msg);
}

fn replay_cfg() -> Config {
    let mut c = Config::default();
    c.cloud.max_points = 8;
    c.network.stage_points[0] = 8;
    c.replay.capacity = 64;
    c.replay.max_batch_size = 64;
    c
}

#[test]
fn fuzz_wire_decoders_and_the_table_that_consumes_them() {
    let valid = valid_wire_messages();
    let mut total = 0;
    // Mutations of valid messages, through every decoder.
    let seeds = valid.clone();
    total += fuzz("wire mutated", 10_000, (0..seeds.len(), any::<u64>()), move |(i, seed)| {
        decode_all(&mutate(&seeds[i], seed))
    });
    // Random bytes, mostly behind a valid magic and version (so the decoders get past them).
    total += fuzz(
        "wire random",
        3_000,
        (0..valid.len(), proptest::collection::vec(any::<u8>(), 0..256)),
        move |(i, tail)| {
            let mut m = valid[i][..8].to_vec();
            m.extend(tail);
            decode_all(&m)
        },
    );
    // Structured transitions: every header field at random, then through the table (the
    // server's consumer: numbering, observation windows, checks, priorities).
    let header = (
        (
            any::<u32>(),
            any::<u64>(),
            prop_oneof![3 => 0u64..8, 1 => any::<u64>(), 1 => Just(u64::MAX)],
            any::<u64>(),
            any::<u64>(),
        ),
        (any::<u32>(), any::<f32>(), any::<f32>(), any::<bool>(), any::<u64>(), any::<Option<f32>>()),
        (0u32..12, 0usize..=8, any::<u64>()),
    );
    total += fuzz("transition fields into the table", 3_000, proptest::collection::vec(header, 1..6), |msgs| {
        let mut t = replay::table::Table::new(replay::table::TableConfig::from_config(&replay_cfg()));
        for ((actor, inc, seq, o, no), (action, ret, disc, done, ver, prio), (max_points, k, oseq)) in msgs {
            let h = TransitionHeader::new(
                actor % 3,
                inc % 2,
                seq,
                o,
                no,
                action,
                ret,
                disc,
                done,
                ver % 2,
                prio,
                max_points,
            );
            let c = cloud(k, 8, 1.0);
            let m = wire::encode_transition(&h, &[(oseq % 4, &c), (o, &c)]);
            let _ = t.insert_message(&m, oseq);
            let _ = t.insert_message(&mutate(&m, seq ^ inc), inc);
        }
        assert!(t.len() <= 64);
    });
    println!("fuzz: wire total: {total} inputs");
}

#[test]
fn fuzz_bridge_envelope() {
    use bridge::envelope::{self, Kind};
    let inner = valid_wire_messages();
    let valid: Vec<Vec<u8>> = inner
        .iter()
        .enumerate()
        .flat_map(|(i, m)| {
            [Kind::Transition, Kind::Weights].map(|k| envelope::encode(k, 7 + i as u64, 3 * i as u64, m))
        })
        .collect();
    let check = |m: &[u8]| {
        if let Ok(e) = envelope::decode(m) {
            // A decoded envelope's payload is safe to hand on: the wire decoders take it.
            decode_all(e.payload);
            let _ = envelope::decode_host_ack(e.payload);
        }
    };
    let seeds = valid.clone();
    let n = fuzz("envelope mutated", 6_000, (0..seeds.len(), any::<u64>()), move |(i, seed)| {
        check(&mutate(&seeds[i], seed))
    });
    let m = fuzz("envelope random", 2_000, proptest::collection::vec(any::<u8>(), 0..128), move |tail| {
        let mut b = valid[0][..8].to_vec();
        b.extend(tail);
        check(&b);
        let _ = envelope::decode_host_ack(&b);
    });
    // Resealed: a mutated payload in a valid envelope (its checksum right), so that what gets past
    // the envelope's checks is fuzzed too.
    let kinds = [Kind::Transition, Kind::Weights, Kind::Acks, Kind::Status];
    let r = fuzz(
        "envelope resealed",
        4_000,
        (0..inner.len(), 0..kinds.len(), any::<u64>(), any::<u64>()),
        move |(i, k, ids, seed)| {
            let m = envelope::encode(kinds[k], ids, ids.rotate_left(17), &mutate(&inner[i], seed));
            let e = envelope::decode(&m).expect("a sealed envelope decodes");
            decode_all(e.payload);
            let _ = envelope::decode_host_ack(e.payload);
        },
    );
    println!("fuzz: envelope total: {} inputs", n + m + r);
}

/// Mutations of a text: byte-level (then lossily back to UTF-8) or a number replaced by an edge.
fn mutate_text(valid: &str, seed: u64) -> String {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    if rng.random_bool(0.5) {
        return String::from_utf8_lossy(&mutate(valid.as_bytes(), seed)).into_owned();
    }
    // Replace one number of the text by an edge value (huge, negative, non-finite, fractional).
    const NUMBERS: [&str; 12] = [
        "0",
        "-1",
        "4294967295",
        "4294967296",
        "18446744073709551615",
        "1e39",
        "-1e39",
        "nan",
        "inf",
        "0.5",
        "1e-45",
        "99999999999999999999999",
    ];
    let starts: Vec<usize> = valid
        .char_indices()
        .filter(|&(i, c)| c.is_ascii_digit() && (i == 0 || !valid.as_bytes()[i - 1].is_ascii_alphanumeric()))
        .map(|(i, _)| i)
        .collect();
    if starts.is_empty() {
        return valid.to_string();
    }
    let s = starts[rng.random_range(0..starts.len())];
    let e = valid[s..]
        .find(|c: char| !(c.is_ascii_digit() || c == '.' || c == 'e' || c == '-'))
        .map_or(valid.len(), |k| s + k);
    format!("{}{}{}", &valid[..s], NUMBERS[rng.random_range(0..NUMBERS.len())], &valid[e..])
}

#[test]
fn fuzz_scenario_and_config_toml() {
    let scenarios: Vec<String> = ["three-rooms", "one-room"]
        .iter()
        .map(|n| {
            std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("../sim/scenarios/{n}.toml")))
                .unwrap()
        })
        .collect();
    let n = fuzz("scenario toml", 3_000, (0..scenarios.len(), any::<u64>()), move |(i, seed)| {
        let _ = sim::scenario::Scenario::parse(&mutate_text(&scenarios[i], seed), "fuzz.toml");
    });
    let configs = [Config::default().to_toml(), Config::preset(common::config::Preset::Paper).to_toml()];
    let m = fuzz("config toml", 1_000, (0..configs.len(), any::<u64>()), move |(i, seed)| {
        let _ = Config::from_toml_str(&mutate_text(&configs[i], seed), Path::new("fuzz.toml"));
    });
    println!("fuzz: toml total: {} inputs", n + m);
}

#[test]
fn fuzz_snapshot_manifest_and_table_file() {
    use replay::store::SnapshotStore;
    let c = replay_cfg();
    let mut state = replay::state::ReplayState::new(&c);
    let (a, b) = (cloud(3, 8, 1.0), cloud(5, 8, 1.0));
    for i in 0..6u64 {
        let h = TransitionHeader::new(1, 1, i, i, i + 1, 1, 0.5, 0.9, false, 0, None, 8);
        state.table.insert_message(&wire::encode_transition(&h, &[(i, &a), (i + 1, &b)]), 0).unwrap();
    }
    let dir = tempfile::tempdir().unwrap();
    let snap = SnapshotStore::new(&dir.path().join("replay"), 1).save(&state, &c).unwrap();
    let manifest = std::fs::read_to_string(snap.join("manifest.json")).unwrap();
    let table = std::fs::read(snap.join(replay::store::TABLE_FILE)).unwrap();
    // The table file's bytes, mutated, through the decoder (the manifest's checksum bypassed).
    let (t, cc) = (table.clone(), c.clone());
    let n = fuzz("snapshot table file", 1_500, any::<u64>(), move |seed| {
        // Mostly within the safetensors header (the first few hundred bytes), where the lengths are.
        let mut m = t.clone();
        let head = m.len().min(2048);
        let mutated = mutate(&m[..head], seed);
        m.splice(..head, mutated);
        let _ = replay::snapshot::decode(&m, Path::new("fuzz.safetensors"), &cc);
    });
    // The manifest, mutated, through the whole load (one directory, rewritten per case).
    let work = tempfile::tempdir().unwrap();
    let case = work.path().join("snap-00000001");
    std::fs::create_dir_all(&case).unwrap();
    std::fs::write(case.join(replay::store::TABLE_FILE), &table).unwrap();
    let m = fuzz("snapshot manifest", 600, any::<u64>(), move |seed| {
        std::fs::write(case.join("manifest.json"), mutate_text(&manifest, seed)).unwrap();
        let _ = SnapshotStore::load_dir(&case, &c);
    });
    println!("fuzz: snapshot total: {} inputs", n + m);
}

#[test]
fn fuzz_checkpoint_manifest() {
    use nets::checkpoint::{Checkpoint, CheckpointStore};
    use tch::{Device, Kind, Tensor};
    let dir = tempfile::tempdir().unwrap();
    let store = CheckpointStore::new(dir.path(), 1);
    let fp = BTreeMap::from([("network".to_string(), "fuzz".to_string())]);
    let ckpt = Checkpoint {
        updates: 12,
        groups: vec![("online".into(), vec![("w".into(), Tensor::arange(6, (Kind::Float, Device::Cpu)).view([2, 3]))])],
        fingerprint: fp.clone(),
        state: serde_json::json!({ "episodes": 3 }),
        replay_snapshot: None,
        attachments: vec![(nets::checkpoint::CONFIG_FILE.to_string(), b"# config\n".to_vec())],
    };
    let saved = store.save(&ckpt).unwrap();
    let manifest = std::fs::read_to_string(saved.join("manifest.json")).unwrap();
    let n = fuzz("checkpoint manifest", 600, any::<u64>(), move |seed| {
        std::fs::write(saved.join("manifest.json"), mutate_text(&manifest, seed)).unwrap();
        let _ = CheckpointStore::load_dir(&saved, &fp);
        let _ = CheckpointStore::read_attachment(&saved, nets::checkpoint::CONFIG_FILE);
    });
    println!("fuzz: checkpoint total: {n} inputs");
}
