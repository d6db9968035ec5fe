//! The network family `Core-Repres+Tail` (paper §4): input embedding, encoder stages, hierarchical
//! decoder, the three cores and the three tails.
//!
//! # Shapes chosen where the paper leaves them open
//!
//! Notation: `n = stage_points[0]`, `u = features`, `v_s = stage_points[s]`, `K = knn`, `T` =
//! `transformers_per_stage`, `A = actions`, `Z = atoms`.
//!
//! * **Embedding**: `P0 [B, n, 3]` → Lbr(3→u) → Lbr(u→u) → `F0 [B, n, u]` (Lbr = linear, batch norm,
//!   ReLU; batch norm statistics skip padded points).
//! * **Encoder stage** `b`: representatives `ρ_b` (none: all rows; FPS on positions; CSS on features),
//!   K-NN of each representative among the real points of `P_b` by position, centred features
//!   `F_{b,j} − F_{b,i}` `[B, v_{b+1}, K, u]` (concatenate-and-halve cores: `[F_{b,j} − F_{b,i}, F_{b,i}]`,
//!   `2u`, halved back to `u` by the first linear layer), Lbr → Lbr → max over K → `F_{b+1} [B, v_{b+1}, u]`.
//! * **EncDec core**: stage 0 keeps all points, stage s ≥ 1 samples `v_s` of the `v_{s−1}` points, so
//!   `B = len(stage_points)` stages: with the paper's `1620, 400, 100`, `F_1` has 1620 points, `F_2` 400,
//!   `F_3` 100. Decoder stage `b = B … 1`: the first transformer takes query `F_b` and key/value
//!   `Y_{b+1}` (`F_B` itself at stage B), transformers 2…T are self attention on the previous one's
//!   output; the T outputs and `F_b` are concatenated (`[B, v_b, (T+1)·u]`); the **max-pool is taken over
//!   these T+1 blocks, per point** (pooling over points would leave `Y_b` a single vector, and a single
//!   key/value makes the next stage's attention constant); then Lbr → Lbr → dropout → `Y_b [B, v_b, u]`.
//!   The core's output is `Y_1` over all `n` input points.
//! * **Classif core**: concatenate-and-halve stages; stage 0 samples too, so `B = len(stage_points) − 1`
//!   stages `n → v_1 → … → v_{B}`; only the last decoder stage (self attention on `F_B`), without the
//!   concatenation with `F_B` (max over the T transformer blocks). Output `[B, v_B, u]`.
//! * **Segm core**: two concatenate-and-halve stages that keep all `n` points (K-NN of every point),
//!   one decoder stage on `F_2` (query, key and value), built like the EncDec stages. Output `[B, n, u]`.
//! * **RL tail**: the core output (padded points zeroed) is flattened to `[B, v_out·u]` (or, with
//!   `network.tail_input = "pool"`, a per-point Linear(u→u) + ReLU reduced to its masked max and mean over
//!   points, `[B, 2u]`; with `network.tail_positions` each point's agent-frame position joins its
//!   features first, `u + 3`); value stream
//!   SnLinear(v_out·u → h) → ReLU → Linear(h → Z); advantage stream SnLinear(v_out·u → h) → ReLU →
//!   Linear(h → A·Z); atom logits `V + A − mean_a A` → softmax over the Z atoms on `[Vmin, Vmax]`.
//!   `h = tail_hidden` (`tail_hidden_segm` for the Segm core). No batch norm, no dropout.
//! * **Supervised tail** (batch norm as usual): classification: masked max over points → Lbr(u→s1) →
//!   dropout → Lbr(s1→s2) → Linear(s2→classes); segmentation, per point: the same with `part_types`
//!   outputs. A core whose output has fewer points than the input (Classif) gives each input point the
//!   features of its nearest output point.
//!
//! # Parameter count (Table 1 calibration)
//!
//! Almost all parameters sit in the two first tail layers, `2·(n·u + 1)·h` (the spectrally normalised
//! value and advantage layers over the flattened per-point output). Everything else is small: with the
//! paper preset (`n = 1620`, `u = 256`, so `n·u = 414 720`, T = 4, three stages) the EncDec-CSS core
//! holds ≈ 2.84 M parameters (embedding 0.07 M, three encoder stages 0.40 M, three decoder stages of
//! four transformers 2.37 M) and the Segm core ≈ 1.26 M; the second tail layers hold `h·(1 + A)·Z + (1 + A)·Z`
//! (≈ 0.07 M). Solving `core + 2·414 721·h + 357·h ≈ Table 1`:
//! `h = (161.4 M − 2.84 M − 0.0004 M)/(829 799) ≈ 191.1 → 191` and
//! `h_segm = (144.2 M − 1.26 M)/(829 799) ≈ 172.3 → 172`, giving 161.33 M (−0.04 %) and 143.98 M
//! (−0.15 %); with buffers (batch-norm statistics, spectral-norm vectors) 618.7 MiB and 552.4 MiB
//! against Table 1's 617.5 MiB and 552.6 MiB. `learner params` prints the count of the built VarStore.

use std::sync::Mutex;

use common::config::{Core, NetworkConfig, NetworkName, Repres, Tail};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tch::{Device, Kind, Tensor, nn};

use crate::NetError;
use crate::layers::Lbr;
use crate::ops;

mod stages;
mod tails;

pub use stages::{DecoderStage, EncoderStage, Level, Sampling};
pub use tails::{RlOutput, RlTail, SupervisedTail};

/// The network's input: a batch of zero-padded clouds in the agent's frame.
#[derive(Debug)]
pub struct Input {
    /// `[B, n, 3]` f32 points.
    pub points: Tensor,
    /// `[B, n]` f32, 1 for real points.
    pub mask: Tensor,
}

impl Input {
    /// An input from points and the number of real points of each cloud (real points first).
    pub fn from_num_points(points: Tensor, num_points: &[i64]) -> Result<Self, NetError> {
        let (b, n, _) = points.size3()?;
        if num_points.len() as i64 != b {
            return Err(NetError::Shape(format!("{} point counts for a batch of {b}", num_points.len())));
        }
        if let Some(c) = num_points.iter().find(|c| **c < 0 || **c > n) {
            return Err(NetError::Shape(format!("num_points {c} outside [0, {n}]")));
        }
        let mask = ops::mask_from_num_points(num_points, n, points.device());
        Ok(Input { points, mask })
    }

    /// A batch from the flat arrays the simulator's observation, the wire's cloud and a replay
    /// batch hold: `points` is `B × n × 3` agent-frame coordinates (row-major, zero past each
    /// cloud's count), `counts[b]` the real points of cloud `b`. The one place flat floats become a
    /// network input.
    pub fn from_flat(points: &[f32], counts: &[u32], n: usize, device: Device) -> Result<Self, NetError> {
        let b = counts.len();
        if points.len() != b * n * 3 {
            return Err(NetError::Shape(format!(
                "{} coordinates for {b} clouds of {n} points (want {})",
                points.len(),
                b * n * 3
            )));
        }
        let t = Tensor::f_from_slice(points)?.f_view([b as i64, n as i64, 3])?.f_to_device(device)?;
        let counts: Vec<i64> = counts.iter().map(|&c| c as i64).collect();
        Input::from_num_points(t, &counts)
    }

    /// This input on `device`.
    pub fn to_device(&self, device: Device) -> Result<Self, NetError> {
        Ok(Input { points: self.points.f_to_device(device)?, mask: self.mask.f_to_device(device)? })
    }
}

/// The weight-independent part of a forward over one input ([`Network::prepare`]); the default
/// holds nothing (every forward computes everything).
#[derive(Debug, Default)]
pub struct Prepared {
    /// `[B, n, K]` neighbours of the first encoder stage, when it keeps every point.
    knn0: Option<Tensor>,
}

/// The output of a forward pass, by tail.
#[derive(Debug)]
pub enum Output {
    /// RL tail.
    Rl(RlOutput),
    /// Classification logits `[B, classes]`.
    Classif(Tensor),
    /// Per-point segmentation logits `[B, n, part_types]`.
    Segm(Tensor),
}

enum TailImpl {
    Rl(RlTail),
    Sup(SupervisedTail),
}

/// A network of the family, its variables living in the `nn::Path` it was built on.
pub struct Network {
    name: NetworkName,
    n: i64,
    embed0: Lbr,
    embed1: Lbr,
    stages: Vec<EncoderStage>,
    /// Decoder stages from the last (coarsest) to the first.
    decoder: Vec<DecoderStage>,
    tail: TailImpl,
    rng: Mutex<ChaCha8Rng>,
}

impl std::fmt::Debug for Network {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Network").field("name", &self.name).field("points", &self.n).finish_non_exhaustive()
    }
}

impl Network {
    /// Builds `cfg.name` with `cfg`'s sizes under `p` (variables `embed/…`, `encoder/stage{b}/…`,
    /// `decoder/stage{b}/…`, `tail/…`). `seed` seeds the FPS start points.
    pub fn new(p: &nn::Path, cfg: &NetworkConfig, seed: u64) -> Result<Self, NetError> {
        Self::with_name(p, cfg, cfg.name, seed)
    }

    /// The floating-point type the network computes in: its weights' (f32 as built; f64 after
    /// `VarStore::double`, the reference a faster update is checked against). Inputs are
    /// converted to it.
    pub fn kind(&self) -> Kind {
        self.embed0.kind()
    }

    /// Builds `name` (overriding `cfg.name`) with `cfg`'s sizes.
    pub fn with_name(p: &nn::Path, cfg: &NetworkConfig, name: NetworkName, seed: u64) -> Result<Self, NetError> {
        let sp: Vec<i64> = cfg.stage_points.iter().map(|&x| x as i64).collect();
        if sp.is_empty() || (name.core != Core::Segm && sp.len() < 2) {
            return Err(NetError::Config(format!(
                "{name} needs at least two stage_points, got {:?}",
                cfg.stage_points
            )));
        }
        let u = cfg.features as i64;
        let k = cfg.knn as i64;
        let n = sp[0];
        let t = cfg.transformers_per_stage.max(1);
        let repres = match name.repres {
            Some(Repres::Fps) => Sampling::Fps,
            Some(Repres::Css) => Sampling::Css,
            None => Sampling::All,
        };
        let embed = p / "embed";
        let enc = p / "encoder";
        let dec = p / "decoder";
        let mut stages = Vec::new();
        let mut decoder = Vec::new();
        // Points of the core's output.
        let out_points = match name.core {
            Core::EncDec => {
                stages.push(EncoderStage::new(&(&enc / "stage0"), u, Sampling::All, n, k, false));
                for (s, &m) in sp.iter().enumerate().skip(1) {
                    stages.push(EncoderStage::new(&(&enc / format!("stage{s}")), u, repres, m, k, false));
                }
                let bs = stages.len();
                for b in (1..=bs).rev() {
                    decoder.push(DecoderStage::new(
                        &(&dec / format!("stage{b}")),
                        u,
                        t,
                        true,
                        cfg.dropout,
                        cfg.attention,
                    ));
                }
                n
            }
            Core::Classif => {
                for (s, &m) in sp.iter().enumerate().skip(1) {
                    stages.push(EncoderStage::new(&(&enc / format!("stage{}", s - 1)), u, repres, m, k, true));
                }
                let bs = stages.len();
                decoder.push(DecoderStage::new(
                    &(&dec / format!("stage{bs}")),
                    u,
                    t,
                    false,
                    cfg.dropout,
                    cfg.attention,
                ));
                *sp.last().expect("non-empty")
            }
            Core::Segm => {
                for s in 0..2 {
                    stages.push(EncoderStage::new(&(&enc / format!("stage{s}")), u, Sampling::All, n, k, true));
                }
                decoder.push(DecoderStage::new(&(&dec / "stage1"), u, t, true, cfg.dropout, cfg.attention));
                n
            }
        };
        let tp = p / "tail";
        let tail = match name.tail {
            Tail::Rl => {
                let h = if name.core == Core::Segm { cfg.tail_hidden_segm } else { cfg.tail_hidden } as i64;
                TailImpl::Rl(RlTail::new(
                    &tp,
                    cfg.tail_input,
                    cfg.tail_positions,
                    out_points,
                    u,
                    h,
                    common::action::Action::COUNT as i64,
                    cfg.atoms as i64,
                    cfg.v_min as f64,
                    cfg.v_max as f64,
                ))
            }
            Tail::Classif => TailImpl::Sup(SupervisedTail::new(
                &tp,
                u,
                cfg.supervised_hidden,
                cfg.classes as i64,
                false,
                cfg.dropout,
            )),
            Tail::Segm => TailImpl::Sup(SupervisedTail::new(
                &tp,
                u,
                cfg.supervised_hidden,
                cfg.part_types as i64,
                true,
                cfg.dropout,
            )),
        };
        Ok(Network {
            name,
            n,
            embed0: Lbr::new(&(&embed / "lin0"), 3, u),
            embed1: Lbr::new(&(&embed / "lin1"), u, u),
            stages,
            decoder,
            tail,
            rng: Mutex::new(ChaCha8Rng::seed_from_u64(seed)),
        })
    }

    /// The network's name.
    pub fn name(&self) -> NetworkName {
        self.name
    }

    /// Points per cloud the network expects (`stage_points[0]`).
    pub fn points(&self) -> i64 {
        self.n
    }

    /// Whether a forward draws from the network's generator (an encoder stage samples by FPS):
    /// then the order of its forwards decides their results.
    pub fn draws_random_numbers(&self) -> bool {
        self.stages.iter().any(|s| s.sampling == Sampling::Fps)
    }

    /// Reseeds the FPS start-point generator.
    pub fn reseed(&self, seed: u64) {
        if let Ok(mut r) = self.rng.lock() {
            *r = ChaCha8Rng::seed_from_u64(seed);
        }
    }

    /// The representative points each sampling stage of the encoder keeps (paper Fig. 5), stage by
    /// stage: `(points [B, m, 3], mask [B, m])`. `sampling` overrides the stages' own selection (e.g.
    /// FPS on a CSS network: the same cloud and weights, the other rule); stages that keep every
    /// point are left out. Inference mode, no gradient.
    pub fn representatives(
        &self,
        input: &Input,
        sampling: Option<Sampling>,
    ) -> Result<Vec<(Tensor, Tensor)>, NetError> {
        tch::no_grad(|| {
            let mask = input.mask.f_to_kind(self.kind())?;
            let pts = input.points.f_to_kind(self.kind())? * mask.unsqueeze(-1);
            let f0 = self.embed1.forward(&self.embed0.forward(&pts, &mask, false), &mask, false) * mask.unsqueeze(-1);
            let mut lv = Level { points: pts, features: f0, mask };
            let mut out = Vec::new();
            for s in &self.stages {
                if s.sampling == Sampling::All {
                    lv = s.forward(&lv, false, &self.rng)?;
                    continue;
                }
                lv = s.forward_with(&lv, false, &self.rng, sampling.unwrap_or(s.sampling), None)?;
                out.push((lv.points.shallow_clone(), lv.mask.shallow_clone()));
            }
            Ok(out)
        })
    }

    /// What of a forward over `input` depends on the input alone and not on the weights, computed
    /// once for several forwards of networks of the same config over the same input (the learner's
    /// online and target forwards over the next observations): the K-NN of the first encoder stage
    /// when that stage keeps every point (EncDec, Segm; the Classif core samples by features).
    /// It reads the input and the network's configuration, never a tensor of the network: the
    /// learner runs it for the next batch beside a backward and Adam step that write the weights.
    pub fn prepare(&self, input: &Input) -> Result<Prepared, NetError> {
        let knn0 = match self.stages.first() {
            Some(s) if s.sampling == Sampling::All => {
                let (pts, mask) = self.level0_points(input)?;
                Some(s.all_rows_knn(&Level { features: pts.shallow_clone(), points: pts, mask })?)
            }
            _ => None,
        };
        Ok(Prepared { knn0 })
    }

    /// The checked input's positions (padding zeroed) and mask.
    fn level0_points(&self, input: &Input) -> Result<(Tensor, Tensor), NetError> {
        let (b, n, c) = input.points.size3()?;
        ops::check_dim("points", c, 3)?;
        if n != self.n {
            return Err(NetError::Shape(format!(
                "{}: clouds of {n} points, the network expects {}",
                self.name, self.n
            )));
        }
        ops::check_shape("mask", &input.mask.size(), &[b, n])?;
        let mask = input.mask.f_to_kind(self.kind())?;
        let pts = input.points.f_to_kind(self.kind())? * mask.unsqueeze(-1);
        Ok((pts, mask))
    }

    /// The core: `(features [B, v_out, u], mask [B, v_out], positions [B, v_out, 3])`, with what
    /// `prepared` holds reused.
    fn core(&self, input: &Input, train: bool, prepared: &Prepared) -> Result<(Tensor, Tensor, Tensor), NetError> {
        let (pts, mask) = self.level0_points(input)?;
        let f0 = self.embed1.forward(&self.embed0.forward(&pts, &mask, train), &mask, train) * mask.unsqueeze(-1);
        let mut levels = vec![Level { points: pts, features: f0, mask }];
        for (i, s) in self.stages.iter().enumerate() {
            let knn = if i == 0 { prepared.knn0.as_ref() } else { None };
            let next = s.forward_with(levels.last().expect("non-empty"), train, &self.rng, s.sampling, knn)?;
            levels.push(next);
        }
        match self.name.core {
            Core::EncDec => {
                // levels[b] is the input of encoder stage b, i.e. F_b; levels[B] = F_B.
                let bs = self.stages.len();
                let top = &levels[bs];
                let mut y = self.decoder[0].forward(&top.features, &top.mask, &top.features, &top.mask, train);
                let mut ym = top.mask.shallow_clone();
                for (i, b) in (1..bs).rev().enumerate() {
                    let lv = &levels[b];
                    y = self.decoder[i + 1].forward(&lv.features, &lv.mask, &y, &ym, train);
                    ym = lv.mask.shallow_clone();
                }
                let lv = &levels[1];
                Ok((y, ym, lv.points.shallow_clone()))
            }
            Core::Classif | Core::Segm => {
                let top = levels.last().expect("non-empty");
                let y = self.decoder[0].forward(&top.features, &top.mask, &top.features, &top.mask, train);
                Ok((y, top.mask.shallow_clone(), top.points.shallow_clone()))
            }
        }
    }

    /// Forward pass (`train` selects batch statistics, dropout and spectral-norm power iterations).
    pub fn forward_t(&self, input: &Input, train: bool) -> Result<Output, NetError> {
        self.forward_prepared(input, train, &Prepared::default())
    }

    /// [`Network::forward_t`] reusing what [`Network::prepare`] computed for `input` (by this
    /// network or one of the same config): the same result.
    pub fn forward_prepared(&self, input: &Input, train: bool, prepared: &Prepared) -> Result<Output, NetError> {
        if let Some(nb) = &prepared.knn0 {
            let (b, n, _) = input.points.size3()?;
            let k = self.stages.first().map_or(0, |s| s.knn.min(n));
            ops::check_shape("prepared K-NN", &nb.size(), &[b, n, k])?;
        }
        let (y, m, pos) = self.core(input, train, prepared)?;
        Ok(match (&self.tail, self.name.tail) {
            (TailImpl::Rl(t), _) => Output::Rl(t.forward(&y, &m, &pos, train)),
            (TailImpl::Sup(t), Tail::Classif) => Output::Classif(t.forward(&y, &m, train)),
            (TailImpl::Sup(t), _) => {
                let (y, m) = if y.size()[1] == self.n {
                    (y, m)
                } else {
                    // Each input point takes the features of its nearest real output point.
                    let (b, n) = (input.points.size()[0], self.n);
                    let self_idx = Tensor::zeros([b, n], (Kind::Int64, y.device()));
                    let nn1 = ops::knn(&input.points.to_kind(y.kind()), &pos, &m, &self_idx, 1).squeeze_dim(-1);
                    (ops::gather_rows(&y, &nn1), input.mask.to_kind(y.kind()))
                };
                Output::Segm(t.forward(&y, &m, train) * m.unsqueeze(-1))
            }
        })
    }

    /// Forward pass of an RL network.
    pub fn forward_rl(&self, input: &Input, train: bool) -> Result<RlOutput, NetError> {
        self.forward_rl_prepared(input, train, &Prepared::default())
    }

    /// [`Network::forward_rl`] with [`Network::prepare`]'s work reused.
    pub fn forward_rl_prepared(&self, input: &Input, train: bool, prepared: &Prepared) -> Result<RlOutput, NetError> {
        match self.forward_prepared(input, train, prepared)? {
            Output::Rl(o) => Ok(o),
            _ => Err(NetError::WrongTail { net: self.name.to_string(), wanted: "rl" }),
        }
    }

    /// The expected Q-value of every action for one padded cloud: `points` holds `n × 3`
    /// agent-frame coordinates (row-major, zero past `len`), as the simulator's observation and the
    /// wire's cloud do. Inference mode, no gradient.
    pub fn q_values(&self, points: &[f32], len: usize) -> Result<Vec<f32>, NetError> {
        let n = self.n;
        if points.len() as i64 != n * 3 || len as i64 > n {
            return Err(NetError::Shape(format!(
                "{}: an observation of {} floats holding {len} points, the network takes {n} points",
                self.name,
                points.len()
            )));
        }
        Ok(self.q_values_batch(&Input::from_flat(points, &[len as u32], n as usize, Device::Cpu)?)?.remove(0))
    }

    /// The expected Q-value of every action of every cloud of `input` (on the network's device),
    /// one row per cloud. Inference mode, no gradient. The one place an input becomes Q.
    pub fn q_values_batch(&self, input: &Input) -> Result<Vec<Vec<f32>>, NetError> {
        let out = tch::no_grad(|| self.forward_rl(input, false))?;
        let q = out.q.f_to_device(Device::Cpu)?;
        let a = q.size().last().copied().unwrap_or(0).max(1) as usize;
        Ok(Vec::<f32>::try_from(q.f_view([-1])?)?.chunks(a).map(<[f32]>::to_vec).collect())
    }

    /// Forward pass of a supervised network: classification `[B, classes]` or segmentation
    /// `[B, n, part_types]` logits.
    pub fn forward_supervised(&self, input: &Input, train: bool) -> Result<Tensor, NetError> {
        match self.forward_t(input, train)? {
            Output::Classif(t) | Output::Segm(t) => Ok(t),
            Output::Rl(_) => Err(NetError::WrongTail { net: self.name.to_string(), wanted: "a supervised tail" }),
        }
    }
}
