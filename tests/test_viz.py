"""The rerun logger: recordings are read back with rerun's own reader and compared to the trace.

Oracles: the Trace values themselves (scalars are stored as float64, so torques must match to
1e-12 relative), C MuJoCo ``mj_kinematics`` + ``mju_mat2Quat`` for the geom poses (stored as
float32: 1e-6 m / 1e-6 absolute on unit quaternions), and the trace time stamps (stored as
integer nanoseconds: 1 ns).
"""

import os
import pathlib
import subprocess
import sys

import mujoco
import numpy as np
import pytest

from hqp_jax import robot as robot_mod
from hqp_jax import viz
from hqp_jax.trace import Trace

ROOT = pathlib.Path(__file__).resolve().parent.parent
T = 200


@pytest.fixture(scope="module")
def robot():
    return robot_mod.load()


@pytest.fixture(scope="module")
def trace(robot):
    return viz.demo_trace(robot, T)


def read_rrd(path):
    """{entity path: {"static": {column: value}, "time": ns (N,), column: [N values]}}."""
    import rerun.chunk

    out = {}
    for chunk in rerun.chunk.RrdReader(str(path)).store().stream():
        ent = out.setdefault(chunk.entity_path.lstrip("/"), {"static": {}, "rows": []})
        rb = chunk.to_record_batch()
        cols = [c for c in rb.schema.names if c not in ("rerun.controls.RowId", viz.TIMELINE)]
        if chunk.is_static:
            for c in cols:
                ent["static"][c] = rb.column(c).to_pylist()[-1]
        else:
            ns = rb.column(viz.TIMELINE).cast("int64").to_numpy()
            for r, t in enumerate(ns):
                ent["rows"].append((int(t), {c: rb.column(c)[r].as_py() for c in cols}))
    for ent in out.values():
        rows = sorted(ent.pop("rows"), key=lambda x: x[0])
        ent["time"] = np.array([t for t, _ in rows], dtype=np.int64)
        for c in {c for _, d in rows for c in d}:
            ent[c] = [d.get(c) for _, d in rows]
    return out


@pytest.fixture(scope="module")
def logged(robot, trace, tmp_path_factory):
    path = tmp_path_factory.mktemp("viz") / "rollout.rrd"
    viz.save(str(path), robot, trace)
    return read_rrd(path)


@pytest.mark.timeout(120)
def test_import_does_not_import_rerun():
    code = "import sys, hqp_jax.viz; assert 'rerun' not in sys.modules, 'rerun imported'"
    subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT)


@pytest.mark.timeout(120)
def test_entities_exist(robot, trace, logged):
    model = robot.model
    for g in range(model.ngeom):
        assert f"robot/geoms/{model.geom(g).name}" in logged
    for f in robot.frame_names:
        for leaf in ("path", "path_des", "pos", "target", "axes"):
            assert f"robot/ee/{f}/{leaf}" in logged
        assert f"robot/ee_err_mm/{f}" in logged
    for d in robot.dof_names:
        for leaf in ("tau", "min", "max"):
            assert f"robot/tau/{d}/{leaf}" in logged
    for k in range(trace.slack_norm.shape[1]):
        assert f"robot/slack/level_{k}" in logged
    assert "robot/prim_res/qp_reg" in logged and "robot/status" in logged


@pytest.mark.timeout(120)
def test_time_points_match_trace(robot, trace, logged):
    t_ns = np.round(trace.t * 1e9).astype(np.int64)
    for ent in (
        "robot/tau/left_elbow/tau",
        "robot/geoms/left_hand_geom",
        "robot/ee/right_ee/pos",
        "robot/ee_err_mm/left_ee",
        "robot/status",
    ):
        assert len(logged[ent]["time"]) == T, ent
        np.testing.assert_allclose(logged[ent]["time"], t_ns, atol=1)


@pytest.mark.timeout(120)
def test_torque_values_and_limits(robot, trace, logged):
    for j, d in enumerate(robot.dof_names):
        got = np.array([v[0] for v in logged[f"robot/tau/{d}/tau"]["Scalars:scalars"]])
        np.testing.assert_allclose(got, trace.tau[:, j], rtol=1e-12, atol=0)
        lo = [v[0] for v in logged[f"robot/tau/{d}/min"]["Scalars:scalars"]]
        hi = [v[0] for v in logged[f"robot/tau/{d}/max"]["Scalars:scalars"]]
        np.testing.assert_array_equal(lo, [robot.tau_min[j]] * 2)
        np.testing.assert_array_equal(hi, [robot.tau_max[j]] * 2)
    err = [v[0] for v in logged["robot/ee_err_mm/right_ee"]["Scalars:scalars"]]
    np.testing.assert_allclose(err, 1e3 * trace.ee_err[:, 1], rtol=1e-12)


@pytest.mark.timeout(120)
def test_geom_transforms_match_mj_kinematics(robot, trace, logged):
    model = robot.model
    data = mujoco.MjData(model)
    for k in (0, 57, T - 1):
        data.qpos[:] = trace.qpos[k]
        mujoco.mj_kinematics(model, data)
        for name in ("left_hand_geom", "right_elbow_geom", "head_geom"):
            g = model.geom(name).id
            ent = logged[f"robot/geoms/{name}"]
            np.testing.assert_allclose(
                ent["Transform3D:translation"][k][0], data.geom_xpos[g], atol=1e-6
            )
            wxyz = np.zeros(4)
            mujoco.mju_mat2Quat(wxyz, data.geom_xmat[g])
            q = np.asarray(ent["Transform3D:quaternion"][k][0])
            ref = np.r_[wxyz[1:], wxyz[0]]
            assert min(np.abs(q - ref).max(), np.abs(q + ref).max()) < 1e-6
    # The pedestal is welded to the world: one static pose, and a rerun cylinder (centred).
    ped = logged["robot/geoms/pedestal"]
    assert len(ped["time"]) == 0
    np.testing.assert_allclose(ped["static"]["Transform3D:translation"][0], [0, 0, 0.4], atol=1e-6)
    # Capsules are shifted by -half-length because rerun's start at z = 0.
    cap = logged["robot/geoms/left_elbow_geom"]["static"]
    g = model.geom("left_elbow_geom").id
    np.testing.assert_allclose(cap["Capsules3D:lengths"][0], 2 * model.geom_size[g, 1], rtol=1e-6)
    np.testing.assert_allclose(
        cap["Capsules3D:translations"][0], [0, 0, -model.geom_size[g, 1]], atol=1e-7
    )


@pytest.mark.timeout(120)
def test_ee_points_and_paths(robot, trace, logged):
    pos = np.array([p[0] for p in logged["robot/ee/left_ee/pos"]["Points3D:positions"]])
    np.testing.assert_allclose(pos, trace.ee_pos[:, 0], atol=1e-6)
    strip = np.asarray(logged["robot/ee/right_ee/path_des"]["static"]["LineStrips3D:strips"][0])
    np.testing.assert_allclose(strip, trace.ee_pos_des[:, 1], atol=1e-6)


@pytest.mark.timeout(60)
def test_mat_to_quat_matches_mujoco():
    rng = np.random.default_rng(0)
    axes = rng.normal(size=(500, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    # Include angles at and near pi, where w -> 0 and the pivot must switch.
    angles = np.r_[rng.uniform(-np.pi, np.pi, 490), np.full(5, np.pi), np.pi - 1e-9 * np.ones(5)]
    R, ref = np.empty((500, 3, 3)), np.empty((500, 4))
    for i, (a, th) in enumerate(zip(axes, angles, strict=True)):
        wxyz, m = np.zeros(4), np.zeros(9)
        mujoco.mju_axisAngle2Quat(wxyz, a, th)
        mujoco.mju_quat2Mat(m, wxyz)
        R[i], ref[i] = m.reshape(3, 3), np.r_[wxyz[1:], wxyz[0]]
    q = viz.mat_to_quat_xyzw(R)
    sign = np.where(np.sum(q * ref, axis=1) < 0, -1.0, 1.0)[:, None]
    np.testing.assert_allclose(q, sign * ref, atol=1e-12)


@pytest.mark.timeout(120)
def test_log_batch_side_by_side(robot, tmp_path):
    a, b = viz.demo_trace(robot, 30, seed=1), viz.demo_trace(robot, 30, seed=2)
    batch = Trace(
        **{
            k: (
                np.stack([getattr(a, k), getattr(b, k)])
                if k not in ("frame_names", "dof_names", "t")
                else getattr(a, k)
            )
            for k in a._fields
        }
    )
    assert viz.select_env(batch, 1).qpos.shape == (30, robot.nq)
    path = tmp_path / "batch.rrd"
    rec = viz.new_recording(str(path))
    viz.log_batch(robot, batch, envs=[1, 0], spacing=1.5, recording=rec)
    rec.flush()
    rec.disconnect()
    got = read_rrd(path)
    np.testing.assert_allclose(got["env1"]["static"]["Transform3D:translation"][0], [0, 0, 0])
    np.testing.assert_allclose(got["env0"]["static"]["Transform3D:translation"][0], [0, 1.5, 0])
    assert "env1/geoms/floor" in got and "env0/geoms/floor" not in got
    tau = np.array([v[0] for v in got["env1/tau/left_elbow/tau"]["Scalars:scalars"]])
    np.testing.assert_allclose(tau, b.tau[:, robot.dofs("left_elbow")[0]], rtol=1e-12)
    with pytest.raises(ValueError, match="out of range"):
        viz.log_batch(robot, batch, envs=[2], recording=rec)


@pytest.mark.timeout(180)
def test_visualize_script_on_saved_trace(trace, tmp_path):
    npz, rrd = tmp_path / "trace.npz", tmp_path / "out.rrd"
    trace.save(npz)
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    res = subprocess.run(
        [sys.executable, "scripts/visualize.py", "--trace", str(npz), "--out", str(rrd)],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        check=True,
    )
    assert f"steps:     {T}" in res.stdout
    got = read_rrd(rrd)
    assert len(got["robot/tau/lift/tau"]["time"]) == T
    import rerun.chunk

    assert rerun.chunk.RrdReader(str(rrd)).blueprints(), "the default layout was not sent"
