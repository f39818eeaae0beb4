"""Run MLIR's verifier on every Triton module that Pallas lowers, on a CPU-only machine.

Cross-platform lowering (``lower(lowering_platforms=("cuda",))``, ``jax.export``) runs Pallas's
Triton lowering but not the verifier: a module with an ill-typed op lowers here and is refused
only on the GPU ("Failed to parse Triton module", seen on an H100, 2026-12-15, from a
``jnp.where(scalar_bool, 1.0, 0.0)``, whose weak-typed literals Pallas gives the predicate's
i1 type). :func:`verified` wraps the lowering so that such a module fails on this CPU instead.
It uses Pallas's private lowering entry; tests that use it skip if that moves.
"""
from __future__ import annotations

import contextlib

import pytest


@contextlib.contextmanager
def verified():
    """Within the block, every Triton module that Pallas lowers is run through MLIR's verifier.

    Yields a list of the verifier's messages, one per rejected module (empty: all accepted),
    whose ``lowered`` attribute counts the modules lowered. Use as ``with verified() as errors:
    <lower>`` and assert both ``errors == []`` and ``errors.lowered`` (a block that lowered no
    Triton module would otherwise pass vacuously)."""
    try:
        from jax._src.pallas.triton import pallas_call_registration as reg
    except ImportError:  # pragma: no cover - private API moved
        pytest.skip("Pallas's Triton lowering is not importable in this JAX")
    orig = reg.lowering.lower_jaxpr_to_triton_module

    class Errors(list):
        lowered = 0

    errors = Errors()

    def lower_and_verify(*args, **kwargs):
        result = orig(*args, **kwargs)
        errors.lowered += 1
        try:
            result.module.operation.verify()
        except Exception as e:  # noqa: BLE001 - the verifier's MLIRError
            errors.append(str(e))
        return result

    reg.lowering.lower_jaxpr_to_triton_module = lower_and_verify
    try:
        yield errors
    finally:
        reg.lowering.lower_jaxpr_to_triton_module = orig
