"""Batch-wide decisions under a named vmap axis (``hqp_jax.batchwise``), float64.

Oracle: the per-env definition (``run()`` where ``pred``, else ``other``) computed with numpy,
and a callback inside ``run`` that counts whether it executed.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hqp_jax import batchwise


def _batch(calls):
    def one(x, pred):
        def run():
            jax.debug.callback(lambda: calls.append(1))
            return {"y": 2.0 * x, "n": jnp.int32(7)}

        return batchwise.where_needed(pred, "env", run, {"y": -x, "n": jnp.int32(0)})

    return jax.jit(jax.vmap(one, axis_name="env"))


@pytest.mark.timeout(60)
def test_where_needed_per_env_and_skipped_when_no_env_needs_it():
    x = jnp.arange(1.0, 5.0)
    calls = []
    f = _batch(calls)
    pred = np.array([False, True, False, True])
    out = jax.tree.map(np.asarray, f(x, jnp.asarray(pred)))
    np.testing.assert_array_equal(out["y"], np.where(pred, 2.0 * np.arange(1, 5), -np.arange(1, 5)))
    np.testing.assert_array_equal(out["n"], np.where(pred, 7, 0))
    assert calls, "run() did not execute although two envs needed it"
    calls.clear()
    out = jax.tree.map(np.asarray, f(x, jnp.zeros(4, bool)))
    np.testing.assert_array_equal(out["y"], -np.arange(1, 5))
    assert not calls, "run() executed although no env needed it"


@pytest.mark.timeout(60)
def test_any_env_is_one_value_for_the_batch():
    f = jax.jit(jax.vmap(lambda p: batchwise.any_env(p, "env"), axis_name="env"))
    np.testing.assert_array_equal(np.asarray(f(jnp.array([False, False, True]))), [True] * 3)
    np.testing.assert_array_equal(np.asarray(f(jnp.zeros(3, bool))), [False] * 3)
