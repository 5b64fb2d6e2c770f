// Weight gradient of a stride-1, zero-padded depthwise conv3d (the Ghost3D modules' cheap op).
//
//   grad_weight[c, 0, i, j, k] = sum_{n, z, y, x} grad[n, c, z, y, x] * input[n, c, z+i-pd, y+j-ph, x+k-pw]
//
// oneDNN's backward-weights for depthwise 3D convs is 10-30x slower than its forward here, and
// the sum is cheap when channels are the innermost axis: the kernel works on channels-last
// copies, so each (row, tap) is one contiguous multiply-add run over (x, c). Work item = one
// (n, z) slice of the output gradient; each item writes its own partial sums, and the partials
// are added in slice order afterwards: the same bits for any thread count.
#include "../ghoststereo.h"
#include "checks.h"

#include <algorithm>
#include <vector>

namespace ghoststereo {
namespace {

// acc[c] += sum_x g[x * C + c] * v[x * C + c]. The network's channel counts get a compile-time
// C, so that the accumulators stay in registers across the x loop; narrow C keeps 4 partial
// sums (x mod 4) to hide the multiply-add latency, added in a fixed order at the end.
template <typename T, int CC>
inline void tap_row_fixed(const T* __restrict g, const T* __restrict v, int64_t nx, T* __restrict acc) {
  constexpr int U = CC <= 16 ? 4 : 1;
  T a[U][CC] = {};
  int64_t x = 0;
  for (; x + U <= nx; x += U)
    for (int u = 0; u < U; ++u)
      for (int c = 0; c < CC; ++c) a[u][c] += g[(x + u) * CC + c] * v[(x + u) * CC + c];
  for (; x < nx; ++x)
    for (int c = 0; c < CC; ++c) a[0][c] += g[x * CC + c] * v[x * CC + c];
  for (int u = 0; u < U; ++u)
    for (int c = 0; c < CC; ++c) acc[c] += a[u][c];
}
template <typename T>
inline void tap_row_impl(const T* __restrict g, const T* __restrict v, int64_t nx, int64_t C, T* __restrict acc) {
  switch (C) {
    case 8: return tap_row_fixed<T, 8>(g, v, nx, acc);
    case 16: return tap_row_fixed<T, 16>(g, v, nx, acc);
    case 24: return tap_row_fixed<T, 24>(g, v, nx, acc);
    case 32: return tap_row_fixed<T, 32>(g, v, nx, acc);
    case 48: return tap_row_fixed<T, 48>(g, v, nx, acc);
    case 64: return tap_row_fixed<T, 64>(g, v, nx, acc);
    default: break;
  }
  for (int64_t x = 0; x < nx; ++x) {
    const T* gx = g + x * C;
    const T* vx = v + x * C;
    for (int64_t c = 0; c < C; ++c) acc[c] += gx[c] * vx[c];
  }
}
// Baseline code on every CPU, not GS_CLONES: GCC kept tap_row_impl out of line, so the clones
// were jumps to one SSE2 copy. Inlined into AVX2 clones (flatten) the C = 8 gradient at
// 2x8x48x64x128 took 20 ms instead of 16.5 on a 2-core Zen 3: one 8-float register per
// accumulator leaves 4 FMA chains where SSE2 had 8 independent ones.
void tap_row(const float* g, const float* v, int64_t nx, int64_t C, float* acc) {
  tap_row_impl(g, v, nx, C, acc);
}
void tap_row(const double* g, const double* v, int64_t nx, int64_t C, double* acc) {
  tap_row_impl(g, v, nx, C, acc);
}

template <typename T>
void weight_grad_impl(const at::Tensor& grad, const at::Tensor& input, at::Tensor& out, int64_t kd, int64_t kh,
                      int64_t kw, int64_t pd, int64_t ph, int64_t pw) {
  // grad and input are channels-last: element (n, c, z, y, x) at (((n * D + z) * H + y) * W + x) * C + c.
  const int64_t N = grad.size(0), C = grad.size(1), D = grad.size(2), H = grad.size(3), W = grad.size(4);
  const int64_t taps = kd * kh * kw;
  const T* gp = grad.const_data_ptr<T>();
  const T* ip = input.const_data_ptr<T>();
  std::vector<T> partial(N * D * taps * C, T(0));
  at::parallel_for(0, N * D, 1, [&](int64_t begin, int64_t end) {
    for (int64_t slice = begin; slice < end; ++slice) {
      const int64_t n = slice / D, z = slice % D;
      T* acc = partial.data() + slice * taps * C;
      for (int64_t i = 0; i < kd; ++i) {
        const int64_t zi = z + i - pd;
        if (zi < 0 || zi >= D) continue;
        for (int64_t j = 0; j < kh; ++j) {
          for (int64_t k = 0; k < kw; ++k) {
            T* a = acc + ((i * kh + j) * kw + k) * C;
            const int64_t dx = k - pw;
            const int64_t x0 = std::max<int64_t>(0, -dx), x1 = std::min<int64_t>(W, W - dx);
            if (x1 <= x0) continue;
            for (int64_t y = 0; y < H; ++y) {
              const int64_t yi = y + j - ph;
              if (yi < 0 || yi >= H) continue;
              const T* g = gp + (((n * D + z) * H + y) * W + x0) * C;
              const T* v = ip + (((n * D + zi) * H + yi) * W + x0 + dx) * C;
              tap_row(g, v, x1 - x0, C, a);
            }
          }
        }
      }
    }
  });
  T* op = out.data_ptr<T>();  // (C, 1, kd, kh, kw), contiguous
  for (int64_t t = 0; t < taps; ++t)
    for (int64_t c = 0; c < C; ++c) {
      T s = T(0);
      for (int64_t slice = 0; slice < N * D; ++slice) s += partial[(slice * taps + t) * C + c];
      op[c * taps + t] = s;
    }
}

}  // namespace

at::Tensor depthwise_conv3d_weight_grad_cpu(const at::Tensor& grad_in, const at::Tensor& input_in,
                                            at::IntArrayRef kernel_size, at::IntArrayRef padding) {
  check_float_tensor(grad_in, "grad");
  check_float_tensor(input_in, "input");
  check_dims(input_in, "input", 5, "(N, C, D, H, W)");
  check_same_shape(grad_in, "grad", input_in, "input");  // stride 1, same padding
  check_same_dtype(grad_in, "grad", input_in, "input");
  check_float32_or_64(input_in, "input");
  TORCH_CHECK_VALUE(kernel_size.size() == 3 && padding.size() == 3,
                    "kernel_size, padding: expected 3 values each, got ", kernel_size.size(), " and ", padding.size());
  for (int a = 0; a < 3; ++a) {
    TORCH_CHECK_VALUE(kernel_size[a] >= 1 && kernel_size[a] % 2 == 1 && padding[a] == kernel_size[a] / 2,
                      "kernel_size, padding: expected odd kernel sizes with padding = kernel_size // 2 "
                      "(stride 1, same size), got kernel_size ",
                      kernel_size, ", padding ", padding);
  }
  const auto cl = at::MemoryFormat::ChannelsLast3d;
  const at::Tensor grad = grad_in.contiguous(cl);
  const at::Tensor input = input_in.contiguous(cl);
  at::Tensor out = at::empty({input.size(1), 1, kernel_size[0], kernel_size[1], kernel_size[2]}, input.options());
  if (input.numel() == 0) return out.zero_();
  AT_DISPATCH_FLOATING_TYPES(input.scalar_type(), "depthwise_conv3d_weight_grad", [&] {
    weight_grad_impl<scalar_t>(grad, input, out, kernel_size[0], kernel_size[1], kernel_size[2], padding[0], padding[1],
                               padding[2]);
  });
  return out;
}

}  // namespace ghoststereo
