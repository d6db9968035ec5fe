//! Integration tests: nets (point-cloud ops, the network family, save/load, weights blob, calibration).

use common::config::{Config, NetworkConfig, NetworkName, Preset, Tail};
use nets::{Input, Network, ops};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tch::{Device, Kind, Tensor, nn};

const CPU: (Kind, Device) = (Kind::Float, Device::Cpu);

/// A tiny network config: 32 points → 12 → 4, 8 features, K = 4.
fn tiny(name: &str) -> NetworkConfig {
    let mut c = Config::preset(Preset::Cpu).network;
    c.name = name.parse().unwrap();
    c.features = 8;
    c.stage_points = vec![32, 12, 4];
    c.knn = 4;
    c.transformers_per_stage = 2;
    c.tail_hidden = 8;
    c.tail_hidden_segm = 8;
    c.supervised_hidden = [16, 8];
    c.classes = 5;
    c.part_types = 2;
    c.dropout = 0.0;
    c
}

fn to_vec_f(t: &Tensor) -> Vec<f32> {
    Vec::<f32>::try_from(t.to_kind(Kind::Float).reshape([-1])).unwrap()
}

fn to_vec_i(t: &Tensor) -> Vec<i64> {
    Vec::<i64>::try_from(t.to_kind(Kind::Int64).reshape([-1])).unwrap()
}

fn max_abs_diff(a: &Tensor, b: &Tensor) -> f64 {
    (a - b).abs().max().double_value(&[])
}

/// Random clouds with `counts[b]` real points, zero padding after them.
fn clouds(counts: &[i64], n: i64, seed: i64) -> Input {
    tch::manual_seed(seed);
    let pts = Tensor::randn([counts.len() as i64, n, 3], CPU);
    let mask = ops::mask_from_num_points(counts, n, Device::Cpu);
    Input::from_num_points(pts * mask.unsqueeze(-1), counts).unwrap()
}

#[test]
fn every_variant_has_the_right_output_shapes() {
    let _rng = crate::util::torch_seeded(1);
    let counts = [32, 10, 3];
    for name in NetworkName::all() {
        let cfg = tiny(&name.to_string());
        let vs = nn::VarStore::new(Device::Cpu);
        let net = Network::new(&(vs.root() / "net"), &cfg, 1).unwrap();
        let input = clouds(&counts, 32, 5);
        for train in [true, false] {
            match name.tail {
                Tail::Rl => {
                    let o = net.forward_rl(&input, train).unwrap();
                    assert_eq!(o.log_probs.size(), vec![3, 6, 51], "{name}");
                    assert_eq!(o.q.size(), vec![3, 6], "{name}");
                    assert!(bool::try_from(o.q.isfinite().all()).unwrap(), "{name}: non-finite Q");
                }
                Tail::Classif => {
                    let o = net.forward_supervised(&input, train).unwrap();
                    assert_eq!(o.size(), vec![3, 5], "{name}");
                    assert!(bool::try_from(o.isfinite().all()).unwrap(), "{name}");
                }
                Tail::Segm => {
                    let o = net.forward_supervised(&input, train).unwrap();
                    assert_eq!(o.size(), vec![3, 32, 2], "{name}");
                    assert!(bool::try_from(o.isfinite().all()).unwrap(), "{name}");
                }
            }
        }
        // Hierarchical names.
        let vars = vs.variables();
        assert!(vars.keys().any(|k| k.starts_with("net.embed.lin0.lin.weight")), "{name}: {:?}", vars.keys());
        assert!(vars.keys().any(|k| k.starts_with("net.encoder.stage1.")), "{name}");
        assert!(vars.keys().any(|k| k.starts_with("net.decoder.stage")), "{name}");
        assert!(vars.keys().any(|k| k.starts_with("net.tail.")), "{name}");
    }
}

#[test]
fn wrong_input_shapes_are_typed_errors() {
    let _rng = crate::util::torch_seeded(2);
    let cfg = tiny("encdec-css-rl");
    let vs = nn::VarStore::new(Device::Cpu);
    let net = Network::new(&vs.root(), &cfg, 1).unwrap();
    let bad = Input::from_num_points(Tensor::zeros([2, 31, 3], CPU), &[31, 31]).unwrap();
    assert!(matches!(net.forward_rl(&bad, false), Err(nets::NetError::Shape(_))));
    let bad = Input { points: Tensor::zeros([2, 32, 2], CPU), mask: Tensor::ones([2, 32], CPU) };
    assert!(matches!(net.forward_rl(&bad, false), Err(nets::NetError::Shape(_))));
    assert!(Input::from_num_points(Tensor::zeros([2, 32, 3], CPU), &[40, 1]).is_err());
    assert!(matches!(net.forward_supervised(&clouds(&[32], 32, 1), false), Err(nets::NetError::WrongTail { .. })));
}

/// Brute-force CSS: sums of cosine similarities over real points, the m smallest real ones.
fn css_reference(f: &[f32], mask: &[f32], v: usize, u: usize, m: usize) -> Vec<usize> {
    let row = |i: usize| &f[i * u..(i + 1) * u];
    let norm = |i: usize| row(i).iter().map(|x| (*x as f64).powi(2)).sum::<f64>().sqrt();
    let mut scores: Vec<(f64, usize)> = (0..v)
        .filter(|&i| mask[i] > 0.5)
        .map(|i| {
            let c: f64 = (0..v)
                .filter(|&j| mask[j] > 0.5)
                .map(|j| {
                    row(i).iter().zip(row(j)).map(|(a, b)| *a as f64 * *b as f64).sum::<f64>() / (norm(i) * norm(j))
                })
                .sum();
            (c, i)
        })
        .collect();
    scores.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut s: Vec<usize> = scores.into_iter().take(m).map(|x| x.1).collect();
    s.sort();
    s
}

#[test]
fn css_picks_exactly_the_brute_force_points() {
    let _rng = crate::util::torch_seeded(3);
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    for trial in 0..20 {
        let (b, v, u) = (3, 40 + trial % 7, 6);
        let m = 10 + trial % 5;
        let counts: Vec<i64> = (0..b).map(|_| rng.random_range(m..=v)).collect();
        tch::manual_seed(trial);
        let f = Tensor::randn([b, v, u], CPU);
        let mask = ops::mask_from_num_points(&counts, v, Device::Cpu);
        // Padding holds garbage features: the mask alone must keep them out.
        let sel = ops::css(&f, &mask, m).unwrap();
        let pair = ops::css_pairwise(&f, &mask, m).unwrap();
        let (fast, slow) = (ops::css_scores(&f, &mask), ops::css_scores_pairwise(&f, &mask));
        let finite = fast.isfinite();
        assert!(max_abs_diff(&fast.masked_select(&finite), &slow.masked_select(&finite)) < 1e-4);
        assert_eq!(to_vec_i(&pair.idx.sort(-1, false).0), to_vec_i(&sel.idx.sort(-1, false).0));
        let fh = to_vec_f(&f);
        let mh = to_vec_f(&mask);
        let idx = to_vec_i(&sel.idx);
        for bi in 0..b as usize {
            let (v, u, m) = (v as usize, u as usize, m as usize);
            let want = css_reference(&fh[bi * v * u..(bi + 1) * v * u], &mh[bi * v..(bi + 1) * v], v, u, m);
            let mut got: Vec<usize> = idx[bi * m..(bi + 1) * m].iter().map(|&i| i as usize).collect();
            got.sort();
            assert_eq!(got, want, "trial {trial} cloud {bi}");
        }
    }
}

fn min_pairwise(p: &[f32], idx: &[usize]) -> f64 {
    let mut best = f64::INFINITY;
    for (a, &i) in idx.iter().enumerate() {
        for &j in &idx[a + 1..] {
            let d: f64 = (0..3).map(|k| (p[i * 3 + k] as f64 - p[j * 3 + k] as f64).powi(2)).sum::<f64>().sqrt();
            best = best.min(d);
        }
    }
    best
}

/// Brute-force FPS from `start` over the real points.
fn fps_reference(p: &[f32], real: &[usize], start: usize, m: usize) -> Vec<usize> {
    let d =
        |i: usize, j: usize| (0..3).map(|k| (p[i * 3 + k] as f64 - p[j * 3 + k] as f64).powi(2)).sum::<f64>().sqrt();
    let mut sel = vec![start];
    while sel.len() < m {
        let next = *real
            .iter()
            .filter(|i| !sel.contains(i))
            .max_by(|&&a, &&b| {
                let da = sel.iter().map(|&s| d(a, s)).fold(f64::INFINITY, f64::min);
                let db = sel.iter().map(|&s| d(b, s)).fold(f64::INFINITY, f64::min);
                da.total_cmp(&db)
            })
            .unwrap();
        sel.push(next);
    }
    sel
}

#[test]
fn fps_matches_brute_force_min_pairwise_distance() {
    let _rng = crate::util::torch_seeded(4);
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    for trial in 0..10 {
        let (b, v, m) = (4i64, 60i64, 15i64);
        let counts: Vec<i64> = (0..b).map(|_| rng.random_range(m..=v)).collect();
        tch::manual_seed(100 + trial);
        let p = Tensor::randn([b, v, 3], CPU);
        let mask = ops::mask_from_num_points(&counts, v, Device::Cpu);
        let start = ops::random_real_start(&mask, &mut rng);
        let sel = ops::fps_from(&p, &mask, m, &start).unwrap();
        let ph = to_vec_f(&p);
        let idx = to_vec_i(&sel.idx);
        let st = to_vec_i(&start);
        assert_eq!(to_vec_f(&sel.mask).iter().sum::<f32>(), (b * m) as f32);
        for bi in 0..b as usize {
            let (v, m) = (v as usize, m as usize);
            let pc = &ph[bi * v * 3..(bi + 1) * v * 3];
            let got: Vec<usize> = idx[bi * m..(bi + 1) * m].iter().map(|&i| i as usize).collect();
            assert_eq!(got[0], st[bi] as usize);
            assert!(got.iter().all(|&i| (i as i64) < counts[bi]), "padding selected: {got:?}");
            let real: Vec<usize> = (0..counts[bi] as usize).collect();
            let want = fps_reference(pc, &real, st[bi] as usize, m);
            let (g, w) = (min_pairwise(pc, &got), min_pairwise(pc, &want));
            assert!((g - w).abs() < 1e-4 * w.max(1.0), "trial {trial}: min pairwise {g} vs reference {w}");
        }
    }
}

#[test]
fn fps_is_seeded_and_breaks_ties_by_lowest_index() {
    let _rng = crate::util::torch_seeded(5);
    // Every point at the same place: every distance ties, so picks follow the start then index order.
    let p = Tensor::ones([1, 8, 3], CPU);
    let mask = Tensor::ones([1, 8], CPU);
    let sel = ops::fps_from(&p, &mask, 4, &Tensor::from_slice(&[5i64])).unwrap();
    assert_eq!(to_vec_i(&sel.idx), vec![5, 0, 1, 2]);
    // Same seed, same picks; the start is random across seeds.
    tch::manual_seed(3);
    let p = Tensor::randn([2, 50, 3], CPU);
    let mask = Tensor::ones([2, 50], CPU);
    let run = |seed| to_vec_i(&ops::fps(&p, &mask, 10, &mut ChaCha8Rng::seed_from_u64(seed)).unwrap().idx);
    assert_eq!(run(9), run(9));
    let starts: std::collections::HashSet<i64> = (0..10).map(|s| run(s)[0]).collect();
    assert!(starts.len() > 1, "the start point never changes with the seed");
}

#[test]
fn padding_is_never_selected_even_with_too_few_real_points() {
    let _rng = crate::util::torch_seeded(6);
    let (v, m) = (30i64, 12i64);
    let counts = [30i64, 12, 5, 1, 0];
    tch::manual_seed(8);
    let p = Tensor::randn([5, v, 3], CPU);
    let f = Tensor::randn([5, v, 7], CPU);
    let mask = ops::mask_from_num_points(&counts, v, Device::Cpu);
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    for sel in [ops::fps(&p, &mask, m, &mut rng).unwrap(), ops::css(&f, &mask, m).unwrap()] {
        let idx = to_vec_i(&sel.idx);
        let sm = to_vec_f(&sel.mask);
        for (bi, &c) in counts.iter().enumerate() {
            let row = &idx[bi * m as usize..(bi + 1) * m as usize];
            let valid = &sm[bi * m as usize..(bi + 1) * m as usize];
            assert_eq!(valid.iter().sum::<f32>() as i64, c.min(m), "cloud {bi}");
            if c > 0 {
                assert!(row.iter().all(|&i| i < c), "cloud {bi} picked padding: {row:?}");
                // The valid slots hold distinct points.
                let vs: std::collections::HashSet<i64> =
                    row.iter().zip(valid).filter(|(_, m)| **m > 0.5).map(|(i, _)| *i).collect();
                assert_eq!(vs.len() as i64, c.min(m));
            }
        }
    }
    // KNN never returns padding either: fillers are the query itself.
    let q = ops::gather_rows(&p, &Tensor::zeros([5, 1], (Kind::Int64, Device::Cpu)));
    let nb = ops::knn(&q, &p, &mask, &Tensor::zeros([5, 1], (Kind::Int64, Device::Cpu)), 8);
    let nbh = to_vec_i(&nb);
    for (bi, &c) in counts.iter().enumerate() {
        assert!(
            nbh[bi * 8..(bi + 1) * 8].iter().all(|&i| i < c.max(1)),
            "cloud {bi}: {:?}",
            &nbh[bi * 8..(bi + 1) * 8]
        );
    }
}

#[test]
fn padding_does_not_change_the_outputs() {
    let _rng = crate::util::torch_seeded(7);
    // The same real points with different garbage in the padded rows give the same outputs.
    let cfg = tiny("encdec-css-rl");
    let vs = nn::VarStore::new(Device::Cpu);
    let net = Network::new(&vs.root(), &cfg, 1).unwrap();
    let a = clouds(&[20, 9], 32, 2);
    let pad: Tensor = a.mask.ones_like() - &a.mask;
    let garbage = Tensor::randn([2, 32, 3], CPU) * pad.unsqueeze(-1) * 10.0;
    let b = Input { points: &a.points + garbage, mask: a.mask.shallow_clone() };
    let qa = tch::no_grad(|| net.forward_rl(&a, false)).unwrap().q;
    let qb = tch::no_grad(|| net.forward_rl(&b, false)).unwrap().q;
    assert!(max_abs_diff(&qa, &qb) < 1e-4, "{qa} vs {qb}");
}

#[test]
fn distribution_sums_to_one_and_dueling_mean_advantage_is_zero() {
    let _rng = crate::util::torch_seeded(8);
    for name in ["encdec-css-rl", "segm-rl", "classif-fps-rl"] {
        let cfg = tiny(name);
        let vs = nn::VarStore::new(Device::Cpu);
        let net = Network::new(&vs.root(), &cfg, 1).unwrap();
        let o = net.forward_rl(&clouds(&[32, 17], 32, 3), true).unwrap();
        let sums = o.probs().sum_dim_intlist(-1, false, Kind::Float);
        assert!(max_abs_diff(&sums, &Tensor::ones([2, 6], CPU)) < 1e-5, "{name}: {sums}");
        let mean_adv = o.advantage.mean_dim(1, false, Kind::Float);
        assert!(mean_adv.abs().max().double_value(&[]) < 1e-5, "{name}: mean advantage {mean_adv}");
        // The log-probs are the softmax of V + (A − mean A), and Q is the mean of the support.
        let lp = (&o.value + &o.advantage).log_softmax(-1, Kind::Float);
        assert!(max_abs_diff(&lp, &o.log_probs) < 1e-5, "{name}");
        let support = Tensor::linspace(cfg.v_min as f64, cfg.v_max as f64, cfg.atoms as i64, CPU);
        let q = (o.probs() * support).sum_dim_intlist(-1, false, Kind::Float);
        assert!(max_abs_diff(&q, &o.q) < 1e-3, "{name}");
    }
}

#[test]
fn save_load_gives_identical_outputs() {
    let _rng = crate::util::torch_seeded(9);
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("net.safetensors");
    for name in ["encdec-fps-rl", "encdec-css-segm"] {
        let cfg = tiny(name);
        let input = clouds(&[32, 25], 32, 4);
        let vs = nn::VarStore::new(Device::Cpu);
        let net = Network::new(&(vs.root() / "online"), &cfg, 7).unwrap();
        // Train-mode passes move the batch-norm and spectral-norm buffers away from their init.
        for _ in 0..3 {
            let _ = net.forward_t(&input, true).unwrap();
        }
        nets::save_safetensors(&vs, &file).unwrap();
        tch::manual_seed(999);
        let mut vs2 = nn::VarStore::new(Device::Cpu);
        let net2 = Network::new(&(vs2.root() / "online"), &cfg, 7).unwrap();
        nets::load_safetensors(&mut vs2, &file).unwrap();
        net.reseed(1);
        net2.reseed(1);
        let out = |n: &Network| match tch::no_grad(|| n.forward_t(&input, false)).unwrap() {
            nets::Output::Rl(o) => o.log_probs,
            nets::Output::Segm(t) | nets::Output::Classif(t) => t,
        };
        let (a, b) = (out(&net), out(&net2));
        assert_eq!(max_abs_diff(&a, &b), 0.0, "{name}");
    }
    let bad = dir.path().join("net.bin");
    let vs = nn::VarStore::new(Device::Cpu);
    assert!(nets::save_safetensors(&vs, &bad).is_err());
}

#[test]
fn weights_blob_round_trip_and_checks() {
    let _rng = crate::util::torch_seeded(10);
    let cfg = tiny("encdec-css-rl");
    let input = clouds(&[32, 30], 32, 6);
    tch::manual_seed(1);
    let vs_a = nn::VarStore::new(Device::Cpu);
    let a = Network::new(&vs_a.root(), &cfg, 1).unwrap();
    let _ = a.forward_t(&input, true).unwrap();
    tch::manual_seed(2);
    let vs_b = nn::VarStore::new(Device::Cpu);
    let b = Network::new(&vs_b.root(), &cfg, 1).unwrap();
    let qa = tch::no_grad(|| a.forward_rl(&input, false)).unwrap().q;
    let qb = tch::no_grad(|| b.forward_rl(&input, false)).unwrap().q;
    assert!(max_abs_diff(&qa, &qb) > 1e-6, "different inits should differ");
    let blob = nets::export_blob(&vs_a).unwrap();
    let (version, checksum, count, total) = nets::weights::blob_header(&blob).unwrap();
    assert_eq!(version, nets::weights::BLOB_VERSION);
    assert_eq!(checksum, nets::weights::shape_checksum(&vs_a));
    assert_eq!(count as usize, vs_a.variables().len());
    assert_eq!(total, nets::param_count(&vs_a).elements);
    assert_eq!(blob.len() as u64, 24 + 4 * total);
    nets::import_blob(&vs_b, &blob).unwrap();
    let qb = tch::no_grad(|| b.forward_rl(&input, false)).unwrap().q;
    assert_eq!(max_abs_diff(&qa, &qb), 0.0);
    assert_eq!(nets::export_blob(&vs_b).unwrap(), blob);
    // A blob from another shape, a truncated blob or another version is refused.
    let mut other_cfg = cfg.clone();
    other_cfg.tail_hidden = 9;
    let vs_c = nn::VarStore::new(Device::Cpu);
    let _c = Network::new(&vs_c.root(), &other_cfg, 1).unwrap();
    assert!(matches!(nets::import_blob(&vs_c, &blob), Err(nets::NetError::Blob(_))));
    assert!(nets::import_blob(&vs_b, &blob[..blob.len() - 4]).is_err());
    let mut v2 = blob.clone();
    v2[4] = 2;
    assert!(nets::import_blob(&vs_b, &v2).is_err());
}

#[test]
fn tiny_network_overfits_a_tiny_batch() {
    let _rng = crate::util::torch_seeded(11);
    tch::manual_seed(0);
    let cfg = tiny("encdec-css-segm");
    let vs = nn::VarStore::new(Device::Cpu);
    let net = Network::new(&vs.root(), &cfg, 1).unwrap();
    let input = clouds(&[32, 32, 28, 32], 32, 10);
    // Label: above or below the plane x + y = 0.
    let p = &input.points;
    let labels = (p.select(-1, 0) + p.select(-1, 1)).gt(0.0).to_kind(Kind::Int64);
    let w = input.mask.reshape([-1]);
    let mut opt = nn::OptimizerConfig::build(nn::Adam::default(), &vs, 1e-2).unwrap();
    let loss_of = |train| {
        let logits = net.forward_supervised(&input, train).unwrap();
        let ce = logits.reshape([-1, 2]).cross_entropy_loss::<Tensor>(
            &labels.reshape([-1]),
            None,
            tch::Reduction::None,
            -100,
            0.0,
        );
        (ce * &w).sum(Kind::Float) / w.sum(Kind::Float)
    };
    let first = loss_of(true).double_value(&[]);
    let mut last = first;
    for step in 0..400 {
        let loss = loss_of(true);
        opt.backward_step(&loss);
        last = loss.double_value(&[]);
        if last < first / 10.0 && step > 10 {
            break;
        }
    }
    assert!(last < first / 10.0, "loss went from {first} to {last}");
}

#[test]
fn gradients_reach_every_trainable_variable_of_the_rl_net() {
    let _rng = crate::util::torch_seeded(12);
    let cfg = tiny("encdec-css-rl");
    let vs = nn::VarStore::new(Device::Cpu);
    let net = Network::new(&vs.root(), &cfg, 1).unwrap();
    let o = net.forward_rl(&clouds(&[32, 20], 32, 12), true).unwrap();
    (o.q.sum(Kind::Float) + o.log_probs.mean(Kind::Float)).backward();
    for (name, t) in vs.variables() {
        if t.requires_grad() {
            let g = t.grad();
            assert!(g.defined(), "no gradient for {name}");
            // (A bias right before a batch norm gets a gradient of ~0 by construction; weights must not.)
            if name.ends_with("weight") {
                assert!(g.abs().sum(Kind::Float).double_value(&[]) > 0.0, "zero gradient for {name}");
            }
        }
    }
}

#[test]
fn paper_preset_reproduces_table_1_parameter_counts() {
    let _rng = crate::util::torch_seeded(13);
    let cfg = Config::preset(Preset::Paper).network;
    for (name, want) in [("encdec-css-rl", 161.4e6), ("segm-rl", 144.2e6)] {
        let (report, _) = nets::bench::params(&cfg, name.parse().unwrap()).unwrap();
        let rel = (report.params as f64 - want).abs() / want;
        assert!(rel < 0.02, "{name}: {} parameters, Table 1 says {want}", report.params);
    }
}

#[test]
fn presets_build_and_cpu_preset_runs() {
    let _rng = crate::util::torch_seeded(14);
    let cfg = Config::preset(Preset::Cpu);
    let vs = nn::VarStore::new(Device::Cpu);
    let net = Network::new(&vs.root(), &cfg.network, 1).unwrap();
    let n = cfg.cloud.max_points as i64;
    assert_eq!(net.points(), n);
    let o = tch::no_grad(|| net.forward_rl(&clouds(&[n, 40], n, 1), false)).unwrap();
    assert_eq!(o.log_probs.size(), vec![2, common::action::Action::COUNT as i64, cfg.network.atoms as i64]);
}

#[test]
fn pooled_tail_ignores_point_order_and_flattened_encdec_tail_does_not() {
    let _rng = crate::util::torch_seeded(15);
    use common::config::TailInput;
    let (b, n, real) = (2i64, 32i64, [32i64, 20]);
    let input = clouds(&real, n, 11);
    // The same clouds with their real points in reversed order (padding stays at the end).
    let mut pts = to_vec_f(&input.points);
    for (i, &k) in real.iter().enumerate() {
        let base = i * n as usize * 3;
        let rows: Vec<[f32; 3]> =
            (0..k as usize).map(|j| [pts[base + 3 * j], pts[base + 3 * j + 1], pts[base + 3 * j + 2]]).collect();
        for (j, r) in rows.iter().rev().enumerate() {
            pts[base + 3 * j..base + 3 * j + 3].copy_from_slice(r);
        }
    }
    let reversed = Input::from_num_points(Tensor::from_slice(&pts).view([b, n, 3]), &real).unwrap();
    for name in ["encdec-css-rl", "classif-css-rl"] {
        for (tail, positions) in
            [(TailInput::Pool, true), (TailInput::Pool, false), (TailInput::Flatten, true), (TailInput::Flatten, false)]
        {
            let mut cfg = tiny(name);
            cfg.tail_input = tail;
            cfg.tail_positions = positions;
            let vs = nn::VarStore::new(Device::Cpu);
            let net = Network::new(&(vs.root() / "net"), &cfg, 3).unwrap();
            let q = |x: &Input| tch::no_grad(|| net.forward_rl(x, false).unwrap().q);
            let d = max_abs_diff(&q(&input), &q(&reversed));
            // The pooled tail sees a set. EncDec's output has a row per input point, in input
            // order, so its flattened tail sees the order. (Classif's flattened tail reads the
            // representatives in the order the sampling returns them, which may follow the input.)
            match tail {
                TailInput::Pool => {
                    assert!(d < 1e-4, "{name} {tail:?} positions={positions}: Q changed by {d} with the point order")
                }
                TailInput::Flatten if name.starts_with("encdec") => {
                    assert!(d > 1e-4, "{name} {tail:?} positions={positions}: Q did not depend on the order ({d})")
                }
                TailInput::Flatten => {}
            }
        }
    }
}

/// `‖a − b‖ / ‖b‖` over all entries, in f64.
fn rel_err(a: &Tensor, b: &Tensor) -> f64 {
    let (a, b) = (a.to_kind(Kind::Double), b.to_kind(Kind::Double));
    (&a - &b).norm().double_value(&[]) / b.norm().double_value(&[]).max(1e-300)
}

/// The networks compute in f64 once their variables are (`VarStore::double`): the reference a
/// faster update is checked against (issue 44). The same weights on the same clouds, f32 and f64:
/// the same representative points (CSS, FPS and K-NN choose alike on these clouds), outputs within
/// f32 rounding in eval and training mode (batch statistics, spectral norm's power step), and the
/// gradients of a loss through every variable within f32 rounding too.
#[test]
fn an_f64_copy_computes_the_same_function_to_f32_rounding() {
    let _rng = crate::util::torch_seeded(21);
    for name in ["classif-css-rl", "encdec-css-rl", "encdec-fps-rl"] {
        let cfg = tiny(name);
        let input = clouds(&[32, 23], 32, 5);
        let vs = nn::VarStore::new(Device::Cpu);
        let net = Network::new(&(vs.root() / "online"), &cfg, 7).unwrap();
        let mut vs64 = nn::VarStore::new(Device::Cpu);
        let net64 = Network::new(&(vs64.root() / "online"), &cfg, 7).unwrap();
        vs64.copy(&vs).unwrap();
        vs64.double();
        assert_eq!((net.kind(), net64.kind()), (Kind::Float, Kind::Double), "{name}");
        net.reseed(1);
        net64.reseed(1);
        let (reps, reps64) = (net.representatives(&input, None).unwrap(), net64.representatives(&input, None).unwrap());
        for ((p, m), (p64, m64)) in reps.iter().zip(&reps64) {
            assert_eq!(to_vec_f(m), to_vec_f(m64), "{name}: representative masks");
            assert!(max_abs_diff(&p.to_kind(Kind::Double), p64) < 1e-6, "{name}: other representative points");
        }
        for train in [false, true] {
            net.reseed(1);
            net64.reseed(1);
            let a = net.forward_rl(&input, train).unwrap();
            let b = net64.forward_rl(&input, train).unwrap();
            assert_eq!((a.q.kind(), b.q.kind()), (Kind::Float, Kind::Double), "{name}");
            let (lp, q) = (rel_err(&a.log_probs, &b.log_probs), rel_err(&a.q, &b.q));
            assert!(
                lp < 1e-5 && q < 1e-5,
                "{name} (train {train}): log-probs {lp:.2e}, Q {q:.2e} from the f64 reference"
            );
            if train {
                let loss = |o: &nets::RlOutput| o.q.square().mean(o.q.kind()) + o.log_probs.mean(o.q.kind());
                loss(&a).backward();
                loss(&b).backward();
                let grads64: std::collections::BTreeMap<String, Tensor> = vs64.variables().into_iter().collect();
                let norm = |t: &Tensor| t.grad().norm().double_value(&[]);
                // A bias right before a batch norm has a gradient of 0 but for rounding: errors are
                // measured against the larger of its own norm and 1 % of the largest one.
                let floor = 1e-2 * grads64.values().filter(|t| t.grad().defined()).map(norm).fold(0.0, f64::max);
                for (var, t) in vs.variables() {
                    let (g, g64) = (t.grad(), grads64[&var].grad());
                    if g.defined() {
                        let diff = (g.to_kind(Kind::Double) - &g64).norm().double_value(&[]);
                        let e = diff / norm(&grads64[&var]).max(floor);
                        assert!(e < 1e-4, "{name}: the gradient of {var} is {e:.2e} from the f64 reference");
                    }
                }
            }
        }
    }
}

/// The levers of `nets::kernels` (the fused batch norm, the encoder's first layer gathered) compute
/// the function of the composite forms, not an approximation of it: the kernel's f64 twin with the
/// product gathered, against the composite batch norm with the inputs gathered, in f64, through
/// whole networks in training mode (every training batch norm of the encoder, decoder and tails,
/// every encoder stage), on padded clouds. Outputs and every
/// gradient agree to f64 rounding, so what separates the f32 kernel from the composite f32 form is
/// rounding alone (`tests/reference.rs` measures how much).
#[test]
fn the_levers_compute_the_composite_function_through_each_network() {
    use nets::kernels::{BatchNormPath, with_batch_norm_path, with_gather_product};
    let _rng = crate::util::torch_seeded(23);
    let cpu = Config::preset(Preset::Cpu).network;
    for (name, cfg, counts, n) in [
        ("classif-css-rl", tiny("classif-css-rl"), vec![32, 23], 32),
        ("encdec-css-rl", tiny("encdec-css-rl"), vec![32, 23], 32),
        (
            "encdec-css-rl, cpu sizes",
            NetworkConfig { name: "encdec-css-rl".parse().unwrap(), ..cpu.clone() },
            vec![512, 300, 100, 37],
            512,
        ),
    ] {
        let input = clouds(&counts, n, 5);
        let mut vs = [nn::VarStore::new(Device::Cpu), nn::VarStore::new(Device::Cpu)];
        let nets: Vec<Network> = vs.iter().map(|v| Network::new(&(v.root() / "online"), &cfg, 7).unwrap()).collect();
        let (a, b) = vs.split_at_mut(1);
        b[0].copy(&a[0]).unwrap();
        for v in &mut vs {
            v.double();
        }
        let run = |i: usize, path: BatchNormPath| {
            nets[i].reseed(1);
            let gather = path != BatchNormPath::Composite;
            let out = with_batch_norm_path(path, || with_gather_product(gather, || nets[i].forward_rl(&input, true)))
                .unwrap();
            let k = out.q.kind();
            (out.q.square().mean(k) + out.log_probs.mean(k)).backward();
            out
        };
        let (fused, composite) = (run(0, BatchNormPath::FusedF64Too), run(1, BatchNormPath::Composite));
        let (lp, q) = (rel_err(&fused.log_probs, &composite.log_probs), rel_err(&fused.q, &composite.q));
        assert!(lp < 1e-12 && q < 1e-12, "{name}: log-probs {lp:.2e}, Q {q:.2e} from the composite form");
        let grads: Vec<std::collections::BTreeMap<String, Tensor>> = vs
            .iter()
            .map(|v| v.variables().into_iter().filter(|(_, t)| t.requires_grad()).map(|(k, t)| (k, t.grad())).collect())
            .collect();
        let floor = 1e-3 * grads[1].values().map(|g| g.norm().double_value(&[])).fold(0.0, f64::max);
        let mut worst = (0.0, String::new());
        for (var, g) in &grads[1] {
            let e = (&grads[0][var] - g).norm().double_value(&[]) / g.norm().double_value(&[]).max(floor);
            if e > worst.0 {
                worst = (e, var.clone());
            }
        }
        eprintln!("{name}: worst gradient {:.2e} ({})", worst.0, worst.1);
        assert!(worst.0 < 1e-9, "{name}: the gradient of {} is {:.2e} from the composite form", worst.1, worst.0);
    }
}
