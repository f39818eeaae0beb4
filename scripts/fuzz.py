#!/usr/bin/env python
"""Long fuzz profile of one control step: ≥ 1e5 hostile cases through the controller and the
realtime closed loop, checking the invariants of ``tests/test_reliability.py``.

Cases, kinds, configurations (formulations × iteration budgets) and invariants are those of
:mod:`hqp_jax.fuzz` (its docstring lists them with their tolerances). Case ``i`` is drawn from
``np.random.default_rng([seed, i])`` alone: ``--replay i`` reruns one case and prints it. One
AOT-compiled single-instance step per configuration serves all cases (a Python loop; no vmap:
on a 2-core XLA:CPU a vmapped cascade has deadlocked). float64.

Outputs in ``--out``:

* ``config.json`` — the run definition (cases, seed, chunk, configurations, kinds, generator
  version); a rerun with another definition is refused (exit 2).
* ``chunk_00000.json`` … — one per finished chunk of ``--chunk`` cases, written atomically
  (:func:`hqp_jax.checkpoint.write_text`) as it completes: a run killed at any moment resumes
  from the finished chunks without recomputing them. ``results`` is deterministic (the same
  for an interrupted and an uninterrupted run); ``seconds`` is the chunk's compute time.
* ``summary.json`` — all chunks merged: cases, violations per invariant (and per kind) with the
  first failing cases (index, seed, kind, configuration, inputs), status histogram, counts and
  worst errors of the comparisons, cases/s, compile time, machine.

Exit status: 0 when no invariant was violated, 1 otherwise, 2 for a mismatched ``--out``.

Examples::

    nice -n 10 python scripts/fuzz.py --out out/fuzz                 # 1e5 cases
    python scripts/fuzz.py --cases 2000 --configs rhqp,osf --out /tmp/fz
    python scripts/fuzz.py --replay 4711 --seed 0                     # one case, verbose
"""

from __future__ import annotations

import argparse
import json
import math
import os
import pathlib
import platform
import sys
import time

import numpy as np

from hqp_jax import checkpoint

MAX_FAILURES = 5  # failing cases kept per invariant (per chunk and in the summary)


def parse_args(argv=None):
    from hqp_jax import fuzz

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--cases", type=int, default=100_000, help="number of cases (default 1e5)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="out/fuzz", help="output folder")
    p.add_argument("--chunk", type=int, default=1000, help="cases per chunk file")
    p.add_argument("--configs", default=",".join(fuzz.CONFIGS),
                   help=f"comma-separated configurations (default all: {','.join(fuzz.CONFIGS)})")
    p.add_argument("--kinds", default=",".join(fuzz.KINDS),
                   help=f"comma-separated case kinds (default all: {','.join(fuzz.KINDS)})")
    p.add_argument("--replay", type=int, metavar="INDEX",
                   help="run case INDEX only, print it and its outcome (writes nothing)")
    p.add_argument("--sleep-after-chunk", type=float, default=0.0, help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    a.configs = tuple(c for c in a.configs.split(",") if c)
    a.kinds = tuple(k for k in a.kinds.split(",") if k)
    bad = [c for c in a.configs if c not in fuzz.CONFIGS] + [k for k in a.kinds
                                                            if k not in fuzz.KINDS]
    if bad:
        p.error(f"unknown configurations / kinds: {bad}")
    if not a.configs or not a.kinds:
        p.error("--configs and --kinds must not be empty")
    if a.cases < 1 or a.chunk < 1:
        p.error("--cases and --chunk must be >= 1")
    return a


def run_config(a) -> dict:
    from hqp_jax import fuzz

    return dict(cases=a.cases, seed=a.seed, chunk=a.chunk, configs=list(a.configs),
                kinds=list(a.kinds), fuzz_version=fuzz.FUZZ_VERSION)


def jsonable(x):
    """Arrays → lists, non-finite floats → "nan" / "inf" / "-inf" (strict JSON)."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, np.generic):
        return jsonable(x.item())
    if isinstance(x, float) and not math.isfinite(x):
        return "nan" if math.isnan(x) else ("inf" if x > 0 else "-inf")
    return x


def machine() -> dict:
    import jax
    import mujoco

    from hqp_jax.machine import cpu_model

    cpu = cpu_model()
    return dict(host=platform.node(), platform=platform.platform(), cpu=cpu,
                cpu_count=os.cpu_count(), load_avg=list(os.getloadavg()), nice=os.nice(0),
                python=platform.python_version(), jax=jax.__version__, mujoco=mujoco.__version__,
                backend=jax.devices()[0].platform, xla_flags=os.environ.get("XLA_FLAGS", ""))


def code_version() -> dict:
    """The git commit of the checkout and its uncommitted changes under hqp_jax/ (if any)."""
    import subprocess

    root = pathlib.Path(__file__).resolve().parent.parent
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True,
                              text=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "hqp_jax"], cwd=root,
                               capture_output=True, text=True, timeout=10).stdout.split("\n")
    except (OSError, subprocess.SubprocessError):
        return {}
    return dict(commit=head, uncommitted=[ln.strip() for ln in dirty if ln.strip()])


def empty_results() -> dict:
    return dict(cases=0, solves=0, kinds={}, configs={}, status_hist={}, status_by_kind={},
                violations={}, violations_by_kind={}, failures={}, counts={}, stats={})


def _add(d: dict, key, n=1):
    d[key] = d.get(key, 0) + n


def record(r: dict, case, res, seed: int) -> None:
    """Fold one case's outcome into the chunk results ``r``."""
    from hqp_jax import fuzz

    r["cases"] += 1
    r["solves"] += res.solves
    _add(r["kinds"], case.kind)
    _add(r["configs"], case.config)
    name = fuzz.status_name(res.status)
    _add(r["status_hist"], name)
    _add(r["status_by_kind"].setdefault(case.kind, {}), name)
    for k, v in res.counts.items():
        _add(r["counts"], k, v)
    for k, v in res.stats.items():
        r["stats"][k] = max(r["stats"].get(k, -math.inf), v)
    for inv in dict.fromkeys(n for n, _ in res.violations):
        _add(r["violations"], inv)
        _add(r["violations_by_kind"].setdefault(inv, {}), case.kind)
        fl = r["failures"].setdefault(inv, [])
        if len(fl) < MAX_FAILURES:
            detail = "; ".join(d for n, d in res.violations if n == inv)
            fl.append(jsonable(dict(case=case.index, seed=seed, kind=case.kind,
                                    config=case.config, status=name, detail=detail,
                                    inputs=case.meta)))


def merge(a: dict, b: dict) -> dict:
    out = json.loads(json.dumps(a))
    out["cases"] += b["cases"]
    out["solves"] += b["solves"]
    for key in ("kinds", "configs", "status_hist", "violations", "counts"):
        for k, v in b[key].items():
            _add(out[key], k, v)
    for key in ("status_by_kind", "violations_by_kind"):
        for k, sub in b[key].items():
            for kk, v in sub.items():
                _add(out[key].setdefault(k, {}), kk, v)
    for k, v in b["stats"].items():
        out["stats"][k] = max(out["stats"].get(k, -math.inf), v)
    for k, fl in b["failures"].items():
        dst = out["failures"].setdefault(k, [])
        dst.extend(fl[: MAX_FAILURES - len(dst)])
    return out


def progress(done: int, total: int, t0: float, fresh: int) -> None:
    el = time.time() - t0
    rate = fresh / el if el > 0 and fresh else float("nan")
    sys.stderr.write(f"\r[fuzz] {done}/{total} chunks  {el:7.1f} s  {rate:7.1f} cases/s")
    if done == total:
        sys.stderr.write("\n")
    sys.stderr.flush()


def replay(a) -> int:
    import jax

    jax.config.update("jax_enable_x64", True)
    from hqp_jax import fuzz
    from hqp_jax import robot as robot_mod

    runner = fuzz.Runner(robot_mod.load(), a.configs, rollout="rollout" in a.kinds)
    case = fuzz.sample_case(a.seed, a.replay, runner.ctrls, a.kinds)
    res = runner.run(case, a.seed)
    print(json.dumps(jsonable(dict(
        case=case.index, seed=a.seed, kind=case.kind, config=case.config,
        status=fuzz.status_name(res.status), violations=res.violations, counts=res.counts,
        stats=res.stats, inputs=case.meta)), indent=1))
    return 1 if res.violations else 0


def main(argv=None) -> int:
    a = parse_args(argv)
    if a.replay is not None:
        return replay(a)
    out = pathlib.Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = run_config(a)
    old = checkpoint.pin_config(out / "config.json", cfg)
    if old is not None:
        print(f"error: {out} holds a fuzz run with another definition:\n  {old}\nvs\n  {cfg}"
              "\nuse another --out", file=sys.stderr)
        return 2

    import jax

    jax.config.update("jax_enable_x64", True)
    from hqp_jax import fuzz
    from hqp_jax import robot as robot_mod

    n_chunks = -(-a.cases // a.chunk)
    paths = [out / f"chunk_{c:05d}.json" for c in range(n_chunks)]
    done = [p.exists() for p in paths]
    print(f"[fuzz] {a.cases} cases in {n_chunks} chunks of {a.chunk}, seed {a.seed}; "
          f"configs {','.join(a.configs)}; kinds {','.join(a.kinds)}", file=sys.stderr)
    if any(done):
        print(f"[fuzz] {sum(done)} of {n_chunks} chunks already done in {out}", file=sys.stderr)
    t_start = time.time()
    compile_s: dict = {}
    construction = fuzz.construction_checks()  # eager, no compile: every invocation
    n_run = 0
    if not all(done):
        robot = robot_mod.load()
        runner = fuzz.Runner(robot, a.configs, rollout="rollout" in a.kinds)
        compile_s = runner.compile_s
        print(f"[fuzz] compiled {len(compile_s)} configurations in "
              f"{sum(compile_s.values()):.1f} s", file=sys.stderr)
        t0 = time.time()
        fresh = 0
        for c in range(n_chunks):
            if done[c]:
                continue
            r = empty_results()
            kind_s: dict = {}
            tc = time.perf_counter()
            for i in range(c * a.chunk, min((c + 1) * a.chunk, a.cases)):
                tk = time.perf_counter()
                case = fuzz.sample_case(a.seed, i, runner.ctrls, a.kinds)
                record(r, case, runner.run(case, a.seed), a.seed)
                _add(kind_s, case.kind, time.perf_counter() - tk)
            sec = time.perf_counter() - tc
            checkpoint.write_text(paths[c], json.dumps(dict(
                chunk=c, first=c * a.chunk, results=r, seconds=sec, kind_seconds=kind_s,
                load_avg=list(os.getloadavg())), indent=1))
            done[c] = True
            n_run += 1
            fresh += r["cases"]
            progress(sum(done), n_chunks, t0, fresh)
            if a.sleep_after_chunk and not all(done):
                time.sleep(a.sleep_after_chunk)

    total = empty_results()
    seconds = 0.0
    kind_seconds: dict = {}
    for p in paths:
        ch = json.loads(p.read_text())
        total = merge(total, ch["results"])
        seconds += ch["seconds"]
        for k, v in ch.get("kind_seconds", {}).items():
            _add(kind_seconds, k, v)
    if construction:
        total["violations"]["construction"] = len(construction)
        total["failures"]["construction"] = jsonable(construction)
    n_viol = sum(total["violations"].values())
    summary = dict(
        config=cfg, cases=total["cases"], violations_total=n_viol, results=total,
        compute_seconds=seconds, cases_per_s=total["cases"] / seconds if seconds else None,
        ms_per_case_by_kind={k: 1e3 * v / total["kinds"][k] for k, v in kind_seconds.items()},
        chunks_run_now=n_run, wall_seconds_now=time.time() - t_start, compile_seconds=compile_s,
        tolerances=dict(bound=fuzz.BOUND_TOL, fallback=fuzz.FALLBACK_TOL,
                        feasible=fuzz.FEASIBLE_TOL, priority=fuzz.PRIORITY_TOL,
                        warm=fuzz.WARM_TOL),
        machine=machine(), code=code_version(), command=" ".join(sys.argv))
    checkpoint.write_text(out / "summary.json", json.dumps(jsonable(summary), indent=1))
    rate = summary["cases_per_s"]
    print(f"[fuzz] {total['cases']} cases, {total['solves']} solves, {seconds:.1f} s compute "
          f"({rate:.1f} cases/s); status {total['status_hist']}", file=sys.stderr)
    if n_viol:
        print(f"[fuzz] VIOLATIONS: {total['violations']} (first cases in {out}/summary.json)",
              file=sys.stderr)
        return 1
    print("[fuzz] no invariant violated", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
