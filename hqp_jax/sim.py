"""Batched MJX rollouts of the strict-priority controller: scan over time, vmap over envs.

One control step per physics step (the model's ``timestep``, 1 kHz for the dual arm)::

    smooth stages once (fwd_position, sensor_pos, fwd_velocity, sensor_vel)
      → Terms (M, h, J, J̇q̇, frame poses; dynamics.terms_from_mjx_data)
      → τ = controller(terms, params(t), warm start)           (paper eqs. 13–20 / 3–10)
      → ctrl = τ[act_dof] / gear
      → finish the step (fwd_actuation, fwd_acceleration, constraint solve — skipped when no
        constraint row can act —, sensor_acc, integrator): the tail of ``mjx.step``, so the
        trajectory equals
        ``terms = smooth_stages(d); ctrl = f(terms); d = mjx.step(d)`` (tested to 1e-9)
        while the kinematics run once per step instead of twice.

Everything numeric is traced, per env: the initial state, the gains ``(kp, kv, kvj)``, the
tracking reference (a :class:`hqp_jax.scenarios.Tracking`) and optionally the body masses (a
payload on the hands: ``mx.replace(body_mass=...)`` inside the vmapped function). So one
compiled function serves a whole gain sweep.

* :func:`rollout` — one env, generic: ``params`` is a ``controller.Params`` or a function
  ``t -> Params``; designed to be ``vmap``-ped.
* :func:`env_rollout` — one env from an :class:`EnvInputs` record (gains, reference, masses).
* :func:`batched_rollout` — a batch of :class:`EnvInputs` (leading axis B), in chunks
  (``lax.map`` over chunks on the device, or a host loop over chunks with one compiled function),
  optionally sharded over all visible devices (``shard_map`` on the batch axis).

Per-env :class:`Metrics` (tracking error per arm in mm, torque saturation, solver health,
non-finite state) are accumulated in the scan carry, so they cost no trace memory; per-step
traces are returned only for the names asked for (:data:`TRACE_NAMES`).

Dtype follows ``jax_enable_x64`` (float32 by default — the GPU setting; tests run float64).
On XLA:CPU keep batches of MJX chunked to ≤ 64 envs (``../shared/DESIGN.md`` §5: a batched
``mjx.step`` at batch ≥ 256 hangs on a 2-core host); ``batched_rollout`` does that by default
on CPU.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from mujoco import mjx

from hqp_jax import batchwise, cascade, checks, scenarios, tasks
from hqp_jax import native as native_kernels
from hqp_jax.controller import Controller, Params, paper_controller
from hqp_jax.dynamics import Terms, fwd_velocity, terms_from_mjx_data
from hqp_jax.trace import Trace

# Per-step quantities a rollout can record (shapes per env, T = steps):
TRACE_NAMES = (
    "t",  # (T,) time of the control step [s]
    "qpos",  # (T, nq) state at the control step
    "qvel",  # (T, nv)
    "tau",  # (T, nv) applied torque [N m | N]
    "ee_pos",  # (T, nf, 3) task-frame positions [m]
    "ee_rot",  # (T, nf, 3, 3)
    "ee_pos_des",  # (T, nf, 3) desired positions (level-1 frame targets) [m]
    "ee_rot_des",  # (T, nf, 3, 3)
    "ee_err",  # (T, nf) position error norm [m]
    "status",  # (T,) int32 cascade status bits
    "prim_res",  # (T, K + 1) primal residual per QP
    "slack_norm",  # (T, K) ‖w_k‖ per task level
    "fast",  # (T, K + 1) bool per QP: the warm active set was certified (no interior point)
    "n_free",  # (T, K + 1) int32 per QP: dimension of the null space it optimized over
    "n_active",  # (T, K + 1) int32 per QP: bound rows it froze (active, multiplier non-zero)
)

# Name of the env axis of every batched function here (``jax.vmap(axis_name=BATCH_AXIS)``): a
# controller built with ``CascadeConfig(batch_axis=BATCH_AXIS)`` then runs its interior-point
# fallback only for the envs whose warm active set failed (see ``cascade.CascadeConfig``).
BATCH_AXIS = "env"

SAT_FRACTION = 0.999  # |τ| ≥ 0.999 · limit counts as saturated


class Metrics(NamedTuple):
    """Per-env summary of one rollout (add a leading batch axis when batched).

    Attributes:
        rms_err: (nf,) RMS over steps of the frame position error ‖p − p_d‖ [mm]; ``inf``
            when the state went non-finite (``nonfinite``).
        max_err: (nf,) max over steps of the same [mm] (``inf`` likewise).
        sat_frac: () fraction of (step, joint) entries with the torque at a limit
            (``τ ≥ 0.999 τ̄`` or ``τ ≤ 0.999 τ̲`` for the usual τ̲ < 0 < τ̄).
        max_prim_res: () max over steps and QPs of the QP primal residual.
        n_not_solved: () int32, steps whose status has the ``QP_NOT_SOLVED`` bit.
        n_nonfinite_input: () int32, steps whose status has the ``NON_FINITE_INPUT`` bit
            (the cascade returned its fallback torque).
        nonfinite: () bool, a NaN/inf appeared in the state (qpos, qvel) at any step.
        n_full_solve: () int32, steps where some QP ran its full solver (the interior point
            or ADMM) because the warm active set was not certified or is off; 0 for osf.
    """

    rms_err: jax.Array
    max_err: jax.Array
    sat_frac: jax.Array
    max_prim_res: jax.Array
    n_not_solved: jax.Array
    n_nonfinite_input: jax.Array
    nonfinite: jax.Array
    n_full_solve: jax.Array


class Rollout(NamedTuple):
    """Result of a rollout (leading batch axis when batched).

    Attributes:
        traces: dict name → (T, ...) per-step arrays, the names asked for.
        metrics: :class:`Metrics`.
        qpos, qvel: (nq,), (nv,) the final state (after the last step).
    """

    traces: dict
    metrics: Metrics
    qpos: jax.Array
    qvel: jax.Array
    cost: jax.Array | None = None


class Step(NamedTuple):
    """What a per-step ``cost`` of :func:`rollout` sees at control step k (one env).

    Attributes:
        t: () time [s].
        terms: ``dynamics.Terms`` at the step's state (frame poses, velocities, M, h, ...).
        tau: (nv,) applied torque [N m | N].
        params: the ``controller.Params`` of the step (targets, gains, bounds).
        info: the ``cascade.CascadeInfo`` of the solve.
        pos_des: (nf, 3) desired frame positions [m] (frames without a frame task: where they
            are).
        rot_des: (nf, 3, 3) desired frame orientations.
    """

    t: jax.Array
    terms: Terms
    tau: jax.Array
    params: Params
    info: cascade.CascadeInfo
    pos_des: jax.Array
    rot_des: jax.Array


class _SimState(NamedTuple):
    """The part of ``mjx.Data`` a step reads that changes over time (the scan carry); every
    other field is recomputed from it by the smooth stages or constant in the template."""

    qpos: jax.Array
    qvel: jax.Array
    act: jax.Array
    qacc_warmstart: jax.Array
    time: jax.Array

    @staticmethod
    def of(d: mjx.Data) -> _SimState:
        return _SimState(d.qpos, d.qvel, d.act, d.qacc_warmstart, d.time)

    def into(self, d: mjx.Data) -> mjx.Data:
        return d.replace(qpos=self.qpos, qvel=self.qvel, act=self.act,
                         qacc_warmstart=self.qacc_warmstart, time=self.time)


class EnvInputs(NamedTuple):
    """Traced per-env inputs of :func:`env_rollout` (stack for a batch: leading axis B).

    Attributes:
        qpos0: (nq,) initial joint positions.
        qvel0: (nv,) initial joint velocities.
        kp, kv: () end-effector pose gains of level 1 [1/s², 1/s] (paper: 100, 5).
        kvj: () joint damping gain of level 2 [1/s] (paper: 10).
        ref: per-env ``scenarios.Tracking`` or ``None`` (then the ``ref`` argument of
            :func:`env_rollout` / :func:`batched_rollout`, shared by all envs, is used; with
            neither, the frames hold their initial pose).
        body_mass: (nbody,) body masses overriding the model's [kg], or ``None``.
        gains: a full ``Params.gains`` pytree (per level, per task ``tasks.Gains``, scalars or
            per-row arrays) overriding ``kp, kv, kvj``, or ``None`` — per-task / per-row gains
            for tuning (:mod:`hqp_jax.tuning`).
        bounds: a ``cascade.Bounds`` overriding the robot's limits (torque, acceleration,
            weights), or ``None``.
    """

    qpos0: jax.Array
    qvel0: jax.Array
    kp: jax.Array
    kv: jax.Array
    kvj: jax.Array
    ref: scenarios.Tracking | None = None
    body_mass: jax.Array | None = None
    gains: tuple | None = None
    bounds: cascade.Bounds | None = None


# ---------------------------------------------------------------------------------------------
# One physics step, split around the controller


def smooth(mx: mjx.Model, d: mjx.Data) -> mjx.Data:
    """The position and velocity stages of ``mjx.forward`` (everything before actuation).

    Fills everything :func:`hqp_jax.dynamics.terms_from_mjx_data` reads (kinematics, COM,
    CRB inertia, ``cdof_dot``, ``qfrc_bias``) plus what the rest of the step needs
    (constraint rows, passive forces, sensors). ``ctrl`` is not read. The velocity stage is
    :func:`hqp_jax.dynamics.fwd_velocity` (``mjx.fwd_velocity`` with the COM velocities
    computed without a tree recursion), equal to MJX's to round-off.
    """
    d = mjx.fwd_position(mx, d)
    d = mjx.sensor_pos(mx, d)
    d = fwd_velocity(mx, d)
    return mjx.sensor_vel(mx, d)


def finish_step(mx: mjx.Model, d: mjx.Data, axis: str | None = None) -> mjx.Data:
    """The rest of ``mjx.step`` after :func:`smooth` with ``d.ctrl`` set.

    Mirrors ``mujoco/mjx/_src/forward.py`` (``forward`` after ``sensor_vel``, then the
    integrator chosen in ``step``), so ``finish_step(smooth(d)) == mjx.step(d)``, except that
    the constraint solver is skipped where it has nothing to do (:func:`constrained_acc`);
    ``axis``: the name of the ``vmap`` axis this runs under, or ``None`` (see there).
    """
    d = mjx.fwd_actuation(mx, d)
    d = mjx.fwd_acceleration(mx, d)
    if d._impl.efc_J.size == 0:  # static: no constraint rows in this model
        d = d.replace(qacc=d.qacc_smooth)
    else:
        d = constrained_acc(mx, d, axis)
    d = mjx.sensor_acc(mx, d)
    integrator = mx.opt.integrator
    if integrator == mjx.IntegratorType.EULER:
        return mjx.euler(mx, d)
    if integrator == mjx.IntegratorType.RK4:
        return mjx.rungekutta4(mx, d)
    if integrator == mjx.IntegratorType.IMPLICITFAST:
        return mjx.implicit(mx, d)
    raise NotImplementedError(f"integrator {integrator} is not supported by MJX")


def disengaged(d: mjx.Data) -> jax.Array:
    """() bool: no constraint row of ``d`` can act — every row has ``J = 0`` and ``aref = 0``.

    MJX keeps a fixed set of rows and zeroes those that are inactive (a joint away from its
    limit: ``J·active``, ``pos·active``). With ``J = 0`` and ``aref = 0`` every row's
    ``jar = J q̈ − aref`` is 0 whatever q̈ is, so every row's force is 0 and the constraint
    solver's problem, ``min_q̈ ½ (q̈ − q̈_smooth)ᵀ M (q̈ − q̈_smooth) + Σ cost(jar)``, has the exact
    solution ``q̈ = q̈_smooth``. False when any entry is non-finite."""
    impl = d._impl
    return jnp.all(impl.efc_J == 0) & jnp.all(impl.efc_aref == 0)


def constrained_acc(mx: mjx.Model, d: mjx.Data, axis: str | None = None) -> mjx.Data:
    """``mjx.solve`` (the constraint forces and ``qacc``), run only when a row can act.

    Where :func:`disengaged` holds, the result is the solver problem's exact solution:
    ``qacc = qacc_smooth``, ``qfrc_constraint = 0``, ``efc_force = 0`` (``mjx.solve`` reaches
    the same to its tolerance, after a few iterations of its ``while_loop`` and line search:
    on a GPU one host round trip per iteration). The decision:

    * ``axis`` ``None``: per instance (``lax.cond``). Unbatched it skips the solver; under a
      plain ``vmap`` both branches run and each env takes its own (no saving).
    * ``axis``: the name of the ``vmap`` axis this runs under. The solver runs, for the whole
      batch, only when some env of the batch has a row that can act; each env still takes
      its own branch's value, so no env's result depends on another's. A name that no
      ``vmap`` of the trace binds counts as ``None`` (:func:`hqp_jax.checks.bound_axis`).
    """
    axis = checks.bound_axis(axis)
    free = disengaged(d)
    skip = (d.qacc_smooth, jnp.zeros_like(d.qfrc_constraint), jnp.zeros_like(d._impl.efc_force))

    def solved(d):
        s = mjx.solve(mx, d)
        return s.qacc, s.qfrc_constraint, s._impl.efc_force

    if axis is None:  # the branch is this instance's own
        out = jax.lax.cond(free, lambda _: skip, solved, d)
    else:  # one branch for the batch; each env then takes its own value
        out = batchwise.where_needed(~free, axis, lambda: solved(d), skip)
    qacc, qfrc, force = out
    return d.tree_replace({"qacc": qacc, "qfrc_constraint": qfrc, "_impl.efc_force": force})


def controlled_step(ctrl: Controller, mx: mjx.Model, d: mjx.Data, policy):
    """One physics step with a torque policy evaluated on the step's own smooth stages.

    Args:
        ctrl: the controller (only its robot's actuator map ``act_dof``, ``gear`` is used).
        mx: MJX model.
        d: data with the state (qpos, qvel, warm starts) at the start of the step.
        policy: ``d_smooth -> (tau (nv,), aux)``, called on ``smooth(mx, d)``.

    Returns:
        ``(d_next, d_smooth, tau, aux)``: the data after the step, the data after the smooth
        stages (the state the torque was computed at), the torque and the policy's aux.
        ``d_next`` equals ``mjx.step(mx, d.replace(ctrl=tau[act_dof] / gear))``.
    """
    # named scopes (zero cost) label the kernels of each part in a profile
    # (scripts/bench_gpu.py --trace)
    with jax.named_scope("hqp.smooth"):
        d_s = smooth(mx, d)
    with jax.named_scope("hqp.controller"):
        tau, aux = policy(d_s)
    with jax.named_scope("hqp.physics"):
        d_next = finish_step(mx, d_s.replace(ctrl=ctrl_from_tau(ctrl, tau)),
                             ctrl.config.batch_axis)
    return d_next, d_s, tau, aux


def ctrl_from_tau(ctrl: Controller, tau: jax.Array) -> jax.Array:
    """Actuator controls (nu,) applying the joint torque ``tau`` (nv,): τ[act_dof] / gear."""
    robot = ctrl.robot
    return tau[np.asarray(robot.act_dof)] / jnp.asarray(robot.gear, tau.dtype)


# ---------------------------------------------------------------------------------------------
# Params helpers


def with_gains(ctrl: Controller, params: Params, kp, kv, kvj, kpj=None) -> Params:
    """``params`` with every frame task's gains set to ``(kp, kv)`` and every joint task's to
    ``(kpj, kvj)`` (``kpj=None`` keeps the joint stiffness of ``params``)."""
    gains = []
    for lv, gl in zip(ctrl.levels, params.gains, strict=True):
        new = []
        for task, g in zip(lv, gl, strict=True):
            if isinstance(task, tasks.FrameTask):
                new.append(tasks.Gains(kp=jnp.asarray(kp), kv=jnp.asarray(kv)))
            else:
                new.append(tasks.Gains(kp=g.kp if kpj is None else jnp.asarray(kpj),
                                       kv=jnp.asarray(kvj)))
        gains.append(tuple(new))
    return params._replace(gains=tuple(gains))


def _desired_frames(ctrl: Controller, params: Params, terms: Terms) -> tuple[jax.Array, ...]:
    """(nf, 3) desired positions and (nf, 3, 3) orientations from the frame-task targets.

    A frame without a frame task is 'desired' where it is (zero error).
    """
    pos = [terms.pos[i] for i in range(ctrl.robot.nf)]
    rot = [terms.rot[i] for i in range(ctrl.robot.nf)]
    for lv, tl in zip(ctrl.levels, params.targets, strict=True):
        for task, target in zip(lv, tl, strict=True):
            if isinstance(task, tasks.FrameTask):
                pos[task.frame] = target.pos
                rot[task.frame] = target.rot
    return jnp.stack(pos), jnp.stack(rot)


# ---------------------------------------------------------------------------------------------
# One env


def rollout(
    ctrl: Controller,
    mx: mjx.Model,
    qpos0: jax.Array,
    qvel0: jax.Array,
    params: Params | Callable[[jax.Array], Params],
    steps: int,
    traces: tuple[str, ...] = (),
    state0: cascade.CascadeState | None = None,
    d0: mjx.Data | None = None,
    cost: Callable[[Step], jax.Array] | None = None,
    remat: bool = False,
) -> Rollout:
    """Simulate one env for ``steps`` physics steps with the controller in the loop.

    Step k at time ``t_k = k · dt``: the state ``(q_k, q̇_k)`` gives ``Terms``, the controller
    returns ``τ_k`` for ``params(t_k)``, and MJX integrates one step with ``ctrl = τ_k / gear``.
    The cascade's warm start is carried across steps.

    Args:
        ctrl: the controller (static).
        mx: the MJX model (may carry traced fields, e.g. ``mx.replace(body_mass=m)``).
        qpos0, qvel0: (nq,), (nv,) initial state.
        params: ``controller.Params`` (constant) or a function ``t -> Params`` of the traced
            time [s] (e.g. a tracking reference, see :func:`tracking_params_fn`).
        steps: number of steps (Python int).
        traces: names from :data:`TRACE_NAMES` to record per step.
        state0: initial warm start (default zeros).
        d0: MJX data template (default ``mjx.make_data(mx)``).
        cost: optional per-step cost ``Step -> ()``; ``Rollout.cost`` is its mean over the
            steps, ``(1/T) Σ_k cost(step_k)`` — differentiable (see :mod:`hqp_jax.tuning`).
        remat: wrap each step in ``jax.checkpoint``: reverse mode then stores only the scan
            carry per step (state + warm start, ~50 + a few hundred numbers) and recomputes
            the step's internals (dynamics, every QP's iterations) during the backward pass,
            so gradient memory is ∝ steps and independent of the solvers' iteration counts.

    Returns:
        :class:`Rollout` with ``traces[name]`` of shape (steps, ...), :class:`Metrics`, the
        final state and (with ``cost``) the mean cost.
    """
    unknown = set(traces) - set(TRACE_NAMES)
    if unknown:
        raise ValueError(f"unknown trace names {sorted(unknown)}; available: {TRACE_NAMES}")
    steps = int(steps)
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    params_fn = params if callable(params) else (lambda t, p=params: p)
    d0 = mjx.make_data(mx) if d0 is None else d0
    dtype = d0.qpos.dtype
    d0 = d0.replace(qpos=jnp.asarray(qpos0, dtype), qvel=jnp.asarray(qvel0, dtype))
    state0 = ctrl.init_state() if state0 is None else state0
    state0 = jax.tree.map(lambda x: jnp.asarray(x, dtype), state0)
    dt = jnp.asarray(mx.opt.timestep, dtype)
    nf, nv = ctrl.robot.nf, ctrl.robot.nv
    not_solved = jnp.int32(cascade.QP_NOT_SOLVED)
    nonfinite_in = jnp.int32(cascade.NON_FINITE_INPUT)

    acc0 = (
        jnp.zeros(nf, dtype),  # Σ err²
        jnp.zeros(nf, dtype),  # max err
        jnp.zeros((), jnp.int32),  # saturated entries
        jnp.zeros((), dtype),  # max prim res
        jnp.zeros((), jnp.int32),  # QP_NOT_SOLVED steps
        jnp.zeros((), jnp.int32),  # NON_FINITE_INPUT steps
        jnp.zeros((), bool),  # non-finite state seen
        jnp.zeros((), dtype),  # Σ cost
        jnp.zeros((), jnp.int32),  # steps with a full solve
    )

    def body(carry, k):
        sim_state, cstate, acc = carry
        d = sim_state.into(d0)
        t = k.astype(dtype) * dt
        p = params_fn(t)

        def policy(d_s):
            with jax.named_scope("hqp.terms"):
                terms = terms_from_mjx_data(ctrl.robot, mx, d_s, factor=True)
            tau, info, new_state = ctrl.control(terms, p, cstate)
            return tau, (terms, info, new_state)

        d_next, d, tau, (terms, info, cstate) = controlled_step(ctrl, mx, d, policy)

        pos_des, rot_des = _desired_frames(ctrl, p, terms)
        err = _safe_norm(terms.pos - pos_des)  # (nf,)
        prim = jnp.stack([li.prim_res for li in info.levels]) if info.levels else jnp.zeros(1)
        lo, hi = p.bounds.tau_min, p.bounds.tau_max
        sat = (tau >= SAT_FRACTION * hi) & jnp.isfinite(hi)
        sat |= (tau <= SAT_FRACTION * lo) & jnp.isfinite(lo)
        status = info.status
        finite = jnp.all(jnp.isfinite(d.qpos)) & jnp.all(jnp.isfinite(d.qvel))
        s_err, m_err, n_sat, m_prim, n_ns, n_nf, bad, s_cost, n_full = acc
        fast = jnp.stack([li.fast for li in info.levels]) if info.levels else jnp.ones(0, bool)
        if cost is not None:
            s_cost = s_cost + cost(Step(t, terms, tau, p, info, pos_des, rot_des))
        acc = (
            s_err + err**2,
            jnp.maximum(m_err, err),
            n_sat + jnp.sum(sat).astype(jnp.int32),
            jnp.maximum(m_prim, jnp.max(prim).astype(dtype)),
            n_ns + ((status & not_solved) != 0).astype(jnp.int32),
            n_nf + ((status & nonfinite_in) != 0).astype(jnp.int32),
            bad | ~finite,
            s_cost,
            n_full + (~jnp.all(fast)).astype(jnp.int32),
        )
        # Lazily evaluated recorders: only the requested traces are built.
        k_task = len(ctrl.levels)
        recorders = {
            "t": lambda: t,
            "qpos": lambda: d.qpos,
            "qvel": lambda: d.qvel,
            "tau": lambda: tau,
            "ee_pos": lambda: terms.pos,
            "ee_rot": lambda: terms.rot,
            "ee_pos_des": lambda: pos_des,
            "ee_rot_des": lambda: rot_des,
            "ee_err": lambda: err,
            "status": lambda: status,
            "prim_res": lambda: prim.astype(dtype),
            "fast": lambda: fast,
            "n_free": lambda: jnp.stack([li.n_free for li in info.levels]),
            "n_active": lambda: jnp.stack([li.n_active for li in info.levels]),
            "slack_norm": lambda: jnp.stack(
                [jnp.linalg.norm(li.slack) for li in info.levels[:k_task]]
            ) if info.levels else jnp.zeros(k_task, dtype),
        }
        rec = {name: recorders[name]() for name in traces}
        return (_SimState.of(d_next), cstate, acc), rec

    if remat:
        body = jax.checkpoint(body)
    carry0 = (_SimState.of(d0), state0, acc0)
    (d_end, _, acc), rec = jax.lax.scan(body, carry0, jnp.arange(steps))
    s_err, m_err, n_sat, m_prim, n_ns, n_nf, bad, s_cost, n_full = acc
    bad = bad | ~(jnp.all(jnp.isfinite(d_end.qpos)) & jnp.all(jnp.isfinite(d_end.qvel)))
    metrics = Metrics(
        # A non-finite state has no tracking error: inf, not the 0 its sanitized steps sum to.
        rms_err=jnp.where(bad, jnp.inf, 1e3 * _safe_sqrt(s_err / steps)),
        max_err=jnp.where(bad, jnp.inf, 1e3 * m_err),
        sat_frac=n_sat.astype(dtype) / (steps * nv),
        max_prim_res=m_prim,
        n_not_solved=n_ns,
        n_nonfinite_input=n_nf,
        nonfinite=bad,
        n_full_solve=n_full,
    )
    return Rollout(traces=rec, metrics=metrics, qpos=d_end.qpos, qvel=d_end.qvel,
                   cost=None if cost is None else s_cost / steps)


def _safe_sqrt(x: jax.Array) -> jax.Array:
    """√x for x ≥ 0 with a finite (zero) derivative at 0."""
    pos = x > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), 0.0)


def _safe_norm(x: jax.Array) -> jax.Array:
    """‖x‖ over the last axis with a finite derivative at 0 (where it is 0)."""
    return _safe_sqrt(jnp.sum(x * x, axis=-1))


def tracking_params_fn(
    ctrl: Controller, ref: scenarios.Tracking, base: Params
) -> Callable[[jax.Array], Params]:
    """``t -> Params``: ``base`` with the level-1 frame targets from the reference at ``t``."""
    return lambda t: scenarios.tracking_params(ctrl, ref, t, base)


def env_rollout(
    ctrl: Controller,
    mx: mjx.Model,
    inputs: EnvInputs,
    steps: int,
    traces: tuple[str, ...] = (),
    ref: scenarios.Tracking | None = None,
    cost: Callable[[Step], jax.Array] | None = None,
    remat: bool = False,
) -> Rollout:
    """One env from its :class:`EnvInputs`: gains, reference and masses traced (vmap me).

    The base params are ``ctrl.default_params`` at the initial state (the robot's limits, the
    frames holding their initial pose, joint damping with ``kpj = 0``), then the gains of
    ``inputs`` and, if a reference is given (``inputs.ref`` first, else ``ref``), the frame
    targets of the paper's tracking task at ``t = k · dt``. ``cost`` and ``remat``: see
    :func:`rollout`.
    """
    if inputs.body_mass is not None:
        mx = mx.replace(body_mass=jnp.asarray(inputs.body_mass, mx.body_mass.dtype))
    d0 = mjx.make_data(mx)
    dtype = d0.qpos.dtype
    qpos0 = jnp.asarray(inputs.qpos0, dtype)
    qvel0 = jnp.asarray(inputs.qvel0, dtype)
    terms0 = terms_from_mjx_data(ctrl.robot, mx, smooth(mx, d0.replace(qpos=qpos0, qvel=qvel0)))
    base = ctrl.default_params(terms0)
    base = with_gains(ctrl, base, *(jnp.asarray(g, dtype) for g in (inputs.kp, inputs.kv,
                                                                    inputs.kvj)))
    if inputs.gains is not None:
        base = base._replace(gains=inputs.gains)
    if inputs.bounds is not None:
        base = base._replace(bounds=inputs.bounds)
    base = jax.tree.map(lambda x: jnp.asarray(x, dtype), base)
    reference = inputs.ref if inputs.ref is not None else ref
    params = base if reference is None else tracking_params_fn(ctrl, reference, base)
    return rollout(ctrl, mx, qpos0, qvel0, params, steps, traces=traces, d0=d0, cost=cost,
                   remat=remat)


# ---------------------------------------------------------------------------------------------
# Batches: chunks and devices


def _is_cpu(devices) -> bool:
    return all(dv.platform == "cpu" for dv in devices)


def default_chunk(batch: int, devices=None) -> int:
    """Envs per chunk: 64 on CPU (DESIGN §5: larger MJX batches hang XLA:CPU), else the whole
    per-device batch."""
    devices = jax.devices() if devices is None else devices
    per_dev = -(-batch // len(devices))
    return min(64, per_dev) if _is_cpu(devices) else per_dev


def map_chunks(fn, chunk: int):
    """``run(mx, inputs, *shared)``: ``fn`` (already vmapped over a leading axis) applied to a
    batch in ``lax.map`` chunks of ``chunk`` envs. The batch is padded with copies of its last
    env to a multiple of ``chunk`` and reshaped by hand (``lax.map(batch_size=)`` trips on
    MJX's zero-size fields); the padding is dropped from the result."""

    def run(mx, inputs, *shared):
        b = batch_size(inputs)
        n = -(-b // chunk)
        pad = n * chunk - b

        def prep(x):
            if pad:
                x = jnp.concatenate([x, jnp.repeat(x[-1:], pad, axis=0)])
            return x.reshape((n, chunk) + x.shape[1:])

        xs = jax.tree.map(prep, inputs)
        if n == 1:
            out = jax.tree.map(lambda y: y[None], fn(mx, jax.tree.map(lambda y: y[0], xs), *shared))
        else:
            out = jax.lax.map(lambda c: fn(mx, c, *shared), xs)
        return jax.tree.map(lambda y: y.reshape((n * chunk,) + y.shape[2:])[:b], out)

    return run


def _mesh(devices: tuple) -> Mesh:
    return Mesh(np.asarray(devices), ("batch",))


def batch_fn(env_fn, chunk: int | None, devices: tuple):
    """Jitted ``(mx, inputs, *shared) -> outputs`` running ``env_fn(mx, one_env, *shared)``
    over the leading axis of ``inputs``: ``vmap``, in ``lax.map`` chunks of ``chunk`` envs per
    device (``None``: no chunking), sharded over ``devices`` with ``shard_map`` on the batch
    axis when there are several (the batch must then divide evenly by ``len(devices)``; the
    model and ``shared`` are replicated — place the arguments with :func:`shard_args`).
    Every env is computed exactly as on one device, so results are identical (bit for bit
    under XLA:CPU's default fusion emitters; tested)."""

    def vfn(mx, inputs, *shared):
        return jax.vmap(lambda e: env_fn(mx, e, *shared), axis_name=BATCH_AXIS)(inputs)

    local = vfn if chunk is None else map_chunks(vfn, chunk)
    devices = tuple(devices)
    if len(devices) == 1:
        return jax.jit(local)
    mesh = _mesh(devices)
    spec = PartitionSpec("batch")

    def sharded(mx, inputs, *shared):
        # The model goes in as a replicated argument (its numpy fields are static metadata).
        f = jax.shard_map(
            local,
            mesh=mesh,
            in_specs=(PartitionSpec(), spec) + (PartitionSpec(),) * len(shared),
            out_specs=spec,
            check_vma=False,
        )
        return f(mx, inputs, *shared)

    return jax.jit(sharded, out_shardings=NamedSharding(mesh, spec))


def shard_args(devices: tuple, mx, inputs, *shared):
    """Place ``(mx, inputs, *shared)`` for :func:`batch_fn` over ``devices``: the model and
    ``shared`` replicated, ``inputs`` split along its leading (batch) axis. One device: the
    arguments unchanged."""
    devices = tuple(devices)
    if len(devices) == 1:
        return (mx, inputs, *shared)
    mesh = _mesh(devices)
    rep = NamedSharding(mesh, PartitionSpec())
    bat = NamedSharding(mesh, PartitionSpec("batch"))
    return (
        jax.device_put(mx, rep),
        jax.device_put(inputs, bat),
        *(jax.device_put(x, rep) for x in shared),
    )


@functools.lru_cache(maxsize=64)
def rollout_fn(ctrl: Controller, steps: int, traces: tuple = (), chunk: int | None = None,
               devices: tuple | None = None):
    """The jitted batched :func:`env_rollout`: ``f(mx, inputs, ref) -> Rollout`` (cached per
    static configuration; ``ctrl`` hashes by identity). ``inputs``' batch must divide evenly by
    ``len(devices)`` (place the arguments with :func:`shard_args`); use
    ``f.lower(mx, inputs, ref).compile()`` to compile ahead of time."""
    devices = tuple(jax.devices()) if devices is None else tuple(devices)
    return batch_fn(lambda mx, e, ref: env_rollout(ctrl, mx, e, steps, traces, ref), chunk,
                    devices)


def batched_rollout(
    ctrl: Controller,
    mx: mjx.Model,
    inputs: EnvInputs,
    steps: int,
    traces: tuple[str, ...] = (),
    ref: scenarios.Tracking | None = None,
    chunk: int | None = None,
    mode: str = "map",
    devices: tuple | None = None,
) -> Rollout:
    """Roll out a batch of envs (every :class:`EnvInputs` leaf has a leading axis B).

    Args:
        ctrl, mx, steps, traces, ref: as in :func:`env_rollout` (``ref`` shared by all envs).
        chunk: envs per chunk (default :func:`default_chunk`: 64 on CPU, the per-device batch
            elsewhere).
        mode: ``"map"`` — one compiled function, chunks run by ``lax.map`` on the device
            (results stay on device); ``"loop"`` — one compiled function of ``chunk`` envs
            called per chunk from Python, results gathered to host numpy as they finish (for
            batches whose traces do not fit device memory).
        devices: devices to shard the batch over (default all visible ``jax.devices()``); the
            batch is split evenly (padded with copies of the last env to a multiple of
            ``len(devices) · chunk``) with ``shard_map`` and each device chunks its part.

    Returns:
        :class:`Rollout` with a leading axis B on every leaf. Every env's result is
        independent of the others (bit-identical whatever its batch mates; tested).
    """
    if mode not in ("map", "loop"):
        raise ValueError(f"mode must be 'map' or 'loop', got {mode!r}")
    devices = tuple(jax.devices()) if devices is None else tuple(devices)
    traces = tuple(traces)
    b = batch_size(inputs)
    chunk = default_chunk(b, devices) if chunk is None else int(chunk)
    if chunk < 1:
        raise ValueError(f"chunk must be >= 1, got {chunk}")
    nd = len(devices)
    if mode == "loop":
        per_call = chunk * nd
        fn = rollout_fn(ctrl, int(steps), traces, None, devices)
        outs = []
        for s in range(0, b, per_call):
            part = jax.tree.map(lambda x, s=s: _pad(x[s : s + per_call], per_call), inputs)
            res = fn(*shard_args(devices, mx, part, ref))
            n_real = min(per_call, b - s)
            outs.append(jax.tree.map(lambda y, n=n_real: np.asarray(y)[:n], res))
        return jax.tree.map(lambda *ys: np.concatenate(ys), *outs)
    per_dev = -(-b // nd)
    per_dev = -(-per_dev // chunk) * chunk if per_dev > chunk else per_dev
    # One chunk per device needs no lax.map (and shares the compiled function of mode="loop").
    fn = rollout_fn(ctrl, int(steps), traces, chunk if chunk < per_dev else None, devices)
    padded = jax.tree.map(lambda x: _pad(x, per_dev * nd), inputs)
    res = fn(*shard_args(devices, mx, padded, ref))
    return jax.tree.map(lambda y: y[:b], res) if per_dev * nd != b else res


def batch_size(inputs: EnvInputs) -> int:
    """The common leading axis B of every :class:`EnvInputs` leaf; ``ValueError`` when the
    leaves disagree (padding would otherwise give the short ones' last env to the rest)."""
    flat = jax.tree_util.tree_flatten_with_path(inputs)[0]
    sizes = {jax.tree_util.keystr(k): (np.shape(v)[0] if np.ndim(v) else None) for k, v in flat}
    if any(v is None for v in sizes.values()) or len(set(sizes.values())) != 1:
        raise ValueError(f"every EnvInputs leaf needs the same leading batch axis; got {sizes}")
    b = next(iter(sizes.values()))
    if b < 1:
        raise ValueError("the batch is empty")
    return int(b)


def _pad(x, n: int):
    """``x`` padded along axis 0 to length ``n`` with copies of its last row."""
    x = jnp.asarray(x)
    if x.shape[0] == n:
        return x
    return jnp.concatenate([x, jnp.repeat(x[-1:], n - x.shape[0], axis=0)])


# ---------------------------------------------------------------------------------------------
# Inputs and outputs


def random_inputs(
    robot,
    n: int,
    seed: int = 0,
    qpos_noise: float = 0.02,
    kp=100.0,
    kv=5.0,
    kvj=10.0,
    dtype=None,
) -> EnvInputs:
    """``n`` envs starting at home + uniform noise of ±``qpos_noise`` [rad | m] (seeded numpy),
    at rest, with the given gains (scalars or (n,) arrays). Deterministic in ``seed``."""
    rng = np.random.default_rng(seed)
    home = np.asarray(robot.home, dtype=float)
    qpos = home + rng.uniform(-qpos_noise, qpos_noise, size=(n, robot.nq))
    lo = robot.model.jnt_range[robot.model.dof_jntid, 0]
    hi = robot.model.jnt_range[robot.model.dof_jntid, 1]
    limited = robot.model.jnt_limited[robot.model.dof_jntid].astype(bool)
    qpos = np.where(limited, np.clip(qpos, lo, hi), qpos)
    dtype = jnp.zeros(()).dtype if dtype is None else dtype

    def arr(v):
        return jnp.asarray(np.broadcast_to(np.asarray(v, dtype=float), (n,)), dtype)

    return EnvInputs(
        qpos0=jnp.asarray(qpos, dtype),
        qvel0=jnp.zeros((n, robot.nv), dtype),
        kp=arr(kp),
        kv=arr(kv),
        kvj=arr(kvj),
    )


def batched_paper_controller(robot, formulation: str = "rhqp", native: str = "auto"):
    """The paper's controller as the batched scripts build it: the compacted interior-point
    fallback over ``BATCH_AXIS`` (it runs only for the envs whose warm active set failed) and
    the C++ kernels per ``native`` (``"auto" | "on" | "off"``, see
    :func:`hqp_jax.native.wanted`; the default backend decides).

    Raises:
        ValueError: a bad ``native`` choice, or ``"on"`` off the CPU.
    """
    use = native_kernels.wanted(native, formulation, jax.default_backend())
    return paper_controller(robot, formulation, batch_axis=BATCH_AXIS, native=use)


def home_tracking(
    ctrl: Controller, mx: mjx.Model, qpos: np.ndarray | None = None, **kw
) -> scenarios.Tracking:
    """The paper's tracking reference (``scenarios.tracking``, keyword args ``kw``) starting at
    the frames' poses at ``qpos`` (default the robot's home pose). Jitted (eager MJX is slow)."""

    def build(mx, q):
        d = mjx.make_data(mx)
        terms = terms_from_mjx_data(ctrl.robot, mx, smooth(mx, d.replace(qpos=q)))
        return scenarios.tracking(terms.pos, terms.rot, **kw)

    dtype = jnp.zeros(()).dtype
    q = np.asarray(ctrl.robot.home if qpos is None else qpos)
    return jax.jit(build)(mx, jnp.asarray(q, dtype))


def to_trace(ctrl: Controller, out: Rollout, env: int | None = None) -> Trace:
    """A :class:`hqp_jax.trace.Trace` of one env (``env`` index into a batched result, or
    ``None`` for an unbatched one). Needs traces t, qpos, qvel, tau, ee_pos, ee_rot, ee_pos_des,
    ee_rot_des, slack_norm, prim_res, status."""
    tr = out.traces
    need = ("t", "qpos", "qvel", "tau", "ee_pos", "ee_rot", "ee_pos_des", "ee_rot_des",
            "slack_norm", "prim_res", "status")
    missing = [n for n in need if n not in tr]
    if missing:
        raise ValueError(f"to_trace needs traces {missing}")
    pick = (lambda x: np.asarray(x)) if env is None else (lambda x: np.asarray(x)[env])
    robot = ctrl.robot
    return Trace(
        **{n: pick(tr[n]) for n in need},
        tau_min=np.asarray(robot.tau_min),
        tau_max=np.asarray(robot.tau_max),
        frame_names=robot.frame_names,
        dof_names=robot.dof_names,
    )
