// Memory-side helpers of the kernels whose cost is writing a large fresh output.
#include "../ghoststereo.h"

#include <cstdint>

#if defined(__linux__)
#include <sys/mman.h>
#endif
#if defined(__SSE2__)
#include <immintrin.h>
#endif

namespace ghoststereo {

void advise_huge_pages(const at::Tensor& t) {
#if defined(__linux__) && defined(MADV_HUGEPAGE)
  // A fresh output above glibc's mmap threshold is untouched memory: first-touch page faults
  // on 4 KiB pages cost more than computing a cost volume. Asking for transparent huge pages
  // before the first write replaces ~500 faults per 2 MiB with one. Advisory only: a kernel
  // without THP, or "never", leaves the call without effect and the result is the same.
  constexpr uintptr_t kHuge = uintptr_t(2) << 20;
  const size_t nbytes = t.numel() * t.element_size();
  if (nbytes < 2 * kHuge) return;
  const uintptr_t begin = reinterpret_cast<uintptr_t>(t.data_ptr());
  const uintptr_t lo = (begin + kHuge - 1) & ~(kHuge - 1);
  const uintptr_t hi = (begin + nbytes) & ~(kHuge - 1);
  if (hi > lo) (void)madvise(reinterpret_cast<void*>(lo), hi - lo, MADV_HUGEPAGE);
#else
  (void)t;
#endif
}

// Streaming (non-temporal) stores skip the read-for-ownership of each output line: a volume
// larger than the caches is written once and read later by another op, so caching it on the
// way out only doubles the memory traffic.
void stream_store(float* dst, const float* src, int64_t n) {
  int64_t i = 0;
#if defined(__SSE2__)
  for (; i < n && (reinterpret_cast<uintptr_t>(dst + i) & 15u) != 0; ++i) dst[i] = src[i];
  for (; i + 4 <= n; i += 4) _mm_stream_ps(dst + i, _mm_loadu_ps(src + i));
#endif
  for (; i < n; ++i) dst[i] = src[i];
}

void stream_store(double* dst, const double* src, int64_t n) {
  int64_t i = 0;
#if defined(__SSE2__)
  for (; i < n && (reinterpret_cast<uintptr_t>(dst + i) & 15u) != 0; ++i) dst[i] = src[i];
  for (; i + 2 <= n; i += 2) _mm_stream_pd(dst + i, _mm_loadu_pd(src + i));
#endif
  for (; i < n; ++i) dst[i] = src[i];
}

void stream_fence() {
#if defined(__SSE2__)
  _mm_sfence();  // streaming stores are weakly ordered: publish them before the join
#endif
}

}  // namespace ghoststereo
