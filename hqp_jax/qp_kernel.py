r"""The ADMM solve of :mod:`hqp_jax.qp` as one fused GPU kernel (Pallas → Triton).

On a GPU, :func:`hqp_jax.qp.solve` under ``vmap`` is a long chain of small batched XLA kernels
(Ruiz passes, a Cholesky and its inverse, 50 iterations of a mat-vec and the clips, three
polish rounds, residuals): each reads and writes the whole batch's matrices from and to device
memory, so a batch of level QPs is memory- and launch-bound (2.0 × 10⁶ QPs/s on an H100 at
batch 65 536, ``README.md``). :func:`solve` runs the **same algorithm** — the same canonical
form ``min ½xᵀPx + qᵀx  s.t.  l ≤ Ax ≤ u``, settings, Ruiz equilibration, per-row ρ, iteration,
polish, OSQP residuals, infeasibility certificates and status codes (the math is in
:mod:`hqp_jax.qp`'s module docstring) — as **one** kernel: under ``vmap`` one program per QP,
its matrices loaded once into registers, every iteration on-chip, one write of the answer.
Measured (one H200, float32, 2026-12-15): 8.95 × 10⁶ cascade-level QPs/s (15 × 30) at batch
262 144, 4.1× ``qp.solve`` on the same machine; one warp per QP is the fastest (2 warps 5.1,
4 warps 2.7 × 10⁶); the corpus's 27 × 54 level QPs (padded to 32 × 64) 1.83 × 10⁶ /s. The
polish is most of it: with ``polish_rounds=1`` 1.89 × 10⁷ cascade-level QPs/s in one H100 run
(each round is a serial chain of masked reductions: Gram product, Cholesky, substitutions).
Those figures are of the fixed rounds (``early_stop=False``). By default the polish stops per
QP, as :mod:`hqp_jax.native`'s does (``early_stop=True``, below): on the cascade's rHQP level
QPs it runs one round of the three, and on one H200 (float32, jax 0.11.2, 2026-12-20,
``bench_qp.py --device gpu --solver kernel``, 12 cascade states tiled to 262 144) it gave
1.84 × 10⁷ cascade-level QPs/s against 8.75 × 10⁶ with the fixed rounds in the same call, with
the same fractions within 1e-6 of DAQP and SOLVED. Its loops are fixed-length ``fori_loop``s
whose body a ``cond`` skips once done (scf.for + scf.if in Triton): written as
``while_loop``s (scf.while) the same module passes MLIR's verifier but aborts Triton's compiler
on the GPU ("LLVM Fatal Error while compiling Triton kernel: Invalid out-dim size 0 for out-dim
'dim1'", H200, jax 0.11.2, twice), so :func:`_until` never emits one.

Differences from :func:`hqp_jax.qp.solve` (round-off only):

* with ``early_stop=True`` (the default; :func:`_polish`) the polish stops early: a round
  whose active set is the last round's reuses its factor, the refinement stops at its fixed
  point (16 ε relative), and the rounds stop once an accepted round's active set comes back
  with its refinement converged. One program per QP, so each QP stops on its own; ``"xla"``
  under ``vmap`` computes every round and selects (no saving there). On the CPU (float64,
  ``bench_qp.py --solver kernel``, 40 cascade states, 500 corpus QPs) the fractions within
  1e-6 of DAQP and SOLVED were those of ``qp.solve`` on every kind;
* ``K⁻¹`` is an explicit inverse by Gauss–Jordan sweeps with diagonal pivoting
  (:func:`hqp_jax.kkt._sweep_inverse`; valid without row exchanges: K is positive definite)
  instead of the inverse from a Cholesky factor; the polish keeps Cholesky solves (by masked
  substitution);
* an iteration applies ``K⁻¹`` and ``A~`` as three mat-vecs (as :mod:`hqp_jax.native` does)
  instead of one folded ``(n + m)``-square iteration matrix;
* every product is an elementwise multiply and a reduction (no ``dot``: Triton's ``dot`` runs
  float32 in TF32, and the blocks are too small for tensor cores anyway).

Shapes are padded to powers of two (Triton blocks), ``N = max(16, 2^⌈log₂ n⌉)`` variables and
``M = max(16, 2^⌈log₂ m⌉)`` rows: padded variables are decoupled (``P = I``, ``q = 0``, zero
columns of ``A``), padded rows free (``A`` row 0, ``l = −∞``, ``u = +∞``); the solution of the
padded problem restricted to the first ``n`` variables is the original one, and the cost scaling
averages over the real columns only, so the scaled problem is the same as well.

Implementations (``impl``): ``"pallas"`` (the kernel; GPU), ``"interpret"`` (the kernel in
Pallas's interpret mode: any backend, slow; what the CPU tests run), ``"xla"`` (the kernel's
body as plain JAX ops under ``vmap``: the same arithmetic on any backend), ``"auto"``
(``"pallas"`` on a GPU, ``"xla"`` elsewhere).

``jit``, ``vmap`` and ``grad``: gradients are always the implicit mode of :mod:`hqp_jax.qp`
(the ``custom_vjp`` through the KKT system of the identified active set), whatever
``ADMMSettings.grad`` says; there is no unrolled graph through a kernel. float32 and float64.
Non-finite input: status ``NON_FINITE``, the sanitized warm start as output, zero gradients.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from hqp_jax import kkt
from hqp_jax import qp as qpmod

__all__ = ["IMPLS", "polish_rounds_run", "resolve", "solve"]

IMPLS = ("auto", "pallas", "interpret", "xla")
_NUM_WARPS = 1  # one warp per QP: a 32 × 16 block is 16 registers per thread
_INFO = 16  # (prim, dual, status, polished, rounds) packed in one power-of-two vector


def resolve(impl: str) -> str:
    """``"auto"`` → ``"pallas"`` on a GPU backend, ``"xla"`` otherwise; others unchanged."""
    if impl not in IMPLS:
        raise ValueError(f"impl must be one of {IMPLS}, got {impl!r}")
    if impl == "auto":
        return "pallas" if jax.default_backend() == "gpu" else "xla"
    return impl


# --------------------------------------------------------------------------------------------
# block arithmetic (masks and reductions only: every line lowers to Triton)


def _fin(v):
    return jnp.abs(v) < jnp.inf  # False for ±inf and NaN


def _all(b):
    f = jnp.where(b, 1.0, 0.0)
    if f.ndim == 2:
        f = jnp.min(f, axis=1)
    return jnp.min(f) > 0.5


def _norm(v):
    return jnp.max(jnp.abs(v))


def _mv(A, x):
    """``A x`` for A (r, c), x (c,)."""
    return jnp.sum(A * x[None, :], axis=1)


def _mtv(A, y):
    """``Aᵀ y`` for A (r, c), y (r,)."""
    return jnp.sum(A * y[:, None], axis=0)


def _gram(A, w, n):
    """``Aᵀ diag(w) A`` (c, c), one column per loop step; columns ≥ ``n`` (padding) left 0."""
    r, c = A.shape
    colsA = lax.broadcasted_iota(jnp.int32, (r, c), 1)
    cols = lax.broadcasted_iota(jnp.int32, (c, c), 1)

    def body(j, G):
        aj = jnp.sum(jnp.where(colsA == j, A, 0.0), axis=1)  # A[:, j]
        return jnp.where(cols == j, _mtv(A, w * aj)[:, None], G)

    return lax.fori_loop(0, n, body, jnp.zeros((c, c), A.dtype))


def _clip_scale(s):
    return jnp.where(s < 1e-4, 1.0, jnp.minimum(s, 1e4))


def _inverse(K, n, eye, pad):
    """``K⁻¹`` of a positive definite (N, N) block whose padded part is decoupled."""
    return kkt._sweep_inverse(jnp.where(pad, jnp.where(eye, 1.0, 0.0), K), n)


def _cholesky(K, n, eye, pad):
    """Lower Cholesky factor of a positive definite (N, N) block (right-looking, one column
    per loop step over the first ``n``; the padded part becomes the identity). Not positive
    definite: NaN, as LAPACK's would be unusable (the polish then rejects its point)."""
    N = K.shape[0]
    rows = lax.broadcasted_iota(jnp.int32, (N, N), 0)
    cols = lax.broadcasted_iota(jnp.int32, (N, N), 1)
    idx = lax.broadcasted_iota(jnp.int32, (N,), 0)

    def body(k, a):
        col = jnp.sum(jnp.where(cols == k, a, 0.0), axis=1)  # a[:, k]
        d = jnp.sqrt(jnp.sum(jnp.where(idx == k, col, 0.0)))
        lk = jnp.where(idx > k, col / d, jnp.where(idx == k, d, 0.0))
        a = jnp.where((rows > k) & (cols > k), a - lk[:, None] * lk[None, :], a)
        return jnp.where(cols == k, lk[:, None], a)

    L = lax.fori_loop(0, n, body, jnp.where(pad, jnp.where(eye, 1.0, 0.0), K))
    return jnp.where(cols > rows, 0.0, L)


def _cho_solve(L, b, n):
    """``(L Lᵀ)⁻¹ b`` by forward and back substitution over the first ``n`` indices."""
    N = L.shape[0]
    rows = lax.broadcasted_iota(jnp.int32, (N, N), 0)
    cols = lax.broadcasted_iota(jnp.int32, (N, N), 1)
    idx = lax.broadcasted_iota(jnp.int32, (N,), 0)
    diag = jnp.sum(jnp.where(rows == cols, L, 0.0), axis=1)

    def fwd(k, y):  # L y = b, column k of L eliminates y_k from the rows below
        lk = jnp.sum(jnp.where(cols == k, L, 0.0), axis=1)
        yk = jnp.sum(jnp.where(idx == k, y / diag, 0.0))
        return jnp.where(idx == k, yk, jnp.where(idx > k, y - lk * yk, y))

    def bwd(i, x):  # Lᵀ x = y, row k of L eliminates x_k from the rows above
        k = n - 1 - i
        lk = jnp.sum(jnp.where(rows == k, L, 0.0), axis=0)
        xk = jnp.sum(jnp.where(idx == k, x / diag, 0.0))
        return jnp.where(idx == k, xk, jnp.where(idx < k, x - lk * xk, x))

    return lax.fori_loop(0, n, bwd, lax.fori_loop(0, n, fwd, b))


# --------------------------------------------------------------------------------------------
# one padded QP


def _solve_padded(P, q, A, l, u, x0, z0, y0, *, n: int, m: int, s: qpmod.ADMMSettings,
                  early_stop: bool):
    """The whole solve of one padded QP (N, M as above); returns padded ``x, z, y`` and
    ``(prim, dual, status, polished, rounds)`` as scalars of the data's dtype (``rounds``: the
    polish rounds run, a diagnostic)."""
    N, M = q.shape[0], l.shape[0]
    dtype = q.dtype
    rN = lax.broadcasted_iota(jnp.int32, (N, N), 0)
    cN = lax.broadcasted_iota(jnp.int32, (N, N), 1)
    eye = rN == cN
    pad2 = (rN >= n) | (cN >= n)
    real = lax.broadcasted_iota(jnp.int32, (N,), 0) < n

    # sanitize (qp._sanitize): a non-finite problem becomes a harmless one
    # (l_i = +inf or u_i = −inf, an infinity on the wrong side, is non-finite too; NaN fails <)
    ok = _all(_fin(P)) & _all(_fin(q)) & _all(_fin(A)) & _all(l < jnp.inf) & _all(u > -jnp.inf)
    cross = ~_all(~(l > u))  # some l_i > u_i: PRIMAL_INFEASIBLE (qp.crossed)
    P = jnp.where(ok, P, jnp.where(eye, 1.0, 0.0))
    q = jnp.where(ok, q, 0.0)
    A = jnp.where(ok, A, 0.0)
    l = jnp.where(ok, l, -jnp.inf)
    u = jnp.where(ok, u, jnp.inf)
    x0, z0, y0 = (jnp.where(_fin(v), v, 0.0) for v in (x0, z0, y0))

    # Ruiz equilibration (qp._ruiz); the cost scaling averages over the real columns only
    def ruiz(_, st):
        Ps, qs, As, D, E, c = st
        col = jnp.maximum(jnp.max(jnp.abs(Ps), axis=0), jnp.max(jnp.abs(As), axis=0))
        dD = 1.0 / jnp.sqrt(_clip_scale(col))
        dE = 1.0 / jnp.sqrt(_clip_scale(jnp.max(jnp.abs(As), axis=1)))
        Ps = dD[:, None] * Ps * dD[None, :]
        As = dE[:, None] * As * dD[None, :]
        qs = dD * qs
        mean = jnp.sum(jnp.where(real, jnp.max(jnp.abs(Ps), axis=0), 0.0)) / n
        gamma = 1.0 / _clip_scale(jnp.maximum(mean, _norm(qs)))
        return gamma * Ps, gamma * qs, As, D * dD, E * dE, gamma * c

    D, E, c = jnp.ones(N, dtype), jnp.ones(M, dtype), jnp.ones((), dtype)
    if s.ruiz_iters > 0:
        _, _, _, D, E, c = lax.fori_loop(0, s.ruiz_iters, ruiz, (P, q, A, D, E, c))

    # setup (qp.setup)
    Ps = c * (D[:, None] * P * D[None, :])
    qs = c * D * q
    As = E[:, None] * A * D[None, :]
    l_inf, u_inf = l <= -qpmod.INF_BOUND, u >= qpmod.INF_BOUND
    ls = jnp.where(l_inf, -jnp.inf, E * jnp.where(l_inf, 0.0, l))
    us = jnp.where(u_inf, jnp.inf, E * jnp.where(u_inf, 0.0, u))
    eq = (l == u) & ~l_inf & ~u_inf
    rho = jnp.where(l_inf & u_inf, s.rho_min,
                    jnp.where(eq, s.rho * s.rho_eq_scale, s.rho)).astype(dtype)
    Kinv = _inverse(Ps + jnp.where(eye, s.sigma, 0.0) + _gram(As, rho, n), n, eye, pad2)

    def step(x, z, y):
        xt = _mv(Kinv, s.sigma * x - qs + _mtv(As, rho * z - y))
        zt = _mv(As, xt)
        x = s.alpha * xt + (1.0 - s.alpha) * x
        zr = s.alpha * zt + (1.0 - s.alpha) * z
        zn = jnp.clip(zr + y / rho, ls, us)
        return x, zn, y + rho * (zr - zn)

    # warm start in scaled variables, iters - 1 steps, keep the previous, one more
    xs, zs, ys = x0 / D, E * z0, c * y0 / E
    if s.iters > 1:
        xs, zs, ys = lax.fori_loop(0, s.iters - 1, lambda _, v: step(*v), (xs, zs, ys))
    xp, yp = xs, ys
    xs, zs, ys = step(xs, zs, ys)

    def unscale(x, z, y):
        return D * x, z / E, E * y / c

    def residuals(x, z, y):
        Ax, Px, Aty = _mv(A, x), _mv(P, x), _mtv(A, y)
        prim, dual = _norm(Ax - z), _norm(Px + q + Aty)
        ptol = jnp.maximum(_norm(Ax), _norm(z))
        dtol = jnp.maximum(jnp.maximum(_norm(Px), _norm(Aty)), _norm(q))
        return prim, dual, ptol, dtol

    x, z, y = unscale(xs, zs, ys)
    prim, dual, ptol, dtol = residuals(x, z, y)
    polished, rounds = jnp.zeros((), bool), jnp.zeros((), jnp.int32)
    if s.polish:
        x, z, y, prim, dual, ptol, dtol, polished, rounds = _polish(
            Ps, qs, As, ls, us, eq, eye, pad2, (xs, zs, ys), (x, z, y),
            (prim, dual, ptol, dtol), unscale, residuals, n=n, s=s, early_stop=early_stop)
    solved = (prim <= s.eps_abs + s.eps_rel * ptol) & (dual <= s.eps_abs + s.eps_rel * dtol)

    # OSQP's infeasibility certificates on the last iterate differences (qp._certificates)
    dx = D * (xs - xp)
    dy = E * (ys - yp) / c
    tiny = float(jnp.finfo(dtype).tiny) ** 0.5
    dy = jnp.where(u_inf, jnp.where(l_inf, 0.0, jnp.minimum(dy, 0.0)), dy)
    dy = jnp.where(l_inf & ~u_inf, jnp.maximum(dy, 0.0), dy)
    ny = _norm(dy)
    lf, uf = jnp.where(l_inf, 0.0, l), jnp.where(u_inf, 0.0, u)
    support = jnp.sum(uf * jnp.maximum(dy, 0.0)) + jnp.sum(lf * jnp.minimum(dy, 0.0))
    eps_p = s.eps_prim_inf * ny
    pinf = (ny > tiny) & (_norm(_mtv(A, dy)) <= eps_p) & (support <= -eps_p)
    nx = _norm(dx)
    eps_d = s.eps_dual_inf * nx
    Adx = _mv(A, dx)
    row_ok = jnp.where(l_inf & u_inf, True, jnp.where(
        u_inf, Adx >= -eps_d, jnp.where(l_inf, Adx <= eps_d, jnp.abs(Adx) <= eps_d)))
    dinf = ((nx > tiny) & (_norm(_mv(P, dx)) <= eps_d) & (jnp.sum(q * dx) <= -eps_d)
            & _all(row_ok))
    # Typed constants: Pallas's Triton lowering gives a weak-typed Python-scalar case of a 0-d
    # where the predicate's i1 type, which the GPU's Triton parser refuses (tests/triton_verify.py).
    const = lambda v: jnp.asarray(v, dtype)  # noqa: E731
    cross = cross & ok
    status = jnp.where(~ok, const(qpmod.NON_FINITE), jnp.where(
        solved & ~cross, const(qpmod.SOLVED), (
        jnp.where(pinf | cross, const(qpmod.PRIMAL_INFEASIBLE), jnp.where(
            dinf, const(qpmod.DUAL_INFEASIBLE), const(qpmod.MAX_ITER))))))
    x, z, y = jnp.where(ok, x, x0), jnp.where(ok, z, z0), jnp.where(ok, y, y0)
    prim, dual = jnp.where(ok, prim, 0.0), jnp.where(ok, dual, 0.0)
    return (x, z, y, prim, dual, status, (polished & ok).astype(dtype),
            (rounds * ok.astype(jnp.int32)).astype(dtype))


class _Round(NamedTuple):
    """The carry of the polish's rounds (one padded QP, scaled candidate, unscaled answer)."""
    k: jax.Array  # () int32, rounds run
    done: jax.Array  # () bool, an accepted round's active set came back with its refinement
    #                converged: the rounds left would only repeat that fixed point
    lower: jax.Array  # (M,) 0/1, the last round's active set (Lp, rhs0, act, b: its factor)
    upper: jax.Array
    Lp: jax.Array  # (N, N) Cholesky factor of P~ + δI + ρ_p A~ᵀ W A~
    rhs0: jax.Array  # (N,) ρ_p A~ᵀ W b − q~
    act: jax.Array  # (M,) 0/1, W's diagonal
    b: jax.Array  # (M,) the active bounds
    acc: jax.Array  # () bool, the last round's point was accepted
    conv: jax.Array  # () bool, the last round's refinement converged
    cand: tuple  # (x~, z~, y~), the scaled candidate the next round reads its set off
    out: tuple  # (x, z, y), the unscaled answer
    res: tuple  # (prim, dual, ptol, dtol) of the answer
    polished: jax.Array  # () bool, some round's point was accepted


def _polish(Ps, qs, As, ls, us, eq, eye, pad2, cand, out, res, unscale, residuals, *, n, s,
            early_stop):
    """qp._polish's rounds on the scaled problem, optionally with :mod:`hqp_jax.native`'s
    early stops.

    A round reads OSQP's active set off the candidate, factors ``K_p = P~ + δI + ρ_p A~ᵀ W A~``
    (W: the active rows) and runs up to ``polish_iters`` steps of the proximal method of
    multipliers ``K_p x⁺ = δ x + ρ_p A~ᵀ W b − q~ − A~ᵀ W y``, ``y⁺ = W (y + ρ_p (A~ x⁺ − b))``;
    its point replaces the answer if it is finite, its multipliers have the bounds' signs and
    its residuals are no worse. ``early_stop`` (static), per QP (one kernel program), as
    ``admm.cc`` does: a round whose active set is the last round's reuses the factor (the same
    matrix, bit for bit); the refinement stops once a step is at round-off (16 ε relative:
    ``A~Δx`` on the active rows, ``Δy``, ``P~Δx`` and ``δΔx``; the step is then the active
    set's KKT point); the rounds stop once an accepted round's set comes back with its
    refinement converged. ``qp.solve`` (fixed shapes) runs on to no effect there: the two
    differ by round-off. Without it: ``polish_rounds`` rounds of ``polish_iters`` steps, as
    ``qp.solve``. Returns the answer, its residuals, the polished flag and the rounds run."""
    dtype = qs.dtype
    prho, delta = qpmod._polish_params(s, dtype)
    tol = 16.0 * float(jnp.finfo(dtype).eps)
    qs_max = _norm(qs)
    one, zero = jnp.ones((), dtype), jnp.zeros((), dtype)
    false = jnp.zeros((), bool)

    def factor(lower, upper):
        act = jnp.where(lower | upper, one, zero)
        b = jnp.where(lower, jnp.where(_fin(ls), ls, zero), zero) + jnp.where(
            upper, jnp.where(_fin(us), us, zero), zero)
        # a Cholesky solve, not an inverse: the penalty ρ_p makes K_p ill-conditioned
        # (~ρ_p/δ), benignly so for triangular solves but not for an explicit inverse,
        # whose error in A~x then returns ρ_p-amplified in y (measured: rejected polishes)
        Lp = _cholesky(Ps + jnp.where(eye, delta, zero) + _gram(As, prho * act, n), n, eye,
                       pad2)
        return Lp, prho * _mtv(As, act * b) - qs, act, b

    def prox(Lp, rhs0, act, b, px, py):
        """One step; ``A~ᵀ W y`` is ``A~ᵀ y`` (y is 0 off the active set)."""
        t = _mtv(As, py)
        xn = _cho_solve(Lp, delta * px + rhs0 - t, n)
        oz = _mv(As, xn)
        return xn, act * (py + prho * (oz - b)), oz, t

    def refine(Lp, rhs0, act, b, px, py):
        py = act * py
        if not early_stop:
            px, py = lax.fori_loop(0, s.polish_iters, lambda _, v: prox(
                Lp, rhs0, act, b, *v)[:2], (px, py))
            return px, py, false
        b_max = _norm(b)

        def step(v):
            k, _, px, py, zo = v
            xn, yn, oz, t = prox(Lp, rhs0, act, b, px, py)
            zm = jnp.maximum(b_max, _norm(act * oz))
            small = ((k > 0) & (_norm(act * (oz - zo)) <= tol * zm)
                     & (_norm(yn - py) <= tol * jnp.maximum(_norm(yn), prho * zm)))
            dx = xn - px
            scale = tol * jnp.maximum(jnp.maximum(qs_max, _norm(t)), _norm(_mv(Ps, xn)))
            conv = small & (_norm(_mv(Ps, dx)) <= scale) & (delta * _norm(dx) <= scale)
            return k + 1, conv, xn, yn, oz

        v = (jnp.zeros((), jnp.int32), false, px, py, jnp.zeros_like(py))
        _, conv, px, py, _ = _until(s.polish_iters, lambda v: v[1], step, v)
        return px, py, conv

    def active_set(r: _Round):
        return qpmod._active_set(r.cand[1], r.cand[2], ls, us, eq)

    def run(r: _Round, lower, upper, factors) -> _Round:
        Lp, rhs0, act, b = factors
        px, py, conv = refine(Lp, rhs0, act, b, r.cand[0], r.cand[2])
        pz = jnp.clip(_mv(As, px), ls, us)
        ox, oz, oy = unscale(px, pz, py)
        prim_p, dual_p, ptol_p, dtol_p = residuals(ox, oz, oy)
        prim, dual, ptol, dtol = r.res
        tol_p = s.eps_abs + s.eps_rel * ptol_p
        tol_d = s.eps_abs + s.eps_rel * dtol_p
        sign_ok = _all(jnp.where(lower & ~eq, oy <= tol_d, True)) & _all(
            jnp.where(upper & ~eq, oy >= -tol_d, True))
        finite = _all(_fin(ox)) & _all(_fin(oy))
        acc = (finite & sign_ok & (prim_p <= jnp.maximum(prim, tol_p))
               & (dual_p <= jnp.maximum(dual, tol_d)))
        pick = lambda a, b_: tuple(jnp.where(acc, u, v) for u, v in zip(a, b_, strict=True))  # noqa: E731
        nx = jnp.where(_fin(px), px, zero)
        return _Round(r.k + 1, r.done, jnp.where(lower, one, zero), jnp.where(upper, one, zero),
                      Lp, rhs0, act, b, acc, conv,
                      (nx, _mv(As, nx), jnp.where(_fin(py), py, zero)),
                      pick((ox, oz, oy), r.out), pick((prim_p, dual_p, ptol_p, dtol_p), r.res),
                      r.polished | acc)

    def one_round(r: _Round) -> _Round:
        lower, upper = active_set(r)
        same = ((r.k > 0) & _all(jnp.where(lower, one, zero) == r.lower)
                & _all(jnp.where(upper, one, zero) == r.upper))
        factors = lax.cond(same, lambda: (r.Lp, r.rhs0, r.act, r.b),
                           lambda: factor(lower, upper))
        # (branch outputs are the carry's own values: Pallas's Triton lowering cannot yield a
        # constant out of a branch)
        stop = same & r.acc & r.conv
        return lax.cond(stop, lambda r: r, lambda r: run(r, lower, upper, factors),
                        r)._replace(done=stop)

    r = _Round(jnp.zeros((), jnp.int32), false, jnp.zeros_like(ls), jnp.zeros_like(ls),
               jnp.where(eye, one, zero), jnp.zeros_like(qs), jnp.zeros_like(ls),
               jnp.zeros_like(ls), false, false, cand, out, res, false)
    if early_stop:
        r = _until(s.polish_rounds, lambda r: r.done, one_round, r)
    else:
        for _ in range(s.polish_rounds):
            lower, upper = active_set(r)
            r = run(r, lower, upper, factor(lower, upper))
    return (*r.out, *r.res, r.polished, r.k)


def _until(n: int, done, body, init):
    """Up to ``n`` applications of ``body`` to ``init``, none once ``done(carry)``: a
    fixed-length ``fori_loop`` whose body a ``cond`` skips (scf.for + scf.if), not a
    ``while_loop``, whose scf.while aborted Triton's compiler (module docstring)."""
    return lax.fori_loop(0, n, lambda _, v: lax.cond(done(v), lambda v: v, body, v), init)


def _pack(prim, dual, status, polished, rounds, dtype):
    i = lax.broadcasted_iota(jnp.int32, (_INFO,), 0)
    return jnp.where(i == 0, prim, jnp.where(i == 1, dual, jnp.where(i == 2, status, jnp.where(
        i == 3, polished, jnp.where(i == 4, rounds, 0.0))))).astype(dtype)


# --------------------------------------------------------------------------------------------
# entry point


def _pad_problem(qp: qpmod.QP, warm: qpmod.QPState | None):
    P, q, A, l, u = qpmod._cast(qp)  # (raises unless qp is one problem)
    n, m = q.shape[0], l.shape[0]
    if n == 0 or m == 0:
        raise ValueError(f"one QP per call with n, m >= 1, got n = {n}, m = {m}")
    dtype = q.dtype
    x0, z0, y0 = qpmod._warm_arrays(warm, n, m, dtype)
    N, M = kkt.block_size(n), kkt.block_size(m)
    Pp = jnp.eye(N, dtype=dtype).at[:n, :n].set(P)
    Ap = jnp.zeros((M, N), dtype).at[:m, :n].set(A)
    vec = lambda v, k, fill=0.0: jnp.full(k, fill, dtype).at[:v.shape[0]].set(v)  # noqa: E731
    args = (Pp, vec(q, N), Ap, vec(l, M, -jnp.inf), vec(u, M, jnp.inf), vec(x0, N), vec(z0, M),
            vec(y0, M))
    return args, n, m, dtype


def _run(settings: qpmod.ADMMSettings, impl: str, num_warps: int, early_stop: bool,
         qp: qpmod.QP, warm: qpmod.QPState | None) -> tuple[qpmod.QPSolution, jax.Array]:
    """The kernel (or its plain-JAX body) on one QP: the solution and the polish rounds run."""
    args, n, m, dtype = _pad_problem(qp, warm)
    N, M = args[1].shape[0], args[3].shape[0]
    body = functools.partial(_solve_padded, n=n, m=m, s=settings, early_stop=early_stop)
    if impl == "xla":
        x, z, y, prim, dual, status, polished, rounds = body(*args)
    else:
        from jax.experimental import pallas as pl

        def kernel(P, q, A, l, u, x0, z0, y0, x_o, z_o, y_o, info_o):
            x, z, y, *scalars = body(P[...], q[...], A[...], l[...], u[...], x0[...], z0[...],
                                     y0[...])
            x_o[...], z_o[...], y_o[...] = x, z, y
            info_o[...] = _pack(*scalars, dtype)

        params = {}
        if impl == "pallas":
            from jax.experimental.pallas import triton as plt

            params = dict(compiler_params=plt.CompilerParams(num_warps=num_warps))
        vec = lambda k: jax.ShapeDtypeStruct((k,), dtype)  # noqa: E731
        call = pl.pallas_call(kernel, out_shape=(vec(N), vec(M), vec(M), vec(_INFO)),
                              interpret=impl == "interpret", **params)
        x, z, y, info = call(*args)
        prim, dual, status, polished, rounds = info[0], info[1], info[2], info[3], info[4]
    sol = qpmod.QPSolution(x[:n], z[:m], y[:m], prim, dual, status.astype(jnp.int32),
                           polished > 0.5)
    return sol, jnp.asarray(rounds).astype(jnp.int32)


def _solve_fwd_only(settings, impl, num_warps, early_stop, qp, warm) -> qpmod.QPSolution:
    return _run(settings, impl, num_warps, early_stop, qp, warm)[0]


def _fwd(settings, impl, num_warps, early_stop, qp, warm):
    sol = _solve_fwd_only(settings, impl, num_warps, early_stop, qp, warm)
    return sol, (qp, sol, warm)


def _bwd(settings, impl, num_warps, early_stop, res, g):
    return qpmod._solve_implicit_bwd(settings, res, g)


_solve = jax.custom_vjp(_solve_fwd_only, nondiff_argnums=(0, 1, 2, 3))
_solve.defvjp(_fwd, _bwd)


_DEFAULT = qpmod.ADMMSettings()


def solve(qp: qpmod.QP, settings: qpmod.ADMMSettings = _DEFAULT,
          warm: qpmod.QPState | None = None, impl: str = "auto",
          num_warps: int = _NUM_WARPS, early_stop: bool = True) -> qpmod.QPSolution:
    """:func:`hqp_jax.qp.solve` as one fused kernel (same arguments, same result record).

    Args:
        qp: :class:`~hqp_jax.qp.QP`, ``P`` (n, n), ``q`` (n,), ``A`` (m, n), ``l``, ``u`` (m,):
            one problem (``vmap`` for batches: one kernel program per problem).
        settings: static :class:`~hqp_jax.qp.ADMMSettings` (``grad`` is ignored: implicit).
        warm: optional :class:`~hqp_jax.qp.QPState` warm start.
        impl: static, ``"auto"`` | ``"pallas"`` | ``"interpret"`` | ``"xla"`` (module docstring).
        num_warps: static, Triton warps per program (``"pallas"`` only).
        early_stop: static. ``True`` (default): the polish's per-QP early stops
            (:func:`_polish`; 2.1× the fixed rounds' QPs/s on the cascade's rHQP level 1
            on an H200). ``False``: the fixed rounds of ``qp.solve``; the two differ by round-off.

    Returns:
        :class:`~hqp_jax.qp.QPSolution`, unscaled, OSQP's infinity-norm residuals.
    """
    impl = _check(impl, num_warps, early_stop)
    return _solve(settings, impl, num_warps, early_stop, qp, warm)


def _check(impl, num_warps, early_stop) -> str:
    impl = resolve(impl)
    if not (isinstance(num_warps, int) and num_warps >= 1):
        raise ValueError(f"num_warps must be a positive int, got {num_warps!r}")
    if not isinstance(early_stop, bool):
        raise ValueError(f"early_stop must be a bool, got {early_stop!r}")
    return impl


def polish_rounds_run(qp: qpmod.QP, settings: qpmod.ADMMSettings = _DEFAULT,
                      warm: qpmod.QPState | None = None, impl: str = "auto",
                      num_warps: int = _NUM_WARPS, early_stop: bool = True) -> jax.Array:
    """The polish rounds :func:`solve` runs on ``qp`` with the same arguments: () int32 in
    ``[0, settings.polish_rounds]`` (0 when the polish is off or the input is not finite).
    A diagnostic of the early stop (``vmap`` for batches; not differentiable)."""
    impl = _check(impl, num_warps, early_stop)
    return _run(settings, impl, num_warps, early_stop, qp, warm)[1]
