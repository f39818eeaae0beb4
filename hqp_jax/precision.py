"""Full float32 matrix products on GPUs: the controller's linear algebra never runs in TF32.

On NVIDIA GPUs since Ampere, XLA computes a float32 ``dot`` at JAX's default precision in TF32
(10-bit mantissa, relative error ~5e-4). The cascade cannot work at that accuracy: its rank
decisions, active-set certificates (1e-4 in float32) and the hand-over between priority levels
need the full 24-bit mantissa. Measured on an H200 (float32, 16 384 envs,
``scripts/profile_step.py``): with TF32 the warm active set almost never certified, so the
compacted cascade cost as much as the interior point in every env (76.7 vs 77.7 ms per batched
step); with full float32 products 13.1 ms, and the controlled rollout ran 7× faster.

Every public entry point of the controller math (and every custom-derivative rule, whose
backward pass is traced later, outside the caller's context) is wrapped by :func:`highest`.
On the CPU and in float64 this changes nothing.
"""

from __future__ import annotations

import functools

import jax


def highest(fn):
    """Decorator: trace ``fn`` under ``jax.default_matmul_precision("highest")``."""

    @functools.wraps(fn)
    def wrapped(*args, **kwargs):
        with jax.default_matmul_precision("highest"):
            return fn(*args, **kwargs)

    return wrapped
