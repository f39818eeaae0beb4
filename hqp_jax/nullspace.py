"""Orthonormal null-space bases of the cascade's pinned rows, with a derivative.

Level k of the cascade optimizes over ``x = x_{k−1} + Z z`` where the columns of ``Z`` span the
null space of every row the higher levels pinned (:mod:`hqp_jax.cascade`). Rows are normalized
first (zero rows stay zero), so a row's scale never decides the rank. ``Z`` has the fixed shape
``(n, n)``: its first ``d`` columns are an orthonormal basis of the null space, the others zero,
with ``d`` decided by a threshold on squared singular values (``rank_tol``).

Two methods, the same subspace to round-off where the rank is clear:

* ``"eigh"`` — diagonalize the Gram matrix ``G = R̂ᵀR̂`` and keep the eigenvectors with
  ``λ ≤ rank_tol · max(1, λ_max)``. One LAPACK ``syevd`` on the CPU (~15 µs at 15 × 15 in an
  XLA profile of the real-time step; 18 µs with the row normalization in a compiled loop); on a
  GPU a batched Jacobi ``eigh`` that cost 82 ns per env on an H100 at batch 16 384, twice per
  control step — the largest part of the batched cascade after the KKT solves.
* ``"gram_schmidt"`` — a rank-revealing, row-pivoted Gram–Schmidt: ``n`` steps, each taking the
  row with the largest residual ‖r̂_i‖², accepting it as the next row-space direction ``q_t`` if
  that residual² exceeds ``rank_tol`` (rows are unit-norm, so this is relative to the largest
  row), re-orthogonalizing it against the earlier ``q`` (Gram–Schmidt twice), and projecting it
  out of every row. The complement is built the same way from the coordinate vectors ``e_j``
  (pivoted on the largest residual, re-orthogonalized against the row space and the earlier
  columns), so its ``n − k`` columns are well conditioned: at step t the largest residual² is
  ≥ (n − k − t)/n. Written with masks only (no dynamic indexing), so the same code lowers to
  one Pallas (Triton) kernel per batch on a GPU, one env per program; elsewhere it runs as plain
  JAX (the kernel's reference in the CPU tests, interpret mode). With ``native`` on the CPU
  it is one C++ kernel (:func:`hqp_jax.native.gram_schmidt`: the same row phase, the
  complement completed by Householder reflections of the accepted directions): 4–7 µs per
  15-wide basis of 12–27 rows vs eigh's 18 µs inside a compiled loop (Xeon dev box).

The Gram–Schmidt loops run only the steps that can do work (dynamic trip counts, counted
loops): the row phase min(n − k₀, r), the complement n − k. And the cascade's pins only grow
from level to level, so :func:`extend_null_basis` continues a level's Gram–Schmidt from the
previous level's accepted directions (:class:`RowBasis`) and reduces only the rows it adds:
the rhqp regularization level's 87 pinned rows become 45 new ones and ~3 row steps.

The thresholds differ slightly in meaning: a pivoted residual brackets the next singular value
within modest factors, so near a rank change the two methods may decide differently (both are
valid bases of a subspace of that rank; the cascade's result is the same where the rank is
clear). ``method="auto"`` picks ``"gram_schmidt"`` on a GPU and with the native CPU kernels (the
real-time path), ``"eigh"`` elsewhere (in plain XLA:CPU the 2n loop steps cost more than one
LAPACK call).

Measured on one NVIDIA H100 (float32, batch 16 384, ``python scripts/profile_step.py --batch
16384 --repeats 3 --variants ipm-compact-eigh,ipm-compact-gs``, 2026-12-14): one 57 × 15 basis
74 ns per env with ``eigh``, 37 ns with the Pallas kernel; the certified cascade 408 → 348 ns
per env per step (fast path certified on all 16 384 states either way); a 100-step controlled
rollout 1.45 → 1.58 × 10⁶ env-steps/s (``scripts/bench_gpu.py --null-space``, same machine).

Derivative (custom JVP, both methods): a basis of a subspace is defined only up to a rotation
within it, and everything downstream (``x = x₀ + Z z``) is invariant to that rotation, so any
derivative consistent with the moving subspace is right. ``eigh``'s own derivative divides by
the (zero) gaps between the null-space eigenvalues, so the rule is instead the derivative of the
null-space projector at constant rank applied to Z: ``dZ = −R̂⁺ dR̂ Z``. It keeps ``Zᵀ dZ = 0``
and ``d(R̂ Z) = 0`` where R̂ has full row rank. ``R̂⁺`` restricted to the kept row space is
``G⁺R̂ᵀ`` from the eigenvalues (``"eigh"``) or ``Qᵀ (B ᵀB)⁻¹ Bᵀ`` with ``Q`` the accepted
Gram–Schmidt directions and ``B = R̂ Qᵀ`` (``"gram_schmidt"``).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from hqp_jax import padded, precision

METHODS = ("auto", "eigh", "gram_schmidt")


def resolve(method: str, native: bool = False) -> str:
    """``"auto"`` → ``"gram_schmidt"`` on a GPU backend or with ``native`` (the C++ kernel
    on the CPU), ``"eigh"`` otherwise; the others unchanged."""
    if method not in METHODS:
        raise ValueError(f"null-space method must be one of {METHODS}, got {method!r}")
    if method == "auto":
        return "gram_schmidt" if native or jax.default_backend() == "gpu" else "eigh"
    return method


class RowBasis(NamedTuple):
    """The accepted row-space directions of rows already reduced, for :func:`extend_null_basis`.

    Q: (n, n) the directions as rows, the first ``sum(kept)`` orthonormal, the rest zero.
    kept: (n,) 0/1, Q's row mask.
    rows: the number of leading rows of the stack they came from (a Python int).

    Their derivative is not carried (zero tangents): :func:`extend_null_basis` differentiates
    through the whole row stack instead.
    """

    Q: jax.Array
    kept: jax.Array
    rows: int


@precision.highest
def null_basis(R: jax.Array, n_x: int, rank_tol: float, method: str = "eigh",
               native: bool = False) -> tuple[jax.Array, jax.Array]:
    """Orthonormal null-space basis of the rows ``R`` (r, n_x), fixed shape (n_x, n_x).

    Args:
        R: (r, n_x) rows to keep (any scale; zero rows are ignored).
        n_x: decision dimension (static).
        rank_tol: threshold on squared singular values of the normalized rows; raised to
            ``100 ε`` of the dtype (in float32 the numerically-zero ones sit far above the
            float64-sized default).
        method: ``"eigh"`` | ``"gram_schmidt"`` | ``"auto"`` (module docstring).
        native: on the CPU, run the Gram–Schmidt as the C++ kernel of
            :func:`hqp_jax.native.gram_schmidt` (and let ``"auto"`` pick it).

    Returns:
        Z: (n_x, n_x), first ``d`` columns an orthonormal null-space basis, the rest zero.
        d: () int32, the null-space dimension.
    """
    Z, d, _ = extend_null_basis(R, n_x, rank_tol, method, native)
    return Z, d


@precision.highest
def extend_null_basis(R: jax.Array, n_x: int, rank_tol: float, method: str = "eigh",
                      native: bool = False, prior: RowBasis | None = None
                      ) -> tuple[jax.Array, jax.Array, RowBasis | None]:
    """:func:`null_basis` of ``R``, continuing from the :class:`RowBasis` of its first rows.

    The cascade's pins grow level by level: the regularization level keeps every row level 2
    kept plus level 2's own. With ``prior`` (the basis :func:`extend_null_basis` returned for
    ``R[:prior.rows]``) the plain and Pallas Gram–Schmidt reduce only the new rows: they are
    projected off the prior directions first, inside the kernel (twice, ``R̂ − (R̂ Qᵀ) Q``,
    :func:`project_off`), the coordinate candidates likewise (``I − QᵀQ``), and the row
    phase continues from the prior's count.
    The rank test is the one of a direct run (each row's residual² after removing the
    accepted directions, against ``rank_tol``, on rows normalized in the full space); only the
    pivot order differs (the prior rows first, which is the hierarchy's order), so the basis
    spans the same subspace where the rank is clear. On the 87 × 15 regularization pins of the
    15-DoF robot this runs a 45-row stack instead of an 87-row one and ~3 row steps instead of
    ~15. ``"eigh"`` and the native kernel ignore ``prior`` (and return ``None`` for it).

    Returns:
        Z, d: as :func:`null_basis`.
        basis: the :class:`RowBasis` of all of ``R`` (Gram–Schmidt), or ``None``.
    """
    method = resolve(method, native)
    if method == "gram_schmidt" and native and jax.default_backend() == "cpu":
        method = "native"
    if R.shape[0] == 0:
        basis = None
        if method == "gram_schmidt":
            basis = RowBasis(jnp.zeros((n_x, n_x), R.dtype), jnp.zeros(n_x, R.dtype), 0)
        return jnp.eye(n_x, dtype=R.dtype), jnp.asarray(n_x, jnp.int32), basis
    # ‖row‖ with a safe derivative at zero rows (the unmasked sqrt has an infinite one there).
    sq = jnp.sum(R * R, axis=1, keepdims=True)
    nonzero = sq > 0
    norms = jnp.sqrt(jnp.where(nonzero, sq, 1.0))
    Rn = jnp.where(nonzero, R / norms, 0.0)
    tol = max(rank_tol, 100.0 * float(jnp.finfo(R.dtype).eps))
    if method != "gram_schmidt" or prior is None or prior.rows == 0:
        prior_rows, prior = 0, None
    else:
        if not 0 < prior.rows <= R.shape[0]:
            raise ValueError(f"prior.rows = {prior.rows} must be in 1..{R.shape[0]}")
        prior_rows, prior = prior.rows, (jax.lax.stop_gradient(prior.Q),
                                         jax.lax.stop_gradient(prior.kept))
    Z, free, Q, kept = _basis_normalized(Rn, prior, tol, method, prior_rows)
    basis = RowBasis(Q, kept, R.shape[0]) if method == "gram_schmidt" else None
    return Z, jnp.sum(free).astype(jnp.int32), basis


def _primal(Rn, prior, rank_tol, method, prior_rows):
    """``(Z, free, Q, kept, Rpinv_op)``: Rpinv_op(v) applies ``R̂⁺`` (on the kept row space)
    to (r, ·); ``Q``, ``kept`` are ``None`` for eigh (it has no row basis to continue from)."""
    if method == "eigh":
        lam, V = jnp.linalg.eigh(Rn.T @ Rn)
        free = lam <= rank_tol * jnp.maximum(1.0, lam[-1])
        Z = V * free[None, :].astype(Rn.dtype)

        def pinv(v):
            inv = jnp.where(free, 0.0, 1.0 / jnp.where(free, 1.0, lam))  # G⁺ on the row space
            return (V * inv[None, :]) @ (V.T @ (Rn.T @ v))

        return Z, free.astype(Rn.dtype), None, None, pinv
    if method == "native":
        from hqp_jax import native

        Z, free, Q, kept = native.gram_schmidt(Rn, rank_tol)
    elif prior is None:
        Z, free, Q, kept = gram_schmidt(Rn, rank_tol)
    else:
        new = Rn[prior_rows:]
        if new.shape[0] == 0:  # nothing added: one zero row (ignored) keeps the shapes valid
            new = jnp.zeros((1, Rn.shape[1]), Rn.dtype)
        Z, free, Q, kept = gram_schmidt(new, rank_tol, prior)

    def pinv(v):
        B = Rn @ Q.T  # (r, n): the rows in the accepted directions (zero columns elsewhere)
        S = B.T @ B + jnp.diag(1.0 - kept)
        return Q.T @ jnp.linalg.solve(S, B.T @ v)

    return Z, free, Q, kept, pinv


def project_off(X: jax.Array, Q0: jax.Array) -> jax.Array:
    """The rows of ``X`` (r, n) projected off the orthonormal directions ``Q0`` (rows; zero
    rows unused), twice (Gram–Schmidt twice): ``X − (X Q0ᵀ) Q0``. Full float32 products
    (``HIGHEST``: in a Triton kernel an IEEE ``dot``, not TF32)."""
    return _off_once(_off_once(X, Q0), Q0)


def _off_once(X: jax.Array, Q0: jax.Array) -> jax.Array:
    """One pass of :func:`project_off`: ``X − (X Q0ᵀ) Q0``."""
    hi = jax.lax.Precision.HIGHEST
    return X - jnp.dot(jnp.dot(X, Q0.T, precision=hi), Q0, precision=hi)


@functools.partial(jax.custom_jvp, nondiff_argnums=(2, 3, 4))
def _basis_normalized(Rn: jax.Array, prior, rank_tol: float, method: str, prior_rows: int):
    """``(Z, free, Q, kept)`` of the normalized rows Rn (r, n); ``free`` (n,) Z's 0/1 column
    mask; ``prior`` ``(Q0, kept0)`` of ``Rn[:prior_rows]`` or ``None``."""
    return _primal(Rn, prior, rank_tol, method, prior_rows)[:4]


@_basis_normalized.defjvp
@precision.highest
def _basis_normalized_jvp(rank_tol, method, prior_rows, primals, tangents):
    (Rn, prior), (dRn, _) = primals, tangents
    Z, free, Q, kept, pinv = _primal(Rn, prior, rank_tol, method, prior_rows)
    dZ = -pinv(dRn @ Z)
    # Q's tangent is not carried (RowBasis): the next extension differentiates through the
    # full stack. free and kept are piecewise constant.
    def zero(a):
        return None if a is None else jnp.zeros_like(a)

    return (Z, free, Q, kept), (dZ, zero(free), zero(Q), zero(kept))


def gram_schmidt(Rn: jax.Array, rank_tol: float, init=None):
    """Row-pivoted, rank-revealing Gram–Schmidt of the unit (or zero) rows Rn (r, n).

    Runs as one Pallas kernel on a GPU, as plain JAX elsewhere. Both loops have the trip count
    of their work (dynamic; on a GPU one env per program, so no env waits on another's): the
    row phase min(n − k₀, r) steps, the complement ``n − k``.

    Args:
        Rn: (r, n) unit or zero rows.
        rank_tol: threshold on a pivot's residual².
        init: optional ``(Q, kept)`` to continue from (:func:`extend_null_basis`): the
            ``sum(kept)`` accepted directions ``Q`` (n, n) of earlier rows. ``Rn`` (the new
            rows) and the coordinate candidates are projected off them first
            (:func:`project_off`), inside the kernel on a GPU.

    Returns:
        Z: (n, n) null-space basis, first ``n − k`` columns orthonormal, the rest zero.
        free: (n,) 0/1, Z's column mask.
        Q: (n, n) the accepted row-space directions as rows, first ``k`` orthonormal.
        kept: (n,) 0/1, Q's row mask.
    """
    if jax.default_backend() == "gpu":
        return gram_schmidt_pallas(Rn, rank_tol, init=init)
    return _gram_schmidt(Rn, Rn.shape[1], rank_tol, init)


def _gram_schmidt(Rn: jax.Array, n: int, rank_tol: float, init=None, r: int | None = None):
    """:func:`gram_schmidt` on rows padded to (Rp, N) (zero padding, ``n`` the true width, ``r``
    the true row count; ``init`` padded to N likewise); masks only, so that it lowers to
    Triton. Returns the (N, N) / (N,) arrays."""
    Rp, N = Rn.shape
    r = Rp if r is None else r
    dt = Rn.dtype
    ridx = jax.lax.broadcasted_iota(jnp.int32, (Rp,), 0)
    rgrid = jax.lax.broadcasted_iota(jnp.int32, (Rp, N), 0)
    sq_r = jax.lax.broadcasted_iota(jnp.int32, (N, N), 0)
    sq_c = jax.lax.broadcasted_iota(jnp.int32, (N, N), 1)
    idx = jax.lax.broadcasted_iota(jnp.int32, (N,), 0)
    E = jnp.where((sq_r == sq_c) & (sq_r < n), 1.0, 0.0).astype(dt)  # candidates e_j, j < n
    if init is None:
        Q = jnp.zeros((N, N), dt)
        k = jnp.zeros((), jnp.int32)
    else:
        Q, kept = init
        k = jnp.sum(kept).astype(jnp.int32)
        # The candidates' first pass from the identity is E − QᵀQ exactly (E Qᵀ = Qᵀ: Q's
        # columns ≥ n are zero), one product instead of two; the second pass as for the rows.
        hi = jax.lax.Precision.HIGHEST
        Rn, E = project_off(Rn, Q), _off_once(E - jnp.dot(Q.T, Q, precision=hi), Q)

    def orth(v, B, axis):
        # v − Bᵀ(B v) with B's directions along ``axis`` (0: rows of B, 1: columns of B)
        if axis == 0:
            return v - jnp.sum(B * jnp.sum(B * v[None, :], axis=1)[:, None], axis=0)
        return v - jnp.sum(B * jnp.sum(B * v[:, None], axis=0)[None, :], axis=1)

    def unit(v, ok):
        s = jnp.sum(v * v)
        good = ok & (s > 0)
        return v * jnp.where(good, 1.0 / jnp.sqrt(jnp.where(good, s, 1.0)), 0.0)

    def row_step(t, carry):  # row space: pivot on the largest residual
        R, E, Q, k = carry
        nrm = jnp.sum(R * R, axis=1)
        m = jnp.max(nrm)
        i = jnp.min(jnp.where(nrm == m, ridx, Rp))
        v = jnp.sum(jnp.where(rgrid == i, R, 0.0), axis=0)
        accept = m > rank_tol
        v = unit(orth(v, Q, 0), accept)  # the second Gram–Schmidt pass
        Q = jnp.where(sq_r == k, v[None, :], Q)
        R = R - jnp.sum(R * v[None, :], axis=1)[:, None] * v[None, :]
        E = E - jnp.sum(E * v[None, :], axis=1)[:, None] * v[None, :]
        return R, E, Q, k + accept.astype(jnp.int32)

    def complement_step(t, carry):  # complement: pivot on the largest residual of e_j
        E, Z = carry
        nrm = jnp.sum(E * E, axis=1)
        m = jnp.max(nrm)
        j = jnp.min(jnp.where(nrm == m, idx, N))
        v = jnp.sum(jnp.where(sq_r == j, E, 0.0), axis=0)
        v = unit(orth(orth(v, Q, 0), Z, 1), t < n - k)
        Z = jnp.where(sq_c == t, v[:, None], Z)
        E = E - jnp.sum(E * v[None, :], axis=1)[:, None] * v[None, :]
        return E, Z

    # Loops, not unrolled (a fraction of the CPU compile time), with the trip counts of the
    # work: at most min(n − k₀, r) directions can still be accepted (k₀ those of ``init``),
    # and only n − k complement columns exist. On the rhqp cascade's level 2 that is 15 + ~3
    # steps of 2 × 15, on the regularization level continued from level 2
    # (extend_null_basis) ~3 + ~0. Both are counted loops (scf.for in Triton): an early exit
    # at the first rejected pivot would need a while loop, and Triton's compiler aborted on
    # an scf.while kernel on an H200 (2026-12-20, qp_kernel's early stop).
    _, E, Q, k = jax.lax.fori_loop(0, jnp.minimum(n - k, r), row_step, (Rn, E, Q, k))
    _, Z = jax.lax.fori_loop(0, n - k, complement_step, (E, jnp.zeros((N, N), dt)))
    free = (idx < n - k).astype(dt)
    kept = (idx < k).astype(dt)
    return Z, free, Q, kept


def kernel_rows(rows: int) -> int:
    """The kernel's block extent for ``rows`` rows (or columns): Triton blocks are powers of
    two, here at least 16."""
    return max(16, 1 << (rows - 1).bit_length())


def _num_warps(rows: int, cols: int) -> int:
    """Triton warps per program of the Gram–Schmidt kernel: ~32 values of the (rows, cols)
    row block per thread."""
    return max(1, min(8, rows * cols // 1024))


def gram_schmidt_pallas(Rn: jax.Array, rank_tol: float, interpret: bool = False, init=None):
    """:func:`gram_schmidt` as one Pallas kernel (one program per env under ``vmap``)."""
    from jax.experimental import pallas as pl

    r, n = Rn.shape
    N, Rp = kernel_rows(n), kernel_rows(r)
    sq, vec = jax.ShapeDtypeStruct((N, N), Rn.dtype), jax.ShapeDtypeStruct((N,), Rn.dtype)
    params = {}
    if not interpret:
        from jax.experimental.pallas import triton as plt

        params = dict(compiler_params=plt.CompilerParams(num_warps=_num_warps(Rp, N)))
    if init is None:
        def kernel(r_ref, z_ref, f_ref, q_ref, k_ref):
            z_ref[...], f_ref[...], q_ref[...], k_ref[...] = _gram_schmidt(
                padded.block(r_ref, (Rp, N)), n, rank_tol, r=r)

        args = (Rn,)
    else:
        Q, kept = init

        def kernel(r_ref, q0_ref, k0_ref, z_ref, f_ref, q_ref, k_ref):
            # the unpadded arrays read into zero-padded blocks (hqp_jax.padded)
            z_ref[...], f_ref[...], q_ref[...], k_ref[...] = _gram_schmidt(
                padded.block(r_ref, (Rp, N)), n, rank_tol,
                (padded.block(q0_ref, (N, N)), padded.block(k0_ref, (N,))), r)

        args = (Rn, Q, kept)
    call = pl.pallas_call(kernel, out_shape=(sq, vec, sq, vec), interpret=interpret, **params)
    Z, free, Q, kept = call(*args)
    return Z[:n, :n], free[:n], Q[:n, :n], kept[:n]
