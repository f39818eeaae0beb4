"""Session 35: the CPU real-time controller with and without the levels below the paper's
full-rank level 2 (``CascadeConfig.skip_pinned`` True / False), both compiled in one process
and called alternately on the same inputs (the home state, the tracking reference at
t = i ms), pinned to CPU 1; the first 200 calls of each are dropped.

Usage: ``PYTHONPATH=. python docs/results/ab_skip_pinned_s35.py rhqp|hqp OUT.json``
"""

import json
import sys
import time

import numpy as np

from hqp_jax import realtime

realtime.pin_to_cpu(1)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from hqp_jax import controller, experiments  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_cpu_enable_async_dispatch", False)
STEPS, DROP = 4000, 200


def main(formulation: str, out_path: str) -> None:
    rb = experiments._robot()
    data = experiments._home_data(rb)
    rts = {}
    for skip in (True, False):
        ctrl = controller.paper_controller(rb, formulation, skip_pinned=skip)
        terms = jax.tree.map(lambda a: jnp.asarray(np.copy(a)),
                             realtime.dynamics.mujoco_terms(rb, data))
        ep = experiments._experiment_params(ctrl, terms, amplitude=0.1, angle=0.4)
        rts[skip] = realtime.RealtimeController(ctrl, ep, params_fn=experiments._params_fn(ctrl))
    ts = {True: [], False: []}
    taus = {True: [], False: []}
    for i in range(STEPS):
        for skip in ((True, False) if i % 2 else (False, True)):
            rt = rts[skip]
            x = rt.pack(data, t=i * 1e-3)
            t0 = time.perf_counter()
            taus[skip].append(rt.solve(x))
            ts[skip].append(time.perf_counter() - t0)
    out = {"formulation": formulation, "steps_each": STEPS, "dropped": DROP,
           "machine": "2-core AMD EPYC dev VM, pinned to CPU 1",
           "xla_flags": "--xla_cpu_multi_thread_eigen=false", "native": rts[True].native,
           "compile_s": {str(k): rt.compile_s for k, rt in rts.items()}}
    for skip in (True, False):
        a = np.asarray(ts[skip][DROP:]) * 1e6
        out[f"skip_pinned={skip}"] = {
            "avg_us": float(a.mean()), "p50_us": float(np.median(a)),
            "p99_us": float(np.percentile(a, 99)), "p999_us": float(np.percentile(a, 99.9)),
            "max_us": float(a.max())}
        print(skip, out[f"skip_pinned={skip}"])
    out["max_abs_dtau"] = float(np.max(np.abs(np.asarray(taus[True]) - np.asarray(taus[False]))))
    with open(out_path, "w") as f:
        json.dump(out, f, indent=1)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
