//! Building blocks: masked batch norm, linear + batch norm + ReLU, spectrally normalised linear layer,
//! and the (cross-)attention transformer of the decoder.

use std::cell::RefCell;

use tch::{Kind, Tensor, nn};

use crate::{choices, flops, kernels};

/// Batch norm over the last (feature) dimension whose statistics skip padded rows.
///
/// Variables: `weight`, `bias` (trainable), `running_mean`, `running_var` (buffers).
#[derive(Debug)]
pub struct MaskedBatchNorm {
    weight: Tensor,
    bias: Tensor,
    running_mean: Tensor,
    running_var: Tensor,
    momentum: f64,
    eps: f64,
}

impl MaskedBatchNorm {
    /// A batch norm over `c` features under `p`.
    pub fn new(p: &nn::Path, c: i64) -> Self {
        MaskedBatchNorm {
            weight: p.ones("weight", &[c]),
            bias: p.zeros("bias", &[c]),
            running_mean: p.zeros_no_train("running_mean", &[c]),
            running_var: p.ones_no_train("running_var", &[c]),
            momentum: 0.1,
            eps: 1e-5,
        }
    }

    /// `x [..., c]`, `mask` with `x`'s leading shape (1 = real row). In training, normalises with the
    /// batch statistics of real rows and updates the running statistics; otherwise uses the running ones.
    pub fn forward(&self, x: &Tensor, mask: &Tensor, train: bool) -> Tensor {
        if train && kernels::fused_batch_norm_applies(x) {
            return self.fused(x, mask, false);
        }
        let c = *x.size().last().expect("non-scalar");
        let (mean, var) = if train {
            let xf = x.reshape([-1, c]);
            let kind = x.kind();
            let w = mask.reshape([-1, 1]).to_kind(kind);
            let cnt = w.sum(kind).clamp_min(1.0);
            let mean = (&xf * &w).sum_dim_intlist(0, false, kind) / &cnt;
            let var = ((&xf - &mean).square() * &w).sum_dim_intlist(0, false, kind) / &cnt;
            tch::no_grad(|| {
                let m = self.momentum;
                write_buffer(&self.running_mean, read_buffer(&self.running_mean) * (1.0 - m) + mean.detach() * m);
                write_buffer(&self.running_var, read_buffer(&self.running_var) * (1.0 - m) + var.detach() * m);
            });
            (mean, var)
        } else {
            if !grad_mode(&self.weight) {
                // Without autograd the same ops in the same order, in place on one new tensor
                // (bitwise the expression below, three allocations fewer).
                let mut y = x - &self.running_mean;
                let _ = y.g_mul_(&(&self.running_var + self.eps).rsqrt());
                let _ = y.g_mul_(&self.weight);
                let _ = y.g_add_(&self.bias);
                return y;
            }
            (self.running_mean.shallow_clone(), self.running_var.shallow_clone())
        };
        (x - mean) * (var + self.eps).rsqrt() * &self.weight + &self.bias
    }

    /// The training forward by the fused kernel ([`kernels::masked_batch_norm`]), a ReLU after it
    /// when `relu`; the running statistics updated as the composite form updates them.
    fn fused(&self, x: &Tensor, mask: &Tensor, relu: bool) -> Tensor {
        let shape = x.size();
        let c = *shape.last().expect("non-scalar");
        let (y, mean, var) = kernels::masked_batch_norm(
            &x.reshape([-1, c]),
            &mask.reshape([-1]),
            &self.weight,
            &self.bias,
            self.eps,
            relu,
        )
        .unwrap_or_else(|e| panic!("{e}"));
        tch::no_grad(|| {
            let m = self.momentum;
            write_buffer(&self.running_mean, read_buffer(&self.running_mean) * (1.0 - m) + mean * m);
            write_buffer(&self.running_var, read_buffer(&self.running_var) * (1.0 - m) + var * m);
        });
        y.reshape(shape)
    }
}

/// Linear layer + masked batch norm + ReLU (every linear layer of the encoder and decoder).
/// Variables: `lin.weight`, `lin.bias`, `bn.*`.
#[derive(Debug)]
pub struct Lbr {
    lin: nn::Linear,
    bn: MaskedBatchNorm,
}

impl Lbr {
    /// `inp` → `out` features under `p`.
    pub fn new(p: &nn::Path, inp: i64, out: i64) -> Self {
        Lbr { lin: nn::linear(p / "lin", inp, out, Default::default()), bn: MaskedBatchNorm::new(&(p / "bn"), out) }
    }

    /// The kind of its weights.
    pub fn kind(&self) -> Kind {
        self.lin.ws.kind()
    }

    /// The linear layer.
    pub fn linear(&self) -> &nn::Linear {
        &self.lin
    }

    /// `x [..., inp]`, `mask` over the leading dims.
    pub fn forward(&self, x: &Tensor, mask: &Tensor, train: bool) -> Tensor {
        self.normalise(&flops::linear(x, &self.lin), mask, train)
    }

    /// The batch norm and ReLU of [`Lbr::forward`] on `z`, the linear layer's output (computed
    /// otherwise, e.g. gathered: `EncoderStage`).
    pub fn normalise(&self, z: &Tensor, mask: &Tensor, train: bool) -> Tensor {
        if train && kernels::fused_batch_norm_applies(z) {
            // The kernel's own ReLU is bitwise `relu` after it; a replay of choices pins the ReLU.
            if choices::active() {
                return choices::relu(&self.bn.fused(z, mask, false));
            }
            return self.bn.fused(z, mask, true);
        }
        let mut y = self.bn.forward(z, mask, train);
        if train {
            return choices::relu(&y);
        }
        if grad_mode(&self.lin.ws) {
            return y.relu();
        }
        let _ = y.relu_();
        y
    }
}

/// Linear layer with spectral normalisation (Miyato et al. 2018): the weight is divided by its largest
/// singular value, estimated by one power iteration per training forward.
/// Variables: `weight`, `bias` (trainable), `u`, `v` (power-iteration buffers).
#[derive(Debug)]
pub struct SnLinear {
    weight: Tensor,
    bias: Tensor,
    u: Tensor,
    v: Tensor,
}

impl SnLinear {
    /// `inp` → `out` features under `p`.
    pub fn new(p: &nn::Path, inp: i64, out: i64) -> Self {
        let weight = p.var("weight", &[out, inp], nn::init::DEFAULT_KAIMING_UNIFORM);
        let bound = 1.0 / (inp as f64).sqrt();
        let bias = p.var("bias", &[out], nn::Init::Uniform { lo: -bound, up: bound });
        let mut u = p.zeros_no_train("u", &[out]);
        let mut v = p.zeros_no_train("v", &[inp]);
        tch::no_grad(|| {
            let ru = Tensor::randn([out], (Kind::Float, p.device()));
            u.copy_(&normalize(&ru));
            v.copy_(&normalize(&weight.detach().tr().mv(&u)));
        });
        SnLinear { weight, bias, u, v }
    }

    /// `x [.., inp]` → `[.., out]` with the normalised weight.
    pub fn forward(&self, x: &Tensor, train: bool) -> Tensor {
        let (u, v) = if train {
            tch::no_grad(|| {
                let w = self.weight.detach();
                let v = normalize(&w.tr().mv(&read_buffer(&self.u)));
                let u = normalize(&w.mv(&v));
                write_buffer(&self.v, v.shallow_clone());
                write_buffer(&self.u, u.shallow_clone());
                (u, v)
            })
        } else {
            (self.u.shallow_clone(), self.v.shallow_clone())
        };
        // The vectors just written (or held back by [`defer_buffer_writes`]): the same values.
        let sigma = u.dot(&self.weight.mv(&v));
        // (x·Wᵀ)/σ rather than x·(W/σ)ᵀ: the same value and gradient without a copy of W.
        flops::matmul(x, &self.weight.tr()) / sigma + &self.bias
    }
}

/// Whether autograd records ops now (grad mode on), read off a variable that requires a gradient:
/// the result of an op on it requires one only then. (A view would not do: views taken under
/// `no_grad` keep `requires_grad`.) One op on a `[c]` tensor.
fn grad_mode(var: &Tensor) -> bool {
    (var * 1.0).requires_grad()
}

thread_local! {
    /// The buffer writes held back on this thread by [`defer_buffer_writes`] (`None`: write now).
    static DEFERRED: RefCell<Option<Vec<(Tensor, Tensor)>>> = const { RefCell::new(None) };
}

/// Buffer writes of training forwards (batch-norm running statistics, spectral-norm vectors) held
/// back by [`defer_buffer_writes`]; [`BufferWrites::apply`] makes them, in their order.
#[derive(Debug, Default)]
#[must_use = "the held-back writes are lost unless applied"]
pub struct BufferWrites(Vec<(Tensor, Tensor)>);

impl BufferWrites {
    /// Copies every held-back value into its buffer, in the order the forward wrote them.
    pub fn apply(self) {
        tch::no_grad(|| {
            for (dst, value) in self.0 {
                dst.shallow_clone().copy_(&value);
            }
        });
    }

    /// How many writes are held.
    pub fn len(&self) -> usize {
        self.0.len()
    }

    /// Whether none is held.
    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }
}

/// Runs `f` (a training forward) on this thread with its buffer writes held back: while it runs,
/// another thread may run an inference forward of the same network, which reads the running
/// statistics and spectral-norm vectors as they were before `f` (the order of a learner that
/// runs the inference forward first). Within `f` a buffer written earlier reads back its new value,
/// so the values `f` computes, and those [`BufferWrites::apply`] writes afterwards, are bitwise
/// the ones of writing at once.
pub fn defer_buffer_writes<R>(f: impl FnOnce() -> R) -> (R, BufferWrites) {
    /// Puts the outer state back however `f` ends (a panic must not leave this thread deferring).
    struct Restore(Option<Vec<(Tensor, Tensor)>>);
    impl Drop for Restore {
        fn drop(&mut self) {
            let outer = self.0.take();
            DEFERRED.with(|d| d.replace(outer));
        }
    }
    let _restore = Restore(DEFERRED.with(|d| d.replace(Some(Vec::new()))));
    let r = f();
    let held = DEFERRED.with(|d| d.borrow_mut().take()).unwrap_or_default();
    (r, BufferWrites(held))
}

/// Writes `value` into the buffer `dst` now, or holds it back inside [`defer_buffer_writes`].
fn write_buffer(dst: &Tensor, value: Tensor) {
    let now = DEFERRED.with(|d| match d.borrow_mut().as_mut() {
        Some(held) => {
            held.push((dst.shallow_clone(), value));
            None
        }
        None => Some(value),
    });
    if let Some(value) = now {
        dst.shallow_clone().copy_(&value);
    }
}

/// The buffer `src` as this thread's forward sees it: the newest value held back for it, if any.
fn read_buffer(src: &Tensor) -> Tensor {
    let ptr = src.data_ptr();
    DEFERRED
        .with(|d| {
            d.borrow().as_ref().and_then(|held| {
                held.iter().rev().find(|(dst, _)| dst.data_ptr() == ptr).map(|(_, v)| v.shallow_clone())
            })
        })
        .unwrap_or_else(|| src.shallow_clone())
}

fn normalize(x: &Tensor) -> Tensor {
    x / x.norm().clamp_min(1e-12)
}

/// One decoder transformer: PCT's offset attention (Guo et al. 2021), generalised to cross
/// attention. Query rows come from `xq [B, m, u]`, keys and values from `kv [B, v, u]` (the same
/// tensor in self attention); the output `xq + ReLU(BN(W_t (xq − r)))` has the query's shape, with
/// `r` the attention's result by [`Attention`]:
///
/// - [`Attention::Offset`] (PCT): one shared query/key projection `W_qk` (u → u/4, no bias),
///   energy `E[i, j] = k_i · q_j` (unscaled) between key/value row i and query row j, softmax over
///   the queries j, then L1 normalisation over the keys i, `A[i, j] = S[i, j] / (1e-9 + Σ_i S[i, j])`,
///   and `r_j = Σ_i A[i, j] v_i` (PCT: `x_r = V·A`). In self attention this is exactly PCT's
///   `softmax(dim = -1)` then `att / (1e-9 + att.sum(dim = 1))`. In cross attention the
///   softmax runs over the decoder's query points (they compete for each key point, as in Slot
///   Attention, Locatello et al. 2020) and every query's weights over the key points sum to one.
///   Padding: padded queries get −∞ energy before the softmax (they take no share of a key's
///   mass), padded keys' rows are zeroed before the L1 sum (they never receive weight nor enter
///   a column's normaliser). Variables: `qk.weight`, `v.*`, `trans.*`.
/// - [`Attention::ScaledDot`]: `A = softmax_j(q_i · k_j / √a)` over real keys, `r = A·V`, separate
///   query and key projections. Variables: `q.weight`, `k.weight`, `v.*`, `trans.*`.
#[derive(Debug)]
pub struct Transformer {
    q: nn::Linear,
    k: Option<nn::Linear>,
    v: nn::Linear,
    trans: Lbr,
    scale: f64,
    kind: Attention,
}

/// Which attention the transformers use (`network.attention`).
pub use common::config::Attention;

impl Transformer {
    /// A transformer over `u` features under `p`.
    pub fn new(p: &nn::Path, u: i64, kind: Attention) -> Self {
        let a = (u / 4).max(1);
        let nobias = nn::LinearConfig { bias: false, ..Default::default() };
        let (q, k) = match kind {
            Attention::Offset => (nn::linear(p / "qk", u, a, nobias), None),
            Attention::ScaledDot => (nn::linear(p / "q", u, a, nobias), Some(nn::linear(p / "k", u, a, nobias))),
        };
        Transformer {
            q,
            k,
            v: nn::linear(p / "v", u, u, Default::default()),
            trans: Lbr::new(&(p / "trans"), u, u),
            scale: 1.0 / (a as f64).sqrt(),
            kind,
        }
    }

    /// `xq [B, m, u]` with `qmask [B, m]`, `kv [B, v, u]` with `kvmask [B, v]` → `[B, m, u]`.
    pub fn forward(&self, xq: &Tensor, qmask: &Tensor, kv: &Tensor, kvmask: &Tensor, train: bool) -> Tensor {
        let v = flops::linear(kv, &self.v);
        let r = match &self.k {
            None => {
                // [B, v, m]: rows key/value points i, columns query points j.
                let energy = flops::matmul(&flops::linear(kv, &self.q), &flops::linear(xq, &self.q).transpose(1, 2));
                flops::matmul(&offset_attention(&energy, kvmask, qmask).transpose(1, 2), &v)
            }
            Some(k) => {
                let energy =
                    flops::matmul(&flops::linear(xq, &self.q), &flops::linear(kv, k).transpose(1, 2)) * self.scale;
                let energy = energy.masked_fill(&kvmask.unsqueeze(1).eq(0.0), -1e9);
                flops::matmul(&energy.softmax(-1, energy.kind()), &v)
            }
        };
        let off = self.trans.forward(&(xq - r), qmask, train);
        (xq + off) * qmask.unsqueeze(-1)
    }

    /// Which attention this transformer uses.
    pub fn attention(&self) -> Attention {
        self.kind
    }
}

/// PCT's double normalisation of `energy [B, n_i, n_j]`: softmax over j (the last axis; columns
/// with `jmask` 0 get no mass), then L1 normalisation over i (rows with `imask` 0 are zeroed
/// first, so they neither receive weight nor enter the sums): `A / (1e-9 + Σ_i A)`.
pub fn offset_attention(energy: &Tensor, imask: &Tensor, jmask: &Tensor) -> Tensor {
    let kind = energy.kind();
    let att = energy.masked_fill(&jmask.unsqueeze(1).eq(0.0), -1e9).softmax(-1, kind);
    let att = att * imask.unsqueeze(-1).to_kind(kind);
    &att / (att.sum_dim_intlist(1, true, kind) + 1e-9)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rows(t: &Tensor) -> Vec<Vec<f64>> {
        let n = t.size()[2];
        let v: Vec<f64> = Vec::try_from(t.to_kind(Kind::Double).view([-1])).unwrap();
        v.chunks(n as usize).map(|r| r.to_vec()).collect()
    }

    /// PCT's normalisation by hand: S = row softmax of E, then A[i][j] = S[i][j] / (1e-9 + Σ_i S[i][j]).
    fn by_hand(e: &[Vec<f64>]) -> Vec<Vec<f64>> {
        let n = e.len();
        let s: Vec<Vec<f64>> = e
            .iter()
            .map(|r| {
                let z: f64 = r.iter().map(|x| x.exp()).sum();
                r.iter().map(|x| x.exp() / z).collect()
            })
            .collect();
        let col: Vec<f64> = (0..n).map(|j| (0..n).map(|i| s[i][j]).sum()).collect();
        (0..n).map(|i| (0..n).map(|j| s[i][j] / (1e-9 + col[j])).collect()).collect()
    }

    fn assert_close(a: &[Vec<f64>], b: &[Vec<f64>]) {
        for (ra, rb) in a.iter().zip(b) {
            for (x, y) in ra.iter().zip(rb) {
                assert!((x - y).abs() < 1e-6, "{a:?} vs {b:?}");
            }
        }
    }

    #[test]
    fn offset_attention_normalisation_matches_a_hand_computation_3x3() {
        let e = [vec![0.0, 1.0, 2.0], vec![1.0, 0.0, 1.0], vec![2.0, 1.0, 0.5]];
        let flat: Vec<f32> = e.iter().flatten().map(|&x| x as f32).collect();
        let energy = Tensor::from_slice(&flat).view([1, 3, 3]);
        let ones = Tensor::ones([1, 3], (Kind::Float, tch::Device::Cpu));
        let got = rows(&offset_attention(&energy, &ones, &ones));
        let want = by_hand(&e);
        assert_close(&got, &want);
        // The numbers themselves (first row): e^0, e^1, e^2 over their sum, then column sums.
        assert!((got[0][0] - 0.078_913_196).abs() < 1e-6 && (got[0][2] - 0.541_813_580).abs() < 1e-6, "{got:?}");
        // Every column sums to one (over i); rows need not.
        let column_sums: Vec<f64> = (0..3).map(|j| got.iter().map(|row| row[j]).sum()).collect();
        assert!(column_sums.iter().all(|s| (s - 1.0).abs() < 1e-6), "{column_sums:?}");
    }

    #[test]
    fn offset_attention_masks_padding_in_both_normalisations() {
        // Point 2 is padding: with i and j both masked, the result is the 2×2 problem, zero-padded.
        let e = [0.0f32, 1.0, 2.0, 1.0, 0.0, 1.0, 2.0, 1.0, 0.5];
        let energy = Tensor::from_slice(&e).view([1, 3, 3]);
        let mask = Tensor::from_slice(&[1.0f32, 1.0, 0.0]).view([1, 3]);
        let got = rows(&offset_attention(&energy, &mask, &mask));
        let small = by_hand(&[vec![0.0, 1.0], vec![1.0, 0.0]]);
        let want = [vec![small[0][0], small[0][1], 0.0], vec![small[1][0], small[1][1], 0.0], vec![0.0, 0.0, 0.0]];
        assert_close(&got, &want);
        // Huge energies on the padded entries change nothing.
        let wild = energy.copy();
        let _ = wild.narrow(1, 2, 1).fill_(50.0);
        let _ = wild.narrow(2, 2, 1).fill_(80.0);
        assert_close(&rows(&offset_attention(&wild, &mask, &mask)), &want);
    }

    /// Padded rows (garbage in them) never change the real rows' output, for both attentions,
    /// in self and cross attention: the result equals the transformer's on the real rows alone.
    #[test]
    fn transformer_output_ignores_padding_for_both_attentions() {
        for kind in [Attention::Offset, Attention::ScaledDot] {
            tch::manual_seed(7);
            let vs = nn::VarStore::new(tch::Device::Cpu);
            let t = Transformer::new(&vs.root(), 8, kind);
            let (m, v) = (3i64, 4i64);
            let xq = Tensor::randn([1, m + 2, 8], (Kind::Float, tch::Device::Cpu));
            let kv = Tensor::randn([1, v + 3, 8], (Kind::Float, tch::Device::Cpu)) * 3.0;
            let mask = |real: i64, pad: i64| {
                Tensor::cat(
                    &[
                        Tensor::ones([1, real], (Kind::Float, tch::Device::Cpu)),
                        Tensor::zeros([1, pad], (Kind::Float, tch::Device::Cpu)),
                    ],
                    1,
                )
            };
            let (qm, km) = (mask(m, 2), mask(v, 3));
            let (q0, k0) = (xq.narrow(1, 0, m), kv.narrow(1, 0, v));
            let (q1, k1) = (
                Tensor::ones([1, m], (Kind::Float, tch::Device::Cpu)),
                Tensor::ones([1, v], (Kind::Float, tch::Device::Cpu)),
            );
            let padded = t.forward(&xq, &qm, &kv, &km, false);
            let alone = t.forward(&q0, &q1, &k0, &k1, false);
            let diff = (padded.narrow(1, 0, m) - &alone).abs().max().double_value(&[]);
            assert!(diff < 1e-5, "{kind:?} cross attention: {diff}");
            assert_eq!(padded.narrow(1, m, 2).abs().max().double_value(&[]), 0.0, "{kind:?}: padded rows are zero");
            let padded = t.forward(&xq, &qm, &xq, &qm, false);
            let alone = t.forward(&q0, &q1, &q0, &q1, false);
            let diff = (padded.narrow(1, 0, m) - &alone).abs().max().double_value(&[]);
            assert!(diff < 1e-5, "{kind:?} self attention: {diff}");
            // Train mode too (the masked batch norm uses the real rows' statistics only).
            let padded = t.forward(&xq, &qm, &kv, &km, true);
            let alone = t.forward(&q0, &q1, &k0, &k1, true);
            let diff = (padded.narrow(1, 0, m) - &alone).abs().max().double_value(&[]);
            assert!(diff < 1e-5, "{kind:?} cross attention in training: {diff}");
        }
    }

    /// Buffer writes held back by `defer_buffer_writes` end bitwise where writing at once ends,
    /// also for a layer used twice in one forward (the second use reads the first's new value),
    /// and the buffers are untouched until `apply`.
    #[test]
    fn deferred_buffer_writes_end_where_writing_at_once_ends() {
        // Two copies of the same layers (copied, not re-drawn: other tests draw from libtorch's
        // generator on their threads meanwhile).
        let build = || {
            let vs = nn::VarStore::new(tch::Device::Cpu);
            let bn = MaskedBatchNorm::new(&(vs.root() / "bn"), 6);
            let sn = SnLinear::new(&(vs.root() / "sn"), 6, 4);
            (vs, bn, sn)
        };
        let x = Tensor::randn([3, 5, 6], (Kind::Float, tch::Device::Cpu));
        let mask = Tensor::ones([3, 5], (Kind::Float, tch::Device::Cpu));
        let forward = |bn: &MaskedBatchNorm, sn: &SnLinear| {
            let y = bn.forward(&x, &mask, true);
            let y = bn.forward(&(&y * 2.0 + 1.0), &mask, true);
            let z = sn.forward(&y, true);
            (y, sn.forward(&z.narrow(2, 0, 4).repeat([1, 1, 2]).narrow(2, 0, 6), true))
        };
        let bits = |vs: &nn::VarStore| -> Vec<(String, Vec<f32>)> {
            let mut v: Vec<(String, Vec<f32>)> = vs
                .variables()
                .into_iter()
                .map(|(k, t)| (k, Vec::<f32>::try_from(t.detach().reshape([-1])).unwrap()))
                .collect();
            v.sort_by(|a, b| a.0.cmp(&b.0));
            v
        };
        let (vs_now, bn, sn) = build();
        let (mut vs_held, bn_held, sn_held) = build();
        vs_held.copy(&vs_now).unwrap();
        let before = bits(&vs_held);
        let (y_now, out_now) = forward(&bn, &sn);
        let (bn, sn) = (bn_held, sn_held);
        let ((y_held, out_held), writes) = defer_buffer_writes(|| forward(&bn, &sn));
        assert_eq!(writes.len(), 8, "two batch-norm uses and two spectral-norm uses, two buffers each");
        assert_eq!(bits(&vs_held), before, "nothing written before apply");
        writes.apply();
        assert_eq!(bits(&vs_held), bits(&vs_now), "the buffers end bitwise the same");
        assert!(y_held.equal(&y_now) && out_held.equal(&out_now), "the outputs are bitwise the same");
        assert_ne!(bits(&vs_now), before, "the forward did write its buffers");
    }
}
