"""Dynamics terms: MJX vs C MuJoCo, J̇q̇ vs finite differences, inverse dynamics, jit/vmap/grad."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from hqp_jax import dynamics, robot

ROBOT = robot.load()


def random_states(n, seed=0):
    rng = np.random.default_rng(seed)
    m = ROBOT.model
    lo, hi = m.jnt_range[:, 0], m.jnt_range[:, 1]
    q = rng.uniform(lo, hi, size=(n, m.nq))
    qd = rng.normal(scale=1.5, size=(n, m.nv))
    return q, qd


def c_terms(q, qd):
    d = mujoco.MjData(ROBOT.model)
    d.qpos[:], d.qvel[:] = q, qd
    t = dynamics.mujoco_terms(ROBOT, d)
    return jax.tree.map(np.array, t)


@pytest.mark.timeout(300)
def test_mjx_matches_c_mujoco_on_random_states():
    """MJX and C MuJoCo agree to 1e-9 (float64, absolute, max over 60 random states)."""
    q, qd = random_states(60)
    fn = jax.jit(jax.vmap(dynamics.make_mjx_terms(ROBOT)))
    tj = jax.tree.map(np.asarray, fn(jnp.asarray(q), jnp.asarray(qd)))
    for i in range(len(q)):
        tc = c_terms(q[i], qd[i])
        for name in tc._fields:
            if getattr(tc, name) is None:  # L: neither producer has it here
                assert getattr(tj, name) is None, name
                continue
            a, b = getattr(tj, name)[i], getattr(tc, name)
            assert a.shape == b.shape, name
            scale = max(1.0, np.max(np.abs(b)))
            assert np.max(np.abs(a - b)) <= 1e-9 * scale, (name, i, np.max(np.abs(a - b)))


@pytest.mark.timeout(120)
def test_jdqd_matches_finite_difference():
    """J̇q̇ = d/dt [J(q + t q̇) q̇] at t = 0, central difference (h = 1e-6) to 1e-6 relative."""
    q, qd = random_states(10, seed=1)
    eps = 1e-6
    for i in range(len(q)):
        tc = c_terms(q[i], qd[i])
        tp = c_terms(q[i] + eps * qd[i], qd[i])
        tm = c_terms(q[i] - eps * qd[i], qd[i])
        fd = (tp.J @ qd[i] - tm.J @ qd[i]) / (2 * eps)
        err = np.max(np.abs(fd - tc.Jdqd))
        assert err <= 1e-6 * max(1.0, np.max(np.abs(tc.Jdqd))), err


@pytest.mark.timeout(120)
def test_inverse_dynamics_consistency():
    """M q̈ + h equals MuJoCo's RNE with acceleration (mj_rne flg_acc=1, which leaves out the
    rotor armature that M contains) and mj_inverse, to 1e-9 relative."""
    q, qd = random_states(20, seed=2)
    rng = np.random.default_rng(3)
    for i in range(len(q)):
        d = mujoco.MjData(ROBOT.model)
        d.qpos[:], d.qvel[:] = q[i], qd[i]
        t = dynamics.mujoco_terms(ROBOT, d)
        qdd = rng.normal(scale=5.0, size=ROBOT.nv)
        d.qacc[:] = qdd
        ref = np.zeros(ROBOT.nv)
        mujoco.mj_rne(ROBOT.model, d, 1, ref)
        ours = t.M @ qdd + t.h
        ref += ROBOT.model.dof_armature * qdd
        assert np.allclose(ours, ref, rtol=1e-9, atol=1e-9)
        # mj_inverse (joint limits disabled): qfrc_inverse = M q̈ + h − passive
        m2 = ROBOT.model
        old = m2.opt.disableflags
        m2.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_LIMIT
        mujoco.mj_inverse(m2, d)
        m2.opt.disableflags = old
        assert np.allclose(d.qfrc_inverse + d.qfrc_passive, ours, rtol=1e-9, atol=1e-8)


@pytest.mark.timeout(300)
def test_mjx_terms_grad_wrt_q_matches_finite_difference():
    """jax.grad through the MJX producer (w.r.t. q) vs central differences, 1e-6 relative."""
    q, qd = random_states(1, seed=4)
    fn = dynamics.make_mjx_terms(ROBOT)
    w = np.random.default_rng(5).normal(size=(ROBOT.nf, 6))

    def scalar(qq):
        t = fn(qq, jnp.asarray(qd[0]))
        return jnp.sum(t.M**2) + jnp.sum(t.h) + jnp.sum(w * t.Jdqd) + jnp.sum(t.pos)

    g = jax.jit(jax.grad(scalar))(jnp.asarray(q[0]))
    f = jax.jit(scalar)
    eps = 1e-6
    for i in range(0, ROBOT.nq, 3):
        e = np.zeros(ROBOT.nq)
        e[i] = eps
        fd = (f(q[0] + e) - f(q[0] - e)) / (2 * eps)
        assert abs(fd - g[i]) <= 1e-6 * max(1.0, abs(fd)), (i, fd, g[i])


def test_robot_spec():
    assert (ROBOT.nq, ROBOT.nv, ROBOT.nu, ROBOT.nf) == (15, 15, 15, 2)
    assert ROBOT.dof_names[0] == "lift"
    assert ROBOT.dofs(["left_shoulder_yaw", "right_shoulder_yaw"]) == (3, 10)
    assert ROBOT.frame("right_ee") == 1
    assert np.all(ROBOT.tau_max > 0) and np.all(ROBOT.tau_min == -ROBOT.tau_max)
    assert ROBOT.tau_max[ROBOT.dofs("left_wrist_pitch")[0]] < ROBOT.tau_max[1]


def test_robot_errors(tmp_path):
    with pytest.raises(ValueError, match="site 'nope' not found"):
        robot.load(frames=("left_ee", "nope"))
    with pytest.raises(ValueError, match="joint 'elbow' not found"):
        ROBOT.dofs("elbow")
    with pytest.raises(ValueError, match=r"tau_min must have shape \(15,\)"):
        robot.load(tau_min=np.zeros(3))
    with pytest.raises(ValueError, match="lower > upper"):
        robot.load(tau_min=np.ones(15), tau_max=np.zeros(15))
    with pytest.raises(ValueError, match="does not exist"):
        robot.load(tmp_path / "missing.xml")
    xml = tmp_path / "unactuated.xml"
    xml.write_text(
        '<mujoco><worldbody><body><joint name="j" type="hinge"/><geom size="0.1"/>'
        '<site name="s"/></body></worldbody></mujoco>'
    )
    with pytest.raises(ValueError, match="without a torque actuator"):
        robot.load(xml, frames=("s",))


# a tree with every joint type: free root, a ball, a body with two joints (hinge + slide)
TREE_XML = """<mujoco><worldbody><body><freejoint/><geom size=".1"/>
<body pos="0 0 .3"><joint type="ball"/><geom size=".1"/>
<body pos="0 .2 0"><joint type="hinge" axis="1 0 0"/><joint type="slide" axis="0 1 0"/>
<geom size=".05"/></body></body>
<body pos=".3 0 0"><joint type="hinge" axis="0 1 0"/><geom size=".1"/></body></body>
</worldbody></mujoco>"""


@pytest.mark.timeout(120)
@pytest.mark.parametrize("which", ["dual_arm", "all_joint_types"])
def test_com_vel_matches_mjx_and_c_mujoco(which):
    """``dynamics.com_vel`` (no tree recursion) equals ``mjx.com_vel`` and C ``mj_comVel``.

    float64, absolute, scaled by max(1, max |value|) per array, 1e-12, on 8 random states
    each: the dual arm (hinges, one slide) and a tree with a free joint, a ball and a
    two-joint body, where the masks' special cases (free-joint translation rows 0, a ball's
    three dofs crossing the same twist, earlier joints of the same body) all act.
    """
    from mujoco import mjx

    m = ROBOT.model if which == "dual_arm" else mujoco.MjModel.from_xml_string(TREE_XML)
    mx = mjx.put_model(m)
    rng = np.random.default_rng(3)

    def stages(cv):
        def f(dx):
            return cv(mx, mjx.com_pos(mx, mjx.kinematics(mx, dx)))
        return jax.jit(f)

    ours, ref = stages(dynamics.com_vel), stages(mjx.com_vel)
    d = mujoco.MjData(m)
    for _ in range(8):
        d.qpos[:] = m.qpos0 + 0.5 * rng.standard_normal(m.nq)
        mujoco.mj_normalizeQuat(m, d.qpos)
        d.qvel[:] = 1.5 * rng.standard_normal(m.nv)
        dx = mjx.make_data(mx).replace(qpos=jnp.asarray(d.qpos), qvel=jnp.asarray(d.qvel))
        a, b = ours(dx), ref(dx)
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        mujoco.mj_comVel(m, d)
        for name in ("cvel", "cdof_dot"):
            got = np.asarray(getattr(a, name))
            for want in (np.asarray(getattr(b, name)), getattr(d, name)):
                scale = max(1.0, np.max(np.abs(want)))  # one scale per array
                assert np.max(np.abs(got - want)) <= 1e-12 * scale, (name, which)
        assert np.any(np.asarray(a.cdof_dot) != 0)  # the comparison is not of zeros
