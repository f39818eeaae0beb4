"""The compacted interior-point fallback (``CascadeConfig(batch_axis=...)``), float64.

Oracle: the same cascade without compaction (the fast path's ``lax.cond``, a select under
vmap). Compaction only changes *which lanes run* the interior point, never what a lane
computes; the interior point vmapped over a different number of lanes may round differently
(XLA vectorizes by shape), so torques and gradients must agree to the solver's accuracy
(asserted at 1e-9 relative; measured 8e-11 with one env per round, bitwise with all envs in one
round), statuses and fast-path flags exactly (``repair_iters=0``). With the compacted path's
active-set corrections (``repair_iters``, default 2) an env the corrections certify takes
their solution instead of the interior point's: a different algorithm reaching the same
optimum, so torques agree to 1e-9 (measured 2e-12) and more levels are certified.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from states import random_terms

from hqp_jax import cascade, controller, qp, robot, sim

ROBOT = robot.load()
B = 12


def hard_batch(seed=0):
    """B states of the working region with 2 cm level-1 targets, kp = 1000 and torque limits at
    30 % on a random third of the joints: in a cold start many envs' empty active set fails."""
    rng = np.random.default_rng(seed)
    terms = random_terms(ROBOT, rng, B)
    base = controller.paper_controller(ROBOT)
    params = jax.vmap(lambda t: base.default_params(t, kp=1000.0))(terms)
    off = jnp.asarray(rng.normal(scale=0.02, size=(B, 3)))
    level1 = tuple(t._replace(pos=t.pos + off) for t in params.targets[0])
    scale = jnp.asarray(np.where(rng.uniform(size=(B, ROBOT.nv)) < 1 / 3, 0.3, 1.0))
    bounds = params.bounds._replace(tau_min=params.bounds.tau_min * scale,
                                    tau_max=params.bounds.tau_max * scale)
    return terms, params._replace(targets=(level1,) + params.targets[1:], bounds=bounds)


TERMS, PARAMS = hard_batch()


def batched_control(ctrl):
    return jax.jit(jax.vmap(ctrl.control, axis_name=sim.BATCH_AXIS))


def two_steps(ctrl):
    """Cold step (zero warm start: many certificates fail) then a warm step from its state."""
    f = batched_control(ctrl)
    state = jax.vmap(lambda _: ctrl.init_state())(jnp.arange(B))
    tau1, info1, state = f(TERMS, PARAMS, state)
    tau2, info2, _ = f(TERMS, PARAMS, state)
    return (tau1, info1), (tau2, info2)


@pytest.fixture(scope="module")
def plain():
    return two_steps(controller.paper_controller(ROBOT))


@pytest.mark.timeout(300)
def test_unbound_axis_takes_the_plain_path(plain):
    """A controller built with ``batch_axis`` where no vmap binds the name — under a plain
    ``vmap`` and unbatched — traces the plain cascade: the same torques, statuses and
    fast-path flags bit for bit (and no unbound-axis error)."""
    ctrl = controller.paper_controller(ROBOT, batch_axis=sim.BATCH_AXIS)
    f = jax.jit(jax.vmap(ctrl.control))  # no axis_name
    state = jax.vmap(lambda _: ctrl.init_state())(jnp.arange(B))
    tau, info, _ = f(TERMS, PARAMS, state)
    (tau_p, info_p), _ = plain
    np.testing.assert_array_equal(np.asarray(tau), np.asarray(tau_p))
    np.testing.assert_array_equal(np.asarray(info.status), np.asarray(info_p.status))
    for lv, lv_p in zip(info.levels, info_p.levels, strict=True):
        np.testing.assert_array_equal(np.asarray(lv.fast), np.asarray(lv_p.fast))
    base = controller.paper_controller(ROBOT)
    one = lambda c: jax.jit(c.control)(*jax.tree.map(lambda a: a[0], (TERMS, PARAMS)),
                                       c.init_state())
    (t1, i1, _), (t0, i0, _) = one(ctrl), one(base)
    np.testing.assert_array_equal(np.asarray(t1), np.asarray(t0))
    assert int(i1.status) == int(i0.status)


@pytest.mark.timeout(300)
@pytest.mark.parametrize("capacity", [1 / B, 1.0])
def test_compacted_equals_plain(plain, capacity):
    ctrl = controller.paper_controller(ROBOT, batch_axis=sim.BATCH_AXIS,
                                       fallback_capacity=capacity, repair_iters=0)
    for (tau_p, info_p), (tau_c, info_c) in zip(plain, two_steps(ctrl), strict=True):
        rel = np.max(np.abs(np.asarray(tau_c - tau_p))) / np.max(np.abs(np.asarray(tau_p)))
        assert rel <= 1e-9, rel
        np.testing.assert_array_equal(np.asarray(info_c.status), np.asarray(info_p.status))
        for lc, lp in zip(info_c.levels, info_p.levels, strict=True):
            np.testing.assert_array_equal(np.asarray(lc.fast), np.asarray(lp.fast))
    # The premise: the cold step needs the interior point in several envs (several rounds at
    # capacity 1/B, i.e. one env per round) and the warm step mostly not.
    (_, cold), (_, warm) = plain
    n_slow = int(np.sum(~np.asarray(cold.levels[0].fast)))
    assert n_slow >= 2, n_slow
    assert np.mean(np.asarray(warm.levels[0].fast)) > 0.5


@pytest.mark.timeout(300)
def test_repaired_compacted_agrees_with_plain_and_certifies_more(plain):
    """The default compacted path (two active-set corrections before the interior point):
    the same torques and statuses as the plain path (which runs the interior point wherever
    the warm guess fails), every level the plain path certified still certified, and on the
    cold step more of level 1 (2 → 6 of 12 measured)."""
    ctrl = controller.paper_controller(ROBOT, batch_axis=sim.BATCH_AXIS, fallback_capacity=1 / B)
    assert ctrl.config.repair_iters == 2
    for (tau_p, info_p), (tau_c, info_c) in zip(plain, two_steps(ctrl), strict=True):
        rel = np.max(np.abs(np.asarray(tau_c - tau_p))) / np.max(np.abs(np.asarray(tau_p)))
        assert rel <= 1e-9, rel
        np.testing.assert_array_equal(np.asarray(info_c.status), np.asarray(info_p.status))
        for lc, lp in zip(info_c.levels, info_p.levels, strict=True):
            assert np.all(np.asarray(lc.fast) | ~np.asarray(lp.fast))
    (_, cold_p), _ = plain
    (_, cold_c), _ = two_steps(ctrl)
    n_p, n_c = (int(np.sum(np.asarray(c.levels[0].fast))) for c in (cold_p, cold_c))
    assert n_c >= n_p + 2, (n_p, n_c)


def test_corrected_guess_finds_a_changed_active_set():
    """One correction from a guess off by two rows (a held row whose bound is no longer active,
    a missing row the candidate violates) certifies: min ½‖x − c‖² s.t. x ≤ 1 with c = (2, 0.5,
    −3) and x₃ ≥ −1 has x* = (1, 0.5, −1); the guess holds row 2 (x₂ ≤ 1) instead of 1."""
    qpp = qp.QP(P=jnp.eye(3), q=-jnp.array([2.0, 0.5, -3.0]),
                A=jnp.concatenate([jnp.eye(3), jnp.eye(3)[2:]]),
                l=jnp.array([-jnp.inf, -jnp.inf, -jnp.inf, -1.0]),
                u=jnp.array([1.0, 1.0, 1.0, jnp.inf]))
    lower = jnp.zeros(4, bool)
    upper = jnp.array([False, True, False, False])
    x, y, ok = qp.active_set_solve(qpp, lower, upper)
    assert not bool(ok)
    lower2, upper2 = qp.corrected_guess(qpp, x, y, lower, upper)
    np.testing.assert_array_equal(np.asarray(lower2), [False, False, False, True])
    np.testing.assert_array_equal(np.asarray(upper2), [True, False, False, False])
    x2, _, ok2 = qp.active_set_solve(qpp, lower2, upper2)
    assert bool(ok2)
    np.testing.assert_allclose(np.asarray(x2), [1.0, 0.5, -1.0], atol=1e-9)


@pytest.mark.offload  # ~30 s of compiling: runs in the child pytest (conftest.py)
@pytest.mark.timeout(300)
def test_compacted_gradient_equals_plain():
    """Reverse mode through a cold step (where the interior point ran for some envs)."""
    grads = []
    for kw in ({}, dict(batch_axis=sim.BATCH_AXIS, fallback_capacity=0.25)):
        ctrl = controller.paper_controller(ROBOT, **kw)
        state = jax.vmap(lambda _: ctrl.init_state())(jnp.arange(B))

        def loss(kp, ctrl=ctrl, state=state):
            g1 = tuple(g._replace(kp=kp) for g in PARAMS.gains[0])
            p = PARAMS._replace(gains=(g1,) + PARAMS.gains[1:])
            tau, _, _ = jax.vmap(ctrl.control, axis_name=sim.BATCH_AXIS)(TERMS, p, state)
            return jnp.sum(tau**2)

        grads.append(np.asarray(jax.jit(jax.grad(loss))(jnp.full(B, 1000.0))))
    assert np.all(np.isfinite(grads[0]))
    rel = np.max(np.abs(grads[1] - grads[0])) / np.max(np.abs(grads[0]))
    assert rel <= 1e-9, rel


@pytest.mark.timeout(300)
def test_bad_env_does_not_change_others():
    """A non-finite env (fallback torque, certificate fails) shares an interior-point round with
    the other failed envs: their torques must be those of the batch without it (1e-9)."""
    ctrl = controller.paper_controller(ROBOT, batch_axis=sim.BATCH_AXIS, fallback_capacity=0.5)
    f = batched_control(ctrl)
    state = jax.vmap(lambda _: ctrl.init_state())(jnp.arange(B))
    tau, info, _ = f(TERMS, PARAMS, state)
    bad = TERMS._replace(M=TERMS.M.at[0].set(jnp.nan), h=TERMS.h.at[0].set(jnp.inf))
    tau_b, info_b, _ = f(bad, PARAMS, state)
    assert int(info_b.status[0]) & cascade.NON_FINITE_INPUT
    assert np.all(np.isfinite(np.asarray(tau_b)))
    rel = np.max(np.abs(np.asarray(tau_b[1:] - tau[1:]))) / np.max(np.abs(np.asarray(tau[1:])))
    assert rel <= 1e-9, rel
    np.testing.assert_array_equal(np.asarray(info_b.status[1:]), np.asarray(info.status[1:]))


def test_config_validation():
    with pytest.raises(ValueError, match="fallback_capacity"):
        cascade.CascadeConfig(fallback_capacity=0.0)
    with pytest.raises(ValueError, match="fallback_capacity"):
        cascade.CascadeConfig(fallback_capacity=1.5)
    with pytest.raises(TypeError, match="batch_axis"):
        cascade.CascadeConfig(batch_axis=3)
    for bad in (-1, 1.5, True):
        with pytest.raises(ValueError, match="repair_iters"):
            cascade.CascadeConfig(repair_iters=bad)
    # fallback=False (the real-time path's first stage) needs a fast path to fall back from.
    with pytest.raises(ValueError, match="fallback=False"):
        cascade.CascadeConfig(fallback=False, warm_active_set=False)
    with pytest.raises(ValueError, match="fallback=False"):
        cascade.CascadeConfig(fallback=False, reg_qp=qp.ADMMSettings())
    cascade.CascadeConfig(fallback=False)
