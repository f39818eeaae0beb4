"""Session 23 probe: what the MJX part of a controlled step costs, without the controller.

``bench_gpu.py``'s traces put MJX's smooth stages and step at ~255 ns per env-step inside the
controlled rollout (H200, 16 384 envs), against ~90 ns for a whole physics-only step. This
times four rollouts of the same states and length (``--batch`` envs, ``--steps`` steps, best of
``--repeats`` after a compile), each a gravity-compensating torque ``τ = qfrc_bias``:

* ``physics``: ``mjx.step`` on the whole ``mjx.Data`` (``bench_gpu.py``'s physics baseline);
* ``split``: ``sim.smooth`` then ``sim.finish_step`` (the controlled rollout's split of the
  step around the controller), whole-``Data`` carry;
* ``split_state``: the same, carrying only ``sim._SimState`` (qpos, qvel, act, warm start, time)
  and rebuilding the ``Data`` from a template each step, as ``sim.rollout`` does;
* ``split_terms``: ``split_state`` plus the controller's dynamics terms
  (``dynamics.terms_from_mjx_data``: Jacobians, J̇q̇, dense M) feeding the torque.

    python docs/results/probe_split_s23.py --batch 16384 --steps 100      # on a GPU
"""

import argparse
import pathlib
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[2]))

from hqp_jax import controller, dynamics, sim  # noqa: E402
from hqp_jax import robot as robot_mod  # noqa: E402


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--repeats", type=int, default=2)
    a = p.parse_args()
    robot = robot_mod.load()
    mx = dynamics.put_model(robot)
    ctrl = controller.paper_controller(robot)
    inputs = sim.random_inputs(robot, a.batch, seed=0)
    qpos0 = jnp.asarray(inputs.qpos0, mx.opt.timestep.dtype)
    d0 = mjx.make_data(mx)

    def gravity(d):
        return sim.ctrl_from_tau(ctrl, d.qfrc_bias)

    def with_terms(d):
        t = dynamics.terms_from_mjx_data(robot, mx, d)
        keep = 1e-30 * (jnp.sum(t.J) + jnp.sum(t.Jdqd) + jnp.sum(t.M) + jnp.sum(t.rot))
        return sim.ctrl_from_tau(ctrl, t.h + keep)

    def physics(q):
        def body(d, _):
            return mjx.step(mx, d.replace(ctrl=gravity(d))), None
        return jax.lax.scan(body, d0.replace(qpos=q), None, length=a.steps)[0].qpos

    def split(q):
        def body(d, _):
            d_s = sim.smooth(mx, d)
            return sim.finish_step(mx, d_s.replace(ctrl=gravity(d_s))), None
        return jax.lax.scan(body, d0.replace(qpos=q), None, length=a.steps)[0].qpos

    def split_state(q, policy=gravity):
        def body(s, _):
            d_s = sim.smooth(mx, s.into(d0))
            return sim._SimState.of(sim.finish_step(mx, d_s.replace(ctrl=policy(d_s)))), None
        s0 = sim._SimState.of(d0.replace(qpos=q))
        return jax.lax.scan(body, s0, None, length=a.steps)[0].qpos

    variants = {"physics": physics, "split": split, "split_state": split_state,
                "split_terms": lambda q: split_state(q, with_terms)}
    print(f"[probe_split] {jax.devices()[0].device_kind}, batch {a.batch}, {a.steps} steps, "
          f"{qpos0.dtype}", flush=True)
    for name, fn in variants.items():
        f = jax.jit(jax.vmap(fn))
        t0 = time.perf_counter()
        compiled = f.lower(qpos0).compile()
        comp = time.perf_counter() - t0
        jax.block_until_ready(compiled(qpos0))
        best = np.inf
        for _ in range(a.repeats):
            t0 = time.perf_counter()
            out = jax.block_until_ready(compiled(qpos0))
            best = min(best, time.perf_counter() - t0)
        rate = a.batch * a.steps / best
        print(f"{name:12s} compile {comp:6.1f} s  {rate:.3e} env-steps/s  "
              f"{1e9 / rate:7.1f} ns/env-step  finite {bool(np.all(np.isfinite(out)))}",
              flush=True)


if __name__ == "__main__":
    main()
