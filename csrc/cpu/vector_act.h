// The vector type and the fused activation shared by the inference conv kernels.
#pragma once

#include "../ghoststereo.h"

#include <string>
#include <string_view>

namespace ghoststereo {

enum class Act { kNone, kRelu, kLeaky };

inline Act parse_activation(std::string_view activation) {
  if (activation == "none") return Act::kNone;
  if (activation == "relu") return Act::kRelu;
  if (activation == "leaky_relu") return Act::kLeaky;
  TORCH_CHECK_VALUE(false, "activation: expected 'none', 'relu' or 'leaky_relu', got '", std::string(activation), "'");
}

// L-lane vectors of T (8 floats: one AVX register), read and written only through vload / vstore;
// one lane is T itself, so a kernel's scalar tail is the same template as its vector code.
template <typename T, int L = 8>
struct Vec {
  typedef T type __attribute__((vector_size(L * sizeof(T))));
  static constexpr int kLanes = L;
};
template <typename T>
struct Vec<T, 1> {
  typedef T type;
  static constexpr int kLanes = 1;
};

// Unaligned loads and stores by copy: a dereferenced vector pointer is an aligned move (GCC drops an
// aligned() attribute on a typedef inside a template), which faults on a channels-last row whose C
// is not a multiple of the lanes.
template <typename V, typename T>
inline void vload(V& v, const T* p) {
  __builtin_memcpy(&v, p, sizeof(V));
}
template <typename V, typename T>
inline void vstore(T* p, const V& v) {
  __builtin_memcpy(p, &v, sizeof(V));
}

// *dst = act(a): a store, not a returned vector (a vector return changes the baseline clone's ABI)
template <typename V, typename T>
inline void store_activated(V a, Act act, T slope, T* dst) {
  const V zero = {};
  if (act == Act::kRelu) {
    a = a > zero ? a : zero;
  } else if (act == Act::kLeaky) {
    a = a > zero ? a : a * slope;
  }
  vstore(dst, a);
}

}  // namespace ghoststereo
