// Argument checks shared by the kernels. Every message has one form: "<argument>: expected <what>,
// got <what it was>", with the argument that is wrong named first and the reference it is compared
// with named in the expectation. ghoststereo/_checks.py prints the same words for the Python faces.
#pragma once

#include "../ghoststereo.h"

namespace ghoststereo {

inline void check_dims(const at::Tensor& t, const char* name, int64_t dims, const char* layout) {
  TORCH_CHECK_VALUE(t.dim() == dims, name, ": expected a ", dims, "-D tensor ", layout, ", got shape ", t.sizes());
}

inline void check_same_dtype(const at::Tensor& t, const char* name, const at::Tensor& ref, const char* ref_name) {
  TORCH_CHECK_VALUE(t.scalar_type() == ref.scalar_type(), name, ": expected the dtype of ", ref_name, " (",
                    ref.scalar_type(), "), got ", t.scalar_type());
}

inline void check_same_device(const at::Tensor& t, const char* name, const at::Tensor& ref, const char* ref_name) {
  TORCH_CHECK_VALUE(t.device() == ref.device(), name, ": expected the device of ", ref_name, " (", ref.device(),
                    "), got ", t.device());
}

inline void check_same_shape(const at::Tensor& t, const char* name, const at::Tensor& ref, const char* ref_name) {
  TORCH_CHECK_VALUE(t.sizes() == ref.sizes(), name, ": expected the shape of ", ref_name, " ", ref.sizes(), ", got ",
                    t.sizes());
}

// layout names the dimensions, e.g. "(B, 1, H, W)", for the values in expected.
inline void check_shape(const at::Tensor& t, const char* name, at::IntArrayRef expected, const char* layout) {
  TORCH_CHECK_VALUE(t.sizes() == expected, name, ": expected shape ", layout, " = ", expected, ", got ", t.sizes());
}

inline void check_float32_or_64(const at::Tensor& t, const char* name) {
  TORCH_CHECK_VALUE(t.scalar_type() == at::kFloat || t.scalar_type() == at::kDouble, name,
                    ": expected float32 or float64, got ", t.scalar_type());
}

// An inference conv's input and dense (groups 1) weight: float, `dims`-D, one dtype, float32 or
// float64, C_in = the input's channels (reference._check_dense_conv_tensors's order).
inline void check_dense_conv_tensors(const at::Tensor& input, const at::Tensor& weight, int64_t dims,
                                     const char* layout, const char* weight_layout) {
  check_float_tensor(input, "input");
  check_float_tensor(weight, "weight");
  check_dims(input, "input", dims, layout);
  check_dims(weight, "weight", dims, weight_layout);
  check_same_dtype(weight, "weight", input, "input");
  check_float32_or_64(input, "input");
  TORCH_CHECK_VALUE(weight.size(1) == input.size(1), "weight: expected C_in = input.size(1) = ", input.size(1),
                    " input channels, got shape ", weight.sizes(), " (groups are not supported)");
}

// An inference conv's optional bias, checked against input (dtype) and its channel count: the bias
// contiguous, or zeros where there is none, so the kernels always add one.
inline at::Tensor checked_bias(const std::optional<at::Tensor>& bias, const at::Tensor& input, int64_t channels,
                               const char* layout) {
  if (!bias.has_value() || !bias->defined()) return at::zeros({channels}, input.options());
  check_float_tensor(*bias, "bias");
  check_same_dtype(*bias, "bias", input, "input");
  check_shape(*bias, "bias", {channels}, layout);
  return bias->contiguous();
}

}  // namespace ghoststereo
