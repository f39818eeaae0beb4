"""Throughput of ``hqp_jax.env.ReachEnv`` per cascade configuration (how
``rl_gpu_h200_env_throughput.txt`` and ``rl_gpu_h100_env_throughput_s29.txt`` were made;
float32, jitted, compile timed apart).

Every env runs 0.4 s of simulated time (``400 / substeps`` policy steps) under the "oracle"
policy ``a = clip(goal error / action scale)`` read from the observation, so the printed
position error also compares the tracking quality of the configurations. ``compact`` is the
default cascade built with ``batch_axis=sim.BATCH_AXIS`` and stepped under a ``vmap`` of that
axis name (what :func:`hqp_jax.env.brax_wrap` does): the warm active set, with the interior
point only for the envs whose warm step failed.

    python docs/results/rl_gpu_probe.py [--runs compact:2048:20,fast:2048:20] [--seconds 0.4]
"""

import argparse
import time

import jax
import jax.numpy as jnp

from hqp_jax import cascade, controller, ipm, robot, sim
from hqp_jax import env as E

CONFIGS = {
    "default": {},
    "nowarm": dict(warm_active_set=False),
    "fast": dict(warm_active_set=False, qp=ipm.IPMSettings(iters=25, eps_abs=1e-4, eps_rel=1e-4)),
    "compact": dict(batch_axis=sim.BATCH_AXIS),
}
p = argparse.ArgumentParser()
p.add_argument("--runs", default="default:2048:20,nowarm:2048:20,fast:2048:20,fast:4096:20,"
               "fast:2048:10", help="comma-separated config:batch:substeps")
p.add_argument("--seconds", type=float, default=0.4, help="simulated time per env [s]")
a = p.parse_args()
print(jax.__version__, jax.devices())
rob = robot.load()
nv = rob.nv

for run in a.runs.split(","):
    name, B, sub = run.split(":")
    B, sub = int(B), int(sub)
    cfg = CONFIGS[name]
    ctrl = controller.Controller(rob, controller.paper_levels(rob, rob.dof_names),
                                 cascade.CascadeConfig(**cfg))
    env = E.ReachEnv(ctrl=ctrl, config=E.ReachConfig(substeps=sub))
    c = env.config
    n = max(1, round(a.seconds * 1000 / sub))
    vkw = dict(axis_name=sim.BATCH_AXIS) if "batch_axis" in cfg else {}

    def roll(keys, env=env, c=c, n=n, vkw=vkw):
        s = jax.vmap(env.reset, **vkw)(keys)

        def body(s, i):
            o = s.obs
            act = jnp.concatenate([o[:, 2 * nv:2 * nv + 6] * c.dist_ref / c.pos_scale,
                                   o[:, 2 * nv + 6:2 * nv + 12] / c.rot_scale], 1)
            s = jax.vmap(env.step, **vkw)(s, jnp.clip(act, -1, 1))
            m = s.metrics
            return s, (m["pos_err"].mean(), m["tau_ratio"].max(), m["qp_not_solved"].mean())

        return jax.lax.scan(body, s, jnp.arange(n))[1]

    keys = jax.random.split(jax.random.PRNGKey(0), B)
    t = time.time()
    f = jax.jit(roll).lower(keys).compile()
    tc = time.time() - t
    best = None
    for _ in range(2):
        t = time.time()
        pe, tr, ns = jax.block_until_ready(f(keys))
        best = min(best or 1e9, time.time() - t)
    print(f"{name} B={B} sub={sub}: compile {tc:.0f}s run {best:.2f}s (best of 2) -> "
          f"{B * n / best:.0f} policy steps/s, {B * n * sub / best:.3g} physics steps/s; pos_err "
          f"{1e3 * float(pe[0]):.0f}->{1e3 * float(pe[-1]):.1f} mm, max tau ratio "
          f"{float(tr.max()):.3f}, not_solved {float(ns.mean()):.2f}", flush=True)
