"""Gradient-based gain tuning: rollout losses differentiated through the cascade and MJX.

The loss of one env is the mean over T control steps of a per-step cost (:func:`tracking_cost`),

    ℓ(θ) = (1/T) Σ_k  w_p Σ_f ‖p_f,k − p_f,k^d‖² [mm²]  +  w_r Σ_f ‖log(R_f,k^d R_f,kᵀ)‖² [rad²]
                     +  w_τ (1/n) Σ_i (τ_i,k / τ̂_i)²,          τ̂_i = max(|τ̲_i|, |τ̄_i|),

where the trajectory ``(q_k, q̇_k)`` comes from MJX physics with ``τ_k`` from the strict-priority
cascade at every step (:func:`hqp_jax.sim.rollout`), so ``∂ℓ/∂θ`` flows through both: through
the physics (MJX is differentiable), through the task rows (J, J̇q̇, M, h depend on q) and
through every QP of the cascade (the interior point's implicit KKT derivative or its unrolled
iterations, the active-set fast path's KKT solve, the null-space hand-over's basis).

θ may be anything the rollout reads: gains (:func:`log_gains`, one scalar per gain or per task
and row), the reference (``scenarios.Tracking`` waypoints), the body masses (a payload).

Memory. Reverse mode through ``lax.scan`` keeps every step's residuals. ``remat=True`` (the
default here) wraps each step in ``jax.checkpoint``: only the scan carry (state, warm start,
~200 numbers per env) is stored per step and each step is recomputed in the backward pass, so
memory is ∝ T · (carry) and does not depend on the solvers' iteration counts — use it for long
rollouts and big batches. ``remat=False`` stores everything (faster for short rollouts). The
solver's gradient mode is a separate choice: ``ipm.IPMSettings(grad="implicit")`` (one KKT
solve per QP in the backward pass; right where the QP solution is unique and strictly
complementary, i.e. almost everywhere along a rollout) or ``"unrolled"`` (the derivative of
exactly the iterations computed; its backward pass costs ∝ the iterations). With the default
``warm_active_set=True`` most steps take the active-set fast path, whose derivative is the KKT
derivative of the identified active set — the implicit one.

All gains are positive, so tuning works on their logarithms (:class:`GainBox` projects them
back into a box after each optimizer step).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from hqp_jax import scenarios, sim
from hqp_jax.controller import Controller
from hqp_jax.math import orientation_error


class LossWeights(NamedTuple):
    """Weights of :func:`tracking_cost` (traced: changing them never recompiles).

    Attributes:
        pos: per mm² of squared frame position error, summed over frames.
        rot: per rad² of squared orientation error, summed over frames.
        effort: per unit of the mean squared normalized torque ``(τ_i / τ̂_i)²``.
    """

    pos: float | jax.Array = 1.0
    rot: float | jax.Array = 0.0
    effort: float | jax.Array = 0.0


DEFAULT_WEIGHTS = LossWeights()


def tracking_cost(ctrl: Controller, weights: LossWeights = DEFAULT_WEIGHTS) -> Callable:
    """The per-step cost ``Step -> ()`` of the module docstring, for :func:`sim.rollout`."""
    robot = ctrl.robot
    scale = np.maximum(np.abs(robot.tau_min), np.abs(robot.tau_max))
    scale = np.where(np.isfinite(scale) & (scale > 0), scale, 1.0)

    def cost(step: sim.Step) -> jax.Array:
        dp = 1e3 * (step.terms.pos - step.pos_des)  # (nf, 3) [mm]
        c = weights.pos * jnp.sum(dp * dp)
        rot_err = jax.vmap(orientation_error)(step.rot_des, step.terms.rot)  # (nf, 3)
        c = c + weights.rot * jnp.sum(rot_err * rot_err)
        u = step.tau / jnp.asarray(scale, step.tau.dtype)
        return c + weights.effort * jnp.mean(u * u)

    return cost


def rollout_loss(
    ctrl: Controller,
    mx: mjx.Model,
    inputs: sim.EnvInputs,
    steps: int,
    ref: scenarios.Tracking | None = None,
    weights: LossWeights = DEFAULT_WEIGHTS,
    remat: bool = True,
) -> tuple[jax.Array, sim.Metrics]:
    """``(ℓ, metrics)`` of one env (:func:`sim.env_rollout` with :func:`tracking_cost`).

    Differentiate with ``jax.grad(..., has_aux=True)`` w.r.t. any float leaf of ``inputs``
    (gains ``kp, kv, kvj`` or a full ``gains`` pytree, ``qpos0``, the reference, ``body_mass``)
    — vmap it for a batch (:func:`batch_loss`).
    """
    out = sim.env_rollout(ctrl, differentiable(mx), inputs, steps, ref=ref,
                          cost=tracking_cost(ctrl, weights), remat=remat)
    return out.cost, out.metrics


def differentiable(mx: mjx.Model) -> mjx.Model:
    """``mx`` with one constraint-solver iteration (``opt.iterations = 1``).

    MJX's constraint solver (joint limits here) iterates in a ``lax.while_loop``, which reverse
    mode cannot differentiate; with one iteration MJX takes a single Newton step instead (its
    own branch, no loop). Where no constraint is active (the tracking tasks stay inside the
    joint ranges) the step is the same; near a limit one Newton step of MuJoCo's convex
    constraint problem is already close (measured difference: see ``tests/test_tuning.py``).
    :func:`rollout_loss` applies it, so gradients always work.
    """
    return mx.replace(opt=mx.opt.replace(iterations=1))


def batch_loss(
    ctrl: Controller,
    mx: mjx.Model,
    inputs: sim.EnvInputs,
    steps: int,
    ref: scenarios.Tracking | None = None,
    weights: LossWeights = DEFAULT_WEIGHTS,
    remat: bool = True,
) -> tuple[jax.Array, sim.Metrics]:
    """Mean of :func:`rollout_loss` over a batch (leading axis B of ``inputs``); metrics per
    env. Every env is independent, so ``∂(mean)/∂θ_shared`` is the mean of the envs'. One env
    that diverges makes the mean (and its gradient) non-finite: ``scripts/tune_gains.py``
    then skips the step rather than update θ from the other envs alone."""
    losses, metrics = jax.vmap(
        lambda e: rollout_loss(ctrl, mx, e, steps, ref, weights, remat),
        axis_name=sim.BATCH_AXIS)(inputs)
    return jnp.mean(losses), metrics


class GainBox(NamedTuple):
    """Box of the positive gains ``(kp, kv, kvj)`` (the sweep's ranges by default)."""

    kp: tuple[float, float] = (10.0, 1000.0)
    kv: tuple[float, float] = (1.0, 60.0)
    kvj: tuple[float, float] = (0.5, 50.0)

    def project(self, log_g: jax.Array) -> jax.Array:
        """``log(kp, kv, kvj)`` (3,) or (..., 3) clipped into the box (in log space)."""
        lo = jnp.log(jnp.asarray([self.kp[0], self.kv[0], self.kvj[0]], log_g.dtype))
        hi = jnp.log(jnp.asarray([self.kp[1], self.kv[1], self.kvj[1]], log_g.dtype))
        return jnp.clip(log_g, lo, hi)


def log_gains(kp: float, kv: float, kvj: float, dtype=None) -> jax.Array:
    """The (3,) log-parameters ``log(kp, kv, kvj)`` of :func:`with_log_gains`."""
    return jnp.log(jnp.asarray([kp, kv, kvj], dtype))


def with_log_gains(inputs: sim.EnvInputs, log_g: jax.Array) -> sim.EnvInputs:
    """``inputs`` (one env or a batch) with the shared gains ``exp(log_g) = (kp, kv, kvj)``."""
    g = jnp.exp(log_g)
    shape = jnp.shape(inputs.kp)
    b = lambda x: jnp.broadcast_to(x.astype(jnp.asarray(inputs.kp).dtype), shape)
    return inputs._replace(kp=b(g[0]), kv=b(g[1]), kvj=b(g[2]))


def random_references(
    ctrl: Controller,
    mx: mjx.Model,
    qpos: jax.Array,
    amplitude: jax.Array,
    angle: jax.Array,
    duration: float = 4.0,
) -> scenarios.Tracking:
    """A batch of the paper's tracking loops (``scenarios.tracking``), one per row of ``qpos``
    (B, nq), starting at the frames' poses there, with per-env ``amplitude`` (B,) [m] and
    ``angle`` (B,) [rad] (a randomized task set for training and held-out evaluation)."""
    return _references(ctrl, float(duration), mx, qpos, amplitude, angle)


@functools.partial(jax.jit, static_argnums=(0, 1))
def _references(ctrl, duration, mx, qpos, amplitude, angle):
    def one(q, amp, ang):
        d = mjx.make_data(mx)
        terms = sim.terms_from_mjx_data(ctrl.robot, mx, sim.smooth(mx, d.replace(qpos=q)))
        return scenarios.tracking(terms.pos, terms.rot, duration=duration, amplitude=amp,
                                  angle=ang)

    return jax.vmap(one)(qpos, amplitude, angle)


def task_set(
    ctrl: Controller,
    mx: mjx.Model,
    n: int,
    seed: int,
    qpos_noise: float = 0.05,
    amplitude: tuple[float, float] = (0.05, 0.15),
    angle: tuple[float, float] = (0.2, 0.6),
    duration: float = 4.0,
    gains: tuple[float, float, float] = (100.0, 5.0, 10.0),
) -> sim.EnvInputs:
    """``n`` randomized tracking envs (seeded numpy): initial poses home ± ``qpos_noise``, loop
    size uniform in ``amplitude`` [m], rotation uniform in ``angle`` [rad]; the reference is in
    ``EnvInputs.ref`` (per env). Gains ``(kp, kv, kvj)`` are placeholders to be replaced."""
    base = sim.random_inputs(ctrl.robot, n, seed=seed, qpos_noise=qpos_noise, kp=gains[0],
                             kv=gains[1], kvj=gains[2])
    rng = np.random.default_rng([seed, 7])
    dtype = base.qpos0.dtype
    amp = jnp.asarray(rng.uniform(*amplitude, size=n), dtype)
    ang = jnp.asarray(rng.uniform(*angle, size=n), dtype)
    ref = random_references(ctrl, mx, base.qpos0, amp, ang, duration)
    return base._replace(ref=ref)
