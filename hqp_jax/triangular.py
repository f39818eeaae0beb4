r"""``L⁻ᵀ`` of a lower-triangular Cholesky factor, as one Pallas (Triton) kernel on a GPU.

The cascade's only triangular solve is ``L⁻ᵀ = (Lᵀ)⁻¹`` of the factor ``M = L Lᵀ`` (the Cholesky
coordinates ``M⁻¹ L = L⁻ᵀ``, ``M⁻¹ = L⁻ᵀ L⁻¹``, the returned ``q̈``; see
:func:`hqp_jax.cascade.solve`). ``jax.scipy.linalg.solve_triangular`` of a batch of 15 × 15
factors is, on a GPU, a batched library call of its own: 4 kernel launches and 5.8 ns per env
per control step at 16 384 envs on an H200 (session 36's per-op trace), the largest op of the
cascade's scope outside the level solves. :func:`inverse_transpose` computes the same matrix
by back substitution on the rows of ``X = U⁻¹``, ``U = Lᵀ`` upper triangular::

    X[i, :] = (e_i − Σ_{k>i} U[i, k] X[k, :]) / U[i, i],     i = N − 1, …, 0,

with ``U[i, k] = L[k, i]``: ``N`` steps of a masked column read, a masked reduction and a
masked row write, one program per env under ``vmap`` with the (N, N) block in registers
(N = 16 for the 15-dof robot: the factor padded with the identity). Only the lower triangle
of ``L`` is read, as ``solve_triangular(L.T, ·, lower=False)`` reads only the upper one of
``Lᵀ``. The arithmetic is that of a column-oriented back substitution (round-off differences
only, from the order of the sums).

Measured (one NVIDIA H200, float32, 16 384 envs, ``bench_gpu.py --trace`` with command
buffers off, 2026-12-25): 2.2 ns per env-step in one launch where ``solve_triangular`` took 5.8
ns in four; the controlled rollout's throughput moved within the run-to-run spread (4.77–4.86
against 4.84 × 10⁶ env-steps/s in the same session).

Derivative (``custom_jvp``): ``X = L⁻ᵀ`` gives ``dX = −X tril(dL)ᵀ X``, linear in ``dL`` (so
reverse mode transposes it), the derivative of ``solve_triangular``'s answer.

``impl``: ``"pallas"`` (the kernel; GPU), ``"interpret"`` (the kernel in Pallas's interpret
mode, any backend: what the CPU tests run), ``"xla"`` (``solve_triangular``: LAPACK on the
CPU, where the real-time path wants it), ``"auto"`` (``"pallas"`` on a GPU, ``"xla"``
elsewhere).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax import lax

from hqp_jax import kkt, padded, precision
from hqp_jax.qp_kernel import IMPLS, resolve

__all__ = ["IMPLS", "inverse_transpose", "resolve"]

_NUM_WARPS = 1  # one warp per env: the 16 × 16 block is 8 registers per thread


def _back_substitution(L: jax.Array) -> jax.Array:
    """``L⁻ᵀ`` of one padded (N, N) lower-triangular ``L`` with a nonzero diagonal, by the row
    recursion of the module docstring; masks and reductions only (every line lowers to
    Triton)."""
    N = L.shape[0]
    dtype = L.dtype
    r = lax.broadcasted_iota(jnp.int32, (N, N), 0)
    c = lax.broadcasted_iota(jnp.int32, (N, N), 1)
    idx = lax.broadcasted_iota(jnp.int32, (N,), 0)

    def step(t, X):
        i = N - 1 - t
        col = jnp.sum(jnp.where(c == i, L, 0.0), axis=1)  # L[:, i] = U[i, :]
        diag = jnp.sum(jnp.where(idx == i, col, 0.0))  # U[i, i]
        above = jnp.where(idx > i, col, 0.0)  # U[i, k], k > i
        acc = jnp.sum(above[:, None] * X, axis=0)  # Σ_{k>i} U[i, k] X[k, :]
        row = (jnp.where(idx == i, 1.0, 0.0).astype(dtype) - acc) / diag
        return jnp.where(r == i, row[None, :], X)

    return lax.fori_loop(0, N, step, jnp.zeros((N, N), dtype))


def _pallas(L: jax.Array, interpret: bool) -> jax.Array:
    from jax.experimental import pallas as pl

    n = L.shape[0]
    N = kkt.block_size(n)  # a power of two, at least 16 (Triton blocks)

    def kernel(l_ref, x_ref):  # L padded with the identity, in registers
        x_ref[...] = _back_substitution(padded.block(l_ref, (N, N), eye=True))

    params = {}
    if not interpret:
        from jax.experimental.pallas import triton as plt

        params = dict(compiler_params=plt.CompilerParams(num_warps=_NUM_WARPS))
    call = pl.pallas_call(kernel, out_shape=jax.ShapeDtypeStruct((N, N), L.dtype),
                          interpret=interpret, **params)
    return call(L)[:n, :n]


@functools.partial(jax.custom_jvp, nondiff_argnums=(1,))
def _kernel_inverse_transpose(L: jax.Array, interpret: bool) -> jax.Array:
    return _pallas(L, interpret)


@_kernel_inverse_transpose.defjvp
@precision.highest
def _kernel_inverse_transpose_jvp(interpret, primals, tangents):
    (L,), (dL,) = primals, tangents
    X = _kernel_inverse_transpose(L, interpret)
    return X, -X @ (jnp.tril(dL).T @ X)


@precision.highest
def inverse_transpose(L: jax.Array, impl: str = "auto") -> jax.Array:
    """``L⁻ᵀ`` (n, n) of a lower-triangular ``L`` (n, n) with a nonzero diagonal.

    Only the lower triangle of ``L`` is read. One env per call (``vmap`` for batches: one
    program per env). ``impl``: static, see the module docstring. Differentiable (forward and
    reverse mode) with every ``impl``.
    """
    impl = resolve(impl)
    if L.ndim != 2 or L.shape[0] != L.shape[1]:
        raise ValueError(f"L must be square (n, n), got shape {L.shape}")
    if impl == "xla":
        eye = jnp.eye(L.shape[0], dtype=L.dtype)
        return jax.scipy.linalg.solve_triangular(L.T, eye, lower=False)
    return _kernel_inverse_transpose(L, impl == "interpret")
