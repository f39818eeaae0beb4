"""Acceleration-level task rows (paper eqs. 21-23).

A task ``k`` asks for a desired task acceleration ``xdd_d,k``. With ``xdd = J qdd + Jdot qd``
this is the linear equality (relaxed by a slack in the HQP)

    J_k qdd = xdd_d,k - Jdot_k qd        i.e.   A qdd = b.

Task *specs* (:class:`FrameTask`, :class:`JointTask`) are frozen dataclasses of Python ints and
tuples: they are static structure (which frame, which rows, which dofs) and are validated at
construction. Targets and gains are NamedTuples of arrays: they are traced, so changing a gain
or a target never retraces a jitted controller.
"""

from __future__ import annotations

import dataclasses
import operator
from collections.abc import Sequence
from typing import Any, NamedTuple

import jax.numpy as jnp
import numpy as np
from jax import Array

from hqp_jax.math import orientation_error

__all__ = [
    "FrameTarget",
    "FrameTask",
    "Gains",
    "JointTarget",
    "JointTask",
    "TaskRows",
    "frame_rows",
    "hold_target",
    "joint_rows",
    "stack",
]


class TaskRows(NamedTuple):
    """One block of task equations ``A qdd = b`` (+ slack).

    Attributes:
      A: ``(m, nv)`` task Jacobian ``J_k``.
      b: ``(m,)`` desired task acceleration minus drift, ``xdd_d,k - Jdot_k qd``
        [m/s^2 | rad/s^2].
    """

    A: Array
    b: Array


class FrameTarget(NamedTuple):
    """Desired pose and its first two derivatives, all in the world frame.

    Attributes:
      pos: ``(3,)`` desired frame origin [m].
      rot: ``(3, 3)`` desired orientation ``R_wf`` (columns are the frame axes).
      vel: ``(6,)`` desired twist ``[v, omega]`` [m/s, rad/s].
      acc: ``(6,)`` desired twist rate ``[a, alpha]`` (feed-forward) [m/s^2, rad/s^2].
    """

    pos: Array
    rot: Array
    vel: Array
    acc: Array


class JointTarget(NamedTuple):
    """Desired joint trajectory sample for the task's dofs.

    Attributes:
      q: ``(k,)`` desired positions [rad | m].
      qd: ``(k,)`` desired velocities [rad/s | m/s].
      qdd: ``(k,)`` desired accelerations (feed-forward) [rad/s^2 | m/s^2].
    """

    q: Array
    qd: Array
    qdd: Array


class Gains(NamedTuple):
    """PD gains of a task; scalars or per-row ``(m,)`` arrays (traced).

    Attributes:
      kp: stiffness [1/s^2].
      kv: damping [1/s].
    """

    kp: Array
    kv: Array


def _index_tuple(values: Any, name: str) -> tuple[int, ...]:
    """Converts ``values`` to a tuple of Python ints, raising ``ValueError`` naming ``name``."""
    try:
        seq = tuple(values)
    except TypeError as err:
        raise ValueError(f"{name} must be a sequence of ints, got {values!r}") from err
    out = []
    for v in seq:
        if isinstance(v, bool | np.bool_):
            raise ValueError(f"{name} must contain ints, got {v!r}")
        try:
            out.append(operator.index(v))
        except TypeError as err:
            raise ValueError(f"{name} must contain ints, got {v!r}") from err
    if not out:
        raise ValueError(f"{name} must be non-empty")
    if len(set(out)) != len(out):
        raise ValueError(f"{name} must not contain duplicates, got {tuple(out)}")
    return tuple(out)


@dataclasses.dataclass(frozen=True)
class FrameTask:
    """Static spec of a frame (end-effector) task.

    Attributes:
      frame: index into the frames of ``Terms`` (``Terms.J[frame]`` etc.).
      rows: which of the 6 twist rows to control, ``0:3`` position (world x, y, z),
        ``3:6`` orientation (world rotation-vector components).
      name: label for logging.
    """

    frame: int
    rows: tuple[int, ...] = (0, 1, 2, 3, 4, 5)
    name: str = ""

    def __post_init__(self):
        if isinstance(self.frame, bool | np.bool_):
            raise ValueError(f"frame must be a non-negative int, got {self.frame!r}")
        try:
            frame = operator.index(self.frame)
        except TypeError as err:
            raise ValueError(f"frame must be a non-negative int, got {self.frame!r}") from err
        if frame < 0:
            raise ValueError(f"frame must be a non-negative int, got {frame}")
        rows = _index_tuple(self.rows, "rows")
        if any(r < 0 or r > 5 for r in rows):
            raise ValueError(f"rows must be a subset of 0..5, got {rows}")
        object.__setattr__(self, "frame", frame)
        object.__setattr__(self, "rows", rows)

    @property
    def m(self) -> int:
        """Number of task rows."""
        return len(self.rows)


@dataclasses.dataclass(frozen=True)
class JointTask:
    """Static spec of a joint-space task on a subset of dofs.

    Attributes:
      dofs: dof indices (into ``qd`` / ``qdd``, i.e. velocity space). The position error uses
        ``q[dofs]``, which is only right when each of these dofs has a one-to-one position
        coordinate at the same index (hinge/slide joints with ``nq == nv``, as in the bundled
        dual-arm model); free or ball joints would need a qpos address map.
      name: label for logging.
    """

    dofs: tuple[int, ...]
    name: str = ""

    def __post_init__(self):
        dofs = _index_tuple(self.dofs, "dofs")
        if any(d < 0 for d in dofs):
            raise ValueError(f"dofs must be non-negative, got {dofs}")
        object.__setattr__(self, "dofs", dofs)

    @property
    def m(self) -> int:
        """Number of task rows."""
        return len(self.dofs)


def frame_rows(task: FrameTask, terms: Any, target: FrameTarget, gains: Gains) -> TaskRows:
    """Task rows of a frame task (paper eq. 21 plus acceleration feed-forward).

    ``xdd_d = acc_d + kp e + kv (vel_d - vel)`` with the pose error
    ``e = [pos_d - pos, so3_log(R_d R^T)]`` (world frame), then
    ``A = J[frame][rows]``, ``b = xdd_d[rows] - Jdqd[frame][rows]``.

    Args:
      task: static spec (frame index and rows).
      terms: ``dynamics.Terms`` (uses ``J``, ``Jdqd``, ``pos``, ``rot``, ``vel``).
      target: desired pose / twist / twist rate.
      gains: scalar or ``(task.m,)`` gains, applied to the selected rows in order.

    Returns:
      ``TaskRows`` with ``A`` ``(m, nv)`` and ``b`` ``(m,)``.
    """
    f = task.frame
    idx = np.asarray(task.rows)
    e = jnp.concatenate([target.pos - terms.pos[f], orientation_error(target.rot, terms.rot[f])])
    ev = target.vel - terms.vel[f]
    xdd_d = target.acc[idx] + gains.kp * e[idx] + gains.kv * ev[idx]
    if xdd_d.shape != (task.m,):  # e.g. (m,) gains broadcast against something else
        raise ValueError(f"frame task on frame {f}, rows {task.rows}: target / gains give b of "
                         f"shape {xdd_d.shape}, expected ({task.m},)")
    return TaskRows(A=terms.J[f][idx], b=xdd_d - terms.Jdqd[f][idx])


def joint_rows(task: JointTask, terms: Any, target: JointTarget, gains: Gains) -> TaskRows:
    """Task rows of a joint task (paper eq. 23; with ``kp = 0`` and zero targets, eq. 22).

    ``xdd_d = qdd_d + kp (q_d - q[dofs]) + kv (qd_d - qd[dofs])``, ``A = S`` (the ``dofs`` rows
    of the ``(nv, nv)`` identity) and ``b = xdd_d`` (``Jdot = 0`` for a selection matrix).
    See :class:`JointTask` for the ``q[dofs]`` indexing assumption (``nq == nv``).

    Args:
      task: static spec (dofs).
      terms: ``dynamics.Terms`` (uses ``q``, ``qd``).
      target: desired ``(k,)`` positions, velocities, accelerations.
      gains: scalar or ``(k,)`` gains.

    Returns:
      ``TaskRows`` with ``A`` ``(k, nv)`` and ``b`` ``(k,)``.
    """
    nv = terms.qd.shape[-1]
    if max(task.dofs) >= nv:
        raise ValueError(f"dofs {task.dofs} out of range for nv = {nv}")
    idx = np.asarray(task.dofs)
    A = jnp.asarray(np.eye(nv)[idx], dtype=terms.qd.dtype)
    b = target.qdd + gains.kp * (target.q - terms.q[idx]) + gains.kv * (target.qd - terms.qd[idx])
    if b.shape != (task.m,):  # a wrong-length target or gain would broadcast silently
        raise ValueError(f"joint task on dofs {task.dofs}: target / gains give b of shape "
                         f"{b.shape}, expected ({task.m},)")
    return TaskRows(A=A, b=b)


def stack(rows: Sequence[TaskRows]) -> TaskRows:
    """Vertically concatenates task blocks that share one priority level.

    Args:
      rows: non-empty sequence of ``TaskRows`` with the same ``nv``.

    Returns:
      ``TaskRows`` with ``A`` ``(sum m_i, nv)`` and ``b`` ``(sum m_i,)``.
    """
    rows = list(rows)
    if not rows:
        raise ValueError("rows must be non-empty")
    return TaskRows(
        A=jnp.concatenate([r.A for r in rows], axis=0),
        b=jnp.concatenate([r.b for r in rows], axis=0),
    )


def hold_target(terms: Any, frame: int) -> FrameTarget:
    """Regulation target: the frame's current pose with zero twist and twist rate.

    Args:
      terms: ``dynamics.Terms``.
      frame: frame index.

    Returns:
      ``FrameTarget`` at the current pose.
    """
    pos = terms.pos[frame]
    z = jnp.zeros((6,), dtype=pos.dtype)
    return FrameTarget(pos=pos, rot=terms.rot[frame], vel=z, acc=z)
