"""Batch-wide decisions under a named ``vmap`` axis: run costly work only where some env needs it.

Under a plain ``vmap`` a ``lax.cond`` on a per-env predicate becomes a select, so every env pays
for both branches. Under a named axis (``CascadeConfig.batch_axis``, ``sim.BATCH_AXIS``) one
``pmax`` over the axis turns the per-env predicates into one value for the batch, and the
``lax.cond`` on it really skips a branch on control steps where no env needs it. Each env still
takes its own branch's value, so no env's result depends on another's. The axis must be bound
(:func:`hqp_jax.checks.bound_axis`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def any_env(pred: jax.Array, axis: str) -> jax.Array:
    """() bool, the same in every env: whether ``pred`` (a per-env scalar) holds in some env of
    the named ``vmap`` axis."""
    return jax.lax.pmax(pred.astype(jnp.int32), axis) > 0


def where_needed(pred: jax.Array, axis: str, run, other):
    """Per env ``run()`` where ``pred``, else the pytree ``other``; ``run()`` (returning the same
    structure) executes, for the whole batch, only on steps where some env has ``pred``."""
    return select(pred, jax.lax.cond(any_env(pred, axis), run, lambda: other), other)


def select(pred: jax.Array, a, b):
    """Per env: the pytree ``a`` where ``pred`` (a per-env scalar), else ``b``."""
    return jax.tree.map(lambda u, v: jnp.where(pred, u, v), a, b)
