"""Check every Triton module that Pallas lowers, on a CPU-only machine.

Cross-platform lowering (``lower(lowering_platforms=("cuda",))``, ``jax.export``) runs Pallas's
Triton lowering but not MLIR's verifier, which the GPU's Triton parser runs: on an H100
(2026-12-15) ``qp_kernel`` and the fused active-set step lowered here and then failed with
"Failed to parse Triton module: 'arith.select' op failed to verify". The cause: Pallas's
``select_n`` lowering (``_bcast`` in ``jax/_src/pallas/triton/lowering.py``) gives a
weak-typed Python-scalar case of a 0-d ``where`` the other operand's type, the predicate's
``i1`` (``jnp.where(scalar_bool, 1.0, 0.0)``). :func:`verified` catches both the cause and its
effect here:

* every ``select_n`` lowered with a weak-typed case that is a Python scalar, not an IR value,
  is recorded (the verifier alone misses it when the ``i1`` value reaches no op that checks
  types: x64 on hid one so);
* every module is run through MLIR's verifier.

It uses Pallas's private lowering entries; tests that use it skip if those move.
"""
from __future__ import annotations

import contextlib

import pytest


@contextlib.contextmanager
def verified():
    """Within the block, every Triton module that Pallas lowers is checked (module docstring).

    Yields a list of problems, one message per weak-scalar select and per module the verifier
    rejects (empty: all good), with three attributes: ``lowered``, the number of modules
    lowered, ``kernels``, their kernel functions' source locations (``"kernel at FILE:LINE"``),
    and ``modules``, the modules themselves (``str()`` gives the MLIR text). Use
    as ``with verified() as errors: <lower>`` and assert both ``errors == []`` and
    ``errors.lowered`` (a block that lowered no Triton module would otherwise pass vacuously).
    """
    try:
        from jax import lax
        from jax._src.lib.mlir import ir
        from jax._src.pallas.triton import lowering
        from jax._src.pallas.triton import pallas_call_registration as reg

        orig_module = reg.lowering.lower_jaxpr_to_triton_module
        orig_select = lowering.triton_lowering_rules[lax.select_n_p]
    except (ImportError, AttributeError, KeyError):  # pragma: no cover - private API moved
        pytest.skip("Pallas's Triton lowering entries are not where this JAX had them")

    class Problems(list):
        lowered = 0
        kernels: list
        modules: list

    errors = Problems()
    errors.kernels, errors.modules = [], []

    def select_rule(ctx, pred, *cases):
        for v, aval in zip(cases, ctx.avals_in[1:]):
            if aval.weak_type and not isinstance(v, ir.Value):
                errors.append(f"select_n with a weak-typed scalar case {v!r} ({aval}): Pallas "
                              "types it as the predicate; use a typed constant")
        return orig_select(ctx, pred, *cases)

    def lower_and_verify(jaxpr, *args, **kwargs):
        result = orig_module(jaxpr, *args, **kwargs)
        errors.lowered += 1
        info = getattr(jaxpr, "debug_info", None)
        errors.kernels.append(str(getattr(info, "func_src_info", None)))
        errors.modules.append(result.module)
        try:
            if result.module.operation.verify() is False:
                errors.append("MLIR's verifier rejected a module")
        except Exception as e:  # noqa: BLE001 - the verifier's MLIRError
            errors.append(str(e))
        return result

    reg.lowering.lower_jaxpr_to_triton_module = lower_and_verify
    lowering.triton_lowering_rules[lax.select_n_p] = select_rule
    try:
        yield errors
    finally:
        reg.lowering.lower_jaxpr_to_triton_module = orig_module
        lowering.triton_lowering_rules[lax.select_n_p] = orig_select
