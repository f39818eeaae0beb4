"""hqp_jax.env (the RL environment) and scripts/train_rl.py (Brax PPO on it).

One env is compiled once for the jit / vmap / torque-limit tests (float64, 4 envs, 5 substeps,
3-step episodes so an auto-reset happens inside a 4-step rollout, stiffness actions on, torque
limits halved so that random actions drive joints to their limits). PPO runs in a subprocess
(float32, the CI smoke preset; a background job, tests/background.py); the resume logic is
tested directly with a stand-in trainer, and the real kill-and-resume under ``-m slow``.
"""

from __future__ import annotations

import importlib.util
import json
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

from hqp_jax import checkpoint, controller, robot, sim, tasks
from hqp_jax import env as env_mod

ROOT = pathlib.Path(__file__).resolve().parent.parent
TRAIN = ROOT / "scripts" / "train_rl.py"
B, K = 4, 4  # envs, policy steps per rollout
HAS_BRAX = importlib.util.find_spec("brax") is not None
needs_brax = pytest.mark.skipif(not HAS_BRAX, reason="brax (the [rl] extra) is not installed")


def _subprocess_env():
    env = dict(os.environ)
    env["XLA_FLAGS"] = "--xla_cpu_multi_thread_eigen=false"
    env["PYTHONUNBUFFERED"] = "1"
    return env


# ---------------------------------------------------------------------------------------------
# Construction (no compile)


@pytest.mark.timeout(60)
def test_construction_errors():
    rob = robot.load()
    with pytest.raises(ValueError, match="substeps"):
        env_mod.ReachConfig(substeps=0)
    with pytest.raises(ValueError, match="episode_length"):
        env_mod.ReachConfig(episode_length=2.5)
    with pytest.raises(ValueError, match="pos_scale"):
        env_mod.ReachConfig(pos_scale=-0.01)
    with pytest.raises(ValueError, match="pos_scale"):
        env_mod.ReachConfig(pos_scale=float("nan"))
    with pytest.raises(ValueError, match="rot_scale"):
        env_mod.ReachConfig(rot_scale=3.0)
    with pytest.raises(ValueError, match="kp_min"):
        env_mod.ReachConfig(kp_min=500.0, kp_max=100.0)
    ctrl = controller.paper_controller(rob)
    with pytest.raises(ValueError, match="not a task frame"):
        env_mod.ReachEnv(ctrl=ctrl, hands=("left_ee", "nose"))
    one_hand = controller.Controller(rob, ((tasks.FrameTask(frame=0),),
                                           (tasks.JointTask(dofs=tuple(range(rob.nv))),)))
    with pytest.raises(ValueError, match="no frame task for the hands"):
        env_mod.ReachEnv(ctrl=one_hand)
    with pytest.raises(ValueError, match="not one of the env's hands"):
        env_mod.ReachEnv(ctrl=ctrl, hands=("left_ee",))
    with pytest.raises(TypeError, match="ReachConfig"):
        env_mod.ReachEnv(ctrl=ctrl, config={"substeps": 10})


@needs_brax
@pytest.mark.timeout(60)
def test_brax_wrap_names_the_env_axis():
    """brax_wrap's vmap binds sim.BATCH_AXIS (a batch_axis controller's collectives need it),
    in reset and step: a stand-in env reads its index on the axis and sums over it."""

    class AxisProbe:
        episode_length = 3

        def reset(self, rng):
            return jax.lax.axis_index(sim.BATCH_AXIS) + 0 * rng[0]

        def step(self, state, action):
            return state + jax.lax.psum(action, sim.BATCH_AXIS)

    wrapped = env_mod.brax_wrap(AxisProbe(), episode_length=3)
    idx = wrapped.reset(jax.random.split(jax.random.PRNGKey(0), 3))
    np.testing.assert_array_equal(np.asarray(idx), [0, 1, 2])
    out = wrapped.step(jnp.zeros(3), jnp.asarray([1.0, 2.0, 3.0]))
    np.testing.assert_array_equal(np.asarray(out), [6.0, 6.0, 6.0])


@pytest.mark.timeout(300)
def test_default_controller_compacts_only_under_the_named_axis():
    """ReachEnv()'s default controller has ``batch_axis=sim.BATCH_AXIS``. Its step traces a
    different program from the plain controller's under a vmap with that axis name (the
    compacted fallback; vmap turns the collectives into ordinary ops, so the programs are
    compared, not searched), and the very same program under a plain vmap (unbatched:
    tests/test_compaction.py). Traced, not compiled."""
    cfg = env_mod.ReachConfig(substeps=2)
    e = env_mod.ReachEnv(config=cfg)
    assert e.ctrl.config.batch_axis == sim.BATCH_AXIS
    rob = e.ctrl.robot
    plain = env_mod.ReachEnv(ctrl=controller.paper_controller(rob, nullspace_joints=rob.dof_names),
                             config=cfg)
    # Shapes only (an eager vmapped reset costs ~40 s of op-by-op dispatch on the CI box).
    state = jax.eval_shape(jax.vmap(e.reset), jax.random.split(jax.random.PRNGKey(0), 2))
    act = jax.ShapeDtypeStruct((2, e.action_size), jnp.zeros(()).dtype)

    def text(env, batching):
        return str(jax.make_jaxpr(batching(env.step))(state, act))

    named = lambda f: jax.vmap(f, axis_name=sim.BATCH_AXIS)
    unnamed = text(e, jax.vmap)
    assert unnamed == text(plain, jax.vmap)
    # The plain controller has no batch axis, so its program cannot depend on the axis name:
    # differing from the unnamed trace is differing from the plain controller's (3 traces of
    # ~20 s each instead of 4).
    assert text(e, named) != unnamed


@pytest.mark.timeout(60)
def test_sizes_known_without_running():
    rob = robot.load()
    ctrl = controller.paper_controller(rob)
    e = env_mod.ReachEnv(ctrl=ctrl)
    assert (e.action_size, e.observation_size) == (12, 2 * 15 + 12 + 12)
    assert e.dt == pytest.approx(0.02) and e.episode_length == 100
    e = env_mod.ReachEnv(ctrl=ctrl, config=env_mod.ReachConfig(rotation=False, gain_action=True,
                                                               substeps=10))
    assert (e.action_size, e.observation_size) == (8, 2 * 15 + 12 + 8)
    assert e.dt == pytest.approx(0.01)
    assert e.backend == "mjx" and e.unwrapped is e


@pytest.mark.timeout(120)
def test_import_does_not_import_brax():
    code = ("import sys, hqp_jax, hqp_jax.env; "
            "bad = [m for m in sys.modules if m.split('.')[0] in ('brax', 'flax', 'optax')]; "
            "assert not bad, bad; print('ok')")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=100, env=_subprocess_env(), cwd=ROOT)
    assert res.returncode == 0 and "ok" in res.stdout, res.stderr[-2000:]


# ---------------------------------------------------------------------------------------------
# jit / vmap / torque limits: one compiled env


@pytest.fixture(scope="module")
def compiled():
    rob0 = robot.load()
    rob = robot.load(tau_min=0.5 * rob0.tau_min, tau_max=0.5 * rob0.tau_max)
    ctrl = controller.paper_controller(rob, nullspace_joints=rob.dof_names)
    cfg = env_mod.ReachConfig(substeps=5, episode_length=3, gain_action=True)
    env = env_mod.ReachEnv(ctrl=ctrl, config=cfg)

    def rollout(keys, actions):
        s0 = jax.vmap(env.reset)(keys)

        def body(s, a):
            s = jax.vmap(env.step)(s, a)
            rec = dict(obs=s.obs, reward=s.reward, done=s.done, metrics=s.metrics,
                       steps=s.info["steps"], ep_return=s.info["episode_metrics"]["sum_reward"],
                       goal=s.pipeline_state.goal_pos, t=s.pipeline_state.t,
                       qpos=s.pipeline_state.data.qpos)
            return s, rec

        s, rec = jax.lax.scan(body, s0, actions)
        return s0, s, rec

    fn = jax.jit(rollout).lower(
        jax.random.split(jax.random.PRNGKey(0), B),
        jnp.zeros((K, B, env.action_size))).compile()
    return env, fn


def _random_actions(env, seed):
    return jax.random.uniform(jax.random.PRNGKey(seed), (K, B, env.action_size),
                              minval=-1.0, maxval=1.0)


@pytest.mark.timeout(300)
def test_env_jit_vmap_shapes_finite_deterministic(compiled):
    env, fn = compiled
    keys = jax.random.split(jax.random.PRNGKey(1), B)
    acts = _random_actions(env, 2)
    s0, s, rec = fn(keys, acts)
    assert s0.obs.shape == (B, env.observation_size) and s.obs.shape == (B, env.observation_size)
    assert rec["obs"].shape == (K, B, env.observation_size)
    assert rec["reward"].shape == rec["done"].shape == (K, B)
    assert set(rec["metrics"]) == set(env_mod.METRIC_NAMES)
    for leaf in jax.tree.leaves((s0.obs, s.obs, rec)):
        assert np.all(np.isfinite(np.asarray(leaf, float)))
    assert s0.obs.dtype == jnp.float64  # follows jax_enable_x64 (conftest)
    # Same key, same actions: the same rollout, bit for bit; another key: other goals.
    _, s2, rec2 = fn(keys, acts)
    for a, b in zip(jax.tree.leaves(rec), jax.tree.leaves(rec2), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    s0b, _, _ = fn(jax.random.split(jax.random.PRNGKey(7), B), acts)
    assert not np.allclose(s0.pipeline_state.goal_pos, s0b.pipeline_state.goal_pos)
    # Goals stay in their box around the home hand poses.
    off = np.asarray(s0.pipeline_state.goal_pos) - env._home_pos[None]
    assert np.all(np.abs(off) <= env.config.goal_pos_range + 1e-12)
    # Episodes of 3 steps: done at step 3, then a fresh episode (t = 0, a new goal).
    done = np.asarray(rec["done"])
    np.testing.assert_array_equal(done, np.array([[0, 0, 1, 0]] * B).T)
    np.testing.assert_array_equal(np.asarray(rec["steps"])[:, 0], [1, 2, 3, 1])
    np.testing.assert_array_equal(np.asarray(rec["t"])[:, 0], [1, 2, 0, 1])
    assert not np.allclose(rec["goal"][2], rec["goal"][1])
    np.testing.assert_array_equal(np.asarray(rec["goal"][1]),
                                  np.asarray(s0.pipeline_state.goal_pos))
    # Episode return = sum of the episode's rewards, restarted after done.
    r = np.asarray(rec["reward"])
    np.testing.assert_allclose(np.asarray(rec["ep_return"])[2], r[:3].sum(0), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(rec["ep_return"])[3], r[3], rtol=1e-12)
    # The observation carries the goal error: its position block is (g - p) / dist_ref.
    ps = s.pipeline_state
    nv = env.robot.nv
    e_p = (np.asarray(ps.goal_pos) - np.asarray(ps.hand_pos)).reshape(B, -1)
    np.testing.assert_allclose(np.asarray(s.obs)[:, 2 * nv:2 * nv + 6], e_p / env.config.dist_ref,
                               rtol=1e-10, atol=1e-12)
    # The robot moved (the controller acted) and stayed well-posed.
    assert np.max(np.abs(np.asarray(rec["qpos"][1]) - np.asarray(rec["qpos"][0]))) > 1e-5
    assert np.all(np.asarray(rec["metrics"]["fallback"]) == 0)


@pytest.mark.timeout(300)
def test_torque_limits_hold_for_random_and_extreme_actions(compiled):
    """Torque limits halved; random, saturated (±1 at max stiffness), out-of-range and
    non-finite actions: the controller's torque never exceeds a limit (max |τ|/limit ≤ 1), MuJoCo
    never has to clamp it (its actuator force equals the controller's torque), and the limits
    are actually reached — the test exercises the bound."""
    env, fn = compiled
    keys = jax.random.split(jax.random.PRNGKey(3), B)
    a_rand = _random_actions(env, 4)
    sign = jnp.sign(jax.random.normal(jax.random.PRNGKey(5), (K, B, env.action_size)))
    a_sat = sign.at[..., -env.n_hands:].set(1.0)  # ±1 offsets, stiffness at kp_max
    a_wild = (100.0 * a_rand).at[0, 0, 0].set(jnp.nan).at[1, 1, 3].set(jnp.inf)
    ratios = []
    for acts in (a_rand, a_sat, a_wild):
        _, s, rec = fn(keys, acts)
        m = {k: np.asarray(v) for k, v in rec["metrics"].items()}
        assert np.all(np.isfinite(np.asarray(rec["qpos"])))
        assert np.all(m["tau_ratio"] <= 1.0 + 1e-9), m["tau_ratio"].max()
        assert np.all(m["tau_clamp"] <= 1e-9), m["tau_clamp"].max()
        assert np.all(m["fallback"] == 0)
        assert np.all((m["kp"] >= env.config.kp_min - 1e-9) & (m["kp"] <= env.config.kp_max + 1e-9))
        ratios.append(m["tau_ratio"].max())
    assert max(ratios) > 0.99, ratios  # some joint was driven to its (halved) limit


@pytest.mark.offload
@pytest.mark.timeout(300)
def test_failed_step_reports_its_last_error_not_zero():
    """A step that ends non-finite (here a NaN velocity fed in) ends the episode with the
    penalty; its position / rotation error are the step start's (they used to read 0, perfect
    tracking) and it is no success."""
    rob = robot.load()
    ctrl = controller.paper_controller(rob, nullspace_joints=rob.dof_names)
    env = env_mod.ReachEnv(ctrl=ctrl, config=env_mod.ReachConfig(substeps=1, episode_length=3))
    s0 = env.reset(jax.random.PRNGKey(0))
    ps = s0.pipeline_state
    bad = s0.replace(pipeline_state=ps._replace(data=ps.data.replace(
        qvel=ps.data.qvel.at[3].set(jnp.nan))))
    s1 = jax.jit(env.step)(bad, jnp.zeros(env.action_size))
    assert float(s1.done) == 1.0 and float(s1.reward) == -env.config.fail_penalty
    e_p0 = np.asarray(ps.goal_pos) - np.asarray(ps.hand_pos)
    np.testing.assert_allclose(float(s1.metrics["pos_err"]),
                               np.mean(np.linalg.norm(e_p0, axis=-1)), rtol=1e-12)
    assert float(s1.metrics["pos_err"]) > 0 and float(s1.metrics["rot_err"]) >= 0
    assert float(s1.metrics["success"]) == 0.0


# ---------------------------------------------------------------------------------------------
# PPO (Brax) through scripts/train_rl.py


def _train_cmd(out, *extra):
    return [sys.executable, str(TRAIN), "--preset", "smoke", "--out", str(out), *extra]


@background.job("ppo_smoke")
def _ppo_smoke_runs(folder):
    """The smoke run, then a rerun of the finished run (in the background; see the test)."""
    if not HAS_BRAX:
        return None
    out = folder / "smoke"
    res = background.run(_train_cmd(out), capture_output=True, text=True, timeout=400,
                         env=_subprocess_env(), cwd=ROOT)
    if res.returncode != 0:
        return out, res, None
    res2 = background.run(_train_cmd(out), capture_output=True, text=True, timeout=200,
                          env=_subprocess_env(), cwd=ROOT)
    return out, res, res2


@needs_brax
@pytest.mark.background("ppo_smoke")
@pytest.mark.timeout(660)
def test_ppo_smoke_end_to_end(background_result):
    """The CI smoke preset: Brax's PPO on the HQP env, three chunks of two iterations; a rerun
    of the finished run only rewrites the outputs."""
    out, res, res2 = background_result
    assert res.returncode == 0, res.stderr[-4000:]
    s = json.loads((out / "summary.json").read_text())
    assert s["chunks"] == 3 and s["env_steps"] == 3 * 2 * 64
    assert s["env_steps_per_s"] > 0 and np.isfinite(s["first_return"])
    assert np.isfinite(s["last_return"]) and s["max_row_tau_ratio"] <= 1.0 + 1e-6
    rows = (out / "rewards.csv").read_text().strip().splitlines()
    assert len(rows) == 1 + 3
    for name in ("reward_curve.png", "params.npz", "progress.json", "config.json"):
        assert (out / name).exists(), name
    with np.load(out / "params.npz") as z:
        meta = json.loads(bytes(z["__meta__"]).decode())
        leaves = [z[k] for k in z.files if k.startswith("leaf_")]
    assert meta["obs_size"] == 54 and meta["action_size"] == 12
    assert all(np.all(np.isfinite(x)) for x in leaves if x.dtype.kind == "f")
    assert "chunk 3/3" in res.stderr
    # A rerun of a finished run only rewrites the outputs.
    assert res2.returncode == 0 and "already done" in res2.stderr, res2.stderr[-2000:]


def _load_train_module():
    spec = importlib.util.spec_from_file_location("train_rl_under_test", TRAIN)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


class _Killed(Exception):
    pass


def _is_float(x) -> bool:
    return np.issubdtype(np.asarray(x).dtype, np.floating)


@needs_brax
@pytest.mark.timeout(120)
def test_resume_logic_with_stand_in_trainer(tmp_path, monkeypatch):
    """train_rl's checkpoint / resume driven by a stand-in for ``ppo.train`` that calls the
    callbacks the way Brax does and is 'killed' after its first chunk: the rerun restores
    exactly the parameters saved after that chunk, asks for the remaining chunks only, keeps
    the finished rows, and ends with the parameters of the last chunk."""
    from brax.training.agents.ppo import train as ppo

    tr = _load_train_module()
    calls = []
    kill_after = {"n": 1}

    def fake_train(**kw):
        calls.append(kw)
        cfg = json.loads((out / "config.json").read_text())
        tmpl = tr.params_template(cfg, 54, 12)
        params = kw["restore_params"] if kw["restore_params"] is not None else tmpl
        kw["policy_params_fn"](0, None, params)
        for it in range(kw["num_evals"] - 1):
            params = jax.tree.map(lambda x: x + 1 if _is_float(x) else x, params)
            kw["progress_fn"](it, {"episode/sum_reward": -10.0 + it, "episode/length": 8.0,
                                   "episode/pos_err": 0.8, "episode/rot_err": 0.8,
                                   "episode/success": 0.0, "episode/tau_ratio": 4.0})
            kw["policy_params_fn"](it, None, params)
            kw["progress_fn"](it, {"training/sps": 123.0})
            if kill_after["n"] is not None and it + 1 >= kill_after["n"]:
                raise _Killed()
        return None, params, {}

    monkeypatch.setattr(ppo, "train", fake_train)
    out = tmp_path / "run"
    with pytest.raises(_Killed):
        tr.main(["--preset", "smoke", "--out", str(out)])
    prog1 = json.loads((out / "progress.json").read_text())
    assert prog1["chunks_done"] == 1 and len(prog1["rows"]) == 1
    saved, _ = checkpoint.load_tree(out / prog1["ckpt"], tr.params_template(
        json.loads((out / "config.json").read_text()), 54, 12))
    per_chunk = 2 * 8 * 4 * 2
    assert calls[0]["num_timesteps"] == 3 * per_chunk and calls[0]["num_evals"] == 4
    assert calls[0]["restore_params"] is None

    kill_after["n"] = None
    assert tr.main(["--preset", "smoke", "--out", str(out)]) == 0
    kw = calls[1]
    assert kw["num_timesteps"] == 2 * per_chunk and kw["num_evals"] == 3
    assert kw["seed"] == 1000
    for a, b in zip(jax.tree.leaves(kw["restore_params"]), jax.tree.leaves(saved), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    prog = json.loads((out / "progress.json").read_text())
    assert prog["chunks_done"] == 3 and prog["runs"] == 2
    assert prog["rows"][0] == prog1["rows"][0]
    assert [r["env_steps"] for r in prog["rows"]] == [per_chunk, 2 * per_chunk, 3 * per_chunk]
    assert prog["rows"][0]["pos_err_mm"] == pytest.approx(100.0)
    # Final params = the stand-in's after the third chunk: template + 3 on every float leaf.
    tmpl = tr.params_template(json.loads((out / "config.json").read_text()), 54, 12)
    final, meta = checkpoint.load_tree(out / "params.npz", tmpl)
    assert meta["chunk"] == 2
    for a, b in zip(jax.tree.leaves(final), jax.tree.leaves(tmpl), strict=True):
        if _is_float(b):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b) + 3)
    assert len(list((out / "ckpt").glob("params_*.npz"))) == 2
    s = json.loads((out / "summary.json").read_text())
    assert s["resumed_runs"] == 1 and s["first_return"] == -10.0
    # Another config in the same folder is refused.
    assert tr.main(["--preset", "smoke", "--out", str(out), "--seed", "5"]) == 2


@needs_brax
@pytest.mark.slow
@pytest.mark.timeout(900)
def test_ppo_kill_and_resume(tmp_path):
    """The real thing: SIGKILL the smoke run after its first chunk, rerun, it resumes from the
    checkpoint and finishes with the finished rows intact (two full compiles: slow)."""
    out = tmp_path / "kr"
    proc = subprocess.Popen(_train_cmd(out, "--sleep-after-chunk", "60"), env=_subprocess_env(),
                            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 600
        prog_path = out / "progress.json"
        while not (prog_path.exists() and json.loads(prog_path.read_text())["chunks_done"] >= 1):
            assert proc.poll() is None, "training exited before finishing a chunk"
            assert time.time() < deadline, "no chunk finished"
            time.sleep(0.5)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    before = json.loads(prog_path.read_text())
    assert before["chunks_done"] < 3 and not (out / "summary.json").exists()
    res = subprocess.run(_train_cmd(out), capture_output=True, text=True, timeout=600,
                         env=_subprocess_env(), cwd=ROOT)
    assert res.returncode == 0, res.stderr[-4000:]
    assert f"resuming after chunk {before['chunks_done']} of 3" in res.stderr
    after = json.loads(prog_path.read_text())
    assert after["chunks_done"] == 3
    assert after["rows"][: before["chunks_done"]] == before["rows"]
    assert json.loads((out / "summary.json").read_text())["resumed_runs"] == 1

