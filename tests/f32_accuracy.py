"""Run as a script (no x64): the float32 cascade vs the float64 one on random states; prints
one JSON line (``*_gs``: the float32 cascade with the GPU's Gram–Schmidt null spaces). Used by
tests/test_cascade.py::test_float32_matches_float64."""

import json

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from hqp_jax import controller, dynamics, robot

rb = robot.load()
m = rb.model
d = mujoco.MjData(m)
rng = np.random.default_rng(0)
ctrl = controller.paper_controller(rb)
f32 = jax.jit(ctrl.control)
f32_gs = jax.jit(controller.paper_controller(rb, null_space="gram_schmidt").control)
with jax.enable_x64(True):
    f64 = jax.jit(ctrl.control)
errs, same_free, status32 = [], [], []
errs_gs, same_free_gs, status_gs = [], [], []
for _ in range(20):
    d.qpos[:] = np.clip(rb.home + rng.normal(scale=0.3, size=m.nq), m.jnt_range[:, 0],
                        m.jnt_range[:, 1])
    d.qvel[:] = rng.normal(scale=0.5, size=m.nv)
    t = jax.tree.map(np.copy, dynamics.mujoco_terms(rb, d))
    with jax.enable_x64(True):
        t64 = jax.tree.map(lambda x: jnp.asarray(x, jnp.float64), t)
        p64 = ctrl.default_params(t64)
        tg = p64.targets[0][0]._replace(pos=p64.targets[0][0].pos + 0.02)
        p64 = p64._replace(targets=((tg, p64.targets[0][1]),) + p64.targets[1:])
        s64 = jax.tree.map(lambda x: jnp.asarray(x, jnp.float64), ctrl.init_state())
        tau64, info64, _ = f64(t64, p64, s64)
        tau64 = np.asarray(tau64)
        free64 = [int(lv.n_free) for lv in info64.levels]
    t32 = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), t)
    p32 = jax.tree.map(lambda x: jnp.asarray(np.asarray(x), jnp.float32), p64)
    tau32, info32, _ = f32(t32, p32, ctrl.init_state())
    assert tau32.dtype == jnp.float32
    errs.append(float(np.max(np.abs(np.asarray(tau32) - tau64)) / np.max(np.abs(tau64))))
    same_free.append(free64 == [int(lv.n_free) for lv in info32.levels])
    status32.append(int(info32.status))
    tau_gs, info_gs, _ = f32_gs(t32, p32, ctrl.init_state())
    errs_gs.append(float(np.max(np.abs(np.asarray(tau_gs) - tau64)) / np.max(np.abs(tau64))))
    same_free_gs.append(free64 == [int(lv.n_free) for lv in info_gs.levels])
    status_gs.append(int(info_gs.status))
print(json.dumps(dict(max_rel_err=max(errs), median_rel_err=float(np.median(errs)),
                      same_null_space=all(same_free), status=status32,
                      max_rel_err_gs=max(errs_gs), same_null_space_gs=all(same_free_gs),
                      status_gs=status_gs)))
