#!/usr/bin/env python
"""CPU single-instance timing of the 1 kHz loop: the paper's Table 1 / Figs. 6–7 side by side.

For every method of ``--methods`` (rhqp, hqp, osf) the paper's tracking experiment runs for
``--steps`` consecutive 1 kHz steps in C MuJoCo: both end-effectors follow the cubic-spline loop
of period ``--duration`` (4 s as in the paper, repeated for longer runs; kp = 100, kv = 5),
level 2 damps all joints (kvj = 10), then the torque regularization. The AOT-compiled cascade of
:class:`hqp_jax.realtime.RealtimeController` closes the loop (``data.ctrl =
robot.ctrl_from_tau(τ)``, ``mujoco.mj_step``). Per step, with ``time.perf_counter_ns`` and the
garbage collector off:

* **controller** — ``rt.solve(x)``: host→device copy of the packed state, the compiled cascade
  (its conditional-free first stage, and the full cascade too on the steps where a level's
  warm candidate was not certified: counted as ``n_full_stage``), the torque (and diagnostics)
  back to numpy;
* **full step** — ``rt.pack(data) + rt.solve(x)``: state in → C MuJoCo dynamics terms →
  cascade → torque out.

Each run is preceded by 50 untimed warm-up steps, after which the simulation is reset to the
``home`` keyframe and the warm start cleared. Compilation (``rt.compile_s``) is reported
separately and never timed in the loop.

**Reference solvers.** Every ``--ref-every`` steps of the rhqp loop the state is stored; after
the loop (so the loop's timings are not disturbed) the same rHQP and HQP cascades are solved
from Python with daqp, proxsuite (and osqp) through :func:`hqp_jax.reference.prepare`. The
cascade is reproduced in numpy as :func:`hqp_jax.cascade._hierarchy` builds it: level k solves

    min_z ½‖G_k (x_{k−1} + Z z) − c_k‖²   s.t.   lo ≤ C (x_{k−1} + Z z) ≤ hi,

with ``Z`` an orthonormal basis of the null space of the rows level k must keep (all higher task
rows and the bound rows frozen at a higher level: multiplier clearly non-zero and active), then
the torque regularization ``½ τᵀ W τ`` over what is left. rhqp: ``x = τ* = τ − h``
(``G_k = A_k M⁻¹``, rows ``τ̲ − h ≤ τ* ≤ τ̄ − h``, ``q̲̈ ≤ M⁻¹ τ* ≤ q̈̄``); hqp: ``x = (q̈, τ)``
(``G_k = [A_k 0]``, equality rows ``M q̈ − τ = −h``, the torque and q̈ boxes). Timed per state:
the whole reference cascade, Python included (null spaces, problem set-up, every level's solve)
— what a user calling a C solver from Python pays. The task rows ``(A_k, b_k)`` themselves come
from a jitted JAX function and are not timed. Reported: STATS per solver and formulation and the
relative torque difference ``max|Δτ| / max(1, max|τ|)`` to our cascade of the same formulation on
the same state (max, median).

Usage::

    python scripts/bench_cpu.py --json out/bench_cpu/bench_cpu.json               # 10 000 steps
    python scripts/bench_cpu.py --steps 300 --ref-every 50 --quiet-box            # quick check

Outputs (``--out``, default ``out/bench_cpu``): ``fig6_timeseries.png`` (controller time per
step, like the paper's Fig. 6) and ``fig7_histogram.png`` (distribution, like Fig. 7).
"""

from __future__ import annotations

import os

# One thread per XLA CPU op: the cascade's matrices are 15–30 wide, where Eigen's thread pool
# only adds hand-over latency (and jitter) on a 2-core box.
os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false")

import argparse  # noqa: E402
import functools  # noqa: E402
import gc  # noqa: E402
import json  # noqa: E402
import pathlib  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

# The paper's Table 1 (µs), its real-time CPU numbers for the same three controllers.
PAPER_TABLE1_US = {
    "rhqp": {"avg": 198.07, "max": 986.27, "min": 135.24},
    "hqp": {"avg": 482.73, "max": 1174.9, "min": 423.55},
    "osf": {"avg": 98.073, "max": 514.53, "min": 86.750},
}
WARMUP = 50
REF_FORMULATIONS = ("rhqp", "hqp")


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--steps", type=int, default=10000, help="timed 1 kHz steps per method")
    p.add_argument("--methods", default="rhqp,hqp,osf", help="comma-separated formulations")
    p.add_argument("--duration", type=float, default=4.0,
                   help="period of the tracking loop [s] (paper: 4 s; repeated for longer runs)")
    p.add_argument("--ref-every", type=int, default=10,
                   help="store every K-th rhqp state for the reference solvers (0: none)")
    p.add_argument("--ref-solvers", default="daqp,proxsuite,osqp",
                   help="comma-separated reference solvers (hqp_jax.reference.SOLVERS)")
    p.add_argument("--out", default="out/bench_cpu", help="directory of the figures")
    p.add_argument("--json", help="write the results here")
    p.add_argument("--cpu", type=int, default=None,
                   help="pin the process to this CPU before JAX starts (default: the highest "
                        "available, as a real-time loop runs; -1: no pinning)")
    p.add_argument("--active-set", choices=("auto", "native", "xla"), default="auto",
                   help="the levels' warm active-set kernel: hqp_jax.native's C++ one, the XLA "
                        "one, or auto (native where it builds: RealtimeController's default)")
    p.add_argument("--null-space", choices=("auto", "eigh", "gram_schmidt"), default="auto",
                   help="CascadeConfig.null_space (auto: the native Gram-Schmidt kernel with the "
                        "native active set, eigh without)")
    p.add_argument("--quiet-box", action="store_true",
                   help="state in the JSON that no other load ran (else: measured loadavg)")
    a = p.parse_args(argv)
    a.methods = [m.strip() for m in a.methods.split(",") if m.strip()]
    a.ref_solvers = [s.strip() for s in a.ref_solvers.split(",") if s.strip()]
    return a


def stats_us(ns) -> dict:
    """STATS of a sample of durations given in ns, in µs."""
    us = np.asarray(ns, np.float64) / 1e3
    return dict(avg_us=float(us.mean()), min_us=float(us.min()), max_us=float(us.max()),
                std_us=float(us.std()), p50_us=float(np.percentile(us, 50)),
                p99_us=float(np.percentile(us, 99)), p999_us=float(np.percentile(us, 99.9)),
                n=int(us.size))


def machine_info(quiet_box: bool) -> dict:
    import jax

    from hqp_jax.machine import cpu_model

    cpu = cpu_model()
    note = ("2-core dev box, other load absent" if quiet_box
            else f"loadavg (1, 5, 15 min) = {os.getloadavg()}")
    return {"cpu": cpu, "cores": os.cpu_count(), "note": note, "platform": platform.platform(),
            "python": platform.python_version(), "jax": jax.__version__,
            "xla_flags": os.environ.get("XLA_FLAGS", "")}


# ---------------------------------------------------------------------------------------------
# The timed loop


def run_method(meth: str, steps: int, ref_every: int, duration: float,
               native: bool | None = None, null_space: str = "auto") -> dict:
    """Warm up, reset, then time ``steps`` consecutive tracking steps of one formulation.

    Returns controller / full-step durations (ns), the tracking error and, for rhqp, the stored
    reference states ``(packed x, τ)`` every ``ref_every`` steps.
    """
    import jax
    import jax.numpy as jnp
    import mujoco

    from hqp_jax import dynamics, experiments, scenarios

    rb = experiments._robot()
    m = rb.model
    ctrl, rt = experiments._runner(meth, False, native, null_space)
    data = experiments._home_data(rb)
    terms0 = jax.tree.map(lambda a: jnp.asarray(np.copy(a)), dynamics.mujoco_terms(rb, data))
    # The experiment of experiments.tracking with the paper's 4 s loop, repeated periodically
    # (the loop starts and ends at the home pose) so that any --steps is the same motion.
    ep = experiments._experiment_params(ctrl, terms0, amplitude=0.1, angle=0.4,
                                        duration=duration)
    rt.set_params(ep)

    def reset():
        mujoco.mj_resetData(m, data)
        data.qpos[:] = rb.home
        mujoco.mj_forward(m, data)
        rt.reset()

    reset()
    for _ in range(WARMUP):  # untimed: first-call allocations, caches, branch predictors
        tau = rt.step(data, data.time % duration)
        data.ctrl[:] = rb.ctrl_from_tau(tau)
        mujoco.mj_step(m, data)
    reset()

    t_ctrl = np.zeros(steps, np.int64)
    t_full = np.zeros(steps, np.int64)
    ts = np.zeros(steps)
    ee = np.zeros((steps, rb.nf, 3))
    status = np.zeros(steps, np.int64)
    full_stage = np.zeros(steps, bool)
    refs = []
    ns = time.perf_counter_ns
    gc.collect()
    gc.disable()
    try:
        for k in range(steps):
            t0 = ns()
            x = rt.pack(data, data.time % duration)
            t1 = ns()
            tau = rt.solve(x)
            t2 = ns()
            t_ctrl[k] = t2 - t1
            t_full[k] = t2 - t0
            ts[k] = data.time % duration
            ee[k] = rt._buf.pos
            status[k] = rt.info.status
            full_stage[k] = rt.info.full_stage
            if ref_every and k % ref_every == 0:  # a copy of the packed input, nothing else
                refs.append((x.copy(), tau.copy()))
            data.ctrl[:] = rb.ctrl_from_tau(tau)
            mujoco.mj_step(m, data)
    finally:
        gc.enable()
    des = scenarios.reference_positions(ep.ref, ts)
    err = np.linalg.norm(ee - des, axis=-1)
    return dict(ctrl=ctrl, rt=rt, ep=ep, t_ctrl=t_ctrl, t_full=t_full, refs=refs,
                tracking_max_err_mm=float(1e3 * err.max()),
                tracking_rms_err_mm=float(1e3 * np.sqrt(np.mean(err ** 2))),
                n_status_not_ok=int(np.count_nonzero(status)),
                n_full_stage=int(np.count_nonzero(full_stage)))


# ---------------------------------------------------------------------------------------------
# Reference cascades in numpy (cascade._hierarchy with an exact solver per level)


@functools.cache
def _config():
    """The cascade's defaults, whose freezing and rank rules the reference follows (imported
    on first use: after main has pinned the CPU and configured JAX)."""
    from hqp_jax import cascade

    return cascade.CascadeConfig()


def null_basis(R: np.ndarray, n_x: int) -> np.ndarray:
    """Orthonormal basis (n_x, d) of the null space of the rows R (cascade._null_basis rule:
    rows normalized, eigenvalues of R̂ᵀR̂ ≤ rank_tol·max(1, λ_max) are free), free columns only."""
    if R.shape[0] == 0:
        return np.eye(n_x)
    nrm = np.linalg.norm(R, axis=1, keepdims=True)
    Rn = np.where(nrm > 0, R / np.where(nrm > 0, nrm, 1.0), 0.0)
    lam, V = np.linalg.eigh(Rn.T @ Rn)
    return V[:, lam <= _config().rank_tol * max(1.0, lam[-1])]


def frozen_rows(y, Cx, lo, hi, eq) -> np.ndarray:
    """cascade._frozen: active bound rows with a clearly non-zero multiplier (y > 0 upper)."""
    cfg = _config()
    thr = cfg.freeze_tol * (1.0 + np.max(np.where(eq, 0.0, np.abs(y)), initial=0.0))
    at_lo = (y < -thr) & (Cx - lo <= cfg.active_tol * (1.0 + np.abs(lo)))
    at_hi = (y > thr) & (hi - Cx <= cfg.active_tol * (1.0 + np.abs(hi)))
    return (at_lo | at_hi) & ~eq


def reference_cascade(form: str, M, h, rows, bounds, solver: str) -> tuple[np.ndarray, bool]:
    """τ of the strict-priority cascade with an exact QP solver per level; (τ, all solved).

    Args:
        form: "rhqp" (x = τ*, n) or "hqp" (x = (q̈, τ), 2n).
        M, h: (n, n), (n,) inertia and bias [SI].
        rows: per level (A_k (m_k, n), b_k (m_k,)) task rows ``A_k q̈ = b_k``.
        bounds: dict of tau_min, tau_max, qdd_min, qdd_max, reg_weight (n,) each.
        solver: a :data:`hqp_jax.reference.SOLVERS` name.
    """
    from hqp_jax import reference

    n = M.shape[0]
    eye, zero = np.eye(n), np.zeros((n, n))
    W = np.diag(bounds["reg_weight"])
    if form == "rhqp":
        Minv = np.linalg.inv(M)
        Minv = 0.5 * (Minv + Minv.T)
        n_x = n
        C = np.vstack([eye, Minv])
        lo = np.concatenate([bounds["tau_min"] - h, bounds["qdd_min"]])
        hi = np.concatenate([bounds["tau_max"] - h, bounds["qdd_max"]])
        eq = np.zeros(2 * n, bool)
        tasks = [(A @ Minv, b) for A, b in rows]
        reg_P, reg_q = W, W @ h  # ½(τ* + h)ᵀW(τ* + h)
        tau_of = lambda x: x + h  # noqa: E731
    else:
        n_x = 2 * n
        C = np.block([[M, -eye], [zero, eye], [eye, zero]])
        lo = np.concatenate([-h, bounds["tau_min"], bounds["qdd_min"]])
        hi = np.concatenate([-h, bounds["tau_max"], bounds["qdd_max"]])
        eq = np.zeros(3 * n, bool)
        eq[:n] = True
        tasks = [(np.hstack([A, np.zeros_like(A)]), b) for A, b in rows]
        reg_P, reg_q = np.block([[zero, zero], [zero, W]]), np.zeros(2 * n)
        tau_of = lambda x: x[n:]  # noqa: E731
    x = np.zeros(n_x)
    pins: list[np.ndarray] = []
    ok = True
    levels = [(G.T @ G, -G.T @ c, G) for G, c in tasks] + [(reg_P, reg_q, None)]
    for P, q, G in levels:
        Z = null_basis(np.vstack(pins) if pins else np.zeros((0, n_x)), n_x)
        if Z.shape[1] == 0:  # nothing left to choose (e.g. after full-rank joint damping)
            break
        Pz = Z.T @ P @ Z
        qz = Z.T @ (P @ x + q)
        Cx0 = C @ x
        z, y, st = reference.prepare(0.5 * (Pz + Pz.T), qz, C @ Z, lo - Cx0, hi - Cx0,
                                     solver)()
        ok &= "solved" in st.lower() and "inaccurate" not in st.lower()
        x = x + Z @ z
        if G is not None:
            fr = frozen_rows(y, C @ x, lo, hi, eq)
            pins += [G, C[fr]]
    return tau_of(x), bool(ok)


def run_references(res: dict, solvers, hqp_rt=None) -> dict:
    """Time the numpy reference cascades on the stored rhqp states; compare torques."""
    import jax

    from hqp_jax import dynamics, experiments

    ctrl, rt, ep = res["ctrl"], res["rt"], res["ep"]
    pfn = experiments._params_fn(ctrl)

    @jax.jit
    def rows_bounds(terms, ep, t):
        prm = pfn(ep, t)
        return [(r.A, r.b) for r in ctrl.rows(terms, prm)], prm.bounds

    out = {s: {f: [] for f in REF_FORMULATIONS} for s in solvers}
    diffs = {s: {f: [] for f in REF_FORMULATIONS} for s in solvers}
    ok = {s: {f: 0 for f in REF_FORMULATIONS} for s in solvers}
    o, shp = rt._offsets, rt._shapes  # the packed layout: Terms fields, then t
    for x_packed, tau_rhqp in res["refs"]:
        terms = dynamics.Terms(*(x_packed[o[i]:o[i + 1]].reshape(shp[i]) for i in range(9)))
        rows, b = rows_bounds(terms, ep, float(x_packed[-1]))
        rows = [(np.asarray(A), np.asarray(bb)) for A, bb in rows]
        bd = {k: np.asarray(getattr(b, k)) for k in
              ("tau_min", "tau_max", "qdd_min", "qdd_max", "reg_weight")}
        ours = {"rhqp": tau_rhqp}
        if hqp_rt is not None:  # our hqp cascade on the same state (its warm start is reset)
            ours["hqp"] = hqp_rt.solve(x_packed)
        M, h = np.asarray(terms.M), np.asarray(terms.h)
        for s in solvers:
            for f in REF_FORMULATIONS:
                gc.disable()
                t0 = time.perf_counter_ns()
                tau, solved = reference_cascade(f, M, h, rows, bd, s)
                t1 = time.perf_counter_ns()
                gc.enable()
                out[s][f].append(t1 - t0)
                ok[s][f] += solved
                mine = ours.get(f, tau_rhqp)
                diffs[s][f].append(float(np.max(np.abs(tau - mine)) /
                                         max(1.0, np.max(np.abs(mine)))))
    if hqp_rt is not None:
        hqp_rt.reset()
    rep = {}
    for s in solvers:
        rep[s] = {}
        all_d = []
        for f in REF_FORMULATIONS:
            d = np.asarray(diffs[s][f])
            all_d.append(d)
            rep[s][f] = stats_us(out[s][f]) if out[s][f] else {}
            rep[s][f].update(max_rel_diff=float(d.max()) if d.size else None,
                             median_rel_diff=float(np.median(d)) if d.size else None,
                             n_solved=ok[s][f], compared_to=f if f in ours else "rhqp")
        d = np.concatenate(all_d) if all_d else np.zeros(0)
        rep[s]["max_rel_diff"] = float(d.max()) if d.size else None
        rep[s]["median_rel_diff"] = float(np.median(d)) if d.size else None
    return rep


# ---------------------------------------------------------------------------------------------
# Figures and table


def plot(results: dict, out: pathlib.Path) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    colors = {"rhqp": "tab:blue", "hqp": "tab:red", "osf": "tab:green"}
    fig, ax = plt.subplots(figsize=(9, 4))
    for meth, r in results.items():
        us = r["t_ctrl"] / 1e3
        ax.plot(np.arange(us.size), us, lw=0.6, color=colors.get(meth), label=meth)
    ax.set_yscale("log")
    ax.set_xlabel("control step (1 kHz)")
    ax.set_ylabel("controller time [µs]")
    ax.set_title("Controller time per step (cf. paper Fig. 6)")
    ax.legend()
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    p6 = out / "fig6_timeseries.png"
    fig.savefig(p6, dpi=150)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(7, 4))
    all_us = np.concatenate([r["t_ctrl"] / 1e3 for r in results.values()])
    bins = np.geomspace(max(all_us.min() * 0.9, 1e-3), all_us.max() * 1.1, 80)
    for meth, r in results.items():
        ax.hist(r["t_ctrl"] / 1e3, bins=bins, alpha=0.55, color=colors.get(meth), label=meth)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("controller time [µs]")
    ax.set_ylabel("steps")
    ax.set_title("Distribution of controller times (cf. paper Fig. 7)")
    ax.legend()
    fig.tight_layout()
    p7 = out / "fig7_histogram.png"
    fig.savefig(p7, dpi=150)
    plt.close(fig)
    return [str(p6), str(p7)]


def table(report: dict) -> str:
    lines = [
        "controller = rt.solve (cascade + copies); full = pack (C MuJoCo terms) + solve; µs",
        f"{'method':6} | {'ctrl avg':>8} {'p50':>7} {'p99':>7} {'p99.9':>7} {'max':>8} | "
        f"{'full avg':>8} {'p50':>7} {'p99.9':>7} {'max':>8} | {'compile s':>9} | "
        f"{'paper avg':>9} {'min':>7} {'max':>8}",
    ]
    for meth in ("rhqp", "hqp", "osf"):
        if meth not in report:
            continue
        c, f = report[meth]["controller"], report[meth]["full_step"]
        pp = PAPER_TABLE1_US[meth]
        lines.append(
            f"{meth:6} | {c['avg_us']:8.1f} {c['p50_us']:7.1f} {c['p99_us']:7.1f} "
            f"{c['p999_us']:7.1f} {c['max_us']:8.1f} | {f['avg_us']:8.1f} {f['p50_us']:7.1f} "
            f"{f['p999_us']:7.1f} {f['max_us']:8.1f} | {report[meth]['compile_s']:9.1f} | "
            f"{pp['avg']:9.1f} {pp['min']:7.1f} {pp['max']:8.1f}")
    stages = [f"{m} {report[m]['n_full_stage']}" for m in ("rhqp", "hqp", "osf") if m in report]
    lines.append("steps that also ran the full cascade (a level's warm candidate not certified): "
                 + ", ".join(stages))
    kern = [f"{m} {'native' if report[m].get('native_active_set') else 'xla'}"
            for m in ("rhqp", "hqp", "osf") if m in report]
    lines.append("warm active-set kernel: " + ", ".join(kern))
    ref = report.get("reference", {})
    if ref:
        lines.append("reference cascades from Python (all levels), µs; rel. Δτ vs ours:")
        lines.append(f"{'solver':9} {'form':5} | {'avg':>8} {'p50':>8} {'p99':>8} {'max':>8} | "
                     f"{'max Δτ':>9} {'median Δτ':>9} | solved")
        for s, rs in ref.items():
            for f in REF_FORMULATIONS:
                r = rs[f]
                if "avg_us" not in r:
                    continue
                lines.append(
                    f"{s:9} {f:5} | {r['avg_us']:8.1f} {r['p50_us']:8.1f} {r['p99_us']:8.1f} "
                    f"{r['max_us']:8.1f} | {r['max_rel_diff']:9.2e} {r['median_rel_diff']:9.2e}"
                    f" | {r['n_solved']}/{r['n']}")
    if "ratio_hqp_over_rhqp" in report:
        r = report["ratio_hqp_over_rhqp"]
        lines.append(f"hqp / rhqp controller time: p50 {r['p50']:.2f}, avg {r['avg']:.2f} "
                     f"(paper avg {482.73 / 198.07:.2f})")
    return "\n".join(lines)


def main(argv=None) -> int:
    a = parse_args(argv)
    from hqp_jax import realtime

    pinned = None if a.cpu == -1 else realtime.pin_to_cpu(a.cpu)
    import jax

    jax.config.update("jax_enable_x64", True)
    if "jax_cpu_enable_async_dispatch" in jax.config.values:
        # Synchronous dispatch: the compiled call returns when the torque is ready, so
        # rt.solve measures the computation, not just its enqueueing.
        jax.config.update("jax_cpu_enable_async_dispatch", False)

    report: dict = {"machine": {**machine_info(a.quiet_box), "pinned_cpu": pinned},
                    "args": {"steps": a.steps, "methods": a.methods, "ref_every": a.ref_every,
                             "duration_s": a.duration, "active_set": a.active_set,
                             "null_space": a.null_space,
                             "ref_solvers": a.ref_solvers, "warmup": WARMUP}}
    results = {}
    for meth in a.methods:
        print(f"[bench_cpu] {meth}: compiling + {a.steps} steps ...", flush=True)
        native = {"auto": None, "native": True, "xla": False}[a.active_set]
        r = run_method(meth, a.steps, a.ref_every if meth == "rhqp" else 0, a.duration, native,
                       a.null_space)
        results[meth] = r
        report[meth] = {"controller": stats_us(r["t_ctrl"]), "full_step": stats_us(r["t_full"]),
                        "compile_s": float(r["rt"].compile_s),
                        "tracking_max_err_mm": r["tracking_max_err_mm"],
                        "tracking_rms_err_mm": r["tracking_rms_err_mm"],
                        "n_status_not_ok": r["n_status_not_ok"],
                        "n_full_stage": r["n_full_stage"],
                        "native_active_set": bool(r["rt"].native)}
    if "rhqp" in results and results["rhqp"]["refs"] and a.ref_solvers:
        print(f"[bench_cpu] reference cascades on {len(results['rhqp']['refs'])} states ...",
              flush=True)
        hqp_rt = results["hqp"]["rt"] if "hqp" in results else None
        report["reference"] = run_references(results["rhqp"], a.ref_solvers, hqp_rt)
    report["paper_table1_us"] = PAPER_TABLE1_US
    if "rhqp" in report and "hqp" in report:
        c_r, c_h = report["rhqp"]["controller"], report["hqp"]["controller"]
        report["ratio_hqp_over_rhqp"] = {"p50": c_h["p50_us"] / c_r["p50_us"],
                                         "avg": c_h["avg_us"] / c_r["avg_us"]}
    report["figures"] = plot(results, pathlib.Path(a.out))
    print(table(report))
    if a.json:
        pathlib.Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        pathlib.Path(a.json).write_text(json.dumps(report, indent=2))
        print(f"[bench_cpu] wrote {a.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
