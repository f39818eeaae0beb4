"""Tests for hqp_jax.trajectory.

Oracles: scipy's clamped CubicSpline, the analytic minimum-jerk polynomial, the waypoints
themselves, and central finite differences (tolerances stated per check).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.interpolate
from scipy.spatial.transform import Rotation

from hqp_jax import math as so3
from hqp_jax import tasks, trajectory

T_KNOTS = np.array([0.0, 0.4, 1.1, 1.5, 2.3])


def _points(seed: int = 0, d: int = 3) -> np.ndarray:
    return np.random.default_rng(seed).normal(size=(T_KNOTS.size, d))


def _sample_times(n: int = 40, margin: float = 1e-3) -> np.ndarray:
    """Random times away from the knots by at least `margin` (so FD stencils do not straddle)."""
    rng = np.random.default_rng(42)
    t = rng.uniform(T_KNOTS[0], T_KNOTS[-1], size=4 * n)
    keep = np.min(np.abs(t[:, None] - T_KNOTS[None]), axis=1) > margin
    return t[keep][:n]


# Spline as a (traced) argument, so each shape compiles once per test session.
_eval = jax.jit(jax.vmap(trajectory.evaluate, in_axes=(None, 0)))
_eval_orientation = jax.jit(jax.vmap(trajectory.evaluate_orientation, in_axes=(None, 0)))


# ----------------------------------------------------------------------------- cubic spline


@pytest.mark.timeout(120)
def test_spline_matches_scipy_clamped():
    """Same spline as scipy's clamped CubicSpline (value and two derivatives, 1e-11)."""
    y = _points(0)
    v0, v1 = np.array([0.5, -1.0, 0.0]), np.array([2.0, 0.3, -0.7])
    sp = trajectory.cubic_spline(
        jnp.asarray(T_KNOTS), jnp.asarray(y), jnp.asarray(v0), jnp.asarray(v1)
    )
    ref = scipy.interpolate.CubicSpline(T_KNOTS, y, bc_type=((1, v0), (1, v1)))
    ts = np.linspace(T_KNOTS[0], T_KNOTS[-1], 57)
    x, xd, xdd = _eval(sp, ts)
    np.testing.assert_allclose(x, ref(ts), atol=1e-11)
    np.testing.assert_allclose(xd, ref(ts, 1), atol=1e-11)
    np.testing.assert_allclose(xdd, ref(ts, 2), atol=1e-10)


@pytest.mark.timeout(120)
def test_spline_knots_and_end_velocities():
    y = _points(1)
    sp0 = trajectory.cubic_spline(jnp.asarray(T_KNOTS), jnp.asarray(y))
    v0, v1 = np.array([1.0, 2.0, 3.0]), np.array([-1.0, 0.0, 0.5])
    sp1 = trajectory.cubic_spline(jnp.asarray(T_KNOTS), jnp.asarray(y), v0, v1)
    for sp, (a, b) in [(sp0, (np.zeros(3), np.zeros(3))), (sp1, (v0, v1))]:
        x, xd, _ = _eval(sp, T_KNOTS)
        np.testing.assert_allclose(x, y, atol=1e-12)  # through the knots
        np.testing.assert_allclose(xd[0], a, atol=1e-12)  # clamped ends
        np.testing.assert_allclose(xd[-1], b, atol=1e-12)


@pytest.mark.timeout(120)
def test_spline_c2_continuity_at_knots():
    """Left/right limits at interior knots: exact from the segment polynomials (1e-10) and
    sampled at t_k -/+ 1e-9 through `evaluate` (1e-6, i.e. a few |derivative| * 2e-9)."""
    y = _points(2)
    sp = trajectory.cubic_spline(jnp.asarray(T_KNOTS), jnp.asarray(y), jnp.ones(3), -jnp.ones(3))
    c = np.asarray(sp.coeffs)
    h = np.diff(T_KNOTS)
    for i in range(1, T_KNOTS.size - 1):
        s = h[i - 1]
        left = c[i - 1]
        x_l = left[0] + left[1] * s + left[2] * s**2 + left[3] * s**3
        xd_l = left[1] + 2 * left[2] * s + 3 * left[3] * s**2
        xdd_l = 2 * left[2] + 6 * left[3] * s
        np.testing.assert_allclose(x_l, c[i, 0], atol=1e-10)
        np.testing.assert_allclose(xd_l, c[i, 1], atol=1e-10)
        np.testing.assert_allclose(xdd_l, 2 * c[i, 2], atol=1e-10)
        lo = trajectory.evaluate(sp, T_KNOTS[i] - 1e-9)
        hi = trajectory.evaluate(sp, T_KNOTS[i] + 1e-9)
        for a, b in zip(lo, hi, strict=True):
            np.testing.assert_allclose(a, b, atol=1e-6)


@pytest.mark.timeout(120)
def test_spline_derivatives_vs_finite_differences():
    """xd vs central FD of x and xdd vs central FD of xd, step 1e-6 (tolerance 1e-7)."""
    sp = trajectory.cubic_spline(jnp.asarray(T_KNOTS), jnp.asarray(_points(3)), jnp.ones(3))
    ts = _sample_times()
    eps = 1e-6
    x_p, xd_p, _ = _eval(sp, ts + eps)
    x_m, xd_m, _ = _eval(sp, ts - eps)
    _, xd, xdd = _eval(sp, ts)
    np.testing.assert_allclose(xd, (x_p - x_m) / (2 * eps), atol=1e-7)
    np.testing.assert_allclose(xdd, (xd_p - xd_m) / (2 * eps), atol=1e-7)
    # Autodiff in t agrees exactly with the analytic derivative inside the range.
    dx = jax.vmap(jax.jacfwd(lambda t: trajectory.evaluate(sp, t)[0]))(jnp.asarray(ts))
    np.testing.assert_allclose(dx, xd, atol=1e-12)


@pytest.mark.timeout(120)
def test_spline_holds_outside_range():
    y = _points(4)
    sp = trajectory.cubic_spline(jnp.asarray(T_KNOTS), jnp.asarray(y))
    for t, end in [(-1.0, y[0]), (T_KNOTS[-1] + 0.5, y[-1])]:
        x, xd, xdd = trajectory.evaluate(sp, t)
        np.testing.assert_allclose(x, end, atol=1e-12)
        np.testing.assert_allclose(xd, 0.0, atol=0)
        np.testing.assert_allclose(xdd, 0.0, atol=0)


@pytest.mark.timeout(120)
@pytest.mark.parametrize("n_knots", [5, 200])  # the compared and the unrolled search
def test_segment_search_is_numpys_and_compiles_no_loop(n_knots):
    """The spline's segment index equals numpy's ``searchsorted(side="right")`` exactly (at
    the knots, between them, outside, repeated knots, ±inf; 0 for NaN) and its program has
    no loop (JAX's default search is one: a host round trip per iteration on a GPU)."""
    rng = np.random.default_rng(n_knots)
    tk = np.sort(rng.uniform(0.0, 3.0, n_knots))
    tk[n_knots // 2] = tk[n_knots // 2 - 1]  # a repeated knot
    t = np.concatenate([tk, 0.5 * (tk[1:] + tk[:-1]), rng.uniform(-1.0, 4.0, 50),
                        [-np.inf, np.inf, tk[0] - 1e-12, tk[-1] + 1e-12]])
    seg = jax.jit(jax.vmap(trajectory._segment, in_axes=(None, 0)))
    np.testing.assert_array_equal(np.asarray(seg(jnp.asarray(tk), jnp.asarray(t))),
                                  np.searchsorted(tk, t, side="right"))
    assert int(trajectory._segment(jnp.asarray(tk), jnp.nan)) == 0  # numpy sorts NaN last: K
    sp = trajectory.cubic_spline(np.linspace(0.0, 1.0, n_knots), _points(0)[:1].repeat(
        n_knots, axis=0))
    assert not _loops(jax.make_jaxpr(trajectory.evaluate)(sp, 0.3).jaxpr)


def _loops(jaxpr) -> list[str]:
    """The loop primitives (``while``, ``scan``: both a while loop in XLA) anywhere in
    ``jaxpr``, nested jaxprs included."""
    found = []
    for eqn in jaxpr.eqns:
        if eqn.primitive.name in ("while", "scan"):
            found.append(eqn.primitive.name)
        for v in eqn.params.values():
            for j in (v if isinstance(v, (tuple, list)) else (v,)):
                inner = getattr(j, "jaxpr", j)  # a ClosedJaxpr's, or a Jaxpr itself
                if hasattr(inner, "eqns"):
                    found += _loops(inner)
    return found


@pytest.mark.timeout(120)
def test_spline_validation_and_gradient():
    with pytest.raises(ValueError, match="points"):
        trajectory.cubic_spline(jnp.asarray(T_KNOTS), jnp.zeros(5))
    with pytest.raises(ValueError, match="knots"):
        trajectory.cubic_spline(jnp.zeros(1), jnp.zeros((1, 2)))
    # Repeated knots gave NaN coefficients, decreasing ones a silently wrong search.
    for bad in ([0.0, 1.0, 1.0], [0.0, 2.0, 1.0], [0.0, np.nan, 1.0]):
        with pytest.raises(ValueError, match="strictly increasing"):
            trajectory.cubic_spline(jnp.asarray(bad), jnp.zeros((3, 2)))
    # Traced knots are not checked (no concrete values), and still build.
    jax.jit(trajectory.cubic_spline)(jnp.asarray(T_KNOTS), jnp.asarray(_points(5)))
    # Differentiable w.r.t. the waypoints: x(t) is linear in the points, so the gradient is the
    # cardinal basis; check it against a finite difference (1e-8).
    y = jnp.asarray(_points(5))
    t = 0.77

    def loss(p):
        return jnp.sum(trajectory.evaluate(trajectory.cubic_spline(T_KNOTS, p), t)[0])

    g = jax.grad(loss)(y)
    dy = jnp.zeros_like(y).at[2, 1].set(1.0)
    fd = (loss(y + 1e-5 * dy) - loss(y - 1e-5 * dy)) / 2e-5
    np.testing.assert_allclose(g[2, 1], fd, atol=1e-8)


# ----------------------------------------------------------------------------- min jerk


@pytest.mark.timeout(120)
def test_min_jerk():
    x0, x1, T = jnp.asarray([0.0, 1.0, -2.0]), jnp.asarray([1.0, -1.0, 0.5]), 1.7
    for t, x_ref in [(0.0, x0), (T, x1), (-0.5, x0), (T + 1.0, x1)]:
        x, xd, xdd = trajectory.min_jerk(x0, x1, T, t)
        np.testing.assert_allclose(x, x_ref, atol=1e-15)
        np.testing.assert_allclose(xd, 0.0, atol=1e-15)
        np.testing.assert_allclose(xdd, 0.0, atol=1e-12)
    # Midpoint: half way, peak speed 15/8 |dx| / T, zero acceleration (symmetry).
    x, xd, xdd = trajectory.min_jerk(x0, x1, T, T / 2)
    np.testing.assert_allclose(x, (x0 + x1) / 2, atol=1e-15)
    np.testing.assert_allclose(xd, 1.875 * (x1 - x0) / T, atol=1e-14)
    np.testing.assert_allclose(xdd, 0.0, atol=1e-12)
    # Derivatives vs central FD (step 1e-6, tolerance 1e-7), under jit + vmap.
    ts = jnp.linspace(0.05, T - 0.05, 23)
    eps = 1e-6
    f = jax.jit(jax.vmap(lambda t: trajectory.min_jerk(x0, x1, T, t)))
    (xp, xdp, _), (xm, xdm, _), (_, xd, xdd) = f(ts + eps), f(ts - eps), f(ts)
    np.testing.assert_allclose(xd, (xp - xm) / (2 * eps), atol=1e-7)
    np.testing.assert_allclose(xdd, (xdp - xdm) / (2 * eps), atol=1e-7)
    # Integer inputs give the float profile (the duration used to be cast to int: T = 0.5 → 0).
    for args in ((0, 1, 1, 0.5), (0, 1, 0.5, 0.25), (0, 3, 2, 0.3)):
        got = trajectory.min_jerk(*args)
        want = trajectory.min_jerk(*(float(a) for a in args))
        for g, w in zip(got, want, strict=True):
            assert jnp.issubdtype(g.dtype, jnp.floating)
            np.testing.assert_allclose(g, w, rtol=1e-15)
    for T_bad in (0.0, -1.0, np.nan):
        with pytest.raises(ValueError, match="duration must be finite and > 0"):
            trajectory.min_jerk(x0, x1, T_bad, 0.1)


# ----------------------------------------------------------------------------- orientation


def _waypoint_rots(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    R = [Rotation.from_rotvec(rng.normal(size=3)).as_matrix()]
    for _ in range(T_KNOTS.size - 1):  # consecutive waypoints < pi apart
        R.append(Rotation.from_rotvec(0.8 * rng.normal(size=3)).as_matrix() @ R[-1])
    return np.stack(R)


def _omega_fd(spline, ts, eps):
    """omega^ ~ (R(t+e) - R(t-e)) / 2e R(t)^T, error O(e^2)."""
    Rp, Rm, R0 = (_eval_orientation(spline, s)[0] for s in (ts + eps, ts - eps, ts))
    return so3.vee((Rp - Rm) / (2 * eps) @ jnp.swapaxes(R0, -1, -2))


@pytest.mark.timeout(120)
def test_orientation_spline_waypoints_and_fd():
    Rs = _waypoint_rots(0)
    w0, w1 = np.array([0.3, -0.2, 0.1]), np.array([-0.5, 0.4, 1.0])
    sp = trajectory.orientation_spline(jnp.asarray(T_KNOTS), jnp.asarray(Rs), w0, w1)
    f = lambda t: trajectory.evaluate_orientation(sp, t)
    R, omega, _ = _eval_orientation(sp, T_KNOTS)
    np.testing.assert_allclose(R, Rs, atol=1e-12)  # passes through the waypoints
    np.testing.assert_allclose(omega[0], w0, atol=1e-12)  # end angular velocities
    np.testing.assert_allclose(omega[-1], w1, atol=1e-12)
    ts = _sample_times()
    R, omega, alpha = _eval_orientation(sp, ts)
    np.testing.assert_allclose(
        np.einsum("nij,nkj->nik", R, R), np.broadcast_to(np.eye(3), R.shape), atol=1e-13
    )
    # omega vs FD of R (step 1e-5: O(e^2) truncation ~1e-10, tolerance 1e-8).
    np.testing.assert_allclose(omega, _omega_fd(sp, ts, 1e-5), atol=1e-8)
    # alpha vs central FD of omega (step 1e-6, tolerance 1e-7).
    eps = 1e-6
    wp, wm = _eval_orientation(sp, ts + eps)[1], _eval_orientation(sp, ts - eps)[1]
    np.testing.assert_allclose(alpha, (wp - wm) / (2 * eps), atol=1e-7)
    # Holds the end orientation outside the range.
    R_end, w_end, a_end = f(T_KNOTS[-1] + 1.0)
    np.testing.assert_allclose(R_end, Rs[-1], atol=1e-12)
    np.testing.assert_allclose(w_end, 0.0, atol=0)
    np.testing.assert_allclose(a_end, 0.0, atol=0)


@pytest.mark.timeout(120)
def test_orientation_spline_unwraps_large_sweep():
    """A sweep about a fixed axis past pi: omega is the derivative of the splined angle (scipy
    clamped spline oracle, 1e-10) and the rotation stays about that axis."""
    axis = np.array([1.0, 2.0, -0.5])
    axis /= np.linalg.norm(axis)
    angles = np.array([0.0, 1.2, 2.6, 4.0, 5.5])  # beyond pi, steps < pi
    R0 = Rotation.from_rotvec([0.2, 0.1, -0.3]).as_matrix()
    Rs = np.stack([Rotation.from_rotvec(a * axis).as_matrix() @ R0 for a in angles])
    sp = trajectory.orientation_spline(jnp.asarray(T_KNOTS), jnp.asarray(Rs))
    ref = scipy.interpolate.CubicSpline(T_KNOTS, angles, bc_type="clamped")
    ts = np.linspace(T_KNOTS[0], T_KNOTS[-1], 31)
    R, omega, alpha = _eval_orientation(sp, ts)
    np.testing.assert_allclose(omega, ref(ts, 1)[:, None] * axis, atol=1e-10)
    np.testing.assert_allclose(alpha, ref(ts, 2)[:, None] * axis, atol=1e-9)
    R_ref = np.stack([Rotation.from_rotvec(a * axis).as_matrix() @ R0 for a in ref(ts)])
    np.testing.assert_allclose(R, R_ref, atol=1e-12)


@pytest.mark.timeout(120)
def test_pose_target_jit_vmap():
    y = _points(6)
    Rs = _waypoint_rots(1)
    traj = trajectory.pose_trajectory(
        jnp.asarray(T_KNOTS),
        jnp.asarray(y),
        jnp.asarray(Rs),
        v1=jnp.ones(3),
        w0=jnp.asarray([0.0, 0.0, 1.0]),
    )
    ts = _sample_times(12)
    batched = jax.jit(jax.vmap(trajectory.pose_target, in_axes=(None, 0)))(traj, jnp.asarray(ts))
    assert isinstance(batched, tasks.FrameTarget)
    assert batched.pos.shape == (12, 3) and batched.rot.shape == (12, 3, 3)
    assert batched.vel.shape == (12, 6) and batched.acc.shape == (12, 6)
    for k, t in enumerate(ts):  # eager, unbatched oracle
        x, xd, xdd = trajectory.evaluate(traj.position, t)
        R, w, a = trajectory.evaluate_orientation(traj.orientation, t)
        np.testing.assert_allclose(batched.pos[k], x, atol=1e-13)
        np.testing.assert_allclose(batched.rot[k], R, atol=1e-13)
        np.testing.assert_allclose(batched.vel[k], np.concatenate([xd, w]), atol=1e-12)
        np.testing.assert_allclose(batched.acc[k], np.concatenate([xdd, a]), atol=1e-11)
    # A target feeds frame_rows directly (zero error at the sampled pose).
    tgt = trajectory.pose_target(traj, 0.9)
    e = so3.orientation_error(tgt.rot, tgt.rot)
    np.testing.assert_allclose(e, 0.0, atol=1e-15)
    # Differentiable w.r.t. the orientation waypoints (finite gradient).
    g = jax.grad(
        lambda P: jnp.sum(
            trajectory.pose_target(trajectory.pose_trajectory(T_KNOTS, P, Rs), 0.9).acc
        )
    )(jnp.asarray(y))
    assert np.all(np.isfinite(g))
    g = jax.grad(
        lambda R: jnp.sum(
            trajectory.pose_target(trajectory.pose_trajectory(T_KNOTS, y, R), 0.9).acc
        )
    )(jnp.asarray(Rs))
    assert np.all(np.isfinite(g))
