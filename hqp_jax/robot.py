"""Static robot specification: an MJCF model with names resolved to ids once.

``load`` reads any MJCF (default: the bundled ``models/dual_arm.xml``), resolves the task-frame
sites, the joints and the actuators, and derives the joint-space torque limits from the
actuators. Everything here is static (numpy / Python ints): it is structure for ``jit``, never
traced. Bad names, shapes or limits raise ``ValueError`` naming the offender.
"""

from __future__ import annotations

import dataclasses
import pathlib
from collections.abc import Sequence

import mujoco
import numpy as np

MODELS_DIR = pathlib.Path(__file__).resolve().parent.parent / "models"
DEFAULT_MODEL = MODELS_DIR / "dual_arm.xml"
DEFAULT_FRAMES = ("left_ee", "right_ee")


@dataclasses.dataclass(frozen=True, eq=False)
class Robot:
    """A loaded robot model and its resolved static ids.

    Attributes:
        model: the C MuJoCo model.
        path: where the MJCF came from.
        frame_names: task-frame site names, in the order of ``Terms`` frames.
        frame_sites: (nf,) site ids of the task frames.
        frame_bodies: (nf,) body ids the task-frame sites are attached to.
        dof_names: (nv,) the joint name of every dof.
        act_dof: (nu,) the dof each actuator drives.
        gear: (nu,) actuator gear (joint torque = gear * ctrl).
        tau_min, tau_max: (nv,) joint-space torque limits [N m | N] from the actuators'
            ``ctrlrange`` times gear (or ``forcerange``); ±inf where unlimited.
        home: (nq,) the ``home`` keyframe if the model has one, else ``qpos0``.
    """

    model: mujoco.MjModel
    path: str
    frame_names: tuple[str, ...]
    frame_sites: np.ndarray
    frame_bodies: np.ndarray
    dof_names: tuple[str, ...]
    act_dof: np.ndarray
    gear: np.ndarray
    tau_min: np.ndarray
    tau_max: np.ndarray
    home: np.ndarray

    @property
    def nq(self) -> int:
        return int(self.model.nq)

    @property
    def nv(self) -> int:
        return int(self.model.nv)

    @property
    def nu(self) -> int:
        return int(self.model.nu)

    @property
    def nf(self) -> int:
        return len(self.frame_names)

    def frame(self, name: str) -> int:
        """Index of a task frame in ``Terms`` (not the site id)."""
        if name not in self.frame_names:
            raise ValueError(f"frame {name!r} is not a task frame; task frames: {self.frame_names}")
        return self.frame_names.index(name)

    def dofs(self, names: str | Sequence[str]) -> tuple[int, ...]:
        """Dof indices of the named (1-dof) joints, in the order given."""
        names = (names,) if isinstance(names, str) else tuple(names)
        out = []
        for n in names:
            jid = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_JOINT, n)
            if jid < 0:
                raise ValueError(f"joint {n!r} not found in {self.path}; joints: {self.dof_names}")
            out.append(int(self.model.jnt_dofadr[jid]))
        return tuple(out)

    def ctrl_from_tau(self, tau: np.ndarray) -> np.ndarray:
        """Actuator controls (nu,) that apply the joint torque ``tau`` (nv,)."""
        return np.asarray(tau)[..., self.act_dof] / self.gear


def load(
    path: str | pathlib.Path | None = None,
    frames: Sequence[str] = DEFAULT_FRAMES,
    tau_min: np.ndarray | None = None,
    tau_max: np.ndarray | None = None,
) -> Robot:
    """Load an MJCF and resolve its task frames, joints and actuators.

    Args:
        path: MJCF file; default the bundled 15-DoF dual arm.
        frames: site names used as task frames (their order is the ``Terms`` frame order).
        tau_min, tau_max: optional (nv,) overrides of the actuator-derived torque limits.

    Raises:
        ValueError: unknown site names, a model with quaternion joints (the controller needs
            nq == nv), a dof without exactly one joint-transmission actuator, or limits with
            lower > upper.
    """
    path = pathlib.Path(path) if path is not None else DEFAULT_MODEL
    if not path.exists():
        raise ValueError(f"model file {str(path)!r} does not exist")
    model = mujoco.MjModel.from_xml_path(str(path))
    if model.nq != model.nv:
        raise ValueError(
            f"model {path.name} has nq={model.nq} != nv={model.nv} (ball/free joints); "
            "hqp_jax supports fixed-base models with hinge/slide joints"
        )
    frames = (frames,) if isinstance(frames, str) else tuple(frames)
    if not frames:
        raise ValueError("frames must name at least one site")
    site_ids = []
    for name in frames:
        sid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, name)
        if sid < 0:
            names = [model.site(i).name for i in range(model.nsite)]
            raise ValueError(f"site {name!r} not found in {path.name}; sites: {names}")
        site_ids.append(sid)
    if len(set(frames)) != len(frames):
        raise ValueError(f"frames contain duplicates: {frames}")

    dof_names = tuple(model.joint(int(model.dof_jntid[i])).name for i in range(model.nv))
    act_dof, gear = _actuator_dofs(model, path.name)
    lo, hi = _actuator_limits(model, act_dof, gear)
    lo = _override(lo, tau_min, "tau_min", model.nv)
    hi = _override(hi, tau_max, "tau_max", model.nv)
    for name, v, absent in (("tau_min", lo, -np.inf), ("tau_max", hi, np.inf)):
        bad = np.flatnonzero(~(np.isfinite(v) | (v == absent)))
        if bad.size:
            raise ValueError(
                f"{name} must be finite or {absent} (no limit); got {v[bad]} at dofs "
                f"{[dof_names[i] for i in bad]}"
            )
    bad = np.flatnonzero(lo > hi)
    if bad.size:
        raise ValueError(
            f"torque limits with lower > upper at dofs {[dof_names[i] for i in bad]}: "
            f"lower={lo[bad]}, upper={hi[bad]}"
        )
    kid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_KEY, "home")
    home = model.key_qpos[kid].copy() if kid >= 0 else model.qpos0.copy()
    return Robot(
        model=model,
        path=str(path),
        frame_names=frames,
        frame_sites=np.asarray(site_ids, dtype=np.int32),
        frame_bodies=np.asarray([model.site_bodyid[s] for s in site_ids], dtype=np.int32),
        dof_names=dof_names,
        act_dof=act_dof,
        gear=gear,
        tau_min=lo,
        tau_max=hi,
        home=home,
    )


def _actuator_dofs(model: mujoco.MjModel, name: str) -> tuple[np.ndarray, np.ndarray]:
    """Dof and gear of every actuator; every dof must have exactly one joint actuator."""
    act_dof = np.full(model.nu, -1, dtype=np.int32)
    for a in range(model.nu):
        if model.actuator_trntype[a] != mujoco.mjtTrn.mjTRN_JOINT:
            raise ValueError(f"actuator {model.actuator(a).name!r} must have a joint transmission")
        fixed = model.actuator_gaintype[a] == mujoco.mjtGain.mjGAIN_FIXED
        unbiased = model.actuator_biastype[a] == mujoco.mjtBias.mjBIAS_NONE
        if not (fixed and unbiased):
            name = model.actuator(a).name
            raise ValueError(f"actuator {name!r} must be a torque 'motor' (fixed gain, no bias)")
        act_dof[a] = model.jnt_dofadr[model.actuator_trnid[a, 0]]
    missing = sorted(set(range(model.nv)) - set(act_dof.tolist()))
    if missing:
        names = [model.joint(int(model.dof_jntid[i])).name for i in missing]
        raise ValueError(f"model {name} has dofs without a torque actuator: {names}")
    if len(set(act_dof.tolist())) != model.nu:
        raise ValueError(f"model {name} has more than one actuator on a dof")
    gear = model.actuator_gear[:, 0].copy()
    if np.any(gear == 0):
        raise ValueError("actuator gear must be non-zero")
    return act_dof, gear


def _actuator_limits(model, act_dof, gear) -> tuple[np.ndarray, np.ndarray]:
    lo = np.full(model.nv, -np.inf)
    hi = np.full(model.nv, np.inf)
    for a, dof in enumerate(act_dof):
        if model.actuator_ctrllimited[a]:
            c = model.actuator_ctrlrange[a] * gear[a]
            lo[dof], hi[dof] = min(c), max(c)
        if model.actuator_forcelimited[a]:
            f = model.actuator_forcerange[a] * gear[a]
            lo[dof], hi[dof] = max(lo[dof], min(f)), min(hi[dof], max(f))
    return lo, hi


def _override(default: np.ndarray, value, name: str, nv: int) -> np.ndarray:
    if value is None:
        return default
    arr = np.asarray(value, dtype=float)
    if arr.shape != (nv,):
        raise ValueError(f"{name} must have shape ({nv},), got {arr.shape}")
    return arr.copy()
