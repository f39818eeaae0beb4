"""Session 31 probe: ``scripts/bench_gpu.py`` with other Triton warp counts for the cascade's two
Pallas kernel families (the KKT sweep, ``hqp_jax.kkt._NUM_WARPS``; the Gram–Schmidt null space,
``hqp_jax.nullspace._num_warps``), to see whether those kernels are latency-bound at one env per
program. Usage (on a GPU)::

    python docs/results/probe_warps_s31.py --sweep-warps 2 --gs-warps 4 -- --batches 16384 ...

Everything after ``--`` goes to ``bench_gpu.py``'s ``main``. ``--gs-warps 0`` keeps the
package's rule (~32 values of the row block per thread).

The README's "every hand-over in two stages" row (3.63 × 10⁶ at 16 384 on an H100) was made
with this probe's former ``--stage-all`` option at c040bc5, which patched a hook of
``hqp_jax.cascade`` that only it used (``_two_stages``); both were removed once that
measurement had ruled the variant out.
"""

import argparse
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[2] / "scripts"))

import bench_gpu  # noqa: E402

from hqp_jax import kkt, nullspace  # noqa: E402


def main() -> int:
    argv = sys.argv[1:]
    rest = argv[argv.index("--") + 1:] if "--" in argv else []
    own = argv[:argv.index("--")] if "--" in argv else argv
    p = argparse.ArgumentParser()
    p.add_argument("--sweep-warps", type=int, default=kkt._NUM_WARPS)
    p.add_argument("--gs-warps", type=int, default=0)
    a = p.parse_args(own)
    kkt._NUM_WARPS = a.sweep_warps
    if a.gs_warps:
        nullspace._num_warps = lambda rows, cols: a.gs_warps
    print(f"probe: sweep warps {a.sweep_warps}, Gram-Schmidt warps "
          f"{a.gs_warps or 'default'}", flush=True)
    return bench_gpu.main(rest)


if __name__ == "__main__":
    raise SystemExit(main())
