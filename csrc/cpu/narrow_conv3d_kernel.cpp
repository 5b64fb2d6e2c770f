// Inference forward of a dense, stride-1 3D convolution on few channels (the 8-channel volumes of
// Ghost-CVE), with the bias and an optional ReLU / LeakyReLU applied before the store.
//
// oneDNN runs these convs at 40-45 % of its large-conv rate here: with 8 channels its blocking
// fills half a vector. This kernel works in channels-last (a voxel's channels contiguous), keeps
// XB neighbouring output voxels of one row in registers, one vector of output channels each, and
// adds for every tap and input channel a broadcast input value times the tap's weight vector;
// each broadcast value serves every output voxel of the block whose column taps reach it.
// The taps are summed in one fixed order per output voxel (depth, row, input channel, column),
// whichever thread computes it: the same bits for any thread count.
#include "../ghoststereo.h"
#include "checks.h"
#include "vector_act.h"

#include <algorithm>
#include <type_traits>

namespace ghoststereo {
namespace {

struct Geometry {
  int64_t D, H, W, kd, kh, kw, pd, ph, pw;
};

template <typename T, int NV>
inline void activate_store(typename Vec<T>::type* acc, T* out, Act act, T slope) {
  using V = typename Vec<T>::type;
  for (int v = 0; v < NV; ++v) store_activated<V, T>(acc[v], act, slope, out + v * Vec<T>::kLanes);
}

// XB output voxels x0 .. x0 + XB - 1 of one output row, all of whose taps lie inside the row.
// w is (kd, kh, kw, CI, CO) contiguous. Every output voxel sums bias, then over (depth, row) taps,
// input channels and column taps in that order, here and in edge_voxel alike.
template <typename T, int NV, int XB, int FIXED_CI, int FIXED_KW>
inline void interior_block(const T* __restrict in, const T* __restrict w, const T* __restrict bias, T* __restrict out,
                           const Geometry& g, int64_t ci, int64_t n, int64_t z, int64_t y, int64_t x0, Act act,
                           T slope) {
  // compile-time channel counts and row widths unroll the inner loops
  const int64_t CI = FIXED_CI > 0 ? FIXED_CI : ci;
  const int64_t KW = FIXED_KW > 0 ? FIXED_KW : g.kw;
  using V = typename Vec<T>::type;
  constexpr int L = Vec<T>::kLanes;
  constexpr int64_t CO = NV * L;
  V acc[XB][NV];
  for (int xb = 0; xb < XB; ++xb)
    for (int v = 0; v < NV; ++v) vload(acc[xb][v], bias + v * L);
  for (int64_t tz = 0; tz < g.kd; ++tz) {
    const int64_t zi = z + tz - g.pd;
    if (zi < 0 || zi >= g.D) continue;
    for (int64_t ty = 0; ty < g.kh; ++ty) {
      const int64_t yi = y + ty - g.ph;
      if (yi < 0 || yi >= g.H) continue;
      const T* row = in + (((n * g.D + zi) * g.H + yi) * g.W + x0 - g.pw) * CI;
      const T* wt = w + (tz * g.kh + ty) * KW * CI * CO;
      for (int64_t ic = 0; ic < CI; ++ic) {
        if constexpr (FIXED_KW > 0) {
          // one broadcast input value feeds all the output voxels whose taps reach it, with the
          // row's KW weight vectors in registers: 1 load per KW multiply-adds, not 1 per one
          V wv[FIXED_KW][NV];
          for (int tx = 0; tx < FIXED_KW; ++tx)
            for (int v = 0; v < NV; ++v) vload(wv[tx][v], wt + (tx * CI + ic) * CO + v * L);
#pragma GCC unroll 32
          for (int xi = 0; xi < XB + FIXED_KW - 1; ++xi) {
            const T s = row[xi * CI + ic];
#pragma GCC unroll 8
            for (int tx = FIXED_KW - 1; tx >= 0; --tx) {
              const int xb = xi - tx;
              if (xb < 0 || xb >= XB) continue;
              for (int v = 0; v < NV; ++v) acc[xb][v] += s * wv[tx][v];
            }
          }
        } else {  // a kernel width without its own code: one column tap at a time, the same order
          for (int64_t tx = 0; tx < KW; ++tx) {
            V wv[NV];
            for (int v = 0; v < NV; ++v) vload(wv[v], wt + (tx * CI + ic) * CO + v * L);
            for (int xb = 0; xb < XB; ++xb) {
              const T s = row[(xb + tx) * CI + ic];
              for (int v = 0; v < NV; ++v) acc[xb][v] += s * wv[v];
            }
          }
        }
      }
    }
  }
  T* o = out + (((n * g.D + z) * g.H + y) * g.W + x0) * CO;
  for (int xb = 0; xb < XB; ++xb) activate_store<T, NV>(acc[xb], o + xb * CO, act, slope);
}

// One output voxel with bounds on every tap (the row ends and the remainder of XB); the same order
// of additions as interior_block, the taps outside the input left out (they add zeros there).
template <typename T, int NV>
inline void edge_voxel(const T* __restrict in, const T* __restrict w, const T* __restrict bias, T* __restrict out,
                       const Geometry& g, int64_t CI, int64_t n, int64_t z, int64_t y, int64_t x, Act act, T slope) {
  using V = typename Vec<T>::type;
  constexpr int L = Vec<T>::kLanes;
  constexpr int64_t CO = NV * L;
  V acc[NV];
  for (int v = 0; v < NV; ++v) vload(acc[v], bias + v * L);
  for (int64_t tz = 0; tz < g.kd; ++tz) {
    const int64_t zi = z + tz - g.pd;
    if (zi < 0 || zi >= g.D) continue;
    for (int64_t ty = 0; ty < g.kh; ++ty) {
      const int64_t yi = y + ty - g.ph;
      if (yi < 0 || yi >= g.H) continue;
      for (int64_t ic = 0; ic < CI; ++ic)
        for (int64_t tx = 0; tx < g.kw; ++tx) {
          const int64_t xi = x + tx - g.pw;
          if (xi < 0 || xi >= g.W) continue;
          const T s = in[(((n * g.D + zi) * g.H + yi) * g.W + xi) * CI + ic];
          const T* wc = w + (((tz * g.kh + ty) * g.kw + tx) * CI + ic) * CO;
          for (int v = 0; v < NV; ++v) {
            V wv;
            vload(wv, wc + v * L);
            acc[v] += s * wv;
          }
        }
    }
  }
  activate_store<T, NV>(acc, out + (((n * g.D + z) * g.H + y) * g.W + x) * CO, act, slope);
}

// One output row: the edges voxel by voxel, the interior in blocks of XB.
template <typename T, int NV, bool WIDE = false>
inline void conv_row_impl(const T* in, const T* w, const T* bias, T* out, const Geometry& g, int64_t CI, int64_t n,
                          int64_t z, int64_t y, Act act, T slope) {
  // XB * NV accumulators: 8 or 12 of the 16 vector registers AVX2 has. With AVX-512's 32 (WIDE),
  // 8 output channels take 16 accumulators: each output's chain of dependent multiply-adds then
  // waits on the adder's latency half as often (the order of each output's additions is unchanged).
  constexpr int XB = NV == 1 ? (WIDE ? 16 : 8) : (NV == 2 ? 6 : 3);
  const int64_t lo = g.pw, hi = g.W - (g.kw - 1 - g.pw);  // output x whose taps all lie in the row
  int64_t x = 0;
  for (; x < std::min(lo, g.W); ++x) edge_voxel<T, NV>(in, w, bias, out, g, CI, n, z, y, x, act, slope);
  const auto blocks = [&](auto fixed_ci, auto fixed_kw) {
    constexpr int FCI = decltype(fixed_ci)::value, FKW = decltype(fixed_kw)::value;
    for (; x + XB <= hi; x += XB) interior_block<T, NV, XB, FCI, FKW>(in, w, bias, out, g, CI, n, z, y, x, act, slope);
    // the interior's remainder in smaller blocks, not voxel by voxel (a row of 312 leaves 6 here);
    // only where the inference copy calls it (float, 8 channels out), to keep the build short
    if constexpr (NV == 1 && std::is_same_v<T, float> && FKW > 0) {
      if constexpr (XB > 8)
        if (x + 8 <= hi) interior_block<T, NV, 8, FCI, FKW>(in, w, bias, out, g, CI, n, z, y, x, act, slope), x += 8;
      if (x + 4 <= hi) interior_block<T, NV, 4, FCI, FKW>(in, w, bias, out, g, CI, n, z, y, x, act, slope), x += 4;
      if (x + 2 <= hi) interior_block<T, NV, 2, FCI, FKW>(in, w, bias, out, g, CI, n, z, y, x, act, slope), x += 2;
    }
  };
  using C0 = std::integral_constant<int, 0>;
  using C1 = std::integral_constant<int, 1>;
  using C3 = std::integral_constant<int, 3>;
  using C5 = std::integral_constant<int, 5>;
  using C8 = std::integral_constant<int, 8>;
  using C16 = std::integral_constant<int, 16>;
  const auto widths = [&](auto fixed_ci) {
    if (g.kw == 1) {
      blocks(fixed_ci, C1());
    } else if (g.kw == 3) {
      blocks(fixed_ci, C3());
    } else if (g.kw == 5) {
      blocks(fixed_ci, C5());
    } else {
      blocks(fixed_ci, C0());
    }
  };
  if (CI == 8) {
    widths(C8());
  } else if (CI == 16) {
    widths(C16());
  } else {
    widths(C0());
  }
  for (; x < g.W; ++x) edge_voxel<T, NV>(in, w, bias, out, g, CI, n, z, y, x, act, slope);
}

// Entry points compiled per ISA with the row code inlined into each clone (flatten: without it GCC
// may keep the templates out of line, leaving every clone a jump to one baseline copy).
#define GS_NARROW_ROW(T, NV)                                                                                       \
  GS_CLONES __attribute__((flatten)) void conv_row_##T##_##NV(const T* in, const T* w, const T* bias, T* out,      \
                                                              const Geometry& g, int64_t CI, int64_t n, int64_t z, \
                                                              int64_t y, Act act, T slope) {                       \
    conv_row_impl<T, NV>(in, w, bias, out, g, CI, n, z, y, act, slope);                                            \
  }
GS_NARROW_ROW(float, 1)
GS_NARROW_ROW(float, 2)
GS_NARROW_ROW(float, 3)
GS_NARROW_ROW(float, 4)
GS_NARROW_ROW(double, 1)
GS_NARROW_ROW(double, 2)
GS_NARROW_ROW(double, 3)
GS_NARROW_ROW(double, 4)
#undef GS_NARROW_ROW

// 8 float output channels with 16 accumulators: called only where the AVX-512 clone runs.
GS_CLONES __attribute__((flatten)) void conv_row_float_1_wide(const float* in, const float* w, const float* bias,
                                                              float* out, const Geometry& g, int64_t CI, int64_t n,
                                                              int64_t z, int64_t y, Act act, float slope) {
  conv_row_impl<float, 1, true>(in, w, bias, out, g, CI, n, z, y, act, slope);
}

template <typename T>
using RowFn = void (*)(const T*, const T*, const T*, T*, const Geometry&, int64_t, int64_t, int64_t, int64_t, Act, T);
RowFn<float> pick_row(float, int64_t nv) {
  if (nv == 1 && has_avx512()) return conv_row_float_1_wide;
  const RowFn<float> rows[4] = {conv_row_float_1, conv_row_float_2, conv_row_float_3, conv_row_float_4};
  return rows[nv - 1];
}
RowFn<double> pick_row(double, int64_t nv) {
  const RowFn<double> rows[4] = {conv_row_double_1, conv_row_double_2, conv_row_double_3, conv_row_double_4};
  return rows[nv - 1];
}

template <typename T, typename Row>
void conv_rows(Row row, const T* in, const T* w, const T* bias, T* out, const Geometry& g, int64_t N, int64_t CI,
               Act act, T slope) {
  at::parallel_for(0, N * g.D * g.H, 4, [&](int64_t begin, int64_t end) {
    for (int64_t r = begin; r < end; ++r)
      row(in, w, bias, out, g, CI, r / (g.D * g.H), (r / g.H) % g.D, r % g.H, act, slope);
  });
}

}  // namespace

at::Tensor narrow_conv3d_cpu(const at::Tensor& input_in, const at::Tensor& weight_in,
                             const std::optional<at::Tensor>& bias_in, at::IntArrayRef padding,
                             std::string_view activation, double negative_slope) {
  // the checks and their order are reference.check_narrow_conv3d_args's
  check_dense_conv_tensors(input_in, weight_in, 5, "(N, C_in, D, H, W)", "(C_out, C_in, kd, kh, kw)");
  const int64_t N = input_in.size(0), CI = input_in.size(1), CO = weight_in.size(0);
  TORCH_CHECK_VALUE(CO == 8 || CO == 16 || CO == 24 || CO == 32, "weight: expected C_out = 8, 16, 24 or 32, got ", CO);
  const at::Tensor bias = checked_bias(bias_in, input_in, CO, "(C_out,)");
  TORCH_CHECK_VALUE(padding.size() == 3, "padding: expected 3 values, got ", padding.size());
  Geometry g{input_in.size(2),  input_in.size(3), input_in.size(4), weight_in.size(2), weight_in.size(3),
             weight_in.size(4), padding[0],       padding[1],       padding[2]};
  const int64_t ks[3] = {g.kd, g.kh, g.kw}, ps[3] = {g.pd, g.ph, g.pw};
  for (int a = 0; a < 3; ++a)
    TORCH_CHECK_VALUE(ks[a] % 2 == 1 && ps[a] == ks[a] / 2,
                      "padding: expected kernel_size // 2 per axis (odd kernel, stride 1, same size), got kernel ",
                      weight_in.sizes().slice(2), " and padding ", padding);
  const Act act = parse_activation(activation);
  const auto cl = at::MemoryFormat::ChannelsLast3d;
  at::Tensor out = at::empty({N, CO, g.D, g.H, g.W}, input_in.options().memory_format(cl));
  if (out.numel() == 0) return out;
  const at::Tensor input = input_in.contiguous(cl);
  const at::Tensor w = weight_in.permute({2, 3, 4, 1, 0}).contiguous();  // (kd, kh, kw, C_in, C_out)
  AT_DISPATCH_FLOATING_TYPES(input.scalar_type(), "narrow_conv3d", [&] {
    const scalar_t* ip = input.const_data_ptr<scalar_t>();
    const scalar_t* wp = w.const_data_ptr<scalar_t>();
    const scalar_t* bp = bias.const_data_ptr<scalar_t>();
    scalar_t* op = out.data_ptr<scalar_t>();
    const scalar_t slope = static_cast<scalar_t>(negative_slope);
    conv_rows<scalar_t>(pick_row(scalar_t(0), CO / Vec<scalar_t>::kLanes), ip, wp, bp, op, g, N, CI, act, slope);
  });
  return out;
}

}  // namespace ghoststereo
