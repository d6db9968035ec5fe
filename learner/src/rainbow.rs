//! Rainbow's learning rule on tensors, independent of the network that produced them:
//! the C51 categorical projection, double-Q target selection, the distributional loss (the paper's
//! L2 or the standard cross-entropy), importance-sampling weighting and the new priorities.
//!
//! Shapes: `B` transitions, `A` actions, `N` atoms on the support `z_i = v_min + i·Δz`.

use tch::{Kind, Tensor};

use common::config::LossKind;

/// The fixed return support of the distributional head.
#[derive(Debug)]
pub struct Support {
    /// Atom values `[N]`.
    pub z: Tensor,
    /// Lowest atom.
    pub v_min: f64,
    /// Highest atom.
    pub v_max: f64,
    /// Atoms.
    pub atoms: i64,
}

impl Support {
    /// `atoms` equally spaced values on `[v_min, v_max]` on `device`.
    pub fn new(v_min: f64, v_max: f64, atoms: i64, device: tch::Device) -> Support {
        Support { z: Tensor::linspace(v_min, v_max, atoms, (Kind::Float, device)), v_min, v_max, atoms }
    }

    /// The same support in `kind` (its atoms computed in it).
    pub fn to_kind(&self, kind: Kind) -> Support {
        let z = Tensor::linspace(self.v_min, self.v_max, self.atoms, (kind, self.z.device()));
        Support { z, ..*self }
    }

    /// Spacing Δz between atoms.
    pub fn delta(&self) -> f64 {
        (self.v_max - self.v_min) / (self.atoms - 1) as f64
    }

    /// Expected values `[.., A]` of probabilities `[.., A, N]`.
    pub fn q_values(&self, probs: &Tensor) -> Tensor {
        (probs * &self.z).sum_dim_intlist(-1, false, probs.kind())
    }

    /// Projects the distribution of `r + d·Z` (Z ~ `next_probs` `[B, N]` on this support) back onto
    /// the support (C51, Bellemare et al. 2017, Algorithm 1). `rewards` and `discounts` are `[B]`;
    /// `discounts` is `γ^n` for a continuing transition and 0 for a terminal one. Returns `[B, N]`.
    pub fn project(&self, next_probs: &Tensor, rewards: &Tensor, discounts: &Tensor) -> Tensor {
        let (b, n) = next_probs.size2().expect("next_probs is [B, N]");
        assert_eq!(n, self.atoms, "next_probs has {n} atoms, support has {}", self.atoms);
        let tz = (rewards.unsqueeze(1) + discounts.unsqueeze(1) * self.z.unsqueeze(0)).clamp(self.v_min, self.v_max);
        let pos = (tz - self.v_min) / self.delta();
        let lower = pos.floor().clamp(0.0, (n - 1) as f64);
        let upper = pos.ceil().clamp(0.0, (n - 1) as f64);
        // When pos is an exact atom, lower == upper: all mass goes to it.
        let same = lower.eq_tensor(&upper).to_kind(next_probs.kind());
        let w_lower = (&upper - &pos) + &same;
        let w_upper = &pos - &lower;
        let offset = (Tensor::arange(b, (Kind::Int64, next_probs.device())) * n).unsqueeze(1);
        let target = Tensor::zeros([b * n], (next_probs.kind(), next_probs.device()));
        let li = (lower.to_kind(Kind::Int64) + &offset).view([-1]);
        let ui = (upper.to_kind(Kind::Int64) + &offset).view([-1]);
        let target = target.index_add(0, &li, &(next_probs * w_lower).view([-1]));
        let target = target.index_add(0, &ui, &(next_probs * w_upper).view([-1]));
        target.view([b, n])
    }
}

/// The next-state action the target is built from: argmax of the online network's Q-values
/// (double Q) or of the target network's (plain DQN). `[B]` int64.
pub fn next_actions(
    support: &Support,
    online_next_probs: &Tensor,
    target_next_probs: &Tensor,
    double_q: bool,
) -> Tensor {
    let probs = if double_q { online_next_probs } else { target_next_probs };
    nets::choices::choose("double_q", support.q_values(probs).argmax(-1, false))
}

/// Picks `probs[b, actions[b], :]` from `[B, A, N]`: `[B, N]`.
pub fn gather_action(probs: &Tensor, actions: &Tensor) -> Tensor {
    let n = probs.size()[2];
    let idx = actions.view([-1, 1, 1]).expand([-1, 1, n], false);
    probs.gather(1, &idx, false).squeeze_dim(1)
}

/// Per-transition distributional loss `[B]` between the predicted log-probabilities `[B, N]` of the
/// taken actions and the projected target distribution `[B, N]` (no gradient through the target).
pub fn distributional_loss(kind: LossKind, log_probs: &Tensor, target: &Tensor) -> Tensor {
    match kind {
        LossKind::CrossEntropy => -(target * log_probs).sum_dim_intlist(-1, false, log_probs.kind()),
        LossKind::L2 => (log_probs.exp() - target).square().sum_dim_intlist(-1, false, log_probs.kind()),
    }
}

/// The batch loss: per-transition losses weighted by importance-sampling weights `[B]`, averaged.
pub fn weighted_mean(per_item: &Tensor, is_weights: &Tensor) -> Tensor {
    (per_item * is_weights).mean(per_item.kind())
}

/// New priorities from per-transition losses, in f64 on their device: `loss + ε` so that no item's
/// priority is zero.
pub fn priorities(per_item: &Tensor) -> Tensor {
    per_item.detach().to_kind(Kind::Double).clamp_min(0.0) + 1e-6
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    fn t(v: &[f32]) -> Tensor {
        Tensor::from_slice(v)
    }

    fn close(a: &Tensor, b: &[f32]) {
        let a: Vec<f32> = Vec::try_from(a.view([-1])).unwrap();
        assert_eq!(a.len(), b.len(), "{a:?} vs {b:?}");
        for (x, y) in a.iter().zip(b) {
            assert!((x - y).abs() < 1e-6, "{a:?} vs {b:?}");
        }
    }

    #[test]
    fn projection_matches_a_hand_computed_example() {
        // Support {0, 1, 2}. Tz = 0.5 + 0.5·z = {0.5, 1.0, 1.5}:
        // 0.2 at 0.5 splits 0.1/0.1 onto atoms 0/1; 0.3 lands exactly on atom 1;
        // 0.5 at 1.5 splits 0.25/0.25 onto atoms 1/2 → {0.1, 0.65, 0.25}.
        let s = Support::new(0.0, 2.0, 3, Device::Cpu);
        let m = s.project(&t(&[0.2, 0.3, 0.5]).view([1, 3]), &t(&[0.5]), &t(&[0.5]));
        close(&m, &[0.1, 0.65, 0.25]);
        // Beyond v_max everything clamps onto the last atom.
        close(&s.project(&t(&[0.2, 0.3, 0.5]).view([1, 3]), &t(&[5.0]), &t(&[0.5])), &[0.0, 0.0, 1.0]);
        // Terminal: the target is the reward alone, 0.5 → half on atom 0, half on atom 1.
        close(&s.project(&t(&[0.2, 0.3, 0.5]).view([1, 3]), &t(&[0.5]), &t(&[0.0])), &[0.5, 0.5, 0.0]);
        // Batched rows are independent.
        let m = s.project(&t(&[0.2, 0.3, 0.5, 1.0, 0.0, 0.0]).view([2, 3]), &t(&[0.5, 1.0]), &t(&[0.5, 0.99]));
        close(&m, &[0.1, 0.65, 0.25, 0.0, 1.0, 0.0]);
    }

    #[test]
    fn projection_preserves_mass_on_random_inputs() {
        let _torch = crate::torch_test_lock();
        tch::manual_seed(3);
        let s = Support::new(0.0, 530.0, 51, Device::Cpu);
        // Mass only on atoms up to z = 413 so that r + d·z stays below v_max (no clamping).
        let keep = Tensor::arange(51, (Kind::Float, Device::Cpu)).lt(40).to_kind(Kind::Float);
        let p = Tensor::rand([64, 51], (Kind::Float, Device::Cpu)) * keep;
        let p = &p / p.sum_dim_intlist(-1, true, Kind::Float);
        let r = Tensor::rand([64], (Kind::Float, Device::Cpu)) * 40.0;
        let d = Tensor::full([64], 0.99f64.powi(3), (Kind::Float, Device::Cpu));
        let m = s.project(&p, &r, &d);
        let sums: Vec<f32> = Vec::try_from(m.sum_dim_intlist(-1, false, Kind::Float)).unwrap();
        assert!(sums.iter().all(|x| (x - 1.0).abs() < 1e-5), "{sums:?}");
        // The projected mean equals r + d·E[Z] when nothing is clamped.
        let mean = s.q_values(&m);
        let expect = r + d * s.q_values(&p);
        let err = (mean - expect).abs().max().double_value(&[]);
        assert!(err < 1e-3, "mean error {err}");
    }

    #[test]
    fn double_q_takes_the_online_argmax_and_the_target_distribution() {
        let s = Support::new(0.0, 2.0, 3, Device::Cpu);
        // Online: action 1 is best (all mass on 2). Target: action 0 is best.
        let online = t(&[1.0, 0.0, 0.0, 0.0, 0.0, 1.0]).view([1, 2, 3]);
        let target = t(&[0.0, 0.0, 1.0, 0.0, 1.0, 0.0]).view([1, 2, 3]);
        let a = next_actions(&s, &online, &target, true);
        assert_eq!(a.int64_value(&[0]), 1);
        close(&gather_action(&target, &a), &[0.0, 1.0, 0.0]);
        let a = next_actions(&s, &online, &target, false);
        assert_eq!(a.int64_value(&[0]), 0, "without double Q the target net picks");
        // Full target: r = 0, γ = 1 → projected = target row of action 1 = all on atom 1.
        let m = s.project(&gather_action(&target, &next_actions(&s, &online, &target, true)), &t(&[0.0]), &t(&[1.0]));
        close(&m, &[0.0, 1.0, 0.0]);
    }

    #[test]
    fn losses_match_hand_computed_values() {
        let target = t(&[0.1, 0.65, 0.25]).view([1, 3]);
        let p = t(&[0.2, 0.5, 0.3]).view([1, 3]);
        let ce = distributional_loss(LossKind::CrossEntropy, &p.log(), &target).double_value(&[0]);
        let expect = -(0.1f64 * 0.2f64.ln() + 0.65 * 0.5f64.ln() + 0.25 * 0.3f64.ln());
        assert!((ce - expect).abs() < 1e-5, "{ce} vs {expect}");
        let l2 = distributional_loss(LossKind::L2, &p.log(), &target).double_value(&[0]);
        let expect = 0.1f64.powi(2) + 0.15f64.powi(2) + 0.05f64.powi(2);
        assert!((l2 - expect).abs() < 1e-6, "{l2} vs {expect}");
        let w = weighted_mean(&t(&[1.0, 3.0]), &t(&[0.5, 1.0])).double_value(&[]);
        assert!((w - 1.75).abs() < 1e-6);
        let pr = Vec::<f64>::try_from(priorities(&t(&[0.0, 2.0]))).unwrap();
        assert!(pr[0] > 0.0 && (pr[1] - 2.0).abs() < 1e-5);
    }

    /// Gradients with respect to the logits, by hand: cross-entropy p − m; L2 2·p ⊙ (d − p·d),
    /// d = p − m. With p uniform over 51 atoms and a one-hot m the norm ratio is 51/2.
    #[test]
    fn loss_gradients_match_hand_computed_values() {
        let grad = |kind: LossKind, logits: &[f32], m: &[f32]| -> Vec<f64> {
            let z = t(logits).view([1, -1]).set_requires_grad(true);
            let loss = distributional_loss(kind, &z.log_softmax(-1, Kind::Float), &t(m).view([1, -1])).sum(Kind::Float);
            loss.backward();
            Vec::<f64>::try_from(z.grad().view([-1]).to_kind(Kind::Double)).unwrap()
        };
        // p = softmax(ln [0.2, 0.5, 0.3]) = [0.2, 0.5, 0.3]; m = [0.1, 0.65, 0.25].
        let logits = [0.2f32.ln(), 0.5f32.ln(), 0.3f32.ln()];
        let m = [0.1f32, 0.65, 0.25];
        let (p, mm) = ([0.2f64, 0.5, 0.3], [0.1f64, 0.65, 0.25]);
        let ce = grad(LossKind::CrossEntropy, &logits, &m);
        for i in 0..3 {
            assert!((ce[i] - (p[i] - mm[i])).abs() < 1e-6, "{ce:?}");
        }
        // d = [0.1, −0.15, 0.05]; p·d = 0.02 − 0.075 + 0.015 = −0.04.
        let l2 = grad(LossKind::L2, &logits, &m);
        let expect = [2.0 * 0.2 * (0.1 + 0.04), 2.0 * 0.5 * (-0.15 + 0.04), 2.0 * 0.3 * (0.05 + 0.04)];
        for i in 0..3 {
            assert!((l2[i] - expect[i]).abs() < 1e-6, "{l2:?} vs {expect:?}");
        }
        let norm = |v: &[f64]| v.iter().map(|x| x * x).sum::<f64>().sqrt();
        let mut onehot = vec![0f32; 51];
        onehot[17] = 1.0;
        let uniform = vec![0f32; 51];
        let ratio =
            norm(&grad(LossKind::CrossEntropy, &uniform, &onehot)) / norm(&grad(LossKind::L2, &uniform, &onehot));
        assert!((ratio - 25.5).abs() < 1e-3, "{ratio}");
    }
}
