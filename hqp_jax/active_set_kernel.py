r"""The cascade's warm active-set step as one fused Pallas (Triton) GPU kernel.

:func:`hqp_jax.qp.active_set_solve` with ``capacity`` and ``kkt_method="sweep"`` is, on a GPU,
a chain of batched XLA kernels around one Pallas kernel: the held rows' gather, the KKT
matrix's assembly, the sweep solve (:func:`hqp_jax.kkt.sweep_pallas`), the multipliers'
scatter and the certificate's products and reductions, each reading and writing the batch
from and to device memory. :func:`solve` computes **the same thing** in one kernel, one
program per env under ``vmap``, everything in registers:

* the guess (rows in ``lower`` / ``upper`` and every equality row, each held at its bound)
  and its right-hand side ``b``, as :func:`hqp_jax.qp.active_set_solve`;
* the held rows, in order, gathered into ``capacity`` slots by their rank
  ``r_i = Σ_{k<i} held_k`` (a masked sum, no dynamic indexing): slot ``j`` holds the row with
  ``held_i ∧ r_i = j``; a guess holding more than ``capacity`` rows is not certified;
* the KKT matrix ``K₀ = [[P, A_cᵀ], [A_c, −(1 − a)]]`` (n + capacity, padded to a power of
  two) regularized by ``diag(δ·1, −δ·a)``, inverted by Gauss–Jordan sweeps with diagonal
  pivoting (:func:`hqp_jax.kkt._sweep_inverse`: valid for the quasi-definite ``K_r``), the
  solve ``w = K_r⁻¹ (r + p)`` refined ``refine`` times against ``K₀``;
* the multipliers scattered back to their rows and the certificate (all rows satisfied,
  dual residual and multiplier signs to ``1e-9`` relative in float64, ``1e-4`` in float32).

Same arguments, results ``(x, y, certified)`` and certificate as
:func:`hqp_jax.qp.active_set_solve`; the arithmetic is that of ``kkt_method="sweep"`` (to
round-off: sums are reduced in a different order). Forward only, like the sweep kernel: the
cascade differentiates its level solves through their own implicit VJP.

``impl``: as :mod:`hqp_jax.qp_kernel`'s — ``"pallas"`` (GPU), ``"interpret"`` (the kernel in
Pallas's interpret mode, any backend: what the CPU tests run), ``"xla"`` (its body as plain
JAX ops), ``"auto"`` (``"pallas"`` on a GPU, ``"xla"`` elsewhere).

Measured (float32, 16 384 envs, 2026-12-15): no faster than the sweep it replaces — one level
step 78.1 vs 70.9 ns/env and the whole cascade 355.3 vs 354.1 ns/env on an H100, rollouts
1.38 vs 1.48 × 10⁶ steps/s on an H200, all at this kernel's default 2 warps per program (the
sweep runs 1; a 1-warp comparison is in ``scripts/profile_step.py``, not yet run on a GPU) — so
``CascadeConfig(kkt="auto")`` keeps the sweep and this kernel is opt-in (``kkt="fused"``).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax import lax

from hqp_jax import kkt
from hqp_jax import qp as qpmod
from hqp_jax.qp_kernel import IMPLS, _all, _fin, _mtv, _mv, _norm, resolve

__all__ = ["IMPLS", "resolve", "solve"]

_NUM_WARPS = 2  # the (n + capacity)-square block: 32 × 32 at the cascade's capacity 15


def _step(P, q, A, l, u, lower, upper, x_ref, *, n: int, m: int, cap: int, refine: int,
          delta: float):
    """One padded env: ``P`` (K, K) with the (n, n) problem top-left, ``A`` (M, K) with the
    (m, n) rows top-left, ``l``, ``u``, ``lower``, ``upper`` (M,) (0/1 floats for the masks),
    ``q``, ``x_ref`` (K,); K = pow2(n + cap). Returns ``w`` (K,): x in ``w[:n]``, and ``y``
    (M,), ``ok`` () as 0/1."""
    K, M = P.shape[0], A.shape[0]
    dtype = P.dtype
    f64 = jnp.finfo(dtype).bits >= 64
    tol = 1e-9 if f64 else 1e-4
    rK = lax.broadcasted_iota(jnp.int32, (K, K), 0)
    cK = lax.broadcasted_iota(jnp.int32, (K, K), 1)
    iK = lax.broadcasted_iota(jnp.int32, (K,), 0)
    iM = lax.broadcasted_iota(jnp.int32, (M,), 0)
    rM = lax.broadcasted_iota(jnp.int32, (M, M), 0)
    cM = lax.broadcasted_iota(jnp.int32, (M, M), 1)
    var = iK < n

    l_fin, u_fin = l > -qpmod.INF_BOUND, u < qpmod.INF_BOUND
    eq = (l == u) & l_fin & u_fin
    lo = ((lower > 0.5) | eq) & l_fin
    up = (upper > 0.5) & u_fin & ~lo
    held = (lo | up) & (iM < m)
    b = jnp.where(lo, jnp.where(l_fin, l, 0.0), jnp.where(up, jnp.where(u_fin, u, 0.0), 0.0))
    scale = jnp.maximum(1.0, jnp.maximum(jnp.max(jnp.max(jnp.abs(P), axis=1)),
                                         jnp.max(jnp.max(jnp.abs(A), axis=1))))
    reg = (delta if f64 else max(delta, 1e-6)) * scale
    hf = jnp.where(held, 1.0, 0.0).astype(dtype)
    rank = jnp.sum(jnp.where(cM < rM, hf[None, :], 0.0), axis=1)  # held rows before row i
    fits = jnp.sum(hf) <= cap

    # assemble K0 slot by slot: row n + j is the held row of rank j (or empty)
    def put(j, st):
        K0, rhs, act = st
        sel = held & (rank == j)
        row = jnp.sum(jnp.where(sel[:, None], A, 0.0), axis=0)  # (K,), zero beyond n
        used = jnp.sum(jnp.where(sel, hf, 0.0))  # 1 if slot j is used
        K0 = jnp.where(rK == n + j, row[None, :], K0)
        K0 = jnp.where(cK == n + j, row[:, None], K0)
        K0 = jnp.where((rK == n + j) & (cK == n + j), used - 1.0, K0)  # −(1 − a_j)
        rhs = jnp.where(iK == n + j, jnp.sum(jnp.where(sel, b, 0.0)), rhs)
        return K0, rhs, jnp.where(iK == n + j, used, act)

    eye = rK == cK
    K0 = jnp.where((rK < n) & (cK < n), P, jnp.where(eye & (rK >= n + cap), 1.0, 0.0))
    rhs = jnp.where(var, -q, 0.0)
    K0, rhs, act = lax.fori_loop(0, cap, put, (K0, rhs, jnp.zeros(K, dtype)))
    d = jnp.where(var, reg, jnp.where(iK < n + cap, -reg * act, 0.0))
    pull = jnp.where(var, reg * x_ref, 0.0)
    # the padding (K0 = I there, d = rhs = 0) keeps w = 0
    w = kkt._sweep_solve(K0, d, rhs, pull, refine, n + cap)
    x = jnp.where(var, w, 0.0)

    # scatter the slots' multipliers back to their rows
    def take(j, y):
        yj = jnp.sum(jnp.where(iK == n + j, act * w, 0.0))
        return jnp.where(held & (rank == j), yj, y)

    y = lax.fori_loop(0, cap, take, jnp.zeros(M, dtype))

    # the certificate (qp.active_set_solve)
    Ax = _mv(A, x)
    rs = 1.0 + jnp.maximum(jnp.max(jnp.abs(jnp.where(l_fin, l, 0.0))),
                           jnp.max(jnp.abs(jnp.where(u_fin, u, 0.0))))
    feas = (Ax >= jnp.where(l_fin, l, -jnp.inf) - tol * rs) & (
        Ax <= jnp.where(u_fin, u, jnp.inf) + tol * rs)
    grad = _mv(P, x) + q
    dual = _norm(grad + _mtv(A, y))
    dscale = 1.0 + jnp.maximum(jnp.max(jnp.abs(grad)), jnp.max(jnp.abs(q)))
    signs = jnp.where(lo & ~eq, y <= tol * dscale, True) & jnp.where(up & ~eq,
                                                                     y >= -tol * dscale, True)
    finite = _all(_fin(x)) & _all(_fin(y))
    ok = finite & _all(feas | (iM >= m)) & _all(signs) & (dual <= tol * dscale) & fits
    return (jnp.where(finite, x, 0.0), jnp.where(finite, y, 0.0),
            ok.astype(dtype))  # not where(ok, 1.0, 0.0): tests/triton_verify.py


def solve(qp: qpmod.QP, lower: jax.Array, upper: jax.Array, refine: int | None = None,
          delta: float = 1e-10, x_ref: jax.Array | None = None, capacity: int | None = None,
          impl: str = "auto", num_warps: int = _NUM_WARPS):
    """:func:`hqp_jax.qp.active_set_solve` (``kkt_method="sweep"``) as one fused kernel.

    Args:
        qp, lower, upper, refine, delta, x_ref: as :func:`hqp_jax.qp.active_set_solve`.
        capacity: static; held-row slots of the KKT system (default and at most ``m``; the
            cascade passes ``n``).
        impl: static, ``"auto"`` | ``"pallas"`` | ``"interpret"`` | ``"xla"`` (module
            docstring).
        num_warps: static, Triton warps per program (``"pallas"`` only).

    Returns:
        (x, y, certified): the candidate (n,), its multipliers (m,) in OSQP's sign
        convention, and whether it is a KKT point of the full problem.
    """
    impl = resolve(impl)
    qpmod._one_qp(qp, lower, upper)  # one problem per call (vmap for batches), else raise
    P, q, A, l, u = qpmod._cast(qp)
    dtype = q.dtype
    n, m = q.shape[0], l.shape[0]
    f64 = jnp.finfo(dtype).bits >= 64
    refine = (1 if f64 else 3) if refine is None else refine
    cap = m if capacity is None else min(int(capacity), m)
    Kd, Md = kkt.block_size(n + cap), kkt.block_size(m)
    Pp = jnp.zeros((Kd, Kd), dtype).at[:n, :n].set(P)
    Ap = jnp.zeros((Md, Kd), dtype).at[:m, :n].set(A)
    vec = lambda v, k, fill=0.0: jnp.full(k, fill, dtype).at[:v.shape[0]].set(  # noqa: E731
        jnp.asarray(v, dtype))
    xr = jnp.zeros(n, dtype) if x_ref is None else x_ref
    args = (Pp, vec(q, Kd), Ap, vec(l, Md, -jnp.inf), vec(u, Md, jnp.inf),
            vec(jnp.asarray(lower, dtype), Md), vec(jnp.asarray(upper, dtype), Md),
            vec(xr, Kd))
    body = functools.partial(_step, n=n, m=m, cap=cap, refine=refine, delta=delta)
    if impl == "xla":
        x, y, ok = body(*args)
    else:
        from jax.experimental import pallas as pl

        def kernel(P, q, A, l, u, lo, up, xr, x_o, y_o, ok_o):
            x, y, ok = body(P[...], q[...], A[...], l[...], u[...], lo[...], up[...], xr[...])
            x_o[...], y_o[...] = x, y
            ok_o[...] = jnp.where(lax.broadcasted_iota(jnp.int32, (16,), 0) == 0, ok,
                                  0.0).astype(dtype)

        params = {}
        if impl == "pallas":
            from jax.experimental.pallas import triton as plt

            params = dict(compiler_params=plt.CompilerParams(num_warps=num_warps))
        out = (jax.ShapeDtypeStruct((Kd,), dtype), jax.ShapeDtypeStruct((Md,), dtype),
               jax.ShapeDtypeStruct((16,), dtype))
        x, y, ok = pl.pallas_call(kernel, out_shape=out, interpret=impl == "interpret",
                                  **params)(*args)
        ok = ok[0]
    return x[:n], y[:m], ok > 0.5
