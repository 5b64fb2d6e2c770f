// float32 -> uint8 affine quantisation in one pass: what an int8 conv's input needs. PyTorch's route,
// torch.quantize_per_tensor(...).int_repr(), writes the quantised tensor and then copies it into a
// plain uint8 one, about 4x the time of this pass on a channels-last activation.
//
// The value is fbgemm's (which quantize_per_tensor runs on x86): round-half-even of
// fma(x, 1 / scale, zero_point) in float32, clamped to [0, 255], NaN to 255 (tested bit for bit).
// Elementwise, so the same bits for any thread count and vector width.
#include "../ghoststereo.h"
#include "checks.h"

#include <cmath>

namespace ghoststereo {
namespace {

// no-trapping-math: otherwise GCC keeps the clamps as branches (a compare may raise an FP exception)
// and vectorises only the AVX-512 clone (masked); the values are the same either way
GS_CLONES __attribute__((optimize("no-trapping-math"))) void quantize_range(const float* __restrict in,
                                                                            uint8_t* __restrict out, int64_t n,
                                                                            float inv_scale, float zero_point) {
  for (int64_t i = 0; i < n; ++i) {
    float t = __builtin_fmaf(in[i], inv_scale, zero_point);
    t = t < 255.f ? t : 255.f;  // NaN compares false: 255, as fbgemm gives
    t = t > 0.f ? t : 0.f;
    // for 0 <= t <= 255, adding and subtracting 2^23 rounds to the nearest integer, ties to even
    t = (t + 8388608.f) - 8388608.f;
    out[i] = static_cast<uint8_t>(static_cast<int32_t>(t));
  }
}

}  // namespace

at::Tensor quantize_u8_cpu(const at::Tensor& input_in, double scale, int64_t zero_point) {
  // the checks and their order are reference.check_quantize_u8_args's
  check_float_tensor(input_in, "input");
  TORCH_CHECK_VALUE(input_in.scalar_type() == at::kFloat, "input: expected float32, got ", input_in.scalar_type());
  const float scale_f = static_cast<float>(scale);
  TORCH_CHECK_VALUE(std::isfinite(scale) && std::isfinite(scale_f) && scale_f > 0.f && std::isfinite(1.f / scale_f),
                    "scale: expected a positive finite float32 whose inverse is finite, got ", scale);
  TORCH_CHECK_VALUE(zero_point >= 0 && zero_point <= 255, "zero_point: expected an integer in [0, 255], got ",
                    zero_point);
  // a dense input in any layout (channels-last included) is read in storage order, and the output
  // takes its strides; anything else is made contiguous in the layout it suggests first
  const at::Tensor input =
      input_in.is_non_overlapping_and_dense() ? input_in : input_in.contiguous(input_in.suggest_memory_format());
  at::Tensor out = at::empty_like(input, input.options().dtype(at::kByte));
  TORCH_INTERNAL_ASSERT(out.strides() == input.strides());
  const int64_t n = input.numel();
  if (n == 0) return out;
  const float* ip = input.const_data_ptr<float>();
  uint8_t* op = out.data_ptr<uint8_t>();
  const float inv = 1.f / scale_f, zp = static_cast<float>(zero_point);
  at::parallel_for(0, n, 1 << 16,
                   [&](int64_t begin, int64_t end) { quantize_range(ip + begin, op + begin, end - begin, inv, zp); });
  return out;
}

}  // namespace ghoststereo
