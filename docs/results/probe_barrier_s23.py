"""Session 23 probe: ``scripts/bench_gpu.py`` with optimization barriers around the dynamics terms.

The rollout's profile attributes a fused kernel to the scope of its root instruction, so the
MJX smooth stages (``hqp.smooth``) and the controller's dynamics terms (``hqp.terms``: frame
Jacobians, J̇q̇, the dense M) fused together land in one scope. This wrapper puts
``jax.lax.optimization_barrier`` on the terms' input (the smooth stages' data) and output, so
no fusion crosses them, then runs ``bench_gpu.py`` with the given arguments (``--trace DIR``
prints the kernel time by scope). The barriers change no value; they may change the speed
(less fusion), which the same run's figure shows.

    python docs/results/probe_barrier_s23.py --batches 16384 --steps 100 --trace /tmp/t
"""

import pathlib
import runpy
import sys

import jax

ROOT = pathlib.Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from hqp_jax import sim  # noqa: E402

_terms = sim.terms_from_mjx_data


def _fenced_terms(robot, mx, d):
    return jax.lax.optimization_barrier(_terms(robot, mx, jax.lax.optimization_barrier(d)))


sim.terms_from_mjx_data = _fenced_terms
sys.argv = [str(ROOT / "scripts" / "bench_gpu.py")] + sys.argv[1:]
runpy.run_path(sys.argv[0], run_name="__main__")
