// Shared declarations of the ghoststereo CPU kernels.
#pragma once

#include <ATen/ATen.h>
#include <ATen/OpMathType.h>
#include <ATen/Parallel.h>
#include <c10/util/Exception.h>

#include <cstdint>
#include <cstdlib>
#include <optional>
#include <string_view>
#include <tuple>

// Runtime ISA dispatch for the hot inner loops: GCC compiles each marked function three
// times (AVX-512, AVX2+FMA, baseline x86-64) and an ifunc resolver picks one at load time,
// so one build is fast here and still runs on an older x86-64. Elsewhere: plain -O3 code.
#if defined(__GNUC__) && !defined(__clang__) && defined(__x86_64__) && !defined(GHOSTSTEREO_NO_CLONES)
#define GS_CLONES __attribute__((target_clones("arch=x86-64-v4", "arch=x86-64-v3", "default")))
#define GS_HAS_CLONES 1
#else
#define GS_CLONES
#endif

namespace ghoststereo {

// Whether the AVX-512 clone is the one that runs: a kernel may then keep 16-lane vectors in its
// 32 vector registers (in the other clones they would spill). GHOSTSTEREO_NO_AVX512 set to anything
// but "" or "0" says no, so that the tests can check that both widths give the same bits on one machine.
inline bool avx512_switched_off() {
  const char* v = std::getenv("GHOSTSTEREO_NO_AVX512");
  return v != nullptr && v[0] != '\0' && !(v[0] == '0' && v[1] == '\0');
}
inline bool has_avx512() {
#ifdef GS_HAS_CLONES
  static const bool yes = __builtin_cpu_supports("x86-64-v4") && !avx512_switched_off();
  return yes;
#else
  return false;
#endif
}

// CGI-Stereo's convention: v / (||v|| + eps), eps outside the root.
constexpr double kNormEps = 1e-5;

void check_float_tensor(const at::Tensor& t, const char* name);

// memory.cpp: huge-page hint for a fresh large output; streaming row stores and their fence.
void advise_huge_pages(const at::Tensor& t);
void stream_store(float* dst, const float* src, int64_t n);
void stream_store(double* dst, const double* src, int64_t n);
void stream_fence();

at::Tensor gwc_volume_cpu(const at::Tensor& left, const at::Tensor& right, int64_t max_disp, int64_t num_groups,
                          bool normalize);
std::tuple<at::Tensor, at::Tensor> gwc_volume_backward_cpu(const at::Tensor& grad, const at::Tensor& left,
                                                           const at::Tensor& right, int64_t max_disp,
                                                           int64_t num_groups, bool normalize);

std::tuple<at::Tensor, at::Tensor> topk_regression_cpu(const at::Tensor& cost, int64_t k);
at::Tensor topk_regression_backward_cpu(const at::Tensor& grad, const at::Tensor& cost, const at::Tensor& out,
                                        const at::Tensor& indices);

at::Tensor context_upsample_cpu(const at::Tensor& disp, const at::Tensor& weights);
at::Tensor softmax_context_upsample_cpu(const at::Tensor& disp, const at::Tensor& logits);
std::tuple<at::Tensor, at::Tensor> softmax_context_upsample_backward_cpu(const at::Tensor& grad, const at::Tensor& disp,
                                                                         const at::Tensor& logits);
std::tuple<at::Tensor, at::Tensor> context_upsample_backward_cpu(const at::Tensor& grad, const at::Tensor& disp,
                                                                 const at::Tensor& weights);

std::tuple<at::Tensor, at::Tensor, at::Tensor> batch_norm_train_cpu(const at::Tensor& input,
                                                                    const std::optional<at::Tensor>& weight,
                                                                    const std::optional<at::Tensor>& bias, double eps);
std::tuple<at::Tensor, at::Tensor, at::Tensor> batch_norm_train_backward_cpu(const at::Tensor& grad,
                                                                             const at::Tensor& input,
                                                                             const std::optional<at::Tensor>& weight,
                                                                             const at::Tensor& mean,
                                                                             const at::Tensor& invstd);

at::Tensor depthwise_conv3d_weight_grad_cpu(const at::Tensor& grad, const at::Tensor& input,
                                            at::IntArrayRef kernel_size, at::IntArrayRef padding);

at::Tensor narrow_conv3d_cpu(const at::Tensor& input, const at::Tensor& weight, const std::optional<at::Tensor>& bias,
                             at::IntArrayRef padding, std::string_view activation, double negative_slope);

at::Tensor depthwise_conv_cpu(const at::Tensor& input, const at::Tensor& weight, const std::optional<at::Tensor>& bias,
                              at::IntArrayRef stride, at::IntArrayRef padding, std::string_view activation,
                              double negative_slope);
at::Tensor ghost_cheap_cat_cpu(const at::Tensor& input, const at::Tensor& weight, const std::optional<at::Tensor>& bias,
                               std::string_view activation, double negative_slope);

at::Tensor conv_transpose_x2_cpu(const at::Tensor& input, const at::Tensor& weight,
                                 const std::optional<at::Tensor>& bias, std::string_view activation,
                                 double negative_slope, bool channels_last);

at::Tensor winograd_conv2d_cpu(const at::Tensor& input, const at::Tensor& weight, const std::optional<at::Tensor>& bias,
                               std::string_view activation, double negative_slope);

at::Tensor quantize_u8_cpu(const at::Tensor& input, double scale, int64_t zero_point);

}  // namespace ghoststereo
