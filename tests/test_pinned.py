"""Levels with no free direction left are skipped under the batch axis (``skip_pinned``), float64.

Oracle: the same cascade with ``skip_pinned=False``, which always reduces and solves every
level and computes each null space in one pass. A pinned level's exact solution (the higher
levels' x, no multiplier, residuals 0, certified) is what the solve returns for it too, so with
the eigh null spaces torques, diagnostics and warm starts must be equal bit for bit, whether
the whole batch skipped the level or only some envs were pinned. With Gram–Schmidt (the GPU's
method) the regularization's null space is built in two stages (level 2's task rows, then its
frozen bound rows only where a direction is left): bit for bit where every env is pinned; where
one is free its basis is another orthonormal basis of the same subspace, so the strictly convex
regularization QP has the same solution, asserted to 1e-9 (relative to 1 + |value|).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from states import batched_runner, batched_solve, default_emitters_jit, random_terms

from hqp_jax import cascade, controller, robot, sim, tasks

ROBOT = robot.load()
NV = ROBOT.nv
B = 6


def _problem(seed, free_envs=()):
    """A batch of cascades: level 1 the two hands' 12 rows, level 2 a joint-space task on every
    joint (full rank: the regularization is pinned), except in ``free_envs``, whose level 2
    keeps only its first joint (zero rows: 12 + 1 pins, the regularization keeps two free
    directions)."""
    rng = np.random.default_rng(seed + 100)
    terms = random_terms(ROBOT, np.random.default_rng(seed), B)
    J = terms.J.reshape(B, -1, NV)[:, :12]
    A2 = np.tile(np.eye(NV), (B, 1, 1))
    for e in free_envs:
        A2[e, 1:] = 0.0
    levels = (tasks.TaskRows(J, jnp.asarray(rng.normal(size=(B, 12)))),
              tasks.TaskRows(jnp.asarray(A2), jnp.asarray(rng.normal(scale=3.0, size=(B, NV)))))
    params = jax.vmap(lambda t: controller.paper_controller(ROBOT).default_params(t))(terms)
    return terms, levels, params.bounds


def _runner(skip, null_space="auto"):
    cfg = cascade.CascadeConfig(batch_axis=sim.BATCH_AXIS, skip_pinned=skip,
                                null_space=null_space)
    return batched_runner(cfg, NV, [12, NV], B)


def _assert_equal(a, b, exact=True):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        x, y = np.asarray(x), np.asarray(y)
        if exact or not np.issubdtype(x.dtype, np.floating):
            np.testing.assert_array_equal(x, y)
        else:
            np.testing.assert_array_less(np.abs(x - y), 1e-9 * (1.0 + np.abs(y)))


def _count(monkeypatch, name, traced=False):
    """Count the calls of ``cascade.<name>`` that run (a callback inside each; none in a
    skipped branch), or with ``traced`` the calls while jit traces."""
    calls = []
    orig = getattr(cascade, name)

    def counted(*args, **kwargs):
        out = orig(*args, **kwargs)
        if traced:
            calls.append(1)
        else:
            jax.debug.callback(lambda: calls.append(1))
        return out

    monkeypatch.setattr(cascade, name, counted)
    return calls


@pytest.mark.timeout(600)
@pytest.mark.parametrize("null_space", ["eigh", "gram_schmidt"])
def test_skipped_level_equals_solved_level(monkeypatch, null_space):
    """Every env pinned, then env 2 free, through the same two compiled cascades."""
    calls = _count(monkeypatch, "_reduced_solve")
    bases = _count(monkeypatch, "_null_basis")
    run_ref, run_skip = _runner(False, null_space), _runner(True, null_space)
    for free_envs in [(), (2,)]:
        problem = _problem(0, free_envs)
        c0, b0 = len(calls), len(bases)
        ref = run_ref(problem)
        solved, based = len(calls) - c0, len(bases) - b0
        c1, b1 = len(calls), len(bases)
        out = run_skip(problem)
        skipped = solved - (len(calls) - c1)
        _assert_equal(out, ref, exact=null_space == "eigh" or not free_envs)
        # Null spaces per step: level 1's, level 2's, the regularization's; with Gram–Schmidt
        # the regularization's in two stages, the second only where some env is free.
        extra = (len(bases) - b1) - based
        assert extra == (0 if null_space == "eigh" or not free_envs else 2), (free_envs, extra)
        reg = out[-1][1].levels[-1]
        n_free = np.asarray(reg.n_free)
        assert (n_free[list(free_envs)] > 0).all() and (np.delete(n_free, free_envs) == 0).all()
        assert np.asarray(out[-1][1].status == cascade.OK).all()
        # Of the 3 level solves of each of the 2 steps, the regularization's was skipped on
        # both when every env was pinned, on neither when one was free.
        assert skipped == (2 if not free_envs else 0) * solved // 6, (free_envs, solved)


@pytest.mark.timeout(300)
def test_unbound_axis_never_skips(monkeypatch):
    """Without the named axis (a plain vmap) every level is solved, as before."""
    terms, levels, bounds = _problem(1)
    calls = _count(monkeypatch, "_reduced_solve")
    cfg = cascade.CascadeConfig(batch_axis=sim.BATCH_AXIS)
    tau, info, _ = jax.jit(jax.vmap(lambda t, lv, b: cascade.solve(cfg, t, lv, b)))(
        terms, levels, bounds)
    assert (np.asarray(info.levels[-1].n_free) == 0).all()
    per_level = len(calls) // 3
    assert per_level >= 1 and len(calls) == 3 * per_level  # all three levels solved


def test_config_validation():
    with pytest.raises(TypeError, match="skip_pinned"):
        cascade.CascadeConfig(skip_pinned=1)


@pytest.mark.timeout(600)
def test_gradient_through_skipped_level(null_space="gram_schmidt"):
    """d(Σ τ·w)/d(b₁, b₂) through the skipped, two-stage levels (Gram–Schmidt: both
    conditionals) equals the plain one to 1e-8 (relative to 1 + |value|), every env pinned and
    env 2 free (the same two compiled gradients for both)."""
    wts = jnp.asarray(np.random.default_rng(7).normal(size=(B, NV)))

    def grad_fn(skip):
        cfg = cascade.CascadeConfig(batch_axis=sim.BATCH_AXIS, skip_pinned=skip,
                                    null_space=null_space)

        def loss(b1, b2, terms, levels, bounds):
            lv = (levels[0]._replace(b=b1), levels[1]._replace(b=b2))
            return jnp.sum(batched_solve(cfg)(terms, lv, bounds)[0] * wts)

        return jax.jit(jax.grad(loss, argnums=(0, 1)))

    g_ref, g_skip = grad_fn(False), grad_fn(True)
    for free_envs in [(), (2,)]:
        terms, levels, bounds = _problem(3, free_envs)
        args = (levels[0].b, levels[1].b, terms, levels, bounds)
        for g, r in zip(g_skip(*args), g_ref(*args), strict=True):
            g, r = np.asarray(g), np.asarray(r)
            assert np.all(np.isfinite(g)) and np.abs(r).max() > 0, free_envs
            np.testing.assert_array_less(np.abs(g - r), 1e-8 * (1.0 + np.abs(r)))


def test_full_rank_levels_from_the_task_specs():
    """A level whose joint tasks cover every dof has full rank by structure; frames do not."""
    assert controller.paper_controller(ROBOT).full_rank == (False, True)
    yaw = ("left_shoulder_yaw", "right_shoulder_yaw")
    assert controller.paper_controller(ROBOT, nullspace_joints=yaw).full_rank == (False, False)
    half = NV // 2
    split = (tasks.JointTask(dofs=tuple(range(half))), tasks.JointTask(dofs=tuple(range(half, NV))))
    ctrl = controller.Controller(ROBOT, (split, controller.paper_levels(ROBOT)[0]))
    assert ctrl.full_rank == (True, False)
    terms = jax.tree.map(lambda a: a[0], random_terms(ROBOT, np.random.default_rng(0), 1))
    paper = controller.paper_controller(ROBOT)
    rows = paper.rows(terms, paper.default_params(terms))
    with pytest.raises(ValueError, match="full_rank"):
        cascade.solve(paper.config, terms, rows, paper.default_bounds(), full_rank=(True,))


@pytest.mark.timeout(600)
@pytest.mark.parametrize("formulation", ["rhqp", "hqp"])
def test_levels_below_a_full_rank_level_are_not_computed(monkeypatch, formulation):
    """The paper's hierarchy plus a third level (a posture task on the shoulder yaws) below the
    joint-damping level 2: with ``skip_pinned`` neither level 3 nor the regularization is
    reduced or solved (counted at trace time), and every output — torque, diagnostics, warm
    start — equals, bit for bit, the cascade that solves them (``skip_pinned=False``: their
    null spaces come out empty) on random states with 0.3× torque limits, over two warm
    steps, on one instance (what the CPU real-time path runs)."""
    calls = _count(monkeypatch, "_reduced_solve", traced=True)
    yaw = ("left_shoulder_yaw", "right_shoulder_yaw")
    paper = controller.paper_levels(ROBOT)
    levels = (*paper, controller.paper_levels(ROBOT, nullspace_joints=yaw)[1])
    terms = random_terms(ROBOT, np.random.default_rng(5), 4, scale=0.5)
    outs, traced = {}, {}
    for skip in (True, False):
        ctrl = controller.Controller(ROBOT, levels, cascade.CascadeConfig(
            formulation, skip_pinned=skip))
        assert ctrl.full_rank == (False, True, False)
        # Two programs compared bit for bit: XLA's default emitters (see tests/states.py).
        step = default_emitters_jit(ctrl.control)
        c0, res = len(calls), []
        for e in range(4):
            t = jax.tree.map(lambda a, e=e: a[e], terms)
            params = ctrl.default_params(t)
            b = params.bounds
            params = params._replace(bounds=b._replace(tau_min=0.3 * b.tau_min,
                                                       tau_max=0.3 * b.tau_max))
            state = ctrl.init_state()
            for _ in range(2):
                tau, info, state = step(t, params, state)
                res.append((tau, info, state))
        outs[skip], traced[skip] = res, len(calls) - c0
    assert traced == {True: 2, False: 4}  # levels 1 and 2 only, against all four
    _assert_equal(outs[True], outs[False])
    infos = [r[1] for r in outs[True]]
    assert all(int(i.status) == cascade.OK for i in infos)
    assert all(int(i.levels[k].n_free) == 0 for i in infos for k in (2, 3))
    assert sum(int(i.levels[0].n_active) for i in infos) > 0  # torque bounds were active
