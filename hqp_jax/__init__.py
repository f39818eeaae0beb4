"""hqp_jax: a differentiable, batched, strict-priority (HQP / rHQP) torque controller in JAX.

Data flows one way: :mod:`~hqp_jax.robot` (static spec) → :mod:`~hqp_jax.dynamics` (``Terms``)
→ :mod:`~hqp_jax.tasks` (task rows) → :mod:`~hqp_jax.cascade` (one :mod:`~hqp_jax.qp` per
level) → τ. :mod:`~hqp_jax.controller` is the recipe users call; :mod:`~hqp_jax.realtime` the
CPU 1 kHz path; :mod:`~hqp_jax.sim` batched MJX rollouts; :mod:`~hqp_jax.viz` rerun logging
(imported lazily, never by ``import hqp_jax``).

Importing this package sets no JAX flags: enable float64 yourself
(``jax.config.update("jax_enable_x64", True)``) where you want it.
"""

from hqp_jax import cascade, controller, dynamics, qp, robot, scenarios, tasks, trajectory
from hqp_jax.cascade import Bounds, CascadeConfig, CascadeInfo, CascadeState
from hqp_jax.controller import Controller, Params, paper_controller, paper_levels
from hqp_jax.dynamics import Terms, make_mjx_terms, mujoco_terms
from hqp_jax.qp import QP, ADMMSettings, QPSolution, QPState
from hqp_jax.robot import Robot, load
from hqp_jax.tasks import FrameTarget, FrameTask, Gains, JointTarget, JointTask, TaskRows

__version__ = "0.1.0"

__all__ = [
    "ADMMSettings",
    "Bounds",
    "CascadeConfig",
    "CascadeInfo",
    "CascadeState",
    "Controller",
    "FrameTarget",
    "FrameTask",
    "Gains",
    "JointTarget",
    "JointTask",
    "Params",
    "QP",
    "QPSolution",
    "QPState",
    "Robot",
    "TaskRows",
    "Terms",
    "cascade",
    "controller",
    "dynamics",
    "load",
    "make_mjx_terms",
    "mujoco_terms",
    "paper_controller",
    "paper_levels",
    "qp",
    "robot",
    "scenarios",
    "tasks",
    "trajectory",
]
