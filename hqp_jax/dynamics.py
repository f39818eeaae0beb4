"""Dynamics terms per control step, from MJX (jit / vmap / grad, GPU) or C MuJoCo (CPU, ~10 µs).

Both producers return the same :class:`Terms` record and agree to float64 round-off (tested):

* :func:`mjx_terms` / :func:`terms_from_mjx_data` — pure JAX through ``mujoco.mjx``; only the
  smooth-dynamics stages the controller needs run (kinematics, COM positions, composite rigid
  body inertia, COM velocities, RNE bias) — no collision detection, no constraint assembly.
* :func:`mujoco_terms` — C MuJoCo (``mj_kinematics``, ``mj_comPos``, ``mj_makeM``,
  ``mj_comVel``, ``mj_rne``, ``mj_fullM``, ``mj_jacSite``, ``mj_jacDot``), for the CPU
  single-instance real-time path; :class:`TermsBuffer` reuses its output arrays.

Conventions: ``M q̈ + h = τ`` (eq. 1) with ``h`` MuJoCo's ``qfrc_bias`` (Coriolis, centrifugal
and gravity; passive joint damping is *not* in ``h``). Frame Jacobians are in the world frame,
rows 0:3 the linear velocity of the frame origin and rows 3:6 the angular velocity, so the task
acceleration is ``ẍ = J q̈ + J̇ q̇`` (eq. 2).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from hqp_jax import precision
from hqp_jax.robot import Robot


class Terms(NamedTuple):
    """Dynamics and kinematics quantities of one state (add a leading axis when batched).

    Attributes:
        q: (nq,) joint positions [rad | m].
        qd: (nv,) joint velocities [rad/s | m/s].
        M: (nv, nv) joint-space inertia matrix [kg m² | kg].
        h: (nv,) bias forces ``C(q, q̇) q̇ + g(q)`` (MuJoCo ``qfrc_bias``) [N m | N].
        J: (nf, 6, nv) frame Jacobians, world frame; rows 0:3 linear, 3:6 angular.
        Jdqd: (nf, 6) ``J̇ q̇`` in the same rows [m/s², rad/s²].
        pos: (nf, 3) frame origins in world [m].
        rot: (nf, 3, 3) frame orientations ``R_wf`` (columns are the frame axes in world).
        vel: (nf, 6) frame twists ``J q̇`` (linear, angular) [m/s, rad/s].
        L: optional (nv, nv) lower Cholesky factor of M (``M = L Lᵀ``), where the producer
            has it already: MJX's smooth stages factor M for the physics step
            (:func:`terms_from_mjx_data` with ``factor=True``). The cascade then uses it
            instead of factoring M again, once it has checked that it is lower triangular with
            a positive diagonal and that ``L Lᵀ v = M v`` to ``100 · nv · ε · max(1,
            max|diag M|) · max|v|`` on a fixed probe v (:func:`hqp_jax.cascade._factor`): a
            factor of another M (a stale one, or M edited after the factor was taken) is
            rejected as an invalid model, never used.
            ``None`` (the default): the cascade factors M itself.
    """

    q: jax.Array
    qd: jax.Array
    M: jax.Array
    h: jax.Array
    J: jax.Array
    Jdqd: jax.Array
    pos: jax.Array
    rot: jax.Array
    vel: jax.Array
    L: jax.Array | None = None


# ---------------------------------------------------------------------------------------------
# MJX producer


def put_model(robot: Robot) -> mjx.Model:
    """The MJX model of ``robot`` (float dtype follows ``jax_enable_x64``)."""
    if robot.model.ntendon:
        raise ValueError("models with tendons are not supported by the MJX terms producer")
    return mjx.put_model(robot.model)


@precision.highest
def smooth_stages(mx: mjx.Model, d: mjx.Data) -> mjx.Data:
    """Run the smooth-dynamics stages the controller needs on ``d`` (qpos, qvel set).

    kinematics → COM positions → composite rigid body inertia (fills M) → COM velocities
    (fills ``cdof_dot``; :func:`com_vel`) → RNE without acceleration (fills ``qfrc_bias`` = h).
    No collision, no constraint rows, no actuation.
    """
    d = mjx.kinematics(mx, d)
    d = mjx.com_pos(mx, d)
    d = mjx.crb(mx, d)
    d = com_vel(mx, d)
    return mjx.rne(mx, d)


def _moving_dofs(parent: np.ndarray, dof_body: np.ndarray) -> np.ndarray:
    """(nbody, nv) bool: dof i moves body b (it belongs to b or to an ancestor of b).

    MuJoCo numbers every body after its parent, so one pass down the body list builds the
    ancestor sets.
    """
    nbody = len(parent)
    anc = np.eye(nbody, dtype=bool)  # anc[b, a]: a is b or an ancestor of b
    for b in range(1, nbody):
        anc[b] |= anc[int(parent[b])]
    return anc[:, np.asarray(dof_body)]


def com_vel_masks(mx: mjx.Model) -> tuple[np.ndarray, np.ndarray]:
    """Static masks of :func:`com_vel`, from the body tree (numpy, at trace time).

    Returns ``(A, B)``: ``A`` (nbody, nv), ``A[b, i]`` = dof i moves body b (it belongs to b or
    to an ancestor); ``B`` (nv, nv), ``B[j, i]`` = dof i is in the twist that dof j's
    ``cdof_dot`` crosses: dofs of strict ancestors of j's body and of earlier joints of the
    same body, and for a free joint's rotational dofs the joint's own translational ones (the
    three dofs of a ball, or a free joint's three rotations, cross the same twist). A free
    joint sits on a top-level body (MuJoCo requires it), so its translational rows of ``B``
    are empty and their ``cdof_dot`` is 0, as in ``mj_comVel``.
    """
    dof_body = np.asarray(mx.dof_bodyid)
    dof_jnt = np.asarray(mx.dof_jntid)
    jnt_type = np.asarray(mx.jnt_type)
    jnt_dof = np.asarray(mx.jnt_dofadr)
    A = _moving_dofs(np.asarray(mx.body_parentid), dof_body)
    same = dof_body[:, None] == dof_body[None, :]
    B = (A[dof_body] & ~same) | (same & (dof_jnt[None, :] < dof_jnt[:, None]))
    for j, jt in enumerate(dof_jnt):
        if jnt_type[jt] == mujoco.mjtJoint.mjJNT_FREE and j >= jnt_dof[jt] + 3:
            B[j, jnt_dof[jt]:jnt_dof[jt] + 3] = True
    return A, B


def _motion_cross(u: jax.Array, v: jax.Array) -> jax.Array:
    """Spatial motion cross product ``u ×ₘ v`` of (…, 6) twists (angular, linear)."""
    ang = jnp.cross(u[..., :3], v[..., :3])
    lin = jnp.cross(u[..., :3], v[..., 3:]) + jnp.cross(u[..., 3:], v[..., :3])
    return jnp.concatenate([ang, lin], axis=-1)


def com_vel(mx: mjx.Model, d: mjx.Data) -> mjx.Data:
    """``cvel`` and ``cdof_dot`` (MuJoCo ``mj_comVel``) without a recursion over the tree.

    All twists are in the same COM-based world-oriented frame, so a body's twist is the sum of
    its ancestors' dof twists, ``cvel_b = Σ_{i moves b} cdof_i q̇_i = (A · (cdof ⊙ q̇))_b``, and
    ``cdof_dot_j = (B · (cdof ⊙ q̇))_j ×ₘ cdof_j``: the twist accumulated before dof j's joint
    crossed with its axis (:func:`com_vel_masks`). ``mjx.com_vel`` computes the same by a scan
    down the tree's depth levels; on a GPU XLA fused those levels into one kernel that
    recomputes each parent's twist for every use, 108 ns per env-step of the controlled
    rollout (30 % of the device's busy time; H200, float32, 16 384 envs). Two (nbody | nv) × nv
    products have no such chain. Equal to ``mjx.com_vel`` to round-off (tests/test_dynamics.py).
    """
    A, B = com_vel_masks(mx)
    dtype = d.qvel.dtype
    cq = d.cdof * d.qvel[:, None]  # (nv, 6)
    hi = jax.lax.Precision.HIGHEST
    cvel = jnp.matmul(jnp.asarray(A, dtype), cq, precision=hi)
    before = jnp.matmul(jnp.asarray(B, dtype), cq, precision=hi)
    return d.replace(cvel=cvel, cdof_dot=_motion_cross(before, d.cdof))


def fwd_velocity(mx: mjx.Model, d: mjx.Data) -> mjx.Data:
    """``mjx.fwd_velocity`` with :func:`com_vel` in place of ``mjx.com_vel``.

    Mirrors ``mujoco/mjx/_src/forward.py`` (MJX's JAX backend): actuator and tendon velocities,
    COM velocities, passive forces, RNE bias, tendon bias. It reads two private fields of that
    backend's data, so an MJX version that changes the stage shows in ``tests/test_sim.py``,
    which checks ``sim.finish_step(sim.smooth(d))`` against ``mjx.step``. The masks of
    :func:`com_vel` are dense, (nbody + nv) × nv: fine for robot-sized trees.
    """
    if not hasattr(d._impl, "actuator_moment"):
        raise ValueError("dynamics.fwd_velocity needs MJX's JAX backend (mjx.put_model(m))")
    d = d.tree_replace({
        "_impl.actuator_velocity": d._impl.actuator_moment @ d.qvel,
        "_impl.ten_velocity": d._impl.ten_J @ d.qvel,
    })
    d = com_vel(mx, d)
    d = mjx.passive(mx, d)
    d = mjx.rne(mx, d)
    return mjx.tendon_bias(mx, d)


def _frame_masks(robot: Robot) -> np.ndarray:
    """(nf, nv) bool: dofs that move each task frame (static, from the body tree)."""
    m = robot.model
    return _moving_dofs(m.body_parentid, m.dof_bodyid)[np.asarray(robot.frame_bodies)]


@precision.highest
def terms_from_mjx_data(robot: Robot, mx: mjx.Model, d: mjx.Data, factor: bool = False
                        ) -> Terms:
    """Assemble :class:`Terms` from MJX data on which :func:`smooth_stages` has run.

    ``factor``: ``d`` also holds MJX's factor of M (``mjx.fwd_position`` ran, as in
    :func:`hqp_jax.sim.smooth`): pass it on as ``Terms.L`` (dense mass matrices, where MJX's
    ``qLD`` is the upper Cholesky factor Lᵀ; a sparse model's is an LᵀDL factorization in
    MuJoCo's sparse layout, which is not passed on).

    ``J̇`` of a point p on body b (MuJoCo ``mj_jacDot``): with ``c`` the subtree COM of b's
    root, ``o = p − c`` and the body's COM-based twist ``(ω_b, v_b)``, column i is
    ``ċdof_i,lin + ċdof_i,ang × o + cdof_i,ang × (v_b − o × ω_b)`` (linear) and
    ``ċdof_i,ang`` (angular), for the dofs that move b.
    """
    nv = mx.nv
    qLD = getattr(d._impl, "qLD", None) if factor else None  # MJX's JAX implementation only
    masks = jnp.asarray(_frame_masks(robot), dtype=d.qvel.dtype)  # (nf, nv)
    sites = np.asarray(robot.frame_sites)
    bodies = np.asarray(robot.frame_bodies)
    roots = np.asarray(robot.model.body_rootid)[bodies]
    pos = d.site_xpos[sites]  # (nf, 3)
    rot = d.site_xmat[sites].reshape(-1, 3, 3)
    cdof = d.cdof  # (nv, 6): angular, linear
    cdof_dot = d.cdof_dot
    offset = pos - d.subtree_com[roots]  # (nf, 3)

    def one(o, mask, cvel_b):
        jacp = cdof[:, 3:] + jnp.cross(cdof[:, :3], o)  # (nv, 3)
        jacr = cdof[:, :3]
        v_point = cvel_b[3:] - jnp.cross(o, cvel_b[:3])
        jdp = cdof_dot[:, 3:] + jnp.cross(cdof_dot[:, :3], o) + jnp.cross(cdof[:, :3], v_point)
        jdr = cdof_dot[:, :3]
        J = (jnp.concatenate([jacp, jacr], axis=1) * mask[:, None]).T  # (6, nv)
        Jd = (jnp.concatenate([jdp, jdr], axis=1) * mask[:, None]).T
        return J, Jd @ d.qvel

    J, Jdqd = jax.vmap(one)(offset, masks, d.cvel[bodies])
    return Terms(
        q=d.qpos,
        qd=d.qvel,
        M=mjx.full_m(mx, d),
        h=d.qfrc_bias,
        J=J,
        Jdqd=Jdqd,
        pos=pos,
        rot=rot,
        vel=J @ d.qvel,
        L=qLD.T if qLD is not None and qLD.shape == (nv, nv) else None,
    )


def make_mjx_terms(robot: Robot, mx: mjx.Model | None = None):
    """A pure function ``(qpos, qvel) -> Terms`` closing over the model and a data template.

    Closing over the model (rather than passing it) keeps per-call pytree overhead off the
    single-instance path; the returned function is jit-, vmap- and grad-able.
    """
    mx = put_model(robot) if mx is None else mx
    d0 = mjx.make_data(mx)

    def terms(qpos: jax.Array, qvel: jax.Array) -> Terms:
        d = d0.replace(qpos=qpos, qvel=qvel)
        return terms_from_mjx_data(robot, mx, smooth_stages(mx, d))

    return terms


def mjx_terms(robot: Robot, mx: mjx.Model, qpos: jax.Array, qvel: jax.Array) -> Terms:
    """:class:`Terms` at ``(qpos, qvel)`` through MJX (convenience form of make_mjx_terms)."""
    d = mjx.make_data(mx).replace(qpos=qpos, qvel=qvel)
    return terms_from_mjx_data(robot, mx, smooth_stages(mx, d))


# ---------------------------------------------------------------------------------------------
# C MuJoCo producer


class TermsBuffer:
    """Preallocated numpy outputs for :func:`mujoco_terms` (no allocation per call)."""

    def __init__(self, robot: Robot):
        nv, nf = robot.nv, robot.nf
        self.M = np.zeros((nv, nv))
        self.h = np.zeros(nv)
        self.J = np.zeros((nf, 6, nv))
        self.Jd = np.zeros((nf, 6, nv))
        self.Jdqd = np.zeros((nf, 6))
        self.pos = np.zeros((nf, 3))
        self.rot = np.zeros((nf, 3, 3))
        self.vel = np.zeros((nf, 6))


def mujoco_terms(
    robot: Robot, data: mujoco.MjData, buf: TermsBuffer | None = None, passive: bool = False
) -> Terms:
    """:class:`Terms` of ``data``'s (qpos, qvel) through C MuJoCo (numpy arrays, float64).

    Runs only the stages needed (``mj_kinematics``, ``mj_comPos``, ``mj_makeM``, ``mj_comVel``,
    ``mj_rne``); ``data`` is modified in those fields. Passing a ``buf`` reuses its arrays (the
    returned arrays are then views of the buffer: copy them to keep them across calls).

    With ``passive=True`` the model's known passive forces (joint damping, springs;
    ``mj_passive``) are compensated too: ``h = qfrc_bias − qfrc_passive``. The default is the
    rigid-body bias only, as in the paper (its RBDL model knows no friction).
    """
    m = robot.model
    buf = TermsBuffer(robot) if buf is None else buf
    mujoco.mj_kinematics(m, data)
    mujoco.mj_comPos(m, data)
    mujoco.mj_makeM(m, data)
    mujoco.mj_comVel(m, data)
    mujoco.mj_rne(m, data, 0, buf.h)
    if passive:
        mujoco.mj_passive(m, data)
        buf.h -= data.qfrc_passive
    mujoco.mj_fullM(m, data, buf.M)
    for f, (site, body) in enumerate(zip(robot.frame_sites, robot.frame_bodies, strict=True)):
        J, Jd = buf.J[f], buf.Jd[f]
        mujoco.mj_jacSite(m, data, J[:3], J[3:], int(site))
        p = data.site_xpos[site]
        mujoco.mj_jacDot(m, data, Jd[:3], Jd[3:], p, int(body))
        buf.pos[f] = p
        buf.rot[f] = data.site_xmat[site].reshape(3, 3)
    np.matmul(buf.Jd, data.qvel, out=buf.Jdqd)
    np.matmul(buf.J, data.qvel, out=buf.vel)
    return Terms(
        q=data.qpos.copy(),
        qd=data.qvel.copy(),
        M=buf.M,
        h=buf.h,
        J=buf.J,
        Jdqd=buf.Jdqd,
        pos=buf.pos,
        rot=buf.rot,
        vel=buf.vel,
    )
