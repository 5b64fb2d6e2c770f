// Group-wise correlation cost volume (GwcNet), optionally on L2-normalised groups (CGI-Stereo).
//
// Forward work item = one (batch, group, block of kRowBlock image rows). The item gathers its
// C/G input rows of left and right (any strides, any float dtype) into a small opmath buffer,
// normalises them there if asked, and streams each of the D output planes' rows of the block
// out once. Nothing B x C x D x H x W is ever materialised, and the backward (one item per
// (batch, group, row)) recomputes the normalisation from the saved inputs.
// Each output element is produced by one item in a fixed order: bitwise the same result for
// any thread count.
#include "../ghoststereo.h"
#include "checks.h"
#include "vector_act.h"

#include <algorithm>
#include <cmath>
#include <vector>

namespace ghoststereo {
namespace {

// ---- hot loops (opmath types only, cloned per ISA) ------------------------------------

// The forward's loops never fuse a multiply and an add (a GCC pragma): the plain and the channels-last
// volume (two loop nests) then hold the same bits on every CPU and in every clone, FMA or not.
#pragma GCC push_options
#pragma GCC optimize("fp-contract=off")

// out[x] = inv * sum_c l[c][x + d] * r[c][x] for x < w - d, c ascending. The common group
// sizes get a fixed-size channel loop, so that each x vector keeps its sum in a register and
// goes straight to the output; other sizes accumulate in acc first.
template <typename T, int CPG>
inline void corr_row_fixed(const T* __restrict l, const T* __restrict r, int64_t w, int64_t d, T inv,
                           T* __restrict out) {
  const int64_t n = w - d;
  const T* l0 = l + d;
  for (int64_t x = 0; x < n; ++x) {
    T s = l0[x] * r[x];
    for (int c = 1; c < CPG; ++c) s += l0[c * w + x] * r[c * w + x];
    out[x] = s * inv;
  }
}
template <typename T>
inline void corr_row_impl(const T* __restrict l, const T* __restrict r, int64_t cpg, int64_t w, int64_t d, T inv,
                          T* __restrict acc, T* __restrict out) {
  switch (cpg) {
    case 1: return corr_row_fixed<T, 1>(l, r, w, d, inv, out);
    case 2: return corr_row_fixed<T, 2>(l, r, w, d, inv, out);
    case 3: return corr_row_fixed<T, 3>(l, r, w, d, inv, out);
    case 4: return corr_row_fixed<T, 4>(l, r, w, d, inv, out);
    case 6: return corr_row_fixed<T, 6>(l, r, w, d, inv, out);
    case 8: return corr_row_fixed<T, 8>(l, r, w, d, inv, out);
    case 12: return corr_row_fixed<T, 12>(l, r, w, d, inv, out);
    case 16: return corr_row_fixed<T, 16>(l, r, w, d, inv, out);
    default: break;
  }
  const int64_t n = w - d;
  const T* l0 = l + d;
  for (int64_t x = 0; x < n; ++x) acc[x] = l0[x] * r[x];
  for (int64_t c = 1; c < cpg; ++c) {
    const T* lc = l + c * w + d;
    const T* rc = r + c * w;
    for (int64_t x = 0; x < n; ++x) acc[x] += lc[x] * rc[x];
  }
  for (int64_t x = 0; x < n; ++x) out[x] = acc[x] * inv;
}
// Baseline code on every CPU, not GS_CLONES: GCC kept corr_row_impl out of line, so the clones
// were jumps to one SSE2 copy. Inlined into AVX2 clones (flatten) the forward was no faster on a
// 2-core Zen 3 (8-10 ms either way at 48 x 136 x 240, D = 48): the volume's writes bound it.
void corr_row(const float* l, const float* r, int64_t cpg, int64_t w, int64_t d, float inv, float* acc, float* out) {
  corr_row_impl(l, r, cpg, w, d, inv, acc, out);
}
void corr_row(const double* l, const double* r, int64_t cpg, int64_t w, int64_t d, double inv, double* acc,
              double* out) {
  corr_row_impl(l, r, cpg, w, d, inv, acc, out);
}

// v[c][x] /= (||v[:, x]|| + eps) in place; the norms are left in nrm.
template <typename T>
inline void normalize_cols_impl(T* __restrict v, int64_t cpg, int64_t w, T* __restrict nrm) {
  const T eps = static_cast<T>(kNormEps);
  for (int64_t x = 0; x < w; ++x) nrm[x] = v[x] * v[x];
  for (int64_t c = 1; c < cpg; ++c) {
    const T* vc = v + c * w;
    for (int64_t x = 0; x < w; ++x) nrm[x] += vc[x] * vc[x];
  }
  for (int64_t x = 0; x < w; ++x) nrm[x] = std::sqrt(nrm[x]);
  for (int64_t c = 0; c < cpg; ++c) {
    T* vc = v + c * w;
    for (int64_t x = 0; x < w; ++x) vc[x] = vc[x] / (nrm[x] + eps);
  }
}
GS_CLONES void normalize_cols(float* v, int64_t cpg, int64_t w, float* nrm) {
  normalize_cols_impl(v, cpg, w, nrm);
}
GS_CLONES void normalize_cols(double* v, int64_t cpg, int64_t w, double* nrm) {
  normalize_cols_impl(v, cpg, w, nrm);
}

// The channels-last forward's layout of one image row: p[x][c][g] = v[g * cpg + c] at pixel x,
// so that the G groups of one pixel and channel are one vector (kGroupLanes lanes at a time).
constexpr int64_t kGroupLanes = 8;

// Each pixel's G groups of p[x] divided by (their norm + eps), as normalize_cols does to columns.
template <typename T>
inline void normalize_pixels_impl(T* __restrict p, int64_t cpg, int64_t G, int64_t w) {
  using V = typename Vec<T, kGroupLanes>::type;
  const V eps = V{} + static_cast<T>(kNormEps);
  for (int64_t x = 0; x < w; ++x) {
    T* px = p + x * cpg * G;
    for (int64_t g = 0; g < G; g += kGroupLanes) {
      V v, n;
      vload(v, px + g);
      n = v * v;
      for (int64_t c = 1; c < cpg; ++c) {
        vload(v, px + c * G + g);
        n = n + v * v;
      }
      for (int i = 0; i < kGroupLanes; ++i) n[i] = std::sqrt(n[i]);
      const V den = n + eps;
      for (int64_t c = 0; c < cpg; ++c) {
        vload(v, px + c * G + g);
        vstore(px + c * G + g, v / den);
      }
    }
  }
}
GS_CLONES __attribute__((flatten)) void normalize_pixels(float* p, int64_t cpg, int64_t G, int64_t w) {
  normalize_pixels_impl(p, cpg, G, w);
}
GS_CLONES __attribute__((flatten)) void normalize_pixels(double* p, int64_t cpg, int64_t G, int64_t w) {
  normalize_pixels_impl(p, cpg, G, w);
}

// out[i][g] = inv * sum_c l[x][c][g] * r[x - d][c][g] for the n pixels x = x0 + i (0 where x < d),
// c ascending: corr_row's arithmetic, G groups per vector instead of W pixels.
template <typename T>
inline void corr_pixels_impl(const T* __restrict l, const T* __restrict r, int64_t cpg, int64_t G, int64_t x0,
                             int64_t n, int64_t d, T inv, T* __restrict out) {
  using V = typename Vec<T, kGroupLanes>::type;
  const int64_t C = cpg * G;
  for (int64_t i = 0; i < n; ++i) {
    const int64_t x = x0 + i;
    T* o = out + i * G;
    if (x < d) {
      for (int64_t g = 0; g < G; ++g) o[g] = T(0);
      continue;
    }
    const T* lx = l + x * C;
    const T* rx = r + (x - d) * C;
    for (int64_t g = 0; g < G; g += kGroupLanes) {
      V a, b;
      vload(a, lx + g);
      vload(b, rx + g);
      V s = a * b;
      for (int64_t c = 1; c < cpg; ++c) {
        vload(a, lx + c * G + g);
        vload(b, rx + c * G + g);
        s = s + a * b;
      }
      vstore(o + g, s * inv);
    }
  }
}
GS_CLONES __attribute__((flatten)) void corr_pixels(const float* l, const float* r, int64_t cpg, int64_t G, int64_t x0,
                                                    int64_t n, int64_t d, float inv, float* out) {
  corr_pixels_impl(l, r, cpg, G, x0, n, d, inv, out);
}
GS_CLONES __attribute__((flatten)) void corr_pixels(const double* l, const double* r, int64_t cpg, int64_t G,
                                                    int64_t x0, int64_t n, int64_t d, double inv, double* out) {
  corr_pixels_impl(l, r, cpg, G, x0, n, d, inv, out);
}

#pragma GCC pop_options

// dl[c][x] = sum_d g[d][x] r[c][x - d],  dr[c][x] = sum_d g[d][x + d] l[c][x + d]; d ascending.
template <typename T>
inline void corr_backward_impl(const T* __restrict g, const T* __restrict l, const T* __restrict r, int64_t cpg,
                               int64_t w, int64_t nd, T* __restrict dl, T* __restrict dr) {
  for (int64_t c = 0; c < cpg; ++c) {
    T* dlc = dl + c * w;
    T* drc = dr + c * w;
    const T* lc = l + c * w;
    const T* rc = r + c * w;
    for (int64_t x = 0; x < w; ++x) {
      dlc[x] = T(0);
      drc[x] = T(0);
    }
    for (int64_t d = 0; d < nd; ++d) {
      const T* gd = g + d * w + d;
      const T* ld = lc + d;
      T* dld = dlc + d;
      const int64_t n = w - d;
      for (int64_t x = 0; x < n; ++x) dld[x] += gd[x] * rc[x];
      for (int64_t x = 0; x < n; ++x) drc[x] += gd[x] * ld[x];
    }
  }
}
GS_CLONES void corr_backward(const float* g, const float* l, const float* r, int64_t cpg, int64_t w, int64_t nd,
                             float* dl, float* dr) {
  corr_backward_impl(g, l, r, cpg, w, nd, dl, dr);
}
GS_CLONES void corr_backward(const double* g, const double* l, const double* r, int64_t cpg, int64_t w, int64_t nd,
                             double* dl, double* dr) {
  corr_backward_impl(g, l, r, cpg, w, nd, dl, dr);
}

// Chain rule through y = v / (||v|| + eps), in place on dy. Mirrors autograd of the
// reference: the norm's gradient is taken as 0 where ||v|| = 0, so zero vectors give
// dy / eps, never NaN.
template <typename T>
inline void normalize_backward_impl(T* __restrict dy, const T* __restrict v, const T* __restrict nrm, int64_t cpg,
                                    int64_t w, T* __restrict tmp) {
  const T eps = static_cast<T>(kNormEps);
  for (int64_t x = 0; x < w; ++x) tmp[x] = dy[x] * v[x];
  for (int64_t c = 1; c < cpg; ++c) {
    const T* dyc = dy + c * w;
    const T* vc = v + c * w;
    for (int64_t x = 0; x < w; ++x) tmp[x] += dyc[x] * vc[x];
  }
  for (int64_t x = 0; x < w; ++x) {
    const T den = nrm[x] + eps;
    const T gn = -tmp[x] / (den * den);
    tmp[x] = nrm[x] > T(0) ? gn / nrm[x] : T(0);
  }
  for (int64_t c = 0; c < cpg; ++c) {
    T* dyc = dy + c * w;
    const T* vc = v + c * w;
    for (int64_t x = 0; x < w; ++x) dyc[x] = dyc[x] / (nrm[x] + eps) + vc[x] * tmp[x];
  }
}
GS_CLONES void normalize_backward(float* dy, const float* v, const float* nrm, int64_t cpg, int64_t w, float* tmp) {
  normalize_backward_impl(dy, v, nrm, cpg, w, tmp);
}
GS_CLONES void normalize_backward(double* dy, const double* v, const double* nrm, int64_t cpg, int64_t w, double* tmp) {
  normalize_backward_impl(dy, v, nrm, cpg, w, tmp);
}

// ---- gathers and stores (any dtype, any strides) ---------------------------------------

// One input of the volume as its loaders read it: the data and the four strides (any layout).
template <typename scalar_t>
struct Source {
  const scalar_t* data;
  int64_t st[4];
  explicit Source(const at::Tensor& t)
      : data(t.const_data_ptr<scalar_t>()), st{t.stride(0), t.stride(1), t.stride(2), t.stride(3)} {}
};

// dst[c][x] = src[b, c0 + c, y, x] as opmath.
template <typename scalar_t, typename T>
inline void load_rows(const Source<scalar_t>& in, int64_t b, int64_t c0, int64_t nc, int64_t y, int64_t w, T* dst) {
  const int64_t* st = in.st;
  for (int64_t c = 0; c < nc; ++c) {
    const scalar_t* src = in.data + b * st[0] + (c0 + c) * st[1] + y * st[2];
    T* out = dst + c * w;
    if (st[3] == 1) {
      for (int64_t x = 0; x < w; ++x) out[x] = static_cast<T>(src[x]);
    } else {
      for (int64_t x = 0; x < w; ++x) out[x] = static_cast<T>(src[x * st[3]]);
    }
  }
}

// dst[x][c][g] = src[b, g * cpg + c, y, x] as opmath: one image row in corr_pixels' layout.
template <typename scalar_t, typename T>
inline void load_pixels(const Source<scalar_t>& in, int64_t b, int64_t y, int64_t w, int64_t cpg, int64_t G, T* dst) {
  const int64_t* st = in.st;
  const scalar_t* row = in.data + b * st[0] + y * st[2];
  for (int64_t x = 0; x < w; ++x) {
    const scalar_t* px = row + x * st[3];
    T* out = dst + x * cpg * G;
    for (int64_t g = 0; g < G; ++g)
      for (int64_t c = 0; c < cpg; ++c) out[c * G + g] = static_cast<T>(px[(g * cpg + c) * st[1]]);
  }
}

// out[i] = src[i] for n values, streamed when no conversion is needed.
template <typename scalar_t, typename T>
inline void store_out(scalar_t* o, const T* src, int64_t n) {
  if constexpr (std::is_same_v<scalar_t, T>) {
    stream_store(o, src, n);
  } else {
    for (int64_t i = 0; i < n; ++i) o[i] = static_cast<scalar_t>(src[i]);
  }
}

struct GwcShape {
  int64_t B, C, H, W, G, D, cpg;
};

GwcShape check_gwc_args(const at::Tensor& left, const at::Tensor& right, int64_t max_disp, int64_t num_groups) {
  check_float_tensor(left, "left");
  check_float_tensor(right, "right");
  check_dims(left, "left", 4, "(B, C, H, W)");
  check_dims(right, "right", 4, "(B, C, H, W)");
  check_same_shape(right, "right", left, "left");
  check_same_dtype(right, "right", left, "left");
  TORCH_CHECK_VALUE(max_disp >= 1, "max_disp: expected an integer >= 1, got ", max_disp);
  TORCH_CHECK_VALUE(num_groups >= 1, "num_groups: expected an integer >= 1, got ", num_groups);
  const int64_t C = left.size(1);
  TORCH_CHECK_VALUE(C >= 1, "left: expected at least one channel, got shape ", left.sizes());
  TORCH_CHECK_VALUE(C % num_groups == 0, "num_groups: expected a divisor of the channel count C=", C, ", got ",
                    num_groups);
  return {left.size(0), C, left.size(2), left.size(3), num_groups, max_disp, C / num_groups};
}

// Rows of one output plane that a forward item produces together. Measured here (2 threads,
// 136 x 240 and 96 x 312, fresh output): 1 row per item beat 8 (the staging buffer of 8 rows
// then leaves L1, and the short per-plane streams are merged well enough by the
// write-combining buffers).
constexpr int64_t kRowBlock = 1;

template <typename scalar_t>
void gwc_forward_impl(const at::Tensor& left, const at::Tensor& right, at::Tensor& out, const GwcShape& s,
                      bool normalize) {
  using T = at::opmath_type<scalar_t>;
  const int64_t H = s.H, W = s.W, G = s.G, D = s.D, cpg = s.cpg;
  const int64_t HW = H * W;
  const int64_t nblk = (H + kRowBlock - 1) / kRowBlock;
  const Source<scalar_t> L(left), R(right);
  scalar_t* op = out.data_ptr<scalar_t>();
  const T inv = T(1) / static_cast<T>(cpg);  // the mean's 1/cpg
  at::parallel_for(0, s.B * G * nblk, 1, [&](int64_t begin, int64_t end) {
    const int64_t cw = cpg * W;
    std::vector<T> buf(2 * kRowBlock * cw + 2 * W + kRowBlock * W);
    T* lb = buf.data();
    T* rb = lb + kRowBlock * cw;
    T* acc = rb + kRowBlock * cw;
    T* nrm = acc + W;
    T* rows = nrm + W;  // kRowBlock output rows of one plane, staged in L1
    for (int64_t item = begin; item < end; ++item) {
      const int64_t blk = item % nblk;
      const int64_t bg = item / nblk;
      const int64_t g = bg % G;
      const int64_t b = bg / G;
      const int64_t y0 = blk * kRowBlock;
      const int64_t ny = std::min(kRowBlock, H - y0);
      for (int64_t r = 0; r < ny; ++r) {
        load_rows(L, b, g * cpg, cpg, y0 + r, W, lb + r * cw);
        load_rows(R, b, g * cpg, cpg, y0 + r, W, rb + r * cw);
        if (normalize) {
          normalize_cols(lb + r * cw, cpg, W, nrm);
          normalize_cols(rb + r * cw, cpg, W, nrm);
        }
      }
      scalar_t* obase = op + bg * D * HW + y0 * W;
      for (int64_t d = 0; d < D; ++d) {
        const int64_t nz = std::min(d, W);
        for (int64_t r = 0; r < ny; ++r) {
          T* row = rows + r * W;
          for (int64_t x = 0; x < nz; ++x) row[x] = T(0);
          if (d < W) corr_row(lb + r * cw, rb + r * cw, cpg, W, d, inv, acc, row + d);
        }
        store_out(obase + d * HW, rows, ny * W);
      }
    }
    stream_fence();
  });
}

// Pixels of one row that a channels-last forward item correlates at every disparity before it
// moves on: their left values and the right ones they meet (kPixelBlock + D pixels) stay in L1.
constexpr int64_t kPixelBlock = 32;

// Channels-last volume with G a multiple of the vector's lanes: the same work items as below, each
// row gathered pixel-major (load_pixels) so that corr_pixels writes the (x, g) blocks directly.
template <typename scalar_t>
void gwc_forward_pixels_impl(const at::Tensor& left, const at::Tensor& right, at::Tensor& out, const GwcShape& s,
                             bool normalize) {
  using T = at::opmath_type<scalar_t>;
  const int64_t H = s.H, W = s.W, G = s.G, D = s.D, cpg = s.cpg, C = s.C;
  const Source<scalar_t> L(left), R(right);
  scalar_t* op = out.data_ptr<scalar_t>();
  const T inv = T(1) / static_cast<T>(cpg);
  at::parallel_for(0, s.B * H, 1, [&](int64_t begin, int64_t end) {
    std::vector<T> buf(2 * C * W + kPixelBlock * G);
    T* lb = buf.data();
    T* rb = lb + C * W;
    T* block = rb + C * W;
    for (int64_t item = begin; item < end; ++item) {
      const int64_t y = item % H;
      const int64_t b = item / H;
      load_pixels(L, b, y, W, cpg, G, lb);
      load_pixels(R, b, y, W, cpg, G, rb);
      if (normalize) {
        normalize_pixels(lb, cpg, G, W);
        normalize_pixels(rb, cpg, G, W);
      }
      scalar_t* obase = op + (b * D * H + y) * W * G;
      for (int64_t x0 = 0; x0 < W; x0 += kPixelBlock) {
        const int64_t n = std::min(kPixelBlock, W - x0);
        for (int64_t d = 0; d < D; ++d) {
          corr_pixels(lb, rb, cpg, G, x0, n, d, inv, block);
          store_out(obase + d * H * W * G + x0 * G, block, n * G);
        }
      }
    }
    stream_fence();
  });
}

// Channels-last volume: memory (B, D, H, W, G), what oneDNN's 3D convs read. Work item = one
// (batch, image row) with all G groups, so that each (d, row) block of W * G outputs is
// contiguous: the G rows of one plane come from corr_row and are interleaved to (x, g) in L1.
// This and gwc_forward_pixels_impl give the bits of the (B, G, D, H, W) layout.
template <typename scalar_t>
void gwc_forward_cl_impl(const at::Tensor& left, const at::Tensor& right, at::Tensor& out, const GwcShape& s,
                         bool normalize) {
  using T = at::opmath_type<scalar_t>;
  const int64_t H = s.H, W = s.W, G = s.G, D = s.D, cpg = s.cpg, C = s.C;
  const Source<scalar_t> L(left), R(right);
  scalar_t* op = out.data_ptr<scalar_t>();
  const T inv = T(1) / static_cast<T>(cpg);
  at::parallel_for(0, s.B * H, 1, [&](int64_t begin, int64_t end) {
    const int64_t cw = C * W;
    std::vector<T> buf(2 * cw + 2 * W + 2 * G * W);
    T* lb = buf.data();
    T* rb = lb + cw;
    T* acc = rb + cw;
    T* nrm = acc + W;
    T* planes = nrm + W;        // G rows of one plane, (g, x)
    T* block = planes + G * W;  // the same, interleaved (x, g)
    for (int64_t item = begin; item < end; ++item) {
      const int64_t y = item % H;
      const int64_t b = item / H;
      load_rows(L, b, 0, C, y, W, lb);
      load_rows(R, b, 0, C, y, W, rb);
      if (normalize) {
        for (int64_t g = 0; g < G; ++g) {
          normalize_cols(lb + g * cpg * W, cpg, W, nrm);
          normalize_cols(rb + g * cpg * W, cpg, W, nrm);
        }
      }
      scalar_t* obase = op + (b * D * H + y) * W * G;
      for (int64_t d = 0; d < D; ++d) {
        const int64_t nz = std::min(d, W);
        for (int64_t g = 0; g < G; ++g) {
          T* row = planes + g * W;
          for (int64_t x = 0; x < nz; ++x) row[x] = T(0);
          if (d < W) corr_row(lb + g * cpg * W, rb + g * cpg * W, cpg, W, d, inv, acc, row + d);
        }
        for (int64_t x = 0; x < W; ++x)
          for (int64_t g = 0; g < G; ++g) block[x * G + g] = planes[g * W + x];
        store_out(obase + d * H * W * G, block, W * G);
      }
    }
    stream_fence();
  });
}

template <typename scalar_t>
void gwc_backward_impl(const at::Tensor& grad, const at::Tensor& left, const at::Tensor& right, at::Tensor& gl,
                       at::Tensor& gr, const GwcShape& s, bool normalize) {
  using T = at::opmath_type<scalar_t>;
  const int64_t H = s.H, W = s.W, G = s.G, D = s.D, cpg = s.cpg, C = s.C;
  const int64_t nd = std::min(D, W);  // rows d >= W of the volume are constant zero
  const Source<scalar_t> L(left), R(right);
  const int64_t gs[5] = {grad.stride(0), grad.stride(1), grad.stride(2), grad.stride(3), grad.stride(4)};
  const scalar_t* gp = grad.const_data_ptr<scalar_t>();
  scalar_t* glp = gl.data_ptr<scalar_t>();
  scalar_t* grp = gr.data_ptr<scalar_t>();
  const T inv = T(1) / static_cast<T>(cpg);
  at::parallel_for(0, s.B * G * H, 1, [&](int64_t begin, int64_t end) {
    const int64_t cw = cpg * W;
    std::vector<T> buf(6 * cw + 3 * W + nd * W);
    T* lraw = buf.data();
    T* rraw = lraw + cw;
    T* ln = rraw + cw;
    T* rn = ln + cw;
    T* dl = rn + cw;
    T* dr = dl + cw;
    T* nl = dr + cw;
    T* nr = nl + W;
    T* tmp = nr + W;
    T* gb = tmp + W;
    for (int64_t item = begin; item < end; ++item) {
      const int64_t y = item % H;
      const int64_t bg = item / H;
      const int64_t g = bg % G;
      const int64_t b = bg / G;
      load_rows(L, b, g * cpg, cpg, y, W, lraw);
      load_rows(R, b, g * cpg, cpg, y, W, rraw);
      const T* lu = lraw;
      const T* ru = rraw;
      if (normalize) {
        std::copy(lraw, lraw + cw, ln);
        std::copy(rraw, rraw + cw, rn);
        normalize_cols(ln, cpg, W, nl);
        normalize_cols(rn, cpg, W, nr);
        lu = ln;
        ru = rn;
      }
      // The mean's 1/cpg goes onto the incoming gradient first, as autograd of the reference does.
      for (int64_t d = 0; d < nd; ++d) {
        const scalar_t* src = gp + b * gs[0] + g * gs[1] + d * gs[2] + y * gs[3];
        T* dst = gb + d * W;
        if (gs[4] == 1) {
          for (int64_t x = 0; x < W; ++x) dst[x] = static_cast<T>(src[x]) * inv;
        } else {
          for (int64_t x = 0; x < W; ++x) dst[x] = static_cast<T>(src[x * gs[4]]) * inv;
        }
      }
      corr_backward(gb, lu, ru, cpg, W, nd, dl, dr);
      if (normalize) {
        normalize_backward(dl, lraw, nl, cpg, W, tmp);
        normalize_backward(dr, rraw, nr, cpg, W, tmp);
      }
      for (int64_t c = 0; c < cpg; ++c) {
        const int64_t off = ((b * C + g * cpg + c) * H + y) * W;
        scalar_t* ol = glp + off;
        scalar_t* orr = grp + off;
        const T* dlc = dl + c * W;
        const T* drc = dr + c * W;
        for (int64_t x = 0; x < W; ++x) ol[x] = static_cast<scalar_t>(dlc[x]);
        for (int64_t x = 0; x < W; ++x) orr[x] = static_cast<scalar_t>(drc[x]);
      }
    }
  });
}

// The volume's layout follows left's, as a convolution's output follows its input: channels-last
// features (the NHWC 2D convs of an inference model) give a channels_last_3d volume, ready for
// the 3D convs; anything else gives the contiguous (B, G, D, H, W). ops.py's fake kernel and its
// reference fallback apply the same rule.
bool volume_channels_last(const at::Tensor& left) {
  return !left.is_contiguous() && left.is_contiguous(at::MemoryFormat::ChannelsLast);
}

}  // namespace

at::Tensor gwc_volume_cpu(const at::Tensor& left, const at::Tensor& right, int64_t max_disp, int64_t num_groups,
                          bool normalize) {
  const GwcShape s = check_gwc_args(left, right, max_disp, num_groups);
  const bool cl = volume_channels_last(left);
  at::Tensor out =
      at::empty({s.B, s.G, s.D, s.H, s.W},
                left.options().memory_format(cl ? at::MemoryFormat::ChannelsLast3d : at::MemoryFormat::Contiguous));
  if (out.numel() == 0) return out;
  advise_huge_pages(out);
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kBFloat16, at::kHalf, left.scalar_type(), "gwc_volume", [&] {
    if (cl && s.G % kGroupLanes == 0) {
      gwc_forward_pixels_impl<scalar_t>(left, right, out, s, normalize);
    } else if (cl) {
      gwc_forward_cl_impl<scalar_t>(left, right, out, s, normalize);
    } else {
      gwc_forward_impl<scalar_t>(left, right, out, s, normalize);
    }
  });
  return out;
}

std::tuple<at::Tensor, at::Tensor> gwc_volume_backward_cpu(const at::Tensor& grad, const at::Tensor& left,
                                                           const at::Tensor& right, int64_t max_disp,
                                                           int64_t num_groups, bool normalize) {
  const GwcShape s = check_gwc_args(left, right, max_disp, num_groups);
  check_float_tensor(grad, "grad");
  check_shape(grad, "grad", {s.B, s.G, s.D, s.H, s.W}, "(B, G, D, H, W)");
  check_same_dtype(grad, "grad", left, "left");
  const auto opts = left.options().memory_format(at::MemoryFormat::Contiguous);
  at::Tensor gl = at::empty({s.B, s.C, s.H, s.W}, opts);
  at::Tensor gr = at::empty({s.B, s.C, s.H, s.W}, opts);
  if (gl.numel() == 0) return {gl, gr};
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kBFloat16, at::kHalf, left.scalar_type(), "gwc_volume_backward",
                                  [&] { gwc_backward_impl<scalar_t>(grad, left, right, gl, gr, s, normalize); });
  return {gl, gr};
}

}  // namespace ghoststereo
