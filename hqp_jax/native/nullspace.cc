// hqp_jax native CPU kernel: hqp_jax.nullspace.gram_schmidt (the row-pivoted, rank-revealing
// Gram-Schmidt null space of the cascade's pinned rows) as ONE XLA FFI custom call. Same
// algorithm as the JAX version (see its module docstring for the math):
//
//   row space: n steps, each taking the row with the largest residual |r_i|^2 (first of equal
//   ones), accepted when that residual^2 > rank_tol, re-orthogonalized against the accepted
//   directions (classical Gram-Schmidt, the second pass), normalized, and projected out of
//   every row; once a pivot is refused every later one is too (residuals only shrink), so the
//   loop stops there;
//   complement: any orthonormal basis of the orthogonal complement of the accepted directions
//   spans the same null space; here the last n - k columns of the Householder QR of Q^T
//   (orthogonal to working precision, ~4 n k (n - k) flops instead of the pivoted
//   Gram-Schmidt's ~3 n^2 (n - k) that cost ~4 us of a ~4.5 us call on the dev CPU).
//
// Differences from the JAX version (the same subspaces and masks, another basis): zero rows
// are dropped up front, a row is dropped once its residual is at or below the threshold (it
// can never be a pivot again), each row's new residual norm is summed in the pass that updates
// it, and the complement is built by Householder reflections (above) rather than a second
// Gram-Schmidt, so the null-space basis differs by a rotation within the subspace (the
// cascade's result does not, beyond the round-off of its reduced QPs). Equal pivots may be
// broken differently too (the reductions run in another order).
//
// Buffers: Rn (..., r, n) unit or zero rows; results Z (..., n, n) (first n - k columns the
// null-space basis, the rest zero), free (..., n) 0/1, Q (..., n, n) (first k rows the
// row-space directions), kept (..., n) 0/1.
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <memory>
#include <string>
#include <vector>

#include "common.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

using hqp_native::dot4;

template <typename T>
class NullBasis {
 public:
  // Workspace for up to r_cap rows of width n: the cascade calls the kernel with a growing
  // number of pinned rows level by level, and one workspace serves them all (no allocation in
  // the real-time loop's steady state).
  NullBasis(int r_cap, int n)
      : r_cap_(r_cap), n_(n), R_(r_cap * n), E_(n * n), H_(n * n), nrm_(r_cap), v_(n), c_(n) {}
  bool fits(int r, int n) const { return r <= r_cap_ && n == n_; }
  int capacity() const { return r_cap_; }

  // v <- v - sum_s B_s (B_s . v) over the `count` rows of B (classical Gram-Schmidt).
  void orth_rows(const T* B, int count, T* v) {
    const int n = n_;
    for (int s = 0; s < count; ++s) c_[s] = dot4(B + s * n, v, n);
    for (int s = 0; s < count; ++s)
      for (int i = 0; i < n; ++i) v[i] -= c_[s] * B[s * n + i];
  }

  // v <- v / |v| (v = 0 when |v| = 0).
  void unit(T* v) {
    const T s = dot4(v, v, n_);
    const T inv = s > 0 ? T(1) / std::sqrt(s) : T(0);
    for (int i = 0; i < n_; ++i) v[i] *= inv;
  }

  // x_i <- x_i - (x_i . v) v for the `count` rows of X, refreshing their squared norms.
  void project_out(T* X, int count, const T* v, T* norms) {
    const int n = n_;
    for (int i = 0; i < count; ++i) {
      T* x = X + i * n;
      const T c = dot4(x, v, n);
      for (int j = 0; j < n; ++j) x[j] -= c * v[j];
      norms[i] = dot4(x, x, n);
    }
  }

  void solve(const T* Rn, int r, T rank_tol, T* Z, T* free, T* Q, T* kept) {
    const int n = n_;
    int rows = 0;  // the non-zero rows, packed
    for (int i = 0; i < r; ++i) {
      const T* src = Rn + i * n;
      const T s = dot4(src, src, n);
      if (s > 0) {
        std::memcpy(R_.data() + rows * n, src, n * sizeof(T));
        nrm_[rows++] = s;
      }
    }
    std::memset(Q, 0, n * n * sizeof(T));
    std::memset(Z, 0, n * n * sizeof(T));
    int k = 0;
    for (; k < n && rows > 0; ++k) {
      int p = 0;
      for (int i = 1; i < rows; ++i)
        if (nrm_[i] > nrm_[p]) p = i;
      if (!(nrm_[p] > rank_tol)) break;
      T* v = Q + k * n;
      std::memcpy(v, R_.data() + p * n, n * sizeof(T));
      orth_rows(Q, k, v);
      unit(v);
      project_out(R_.data(), rows, v, nrm_.data());
      // A row at or below the threshold can never be a pivot again (residuals only shrink):
      // drop it (swap with the last).
      for (int i = 0; i < rows;) {
        if (nrm_[i] > rank_tol) {
          ++i;
          continue;
        }
        --rows;
        std::memcpy(R_.data() + i * n, R_.data() + rows * n, n * sizeof(T));
        nrm_[i] = nrm_[rows];
      }
    }
    // The complement: a Householder QR of Q^T (n x k), Q^T = H_0 ... H_{k-1} [D; 0] (D
    // diagonal, +-1); the last n - k columns of H_0 ... H_{k-1} are orthonormal and orthogonal
    // to every q_t.
    T* W = E_.data();  // Q^T, row-major (n x k): W[i * k + t] = Q[t * n + i]
    T* V = H_.data();  // reflector t in V[t * n + t .. t * n + n - 1], unit length
    for (int i = 0; i < n; ++i)
      for (int t = 0; t < k; ++t) W[i * k + t] = Q[t * n + i];
    for (int t = 0; t < k; ++t) {
      T nx = 0;
      for (int i = t; i < n; ++i) nx += W[i * k + t] * W[i * k + t];
      nx = std::sqrt(nx);
      const T x0 = W[t * k + t];
      const T alpha = x0 >= 0 ? -nx : nx;  // v = x - alpha e_1 without cancellation
      T* v = V + t * n;
      for (int i = t; i < n; ++i) v[i] = W[i * k + t];
      v[t] -= alpha;
      T nv = 0;
      for (int i = t; i < n; ++i) nv += v[i] * v[i];
      const T inv = nv > 0 ? T(1) / std::sqrt(nv) : T(0);
      for (int i = t; i < n; ++i) v[i] *= inv;
      for (int c = t; c < k; ++c) {  // W[t:, t:] <- (I - 2 v v^T) W[t:, t:]
        T d = 0;
        for (int i = t; i < n; ++i) d += v[i] * W[i * k + c];
        d *= 2;
        for (int i = t; i < n; ++i) W[i * k + c] -= d * v[i];
      }
    }
    for (int c = k; c < n; ++c) {  // column c - k of Z: H_0 ... H_{k-1} e_c
      T* y = v_.data();
      for (int i = 0; i < n; ++i) y[i] = i == c ? T(1) : T(0);
      for (int t = k - 1; t >= 0; --t) {
        const T* v = V + t * n;
        T d = 0;
        for (int i = t; i < n; ++i) d += v[i] * y[i];
        d *= 2;
        for (int i = t; i < n; ++i) y[i] -= d * v[i];
      }
      for (int i = 0; i < n; ++i) Z[i * n + (c - k)] = y[i];
    }
    for (int j = 0; j < n; ++j) free[j] = j < n - k ? T(1) : T(0), kept[j] = j < k ? T(1) : T(0);
  }

 private:
  int r_cap_, n_;
  std::vector<T> R_, E_, H_, nrm_, v_, c_;
};

template <ffi::DataType DT>
ffi::Error NullBasisImpl(ffi::Buffer<DT> Rn, ffi::ResultBuffer<DT> Z, ffi::ResultBuffer<DT> free,
                         ffi::ResultBuffer<DT> Q, ffi::ResultBuffer<DT> kept, double rank_tol) {
  using T = ffi::NativeType<DT>;
  const auto dims = Rn.dimensions();
  if (dims.size() < 2) return ffi::Error::InvalidArgument("hqp_null_basis: Rn needs >= 2 dims");
  const int64_t n = dims[dims.size() - 1], r = dims[dims.size() - 2];
  if (n <= 0 || r <= 0) return ffi::Error::InvalidArgument("hqp_null_basis: empty Rn");
  const int64_t batch = Rn.element_count() / (r * n);
  if (Z->element_count() != batch * n * n || free->element_count() != batch * n ||
      Q->element_count() != batch * n * n || kept->element_count() != batch * n)
    return ffi::Error::InvalidArgument("hqp_null_basis: inconsistent buffer sizes");
  thread_local std::unique_ptr<NullBasis<T>> cache;
  if (!cache || !cache->fits(static_cast<int>(r), static_cast<int>(n))) {
    const int cap = cache && cache->fits(0, static_cast<int>(n)) ? cache->capacity() : 0;
    cache = std::make_unique<NullBasis<T>>(std::max(cap, static_cast<int>(r)),
                                           static_cast<int>(n));
  }
  for (int64_t b = 0; b < batch; ++b)
    cache->solve(Rn.typed_data() + b * r * n, static_cast<int>(r), static_cast<T>(rank_tol),
                 Z->typed_data() + b * n * n, free->typed_data() + b * n,
                 Q->typed_data() + b * n * n, kept->typed_data() + b * n);
  return ffi::Error::Success();
}

#define HQP_NB_BIND(DT)         \
  ffi::Ffi::Bind()              \
      .Arg<ffi::Buffer<DT>>()   \
      .Ret<ffi::Buffer<DT>>()   \
      .Ret<ffi::Buffer<DT>>()   \
      .Ret<ffi::Buffer<DT>>()   \
      .Ret<ffi::Buffer<DT>>()   \
      .Attr<double>("rank_tol")

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(HqpNullBasisF64, NullBasisImpl<ffi::F64>, HQP_NB_BIND(ffi::F64));
XLA_FFI_DEFINE_HANDLER_SYMBOL(HqpNullBasisF32, NullBasisImpl<ffi::F32>, HQP_NB_BIND(ffi::F32));
