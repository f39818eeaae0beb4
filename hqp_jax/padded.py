"""Unpadded arrays read into a Pallas (Triton) kernel's power-of-two blocks.

Triton's blocks have power-of-two extents (:func:`hqp_jax.kkt.block_size`); the cascade's arrays
do not (15 dof). Padding them on the XLA side (``jnp.zeros((N, N)).at[:n, :n].set(a)``) is a
batched op of its own that writes a padded copy of every env's array to device memory for
the kernel to read back. The null-space and ``L⁻ᵀ`` kernels (:mod:`hqp_jax.nullspace`,
:mod:`hqp_jax.triangular`) instead read the unpadded refs by index loads: every lane's index is
clamped into the array and the lanes outside it are masked, so they read nothing and hold 0
(or 1 on a padded diagonal). In Pallas's interpret mode (the CPU tests) the same loads run as
gathers.

Measured (float32, 16 384 envs, 2026-12-25): the two kernels' own times did not move (one H100
trace: 5.99 and 2.24 ns per env-step against 5.95 and 2.20), the padded copies are gone (the
rollout's temporaries 371.9 instead of 384.5 MB on an H200). **Not for assembling a matrix
from blocks:** the KKT sweep kernel assembling ``[[P, Awᵀ], [Aw, −diag(1 − a)]]`` this way
(three index loads, one transposed) ran 36.5 instead of 14.4 ns at level 1 and 15.3 instead
of 4.7 at level 2 on the H100, more than the XLA assembly it saved (3.8 and 7.4 ns), so
:mod:`hqp_jax.kkt` keeps the XLA assembly.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def load(ref, idx: tuple, mask: jax.Array) -> jax.Array:
    """``ref[idx]`` where ``mask``, 0 elsewhere, inside a Pallas kernel.

    Args:
        ref: a kernel ref of shape ``(d_0, …)``.
        idx: one int32 index array per axis of ``ref``, all of the result's shape; clamped
            into ``[0, d_a − 1]`` so that no lane addresses memory outside ``ref``.
        mask: bool, the result's shape: the lanes that read.
    """
    from jax.experimental.pallas import triton as plt

    idx = tuple(jnp.clip(i, 0, d - 1) for i, d in zip(idx, ref.shape, strict=True))
    return plt.load(ref.at[idx], mask=mask, other=0.0)


def block(ref, shape: tuple[int, ...], eye: bool = False) -> jax.Array:
    """All of ``ref`` (shape ``d``, ``d_a ≤ shape_a``) in a block of ``shape``, zero-padded;
    with ``eye`` (2-d only) the padded part of the diagonal is 1 (an identity that leaves a
    factorization or an inverse of the leading block decoupled from the padding)."""
    idx = tuple(jax.lax.broadcasted_iota(jnp.int32, shape, a) for a in range(len(shape)))
    inside = jnp.ones(shape, bool)
    for i, d in zip(idx, ref.shape, strict=True):
        inside = inside & (i < d)
    out = load(ref, idx, inside)
    if eye:
        r, c = idx
        out = jnp.where((r == c) & ~inside, 1.0, out)
    return out
