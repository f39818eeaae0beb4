#!/usr/bin/env python
"""Latency, accuracy, iteration budget and batched throughput of ``hqp_jax.qp.solve``.

Three measurements, all in one process on one device (``--device cpu|gpu``):

1. **Single-problem latency** per problem kind (``--source corpus``: the kinds of
   :mod:`hqp_jax.qp_corpus`; ``--source cascade``: the reduced QPs the paper controller really
   solves, recorded per cascade level; ``both``). ``solve`` is compiled once per shape with
   ``jax.jit(...).lower(...).compile()`` (compile time reported separately, never timed), warmed
   up, then called ``--n-solves`` times in total (spread over the kinds), each call timed with
   ``time.perf_counter`` around ``solve(...)`` + ``block_until_ready``; median / p99 / max in µs.
   Side by side, from Python on the same problems: proxsuite, daqp, clarabel, osqp through
   :func:`hqp_jax.reference.prepare` (only the solve is timed; eps 1e-10). Accuracy of ours
   against the reference: fraction within 1e-6 relative error and the median relative error.
2. **Iteration budget** per kind: the smallest ADMM budget in ``--sweep`` at which >= 90 % and
   >= 99 % of the kind's problems are within 1e-6 and 1e-9 relative error (with the polish of the
   chosen settings). ``solve(iters=k)`` equals ``solve(iters=1, warm=x_{k-1})`` where ``x_{k-1}``
   is the ADMM state after k - 1 iterations (the ADMM state is exactly (x, z, y); the scaling
   round trip only rounds), so the sweep advances one vmapped ``iterate`` and finishes every
   budget with one polish solve: 3 compilations per shape instead of one per budget.
3. **Batched throughput** (problems/s and µs per problem) for ``--batches`` (default 1, 16, 256,
   4096, 65536): a Python loop over a jitted ``vmap`` of fixed chunk size on device-resident
   chunks; stops after the first size that takes longer than ``--batch-limit`` s or runs out of
   memory.

Relative error against the reference solution ``x*`` (numpy, float64):
``e = |x - x*|_inf / max(1, |x*|_inf)`` when P is positive definite (unique solution); for a
singular P (the cascade's reduced levels, whose minimizer is not unique) the quantities every
minimizer shares are compared instead, ``max(|P x - P x*|_inf / max(1, |P x*|_inf),
|f(x) - f*| / max(1, |f*|))``; in both cases the bound violation
``max(l - A x, A x - u, 0)_inf / max(1, |A x*|_inf)`` is included (max). The reference is daqp;
where daqp does not report success (it needs P positive definite) proxsuite is used, and the
output says how many problems that was.

Problems of one kind with different shapes (the ``random`` kind) are padded to the kind's
largest shape with :func:`hqp_jax.qp_corpus.pad` (solution unchanged; timed at the padded size;
the reference solvers get the unpadded problem).

    python scripts/bench_qp.py --quick                          # CPU smoke run (< 3 min)
    python scripts/bench_qp.py --json out/bench_qp_cpu.json     # full CPU run
    python scripts/bench_qp.py --device gpu --dtype float32 --json out/bench_qp_gpu.json
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import functools
import importlib.metadata
import json
import math
import os
import platform
import sys
import time

import numpy as np

REF_SOLVERS = ("proxsuite", "daqp", "clarabel", "osqp")
TOLS = (1e-6, 1e-9)
SHARES = (0.90, 0.99)


# --------------------------------------------------------------------------------------------
# CLI


def _ints(s: str) -> list[int]:
    return [int(v) for v in str(s).split(",") if v.strip()]


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--source", default="both", choices=("corpus", "cascade", "both"))
    p.add_argument("--kinds", default=None,
                   help="comma-separated corpus kinds (default all feasible kinds; --quick: "
                        "rhqp_level1)")
    p.add_argument("--n-problems", type=int, default=None,
                   help="corpus size (default 360; --quick 24)")
    p.add_argument("--cascade-states", type=int, default=None,
                   help="random robot states per formulation for --source cascade "
                        "(default 40; --quick 6)")
    p.add_argument("--formulations", default="rhqp,hqp",
                   help="cascade formulations to record (comma-separated)")
    p.add_argument("--n-solves", type=int, default=None,
                   help="timed single solves in total, spread over the kinds "
                        "(default 10000; --quick 500)")
    p.add_argument("--iters", type=int, default=50, help="ADMM iterations (ADMMSettings.iters)")
    p.add_argument("--rho", type=float, default=0.1, help="ADMMSettings.rho")
    p.add_argument("--ruiz", type=int, default=10, help="ADMMSettings.ruiz_iters")
    p.add_argument("--polish-rounds", type=int, default=3, help="ADMMSettings.polish_rounds")
    p.add_argument("--polish-iters", type=int, default=4, help="ADMMSettings.polish_iters")
    p.add_argument("--no-polish", action="store_true", help="ADMMSettings.polish = False")
    p.add_argument("--unroll", type=int, default=1, help="ADMMSettings.unroll")
    p.add_argument("--solver", default="admm", choices=("admm", "native", "kernel", "ipm"),
                   help="hqp_jax.qp (ADMM), hqp_jax.native (the same ADMM as one C++ kernel, "
                        "CPU), hqp_jax.qp_kernel (the same ADMM as one Pallas kernel, GPU; "
                        "its plain-JAX form elsewhere) or hqp_jax.ipm (interior point)")
    p.add_argument("--num-warps", type=int, default=1,
                   help="Triton warps per QP of --solver kernel")
    p.add_argument("--no-early-stop", dest="early_stop", action="store_false",
                   help="--solver kernel with the fixed polish rounds (early_stop=False) "
                        "instead of its default per-QP early stops (hqp_jax.qp_kernel)")
    p.add_argument("--ipm-iters", type=int, default=50, help="IPMSettings.iters")
    p.add_argument("--ipm-polish-corrections", type=int, default=None,
                   help="IPMSettings.polish_corrections (default: the settings' default)")
    p.add_argument("--ipm-no-polish", action="store_true",
                   help="IPMSettings.polish = False (default: the active-set polish on)")
    p.add_argument("--sweep", default="25,50,100,200,400,800",
                   help="ADMM budgets of the iteration sweep (comma-separated)")
    p.add_argument("--batches", default=None,
                   help="batch sizes (default 1,16,256,4096,65536; --quick 1,16,256,4096)")
    p.add_argument("--batch-kinds", default=None,
                   help="kinds measured batched (default: the first cascade level 1 kind and "
                        "the first corpus kind; --quick: only the first of these)")
    p.add_argument("--chunk", type=int, default=None,
                   help="problems per vmapped call (default 4096 cpu, 65536 gpu)")
    p.add_argument("--batch-limit", type=float, default=20.0,
                   help="stop after the first batch size whose run takes longer [s]")
    p.add_argument("--refs", default=",".join(REF_SOLVERS),
                   help="reference solvers timed side by side ('' for none)")
    p.add_argument("--device", default="cpu", choices=("cpu", "gpu"))
    p.add_argument("--dtype", default="float64", choices=("float64", "float32"))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--skip-sweep", action="store_true")
    p.add_argument("--skip-batch", action="store_true")
    p.add_argument("--quick", action="store_true", help="short run (CPU smoke test, < 3 min)")
    p.add_argument("--json", help="write all results here")
    a = p.parse_args(argv)
    if a.kinds is None and a.quick:
        a.kinds = "rhqp_level1"
    a.kinds = None if a.kinds is None else [k for k in a.kinds.split(",") if k.strip()]
    a.n_problems = a.n_problems or (24 if a.quick else 360)
    a.cascade_states = a.cascade_states or (6 if a.quick else 40)
    a.n_solves = a.n_solves or (500 if a.quick else 10_000)
    a.sweep = sorted(set(_ints(a.sweep)))
    if a.batches is None:
        a.batches = "1,16,256,4096" if a.quick else "1,16,256,4096,65536"
    a.batches = _ints(a.batches)
    a.formulations = [f for f in a.formulations.split(",") if f.strip()]
    a.refs = [r for r in a.refs.split(",") if r.strip()]
    for r in a.refs:
        if r not in REF_SOLVERS:
            p.error(f"unknown reference solver {r!r}; choose from {REF_SOLVERS}")
    if a.chunk is None:
        a.chunk = 65536 if a.device == "gpu" else 4096
    if a.batch_kinds is not None:
        a.batch_kinds = [k for k in a.batch_kinds.split(",") if k.strip()]
    return a


# --------------------------------------------------------------------------------------------
# machine, problems, errors


def machine_info(dev) -> dict:
    import jax

    from hqp_jax.machine import cpu_model

    cpu = cpu_model()
    versions = {}
    for pkg in ("jax", "jaxlib", "numpy", "proxsuite", "daqp", "clarabel", "osqp", "mujoco"):
        try:
            versions[pkg] = importlib.metadata.version(pkg)
        except importlib.metadata.PackageNotFoundError:
            versions[pkg] = None
    return dict(
        platform=platform.platform(),
        python=sys.version.split()[0],
        cpu_model=cpu,
        cpu_count=os.cpu_count(),
        load_avg=os.getloadavg() if hasattr(os, "getloadavg") else None,
        jax_version=jax.__version__,
        backend=jax.default_backend(),
        devices=[str(d) for d in jax.devices()],
        device_used=str(dev),
        device_kind=getattr(dev, "device_kind", str(dev)),
        versions=versions,
    )


def corpus_problems(n: int, seed: int, kinds) -> list[dict]:
    from hqp_jax import qp_corpus

    kinds = tuple(kinds) if kinds else qp_corpus.FEASIBLE_KINDS
    return qp_corpus.make_corpus(n, seed, kinds)


def cascade_problems(n_states: int, seed: int, formulations) -> list[dict]:
    """The reduced QPs of every cascade level, recorded from ``paper_controller(...).control``.

    ``hqp_jax.qp.solve`` is replaced by a recorder (which still solves, jitted, so that lower
    levels see the right upper-level solution) while ``control`` runs eagerly on random joint
    states (uniform in 10-90 % of the joint ranges, q̇ ~ N(0, 0.5²)) with the hold-pose targets
    moved by N(0, (3 cm)²) per axis.
    """
    import jax
    import jax.numpy as jnp
    import mujoco

    from hqp_jax import controller, dynamics
    from hqp_jax import qp as qpmod
    from hqp_jax import robot as robot_mod

    rob = robot_mod.load()
    m = rob.model
    d = mujoco.MjData(m)
    rng = np.random.default_rng(seed + 1)
    orig = qpmod.solve
    jsolve = jax.jit(orig, static_argnums=1)
    rec: list[tuple] = []

    def recorder(qp, settings=None, warm=None):
        settings = qpmod.ADMMSettings() if settings is None else settings
        rec.append(tuple(np.array(v, dtype=np.float64) for v in qp))
        return jsolve(qp, settings, warm)

    out = []
    qpmod.solve = recorder
    try:
        for form in formulations:
            # The cascade's default level solver is the interior point (hqp_jax.ipm); this
            # benchmark is about the ADMM, so the levels are recorded from an ADMM cascade.
            ctrl = controller.paper_controller(rob, form, qp=qpmod.ADMMSettings())
            names = [f"level{k + 1}" for k in range(len(ctrl.levels))] + ["reg"]
            lo, hi = m.jnt_range[:, 0], m.jnt_range[:, 1]
            for _ in range(n_states):
                d.qpos[:] = lo + (hi - lo) * rng.uniform(0.1, 0.9, m.nq)
                d.qvel[:] = rng.normal(0.0, 0.5, m.nv)
                terms = jax.tree.map(jnp.array, dynamics.mujoco_terms(rob, d))
                params = ctrl.default_params(terms)
                targets = list(params.targets)
                targets[0] = tuple(
                    t._replace(pos=t.pos + jnp.asarray(rng.normal(0.0, 0.03, 3), t.pos.dtype))
                    if hasattr(t, "rot") else t
                    for t in targets[0]
                )
                params = params._replace(targets=tuple(targets))
                rec.clear()
                ctrl.control(terms, params)
                for name, (P, q, A, l, u) in zip(names, rec, strict=True):
                    out.append(dict(P=P, q=q, A=A, l=l, u=u, kind=f"cascade_{form}_{name}"))
    finally:
        qpmod.solve = orig
    return out


def _pd(P: np.ndarray) -> bool:
    ev = np.linalg.eigvalsh(0.5 * (P + P.T))
    return bool(ev[0] > 1e-10 * max(1.0, ev[-1]))


def rel_error(prob: dict, x: np.ndarray, xr: np.ndarray) -> float:
    """Relative error of ``x`` against the reference ``xr`` (see the module docstring)."""
    P = 0.5 * (prob["P"] + prob["P"].T)
    q, A, l, u = prob["q"], prob["A"], prob["l"], prob["u"]
    x = np.asarray(x, np.float64)[: q.shape[0]]
    if not np.all(np.isfinite(x)):
        return math.inf
    if prob["_pd"]:
        e = np.max(np.abs(x - xr)) / max(1.0, np.max(np.abs(xr)))
    else:
        Px, Pr = P @ x, P @ xr
        f, fr = 0.5 * x @ Px + q @ x, 0.5 * xr @ Pr + q @ xr
        e = max(np.max(np.abs(Px - Pr)) / max(1.0, np.max(np.abs(Pr))),
                abs(f - fr) / max(1.0, abs(fr)))
    Ax = A @ x
    with np.errstate(invalid="ignore"):
        viol = np.max(np.maximum(np.maximum(l - Ax, Ax - u), 0.0), initial=0.0)
    return float(max(e, viol / max(1.0, np.max(np.abs(A @ xr), initial=0.0))))


def _reference(p: dict) -> tuple[np.ndarray, str]:
    """daqp's solution of problem ``p``, else proxsuite's; and which one gave it."""
    from hqp_jax import reference

    args = (p["P"], p["q"], p["A"], p["l"], p["u"])
    x, _, st = reference.solve_reference(*args, solver="daqp")
    name = "daqp"
    if st != "solved" or not np.all(np.isfinite(x)):
        x, _, st = reference.solve_reference(*args, solver="proxsuite")
        name = "proxsuite" if st == "solved" else f"proxsuite:{st}"
    return np.asarray(x, np.float64), name


def rounded(p: dict, dtype) -> dict:
    """Problem ``p`` with its data rounded to ``dtype`` and back to float64: the problem a
    ``dtype`` solver is actually given."""
    r = {k: np.asarray(np.asarray(p[k], dtype), np.float64) for k in "P q A l u".split()}
    r["_pd"] = _pd(r["P"])
    return r


def add_references(problems: list[dict], dtype=np.float64) -> None:
    """``_xref`` (daqp, else proxsuite) and ``_ref`` (which) on every problem, in place.

    For a ``dtype`` other than float64 also ``_rounded`` (the problem rounded to ``dtype``),
    ``_xref_rounded`` (its exact float64 solution; ``_ref_rounded`` which) and ``_ceiling_err``:
    that solution's error against ``_xref`` on the original problem (inf where the rounded
    reference failed, :func:`rounded_ok`): what an exact solver given the rounded data
    reaches, since no ``dtype`` solver sees the digits the rounding dropped.
    """
    for p in problems:
        p["_pd"] = _pd(p["P"])
        p["_xref"], p["_ref"] = _reference(p)
        if np.dtype(dtype) != np.float64:
            p["_rounded"] = rounded(p, dtype)
            p["_xref_rounded"], p["_ref_rounded"] = _reference(p["_rounded"])
            p["_ceiling_err"] = (rel_error(p, p["_xref_rounded"], p["_xref"])
                                 if rounded_ok(p) else math.inf)


def rounded_ok(p: dict) -> bool:
    """Whether the rounded problem's reference solve succeeded (rounding can make a nearly
    singular problem infeasible, or daqp and proxsuite fail on it)."""
    return p["_ref_rounded"] in ("daqp", "proxsuite") and bool(np.all(np.isfinite(
        p["_xref_rounded"])))


def by_kind(problems: list[dict]) -> dict[str, list[dict]]:
    out: dict[str, list[dict]] = {}
    for p in problems:
        out.setdefault(p["kind"], []).append(p)
    return out


def kind_shape(probs: list[dict]) -> tuple[int, int]:
    return max(p["q"].shape[0] for p in probs), max(p["l"].shape[0] for p in probs)


def padded(probs: list[dict], shape) -> list[dict]:
    from hqp_jax import qp_corpus

    n, m = shape
    return [p if p["A"].shape == (m, n) else qp_corpus.pad(p, n, m) for p in probs]


def stats_us(t: np.ndarray) -> dict:
    us = 1e6 * np.asarray(t)
    return dict(n=int(us.size), median_us=float(np.median(us)),
                p99_us=float(np.percentile(us, 99)), max_us=float(np.max(us)),
                mean_us=float(np.mean(us)))


def share_within(errs, tol) -> float:
    e = np.asarray(errs)
    return float(np.mean(e <= tol)) if e.size else math.nan


# --------------------------------------------------------------------------------------------
# measurements


def _to_qp(p: dict, dtype, dev):
    import jax

    from hqp_jax import qp as qpmod

    return qpmod.QP(*(jax.device_put(np.asarray(p[k], dtype), dev) for k in "P q A l u".split()))


def _stack_qp(probs: list[dict], dtype, dev):
    import jax

    from hqp_jax import qp as qpmod

    return qpmod.QP(*(jax.device_put(np.stack([np.asarray(p[k], dtype) for p in probs]), dev)
                      for k in "P q A l u".split()))


@contextlib.contextmanager
def _quiet_stdout():
    """Send the C-level stdout to /dev/null (osqp prints 'Polishing not needed' per solve)."""
    sys.stdout.flush()
    saved = os.dup(1)
    null = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(null, 1)
        yield
    finally:
        os.dup2(saved, 1)
        os.close(null)
        os.close(saved)


@dataclasses.dataclass(frozen=True)
class Native:
    """``ADMMSettings`` solved by :func:`hqp_jax.native.solve` (hashable: a jit static arg)."""

    admm: object


@dataclasses.dataclass(frozen=True)
class Kernel:
    """``ADMMSettings`` solved by :func:`hqp_jax.qp_kernel.solve` (hashable: a jit static arg)."""

    admm: object
    num_warps: int = 1
    early_stop: bool = True


def solve_any(qp, settings, warm=None):
    """``hqp_jax.qp.solve``, ``hqp_jax.native.solve``, ``hqp_jax.qp_kernel.solve`` or
    ``hqp_jax.ipm.solve``, by the type of ``settings`` (static)."""
    from hqp_jax import ipm, native, qp_kernel
    from hqp_jax import qp as qpmod

    if isinstance(settings, ipm.IPMSettings):
        return ipm.solve(qp, settings, warm)
    if isinstance(settings, Native):
        return native.solve(qp, settings.admm, warm)
    if isinstance(settings, Kernel):
        return qp_kernel.solve(qp, settings.admm, warm, num_warps=settings.num_warps,
                               early_stop=settings.early_stop)
    return qpmod.solve(qp, settings, warm)


def polish_rounds_histogram(qps: list, settings: Kernel) -> dict:
    """``{rounds: count}`` of :func:`hqp_jax.qp_kernel.polish_rounds_run` over ``qps`` (one
    vmapped call on their device, the solve's own settings)."""
    import jax
    import jax.numpy as jnp

    from hqp_jax import qp_kernel

    batch = jax.tree.map(lambda *v: jnp.stack(v), *qps)
    rounds = jax.jit(jax.vmap(lambda q: qp_kernel.polish_rounds_run(
        q, settings.admm, num_warps=settings.num_warps, early_stop=settings.early_stop)))(batch)
    k, c = np.unique(np.asarray(rounds), return_counts=True)
    return {str(int(a)): int(b) for a, b in zip(k, c, strict=True)}


def _blocking(fn, *args):
    import jax

    return jax.block_until_ready(fn(*args))


def _time_calls(calls: list, n_calls: int, warmup: int = 0) -> np.ndarray:
    """Seconds of each of ``n_calls`` timed calls cycling through ``calls`` (zero-argument
    callables), after ``warmup`` untimed ones."""
    for i in range(warmup):
        calls[i % len(calls)]()
    t = np.empty(n_calls)
    for i in range(n_calls):
        f = calls[i % len(calls)]
        t0 = time.perf_counter()
        f()
        t[i] = time.perf_counter() - t0
    return t


def _realtime_latency(pp: list[dict], admm, solver: str, dtype, n_calls: int, sols,
                      warmup: int) -> dict:
    """The same solves through :class:`hqp_jax.realtime.RealtimeQP` (one packed array in and
    out, cold starts as above; ``solver`` xla, native or direct). Its answers are checked
    against the jitted call's (x to 1e-12 relative, the same status)."""
    from hqp_jax import realtime

    n, m = pp[0]["q"].shape[0], pp[0]["l"].shape[0]
    rt = realtime.RealtimeQP(n, m, admm, solver=solver, dtype=dtype, warm_start=False)
    args = [tuple(np.asarray(p[k], dtype) for k in ("P", "q", "A", "l", "u")) for p in pp]
    for a, s in zip(args, sols, strict=True):
        r = rt.solve(*a)
        x = np.asarray(s.x)
        if r.status != int(s.status) or np.max(np.abs(r.x - x)) > 1e-12 * (1 + np.max(np.abs(x))):
            raise AssertionError("RealtimeQP's answer differs from the jitted solve's")
    t = _time_calls([functools.partial(rt.solve, *a) for a in args], n_calls, warmup)
    return dict(stats_us(t), compile_s=rt.compile_s)


def latency(kinds: dict, settings, dtype, dev, n_solves: int, refs, warmup: int = 20) -> dict:
    import jax

    from hqp_jax import qp as qpmod
    from hqp_jax import reference

    per_kind = max(1, math.ceil(n_solves / max(1, len(kinds))))
    compiled: dict = {}
    res = {}
    for kind, probs in kinds.items():
        shape = kind_shape(probs)
        pp = padded(probs, shape)
        qps = [_to_qp(p, dtype, dev) for p in pp]
        n_calls = max(per_kind, len(qps))
        if shape not in compiled:
            t0 = time.perf_counter()
            compiled[shape] = (
                jax.jit(solve_any, static_argnums=1).lower(qps[0], settings).compile(),
                time.perf_counter() - t0,
            )
        fn, t_compile = compiled[shape]
        sols = [jax.block_until_ready(fn(q)) for q in qps]  # accuracy + first-touch warm-up
        t = _time_calls([functools.partial(_blocking, fn, q) for q in qps], n_calls, warmup)
        errs = [rel_error(p, np.asarray(s.x), p["_xref"]) for p, s in zip(probs, sols, strict=True)]
        # RealtimeQP on the CPU, for the ADMM: jitted (xla or native), and the native C entry;
        # float64 only (the real-time path's dtype: its answers are checked to 1e-12).
        rt_solvers = {}
        rt = dev.platform == "cpu" and np.dtype(dtype) == np.float64
        if rt and isinstance(settings, Native):
            rt_solvers = {"realtime": "native", "direct": "direct"}
        elif rt and isinstance(settings, qpmod.ADMMSettings):
            rt_solvers = {"realtime": "xla"}
        admm = settings.admm if isinstance(settings, Native) else settings
        rts = {col: _realtime_latency(pp, admm, solver, dtype, n_calls, sols, warmup)
               for col, solver in rt_solvers.items()}
        status = np.array([int(s.status) for s in sols])
        row = dict(
            n_problems=len(probs), n=shape[0], m=shape[1],
            padded=any(p["A"].shape != (shape[1], shape[0]) for p in probs),
            compile_s=t_compile, ours=stats_us(t), realtime=rts.get("realtime"),
            direct=rts.get("direct"),
            solved_frac=float(np.mean(status == qpmod.SOLVED)),
            polished_frac=float(np.mean([bool(s.polished) for s in sols])),
            median_rel_err=float(np.median(errs)), max_rel_err=float(np.max(errs)),
            refs={},
        )
        row["within_1e-6"] = share_within(errs, 1e-6)
        row["within_1e-9"] = share_within(errs, 1e-9)
        if "_rounded" in probs[0]:  # reduced precision: the solver's error apart from the data's
            # (over the problems whose rounded reference solved; a failed one is reported, and
            # its _ceiling_err is inf: a miss of the ceiling)
            okr = [rounded_ok(p) for p in probs]
            errs_r = [rel_error(p["_rounded"], np.asarray(s.x), p["_xref_rounded"])
                      for p, s, k in zip(probs, sols, okr, strict=True) if k]
            row["within_1e-3"] = share_within(errs, 1e-3)
            row["rounded_refs_failed"] = int(len(okr) - sum(okr))
            row["within_1e-3_of_rounded"] = share_within(errs_r, 1e-3)
            row["median_rel_err_of_rounded"] = (float(np.median(errs_r)) if errs_r
                                                else math.nan)
            row["rounded_ceiling_1e-3"] = share_within([p["_ceiling_err"] for p in probs], 1e-3)
        if isinstance(settings, Kernel) and settings.early_stop:  # rounds run per QP (diagnostic)
            row["polish_rounds_run"] = polish_rounds_histogram(qps, settings)
        names, counts = np.unique([p["_ref"] for p in probs], return_counts=True)
        row["reference"] = {str(k): int(v) for k, v in zip(names, counts, strict=True)}
        for name in refs:
            runs = [reference.prepare(p["P"], p["q"], p["A"], p["l"], p["u"], name)
                    for p in probs]
            with _quiet_stdout():
                ok = [r()[2] for r in runs]  # warm-up (imports, first allocations) + status
                tr = _time_calls(runs, n_calls)
            st = stats_us(tr)
            st["solved_frac"] = float(np.mean(["solved" in s.lower() and "inacc" not in s.lower()
                                               for s in ok]))
            row["refs"][name] = st
        res[kind] = row
    return res


def sweep(kinds: dict, settings, dtype, dev, budgets: list[int]) -> dict:
    """Smallest ADMM budget reaching each tolerance for 90 % / 99 % of every kind."""
    import jax

    from hqp_jax import qp as qpmod

    one = dataclasses.replace(settings, iters=1)
    res = {}
    fns: dict = {}
    for kind, probs in kinds.items():
        shape = kind_shape(probs)
        batch = _stack_qp(padded(probs, shape), dtype, dev)
        batch = batch._replace(P=0.5 * (batch.P + batch.P.swapaxes(-1, -2)))
        key = (shape, len(probs))
        t0 = time.perf_counter()
        if key not in fns:
            fns[key] = (
                jax.jit(jax.vmap(lambda q: qpmod.setup(q, settings))).lower(batch).compile(),
                jax.jit(jax.vmap(lambda f, s: qpmod.iterate(f, s, one))),
                jax.jit(jax.vmap(lambda q, s: qpmod.solve(q, one, s))),
            )
        setup_fn, step_fn, finish_fn = fns[key]
        fact = setup_fn(batch)
        z = jax.numpy.zeros
        state = qpmod.QPState(z(batch.q.shape, batch.q.dtype), z(batch.l.shape, batch.q.dtype),
                              z(batch.l.shape, batch.q.dtype))
        done, errs_at = 0, {}
        for k in budgets:
            for _ in range(k - 1 - done):  # ADMM state after k - 1 iterations
                state = step_fn(fact, state)
            done = k - 1
            sol = finish_fn(batch, state)
            xs = np.asarray(sol.x)
            errs_at[k] = [rel_error(p, xs[i], p["_xref"]) for i, p in enumerate(probs)]
        row = {"wall_s": time.perf_counter() - t0, "n_problems": len(probs)}
        for tol in TOLS:
            for share in SHARES:
                hit = [k for k in budgets if share_within(errs_at[k], tol) >= share]
                row[f"iters_{tol:.0e}_{round(100 * share)}pct"] = hit[0] if hit else None
        row["within_1e-6_by_iters"] = {k: share_within(e, 1e-6) for k, e in errs_at.items()}
        row["within_1e-9_by_iters"] = {k: share_within(e, 1e-9) for k, e in errs_at.items()}
        res[kind] = row
    return res


def is_oom(e: BaseException) -> bool:
    msg = str(e)
    return any(s in msg for s in ("RESOURCE_EXHAUSTED", "Out of memory", "out of memory",
                                  "OOM", "Failed to allocate", "MemoryError"))


def batch_accuracy(probs: list[dict], res, c: int, dtype, n_check: int = 1024) -> dict:
    """Status and accuracy of the first ``n_check`` solutions of a timed batched chunk.

    The chunk holds ``probs`` cyclically (entry ``i`` is ``probs[i % len(probs)]``, padded);
    each solution is scored against the problem's exact reference with :func:`rel_error` at
    1e-6 (float64) or 1e-3 (float32), so a throughput figure says how many of its solutions
    were right, not only how fast they came.
    """
    from hqp_jax import qp as qpmod

    k = min(c, n_check)
    xs = np.asarray(res.x[:k], np.float64)
    status = np.asarray(res.status[:k])
    tol = 1e-6 if dtype == np.float64 else 1e-3
    errs = [rel_error(probs[i % len(probs)], xs[i], probs[i % len(probs)]["_xref"])
            for i in range(k)]
    return dict(checked=k, solved_frac=float(np.mean(status == qpmod.SOLVED)),
                accuracy_tol=tol, within_tol=share_within(errs, tol),
                finite=bool(np.all(np.isfinite(xs))))


def throughput(kind: str, probs: list[dict], settings, dtype, dev, batches, chunk: int,
               limit_s: float) -> list[dict]:
    import jax

    shape = kind_shape(probs)
    pp = padded(probs, shape)
    fns: dict = {}
    rows = []
    for b in batches:
        c = min(b, chunk)
        n_chunks = math.ceil(b / c)
        try:
            if c not in fns:
                ex = _stack_qp(pp[:1] * c, dtype, dev)
                t0 = time.perf_counter()
                fns[c] = (jax.jit(jax.vmap(lambda q: solve_any(q, settings)))
                          .lower(ex).compile(), time.perf_counter() - t0)
            fn, t_compile = fns[c]
            chunks = [_stack_qp([pp[(j * c + i) % len(pp)] for i in range(c)], dtype, dev)
                      for j in range(n_chunks)]
            jax.block_until_ready(fn(chunks[0]))  # warm-up
            best = math.inf
            reps = 0
            while reps < 3:
                t0 = time.perf_counter()
                outs = [fn(ch) for ch in chunks]
                jax.block_until_ready(outs)
                dt = time.perf_counter() - t0
                best = min(best, dt)
                reps += 1
                if dt > 1.0:
                    break
            acc = batch_accuracy(probs, outs[0], c, dtype)
            del outs, chunks
        except Exception as e:  # noqa: BLE001 -- only OOM ends the series, anything else raises
            if not is_oom(e):
                raise
            rows.append(dict(batch=b, chunk=c, oom=True, error=str(e)[:200]))
            break
        rows.append(dict(batch=b, chunk=c, n=shape[0], m=shape[1], compile_s=t_compile,
                         run_s=best, repeats=reps, problems_per_s=n_chunks * c / best,
                         us_per_problem=1e6 * best / (n_chunks * c), **acc))
        if best > limit_s:
            break
    return rows


# --------------------------------------------------------------------------------------------
# report


def _fmt(v, spec=".1f"):
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, spec)


def print_report(out: dict) -> None:
    mi = out["machine"]
    print(f"\nmachine: {mi['cpu_model']} ({mi['cpu_count']} cpus), device {mi['device_used']} "
          f"[{mi['device_kind']}], jax {mi['jax_version']}, {out['config']['dtype']}, "
          f"load avg {mi['load_avg']}")
    s = out["config"]["settings"]
    if out["config"].get("solver") == "ipm":
        print(f"settings: interior point, iters={s['iters']} tol={s['tol']} "
              f"polish={s['polish']}")
    else:
        name = {"native": "ADMM (hqp_jax.native C++ kernel)",
                "kernel": "ADMM (hqp_jax.qp_kernel Pallas kernel, early_stop="
                          f"{out['config'].get('early_stop', False)})"}.get(
                    out["config"].get("solver"), "ADMM")
        print(f"settings: {name}, iters={s['iters']} rho={s['rho']} ruiz={s['ruiz_iters']} "
              f"polish={s['polish']} rounds={s['polish_rounds']} "
              f"polish_iters={s['polish_iters']}")
    refs = out["config"]["refs"]
    print("\nsingle-problem latency [us] median / p99 (ours: a jitted call, also max; realtime: "
          "hqp_jax.realtime.RealtimeQP, one array in and out, jitted; direct: RealtimeQP's C "
          "entry through ctypes, no XLA); accuracy of ours vs daqp (proxsuite where daqp "
          "failed)")
    head = f"{'kind':28s} {'n x m':>7s} {'#':>4s} {'comp s':>6s} {'ours med/p99/max':>20s}"
    head += f" {'realtime':>13s} {'direct':>13s}"
    for r in refs:
        head += f" {r:>15s}"
    head += f" {'<=1e-6':>7s} {'med err':>8s} {'solved':>6s}"
    print(head)
    for kind, r in out["latency"].items():
        o = r["ours"]
        line = (f"{kind:28s} {r['n']:>3d}x{r['m']:<3d} {r['n_problems']:>4d} "
                f"{r['compile_s']:>6.1f} "
                f"{_fmt(o['median_us']):>6s}/{_fmt(o['p99_us']):>6s}/"
                f"{_fmt(o['max_us'], '.0f'):>6s}")
        for col in ("realtime", "direct"):
            rt = r.get(col)
            line += f" {_fmt(rt['median_us']):>6s}/{_fmt(rt['p99_us'], '.0f'):>6s}" if rt else \
                f" {'-':>13s}"
        for name in refs:
            t = r["refs"].get(name)
            line += f" {_fmt(t['median_us']):>7s}/{_fmt(t['p99_us'], '.0f'):>7s}" if t else " -"
        line += (f" {100 * r['within_1e-6']:>6.1f}% {r['median_rel_err']:>8.1e} "
                 f"{100 * r['solved_frac']:>5.0f}%")
        if r.get("polish_rounds_run"):
            line += "  rounds " + " ".join(f"{k}:{v}" for k, v in r["polish_rounds_run"].items())
        print(line)
    rows = {k: r for k, r in out["latency"].items() if "within_1e-3" in r}
    if rows:
        print(f"\n{out['config']['dtype']} accuracy at 1e-3: ours vs the original problem's exact "
              "solution, ours vs the rounded problem's (the problem it was given), and the "
              "rounded problem's exact solution vs the original's (the data's ceiling)")
        print(f"{'kind':28s} {'ours':>7s} {'ours/rnd':>8s} {'ceiling':>7s} {'med err/rnd':>11s} "
              f"{'ref failed':>10s}")
        for kind, r in rows.items():
            print(f"{kind:28s} {100 * r['within_1e-3']:>6.1f}% "
                  f"{100 * r['within_1e-3_of_rounded']:>7.1f}% "
                  f"{100 * r['rounded_ceiling_1e-3']:>6.1f}% "
                  f"{r['median_rel_err_of_rounded']:>11.1e} {r['rounded_refs_failed']:>10d}")
    if out.get("sweep"):
        print("\nADMM iterations needed (smallest budget of "
              f"{out['config']['sweep']} with the share within tolerance; '-' = none)")
        print(f"{'kind':28s} {'1e-6@90%':>9s} {'1e-6@99%':>9s} {'1e-9@90%':>9s} {'1e-9@99%':>9s}")
        for kind, r in out["sweep"].items():
            vals = [r[f"iters_{t:.0e}_{round(100 * s)}pct"] for t in TOLS for s in SHARES]
            print(f"{kind:28s} " + " ".join(f"{_fmt(v, 'd'):>9s}" for v in vals))
    if out.get("throughput"):
        print("\nbatched throughput (jit(vmap(solve)) over device-resident chunks)")
        print(f"{'kind':28s} {'batch':>6s} {'chunk':>6s} {'run s':>8s} {'problems/s':>11s} "
              f"{'us/problem':>10s} {'solved':>6s} {'in tol':>6s}")
        for kind, rows in out["throughput"].items():
            for r in rows:
                if r.get("oom"):
                    print(f"{kind:28s} {r['batch']:>6d} {r['chunk']:>6d}  OOM")
                    continue
                print(f"{kind:28s} {r['batch']:>6d} {r['chunk']:>6d} {r['run_s']:>8.4f} "
                      f"{r['problems_per_s']:>11.0f} {r['us_per_problem']:>10.2f} "
                      f"{100 * r['solved_frac']:>5.0f}% {100 * r['within_tol']:>5.0f}%")
    print(f"\ntotal wall time {out['wall_s']:.0f} s")


# --------------------------------------------------------------------------------------------


def main(argv=None) -> int:
    a = parse_args(argv)
    t_start = time.perf_counter()
    import jax

    if a.dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    from hqp_jax import ipm
    from hqp_jax import qp as qpmod

    dev = jax.devices(a.device)[0]
    dtype = np.float64 if a.dtype == "float64" else np.float32
    if a.solver == "ipm":
        kw = ({} if a.ipm_polish_corrections is None
              else {"polish_corrections": a.ipm_polish_corrections})
        settings = ipm.IPMSettings(iters=a.ipm_iters, polish=not a.ipm_no_polish, **kw)
        if not a.skip_sweep:
            print("[bench_qp] the iteration sweep is ADMM's: skipped for --solver ipm",
                  flush=True)
            a.skip_sweep = True
    else:
        settings = qpmod.ADMMSettings(iters=a.iters, rho=a.rho, ruiz_iters=a.ruiz,
                                      polish=not a.no_polish, polish_rounds=a.polish_rounds,
                                      polish_iters=a.polish_iters, unroll=a.unroll)
    admm_settings = settings
    if a.solver == "native":
        from hqp_jax import native

        if a.device != "cpu":
            raise SystemExit("--solver native is a CPU kernel: use --device cpu")
        t0 = time.perf_counter()
        native.build()
        print(f"[bench_qp] native kernel ready in {time.perf_counter() - t0:.1f} s", flush=True)
        settings = Native(settings)
        if not a.skip_sweep:
            print("[bench_qp] the iteration sweep runs hqp_jax.qp's iterate: skipped for "
                  "--solver native (same iterations)", flush=True)
            a.skip_sweep = True
    if a.solver == "kernel":
        settings = Kernel(settings, a.num_warps, a.early_stop)
        if not a.skip_sweep:
            print("[bench_qp] the iteration sweep runs hqp_jax.qp's iterate: skipped for "
                  "--solver kernel (same iterations)", flush=True)
            a.skip_sweep = True
    print(f"[bench_qp] device {dev} ({getattr(dev, 'device_kind', '')}), {a.dtype}, "
          f"source {a.source}", flush=True)

    problems = []
    if a.source in ("cascade", "both"):
        t0 = time.perf_counter()
        problems += cascade_problems(a.cascade_states, a.seed, a.formulations)
        print(f"[bench_qp] recorded {len(problems)} cascade QPs in "
              f"{time.perf_counter() - t0:.1f} s", flush=True)
    if a.source in ("corpus", "both"):
        problems += corpus_problems(a.n_problems, a.seed, a.kinds)
    t0 = time.perf_counter()
    add_references(problems, dtype)
    kinds = by_kind(problems)
    print(f"[bench_qp] {len(problems)} problems, {len(kinds)} kinds; references in "
          f"{time.perf_counter() - t0:.1f} s", flush=True)

    out = dict(
        machine=machine_info(dev),
        config=dict(
            argv=sys.argv[1:] if argv is None else list(argv), source=a.source,
            dtype=a.dtype, device=a.device, solver=a.solver, num_warps=a.num_warps,
            early_stop=a.early_stop,
            n_solves=a.n_solves,
            sweep=a.sweep,
            batches=a.batches, chunk=a.chunk, refs=a.refs, quick=a.quick,
            settings={k: getattr(admm_settings, k) for k in admm_settings.__dataclass_fields__},
        ),
    )
    t0 = time.perf_counter()
    out["latency"] = latency(kinds, settings, dtype, dev, a.n_solves, a.refs)
    print(f"[bench_qp] latency done in {time.perf_counter() - t0:.1f} s", flush=True)
    if not a.skip_sweep:
        t0 = time.perf_counter()
        out["sweep"] = sweep(kinds, settings, dtype, dev, a.sweep)
        print(f"[bench_qp] sweep done in {time.perf_counter() - t0:.1f} s", flush=True)
    if not a.skip_batch:
        t0 = time.perf_counter()
        bk = a.batch_kinds
        if bk is None:
            casc = [k for k in kinds if k.startswith("cascade_") and k.endswith("level1")]
            corp = [k for k in kinds if not k.startswith("cascade_")]
            bk = (casc[:1] + corp[:1])[: 1 if a.quick else 2]
        out["throughput"] = {
            k: throughput(k, kinds[k], settings, dtype, dev, a.batches, a.chunk, a.batch_limit)
            for k in bk
        }
        print(f"[bench_qp] throughput done in {time.perf_counter() - t0:.1f} s", flush=True)
    out["wall_s"] = time.perf_counter() - t_start
    print_report(out)
    if a.json:
        os.makedirs(os.path.dirname(os.path.abspath(a.json)), exist_ok=True)
        with open(a.json, "w") as fh:
            json.dump(out, fh, indent=1, default=str)
        print(f"[bench_qp] wrote {a.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
