// Inference forward of a depthwise conv2d / conv3d (the Ghost modules' cheap operation and the
// bottlenecks' strided depthwise convs), with the bias and an optional ReLU / LeakyReLU applied
// before the store; and ghost_cheap_cat, a Ghost module's output cat(primary, cheap(primary)) in
// one pass: each output row copies its primary pixels while they are in cache for the conv, so
// the cheap half is never a map of its own and the concatenation never reads it back.
//
// oneDNN runs these at 2-10 GMAC/s here, below the memory bound of a pass over their input and
// output. In channels-last a voxel's channels are contiguous, so a depthwise tap is one vector
// multiply-add per 8 channels with no broadcast: this kernel keeps XB neighbouring output voxels of
// one row in registers per block of channels and loads each tap's weight vector once per block.
// Every output sums its taps in (depth, row, column) order and then adds the bias (oneDNN's order),
// whichever thread computes it: the same bits for any thread count. A 2D conv is the 3D one with
// depth 1.
#include "../ghoststereo.h"
#include "checks.h"
#include "vector_act.h"

#include <algorithm>
#include <type_traits>
#include <vector>

namespace ghoststereo {
namespace {

struct Geometry {
  int64_t C, D, H, W;  // input; C: the channels convolved (the weights' channel stride)
  int64_t Do, Ho, Wo;  // output
  int64_t kd, kh, kw;  // kernel
  int64_t sd, sh, sw;  // stride
  int64_t pd, ph, pw;  // padding
  bool wide;           // 16-lane vectors: the CPU has AVX-512 (32 vector registers)
  // elements from one pixel to the next in the input and the output (C for a plain conv), and how
  // many input channels each output pixel starts with (ghost_cheap_cat's copy of its primary maps,
  // after which the conv's channels follow; 0 for a plain conv)
  int64_t in_px, out_px, copy;
};

// XB output voxels x0 .. x0 + XB - 1 of one output row whose column taps all lie inside the row,
// channels c .. c + NV * L - 1. in_rows: the input row of each (tz, ty) or nullptr outside.
template <typename T, int L, int NV, int XB, int KW, int SW>
inline void interior_block(const T* const* __restrict rows, int64_t nrows, const T* __restrict w,
                           const T* __restrict bias, T* __restrict out, const Geometry& g, int64_t c, int64_t x0,
                           Act act, T slope) {
  using V = typename Vec<T, L>::type;
  const int64_t C = g.C;
  V acc[XB][NV];
  for (int xb = 0; xb < XB; ++xb)
    for (int v = 0; v < NV; ++v) acc[xb][v] = V{};
  const int64_t xi0 = x0 * SW - g.pw;
  for (int64_t r = 0; r < nrows; ++r) {
    const T* row = rows[r];
    if (row == nullptr) continue;
    const T* wr = w + r * KW * C + c;
    row += xi0 * g.in_px + c;
    for (int tx = 0; tx < KW; ++tx) {
      V wv[NV];
      for (int v = 0; v < NV; ++v) vload(wv[v], wr + tx * C + v * L);
      for (int xb = 0; xb < XB; ++xb)
        for (int v = 0; v < NV; ++v) {
          V a;
          vload(a, row + (xb * SW + tx) * g.in_px + v * L);
          acc[xb][v] += a * wv[v];
        }
    }
  }
  for (int xb = 0; xb < XB; ++xb)
    for (int v = 0; v < NV; ++v) {
      V b;
      vload(b, bias + c + v * L);
      store_activated<V, T>(acc[xb][v] + b, act, slope, out + (x0 + xb) * g.out_px + c + v * L);
    }
}

// The stride-1 form of interior_block, XB voxels x L channels: each input vector of a row is loaded
// once and feeds the KW output voxels whose taps reach it, with the row's KW weight vectors in
// registers (1 input load per KW multiply-adds, not 1 per one). Every output still sums the rows in
// order and each row's column taps in ascending order, then the bias: interior_block's order.
template <typename T, int L, int XB, int KW>
inline void interior_block_s1(const T* const* __restrict rows, int64_t nrows, const T* __restrict w,
                              const T* __restrict bias, T* __restrict out, const Geometry& g, int64_t c, int64_t x0,
                              Act act, T slope) {
  using V = typename Vec<T, L>::type;
  const int64_t C = g.C;
  V acc[XB];
  for (int xb = 0; xb < XB; ++xb) acc[xb] = V{};
  const int64_t xi0 = x0 - g.pw;
  for (int64_t r = 0; r < nrows; ++r) {
    const T* row = rows[r];
    if (row == nullptr) continue;
    const T* wr = w + r * KW * C + c;
    row += xi0 * g.in_px + c;
    V wv[KW];
    for (int tx = 0; tx < KW; ++tx) vload(wv[tx], wr + tx * C);
#pragma GCC unroll 32
    for (int xi = 0; xi < XB + KW - 1; ++xi) {
      V a;
      vload(a, row + xi * g.in_px);
#pragma GCC unroll 8
      for (int tx = KW - 1; tx >= 0; --tx) {
        const int xb = xi - tx;
        if (xb < 0 || xb >= XB) continue;
        acc[xb] += a * wv[tx];
      }
    }
  }
  V b;
  vload(b, bias + c);
  for (int xb = 0; xb < XB; ++xb) store_activated<V, T>(acc[xb] + b, act, slope, out + (x0 + xb) * g.out_px + c);
}

// One output voxel, channels c .. c + L - 1 (L = 1: one channel), with bounds on the column taps;
// the same order of additions as interior_block, the taps outside the input left out (they add
// zeros there).
template <typename T, int L>
inline void edge_voxel(const T* const* __restrict rows, int64_t nrows, const T* __restrict w, const T* __restrict bias,
                       T* __restrict out, const Geometry& g, int64_t c, int64_t x, Act act, T slope) {
  using V = typename Vec<T, L>::type;
  const int64_t C = g.C;
  V acc;
  V acc_bias;
  vload(acc_bias, bias + c);
  acc = V{};
  for (int64_t r = 0; r < nrows; ++r) {
    const T* row = rows[r];
    if (row == nullptr) continue;
    for (int64_t tx = 0; tx < g.kw; ++tx) {
      const int64_t xi = x * g.sw - g.pw + tx;
      if (xi < 0 || xi >= g.W) continue;
      V a, wv;
      vload(a, row + xi * g.in_px + c);
      vload(wv, w + (r * g.kw + tx) * C + c);
      acc += a * wv;
    }
  }
  store_activated<V, T>(acc + acc_bias, act, slope, out + x * g.out_px + c);
}

// All channels of XB output voxels from x0 on: blocks of 16, then 8, then 4 channels (the C % 4
// others go voxel by voxel, conv_row_impl), so that a voxel's channels are read in one contiguous sweep.
template <typename T, int XB, int KW, int SW>
inline void interior_voxels(const T* const* rows, int64_t nrows, const T* w, const T* bias, T* out, const Geometry& g,
                            int64_t x0, Act act, T slope) {
  int64_t c = 0;
  if constexpr (SW == 1) {
    if (g.wide)
      for (; c + 16 <= g.C; c += 16) interior_block_s1<T, 16, XB, KW>(rows, nrows, w, bias, out, g, c, x0, act, slope);
    for (; c + 8 <= g.C; c += 8) interior_block_s1<T, 8, XB, KW>(rows, nrows, w, bias, out, g, c, x0, act, slope);
    for (; c + 4 <= g.C; c += 4) interior_block_s1<T, 4, XB, KW>(rows, nrows, w, bias, out, g, c, x0, act, slope);
    return;
  }
  for (; c + 16 <= g.C; c += 16)
    interior_block<T, 8, 2, XB / 2, KW, SW>(rows, nrows, w, bias, out, g, c, x0, act, slope),
        interior_block<T, 8, 2, XB / 2, KW, SW>(rows, nrows, w, bias, out, g, c, x0 + XB / 2, act, slope);
  for (; c + 8 <= g.C; c += 8) interior_block<T, 8, 1, XB, KW, SW>(rows, nrows, w, bias, out, g, c, x0, act, slope);
  for (; c + 4 <= g.C; c += 4) interior_block<T, 4, 1, XB, KW, SW>(rows, nrows, w, bias, out, g, c, x0, act, slope);
}

template <typename T>
inline void edge_voxels(const T* const* rows, int64_t nrows, const T* w, const T* bias, T* out, const Geometry& g,
                        int64_t x, Act act, T slope) {
  int64_t c = 0;
  for (; c + 8 <= g.C; c += 8) edge_voxel<T, 8>(rows, nrows, w, bias, out, g, c, x, act, slope);
  for (; c + 4 <= g.C; c += 4) edge_voxel<T, 4>(rows, nrows, w, bias, out, g, c, x, act, slope);
}

// One output row, vector channels: the edges voxel by voxel, the interior in blocks of XB voxels.
template <typename T, int KW, int SW>
inline void vector_row(const T* const* rows, int64_t nrows, const T* w, const T* bias, T* out, const Geometry& g,
                       Act act, T slope) {
  // 8 accumulators (of AVX2's 16 vector registers) per block: 8 voxels x 8 channels, 4 x 16
  constexpr int XB = 8;
  // output x whose column taps all lie in the row: x * SW - pw >= 0 and x * SW - pw + KW - 1 < W
  const int64_t lo = std::min((g.pw + SW - 1) / SW, g.Wo);
  const int64_t hi = g.W - KW + g.pw >= 0 ? std::max(lo, std::min((g.W - KW + g.pw) / SW + 1, g.Wo)) : lo;
  int64_t x = 0;
  for (; x < lo; ++x) edge_voxels<T>(rows, nrows, w, bias, out, g, x, act, slope);
  for (; x + XB <= hi; x += XB) interior_voxels<T, XB, KW, SW>(rows, nrows, w, bias, out, g, x, act, slope);
  // the interior's remainder in a smaller block, not voxel by voxel (float only: a short build)
  if constexpr (std::is_same_v<T, float>) {
    if (x + 4 <= hi) interior_voxels<T, 4, KW, SW>(rows, nrows, w, bias, out, g, x, act, slope), x += 4;
  }
  for (; x < g.Wo; ++x) edge_voxels<T>(rows, nrows, w, bias, out, g, x, act, slope);
}

// ghost_cheap_cat's primary maps: the first g.copy channels of each pixel of an input row into
// the output row (the same row: stride 1, "same" padding), while the row is in cache for the conv.
template <typename T>
inline void copy_row(const T* in, T* out, const Geometry& g) {
  using V = typename Vec<T, 8>::type;
  for (int64_t x = 0; x < g.W; ++x) {
    const T* src = in + x * g.in_px;
    T* dst = out + x * g.out_px;
    int64_t c = 0;
    for (; c + 8 <= g.copy; c += 8) {
      V v;
      vload(v, src + c);
      vstore(dst + c, v);
    }
    for (; c < g.copy; ++c) dst[c] = src[c];
  }
}

// One output row (n, z, y), all channels. The network's column kernels and strides get
// compile-time loops; others take the edge path.
template <typename T>
inline void conv_row_impl(const T* in, const T* w, const T* bias, T* out, const Geometry& g, int64_t n, int64_t z,
                          int64_t y, Act act, T slope) {
  const T* rows[64];  // kd * kh <= 64 (checked)
  int64_t nrows = 0;
  for (int64_t tz = 0; tz < g.kd; ++tz) {
    const int64_t zi = z * g.sd - g.pd + tz;
    for (int64_t ty = 0; ty < g.kh; ++ty) {
      const int64_t yi = y * g.sh - g.ph + ty;
      const bool inside = zi >= 0 && zi < g.D && yi >= 0 && yi < g.H;
      rows[nrows++] = inside ? in + ((n * g.D + zi) * g.H + yi) * g.W * g.in_px : nullptr;
    }
  }
  T* const pixels = out + ((n * g.Do + z) * g.Ho + y) * g.Wo * g.out_px;
  if (g.copy > 0) copy_row(in + ((n * g.D + z) * g.H + y) * g.W * g.in_px, pixels, g);
  T* o = pixels + g.copy;
  if (g.kw == 3 && g.sw == 1) {
    vector_row<T, 3, 1>(rows, nrows, w, bias, o, g, act, slope);
  } else if (g.kw == 3 && g.sw == 2) {
    vector_row<T, 3, 2>(rows, nrows, w, bias, o, g, act, slope);
  } else if (g.kw == 5 && g.sw == 1) {
    vector_row<T, 5, 1>(rows, nrows, w, bias, o, g, act, slope);
  } else if (g.kw == 5 && g.sw == 2) {
    vector_row<T, 5, 2>(rows, nrows, w, bias, o, g, act, slope);
  } else {
    for (int64_t x = 0; x < g.Wo; ++x) edge_voxels<T>(rows, nrows, w, bias, o, g, x, act, slope);
  }
  for (int64_t x = 0; x < g.Wo; ++x)
    for (int64_t c = g.C - g.C % 4; c < g.C; ++c) edge_voxel<T, 1>(rows, nrows, w, bias, o, g, c, x, act, slope);
}

// Entry points compiled per ISA with the row code inlined into each clone (flatten: without it GCC
// may keep the templates out of line, leaving every clone a jump to one baseline copy).
#define GS_DEPTHWISE_ROW(T)                                                                                         \
  GS_CLONES __attribute__((flatten)) void conv_row_##T(const T* in, const T* w, const T* bias, T* out,              \
                                                       const Geometry& g, int64_t n, int64_t z, int64_t y, Act act, \
                                                       T slope) {                                                   \
    conv_row_impl<T>(in, w, bias, out, g, n, z, y, act, slope);                                                     \
  }
GS_DEPTHWISE_ROW(float)
GS_DEPTHWISE_ROW(double)
#undef GS_DEPTHWISE_ROW

void conv_row(const float* in, const float* w, const float* bias, float* out, const Geometry& g, int64_t n, int64_t z,
              int64_t y, Act act, float slope) {
  conv_row_float(in, w, bias, out, g, n, z, y, act, slope);
}
void conv_row(const double* in, const double* w, const double* bias, double* out, const Geometry& g, int64_t n,
              int64_t z, int64_t y, Act act, double slope) {
  conv_row_double(in, w, bias, out, g, n, z, y, act, slope);
}

// The geometry of a conv of input (N, C, [D,] H, W) with weight (C', 1, [kd,] kh, kw), the pixel
// strides left to the caller.
Geometry make_geometry(const at::Tensor& input, const at::Tensor& weight, at::IntArrayRef stride,
                       at::IntArrayRef padding) {
  const int64_t dims = input.dim(), sp = dims - 2;
  const bool three = dims == 5;
  Geometry g{};
  g.C = weight.size(0);
  g.D = three ? input.size(2) : 1;
  g.H = input.size(dims - 2);
  g.W = input.size(dims - 1);
  g.kd = three ? weight.size(2) : 1;
  g.kh = weight.size(dims - 2);
  g.kw = weight.size(dims - 1);
  g.sd = three ? stride[0] : 1;
  g.sh = stride[sp - 2];
  g.sw = stride[sp - 1];
  g.pd = three ? padding[0] : 0;
  g.ph = padding[sp - 2];
  g.pw = padding[sp - 1];
  g.Do = (g.D + 2 * g.pd - g.kd) / g.sd + 1;
  g.Ho = (g.H + 2 * g.ph - g.kh) / g.sh + 1;
  g.Wo = (g.W + 2 * g.pw - g.kw) / g.sw + 1;
  g.wide = has_avx512();
  return g;
}

at::MemoryFormat channels_last_of(int64_t dims) {
  return dims == 5 ? at::MemoryFormat::ChannelsLast3d : at::MemoryFormat::ChannelsLast;
}

// Every output row of the conv of input (channels-last) with weight, written into out (channels-last).
void conv_rows(const at::Tensor& input, const at::Tensor& weight, const at::Tensor& bias, at::Tensor& out,
               const Geometry& g, Act act, double negative_slope) {
  // (kd, kh, kw, C): a tap's weights for consecutive channels are contiguous
  const at::Tensor w = input.dim() == 5 ? weight.select(1, 0).permute({1, 2, 3, 0}).contiguous()
                                        : weight.select(1, 0).permute({1, 2, 0}).contiguous();
  const int64_t N = input.size(0);
  AT_DISPATCH_FLOATING_TYPES(input.scalar_type(), "depthwise_conv", [&] {
    const scalar_t* ip = input.const_data_ptr<scalar_t>();
    const scalar_t* wp = w.const_data_ptr<scalar_t>();
    const scalar_t* bp = bias.const_data_ptr<scalar_t>();
    scalar_t* op = out.data_ptr<scalar_t>();
    const scalar_t slope = static_cast<scalar_t>(negative_slope);
    const int64_t rows = N * g.Do * g.Ho;
    // a row of a wide map is a few microseconds: take several per task
    const int64_t grain = std::max<int64_t>(1, 4096 / std::max<int64_t>(1, g.Wo * g.out_px));
    at::parallel_for(0, rows, grain, [&](int64_t begin, int64_t end) {
      for (int64_t r = begin; r < end; ++r)
        conv_row(ip, wp, bp, op, g, r / (g.Do * g.Ho), (r / g.Ho) % g.Do, r % g.Ho, act, slope);
    });
  });
}

// A depthwise conv's input and weight: float, 4-D / 5-D, weight (filters, 1, k...) of input's rank
// and dtype, float32 or float64.
void check_tensors(const at::Tensor& input, const at::Tensor& weight, const char* filters) {
  check_float_tensor(input, "input");
  check_float_tensor(weight, "weight");
  const int64_t dims = input.dim();
  TORCH_CHECK_VALUE(dims == 4 || dims == 5,
                    "input: expected a 4-D tensor (N, C, H, W) or a 5-D tensor (N, C, D, H, W), ", "got shape ",
                    input.sizes());
  TORCH_CHECK_VALUE(weight.dim() == dims, "weight: expected a ", dims, "-D tensor (", filters, ", 1, ",
                    dims == 5 ? "kd, kh, kw" : "kh, kw", "), got shape ", weight.sizes());
  check_same_dtype(weight, "weight", input, "input");
  check_float32_or_64(input, "input");
}

void check_kernel_rows(const at::Tensor& weight) {
  const int64_t dims = weight.dim();
  const int64_t kd = dims == 5 ? weight.size(2) : 1;
  TORCH_CHECK_VALUE(kd * weight.size(dims - 2) <= 64, "weight: expected at most 64 kernel rows (kd * kh), got ",
                    weight.sizes());
}

}  // namespace

at::Tensor depthwise_conv_cpu(const at::Tensor& input_in, const at::Tensor& weight_in,
                              const std::optional<at::Tensor>& bias_in, at::IntArrayRef stride, at::IntArrayRef padding,
                              std::string_view activation, double negative_slope) {
  // the checks and their order are reference.check_depthwise_conv_args's
  check_tensors(input_in, weight_in, "C");
  const int64_t dims = input_in.dim(), N = input_in.size(0), C = input_in.size(1);
  TORCH_CHECK_VALUE(weight_in.size(0) == C && weight_in.size(1) == 1,
                    "weight: expected shape (C, 1, ...) with C = ", "input.size(1) = ", C,
                    " (one filter per channel), got ", weight_in.sizes());
  const at::Tensor bias = checked_bias(bias_in, input_in, C, "(C,)");
  const int64_t sp = dims - 2;
  TORCH_CHECK_VALUE(static_cast<int64_t>(stride.size()) == sp, "stride: expected ", sp, " values, got ", stride.size());
  TORCH_CHECK_VALUE(static_cast<int64_t>(padding.size()) == sp, "padding: expected ", sp, " values, got ",
                    padding.size());
  for (int64_t a = 0; a < sp; ++a) {
    TORCH_CHECK_VALUE(stride[a] >= 1, "stride: expected values >= 1, got ", stride);
    TORCH_CHECK_VALUE(padding[a] >= 0 && padding[a] <= weight_in.size(2 + a) / 2,
                      "padding: expected 0 <= padding <= kernel_size // 2 per axis, got kernel ",
                      weight_in.sizes().slice(2), " and padding ", padding);
    const int64_t extent = input_in.size(2 + a) + 2 * padding[a] - weight_in.size(2 + a);
    TORCH_CHECK_VALUE(extent >= 0, "input: expected a size of at least kernel_size - 2 * padding per axis, got shape ",
                      input_in.sizes(), " for kernel ", weight_in.sizes().slice(2), " and padding ", padding);
  }
  check_kernel_rows(weight_in);
  const Act act = parse_activation(activation);
  Geometry g = make_geometry(input_in, weight_in, stride, padding);
  g.in_px = g.out_px = C;
  std::vector<int64_t> out_shape =
      dims == 5 ? std::vector<int64_t>{N, C, g.Do, g.Ho, g.Wo} : std::vector<int64_t>{N, C, g.Ho, g.Wo};
  at::Tensor out = at::empty(out_shape, input_in.options().memory_format(channels_last_of(dims)));
  if (out.numel() == 0) return out;
  conv_rows(input_in.contiguous(channels_last_of(dims)), weight_in, bias, out, g, act, negative_slope);
  return out;
}

at::Tensor ghost_cheap_cat_cpu(const at::Tensor& input_in, const at::Tensor& weight_in,
                               const std::optional<at::Tensor>& bias_in, std::string_view activation,
                               double negative_slope) {
  // the checks and their order are reference.check_ghost_cheap_cat_args's
  check_tensors(input_in, weight_in, "C2");
  const int64_t dims = input_in.dim(), C = input_in.size(1), C2 = weight_in.size(0);
  TORCH_CHECK_VALUE(C2 >= 1 && C2 <= C && weight_in.size(1) == 1,
                    "weight: expected shape (C2, 1, ...) with 1 <= C2 <= input.size(1) = ", C,
                    " (one filter per ghost channel), got ", weight_in.sizes());
  const at::Tensor bias = checked_bias(bias_in, input_in, C2, "(C2,)");
  for (int64_t a = 2; a < dims; ++a)
    TORCH_CHECK_VALUE(weight_in.size(a) % 2 == 1,
                      "weight: expected an odd kernel size per axis (\"same\" padding), got ", weight_in.sizes());
  check_kernel_rows(weight_in);
  const Act act = parse_activation(activation);
  std::vector<int64_t> ones(dims - 2, 1), pads;
  for (int64_t a = 2; a < dims; ++a) pads.push_back(weight_in.size(a) / 2);
  Geometry g = make_geometry(input_in, weight_in, ones, pads);
  g.in_px = C;
  g.out_px = C + C2;
  g.copy = C;
  std::vector<int64_t> out_shape(input_in.sizes().begin(), input_in.sizes().end());
  out_shape[1] = C + C2;
  at::Tensor out = at::empty(out_shape, input_in.options().memory_format(channels_last_of(dims)));
  if (out.numel() == 0) return out;
  conv_rows(input_in.contiguous(channels_last_of(dims)), weight_in, bias, out, g, act, negative_slope);
  return out;
}

}  // namespace ghoststereo
