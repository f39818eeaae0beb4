"""Session 36: the CPU real-time controller's fallback step with the interior point's early stop
(``ipm.solve(stop_when_done=True)``, what the cascade's fast path uses) and with the fixed 50
Newton steps (the same controller compiled while ``cascade.ipm.solve`` ignored the flag), both
compiled in one process and called alternately, pinned to CPU 1.

Each controller is fed two states in turn (home, and home + N(0, 0.3²) on every joint, both at
rest), torque limits at 0.3× the model's, the paper's gains holding the home pose: every call's
warm active set is the other state's, its certificate fails, and the full stage (with the
interior point on the failed levels) runs. The first 100 calls of each are dropped.

Usage: ``PYTHONPATH=. python docs/results/ab_ipm_early_stop_s36.py rhqp|hqp OUT.json``
"""

import json
import sys
import time

import numpy as np

from hqp_jax import realtime

realtime.pin_to_cpu(1)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402

from hqp_jax import cascade, controller, dynamics, robot  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_cpu_enable_async_dispatch", False)
STEPS, DROP = 2000, 100


def main(formulation: str, out_path: str) -> None:
    rb0 = robot.load()
    rb = robot.load(tau_min=0.3 * rb0.tau_min, tau_max=0.3 * rb0.tau_max)
    datas = []
    for seed in (None, 0):
        d = mujoco.MjData(rb.model)
        d.qpos[:] = rb.home if seed is None else np.clip(
            rb.home + np.random.default_rng(seed).normal(scale=0.3, size=rb.model.nq),
            rb.model.jnt_range[:, 0], rb.model.jnt_range[:, 1])
        mujoco.mj_forward(rb.model, d)
        datas.append(d)
    ctrl = controller.paper_controller(rb, formulation)
    terms = jax.tree.map(lambda a: jnp.asarray(np.copy(a)), dynamics.mujoco_terms(rb, datas[0]))
    params = ctrl.default_params(terms)
    orig = cascade.ipm.solve
    rts = {"early": realtime.RealtimeController(ctrl, params)}
    cascade.ipm.solve = lambda *a, stop_when_done=False, **k: orig(*a, **k)
    try:
        rts["fixed"] = realtime.RealtimeController(ctrl, params)
    finally:
        cascade.ipm.solve = orig
    ts = {k: [] for k in rts}
    taus = {k: [] for k in rts}
    full = {k: 0 for k in rts}
    for i in range(STEPS):
        for k in (("early", "fixed") if i % 2 else ("fixed", "early")):
            rt = rts[k]
            x = rt.pack(datas[i % 2], t=0.0)
            t0 = time.perf_counter()
            taus[k].append(rt.solve(x))
            ts[k].append(time.perf_counter() - t0)
            full[k] += bool(rt.info.full_stage) and i >= DROP
    out = {"formulation": formulation, "steps_each": STEPS, "dropped": DROP,
           "machine": "2-core AMD EPYC dev VM, pinned to CPU 1",
           "xla_flags": "--xla_cpu_multi_thread_eigen=false", "native": rts["early"].native,
           "compile_s": {k: rt.compile_s for k, rt in rts.items()}}
    for k in rts:
        a = np.asarray(ts[k][DROP:]) * 1e6
        out[k] = {"full_stage_frac": full[k] / (STEPS - DROP), "avg_us": float(a.mean()),
                  "p50_us": float(np.median(a)), "p99_us": float(np.percentile(a, 99)),
                  "p999_us": float(np.percentile(a, 99.9)), "max_us": float(a.max())}
        print(k, out[k])
    out["max_abs_dtau"] = float(np.max(np.abs(np.asarray(taus["early"])
                                              - np.asarray(taus["fixed"]))))
    print("max |dtau|", out["max_abs_dtau"])
    with open(out_path, "w") as f:
        json.dump(out, f, indent=1)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
