"""The paper's five experiments (§4.2–4.3), simulated in C MuJoCo at 1 kHz.

Each experiment runs the bundled dual arm from its ``home`` keyframe with the CPU real-time
path (:class:`hqp_jax.realtime.RealtimeController`: C MuJoCo terms + AOT-compiled cascade)
and returns a :class:`hqp_jax.trace.Trace` plus scalar figures:

1. ``gravity`` — all desired accelerations zero (ẍ_d,1 = ẍ_d,2 = 0): the robot holds still,
   yields to a push on the left forearm, and comes to rest after it (only the model's small
   passive joint damping dissipates energy, as friction does on the real robot);
2. ``tracking`` — both end-effectors follow cubic-spline 6-DoF trajectories (kp = 100, kv = 5,
   joint damping kvj = 10 on level 2), for ``rhqp``, ``hqp`` and ``osf``;
3. ``compliance`` — the hands regulate their pose while the left elbow is pushed sideways:
   the redundant joints give way, the hands stay close;
4. ``nullspace`` — level 2 drives both shoulder-yaw joints 0 → 45° (min-jerk reference, PD
   eq. 23) while level 1 holds both hands; level 3 damps all joints so that the one remaining
   redundant direction does not drift (the paper's real robot has friction for that);
5. ``torque_limit`` — tracking with the wrist-pitch torque boxed to ±2.3 N m.

Reused compiled controllers are cached per (formulation, levels): the gains, references and
limits of an experiment are traced parameters, so one compilation serves experiments 1, 2, 3, 5.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from hqp_jax import controller, realtime, scenarios, tasks, trajectory
from hqp_jax import robot as robot_mod
from hqp_jax.trace import Trace

NAMES = ("gravity", "tracking", "compliance", "nullspace", "torque_limit")
WRIST_PITCH_LIMIT = 2.3  # [N m], paper §4.3
YAW_TARGET_DEG = 45.0


class ExperimentParams(NamedTuple):
    """The traced parameter pytree of the experiments' compiled step."""

    params: controller.Params
    ref: scenarios.Tracking
    yaw: tuple  # (q0 (k,), q1 (k,), duration ()) min-jerk posture reference of level 2


def _params_fn(ctrl):
    def fn(p: ExperimentParams, t):
        prm = scenarios.tracking_params(ctrl, p.ref, t, p.params)
        if len(ctrl.levels) > 2:  # nullspace: level 2 follows the min-jerk yaw reference
            q0, q1, dur = p.yaw
            q, qd, qdd = trajectory.min_jerk(q0, q1, dur, t)
            targets = list(prm.targets)
            targets[1] = (tasks.JointTarget(q=q, qd=qd, qdd=qdd),)
            prm = prm._replace(targets=tuple(targets))
        return prm

    return fn


@functools.cache
def _robot():
    return robot_mod.load()


@functools.cache
def _runner(formulation: str, nullspace: bool, native: bool | None = None,
            null_space: str = "auto"):
    """(ctrl, RealtimeController) compiled once per formulation, hierarchy, choice of the
    native kernels (``native``: see :class:`~hqp_jax.realtime.RealtimeController`) and
    ``CascadeConfig.null_space``."""
    rb = _robot()
    if nullspace:
        yaw = ("left_shoulder_yaw", "right_shoulder_yaw")
        lv = controller.paper_levels(rb, nullspace_joints=yaw)
        levels = (lv[0], lv[1], controller.paper_levels(rb)[1])
        ctrl = controller.Controller(rb, levels, controller.cascade.CascadeConfig(
            formulation, null_space=null_space))
    else:
        ctrl = controller.paper_controller(rb, formulation, null_space=null_space)
    data = _home_data(rb)
    terms = realtime.dynamics.mujoco_terms(rb, data)
    terms = jax.tree.map(lambda a: jnp.asarray(np.copy(a)), terms)
    ep = _experiment_params(ctrl, terms, amplitude=0.0, angle=0.0)
    rt = realtime.RealtimeController(ctrl, ep, params_fn=_params_fn(ctrl), native=native)
    return ctrl, rt


def _home_data(rb) -> mujoco.MjData:
    d = mujoco.MjData(rb.model)
    d.qpos[:] = rb.home
    mujoco.mj_forward(rb.model, d)
    return d


def _experiment_params(ctrl, terms, amplitude, angle, duration=4.0, kp=100.0, kv=5.0,
                       kvj=10.0, kpj=0.0, wrist_limit=None, yaw=None):
    p = ctrl.default_params(terms, kp=kp, kv=kv, kpj=kpj, kvj=kvj)
    if len(ctrl.levels) > 2:  # level 2 posture PD, level 3 damping
        gains = list(p.gains)
        gains[2] = (tasks.Gains(kp=jnp.asarray(0.0), kv=jnp.asarray(kvj)),)
        p = p._replace(gains=tuple(gains))
    if wrist_limit is not None:
        wp = np.asarray(ctrl.robot.dofs(["left_wrist_pitch", "right_wrist_pitch"]))
        b = p.bounds
        p = p._replace(bounds=b._replace(tau_min=b.tau_min.at[wp].set(-wrist_limit),
                                         tau_max=b.tau_max.at[wp].set(wrist_limit)))
    ref = scenarios.tracking(np.asarray(terms.pos), np.asarray(terms.rot), duration=duration,
                             amplitude=amplitude, angle=angle)
    dofs = ctrl.robot.dofs(["left_shoulder_yaw", "right_shoulder_yaw"])
    q0 = jnp.asarray(np.asarray(terms.q)[list(dofs)])
    yaw = (q0, q0 if yaw is None else jnp.asarray(yaw), jnp.asarray(duration))
    return ExperimentParams(params=p, ref=ref, yaw=yaw)


def simulate(formulation: str, steps: int, ep_kwargs: dict, push=None, nullspace=False,
             shadow: str | None = None, passive: bool = False):
    """Run one closed-loop simulation; returns (Trace, extras dict).

    Args:
        formulation: cascade used in the loop.
        steps: number of 1 ms steps.
        ep_kwargs: arguments of the experiment params (amplitude, angle, gains, limits, yaw).
        push: optional (body name, force (3,) [N], t_start, t_end) applied at the body COM.
        nullspace: use the 3-level null-space hierarchy.
        shadow: another formulation solved on the same states each step (no effect on the
            loop) — its max relative torque difference is returned.
        passive: the controller compensates the model's passive joint damping (otherwise it
            is an unmodelled disturbance, like friction on the paper's real robot).
    """
    rb = _robot()
    ctrl, rt = _runner(formulation, nullspace)
    m = rb.model
    data = _home_data(rb)
    terms0 = jax.tree.map(lambda a: jnp.asarray(np.copy(a)),
                          realtime.dynamics.mujoco_terms(rb, data))
    ep = _experiment_params(ctrl, terms0, **ep_kwargs)
    rt.set_params(ep)
    rt.reset()
    rt.passive = passive
    sh = None
    if shadow is not None:
        sctrl, sh = _runner(shadow, nullspace)
        sh.set_params(_experiment_params(sctrl, terms0, **ep_kwargs))
        sh.reset()
        sh.passive = passive
    body = None if push is None else m.body(push[0]).id
    nf, nv = rb.nf, rb.nv
    T = steps
    rec = {k: np.zeros(s) for k, s in dict(
        t=(T,), qpos=(T, m.nq), qvel=(T, nv), tau=(T, nv), ee_pos=(T, nf, 3),
        ee_rot=(T, nf, 3, 3), slack=(T, len(ctrl.levels)), prim=(T, len(ctrl.levels) + 1),
        status=(T,)).items()}
    max_rel = 0.0
    for k in range(T):
        x = rt.pack(data)
        tau = rt.solve(x)
        if sh is not None:
            tau_s = sh.solve(x)
            rel = float(np.max(np.abs(tau - tau_s)) / max(1.0, np.max(np.abs(tau_s))))
            max_rel = max(max_rel, rel)
        rec["t"][k] = data.time
        rec["qpos"][k] = data.qpos
        rec["qvel"][k] = data.qvel
        rec["tau"][k] = tau
        rec["ee_pos"][k] = rt._buf.pos
        rec["ee_rot"][k] = rt._buf.rot
        rec["slack"][k] = rt.info.slack_norm
        rec["prim"][k] = rt.info.prim_res
        rec["status"][k] = rt.info.status
        data.ctrl[:] = rb.ctrl_from_tau(tau)
        data.xfrc_applied[:] = 0.0
        if push is not None and push[2] <= data.time < push[3]:
            data.xfrc_applied[body, :3] = push[1]
        mujoco.mj_step(m, data)
    des = scenarios.reference_positions(ep.ref, rec["t"])
    des_rot = np.asarray(jax.vmap(lambda t: jnp.stack(
        [trajectory.evaluate_orientation(tr.orientation, t)[0] for tr in ep.ref.trajs]))(
        jnp.asarray(rec["t"])))
    b = ep.params.bounds
    trace = Trace(t=rec["t"], qpos=rec["qpos"], qvel=rec["qvel"], tau=rec["tau"],
                  tau_min=np.asarray(b.tau_min), tau_max=np.asarray(b.tau_max),
                  ee_pos=rec["ee_pos"], ee_rot=rec["ee_rot"], ee_pos_des=des, ee_rot_des=des_rot,
                  slack_norm=rec["slack"], prim_res=rec["prim"], status=rec["status"].astype(int),
                  frame_names=rb.frame_names, dof_names=rb.dof_names)
    return trace, {"shadow_max_rel_diff": max_rel, "compile_s": rt.compile_s}


def run(name: str, steps: int | None = None, formulation: str = "rhqp", robot=None):
    """Run one experiment by name with default settings; returns its Trace (for viz)."""
    del robot
    if name not in EXPERIMENTS:
        raise ValueError(f"unknown experiment {name!r}; choose from {NAMES}")
    if name == "tracking":
        trace, _ = tracking(steps=steps, methods=(formulation,))
    else:
        trace, _ = EXPERIMENTS[name](steps=steps, formulation=formulation)
    if isinstance(trace, dict):
        return trace.get(formulation, trace.get("limited"))
    return trace


def _mm(x) -> float:
    return float(1e3 * x)


def gravity(steps=None, formulation="rhqp"):
    """Hold still, push the left elbow with 10 N for 0.3 s, let go.

    Run twice: as in the paper (ẍ_d,1 = ẍ_d,2 = 0: the robot floats as if weightless, so after
    the push it keeps the momentum the push gave it — only the model's small joint damping
    dissipates it; on the real robot friction and the person stop it), and with the paper's
    damping gains but no stiffness (level 1 kp = 0, kv = 5; level 2 kvj = 10), where it
    yields to the push and comes to rest.
    """
    T = steps or 4000
    t_push = (0.25 * T / 1000.0, 0.25 * T / 1000.0 + 0.3)
    push = ("left_elbow_link", np.array([0.0, 10.0, 0.0]), *t_push)
    i0 = int(t_push[0] * 1000)
    fig, traces = {}, {}
    for tag, kv, kvj in (("", 0.0, 0.0), ("damped_", 5.0, 10.0)):
        kw = dict(amplitude=0.0, angle=0.0, kp=0.0, kv=kv, kvj=kvj)
        tr, _ = simulate(formulation, T, kw, push=push)
        ee = tr.ee_pos
        fig[f"gravity_{tag}drift_mm"] = _mm(np.max(np.linalg.norm(ee[:i0] - ee[0], axis=-1)))
        fig[f"gravity_{tag}push_displacement_mm"] = _mm(
            np.max(np.linalg.norm(ee - ee[0], axis=-1)))
        fig[f"gravity_{tag}final_joint_speed_rad_s"] = float(np.max(np.abs(tr.qvel[-1])))
        traces[tag or "zero_accel"] = tr
    return traces["zero_accel"], fig


def tracking(steps=None, formulation="rhqp", methods=("rhqp", "hqp", "osf"),
             wrist_limit=None, amplitude=0.1, angle=0.4, passive=False, duration=4.0):
    """Both hands track the spline loop (``duration`` s; a shorter run covers part of it) with
    each method; rhqp's loop also solves hqp on the same states to compare their torques."""
    T = steps or int(duration * 1000)
    kw = dict(amplitude=amplitude, angle=angle, duration=duration, wrist_limit=wrist_limit)
    traces, fig = {}, {}
    for meth in methods:
        shadow = "hqp" if (meth == "rhqp" and "hqp" in methods) else None
        tr, extra = simulate(meth, T, kw, shadow=shadow, passive=passive)
        traces[meth] = tr
        err = tr.ee_err
        for i, arm in enumerate(tr.frame_names):
            fig[f"tracking_max_err_mm/{meth}/{arm}"] = _mm(err[:, i].max())
            fig[f"tracking_rms_err_mm/{meth}/{arm}"] = _mm(np.sqrt(np.mean(err[:, i] ** 2)))
        if shadow:
            fig["rhqp_vs_hqp_max_rel_diff"] = extra["shadow_max_rel_diff"]
    return traces, fig


def compliance(steps=None, formulation="rhqp"):
    """Hands hold their pose (kp = 100, kv = 5, kvj = 10); 15 N pushes the left elbow
    sideways (along the arm plane's normal) from 0.5 s to 2 s."""
    T = steps or 3000
    kw = dict(amplitude=0.0, angle=0.0)
    push = ("left_elbow_link", np.array([0.0, 15.0, 0.0]), 0.5 * T / 3000, 2.0 * T / 3000)
    tr, _ = simulate(formulation, T, kw, push=push)
    hand = np.max(np.linalg.norm(tr.ee_pos - tr.ee_pos[0], axis=-1))
    joints = np.max(np.abs(tr.qpos - tr.qpos[0]), axis=0)
    fig = {"compliance_hand_dev_mm": _mm(hand),
           "compliance_max_joint_dev_deg": float(np.degrees(joints[1:].max()))}
    return tr, fig


def nullspace(steps=None, formulation="rhqp"):
    """Shoulder yaws 0 → 45° in 3 s (min-jerk) on level 2 while level 1 holds both hands."""
    T = steps or 4000
    rb = _robot()
    dofs = list(rb.dofs(["left_shoulder_yaw", "right_shoulder_yaw"]))
    q0 = rb.home[dofs]
    # Left arm +45°, right arm mirrored −45° (symmetric motion of a dual arm).
    q1 = q0 + np.radians(YAW_TARGET_DEG) * np.array([1.0, -1.0])
    kw = dict(amplitude=0.0, angle=0.0, kpj=100.0, kvj=20.0, yaw=q1, duration=0.75 * T / 1000)
    tr, _ = simulate(formulation, T, kw, nullspace=True)
    yaw = np.degrees(np.abs(tr.qpos[-1, dofs] - q0))
    hand = np.max(np.linalg.norm(tr.ee_pos - tr.ee_pos[0], axis=-1))
    fig = {"nullspace_yaw_final_deg": [float(v) for v in yaw], "nullspace_hand_dev_mm": _mm(hand)}
    return tr, fig


def torque_limit(steps=None, formulation="rhqp"):
    """Tracking with the wrist-pitch torque boxed to ±2.3 N m, plus the unlimited run for the
    'desired' torque of the paper's Fig. 8."""
    # A faster, larger orientation loop than experiment 2 (2 s, 1.2 rad) so that the wrist
    # pitch needs more than the limit: the bound is active for part of the run.
    # The controller compensates the model's known joint damping here (passive=True), so the
    # tracking error shows the limit's effect alone.
    T = steps or 2000
    kw = dict(methods=(formulation,), amplitude=0.1, angle=1.2, passive=True, duration=2.0)
    limited, fig_l = tracking(T, wrist_limit=WRIST_PITCH_LIMIT, **kw)
    free, fig_f = tracking(T, **kw)
    rb = _robot()
    wp = list(rb.dofs(["left_wrist_pitch", "right_wrist_pitch"]))
    lim, fr = limited[formulation], free[formulation]
    fig = {"wrist_pitch_max_abs_torque_Nm": float(np.max(np.abs(lim.tau[:, wp]))),
           "wrist_pitch_unlimited_max_abs_torque_Nm": float(np.max(np.abs(fr.tau[:, wp])))}
    for k, v in fig_l.items():
        fig["torque_limit_" + k] = v
    for k, v in fig_f.items():
        fig["torque_unlimited_" + k] = v
    fig["wrist_pitch_time_at_limit_frac"] = float(np.mean(
        np.abs(lim.tau[:, wp]) >= WRIST_PITCH_LIMIT - 1e-6))
    return {"limited": lim, "unlimited": fr}, fig


EXPERIMENTS = {"gravity": gravity, "tracking": tracking, "compliance": compliance,
               "nullspace": nullspace, "torque_limit": torque_limit}
