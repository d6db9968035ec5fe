//! The tails: the RL tail (dueling, distributional, noisy: Rainbow's head) and its output, the
//! supervised tail (classification and segmentation).

use crate::layers::{Lbr, SnLinear};
use crate::{choices, flops};
use common::config::TailInput;
use tch::{Kind, Tensor, nn};

/// The RL tail: dueling + distributional.
#[derive(Debug)]
pub struct RlTail {
    /// With [`TailInput::Pool`]: the per-point layer before pooling.
    pub(super) pool: Option<nn::Linear>,
    pub(super) positions: bool,
    pub(super) v0: SnLinear,
    pub(super) v1: nn::Linear,
    pub(super) a0: SnLinear,
    pub(super) a1: nn::Linear,
    pub(super) actions: i64,
    pub(super) atoms: i64,
    pub(super) support: Tensor,
}

/// What the RL network returns.
#[derive(Debug)]
pub struct RlOutput {
    /// `[B, A, Z]` log-probabilities of the atoms per action.
    pub log_probs: Tensor,
    /// `[B, A]` Q-values `Σ_z p_z·z`.
    pub q: Tensor,
    /// `[B, 1, Z]` value-stream logits.
    pub value: Tensor,
    /// `[B, A, Z]` advantage-stream logits with the mean over actions subtracted.
    pub advantage: Tensor,
}

impl RlOutput {
    /// `[B, A, Z]` atom probabilities.
    pub fn probs(&self) -> Tensor {
        self.log_probs.exp()
    }
}

impl RlTail {
    #[allow(clippy::too_many_arguments)]
    pub(super) fn new(
        p: &nn::Path,
        input: TailInput,
        positions: bool,
        points: i64,
        u: i64,
        hidden: i64,
        actions: i64,
        atoms: i64,
        v_min: f64,
        v_max: f64,
    ) -> Self {
        let per_point = u + if positions { 3 } else { 0 };
        let (pool, inp) = match input {
            TailInput::Flatten => (None, points * per_point),
            TailInput::Pool => (Some(nn::linear(p / "point0", per_point, u, Default::default())), 2 * u),
        };
        RlTail {
            pool,
            positions,
            v0: SnLinear::new(&(p / "value0"), inp, hidden),
            v1: nn::linear(p / "value1", hidden, atoms, Default::default()),
            a0: SnLinear::new(&(p / "advantage0"), inp, hidden),
            a1: nn::linear(p / "advantage1", hidden, actions * atoms, Default::default()),
            actions,
            atoms,
            support: Tensor::linspace(v_min, v_max, atoms, (Kind::Float, p.device())),
        }
    }

    pub(super) fn forward(&self, y: &Tensor, mask: &Tensor, pos: &Tensor, train: bool) -> RlOutput {
        let b = y.size()[0];
        let m = mask.unsqueeze(-1);
        let y = if self.positions { Tensor::cat(&[y, &pos.to_kind(y.kind())], -1) } else { y.shallow_clone() };
        let x = match &self.pool {
            Some(point0) => {
                // Masked max and mean over the real points (a cloud without points gives -1e4 maxima).
                let h = choices::relu(&flops::linear(&y, point0));
                let real = m.sum_dim_intlist(1, false, h.kind()).clamp_min(1.0);
                let mean = (&h * &m).sum_dim_intlist(1, false, h.kind()) / real;
                let max = choices::max_dim(&h.masked_fill(&m.eq(0.0), f64::NEG_INFINITY), 1).clamp_min(-1e4);
                Tensor::cat(&[max, mean], 1)
            }
            None => (y * &m).reshape([b, -1]),
        };
        let value = flops::linear(&choices::relu(&self.v0.forward(&x, train)), &self.v1).reshape([b, 1, self.atoms]);
        let adv =
            flops::linear(&choices::relu(&self.a0.forward(&x, train)), &self.a1).reshape([b, self.actions, self.atoms]);
        let kind = adv.kind();
        let advantage = &adv - adv.mean_dim(1, true, kind);
        let log_probs = (&value + &advantage).log_softmax(-1, kind);
        let q = (log_probs.exp() * self.support.to_kind(kind)).sum_dim_intlist(-1, false, kind);
        RlOutput { log_probs, q, value, advantage }
    }
}

/// The supervised tail (classification or per-point segmentation).
#[derive(Debug)]
pub struct SupervisedTail {
    pub(super) per_point: bool,
    pub(super) lin0: Lbr,
    pub(super) lin1: Lbr,
    pub(super) out: nn::Linear,
    pub(super) dropout: f64,
}

impl SupervisedTail {
    pub(super) fn new(p: &nn::Path, u: i64, hidden: [usize; 2], outputs: i64, per_point: bool, dropout: f64) -> Self {
        let (s1, s2) = (hidden[0] as i64, hidden[1] as i64);
        SupervisedTail {
            per_point,
            lin0: Lbr::new(&(p / "lin0"), u, s1),
            lin1: Lbr::new(&(p / "lin1"), s1, s2),
            out: nn::linear(p / "out", s2, outputs, Default::default()),
            dropout,
        }
    }

    /// Per point: `y [B, n, u]`, mask `[B, n]` → `[B, n, outputs]`; otherwise → `[B, outputs]`.
    pub(super) fn forward(&self, y: &Tensor, mask: &Tensor, train: bool) -> Tensor {
        let (x, m) = if self.per_point {
            (y.shallow_clone(), mask.shallow_clone())
        } else {
            let pooled = y.masked_fill(&mask.unsqueeze(-1).eq(0.0), -1e9).amax(1, false);
            let any = mask.amax(1, true);
            (pooled * &any, any.squeeze_dim(1))
        };
        let h = self.lin0.forward(&x, &m, train).dropout(self.dropout, train);
        flops::linear(&self.lin1.forward(&h, &m, train), &self.out)
    }
}
