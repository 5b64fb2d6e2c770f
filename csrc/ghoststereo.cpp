// Schema and CPU registration of every ghoststereo op, in one place.
#include "ghoststereo.h"

#include <torch/library.h>

#include <cstdio>
#include <memory>
#include <string>

#ifdef GHOSTSTEREO_PYTHON_MODULE
#include <Python.h>
#endif

namespace ghoststereo {

void check_float_tensor(const at::Tensor& t, const char* name) {
  TORCH_CHECK_VALUE(t.defined(), name, ": expected a tensor, got None");
  const auto dtype = t.scalar_type();
  // isFloatingType also admits the float8 types, which no kernel here is instantiated for
  TORCH_CHECK_VALUE(dtype == at::kFloat || dtype == at::kDouble || dtype == at::kBFloat16 || dtype == at::kHalf, name,
                    ": expected a floating-point tensor (float32, float64, bfloat16 or float16), got ",
                    t.scalar_type());
  TORCH_CHECK_VALUE(t.device().is_cpu(), name, ": the fused kernel runs on CPU tensors only, got device ", t.device());
}

}  // namespace ghoststereo

namespace {

void define_ops(torch::Library& m) {
  m.def("gwc_volume(Tensor left, Tensor right, int max_disp, int num_groups, bool normalize=False) -> Tensor");
  m.def(
      "gwc_volume_backward(Tensor grad, Tensor left, Tensor right, int max_disp, int num_groups, "
      "bool normalize) -> (Tensor, Tensor)");
  // The indices are an extra output so that autograd's setup_context can save them.
  m.def("topk_regression(Tensor cost, int k=2) -> (Tensor, Tensor)");
  m.def("topk_regression_backward(Tensor grad, Tensor cost, Tensor out, Tensor indices) -> Tensor");
  m.def("context_upsample(Tensor disp, Tensor weights) -> Tensor");
  m.def("context_upsample_backward(Tensor grad, Tensor disp, Tensor weights) -> (Tensor, Tensor)");
  // context_upsample(disp, softmax(logits, dim=1)); the forward never writes the weights.
  m.def("softmax_context_upsample(Tensor disp, Tensor logits) -> Tensor");
  m.def("softmax_context_upsample_backward(Tensor grad, Tensor disp, Tensor logits) -> (Tensor, Tensor)");
  // A building block of models' backward passes (stride-1 "same" depthwise conv3d), not differentiable.
  m.def("depthwise_conv3d_weight_grad(Tensor grad, Tensor input, int[3] kernel_size, int[3] padding) -> Tensor");
  // Inference forward of a dense stride-1 "same" conv3d on few output channels, bias and activation fused.
  m.def(
      "narrow_conv3d(Tensor input, Tensor weight, Tensor? bias, int[3] padding, str activation='none', "
      "float negative_slope=0.01) -> Tensor");
  // Inference forward of a depthwise conv2d / conv3d, bias and activation fused.
  m.def(
      "depthwise_conv(Tensor input, Tensor weight, Tensor? bias, int[] stride, int[] padding, "
      "str activation='none', float negative_slope=0.01) -> Tensor");
  // A Ghost module's output: cat(input, act(depthwise conv of input's first C2 channels)) along the
  // channels, stride 1, "same" padding, written channels-last in one pass.
  m.def(
      "ghost_cheap_cat(Tensor input, Tensor weight, Tensor? bias, str activation='none', "
      "float negative_slope=0.01) -> Tensor");
  // Inference forward of the 2x upsampling transposed conv2d / conv3d (kernel 4, stride 2, padding 1),
  // bias and activation fused; channels_last=False writes a contiguous map.
  m.def(
      "conv_transpose_x2(Tensor input, Tensor weight, Tensor? bias, str activation='none', "
      "float negative_slope=0.01, bool channels_last=True) -> Tensor");
  // Inference forward of a dense 3x3 / 5x5 conv2d, stride 1, "same" padding, by Winograd F(4x4, 3x3) /
  // F(2x2, 5x5), bias and activation fused, channels-last out.
  m.def(
      "winograd_conv2d(Tensor input, Tensor weight, Tensor? bias, str activation='none', "
      "float negative_slope=0.01) -> Tensor");
  // float32 -> uint8: clamp(round-half-even(fma(x, 1 / scale, zero_point)), 0, 255), what
  // quantize_per_tensor(...).int_repr() gives, in one pass and in the input's layout (an int8 conv's input).
  m.def("quantize_u8(Tensor input, float scale, int zero_point) -> Tensor");
  // Training-mode batch norm with batch statistics: (out, mean, invstd); running statistics are the caller's.
  m.def("batch_norm_train(Tensor input, Tensor? weight, Tensor? bias, float eps) -> (Tensor, Tensor, Tensor)");
  m.def(
      "batch_norm_train_backward(Tensor grad, Tensor input, Tensor? weight, Tensor mean, Tensor invstd) "
      "-> (Tensor, Tensor, Tensor)");
}

void impl_cpu_ops(torch::Library& m) {
  m.impl("gwc_volume", &ghoststereo::gwc_volume_cpu);
  m.impl("gwc_volume_backward", &ghoststereo::gwc_volume_backward_cpu);
  m.impl("topk_regression", &ghoststereo::topk_regression_cpu);
  m.impl("topk_regression_backward", &ghoststereo::topk_regression_backward_cpu);
  m.impl("context_upsample", &ghoststereo::context_upsample_cpu);
  m.impl("context_upsample_backward", &ghoststereo::context_upsample_backward_cpu);
  m.impl("softmax_context_upsample", &ghoststereo::softmax_context_upsample_cpu);
  m.impl("softmax_context_upsample_backward", &ghoststereo::softmax_context_upsample_backward_cpu);
  m.impl("depthwise_conv3d_weight_grad", &ghoststereo::depthwise_conv3d_weight_grad_cpu);
  m.impl("narrow_conv3d", &ghoststereo::narrow_conv3d_cpu);
  m.impl("depthwise_conv", &ghoststereo::depthwise_conv_cpu);
  m.impl("ghost_cheap_cat", &ghoststereo::ghost_cheap_cat_cpu);
  m.impl("conv_transpose_x2", &ghoststereo::conv_transpose_x2_cpu);
  m.impl("winograd_conv2d", &ghoststereo::winograd_conv2d_cpu);
  m.impl("quantize_u8", &ghoststereo::quantize_u8_cpu);
  m.impl("batch_norm_train", &ghoststereo::batch_norm_train_cpu);
  m.impl("batch_norm_train_backward", &ghoststereo::batch_norm_train_backward_cpu);
}

#ifdef GHOSTSTEREO_PYTHON_MODULE
constexpr const char* kBuild = "ghoststereo._C";
#else
constexpr const char* kBuild = "libghoststereo_ops";
#endif

// Why this build registered nothing (empty when it registered the ops).
std::string refused;

// The Python extension and the CMake library define the same namespace, and a second
// TORCH_LIBRARY for it throws from a static initializer, which aborts the process: the build
// loaded second catches that and stays inert, and says so.
struct Registration {
  std::unique_ptr<torch::Library> def, impl;
  Registration() {
    try {
      def = std::make_unique<torch::Library>(torch::Library::DEF, "ghoststereo", std::nullopt, kBuild, __LINE__);
    } catch (const c10::Error& e) {
      const std::string what = e.what_without_backtrace();
      const auto at = what.find("registered at ");
      const std::string previous = at == std::string::npos ? what : what.substr(at, what.find(';', at) - at);
      refused = std::string("ghoststereo: ") + kBuild +
                " registered no ops: torch.ops.ghoststereo is already in this process (" + previous +
                "); load one build per process: ghoststereo.ops (which loads ghoststereo._C, with autograd and "
                "torch.compile support) or torch.ops.load_library of the CMake-built libghoststereo_ops (the "
                "forward and backward ops only), not both";
#ifndef GHOSTSTEREO_PYTHON_MODULE
      std::fprintf(stderr, "%s\n", refused.c_str());
#endif
      return;
    }
    define_ops(*def);
    impl =
        std::make_unique<torch::Library>(torch::Library::IMPL, "ghoststereo", c10::DispatchKey::CPU, kBuild, __LINE__);
    impl_cpu_ops(*impl);
  }
};

const Registration registration;

}  // namespace

#ifdef GHOSTSTEREO_PYTHON_MODULE
// An empty Python module: importing ghoststereo._C runs the static registration above.
extern "C" PyMODINIT_FUNC PyInit__C(void) {
  if (!refused.empty()) {
    PyErr_SetString(PyExc_RuntimeError, refused.c_str());
    return nullptr;
  }
  static struct PyModuleDef module_def = {PyModuleDef_HEAD_INIT, "_C", "ghoststereo fused CPU ops", -1, nullptr};
  return PyModule_Create(&module_def);
}
#endif
