"""Session-22 probe behind the README's float32 stopping-rule bullet (not part of the suite).

On the corpus's level-1 kinds (rhqp_level1, hqp_level1: 210 QPs; rounding costs them nothing),
the float32 interior point + polish for several ``IPMSettings.tol_float32`` (the residual and
gap at which its state freezes; 1e-6 was the fixed rule before session 22): how many land
within 1e-3 of daqp's solution of the original problem ("orig") and of the float32-rounded
problem ("rounded"), and how many polishes were certified.

    python docs/results/probe_f32_tol_s22.py        # ~1 min on one core
"""

import collections
import pathlib
import sys

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[2] / "scripts"))
import bench_qp as bq  # noqa: E402

from hqp_jax import ipm  # noqa: E402

probs = [p for p in bq.corpus_problems(500, 0, None) if p["kind"] in ("rhqp_level1", "hqp_level1")]
bq.add_references(probs, np.float32)
dev = jax.devices("cpu")[0]
qps = [bq._to_qp(p, np.float32, dev) for p in probs]
for tol, iters in ((1e-6, 50), (1e-7, 50), (1e-8, 50), (1e-10, 50), (1e-8, 30), (1e-8, 80)):
    st = ipm.IPMSettings(tol_float32=tol, iters=iters)
    solve = jax.jit(lambda qp, st=st: ipm.solve(qp, st))
    c = collections.Counter()
    for p, qp in zip(probs, qps, strict=True):
        s = solve(qp)
        x = np.asarray(s.x, np.float64)
        c["orig"] += bq.rel_error(p, x, p["_xref"]) <= 1e-3
        c["rounded"] += bq.rel_error(p["_rounded"], x, p["_xref_rounded"]) <= 1e-3
        c["polished"] += bool(s.polished)
        c["non-finite"] += not np.all(np.isfinite(x))
    print(f"tol_float32 {tol:g}, {iters} iterations, {len(probs)} QPs: " +
          ", ".join(f"{k} {v}" for k, v in c.items()), flush=True)
