//! Hand-written kernels beside libtorch's ops, and which path the layers take.
//!
//! One so far: the training-mode masked batch norm (+ ReLU) as a single autograd function
//! (`nets/csrc/masked_batch_norm.cpp`, compiled by `nets/build.rs` against libtorch's headers): two
//! passes over the activations forward and two backward, its sums in f32 over 16 rows and in f64
//! above that, where the composite form of [`crate::layers::MaskedBatchNorm`] makes ~10 autograd
//! nodes forward and sums in f32. It covers f32
//! tensors on the CPU, on every thread unless told otherwise (the learner follows
//! `learner.fused_batch_norm`; supervised and discriminator training take the default); every
//! other case (f64, the reference; CUDA) takes the composite form, and [`with_batch_norm_path`]
//! with [`BatchNormPath::Composite`] forces that form on the CPU too. The kernel has an f64 twin
//! ([`BatchNormPath::FusedF64Too`]) so that the tests can check it is the composite function at f64
//! precision, through whole networks.

use std::cell::Cell;
use std::ffi::{CStr, c_char, c_int};
use std::thread::LocalKey;

use tch::{Device, Kind, Tensor};
use torch_sys::C_tensor;

// SAFETY (for the declaration): the signature is that of `pointseek_masked_bn_relu` in
// `nets/csrc/masked_batch_norm.cpp`; `C_tensor` is tch's handle, an `at::Tensor*`.
unsafe extern "C" {
    fn pointseek_masked_bn_relu(
        x: *const C_tensor,
        mask: *const C_tensor,
        weight: *const C_tensor,
        bias: *const C_tensor,
        eps: f64,
        relu: c_int,
        out: *mut *mut C_tensor,
        err: *mut c_char,
        err_len: usize,
    ) -> c_int;
}

/// Which form the training-mode batch norm takes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BatchNormPath {
    /// The fused kernel where it applies (f32 on the CPU), else the composite form.
    Fused,
    /// libtorch's ops only (the form every device and dtype has).
    Composite,
    /// The fused kernel on the CPU in f64 too (its f64 twin: for the tests that compare it with
    /// the composite form at f64 precision, where any difference but rounding would show).
    FusedF64Too,
}

thread_local! {
    static PATH: Cell<BatchNormPath> = const { Cell::new(BatchNormPath::Fused) };
}

/// The path this thread's training-mode batch norms take.
pub fn batch_norm_path() -> BatchNormPath {
    PATH.with(Cell::get)
}

/// Runs `f` with this thread's batch norms on `path`, then restores the previous one (also on a panic).
pub fn with_batch_norm_path<R>(path: BatchNormPath, f: impl FnOnce() -> R) -> R {
    with_set(&PATH, path, f)
}

/// Runs `f` with the thread-local `key` set to `value`, then restores the previous value (also on a
/// panic).
fn with_set<T: Copy + 'static, R>(key: &'static LocalKey<Cell<T>>, value: T, f: impl FnOnce() -> R) -> R {
    struct Restore<T: Copy + 'static>(&'static LocalKey<Cell<T>>, T);
    impl<T: Copy + 'static> Drop for Restore<T> {
        fn drop(&mut self) {
            self.0.with(|c| c.set(self.1));
        }
    }
    let _restore = Restore(key, key.with(|c| c.replace(value)));
    f()
}

thread_local! {
    static GATHER_PRODUCT: Cell<bool> = const { Cell::new(false) };
}

/// Whether this thread's encoder stages apply their first linear layer before the K-NN gather
/// ([`with_gather_product`]).
pub fn gather_product() -> bool {
    GATHER_PRODUCT.with(Cell::get)
}

/// Runs `f` with this thread's concatenate-and-halve encoder stages (Classif, Segm) gathering the
/// product (`on`) or the inputs, then restores the previous setting (also on a panic). Such a
/// stage's first layer is linear in `[F_j − F_i, F_i]`, so `W·[F_j − F_i, F_i] + b = (W_a F)_j +
/// ((W_b − W_a) F_i + b)`: the product is taken over the level's `v` points and gathered, instead
/// of over the `m·K ≥ v` neighbourhood rows, and the `[B, m, K, 2u]` input is never built. The same
/// function; other rounding. (EncDec's stages, on `F_j − F_i` alone, would compute `(W F)_j −
/// (W F)_i`, which cancels where neighbours are alike: it failed the f64 instrument, 2.8e-4 against
/// a bound of 2.8e-4 on one gradient, and they keep their inputs gathered.) Off by default: the
/// learner turns it on with `learner.gather_product`.
pub fn with_gather_product<R>(on: bool, f: impl FnOnce() -> R) -> R {
    with_set(&GATHER_PRODUCT, on, f)
}

/// Whether the fused batch norm takes `x` (of kind and device as given) on this thread.
pub fn fused_batch_norm_applies(x: &Tensor) -> bool {
    x.device() == Device::Cpu
        && match batch_norm_path() {
            BatchNormPath::Fused => x.kind() == Kind::Float,
            BatchNormPath::FusedF64Too => matches!(x.kind(), Kind::Float | Kind::Double),
            BatchNormPath::Composite => false,
        }
}

/// The training-mode masked batch norm of `x [rows, c]` (f32 or f64, CPU) over the rows where `mask`
/// (`[rows]`, any kind: non-zero = real) is set, with `weight`, `bias [c]`, then a ReLU when `relu`:
/// `(y, mean, biased variance)`, `y` differentiable in `x`, `weight` and `bias`.
pub fn masked_batch_norm(
    x: &Tensor,
    mask: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    eps: f64,
    relu: bool,
) -> Result<(Tensor, Tensor, Tensor), tch::TchError> {
    let x = x.f_contiguous()?;
    let mask = mask.f_ne(0)?.f_contiguous()?;
    let mut out: [*mut C_tensor; 3] = [std::ptr::null_mut(); 3];
    let mut err = [0 as c_char; 512];
    // SAFETY: every pointer is a live tensor handle borrowed for the call (the contiguous copies
    // above live to its end); the kernel checks shapes, kinds and devices, writes three new handles to
    // `out` on success, and a NUL-terminated message of at most `err.len()` bytes otherwise.
    let rc = unsafe {
        pointseek_masked_bn_relu(
            x.as_ptr(),
            mask.as_ptr(),
            weight.as_ptr(),
            bias.as_ptr(),
            eps,
            c_int::from(relu),
            out.as_mut_ptr(),
            err.as_mut_ptr(),
            err.len(),
        )
    };
    if rc != 0 {
        // SAFETY: the kernel wrote a NUL-terminated string into `err`.
        let msg = unsafe { CStr::from_ptr(err.as_ptr()) }.to_string_lossy().into_owned();
        return Err(tch::TchError::Torch(format!("the fused masked batch norm: {msg}")));
    }
    // SAFETY: on success each handle is a new tensor this side now owns (freed by `Tensor`'s drop).
    let [y, mean, var] = out.map(|p| unsafe { Tensor::from_ptr(p) });
    Ok((y, mean, var))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The composite masked batch norm (+ ReLU) in f64, as `layers` computes it.
    fn composite(x: &Tensor, mask: &Tensor, w: &Tensor, b: &Tensor, relu: bool) -> Tensor {
        let m = mask.reshape([-1, 1]).to_kind(Kind::Double);
        let cnt = m.sum(Kind::Double).clamp_min(1.0);
        let mean = (x * &m).sum_dim_intlist(0, false, Kind::Double) / &cnt;
        let var = ((x - &mean).square() * &m).sum_dim_intlist(0, false, Kind::Double) / &cnt;
        let y = (x - mean) * (var + 1e-5).rsqrt() * w + b;
        if relu { y.relu() } else { y }
    }

    fn max_rel(a: &Tensor, b: &Tensor) -> f64 {
        let (a, b) = (a.to_kind(Kind::Double), b.to_kind(Kind::Double));
        (&a - &b).abs().max().double_value(&[]) / b.abs().max().double_value(&[]).max(1e-30)
    }

    /// Forward, the running statistics and every gradient of the fused kernel against the composite
    /// form in f64, with padded rows, an offset far from 0 (the one-pass variance's trap), a gradient
    /// reaching the padded rows too, with and without the ReLU, and a mask with no real row.
    #[test]
    fn the_fused_batch_norm_is_the_composite_one_to_f32_rounding() {
        tch::manual_seed(7);
        for &(rows, c, relu, real_every) in
            &[(1000, 16, true, 3), (1000, 16, false, 1), (37, 5, true, 2), (513, 64, false, 7), (4, 3, true, 0)]
        {
            let x64 = Tensor::randn([rows, c], (Kind::Double, Device::Cpu)) * 3.0 + 200.0;
            let mask: Vec<f32> =
                (0..rows).map(|r| if real_every > 0 && r % real_every == 0 { 1.0 } else { 0.0 }).collect();
            let mask = Tensor::from_slice(&mask);
            let w64 = Tensor::randn([c], (Kind::Double, Device::Cpu)) + 1.0;
            let b64 = Tensor::randn([c], (Kind::Double, Device::Cpu));
            let g64 = Tensor::randn([rows, c], (Kind::Double, Device::Cpu));
            let leaf = |t: &Tensor| t.detach().copy().set_requires_grad(true);
            let (x, w, b) = (leaf(&x64), leaf(&w64), leaf(&b64));
            let y64 = composite(&x, &mask, &w, &b, relu);
            (&y64 * &g64).sum(Kind::Double).backward();
            let (x32, w32, b32) =
                (leaf(&x64.to_kind(Kind::Float)), leaf(&w64.to_kind(Kind::Float)), leaf(&b64.to_kind(Kind::Float)));
            let (y32, mean, var) = masked_batch_norm(&x32, &mask, &w32, &b32, 1e-5, relu).expect("kernel");
            (&y32 * g64.to_kind(Kind::Float)).sum(Kind::Float).backward();
            let case = format!("rows {rows}, c {c}, relu {relu}, every {real_every}");
            assert!(max_rel(&y32, &y64) < 1e-5, "{case}: y {:.2e}", max_rel(&y32, &y64));
            let m = mask.reshape([-1, 1]).to_kind(Kind::Double);
            let n = m.sum(Kind::Double).clamp_min(1.0);
            let mean64 = (&x64 * &m).sum_dim_intlist(0, false, Kind::Double) / &n;
            let var64 = ((&x64 - &mean64).square() * &m).sum_dim_intlist(0, false, Kind::Double) / &n;
            assert!(max_rel(&mean, &mean64) < 1e-6, "{case}: mean");
            if real_every > 0 {
                assert!(max_rel(&var, &var64) < 1e-5, "{case}: var {:.2e}", max_rel(&var, &var64));
            }
            for (name, g32, g64) in
                [("x", x32.grad(), x.grad()), ("w", w32.grad(), w.grad()), ("b", b32.grad(), b.grad())]
            {
                let e = max_rel(&g32, &g64);
                assert!(e < 1e-4, "{case}: the gradient of {name} is {e:.2e} from the f64 composite one");
            }
        }
    }

    /// The kernel's own ReLU is bitwise a `relu` after the kernel without it, forward and backward
    /// (`layers::Lbr` takes the second form when a replay of choices pins the ReLU).
    #[test]
    fn the_fused_relu_is_bitwise_relu_after_the_kernel() {
        tch::manual_seed(9);
        let o = (Kind::Float, Device::Cpu);
        let x = Tensor::randn([300, 7], o);
        let mask = Tensor::from_slice(&(0..300).map(|r| f32::from(r % 5 != 0)).collect::<Vec<_>>());
        let (w, b, g) = (Tensor::randn([7], o), Tensor::randn([7], o), Tensor::randn([300, 7], o));
        let run = |fused_relu: bool| {
            let leaf = |t: &Tensor| t.detach().copy().set_requires_grad(true);
            let (x, w, b) = (leaf(&x), leaf(&w), leaf(&b));
            let y = masked_batch_norm(&x, &mask, &w, &b, 1e-5, fused_relu).expect("kernel").0;
            let y = if fused_relu { y } else { y.relu() };
            (&y * &g).sum(Kind::Float).backward();
            [y.detach(), x.grad(), w.grad(), b.grad()]
        };
        for (a, b) in run(true).iter().zip(run(false).iter()) {
            assert!(a.equal(b), "the fused ReLU differs from relu after the kernel");
        }
    }

    #[test]
    fn the_fused_batch_norm_refuses_what_it_does_not_cover() {
        let x = Tensor::zeros([4, 3], (Kind::Double, Device::Cpu));
        let (w, b) = (Tensor::ones([3], (Kind::Float, Device::Cpu)), Tensor::zeros([3], (Kind::Float, Device::Cpu)));
        let mask = Tensor::ones([4], (Kind::Float, Device::Cpu));
        let err = masked_batch_norm(&x, &mask, &w, &b, 1e-5, true).expect_err("weights of another kind");
        assert!(err.to_string().contains("weight and bias must be"), "{err}");
        let err = masked_batch_norm(&x.to_kind(Kind::Half), &mask, &w, &b, 1e-5, true).expect_err("f16");
        assert!(err.to_string().contains("f32 (or f64) CPU tensor"), "{err}");
        assert!(!fused_batch_norm_applies(&x));
        assert!(with_batch_norm_path(BatchNormPath::FusedF64Too, || fused_batch_norm_applies(&x)));
        assert_eq!(with_batch_norm_path(BatchNormPath::Composite, batch_norm_path), BatchNormPath::Composite);
        assert_eq!(batch_norm_path(), BatchNormPath::Fused);
    }
}
