"""The frozen bound rows are gathered before the Gram–Schmidt null space (``compact_frozen``),
float64.

Oracle: the same cascade with ``compact_frozen=False``, whose null spaces take the full stack
(level 2: level 1's 12 task rows and its 30 bound rows, all but the frozen ones zero). The
row-pivoted Gram–Schmidt never pivots on a zero row and breaks ties by the first index, so
gathering the nonzero rows in their order changes nothing it computes: torques, diagnostics,
warm starts and gradients must be equal bit for bit. Torque limits scaled per env make level 1
freeze 0–4 rows (all within level 2's capacity of 16 − 12 = 4: the gathered block runs) or, in
one env, 5 (the whole batch takes the full stack on that step); a callback inside
``cascade._null_basis`` records which stack ran. Each test compiles as few cascades as it can
(~15 s each on the 2-core CI machine).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from states import batched_runner, batched_solve, random_terms

from hqp_jax import cascade, controller, robot, sim, tasks

ROBOT = robot.load()
NV = ROBOT.nv
B = 6
# Per-env torque-limit scales: level 1 then freezes [0, 0, 4, 4, 4, 3] rows (the first env
# 5 with OVERFLOW) on the 12-row hand task below.
SCALES = np.array([1.0, 0.4, 0.8, 0.6, 0.6, 0.4])
OVERFLOW = 0.5


def _problem(first_scale=1.0, free_env=None):
    rng = np.random.default_rng(1)
    terms = random_terms(ROBOT, np.random.default_rng(0), B)
    J = terms.J.reshape(B, -1, NV)[:, :12]
    A2 = np.tile(np.eye(NV), (B, 1, 1))
    if free_env is not None:  # level 2 keeps one joint: the regularization has free directions
        A2[free_env, 1:] = 0.0
    levels = (tasks.TaskRows(J, jnp.asarray(rng.normal(scale=20.0, size=(B, 12)))),
              tasks.TaskRows(jnp.asarray(A2), jnp.asarray(rng.normal(scale=3.0, size=(B, NV)))))
    bounds = jax.vmap(lambda t: controller.paper_controller(ROBOT).default_params(t))(terms).bounds
    s = jnp.asarray(np.concatenate([[first_scale], SCALES[1:]]))[:, None]
    return terms, levels, bounds._replace(tau_min=bounds.tau_min * s, tau_max=bounds.tau_max * s)


def _config(compact):
    return cascade.CascadeConfig(batch_axis=sim.BATCH_AXIS, null_space="gram_schmidt",
                                 compact_frozen=compact)


def _runner(compact):
    return batched_runner(_config(compact), NV, [12, NV], B)


def _stacks(monkeypatch):
    """The row counts of the null-space stacks that ran (a callback inside each
    ``cascade._null_basis``; none in a branch not taken)."""
    rows = []
    orig = cascade._null_basis

    def recorded(config, R, n_x, prior=None):
        out = orig(config, R, n_x, prior)
        jax.debug.callback(lambda r=R.shape[0]: rows.append(r))
        return out

    monkeypatch.setattr(cascade, "_null_basis", recorded)
    return rows


def _assert_equal(a, b):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@pytest.mark.timeout(300)
def test_same_as_the_full_stack(monkeypatch):
    """Gathered: level 1 froze 0–4 rows in every env, and env 1's level 2 keeps one joint, so
    the regularization's second stage runs too (level 2's 30 frozen rows after 57 prior rows,
    on 16 gathered rows: 73 instead of 87). Overflow: one env froze 5, the full stacks ran.
    Both through the same two compiled cascades (the stacks' branches are chosen at run time)."""
    rows = _stacks(monkeypatch)
    run_compact = _runner(True)
    run_full = None
    for gathered in (True, False):
        problem = (_problem(1.0, free_env=1) if gathered else _problem(OVERFLOW))
        r0 = len(rows)
        outs = run_compact(problem)  # compiled (with the callback) on the first problem
        ran = rows[r0:]
        n_active = np.asarray(outs[0][1].levels[0].n_active)
        assert n_active.max() == (4 if gathered else 5), n_active
        assert np.asarray(outs[1][1].levels[0].n_active).max() == n_active.max()
        # Level 2: 12 task rows + 4 gathered (16) or the full 12 + 30 (42).
        assert (16 in ran, 42 in ran) == ((True, False) if gathered else (False, True)), ran
        if gathered:
            assert np.asarray(outs[0][1].levels[2].n_free)[1] > 0
            assert 73 in ran and 87 not in ran, ran
        if run_full is None:
            monkeypatch.undo()  # the oracle without the callback
            run_full = _runner(False)
        _assert_equal(outs, run_full(problem))


@pytest.mark.offload  # two gradient compiles, ~1 min: in the child pytest (conftest.py)
@pytest.mark.timeout(300)
def test_gradients_equal():
    """d Σ τ / d (level-1 targets) through the gathered null spaces."""
    terms, levels, bounds = _problem()

    def grad(compact):
        cfg = _config(compact)
        state = jax.vmap(lambda _: cascade.init_state(cfg, NV, [12, NV]))(jnp.arange(B))

        def loss(b1):
            lv = (levels[0]._replace(b=b1), levels[1])
            return jnp.sum(batched_solve(cfg)(terms, lv, bounds, state)[0])

        return jax.jit(jax.grad(loss))(levels[0].b)

    g = grad(True)
    assert np.all(np.isfinite(g)) and np.abs(g).max() > 0
    np.testing.assert_array_equal(g, grad(False))


def test_config_validated():
    with pytest.raises(TypeError, match="compact_frozen"):
        cascade.CascadeConfig(compact_frozen=1)
