// Learned 3x3 context upsampling (CGI-Stereo): out[Y, X] = sum_k w[k, Y, X] * disp[Y/s + ky - 1, X/s + kx - 1].
//
// Work item = one batch element and one low-resolution row y0: the nine tap rows of the
// s output rows Y = s*y0 .. s*y0 + s - 1 are the same, so they are expanded once into a
// small buffer (zeros outside the map) and every weight is read exactly once. The backward
// sums g*w over each s x s block into a (B, h, 9, w) buffer (one writer per entry), and a
// second pass gathers the nine neighbours' block sums into grad_disp: no atomics, a fixed
// summation order, and nothing larger than the weights' own gradient.
//
// softmax_context_upsample takes the weights' logits instead: its forward takes the softmax over the
// nine per pixel on the row in L1, so the (B, 9, H, W) weights are never written.
#include "../ghoststereo.h"
#include "checks.h"

#include <cmath>
#include <cstring>
#include <vector>

namespace ghoststereo {
namespace {

// out[x] = sum_k w[k][x] * tap[k][x], k ascending.
template <typename T>
inline void weighted9_impl(const T* __restrict w, int64_t ldw, const T* __restrict tap, int64_t ldt, int64_t n,
                           T* __restrict out) {
  for (int64_t x = 0; x < n; ++x) out[x] = w[x] * tap[x];
  for (int64_t k = 1; k < 9; ++k) {
    const T* wk = w + k * ldw;
    const T* tk = tap + k * ldt;
    for (int64_t x = 0; x < n; ++x) out[x] += wk[x] * tk[x];
  }
}
GS_CLONES void weighted9(const float* w, int64_t ldw, const float* tap, int64_t ldt, int64_t n, float* out) {
  weighted9_impl(w, ldw, tap, ldt, n, out);
}
GS_CLONES void weighted9(const double* w, int64_t ldw, const double* tap, int64_t ldt, int64_t n, double* out) {
  weighted9_impl(w, ldw, tap, ldt, n, out);
}

// exp(x) for x <= 0 (and NaN): Cody-Waite reduction by ln 2 and Cephes' degree-5 polynomial,
// about 1 ulp; plain arithmetic, so the loops around it vectorise (std::exp does not without
// -ffast-math). Below -87.3 it returns exp(-87.3), about 1e-38: as good as 0 beside the max's 1.
inline float exp_nonpositive(float x) {
  x = x < -87.3f ? -87.3f : x;
  const float n = (x * 1.44269504f + 12582912.f) - 12582912.f;  // round(x / ln 2) by the 1.5 * 2^23 trick
  const float r = (x - n * 0.693359375f) - n * -2.12194440e-4f;
  float p = 1.9875691500e-4f;
  p = p * r + 1.3981999507e-3f;
  p = p * r + 8.3334519073e-3f;
  p = p * r + 4.1665795894e-2f;
  p = p * r + 1.6666665459e-1f;
  p = p * r + 5.0000001201e-1f;
  const float e = p * r * r + r + 1.0f;
  const int32_t bits = (static_cast<int32_t>(n == n ? n : 0.f) + 127) << 23;  // 2^n; a NaN stays in e
  float scale;
  std::memcpy(&scale, &bits, sizeof(scale));
  return e * scale;
}
inline double exp_nonpositive(double x) {
  return std::exp(x);
}

// l[k][x] <- exp(l[k][x] - max_k l[k][x]) and sum[x] = their sum, k ascending: the softmax over the
// nine logits of pixel x before its division. One pass over x per k (the form GCC vectorises); m is
// an n-long scratch row.
template <typename T>
inline void softmax9_exp_impl(T* __restrict l, int64_t ldl, int64_t n, T* __restrict m, T* __restrict sum) {
  for (int64_t x = 0; x < n; ++x) m[x] = l[x];
  for (int64_t k = 1; k < 9; ++k) {
    const T* lk = l + k * ldl;
    for (int64_t x = 0; x < n; ++x) m[x] = lk[x] > m[x] ? lk[x] : m[x];
  }
  for (int64_t k = 0; k < 9; ++k) {
    T* lk = l + k * ldl;
    for (int64_t x = 0; x < n; ++x) lk[x] = exp_nonpositive(lk[x] - m[x]);
  }
  for (int64_t x = 0; x < n; ++x) sum[x] = l[x];
  for (int64_t k = 1; k < 9; ++k) {
    const T* lk = l + k * ldl;
    for (int64_t x = 0; x < n; ++x) sum[x] += lk[x];
  }
}

// out[x] = sum_k e[k] tap[k][x] / sum_k e[k], e = softmax9_exp of l (overwritten): the softmax's
// weights applied as weighted9 applies them, and divided once at the end.
template <typename T>
inline void softmax_weighted9_impl(T* __restrict l, int64_t ldl, const T* __restrict tap, int64_t ldt, int64_t n,
                                   T* __restrict m, T* __restrict sum, T* __restrict out) {
  softmax9_exp_impl(l, ldl, n, m, sum);
  weighted9_impl(l, ldl, tap, ldt, n, out);
  for (int64_t x = 0; x < n; ++x) out[x] /= sum[x];
}

// l[k][x] <- softmax over k of l[:, x] (the backward's weights).
template <typename T>
inline void softmax9_impl(T* __restrict l, int64_t ldl, int64_t n, T* __restrict m, T* __restrict sum) {
  softmax9_exp_impl(l, ldl, n, m, sum);
  for (int64_t k = 0; k < 9; ++k) {
    T* lk = l + k * ldl;
    for (int64_t x = 0; x < n; ++x) lk[x] /= sum[x];
  }
}

// g[k][x] <- w[k][x] * (g[k][x] - sum_j w[j][x] g[j][x]), j ascending: the softmax's Jacobian
// (transposed) applied to the weights' gradient g; dot is an n-long scratch row.
template <typename T>
inline void softmax9_backward_impl(const T* __restrict w, T* __restrict g, int64_t ld, int64_t n, T* __restrict dot) {
  for (int64_t x = 0; x < n; ++x) dot[x] = w[x] * g[x];
  for (int64_t k = 1; k < 9; ++k)
    for (int64_t x = 0; x < n; ++x) dot[x] += w[k * ld + x] * g[k * ld + x];
  for (int64_t k = 0; k < 9; ++k)
    for (int64_t x = 0; x < n; ++x) g[k * ld + x] = w[k * ld + x] * (g[k * ld + x] - dot[x]);
}
GS_CLONES __attribute__((flatten)) void softmax_weighted9(float* l, int64_t ldl, const float* tap, int64_t ldt,
                                                          int64_t n, float* m, float* sum, float* out) {
  softmax_weighted9_impl(l, ldl, tap, ldt, n, m, sum, out);
}
GS_CLONES __attribute__((flatten)) void softmax_weighted9(double* l, int64_t ldl, const double* tap, int64_t ldt,
                                                          int64_t n, double* m, double* sum, double* out) {
  softmax_weighted9_impl(l, ldl, tap, ldt, n, m, sum, out);
}
GS_CLONES __attribute__((flatten)) void softmax9(float* l, int64_t ldl, int64_t n, float* m, float* sum) {
  softmax9_impl(l, ldl, n, m, sum);
}
GS_CLONES __attribute__((flatten)) void softmax9(double* l, int64_t ldl, int64_t n, double* m, double* sum) {
  softmax9_impl(l, ldl, n, m, sum);
}
GS_CLONES __attribute__((flatten)) void softmax9_backward(const float* w, float* g, int64_t ld, int64_t n, float* dot) {
  softmax9_backward_impl(w, g, ld, n, dot);
}
GS_CLONES __attribute__((flatten)) void softmax9_backward(const double* w, double* g, int64_t ld, int64_t n,
                                                          double* dot) {
  softmax9_backward_impl(w, g, ld, n, dot);
}

// a[x] = g[x] * b[x]
template <typename T>
inline void mul_row_impl(const T* __restrict g, const T* __restrict b, int64_t n, T* __restrict a) {
  for (int64_t x = 0; x < n; ++x) a[x] = g[x] * b[x];
}
GS_CLONES void mul_row(const float* g, const float* b, int64_t n, float* a) {
  mul_row_impl(g, b, n, a);
}
GS_CLONES void mul_row(const double* g, const double* b, int64_t n, double* a) {
  mul_row_impl(g, b, n, a);
}

// tap[k][X] = disp[y0 + ky - 1][X / s + kx - 1] (0 outside), for the 9 taps k = 3 ky + kx.
template <typename scalar_t, typename T>
void expand_taps(const scalar_t* dp, int64_t h, int64_t w, int64_t s, int64_t y0, T* tap) {
  const int64_t bw = s * w;
  for (int64_t ky = 0; ky < 3; ++ky) {
    const int64_t ys = y0 + ky - 1;
    for (int64_t kx = 0; kx < 3; ++kx) {
      T* t = tap + (ky * 3 + kx) * bw;
      if (ys < 0 || ys >= h) {
        for (int64_t X = 0; X < bw; ++X) t[X] = T(0);
        continue;
      }
      const scalar_t* row = dp + ys * w;
      for (int64_t xb = 0; xb < w; ++xb) {
        const int64_t xs = xb + kx - 1;
        const T v = (xs >= 0 && xs < w) ? static_cast<T>(row[xs]) : T(0);
        for (int64_t i = 0; i < s; ++i) t[xb * s + i] = v;
      }
    }
  }
}

struct UpShape {
  int64_t B, h, w, s;
};

// name: what the second argument is called in messages ("weights", or "logits" for the softmax op).
UpShape check_upsample_args(const at::Tensor& disp, const at::Tensor& weights, const char* name = "weights") {
  check_float_tensor(disp, "disp");
  check_float_tensor(weights, name);
  check_dims(disp, "disp", 4, "(B, 1, h, w)");
  check_dims(weights, name, 4, "(B, 9, s*h, s*w)");
  TORCH_CHECK_VALUE(disp.size(1) == 1, "disp: expected 1 channel (B, 1, h, w), got shape ", disp.sizes());
  TORCH_CHECK_VALUE(weights.size(1) == 9, name, ": expected 9 channels (B, 9, s*h, s*w), got shape ", weights.sizes());
  TORCH_CHECK_VALUE(weights.size(0) == disp.size(0), name, ": expected batch size ", disp.size(0), " like disp, got ",
                    weights.size(0));
  check_same_dtype(weights, name, disp, "disp");
  const int64_t h = disp.size(2), w = disp.size(3), bh = weights.size(2), bw = weights.size(3);
  TORCH_CHECK_VALUE(h >= 1 && w >= 1 && bh % h == 0 && bw % w == 0 && bh / h == bw / w && bh / h >= 1, name,
                    ": expected spatial size (s*h, s*w) for one integer s >= 1 with disp of size (h, w) = (", h, ", ",
                    w, "), got (", bh, ", ", bw, ")");
  return {disp.size(0), h, w, bh / h};
}

// dst[k][X] = row[k * ws[1] + X * ws[3]] as opmath: one output row's nine weights (or logits), planar.
template <typename scalar_t, typename T>
inline void gather_row9(const scalar_t* row, const int64_t* ws, int64_t bw, T* dst) {
  if (ws[1] == 1) {  // pixel-major (NHWC): the 9 values of X are adjacent
    for (int64_t X = 0; X < bw; ++X) {
      const scalar_t* px = row + X * ws[3];
      for (int64_t k = 0; k < 9; ++k) dst[k * bw + X] = static_cast<T>(px[k]);
    }
  } else {
    for (int64_t k = 0; k < 9; ++k)
      for (int64_t X = 0; X < bw; ++X) dst[k * bw + X] = static_cast<T>(row[k * ws[1] + X * ws[3]]);
  }
}

// Weights are read with their own strides: the network's head hands over an NHWC conv's output
// (9 values of a pixel adjacent), and a row of them de-interleaved in L1 is cheaper than a full
// copy to (B, 9, H, W). Either way weighted9 sees the same values in the same order. kSoftmax: the
// second input holds logits, and each row's softmax is taken there (softmax_weighted9).
template <typename scalar_t, bool kSoftmax>
void upsample_forward_impl(const at::Tensor& disp, const at::Tensor& weights, at::Tensor& out, const UpShape& u) {
  using T = at::opmath_type<scalar_t>;
  const int64_t h = u.h, w = u.w, s = u.s, bh = s * h, bw = s * w;
  const int64_t plane = bh * bw;
  const int64_t ws[4] = {weights.stride(0), weights.stride(1), weights.stride(2), weights.stride(3)};
  const bool direct = !kSoftmax && std::is_same_v<scalar_t, T> && ws[3] == 1 && ws[1] == plane && ws[2] == bw;
  const scalar_t* dp = disp.const_data_ptr<scalar_t>();
  const scalar_t* wp = weights.const_data_ptr<scalar_t>();
  scalar_t* op = out.data_ptr<scalar_t>();
  at::parallel_for(0, u.B * h, 1, [&](int64_t begin, int64_t end) {
    std::vector<T> buf(9 * bw + (direct ? 0 : 10 * bw) + (kSoftmax ? 2 * bw : 0));
    T* tap = buf.data();
    T* wconv = tap + 9 * bw;
    T* acc = wconv + 9 * bw;
    T* m = acc + bw;  // the softmax's scratch rows
    T* sum = m + bw;
    for (int64_t item = begin; item < end; ++item) {
      const int64_t b = item / h;
      const int64_t y0 = item % h;
      expand_taps(dp + b * h * w, h, w, s, y0, tap);
      for (int64_t Y = y0 * s; Y < y0 * s + s; ++Y) {
        const scalar_t* wrow = wp + b * ws[0] + Y * ws[2];
        scalar_t* orow = op + b * plane + Y * bw;
        if constexpr (std::is_same_v<scalar_t, T>) {
          if (direct) {
            weighted9(wrow, plane, tap, bw, bw, orow);
            continue;
          }
        }
        gather_row9(wrow, ws, bw, wconv);
        T* dst = acc;
        if constexpr (std::is_same_v<scalar_t, T>) dst = orow;
        if constexpr (kSoftmax) {
          softmax_weighted9(wconv, bw, tap, bw, bw, m, sum, dst);
        } else {
          weighted9(wconv, bw, tap, bw, bw, dst);
        }
        if constexpr (!std::is_same_v<scalar_t, T>) {
          for (int64_t X = 0; X < bw; ++X) orow[X] = static_cast<scalar_t>(acc[X]);
        }
      }
    }
  });
}

template <typename scalar_t>
void upsample_backward_impl(const at::Tensor& grad, const at::Tensor& disp, const at::Tensor& weights, at::Tensor& gd,
                            at::Tensor& gw, const UpShape& u) {
  using T = at::opmath_type<scalar_t>;
  constexpr bool kDirect = std::is_same_v<scalar_t, T>;
  const int64_t h = u.h, w = u.w, s = u.s, bh = s * h, bw = s * w;
  const int64_t plane = bh * bw;
  const scalar_t* dp = disp.const_data_ptr<scalar_t>();
  const scalar_t* wp = weights.const_data_ptr<scalar_t>();
  const scalar_t* gp = grad.const_data_ptr<scalar_t>();
  scalar_t* gdp = gd.data_ptr<scalar_t>();
  scalar_t* gwp = gw.data_ptr<scalar_t>();
  // blocks[b][y0][k][xb] = sum over the s x s block (y0, xb) of g * w[k].
  std::vector<T> blocks(static_cast<size_t>(u.B * h * 9 * w));
  T* blp = blocks.data();
  at::parallel_for(0, u.B * h, 1, [&](int64_t begin, int64_t end) {
    std::vector<T> buf(9 * bw + 2 * bw + (kDirect ? 0 : 2 * bw));
    T* tap = buf.data();
    T* prod = tap + 9 * bw;
    T* gconv = prod + bw;
    T* wconv = gconv + bw;
    T* tmp = wconv + bw;
    for (int64_t item = begin; item < end; ++item) {
      const int64_t b = item / h;
      const int64_t y0 = item % h;
      expand_taps(dp + b * h * w, h, w, s, y0, tap);
      T* bl = blp + item * 9 * w;
      for (int64_t i = 0; i < 9 * w; ++i) bl[i] = T(0);
      for (int64_t Y = y0 * s; Y < y0 * s + s; ++Y) {
        const scalar_t* grow = gp + b * plane + Y * bw;
        const T* g;
        if constexpr (kDirect) {
          g = grow;
        } else {
          for (int64_t X = 0; X < bw; ++X) gconv[X] = static_cast<T>(grow[X]);
          g = gconv;
        }
        for (int64_t k = 0; k < 9; ++k) {
          const scalar_t* wrow = wp + b * 9 * plane + k * plane + Y * bw;
          scalar_t* gwrow = gwp + b * 9 * plane + k * plane + Y * bw;
          const T* wk;
          if constexpr (kDirect) {
            mul_row(g, tap + k * bw, bw, gwrow);
            wk = wrow;
          } else {
            mul_row(g, tap + k * bw, bw, tmp);
            for (int64_t X = 0; X < bw; ++X) gwrow[X] = static_cast<scalar_t>(tmp[X]);
            for (int64_t X = 0; X < bw; ++X) wconv[X] = static_cast<T>(wrow[X]);
            wk = wconv;
          }
          mul_row(g, wk, bw, prod);
          T* blk = bl + k * w;
          for (int64_t xb = 0; xb < w; ++xb) {
            T acc = blk[xb];
            for (int64_t i = 0; i < s; ++i) acc += prod[xb * s + i];
            blk[xb] = acc;
          }
        }
      }
    }
  });
  // grad_disp[y][x] = sum over the taps k of the block sum at (y - ky + 1, x - kx + 1).
  at::parallel_for(0, u.B * h, 1, [&](int64_t begin, int64_t end) {
    for (int64_t item = begin; item < end; ++item) {
      const int64_t b = item / h;
      const int64_t y = item % h;
      scalar_t* dst = gdp + item * w;
      for (int64_t x = 0; x < w; ++x) {
        T acc = T(0);
        for (int64_t ky = 0; ky < 3; ++ky) {
          const int64_t ys = y - ky + 1;
          if (ys < 0 || ys >= h) continue;
          const T* bl = blp + (b * h + ys) * 9 * w;
          for (int64_t kx = 0; kx < 3; ++kx) {
            const int64_t xs = x - kx + 1;
            if (xs < 0 || xs >= w) continue;
            acc += bl[(ky * 3 + kx) * w + xs];
          }
        }
        dst[x] = static_cast<scalar_t>(acc);
      }
    }
  });
}

// The backward of softmax_context_upsample: the softmax's weights, written (B, 9, H, W) once; the
// context_upsample backward with them; then, row by row, the softmax's Jacobian on the weights'
// gradient in place. A fixed order everywhere: the same bits at any thread count.
template <typename scalar_t>
void softmax_upsample_backward_impl(const at::Tensor& grad, const at::Tensor& disp, const at::Tensor& logits,
                                    at::Tensor& gd, at::Tensor& gl, const UpShape& u) {
  using T = at::opmath_type<scalar_t>;
  const int64_t bh = u.s * u.h, bw = u.s * u.w, plane = bh * bw;
  const int64_t ls[4] = {logits.stride(0), logits.stride(1), logits.stride(2), logits.stride(3)};
  const scalar_t* lp = logits.const_data_ptr<scalar_t>();
  at::Tensor weights = at::empty({u.B, 9, bh, bw}, logits.options().memory_format(at::MemoryFormat::Contiguous));
  scalar_t* wp = weights.data_ptr<scalar_t>();
  at::parallel_for(0, u.B * bh, 1, [&](int64_t begin, int64_t end) {
    std::vector<T> buf(11 * bw);
    T* row = buf.data();
    T* m = row + 9 * bw;
    T* sum = m + bw;
    for (int64_t item = begin; item < end; ++item) {
      const int64_t b = item / bh, Y = item % bh;
      gather_row9(lp + b * ls[0] + Y * ls[2], ls, bw, row);
      softmax9(row, bw, bw, m, sum);
      for (int64_t k = 0; k < 9; ++k) {
        scalar_t* wrow = wp + b * 9 * plane + k * plane + Y * bw;
        for (int64_t X = 0; X < bw; ++X) wrow[X] = static_cast<scalar_t>(row[k * bw + X]);
      }
    }
  });
  upsample_backward_impl<scalar_t>(grad, disp, weights, gd, gl, u);
  scalar_t* gp = gl.data_ptr<scalar_t>();
  constexpr bool kDirect = std::is_same_v<scalar_t, T>;  // float32 / float64: in place, no row copies
  at::parallel_for(0, u.B * bh, 1, [&](int64_t begin, int64_t end) {
    std::vector<T> buf(kDirect ? bw : 19 * bw);
    T* dot = buf.data();
    T* wr = dot + bw;
    T* gr = wr + 9 * bw;
    for (int64_t item = begin; item < end; ++item) {
      const int64_t b = item / bh, Y = item % bh;
      const int64_t off = b * 9 * plane + Y * bw;
      if constexpr (kDirect) {
        softmax9_backward(wp + off, gp + off, plane, bw, dot);
      } else {
        for (int64_t k = 0; k < 9; ++k)
          for (int64_t X = 0; X < bw; ++X) {
            wr[k * bw + X] = static_cast<T>(wp[off + k * plane + X]);
            gr[k * bw + X] = static_cast<T>(gp[off + k * plane + X]);
          }
        softmax9_backward(wr, gr, bw, bw, dot);
        for (int64_t k = 0; k < 9; ++k)
          for (int64_t X = 0; X < bw; ++X) gp[off + k * plane + X] = static_cast<scalar_t>(gr[k * bw + X]);
      }
    }
  });
}

}  // namespace

at::Tensor context_upsample_cpu(const at::Tensor& disp_in, const at::Tensor& weights_in) {
  const UpShape u = check_upsample_args(disp_in, weights_in);
  const at::Tensor disp = disp_in.contiguous();
  at::Tensor out = at::empty({u.B, 1, u.s * u.h, u.s * u.w}, disp.options());
  if (out.numel() == 0) return out;
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kBFloat16, at::kHalf, disp.scalar_type(), "context_upsample",
                                  [&] { upsample_forward_impl<scalar_t, false>(disp, weights_in, out, u); });
  return out;
}

at::Tensor softmax_context_upsample_cpu(const at::Tensor& disp_in, const at::Tensor& logits) {
  const UpShape u = check_upsample_args(disp_in, logits, "logits");
  const at::Tensor disp = disp_in.contiguous();
  at::Tensor out = at::empty({u.B, 1, u.s * u.h, u.s * u.w}, disp.options());
  if (out.numel() == 0) return out;
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kBFloat16, at::kHalf, disp.scalar_type(), "softmax_context_upsample",
                                  [&] { upsample_forward_impl<scalar_t, true>(disp, logits, out, u); });
  return out;
}

std::tuple<at::Tensor, at::Tensor> context_upsample_backward_cpu(const at::Tensor& grad_in, const at::Tensor& disp_in,
                                                                 const at::Tensor& weights_in) {
  const UpShape u = check_upsample_args(disp_in, weights_in);
  check_float_tensor(grad_in, "grad");
  check_shape(grad_in, "grad", {u.B, 1, u.s * u.h, u.s * u.w}, "(B, 1, s*h, s*w)");
  check_same_dtype(grad_in, "grad", disp_in, "disp");
  const at::Tensor disp = disp_in.contiguous();
  const at::Tensor weights = weights_in.contiguous();
  const at::Tensor grad = grad_in.contiguous();
  at::Tensor gd = at::empty({u.B, 1, u.h, u.w}, disp.options());
  at::Tensor gw = at::empty({u.B, 9, u.s * u.h, u.s * u.w}, weights.options());
  if (gd.numel() == 0) return {gd, gw};
  advise_huge_pages(gw);
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kBFloat16, at::kHalf, disp.scalar_type(), "context_upsample_backward",
                                  [&] { upsample_backward_impl<scalar_t>(grad, disp, weights, gd, gw, u); });
  return {gd, gw};
}

std::tuple<at::Tensor, at::Tensor> softmax_context_upsample_backward_cpu(const at::Tensor& grad_in,
                                                                         const at::Tensor& disp_in,
                                                                         const at::Tensor& logits) {
  const UpShape u = check_upsample_args(disp_in, logits, "logits");
  check_float_tensor(grad_in, "grad");
  check_shape(grad_in, "grad", {u.B, 1, u.s * u.h, u.s * u.w}, "(B, 1, s*h, s*w)");
  check_same_dtype(grad_in, "grad", disp_in, "disp");
  const at::Tensor disp = disp_in.contiguous();
  const at::Tensor grad = grad_in.contiguous();
  at::Tensor gd = at::empty({u.B, 1, u.h, u.w}, disp.options());
  at::Tensor gl =
      at::empty({u.B, 9, u.s * u.h, u.s * u.w}, logits.options().memory_format(at::MemoryFormat::Contiguous));
  if (gd.numel() == 0) return {gd, gl};
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kBFloat16, at::kHalf, disp.scalar_type(), "softmax_context_upsample_backward",
                                  [&] { softmax_upsample_backward_impl<scalar_t>(grad, disp, logits, gd, gl, u); });
  return {gd, gl};
}

}  // namespace ghoststereo
