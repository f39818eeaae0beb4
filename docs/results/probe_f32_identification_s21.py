"""Session-21 probe behind the README's float32 level-1 bullets (not part of the suite).

On the corpus's level-1 kinds (rhqp_level1, hqp_level1; rounding costs them nothing), for every
problem the float32 interior point misses by > 1e-3 against the exact solution of the
float32-rounded problem: was its polish certified, does the same solver in float64 on the same
rounded data get within 1e-6, and does a float32 active_set_solve given the *exact* active set
certify and get within 1e-3?

    python docs/results/probe_f32_identification_s21.py        # ~3 min on one core
"""

import collections
import pathlib
import sys

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[2] / "scripts"))
import bench_qp as bq  # noqa: E402

from hqp_jax import ipm  # noqa: E402
from hqp_jax import qp as Q  # noqa: E402

probs = [p for p in bq.corpus_problems(500, 0, None) if p["kind"] in ("rhqp_level1", "hqp_level1")]
bq.add_references(probs, np.float32)
dev = jax.devices("cpu")[0]
solve = jax.jit(lambda qp: ipm.solve(qp, ipm.IPMSettings()))
asolve = jax.jit(lambda qp, lo, up: Q.active_set_solve(qp, lo, up))
tally = collections.Counter()
for p in probs:
    r, xs = p["_rounded"], p["_xref_rounded"]
    qp32 = bq._to_qp(p, np.float32, dev)
    s32 = solve(qp32)
    e32 = bq.rel_error(r, np.asarray(s32.x, np.float64), xs)
    tally["problems"] += 1
    if e32 <= 1e-3:
        continue
    tally["misses"] += 1
    tally["misses reporting SOLVED"] += int(s32.status) == Q.SOLVED
    s64 = solve(bq._to_qp(r, np.float64, dev))
    tally["misses the float64 solver gets within 1e-6"] += (
        bq.rel_error(r, np.asarray(s64.x), xs) <= 1e-6)
    if bool(s32.polished):
        tally["misses with a certified polish"] += 1
        continue
    tally["misses without a certified polish"] += 1
    Ax = r["A"] @ xs
    sc = 1e-7 * max(1.0, np.max(np.abs(Ax)))
    lo = (np.abs(Ax - r["l"]) <= sc) | (r["l"] == r["u"])
    up = (np.abs(Ax - r["u"]) <= sc) & ~lo
    xp, _, cert = asolve(qp32, jnp.asarray(lo), jnp.asarray(up))
    if bool(cert):
        tally["  of which the exact active set certifies in float32"] += 1
        tally["  of which that answer is within 1e-3"] += (
            bq.rel_error(r, np.asarray(xp, np.float64), xs) <= 1e-3)
for k, v in tally.items():
    print(f"{v:5d}  {k}")
