// Inference forward of the 2x upsampling transposed conv (kernel 4, stride 2, padding 1) in 2D and
// 3D, with the bias and an optional ReLU / LeakyReLU applied before the store.
//
// oneDNN runs a deconv to one output channel (Ghost-CVA's last 16 -> 1 volume) at 2-3 GMAC/s here:
// it vectorises over output channels. Here each output value is a dot product over (taps, input
// channels) with the input channels in the vector lanes: output position 2m + phase reads input
// positions m + {-1, 0} or {0, +1} per axis, and a voxel's channels are contiguous in channels-last.
// XB output voxels of one phase (every other column) share their weight vectors, CB output
// channels their input vectors; the lane sums of 8 accumulators come out as one vector.
// Each output sums, in lanes, over (depth tap, row tap, column tap, input channel), then its lanes
// in one fixed tree, then the input channels past the last full vector, then the bias: the same
// order wherever it is computed, so the same bits for any thread count.
#include "../ghoststereo.h"
#include "checks.h"
#include "vector_act.h"

#include <algorithm>
#include <vector>

namespace ghoststereo {
namespace {

struct UpGeometry {
  int64_t D, H, W;  // input (D = 1 in 2D)
  int64_t CI, CO;
  bool three_d, channels_last;
};

// The (input index, kernel index) pairs feeding output o along one axis of input size n, in a fixed
// order; out-of-range inputs are left out (they add zeros).
inline int axis_taps(int64_t o, int64_t n, int64_t* idx, int64_t* k) {
  const int64_t m = o >> 1;
  int t = 0;
  if ((o & 1) == 0) {
    idx[t] = m, k[t] = 1, ++t;
    if (m >= 1) idx[t] = m - 1, k[t] = 3, ++t;
  } else {
    if (m + 1 < n) idx[t] = m + 1, k[t] = 0, ++t;
    idx[t] = m, k[t] = 2, ++t;
  }
  return t;
}

// One step of lane_sums8's tree for two vectors: lanes 0-3 of out are a's adjacent pairs summed, 4-7 b's.
template <typename V>
inline void pair_sums(const V& a, const V& b, V* out) {
  *out = V(__builtin_shufflevector(a, b, 0, 2, 4, 6, 8, 10, 12, 14)) +
         V(__builtin_shufflevector(a, b, 1, 3, 5, 7, 9, 11, 13, 15));
}

// Eight vectors' lane sums as one vector, lane i the sum of v[i]'s lanes in one fixed tree:
// ((0 + 1) + (2 + 3)) + ((4 + 5) + (6 + 7)).
template <typename V>
inline void lane_sums8(const V* v, V* out) {
  V t[4], u[2];
  for (int i = 0; i < 4; ++i) pair_sums(v[2 * i], v[2 * i + 1], &t[i]);
  pair_sums(t[0], t[1], &u[0]);
  pair_sums(t[2], t[3], &u[1]);
  pair_sums(u[0], u[1], out);
}

template <typename T>
struct RowTaps {
  const T* rows[4];  // the input rows of the (depth, row) taps
  int64_t wrow[4];   // their (kd, kh) offsets into the weight, in units of 4 columns
  int n;
};

// XB output voxels of one phase (x = 2 * (m0 + j) + phase, j < XB) and output channels c0 .. c0 + CB - 1.
// With EDGE the column taps are bounds-checked (the row ends; XB is 1 there).
template <typename T, int XB, int CB, int NCH, bool EDGE>
inline void out_block(const RowTaps<T>& rt, const T* __restrict w, const T* __restrict bias, T* __restrict out,
                      const UpGeometry& g, int64_t m0, int phase, int64_t c0, int64_t out_row, int64_t plane, Act act,
                      T slope) {
  using V = typename Vec<T>::type;
  constexpr int L = Vec<T>::kLanes;
  // a compile-time channel count (NCH full vectors, no tail) makes every weight offset a constant
  const int64_t CI = NCH > 0 ? NCH * L : g.CI, CO = g.CO;
  const int64_t nch = NCH > 0 ? NCH : CI / L;
  // column taps of this phase: input column m + dx[c] with kernel column kx[c]
  const int64_t dx[2] = {phase == 0 ? 0 : 1, phase == 0 ? -1 : 0};
  const int64_t kx[2] = {phase == 0 ? 1 : 0, phase == 0 ? 3 : 2};
  V acc[XB][CB];
  T tail[XB][CB];
  for (int j = 0; j < XB; ++j)
    for (int cb = 0; cb < CB; ++cb) acc[j][cb] = V{}, tail[j][cb] = T(0);
  for (int r = 0; r < rt.n; ++r) {
    const T* row = rt.rows[r];
    for (int c = 0; c < 2; ++c) {
      if (EDGE) {
        const int64_t xi = m0 + dx[c];
        if (xi < 0 || xi >= g.W) continue;
      }
      const T* x = row + (m0 + dx[c]) * CI;
      const T* wt = w + ((rt.wrow[r] + kx[c]) * CO + c0) * CI;
      for (int64_t ch = 0; ch < nch; ++ch) {
        V wv[CB];
#pragma GCC unroll 8
        for (int cb = 0; cb < CB; ++cb) vload(wv[cb], wt + cb * CI + ch * L);
#pragma GCC unroll 8
        for (int j = 0; j < XB; ++j) {
          V v;
          vload(v, x + j * CI + ch * L);
#pragma GCC unroll 8
          for (int cb = 0; cb < CB; ++cb) acc[j][cb] += v * wv[cb];
        }
      }
      for (int64_t ci = nch * L; ci < CI; ++ci)
        for (int j = 0; j < XB; ++j)
          for (int cb = 0; cb < CB; ++cb) tail[j][cb] += x[j * CI + ci] * wt[cb * CI + ci];
    }
  }
  // sums[j * CB + cb] = lanes + tail + bias, activated: voxel j, channel c0 + cb (a block of fewer
  // than 8 accumulators is padded with zeros, so every output goes through the same tree)
  static_assert(XB * CB <= 8 && Vec<T>::kLanes == 8, "a block sums at most one vector of 8 accumulators");
  V all[8] = {}, r, t, b;
  T sums[8] = {}, extra[8] = {};
  for (int j = 0; j < XB; ++j)
    for (int cb = 0; cb < CB; ++cb) {
      all[j * CB + cb] = acc[j][cb];
      extra[j * CB + cb] = tail[j][cb];
      sums[j * CB + cb] = bias[c0 + cb];
    }
  lane_sums8(all, &r);
  vload(t, extra);
  vload(b, sums);
  store_activated<V, T>((r + t) + b, act, slope, sums);
  const int64_t Wo = 2 * g.W;
  for (int j = 0; j < XB; ++j) {
    const int64_t xo = 2 * (m0 + j) + phase;
    if (g.channels_last) {
      T* o = out + (out_row * Wo + xo) * CO + c0;
      for (int cb = 0; cb < CB; ++cb) o[cb] = sums[j * CB + cb];
    } else {
      for (int cb = 0; cb < CB; ++cb) out[(c0 + cb) * plane + out_row * Wo + xo] = sums[j * CB + cb];
    }
  }
}

// Output channels c0 .. c1 - 1 of one output row in blocks of CB: both phases, the interior in
// blocks of XB voxels, the two row ends (and what is left of XB) voxel by voxel with their taps
// checked. The channel blocks are the innermost loop, so a block of voxels' input stays in L1.
template <typename T, int XB, int CB, int NCH>
inline void channel_blocks(const RowTaps<T>& rt, const T* w, const T* bias, T* out, const UpGeometry& g, int64_t c0,
                           int64_t c1, int64_t out_row, int64_t plane, Act act, T slope) {
  for (int phase = 0; phase < 2; ++phase) {
    int64_t m = 0;
    // m = 0 reads column -1 in phase 0, m = W - 1 reads column W in phase 1
    for (; m < std::min<int64_t>(1, g.W); ++m)
      for (int64_t c = c0; c < c1; c += CB)
        out_block<T, 1, CB, NCH, true>(rt, w, bias, out, g, m, phase, c, out_row, plane, act, slope);
    for (; m + XB <= g.W - 1; m += XB)
      for (int64_t c = c0; c < c1; c += CB)
        out_block<T, XB, CB, NCH, false>(rt, w, bias, out, g, m, phase, c, out_row, plane, act, slope);
    for (; m < g.W; ++m)
      for (int64_t c = c0; c < c1; c += CB)
        out_block<T, 1, CB, NCH, true>(rt, w, bias, out, g, m, phase, c, out_row, plane, act, slope);
  }
}

template <typename T, int NCH>
inline void up_row_impl(const T* in, const T* w, const T* bias, T* out, const UpGeometry& g, int64_t n, int64_t zo,
                        int64_t yo, Act act, T slope) {
  const int64_t CI = g.CI, CO = g.CO;
  int64_t zi[2] = {0, 0}, kz[2] = {0, 0}, yi[2], ky[2];
  const int nz = g.three_d ? axis_taps(zo, g.D, zi, kz) : 1;
  const int ny = axis_taps(yo, g.H, yi, ky);
  RowTaps<T> rt{};
  for (int a = 0; a < nz; ++a)
    for (int b = 0; b < ny; ++b) {
      rt.rows[rt.n] = in + ((n * g.D + zi[a]) * g.H + yi[b]) * g.W * CI;
      rt.wrow[rt.n] = (kz[a] * 4 + ky[b]) * 4;
      ++rt.n;
    }
  const int64_t Do = g.three_d ? 2 * g.D : 1, Ho = 2 * g.H, Wo = 2 * g.W;
  const int64_t plane = Do * Ho * Wo;
  // the output row's index in units of Wo voxels: in the whole map (channels-last) or in sample n's planes
  T* o = g.channels_last ? out : out + n * CO * plane;
  const int64_t row = g.channels_last ? (n * Do + zo) * Ho + yo : zo * Ho + yo;
  // 8 accumulators per block: 2 voxels x 4 channels, then 8 voxels x 1 channel for the rest
  const int64_t c4 = CO / 4 * 4;
  if (c4 > 0) channel_blocks<T, 2, 4, NCH>(rt, w, bias, o, g, 0, c4, row, plane, act, slope);
  if (c4 < CO) channel_blocks<T, 8, 1, NCH>(rt, w, bias, o, g, c4, CO, row, plane, act, slope);
}

// Entry points compiled per ISA with the row code inlined into each clone (flatten, as in the other
// inference kernels).
#define GS_UP_ROW(T, NCH)                                                                                            \
  GS_CLONES __attribute__((flatten)) void up_row_##T##_##NCH(const T* in, const T* w, const T* bias, T* out,         \
                                                             const UpGeometry& g, int64_t n, int64_t zo, int64_t yo, \
                                                             Act act, T slope) {                                     \
    up_row_impl<T, NCH>(in, w, bias, out, g, n, zo, yo, act, slope);                                                 \
  }
GS_UP_ROW(float, 0)
GS_UP_ROW(float, 2)
GS_UP_ROW(double, 0)
#undef GS_UP_ROW

template <typename T>
using UpRowFn = void (*)(const T*, const T*, const T*, T*, const UpGeometry&, int64_t, int64_t, int64_t, Act, T);
UpRowFn<float> pick_up_row(float, int64_t CI) {
  // compile-time vector count for Ghost-CVA's 16 input channels
  return CI == 16 ? up_row_float_2 : up_row_float_0;
}
UpRowFn<double> pick_up_row(double, int64_t) {
  return up_row_double_0;
}

}  // namespace

at::Tensor conv_transpose_x2_cpu(const at::Tensor& input_in, const at::Tensor& weight_in,
                                 const std::optional<at::Tensor>& bias_in, std::string_view activation,
                                 double negative_slope, bool channels_last) {
  // the checks and their order are reference.check_conv_transpose_x2_args's
  check_float_tensor(input_in, "input");
  check_float_tensor(weight_in, "weight");
  const int64_t dims = input_in.dim();
  TORCH_CHECK_VALUE(dims == 4 || dims == 5,
                    "input: expected a 4-D tensor (N, C_in, H, W) or a 5-D tensor (N, C_in, D, H, W), got shape ",
                    input_in.sizes());
  check_dims(weight_in, "weight", dims, dims == 5 ? "(C_in, C_out, 4, 4, 4)" : "(C_in, C_out, 4, 4)");
  check_same_dtype(weight_in, "weight", input_in, "input");
  check_float32_or_64(input_in, "input");
  const int64_t N = input_in.size(0), CI = input_in.size(1), CO = weight_in.size(1);
  bool kernel4 = weight_in.size(0) == CI && CI >= 1 && CO >= 1;
  for (int64_t a = 2; a < dims; ++a) kernel4 = kernel4 && weight_in.size(a) == 4;
  TORCH_CHECK_VALUE(kernel4, "weight: expected shape (C_in, C_out, 4, ...) with C_in = input.size(1) = ", CI,
                    ", C_out >= 1 and a kernel of 4 per axis, got ", weight_in.sizes());
  const at::Tensor bias = checked_bias(bias_in, input_in, CO, "(C_out,)");
  const Act act = parse_activation(activation);
  const bool three = dims == 5;
  const UpGeometry g{
      three ? input_in.size(2) : 1, input_in.size(dims - 2), input_in.size(dims - 1), CI, CO, three, channels_last};
  std::vector<int64_t> shape{N, CO};
  for (int64_t a = 2; a < dims; ++a) shape.push_back(2 * input_in.size(a));
  const auto cl = three ? at::MemoryFormat::ChannelsLast3d : at::MemoryFormat::ChannelsLast;
  at::Tensor out =
      at::empty(shape, input_in.options().memory_format(channels_last ? cl : at::MemoryFormat::Contiguous));
  if (out.numel() == 0) return out;
  const at::Tensor input = input_in.contiguous(cl);
  // (kd, kh, kw, C_out, C_in): a tap's weights of one output channel over the input channels are adjacent
  const at::Tensor w =
      three ? weight_in.permute({2, 3, 4, 1, 0}).contiguous() : weight_in.permute({2, 3, 1, 0}).contiguous();
  AT_DISPATCH_FLOATING_TYPES(input.scalar_type(), "conv_transpose_x2", [&] {
    const scalar_t* ip = input.const_data_ptr<scalar_t>();
    const scalar_t* wp = w.const_data_ptr<scalar_t>();
    const scalar_t* bp = bias.const_data_ptr<scalar_t>();
    scalar_t* op = out.data_ptr<scalar_t>();
    const scalar_t slope = static_cast<scalar_t>(negative_slope);
    const auto row = pick_up_row(scalar_t(0), CI);
    const int64_t Do = three ? 2 * g.D : 1, Ho = 2 * g.H;
    // an output row is 2 W CO CI 2^d multiply-adds: take several per task when that is small
    const int64_t grain = std::max<int64_t>(1, 65536 / std::max<int64_t>(1, 2 * g.W * CO * CI));
    at::parallel_for(0, N * Do * Ho, grain, [&](int64_t begin, int64_t end) {
      for (int64_t r = begin; r < end; ++r) row(ip, wp, bp, op, g, r / (Do * Ho), (r / Ho) % Do, r % Ho, act, slope);
    });
  });
  return out;
}

}  // namespace ghoststereo
