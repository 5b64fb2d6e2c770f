// Training-mode batch normalisation over (N, C, *): batch statistics, normalise, affine; and its
// backward. A building block of the network's BatchNorm layers in training.
//
//   out = (x - mean_c) * invstd_c * weight_c + bias_c,   invstd_c = 1 / sqrt(var_c + eps)
//
// PyTorch's CPU kernels take 5-10x the time of the memory traffic on the network's shapes, most
// on channels-last 8-16 channel volumes (2x8x48x64x128: 13-27 ms forward, 25-47 ms backward on a
// 2-core Zen 3, where one copy of it takes 2 ms). Here each direction is two or three streaming
// passes: sums, centred sums, then one elementwise pass with per-channel constants.
//
// Determinism: every sum is split into fixed work items (one (n, c) row in the contiguous layout,
// kRows rows of C values in the channels-last layout), each summed in a fixed order in double,
// and the items' partials are added in item order: the same bits for any thread count.
#include "../ghoststereo.h"
#include "checks.h"

#include <algorithm>
#include <cmath>
#include <optional>
#include <vector>

namespace ghoststereo {
namespace {

constexpr int64_t kRows = 256;  // channels-last rows per work item
constexpr int kLanes = 8;       // independent partial sums per contiguous row (vectorisable)

// Contiguous: element (n, c, s) at (n * C + c) * S + s, one work item per (n, c) row.
// Channels-last: element (r, c) at r * C + c with r = n * S + s, kRows rows per work item.
struct Layout {
  bool channels_last;
  int64_t N, C, S;  // batch, channels, spatial size
  int64_t count() const { return N * S; }
  int64_t items() const { return channels_last ? (N * S + kRows - 1) / kRows : N * C; }
};

at::MemoryFormat channels_last_format(int64_t dim) {
  return dim == 5 ? at::MemoryFormat::ChannelsLast3d : at::MemoryFormat::ChannelsLast;
}

// The tensor in the layout chosen by prefers_channels_last (a copy only for other strides).
at::Tensor in_layout(const at::Tensor& t, bool channels_last) {
  return channels_last ? t.contiguous(channels_last_format(t.dim())) : t.contiguous();
}

// Compute channels-last when the input is (and is not also contiguous), else contiguous.
bool prefers_channels_last(const at::Tensor& t) {
  if (t.dim() != 4 && t.dim() != 5) return false;
  return t.is_contiguous(channels_last_format(t.dim())) && !t.is_contiguous();
}

// The hot loops. mode 0: acc[c] += x; 1: acc[c] += (x - mu[c])^2; 2: acc[c] += g and
// acc[C + c] += g * (x - mu[c]). Double accumulators, in a fixed order.
enum SumMode { kSum = 0, kCentredSquares = 1, kGradSums = 2 };

// Channels-last rows r0..r1 of C values; CC > 0 fixes C at compile time (registers for acc).
template <typename T, int CC>
inline void cl_rows(const T* __restrict x, const T* __restrict g, int64_t r0, int64_t r1, int64_t C_rt,
                    const double* __restrict mu, int mode, double* __restrict acc) {
  const int64_t C = CC > 0 ? CC : C_rt;
  if (mode == kSum) {
    for (int64_t r = r0; r < r1; ++r)
      for (int64_t c = 0; c < C; ++c) acc[c] += static_cast<double>(x[r * C + c]);
  } else if (mode == kCentredSquares) {
    for (int64_t r = r0; r < r1; ++r)
      for (int64_t c = 0; c < C; ++c) {
        const double d = static_cast<double>(x[r * C + c]) - mu[c];
        acc[c] += d * d;
      }
  } else {
    for (int64_t r = r0; r < r1; ++r)
      for (int64_t c = 0; c < C; ++c) {
        const double gv = static_cast<double>(g[r * C + c]);
        acc[c] += gv;
        acc[C + c] += gv * (static_cast<double>(x[r * C + c]) - mu[c]);
      }
  }
}

template <typename T>
inline void cl_rows_any(const T* x, const T* g, int64_t r0, int64_t r1, int64_t C, const double* mu, int mode,
                        double* acc) {
  switch (C) {
    case 8: return cl_rows<T, 8>(x, g, r0, r1, C, mu, mode, acc);
    case 16: return cl_rows<T, 16>(x, g, r0, r1, C, mu, mode, acc);
    case 24: return cl_rows<T, 24>(x, g, r0, r1, C, mu, mode, acc);
    case 32: return cl_rows<T, 32>(x, g, r0, r1, C, mu, mode, acc);
    case 48: return cl_rows<T, 48>(x, g, r0, r1, C, mu, mode, acc);
    case 64: return cl_rows<T, 64>(x, g, r0, r1, C, mu, mode, acc);
    default: return cl_rows<T, 0>(x, g, r0, r1, C, mu, mode, acc);
  }
}

// One contiguous run of n values of one channel: kLanes partial sums (index mod kLanes), added
// in lane order into out[0] (and out[1] for kGradSums).
template <typename T>
inline void run_sums(const T* __restrict x, const T* __restrict g, int64_t n, double m, int mode,
                     double* __restrict out) {
  double a[kLanes] = {}, b[kLanes] = {};
  int64_t i = 0;
  if (mode == kSum) {
    for (; i + kLanes <= n; i += kLanes)
      for (int l = 0; l < kLanes; ++l) a[l] += static_cast<double>(x[i + l]);
    for (; i < n; ++i) a[0] += static_cast<double>(x[i]);
  } else if (mode == kCentredSquares) {
    for (; i + kLanes <= n; i += kLanes)
      for (int l = 0; l < kLanes; ++l) {
        const double d = static_cast<double>(x[i + l]) - m;
        a[l] += d * d;
      }
    for (; i < n; ++i) {
      const double d = static_cast<double>(x[i]) - m;
      a[0] += d * d;
    }
  } else {
    for (; i + kLanes <= n; i += kLanes)
      for (int l = 0; l < kLanes; ++l) {
        const double gv = static_cast<double>(g[i + l]);
        a[l] += gv;
        b[l] += gv * (static_cast<double>(x[i + l]) - m);
      }
    for (; i < n; ++i) {
      const double gv = static_cast<double>(g[i]);
      a[0] += gv;
      b[0] += gv * (static_cast<double>(x[i]) - m);
    }
  }
  double sa = 0.0, sb = 0.0;
  for (int l = 0; l < kLanes; ++l) {
    sa += a[l];
    sb += b[l];
  }
  out[0] = sa;
  if (mode == kGradSums) out[1] = sb;
}

// out = a[c] * u + b[c] * v + d[c] over channels-last rows (v may be null), or over one run of
// channel c (a, b, d then point at that channel's value).
template <typename T, int CC>
inline void cl_affine(const T* __restrict u, const T* __restrict v, int64_t r0, int64_t r1, int64_t C_rt,
                      const T* __restrict a, const T* __restrict b, const T* __restrict d, T* __restrict out) {
  const int64_t C = CC > 0 ? CC : C_rt;
  if (v != nullptr) {
    for (int64_t r = r0; r < r1; ++r)
      for (int64_t c = 0; c < C; ++c) out[r * C + c] = a[c] * u[r * C + c] + b[c] * v[r * C + c] + d[c];
  } else {
    for (int64_t r = r0; r < r1; ++r)
      for (int64_t c = 0; c < C; ++c) out[r * C + c] = a[c] * u[r * C + c] + d[c];
  }
}

template <typename T>
inline void cl_affine_any(const T* u, const T* v, int64_t r0, int64_t r1, int64_t C, const T* a, const T* b, const T* d,
                          T* out) {
  switch (C) {
    case 8: return cl_affine<T, 8>(u, v, r0, r1, C, a, b, d, out);
    case 16: return cl_affine<T, 16>(u, v, r0, r1, C, a, b, d, out);
    case 24: return cl_affine<T, 24>(u, v, r0, r1, C, a, b, d, out);
    case 32: return cl_affine<T, 32>(u, v, r0, r1, C, a, b, d, out);
    case 48: return cl_affine<T, 48>(u, v, r0, r1, C, a, b, d, out);
    case 64: return cl_affine<T, 64>(u, v, r0, r1, C, a, b, d, out);
    default: return cl_affine<T, 0>(u, v, r0, r1, C, a, b, d, out);
  }
}

template <typename T>
inline void run_affine(const T* __restrict u, const T* __restrict v, int64_t n, T a, T b, T d, T* __restrict out) {
  if (v != nullptr) {
    for (int64_t i = 0; i < n; ++i) out[i] = a * u[i] + b * v[i] + d;
  } else {
    for (int64_t i = 0; i < n; ++i) out[i] = a * u[i] + d;
  }
}

// Entry points compiled per ISA (GS_CLONES) with the loops above inlined into each clone
// (flatten: without it GCC may keep them out of line, leaving every clone a jump to one copy).
#define GS_HOT GS_CLONES __attribute__((flatten))
GS_HOT void hot_cl_rows(const float* x, const float* g, int64_t r0, int64_t r1, int64_t C, const double* mu, int mode,
                        double* acc) {
  cl_rows_any(x, g, r0, r1, C, mu, mode, acc);
}
GS_HOT void hot_cl_rows(const double* x, const double* g, int64_t r0, int64_t r1, int64_t C, const double* mu, int mode,
                        double* acc) {
  cl_rows_any(x, g, r0, r1, C, mu, mode, acc);
}
GS_HOT void hot_run_sums(const float* x, const float* g, int64_t n, double m, int mode, double* out) {
  run_sums(x, g, n, m, mode, out);
}
GS_HOT void hot_run_sums(const double* x, const double* g, int64_t n, double m, int mode, double* out) {
  run_sums(x, g, n, m, mode, out);
}
GS_HOT void hot_cl_affine(const float* u, const float* v, int64_t r0, int64_t r1, int64_t C, const float* a,
                          const float* b, const float* d, float* out) {
  cl_affine_any(u, v, r0, r1, C, a, b, d, out);
}
GS_HOT void hot_cl_affine(const double* u, const double* v, int64_t r0, int64_t r1, int64_t C, const double* a,
                          const double* b, const double* d, double* out) {
  cl_affine_any(u, v, r0, r1, C, a, b, d, out);
}
GS_HOT void hot_run_affine(const float* u, const float* v, int64_t n, float a, float b, float d, float* out) {
  run_affine(u, v, n, a, b, d, out);
}
GS_HOT void hot_run_affine(const double* u, const double* v, int64_t n, double a, double b, double d, double* out) {
  run_affine(u, v, n, a, b, d, out);
}
#undef GS_HOT

// Per-channel sums (1, or 2 for kGradSums, per channel) over the whole tensor, deterministic:
// fixed work items, each summed in a fixed order, partials added in item order.
template <typename T>
std::vector<double> channel_sums(const Layout& L, const T* x, const T* g, const std::vector<double>& mu, int mode) {
  const int K = mode == kGradSums ? 2 : 1;
  const int64_t items = L.items(), C = L.C;
  const int64_t slots = L.channels_last ? K * C : K;
  std::vector<double> partial(items * slots, 0.0);
  const double* mup = mu.empty() ? nullptr : mu.data();
  at::parallel_for(0, items, 1, [&](int64_t begin, int64_t end) {
    for (int64_t item = begin; item < end; ++item) {
      double* out = partial.data() + item * slots;
      if (L.channels_last) {
        const int64_t r0 = item * kRows, r1 = std::min(L.N * L.S, r0 + kRows);
        hot_cl_rows(x, g, r0, r1, C, mup, mode, out);
      } else {
        const int64_t c = item % C, base = item * L.S;
        hot_run_sums(x + base, g == nullptr ? nullptr : g + base, L.S, mup == nullptr ? 0.0 : mup[c], mode, out);
      }
    }
  });
  std::vector<double> total(K * C, 0.0);
  for (int64_t item = 0; item < items; ++item) {
    if (L.channels_last) {
      for (int64_t j = 0; j < K * C; ++j) total[j] += partial[item * slots + j];
    } else {  // item = n * C + c
      const int64_t c = item % C;
      for (int k = 0; k < K; ++k) total[k * C + c] += partial[item * slots + k];
    }
  }
  return total;
}

// out[e] = a[c] * u[e] + b[c] * v[e] + d[c] for every element e of channel c (v may be null).
template <typename T>
void per_channel_affine(const Layout& L, const T* u, const T* v, const std::vector<double>& a,
                        const std::vector<double>& b, const std::vector<double>& d, T* out) {
  const int64_t C = L.C;
  const std::vector<T> af(a.begin(), a.end()), bf(b.begin(), b.end()), df(d.begin(), d.end());
  if (L.channels_last) {
    at::parallel_for(0, L.N * L.S, 2048, [&](int64_t r0, int64_t r1) {
      hot_cl_affine(u, v, r0, r1, C, af.data(), bf.data(), df.data(), out);
    });
  } else {
    at::parallel_for(0, L.N * C, 1, [&](int64_t i0, int64_t i1) {
      for (int64_t item = i0; item < i1; ++item) {
        const int64_t c = item % C, base = item * L.S;
        hot_run_affine(u + base, v == nullptr ? nullptr : v + base, L.S, af[c], bf[c], df[c], out + base);
      }
    });
  }
}

Layout layout_of(const at::Tensor& x, bool channels_last) {
  Layout L;
  L.channels_last = channels_last;
  L.N = x.size(0);
  L.C = x.size(1);
  L.S = x.numel() / std::max<int64_t>(1, L.N * L.C);
  return L;
}

void check_input(const at::Tensor& input) {
  check_float_tensor(input, "input");
  check_float32_or_64(input, "input");
  TORCH_CHECK_VALUE(input.dim() >= 2, "input: expected a tensor (N, C, ...) of at least 2 dimensions, got shape ",
                    input.sizes());
  TORCH_CHECK_VALUE(input.size(1) >= 1, "input: expected at least one channel, got shape ", input.sizes());
  TORCH_CHECK_VALUE(input.numel() / input.size(1) > 1,
                    "input: expected more than one value per channel in training, got shape ", input.sizes());
}

void check_per_channel(const std::optional<at::Tensor>& t, const at::Tensor& input, const char* name) {
  if (!t.has_value() || !t->defined()) return;
  check_shape(*t, name, {input.size(1)}, "(C,)");
  check_same_dtype(*t, name, input, "input");
  check_same_device(*t, name, input, "input");
}

std::vector<double> per_channel_values(const std::optional<at::Tensor>& t, int64_t C, double fill) {
  std::vector<double> v(C, fill);
  if (!t.has_value() || !t->defined()) return v;
  const at::Tensor d = t->to(at::kDouble).contiguous();
  const double* p = d.const_data_ptr<double>();
  std::copy(p, p + C, v.begin());
  return v;
}

}  // namespace

std::tuple<at::Tensor, at::Tensor, at::Tensor> batch_norm_train_cpu(const at::Tensor& input_in,
                                                                    const std::optional<at::Tensor>& weight,
                                                                    const std::optional<at::Tensor>& bias, double eps) {
  check_input(input_in);
  check_per_channel(weight, input_in, "weight");
  check_per_channel(bias, input_in, "bias");
  TORCH_CHECK_VALUE(std::isfinite(eps) && eps >= 0, "eps: expected a finite number >= 0, got ", eps);
  const bool cl = prefers_channels_last(input_in);
  const at::Tensor input = in_layout(input_in, cl);
  const Layout L = layout_of(input, cl);
  const int64_t C = L.C;
  at::Tensor out = cl ? at::empty_like(input, input.options(), channels_last_format(input.dim()))
                      : at::empty(input.sizes(), input.options());
  at::Tensor mean = at::empty({C}, input.options());
  at::Tensor invstd = at::empty({C}, input.options());
  const std::vector<double> w = per_channel_values(weight, C, 1.0), b = per_channel_values(bias, C, 0.0);
  AT_DISPATCH_FLOATING_TYPES(input.scalar_type(), "batch_norm_train", [&] {
    const scalar_t* x = input.const_data_ptr<scalar_t>();
    const double count = static_cast<double>(L.count());
    std::vector<double> mu = channel_sums<scalar_t>(L, x, nullptr, {}, kSum);
    for (auto& m : mu) m /= count;
    // centred second pass: no cancellation when |mean| >> std
    const std::vector<double> var = channel_sums<scalar_t>(L, x, nullptr, mu, kCentredSquares);
    std::vector<double> scale(C), zero(C, 0.0), shift(C);
    scalar_t* mp = mean.data_ptr<scalar_t>();
    scalar_t* ip = invstd.data_ptr<scalar_t>();
    for (int64_t c = 0; c < C; ++c) {
      const double is = 1.0 / std::sqrt(var[c] / count + eps);
      scale[c] = w[c] * is;
      shift[c] = b[c] - mu[c] * scale[c];
      mp[c] = static_cast<scalar_t>(mu[c]);
      ip[c] = static_cast<scalar_t>(is);
    }
    per_channel_affine<scalar_t>(L, x, nullptr, scale, zero, shift, out.data_ptr<scalar_t>());
  });
  return {out, mean, invstd};
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> batch_norm_train_backward_cpu(const at::Tensor& grad_in,
                                                                             const at::Tensor& input_in,
                                                                             const std::optional<at::Tensor>& weight,
                                                                             const at::Tensor& mean,
                                                                             const at::Tensor& invstd) {
  check_input(input_in);
  check_float_tensor(grad_in, "grad");
  check_same_shape(grad_in, "grad", input_in, "input");
  check_same_dtype(grad_in, "grad", input_in, "input");
  check_per_channel(weight, input_in, "weight");
  check_per_channel(mean, input_in, "mean");
  check_per_channel(invstd, input_in, "invstd");
  const bool cl = prefers_channels_last(input_in);
  const at::Tensor input = in_layout(input_in, cl);
  const at::Tensor grad = in_layout(grad_in, cl);
  const Layout L = layout_of(input, cl);
  const int64_t C = L.C;
  at::Tensor grad_input = cl ? at::empty_like(input, input.options(), channels_last_format(input.dim()))
                             : at::empty(input.sizes(), input.options());
  at::Tensor grad_weight = at::empty({C}, input.options());
  at::Tensor grad_bias = at::empty({C}, input.options());
  const std::vector<double> w = per_channel_values(weight, C, 1.0);
  const std::vector<double> mu = per_channel_values(mean, C, 0.0), is = per_channel_values(invstd, C, 1.0);
  AT_DISPATCH_FLOATING_TYPES(input.scalar_type(), "batch_norm_train_backward", [&] {
    const scalar_t* x = input.const_data_ptr<scalar_t>();
    const scalar_t* g = grad.const_data_ptr<scalar_t>();
    // sum_g[c] = sum g,  sum_gx[c] = sum g * (x - mean)
    const std::vector<double> sums = channel_sums<scalar_t>(L, x, g, mu, kGradSums);
    const double count = static_cast<double>(L.count());
    std::vector<double> k1(C), k2(C), k3(C);
    scalar_t* gw = grad_weight.data_ptr<scalar_t>();
    scalar_t* gb = grad_bias.data_ptr<scalar_t>();
    for (int64_t c = 0; c < C; ++c) {
      const double sg = sums[c], sgx = sums[C + c];
      // dx = w * invstd * (g - sg / n - (x - mean) * invstd^2 * sgx / n) = k1 g + k2 x + k3
      k1[c] = w[c] * is[c];
      k2[c] = -w[c] * is[c] * is[c] * is[c] * sgx / count;
      k3[c] = -k1[c] * sg / count - k2[c] * mu[c];
      gw[c] = static_cast<scalar_t>(sgx * is[c]);
      gb[c] = static_cast<scalar_t>(sg);
    }
    per_channel_affine<scalar_t>(L, g, x, k1, k2, k3, grad_input.data_ptr<scalar_t>());
  });
  return {grad_input, grad_weight, grad_bias};
}

}  // namespace ghoststereo
