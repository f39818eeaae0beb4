"""Sharded batched rollouts equal the single-device run (2 host CPU devices, subprocess);
the host-loop chunk mode equals the on-device lax.map chunks.

The main test process has already imported jax with one CPU device, so the check runs in a
fresh interpreter with ``XLA_FLAGS=--xla_force_host_platform_device_count=2`` set before jax is
imported. Controller: ``osf`` (closed form, the cheapest to compile — the property under test is
the batch split over devices, not the solver). Oracle: the same batch on one device in chunks
of the per-device size (bit-identical), and in one piece (rtol 1e-9: XLA:CPU's vectorized code
depends on the batch shape, so round-off differs in the last bits). The subprocess is a
background job (tests/background.py).
"""

import os
import pathlib
import re
import sys
import textwrap

import background
import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent

SCRIPT = textwrap.dedent(
    """
    import jax
    jax.config.update("jax_enable_x64", True)
    import numpy as np
    from hqp_jax import controller, dynamics, sim
    from hqp_jax import robot as robot_mod

    devs = jax.devices()
    assert len(devs) == 2, devs
    robot = robot_mod.load()
    mx = dynamics.put_model(robot)
    ctrl = controller.paper_controller(robot, "osf")
    ref = sim.home_tracking(ctrl, mx)
    inputs = sim.random_inputs(robot, 4, seed=1, kp=[100.0, 50.0, 200.0, 80.0])
    traces = ("qpos", "tau", "ee_err")
    # 1 device, chunks of 2 envs = the per-device work of the 2-device run, same shapes
    one = sim.batched_rollout(ctrl, mx, inputs, 20, traces=traces, ref=ref, devices=devs[:1],
                              chunk=2)
    two = sim.batched_rollout(ctrl, mx, inputs, 20, traces=traces, ref=ref, devices=devs)
    # 1 device, all 4 envs in one vmap: XLA:CPU vectorizes a batch of 4 differently from one
    # of 2, so this agrees to round-off only (rtol 1e-9), not bit for bit
    whole = sim.batched_rollout(ctrl, mx, inputs, 20, traces=traces, ref=ref, devices=devs[:1])
    for a, b in zip(jax.tree.leaves(whole), jax.tree.leaves(two)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-9, atol=1e-12)
    # the 2-device result really is split over both devices
    shards = jax.tree.leaves(two)[0].sharding.device_set
    assert len(shards) == 2, shards
    for (path, a), b in zip(jax.tree_util.tree_leaves_with_path(one), jax.tree.leaves(two)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b),
                                      err_msg=jax.tree_util.keystr(path))
        assert np.all(np.isfinite(np.asarray(a, dtype=float)))
    # an odd batch (padded to a multiple of the device count) matches the first 3 envs
    odd = jax.tree.map(lambda x: x[:3], inputs)
    b3 = sim.batched_rollout(ctrl, mx, odd, 20, traces=traces, ref=ref, devices=devs)
    for a, b in zip(jax.tree.leaves(one), jax.tree.leaves(b3)):
        assert b.shape[0] == 3
        np.testing.assert_array_equal(np.asarray(a)[:3], np.asarray(b))
    # mode="loop" (host loop over chunks of 2, one compiled function) equals the lax.map run
    loop = sim.batched_rollout(ctrl, mx, inputs, 20, traces=traces, ref=ref, devices=devs[:1],
                               chunk=2, mode="loop")
    for a, b in zip(jax.tree.leaves(one), jax.tree.leaves(loop)):
        assert isinstance(b, np.ndarray)
        np.testing.assert_array_equal(np.asarray(a), b)
    print("SHARDING_OK")
    """
)


@background.job("sharding")
def _sharding_run(folder):
    env = dict(os.environ)
    # XLA:CPU's default (MLIR) fusion emitters, not the classic ones tests/conftest.py picks
    # for compile time: the bitwise comparison is of the configuration users run (with the
    # classic emitters the half-batch and full-batch programs differ by 1e-17, round-off).
    flags = re.sub(r"--xla_cpu_use_fusion_emitters(=\S*)?", "", env.get("XLA_FLAGS", ""))
    env["XLA_FLAGS"] = (flags + " --xla_cpu_use_fusion_emitters=true"
                        " --xla_force_host_platform_device_count=2").strip()
    env["JAX_PLATFORMS"] = "cpu"
    return background.run([sys.executable, "-c", SCRIPT], env=env, cwd=ROOT,
                          capture_output=True, text=True, timeout=380)


@pytest.mark.background("sharding")
@pytest.mark.timeout(900)
def test_two_device_sharding_matches_single_device(background_result):
    res = background_result
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    assert "SHARDING_OK" in res.stdout
