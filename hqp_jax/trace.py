"""The record of a rollout that scripts, metrics and the rerun logger share."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class Trace(NamedTuple):
    """Per-step record of one rollout (numpy arrays; T steps, leading axis time).

    Attributes:
        t: (T,) simulation time [s].
        qpos: (T, nq) joint positions [rad | m].
        qvel: (T, nv) joint velocities.
        tau: (T, nv) applied joint torques [N m | N].
        tau_min, tau_max: (nv,) torque limits used.
        ee_pos: (T, nf, 3) task-frame positions [m]; ee_rot: (T, nf, 3, 3) orientations.
        ee_pos_des: (T, nf, 3) desired positions; ee_rot_des: (T, nf, 3, 3).
        slack_norm: (T, K) ‖w_k‖ per task level.
        prim_res: (T, K + 1) primal residual per QP (task levels + regularization).
        status: (T,) int cascade status bits.
        frame_names: names of the nf frames; dof_names: names of the nv dofs.
    """

    t: np.ndarray
    qpos: np.ndarray
    qvel: np.ndarray
    tau: np.ndarray
    tau_min: np.ndarray
    tau_max: np.ndarray
    ee_pos: np.ndarray
    ee_rot: np.ndarray
    ee_pos_des: np.ndarray
    ee_rot_des: np.ndarray
    slack_norm: np.ndarray
    prim_res: np.ndarray
    status: np.ndarray
    frame_names: tuple = ()
    dof_names: tuple = ()

    @property
    def ee_err(self) -> np.ndarray:
        """(T, nf) position error norm [m]."""
        return np.linalg.norm(self.ee_pos - self.ee_pos_des, axis=-1)

    def save(self, path) -> None:
        """Write to an ``.npz`` file."""
        np.savez_compressed(path, **{k: np.asarray(v) for k, v in self._asdict().items()})

    @classmethod
    def load(cls, path) -> Trace:
        with np.load(path, allow_pickle=False) as z:
            kw = {k: z[k] for k in z.files}
        kw["frame_names"] = tuple(str(s) for s in kw.get("frame_names", ()))
        kw["dof_names"] = tuple(str(s) for s in kw.get("dof_names", ()))
        return cls(**kw)
