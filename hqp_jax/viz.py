"""Log rollouts to rerun: MJCF geometry, end-effector paths and the controller's signals.

Everything here runs on host numpy after a rollout; nothing is traced. rerun is an optional heavy
dependency, so it is imported lazily inside the functions that need it: ``import hqp_jax.viz``
does not import rerun.

Layout of a recording (``P`` = ``prefix``, all non-static data on the ``sim_time`` timeline, a
duration in seconds):

* ``P``: static ``Transform3D`` with the ``offset`` (side-by-side batches).
* ``P/geoms/<geom>``: one static shape per MJCF geom (``Boxes3D``, ``Capsules3D``, ``Cylinders3D``,
  ``Ellipsoids3D``, ``Mesh3D``; the floor plane as a thin box) in the geom frame, and the geom
  pose per step as ``Transform3D`` columns (translation [m], quaternion xyzw) from
  ``mj_kinematics`` on ``trace.qpos``. Geoms welded to the world get one static pose.
* ``P/ee/<frame>/path`` and ``P/ee/<frame>/path_des``: static ``LineStrips3D`` of the actual
  and desired end-effector paths; ``P/ee/<frame>/pos`` and ``P/ee/<frame>/target``: the current
  point and its target per step (``Points3D``); ``P/ee/<frame>/axes``: the frame pose with axes.
* ``P/ee_err_mm/<frame>``: ``‖p - p_des‖`` [mm]; ``P/tau/<dof>/tau``: applied torque [N m | N]
  with ``P/tau/<dof>/min`` and ``P/tau/<dof>/max`` (the limits, drawn as constant lines from
  the first to the last step); ``P/slack/level_<k>``: ``‖w_k‖`` per task level;
  ``P/prim_res/qp_<k>`` (the last one is ``qp_reg``): primal residual per QP; ``P/status``.

All per-step data goes through ``send_columns`` (one call per entity for the whole rollout), so
logging 10 000 steps of the 15-DoF dual arm takes well under a second of rerun time plus the
``mj_kinematics`` loop (see ``scripts/visualize.py --bench-steps``).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import mujoco
import numpy as np

from hqp_jax.trace import Trace

if TYPE_CHECKING:  # only for annotations; never imported at runtime here
    import rerun as rr

    from hqp_jax.robot import Robot

APPLICATION_ID = "hqp_jax"
TIMELINE = "sim_time"
_FLOOR_HALF_THICKNESS = 0.002  # [m] the plane is drawn as a thin box just below z = 0
_FLOOR_DEFAULT_HALF = 2.0  # [m] half extent for an infinite plane (size 0)
_PATH_COLOR = (230, 80, 80, 255)
_TARGET_COLOR = (60, 200, 90, 255)
_LIMIT_COLOR = (150, 150, 150, 255)

# Leading (non-time) rank of each Trace field in a single rollout; a batch adds one axis in front.
_FIELD_NDIM = {
    "t": 1,
    "qpos": 2,
    "qvel": 2,
    "tau": 2,
    "tau_min": 1,
    "tau_max": 1,
    "ee_pos": 3,
    "ee_rot": 4,
    "ee_pos_des": 3,
    "ee_rot_des": 4,
    "slack_norm": 2,
    "prim_res": 2,
    "status": 1,
}


def new_recording(
    path: str | None = None, *, spawn: bool = False, application_id: str = APPLICATION_ID
) -> rr.RecordingStream:
    """Create a recording stream that writes to ``path`` (an ``.rrd``) and/or spawns a viewer.

    Args:
        path: ``.rrd`` file to write; ``None`` for no file.
        spawn: also start a rerun viewer and stream to it.
        application_id: rerun application id.

    Returns:
        An ``rr.RecordingStream``; call ``.flush()`` and ``.disconnect()`` (which writes the
        file's footer) before reading the file back.
    """
    import rerun as rr

    rec = rr.RecordingStream(application_id)
    if spawn and path is not None:
        rr.spawn(connect=False, recording=rec)
        rec.set_sinks(rr.GrpcSink(), rr.FileSink(str(path)))
    elif spawn:
        rec.spawn()
    elif path is not None:
        rec.save(str(path))
    return rec


def save(path: str, robot: Robot, trace: Trace, **kwargs) -> str:
    """Log one rollout into a fresh ``.rrd`` file at ``path`` and close it.

    Args:
        path: output ``.rrd`` file.
        robot: the robot the trace was recorded on.
        trace: the rollout.
        **kwargs: forwarded to ``log_rollout`` (``prefix``, ``offset``, ...).

    Returns:
        ``path``.
    """
    rec = new_recording(path)
    log_rollout(robot, trace, recording=rec, **kwargs)
    dofs = tuple(trace.dof_names) or tuple(robot.dof_names)
    rec.send_blueprint(blueprint([kwargs.get("prefix", "robot")], dofs))
    rec.flush()
    rec.disconnect()
    return path


def log_rollout(
    robot: Robot,
    trace: Trace,
    recording: rr.RecordingStream | None = None,
    prefix: str = "robot",
    offset: Sequence[float] = (0.0, 0.0, 0.0),
    *,
    floor: bool = True,
    signals: bool = True,
) -> list[str]:
    """Log a rollout: geometry with per-step poses, EE paths, and the signal time series.

    Args:
        robot: the robot (its ``model`` gives the geometry and the kinematics).
        trace: the rollout, T steps (``trace.qpos`` (T, nq) drives the geom poses).
        recording: where to log; ``None`` uses rerun's global recording.
        prefix: entity-path prefix of everything logged.
        offset: (3,) translation [m] of the whole robot in the 3D view (batches side by side).
        floor: log the MJCF plane(s) as thin static boxes.
        signals: log the time series (errors, torques, slacks, residuals, status).

    Returns:
        The entity paths logged (without a leading ``/``).
    """
    import rerun as rr

    model = robot.model
    trace = _as_numpy(trace)  # jax arrays from a rollout are fine too
    ts = np.asarray(trace.t, dtype=np.float64)
    T = ts.shape[0]
    if trace.qpos.shape != (T, model.nq):
        raise ValueError(f"trace.qpos must have shape ({T}, {model.nq}), got {trace.qpos.shape}")
    time = [rr.TimeColumn(TIMELINE, duration=ts)]
    prefix = prefix.strip("/")
    paths: list[str] = [prefix]
    rr.log(
        prefix,
        rr.Transform3D(translation=np.asarray(offset, float)),
        static=True,
        recording=recording,
    )

    # --- geometry: static shapes, then one pose column per moving geom.
    xpos, xquat = geom_poses(model, trace.qpos)
    static = model.body_weldid[model.geom_bodyid] == 0
    for g in range(model.ngeom):
        is_plane = model.geom_type[g] == mujoco.mjtGeom.mjGEOM_PLANE
        if is_plane and not floor:
            continue
        shape = _geom_archetype(model, g)
        if shape is None:
            continue
        path = f"{prefix}/geoms/{_geom_name(model, g)}"
        rr.log(path, shape, static=True, recording=recording)
        if static[g]:
            rr.log(
                path,
                rr.Transform3D(translation=xpos[0, g], quaternion=xquat[0, g]),
                static=True,
                recording=recording,
            )
        else:
            rr.send_columns(
                path,
                indexes=time,
                columns=rr.Transform3D.columns(translation=xpos[:, g], quaternion=xquat[:, g]),
                recording=recording,
            )
        paths.append(path)

    # --- end effectors: static paths, moving points and frames.
    frames = tuple(trace.frame_names) or tuple(robot.frame_names)
    for i, name in enumerate(frames):
        base = f"{prefix}/ee/{name}"
        p, p_des = trace.ee_pos[:, i], trace.ee_pos_des[:, i]
        rr.log(
            f"{base}/path",
            rr.LineStrips3D([p], colors=[_PATH_COLOR], radii=0.002),
            static=True,
            recording=recording,
        )
        rr.log(
            f"{base}/path_des",
            rr.LineStrips3D([p_des], colors=[_TARGET_COLOR], radii=0.002),
            static=True,
            recording=recording,
        )
        rr.log(
            f"{base}/pos",
            rr.Points3D.from_fields(colors=[_PATH_COLOR], radii=0.012),
            static=True,
            recording=recording,
        )
        rr.send_columns(
            f"{base}/pos",
            indexes=time,
            columns=rr.Points3D.columns(positions=p),
            recording=recording,
        )
        rr.log(
            f"{base}/target",
            rr.Points3D.from_fields(colors=[_TARGET_COLOR], radii=0.012),
            static=True,
            recording=recording,
        )
        rr.send_columns(
            f"{base}/target",
            indexes=time,
            columns=rr.Points3D.columns(positions=p_des),
            recording=recording,
        )
        rr.log(f"{base}/axes", rr.TransformAxes3D(0.08), static=True, recording=recording)
        rr.send_columns(
            f"{base}/axes",
            indexes=time,
            columns=rr.Transform3D.columns(
                translation=p, quaternion=mat_to_quat_xyzw(np.asarray(trace.ee_rot[:, i]))
            ),
            recording=recording,
        )
        paths += [
            f"{base}/path",
            f"{base}/path_des",
            f"{base}/pos",
            f"{base}/target",
            f"{base}/axes",
        ]

    if signals:
        paths += _log_signals(trace, frames, time, ts, prefix, recording)
    return paths


def log_batch(
    robot: Robot,
    traces: Trace | Sequence[Trace],
    envs: Sequence[int] | None = None,
    spacing: float = 1.0,
    recording: rr.RecordingStream | None = None,
    *,
    signals: bool = True,
) -> list[str]:
    """Log selected environments of a batch side by side, env ``e`` under prefix ``env<e>``.

    Args:
        robot: the robot.
        traces: a batched ``Trace`` (array fields with a leading batch axis B; ``t`` and the
            limits may be shared) or a sequence of single ``Trace`` s.
        envs: which environments to log (default all).
        spacing: distance [m] between neighbours along world y; the j-th selected env is
            offset by ``(0, j * spacing, 0)``.
        recording: where to log; ``None`` uses rerun's global recording.
        signals: also log every env's time series.

    Returns:
        The entity paths logged.
    """
    n = len(traces) if not isinstance(traces, Trace) else traces.qpos.shape[0]
    if isinstance(traces, Trace) and traces.qpos.ndim != 3:
        raise ValueError(f"a batched Trace needs qpos (B, T, nq), got {traces.qpos.shape}")
    envs = list(range(n)) if envs is None else [int(e) for e in envs]
    bad = [e for e in envs if not 0 <= e < n]
    if bad:
        raise ValueError(f"envs {bad} out of range for a batch of {n}")
    paths: list[str] = []
    for j, e in enumerate(envs):
        tr = select_env(traces, e) if isinstance(traces, Trace) else traces[e]
        paths += log_rollout(
            robot,
            tr,
            recording=recording,
            prefix=f"env{e}",
            offset=(0.0, j * spacing, 0.0),
            floor=j == 0,
            signals=signals,
        )
    return paths


def blueprint(prefixes: Sequence[str], dof_names: Sequence[str]):
    """A default viewer layout: the 3D scene left, the signals in tabs right.

    Tabs: EE error [mm] + slack norms + primal residuals + status ("tracking & solver"), then a
    grid with one plot per dof of ``tau`` and its limits ("torques"), per prefix.

    Args:
        prefixes: the prefixes logged (``log_rollout``'s ``prefix``, ``env<e>`` for batches).
        dof_names: dof names (one torque plot each).

    Returns:
        An ``rerun.blueprint.Blueprint`` for ``RecordingStream.send_blueprint``.
    """
    import rerun.blueprint as rrb

    tabs = []
    for p in prefixes:
        p = p.strip("/")
        tag = "" if len(prefixes) == 1 else f" {p}"
        tabs.append(
            rrb.Vertical(
                rrb.TimeSeriesView(origin=f"/{p}/ee_err_mm", name=f"EE error [mm]{tag}"),
                rrb.TimeSeriesView(origin=f"/{p}/slack", name=f"slack norm per level{tag}"),
                rrb.TimeSeriesView(origin=f"/{p}/prim_res", name=f"primal residual per QP{tag}"),
                rrb.TimeSeriesView(origin=f"/{p}/status", name=f"status{tag}"),
                name=f"tracking & solver{tag}",
            )
        )
        views = [rrb.TimeSeriesView(origin=f"/{p}/tau/{d}", name=d) for d in dof_names]
        tabs.append(rrb.Grid(contents=views, grid_columns=3, name=f"torques{tag}"))
    scene = rrb.Spatial3DView(
        origin="/", contents=[f"/{p.strip('/')}/**" for p in prefixes], name="robot"
    )
    return rrb.Blueprint(
        rrb.Horizontal(scene, rrb.Tabs(contents=tabs), column_shares=[3, 2]),
        collapse_panels=False,
    )


def select_env(batch: Trace, e: int) -> Trace:
    """Environment ``e`` of a batched ``Trace`` (fields without a batch axis are shared)."""
    kw = {}
    for k, v in batch._asdict().items():
        if k in _FIELD_NDIM:
            a = np.asarray(v)
            kw[k] = a[e] if a.ndim > _FIELD_NDIM[k] else a
        else:
            kw[k] = v
    return Trace(**kw)


def geom_poses(model: mujoco.MjModel, qpos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World poses of every geom along a joint trajectory, by C MuJoCo ``mj_kinematics``.

    Args:
        model: the MuJoCo model.
        qpos: (T, nq) joint positions.

    Returns:
        ``(xpos, xquat)``: (T, ngeom, 3) positions [m] and (T, ngeom, 4) unit quaternions in
        rerun's xyzw order (MuJoCo's are wxyz).
    """
    qpos = np.asarray(qpos, dtype=np.float64)
    T = qpos.shape[0]
    data = mujoco.MjData(model)
    xpos = np.empty((T, model.ngeom, 3))
    xmat = np.empty((T, model.ngeom, 9))
    for k in range(T):
        data.qpos[:] = qpos[k]
        mujoco.mj_kinematics(model, data)
        xpos[k] = data.geom_xpos
        xmat[k] = data.geom_xmat
    return xpos, mat_to_quat_xyzw(xmat.reshape(T, model.ngeom, 3, 3))


def mat_to_quat_xyzw(R: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) to unit quaternions (..., 4) in xyzw order, vectorised.

    Uses the largest of the four squared components ``4 w^2 = 1 + tr R``,
    ``4 x^2 = 1 + R00 - R11 - R22`` (etc.) as pivot (Shepperd's method), so the division is
    always by a number ≥ 1/2; the sign is fixed to ``w ≥ 0``.
    """
    R = np.asarray(R, dtype=np.float64)
    r00, r11, r22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    cand = np.stack(
        [1 + r00 + r11 + r22, 1 + r00 - r11 - r22, 1 - r00 + r11 - r22, 1 - r00 - r11 + r22],
        axis=-1,
    )
    piv = np.argmax(cand, axis=-1)
    s = 2.0 * np.sqrt(np.maximum(np.take_along_axis(cand, piv[..., None], -1)[..., 0], 1e-300))
    # Off-diagonal sums/differences: 4 w x = R21 - R12, 4 x y = R01 + R10, etc.
    wx = R[..., 2, 1] - R[..., 1, 2]
    wy = R[..., 0, 2] - R[..., 2, 0]
    wz = R[..., 1, 0] - R[..., 0, 1]
    xy = R[..., 0, 1] + R[..., 1, 0]
    xz = R[..., 0, 2] + R[..., 2, 0]
    yz = R[..., 1, 2] + R[..., 2, 1]
    quats = [
        np.stack([wx / s, wy / s, wz / s, s / 4], -1),  # pivot w
        np.stack([s / 4, xy / s, xz / s, wx / s], -1),  # pivot x
        np.stack([xy / s, s / 4, yz / s, wy / s], -1),  # pivot y
        np.stack([xz / s, yz / s, s / 4, wz / s], -1),  # pivot z
    ]
    q = np.choose(piv[..., None], quats)
    q = np.where(q[..., 3:4] < 0, -q, q)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def demo_trace(
    robot: Robot, steps: int = 200, *, amplitude: float = 0.15, period: float = 2.0, seed: int = 0
) -> Trace:
    """A controller-free C-MuJoCo playback to exercise the logger (tests, ``--bench-steps``).

    From ``robot.home`` the sim applies ``tau = qfrc_bias(q, qd) + a ⊙ sin(2π t / period + φ)``
    (gravity/Coriolis compensation plus a small sinusoidal excitation, ``a = amplitude`` times
    the torque limit, random phases φ), clipped to the limits, and steps ``mj_step``. The
    desired EE path is a 5 cm circle in the y-z plane around the initial EE position; the slack
    norms are the EE errors [m] (K = nf levels), the residuals are zero and the status is 0.
    It is a stand-in with the shapes of a real rollout, not a controller.

    Args:
        robot: the robot.
        steps: number of steps T (time step = the model's ``opt.timestep``).
        amplitude: excitation as a fraction of each torque limit.
        period: excitation period [s].
        seed: phase seed.

    Returns:
        A ``Trace`` of T steps.
    """
    model = robot.model
    data = mujoco.MjData(model)
    data.qpos[:] = robot.home
    mujoco.mj_forward(model, data)
    nf, nv = robot.nf, model.nv
    lim = np.where(np.isfinite(robot.tau_max), robot.tau_max, 100.0)
    phase = np.random.default_rng(seed).uniform(0, 2 * np.pi, nv)
    out = {k: [] for k in ("t", "qpos", "qvel", "tau", "ee_pos", "ee_rot")}
    for _ in range(steps):
        tau = data.qfrc_bias + amplitude * lim * np.sin(2 * np.pi * data.time / period + phase)
        tau = np.clip(tau, robot.tau_min, robot.tau_max)
        out["t"].append(data.time)
        out["qpos"].append(data.qpos.copy())
        out["qvel"].append(data.qvel.copy())
        out["tau"].append(tau)
        out["ee_pos"].append(data.site_xpos[robot.frame_sites].copy())
        out["ee_rot"].append(data.site_xmat[robot.frame_sites].reshape(nf, 3, 3).copy())
        data.ctrl[:] = robot.ctrl_from_tau(tau)
        mujoco.mj_step(model, data)
    a = {k: np.asarray(v) for k, v in out.items()}
    ph = 2 * np.pi * a["t"] / period
    circle = 0.05 * np.stack([np.zeros_like(ph), np.sin(ph), 1 - np.cos(ph)], -1)  # (T, 3)
    ee_pos_des = a["ee_pos"][:1] + circle[:, None, :]
    err = np.linalg.norm(a["ee_pos"] - ee_pos_des, axis=-1)
    return Trace(
        t=a["t"],
        qpos=a["qpos"],
        qvel=a["qvel"],
        tau=a["tau"],
        tau_min=robot.tau_min.copy(),
        tau_max=robot.tau_max.copy(),
        ee_pos=a["ee_pos"],
        ee_rot=a["ee_rot"],
        ee_pos_des=ee_pos_des,
        ee_rot_des=np.broadcast_to(a["ee_rot"][:1], a["ee_rot"].shape).copy(),
        slack_norm=err,
        prim_res=np.zeros((steps, nf + 1)),
        status=np.zeros(steps, dtype=np.int32),
        frame_names=tuple(robot.frame_names),
        dof_names=tuple(robot.dof_names),
    )


def _as_numpy(trace: Trace) -> Trace:
    return trace._replace(**{k: np.asarray(getattr(trace, k)) for k in _FIELD_NDIM})


def _log_signals(trace, frames, time, ts, prefix, recording) -> list[str]:
    """Time series, one ``send_columns`` per entity."""
    import rerun as rr

    paths = []

    def series(path, values, name, color=None):
        rr.log(path, rr.SeriesLines(names=name, colors=color), static=True, recording=recording)
        rr.send_columns(
            path,
            indexes=time,
            columns=rr.Scalars.columns(scalars=np.asarray(values, dtype=np.float64)),
            recording=recording,
        )
        paths.append(path)

    err_mm = 1e3 * np.linalg.norm(trace.ee_pos - trace.ee_pos_des, axis=-1)
    for i, name in enumerate(frames):
        series(f"{prefix}/ee_err_mm/{name}", err_mm[:, i], f"{name} error [mm]")

    dofs = tuple(trace.dof_names) or tuple(f"dof{i}" for i in range(trace.tau.shape[1]))
    # Constant limits need only the first and last step to draw a line across the plot.
    ends = [rr.TimeColumn(TIMELINE, duration=ts[[0, -1]])]
    lo = np.broadcast_to(np.asarray(trace.tau_min, float), (len(dofs),))
    hi = np.broadcast_to(np.asarray(trace.tau_max, float), (len(dofs),))
    for j, name in enumerate(dofs):
        series(f"{prefix}/tau/{name}/tau", trace.tau[:, j], f"tau {name}")
        for which, val in (("min", lo[j]), ("max", hi[j])):
            if not np.isfinite(val):
                continue
            path = f"{prefix}/tau/{name}/{which}"
            rr.log(
                path,
                rr.SeriesLines(names=f"{which} {name}", colors=_LIMIT_COLOR),
                static=True,
                recording=recording,
            )
            rr.send_columns(
                path,
                indexes=ends,
                columns=rr.Scalars.columns(scalars=np.full(2, val)),
                recording=recording,
            )
            paths.append(path)

    slack = np.asarray(trace.slack_norm)
    for k in range(slack.shape[1]):
        series(f"{prefix}/slack/level_{k}", slack[:, k], f"slack level {k}")
    res = np.asarray(trace.prim_res)
    for k in range(res.shape[1]):
        tag = "reg" if k == res.shape[1] - 1 else str(k)
        series(f"{prefix}/prim_res/qp_{tag}", res[:, k], f"primal residual QP {tag}")
    series(f"{prefix}/status", np.asarray(trace.status, dtype=np.float64), "status bits")
    return paths


def _geom_name(model: mujoco.MjModel, g: int) -> str:
    name = model.geom(g).name
    return name if name else f"geom_{g}"


def _geom_rgba(model: mujoco.MjModel, g: int) -> np.ndarray:
    mat = model.geom_matid[g]
    rgba = model.mat_rgba[mat] if mat >= 0 else model.geom_rgba[g]
    return np.clip(np.round(255 * np.asarray(rgba)), 0, 255).astype(np.uint8)


def _geom_archetype(model: mujoco.MjModel, g: int):
    """The static rerun shape of geom ``g`` in its own frame (None for unsupported types)."""
    import rerun as rr

    G = mujoco.mjtGeom
    typ, size, rgba = model.geom_type[g], model.geom_size[g], _geom_rgba(model, g)
    colors = [rgba]
    if typ == G.mjGEOM_BOX:
        return rr.Boxes3D(half_sizes=[size], colors=colors, fill_mode="solid")
    if typ == G.mjGEOM_PLANE:
        hx = size[0] if size[0] > 0 else _FLOOR_DEFAULT_HALF
        hy = size[1] if size[1] > 0 else _FLOOR_DEFAULT_HALF
        return rr.Boxes3D(
            half_sizes=[[hx, hy, _FLOOR_HALF_THICKNESS]],
            centers=[[0, 0, -_FLOOR_HALF_THICKNESS]],
            colors=[(70, 75, 85, 255)],
            fill_mode="solid",
        )
    if typ == G.mjGEOM_CAPSULE:
        # MuJoCo capsules are centred on the geom origin along z (size = radius, half-length);
        # rerun's start at z = 0 and extend along +z, hence the -half-length shift.
        return rr.Capsules3D(
            lengths=[2 * size[1]], radii=[size[0]], translations=[[0, 0, -size[1]]], colors=colors
        )
    if typ == G.mjGEOM_CYLINDER:
        return rr.Cylinders3D(
            lengths=[2 * size[1]],
            radii=[size[0]],
            centers=[[0, 0, 0]],
            colors=colors,
            fill_mode="solid",
        )
    if typ == G.mjGEOM_SPHERE:
        return rr.Ellipsoids3D(half_sizes=[[size[0]] * 3], colors=colors, fill_mode="solid")
    if typ == G.mjGEOM_ELLIPSOID:
        return rr.Ellipsoids3D(half_sizes=[size], colors=colors, fill_mode="solid")
    if typ == G.mjGEOM_MESH:
        m = model.geom_dataid[g]
        v0, nv = model.mesh_vertadr[m], model.mesh_vertnum[m]
        f0, nface = model.mesh_faceadr[m], model.mesh_facenum[m]
        return rr.Mesh3D(
            vertex_positions=model.mesh_vert[v0 : v0 + nv],
            triangle_indices=model.mesh_face[f0 : f0 + nface],
            albedo_factor=rgba,
        )
    return None
