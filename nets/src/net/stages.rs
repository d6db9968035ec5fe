//! The encoder and decoder stages (paper §4; shapes in the module docs of [`super`]): how a stage
//! picks its representatives ([`Sampling`]), the encoder stage and its level, the decoder stage.

use crate::layers::{Lbr, Transformer};
use crate::ops::{self, Selection};
use crate::{NetError, choices};
use crate::{flops, kernels};
use common::config::Attention;
use rand_chacha::ChaCha8Rng;
use std::sync::Mutex;
use tch::{Kind, Tensor, nn};

/// How an encoder stage picks its representatives.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Sampling {
    /// Keep every row.
    All,
    /// Farthest point sampling on positions.
    Fps,
    /// Cosine similarity sampling on features.
    Css,
}

/// One encoder stage.
#[derive(Debug)]
pub struct EncoderStage {
    pub(super) sampling: Sampling,
    pub(super) out_points: i64,
    pub(super) knn: i64,
    pub(super) concat: bool,
    pub(super) lin0: Lbr,
    pub(super) lin1: Lbr,
}

/// Points, features and mask of one encoder level.
#[derive(Debug)]
pub struct Level {
    /// `[B, v, 3]`.
    pub points: Tensor,
    /// `[B, v, u]`.
    pub features: Tensor,
    /// `[B, v]` f32.
    pub mask: Tensor,
}

impl EncoderStage {
    pub(super) fn new(p: &nn::Path, u: i64, sampling: Sampling, out_points: i64, knn: i64, concat: bool) -> Self {
        let inp = if concat { 2 * u } else { u };
        EncoderStage {
            sampling,
            out_points,
            knn,
            concat,
            lin0: Lbr::new(&(p / "lin0"), inp, u),
            lin1: Lbr::new(&(p / "lin1"), u, u),
        }
    }

    pub(super) fn forward(&self, lv: &Level, train: bool, rng: &Mutex<ChaCha8Rng>) -> Result<Level, NetError> {
        self.forward_with(lv, train, rng, self.sampling, None)
    }

    /// The K-NN of a stage that keeps every row: it depends on the level's positions and mask only.
    pub(super) fn all_rows_knn(&self, lv: &Level) -> Result<Tensor, NetError> {
        let (b, v, _) = lv.points.size3()?;
        let idx = Tensor::arange(v, (Kind::Int64, lv.points.device())).unsqueeze(0).expand([b, v], false);
        let q = ops::gather_rows(&lv.points, &idx);
        Ok(tch::no_grad(|| ops::knn(&q, &lv.points, &lv.mask, &idx, self.knn)))
    }

    /// `lin0`'s linear output over the neighbourhoods `nb [B, m, K]` of the representatives `idx
    /// [B, m]` of a concatenate-and-halve stage, the product taken over the level's `features [B, v,
    /// u]` and gathered ([`kernels::with_gather_product`]): `[B, m, K, u_out]`. (A stage on `F_j −
    /// F_i` alone keeps its inputs gathered: `(W F)_j − (W F)_i` cancels where neighbours are alike,
    /// and failed the f64 instrument.)
    fn first_layer_gathered(&self, features: &Tensor, idx: &Tensor, nb: &Tensor) -> Tensor {
        let lin = self.lin0.linear();
        let u = *features.size().last().expect("[B, v, u]");
        let (wa, wb) = (lin.ws.narrow(1, 0, u), lin.ws.narrow(1, u, u));
        let bias = lin.bs.as_ref().expect("the encoder's linear layers have a bias");
        let p = flops::matmul(features, &wa.transpose(0, 1));
        let own = flops::matmul(&ops::gather_rows(features, idx), &(&wb - &wa).transpose(0, 1)) + bias;
        ops::gather_neighbours(&p, nb) + own.unsqueeze(2)
    }

    /// [`EncoderStage::forward`] with the representatives picked by `sampling` instead of the
    /// stage's own (for comparing FPS and CSS on the same weights and cloud).
    pub(super) fn forward_with(
        &self,
        lv: &Level,
        train: bool,
        rng: &Mutex<ChaCha8Rng>,
        sampling: Sampling,
        knn: Option<&Tensor>,
    ) -> Result<Level, NetError> {
        let (b, v, _) = lv.points.size3()?;
        let sel = match sampling {
            Sampling::All => Selection {
                idx: Tensor::arange(v, (Kind::Int64, lv.points.device())).unsqueeze(0).expand([b, v], false),
                mask: lv.mask.shallow_clone(),
            },
            Sampling::Fps => {
                let mut r = rng.lock().map_err(|_| NetError::Poisoned)?;
                ops::fps(&lv.points, &lv.mask, self.out_points, &mut *r)?
            }
            Sampling::Css => ops::css(&lv.features, &lv.mask, self.out_points)?,
        };
        let q = ops::gather_rows(&lv.points, &sel.idx);
        // A K-NN computed beforehand ([`Network::prepare`]) is the one this stage would compute.
        let nb = match knn {
            Some(nb) if sampling == Sampling::All => nb.shallow_clone(),
            _ => ops::knn(&q, &lv.points, &lv.mask, &sel.idx, self.knn),
        };
        let k = nb.size()[2];
        let m = sel.idx.size()[1];
        let km = sel.mask.unsqueeze(-1).expand([b, m, k], false);
        let z0 = if self.concat && kernels::gather_product() {
            self.first_layer_gathered(&lv.features, &sel.idx, &nb)
        } else {
            let fi = ops::gather_rows(&lv.features, &sel.idx); // [B, m, u]
            let fj = ops::gather_neighbours(&lv.features, &nb); // [B, m, K, u]
            let mut x = &fj - fi.unsqueeze(2);
            if self.concat {
                x = Tensor::cat(&[x, fi.unsqueeze(2).expand_as(&fj)], -1);
            }
            flops::linear(&x, self.lin0.linear())
        };
        let x = self.lin1.forward(&self.lin0.normalise(&z0, &km, train), &km, train);
        let f = choices::max_dim(&x, 2) * sel.mask.unsqueeze(-1);
        Ok(Level { points: q, features: f, mask: sel.mask })
    }
}

/// One decoder stage: a stack of transformers, concatenation, max over blocks, two Lbr, dropout.
#[derive(Debug)]
pub struct DecoderStage {
    pub(super) transformers: Vec<Transformer>,
    pub(super) concat_input: bool,
    pub(super) lin0: Lbr,
    pub(super) lin1: Lbr,
    pub(super) dropout: f64,
}

impl DecoderStage {
    pub(super) fn new(p: &nn::Path, u: i64, t: usize, concat_input: bool, dropout: f64, attention: Attention) -> Self {
        DecoderStage {
            transformers: (0..t).map(|i| Transformer::new(&(p / format!("t{i}")), u, attention)).collect(),
            concat_input,
            lin0: Lbr::new(&(p / "lin0"), u, u),
            lin1: Lbr::new(&(p / "lin1"), u, u),
            dropout,
        }
    }

    /// Query `f [B, m, u]` (mask `fm`), key/value `kv [B, v, u]` (mask `kvm`) → `Y [B, m, u]`.
    pub(super) fn forward(&self, f: &Tensor, fm: &Tensor, kv: &Tensor, kvm: &Tensor, train: bool) -> Tensor {
        let mut outs = Vec::with_capacity(self.transformers.len() + 1);
        let mut x = self.transformers[0].forward(f, fm, kv, kvm, train);
        for t in &self.transformers[1..] {
            let y = t.forward(&x, fm, &x, fm, train);
            outs.push(x);
            x = y;
        }
        outs.push(x);
        if self.concat_input {
            outs.push(f.shallow_clone());
        }
        let pooled = choices::max_dim(&Tensor::stack(&outs, 2), 2);
        let y = self.lin1.forward(&self.lin0.forward(&pooled, fm, train), fm, train);
        y.dropout(self.dropout, train) * fm.unsqueeze(-1)
    }
}
