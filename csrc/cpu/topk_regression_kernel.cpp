// Top-k softmax disparity regression (CoEx / CGI-Stereo).
//
// Work item = one batch element and a chunk of kChunk consecutive pixels. Selection keeps k
// (value, index) lanes per pixel sorted best-first and inserts each disparity with a
// branch-free compare-and-swap cascade over the chunk, so the pixel loop vectorises. "Best"
// is torch.topk's order with a fixed tie rule: larger value first, NaN above everything, and
// on equal values the lower index first.
#include "../ghoststereo.h"
#include "checks.h"

#include <algorithm>
#include <cmath>
#include <limits>
#include <vector>

namespace ghoststereo {
namespace {

constexpr int64_t kChunk = 256;
constexpr int64_t kRowBlock = 16;  // rows per staged block of the backward's gradient

template <typename T>
inline void select_topk_impl(const T* __restrict src, int64_t ld, int64_t D, int64_t n, int64_t k, T* __restrict tv,
                             int32_t* __restrict ti, T* __restrict cv, int32_t* __restrict ci) {
  for (int64_t j = 0; j < k; ++j) {
    for (int64_t x = 0; x < n; ++x) {
      tv[j * kChunk + x] = -std::numeric_limits<T>::infinity();
      ti[j * kChunk + x] = std::numeric_limits<int32_t>::max();  // loses to any real entry
    }
  }
  for (int64_t d = 0; d < D; ++d) {
    const T* row = src + d * ld;
    const int32_t di = static_cast<int32_t>(d);
    for (int64_t x = 0; x < n; ++x) {
      cv[x] = row[x];
      ci[x] = di;
    }
    for (int64_t j = 0; j < k; ++j) {
      T* tvj = tv + j * kChunk;
      int32_t* tij = ti + j * kChunk;
      for (int64_t x = 0; x < n; ++x) {
        const T v = cv[x], t = tvj[x];
        const int32_t iv = ci[x], it = tij[x];
        const bool vn = v != v, tn = t != t;
        const bool take = (v > t) | (vn & !tn) | (((v == t) | (vn & tn)) & (iv < it));
        tvj[x] = take ? v : t;
        tij[x] = take ? iv : it;
        cv[x] = take ? t : v;
        ci[x] = take ? it : iv;
      }
    }
  }
}
GS_CLONES void select_topk(const float* src, int64_t ld, int64_t D, int64_t n, int64_t k, float* tv, int32_t* ti,
                           float* cv, int32_t* ci) {
  select_topk_impl(src, ld, D, n, k, tv, ti, cv, ci);
}
GS_CLONES void select_topk(const double* src, int64_t ld, int64_t D, int64_t n, int64_t k, double* tv, int32_t* ti,
                           double* cv, int32_t* ci) {
  select_topk_impl(src, ld, D, n, k, tv, ti, cv, ci);
}

// k = 2, the network's case: the two lanes are seeded from rows 0 and 1, and every later
// row has a larger index than both, so it only needs to beat a lane strictly to enter.
template <typename T>
inline bool beats(T v, T t) {
  return (v > t) | ((v != v) & (t == t));
}
template <typename T>
inline void select_top2_impl(const T* __restrict src, int64_t ld, int64_t D, int64_t n, T* __restrict tv,
                             int32_t* __restrict ti) {
  T* __restrict t0 = tv;
  T* __restrict t1 = tv + kChunk;
  int32_t* __restrict i0 = ti;
  int32_t* __restrict i1 = ti + kChunk;
  const T* r0 = src;
  const T* r1 = src + ld;
  for (int64_t x = 0; x < n; ++x) {
    const T a = r0[x], b = r1[x];
    const bool sw = beats(b, a);
    t0[x] = sw ? b : a;
    t1[x] = sw ? a : b;
    i0[x] = sw ? 1 : 0;
    i1[x] = sw ? 0 : 1;
  }
  for (int64_t d = 2; d < D; ++d) {
    const T* row = src + d * ld;
    const int32_t di = static_cast<int32_t>(d);
    for (int64_t x = 0; x < n; ++x) {
      const T v = row[x], a = t0[x], b = t1[x];
      const int32_t ia = i0[x], ib = i1[x];
      const bool w0 = beats(v, a);
      const bool w1 = beats(v, b);
      const T nb = w1 ? v : b;
      const int32_t nib = w1 ? di : ib;
      t0[x] = w0 ? v : a;
      i0[x] = w0 ? di : ia;
      t1[x] = w0 ? a : nb;
      i1[x] = w0 ? ia : nib;
    }
  }
}
GS_CLONES void select_top2(const float* src, int64_t ld, int64_t D, int64_t n, float* tv, int32_t* ti) {
  select_top2_impl(src, ld, D, n, tv, ti);
}
GS_CLONES void select_top2(const double* src, int64_t ld, int64_t D, int64_t n, double* tv, int32_t* ti) {
  select_top2_impl(src, ld, D, n, tv, ti);
}

template <typename T>
void select_any(const T* src, int64_t ld, int64_t D, int64_t n, int64_t k, T* tv, int32_t* ti, T* cv, int32_t* ci) {
  if (k == 2) {
    select_top2(src, ld, D, n, tv, ti);
  } else {
    select_topk(src, ld, D, n, k, tv, ti, cv, ci);
  }
}

// dst[d][x] = the gradient of the lane whose index is d, else 0, for every d: each element
// is written once, with no read-modify-write of the (cold) output for k = 2.
template <typename T>
inline void scatter_rows_impl(const T* __restrict gj, const int32_t* __restrict ij, int64_t k, int64_t n, int64_t D,
                              T* __restrict dst, int64_t ld) {
  for (int64_t d = 0; d < D; ++d) {
    T* __restrict row = dst + d * ld;
    const int32_t di = static_cast<int32_t>(d);
    if (k == 2) {
      const T* g0 = gj;
      const T* g1 = gj + kChunk;
      const int32_t* i0 = ij;
      const int32_t* i1 = ij + kChunk;
      for (int64_t x = 0; x < n; ++x) row[x] = i0[x] == di ? g0[x] : (i1[x] == di ? g1[x] : T(0));
      continue;
    }
    for (int64_t x = 0; x < n; ++x) row[x] = ij[x] == di ? gj[x] : T(0);
    for (int64_t j = 1; j < k; ++j) {
      const T* g = gj + j * kChunk;
      const int32_t* id = ij + j * kChunk;
      for (int64_t x = 0; x < n; ++x) row[x] = id[x] == di ? g[x] : row[x];
    }
  }
}
GS_CLONES void scatter_rows(const float* gj, const int32_t* ij, int64_t k, int64_t n, int64_t D, float* dst,
                            int64_t ld) {
  scatter_rows_impl(gj, ij, k, n, D, dst, ld);
}
GS_CLONES void scatter_rows(const double* gj, const int32_t* ij, int64_t k, int64_t n, int64_t D, double* dst,
                            int64_t ld) {
  scatter_rows_impl(gj, ij, k, n, D, dst, ld);
}

// Softmax over the k lanes (sorted best-first, so lane 0 holds the max) and its index mean.
template <typename T>
inline void softmax_lanes(const T* tv, const int32_t* ti, int64_t k, int64_t x, T* prob, T& out) {
  if (k == 2) {  // same operations as the general loop, without the loops
    const T e = std::exp(tv[kChunk + x] - tv[x]);
    const T sum = T(1) + e;
    prob[0] = T(1) / sum;
    prob[1] = e / sum;
    out = prob[0] * static_cast<T>(ti[x]) + prob[1] * static_cast<T>(ti[kChunk + x]);
    return;
  }
  const T m = tv[x];
  T sum = T(0);
  for (int64_t j = 0; j < k; ++j) {
    prob[j] = std::exp(tv[j * kChunk + x] - m);
    sum += prob[j];
  }
  T acc = T(0);
  for (int64_t j = 0; j < k; ++j) {
    prob[j] = prob[j] / sum;
    acc += prob[j] * static_cast<T>(ti[j * kChunk + x]);
  }
  out = acc;
}

void check_cost(const at::Tensor& cost) {
  check_float_tensor(cost, "cost");
  check_dims(cost, "cost", 4, "(B, D, H, W)");
  TORCH_CHECK_VALUE(cost.size(1) < std::numeric_limits<int32_t>::max(), "cost: D must be below 2^31 - 1, got ",
                    cost.size(1));
}

template <typename scalar_t>
void topk_forward_impl(const at::Tensor& cost, int64_t k, at::Tensor& out, at::Tensor& idx) {
  using T = at::opmath_type<scalar_t>;
  const int64_t B = cost.size(0), D = cost.size(1), HW = cost.size(2) * cost.size(3);
  const int64_t nchunk = (HW + kChunk - 1) / kChunk;
  const scalar_t* cp = cost.const_data_ptr<scalar_t>();
  scalar_t* op = out.data_ptr<scalar_t>();
  int64_t* ip = idx.data_ptr<int64_t>();
  at::parallel_for(0, B * nchunk, 1, [&](int64_t begin, int64_t end) {
    constexpr bool kDirect = std::is_same_v<scalar_t, T>;
    std::vector<T> vbuf(2 * k * kChunk + kChunk + k + (kDirect ? 0 : D * kChunk));
    std::vector<int32_t> ibuf(k * kChunk + kChunk);
    T* tv = vbuf.data();
    T* cv = tv + k * kChunk;
    T* prob = cv + kChunk;
    T* conv = prob + k;
    int32_t* ti = ibuf.data();
    int32_t* ci = ti + k * kChunk;
    for (int64_t item = begin; item < end; ++item) {
      const int64_t b = item / nchunk;
      const int64_t p0 = (item % nchunk) * kChunk;
      const int64_t n = std::min(kChunk, HW - p0);
      const scalar_t* src = cp + b * D * HW + p0;
      if constexpr (kDirect) {
        select_any(src, HW, D, n, k, tv, ti, cv, ci);
      } else {
        for (int64_t d = 0; d < D; ++d)
          for (int64_t x = 0; x < n; ++x) conv[d * kChunk + x] = static_cast<T>(src[d * HW + x]);
        select_any(conv, kChunk, D, n, k, tv, ti, cv, ci);
      }
      for (int64_t x = 0; x < n; ++x) {
        T o;
        softmax_lanes(tv, ti, k, x, prob, o);
        op[b * HW + p0 + x] = static_cast<scalar_t>(o);
      }
      for (int64_t j = 0; j < k; ++j) {
        int64_t* dst = ip + (b * k + j) * HW + p0;
        const int32_t* s = ti + j * kChunk;
        for (int64_t x = 0; x < n; ++x) dst[x] = s[x];
      }
    }
  });
}

template <typename scalar_t>
void topk_backward_impl(const at::Tensor& grad, const at::Tensor& cost, const at::Tensor& out, const at::Tensor& idx,
                        at::Tensor& gc) {
  using T = at::opmath_type<scalar_t>;
  const int64_t B = cost.size(0), D = cost.size(1), HW = cost.size(2) * cost.size(3);
  const int64_t k = idx.size(1);
  const int64_t nchunk = (HW + kChunk - 1) / kChunk;
  const scalar_t* cp = cost.const_data_ptr<scalar_t>();
  const scalar_t* gp = grad.const_data_ptr<scalar_t>();
  const scalar_t* op = out.const_data_ptr<scalar_t>();
  const int64_t* ip = idx.const_data_ptr<int64_t>();
  scalar_t* gcp = gc.data_ptr<scalar_t>();
  at::parallel_for(0, B * nchunk, 1, [&](int64_t begin, int64_t end) {
    std::vector<T> vbuf(2 * k * kChunk + k + kRowBlock * kChunk);
    std::vector<int32_t> ibuf(2 * k * kChunk);
    T* tv = vbuf.data();
    T* gj = tv + k * kChunk;
    T* prob = gj + k * kChunk;
    T* row = prob + k;
    int32_t* ti = ibuf.data();
    int32_t* ts = ti + k * kChunk;
    for (int64_t item = begin; item < end; ++item) {
      const int64_t b = item / nchunk;
      const int64_t p0 = (item % nchunk) * kChunk;
      const int64_t n = std::min(kChunk, HW - p0);
      const scalar_t* cb = cp + b * D * HW + p0;
      for (int64_t j = 0; j < k; ++j) {
        const int64_t* src = ip + (b * k + j) * HW + p0;
        for (int64_t x = 0; x < n; ++x) {
          const int64_t i = src[x];
          TORCH_CHECK_VALUE(i >= 0 && i < D, "indices: expected values in [0, D=", D, "), got ", i);
          ti[j * kChunk + x] = static_cast<int32_t>(i);
          tv[j * kChunk + x] = static_cast<T>(cb[i * HW + x]);
        }
      }
      // d out / d c_j = p_j (i_j - out): recompute p_j from the selected costs.
      for (int64_t x = 0; x < n; ++x) {
        T unused;
        softmax_lanes(tv, ti, k, x, prob, unused);
        const T g = static_cast<T>(gp[b * HW + p0 + x]);
        const T o = static_cast<T>(op[b * HW + p0 + x]);
        for (int64_t j = 0; j < k; ++j) gj[j * kChunk + x] = g * (prob[j] * (static_cast<T>(ti[j * kChunk + x]) - o));
      }
      scalar_t* dst = gcp + b * D * HW + p0;
      if constexpr (std::is_same_v<scalar_t, T>) {
        // Staged in L1 a block of rows at a time, then streamed out: the (B, D, H, W) gradient
        // is the one large write of the backward, and it is cold.
        for (int64_t d0 = 0; d0 < D; d0 += kRowBlock) {
          const int64_t nr = std::min(kRowBlock, D - d0);
          for (int64_t j = 0; j < k * kChunk; ++j) ts[j] = ti[j] - static_cast<int32_t>(d0);
          scatter_rows(gj, ts, k, n, nr, row, kChunk);
          for (int64_t r = 0; r < nr; ++r) stream_store(dst + (d0 + r) * HW, row + r * kChunk, n);
        }
      } else {
        for (int64_t d0 = 0; d0 < D; d0 += kRowBlock) {
          const int64_t nr = std::min(kRowBlock, D - d0);
          // Lanes hold absolute indices: shift them so that row d0 + r is row r of the buffer.
          for (int64_t j = 0; j < k * kChunk; ++j) ts[j] = ti[j] - static_cast<int32_t>(d0);
          scatter_rows(gj, ts, k, n, nr, row, kChunk);
          for (int64_t r = 0; r < nr; ++r)
            for (int64_t x = 0; x < n; ++x) dst[(d0 + r) * HW + x] = static_cast<scalar_t>(row[r * kChunk + x]);
        }
      }
    }
    stream_fence();
  });
}

}  // namespace

std::tuple<at::Tensor, at::Tensor> topk_regression_cpu(const at::Tensor& cost_in, int64_t k) {
  check_cost(cost_in);
  const int64_t D = cost_in.size(1);
  TORCH_CHECK_VALUE(k >= 1 && k <= D, "k: expected an integer in [1, D=", D, "], got ", k);
  const at::Tensor cost = cost_in.contiguous();
  const int64_t B = cost.size(0), H = cost.size(2), W = cost.size(3);
  at::Tensor out = at::empty({B, 1, H, W}, cost.options());
  at::Tensor idx = at::empty({B, k, H, W}, cost.options().dtype(at::kLong));
  if (out.numel() == 0) return {out, idx};
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kBFloat16, at::kHalf, cost.scalar_type(), "topk_regression",
                                  [&] { topk_forward_impl<scalar_t>(cost, k, out, idx); });
  return {out, idx};
}

at::Tensor topk_regression_backward_cpu(const at::Tensor& grad_in, const at::Tensor& cost_in, const at::Tensor& out_in,
                                        const at::Tensor& idx_in) {
  check_cost(cost_in);
  check_float_tensor(grad_in, "grad");
  check_float_tensor(out_in, "out");
  const int64_t B = cost_in.size(0), D = cost_in.size(1), H = cost_in.size(2), W = cost_in.size(3);
  check_shape(grad_in, "grad", {B, 1, H, W}, "(B, 1, H, W)");
  check_shape(out_in, "out", {B, 1, H, W}, "(B, 1, H, W)");
  TORCH_CHECK_VALUE(idx_in.dim() == 4 && idx_in.size(0) == B && idx_in.size(1) >= 1 && idx_in.size(1) <= D &&
                        idx_in.size(2) == H && idx_in.size(3) == W,
                    "indices: expected shape (B, k, H, W) with 1 <= k <= D=", D, ", got ", idx_in.sizes());
  TORCH_CHECK_VALUE(idx_in.scalar_type() == at::kLong, "indices: expected int64, got ", idx_in.scalar_type());
  check_same_device(idx_in, "indices", cost_in, "cost");
  check_same_dtype(grad_in, "grad", cost_in, "cost");
  check_same_dtype(out_in, "out", cost_in, "cost");
  const at::Tensor cost = cost_in.contiguous();
  const at::Tensor grad = grad_in.contiguous();
  const at::Tensor out = out_in.contiguous();
  const at::Tensor idx = idx_in.contiguous();
  at::Tensor gc = at::empty({B, D, H, W}, cost.options());
  if (gc.numel() == 0) return gc;
  advise_huge_pages(gc);
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kBFloat16, at::kHalf, cost.scalar_type(), "topk_regression_backward",
                                  [&] { topk_backward_impl<scalar_t>(grad, cost, out, idx, gc); });
  return gc;
}

}  // namespace ghoststereo
