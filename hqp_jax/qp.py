r"""Fixed-iteration ADMM (OSQP) solver for small dense convex QPs, with active-set polishing.

Canonical form (all quantities dense, one QP per call; ``vmap`` for batches)::

    minimize    1/2 x' P x + q' x
    subject to  l <= A x <= u

with ``P`` (n, n) symmetric positive semidefinite, ``q`` (n,), ``A`` (m, n), ``l``, ``u`` (m,).
A row with ``l_i == u_i`` is an equality; ``l_i = -inf`` / ``u_i = +inf`` (or any magnitude
``>= 1e20``, OSQP's convention) is a missing bound. ``P`` is symmetrised internally
(``(P + P') / 2``), so derivatives with respect to ``P`` are symmetric.

Dual sign convention (OSQP's): with the splitting variable ``z = A x`` the Lagrangian is::

    L(x, z, y) = 1/2 x' P x + q' x + y' (A x - z)   with z in [l, u]

so the KKT conditions are ``P x + q + A' y = 0``, ``l <= z = A x <= u``, and
``y_i > 0`` only if row i is at its upper bound, ``y_i < 0`` only if it is at its lower bound.

Algorithm (Stellato et al., "OSQP", Math. Prog. Comp. 2020, Alg. 1), all in a Ruiz-equilibrated
copy of the problem:

* :func:`setup` (once per QP): Ruiz equilibration ``P~ = c D P D``, ``q~ = c D q``, ``A~ = E A D``;
  per-row step ``rho_i`` (``rho * rho_eq_scale`` on equality rows, ``rho_min`` on free rows);
  ONE Cholesky of ``K = P~ + sigma I + A~' R A~`` (n, n) and its explicit inverse, folded into a
  single (n + m, n + m) iteration matrix ``W`` so that each ADMM iteration is one mat-vec plus
  elementwise clips::

      [x^; z^] = W [x; R z - y] + w0    (x^ = K^-1 (sigma x - q + A' (R z - y)), z^ = A x^)
      x+ = alpha x^ + (1 - alpha) x
      zr = alpha z^ + (1 - alpha) z
      z+ = clip(zr + y / R, l, u)
      y+ = y + R (zr - z+)

* :func:`iterate`: a static number of those iterations (``lax.fori_loop``; no factorisation).
* polish (OSQP section 4.2): the active set is read off the last iterate (row i lower-active if
  ``z_i - l_i < -y_i``, upper-active if ``u_i - z_i < y_i``, equalities always), and the
  equality-constrained QP on that set is solved by a proximal method of multipliers with a large
  penalty ``polish_rho`` on the active rows, i.e. ``polish_iters`` solves with one (n, n) Cholesky
  of ``P~ + delta I + polish_rho A~' W A~`` (W = active-row mask). Its fixed point is the exact KKT
  point of the active set, so a few steps reach ~1e-12 in float64. The polished point is accepted
  (``jnp.where``; no ``lax.cond``) only if it is primal feasible to tolerance on *all* rows, its
  multipliers have the right signs and its residuals are not worse than the ADMM iterate's.

Gradients (``ADMMSettings.grad``):

* ``"unrolled"`` (default): reverse-mode through every iteration and the polish. It is the exact
  derivative of *what was computed* (also of an unconverged iterate), works without strict
  complementarity, but memory grows linearly with ``iters``.
* ``"implicit"``: a ``custom_vjp`` through the KKT system of the identified active set
  (Amos & Kolter, OptNet, 2017). It is the exact derivative of the converged solution at
  O(1) memory, but only meaningful when the solution is accurate, unique and strictly
  complementary (at a weakly active row the solution is not differentiable; the active side is
  chosen). Cotangents on ``x``, ``z`` and ``y`` are used; those on the residuals are ignored.

The Ruiz scale factors are preconditioners (the exact solution does not depend on them) and carry
``stop_gradient``.

Status codes (module constants): ``SOLVED`` if ``prim_res <= eps_abs + eps_rel max(|Ax|, |z|)``
and ``dual_res <= eps_abs + eps_rel max(|Px|, |A'y|, |q|)`` (infinity norms, unscaled);
``PRIMAL_INFEASIBLE`` / ``DUAL_INFEASIBLE`` from OSQP's certificates on the last iterate
differences ``dy`` / ``dx``, and ``PRIMAL_INFEASIBLE`` whenever some ``l_i > u_i``;
``NON_FINITE`` when the problem data hold a NaN (or ``P``, ``q``, ``A`` an inf, or a bound an
infinity on the wrong side, ``l_i = +inf`` / ``u_i = −inf``) -- the output is then the
(sanitised) warm start or zeros, never NaN, and so are gradients; otherwise ``MAX_ITER``. A
non-finite warm start is not bad data: its non-finite entries are replaced by 0. Shapes are
checked when traced (one problem per call; ``ValueError`` otherwise).
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax
from jax.scipy.linalg import cho_factor, cho_solve

from hqp_jax import kkt, precision

Array = jax.Array

SOLVED, MAX_ITER, PRIMAL_INFEASIBLE, DUAL_INFEASIBLE, NON_FINITE = 0, 1, 2, 3, 4
STATUS_NAMES = ("solved", "max_iter", "primal_infeasible", "dual_infeasible", "non_finite")

#: Bounds with magnitude at or above this are treated as infinite (OSQP uses 1e30).
INF_BOUND = 1e20

__all__ = [
    "DUAL_INFEASIBLE",
    "MAX_ITER",
    "NON_FINITE",
    "PRIMAL_INFEASIBLE",
    "QP",
    "SOLVED",
    "STATUS_NAMES",
    "ADMMSettings",
    "Factorization",
    "QPSolution",
    "QPState",
    "iterate",
    "setup",
    "solve",
    "warm_state",
]


class QP(NamedTuple):
    """``min 1/2 x'Px + q'x  s.t.  l <= A x <= u`` (``l = u``: equality; +-inf allowed)."""

    P: Array  # (n, n) symmetric PSD
    q: Array  # (n,)
    A: Array  # (m, n)
    l: Array  # (m,)
    u: Array  # (m,)


class QPState(NamedTuple):
    """Warm start (unscaled OSQP variables): primal ``x`` (n,), ``z = A x`` (m,), dual ``y``."""

    x: Array
    z: Array
    y: Array


class QPSolution(NamedTuple):
    """Solver output (unscaled). ``y`` follows the module's sign convention."""

    x: Array  # (n,)
    z: Array  # (m,)
    y: Array  # (m,)
    prim_res: Array  # () ||A x - z||_inf
    dual_res: Array  # () ||P x + q + A' y||_inf
    status: Array  # () int32, one of SOLVED .. NON_FINITE
    polished: Array  # () bool, the polished point was accepted


@dataclasses.dataclass(frozen=True)
class ADMMSettings:
    """Static solver settings (hashable; a jit static argument).

    Attributes:
        iters: ADMM iterations (fixed, Python int >= 1).
        rho: ADMM step on inequality rows (equilibrated problem).
        rho_eq_scale: factor on ``rho`` for equality rows (``l == u``).
        rho_min: step on rows with both bounds infinite.
        sigma: proximal regularisation of the x-update.
        alpha: over-relaxation in (0, 2).
        ruiz_iters: Ruiz equilibration passes (0 disables scaling).
        polish: run the active-set polish.
        polish_iters: proximal-multiplier refinement steps of the polish (static).
        polish_rounds: active-set rounds of the polish (1 = OSQP's single polish).
        polish_rho: active-row penalty of the polish; ``None``: 1e6 (float64) / 1e3 (float32).
        polish_delta: proximal regularisation of the polish; ``None``: 1e-9 / 1e-5.
        eps_abs, eps_rel: tolerances of the SOLVED status (they do not stop the iteration).
        eps_prim_inf, eps_dual_inf: tolerances of the infeasibility certificates.
        grad: ``"unrolled"`` or ``"implicit"`` (see the module docstring).
        unroll: ``lax.fori_loop`` unroll factor (CPU latency knob; no effect on results).
    """

    iters: int = 50
    rho: float = 0.1
    rho_eq_scale: float = 1e3
    rho_min: float = 1e-6
    sigma: float = 1e-6
    alpha: float = 1.6
    ruiz_iters: int = 10
    polish: bool = True
    polish_iters: int = 4
    polish_rounds: int = 3
    polish_rho: float | None = None
    polish_delta: float | None = None
    eps_abs: float = 1e-6
    eps_rel: float = 1e-6
    eps_prim_inf: float = 1e-4
    eps_dual_inf: float = 1e-4
    grad: str = "unrolled"
    unroll: int = 1

    def __post_init__(self):
        def _int(name, lo):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < lo:
                raise ValueError(f"ADMMSettings.{name} must be a Python int >= {lo}, got {v!r}")

        _int("iters", 1)
        _int("ruiz_iters", 0)
        _int("polish_iters", 1)
        _int("polish_rounds", 1)
        _int("unroll", 1)
        def real(v):  # a finite real number (numpy scalars included), not a bool
            return isinstance(v, numbers.Real) and not isinstance(v, bool) and math.isfinite(v)

        for name in ("rho", "rho_eq_scale", "rho_min", "sigma", "eps_prim_inf", "eps_dual_inf"):
            v = getattr(self, name)
            if not (real(v) and v > 0):
                raise ValueError(f"ADMMSettings.{name} must be a finite number > 0, got {v!r}")
        for name in ("eps_abs", "eps_rel"):
            v = getattr(self, name)
            if not (real(v) and v >= 0):
                raise ValueError(f"ADMMSettings.{name} must be a finite number >= 0, got {v!r}")
        for name in ("polish_rho", "polish_delta"):
            v = getattr(self, name)
            if v is not None and not (real(v) and v > 0):
                raise ValueError(
                    f"ADMMSettings.{name} must be None or a finite number > 0, got {v!r}")
        if not (isinstance(self.alpha, int | float) and 0 < self.alpha < 2):
            raise ValueError(f"ADMMSettings.alpha must lie in (0, 2), got {self.alpha!r}")
        if not isinstance(self.polish, bool):
            raise ValueError(f"ADMMSettings.polish must be a bool, got {self.polish!r}")
        if self.grad not in ("unrolled", "implicit"):
            raise ValueError(
                f"ADMMSettings.grad must be 'unrolled' or 'implicit', got {self.grad!r}"
            )


class Factorization(NamedTuple):
    """Everything :func:`setup` computes once per QP (equilibrated problem, scaling, iteration map).

    Scaled variables: ``x~ = x / D``, ``z~ = E z``, ``y~ = c y / E``.
    """

    P: Array  # (n, n) c D P D
    q: Array  # (n,)   c D q
    A: Array  # (m, n) E A D
    l: Array  # (m,)   E l  (infinite kept infinite)
    u: Array  # (m,)   E u
    D: Array  # (n,) column scaling
    E: Array  # (m,) row scaling
    c: Array  # () cost scaling
    rho: Array  # (m,) per-row ADMM step
    W: Array  # (n + m, n + m) folded iteration matrix
    w0: Array  # (n + m,) folded iteration offset
    eq: Array  # (m,) bool, equality rows


# --------------------------------------------------------------------------------------------
# helpers


def _inf_norm(v: Array) -> Array:
    return jnp.max(jnp.abs(v), initial=0.0)


def _clip_scale(s: Array) -> Array:
    # OSQP: norms below MIN_SCALING mean an empty row/column (leave it unscaled).
    return jnp.where(s < 1e-4, 1.0, jnp.minimum(s, 1e4))


def _polish_params(settings: ADMMSettings, dtype) -> tuple[float, float]:
    f64 = jnp.finfo(dtype).bits >= 64
    rho = settings.polish_rho if settings.polish_rho is not None else (1e6 if f64 else 1e3)
    delta = settings.polish_delta if settings.polish_delta is not None else (1e-9 if f64 else 1e-5)
    return rho, delta


def _ruiz(P, q, A, iters):
    """Modified Ruiz equilibration of the KKT matrix [[P, A'], [A, 0]] plus cost scaling (OSQP)."""
    n, m = P.shape[0], A.shape[0]
    dtype = P.dtype
    D = jnp.ones(n, dtype)
    E = jnp.ones(m, dtype)
    c = jnp.ones((), dtype)
    if iters <= 0:
        return D, E, c

    # One pass per loop iteration (lax.fori_loop): the same operations as a Python loop, but
    # compiled once instead of ``iters`` times over (fewer kernels on the CPU).
    def one_pass(_, st):
        Ps, qs, As, D, E, c = st
        col = jnp.maximum(jnp.max(jnp.abs(Ps), axis=0), jnp.max(jnp.abs(As), axis=0, initial=0.0))
        row = jnp.max(jnp.abs(As), axis=1, initial=0.0)
        dD = 1.0 / jnp.sqrt(_clip_scale(col))
        dE = 1.0 / jnp.sqrt(_clip_scale(row))
        Ps = dD[:, None] * Ps * dD[None, :]
        As = dE[:, None] * As * dD[None, :]
        qs = dD * qs
        D, E = D * dD, E * dE
        gamma = jnp.maximum(jnp.mean(jnp.max(jnp.abs(Ps), axis=0)), _inf_norm(qs))
        gamma = 1.0 / _clip_scale(gamma)
        return gamma * Ps, gamma * qs, As, D, E, gamma * c

    _, _, _, D, E, c = lax.fori_loop(0, iters, one_pass, (P, q, A, D, E, c))
    return D, E, c


def _sanitize(qp: QP, warm: QPState | None):
    """Double-where guard: replace a non-finite problem by a harmless one (no NaN in any branch).

    Non-finite: NaN anywhere, ±inf in P, q, A, or an infinity on the wrong side of a bound
    (``l_i = +inf``, ``u_i = −inf``); ``−inf`` below and ``+inf`` above mean "no bound"."""
    P, q, A, l, u = qp
    ok = (
        jnp.all(jnp.isfinite(P))
        & jnp.all(jnp.isfinite(q))
        & jnp.all(jnp.isfinite(A))
        & ~jnp.any(jnp.isnan(l) | (l == jnp.inf))
        & ~jnp.any(jnp.isnan(u) | (u == -jnp.inf))
    )
    n, m = q.shape[0], l.shape[0]
    if warm is not None:
        _warm_arrays(warm, n, m, q.dtype)  # shapes only (raises on a mismatch)
    eye = jnp.eye(n, dtype=P.dtype)
    P = jnp.where(ok, P, eye)
    q = jnp.where(ok, q, 0.0)
    A = jnp.where(ok, A, 0.0)
    l = jnp.where(ok, l, -jnp.inf)
    u = jnp.where(ok, u, jnp.inf)
    if warm is None:
        warm = QPState(jnp.zeros(n, q.dtype), jnp.zeros(m, q.dtype), jnp.zeros(m, q.dtype))
    else:
        warm = QPState(*(jnp.where(jnp.isfinite(v), v, 0.0).astype(q.dtype) for v in warm))
    return ok, QP(P, q, A, l, u), warm


def _one_qp(qp: QP, *masks) -> tuple[QP, object, int, int]:
    """``(qp in a common float dtype, dtype, n, m)``; raises unless ``qp`` (and every (m,)
    array of ``masks``) is one problem: P (n, n), q (n,), A (m, n), l, u (m,)."""
    dtype = jnp.result_type(*qp)
    if not jnp.issubdtype(dtype, jnp.floating):
        dtype = jnp.result_type(float)
    P, q, A, l, u = (jnp.asarray(v, dtype) for v in qp)
    n, m = (q.shape[0] if q.ndim else 0), (l.shape[0] if l.ndim else 0)
    if (q.ndim != 1 or l.shape != (m,) or u.shape != (m,) or P.shape != (n, n)
            or A.shape != (m, n) or any(jnp.shape(k) != (m,) for k in masks)):
        raise ValueError(f"one QP per call (vmap for batches): P (n, n), q (n,), A (m, n), "
                         f"l, u (m,){', lower, upper (m,)' if masks else ''}; got P {P.shape}, "
                         f"q {q.shape}, A {A.shape}, l {l.shape}, u {u.shape}")
    return QP(P, q, A, l, u), dtype, n, m


def _warm_arrays(warm: QPState | None, n: int, m: int, dtype) -> tuple[Array, Array, Array]:
    """``(x0, z0, y0)`` of a warm start in ``dtype`` (zeros for ``None``); raises on shapes
    other than (n,), (m,), (m,). Shared by the single-kernel solvers (native, qp_kernel)."""
    if warm is None:
        return jnp.zeros(n, dtype), jnp.zeros(m, dtype), jnp.zeros(m, dtype)
    x0, z0, y0 = (jnp.asarray(v, dtype) for v in warm)
    if x0.shape != (n,) or z0.shape != (m,) or y0.shape != (m,):
        raise ValueError(f"warm start shapes {x0.shape}, {z0.shape}, {y0.shape} do not match "
                         f"n = {n}, m = {m}")
    return x0, z0, y0


def _cast(qp: QP) -> QP:
    """``qp`` in a common float dtype with P symmetrized; raises unless it is one problem."""
    (P, q, A, l, u), _, _, _ = _one_qp(qp)
    return QP(0.5 * (P + P.T), q, A, l, u)


def crossed(l: Array, u: Array) -> Array:
    """Whether some row has ``l_i > u_i`` (no x satisfies it: reported PRIMAL_INFEASIBLE)."""
    return jnp.any(l > u)


# --------------------------------------------------------------------------------------------
# setup / iterate


@precision.highest
def setup(qp: QP, settings: ADMMSettings = ADMMSettings()) -> Factorization:
    """Equilibrate, choose per-row rho and factor once (see the module docstring).

    Args:
        qp: finite problem data (``solve`` sanitises non-finite input before calling this).
        settings: static settings.

    Returns:
        The :class:`Factorization` used by :func:`iterate` and the polish.
    """
    P, q, A, l, u = qp
    n = q.shape[0]
    dtype = q.dtype
    D, E, c = _ruiz(P, q, A, settings.ruiz_iters)
    D, E, c = lax.stop_gradient(D), lax.stop_gradient(E), lax.stop_gradient(c)
    Ps = c * (D[:, None] * P * D[None, :])
    qs = c * D * q
    As = E[:, None] * A * D[None, :]
    l_inf = l <= -INF_BOUND
    u_inf = u >= INF_BOUND
    ls = jnp.where(l_inf, -jnp.inf, E * jnp.where(l_inf, 0.0, l))
    us = jnp.where(u_inf, jnp.inf, E * jnp.where(u_inf, 0.0, u))
    eq = (l == u) & ~l_inf & ~u_inf
    rho = jnp.where(
        l_inf & u_inf,
        settings.rho_min,
        jnp.where(eq, settings.rho * settings.rho_eq_scale, settings.rho),
    ).astype(dtype)
    K = Ps + settings.sigma * jnp.eye(n, dtype=dtype) + As.T @ (rho[:, None] * As)
    Kinv = cho_solve(cho_factor(K, lower=True), jnp.eye(n, dtype=dtype))
    G2 = Kinv @ As.T  # (n, m)
    top = jnp.concatenate([settings.sigma * Kinv, G2], axis=1)
    W = jnp.concatenate([top, As @ top], axis=0)
    x0 = -(Kinv @ qs)
    w0 = jnp.concatenate([x0, As @ x0])
    return Factorization(Ps, qs, As, ls, us, D, E, c, rho, W, w0, eq)


def _step(f: Factorization, s: QPState, alpha: float) -> QPState:
    n = s.x.shape[0]
    xz = f.W @ jnp.concatenate([s.x, f.rho * s.z - s.y]) + f.w0
    xt, zt = xz[:n], xz[n:]
    x = alpha * xt + (1.0 - alpha) * s.x
    zr = alpha * zt + (1.0 - alpha) * s.z
    z = jnp.clip(zr + s.y / f.rho, f.l, f.u)
    y = s.y + f.rho * (zr - z)
    return QPState(x, z, y)


def _to_scaled(f: Factorization, s: QPState) -> QPState:
    return QPState(s.x / f.D, f.E * s.z, f.c * s.y / f.E)


def _from_scaled(f: Factorization, s: QPState) -> QPState:
    return QPState(f.D * s.x, s.z / f.E, f.E * s.y / f.c)


def _iterate_scaled(f: Factorization, s: QPState, settings: ADMMSettings, iters: int) -> QPState:
    if iters <= 0:
        return s
    # The loop carries one vector (x, z, y) stacked: the same arithmetic as _step, with fewer
    # kernels per iteration on the CPU (~100 fewer per solve, measured).
    n, m = s.x.shape[0], s.z.shape[0]

    def body(_, v):
        st = _step(f, QPState(v[:n], v[n:n + m], v[n + m:]), settings.alpha)
        return jnp.concatenate(st)

    v = lax.fori_loop(0, iters, body, jnp.concatenate(s), unroll=min(settings.unroll, iters))
    return QPState(v[:n], v[n:n + m], v[n + m:])


@precision.highest
def iterate(
    fact: Factorization, state: QPState, settings: ADMMSettings = ADMMSettings()
) -> QPState:
    """Run ``settings.iters`` ADMM iterations from ``state`` (unscaled in and out; no polish)."""
    s = _iterate_scaled(fact, _to_scaled(fact, state), settings, settings.iters)
    return _from_scaled(fact, s)


# --------------------------------------------------------------------------------------------
# residuals, polish, status


def _residuals(qp: QP, x, z, y):
    Ax = qp.A @ x
    Px = qp.P @ x
    Aty = qp.A.T @ y
    prim = _inf_norm(Ax - z)
    dual = _inf_norm(Px + qp.q + Aty)
    prim_tol = jnp.maximum(_inf_norm(Ax), _inf_norm(z))
    dual_tol = jnp.maximum(jnp.maximum(_inf_norm(Px), _inf_norm(Aty)), _inf_norm(qp.q))
    return prim, dual, prim_tol, dual_tol


def _evaluate(qp: QP, x, y):
    """``(z, prim, dual, prim_tol, dual_tol)`` of a candidate ``(x, y)``: ``z = clip(A x, l, u)``
    and OSQP's unscaled residuals at ``(x, z, y)``."""
    z = jnp.clip(qp.A @ x, qp.l, qp.u)
    return (z, *_residuals(qp, x, z, y))


def _active_set(z, y, l, u, eq):
    """OSQP's polish rule: (lower, upper) masks; equalities count as active (routed by sign y)."""
    lower = (z - l < -y) & ~eq
    upper = (u - z < y) & ~eq & ~lower
    lower = lower | (eq & (y < 0))
    upper = upper | (eq & (y >= 0))
    return lower, upper


def _polish(f: Factorization, s: QPState, settings: ADMMSettings):
    """Solve the equality QP on the active set of ``s`` (scaled) exactly; returns a scaled state."""
    n = s.x.shape[0]
    dtype = s.x.dtype
    prho, delta = _polish_params(settings, dtype)
    lower, upper = _active_set(s.z, s.y, f.l, f.u, f.eq)
    act = (lower | upper).astype(dtype)
    b = jnp.where(lower, jnp.where(jnp.isfinite(f.l), f.l, 0.0), 0.0) + jnp.where(
        upper, jnp.where(jnp.isfinite(f.u), f.u, 0.0), 0.0
    )
    Aw = act[:, None] * f.A
    Kp = f.P + delta * jnp.eye(n, dtype=dtype) + prho * (Aw.T @ Aw)
    cf = cho_factor(Kp, lower=True)
    rhs0 = prho * (Aw.T @ b) - f.q

    def body(_, xy):
        x, y = xy
        x = cho_solve(cf, delta * x + rhs0 - Aw.T @ y)
        y = act * (y + prho * (f.A @ x - b))
        return x, y

    x, y = lax.fori_loop(0, settings.polish_iters, body, (s.x, act * s.y))
    z = jnp.clip(f.A @ x, f.l, f.u)
    return QPState(x, z, y), lower, upper


def _certificates(qp: QP, dx, dy, settings: ADMMSettings):
    """OSQP's primal / dual infeasibility certificates on the last iterate differences."""
    l_inf = qp.l <= -INF_BOUND
    u_inf = qp.u >= INF_BOUND
    tiny = jnp.finfo(dx.dtype).tiny ** 0.5
    # Project dy onto the polar of the recession cone of [l, u] (OSQP does the same).
    dy = jnp.where(u_inf, jnp.where(l_inf, 0.0, jnp.minimum(dy, 0.0)), dy)
    dy = jnp.where(l_inf & ~u_inf, jnp.maximum(dy, 0.0), dy)
    ny = _inf_norm(dy)
    lf = jnp.where(l_inf, 0.0, qp.l)
    uf = jnp.where(u_inf, 0.0, qp.u)
    support = uf @ jnp.maximum(dy, 0.0) + lf @ jnp.minimum(dy, 0.0)
    eps_p = settings.eps_prim_inf * ny
    pinf = (ny > tiny) & (_inf_norm(qp.A.T @ dy) <= eps_p) & (support <= -eps_p)
    nx = _inf_norm(dx)
    eps_d = settings.eps_dual_inf * nx
    Adx = qp.A @ dx
    row_ok = jnp.where(
        l_inf & u_inf,
        True,
        jnp.where(u_inf, Adx >= -eps_d, jnp.where(l_inf, Adx <= eps_d, jnp.abs(Adx) <= eps_d)),
    )
    dinf = (nx > tiny) & (_inf_norm(qp.P @ dx) <= eps_d) & (qp.q @ dx <= -eps_d) & jnp.all(row_ok)
    return pinf, dinf


def _solve_core(settings: ADMMSettings, qp: QP, warm: QPState | None) -> QPSolution:
    qp = _cast(qp)
    ok, qp, warm0 = _sanitize(qp, warm)
    f = setup(qp, settings)
    s = _to_scaled(f, warm0)
    s = _iterate_scaled(f, s, settings, settings.iters - 1)
    s_prev = s
    s = _step(f, s, settings.alpha)
    out = _from_scaled(f, s)
    prim, dual, ptol, dtol = _residuals(qp, *out)
    x, z, y = out
    polished = jnp.zeros((), bool)
    if settings.polish:
        # Round 0 reads the active set off the ADMM iterate (OSQP); every further round re-reads
        # it off the previous polished point (z = A x unclipped, y), which is a primal-dual
        # active-set step (Hintermueller, Ito & Kunisch 2002) and fixes wrong guesses.
        cand = s
        for _ in range(settings.polish_rounds):
            sp, lower, upper = _polish(f, cand, settings)
            outp = _from_scaled(f, sp)
            prim_p, dual_p, ptol_p, dtol_p = _residuals(qp, *outp)
            tol_p = settings.eps_abs + settings.eps_rel * ptol_p
            tol_d = settings.eps_abs + settings.eps_rel * dtol_p
            sign_ok = jnp.all(jnp.where(lower & ~f.eq, outp.y <= tol_d, True)) & jnp.all(
                jnp.where(upper & ~f.eq, outp.y >= -tol_d, True)
            )
            finite = jnp.all(jnp.isfinite(outp.x)) & jnp.all(jnp.isfinite(outp.y))
            # Accept only a point that is feasible on every row with right-signed multipliers
            # and residuals no worse than the current answer's.
            acc = (
                finite
                & sign_ok
                & (prim_p <= jnp.maximum(prim, tol_p))
                & (dual_p <= jnp.maximum(dual, tol_d))
            )
            sel = lambda a, b, acc=acc: jnp.where(acc, a, b)
            x, z, y = sel(outp.x, x), sel(outp.z, z), sel(outp.y, y)
            prim, dual = sel(prim_p, prim), sel(dual_p, dual)
            ptol, dtol = sel(ptol_p, ptol), sel(dtol_p, dtol)
            polished = polished | acc
            sp_raw = jnp.where(jnp.isfinite(sp.x), sp.x, 0.0)
            cand = QPState(sp_raw, f.A @ sp_raw, jnp.where(jnp.isfinite(sp.y), sp.y, 0.0))
    solved = (prim <= settings.eps_abs + settings.eps_rel * ptol) & (
        dual <= settings.eps_abs + settings.eps_rel * dtol
    )
    dx = f.D * (s.x - s_prev.x)
    dy = f.E * (s.y - s_prev.y) / f.c
    pinf, dinf = _certificates(qp, dx, dy, settings)
    cross = crossed(qp.l, qp.u)
    status = jnp.where(
        ~ok,
        NON_FINITE,
        jnp.where(
            solved & ~cross,
            SOLVED,
            jnp.where(pinf | cross, PRIMAL_INFEASIBLE,
                      jnp.where(dinf, DUAL_INFEASIBLE, MAX_ITER)),
        ),
    ).astype(jnp.int32)
    x = jnp.where(ok, x, warm0.x)
    z = jnp.where(ok, z, warm0.z)
    y = jnp.where(ok, y, warm0.y)
    prim = jnp.where(ok, prim, 0.0)
    dual = jnp.where(ok, dual, 0.0)
    return QPSolution(x, z, y, prim, dual, status, polished & ok)


# --------------------------------------------------------------------------------------------
# implicit differentiation


def _kkt_adjoint(qp: QP, sol: QPSolution, gx: Array, gy: Array, settings: ADMMSettings):
    """Solve the active-set KKT system [[P, Aw'], [Aw, -(1 - w)]] [wx; wy] = [gx; gy]."""
    P, q, A, l, u = qp
    n = q.shape[0]
    dtype = q.dtype
    eq = (l == u) & (jnp.abs(l) < INF_BOUND)
    lower, upper = _active_set(sol.z, sol.y, l, u, eq)
    act = (lower | upper).astype(dtype)
    Aw = act[:, None] * A
    f64 = jnp.finfo(dtype).bits >= 64
    reg = 1e-11 if f64 else 1e-6
    scale = jnp.maximum(1.0, jnp.maximum(_inf_norm(P), _inf_norm(A)))
    K0 = jnp.block([[P, Aw.T], [Aw, -jnp.diag(1.0 - act)]])
    Kr = K0 + jnp.diag(jnp.concatenate([jnp.full(n, reg, dtype) * scale, -reg * act * scale]))
    rhs = jnp.concatenate([gx, act * gy])
    lu = jax.scipy.linalg.lu_factor(Kr)
    w = jax.scipy.linalg.lu_solve(lu, rhs)
    for _ in range(2):  # iterative refinement against the unregularised system
        w = w + jax.scipy.linalg.lu_solve(lu, rhs - K0 @ w)
    return w[:n], w[n:], lower, upper


def _solve_implicit_fwd(settings, qp, warm):
    sol = _solve_core(settings, qp, warm)
    return sol, (qp, sol, warm)


@precision.highest
def _solve_implicit_bwd(settings, res, g):
    qp_in, sol, warm = res
    qp = _cast(qp_in)
    ok, qp, _ = _sanitize(qp, None)
    gx, gz, gy = g.x, g.z, g.y
    gx = gx + qp.A.T @ gz  # z = A x at the solution
    wx, wy, lower, upper = _kkt_adjoint(qp, sol, gx, gy, settings)
    x, y = sol.x, sol.y
    gq = -wx
    gP = -0.5 * (jnp.outer(wx, x) + jnp.outer(x, wx))
    gA = -(jnp.outer(y, wx) + jnp.outer(wy, x)) + jnp.outer(gz, x)
    gl = jnp.where(lower, wy, 0.0)
    gu = jnp.where(upper, wy, 0.0)
    grads = [gP, gq, gA, gl, gu]
    grads = [jnp.where(ok, gv, 0.0) for gv in grads]
    grads = QP(*(gv.astype(jnp.asarray(v).dtype) for gv, v in zip(grads, qp_in, strict=True)))
    gwarm = None if warm is None else jax.tree.map(jnp.zeros_like, warm)
    return grads, gwarm


_solve_implicit = jax.custom_vjp(_solve_core, nondiff_argnums=(0,))
_solve_implicit.defvjp(_solve_implicit_fwd, _solve_implicit_bwd)


# --------------------------------------------------------------------------------------------
# public entry points


@precision.highest
def solve(
    qp: QP, settings: ADMMSettings = ADMMSettings(), warm: QPState | None = None
) -> QPSolution:
    """Solve ``min 1/2 x'Px + q'x  s.t.  l <= A x <= u`` with a fixed ADMM budget plus polish.

    Args:
        qp: :class:`QP` with ``P`` (n, n), ``q`` (n,), ``A`` (m, n), ``l``, ``u`` (m,). Any float
            dtype; all fields are promoted to a common one.
        settings: static :class:`ADMMSettings` (pass as a static argument under ``jit``).
        warm: optional :class:`QPState` (e.g. :func:`warm_state` of the previous solution).

    Returns:
        :class:`QPSolution` (unscaled; residuals in infinity norm; status code; polish flag).
        Never raises on data: problems are reported through ``status``.
    """
    if settings.grad == "implicit":
        return _solve_implicit(settings, qp, warm)
    return _solve_core(settings, qp, warm)


def warm_state(sol: QPSolution) -> QPState:
    """Warm start for the next :func:`solve` from a previous solution."""
    return QPState(sol.x, sol.z, sol.y)


# --------------------------------------------------------------------------------------------
# warm active-set step (used by the cascade's real-time fast path)


@precision.highest
def active_set_solve(
    qp: QP, lower: Array, upper: Array, refine: int | None = None, delta: float = 1e-10,
    x_ref: Array | None = None, capacity: int | None = None, kkt_method: str = "lu",
) -> tuple[Array, Array, Array]:
    """Solve the QP on a *guessed* active set and certify the result.

    The rows in ``lower`` / ``upper`` (and every equality row) are held at their bounds; the
    equality-constrained QP is solved through its KKT system
    ``[[P, Awᵀ], [Aw, −(1 − w)]] [x; y] = [−q; b_w]`` (inactive rows get ``y = 0``), regularized
    by ``delta`` (relative) and refined ``refine`` times against the unregularized matrix
    (one LU factorization). The candidate is certified optimal for the full QP when it satisfies
    all rows, the dual residual is small and the multipliers have the right signs (the KKT
    conditions, at ``1e-9`` relative in float64 / ``1e-4`` in float32).

    Args:
        qp: the problem.
        lower, upper: (m,) bool guesses of the rows at their lower / upper bound.
        refine, delta: static refinement parameters; ``refine=None`` is 1 step in float64
            (its regularization 1e-10 leaves an error ~1e-10 · cond that one step squares) and
            3 in float32 (regularization 1e-6). Each step is two LAPACK triangular solves,
            ~3 µs each on the CPU's real-time path; the certificate guards the result either way.
        x_ref: (n,) centre of the regularization (default 0). Where the QP's optimum is not
            unique (P singular on the free directions, as a level's ``GᵀG`` on its task's null
            space) the candidate keeps ``x_ref``'s component along them: with the previous
            control step's solution there, the candidate stays feasible where the minimum-norm
            point would cross a bound (measured on hard states: see ``cascade``).
        capacity: static; at most this many held rows enter the KKT system, which then has
            size ``n + capacity`` instead of ``n + m`` (the held rows are gathered in order,
            the inactive rows, decoupled anyway, are left out). A guess holding more rows is
            not certified. ``None``: all m rows (no gather). At most ``n`` independent rows
            can be held, so ``capacity = n`` loses only guesses with dependent held rows; on
            a GPU the smaller factorization is most of the fast path's cost.
        kkt_method: static; how the regularized KKT system is solved, ``"lu"`` (pivoted LU)
            or ``"sweep"`` (explicit inverse, one Pallas kernel on a GPU) or ``"auto"``
            (see :mod:`hqp_jax.kkt`), or ``"fused"``: the whole step — gather, assembly,
            sweep solve, scatter, certificate — as one Pallas kernel on a GPU
            (:mod:`hqp_jax.active_set_kernel`; the ``"sweep"`` arithmetic, its plain-JAX
            form elsewhere). Forward only for ``"sweep"`` on a GPU and for ``"fused"``.

    Returns:
        (x, y, certified): the candidate, its multipliers (OSQP sign convention) and whether
        it is a KKT point of the full problem.
    """
    if kkt_method == "fused":
        from hqp_jax import active_set_kernel

        return active_set_kernel.solve(qp, lower, upper, refine, delta, x_ref, capacity)
    P, q, A, l, u = _cast(qp)
    n = q.shape[0]
    dtype = q.dtype
    f64 = jnp.finfo(dtype).bits >= 64
    tol = 1e-9 if f64 else 1e-4
    if refine is None:
        refine = 1 if f64 else 3
    l_fin, u_fin = l > -INF_BOUND, u < INF_BOUND
    eq = (l == u) & l_fin & u_fin
    lower = (lower | eq) & l_fin
    upper = upper & u_fin & ~lower
    held = lower | upper
    act = held.astype(dtype)
    b = jnp.where(lower, jnp.where(l_fin, l, 0.0), jnp.where(upper, jnp.where(u_fin, u, 0.0), 0.0))
    scale = jnp.maximum(1.0, jnp.maximum(_inf_norm(P), _inf_norm(A)))
    m = A.shape[0]
    compact = capacity is not None and capacity < m
    if compact:
        # The held rows, in order, in ``capacity`` slots; empty slots index row m (zero row).
        idx = jnp.nonzero(held, size=capacity, fill_value=m)[0]
        fits = jnp.sum(held) <= capacity
        Aw = jnp.take(A, idx, axis=0, mode="fill", fill_value=0.0)
        b = jnp.take(b, idx, mode="fill", fill_value=0.0)
        act = (idx < m).astype(dtype)
    else:
        Aw = act[:, None] * A
    K0 = jnp.block([[P, Aw.T], [Aw, -jnp.diag(1.0 - act)]])
    # float32: a relative 1e-10 is below ε, and P (a level's GᵀG) is singular on the null space
    # of its task rows, so the pivots would be round-off and the candidate x garbage along it
    # (measured: 37 % of level-1 certificates failed in a float32 tracking loop, 0 % at 1e-6;
    # the refinement against the unregularized matrix removes the bias).
    reg = (delta if f64 else max(delta, 1e-6)) * scale
    rhs = jnp.concatenate([-q, act * b])
    pull = jnp.zeros(n, dtype) if x_ref is None else reg * jnp.asarray(x_ref, dtype)
    w = kkt.solve(K0, jnp.concatenate([jnp.full(n, reg, dtype), -reg * act]), rhs,
                  jnp.concatenate([pull, jnp.zeros_like(b)]), refine, kkt_method)
    x, y = w[:n], act * w[n:]
    if compact:
        y = jnp.zeros(m + 1, dtype).at[idx].set(y)[:m]
    Ax = A @ x
    rs = 1.0 + jnp.maximum(_inf_norm(jnp.where(l_fin, l, 0.0)), _inf_norm(jnp.where(u_fin, u, 0.0)))
    feas = jnp.all((Ax >= jnp.where(l_fin, l, -jnp.inf) - tol * rs)
                   & (Ax <= jnp.where(u_fin, u, jnp.inf) + tol * rs))
    grad = P @ x + q
    dual = _inf_norm(grad + A.T @ y)
    dscale = 1.0 + jnp.maximum(_inf_norm(grad), _inf_norm(q))
    signs = jnp.all(jnp.where(lower & ~eq, y <= tol * dscale, True)) & jnp.all(
        jnp.where(upper & ~eq, y >= -tol * dscale, True))
    finite = jnp.all(jnp.isfinite(x)) & jnp.all(jnp.isfinite(y))
    ok = finite & feas & signs & (dual <= tol * dscale)
    if compact:
        ok = ok & fits
    return jnp.where(finite, x, 0.0), jnp.where(finite, y, 0.0), ok


def corrected_guess(problem: QP, z: Array, y: Array, lower: Array,
                    upper: Array) -> tuple[Array, Array]:
    """One primal-dual active-set correction of an uncertified guess ``(lower, upper)`` from
    its candidate ``(z, y)``: a held row stays held only where its multiplier has the right
    sign (OSQP convention: ``y_i < 0`` at the lower bound, ``> 0`` at the upper), and a row
    the candidate violates (beyond the certificate's tolerance, 1e-9 / 1e-4 relative in
    float64 / float32) is added at the bound it crosses. Equality rows are held by
    :func:`active_set_solve` whatever the guess."""
    f64 = jnp.finfo(z.dtype).bits >= 64
    tol = 1e-9 if f64 else 1e-4
    l_fin, u_fin = problem.l > -INF_BOUND, problem.u < INF_BOUND
    lo_b, up_b = jnp.where(l_fin, problem.l, 0.0), jnp.where(u_fin, problem.u, 0.0)
    rs = 1.0 + jnp.maximum(jnp.max(jnp.abs(lo_b)), jnp.max(jnp.abs(up_b)))
    Az = problem.A @ z
    below = l_fin & (Az < lo_b - tol * rs)
    above = u_fin & (Az > up_b + tol * rs)
    keep_lo, keep_hi = lower & (y < 0), upper & (y > 0)
    return keep_lo | (below & ~keep_hi), keep_hi | (above & ~keep_lo)


def corrected_solve(problem: QP, z: Array, y: Array, lower: Array, upper: Array, ok: Array,
                    solve, iters: int, unroll: bool = False) -> tuple[Array, Array, Array]:
    """Up to ``iters`` (static) :func:`corrected_guess` steps from the candidate ``(z, y)`` of
    the guess ``(lower, upper)``, each guess solved and certified by ``solve(lower, upper) ->
    (z, y, certified)`` (e.g. :func:`active_set_solve`); the first certified candidate is
    kept (``ok``: the given candidate already is). A ``lax.fori_loop``, unrolled with
    ``unroll``. Returns ``(z, y, certified)``."""
    def one(_, st):
        z, y, lo, up, ok = st
        lo2, up2 = corrected_guess(problem, z, y, lo, up)
        z2, y2, ok2 = solve(lo2, up2)

        def keep(a, b):
            return jnp.where(ok, a, b)

        return keep(z, z2), keep(y, y2), keep(lo, lo2), keep(up, up2), ok | ok2

    z, y, _, _, ok = lax.fori_loop(0, iters, one, (z, y, lower, upper, ok), unroll=unroll)
    return z, y, ok
