"""The fast path's regularized KKT solve: ``K_r w = r + p`` then ``w ← w + K_r⁻¹ (r − K₀ w)``.

:func:`hqp_jax.qp.active_set_solve` holds a guessed active set at its bounds and solves the
equality-constrained QP through the KKT matrix of size N = n + k (n variables, k held-row
slots)::

    K₀ = [[P, Awᵀ], [Aw, −(1 − a)]],      K_r = K₀ + diag(δ·1ₙ, −δ·a)

with ``a`` the 0/1 slot mask and δ > 0 the regularization. K_r is *quasi-definite* (its leading
block ``P + δI`` is positive definite, its trailing block ``−diag((1 − a) + δ a)`` negative
definite), so it factors without row exchanges in any symmetric order (Vanderbei 1995), and
the refinement steps against the unregularized K₀ remove δ's bias.

Two ways to solve it, the same answer to round-off:

* ``"lu"`` — ``jax.scipy.linalg.lu_factor`` / ``lu_solve`` (partial pivoting): LAPACK on the
  CPU, cuBLAS/cuSOLVER batched kernels on a GPU, where they were the biggest part of a batched
  control step (a 45×45 factor-and-solve: 135 ns per env on an H100 at batch 16 384, three per
  step, plus the refinement solves).
* ``"sweep"`` — the explicit inverse by Gauss–Jordan sweeps with diagonal pivoting (each sweep
  on the largest remaining |diagonal|: a symmetric order, valid for quasi-definite K_r), then
  every solve is a matrix–vector product. Indices decoupled from the rest (empty held-row
  slots, reduced variables beyond the level's null-space dimension) are inverted in closed
  form and skipped, so a level sweeps only its d + h coupled indices (a counted loop with a
  dynamic trip count; :func:`_sweep_inverse`). On a GPU it runs
  as one Pallas (Triton) kernel per batch, one env per program with its N×N block (N padded to
  a power of two) in registers; elsewhere as plain JAX (the same arithmetic, used by the CPU
  tests as the kernel's reference).

XLA assembles and pads ``K₀`` (one fusion per level, 3.8 and 7.4 ns per env-step at levels 1
and 2 on an H100 at 16 384 envs). Two kernel variants measured slower or no faster (session
38, not kept): assembling ``K₀`` inside the kernel from ``(P, Aw, a)`` by masked index loads
(:mod:`hqp_jax.padded`) made the kernel 36.5 instead of 14.4 ns at level 1; the symmetric
sweep operator (one column reduction per sweep instead of three) ran within Gauss–Jordan's
spread on an H200.

``method="auto"`` picks ``"sweep"`` on a GPU and ``"lu"`` elsewhere. Forward only: the
cascade differentiates its level solves through their own implicit VJP.

Measured (one NVIDIA H100, float32, batch 16 384, ``python scripts/profile_step.py --batch
16384 --repeats 3 --variants ipm-compact-cap99,ipm-compact,ipm-compact-sweep,
ipm-compact-cap8-sweep``, 2026-12-14): the kernel lowers through Triton; one active-set level
step at capacity 15 costs 66 ns per env with the sweep vs 103 ns with LU, and the whole
cascade 383 vs 503 ns per env per step; every variant certified the fast path on all 16 384
profiled states, and a 100-step rollout with the sweep refused it in 0.007 % of env-steps.
(On random, uncertified guesses the two solves differ by 7e-6 median, 1.2e-3 max relative in
float32.) Hence ``"auto"`` is :class:`hqp_jax.cascade.CascadeConfig`'s default. The CPU tests
run the kernel in Pallas's interpret mode (``tests/test_kkt.py``: the same residuals as LU in
float64 and float32).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

METHODS = ("auto", "lu", "sweep", "fused")  # "fused": the whole active-set step in one
# kernel (hqp_jax.active_set_kernel, dispatched by hqp_jax.qp.active_set_solve), not a solve here


def resolve(method: str) -> str:
    """``"auto"`` → ``"sweep"`` on a GPU backend, ``"lu"`` otherwise; others unchanged."""
    if method not in METHODS:
        raise ValueError(f"KKT method must be one of {METHODS}, got {method!r}")
    if method == "auto":
        return "sweep" if jax.default_backend() == "gpu" else "lu"
    return method


def solve(K0: jax.Array, reg: jax.Array, rhs: jax.Array, pull: jax.Array, refine: int,
          method: str = "lu") -> jax.Array:
    """Solve ``(K0 + diag(reg)) w = rhs + pull``, then refine ``refine`` times against K0.

    Args:
        K0: (N, N) the unregularized KKT matrix.
        reg: (N,) the regularization added to its diagonal (K_r must be quasi-definite for
            ``"sweep"``: positive on the leading block, negative on the trailing one).
        rhs: (N,) right-hand side; ``pull``: (N,) added to it for the first solve only (the
            regularization's centre, δ·x_ref).
        refine: static number of refinement steps ``w ← w + K_r⁻¹ (rhs − K0 w)``.
        method: ``"lu"`` | ``"sweep"`` | ``"auto"`` (see the module docstring).

    Returns:
        w: (N,).
    """
    method = resolve(method)
    if method == "fused":
        raise ValueError("kkt method 'fused' is the whole active-set step: call "
                         "hqp_jax.qp.active_set_solve(..., kkt_method='fused')")
    if method == "lu":
        lu = jax.scipy.linalg.lu_factor(K0 + jnp.diag(reg))
        w = jax.scipy.linalg.lu_solve(lu, rhs + pull)
        for _ in range(refine):
            w = w + jax.scipy.linalg.lu_solve(lu, rhs - K0 @ w)
        return w
    if jax.default_backend() == "gpu":
        return sweep_pallas(K0, reg, rhs, pull, refine)
    return sweep_jax(K0, reg, rhs, pull, refine)


def _sweep_inverse(a: jax.Array, n: int, skip_decoupled: bool = True) -> jax.Array:
    """``n`` Gauss–Jordan sweeps of ``a`` (N, N), each on the largest remaining |diagonal| of
    the first ``n`` indices: for a matrix whose trailing N − n block is the identity and
    decoupled (the padding), the result is ``a⁻¹``. Valid without row exchanges for a
    quasi-definite or a positive definite ``a``. Written with masks only (no dynamic
    indexing), so the same code lowers to a Triton kernel; the sweeps run in one counted
    ``lax.fori_loop`` (``scf.for`` in Triton).

    ``skip_decoupled`` (the default; ``False`` only as the tests' reference): an index whose
    row and column are zero off the diagonal is swept in closed form first (its sweep only
    replaces ``a_kk`` by ``1/a_kk``, and it commutes with every other sweep: its zeros stay
    zero), and the loop runs only the remaining sweeps, a dynamic trip count. In the
    cascade's KKT systems those are the empty held-row slots and the reduced variables
    beyond the level's null-space dimension (exact zeros of ``Z``), so a level with ``d``
    free directions and ``h`` held rows sweeps ``d + h`` times, not ``n + capacity``: on the
    rhqp robot ~18, ~4 and ~0 of 30 for levels 1, 2 and the regularization."""
    N = a.shape[0]
    rows = jax.lax.broadcasted_iota(jnp.int32, (N, N), 0)
    cols = jax.lax.broadcasted_iota(jnp.int32, (N, N), 1)
    idx = jax.lax.broadcasted_iota(jnp.int32, (N,), 0)
    done = (idx >= n).astype(jnp.int32)  # the padding is never swept (0/1: a loop carry)

    def sweep(_, carry):
        a, done = carry
        # Diagonal pivoting: the largest |diagonal| not yet swept (any symmetric order works
        # for a quasi-definite matrix; this one keeps the growth down).
        diag = jnp.sum(jnp.where(rows == cols, a, 0.0), axis=1)
        cand = jnp.where(done > 0, -1.0, jnp.abs(diag))
        k = jnp.min(jnp.where(cand == jnp.max(cand), idx, N))
        done = jnp.where(idx == k, 1, done)
        row = jnp.sum(jnp.where(rows == k, a, 0.0), axis=0)  # a[k, :]
        col = jnp.sum(jnp.where(cols == k, a, 0.0), axis=1)  # a[:, k]
        inv = 1.0 / jnp.sum(jnp.where(idx == k, row, 0.0))
        a = a - (col * inv)[:, None] * row[None, :]
        a = jnp.where(rows == k, (row * inv)[None, :], a)
        a = jnp.where(cols == k, -(col * inv)[:, None], a)
        a = jnp.where((rows == k) & (cols == k), inv, a)
        return a, done

    if skip_decoupled:
        off = jnp.abs(jnp.where(rows == cols, 0.0, a))
        dec = (jnp.sum(off, axis=1) == 0) & (jnp.sum(off, axis=0) == 0) & (done == 0)
        diag = jnp.sum(jnp.where(rows == cols, a, 0.0), axis=1)
        inv = 1.0 / jnp.where(dec, diag, 1.0)
        a = jnp.where((rows == cols) & dec[None, :], inv[None, :], a)
        done = jnp.where(dec, 1, done)
        return jax.lax.fori_loop(0, n - jnp.sum(dec.astype(jnp.int32)), sweep, (a, done))[0]
    return jax.lax.fori_loop(0, n, sweep, (a, done))[0]


def _sweep_solve(K0, reg, rhs, pull, refine, n, skip_decoupled: bool = True):
    N = K0.shape[0]
    eye = jax.lax.broadcasted_iota(jnp.int32, (N, N), 0) == jax.lax.broadcasted_iota(
        jnp.int32, (N, N), 1)
    Kinv = _sweep_inverse(K0 + jnp.where(eye, reg[None, :], 0.0), n, skip_decoupled)
    w = jnp.sum(Kinv * (rhs + pull)[None, :], axis=1)
    for _ in range(refine):
        res = rhs - jnp.sum(K0 * w[None, :], axis=1)
        w = w + jnp.sum(Kinv * res[None, :], axis=1)
    return w


def sweep_jax(K0, reg, rhs, pull, refine: int) -> jax.Array:
    """``"sweep"`` in plain JAX (no padding; the reference of :func:`sweep_pallas`)."""
    return _sweep_solve(K0, reg, rhs, pull, refine, K0.shape[0])


def block_size(n: int) -> int:
    """A Triton block's side for ``n`` entries: the next power of two, at least 16."""
    return max(16, 1 << (n - 1).bit_length())


def _pad(K0, reg, rhs, pull):
    n = K0.shape[0]
    N = block_size(n)  # Triton blocks: powers of two
    if N == n:
        return n, K0, reg, rhs, pull
    K = jnp.eye(N, dtype=K0.dtype).at[:n, :n].set(K0)
    pad = lambda v: jnp.zeros(N, v.dtype).at[:n].set(v)  # noqa: E731
    return n, K, pad(reg), pad(rhs), pad(pull)


def sweep_pallas(K0, reg, rhs, pull, refine: int, interpret: bool = False) -> jax.Array:
    """``"sweep"`` as one Pallas kernel (one program per env under ``vmap``)."""
    from jax.experimental import pallas as pl

    n, K, d, r, p = _pad(K0, reg, rhs, pull)
    N = K.shape[0]

    def kernel(k_ref, d_ref, r_ref, p_ref, w_ref):
        w_ref[...] = _sweep_solve(k_ref[...], d_ref[...], r_ref[...], p_ref[...], refine, n)

    params = {}
    if not interpret:
        from jax.experimental.pallas import triton as plt

        params = dict(compiler_params=plt.CompilerParams(num_warps=_NUM_WARPS))
    call = pl.pallas_call(kernel, out_shape=jax.ShapeDtypeStruct((N,), K.dtype),
                          interpret=interpret, **params)
    return call(K, d, r, p)[:n]


_NUM_WARPS = 1  # one warp per env: the 32×32 block is 32 registers per thread
