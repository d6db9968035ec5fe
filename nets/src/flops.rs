//! Counting the floating-point work of a forward (and its backward) from the shapes of the matrix
//! products the network actually runs, for `learner bench-update`'s achieved GFLOP/s.
//!
//! Every linear layer and every batched matrix product of the family (attention energies and
//! mixing, the K-NN distance products, the spectrally normalised tail layers) goes through
//! [`linear`], [`matmul`] or [`baddbmm`] here, which run the op and, while a [`count`] is active on
//! this thread, add its multiply–adds (2 FLOPs each) from the operands' shapes. Elementwise work
//! (batch norm, ReLU, softmax, the distributional head's log-softmax) and index ops (gather, top-k,
//! FPS) are not counted: they are memory-bound, and the count is the one a FLOP ceiling applies to.
//!
//! The backward of a product is counted exactly from what autograd will compute: for `y = a·b`
//! whose result is part of a graph (`y.requires_grad()`), the gradient of each operand that
//! requires one costs the same multiply–adds as the forward. So a frozen input costs nothing, and a
//! forward under `no_grad` (the target network, the next-state evaluation) adds no backward.
//!
//! ```
//! use tch::{Kind, Tensor, Device};
//! let a = Tensor::ones([4, 8], (Kind::Float, Device::Cpu));
//! let b = Tensor::ones([8, 3], (Kind::Float, Device::Cpu));
//! let (_, f) = nets::flops::count(|| nets::flops::matmul(&a, &b));
//! assert_eq!((f.forward, f.backward), (2 * 4 * 8 * 3, 0));
//! ```

use std::cell::Cell;

use tch::{Tensor, nn};

/// FLOPs counted during one [`count`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct Flops {
    /// Forward multiply–adds × 2.
    pub forward: u64,
    /// The backward's multiply–adds × 2 (gradients of the operands that require one).
    pub backward: u64,
}

impl Flops {
    /// Forward plus backward.
    pub fn total(&self) -> u64 {
        self.forward + self.backward
    }
}

thread_local! {
    static COUNTER: Cell<Option<Flops>> = const { Cell::new(None) };
}

/// Runs `f` with counting on (on this thread) and returns its result with what it ran. Nested
/// calls count into the innermost one only.
pub fn count<R>(f: impl FnOnce() -> R) -> (R, Flops) {
    let outer = COUNTER.with(|c| c.replace(Some(Flops::default())));
    let r = f();
    let counted = COUNTER.with(|c| c.replace(outer)).unwrap_or_default();
    (r, counted)
}

/// Whether a [`count`] is active on this thread (a caller that runs part of its work on another
/// thread counts it there and hands it over with [`add_counted`]).
pub fn counting() -> bool {
    COUNTER.with(|c| c.get().is_some())
}

/// Adds `f`, counted on another thread, to this thread's active [`count`] (nothing without one).
pub fn add_counted(f: Flops) {
    COUNTER.with(|c| {
        if let Some(mut mine) = c.get() {
            mine.forward += f.forward;
            mine.backward += f.backward;
            c.set(Some(mine));
        }
    });
}

/// Adds a product of `macs` multiply–adds whose result is `out`, with operands that require a
/// gradient flagged in `grads`.
fn add(macs: i64, out: &Tensor, grads: [bool; 2]) {
    COUNTER.with(|c| {
        if let Some(mut f) = c.get() {
            let flops = 2 * macs.max(0) as u64;
            f.forward += flops;
            if out.requires_grad() {
                f.backward += flops * grads.iter().filter(|&&g| g).count() as u64;
            }
            c.set(Some(f));
        }
    });
}

/// `x [.., in]` through `l` (`x·Wᵀ + b`), counted.
pub fn linear(x: &Tensor, l: &nn::Linear) -> Tensor {
    let y = x.apply(l);
    let (out, inp) = (l.ws.size()[0], l.ws.size()[1]);
    let rows = x.numel() as i64 / inp.max(1);
    add(rows * inp * out, &y, [x.requires_grad(), l.ws.requires_grad()]);
    y
}

/// `a.matmul(b)` for `a [.., m, k]`, `b [.., k, n]` (batch dims broadcast), counted.
pub fn matmul(a: &Tensor, b: &Tensor) -> Tensor {
    let y = a.matmul(b);
    let k = *a.size().last().unwrap_or(&1);
    let n = *y.size().last().unwrap_or(&1);
    add(y.numel() as i64 / n.max(1) * k * n, &y, [a.requires_grad(), b.requires_grad()]);
    y
}

/// `input.baddbmm(b1, b2, beta, alpha)` (`beta·input + alpha·b1·b2`), counted as its product.
pub fn baddbmm(input: &Tensor, b1: &Tensor, b2: &Tensor, beta: f64, alpha: f64) -> Tensor {
    let y = input.baddbmm(b1, b2, beta, alpha);
    let k = *b1.size().last().unwrap_or(&1);
    add(y.numel() as i64 * k, &y, [b1.requires_grad(), b2.requires_grad()]);
    y
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, Kind};

    #[test]
    fn linear_counts_forward_and_the_gradients_autograd_computes() {
        tch::manual_seed(3);
        let vs = nn::VarStore::new(Device::Cpu);
        let l = nn::linear(vs.root() / "l", 5, 7, Default::default());
        let x = Tensor::randn([2, 3, 5], (Kind::Float, Device::Cpu));
        // 6 rows × 5 × 7 multiply–adds; the input needs no gradient, the weight does.
        let (_, f) = count(|| linear(&x, &l));
        assert_eq!(f, Flops { forward: 2 * 6 * 5 * 7, backward: 2 * 6 * 5 * 7 });
        let (_, f) = count(|| tch::no_grad(|| linear(&x, &l)));
        assert_eq!(f, Flops { forward: 2 * 6 * 5 * 7, backward: 0 }, "no backward under no_grad");
        let xg = x.set_requires_grad(true);
        let (_, f) = count(|| linear(&xg, &l));
        assert_eq!(f.backward, 2 * 2 * 6 * 5 * 7, "both operands' gradients");
        // Outside a count nothing is recorded, and counts nest.
        let _ = linear(&x, &l);
        let ((_, inner), outer) = count(|| {
            let _ = linear(&x, &l);
            count(|| matmul(&x, &x.transpose(1, 2)))
        });
        assert_eq!(inner.forward, 2 * 2 * 3 * 5 * 3);
        assert_eq!(outer.forward, 2 * 6 * 5 * 7);
    }

    /// A whole network: the count follows the shapes only, so it is exactly linear in the batch,
    /// and a training forward adds the backward of every product that has weights to learn.
    #[test]
    fn a_network_forward_counts_linearly_in_the_batch_and_backward_only_with_gradients() {
        use common::config::{Config, Preset};
        tch::manual_seed(5);
        let cfg = Config::preset(Preset::Cpu);
        let vs = nn::VarStore::new(Device::Cpu);
        let net = crate::Network::new(&(vs.root() / "online"), &cfg.network, 7).unwrap();
        let n = net.points();
        let input = |b: usize| {
            let counts: Vec<i64> = (0..b).map(|i| n - i as i64).collect();
            crate::Input::from_num_points(Tensor::randn([b as i64, n, 3], (Kind::Float, Device::Cpu)), &counts).unwrap()
        };
        let (_, one) = count(|| tch::no_grad(|| net.forward_rl(&input(1), false).unwrap()));
        let (_, three) = count(|| tch::no_grad(|| net.forward_rl(&input(3), false).unwrap()));
        assert!(one.forward > 1_000_000, "{one:?}");
        assert_eq!(three.forward, 3 * one.forward);
        assert_eq!((one.backward, three.backward), (0, 0));
        let (_, train) = count(|| net.forward_rl(&input(3), true).unwrap());
        assert_eq!(train.forward, three.forward);
        // Weight gradients of every product plus input gradients of all but the first layers.
        assert!(train.backward > train.forward && train.backward < 2 * train.forward, "{train:?}");
    }

    #[test]
    fn baddbmm_counts_its_product() {
        let i = Tensor::zeros([2, 4, 6], (Kind::Float, Device::Cpu));
        let a = Tensor::ones([2, 4, 3], (Kind::Float, Device::Cpu));
        let b = Tensor::ones([2, 3, 6], (Kind::Float, Device::Cpu));
        let (y, f) = count(|| baddbmm(&i, &a, &b, 1.0, -2.0));
        assert_eq!(f.forward, 2 * 2 * 4 * 6 * 3);
        assert_eq!(y.double_value(&[0, 0, 0]), -6.0);
    }
}
