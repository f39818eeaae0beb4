// hqp_jax native CPU kernel: the fixed-iteration ADMM (OSQP) solve of hqp_jax/qp.py as ONE
// XLA FFI custom call, so that a level QP costs one kernel launch instead of ~730 small XLA:CPU
// kernels. The arithmetic is the same algorithm, step for step (see hqp_jax/qp.py's module
// docstring for the math): Ruiz equilibration, per-row rho, one Cholesky of
// K = P~ + sigma I + A~' R A~, `iters` over-relaxed ADMM iterations, up to `polish_rounds`
// active-set polish rounds of up to `polish_iters` refinement steps (proximal method of
// multipliers; both stop at their fixed point, see polish_round), OSQP's unscaled residuals,
// infeasibility certificates and the status code. Non-finite input gives status NON_FINITE and
// the sanitized warm start as output (never NaN).
//
// Buffers (row-major, any leading batch dims, identical on every input: vmap_method
// "broadcast_all"): P (..., n, n), q (..., n), A (..., m, n), l, u (..., m), x0 (..., n),
// z0, y0 (..., m); results x (..., n), z, y (..., m), prim, dual (...), status (...) int32,
// polished (...) int32.
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <memory>
#include <string>
#include <vector>

#include "common.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

using hqp_native::dot4;
using hqp_native::inf_norm;
using hqp_native::kInfBound;
using hqp_native::vmax;
using hqp_native::vmin;

constexpr int kSolved = 0, kMaxIter = 1, kPrimalInf = 2, kDualInf = 3, kNonFinite = 4;

struct Settings {
  int64_t iters, ruiz_iters, polish, polish_iters, polish_rounds;
  double rho, rho_eq_scale, rho_min, sigma, alpha, polish_rho, polish_delta;
  double eps_abs, eps_rel, eps_prim_inf, eps_dual_inf;
};

template <typename T>
T clip_scale(T s) {  // OSQP: norms below 1e-4 mean an empty row / column
  return s < T(1e-4) ? T(1) : std::min(s, T(1e4));
}

// In-place lower Cholesky of the (k, k) row-major matrix K; a non-positive pivot poisons the
// factor with NaN (as LAPACK's potrf does in jax.scipy), which the callers' finiteness tests see.
// With invd, also the reciprocal pivots 1 / L[j, j] (cho_solve multiplies by them: a division
// in each step of its dependent chains cost ~2 µs of a polished 15 x 30 solve).
template <typename T>
void cholesky(T* K, int k, T* invd = nullptr) {
  for (int j = 0; j < k; ++j) {
    T d = K[j * k + j] - dot4(&K[j * k], &K[j * k], j);
    if (!(d > 0)) {
      std::fill(K, K + k * k, std::numeric_limits<T>::quiet_NaN());
      if (invd) std::fill(invd, invd + k, std::numeric_limits<T>::quiet_NaN());
      return;
    }
    d = std::sqrt(d);
    K[j * k + j] = d;
    const T inv = T(1) / d;
    if (invd) invd[j] = inv;
    for (int i = j + 1; i < k; ++i) {
      K[i * k + j] = (K[i * k + j] - dot4(&K[i * k], &K[j * k], j)) * inv;
    }
  }
}

// Solve (L L') v = b in place (L, invd from cholesky()): forward substitution by rows of L
// (dot products), back substitution with L' by rows of L too (axpy updates), both contiguous.
template <typename T>
void cho_solve(const T* L, const T* invd, T* v, int k) {
  for (int i = 0; i < k; ++i) v[i] = (v[i] - dot4(L + i * k, v, i)) * invd[i];
  for (int i = k - 1; i >= 0; --i) {
    const T xi = v[i] * invd[i];
    v[i] = xi;
    const T* r = L + i * k;
#pragma omp simd
    for (int p = 0; p < i; ++p) v[p] -= r[p] * xi;
  }
}

// X = (L L')^-1 for the factor L of cholesky(): L Y = I, then L' X = Y, both by whole-row
// updates of length k (vectorized) rather than k column solves.
template <typename T>
void cho_inverse(const T* L, T* X, int k) {
  std::fill(X, X + k * k, T(0));
  for (int i = 0; i < k; ++i) {
    T* xi = X + i * k;
    xi[i] = 1;
    for (int p = 0; p < i; ++p) {
      const T lp = L[i * k + p];
      const T* xp = X + p * k;
#pragma omp simd
      for (int j = 0; j < k; ++j) xi[j] -= lp * xp[j];
    }
    const T inv = T(1) / L[i * k + i];
#pragma omp simd
    for (int j = 0; j < k; ++j) xi[j] *= inv;
  }
  for (int i = k - 1; i >= 0; --i) {
    T* xi = X + i * k;
    for (int p = i + 1; p < k; ++p) {
      const T lp = L[p * k + i];
      const T* xp = X + p * k;
#pragma omp simd
      for (int j = 0; j < k; ++j) xi[j] -= lp * xp[j];
    }
    const T inv = T(1) / L[i * k + i];
#pragma omp simd
    for (int j = 0; j < k; ++j) xi[j] *= inv;
  }
}

// out[0:4B] = sum_j v[j] Mt[j, 0:4B] (j < k) for the (k, stride) row-major Mt whose rows are
// zero-padded to stride = 4B: the product M v of M = Mt' as a sum of its columns, the 4B outputs
// held in B vector registers (no horizontal sums). With B <= 4 the even and odd j go to two
// accumulator sets (twice the independent chains), added at the end: one fixed order.
template <typename T, int B>
void colsum_b(const T* __restrict Mt, int stride, const T* __restrict v, int k,
              T* __restrict out) {
  using L = hqp_native::Lanes<T>;
  typedef typename L::V V;
  constexpr int S = B <= 4 ? 2 : 1;
  V acc[S][B] = {};
  int j = 0;
  for (; j + S <= k; j += S)
    for (int s = 0; s < S; ++s) {
      const T c = v[j + s];
      const T* r = Mt + (j + s) * stride;
      for (int b = 0; b < B; ++b) acc[s][b] += L::load(r + 4 * b) * c;
    }
  for (; j < k; ++j) {
    const T c = v[j];
    const T* r = Mt + j * stride;
    for (int b = 0; b < B; ++b) acc[0][b] += L::load(r + 4 * b) * c;
  }
  for (int b = 0; b < B; ++b) {
    V t = acc[0][b];
    if (S == 2) t += acc[S - 1][b];
    L::store(out + 4 * b, t);
  }
}

// colsum_b for any stride (a multiple of 4): register-held outputs up to 64, else in memory.
template <typename T>
void colsum(const T* __restrict Mt, int stride, const T* __restrict v, int k,
            T* __restrict out) {
  switch (stride / 4) {
#define HQP_COLSUM(B) \
  case B:             \
    return colsum_b<T, B>(Mt, stride, v, k, out);
    HQP_COLSUM(1) HQP_COLSUM(2) HQP_COLSUM(3) HQP_COLSUM(4) HQP_COLSUM(5) HQP_COLSUM(6)
    HQP_COLSUM(7) HQP_COLSUM(8) HQP_COLSUM(9) HQP_COLSUM(10) HQP_COLSUM(11) HQP_COLSUM(12)
    HQP_COLSUM(13) HQP_COLSUM(14) HQP_COLSUM(15) HQP_COLSUM(16)
#undef HQP_COLSUM
    default:
      break;
  }
  std::fill(out, out + stride, T(0));
  for (int j = 0; j < k; ++j) {
    const T c = v[j];
    const T* r = Mt + j * stride;
#pragma omp simd
    for (int i = 0; i < stride; ++i) out[i] += r[i] * c;
  }
}

// (rows, stride) row-major copy of the (rows, cols) row-major M, each row zero-padded.
template <typename T>
void pad_rows(const T* M, int rows, int cols, int stride, T* out) {
  for (int i = 0; i < rows; ++i) {
    std::copy(M + i * cols, M + (i + 1) * cols, out + i * stride);
    std::fill(out + i * stride + cols, out + (i + 1) * stride, T(0));
  }
}

// (cols, stride) row-major M' of the (rows, cols) row-major M, each row zero-padded: the
// colsum operand of the product M v.
template <typename T>
void transpose_padded(const T* M, int rows, int cols, int stride, T* out) {
  std::fill(out, out + size_t(cols) * stride, T(0));
  for (int i = 0; i < rows; ++i)
    for (int j = 0; j < cols; ++j) out[j * stride + i] = M[i * cols + j];
}

// out[j] = max_i |M[i, j]| of the (rows, cols) row-major M (0 when rows = 0).
template <typename T>
void colmax(const T* __restrict M, int rows, int cols, T* __restrict out) {
  std::fill(out, out + cols, T(0));
  for (int i = 0; i < rows; ++i) {
    const T* r = M + i * cols;
#pragma omp simd
    for (int j = 0; j < cols; ++j) out[j] = vmax(out[j], std::abs(r[j]));
  }
}

// K += A' diag(w) A on the lower triangle (j <= i: all that cholesky() reads) for the (m, n)
// row-major A (rank-one updates over contiguous rows); rows with w = 0 are skipped.
template <typename T>
void add_gram(const T* A, const T* w, T* K, int m, int n) {
  for (int r = 0; r < m; ++r) {
    if (w[r] == T(0)) continue;
    const T* a = A + r * n;
    for (int i = 0; i < n; ++i) {
      const T wi = w[r] * a[i];
      T* k = K + i * n;
#pragma omp simd
      for (int j = 0; j <= i; ++j) k[j] += wi * a[j];
    }
  }
}

// One Ruiz row: r[j] *= c * d[j] for j < n; returns max_j |r[j]| and, with col, updates
// col[j] = max(col[j], |r[j]|): one pass over the row, whole vectors then the remainder.
template <typename T>
T scale_row(T* __restrict r, T c, const T* __restrict d, int n, T* __restrict col) {
  using L = hqp_native::Lanes<T>;
  typename L::V mx = {};
  int j = 0;
  for (; j + 4 <= n; j += 4) {
    typename L::V v = L::load(r + j) * (c * L::load(d + j));
    L::store(r + j, v);
    v = v < 0 ? -v : v;
    mx = mx < v ? v : mx;
    if (col) {
      const typename L::V cv = L::load(col + j);
      L::store(col + j, cv < v ? v : cv);
    }
  }
  T out = L::max(mx);
  for (; j < n; ++j) {
    r[j] *= c * d[j];
    const T a = std::abs(r[j]);
    out = vmax(out, a);
    if (col) col[j] = vmax(col[j], a);
  }
  return out;
}

template <typename T>
T clip(T v, T lo, T hi) {
  return vmin(vmax(v, lo), hi);
}

template <typename T>
struct Residuals {
  T prim, dual, ptol, dtol;
};

// OSQP's unscaled residuals at (x, z, y) of the problem (P, q, A), given as colsum operands:
// Pp = P (n, n4) and Ap = A (m, n4), Atp = A' (n, m4), rows zero-padded to n4 / m4; scratch
// Ax (m4), Px, Aty (n4).
template <typename T>
Residuals<T> residuals(const T* Pp, const T* q, const T* Ap, const T* Atp, const T* x,
                       const T* z, const T* y, int n, int m, T* Ax, T* Px, T* Aty) {
  const int n4 = (n + 3) & ~3, m4 = (m + 3) & ~3;
  colsum(Atp, m4, x, n, Ax);
  colsum(Pp, n4, x, n, Px);  // P symmetric (sanitized)
  colsum(Ap, n4, y, m, Aty);
  Residuals<T> r{0, 0, 0, 0};
  for (int i = 0; i < m; ++i) {
    r.prim = std::max(r.prim, std::abs(Ax[i] - z[i]));
    r.ptol = std::max(r.ptol, std::max(std::abs(Ax[i]), std::abs(z[i])));
  }
  for (int j = 0; j < n; ++j) {
    r.dual = std::max(r.dual, std::abs(Px[j] + q[j] + Aty[j]));
    r.dtol = std::max(r.dtol, std::max(std::abs(Px[j]), std::max(std::abs(Aty[j]),
                                                                  std::abs(q[j]))));
  }
  return r;
}

template <typename T>
class Solver {
 public:
  Solver(int n, int m, const Settings& s) : n_(n), m_(m), s_(s) {
    const size_t nn = size_t(n) * n, mn = size_t(m) * n;
    P_.resize(nn), q_.resize(n), A_.resize(mn), l_.resize(m), u_.resize(m);
    Ps_.resize(nn), qs_.resize(n), As_.resize(mn), ls_.resize(m), us_.resize(m);
    D_.resize(n), E_.resize(m), rho_.resize(m), eq_.resize(m), K_.resize(nn);
    x_.resize(n), z_.resize(m), y_.resize(m), xp_.resize(n), yp_.resize(m);
    const int n4 = (n + 3) & ~3, m4 = (m + 3) & ~3;  // colsum writes whole rows of 4
    v_.resize(std::max(n4, m4)), w_.resize(std::max(n, m));
    ax_.resize(m4), px_.resize(n4), aty_.resize(n4);
    bx_.resize(n), bz_.resize(m), by_.resize(m);
    lower_.resize(m), upper_.resize(m), act_.resize(m), b_.resize(m), rhs0_.resize(n4);
    sx_.resize(n), sy_.resize(m), sz_.resize(m4), ox_.resize(n), oz_.resize(m4),
        oy_.resize(m);
  }

  bool matches(int n, int m, const Settings& s) const {
    return n == n_ && m == m_ && std::memcmp(&s, &s_, sizeof(Settings)) == 0;
  }

  void solve(const T* P, const T* q, const T* A, const T* l, const T* u, const T* x0,
             const T* z0, const T* y0, T* x, T* z, T* y, T* prim, T* dual, int32_t* status,
             int32_t* polished) {
    const int n = n_, m = m_;
    const T inf = std::numeric_limits<T>::infinity();
    // _cast + _sanitize
    bool ok = true;
    for (int i = 0; i < n * n; ++i) ok &= std::isfinite(P[i]);
    for (int i = 0; i < n; ++i) ok &= std::isfinite(q[i]);
    for (int i = 0; i < m * n; ++i) ok &= std::isfinite(A[i]);
    // NaN, or an infinity on the wrong side (l = +inf, u = -inf): non-finite (qp._sanitize).
    for (int i = 0; i < m; ++i) ok &= l[i] < inf && u[i] > -inf;
    bool cross = false;  // some l_i > u_i: PRIMAL_INFEASIBLE (qp.crossed)
    for (int i = 0; i < m; ++i) cross |= ok && l[i] > u[i];
    for (int i = 0; i < n; ++i)
      for (int j = 0; j < n; ++j)
        P_[i * n + j] = ok ? T(0.5) * (P[i * n + j] + P[j * n + i]) : T(i == j);
    for (int i = 0; i < n; ++i) q_[i] = ok ? q[i] : T(0);
    for (int i = 0; i < m * n; ++i) A_[i] = ok ? A[i] : T(0);
    pad_rows(P_.data(), n, n, n4_, PP_.data());
    pad_rows(A_.data(), m, n, n4_, AP_.data());
    transpose_padded(A_.data(), m, n, m4_, AtP_.data());
    for (int i = 0; i < m; ++i) {
      l_[i] = ok ? l[i] : -inf;
      u_[i] = ok ? u[i] : inf;
    }
    auto fin = [](T v) { return std::isfinite(v) ? v : T(0); };
    for (int i = 0; i < n; ++i) x_[i] = fin(x0[i]);
    for (int i = 0; i < m; ++i) z_[i] = fin(z0[i]), y_[i] = fin(y0[i]);
    if (!ok) {
      std::copy(x_.begin(), x_.end(), x);
      std::copy(z_.begin(), z_.end(), z);
      std::copy(y_.begin(), y_.end(), y);
      *prim = 0, *dual = 0, *status = kNonFinite, *polished = 0;
      return;
    }
    setup();
    // to scaled: x / D, E z, c y / E
    for (int j = 0; j < n; ++j) x_[j] /= D_[j];
    for (int i = 0; i < m; ++i) z_[i] *= E_[i], y_[i] = c_ * y_[i] / E_[i];
    for (int64_t k = 0; k + 1 < s_.iters; ++k) step();
    std::copy(x_.begin(), x_.end(), xp_.begin());
    std::copy(y_.begin(), y_.end(), yp_.begin());
    step();
    // from scaled
    for (int j = 0; j < n; ++j) bx_[j] = D_[j] * x_[j];
    for (int i = 0; i < m; ++i) bz_[i] = z_[i] / E_[i], by_[i] = E_[i] * y_[i] / c_;
    Residuals<T> r = res(bx_.data(), bz_.data(), by_.data());
    bool pol = false;
    if (s_.polish) {
      std::copy(x_.begin(), x_.end(), sx_.begin());
      std::copy(z_.begin(), z_.end(), sz_.begin());
      std::copy(y_.begin(), y_.end(), sy_.begin());
      kp_valid_ = false;
      bool acc = false;  // the last round's point was accepted
      for (int64_t round = 0; round < s_.polish_rounds; ++round) {
        // sx_, sz_, sy_ (scaled candidate) -> ox_, oz_, oy_ (scaled), masks. A round whose
        // active set is the accepted last round's, whose refinement converged, would only
        // repeat that fixed point (round-off): the rounds stop there.
        if (!polish_round(acc)) break;
        // the polished point, unscaled
        for (int j = 0; j < n; ++j) cx_[j] = D_[j] * ox_[j];
        for (int i = 0; i < m; ++i) cz_[i] = oz_[i] / E_[i], cy_[i] = E_[i] * oy_[i] / c_;
        Residuals<T> rp = res(cx_.data(), cz_.data(), cy_.data());
        const T tol_p = T(s_.eps_abs) + T(s_.eps_rel) * rp.ptol;
        const T tol_d = T(s_.eps_abs) + T(s_.eps_rel) * rp.dtol;
        bool sign_ok = true, finite = true;
        for (int i = 0; i < m; ++i) {
          if (lower_[i] && !eq_[i]) sign_ok &= cy_[i] <= tol_d;
          if (upper_[i] && !eq_[i]) sign_ok &= cy_[i] >= -tol_d;
          finite &= std::isfinite(cy_[i]);
        }
        for (int j = 0; j < n; ++j) finite &= std::isfinite(cx_[j]);
        acc = finite && sign_ok && rp.prim <= std::max(r.prim, tol_p) &&
              rp.dual <= std::max(r.dual, tol_d);
        if (acc) {
          std::copy(cx_.begin(), cx_.end(), bx_.begin());
          std::copy(cz_.begin(), cz_.end(), bz_.begin());
          std::copy(cy_.begin(), cy_.end(), by_.begin());
          r = rp;
        }
        pol |= acc;
        for (int j = 0; j < n; ++j) sx_[j] = fin(ox_[j]);
        colsum(AstP_.data(), m4_, sx_.data(), n, sz_.data());
        for (int i = 0; i < m; ++i) sy_[i] = fin(oy_[i]);
      }
    }
    const bool solved = r.prim <= T(s_.eps_abs) + T(s_.eps_rel) * r.ptol &&
                        r.dual <= T(s_.eps_abs) + T(s_.eps_rel) * r.dtol;
    int st = kMaxIter;
    if (cross) {
      st = kPrimalInf;
    } else if (solved) {
      st = kSolved;
    } else {
      bool pinf, dinf;
      certificates(&pinf, &dinf);
      st = pinf ? kPrimalInf : (dinf ? kDualInf : kMaxIter);
    }
    std::copy(bx_.begin(), bx_.end(), x);
    std::copy(bz_.begin(), bz_.end(), z);
    std::copy(by_.begin(), by_.end(), y);
    *prim = r.prim, *dual = r.dual, *status = st, *polished = pol;
  }

 private:
  Residuals<T> res(const T* x, const T* z, const T* y) {
    return residuals(PP_.data(), q_.data(), AP_.data(), AtP_.data(), x, z, y, n_, m_,
                     ax_.data(), px_.data(), aty_.data());
  }

  void ruiz() {  // D_, E_, c_ (qp._ruiz)
    const int n = n_, m = m_;
    std::fill(D_.begin(), D_.end(), T(1));
    std::fill(E_.begin(), E_.end(), T(1));
    c_ = 1;
    if (s_.ruiz_iters <= 0) return;
    // Scratch copies with rows zero-padded to n4 (whole vectors, no scalar remainders; the
    // zeros change no maximum and stay zero); setup() scales P and A again from D, E, c.
    const int n4 = n4_;
    std::copy(PP_.begin(), PP_.end(), RP_.begin());
    std::copy(q_.begin(), q_.end(), qs_.begin());
    std::copy(AP_.begin(), AP_.end(), RA_.begin());
    T* dD = v_.data();  // (n4), the padding 1
    std::fill(dD + n, dD + n4, T(1));
    T* dE = w_.data();
    T* pmax = cx_.data();  // (n) row (= column: P~ stays exactly symmetric) maxima of |P~|
    T* acol = aty_.data();  // (n4) column maxima of |A~| (0 on the padding)
    T* arow = cz_.data();  // (m) row maxima of |A~|
    for (int j = 0; j < n; ++j) pmax[j] = inf_norm(&RP_[j * n4], n4);
    colmax(RA_.data(), m, n4, acol);
    for (int i = 0; i < m; ++i) arow[i] = inf_norm(&RA_[i * n4], n4);
    // Each pass sweeps P~ and A~ once: scaling them and taking the maxima the next pass needs
    // in the same loop (max |fl(g a)| = fl(g max |a|) for g > 0: the cost scaling carries over
    // to the maxima exactly).
    for (int64_t it = 0; it < s_.ruiz_iters; ++it) {
#pragma omp simd
      for (int j = 0; j < n; ++j) dD[j] = T(1) / std::sqrt(clip_scale(std::max(pmax[j], acol[j])));
#pragma omp simd
      for (int i = 0; i < m; ++i) dE[i] = T(1) / std::sqrt(clip_scale(arow[i]));
      T mean = 0;
      for (int i = 0; i < n; ++i) {
        const T mx = scale_row(&RP_[i * n4], dD[i], dD, n4, static_cast<T*>(nullptr));
        pmax[i] = mx;
        mean += mx;
      }
      std::fill(acol, acol + n4, T(0));
      for (int i = 0; i < m; ++i) {
        arow[i] = scale_row(&RA_[i * n4], dE[i], dD, n4, acol);
      }
      for (int j = 0; j < n; ++j) qs_[j] *= dD[j], D_[j] *= dD[j];
      for (int i = 0; i < m; ++i) E_[i] *= dE[i];
      mean /= T(n);
      const T gamma = T(1) / clip_scale(std::max(mean, inf_norm(qs_.data(), n)));
      for (auto& v : RP_) v *= gamma;
      for (int j = 0; j < n; ++j) qs_[j] *= gamma, pmax[j] *= gamma;
      c_ *= gamma;
    }
  }

  void setup() {  // qp.setup (without the folded iteration matrix: Cholesky solves instead)
    const int n = n_, m = m_;
    ruiz();
    for (int i = 0; i < n; ++i)
      for (int j = 0; j < n; ++j) Ps_[i * n + j] = c_ * (D_[i] * P_[i * n + j] * D_[j]);
    for (int j = 0; j < n; ++j) qs_[j] = c_ * D_[j] * q_[j];
    qs_max_ = inf_norm(qs_.data(), n);  // the polish refinement's scale of |q~|
    for (int i = 0; i < m; ++i)
      for (int j = 0; j < n; ++j) As_[i * n + j] = E_[i] * A_[i * n + j] * D_[j];
    const T inf = std::numeric_limits<T>::infinity();
    for (int i = 0; i < m; ++i) {
      const bool li = l_[i] <= T(-kInfBound), ui = u_[i] >= T(kInfBound);
      ls_[i] = li ? -inf : E_[i] * l_[i];
      us_[i] = ui ? inf : E_[i] * u_[i];
      eq_[i] = (l_[i] == u_[i]) && !li && !ui;
      rho_[i] = (li && ui) ? T(s_.rho_min) : (eq_[i] ? T(s_.rho * s_.rho_eq_scale) : T(s_.rho));
      rinv_[i] = T(1) / rho_[i];
    }
    std::copy(Ps_.begin(), Ps_.end(), K_.begin());
    for (int i = 0; i < n; ++i) K_[i * n + i] += T(s_.sigma);
    add_gram(As_.data(), rho_.data(), K_.data(), m, n);
    cholesky(K_.data(), n);
    // Explicit K^-1, as qp.setup: one mat-vec per iteration instead of two triangular solves.
    cho_inverse(K_.data(), Kinv_.data(), n);
    // The iteration's three products as column sums (colsum): rows padded to n4 / m4. A~' v
    // sums the rows of A~, K^-1 r those of K^-1 (symmetric), A~ x^ those of A~'.
    pad_rows(As_.data(), m, n, n4_, AsP_.data());
    pad_rows(Ps_.data(), n, n, n4_, PsP_.data());  // P~ (symmetric) as a colsum operand
    pad_rows(Kinv_.data(), n, n, n4_, KinvP_.data());
    transpose_padded(As_.data(), m, n, m4_, AstP_.data());
  }

  void step() {  // one over-relaxed ADMM iteration on the scaled state (qp._step)
    const int n = n_, m = m_;
    const T a = T(s_.alpha), b = T(1) - a, sigma = T(s_.sigma);
    T* v = w_.data();    // (m) rho z - y
    T* t = t4_.data();   // (n4) A~' v, then x^
    T* rhs = r4_.data();  // (n4)
    T* zt = z4_.data();   // (m4) z^ = A~ x^
#pragma omp simd
    for (int i = 0; i < m; ++i) v[i] = rho_[i] * z_[i] - y_[i];
    colsum(AsP_.data(), n4_, v, m, t);
#pragma omp simd
    for (int j = 0; j < n; ++j) rhs[j] = t[j] + sigma * x_[j] - qs_[j];
    colsum(KinvP_.data(), n4_, rhs, n, t);
    colsum(AstP_.data(), m4_, t, n, zt);
#pragma omp simd
    for (int i = 0; i < m; ++i) {
      const T zr = a * zt[i] + b * z_[i];
      const T zn = clip(zr + y_[i] * rinv_[i], ls_[i], us_[i]);
      y_[i] += rho_[i] * (zr - zn);
      z_[i] = zn;
    }
#pragma omp simd
    for (int j = 0; j < n; ++j) x_[j] = a * t[j] + b * x_[j];
  }

  // qp._polish on the scaled candidate (sx_, sz_, sy_); false (nothing done) when the active
  // set is the last round's, whose point was accepted (last_accepted) and whose refinement
  // converged.
  bool polish_round(bool last_accepted) {
    const int n = n_, m = m_;
    const bool f64 = sizeof(T) >= 8;
    const T prho = T(s_.polish_rho > 0 ? s_.polish_rho : (f64 ? 1e6 : 1e3));
    const T delta = T(s_.polish_delta > 0 ? s_.polish_delta : (f64 ? 1e-9 : 1e-5));
    bool same = kp_valid_;
    for (int i = 0; i < m; ++i) {
      bool lo = (sz_[i] - ls_[i] < -sy_[i]) && !eq_[i];
      bool up = (us_[i] - sz_[i] < sy_[i]) && !eq_[i] && !lo;
      lo = lo || (eq_[i] && sy_[i] < 0);
      up = up || (eq_[i] && sy_[i] >= 0);
      same &= (lower_[i] != 0) == lo && (upper_[i] != 0) == up;
      lower_[i] = lo, upper_[i] = up;
    }
    if (same && last_accepted && ref_converged_) return false;
    // The same active set as the previous round: the same matrix, factor and right-hand side
    // (bit for bit), so they are reused and only the refinement below runs again.
    if (!same) {
      for (int i = 0; i < m; ++i) {
        const bool lo = lower_[i], up = upper_[i];
        act_[i] = (lo || up) ? T(1) : T(0);
        b_[i] = (lo && std::isfinite(ls_[i]) ? ls_[i] : T(0)) +
                (up && std::isfinite(us_[i]) ? us_[i] : T(0));
        wt_[i] = prho * act_[i];
      }
      b_max_ = inf_norm(b_.data(), m);
      std::copy(Ps_.begin(), Ps_.end(), Kp_.begin());
      for (int i = 0; i < n; ++i) Kp_[i * n + i] += delta;
      add_gram(As_.data(), wt_.data(), Kp_.data(), m, n);  // P~ + delta I + prho Aw' Aw
      cholesky(Kp_.data(), n, kpinvd_.data());
      colsum(AsP_.data(), n4_, b_.data(), m, rhs0_.data());  // Aw' b (b = 0 off the active set)
      for (int j = 0; j < n; ++j) rhs0_[j] = prho * rhs0_[j] - qs_[j];
      kp_valid_ = true;
    }
    for (int j = 0; j < n; ++j) ox_[j] = sx_[j];
    for (int i = 0; i < m; ++i) oy_[i] = act_[i] * sy_[i];
    T* t = v_.data();
    // The refinement stops at its fixed point. A step k -> k+1 satisfies
    //   P~ x_k+1 + q~ + Aw' y_k = -delta (x_k+1 - x_k),   y_k+1 - y_k = prho Aw (x_k+1) - prho b,
    // so it stops once a step left the stationarity residual delta |dx|, the active rows'
    // A~ dx, dy and P~ dx at round-off (16 eps relative to |q~|, |P~ x|, |Aw' y|; |A~ x| on the
    // active rows and |b|; |y| or prho times that): the step is then the KKT point of the
    // active set to round-off, and the steps left would move x by about round-off / delta
    // (along directions that neither P~ nor an active row sees). The P~ products run only once
    // the cheaper tests pass.
    const T tol = T(16) * std::numeric_limits<T>::epsilon();
    T* xo = rx_.data();   // (n) the last iterate, then the step
    T* pd = rp_.data();   // (n4) P~ times the step
    T* pn = rpn_.data();  // (n4) P~ x
    T* zo = w_.data();    // (m) the last iterate's A~ x
    ref_converged_ = false;
    for (int64_t k = 0; k < s_.polish_iters && !ref_converged_; ++k) {
      colsum(AsP_.data(), n4_, oy_.data(), m, t);  // Aw' y (y = 0 off the active set)
      const T awy = inf_norm(t, n);
      for (int j = 0; j < n; ++j) t[j] = delta * ox_[j] + rhs0_[j] - t[j];
      cho_solve(Kp_.data(), kpinvd_.data(), t, n);
      std::copy(ox_.begin(), ox_.end(), xo);
      std::copy(t, t + n, ox_.begin());
      colsum(AstP_.data(), m4_, ox_.data(), n, oz_.data());
      T dz = 0, zm = b_max_, dy = 0, ym = 0;
      for (int i = 0; i < m; ++i) {
        const T yn = act_[i] * (oy_[i] + prho * (oz_[i] - b_[i]));
        dy = vmax(dy, std::abs(yn - oy_[i])), ym = vmax(ym, std::abs(yn));
        dz = vmax(dz, act_[i] * std::abs(oz_[i] - zo[i]));
        zm = vmax(zm, act_[i] * std::abs(oz_[i]));
        oy_[i] = yn, zo[i] = oz_[i];
      }
      if (k == 0 || !(dz <= tol * zm && dy <= tol * vmax(ym, prho * zm))) continue;
      for (int j = 0; j < n; ++j) xo[j] = ox_[j] - xo[j];
      colsum(PsP_.data(), n4_, xo, n, pd);
      colsum(PsP_.data(), n4_, ox_.data(), n, pn);
      const T scale = tol * vmax(vmax(qs_max_, awy), inf_norm(pn, n));
      // (vmax drops NaN: a NaN step may stop here; its point fails the caller's acceptance
      // test, so no round stops on it.)
      ref_converged_ = inf_norm(pd, n) <= scale && delta * inf_norm(xo, n) <= scale;
    }
    // A~ x of the refined x: each step above ends with it (bit for bit the same product).
    if (s_.polish_iters < 1) colsum(AstP_.data(), m4_, ox_.data(), n, oz_.data());
    for (int i = 0; i < m; ++i) oz_[i] = clip(oz_[i], ls_[i], us_[i]);
    return true;
  }

  void certificates(bool* pinf, bool* dinf) {  // qp._certificates on the last ADMM difference
    const int n = n_, m = m_;
    const T tiny = std::sqrt(std::numeric_limits<T>::min());
    T* dx = cx_.data();
    T* dy = cy_.data();
    for (int j = 0; j < n; ++j) dx[j] = D_[j] * (x_[j] - xp_[j]);
    T ny = 0, support = 0;
    for (int i = 0; i < m; ++i) {
      const bool li = l_[i] <= T(-kInfBound), ui = u_[i] >= T(kInfBound);
      T d = E_[i] * (y_[i] - yp_[i]) / c_;
      if (ui) d = li ? T(0) : std::min(d, T(0));
      if (li && !ui) d = std::max(d, T(0));
      dy[i] = d;
      ny = std::max(ny, std::abs(d));
      support += (ui ? T(0) : u_[i]) * std::max(d, T(0)) + (li ? T(0) : l_[i]) * std::min(d, T(0));
    }
    colsum(AP_.data(), n4_, dy, m, aty_.data());  // A' dy
    const T eps_p = T(s_.eps_prim_inf) * ny;
    *pinf = ny > tiny && inf_norm(aty_.data(), n) <= eps_p && support <= -eps_p;
    const T nx = inf_norm(dx, n);
    const T eps_d = T(s_.eps_dual_inf) * nx;
    colsum(AtP_.data(), m4_, dx, n, ax_.data());  // A dx
    bool rows_ok = true;
    for (int i = 0; i < m; ++i) {
      const bool li = l_[i] <= T(-kInfBound), ui = u_[i] >= T(kInfBound);
      const T a = ax_[i];
      if (li && ui) continue;
      rows_ok &= ui ? a >= -eps_d : (li ? a <= eps_d : std::abs(a) <= eps_d);
    }
    colsum(PP_.data(), n4_, dx, n, px_.data());  // P dx
    T qdx = 0;
    for (int j = 0; j < n; ++j) qdx += q_[j] * dx[j];
    *dinf = nx > tiny && inf_norm(px_.data(), n) <= eps_d && qdx <= -eps_d && rows_ok;
  }

  int n_, m_;
  Settings s_;
  T c_ = 1;
  bool kp_valid_ = false;  // Kp_ / rhs0_ hold the factor of the last polish round's active set
  bool ref_converged_ = false;  // the last polish round's refinement reached its fixed point
  T qs_max_ = 0, b_max_ = 0;  // |q~| (setup) and |b| of the polish's active set
  std::vector<T> P_, q_, A_, l_, u_, Ps_, qs_, As_, ls_, us_, D_, E_, rho_, K_;
  std::vector<char> eq_, lower_, upper_;  // not vector<bool>: bit access is slow
  std::vector<T> x_, z_, y_, xp_, yp_, v_, w_, ax_, px_, aty_, bx_, bz_, by_;
  std::vector<T> act_, b_, rhs0_, sx_, sy_, sz_, ox_, oz_, oy_;
  std::vector<T> Kp_ = std::vector<T>(size_t(n_) * n_), Kinv_ = std::vector<T>(size_t(n_) * n_);
  std::vector<T> wt_ = std::vector<T>(m_), rinv_ = std::vector<T>(m_);
  std::vector<T> kpinvd_ = std::vector<T>(n_);  // 1 / diag of the polish factor
  std::vector<T> cx_ = std::vector<T>(n_), cz_ = std::vector<T>(m_), cy_ = std::vector<T>(m_);
  // The iteration's padded operands (setup) and work vectors (step): rows of n4_ / m4_.
  int n4_ = (n_ + 3) & ~3, m4_ = (m_ + 3) & ~3;
  std::vector<T> AsP_ = std::vector<T>(size_t(m_) * n4_), KinvP_ = std::vector<T>(size_t(n_) * n4_);
  std::vector<T> AstP_ = std::vector<T>(size_t(n_) * m4_);
  std::vector<T> t4_ = std::vector<T>(n4_), r4_ = std::vector<T>(n4_), z4_ = std::vector<T>(m4_);
  // The polish refinement's P~ (padded, setup), last iterate (then step), P~ step and P~ x.
  std::vector<T> PsP_ = std::vector<T>(size_t(n_) * n4_);
  std::vector<T> rx_ = std::vector<T>(n_), rp_ = std::vector<T>(n4_), rpn_ = std::vector<T>(n4_);
  // The unscaled problem as colsum operands (the residuals).
  std::vector<T> PP_ = std::vector<T>(size_t(n_) * n4_), AP_ = std::vector<T>(size_t(m_) * n4_);
  std::vector<T> AtP_ = std::vector<T>(size_t(n_) * m4_);
  std::vector<T> RP_ = std::vector<T>(size_t(n_) * n4_), RA_ = std::vector<T>(size_t(m_) * n4_);
};

// The calling thread's workspace for (n, m, settings), shared by every entry below: kept for
// the last 8 such keys, so that the steady state of a real-time loop allocates nothing.
template <typename T>
Solver<T>& workspace(int n, int m, const Settings& s) {
  thread_local hqp_native::WorkspaceCache<Solver<T>> cache;
  return cache.get([&](const Solver<T>& w) { return w.matches(n, m, s); },
                   [&] { return std::make_unique<Solver<T>>(n, m, s); });
}

template <ffi::DataType DT>
ffi::Error AdmmImpl(ffi::Buffer<DT> P, ffi::Buffer<DT> q, ffi::Buffer<DT> A, ffi::Buffer<DT> l,
                    ffi::Buffer<DT> u, ffi::Buffer<DT> x0, ffi::Buffer<DT> z0,
                    ffi::Buffer<DT> y0, ffi::ResultBuffer<DT> x, ffi::ResultBuffer<DT> z,
                    ffi::ResultBuffer<DT> y, ffi::ResultBuffer<DT> prim,
                    ffi::ResultBuffer<DT> dual, ffi::ResultBuffer<ffi::S32> status,
                    ffi::ResultBuffer<ffi::S32> polished, int64_t iters, int64_t ruiz_iters,
                    int64_t polish, int64_t polish_iters, int64_t polish_rounds, double rho,
                    double rho_eq_scale, double rho_min, double sigma, double alpha,
                    double polish_rho, double polish_delta, double eps_abs, double eps_rel,
                    double eps_prim_inf, double eps_dual_inf) {
  using T = ffi::NativeType<DT>;
  hqp_native::Sizes sz;
  const char* err = nullptr;
  if (!hqp_native::batch_sizes(q.dimensions(), q.element_count(), l.dimensions(),
                               {{P.element_count(), 'P'}, {A.element_count(), 'A'},
                                {l.element_count(), 'm'}, {u.element_count(), 'm'},
                                {x0.element_count(), 'n'}, {z0.element_count(), 'm'},
                                {y0.element_count(), 'm'}},
                               &sz, &err))
    return ffi::Error::InvalidArgument(std::string("hqp_admm: ") + err);
  const int n = sz.n, m = sz.m;
  const int64_t batch = sz.batch;
  const Settings s{iters,  ruiz_iters,   polish,  polish_iters, polish_rounds, rho,
                   rho_eq_scale, rho_min, sigma, alpha,        polish_rho,    polish_delta,
                   eps_abs, eps_rel, eps_prim_inf, eps_dual_inf};
  Solver<T>& solver = workspace<T>(n, m, s);
  for (int64_t b = 0; b < batch; ++b) {
    solver.solve(P.typed_data() + b * n * n, q.typed_data() + b * n, A.typed_data() + b * m * n,
                 l.typed_data() + b * m, u.typed_data() + b * m, x0.typed_data() + b * n,
                 z0.typed_data() + b * m, y0.typed_data() + b * m, x->typed_data() + b * n,
                 z->typed_data() + b * m, y->typed_data() + b * m, prim->typed_data() + b,
                 dual->typed_data() + b, status->typed_data() + b, polished->typed_data() + b);
  }
  return ffi::Error::Success();
}

// RealtimeQP's entries: one packed problem buf = [P (n n), q (n), A (m n), l (m), u (m)] and
// one packed warm start / answer [x (n), z (m), y (m), prim, dual, status, polished] (the
// status and the polished flag as values of T). One problem per call (no batch dims).
template <typename T>
void solve_packed(const T* buf, const T* prev, T* out, int n, int m, const Settings& s) {
  Solver<T>& solver = workspace<T>(n, m, s);
  const T* q = buf + n * n;
  const T* A = q + n;
  const T* l = A + m * n;
  const T* u = l + m;
  const int k = n + 2 * m;
  int32_t status = 0, polished = 0;
  solver.solve(buf, q, A, l, u, prev, prev + n, prev + n + m, out, out + n, out + n + m,
               out + k, out + k + 1, &status, &polished);
  out[k + 2] = T(status);
  out[k + 3] = T(polished);
}

// The XLA FFI form (hqp_jax.native.solve_packed): the compiled call is this kernel alone,
// with no XLA slicing or concatenation around it.
template <ffi::DataType DT>
ffi::Error AdmmPackedImpl(ffi::Buffer<DT> buf, ffi::Buffer<DT> prev, ffi::ResultBuffer<DT> out,
                          int64_t n64, int64_t m64, int64_t iters, int64_t ruiz_iters,
                          int64_t polish, int64_t polish_iters, int64_t polish_rounds,
                          double rho, double rho_eq_scale, double rho_min, double sigma,
                          double alpha, double polish_rho, double polish_delta, double eps_abs,
                          double eps_rel, double eps_prim_inf, double eps_dual_inf) {
  const int n = int(n64), m = int(m64);
  const int64_t k = n + 2 * int64_t(m);
  if (n < 1 || m < 1 || buf.element_count() != int64_t(n) * n + n + int64_t(m) * n + 2 * m ||
      prev.element_count() != k + 4 || out->element_count() != k + 4)
    return ffi::Error::InvalidArgument("hqp_admm_packed: buffer sizes do not match (n, m)");
  const Settings s{iters,  ruiz_iters,   polish,  polish_iters, polish_rounds, rho,
                   rho_eq_scale, rho_min, sigma, alpha,        polish_rho,    polish_delta,
                   eps_abs, eps_rel, eps_prim_inf, eps_dual_inf};
  solve_packed(buf.typed_data(), prev.typed_data(), out->typed_data(), n, m, s);
  return ffi::Error::Success();
}

// The plain C form (hqp_jax.native.packed_c, through ctypes: no XLA dispatch). settings:
// the 16 numbers of Settings in its order, the five counts as doubles. Returns 0, or 1 for
// sizes below 1 (the caller owns the buffers' lengths).
template <typename T>
int solve_packed_c(const T* buf, const T* prev, T* out, int64_t n, int64_t m,
                   const double* st) {
  if (n < 1 || m < 1) return 1;
  const Settings s{int64_t(st[0]), int64_t(st[1]), int64_t(st[2]), int64_t(st[3]),
                   int64_t(st[4]), st[5],  st[6],  st[7],  st[8],  st[9],  st[10], st[11],
                   st[12], st[13], st[14], st[15]};
  solve_packed(buf, prev, out, int(n), int(m), s);
  return 0;
}

#define HQP_SETTINGS_ATTRS                                                                    \
      .Attr<int64_t>("iters")                                                                 \
      .Attr<int64_t>("ruiz_iters")                                                            \
      .Attr<int64_t>("polish")                                                                \
      .Attr<int64_t>("polish_iters")                                                          \
      .Attr<int64_t>("polish_rounds")                                                         \
      .Attr<double>("rho")                                                                    \
      .Attr<double>("rho_eq_scale")                                                           \
      .Attr<double>("rho_min")                                                                \
      .Attr<double>("sigma")                                                                  \
      .Attr<double>("alpha")                                                                  \
      .Attr<double>("polish_rho")                                                             \
      .Attr<double>("polish_delta")                                                           \
      .Attr<double>("eps_abs")                                                                \
      .Attr<double>("eps_rel")                                                                \
      .Attr<double>("eps_prim_inf")                                                           \
      .Attr<double>("eps_dual_inf")

#define HQP_PACKED_BIND(DT)                                                                   \
  ffi::Ffi::Bind()                                                                            \
      .Arg<ffi::Buffer<DT>>()                                                                 \
      .Arg<ffi::Buffer<DT>>()                                                                 \
      .Ret<ffi::Buffer<DT>>()                                                                 \
      .Attr<int64_t>("n")                                                                     \
      .Attr<int64_t>("m") HQP_SETTINGS_ATTRS

#define HQP_BIND(DT)                                                                          \
  ffi::Ffi::Bind()                                                                            \
      .Arg<ffi::Buffer<DT>>()                                                                 \
      .Arg<ffi::Buffer<DT>>()                                                                 \
      .Arg<ffi::Buffer<DT>>()                                                                 \
      .Arg<ffi::Buffer<DT>>()                                                                 \
      .Arg<ffi::Buffer<DT>>()                                                                 \
      .Arg<ffi::Buffer<DT>>()                                                                 \
      .Arg<ffi::Buffer<DT>>()                                                                 \
      .Arg<ffi::Buffer<DT>>()                                                                 \
      .Ret<ffi::Buffer<DT>>()                                                                 \
      .Ret<ffi::Buffer<DT>>()                                                                 \
      .Ret<ffi::Buffer<DT>>()                                                                 \
      .Ret<ffi::Buffer<DT>>()                                                                 \
      .Ret<ffi::Buffer<DT>>()                                                                 \
      .Ret<ffi::Buffer<ffi::S32>>()                                                           \
      .Ret<ffi::Buffer<ffi::S32>>() HQP_SETTINGS_ATTRS

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(HqpAdmmF64, AdmmImpl<ffi::F64>, HQP_BIND(ffi::F64));
XLA_FFI_DEFINE_HANDLER_SYMBOL(HqpAdmmF32, AdmmImpl<ffi::F32>, HQP_BIND(ffi::F32));
XLA_FFI_DEFINE_HANDLER_SYMBOL(HqpAdmmPackedF64, AdmmPackedImpl<ffi::F64>, HQP_PACKED_BIND(ffi::F64));
XLA_FFI_DEFINE_HANDLER_SYMBOL(HqpAdmmPackedF32, AdmmPackedImpl<ffi::F32>, HQP_PACKED_BIND(ffi::F32));

extern "C" {
__attribute__((visibility("default"))) int hqp_admm_packed_c_f64(const double* buf,
                                                                 const double* prev,
                                                                 double* out, int64_t n,
                                                                 int64_t m, const double* st) {
  return solve_packed_c(buf, prev, out, n, m, st);
}
__attribute__((visibility("default"))) int hqp_admm_packed_c_f32(const float* buf,
                                                                 const float* prev, float* out,
                                                                 int64_t n, int64_t m,
                                                                 const double* st) {
  return solve_packed_c(buf, prev, out, n, m, st);
}
}
