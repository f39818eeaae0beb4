// hqp_jax native CPU kernel: hqp_jax.qp.active_set_solve (the cascade's warm active-set fast
// path) as ONE XLA FFI custom call. Same inputs, outputs and certificate as the XLA version
// (see its docstring for the math):
//
//   rows held at a bound: lower | equality (finite l), upper (finite u, not lower);
//   solve [[P, Aw'], [Aw, -(1 - w)]] [x; y] = [-q; b_w], regularized by reg = delta * scale
//   (+reg on the x block, -reg on the active rows, centred at x_ref), `refine` refinement steps
//   against the unregularized matrix; certified when feasible on all rows, dual residual small
//   and multipliers right-signed (1e-9 relative in float64, 1e-4 in float32).
//
// Difference in the arithmetic, not in the result: the inactive rows of the KKT system are
// decoupled (their row is -y_i = 0), so the LU (partial pivoting) runs over the x block and the
// active rows only, (n + n_active)^2 instead of (n + m)^2.
//
// Buffers: P (..., n, n), q (..., n), A (..., m, n), l, u (..., m), lower, upper (..., m) int32,
// x_ref (..., n); results x (..., n), y (..., m), certified (...) int32.
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>
#include <memory>
#include <string>
#include <vector>

#include "common.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

using hqp_native::dot;
using hqp_native::inf_norm;
using hqp_native::kInfBound;


// In-place LU with partial pivoting of the (k, k) row-major K (LAPACK getrf's algorithm);
// piv[i] = the row swapped with row i at step i. A zero pivot leaves inf/NaN in the solve,
// which the certificate's finiteness test catches.
template <typename T>
void lu_factor(T* K, int k, int* piv) {
  for (int j = 0; j < k; ++j) {
    int p = j;
    T best = std::abs(K[j * k + j]);
    for (int i = j + 1; i < k; ++i) {
      const T v = std::abs(K[i * k + j]);
      if (v > best) best = v, p = i;
    }
    piv[j] = p;
    if (p != j)
      for (int c = 0; c < k; ++c) std::swap(K[j * k + c], K[p * k + c]);
    const T inv = T(1) / K[j * k + j];
    const T* rj = K + j * k;
    for (int i = j + 1; i < k; ++i) {
      T* ri = K + i * k;
      const T f = ri[j] * inv;
      ri[j] = f;
#pragma omp simd
      for (int c = j + 1; c < k; ++c) ri[c] -= f * rj[c];
    }
  }
}

template <typename T>
void lu_solve(const T* LU, const int* piv, T* v, int k) {
  for (int j = 0; j < k; ++j)
    if (piv[j] != j) std::swap(v[j], v[piv[j]]);
  for (int i = 0; i < k; ++i) v[i] -= dot(LU + i * k, v, i);
  for (int i = k - 1; i >= 0; --i) v[i] = (v[i] - dot(LU + i * k + i + 1, v + i + 1, k - i - 1)) /
                                          LU[i * k + i];
}

template <typename T>
class ActiveSet {
 public:
  ActiveSet(int n, int m) : n_(n), m_(m) {
    const int N = n + m;
    K_.resize(size_t(N) * N), K0_.resize(size_t(N) * N), piv_.resize(N), rows_.resize(m);
    rhs_.resize(N), w_.resize(N), r_.resize(N), P_.resize(size_t(n) * n), g_.resize(n);
    aty_.resize(n), y_.resize(m), lo_.resize(m), up_.resize(m), b_.resize(m);
  }
  bool matches(int n, int m) const { return n == n_ && m == m_; }

  void solve(const T* Pin, const T* q, const T* A, const T* l, const T* u, const int32_t* lower,
             const int32_t* upper, const T* x_ref, int64_t refine, double delta, T* x, T* y,
             int32_t* ok_out) {
    const int n = n_, m = m_;
    const bool f64 = sizeof(T) >= 8;
    const T tol = f64 ? T(1e-9) : T(1e-4);
    // _cast: P symmetrized
    for (int i = 0; i < n; ++i)
      for (int j = 0; j < n; ++j) P_[i * n + j] = T(0.5) * (Pin[i * n + j] + Pin[j * n + i]);
    int na = 0;
    T lfin_max = 0, ufin_max = 0;
    for (int i = 0; i < m; ++i) {
      const bool lf = l[i] > T(-kInfBound), uf = u[i] < T(kInfBound);
      const bool eq = l[i] == u[i] && lf && uf;
      const bool lo = (lower[i] != 0 || eq) && lf;
      const bool up = upper[i] != 0 && uf && !lo;
      lo_[i] = lo, up_[i] = up;
      b_[i] = lo ? l[i] : (up ? u[i] : T(0));
      if (lo || up) rows_[na++] = i;
      if (lf) lfin_max = std::max(lfin_max, std::abs(l[i]));
      if (uf) ufin_max = std::max(ufin_max, std::abs(u[i]));
    }
    T scale = std::max(T(1), std::max(inf_norm(P_.data(), n * n), inf_norm(A, m * n)));
    const T reg = T(f64 ? delta : std::max(delta, 1e-6)) * scale;
    // Reduced KKT over (x, y_active): K0 = [[P, Aa'], [Aa, 0]]; K = K0 + diag(reg, -reg).
    const int N = n + na;
    std::fill(K0_.begin(), K0_.begin() + size_t(N) * N, T(0));
    for (int i = 0; i < n; ++i)
      for (int j = 0; j < n; ++j) K0_[i * N + j] = P_[i * n + j];
    for (int a = 0; a < na; ++a) {
      const T* ar = A + rows_[a] * n;
      for (int j = 0; j < n; ++j) {
        K0_[(n + a) * N + j] = ar[j];
        K0_[j * N + n + a] = ar[j];
      }
    }
    std::copy(K0_.begin(), K0_.begin() + size_t(N) * N, K_.begin());
    for (int i = 0; i < n; ++i) K_[i * N + i] += reg;
    for (int a = 0; a < na; ++a) K_[(n + a) * N + n + a] -= reg;
    lu_factor(K_.data(), N, piv_.data());
    for (int j = 0; j < n; ++j) rhs_[j] = -q[j];
    for (int a = 0; a < na; ++a) rhs_[n + a] = b_[rows_[a]];
    for (int j = 0; j < n; ++j) w_[j] = rhs_[j] + reg * x_ref[j];
    for (int a = 0; a < na; ++a) w_[n + a] = rhs_[n + a];
    lu_solve(K_.data(), piv_.data(), w_.data(), N);
    for (int64_t k = 0; k < refine; ++k) {
      for (int i = 0; i < N; ++i) r_[i] = rhs_[i] - dot(&K0_[i * N], w_.data(), N);
      lu_solve(K_.data(), piv_.data(), r_.data(), N);
      for (int i = 0; i < N; ++i) w_[i] += r_[i];
    }
    std::fill(y_.begin(), y_.end(), T(0));
    for (int a = 0; a < na; ++a) y_[rows_[a]] = w_[n + a];
    // certificate
    bool finite = true;
    for (int j = 0; j < n; ++j) finite &= std::isfinite(w_[j]);
    for (int i = 0; i < m; ++i) finite &= std::isfinite(y_[i]);
    const T rs = T(1) + std::max(lfin_max, ufin_max);
    bool feas = true;
    for (int i = 0; i < m; ++i) {
      const T ax = dot(A + i * n, w_.data(), n);
      const bool lf = l[i] > T(-kInfBound), uf = u[i] < T(kInfBound);
      // NaN-safe as in XLA: a NaN Ax fails both comparisons
      feas &= (lf ? ax >= l[i] - tol * rs : !std::isnan(ax)) &&
              (uf ? ax <= u[i] + tol * rs : !std::isnan(ax));
    }
    for (int i = 0; i < n; ++i) g_[i] = dot(&P_[i * n], w_.data(), n) + q[i];
    std::fill(aty_.begin(), aty_.end(), T(0));
    for (int i = 0; i < m; ++i) {
      const T yi = y_[i];
      if (yi == T(0)) continue;
      const T* ar = A + i * n;
      for (int j = 0; j < n; ++j) aty_[j] += ar[j] * yi;
    }
    T dual = 0;
    for (int j = 0; j < n; ++j) dual = std::max(dual, std::abs(g_[j] + aty_[j]));
    if (std::isnan(dual)) dual = std::numeric_limits<T>::infinity();
    const T dscale = T(1) + std::max(inf_norm(g_.data(), n), inf_norm(q, n));
    bool signs = true;
    for (int i = 0; i < m; ++i) {
      const bool eq = l[i] == u[i] && l[i] > T(-kInfBound) && u[i] < T(kInfBound);
      if (lo_[i] && !eq) signs &= y_[i] <= tol * dscale;
      if (up_[i] && !eq) signs &= y_[i] >= -tol * dscale;
    }
    const bool ok = finite && feas && signs && dual <= tol * dscale;
    for (int j = 0; j < n; ++j) x[j] = finite ? w_[j] : T(0);
    for (int i = 0; i < m; ++i) y[i] = finite ? y_[i] : T(0);
    *ok_out = ok;
  }

 private:
  int n_, m_;
  std::vector<T> K_, K0_, rhs_, w_, r_, P_, g_, aty_, y_, b_;
  std::vector<int> piv_, rows_;
  std::vector<char> lo_, up_;
};

template <ffi::DataType DT>
ffi::Error ActiveSetImpl(ffi::Buffer<DT> P, ffi::Buffer<DT> q, ffi::Buffer<DT> A,
                         ffi::Buffer<DT> l, ffi::Buffer<DT> u, ffi::Buffer<ffi::S32> lower,
                         ffi::Buffer<ffi::S32> upper, ffi::Buffer<DT> x_ref,
                         ffi::ResultBuffer<DT> x, ffi::ResultBuffer<DT> y,
                         ffi::ResultBuffer<ffi::S32> ok, int64_t refine, double delta) {
  using T = ffi::NativeType<DT>;
  hqp_native::Sizes sz;
  const char* err = nullptr;
  if (!hqp_native::batch_sizes(q.dimensions(), q.element_count(), l.dimensions(),
                               {{P.element_count(), 'P'}, {A.element_count(), 'A'},
                                {l.element_count(), 'm'}, {u.element_count(), 'm'},
                                {lower.element_count(), 'm'}, {upper.element_count(), 'm'},
                                {x_ref.element_count(), 'n'}},
                               &sz, &err))
    return ffi::Error::InvalidArgument(std::string("hqp_active_set: ") + err);
  const int n = sz.n, m = sz.m;
  const int64_t batch = sz.batch;
  thread_local hqp_native::WorkspaceCache<ActiveSet<T>> workspaces;
  ActiveSet<T>* cache = &workspaces.get([&](const ActiveSet<T>& w) { return w.matches(n, m); },
                                        [&] { return std::make_unique<ActiveSet<T>>(n, m); });
  for (int64_t b = 0; b < batch; ++b)
    cache->solve(P.typed_data() + b * n * n, q.typed_data() + b * n, A.typed_data() + b * m * n,
                 l.typed_data() + b * m, u.typed_data() + b * m, lower.typed_data() + b * m,
                 upper.typed_data() + b * m, x_ref.typed_data() + b * n, refine, delta,
                 x->typed_data() + b * n, y->typed_data() + b * m, ok->typed_data() + b);
  return ffi::Error::Success();
}

#define HQP_AS_BIND(DT)                 \
  ffi::Ffi::Bind()                      \
      .Arg<ffi::Buffer<DT>>()           \
      .Arg<ffi::Buffer<DT>>()           \
      .Arg<ffi::Buffer<DT>>()           \
      .Arg<ffi::Buffer<DT>>()           \
      .Arg<ffi::Buffer<DT>>()           \
      .Arg<ffi::Buffer<ffi::S32>>()     \
      .Arg<ffi::Buffer<ffi::S32>>()     \
      .Arg<ffi::Buffer<DT>>()           \
      .Ret<ffi::Buffer<DT>>()           \
      .Ret<ffi::Buffer<DT>>()           \
      .Ret<ffi::Buffer<ffi::S32>>()     \
      .Attr<int64_t>("refine")          \
      .Attr<double>("delta")

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(HqpActiveSetF64, ActiveSetImpl<ffi::F64>, HQP_AS_BIND(ffi::F64));
XLA_FFI_DEFINE_HANDLER_SYMBOL(HqpActiveSetF32, ActiveSetImpl<ffi::F32>, HQP_AS_BIND(ffi::F32));
