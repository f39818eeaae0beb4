"""Batched MJX rollouts (hqp_jax.sim) and the resumable gain sweep (scripts/gain_sweep.py).

Kept small for a 2-core CPU: batch 3, 50 steps, one compiled rollout shared by the tests
(module fixture); the compile (~1 min for rhqp) dominates.
"""

import os
import pathlib
import signal
import subprocess
import sys
import time

import background
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from mujoco import mjx

from hqp_jax import controller, dynamics, sim
from hqp_jax import robot as robot_mod

ROOT = pathlib.Path(__file__).resolve().parent.parent
STEPS = 50
TRACES = ("qpos", "tau", "ee_pos", "ee_pos_des", "ee_err", "status", "fast", "n_free",
          "n_active")


@pytest.fixture(scope="module")
def setup():
    robot = robot_mod.load()
    mx = dynamics.put_model(robot)
    ctrl = controller.paper_controller(robot, "rhqp")
    ref = sim.home_tracking(ctrl, mx)
    inputs = sim.random_inputs(robot, 3, seed=0, qpos_noise=0.02)
    # env 0 starts exactly at home (on the reference), envs 1, 2 at home + noise.
    inputs = inputs._replace(qpos0=inputs.qpos0.at[0].set(jnp.asarray(robot.home)))
    return robot, mx, ctrl, ref, inputs


def run(setup, inputs):
    robot, mx, ctrl, ref, _ = setup
    out = sim.batched_rollout(ctrl, mx, inputs, STEPS, traces=TRACES, ref=ref)
    return jax.tree.map(np.asarray, out)


@pytest.fixture(scope="module")
def clean(setup):
    return run(setup, setup[4])


def _env(tree, i):
    return jax.tree.map(lambda x: x[i], tree)


def _assert_bit_identical(a, b):
    for (path, x), y in zip(jax.tree_util.tree_leaves_with_path(a), jax.tree.leaves(b),
                            strict=True):
        np.testing.assert_array_equal(x, y, err_msg=jax.tree_util.keystr(path))


@pytest.mark.timeout(300)
def test_vmapped_rollout_shapes_and_metrics(setup, clean):
    robot = setup[0]
    b, nq, nv, nf = 3, robot.nq, robot.nv, robot.nf
    tr = clean.traces
    assert set(tr) == set(TRACES)
    assert tr["qpos"].shape == (b, STEPS, nq)
    assert tr["tau"].shape == (b, STEPS, nv)
    assert tr["ee_pos"].shape == tr["ee_pos_des"].shape == (b, STEPS, nf, 3)
    assert tr["ee_err"].shape == (b, STEPS, nf)
    assert tr["status"].shape == (b, STEPS) and tr["status"].dtype == np.int32
    assert clean.qpos.shape == (b, nq) and clean.qvel.shape == (b, nv)
    for leaf in jax.tree.leaves(clean):
        assert np.all(np.isfinite(leaf))
    m = clean.metrics
    assert m.rms_err.shape == m.max_err.shape == (b, nf)
    # Oracle for the error metrics: recompute them from the traces (exact up to round-off).
    err = np.linalg.norm(tr["ee_pos"] - tr["ee_pos_des"], axis=-1)
    np.testing.assert_allclose(tr["ee_err"], err, rtol=0, atol=1e-12)
    np.testing.assert_allclose(m.rms_err, 1e3 * np.sqrt(np.mean(err**2, axis=1)), rtol=1e-12)
    np.testing.assert_allclose(m.max_err, 1e3 * np.max(err, axis=1), rtol=1e-12)
    lim = np.asarray(robot.tau_max)
    sat = np.abs(tr["tau"]) >= 0.999 * lim
    np.testing.assert_allclose(m.sat_frac, sat.mean(axis=(1, 2)), rtol=1e-12)
    assert np.all((m.sat_frac >= 0) & (m.sat_frac <= 1))
    assert not np.any(m.nonfinite)
    assert np.all(m.n_nonfinite_input == 0)
    assert np.all(m.n_not_solved == np.sum((tr["status"] & 2) != 0, axis=1))
    # n_full_solve counts the steps where some QP's warm active set was not certified
    assert tr["fast"].shape == (b, STEPS, len(setup[2].levels) + 1)
    assert np.all(m.n_full_solve == np.sum(~np.all(tr["fast"], axis=-1), axis=1))
    assert np.all(m.max_prim_res < 1e-6)
    # null-space dimensions: level 1 optimizes over all nv, each level over a subspace of the
    # one above; frozen bound rows never exceed the rows there are
    nfree, nact = tr["n_free"], tr["n_active"]
    assert nfree.shape == nact.shape == tr["fast"].shape
    assert np.all(nfree[..., 0] == nv) and np.all(np.diff(nfree, axis=-1) <= 0)
    assert np.all((nact >= 0) & (nact <= 2 * nv))
    # the torque respects the limits
    assert np.all(np.abs(tr["tau"]) <= lim + 1e-9)
    # same inputs → same result, bit for bit
    _assert_bit_identical(run(setup, setup[4]), clean)


@pytest.mark.timeout(300)
def test_home_pose_tracking_error_small(clean):
    # env 0 starts on the reference (home pose, at rest): the tracking error stays at a few mm
    # over 50 ms of the paper's loop trajectory (first steps of a 4 s loop).
    err_mm = 1e3 * clean.traces["ee_err"][0]
    assert err_mm.max() < 3.0, err_mm.max()
    assert np.all(clean.metrics.max_err[0] < 3.0)


@pytest.mark.timeout(300)
def test_bad_env_does_not_change_others(setup, clean):
    base = setup[4]
    # env 1: NaN initial state; the others must be bit-identical to the clean run.
    nan_in = base._replace(qpos0=base.qpos0.at[1].set(jnp.nan))
    bad = run(setup, nan_in)
    for i in (0, 2):
        _assert_bit_identical(_env(bad, i), _env(clean, i))
    assert bool(bad.metrics.nonfinite[1])
    assert int(bad.metrics.n_nonfinite_input[1]) > 0
    # its error metrics say so (they used to read 0 mm: the NaN steps were summed as 0)
    assert np.all(np.isposinf(bad.metrics.rms_err[1]))
    assert np.all(np.isposinf(bad.metrics.max_err[1]))
    # env 2: absurd gains (huge stiffness, negative damping).
    crazy = base._replace(kp=base.kp.at[2].set(1e12), kv=base.kv.at[2].set(-1e6))
    bad = run(setup, crazy)
    for i in (0, 1):
        _assert_bit_identical(_env(bad, i), _env(clean, i))


@pytest.mark.timeout(60)
def test_batch_leaves_must_agree(setup):
    """A leaf with fewer envs than qpos0 used to be padded with its last env's value (env 1 ran
    with env 0's gain); now every mismatch is a ValueError before anything is compiled."""
    robot, mx, ctrl, ref, inputs = setup
    for bad in (inputs._replace(kp=inputs.kp[:1]), inputs._replace(kv=jnp.ones(5)),
                inputs._replace(kvj=jnp.asarray(10.0))):
        with pytest.raises(ValueError, match="same leading batch axis"):
            sim.batched_rollout(ctrl, mx, bad, STEPS, ref=ref)
    assert sim.batch_size(inputs) == 3


@pytest.mark.timeout(200)
def test_split_step_equals_mjx_step():
    """controlled_step (smooth stages once → policy → tail of the step) vs. the plain loop
    ``terms = smooth_stages(d); d = mjx.step(d with ctrl)``; float64, tolerance 1e-9."""
    robot = robot_mod.load()
    mx = dynamics.put_model(robot)
    ctrl = controller.paper_controller(robot, "osf")
    terms_fn = dynamics.make_mjx_terms(robot, mx)
    q0 = jnp.asarray(robot.home)
    lo, hi = jnp.asarray(robot.tau_min), jnp.asarray(robot.tau_max)
    # Start one elbow near its upper limit (0.07 rad) moving towards it and aim the PD past
    # the limit, so the joint-limit constraint becomes active and the constraint solver runs.
    elbow = robot.dofs("left_elbow")[0]
    qpos0 = q0.at[elbow].set(0.05)
    qvel0 = jnp.zeros(robot.nv).at[elbow].set(2.0).at[0].set(-0.1)
    q_goal = q0.at[elbow].set(0.5)

    def pd(terms):  # gravity compensation + joint PD, clipped to the torque limits
        return jnp.clip(terms.h - 50.0 * (terms.q - q_goal) - 5.0 * terms.qd, lo, hi)

    def split(qpos, qvel):
        def body(d, _):
            policy = lambda ds: (pd(dynamics.terms_from_mjx_data(robot, mx, ds)), None)
            d, _, tau, _ = sim.controlled_step(ctrl, mx, d, policy)
            return d, (d.qpos, d.qvel, tau)

        d0 = mjx.make_data(mx).replace(qpos=qpos, qvel=qvel)
        return jax.lax.scan(body, d0, None, length=STEPS)[1]

    def plain(qpos, qvel):
        def body(d, _):
            tau = pd(terms_fn(d.qpos, d.qvel))
            d = mjx.step(mx, d.replace(ctrl=sim.ctrl_from_tau(ctrl, tau)))
            return d, (d.qpos, d.qvel, tau)

        d0 = mjx.make_data(mx).replace(qpos=qpos, qvel=qvel)
        return jax.lax.scan(body, d0, None, length=STEPS)[1]

    a = jax.jit(split)(qpos0, qvel0)
    b = jax.jit(plain)(qpos0, qvel0)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=0, atol=1e-9)
    # the limit acted: the elbow passes 0.07 rad (soft constraint) and is pushed back although
    # the PD pulls it on towards 0.5
    q_elbow = np.asarray(a[0][:, elbow])
    assert 0.07 < q_elbow.max() < 0.1 and q_elbow[-1] < q_elbow.max() - 1e-3, q_elbow


@pytest.mark.timeout(200)
def test_constraint_solver_skipped_only_where_no_row_can_act():
    """sim.constrained_acc vs mjx.solve, float64. At home no joint is at a limit: every row is
    zeroed, the skip gives q̈_smooth (the exact minimizer) and mjx.solve agrees to 1e-9. An
    elbow past its limit engages a row: the solver runs and equals mjx.solve exactly. Batched
    over the named axis (one engaged env among three), each env gets its own answer, the same
    as unbatched (1e-12): the batch-wide decision never changes another env's result. The
    axis name with no vmap binding it takes the unbatched path (bitwise)."""
    robot = robot_mod.load()
    mx = dynamics.put_model(robot)
    elbow = robot.dofs("left_elbow")[0]
    home = jnp.asarray(robot.home)
    tau = jnp.zeros(robot.model.nu).at[3].set(5.0)

    def prepared(q):
        d = sim.smooth(mx, mjx.make_data(mx).replace(qpos=q, qvel=jnp.ones(robot.nv) * 0.1))
        return mjx.fwd_acceleration(mx, mjx.fwd_actuation(mx, d.replace(ctrl=tau)))

    def both(q):
        d = prepared(q)
        ours, ref = sim.constrained_acc(mx, d), mjx.solve(mx, d)
        return (sim.disengaged(d), ours.qacc, ours.qfrc_constraint, ours._impl.efc_force,
                ref.qacc, ref.qfrc_constraint, ref._impl.efc_force, d.qacc_smooth)

    run = jax.jit(both)
    free, qacc, qfrc, force, qacc_ref, qfrc_ref, force_ref, smooth = run(home)
    assert bool(free)
    np.testing.assert_array_equal(np.asarray(qacc), np.asarray(smooth))
    assert not np.any(np.asarray(qfrc)) and not np.any(np.asarray(force))
    np.testing.assert_allclose(np.asarray(qacc), np.asarray(qacc_ref), rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.asarray(qfrc_ref), 0.0, atol=1e-9)

    past = home.at[elbow].set(0.2)  # upper limit 0.07 rad
    free, qacc, qfrc, force, qacc_ref, qfrc_ref, force_ref, _ = run(past)
    assert not bool(free) and np.abs(np.asarray(qfrc))[elbow] > 1.0
    for a, b in ((qacc, qacc_ref), (qfrc, qfrc_ref), (force, force_ref)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))

    qs = jnp.stack([home, past, home.at[elbow].set(-0.5)])
    one = jax.jit(lambda q: sim.constrained_acc(mx, prepared(q)).qacc)
    batched = jax.jit(jax.vmap(lambda q: sim.constrained_acc(mx, prepared(q), sim.BATCH_AXIS).qacc,
                               axis_name=sim.BATCH_AXIS))
    # With and without an engaged env in the batch (the same batch size: one compile).
    for qb in (qs, qs[np.array([0, 2, 0])]):
        out = np.asarray(batched(qb))
        for i in range(qb.shape[0]):
            np.testing.assert_allclose(out[i], np.asarray(one(qb[i])), rtol=0, atol=1e-12)
    # The axis name where no vmap binds it (unbatched): the per-instance path, bit for bit.
    unbound = jax.jit(lambda q: sim.constrained_acc(mx, prepared(q), sim.BATCH_AXIS).qacc)
    for q in (home, past):
        np.testing.assert_array_equal(np.asarray(unbound(q)), np.asarray(one(q)))


def _sweep_cmd(out, *extra):
    return [
        sys.executable, str(ROOT / "scripts" / "gain_sweep.py"), "--quick", "--out", str(out),
        "--n", "6", "--chunk", "2", "--steps", "10", "--seed", "3", "--formulation", "osf",
        *extra,
    ]


@background.job("gain_sweep")
def _gain_sweep_runs(tmp_path):
    """The whole check (runs and assertions; plain Python) as a background job."""
    env = dict(os.environ)
    env["JAX_COMPILATION_CACHE_DIR"] = str(tmp_path / "jax_cache")
    env["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
    env["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"] = "0"
    full, resumed = tmp_path / "full", tmp_path / "resumed"
    background.run(_sweep_cmd(full), env=env, check=True, cwd=ROOT, capture_output=True,
                   timeout=300)
    # Interrupted run: sleeps after every chunk so the kill lands between chunks.
    proc = background.popen(_sweep_cmd(resumed, "--sleep-after-chunk", "30"), env=env, cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 200
        while not list(resumed.glob("chunk_*.csv")):
            assert proc.poll() is None, "sweep exited before writing a chunk"
            assert time.time() < deadline, "no chunk file appeared"
            time.sleep(0.1)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    done = sorted(p.name for p in resumed.glob("chunk_*.csv"))
    assert 1 <= len(done) < 3 and not (resumed / "results.csv").exists()
    res = background.run(_sweep_cmd(resumed), env=env, check=True, cwd=ROOT,
                         capture_output=True, text=True, timeout=300)
    assert f"{len(done)} of 3 chunks already done" in res.stderr
    a = (full / "results.csv").read_text()
    b = (resumed / "results.csv").read_text()
    assert a == b
    assert len(a.strip().splitlines()) == 1 + 6
    assert (full / "heatmap_kp_kv.png").exists()


@pytest.mark.background("gain_sweep")
@pytest.mark.timeout(900)
def test_gain_sweep_kill_and_resume(background_result):
    """Kill the sweep after its first chunk file appears, rerun, compare with an
    uninterrupted run: identical table (same text, every value). A persistent compilation
    cache shared by the three runs keeps the recompiles cheap. (The job above.)"""
