//! The optimizer beside the layers it trains, and the device a process trains on: Adam with gradient-norm clipping, whose state (moments and step count) is plain tensors, so that a
//! checkpoint holds it and a resume continues bit for bit. (tch's `nn::Adam` keeps its state inside
//! libtorch, out of reach of our checkpoints.)

use common::config::{self, Config};
use tch::{Device, Tensor, nn::VarStore};

/// `learner.device = "cuda"` on a machine where libtorch sees no CUDA device.
#[derive(Debug, thiserror::Error)]
#[error("learner.device = \"cuda\" but CUDA is not available")]
pub struct NoCuda;

/// The device `learner.device` names (`auto`: CUDA when libtorch sees one, else the CPU); the
/// learner, the supervised trainers and the inference service train or run on it.
pub fn device(cfg: &Config) -> Result<Device, NoCuda> {
    match cfg.learner.device {
        config::Device::Cpu => Ok(Device::Cpu),
        config::Device::Auto => Ok(Device::cuda_if_available()),
        config::Device::Cuda if tch::Cuda::is_available() => Ok(Device::Cuda(0)),
        config::Device::Cuda => Err(NoCuda),
    }
}

/// Adam's hyper-parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdamConfig {
    /// Learning rate.
    pub lr: f64,
    /// First-moment decay.
    pub beta1: f64,
    /// Second-moment decay.
    pub beta2: f64,
    /// Denominator epsilon (paper: 1e-4).
    pub eps: f64,
    /// Clip the global gradient norm to this value before the step (paper: 1.5); None: no clipping.
    pub clip_norm: Option<f64>,
}

/// Adam over the trainable variables of a [`VarStore`], in the store's (sorted) name order.
pub struct Adam {
    cfg: AdamConfig,
    names: Vec<String>,
    params: Vec<Tensor>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    step: i64,
}

impl Adam {
    /// An optimizer for every trainable variable of `vs`, with zeroed moments.
    pub fn new(vs: &VarStore, cfg: AdamConfig) -> Adam {
        let mut vars: Vec<(String, Tensor)> = vs.variables().into_iter().filter(|(_, t)| t.requires_grad()).collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        let (names, params): (Vec<_>, Vec<_>) = vars.into_iter().unzip();
        let m = params.iter().map(|p| p.zeros_like()).collect();
        let v = params.iter().map(|p| p.zeros_like()).collect();
        Adam { cfg, names, params, m, v, step: 0 }
    }

    /// Converts the moments to `kind` (the parameters follow their `VarStore`: `VarStore::double`).
    pub fn set_kind(&mut self, kind: tch::Kind) {
        for t in self.m.iter_mut().chain(self.v.iter_mut()) {
            *t = t.to_kind(kind);
        }
    }

    /// Sets the learning rate of the next steps (a schedule's current value).
    pub fn set_lr(&mut self, lr: f64) {
        self.cfg.lr = lr;
    }

    /// Updates taken so far.
    pub fn steps(&self) -> i64 {
        self.step
    }

    /// Zeroes the gradients of every parameter.
    pub fn zero_grad(&mut self) {
        for p in &mut self.params {
            let mut g = p.grad();
            if g.defined() {
                let _ = g.detach_().zero_();
            }
        }
    }

    /// Clips the gradients and takes one Adam step; returns the gradient norm before clipping, a
    /// 0-d tensor on the parameters' device. Nothing here reads a value back to the host (a device
    /// synchronisation): the clip decision is a `where` on the device, so the step can be queued
    /// (or captured) whole; the caller reads the norm when it needs it.
    pub fn step(&mut self) -> Tensor {
        let _guard = tch::no_grad_guard();
        let grads: Vec<Tensor> = self
            .params
            .iter()
            .map(|p| {
                let g = p.grad();
                if g.defined() { g } else { p.zeros_like() }
            })
            .collect();
        let norm = grads
            .iter()
            .map(|g| g.square().sum(g.kind()))
            .fold(
                Tensor::from(0f32).to_device(self.params.first().map(|p| p.device()).unwrap_or(tch::Device::Cpu)),
                |a, b| a + b,
            )
            .sqrt();
        // The scale in f64 from the norm in f64, as the host computed it: `c / (norm + 1e-6)` when
        // the norm exceeds `c`, else exactly 1 (multiplying a gradient by it rounds as multiplying
        // by the same f64 scalar did).
        let scale = match self.cfg.clip_norm {
            Some(c) => {
                let n = norm.to_kind(tch::Kind::Double);
                let clipped = n.ones_like() * c / (&n + 1e-6);
                clipped.where_self(&n.gt(c), &n.ones_like())
            }
            None => Tensor::from(1f64).to_device(norm.device()),
        };
        self.step += 1;
        let (b1, b2) = (self.cfg.beta1, self.cfg.beta2);
        let bc1 = 1.0 - b1.powi(self.step as i32);
        let bc2 = 1.0 - b2.powi(self.step as i32);
        for (((p, m), v), g) in self.params.iter_mut().zip(&mut self.m).zip(&mut self.v).zip(&grads) {
            let g = g * &scale;
            let _ = m.g_mul_scalar_(b1).g_add_(&(&g * (1.0 - b1)));
            let _ = v.g_mul_scalar_(b2).g_add_(&(g.square() * (1.0 - b2)));
            let denom = (&*v / bc2).sqrt() + self.cfg.eps;
            let update = (&*m / bc1) / denom * self.cfg.lr;
            let _ = p.g_sub_(&update);
        }
        norm
    }

    /// The state as named tensors (`m.<var>`, `v.<var>`, `step`), for checkpoints.
    pub fn state(&self) -> Vec<(String, Tensor)> {
        let mut out = Vec::with_capacity(2 * self.names.len() + 1);
        for (i, n) in self.names.iter().enumerate() {
            out.push((format!("m.{n}"), self.m[i].shallow_clone()));
            out.push((format!("v.{n}"), self.v[i].shallow_clone()));
        }
        out.push(("step".into(), Tensor::from(self.step)));
        out
    }

    /// Restores a state written by [`Adam::state`]; every moment must be present with its shape.
    pub fn load_state(&mut self, state: &[(String, Tensor)]) -> Result<(), String> {
        let find = |k: &str| state.iter().find(|(n, _)| n == k).map(|(_, t)| t);
        let _guard = tch::no_grad_guard();
        for (i, n) in self.names.iter().enumerate() {
            for (slot, key) in [(&mut self.m[i], format!("m.{n}")), (&mut self.v[i], format!("v.{n}"))] {
                let t = find(&key).ok_or_else(|| format!("optimizer state lacks {key}"))?;
                if t.size() != slot.size() {
                    return Err(format!("optimizer state {key} has shape {:?}, expected {:?}", t.size(), slot.size()));
                }
                slot.copy_(t);
            }
        }
        self.step = find("step").ok_or("optimizer state lacks step")?.int64_value(&[]);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, Kind, nn, nn::Module};

    /// The clip decision and scale on the device give bit for bit the step the host computed
    /// (the norm read as f64, `c / (norm + 1e-6)` when it exceeds `c`, the gradient multiplied by
    /// that f64 scalar), clipped and not, including a norm within 1e-6 above `c`.
    #[test]
    fn the_clip_on_the_device_rounds_as_the_host_did() {
        let _torch = crate::torch_test_lock();
        tch::manual_seed(7);
        let g0 = Tensor::randn([37], (Kind::Float, Device::Cpu));
        let n0 = g0.square().sum(Kind::Float).sqrt().double_value(&[]);
        let cs = (1..=64).map(|k| n0 * k as f64 / 67.0).chain([n0 - 5e-7, n0 * 2.0]);
        for c in cs {
            let vs = VarStore::new(Device::Cpu);
            let x = vs.root().var_copy("x", &(Tensor::randn([37], (Kind::Float, Device::Cpu)) * 0.1));
            let start = x.detach().copy();
            let cfg = AdamConfig { lr: 0.01, beta1: 0.9, beta2: 0.999, eps: 1e-8, clip_norm: Some(c) };
            let mut opt = Adam::new(&vs, cfg);
            opt.zero_grad();
            (&x * &g0).sum(Kind::Float).backward();
            let norm = opt.step();
            // The host's step, as this optimizer computed it before the clip moved to the device.
            let host_norm = x.grad().square().sum(Kind::Float).sqrt().double_value(&[]);
            let scale = if host_norm > c { c / (host_norm + 1e-6) } else { 1.0 };
            let g = x.grad() * scale;
            let m = (&g * (1.0 - 0.9)).zeros_like() * 0.9 + &g * (1.0 - 0.9);
            let v = (g.square() * (1.0 - 0.999)).zeros_like() * 0.999 + g.square() * (1.0 - 0.999);
            let denom = (&v / (1.0 - 0.999f64)).sqrt() + 1e-8;
            let want = &start - (&m / (1.0 - 0.9f64)) / denom * 0.01;
            assert_eq!(norm.double_value(&[]), host_norm);
            let (got, want): (Vec<f32>, Vec<f32>) = (Vec::try_from(&x).unwrap(), Vec::try_from(&want).unwrap());
            let bits = |v: &[f32]| v.iter().map(|e| e.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&got), bits(&want), "clip {c} against the norm {host_norm}: parameters");
            // The first step moves each entry by about lr whatever the scale; the moments hold it.
            for (ours, host, what) in [(&opt.m[0], &m, "first moment"), (&opt.v[0], &v, "second moment")] {
                let (a, b): (Vec<f32>, Vec<f32>) = (Vec::try_from(ours).unwrap(), Vec::try_from(host).unwrap());
                assert_eq!(bits(&a), bits(&b), "clip {c} against the norm {host_norm}: {what}");
            }
        }
    }

    #[test]
    fn first_step_moves_by_lr_and_reports_the_unclipped_norm() {
        let _torch = crate::torch_test_lock();
        // One parameter vector, loss = Σ (x - 3)²: grad = -6 per element, norm 12.
        let vs = VarStore::new(Device::Cpu);
        let x = vs.root().zeros("x", &[4]);
        let mut opt = Adam::new(&vs, AdamConfig { lr: 0.1, beta1: 0.9, beta2: 0.999, eps: 1e-8, clip_norm: Some(1.0) });
        let loss = (&x - 3.0).square().sum(Kind::Float);
        opt.zero_grad();
        loss.backward();
        let norm = opt.step().double_value(&[]);
        assert!((norm - 12.0).abs() < 1e-4, "the reported norm is the unclipped one, got {norm}");
        // Adam's first step moves each coordinate by lr·sign(g), clipped or not (scale-invariant).
        let v: Vec<f32> = Vec::try_from(&x).unwrap();
        assert!(v.iter().all(|e| (e - 0.1).abs() < 1e-5), "{v:?}");
        assert_eq!(opt.steps(), 1);
    }

    /// Trains the same two-layer net from the same initial weights with this Adam and with
    /// libtorch's (`tch::nn::Adam`, gradients clipped with `clip_grad_norm` as torch's
    /// `clip_grad_norm_`), on the same batches; returns both nets' final weights.
    fn train_both(clip: Option<f64>, steps: usize) -> (Vec<f32>, Vec<f32>) {
        use tch::nn::OptimizerConfig;
        let (lr, eps) = (3e-2, 1e-4);
        tch::manual_seed(11);
        let ours_vs = VarStore::new(Device::Cpu);
        let build =
            |vs: &VarStore| {
                nn::seq()
                    .add(nn::linear(vs.root() / "a", 3, 8, Default::default()))
                    .add_fn(|x| x.tanh())
                    .add(nn::linear(vs.root() / "b", 8, 2, Default::default()))
            };
        let ours_net = build(&ours_vs);
        let mut torch_vs = VarStore::new(Device::Cpu);
        let torch_net = build(&torch_vs);
        torch_vs.copy(&ours_vs).unwrap();
        let mut ours = Adam::new(&ours_vs, AdamConfig { lr, beta1: 0.9, beta2: 0.999, eps, clip_norm: clip });
        let mut torch =
            nn::Adam { beta1: 0.9, beta2: 0.999, wd: 0.0, eps, amsgrad: false }.build(&torch_vs, lr).unwrap();
        for k in 0..steps {
            // Batches of growing scale, so that the clipped run clips on some steps and not others.
            let xs = (Tensor::arange(24, (Kind::Float, Device::Cpu)).view([8, 3]) / 10.0 - 1.0) * (1.0 + k as f64);
            let target = xs.sum_dim_intlist(1, true, Kind::Float).sin().repeat([1, 2]);
            ours.zero_grad();
            (ours_net.forward(&xs) - &target).square().mean(Kind::Float).backward();
            let _ = ours.step();
            torch.zero_grad();
            (torch_net.forward(&xs) - &target).square().mean(Kind::Float).backward();
            if let Some(c) = clip {
                torch.clip_grad_norm(c);
            }
            torch.step();
        }
        let flat = |vs: &VarStore| {
            let mut v = vs.variables().into_iter().collect::<Vec<_>>();
            v.sort_by(|a, b| a.0.cmp(&b.0));
            v.iter().flat_map(|(_, t)| Vec::<f32>::try_from(t.view([-1])).unwrap()).collect::<Vec<f32>>()
        };
        (flat(&ours_vs), flat(&torch_vs))
    }

    #[test]
    fn matches_torch_adam_with_and_without_clipping() {
        let _torch = crate::torch_test_lock();
        for clip in [None, Some(0.5)] {
            let (ours, torch) = train_both(clip, 25);
            assert_eq!(ours.len(), torch.len());
            let max_diff = ours.iter().zip(&torch).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
            assert!(max_diff < 1e-5, "clip {clip:?}: weights differ from tch::nn::Adam's by up to {max_diff}");
        }
        // The comparison can fail: with and without clipping the weights end up far apart.
        let (clipped, _) = train_both(Some(0.5), 25);
        let (free, _) = train_both(None, 25);
        let apart = clipped.iter().zip(&free).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
        assert!(apart > 1e-3, "clipping made no difference ({apart})");
    }

    #[test]
    fn state_round_trip_continues_identically() {
        let _torch = crate::torch_test_lock();
        let cfg = AdamConfig { lr: 1e-2, beta1: 0.9, beta2: 0.999, eps: 1e-4, clip_norm: Some(1.5) };
        let xs = Tensor::arange(24, (Kind::Float, Device::Cpu)).view([8, 3]) / 10.0;
        let train = |net: &nn::Linear, opt: &mut Adam, steps: usize| {
            for _ in 0..steps {
                opt.zero_grad();
                net.forward(&xs).square().mean(Kind::Float).backward();
                let _ = opt.step();
            }
        };
        tch::manual_seed(7);
        let vs = VarStore::new(Device::Cpu);
        let net = nn::linear(vs.root() / "l", 3, 2, Default::default());
        let mut opt = Adam::new(&vs, cfg);
        train(&net, &mut opt, 4);
        // Resume: a fresh store and optimizer, loaded from copies of the saved tensors.
        let state: Vec<(String, Tensor)> = opt.state().into_iter().map(|(k, t)| (k, t.copy())).collect();
        let mut vs2 = VarStore::new(Device::Cpu);
        let net2 = nn::linear(vs2.root() / "l", 3, 2, Default::default());
        vs2.copy(&vs).unwrap();
        let mut opt2 = Adam::new(&vs2, cfg);
        opt2.load_state(&state).unwrap();
        assert_eq!(opt2.steps(), 4);
        train(&net, &mut opt, 6);
        train(&net2, &mut opt2, 6);
        let a: Vec<f32> = Vec::try_from(net.ws.view([-1])).unwrap();
        let b: Vec<f32> = Vec::try_from(net2.ws.view([-1])).unwrap();
        assert_eq!(a, b, "the resumed run continues bit for bit");
        // A state with a missing or misshapen moment is refused.
        assert!(opt2.load_state(&state[1..]).is_err());
    }
}
