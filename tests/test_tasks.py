"""Tests for hqp_jax.math (SO(3) utilities) and hqp_jax.tasks (acceleration task rows).

Oracles: scipy's Rotation for exp/log/quaternions, the closed-form SO(3) left Jacobian for the
orientation-error rate, hand-computed numpy task rows, and central finite differences.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from hqp_jax import math as so3
from hqp_jax import tasks
from hqp_jax.dynamics import Terms


def _random_rot(rng: np.random.Generator) -> np.ndarray:
    return Rotation.from_rotvec(rng.normal(size=3)).as_matrix()


def _random_phi(rng: np.random.Generator, angle: float) -> np.ndarray:
    n = rng.normal(size=3)
    return angle * n / np.linalg.norm(n)


def _left_jacobian(phi: np.ndarray) -> np.ndarray:
    """Closed-form SO(3) left Jacobian: d/dt exp(phi) = [J_l(phi) phidot]_x exp(phi)."""
    th = np.linalg.norm(phi)
    K = np.array([[0, -phi[2], phi[1]], [phi[2], 0, -phi[0]], [-phi[1], phi[0], 0]])
    return np.eye(3) + (1 - np.cos(th)) / th**2 * K + (th - np.sin(th)) / th**3 * K @ K


def _random_terms(rng: np.random.Generator, nf: int = 2, nv: int = 7) -> Terms:
    return Terms(
        q=jnp.asarray(rng.normal(size=nv)),
        qd=jnp.asarray(rng.normal(size=nv)),
        M=jnp.eye(nv),
        h=jnp.asarray(rng.normal(size=nv)),
        J=jnp.asarray(rng.normal(size=(nf, 6, nv))),
        Jdqd=jnp.asarray(rng.normal(size=(nf, 6))),
        pos=jnp.asarray(rng.normal(size=(nf, 3))),
        rot=jnp.asarray(np.stack([_random_rot(rng) for _ in range(nf)])),
        vel=jnp.asarray(rng.normal(size=(nf, 6))),
    )


ANGLES = [0.0, 1e-12, 1e-8, 1e-4, 0.05, 0.3, 1.0, 2.0, 3.0, np.pi - 1e-3, np.pi - 1e-7]


# ----------------------------------------------------------------------------- math


@pytest.mark.timeout(120)
def test_skew_vee():
    rng = np.random.default_rng(0)
    v, u = rng.normal(size=3), rng.normal(size=3)
    K = so3.skew(jnp.asarray(v))
    np.testing.assert_allclose(K @ u, np.cross(v, u), atol=1e-15)
    np.testing.assert_allclose(K, -K.T, atol=0)
    np.testing.assert_allclose(so3.vee(K), v, atol=1e-15)
    # Batched.
    vb = rng.normal(size=(4, 2, 3))
    np.testing.assert_allclose(so3.vee(so3.skew(jnp.asarray(vb))), vb, atol=1e-15)


@pytest.mark.timeout(120)
@pytest.mark.parametrize("angle", ANGLES)
def test_exp_log_vs_scipy(angle):
    """exp and log agree with scipy to 1e-12 and round-trip, from 0 to just below pi."""
    rng = np.random.default_rng(1)
    for _ in range(5):
        phi = _random_phi(rng, angle)
        R = so3.so3_exp(jnp.asarray(phi))
        np.testing.assert_allclose(R, Rotation.from_rotvec(phi).as_matrix(), atol=1e-12)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-14)
        np.testing.assert_allclose(so3.so3_log(R), phi, atol=1e-12)


@pytest.mark.timeout(120)
def test_log_at_pi():
    """At exactly pi, log returns a rotation vector of norm pi that reproduces R."""
    rng = np.random.default_rng(2)
    for _ in range(5):
        phi = _random_phi(rng, np.pi)
        R = Rotation.from_rotvec(phi).as_matrix()
        out = np.asarray(so3.so3_log(jnp.asarray(R)))
        np.testing.assert_allclose(np.linalg.norm(out), np.pi, atol=1e-12)
        np.testing.assert_allclose(so3.so3_exp(out), R, atol=1e-12)
    for axis in np.eye(3):  # axis-aligned half turns hit each Shepperd branch
        R = Rotation.from_rotvec(np.pi * axis).as_matrix()
        np.testing.assert_allclose(np.abs(so3.so3_log(jnp.asarray(R))), np.pi * axis, atol=1e-12)


@pytest.mark.timeout(120)
def test_quaternions_vs_scipy():
    rng = np.random.default_rng(3)
    for _ in range(10):
        q = rng.normal(size=4)  # not unit on purpose
        R_ref = Rotation.from_quat(np.roll(q, -1)).as_matrix()  # scipy is xyzw
        np.testing.assert_allclose(so3.quat_to_mat(jnp.asarray(q)), R_ref, atol=1e-14)
        qu = q / np.linalg.norm(q) * np.sign(q[0])
        np.testing.assert_allclose(so3.mat_to_quat(jnp.asarray(R_ref)), qu, atol=1e-13)
        p = rng.normal(size=4)
        pq = so3.quat_mul(jnp.asarray(p), jnp.asarray(q))
        np.testing.assert_allclose(
            so3.quat_to_mat(pq), so3.quat_to_mat(p) @ so3.quat_to_mat(q), atol=1e-13
        )
        qqc = so3.quat_mul(jnp.asarray(qu), so3.quat_conj(jnp.asarray(qu)))
        np.testing.assert_allclose(qqc, [1, 0, 0, 0], atol=1e-15)


@pytest.mark.timeout(120)
@pytest.mark.parametrize("angle", ANGLES)
def test_orientation_error_recovers_phi(angle):
    """R_d = exp(phi) R  ->  orientation_error(R_d, R) = phi, to 1e-12."""
    rng = np.random.default_rng(4)
    for _ in range(5):
        R = _random_rot(rng)
        phi = _random_phi(rng, angle)
        R_d = Rotation.from_rotvec(phi).as_matrix() @ R
        e = so3.orientation_error(jnp.asarray(R_d), jnp.asarray(R))
        np.testing.assert_allclose(e, phi, atol=1e-12)


@pytest.mark.timeout(120)
@pytest.mark.parametrize("angle", [0.0, 0.4, 2.5])
def test_orientation_error_rate(angle):
    """Along R(t) = exp(t [w]) R and R_d(t) = exp(t [w_d]) R_d: autodiff rate of e equals the
    central FD (1e-8), and satisfies J_l(e) de/dt = w_d - exp(e) w (closed-form J_l, 1e-10)."""
    rng = np.random.default_rng(5)
    R = jnp.asarray(_random_rot(rng))
    e0 = _random_phi(rng, angle)
    R_d = so3.so3_exp(jnp.asarray(e0)) @ R
    w, w_d = jnp.asarray(rng.normal(size=3)), jnp.asarray(rng.normal(size=3))

    def e_of_t(t):
        return so3.orientation_error(so3.so3_exp(t * w_d) @ R_d, so3.so3_exp(t * w) @ R)

    t0 = jnp.asarray(0.0)
    e, de = jax.jvp(e_of_t, (t0,), (jnp.ones(()),))
    np.testing.assert_allclose(e, e0, atol=1e-12)
    eps = 1e-5
    fd = (e_of_t(t0 + eps) - e_of_t(t0 - eps)) / (2 * eps)
    np.testing.assert_allclose(de, fd, atol=1e-8)
    if angle == 0.0:
        np.testing.assert_allclose(de, w_d - w, atol=1e-12)
    else:
        lhs = _left_jacobian(e0) @ np.asarray(de)
        rhs = np.asarray(w_d) - Rotation.from_rotvec(e0).as_matrix() @ np.asarray(w)
        np.testing.assert_allclose(lhs, rhs, atol=1e-10)


@pytest.mark.timeout(120)
def test_gradients_finite_at_identity_and_pi():
    """Derivatives exist (no NaN) at the removable singularities and match FD elsewhere.

    (The derivative functions are jitted, each compiled once for the points it is evaluated
    at; eagerly, every primitive of their branches compiled on its own: ~370 compiles.)"""
    eye = jnp.eye(3)
    jac_log, jac_exp = jax.jit(jax.jacfwd(so3.so3_log)), jax.jit(jax.jacfwd(so3.so3_exp))
    jac_log_rev = jax.jit(jax.jacrev(so3.so3_log))
    jac_log_exp = jax.jit(jax.jacfwd(lambda x: so3.so3_log(so3.so3_exp(x))))
    # d log(I + [w]) = w : the Jacobian of log at I is the vee map.
    J = jac_log(eye)
    w = np.array([0.3, -0.2, 0.5])
    np.testing.assert_allclose(jnp.einsum("iab,ab->i", J, so3.skew(w)), w, atol=1e-14)
    # exp at 0: d exp(0)[v] = [v]; second derivatives finite.
    Jexp = jac_exp(jnp.zeros(3))
    np.testing.assert_allclose(jnp.einsum("abi,i->ab", Jexp, w), so3.skew(w), atol=1e-14)
    H = jax.jit(jax.hessian(lambda p: jnp.sum(so3.so3_exp(p) ** 3)))(jnp.zeros(3))
    assert np.all(np.isfinite(H))
    # Gradient of a loss on the orientation error at zero error.
    R = jnp.asarray(_random_rot(np.random.default_rng(6)))
    g = jax.jit(jax.grad(
        lambda Rd: jnp.sum(so3.orientation_error(Rd, R) ** 2 + so3.orientation_error(Rd, R))
    ))(R)
    assert np.all(np.isfinite(g))
    # At angle pi (every Shepperd branch) and just below it.
    for phi in [
        np.pi * np.eye(3)[0],
        np.array([0.0, 0.0, np.pi]),
        _random_phi(np.random.default_rng(7), np.pi - 1e-9),
    ]:
        Rpi = so3.so3_exp(jnp.asarray(phi))
        assert np.all(np.isfinite(jac_log(Rpi)))
        assert np.all(np.isfinite(jac_log_rev(Rpi)))
        assert np.all(np.isfinite(jac_exp(jnp.asarray(phi))))
    # Generic point: jvp of log∘exp is the identity (FD-free oracle), 1e-10.
    p = jnp.asarray([0.4, -1.1, 0.7])
    np.testing.assert_allclose(jac_log_exp(p), np.eye(3), atol=1e-10)
    # And small angles just above / below the Taylor switch (1e-10).
    for a in [0.0999, 0.1001, 0.00999, 0.01001]:
        p = jnp.asarray(_random_phi(np.random.default_rng(8), a))
        np.testing.assert_allclose(jac_log_exp(p), np.eye(3), atol=1e-10)


@pytest.mark.timeout(120)
def test_float32_and_batching():
    """float32 in -> float32 out (1e-5 vs the float64 oracle); leading batch dims work."""
    rng = np.random.default_rng(9)
    phis = np.stack([_random_phi(rng, a) for a in [0.0, 1e-4, 0.5, 3.0, np.pi - 1e-3]])
    R32 = so3.so3_exp(jnp.asarray(phis, jnp.float32))
    assert R32.dtype == jnp.float32
    np.testing.assert_allclose(R32, Rotation.from_rotvec(phis).as_matrix(), atol=1e-6)
    back = so3.so3_log(R32)
    assert back.dtype == jnp.float32
    np.testing.assert_allclose(back, phis, atol=2e-5)
    q32 = so3.mat_to_quat(R32)
    assert q32.dtype == jnp.float32
    g = jax.grad(lambda R: jnp.sum(so3.so3_log(R)))(jnp.eye(3, dtype=jnp.float32))
    assert g.dtype == jnp.float32 and np.all(np.isfinite(g))
    # vmap agrees with native batching.
    np.testing.assert_allclose(
        jax.vmap(so3.so3_log)(so3.so3_exp(jnp.asarray(phis))), phis, atol=1e-12
    )


# ----------------------------------------------------------------------------- tasks


@pytest.mark.timeout(120)
def test_frame_rows_values():
    rng = np.random.default_rng(10)
    terms = _random_terms(rng)
    f = 1
    phi = np.array([0.2, -0.1, 0.3])
    target = tasks.FrameTarget(
        pos=terms.pos[f] + jnp.asarray([0.1, -0.2, 0.05]),
        rot=so3.so3_exp(jnp.asarray(phi)) @ terms.rot[f],
        vel=jnp.asarray(rng.normal(size=6)),
        acc=jnp.asarray(rng.normal(size=6)),
    )
    e = np.concatenate([[0.1, -0.2, 0.05], phi])
    ev = np.asarray(target.vel - terms.vel[f])
    # Full rows, scalar gains.
    task = tasks.FrameTask(frame=f, name="ee")
    out = tasks.frame_rows(
        task, terms, target, tasks.Gains(kp=jnp.asarray(100.0), kv=jnp.asarray(20.0))
    )
    b_ref = np.asarray(target.acc) + 100.0 * e + 20.0 * ev - np.asarray(terms.Jdqd[f])
    np.testing.assert_allclose(out.A, terms.J[f], atol=0)
    np.testing.assert_allclose(out.b, b_ref, atol=1e-12)
    # Row subset with per-row gains, applied in the order of `rows`.
    rows = (4, 0, 2)
    task = tasks.FrameTask(frame=f, rows=rows)
    assert task.m == 3
    kp, kv = np.array([1.0, 2.0, 3.0]), np.array([0.5, 0.25, 4.0])
    out = tasks.frame_rows(task, terms, target, tasks.Gains(kp=jnp.asarray(kp), kv=jnp.asarray(kv)))
    r = list(rows)
    b_ref = np.asarray(target.acc)[r] + kp * e[r] + kv * ev[r] - np.asarray(terms.Jdqd[f])[r]
    assert out.A.shape == (3, terms.qd.shape[0]) and out.b.shape == (3,)
    np.testing.assert_allclose(out.A, np.asarray(terms.J[f])[r], atol=0)
    np.testing.assert_allclose(out.b, b_ref, atol=1e-12)


@pytest.mark.timeout(120)
def test_hold_target_is_pure_damping():
    rng = np.random.default_rng(11)
    terms = _random_terms(rng)
    tgt = tasks.hold_target(terms, 0)
    np.testing.assert_allclose(tgt.pos, terms.pos[0], atol=0)
    np.testing.assert_allclose(tgt.vel, np.zeros(6), atol=0)
    out = tasks.frame_rows(
        tasks.FrameTask(0), terms, tgt, tasks.Gains(jnp.asarray(50.0), jnp.asarray(3.0))
    )
    np.testing.assert_allclose(out.b, -3.0 * terms.vel[0] - terms.Jdqd[0], atol=1e-12)


@pytest.mark.timeout(120)
def test_joint_rows_values_and_stack():
    rng = np.random.default_rng(12)
    terms = _random_terms(rng, nv=7)
    task = tasks.JointTask(dofs=(5, 1), name="posture")
    assert task.m == 2
    tgt = tasks.JointTarget(
        q=jnp.asarray([0.1, 0.2]), qd=jnp.asarray([0.3, -0.4]), qdd=jnp.asarray([1.0, 2.0])
    )
    kp, kv = np.array([10.0, 20.0]), 2.0
    out = tasks.joint_rows(task, terms, tgt, tasks.Gains(jnp.asarray(kp), jnp.asarray(kv)))
    q, qd = np.asarray(terms.q), np.asarray(terms.qd)
    b_ref = (
        np.array([1.0, 2.0])
        + kp * (np.array([0.1, 0.2]) - q[[5, 1]])
        + kv * (np.array([0.3, -0.4]) - qd[[5, 1]])
    )
    A_ref = np.zeros((2, 7))
    A_ref[0, 5] = A_ref[1, 1] = 1.0
    np.testing.assert_allclose(out.A, A_ref, atol=0)
    np.testing.assert_allclose(out.b, b_ref, atol=1e-12)
    # Pure damping (eq. 22): kp = 0, zero targets.
    z = jnp.zeros(2)
    damp = tasks.joint_rows(
        task, terms, tasks.JointTarget(z, z, z), tasks.Gains(jnp.asarray(0.0), jnp.asarray(5.0))
    )
    np.testing.assert_allclose(damp.b, -5.0 * qd[[5, 1]], atol=1e-12)
    # Stack.
    fr = tasks.frame_rows(
        tasks.FrameTask(0, rows=(0, 1)),
        terms,
        tasks.hold_target(terms, 0),
        tasks.Gains(jnp.asarray(1.0), jnp.asarray(1.0)),
    )
    st = tasks.stack([fr, out])
    np.testing.assert_allclose(st.A, np.concatenate([fr.A, out.A]), atol=0)
    np.testing.assert_allclose(st.b, np.concatenate([fr.b, out.b]), atol=0)
    with pytest.raises(ValueError, match="rows"):
        tasks.stack([])
    with pytest.raises(ValueError, match="dofs"):
        tasks.joint_rows(
            tasks.JointTask(dofs=(7,)),
            terms,
            tasks.JointTarget(z[:1], z[:1], z[:1]),
            tasks.Gains(jnp.asarray(0.0), jnp.asarray(5.0)),
        )
    # A wrong-length target broadcast silently to a 3-entry b against a 1-row A.
    with pytest.raises(ValueError, match=r"b of shape \(3,\), expected \(1,\)"):
        tasks.joint_rows(
            tasks.JointTask(dofs=(2,)),
            terms,
            tasks.JointTarget(jnp.zeros(3), z[:1], z[:1]),
            tasks.Gains(jnp.asarray(1.0), jnp.asarray(5.0)),
        )


@pytest.mark.timeout(120)
def test_closed_loop_pd_converges():
    """With J = I (task space = joint space), xdd = qdd + Jdqd and qdd solving A qdd = b, the PD
    law drives position and orientation errors to zero (criterion 1e-8 after 10 s)."""
    dt, steps = 1e-3, 10_000
    kp, kv = 100.0, 20.0  # critically damped, time constant 0.1 s
    drift = jnp.asarray([0.7, -0.3, 0.2, 0.5, -0.4, 0.1])
    task = tasks.FrameTask(0)
    R_d = so3.so3_exp(jnp.asarray([0.3, -0.5, 0.8]))
    target = tasks.FrameTarget(
        pos=jnp.asarray([0.4, -0.2, 1.0]), rot=R_d, vel=jnp.zeros(6), acc=jnp.zeros(6)
    )
    gains = tasks.Gains(jnp.asarray(kp), jnp.asarray(kv))

    def step(carry, _):
        x, R, v = carry
        terms = Terms(
            q=jnp.zeros(6),
            qd=v,
            M=jnp.eye(6),
            h=jnp.zeros(6),
            J=jnp.eye(6)[None],
            Jdqd=drift[None],
            pos=x[None],
            rot=R[None],
            vel=v[None],
        )
        rows = tasks.frame_rows(task, terms, target, gains)
        qdd = jnp.linalg.solve(rows.A, rows.b)
        xdd = qdd + drift  # the plant: xdd = J qdd + Jdot qd
        v = v + dt * xdd  # semi-implicit Euler: velocity first
        x = x + dt * v[:3]
        R = so3.so3_exp(dt * v[3:]) @ R
        return (x, R, v), None

    (x, R, v), _ = jax.lax.scan(step, (jnp.zeros(3), jnp.eye(3), jnp.zeros(6)), None, length=steps)
    assert np.max(np.abs(x - target.pos)) < 1e-8
    assert np.max(np.abs(so3.orientation_error(R_d, R))) < 1e-8
    assert np.max(np.abs(v)) < 1e-8


@pytest.mark.timeout(120)
def test_no_retrace_on_new_gains_and_targets():
    rng = np.random.default_rng(13)
    terms = _random_terms(rng)
    ftask = tasks.FrameTask(0, rows=(0, 1, 2, 5))
    jtask = tasks.JointTask(dofs=(0, 3))
    traces = []

    @jax.jit
    def build(terms, ftarget, fgains, jtarget, jgains):
        traces.append(1)
        return tasks.stack(
            [
                tasks.frame_rows(ftask, terms, ftarget, fgains),
                tasks.joint_rows(jtask, terms, jtarget, jgains),
            ]
        )

    jt = tasks.JointTarget(jnp.zeros(2), jnp.zeros(2), jnp.zeros(2))
    out1 = build(
        terms,
        tasks.hold_target(terms, 0),
        tasks.Gains(jnp.asarray(1.0), jnp.asarray(2.0)),
        jt,
        tasks.Gains(jnp.ones(2), jnp.ones(2)),
    )
    jt2 = tasks.JointTarget(jnp.ones(2), jnp.ones(2), jnp.ones(2))
    tgt2 = tasks.hold_target(terms, 1)
    out2 = build(
        terms,
        tgt2,
        tasks.Gains(jnp.asarray(7.0), jnp.asarray(3.0)),
        jt2,
        tasks.Gains(jnp.asarray([4.0, 5.0]), jnp.asarray([6.0, 7.0])),
    )
    assert len(traces) == 1
    assert not np.allclose(out1.b, out2.b)
    # Same specs constructed anew are equal and hash equal (usable as static jit args).
    assert tasks.FrameTask(0, rows=[0, 1, 2, 5]) == ftask
    assert hash(tasks.JointTask(dofs=[0, 3])) == hash(jtask)


@pytest.mark.timeout(120)
def test_validation_errors():
    for bad in [(), (0, 0), (6,), (-1,), (1.5,), (True,), "ab"]:
        with pytest.raises(ValueError, match="rows"):
            tasks.FrameTask(0, rows=bad)
    for bad in [-1, 1.0, True, None]:
        with pytest.raises(ValueError, match="frame"):
            tasks.FrameTask(bad)
    for bad in [(), (1, 1), (-1,), (0.5,), (False,), 3]:
        with pytest.raises(ValueError, match="dofs"):
            tasks.JointTask(dofs=bad)
    # numpy ints are accepted and normalised to Python ints.
    t = tasks.FrameTask(np.int64(1), rows=np.array([3, 4]))
    assert t.rows == (3, 4) and type(t.frame) is int
    assert tasks.JointTask(dofs=np.arange(3)).dofs == (0, 1, 2)


@pytest.mark.timeout(120)
@pytest.mark.parametrize("angle", [0.0, 1e-6, 0.0999, 0.1001, 1.0, 3.0, 4.5])
def test_left_jacobian(angle):
    """so3_left_jacobian vs the closed form (1e-12) and vs its definition through autodiff of
    exp: [J_l(phi) v]_x = (d/ds exp(phi + s v)) exp(phi)^T (1e-12)."""
    rng = np.random.default_rng(14)
    phi = _random_phi(rng, angle) if angle > 0 else np.zeros(3)
    Jl = so3.so3_left_jacobian(jnp.asarray(phi))
    if angle > 0.05:  # the numpy closed form cancels catastrophically at tiny angles
        np.testing.assert_allclose(Jl, _left_jacobian(phi), atol=1e-12)
    v = jnp.asarray(rng.normal(size=3))
    E, dE = jax.jvp(so3.so3_exp, (jnp.asarray(phi),), (v,))
    np.testing.assert_allclose(Jl @ v, so3.vee(dE @ E.T), atol=1e-12)
    assert np.all(np.isfinite(jax.jacfwd(so3.so3_left_jacobian)(jnp.asarray(phi))))
