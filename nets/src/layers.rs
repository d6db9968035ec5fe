//! Building blocks: masked batch norm, linear + batch norm + ReLU, spectrally normalised linear layer,
//! and the (cross-)attention transformer of the decoder.

use tch::{Kind, Tensor, nn};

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
        let c = *x.size().last().expect("non-scalar");
        let (mean, var) = if train {
            let xf = x.reshape([-1, c]);
            let w = mask.reshape([-1, 1]).to_kind(Kind::Float);
            let cnt = w.sum(Kind::Float).clamp_min(1.0);
            let mean = (&xf * &w).sum_dim_intlist(0, false, Kind::Float) / &cnt;
            let var = ((&xf - &mean).square() * &w).sum_dim_intlist(0, false, Kind::Float) / &cnt;
            tch::no_grad(|| {
                let mut rm = self.running_mean.shallow_clone();
                let mut rv = self.running_var.shallow_clone();
                let m = self.momentum;
                rm.copy_(&(&self.running_mean * (1.0 - m) + mean.detach() * m));
                rv.copy_(&(&self.running_var * (1.0 - m) + var.detach() * m));
            });
            (mean, var)
        } else {
            (self.running_mean.shallow_clone(), self.running_var.shallow_clone())
        };
        (x - mean) * (var + self.eps).rsqrt() * &self.weight + &self.bias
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

    /// `x [..., inp]`, `mask` over the leading dims.
    pub fn forward(&self, x: &Tensor, mask: &Tensor, train: bool) -> Tensor {
        self.bn.forward(&x.apply(&self.lin), mask, train).relu()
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
        if train {
            tch::no_grad(|| {
                let w = self.weight.detach();
                let v = normalize(&w.tr().mv(&self.u));
                let u = normalize(&w.mv(&v));
                self.v.shallow_clone().copy_(&v);
                self.u.shallow_clone().copy_(&u);
            });
        }
        let sigma = self.u.dot(&self.weight.mv(&self.v));
        // (x·Wᵀ)/σ rather than x·(W/σ)ᵀ: the same value and gradient without a copy of W.
        x.matmul(&self.weight.tr()) / sigma + &self.bias
    }
}

fn normalize(x: &Tensor) -> Tensor {
    x / x.norm().clamp_min(1e-12)
}

/// One decoder transformer: offset attention after PCT (Guo et al. 2021), generalised to cross
/// attention. Query rows come from `xq [B, m, u]`, keys and values from `kv [B, v, u]`:
/// `A = softmax_j(q_i·k_j / √a)` over real keys `j`, `r = A·V`, output `xq + ReLU(BN(W_t (xq − r)))`,
/// which has the query's shape. Variables: `q.weight`, `k.weight` (u → u/4, no bias),
/// `v.weight`, `v.bias`, `trans.lin.*`, `trans.bn.*`.
#[derive(Debug)]
pub struct Transformer {
    q: nn::Linear,
    k: nn::Linear,
    v: nn::Linear,
    trans: Lbr,
    scale: f64,
}

impl Transformer {
    /// A transformer over `u` features under `p`.
    pub fn new(p: &nn::Path, u: i64) -> Self {
        let a = (u / 4).max(1);
        let nobias = nn::LinearConfig { bias: false, ..Default::default() };
        Transformer {
            q: nn::linear(p / "q", u, a, nobias),
            k: nn::linear(p / "k", u, a, nobias),
            v: nn::linear(p / "v", u, u, Default::default()),
            trans: Lbr::new(&(p / "trans"), u, u),
            scale: 1.0 / (a as f64).sqrt(),
        }
    }

    /// `xq [B, m, u]` with `qmask [B, m]`, `kv [B, v, u]` with `kvmask [B, v]` → `[B, m, u]`.
    pub fn forward(&self, xq: &Tensor, qmask: &Tensor, kv: &Tensor, kvmask: &Tensor, train: bool) -> Tensor {
        let q = xq.apply(&self.q);
        let k = kv.apply(&self.k);
        let v = kv.apply(&self.v);
        let energy = q.matmul(&k.transpose(1, 2)) * self.scale;
        let energy = energy.masked_fill(&kvmask.unsqueeze(1).eq(0.0), -1e9);
        let att = energy.softmax(-1, Kind::Float);
        let r = att.matmul(&v);
        let off = self.trans.forward(&(xq - r), qmask, train);
        (xq + off) * qmask.unsqueeze(-1)
    }
}
