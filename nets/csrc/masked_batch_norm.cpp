// The training-mode masked batch norm (+ ReLU) as one autograd function: nets::layers::MaskedBatchNorm's
// fused kernel for f32 tensors on the CPU.
//
// The composite form (nets/src/layers.rs) makes ~10 passes over the activations forward and more
// backward, each an autograd node. This makes two passes each way:
//
//   forward   pass 1  per channel, over the real rows: the sum and the sum of squares of x - x0
//                     (x0 = the first real row, so the one-pass variance does not cancel); mean,
//                     biased variance, rstd = 1 / sqrt(var + eps) in f64
//             pass 2  y = max(0, (x - mean) * scale + bias) (no max when `relu` is off), scale =
//                     rstd * weight
//   backward  pass 1  over every row (padded rows too: their outputs are (x - mean) * scale + bias
//                     like any other, so whatever gradient reaches them counts): g' = g where y > 0
//                     (ReLU), A = sum g', B = sum g' * xhat, xhat = (x - mean) * rstd
//             pass 2  dx = rstd * weight * (g' - [real] (A + xhat B) / n); dweight = B, dbias = A
//
// Sums: in f32 over 16 rows, those in f64 over a block of 256 rows, the blocks' in block order (so
// the result does not depend on the thread count); elementwise work in f32, vectorised over the
// channels. Mean and variance come back as two more (non-differentiable) outputs for the running
// statistics.

#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <torch/csrc/autograd/custom_function.h>

#include <algorithm>
#include <cmath>
#include <cstring>
#include <vector>

namespace {

using torch::autograd::AutogradContext;
using torch::autograd::variable_list;

constexpr int64_t BLOCK = 256;  // rows per partial sum (parallel work unit)
constexpr int64_t SUB = 16;     // rows summed in f32 before the sum goes into f64

// The hot loops, compiled for AVX2 + FMA and for the baseline (the loader picks one: GCC/Clang
// function multiversioning), vectorised over the channels.
#if defined(__x86_64__) && defined(__GNUC__)
#define POINTSEEK_CLONES __attribute__((target_clones("arch=x86-64-v3", "default")))
#else
#define POINTSEEK_CLONES
#endif
#define POINTSEEK_INLINE __attribute__((always_inline)) inline

// Rows [r0, r1) of x [., c]: into s1, s2 (f64) the sums over real rows of d = x - x0 and d^2, and
// the count into *count. Sums of SUB rows are taken in f32 (d is centred: no cancellation).
template <typename T>
POINTSEEK_INLINE void stats_rows(const T* __restrict x, const bool* __restrict mask, int64_t c, int64_t r0,
                                 int64_t r1, const T* __restrict x0, T* __restrict a1, T* __restrict a2,
                                 double* __restrict s1, double* __restrict s2, double* count) {
  for (int64_t q = r0; q < r1; q += SUB) {
    const int64_t qe = std::min(r1, q + SUB);
    for (int64_t j = 0; j < c; ++j) a1[j] = a2[j] = T(0);
    int64_t real = 0;
    for (int64_t r = q; r < qe; ++r) {
      if (!mask[r]) continue;
      ++real;
      const T* __restrict row = x + r * c;
      for (int64_t j = 0; j < c; ++j) {
        const T d = row[j] - x0[j];
        a1[j] += d;
        a2[j] += d * d;
      }
    }
    if (real == 0) continue;
    *count += static_cast<double>(real);
    for (int64_t j = 0; j < c; ++j) {
      s1[j] += a1[j];
      s2[j] += a2[j];
    }
  }
}

// y = (x - mean) * scale + bias, then max(0, .) when relu.
template <typename T>
POINTSEEK_INLINE void output_rows(const T* __restrict x, T* __restrict y, int64_t c, int64_t r0, int64_t r1,
                                  const T* __restrict mean, const T* __restrict scale,
                                  const T* __restrict bias, bool relu) {
  for (int64_t r = r0; r < r1; ++r) {
    const T* __restrict row = x + r * c;
    T* __restrict out = y + r * c;
    if (relu) {
      for (int64_t j = 0; j < c; ++j) out[j] = std::max((row[j] - mean[j]) * scale[j] + bias[j], T(0));
    } else {
      for (int64_t j = 0; j < c; ++j) out[j] = (row[j] - mean[j]) * scale[j] + bias[j];
    }
  }
}

// Over rows [r0, r1), every row: A += g', B += g' * xhat, g' = g where y > 0 (relu) else g.
template <typename T>
POINTSEEK_INLINE void grad_sum_rows(const T* __restrict g, const T* __restrict x, const T* __restrict y,
                                    int64_t c, int64_t r0, int64_t r1, const T* __restrict mean,
                                    const T* __restrict rstd, bool relu, T* __restrict a1,
                                    T* __restrict a2, double* __restrict sa, double* __restrict sb) {
  for (int64_t q = r0; q < r1; q += SUB) {
    const int64_t qe = std::min(r1, q + SUB);
    for (int64_t j = 0; j < c; ++j) a1[j] = a2[j] = T(0);
    for (int64_t r = q; r < qe; ++r) {
      const T* __restrict gr = g + r * c;
      const T* __restrict xr = x + r * c;
      const T* __restrict yr = y + r * c;
      for (int64_t j = 0; j < c; ++j) {
        const T gj = (relu && !(yr[j] > T(0))) ? T(0) : gr[j];
        a1[j] += gj;
        a2[j] += gj * ((xr[j] - mean[j]) * rstd[j]);
      }
    }
    for (int64_t j = 0; j < c; ++j) {
      sa[j] += a1[j];
      sb[j] += a2[j];
    }
  }
}

// dx = k * (g' - [real] (a + xhat * b)).
template <typename T>
POINTSEEK_INLINE void dx_rows(const T* __restrict g, const T* __restrict x, const T* __restrict y,
                              const bool* __restrict mask, T* __restrict dx, int64_t c, int64_t r0, int64_t r1,
                              const T* __restrict mean, const T* __restrict rstd, const T* __restrict k,
                              const T* __restrict a, const T* __restrict b, bool relu) {
  for (int64_t r = r0; r < r1; ++r) {
    const T* __restrict gr = g + r * c;
    const T* __restrict xr = x + r * c;
    const T* __restrict yr = y + r * c;
    T* __restrict out = dx + r * c;
    const T real = mask[r] ? T(1) : T(0);
    for (int64_t j = 0; j < c; ++j) {
      const T gj = (relu && !(yr[j] > T(0))) ? T(0) : gr[j];
      const T xhat = (xr[j] - mean[j]) * rstd[j];
      out[j] = k[j] * (gj - real * (a[j] + xhat * b[j]));
    }
  }
}


// The loops for f32 (multiversioned: the AVX2 + FMA clone vectorises over the channels) and f64
// (the kernel's own f64 twin, which tests compare with the composite form in f64).
#define POINTSEEK_WRAP(T)                                                                                  \
  POINTSEEK_CLONES void stats_rows_##T(const T* x, const bool* m, int64_t c, int64_t r0, int64_t r1,        \
                                       const T* x0, T* a1, T* a2, double* s1, double* s2, double* n) {     \
    stats_rows<T>(x, m, c, r0, r1, x0, a1, a2, s1, s2, n);                                                  \
  }                                                                                                         \
  POINTSEEK_CLONES void output_rows_##T(const T* x, T* y, int64_t c, int64_t r0, int64_t r1, const T* mean, \
                                        const T* scale, const T* bias, bool relu) {                         \
    output_rows<T>(x, y, c, r0, r1, mean, scale, bias, relu);                                               \
  }                                                                                                         \
  POINTSEEK_CLONES void grad_sum_rows_##T(const T* g, const T* x, const T* y, int64_t c, int64_t r0,        \
                                          int64_t r1, const T* mean, const T* rstd, bool relu, T* a1, T* a2, \
                                          double* sa, double* sb) {                                         \
    grad_sum_rows<T>(g, x, y, c, r0, r1, mean, rstd, relu, a1, a2, sa, sb);                                 \
  }                                                                                                         \
  POINTSEEK_CLONES void dx_rows_##T(const T* g, const T* x, const T* y, const bool* m, T* dx, int64_t c,    \
                                    int64_t r0, int64_t r1, const T* mean, const T* rstd, const T* k,       \
                                    const T* a, const T* b, bool relu) {                                    \
    dx_rows<T>(g, x, y, m, dx, c, r0, r1, mean, rstd, k, a, b, relu);                                       \
  }                                                                                                         \
  void loops(const T*, Loops<T>& l) {                                                                       \
    l.stats = stats_rows_##T;                                                                               \
    l.output = output_rows_##T;                                                                             \
    l.grad_sum = grad_sum_rows_##T;                                                                         \
    l.dx = dx_rows_##T;                                                                                     \
  }

template <typename T>
struct Loops {
  void (*stats)(const T*, const bool*, int64_t, int64_t, int64_t, const T*, T*, T*, double*, double*, double*);
  void (*output)(const T*, T*, int64_t, int64_t, int64_t, const T*, const T*, const T*, bool);
  void (*grad_sum)(const T*, const T*, const T*, int64_t, int64_t, int64_t, const T*, const T*, bool, T*, T*,
                   double*, double*);
  void (*dx)(const T*, const T*, const T*, const bool*, T*, int64_t, int64_t, int64_t, const T*, const T*,
             const T*, const T*, const T*, bool);
};

POINTSEEK_WRAP(float)
POINTSEEK_WRAP(double)

template <typename T>
Loops<T> loops_for() {
  Loops<T> l;
  loops(static_cast<const T*>(nullptr), l);
  return l;
}

// Sums over fixed blocks of BLOCK rows, in parallel: `f(first, last, out, scratch)` adds its
// block's `width` f64 values into `out` (scratch: 2c floats of its own); the blocks' values are
// then added in block order, so the result does not depend on the thread count.
template <typename T, typename F>
std::vector<double> block_sums(int64_t rows, int64_t width, int64_t c, const F& f) {
  const int64_t blocks = (rows + BLOCK - 1) / BLOCK;
  std::vector<double> part(static_cast<size_t>(std::max<int64_t>(blocks, 1) * width), 0.0);
  at::parallel_for(0, blocks, 1, [&](int64_t b0, int64_t b1) {
    std::vector<T> scratch(static_cast<size_t>(2 * c));
    for (int64_t b = b0; b < b1; ++b) {
      f(b * BLOCK, std::min(rows, (b + 1) * BLOCK), part.data() + b * width, scratch.data());
    }
  });
  std::vector<double> total(static_cast<size_t>(width), 0.0);
  for (int64_t b = 0; b < blocks; ++b) {
    for (int64_t j = 0; j < width; ++j) total[j] += part[b * width + j];
  }
  return total;
}

template <typename T>
at::Tensor vector_tensor(const std::vector<T>& v) {
  auto t = at::empty({static_cast<int64_t>(v.size())}, at::TensorOptions().dtype(c10::CppTypeToScalarType<T>::value));
  std::memcpy(t.template data_ptr<T>(), v.data(), sizeof(T) * v.size());
  return t;
}

template <typename T>
struct MaskedBnRelu : public torch::autograd::Function<MaskedBnRelu<T>> {
  // x [rows, c] contiguous, mask [rows] bool, weight and bias [c], all but the mask of kind T.
  static variable_list forward(AutogradContext* ctx, const at::Tensor& x, const at::Tensor& mask,
                               const at::Tensor& weight, const at::Tensor& bias, double eps, bool relu) {
    const int64_t rows = x.size(0), c = x.size(1);
    const T* xp = x.data_ptr<T>();
    const bool* mp = mask.data_ptr<bool>();
    int64_t first = 0;
    while (first < rows && !mp[first]) ++first;
    std::vector<T> x0(static_cast<size_t>(c), 0.0f);
    if (first < rows) {
      for (int64_t j = 0; j < c; ++j) x0[j] = xp[first * c + j];
    }
    // [sum of (x - x0) | sum of (x - x0)^2 | count], per block.
    const auto l = loops_for<T>();
    auto s = block_sums<T>(rows, 2 * c + 1, c, [&](int64_t r0, int64_t r1, double* out, T* scratch) {
      l.stats(xp, mp, c, r0, r1, x0.data(), scratch, scratch + c, out, out + c, out + 2 * c);
    });
    const bool any = s[2 * c] > 0;
    const double n = std::max(s[2 * c], 1.0);
    const T* wp = weight.data_ptr<T>();
    const T* bp = bias.data_ptr<T>();
    std::vector<T> mean(c), var(c), rstd(c), scale(c), bias_v(bp, bp + c);
    for (int64_t j = 0; j < c; ++j) {
      const double m1 = s[j] / n;
      const double v = any ? std::max(s[c + j] / n - m1 * m1, 0.0) : 0.0;
      const double r = 1.0 / std::sqrt(v + eps);
      mean[j] = static_cast<T>(any ? static_cast<double>(x0[j]) + m1 : 0.0);
      var[j] = static_cast<T>(v);
      rstd[j] = static_cast<T>(r);
      scale[j] = static_cast<T>(r * wp[j]);
    }
    auto y = at::empty_like(x);
    T* yp = y.data_ptr<T>();
    at::parallel_for(0, rows, BLOCK, [&](int64_t r0, int64_t r1) {
      l.output(xp, yp, c, r0, r1, mean.data(), scale.data(), bias_v.data(), relu);
    });
    auto mean_t = vector_tensor(mean);
    auto rstd_t = vector_tensor(rstd);
    ctx->save_for_backward({x, mask, weight, mean_t, rstd_t, y});
    ctx->saved_data["relu"] = relu;
    ctx->saved_data["n"] = n;
    auto var_t = vector_tensor(var);
    auto mean_out = mean_t.clone();
    ctx->mark_non_differentiable({mean_out, var_t});
    return {y, mean_out, var_t};
  }

  static variable_list backward(AutogradContext* ctx, variable_list grads) {
    auto saved = ctx->get_saved_variables();
    const at::Tensor& x = saved[0];
    const at::Tensor& mask = saved[1];
    const at::Tensor& weight = saved[2];
    const T* mean = saved[3].data_ptr<T>();
    const T* rstd = saved[4].data_ptr<T>();
    const at::Tensor& y = saved[5];
    const bool relu = ctx->saved_data["relu"].toBool();
    const double n = ctx->saved_data["n"].toDouble();
    const int64_t rows = x.size(0), c = x.size(1);
    auto g = grads[0].contiguous();
    const T* gp = g.data_ptr<T>();
    const T* xp = x.data_ptr<T>();
    const T* yp = y.data_ptr<T>();
    const bool* mp = mask.data_ptr<bool>();
    const T* wp = weight.data_ptr<T>();
    // [A = sum g' | B = sum g' xhat], over every row.
    const auto l = loops_for<T>();
    auto s = block_sums<T>(rows, 2 * c, c, [&](int64_t r0, int64_t r1, double* out, T* scratch) {
      l.grad_sum(gp, xp, yp, c, r0, r1, mean, rstd, relu, scratch, scratch + c, out, out + c);
    });
    at::Tensor dx;
    if (ctx->needs_input_grad(0)) {
      dx = at::empty_like(x);
      T* dp = dx.data_ptr<T>();
      std::vector<T> k(c), a(c), b(c);
      for (int64_t j = 0; j < c; ++j) {
        k[j] = static_cast<T>(static_cast<double>(rstd[j]) * wp[j]);
        a[j] = static_cast<T>(s[j] / n);
        b[j] = static_cast<T>(s[c + j] / n);
      }
      at::parallel_for(0, rows, BLOCK, [&](int64_t r0, int64_t r1) {
        l.dx(gp, xp, yp, mp, dp, c, r0, r1, mean, rstd, k.data(), a.data(), b.data(), relu);
      });
    }
    std::vector<T> dw(c), db(c);
    for (int64_t j = 0; j < c; ++j) {
      dw[j] = static_cast<T>(s[c + j]);
      db[j] = static_cast<T>(s[j]);
    }
    return {dx, at::Tensor(), vector_tensor(dw), vector_tensor(db), at::Tensor(), at::Tensor()};
  }
};

void set_error(char* err, size_t len, const char* what) {
  if (len == 0) return;
  std::strncpy(err, what, len - 1);
  err[len - 1] = '\0';
}

}  // namespace

// For nets/src/kernels.rs. `x` [rows, c], `mask` [rows] bool, `weight`, `bias` [c]: contiguous CPU
// tensors, f32 (or f64: the kernel's f64 twin, for tests) but the mask. On success writes three new
// tensors (y, mean, var) to `out` and returns 0; otherwise writes the exception's message to `err`
// and returns 1.
extern "C" int pointseek_masked_bn_relu(const at::Tensor* x, const at::Tensor* mask, const at::Tensor* weight,
                                        const at::Tensor* bias, double eps, int relu, at::Tensor** out, char* err,
                                        size_t err_len) {
  try {
    const auto kind = x->scalar_type();
    TORCH_CHECK(x->dim() == 2 && (kind == at::kFloat || kind == at::kDouble) && x->is_contiguous() &&
                    x->device().is_cpu(),
                "x must be a contiguous [rows, c] f32 (or f64) CPU tensor");
    TORCH_CHECK(mask->dim() == 1 && mask->size(0) == x->size(0) && mask->scalar_type() == at::kBool &&
                    mask->is_contiguous() && mask->device().is_cpu(),
                "mask must be a contiguous bool CPU tensor with x's rows");
    TORCH_CHECK(weight->numel() == x->size(1) && bias->numel() == x->size(1) && weight->scalar_type() == kind &&
                    bias->scalar_type() == kind && weight->is_contiguous() && bias->is_contiguous() &&
                    weight->device().is_cpu() && bias->device().is_cpu(),
                "weight and bias must be contiguous CPU tensors of x's channels and kind");
    auto r = kind == at::kFloat ? MaskedBnRelu<float>::apply(*x, *mask, *weight, *bias, eps, relu != 0)
                                : MaskedBnRelu<double>::apply(*x, *mask, *weight, *bias, eps, relu != 0);
    for (int i = 0; i < 3; ++i) out[i] = new at::Tensor(r[i]);
    return 0;
  } catch (const std::exception& e) {
    set_error(err, err_len, e.what());
    return 1;
  }
}
