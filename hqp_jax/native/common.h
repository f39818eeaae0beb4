// Shared by the hqp_jax native kernels (admm.cc, active_set.cc): vector helpers and the
// batch-size check of an FFI call. Header-only; every function is inline or a template.
#ifndef HQP_JAX_NATIVE_COMMON_H_
#define HQP_JAX_NATIVE_COMMON_H_

#include <algorithm>
#include <array>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <initializer_list>
#include <memory>
#include <utility>

#include "xla/ffi/api/ffi.h"

namespace hqp_native {

// Bounds with magnitude at or above this are infinite (hqp_jax.qp.INF_BOUND).
constexpr double kInfBound = 1e20;

// std::max / std::min by value, with their exact semantics ((a < b) ? b : a, (b < a) ? b : a):
// in vector loops the reference-returning std:: forms made gcc spill to the stack and gather.
template <typename T>
inline T vmax(T a, T b) {
  return a < b ? b : a;
}
template <typename T>
inline T vmin(T a, T b) {
  return b < a ? b : a;
}

// Four lanes (GCC/Clang vector extensions: one 256-bit register for double): an `omp simd`
// reduction kept its vector accumulator on the stack and merged the remainder through memory
// (store-forwarding stalls on these 15-45 element rows), and plain scalar code with four
// accumulators is not packed by the compiler. Lane l takes the elements i = l mod 4 of the
// whole multiples of four; then (l0, l2), (l1, l3), then the remainder in order: one fixed
// order, the same bits on every call. (max is exact in any order.)
template <typename T>
struct Lanes {
  typedef T V __attribute__((vector_size(4 * sizeof(T))));
  static V load(const T* p) {
    V v;
    std::memcpy(&v, p, sizeof(V));
    return v;
  }
  static void store(T* p, const V& v) { std::memcpy(p, &v, sizeof(V)); }
  static T sum(const V& v) { return (v[0] + v[2]) + (v[1] + v[3]); }
  static T max(const V& v) { return vmax(vmax(v[0], v[2]), vmax(v[1], v[3])); }
};

template <typename T>
inline T inf_norm(const T* v, int k) {
  using L = Lanes<T>;
  typename L::V s = {};
  int i = 0;
  for (; i + 4 <= k; i += 4) {
    typename L::V a = L::load(v + i);
    a = a < 0 ? -a : a;
    s = s < a ? a : s;
  }
  T r = L::max(s);
  for (; i < k; ++i) r = vmax(r, std::abs(v[i]));
  return r;
}

// sum_i a[i] b[i] as an `omp simd` reduction (the active-set kernel: its answers are held to
// 1e-10 of the XLA kernel's, and the faster form below changed them by a few 1e-10 on
// ill-conditioned KKT systems without a measurable gain in the 1 kHz loop).
template <typename T>
T dot(const T* a, const T* b, int k) {
  T s = 0;
#pragma omp simd reduction(+ : s)
  for (int i = 0; i < k; ++i) s += a[i] * b[i];
  return s;
}

// sum_i a[i] b[i], summed in the lane order above (the ADMM kernel: -7 µs of its ~41 µs per
// 15 x 30 level QP on the dev CPU).
template <typename T>
inline T dot4(const T* a, const T* b, int k) {
  using L = Lanes<T>;
  typename L::V s = {};
  int i = 0;
  for (; i + 4 <= k; i += 4) s += L::load(a + i) * L::load(b + i);
  T r = L::sum(s);
  for (; i < k; ++i) r += a[i] * b[i];
  return r;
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

// A thread's kernel workspaces for the last kSlots problem shapes (allocation happens only for a
// shape not among them): a real-time loop that alternates between QPs of several shapes on one
// thread (levels of different sizes) allocates nothing in its steady state. get(match, make)
// returns the first workspace w with match(w), else a new make() in the oldest slot.
template <typename S, int kSlots = 8>
class WorkspaceCache {
 public:
  template <typename Match, typename Make>
  S& get(Match match, Make make) {
    for (auto& w : slots_)
      if (w && match(*w)) return *w;
    std::unique_ptr<S>& slot = slots_[next_];
    next_ = (next_ + 1) % kSlots;
    slot = make();
    return *slot;
  }

 private:
  std::array<std::unique_ptr<S>, kSlots> slots_;
  int next_ = 0;
};

}  // namespace hqp_native

#endif  // HQP_JAX_NATIVE_COMMON_H_
