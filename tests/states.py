"""Helpers of the batched cascade tests: random robot states (C MuJoCo terms stacked along a
batch axis) and the cascade vmapped over them under the named env axis."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from hqp_jax import cascade, controller, dynamics, sim
from hqp_jax import robot as robot_mod


def random_terms(robot, rng: np.random.Generator, n: int, scale: float = 0.3):
    """``n`` states around ``robot.home`` (positions N(0, scale²) clipped to the joint ranges,
    velocities N(0, scale²)), their :class:`hqp_jax.dynamics.Terms` stacked (leading axis n)."""
    m = robot.model
    d = mujoco.MjData(m)
    out = []
    for _ in range(n):
        d.qpos[:] = np.clip(robot.home + rng.normal(scale=scale, size=m.nq), m.jnt_range[:, 0],
                            m.jnt_range[:, 1])
        d.qvel[:] = rng.normal(scale=scale, size=m.nv)
        out.append(jax.tree.map(np.copy, dynamics.mujoco_terms(robot, d)))
    return jax.tree.map(lambda *a: jnp.asarray(np.stack(a)), *out)


def tight_limit_problem(n_envs: int, seed: int = 7, limit_scale: float = 0.3):
    """``(robot, problem, rows)``: ``n_envs`` :func:`random_terms` states of the bundled robot
    under :func:`hqp_jax.controller.paper_controller`'s two levels, its torque limits scaled by
    ``limit_scale`` (0.3×: bounds are held, and from a cold start the empty warm active set
    fails, so the fallback runs). ``problem = (terms, levels, bounds)`` and ``rows`` (each
    level's row count) are what :func:`batched_runner` takes."""
    rob = robot_mod.load()
    terms = random_terms(rob, np.random.default_rng(seed), n_envs)
    ctrl = controller.paper_controller(rob)
    params = jax.vmap(lambda t: ctrl.default_params(t))(terms)
    bounds = params.bounds._replace(tau_min=limit_scale * params.bounds.tau_min,
                                    tau_max=limit_scale * params.bounds.tau_max)
    levels = tuple(jax.vmap(ctrl.rows)(terms, params))
    return rob, (terms, levels, bounds), [lv.A.shape[1] for lv in levels]


def batched_solve(cfg: cascade.CascadeConfig):
    """``cascade.solve`` vmapped over the env axis, named ``sim.BATCH_AXIS`` (what the batched
    rollouts bind): ``f(terms, levels, bounds, state=None) -> (tau, info, state)``."""
    return jax.vmap(lambda t, lv, b, s=None: cascade.solve(cfg, t, lv, b, s),
                    axis_name=sim.BATCH_AXIS)


def batched_runner(cfg: cascade.CascadeConfig, nv: int, rows, n_envs: int, steps: int = 2,
                   jit=jax.jit):
    """``run(problem) -> [(tau, info, state)] * steps`` for ``problem = (terms, levels,
    bounds)`` of ``n_envs`` envs: a cold step from ``cascade.init_state(cfg, nv, rows)``, then
    warm ones from each step's state, through one jitted :func:`batched_solve`, so every
    problem of the same shapes (the same test's cases differ only in values) shares one
    compile (``jit``: how; e.g. :func:`default_emitters_jit`). Blocks until the results, and
    every callback inside, are ready."""
    f = jit(batched_solve(cfg))

    def run(problem):
        state = jax.vmap(lambda _: cascade.init_state(cfg, nv, rows))(jnp.arange(n_envs))
        outs = []
        for _ in range(steps):
            tau, info, state = f(*problem, state)
            outs.append((tau, info, state))
        return jax.block_until_ready(outs)

    return run


# XLA's default CPU fusion emitters. The suite's flags (tests/conftest.py: LLVM -O0 with the
# classic emitters) can round two programs that do the same arithmetic differently, e.g. the
# interior point's early-stopping while loop and its fixed-count loop (either flag alone does
# not): tests that compare two programs bit for bit compile them with this.
XLA_DEFAULT_EMITTERS = {"xla_cpu_use_fusion_emitters": True}


def default_emitters_jit(fn):
    """``fn`` jitted and compiled with :data:`XLA_DEFAULT_EMITTERS`, once per argument shapes
    and dtypes (traced like ``jax.jit``: once per new signature)."""
    cache = {}

    def run(*args):
        key = tuple((jnp.shape(x), jnp.result_type(x)) for x in jax.tree.leaves(args))
        key = (jax.tree.structure(args), key)
        if key not in cache:
            cache[key] = jax.jit(fn).lower(*args).compile(XLA_DEFAULT_EMITTERS)
        return cache[key](*args)

    return run
