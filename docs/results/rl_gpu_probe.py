"""Throughput of ``hqp_jax.env.ReachEnv`` per cascade configuration (how
``rl_gpu_h200_env_throughput.txt`` was made; float32, jitted, compile timed apart).

Every env runs 0.4 s of simulated time (``400 / substeps`` policy steps) under the "oracle"
policy ``a = clip(goal error / action scale)`` read from the observation, so the printed
position error also compares the tracking quality of the configurations.

    python docs/results/rl_gpu_probe.py
"""

import time

import jax
import jax.numpy as jnp

from hqp_jax import cascade, controller, ipm, robot
from hqp_jax import env as E

print(jax.__version__, jax.devices())
rob = robot.load()
nv = rob.nv
CONFIGS = {
    "default": {},
    "nowarm": dict(warm_active_set=False),
    "fast": dict(warm_active_set=False, qp=ipm.IPMSettings(iters=25, eps_abs=1e-4, eps_rel=1e-4)),
}
RUNS = [("default", 2048, 20), ("nowarm", 2048, 20), ("fast", 2048, 20), ("fast", 4096, 20),
        ("fast", 2048, 10)]

for name, B, sub in RUNS:
    ctrl = controller.Controller(rob, controller.paper_levels(rob, rob.dof_names),
                                 cascade.CascadeConfig(**CONFIGS[name]))
    env = E.ReachEnv(ctrl=ctrl, config=E.ReachConfig(substeps=sub))
    c = env.config
    n = 400 // sub

    def roll(keys, env=env, c=c, n=n):
        s = jax.vmap(env.reset)(keys)

        def body(s, i):
            o = s.obs
            a = jnp.concatenate([o[:, 2 * nv:2 * nv + 6] * c.dist_ref / c.pos_scale,
                                 o[:, 2 * nv + 6:2 * nv + 12] / c.rot_scale], 1)
            s = jax.vmap(env.step)(s, jnp.clip(a, -1, 1))
            m = s.metrics
            return s, (m["pos_err"].mean(), m["tau_ratio"].max(), m["qp_not_solved"].mean())

        return jax.lax.scan(body, s, jnp.arange(n))[1]

    keys = jax.random.split(jax.random.PRNGKey(0), B)
    t = time.time()
    f = jax.jit(roll).lower(keys).compile()
    tc = time.time() - t
    t = time.time()
    pe, tr, ns = jax.block_until_ready(f(keys))
    tr_ = time.time() - t
    print(f"{name} B={B} sub={sub}: compile {tc:.0f}s run {tr_:.2f}s -> {B * n / tr_:.0f} policy "
          f"steps/s, {B * n * sub / tr_:.3g} physics steps/s; pos_err {1e3 * float(pe[0]):.0f}->"
          f"{1e3 * float(pe[-1]):.1f} mm, max tau ratio {float(tr.max()):.3f}, not_solved "
          f"{float(ns.mean()):.2f}", flush=True)
