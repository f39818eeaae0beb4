"""The recipe users call: tasks per priority level + cascade = one control step.

A :class:`Controller` is static structure (which tasks sit at which level, the cascade
configuration); everything numeric — targets, gains, limits, the warm start — is a traced
pytree argument, so a gain sweep, a gradient or a new trajectory never recompiles::

    ctrl = controller.paper_controller(robot, formulation="rhqp")
    params = ctrl.default_params(terms)            # targets (hold pose), gains, bounds
    state = ctrl.init_state()
    tau, info, state = jax.jit(ctrl.control)(terms, params, state)

``control(terms, params, state) -> (tau, info, state)`` is pure: it mutates nothing, and is
jit-, vmap- and grad-able (see :mod:`hqp_jax.cascade` for the math).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from hqp_jax import cascade, precision, tasks
from hqp_jax.checks import concrete
from hqp_jax.dynamics import Terms
from hqp_jax.robot import Robot

Task = tasks.FrameTask | tasks.JointTask

# The paper's gains (§4.2): kp = 100, kv = 5 on the end-effectors, kvj = 10 joint damping.
PAPER_KP, PAPER_KV, PAPER_KVJ = 100.0, 5.0, 10.0
DEFAULT_QDD_MAX = 200.0  # joint-acceleration bound used by default_params [rad/s² | m/s²]


class Params(NamedTuple):
    """Traced inputs of one control step.

    Attributes:
        targets: per level, per task: ``tasks.FrameTarget`` or ``tasks.JointTarget``.
        gains: per level, per task: ``tasks.Gains``.
        bounds: ``cascade.Bounds`` (torque, acceleration, slack limits; regularization weights).
    """

    targets: tuple
    gains: tuple
    bounds: cascade.Bounds


def _check_gain(name: str, value, positive: bool = False, allow_inf: bool = False) -> None:
    """Raise ``ValueError`` unless the concrete ``value`` is >= 0 (> 0 if ``positive``) and
    finite (or +inf if ``allow_inf``) everywhere; a traced value is not checked."""
    a = concrete(value)
    if a is None:
        return
    finite = np.isfinite(a) | ((a == np.inf) if allow_inf else False)
    sign = a > 0 if positive else a >= 0
    if not np.all(finite & sign):
        what = ("> 0" if positive else ">= 0") + (" (or inf)" if allow_inf else "")
        raise ValueError(f"{name} must be finite and {what}, got {value!r}")


@dataclasses.dataclass(frozen=True, eq=False)
class Controller:
    """Strict-priority torque controller for one robot.

    Attributes:
        robot: the static robot spec (frames, dofs, torque limits).
        levels: tasks per priority level, level 1 first (a task is a ``tasks.FrameTask`` or a
            ``tasks.JointTask``; several tasks in one level are stacked).
        config: the cascade configuration (formulation, bound switches, solver settings).
    """

    robot: Robot
    levels: tuple[tuple[Task, ...], ...]
    config: cascade.CascadeConfig = cascade.CascadeConfig()

    def __post_init__(self):
        if not isinstance(self.robot, Robot):
            raise TypeError(f"robot must be a hqp_jax.robot.Robot (robot.load(...)), got "
                            f"{type(self.robot).__name__}")
        levels = tuple(tuple(lv) if isinstance(lv, Sequence) else (lv,) for lv in self.levels)
        if not levels or any(not lv for lv in levels):
            raise ValueError("levels must be a non-empty sequence of non-empty task tuples")
        for k, lv in enumerate(levels):
            for t in lv:
                if isinstance(t, tasks.FrameTask):
                    if t.frame >= self.robot.nf:
                        raise ValueError(
                            f"level {k + 1}: frame index {t.frame} out of range; the robot has "
                            f"{self.robot.nf} task frames {self.robot.frame_names}"
                        )
                elif isinstance(t, tasks.JointTask):
                    if max(t.dofs) >= self.robot.nv:
                        raise ValueError(
                            f"level {k + 1}: dofs {t.dofs} out of range for nv = {self.robot.nv}"
                        )
                else:
                    raise TypeError(f"level {k + 1}: not a FrameTask or JointTask: {t!r}")
        if not isinstance(self.config, cascade.CascadeConfig):
            raise TypeError(f"config must be a CascadeConfig, got {type(self.config).__name__}")
        if not isinstance(self.config.slack_bounds, bool) and len(self.config.slack_bounds) != len(
            levels
        ):
            raise ValueError("config.slack_bounds must have one entry per level")
        object.__setattr__(self, "levels", levels)

    @property
    def task_dims(self) -> tuple[int, ...]:
        """Rows per level, m_k."""
        return tuple(sum(t.m for t in lv) for lv in self.levels)

    @property
    def full_rank(self) -> tuple[bool, ...]:
        """Per level: whether its joint tasks cover every dof, so that its rows have full
        column rank ``nv`` whatever the state (the selection rows of all ``nv`` dofs; the
        paper's joint-damping level 2). The levels below the first such level, and the
        regularization, have nothing left to choose: :func:`hqp_jax.cascade.solve` skips them
        (its ``full_rank``)."""
        nv = self.robot.nv
        return tuple(
            len({d for t in lv if isinstance(t, tasks.JointTask) for d in t.dofs}) == nv
            for lv in self.levels)

    def init_state(self) -> cascade.CascadeState:
        """Zero warm start."""
        return cascade.init_state(self.config, self.robot.nv, self.task_dims)

    def default_bounds(self, qdd_max: float = DEFAULT_QDD_MAX) -> cascade.Bounds:
        """The robot's torque limits, ``±qdd_max`` acceleration limits [rad/s² | m/s²] (> 0;
        ``inf``: none), unit weights, unbounded slacks."""
        _check_gain("qdd_max", qdd_max, positive=True, allow_inf=True)
        nv = self.robot.nv
        slack = tuple(
            jnp.full(m, cascade.OPEN_BOUND) if self.config.slack_bounded(k) else jnp.zeros(0)
            for k, m in enumerate(self.task_dims)
        )
        return cascade.Bounds(
            tau_min=jnp.asarray(self.robot.tau_min),
            tau_max=jnp.asarray(self.robot.tau_max),
            qdd_min=jnp.full(nv, -qdd_max),
            qdd_max=jnp.full(nv, qdd_max),
            reg_weight=jnp.ones(nv),
            slack_min=tuple(-s for s in slack),
            slack_max=slack,
        )

    def default_params(
        self,
        terms: Terms,
        kp: float = PAPER_KP,
        kv: float = PAPER_KV,
        kpj: float = 0.0,
        kvj: float = PAPER_KVJ,
    ) -> Params:
        """Regulation params: frames hold their current pose, joints hold their current
        position (pure damping when ``kpj = 0``), the paper's gains, the robot's limits.

        Gains are finite and >= 0 (checked when they are concrete; traced gains pass)."""
        for name, v in (("kp", kp), ("kv", kv), ("kpj", kpj), ("kvj", kvj)):
            _check_gain(name, v)
        targets, gains = [], []
        for lv in self.levels:
            tl, gl = [], []
            for t in lv:
                if isinstance(t, tasks.FrameTask):
                    tl.append(tasks.hold_target(terms, t.frame))
                    gl.append(tasks.Gains(kp=jnp.asarray(kp), kv=jnp.asarray(kv)))
                else:
                    idx = np.asarray(t.dofs)
                    z = jnp.zeros(t.m, terms.qd.dtype)
                    tl.append(tasks.JointTarget(q=jnp.asarray(terms.q)[idx], qd=z, qdd=z))
                    gl.append(tasks.Gains(kp=jnp.asarray(kpj), kv=jnp.asarray(kvj)))
            targets.append(tuple(tl))
            gains.append(tuple(gl))
        return Params(targets=tuple(targets), gains=tuple(gains), bounds=self.default_bounds())

    def check_inputs(self, params: Params, state: cascade.CascadeState | None = None) -> None:
        """Raise ``ValueError`` if ``params`` (or ``state``) do not fit this controller's
        levels: per level one target and one gains record per task, of the task's type and
        shapes (gains scalar or per row), (nv,) bounds, per-level slack limits where bounded,
        and a warm start shaped like :meth:`init_state`'s. Static shapes only: works traced."""
        nv = self.robot.nv
        if not isinstance(params, Params):
            raise ValueError(f"params must be a controller.Params, got {type(params).__name__}")

        def shape(x):
            return tuple(np.shape(x))

        def need(where, x, want):
            if shape(x) != want:
                raise ValueError(f"{where}: shape {shape(x)}, expected {want}")

        K = len(self.levels)
        for name in ("targets", "gains"):
            got = getattr(params, name)
            if not isinstance(got, tuple | list) or len(got) != K or any(
                    not isinstance(g, tuple | list) or len(g) != len(lv)
                    for g, lv in zip(got, self.levels, strict=False)):
                counts = [len(lv) for lv in self.levels]
                raise ValueError(f"params.{name} must hold, per level, one entry per task "
                                 f"({counts} tasks); got {jax.tree.structure(got)}")
        for k, (lv, tl, gl) in enumerate(zip(self.levels, params.targets, params.gains,
                                             strict=True)):
            for j, (t, tg, g) in enumerate(zip(lv, tl, gl, strict=True)):
                at = f"level {k + 1}, task {j + 1}" + (f" ({t.name})" if t.name else "")
                if isinstance(t, tasks.FrameTask):
                    if not isinstance(tg, tasks.FrameTarget):
                        raise ValueError(f"{at}: a FrameTask needs a FrameTarget, got "
                                         f"{type(tg).__name__}")
                    for f, want in (("pos", (3,)), ("rot", (3, 3)), ("vel", (6,)),
                                    ("acc", (6,))):
                        need(f"{at}: target.{f}", getattr(tg, f), want)
                else:
                    if not isinstance(tg, tasks.JointTarget):
                        raise ValueError(f"{at}: a JointTask needs a JointTarget, got "
                                         f"{type(tg).__name__}")
                    for f in ("q", "qd", "qdd"):
                        need(f"{at}: target.{f}", getattr(tg, f), (t.m,))
                if not isinstance(g, tasks.Gains):
                    raise ValueError(f"{at}: gains must be tasks.Gains, got {type(g).__name__}")
                for f in ("kp", "kv"):
                    if shape(getattr(g, f)) not in ((), (t.m,)):
                        raise ValueError(f"{at}: gains.{f} shape {shape(getattr(g, f))}, "
                                         f"expected () or ({t.m},)")
        b = params.bounds
        if not isinstance(b, cascade.Bounds):
            raise ValueError(f"params.bounds must be a cascade.Bounds, got {type(b).__name__}")
        for f in ("tau_min", "tau_max", "qdd_min", "qdd_max", "reg_weight"):
            need(f"bounds.{f}", getattr(b, f), (nv,))
        if any(self.config.slack_bounded(k) for k in range(K)):
            for f in ("slack_min", "slack_max"):
                v = getattr(b, f)
                if len(v) != K:
                    raise ValueError(f"bounds.{f}: {len(v)} entries, expected one per level "
                                     f"({K}; see default_bounds)")
                for k, m in enumerate(self.task_dims):
                    if self.config.slack_bounded(k):
                        need(f"bounds.{f}[{k}] (level {k + 1})", v[k], (m,))
        if state is not None:
            ref = self.init_state()
            if jax.tree.structure(state) != jax.tree.structure(ref) or any(
                    shape(a) != shape(r) for a, r in zip(jax.tree.leaves(state),
                                                         jax.tree.leaves(ref), strict=True)):
                raise ValueError(
                    "state does not fit this controller (from another controller or config?): "
                    f"got shapes {jax.tree.map(shape, state)}, expected "
                    f"{jax.tree.map(shape, ref)}; use init_state()")

    @precision.highest
    def rows(self, terms: Terms, params: Params) -> list[tasks.TaskRows]:
        """Task rows of every level at ``terms`` (eqs. 21–23)."""
        out = []
        for lv, tl, gl in zip(self.levels, params.targets, params.gains, strict=True):
            blocks = []
            for t, target, g in zip(lv, tl, gl, strict=True):
                if isinstance(t, tasks.FrameTask):
                    blocks.append(tasks.frame_rows(t, terms, target, g))
                else:
                    blocks.append(tasks.joint_rows(t, terms, target, g))
            out.append(tasks.stack(blocks))
        return out

    def control(
        self, terms: Terms, params: Params, state: cascade.CascadeState | None = None
    ) -> tuple[jax.Array, cascade.CascadeInfo, cascade.CascadeState]:
        """One control step: ``(τ, info, new_state)``; see :func:`hqp_jax.cascade.solve`.

        Shapes of ``params`` and ``state`` are checked against the levels when traced (a
        clear ``ValueError`` instead of a broadcasting error deep inside the cascade)."""
        self.check_inputs(params, state)
        with jax.named_scope("hqp.rows"):
            rows = self.rows(terms, params)
        with jax.named_scope("hqp.cascade"):
            return cascade.solve(self.config, terms, rows, params.bounds, state,
                                 self.full_rank)


def paper_levels(robot: Robot, nullspace_joints: Sequence[str] | None = None) -> tuple:
    """The paper's hierarchy: level 1 = 6-D pose of every task frame; level 2 = joint damping on
    all joints (eq. 22) or, with ``nullspace_joints``, a posture PD on those joints (eq. 23)."""
    level1 = tuple(tasks.FrameTask(frame=i, name=n) for i, n in enumerate(robot.frame_names))
    if nullspace_joints is None:
        level2 = (tasks.JointTask(dofs=tuple(range(robot.nv)), name="joint_damping"),)
    else:
        level2 = (tasks.JointTask(dofs=robot.dofs(nullspace_joints), name="posture"),)
    return (level1, level2)


def paper_controller(
    robot: Robot,
    formulation: str = "rhqp",
    nullspace_joints: Sequence[str] | None = None,
    **config,
) -> Controller:
    """A :class:`Controller` with the paper's two levels (see :func:`paper_levels`)."""
    cfg = cascade.CascadeConfig(formulation=formulation, **config)
    return Controller(robot=robot, levels=paper_levels(robot, nullspace_joints), config=cfg)
