"""Reference trajectories evaluated at a (traced) time ``t`` under ``jit`` / ``vmap``.

* :class:`CubicSpline` -- clamped C2 cubic spline through knots in ``R^d``.
* :func:`min_jerk` -- quintic point-to-point profile with zero boundary velocity and
  acceleration.
* :class:`OrientationSpline` -- orientation through rotation-matrix waypoints, splined as a
  world-frame rotation vector relative to the first waypoint, with exact angular velocity and
  acceleration.
* :class:`PoseTrajectory` and :func:`pose_target` -- both of the above, sampled into a
  :class:`hqp_jax.tasks.FrameTarget`.

Knot counts and dimensions are static (array shapes); knot times and points are traced, so the
references can be differentiated with respect to their waypoints.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from hqp_jax.checks import concrete
from hqp_jax.math import so3_exp, so3_left_jacobian, so3_log, vee
from hqp_jax.tasks import FrameTarget

__all__ = [
    "CubicSpline",
    "OrientationSpline",
    "PoseTrajectory",
    "cubic_spline",
    "evaluate",
    "evaluate_orientation",
    "min_jerk",
    "orientation_spline",
    "pose_target",
    "pose_trajectory",
]


class CubicSpline(NamedTuple):
    """Piecewise cubic ``x(t) = c0 + c1 s + c2 s^2 + c3 s^3``, ``s = t - t_i`` on segment ``i``.

    Attributes:
      t: ``(K,)`` strictly increasing knot times [s].
      coeffs: ``(K-1, 4, d)`` per-segment coefficients ``c0..c3``.
    """

    t: Array
    coeffs: Array


def cubic_spline(
    t_knots: Array, points: Array, v0: Array | None = None, v1: Array | None = None
) -> CubicSpline:
    """Builds the clamped (given end velocities) C2 cubic spline through ``points``.

    The knot second derivatives ``m_i`` solve the tridiagonal system (``h_i = t_{i+1} - t_i``,
    ``y_i`` the points)

        h_{i-1} m_{i-1} + 2 (h_{i-1} + h_i) m_i + h_i m_{i+1}
            = 6 ((y_{i+1} - y_i) / h_i - (y_i - y_{i-1}) / h_{i-1}),   0 < i < K-1,
        2 h_0 m_0 + h_0 m_1 = 6 ((y_1 - y_0) / h_0 - v0),
        h_{K-2} m_{K-2} + 2 h_{K-2} m_{K-1} = 6 (v1 - (y_{K-1} - y_{K-2}) / h_{K-2}),

    solved densely (``K`` is small). It is strictly diagonally dominant, hence non-singular for
    increasing knots.

    Args:
      t_knots: ``(K,)`` strictly increasing knot times [s], ``K >= 2``.
      points: ``(K, d)`` knot values.
      v0: ``(d,)`` velocity at ``t_0`` (default zero).
      v1: ``(d,)`` velocity at ``t_{K-1}`` (default zero).

    Returns:
      The spline.

    Raises:
      ValueError: on inconsistent shapes, ``K < 2``, or concrete knots that are not finite and
        strictly increasing (traced knots are not checked).
    """
    t = jnp.asarray(t_knots)
    y = jnp.asarray(points)
    if t.ndim != 1 or y.ndim != 2 or y.shape[0] != t.shape[0]:
        raise ValueError(f"t_knots must be (K,) and points (K, d); got {t.shape} and {y.shape}")
    K, d = y.shape
    if K < 2:
        raise ValueError(f"need at least 2 knots, got {K}")
    tc = concrete(t)
    if tc is not None and not (np.all(np.isfinite(tc)) and np.all(np.diff(tc) > 0)):
        raise ValueError(f"t_knots must be finite and strictly increasing, got {tc}")
    dtype = jnp.result_type(t, y)
    t, y = t.astype(dtype), y.astype(dtype)
    v0 = jnp.zeros((d,), dtype) if v0 is None else jnp.broadcast_to(jnp.asarray(v0, dtype), (d,))
    v1 = jnp.zeros((d,), dtype) if v1 is None else jnp.broadcast_to(jnp.asarray(v1, dtype), (d,))

    h = jnp.diff(t)  # (K-1,)
    slope = jnp.diff(y, axis=0) / h[:, None]  # (K-1, d)
    # Diagonal: 2 h_0, 2 (h_{i-1} + h_i), 2 h_{K-2}; off-diagonals h_i.
    hp = jnp.concatenate([jnp.zeros((1,), dtype), h])
    hn = jnp.concatenate([h, jnp.zeros((1,), dtype)])
    T = jnp.diag(2.0 * (hp + hn)) + jnp.diag(h, 1) + jnp.diag(h, -1)
    sp = jnp.concatenate([v0[None], slope], axis=0)  # slope to the left of knot i
    sn = jnp.concatenate([slope, v1[None]], axis=0)  # slope to the right of knot i
    m = jnp.linalg.solve(T, 6.0 * (sn - sp))  # (K, d)

    c0 = y[:-1]
    c1 = slope - h[:, None] * (2.0 * m[:-1] + m[1:]) / 6.0
    c2 = 0.5 * m[:-1]
    c3 = (m[1:] - m[:-1]) / (6.0 * h[:, None])
    return CubicSpline(t=t, coeffs=jnp.stack([c0, c1, c2, c3], axis=1))


# Up to this many knots the segment is found by comparing t with every knot (one fused
# kernel); above, by a binary search unrolled at trace time (⌈log₂(K + 1)⌉ selects). Neither
# is a loop. JAX's default search is a while loop, and a GPU waits for the host on every
# iteration of one: in session 36's H200 profile of scripts/bench_gpu.py (two hands, four
# splines) its four loops of three iterations were about 60 of the 536 kernel launches of a
# control step, plus 16 host round trips.
_COMPARE_ALL_KNOTS = 64


def _segment(tk: Array, t: Array) -> Array:
    """How many knots are ``<= t``: ``searchsorted(tk, t, side="right")`` for sorted ``tk``
    of static length K (0 for a NaN ``t``), compiled without a loop."""
    K = tk.shape[0]
    if K <= _COMPARE_ALL_KNOTS:
        return jnp.sum(tk <= t, dtype=jnp.int32)
    lo, hi = jnp.int32(0), jnp.int32(K)  # tk[:lo] <= t < tk[hi:]
    for _ in range(int(np.ceil(np.log2(K + 1)))):
        mid = (lo + hi) // 2
        go = (lo < hi) & (tk[jnp.minimum(mid, K - 1)] <= t)
        stop = (lo < hi) & ~go
        lo, hi = jnp.where(go, mid + 1, lo), jnp.where(stop, mid, hi)
    return lo


def evaluate(spline: CubicSpline, t: Array) -> tuple[Array, Array, Array]:
    """Samples a spline and its first two time derivatives.

    Outside ``[t_0, t_{K-1}]`` the spline holds its end point with zero velocity and
    acceleration. (With the default zero end velocities this is C1 at the ends; the end
    acceleration of a clamped cubic is generally non-zero, so ``xdd`` jumps there.) At an
    interior knot the right-hand segment is used.

    Args:
      spline: the spline.
      t: scalar time [s] (use ``vmap`` for many times).

    Returns:
      ``(x, xd, xdd)``, each ``(d,)``.
    """
    tk = spline.t
    t = jnp.asarray(t, tk.dtype)
    tc = jnp.clip(t, tk[0], tk[-1])
    n_seg = spline.coeffs.shape[0]
    i = jnp.clip(_segment(tk, tc) - 1, 0, n_seg - 1)
    c0, c1, c2, c3 = (spline.coeffs[i, k] for k in range(4))
    s = tc - tk[i]
    x = c0 + s * (c1 + s * (c2 + s * c3))
    xd = c1 + s * (2.0 * c2 + 3.0 * s * c3)
    xdd = 2.0 * c2 + 6.0 * s * c3
    inside = (t >= tk[0]) & (t <= tk[-1])
    return x, jnp.where(inside, xd, 0.0), jnp.where(inside, xdd, 0.0)


def min_jerk(x0: Array, x1: Array, duration: Array, t: Array) -> tuple[Array, Array, Array]:
    """Minimum-jerk (quintic) profile from ``x0`` at ``t = 0`` to ``x1`` at ``t = duration``.

    ``x = x0 + (x1 - x0) p(s)``, ``s = clip(t / T, 0, 1)``, ``p = 10 s^3 - 15 s^4 + 6 s^5``;
    velocity and acceleration are zero at both ends and the end points are held outside.

    Args:
      x0: ``(...)`` start value.
      x1: ``(...)`` end value (same shape).
      duration: ``T > 0`` [s] (checked when concrete).
      t: scalar time since the start [s].

    Returns:
      ``(x, xd, xdd)`` with the shape of ``x0``, in ``x0``'s float dtype (the default float
      dtype when ``x0`` and ``x1`` are integers).
    """
    x0, x1 = jnp.asarray(x0), jnp.asarray(x1)
    dtype = jnp.result_type(x0, x1)
    if not jnp.issubdtype(dtype, jnp.floating):
        dtype = jnp.result_type(float)
    x0, x1 = x0.astype(dtype), x1.astype(dtype)
    Tc = concrete(duration)
    if Tc is not None and not (np.all(np.isfinite(Tc)) and np.all(Tc > 0)):
        raise ValueError(f"duration must be finite and > 0, got {duration!r}")
    T = jnp.asarray(duration, dtype)
    s = jnp.clip(jnp.asarray(t, dtype) / T, 0.0, 1.0)
    p = s**3 * (10.0 + s * (-15.0 + 6.0 * s))
    dp = s**2 * (30.0 + s * (-60.0 + 30.0 * s)) / T
    ddp = s * (60.0 + s * (-180.0 + 120.0 * s)) / (T * T)
    dx = x1 - x0
    return x0 + dx * p, dx * dp, dx * ddp


class OrientationSpline(NamedTuple):
    """Orientation ``R(t) = so3_exp(phi(t)) R0`` with ``phi`` a cubic spline (world frame).

    Attributes:
      R0: ``(3, 3)`` first waypoint.
      phi: ``CubicSpline`` over ``d = 3`` rotation vectors, ``phi(t_0) = 0``.
    """

    R0: Array
    phi: CubicSpline


def _exp_jet(phi: Array, dphi: Array, ddphi: Array) -> tuple[Array, Array, Array]:
    """``E = exp(phi)`` and its first two time derivatives along ``phi(t)``.

    ``g(s) = exp(phi + s dphi + s^2/2 ddphi)`` matches ``exp(phi(t + s))`` to second order, so
    ``g'(0)`` and ``g''(0)`` (nested forward mode) are the exact ``Edot`` and ``Eddot``.
    """

    def g(s):
        return so3_exp(phi + s * dphi + 0.5 * s * s * ddphi)

    def dg(s):
        return jax.jvp(g, (s,), (jnp.ones_like(s),))

    s0 = jnp.zeros((), phi.dtype)
    (E, dE), (_, ddE) = jax.jvp(dg, (s0,), (jnp.ones_like(s0),))
    return E, dE, ddE


def orientation_spline(
    t_knots: Array, rotations: Array, w0: Array | None = None, w1: Array | None = None
) -> OrientationSpline:
    """Builds an orientation spline through rotation-matrix waypoints.

    Waypoint ``i`` becomes ``phi_i`` with ``R_i = exp(phi_i) R_0`` (world frame). Each
    ``so3_log`` lies in ``[0, pi]``; consecutive ``phi_i`` are unwrapped (``phi_i`` replaced by
    ``phi_i - 2 pi n_i`` or ``phi_i + 2 pi n_i``, the same rotation, whichever is nearest to
    ``phi_{i-1}``), so sweeps beyond ``pi`` from ``R_0`` stay continuous as long as consecutive
    waypoints are less than ``pi`` apart. The end angular velocities are mapped to rotation
    vector rates, ``dphi = J_l(phi)^{-1} omega``.

    Args:
      t_knots: ``(K,)`` strictly increasing times [s].
      rotations: ``(K, 3, 3)`` waypoint orientations.
      w0: ``(3,)`` world angular velocity at ``t_0`` [rad/s] (default zero).
      w1: ``(3,)`` world angular velocity at ``t_{K-1}`` [rad/s] (default zero).

    Returns:
      The orientation spline.
    """
    Rs = jnp.asarray(rotations)
    if Rs.ndim != 3 or Rs.shape[1:] != (3, 3):
        raise ValueError(f"rotations must be (K, 3, 3), got {Rs.shape}")
    R0 = Rs[0]
    phis = so3_log(Rs @ R0.T)  # (K, 3)
    two_pi = 2.0 * jnp.pi
    unwrapped = [phis[0]]
    for i in range(1, phis.shape[0]):
        p = phis[i]
        th2 = jnp.sum(p * p)
        # Unit axis with a safe denominator: at th = 0 the alternatives are 2 pi away and never
        # chosen, and the where keeps the derivative finite.
        n = p / jnp.sqrt(jnp.where(th2 > 0.0, th2, 1.0))
        cands = jnp.stack([p, p - two_pi * n, p + two_pi * n])
        k = jnp.argmin(jnp.sum((cands - unwrapped[-1]) ** 2, axis=-1))
        unwrapped.append(cands[k])
    phis = jnp.stack(unwrapped)
    # phi_0 = 0, J_l(0) = I, so w0 is dphi(t_0) directly.
    dphi0 = None if w0 is None else jnp.asarray(w0, phis.dtype)
    dphi1 = (
        None
        if w1 is None
        else jnp.linalg.solve(so3_left_jacobian(phis[-1]), jnp.asarray(w1, phis.dtype))
    )
    return OrientationSpline(R0=R0, phi=cubic_spline(t_knots, phis, dphi0, dphi1))


def evaluate_orientation(spline: OrientationSpline, t: Array) -> tuple[Array, Array, Array]:
    """Samples orientation, world angular velocity and world angular acceleration.

    ``[omega]_x = Rdot R^T`` and ``[alpha]_x = d/dt (Rdot R^T) = Rddot R^T + Rdot Rdot^T``,
    with ``Rdot``, ``Rddot`` from forward-mode differentiation of ``exp`` along the spline
    (exact up to round-off). Outside the knot range the end orientation is held.

    Args:
      spline: the orientation spline.
      t: scalar time [s].

    Returns:
      ``(R, omega, alpha)``: ``(3, 3)``, ``(3,)`` [rad/s], ``(3,)`` [rad/s^2].
    """
    phi, dphi, ddphi = evaluate(spline.phi, t)
    E, dE, ddE = _exp_jet(phi, dphi, ddphi)
    R0 = spline.R0
    R, dR, ddR = E @ R0, dE @ R0, ddE @ R0
    omega = vee(dR @ R.T)
    alpha = vee(ddR @ R.T + dR @ dR.T)
    return R, omega, alpha


class PoseTrajectory(NamedTuple):
    """Position spline plus orientation spline (same or different knot times).

    Attributes:
      position: ``CubicSpline`` with ``d = 3`` [m].
      orientation: ``OrientationSpline``.
    """

    position: CubicSpline
    orientation: OrientationSpline


def pose_trajectory(
    t_knots: Array,
    positions: Array,
    rotations: Array,
    v0: Array | None = None,
    v1: Array | None = None,
    w0: Array | None = None,
    w1: Array | None = None,
) -> PoseTrajectory:
    """Builds a :class:`PoseTrajectory` through pose waypoints at shared knot times.

    Args:
      t_knots: ``(K,)`` strictly increasing times [s].
      positions: ``(K, 3)`` waypoint positions [m].
      rotations: ``(K, 3, 3)`` waypoint orientations.
      v0, v1: ``(3,)`` end linear velocities [m/s] (default zero).
      w0, w1: ``(3,)`` end angular velocities [rad/s] (default zero).

    Returns:
      The trajectory.
    """
    return PoseTrajectory(
        position=cubic_spline(t_knots, positions, v0, v1),
        orientation=orientation_spline(t_knots, rotations, w0, w1),
    )


def pose_target(traj: PoseTrajectory, t: Array) -> FrameTarget:
    """Samples a pose trajectory into a frame-task target at time ``t``.

    Args:
      traj: the trajectory.
      t: scalar time [s].

    Returns:
      ``FrameTarget(pos, rot, vel=[v, omega], acc=[a, alpha])``, world frame.
    """
    x, xd, xdd = evaluate(traj.position, t)
    R, omega, alpha = evaluate_orientation(traj.orientation, t)
    return FrameTarget(
        pos=x, rot=R, vel=jnp.concatenate([xd, omega]), acc=jnp.concatenate([xdd, alpha])
    )
