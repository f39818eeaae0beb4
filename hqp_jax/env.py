"""RL environment: a policy sets task-space targets, the strict-priority controller runs below.

A functional environment in the Brax / MuJoCo Playground style::

    env = ReachEnv()                                  # ids, sizes, model resolved here
    state = jax.jit(env.reset)(rng)                   # State: obs, reward, done, metrics, info
    state = jax.jit(env.step)(state, action)          # pure; vmap over envs as you like

**Batched, fast.** ``vmap`` the env with ``axis_name=sim.BATCH_AXIS`` (what :func:`brax_wrap`
does) and give it a controller built with ``batch_axis=sim.BATCH_AXIS`` (the default
controller is): the cascade then runs its warm active set, and the interior point only for the
envs whose warm step failed. Under a plain ``vmap``, or with a controller without
``batch_axis``, it computes both for every env: 5.4× slower on the CPU at 8 envs, 4.3× (against
the ``fast`` setting) on an H100 at 4096, the same tracking (``docs/results/rl_gpu_probe.py``)::

    env = ReachEnv()                                    # or ReachEnv(ctrl=...) with batch_axis
    step = jax.jit(jax.vmap(env.step, axis_name=sim.BATCH_AXIS))

The policy decides *what* the hands should do; the HQP cascade (:mod:`hqp_jax.controller`)
decides the joint torques, every physics step, with the priorities and the torque limits held
whatever the action is.

**Timing.** One :meth:`ReachEnv.step` is one policy step of ``substeps`` physics steps of the
model's timestep (1 ms for the bundled dual arm): the policy runs at ``1 / (substeps · dt)``
(50 Hz for 20 substeps) and the controller at ``1 / dt`` (1 kHz) inside a ``lax.scan``, each
physics step exactly ``sim.controlled_step`` (smooth stages → ``Terms`` → cascade → τ → the
rest of ``mjx.step``), the cascade's warm start carried across steps.

**Task** (:class:`ReachEnv`): both hands reach randomized goal poses — each hand's home pose
moved by a uniform offset in a box of half-width ``goal_pos_range`` and rotated by a random
rotation vector of norm ≤ ``goal_rot_range`` — while level 2 holds a posture (PD to the home
joint positions, in the null space of the hands). Episodes last ``episode_length`` policy steps
and reset themselves (a fresh goal and initial pose) when done.

**Action** ``a ∈ [-1, 1]^A`` (clipped; non-finite entries read as 0), per hand ``i``:
position offsets ``a_p,i`` (3), with ``rotation`` rotation offsets ``a_r,i`` (3), with
``gain_action`` a stiffness command ``a_k,i`` (1); laid out ``[a_p,1, a_p,2, a_r,1, a_r,2,
a_k,1, a_k,2]``. With ``p_i, R_i`` the hand pose at the start of the policy step, the level-1
target of hand i for its substeps is

    p_d,i = p_i + s_p a_p,i,    R_d,i = exp(s_r a_r,i) R_i,    v_d,i = 0,  a_d,i = 0,
    kp_i = kp_min (kp_max / kp_min)^((a_k,i + 1) / 2)  (else kp),   kv_i = 2 ζ √kp_i

(``s_p = pos_scale`` [m], ``s_r = rot_scale`` [rad]): a bounded task-space step command, as an
operational-space "delta pose" controller takes. The gains stay inside ``[kp_min, kp_max]``;
the torque box of the cascade holds whatever the targets and gains are.

**Observation** (``observation_size = 2 nv + 6 n_h + A``)::

    [q − q_home (nv), 0.1 q̇ (nv), (g_p,i − p_i) / d_ref (3 n_h), log(G_i R_iᵀ) (3 n_h), a_prev (A)]

**Reward** per policy step, with ``e_p,i = ‖g_p,i − p_i‖`` [m] and ``e_r,i = ‖log(G_i R_iᵀ)‖``
[rad] at the end of the step::

    r = − Σ_i e_p,i / d_ref − w_rot Σ_i e_r,i + w_bonus · (fraction of hands within tolerance)
        + w_progress Σ_i [(e⁻_p,i − e_p,i) / d_ref + w_rot (e⁻_r,i − e_r,i)]
        − w_smooth ‖a − a_prev‖² / A − w_tau · mean over substeps and joints of (τ_j / τ̄_j)²

(``e⁻`` the errors at the start of the step). The progress term is the potential difference
``w_progress (Φ(s') − Φ(s))`` of ``Φ = −Σ_i (e_p,i / d_ref + w_rot e_r,i)`` (shaping with γ = 1,
Ng et al. 1999: it telescopes over an episode, so it hardly changes which policy is best) and
credits each action with what it achieved at once.

A non-finite state ends the episode with ``− fail_penalty``.

**State** is a NamedTuple pytree with the fields Brax's wrappers and trainers use
(``pipeline_state, obs, reward, done, metrics, info`` and a ``replace`` method). Everything an
auto-reset must restore lives in ``pipeline_state`` (:class:`Core`: MJX data, cascade warm
start, goal, step counter, key). ``info`` carries the Brax episode bookkeeping (``steps``,
``truncation``, ``time_out``, ``episode_done``, ``episode_metrics``) so that Brax's PPO can run
on the env after a ``VmapWrapper`` (:func:`brax_wrap`); ``metrics`` holds per-step
figures of the transition (tracking error, success, max ``|τ| / τ̄``, simulator clamp, solver
health).

Brax is never imported by this module (it is the optional ``[rl]`` extra); :func:`brax_wrap`
imports it when called. Dtype follows ``jax_enable_x64`` at construction (float32 by default —
the GPU setting; the tests run float64).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from hqp_jax import cascade, controller, dynamics, sim, tasks
from hqp_jax.math import orientation_error, so3_exp
from hqp_jax.robot import Robot

__all__ = ["METRIC_NAMES", "Core", "ReachConfig", "ReachEnv", "State", "brax_wrap",
           "patch_jax_for_brax"]

# Per-step metrics of a transition (State.metrics; Brax sums them per episode):
METRIC_NAMES = (
    "pos_err",  # mean over hands of ‖g_p,i − p_i‖ at the end of the step [m]
    "rot_err",  # mean over hands of ‖log(G_i R_iᵀ)‖ [rad]
    "success",  # fraction of hands within (pos_tol, rot_tol)
    "tau_ratio",  # max over substeps and joints of |τ_j| / (limit on τ_j's side); ≤ 1
    "tau_clamp",  # max over substeps of |qfrc_actuator − τ|: what MuJoCo clamped [N m | N]
    "clip",  # max over substeps of the cascade's safety clip [N m | N] (≈ 0)
    "qp_not_solved",  # fraction of substeps whose status has QP_NOT_SOLVED
    "fallback",  # fraction of substeps whose status has NON_FINITE_INPUT
    "kp",  # mean level-1 stiffness over hands [1/s²]
)


class Core(NamedTuple):
    """Everything the env needs to continue (``State.pipeline_state``); leading axes when batched.

    Attributes:
        data: ``mjx.Data`` at the start of the next policy step.
        cstate: ``cascade.CascadeState``, the warm start of the next control step.
        goal_pos: (n_h, 3) goal positions of the hands [m].
        goal_rot: (n_h, 3, 3) goal orientations.
        hand_pos: (n_h, 3) hand positions at ``data``'s state [m].
        hand_rot: (n_h, 3, 3) hand orientations at ``data``'s state.
        prev_action: (A,) the last (clipped) action, zeros after a reset.
        t: () int32 policy steps taken in this episode.
        rng: (2,) uint32 key of this env's future resets.
    """

    data: Any
    cstate: cascade.CascadeState
    goal_pos: jax.Array
    goal_rot: jax.Array
    hand_pos: jax.Array
    hand_rot: jax.Array
    prev_action: jax.Array
    t: jax.Array
    rng: jax.Array


class State(NamedTuple):
    """Env state (Brax field names). ``replace(**kw)`` is ``_replace`` under Brax's name.

    Attributes:
        pipeline_state: :class:`Core`.
        obs: (observation_size,) observation after the step (after an auto-reset: the new
            episode's first observation).
        reward: () reward of the transition.
        done: () 1.0 when the episode ended at this transition (time limit or failure), else 0.
        metrics: dict name → () per-step figures (:data:`METRIC_NAMES`).
        info: dict with ``steps`` (policy steps of the episode so far, counted before an
            auto-reset), ``truncation`` / ``time_out`` (1.0 when the time limit ended it),
            ``episode_done`` and ``episode_metrics`` (running sums of ``sum_reward``,
            ``length`` and every metric over the current episode; restarted after ``done``).
    """

    pipeline_state: Core
    obs: jax.Array
    reward: jax.Array
    done: jax.Array
    metrics: dict
    info: dict

    def replace(self, **kw) -> State:
        return self._replace(**kw)


@dataclasses.dataclass(frozen=True)
class ReachConfig:
    """Static configuration of :class:`ReachEnv` (changing it recompiles).

    Attributes:
        substeps: physics (= control) steps per policy step (policy rate 1 / (substeps · dt)).
        episode_length: policy steps per episode.
        rotation: the action includes rotation offsets of the hands' targets.
        gain_action: the action includes a stiffness command per hand.
        pos_scale: target position offset at |a| = 1 [m].
        rot_scale: target rotation offset at |a| = 1 [rad].
        kp: level-1 stiffness without ``gain_action`` [1/s²].
        kp_min, kp_max: stiffness range of ``gain_action`` [1/s²] (log-scaled).
        damping_ratio: ζ of the level-1 gains, kv = 2 ζ √kp.
        posture_kp, posture_kv: level-2 posture gains (PD to the home joint positions) [1/s²,
            1/s]; ``posture_kp = 0`` is pure joint damping.
        goal_pos_range: half-width of the goal position box around the home hand position [m].
        goal_rot_range: max rotation of the goal orientation from the home hand orientation
            [rad].
        init_qpos_noise: uniform initial joint noise around home [rad | m].
        pos_tol, rot_tol: a hand within both has reached its goal [m, rad].
        dist_ref: position error scale of the reward [m].
        w_rot, w_bonus, w_progress, w_smooth, w_tau: reward weights (see the module
            docstring).
        fail_penalty: reward subtracted when the state goes non-finite.
    """

    substeps: int = 20
    episode_length: int = 100
    rotation: bool = True
    gain_action: bool = False
    pos_scale: float = 0.05
    rot_scale: float = 0.2
    kp: float = 100.0
    kp_min: float = 25.0
    kp_max: float = 400.0
    damping_ratio: float = 1.0
    posture_kp: float = 10.0
    posture_kv: float = 10.0
    goal_pos_range: float = 0.12
    goal_rot_range: float = 0.3
    init_qpos_noise: float = 0.05
    pos_tol: float = 0.02
    rot_tol: float = 0.1
    dist_ref: float = 0.1
    w_rot: float = 0.5
    w_bonus: float = 1.0
    w_progress: float = 10.0
    w_smooth: float = 0.01
    w_tau: float = 0.1
    fail_penalty: float = 10.0

    def __post_init__(self):
        for name in ("substeps", "episode_length"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 1:
                raise ValueError(f"{name} must be an int >= 1, got {v!r}")
        for name in ("pos_scale", "rot_scale", "kp", "kp_min", "kp_max", "damping_ratio",
                     "dist_ref", "pos_tol", "rot_tol"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {v!r}")
        for name in ("posture_kp", "posture_kv", "goal_pos_range", "goal_rot_range",
                     "init_qpos_noise", "w_rot", "w_bonus", "w_progress", "w_smooth", "w_tau",
                     "fail_penalty"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")
        if self.rot_scale > math.pi / 2:
            raise ValueError(f"rot_scale must be <= pi/2 rad, got {self.rot_scale}")
        if self.goal_rot_range > math.pi / 2:
            raise ValueError(f"goal_rot_range must be <= pi/2 rad, got {self.goal_rot_range}")
        if not self.kp_min <= self.kp_max:
            raise ValueError(f"kp_min must be <= kp_max, got {self.kp_min} > {self.kp_max}")


def _hand_tasks(ctrl: controller.Controller, frames: tuple[int, ...]) -> dict:
    """(level, task index) → hand index for every FrameTask of the controller."""
    where = {}
    for k, lv in enumerate(ctrl.levels):
        for j, t in enumerate(lv):
            if isinstance(t, tasks.FrameTask):
                if t.frame not in frames:
                    raise ValueError(
                        f"level {k + 1} has a frame task on frame {t.frame} "
                        f"({ctrl.robot.frame_names[t.frame]!r}), which is not one of the env's "
                        f"hands {[ctrl.robot.frame_names[f] for f in frames]}")
                where[(k, j)] = frames.index(t.frame)
    missing = set(range(len(frames))) - set(where.values())
    if missing:
        names = [ctrl.robot.frame_names[frames[i]] for i in sorted(missing)]
        raise ValueError(f"the controller has no frame task for the hands {names}")
    return where


@dataclasses.dataclass(frozen=True, eq=False)
class ReachEnv:
    """Both hands reach random goal poses; the HQP cascade runs underneath at every physics step.

    Args:
        ctrl: the controller (default ``controller.paper_controller(robot.load(),
            nullspace_joints=<all joints>, batch_axis=sim.BATCH_AXIS)``: level 1 both hands
            6-D, level 2 a posture on every joint; the compacted fallback under a ``vmap``
            named ``sim.BATCH_AXIS``, the plain path elsewhere). Every frame task must be on
            one of ``hands``; joint tasks get the posture target (home) and gains
            ``(posture_kp, posture_kv)``. Its ``config`` picks the solver.
        config: :class:`ReachConfig`.
        hands: task-frame names the policy moves (their order is the action's hand order).

    Raises:
        ValueError: unknown frame names, a controller without a frame task per hand or with one
            on another frame, a bad config.

    Attributes (derived, static): ``robot``, ``mx`` (the MJX model), ``observation_size``,
    ``action_size``, ``dt`` (policy step [s]), ``episode_length``.
    """

    ctrl: controller.Controller | None = None
    config: ReachConfig = ReachConfig()
    hands: tuple[str, ...] = ("left_ee", "right_ee")

    def __post_init__(self):
        if not isinstance(self.config, ReachConfig):
            raise TypeError(f"config must be a ReachConfig, got {type(self.config).__name__}")
        ctrl = self.ctrl
        if ctrl is None:
            from hqp_jax import robot as robot_mod

            rob = robot_mod.load()
            ctrl = controller.paper_controller(rob, nullspace_joints=rob.dof_names,
                                               batch_axis=sim.BATCH_AXIS)
        if not isinstance(ctrl, controller.Controller):
            raise TypeError(f"ctrl must be a Controller, got {type(ctrl).__name__}")
        hands = (self.hands,) if isinstance(self.hands, str) else tuple(self.hands)
        if not hands or len(set(hands)) != len(hands):
            raise ValueError(f"hands must be distinct task-frame names, got {hands}")
        rob: Robot = ctrl.robot
        frames = tuple(rob.frame(h) for h in hands)  # ValueError for unknown names
        object.__setattr__(self, "ctrl", ctrl)
        object.__setattr__(self, "hands", hands)
        object.__setattr__(self, "_frames", frames)
        object.__setattr__(self, "_hand_of", _hand_tasks(ctrl, frames))
        mx = dynamics.put_model(rob)
        object.__setattr__(self, "mx", mx)
        home = np.asarray(rob.home, dtype=float)
        object.__setattr__(self, "_home", home)
        m = rob.model
        limited = m.jnt_limited[m.dof_jntid].astype(bool)
        object.__setattr__(self, "_q_lo", np.where(limited, m.jnt_range[m.dof_jntid, 0], -np.inf))
        object.__setattr__(self, "_q_hi", np.where(limited, m.jnt_range[m.dof_jntid, 1], np.inf))
        # Home hand poses (the goal centres), from C MuJoCo once.
        import mujoco

        d = mujoco.MjData(m)
        d.qpos[:] = home
        mujoco.mj_kinematics(m, d)
        sites = rob.frame_sites[list(frames)]
        object.__setattr__(self, "_home_pos", d.site_xpos[sites].copy())
        object.__setattr__(self, "_home_rot", d.site_xmat[sites].reshape(-1, 3, 3).copy())
        # 1 / limit on each side of τ (0 where unlimited): |τ_j| / limit = max(τ/τ̄, τ/τ̲).
        hi, lo = np.asarray(rob.tau_max, float), np.asarray(rob.tau_min, float)
        ok_hi = np.isfinite(hi) & (hi > 0)
        ok_lo = np.isfinite(lo) & (lo < 0)
        object.__setattr__(self, "_inv_hi", np.where(ok_hi, 1.0 / np.where(ok_hi, hi, 1.0), 0.0))
        object.__setattr__(self, "_inv_lo", np.where(ok_lo, 1.0 / np.where(ok_lo, lo, -1.0), 0.0))

    # ----------------------------------------------------------------------------------------
    # Static sizes

    @property
    def robot(self) -> Robot:
        return self.ctrl.robot

    @property
    def n_hands(self) -> int:
        return len(self.hands)

    @property
    def action_size(self) -> int:
        c = self.config
        return self.n_hands * (3 + (3 if c.rotation else 0) + (1 if c.gain_action else 0))

    @property
    def observation_size(self) -> int:
        return 2 * self.robot.nv + 6 * self.n_hands + self.action_size

    @property
    def dt(self) -> float:
        """Policy step [s]: ``substeps · timestep``."""
        return float(self.robot.model.opt.timestep) * self.config.substeps

    @property
    def episode_length(self) -> int:
        return self.config.episode_length

    @property
    def backend(self) -> str:
        return "mjx"

    @property
    def unwrapped(self) -> ReachEnv:
        return self

    # ----------------------------------------------------------------------------------------
    # Pieces

    def _kinematics(self, d) -> tuple[jax.Array, jax.Array]:
        """(n_h, 3), (n_h, 3, 3) hand poses at ``d``'s qpos (forward kinematics only)."""
        d = mjx.kinematics(self.mx, d)
        sites = np.asarray(self.robot.frame_sites)[list(self._frames)]
        return d.site_xpos[sites], d.site_xmat[sites].reshape(-1, 3, 3)

    def _errors(self, core: Core) -> tuple[jax.Array, jax.Array]:
        """(n_h, 3) position errors g − p [m] and (n_h, 3) orientation errors log(G Rᵀ) [rad]."""
        return core.goal_pos - core.hand_pos, orientation_error(core.goal_rot, core.hand_rot)

    def _obs(self, core: Core) -> jax.Array:
        e_p, e_r = self._errors(core)
        d = core.data
        dtype = d.qpos.dtype
        return jnp.concatenate([
            d.qpos - jnp.asarray(self._home, dtype),
            0.1 * d.qvel,
            (e_p / self.config.dist_ref).reshape(-1),
            e_r.reshape(-1),
            core.prev_action,
        ]).astype(dtype)

    def _reset_core(self, rng: jax.Array) -> Core:
        c = self.config
        mx = self.mx
        d = mjx.make_data(mx)
        dtype = d.qpos.dtype
        k_q, k_p, k_r, k_next = jax.random.split(rng, 4)
        nh = self.n_hands
        noise = jax.random.uniform(k_q, (self.robot.nq,), dtype, -1.0, 1.0) * c.init_qpos_noise
        q = jnp.clip(jnp.asarray(self._home, dtype) + noise, jnp.asarray(self._q_lo, dtype),
                     jnp.asarray(self._q_hi, dtype))
        d = d.replace(qpos=q, qvel=jnp.zeros(self.robot.nv, dtype))
        goal_pos = jnp.asarray(self._home_pos, dtype) + c.goal_pos_range * jax.random.uniform(
            k_p, (nh, 3), dtype, -1.0, 1.0)
        k_dir, k_ang = jax.random.split(k_r)
        axis = jax.random.normal(k_dir, (nh, 3), dtype)
        axis = axis / jnp.maximum(jnp.linalg.norm(axis, axis=-1, keepdims=True), 1e-9)
        angle = c.goal_rot_range * jax.random.uniform(k_ang, (nh, 1), dtype)
        goal_rot = so3_exp(axis * angle) @ jnp.asarray(self._home_rot, dtype)
        hand_pos, hand_rot = self._kinematics(d)
        cstate = jax.tree.map(lambda x: jnp.asarray(x, dtype), self.ctrl.init_state())
        return Core(
            data=d,
            cstate=cstate,
            goal_pos=goal_pos,
            goal_rot=goal_rot,
            hand_pos=hand_pos,
            hand_rot=hand_rot,
            prev_action=jnp.zeros(self.action_size, dtype),
            t=jnp.zeros((), jnp.int32),
            rng=k_next,
        )

    def _split_action(self, a: jax.Array, dtype):
        """(n_h, 3) position, (n_h, 3) rotation commands and (n_h,) stiffnesses from ``a``."""
        c = self.config
        nh = self.n_hands
        a_p = a[: 3 * nh].reshape(nh, 3)
        i = 3 * nh
        if c.rotation:
            a_r = a[i: i + 3 * nh].reshape(nh, 3)
            i += 3 * nh
        else:
            a_r = jnp.zeros((nh, 3), dtype)
        if c.gain_action:
            u = 0.5 * (a[i: i + nh] + 1.0)
            kp = c.kp_min * (c.kp_max / c.kp_min) ** u
        else:
            kp = jnp.full((nh,), c.kp, dtype)
        return a_p, a_r, kp

    def _params(self, core: Core, a: jax.Array) -> controller.Params:
        """Controller params of the policy step: hand targets and gains from ``a``, posture."""
        c = self.config
        dtype = core.data.qpos.dtype
        a_p, a_r, kp = self._split_action(a, dtype)
        pos_d = core.hand_pos + c.pos_scale * a_p
        rot_d = so3_exp(c.rot_scale * a_r) @ core.hand_rot
        kv = 2.0 * c.damping_ratio * jnp.sqrt(kp)
        z6 = jnp.zeros(6, dtype)
        home = jnp.asarray(self._home, dtype)
        targets, gains = [], []
        for k, lv in enumerate(self.ctrl.levels):
            tl, gl = [], []
            for j, t in enumerate(lv):
                if isinstance(t, tasks.FrameTask):
                    h = self._hand_of[(k, j)]
                    tl.append(tasks.FrameTarget(pos=pos_d[h], rot=rot_d[h], vel=z6, acc=z6))
                    gl.append(tasks.Gains(kp=kp[h], kv=kv[h]))
                else:
                    idx = np.asarray(t.dofs)
                    z = jnp.zeros(t.m, dtype)
                    tl.append(tasks.JointTarget(q=home[idx], qd=z, qdd=z))
                    gl.append(tasks.Gains(kp=jnp.asarray(c.posture_kp, dtype),
                                          kv=jnp.asarray(c.posture_kv, dtype)))
            targets.append(tuple(tl))
            gains.append(tuple(gl))
        bounds = jax.tree.map(lambda x: jnp.asarray(x, dtype), self.ctrl.default_bounds())
        return controller.Params(targets=tuple(targets), gains=tuple(gains), bounds=bounds)

    def _simulate(self, core: Core, params: controller.Params):
        """``substeps`` controlled physics steps; returns (data, cstate, per-step aggregates)."""
        ctrl, mx = self.ctrl, self.mx
        dtype = core.data.qpos.dtype
        inv_hi = jnp.asarray(self._inv_hi, dtype)
        inv_lo = jnp.asarray(self._inv_lo, dtype)
        not_solved = jnp.int32(cascade.QP_NOT_SOLVED)
        nonfinite_in = jnp.int32(cascade.NON_FINITE_INPUT)

        def body(carry, _):
            d, cstate = carry

            def policy(d_s):
                terms = dynamics.terms_from_mjx_data(ctrl.robot, mx, d_s, factor=True)
                tau, info, new_state = ctrl.control(terms, params, cstate)
                return tau, (info, new_state)

            d_next, _, tau, (info, cstate) = sim.controlled_step(ctrl, mx, d, policy)
            ratio = jnp.maximum(tau * inv_hi, tau * inv_lo)
            out = (
                jnp.max(ratio),
                jnp.mean(ratio**2),
                jnp.max(jnp.abs(d_next.qfrc_actuator - tau)),
                info.clip.astype(dtype),
                ((info.status & not_solved) != 0).astype(dtype),
                ((info.status & nonfinite_in) != 0).astype(dtype),
            )
            return (d_next, cstate), out

        (d, cstate), (r_max, r_sq, clamp, clip, ns, nf) = jax.lax.scan(
            body, (core.data, core.cstate), None, length=self.config.substeps)
        agg = dict(tau_ratio=jnp.max(r_max), tau_sq=jnp.mean(r_sq), tau_clamp=jnp.max(clamp),
                   clip=jnp.max(clip), qp_not_solved=jnp.mean(ns), fallback=jnp.mean(nf))
        return d, cstate, agg

    # ----------------------------------------------------------------------------------------
    # The env interface

    def reset(self, rng: jax.Array) -> State:
        """A new episode: home pose + uniform joint noise at rest, a random goal per hand.

        Args:
            rng: a PRNG key (raw ``(2,) uint32`` as Brax passes, or a typed key).
        """
        core = self._reset_core(rng)
        dtype = core.data.qpos.dtype
        zero = jnp.zeros((), dtype)
        metrics = {name: zero for name in METRIC_NAMES}
        info = {
            "steps": zero,
            "truncation": zero,
            "time_out": zero,
            "episode_done": zero,
            "episode_metrics": {"sum_reward": zero, "length": zero,
                                **{name: zero for name in METRIC_NAMES}},
        }
        return State(pipeline_state=core, obs=self._obs(core), reward=zero, done=zero,
                     metrics=metrics, info=info)

    def step(self, state: State, action: jax.Array) -> State:
        """One policy step: ``substeps`` physics steps with the controller in the loop.

        Args:
            state: the current :class:`State`.
            action: (action_size,) in [-1, 1] (clipped; non-finite entries count as 0).

        Returns:
            The next :class:`State`. When the episode ends (``episode_length`` steps, or a
            non-finite state), ``done = 1`` and the returned ``pipeline_state`` / ``obs`` are a
            fresh episode's (a new random goal); ``reward`` and ``metrics`` are the transition's.
        """
        c = self.config
        core = state.pipeline_state
        dtype = core.data.qpos.dtype
        a = jnp.asarray(action, dtype).reshape(self.action_size)
        a = jnp.where(jnp.isfinite(a), jnp.clip(a, -1.0, 1.0), 0.0)
        params = self._params(core, a)
        d, cstate, agg = self._simulate(core, params)
        hand_pos, hand_rot = self._kinematics(d)
        nxt = core._replace(data=d, cstate=cstate, hand_pos=hand_pos, hand_rot=hand_rot,
                            prev_action=a, t=core.t + 1)

        e_p0, e_r0 = self._errors(core)
        e_p, e_r = self._errors(nxt)
        dp = jnp.linalg.norm(e_p, axis=-1)  # (n_h,)
        dr = jnp.linalg.norm(e_r, axis=-1)
        dp0 = jnp.linalg.norm(e_p0, axis=-1)  # at the step's start
        dr0 = jnp.linalg.norm(e_r0, axis=-1)
        progress = jnp.sum(dp0 - dp) / c.dist_ref + c.w_rot * jnp.sum(dr0 - dr)
        within = ((dp < c.pos_tol) & (dr < c.rot_tol)).astype(dtype)
        finite = jnp.all(jnp.isfinite(d.qpos)) & jnp.all(jnp.isfinite(d.qvel))
        smooth = jnp.sum((a - core.prev_action) ** 2) / self.action_size
        reward = (-jnp.sum(dp) / c.dist_ref - c.w_rot * jnp.sum(dr) + c.w_bonus * jnp.mean(within)
                  + c.w_progress * progress - c.w_smooth * smooth - c.w_tau * agg["tau_sq"])
        reward = jnp.where(finite, reward, -c.fail_penalty).astype(dtype)
        _, _, kp = self._split_action(a, dtype)
        # A step that ends non-finite has no error of its own: it reports the last finite
        # state's (the step's start; a failure must not read as perfect tracking, 0 m) and no
        # success.
        metrics = dict(
            pos_err=jnp.where(finite, jnp.mean(dp), jnp.mean(dp0)),
            rot_err=jnp.where(finite, jnp.mean(dr), jnp.mean(dr0)),
            success=jnp.where(finite, jnp.mean(within), 0.0),
            tau_ratio=agg["tau_ratio"], tau_clamp=agg["tau_clamp"], clip=agg["clip"],
            qp_not_solved=agg["qp_not_solved"], fallback=agg["fallback"], kp=jnp.mean(kp),
        )
        metrics = {k: jnp.where(jnp.isfinite(v), v, 0.0).astype(dtype) for k, v in metrics.items()}
        time_up = nxt.t >= c.episode_length
        done_b = time_up | ~finite
        done = done_b.astype(dtype)
        truncation = (time_up & finite).astype(dtype)

        # Auto-reset: a fresh episode in place of a finished one (keys from this env's stream).
        k_reset, k_next = jax.random.split(core.rng)
        nxt = nxt._replace(rng=k_next)
        fresh = self._reset_core(k_reset)
        new_core = jax.tree.map(lambda x, y: jnp.where(done_b, x, y), fresh, nxt)
        obs = jnp.where(done_b, self._obs(fresh), self._obs(nxt))

        # Episode bookkeeping as Brax's EpisodeWrapper does it.
        prev_done = state.info["episode_done"]
        em = state.info["episode_metrics"]
        keep = 1.0 - prev_done
        new_em = dict(em)
        new_em["sum_reward"] = em["sum_reward"] * keep + reward
        new_em["length"] = em["length"] * keep + 1.0
        for name in METRIC_NAMES:
            new_em[name] = em[name] * keep + metrics[name]
        info = {
            **state.info,
            "steps": nxt.t.astype(dtype),
            "truncation": truncation,
            "time_out": truncation,
            "episode_done": done,
            "episode_metrics": new_em,
        }
        return State(pipeline_state=new_core, obs=obs, reward=reward, done=done,
                     metrics={**state.metrics, **metrics}, info=info)


# ---------------------------------------------------------------------------------------------
# Brax


def brax_wrap(env: ReachEnv, episode_length: int | None = None, action_repeat: int = 1,
              randomization_fn=None):
    """The env batched for Brax's trainers: a ``brax.envs.wrappers.training.VmapWrapper(env)``
    whose ``vmap`` names the env axis ``sim.BATCH_AXIS``.

    Pass it as ``wrap_env_fn`` to ``brax.training.agents.ppo.train`` (with ``episode_length =
    env.episode_length``): the env already does what ``EpisodeWrapper`` and
    ``AutoResetWrapper`` would (time limit, episode metrics, auto-reset with a *new* random
    goal, where Brax's ``AutoResetWrapper`` would restart every episode from the same first
    state). With the axis named, a controller built with ``batch_axis=sim.BATCH_AXIS`` runs
    its warm active set and the interior point only for the envs whose warm step failed
    (``cascade.CascadeConfig``); under Brax's own unnamed ``vmap`` (or with a controller
    without ``batch_axis``) the cascade computes both branches for every env. Imports brax
    (the ``[rl]`` extra) when called.

    Raises:
        ValueError: ``episode_length`` other than the env's, ``action_repeat != 1`` (use
            ``ReachConfig.substeps``), or a ``randomization_fn`` (not supported).
    """
    if episode_length is not None and int(episode_length) != env.episode_length:
        raise ValueError(f"episode_length {episode_length} differs from the env's "
                         f"{env.episode_length} (set it in ReachConfig)")
    if action_repeat != 1:
        raise ValueError("action_repeat must be 1: the env steps its controller "
                         "ReachConfig.substeps times per action")
    if randomization_fn is not None:
        raise ValueError("randomization_fn is not supported by hqp_jax.env")
    from brax.envs.wrappers.training import VmapWrapper

    class EnvAxisVmap(VmapWrapper):
        """``VmapWrapper`` with the env axis named ``sim.BATCH_AXIS``."""

        def reset(self, rng):
            if self.batch_size is not None:
                rng = jax.random.split(rng, self.batch_size)
            return jax.vmap(self.env.reset, axis_name=sim.BATCH_AXIS)(rng)

        def step(self, state, action):
            return jax.vmap(self.env.step, axis_name=sim.BATCH_AXIS)(state, action)

    patch_jax_for_brax()
    return EnvAxisVmap(env)


def patch_jax_for_brax() -> bool:
    """Give ``jax`` back ``device_put_replicated`` (removed in jax 0.10), which Brax 0.14.2's
    PPO and ``brax.training.pmap`` still call (google/brax#671).

    Installs JAX's documented drop-in (docs.jax.dev, "migrate_pmap": stack the leaves and
    ``device_put`` them with a ``NamedSharding`` over the devices) with the mesh axis named
    ``"i"``, Brax's pmap axis name: in jax >= 0.10 a ``pmap`` output carries
    ``NamedSharding(Mesh(devices, (axis_name,)), P(axis_name))``, so the replicated training
    state then has exactly the sharding of the epochs' outputs (any other axis name makes the
    second epoch recompile the whole training step). A no-op when jax has the function.
    Called by :func:`brax_wrap`. Returns whether it patched.
    """
    try:
        jax.device_put_replicated  # noqa: B018
        return False
    except AttributeError:
        pass
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    def device_put_replicated(x, devices):
        devices = list(devices)
        sharding = NamedSharding(Mesh(np.asarray(devices), ("i",)), PartitionSpec("i"))
        return jax.tree.map(
            lambda y: jax.device_put(jnp.stack([jnp.asarray(y)] * len(devices)), sharding), x)

    jax.device_put_replicated = device_put_replicated
    return True
