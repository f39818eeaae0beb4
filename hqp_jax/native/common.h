// Shared by the hqp_jax native kernels (admm.cc, active_set.cc): vector helpers and the
// batch-size check of an FFI call. Header-only; every function is inline or a template.
#ifndef HQP_JAX_NATIVE_COMMON_H_
#define HQP_JAX_NATIVE_COMMON_H_

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <initializer_list>
#include <utility>

#include "xla/ffi/api/ffi.h"

namespace hqp_native {

// Bounds with magnitude at or above this are infinite (hqp_jax.qp.INF_BOUND).
constexpr double kInfBound = 1e20;

template <typename T>
T inf_norm(const T* v, int k) {
  T r = 0;
#pragma omp simd reduction(max : r)
  for (int i = 0; i < k; ++i) r = std::max(r, std::abs(v[i]));
  return r;
}

template <typename T>
T dot(const T* a, const T* b, int k) {
  T s = 0;
#pragma omp simd reduction(+ : s)
  for (int i = 0; i < k; ++i) s += a[i] * b[i];
  return s;
}

// Sizes of one QP (n from q's last dim, m from l's) and the number of problems of a batched
// call; `counts` = (element count, elements per problem) of every other buffer, which must
// hold `batch` problems too. Returns false (and leaves an error message) when they do not.
struct Sizes {
  int n = 0, m = 0;
  int64_t batch = 0;
};

inline bool batch_sizes(xla::ffi::Span<const int64_t> q_dims, int64_t q_count,
                        xla::ffi::Span<const int64_t> l_dims,
                        std::initializer_list<std::pair<int64_t, char>> counts, Sizes* out,
                        const char** error) {
  if (q_dims.size() < 1 || l_dims.size() < 1) return *error = "q, l need >= 1 dim", false;
  const int64_t n = q_dims.back(), m = l_dims.back();
  if (n <= 0) return *error = "n must be >= 1", false;
  const int64_t batch = q_count / n;
  for (const auto& [count, kind] : counts) {
    // kind: 'n' (n,), 'm' (m,), 'P' (n, n), 'A' (m, n)
    const int64_t per = kind == 'n' ? n : kind == 'm' ? m : kind == 'P' ? n * n : m * n;
    if (count != batch * per) return *error = "inconsistent buffer sizes", false;
  }
  *out = Sizes{static_cast<int>(n), static_cast<int>(m), batch};
  return true;
}

}  // namespace hqp_native

#endif  // HQP_JAX_NATIVE_COMMON_H_
