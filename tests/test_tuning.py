"""Gradients through the cascade and the MJX physics (hqp_jax.tuning), float64.

Oracle: central finite differences of the same function, along random directions (one pair of
evaluations per input group). Tolerances: 1e-3 relative (the issue's figure; measured ~1e-7).
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from mujoco import mjx

from hqp_jax import cascade, controller, dynamics, ipm, sim, tasks, tuning
from hqp_jax import robot as robot_mod

ROBOT = robot_mod.load()
MX = dynamics.put_model(ROBOT)
RTOL = 1e-3


def _fd_check(f, x, g, rng, eps):
    """g·v vs (f(x + εv) − f(x − εv)) / 2ε for a random unit direction v in x's pytree."""
    leaves, tdef = jax.tree.flatten(x)
    v = [rng.normal(size=np.shape(a)) for a in leaves]
    nrm = np.sqrt(sum(float(np.sum(a * a)) for a in v))
    v = jax.tree.unflatten(tdef, [jnp.asarray(a / nrm) for a in v])
    xp = jax.tree.map(lambda a, b: a + eps * b, x, v)
    xm = jax.tree.map(lambda a, b: a - eps * b, x, v)
    fd = (float(f(xp)) - float(f(xm))) / (2 * eps)
    an = sum(float(jnp.sum(a * b)) for a, b in zip(jax.tree.leaves(g), jax.tree.leaves(v),
                                                   strict=True))
    return an, fd


def _three_levels():
    """Level 1: both hands' 6-D pose; level 2: posture of the shoulder yaws; level 3: damping."""
    frames = tuple(tasks.FrameTask(frame=i) for i in range(ROBOT.nf))
    yaw = (tasks.JointTask(dofs=ROBOT.dofs(["left_shoulder_yaw", "right_shoulder_yaw"])),)
    damp = (tasks.JointTask(dofs=tuple(range(ROBOT.nv))),)
    return (frames, yaw, damp)


def _step_problem(config):
    ctrl = controller.Controller(ROBOT, _three_levels(), config)
    d0 = mjx.make_data(MX)
    rng = np.random.default_rng(3)
    q0 = jnp.asarray(ROBOT.home + rng.normal(scale=0.2, size=ROBOT.nq))
    qd0 = jnp.asarray(rng.normal(scale=0.5, size=ROBOT.nv))

    def terms_at(q, qd):
        return dynamics.terms_from_mjx_data(ROBOT, MX, sim.smooth(MX, d0.replace(qpos=q, qvel=qd)))

    p = ctrl.default_params(jax.jit(terms_at)(q0, qd0))  # jitted: one compile, not ~600 eager
    tg = p.targets
    tg = ((tg[0][0]._replace(pos=tg[0][0].pos + jnp.asarray([0.03, -0.02, 0.01])), tg[0][1]),
          (tg[1][0]._replace(q=tg[1][0].q + 0.3),), tg[2])
    # Tight torque limits on a third of the joints: some bounds are active at this state.
    scale = np.where(np.arange(ROBOT.nv) % 3 == 1, 0.15, 1.0)
    b = p.bounds._replace(tau_min=p.bounds.tau_min * scale, tau_max=p.bounds.tau_max * scale)
    p = p._replace(targets=tg, bounds=b)
    x0 = dict(q=q0, qd=qd0, kp=jnp.full(6, 100.0), yaw=tg[1][0].q)

    def loss(x):
        gains = ((tasks.Gains(x["kp"], 5.0), tasks.Gains(x["kp"], 5.0)),) + p.gains[1:]
        targets = (tg[0], (tg[1][0]._replace(q=x["yaw"]),), tg[2])
        pp = p._replace(gains=gains, targets=targets)
        tau, info, _ = ctrl.control(terms_at(x["q"], x["qd"]), pp)
        return jnp.sum((tau / 50.0) ** 2) + jnp.sum(info.qdd**2) * 1e-3, (tau, info)

    return ctrl, x0, loss, p


CONFIGS = {
    "fast_path": cascade.CascadeConfig(),
    "ipm_unrolled": cascade.CascadeConfig(warm_active_set=False),
    "ipm_implicit": cascade.CascadeConfig(warm_active_set=False,
                                          qp=ipm.IPMSettings(grad="implicit")),
    # The C++ kernels (warm active set, Gram–Schmidt null spaces) as the primal; the fast
    # path's implicit VJP and the null spaces' derivative rule give the gradient.
    "native": cascade.CascadeConfig(native=True),
}


@functools.cache
def _step_gradient(name):
    """(flat gradient, status, torque, bounds, fd pairs) of the 3-level step in one mode."""
    ctrl, x0, loss, p = _step_problem(CONFIGS[name])
    # Strongly typed leaves, as the perturbed points are: one compile serves them all.
    x0 = jax.tree.map(lambda a: jnp.asarray(a, a.dtype), x0)
    vg = jax.jit(jax.value_and_grad(loss, has_aux=True))
    (val, (tau, info)), g = vg(x0)
    flat = np.concatenate([np.ravel(a) for a in jax.tree.leaves(g)])

    def f(x):  # the loss value, from the same compiled program (a forward-only jit of the
        return vg(x)[0][0]  # differentiated step would be one more ~10 s compile)

    rng = np.random.default_rng(0)
    fd = [_fd_check(f, x0, g, rng, eps=1e-6) for _ in range(2)]
    return flat, int(info.status), np.asarray(tau), np.asarray(p.bounds.tau_max), fd


def _check_mode(name):
    if name == "native":
        from hqp_jax import native

        if not native.available():
            pytest.skip("no C++ compiler for the native kernels")
    flat, status, tau, lim, fd = _step_gradient(name)
    assert np.all(np.isfinite(flat)), name
    assert status == cascade.OK, (name, status)
    assert np.any(np.abs(tau) >= lim * (1 - 1e-9)), "no torque bound active"
    for an, f in fd:
        assert abs(an - f) <= RTOL * max(abs(f), 1e-8), (name, an, f)
    ref = _step_gradient("ipm_implicit")[0]
    np.testing.assert_allclose(flat, ref, rtol=1e-6, atol=1e-9 * np.max(np.abs(ref)),
                               err_msg=name)


@pytest.mark.offload  # ~2.5 min of compiling for the three: in the child pytest (conftest.py)
@pytest.mark.timeout(400)
@pytest.mark.parametrize("name", ["fast_path", "ipm_implicit", "native"])
def test_three_level_cascade_step_gradient_matches_fd(name):
    """A 3-level cascade step with active torque bounds: d loss / d (q, q̇, per-row kp, level-2
    target) — through MJX kinematics, the task rows, every QP and the null-space hand-over —
    equals central differences (1e-3 rel) on the default warm active-set path, with the
    interior point's implicit derivative and with the native C++ kernels as the primal, and
    they agree (1e-6 rel). (Unrolled vs implicit
    at the QP level: tests/test_qp.py; through the cascade: the slow test below.)"""
    _check_mode(name)


@pytest.mark.slow
@pytest.mark.timeout(400)
def test_three_level_cascade_step_gradient_unrolled_ipm():
    """The same with the interior point's iterations differentiated (``grad="unrolled"``):
    finite with active bounds (it was NaN before the safe row norms and the double-where of the
    frozen iterations), FD-consistent and equal to the implicit derivative (1e-6 rel)."""
    _check_mode("ipm_unrolled")


ROLLOUT_WEIGHTS = tuning.LossWeights(effort=1.0)


@functools.lru_cache(maxsize=1)
def _rollout_setup():
    ctrl = controller.paper_controller(ROBOT)
    one = jax.tree.map(lambda a: a[0], tuning.task_set(ctrl, MX, 1, seed=0, duration=0.5))
    one = one._replace(bounds=ctrl.default_bounds())
    steps = 100

    def loss(x, bounds):
        e = tuning.with_log_gains(one, x["log_g"])._replace(body_mass=x["mass"], bounds=bounds)
        return tuning.rollout_loss(ctrl, MX, e, steps, weights=ROLLOUT_WEIGHTS)

    x0 = dict(log_g=tuning.log_gains(100.0, 5.0, 10.0), mass=jnp.asarray(ROBOT.model.body_mass))
    vg = jax.jit(jax.value_and_grad(loss, has_aux=True))

    def f(x, b):  # the loss value, from the same compiled program (a forward-only jit of the
        return vg(x, b)[0][0]  # rollout loss would be one more ~20 s compile)

    return ctrl, one, x0, vg, f


@pytest.mark.offload  # ~1 min of compiling: runs in the child pytest (conftest.py)
@pytest.mark.timeout(600)
def test_rollout_gradient_matches_fd_and_is_finite_with_saturated_torque():
    """100-step rollout (MJX physics + rHQP at 1 kHz, remat): d loss / d (log kp, kv, kvj,
    body masses) vs central differences, 1e-3 rel; with torque limits cut to 10 % so that the
    torque saturates, the gradient is still finite."""
    ctrl, one, x0, vg, f = _rollout_setup()
    bounds = one.bounds
    (val, metrics), g = vg(x0, bounds)
    assert np.isfinite(float(val)) and float(val) > 0
    rng = np.random.default_rng(1)
    for _ in range(2):
        an, fd = _fd_check(lambda x: f(x, bounds), x0, g, rng, eps=1e-6)
        assert abs(an - fd) <= RTOL * abs(fd), (an, fd)
    # Per-group checks: every gain and the hand masses get a non-zero, FD-consistent gradient.
    # Step 1e-4 in log-gain: kvj's component is ~1e-3 of the others, and at 1e-6 its central
    # difference sat at the loss's round-off (FD moved by 7e-4 relative between two builds
    # whose analytic gradients agree to 1e-12); the truncation error at 1e-4 is ~1e-8.
    for i in range(3):
        e = jnp.zeros(3).at[i].set(1e-4)
        fd = (f(dict(x0, log_g=x0["log_g"] + e), bounds)
              - f(dict(x0, log_g=x0["log_g"] - e), bounds)) / 2e-4
        print(f"d loss / d log_g[{i}]: analytic {float(g['log_g'][i]):.9e}, FD {float(fd):.9e}")
        assert abs(float(g["log_g"][i]) - float(fd)) <= RTOL * abs(float(fd)), (i, g, fd)
    tight = bounds._replace(tau_min=0.1 * bounds.tau_min, tau_max=0.1 * bounds.tau_max)
    (val_t, metrics_t), g_t = vg(x0, tight)
    assert float(metrics_t.sat_frac) > 0.01, "the tight limits should saturate"
    for leaf in jax.tree.leaves(g_t):
        assert np.all(np.isfinite(np.asarray(leaf)))
    assert float(jnp.linalg.norm(g_t["log_g"])) > 0


@pytest.mark.offload  # ~1 min of compiling: runs in the child pytest (conftest.py)
@pytest.mark.timeout(300)
def test_differentiable_model_keeps_the_trajectory():
    """tuning.differentiable (one constraint-solver iteration, needed for reverse mode) leaves
    the tracking rollout unchanged where no joint limit is active: final state within 1e-9.
    And the loss value of the gradient test's compiled value-and-gradient (whose finite
    differences that test takes) is this plain forward rollout's cost, to 1e-9 relative."""
    ctrl, one, x0, vg, _ = _rollout_setup()
    cost = tuning.tracking_cost(ctrl, ROLLOUT_WEIGHTS)
    run = jax.jit(lambda mx: sim.env_rollout(ctrl, mx, one, 100, cost=cost))
    a, b = run(MX), run(tuning.differentiable(MX))
    np.testing.assert_allclose(np.asarray(a.qpos), np.asarray(b.qpos), atol=1e-9)
    np.testing.assert_allclose(np.asarray(a.qvel), np.asarray(b.qvel), atol=1e-9)
    (val, _), _ = vg(x0, one.bounds)
    np.testing.assert_allclose(float(val), float(b.cost), rtol=1e-9)


def test_gain_box_projection_and_log_gains():
    box = tuning.GainBox()
    lg = jnp.log(jnp.asarray([5000.0, 0.1, 20.0]))
    out = np.exp(np.asarray(box.project(lg)))
    np.testing.assert_allclose(out, [1000.0, 1.0, 20.0], rtol=1e-12)
    inp = sim.random_inputs(ROBOT, 3)
    e = tuning.with_log_gains(inp, tuning.log_gains(50.0, 7.0, 3.0))
    np.testing.assert_allclose(np.asarray(e.kp), 50.0)
    np.testing.assert_allclose(np.asarray(e.kvj), 3.0)
