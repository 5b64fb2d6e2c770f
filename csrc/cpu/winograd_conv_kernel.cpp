// Inference forward of a dense 3x3 or 5x5 conv2d, stride 1, "same" padding, by Winograd's minimal
// filtering F(4x4, 3x3) or F(2x2, 5x5), with the bias and an optional ReLU / LeakyReLU applied before
// the store.
//
// Each M x M tile of output pixels is A^T [ (G g G^T) . (B^T d B) ] A over a 6x6 input patch d: 36
// products per input and output channel pair instead of the direct conv's 144 (3x3, M = 4) or 100
// (5x5, M = 2), so the channel contraction (36 small matrix products per block of tiles) does a
// quarter or 36 % of the direct conv's multiply-adds. Both use the interpolation points
// 0, 1, -1, 2, -2 and infinity, so they share B^T. The input patches' transforms, the products and the output
// transforms of one block of tiles run back to back on buffers that stay in cache, channels-last throughout.
//
// Every output sums its input channels in one fixed order, whatever the block, the thread or the
// vector width that computes it: the same bits for any thread count. The results are not the
// direct conv's bits: the transforms scale values by up to 5 (F(4x4, 3x3)) or 16 (F(2x2, 5x5)) and
// back, so float32 results differ from a direct conv by a few 1e-6 of the output's magnitude.
#include "../ghoststereo.h"
#include "checks.h"
#include "vector_act.h"

#include <algorithm>
#include <memory>

namespace ghoststereo {
namespace {

constexpr int kAlpha = 6;    // input pixels per tile side: M output pixels + a kernel of 7 - M
constexpr int kPoints = 36;  // kAlpha * kAlpha products per tile
constexpr int kRows = 6;     // tiles per register block of the products

struct Plan {
  int64_t N, C, H, W, K, Kp, tiles_h, tiles_w, tiles, tb;
};

// F(2x2, 5x5)'s A^T: o[i * os] = (A^T m)[i] over the 6 values m[k * ms], i < 2
template <typename V, typename T>
inline void at2(const V* m, int ms, V* o, int os) {
  o[0] = m[0] + m[ms] + m[2 * ms] + m[3 * ms] + m[4 * ms];
  o[os] = (m[ms] - m[2 * ms]) + T(2) * (m[3 * ms] - m[4 * ms]) + m[5 * ms];
}

// o[i * os] = (B^T d)[i] over the 6 values d[k * ds]
template <typename V, typename T>
inline void bt6(const V* d, int os_d, V* o, int os) {
  const V d0 = d[0], d1 = d[os_d], d2 = d[2 * os_d], d3 = d[3 * os_d], d4 = d[4 * os_d], d5 = d[5 * os_d];
  o[0] = T(4) * d0 - T(5) * d2 + d4;
  o[os] = (d3 + d4) - T(4) * (d1 + d2);
  o[2 * os] = T(4) * (d1 - d2) + (d4 - d3);
  o[3 * os] = T(2) * (d3 - d1) + (d4 - d2);
  o[4 * os] = T(2) * (d1 - d3) + (d4 - d2);
  o[5 * os] = T(4) * d1 - T(5) * d3 + d5;
}

// F(4x4, 3x3)'s A^T: o[i * os] = (A^T m)[i] over the 6 values m[k * ms], i < 4
template <typename V, typename T>
inline void at4(const V* m, int ms, V* o, int os) {
  const V a = m[ms] + m[2 * ms], b = m[ms] - m[2 * ms], c = m[3 * ms] + m[4 * ms], d = m[3 * ms] - m[4 * ms];
  o[0] = m[0] + a + c;
  o[os] = b + T(2) * d;
  o[2 * os] = a + T(4) * c;
  o[3 * os] = b + T(8) * d + m[5 * ms];
}

// B^T d B of the 6x6 patch of tile (n, ti, tj), channels c .. c + lanes of V, into v[q * vs], q < 36
template <typename T, typename V, int M>
inline void input_tile(const T* __restrict in, const Plan& p, int64_t n, int64_t ti, int64_t tj, int64_t c,
                       T* __restrict v, int64_t vs) {
  V d[kPoints];
  constexpr int pad = (kAlpha - M) / 2;
  const int64_t y0 = ti * M - pad, x0 = tj * M - pad;
  const T* base = in + (n * p.H * p.W) * p.C + c;
  if (y0 >= 0 && x0 >= 0 && y0 + kAlpha <= p.H && x0 + kAlpha <= p.W) {
    for (int r = 0; r < kAlpha; ++r)
      for (int s = 0; s < kAlpha; ++s) vload(d[r * kAlpha + s], base + ((y0 + r) * p.W + x0 + s) * p.C);
  } else {
    for (int r = 0; r < kAlpha; ++r)
      for (int s = 0; s < kAlpha; ++s) {
        const int64_t y = y0 + r, x = x0 + s;
        if (y >= 0 && y < p.H && x >= 0 && x < p.W) {
          vload(d[r * kAlpha + s], base + (y * p.W + x) * p.C);
        } else {
          d[r * kAlpha + s] = V{};
        }
      }
  }
  V t[kPoints];
  for (int s = 0; s < kAlpha; ++s) bt6<V, T>(d + s, kAlpha, t + s, kAlpha);
  V o[kPoints];
  for (int i = 0; i < kAlpha; ++i) bt6<V, T>(t + i * kAlpha, 1, o + i * kAlpha, 1);
  for (int q = 0; q < kPoints; ++q) vstore(v + q * vs, o[q]);
}

// act(A^T M A + bias) of tile (n, ti, tj), channels k .. k + lanes of V, from m[q * ms]
template <typename T, typename V, int M>
inline void output_tile(const T* __restrict m, int64_t ms, const T* __restrict bias, T* __restrict out, const Plan& p,
                        int64_t n, int64_t ti, int64_t tj, int64_t k, Act act, T slope) {
  V mm[kPoints];
  for (int q = 0; q < kPoints; ++q) vload(mm[q], m + q * ms);
  V t[M * kAlpha];
  V o[M * M];
  if constexpr (M == 4) {
    for (int s = 0; s < kAlpha; ++s) at4<V, T>(mm + s, kAlpha, t + s, kAlpha);
    for (int i = 0; i < M; ++i) at4<V, T>(t + i * kAlpha, 1, o + i * M, 1);
  } else {
    for (int s = 0; s < kAlpha; ++s) at2<V, T>(mm + s, kAlpha, t + s, kAlpha);
    for (int i = 0; i < M; ++i) at2<V, T>(t + i * kAlpha, 1, o + i * M, 1);
  }
  V b;
  vload(b, bias + k);
  const int64_t y0 = ti * M, x0 = tj * M;
  const int rows = static_cast<int>(std::min<int64_t>(M, p.H - y0));
  const int cols = static_cast<int>(std::min<int64_t>(M, p.W - x0));
  T* base = out + (n * p.H * p.W) * p.K + k;
  for (int r = 0; r < rows; ++r)
    for (int s = 0; s < cols; ++s)
      store_activated<V, T>(o[r * M + s] + b, act, slope, base + ((y0 + r) * p.W + x0 + s) * p.K);
}

// m (TR x NK vectors, row stride Kp) = v (TR x C, row stride C) x u (C x NK vectors, row stride Kp);
// every output sums the channels c = 0 .. C-1 in that order
template <typename T, int L, int TR, int NK>
inline void product_block(const T* __restrict v, int64_t C, const T* __restrict u, int64_t Kp, T* __restrict m) {
  using V = typename Vec<T, L>::type;
  V acc[TR][NK];
  for (int t = 0; t < TR; ++t)
    for (int j = 0; j < NK; ++j) acc[t][j] = V{};
  for (int64_t c = 0; c < C; ++c) {
    V w[NK];
    for (int j = 0; j < NK; ++j) vload(w[j], u + c * Kp + j * L);
    for (int t = 0; t < TR; ++t) {
      const T s = v[t * C + c];
      for (int j = 0; j < NK; ++j) acc[t][j] += s * w[j];
    }
  }
  for (int t = 0; t < TR; ++t)
    for (int j = 0; j < NK; ++j) vstore(m + t * Kp + j * L, acc[t][j]);
}

template <typename T, int L, int NK>
inline void product_rows(int tr, const T* v, int64_t C, const T* u, int64_t Kp, T* m) {
  switch (tr) {
    case 6: product_block<T, L, 6, NK>(v, C, u, Kp, m); break;
    case 5: product_block<T, L, 5, NK>(v, C, u, Kp, m); break;
    case 4: product_block<T, L, 4, NK>(v, C, u, Kp, m); break;
    case 3: product_block<T, L, 3, NK>(v, C, u, Kp, m); break;
    case 2: product_block<T, L, 2, NK>(v, C, u, Kp, m); break;
    default: product_block<T, L, 1, NK>(v, C, u, Kp, m); break;
  }
}

// tiles [t0, t1) of the flattened (n, tile row, tile column) index: their input transforms into vbuf
// ((36, nt, C)), the 36 channel contractions into mbuf ((36, nt, Kp)), their output transforms
template <typename T, int L, int M>
inline void run_tiles(const T* in, const T* u, const T* bias, T* out, const Plan& p, int64_t t0, int64_t t1, T* vbuf,
                      T* mbuf, Act act, T slope) {
  using V = typename Vec<T, L>::type;
  // 4 accumulator vectors a row with 32 registers (AVX-512), 2 with 16
  constexpr int kMaxNK = (L * sizeof(T) == 64) ? 4 : 2;
  const int64_t nt = t1 - t0, per_image = p.tiles_h * p.tiles_w;
  for (int64_t i = 0; i < nt; ++i) {
    const int64_t g = t0 + i, n = g / per_image, ti = (g % per_image) / p.tiles_w, tj = g % p.tiles_w;
    int64_t c = 0;
    for (; c + L <= p.C; c += L) input_tile<T, V, M>(in, p, n, ti, tj, c, vbuf + i * p.C + c, nt * p.C);
    for (; c < p.C; ++c) input_tile<T, T, M>(in, p, n, ti, tj, c, vbuf + i * p.C + c, nt * p.C);
  }
  for (int q = 0; q < kPoints; ++q) {
    const T* vq = vbuf + q * nt * p.C;
    const T* uq = u + q * p.C * p.Kp;
    T* mq = mbuf + q * nt * p.Kp;
    for (int64_t r = 0; r < nt; r += kRows) {
      const int tr = static_cast<int>(std::min<int64_t>(kRows, nt - r));
      for (int64_t kb = 0; kb < p.Kp;) {
        const int nk = static_cast<int>(std::min<int64_t>(kMaxNK, (p.Kp - kb) / L));
        const T* vr = vq + r * p.C;
        T* mr = mq + r * p.Kp + kb;
        if (nk == 4) {
          product_rows<T, L, (kMaxNK >= 4 ? 4 : 1)>(tr, vr, p.C, uq + kb, p.Kp, mr);
        } else if (nk == 3) {
          product_rows<T, L, (kMaxNK >= 3 ? 3 : 1)>(tr, vr, p.C, uq + kb, p.Kp, mr);
        } else if (nk == 2) {
          product_rows<T, L, 2>(tr, vr, p.C, uq + kb, p.Kp, mr);
        } else {
          product_rows<T, L, 1>(tr, vr, p.C, uq + kb, p.Kp, mr);
        }
        kb += nk * L;
      }
    }
  }
  for (int64_t i = 0; i < nt; ++i) {
    const int64_t g = t0 + i, n = g / per_image, ti = (g % per_image) / p.tiles_w, tj = g % p.tiles_w;
    int64_t k = 0;
    for (; k + L <= p.K; k += L)
      output_tile<T, V, M>(mbuf + i * p.Kp + k, nt * p.Kp, bias, out, p, n, ti, tj, k, act, slope);
    for (; k < p.K; ++k) output_tile<T, T, M>(mbuf + i * p.Kp + k, nt * p.Kp, bias, out, p, n, ti, tj, k, act, slope);
  }
}

// Entry points compiled per ISA with the tile code inlined into each clone (see narrow_conv3d_kernel.cpp).
#define GS_WINOGRAD_TILES(T, L, M)                                                                                  \
  GS_CLONES __attribute__((flatten)) void run_tiles_##T##_##L##_##M(const T* in, const T* u, const T* bias, T* out, \
                                                                    const Plan& p, int64_t t0, int64_t t1, T* vbuf, \
                                                                    T* mbuf, Act act, T slope) {                    \
    run_tiles<T, L, M>(in, u, bias, out, p, t0, t1, vbuf, mbuf, act, slope);                                        \
  }
GS_WINOGRAD_TILES(float, 16, 4)
GS_WINOGRAD_TILES(float, 8, 4)
GS_WINOGRAD_TILES(double, 8, 4)
GS_WINOGRAD_TILES(double, 4, 4)
GS_WINOGRAD_TILES(float, 16, 2)
GS_WINOGRAD_TILES(float, 8, 2)
GS_WINOGRAD_TILES(double, 8, 2)
GS_WINOGRAD_TILES(double, 4, 2)
#undef GS_WINOGRAD_TILES

template <typename T>
using TilesFn = void (*)(const T*, const T*, const T*, T*, const Plan&, int64_t, int64_t, T*, T*, Act, T);
TilesFn<float> pick_tiles(float, bool wide, int64_t m) {
  if (m == 4) return wide ? run_tiles_float_16_4 : run_tiles_float_8_4;
  return wide ? run_tiles_float_16_2 : run_tiles_float_8_2;
}
TilesFn<double> pick_tiles(double, bool wide, int64_t m) {
  if (m == 4) return wide ? run_tiles_double_8_4 : run_tiles_double_4_4;
  return wide ? run_tiles_double_8_2 : run_tiles_double_4_2;
}

// U = G g G^T per (output, input) channel pair, stored (36, C, Kp) with zeros for k >= K; in double,
// so that float32's only rounding is the final one. G's rows are the R powers of the points 0, 1, -1,
// 2, -2 scaled by 1/4, -1/6, -1/6, 1/24, 1/24 (the inverse of B^T's interpolation), and infinity's
// (the last tap alone).
template <typename T>
void transform_weight(const T* w, T* u, int64_t K, int64_t C, int64_t R, int64_t Kp) {
  static const double points[kAlpha - 1] = {0.0, 1.0, -1.0, 2.0, -2.0};
  static const double scale[kAlpha - 1] = {0.25, -1.0 / 6, -1.0 / 6, 1.0 / 24, 1.0 / 24};
  double G[kAlpha][5] = {};
  for (int i = 0; i < kAlpha - 1; ++i) {
    double power = 1.0;
    for (int j = 0; j < R; ++j, power *= points[i]) G[i][j] = scale[i] * power;
  }
  G[kAlpha - 1][R - 1] = 1.0;
  // one input channel a task and its output channels innermost, so that each of the 36 rows
  // u[q][c][:] is written in order (by output channel the writes scatter over all of u)
  at::parallel_for(0, C, 4, [&](int64_t c0, int64_t c1) {
    for (int64_t c = c0; c < c1; ++c)
      for (int64_t k = 0; k < Kp; ++k) {
        if (k >= K) {
          for (int q = 0; q < kPoints; ++q) u[(q * C + c) * Kp + k] = T(0);
          continue;
        }
        const T* g = w + (k * C + c) * R * R;
        double t[kAlpha][5];
        for (int i = 0; i < kAlpha; ++i)
          for (int j = 0; j < R; ++j) {
            double acc = 0.0;
            for (int a = 0; a < R; ++a) acc += G[i][a] * double(g[a * R + j]);
            t[i][j] = acc;
          }
        for (int i = 0; i < kAlpha; ++i)
          for (int j = 0; j < kAlpha; ++j) {
            double acc = 0.0;
            for (int a = 0; a < R; ++a) acc += t[i][a] * G[j][a];
            u[((i * kAlpha + j) * C + c) * Kp + k] = static_cast<T>(acc);
          }
      }
  });
}

// tiles per block: the block's transformed inputs and products (36 x (C + Kp) values a tile) near half
// of a 1 MB L2, and at least 12 tiles, so that the transformed weights, read once a block, are
// reused over enough tiles where they do not fit in L2 themselves
int64_t tiles_per_block(int64_t C, int64_t Kp, int64_t elem) {
  const int64_t fit = (512 * 1024) / (kPoints * (C + Kp) * elem);
  return std::clamp<int64_t>(fit / kRows * kRows, 2 * kRows, 8 * kRows);
}

}  // namespace

at::Tensor winograd_conv2d_cpu(const at::Tensor& input_in, const at::Tensor& weight_in,
                               const std::optional<at::Tensor>& bias_in, std::string_view activation,
                               double negative_slope) {
  // the checks and their order are reference.check_winograd_conv2d_args's
  check_dense_conv_tensors(input_in, weight_in, 4, "(N, C_in, H, W)", "(C_out, C_in, k, k)");
  const int64_t N = input_in.size(0), C = input_in.size(1), K = weight_in.size(0);
  const int64_t R = weight_in.size(2);
  TORCH_CHECK_VALUE((R == 3 || R == 5) && weight_in.size(3) == R,
                    "weight: expected a 3 x 3 or 5 x 5 kernel, got shape ", weight_in.sizes());
  const int64_t M = kAlpha + 1 - R;  // output pixels per tile side
  const at::Tensor bias = checked_bias(bias_in, input_in, K, "(C_out,)");
  const Act act = parse_activation(activation);
  const int64_t H = input_in.size(2), W = input_in.size(3);
  const auto cl = at::MemoryFormat::ChannelsLast;
  at::Tensor out = at::empty({N, K, H, W}, input_in.options().memory_format(cl));
  if (out.numel() == 0) return out;
  const at::Tensor input = input_in.contiguous(cl);
  const at::Tensor weight = weight_in.contiguous();
  const bool wide = has_avx512();
  AT_DISPATCH_FLOATING_TYPES(input.scalar_type(), "winograd_conv2d", [&] {
    const int64_t L = (wide ? 64 : 32) / static_cast<int64_t>(sizeof(scalar_t));
    Plan p{N, C, H, W, K, (K + L - 1) / L * L, (H + M - 1) / M, (W + M - 1) / M, 0, 0};
    p.tiles = N * p.tiles_h * p.tiles_w;
    p.tb = tiles_per_block(C, p.Kp, sizeof(scalar_t));
    at::Tensor u = at::empty({kPoints, C, p.Kp}, weight.options());
    transform_weight<scalar_t>(weight.const_data_ptr<scalar_t>(), u.data_ptr<scalar_t>(), K, C, R, p.Kp);
    const auto tiles = pick_tiles(scalar_t(0), wide, M);
    const scalar_t* ip = input.const_data_ptr<scalar_t>();
    const scalar_t* up = u.const_data_ptr<scalar_t>();
    const scalar_t* bp = bias.const_data_ptr<scalar_t>();
    scalar_t* op = out.data_ptr<scalar_t>();
    const scalar_t slope = static_cast<scalar_t>(negative_slope);
    const int64_t blocks = (p.tiles + p.tb - 1) / p.tb;
    at::parallel_for(0, blocks, 1, [&](int64_t b0, int64_t b1) {
      std::unique_ptr<scalar_t[]> vbuf(new scalar_t[kPoints * p.tb * C]);
      std::unique_ptr<scalar_t[]> mbuf(new scalar_t[kPoints * p.tb * p.Kp]);
      for (int64_t b = b0; b < b1; ++b)
        tiles(ip, up, bp, op, p, b * p.tb, std::min(p.tiles, (b + 1) * p.tb), vbuf.get(), mbuf.get(), act, slope);
    });
  });
  return out;
}

}  // namespace ghoststereo
