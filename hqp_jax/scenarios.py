"""The paper's tracking task as data: cubic-spline 6-DoF references for both end-effectors.

§4.2 of the paper: both end-effectors track cubic-spline trajectories in position and
orientation (level 1, kp = 100, kv = 5) while level 2 damps every joint (kvj = 10). The exact
paths are not published; ours move each hand through a loop of waypoints around its start pose
(``amplitude`` in metres, a rotation of ``angle`` radians about a tilted axis and back), with
zero velocity at the start and the end.

Everything here is jit-able: a :class:`Tracking` is a pytree of arrays, and
:func:`tracking_params` evaluates the references at a traced time.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from hqp_jax import trajectory
from hqp_jax.controller import Controller, Params
from hqp_jax.math import so3_exp

# Waypoint offsets of the loop, in units of the amplitude (x forward, y left, z up) and the
# fraction of the rotation angle, at the normalized knot times below.
_LOOP = np.array(
    [[0.0, 0.0, 0.0], [1.0, 0.5, 0.5], [0.3, -0.6, 1.0], [-0.6, -0.4, 0.2], [0.0, 0.0, 0.0]]
)
_ANGLE = np.array([0.0, 0.6, 1.0, 0.4, 0.0])
_KNOTS = np.array([0.0, 0.25, 0.5, 0.75, 1.0])


class Tracking(NamedTuple):
    """Pose references of all task frames (a pytree; stack it for a batch)."""

    trajs: tuple  # per frame, trajectory.PoseTrajectory


def tracking(
    pos0: np.ndarray,
    rot0: np.ndarray,
    duration: float = 4.0,
    amplitude: float = 0.1,
    angle: float = 0.4,
    mirror_y: bool = True,
) -> Tracking:
    """Loop references starting (and ending) at the frames' poses ``pos0`` (nf, 3), ``rot0``
    (nf, 3, 3). Frame i > 0 is mirrored in y when ``mirror_y`` (a dual arm moves symmetrically).
    """
    pos0 = jnp.asarray(pos0)
    rot0 = jnp.asarray(rot0)
    trajs = []
    axis = jnp.asarray([0.3, 0.8, 0.5]) / np.linalg.norm([0.3, 0.8, 0.5])
    for i in range(pos0.shape[0]):
        sign = jnp.asarray([1.0, -1.0 if (mirror_y and i % 2) else 1.0, 1.0])
        pts = pos0[i] + amplitude * jnp.asarray(_LOOP) * sign
        ax = axis * sign
        rots = jnp.stack([so3_exp(a * angle * ax) @ rot0[i] for a in _ANGLE])
        trajs.append(trajectory.pose_trajectory(jnp.asarray(_KNOTS) * duration, pts, rots))
    return Tracking(trajs=tuple(trajs))


def tracking_params(ctrl: Controller, ref: Tracking, t: jax.Array, base: Params) -> Params:
    """``base`` with every level-1 frame target replaced by the reference at time ``t``.

    Frame tasks are matched to references by their frame index; other tasks keep ``base``.
    """
    targets = []
    for lv, tl in zip(ctrl.levels, base.targets, strict=True):
        new = []
        for task, target in zip(lv, tl, strict=True):
            if hasattr(task, "frame") and task.frame < len(ref.trajs):
                new.append(trajectory.pose_target(ref.trajs[task.frame], t))
            else:
                new.append(target)
        targets.append(tuple(new))
    return base._replace(targets=tuple(targets))


def reference_positions(ref: Tracking, ts: np.ndarray) -> np.ndarray:
    """(T, nf, 3) reference positions at the times ``ts`` (for plots and metrics)."""
    f = jax.vmap(lambda t: jnp.stack([trajectory.evaluate(tr.position, t)[0] for tr in ref.trajs]))
    return np.asarray(f(jnp.asarray(ts)))
