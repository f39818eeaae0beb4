#!/usr/bin/env python
"""Throughput of batched controlled rollouts vs. physics-only MJX, on the GPU (or CPU --quick).

For every batch size (``--batches``, default 1024 … 262144, stopping at the first that does not
fit: the largest that fits is reported), in the same process and on the same device(s):

* **controlled**: ``sim.rollout_fn`` — per step the smooth stages, ``Terms``, the strict-priority
  cascade (``--formulation``, default rhqp) on the paper's tracking task, and the rest of the MJX
  step; ``vmap`` over the batch, ``scan`` over ``--steps``, sharded over all visible devices.
* **physics**: the same model under ``mjx.step`` in ``scan`` + ``vmap`` with gravity
  compensation ``ctrl = qfrc_bias`` of the previous step (no controller) — the baseline.

Reported per batch: compile time (``.lower().compile()``, timed separately — runs never include
compilation), best-of-``--repeats`` wall time of a run after a warm-up run, env-steps/s
(batch · steps / run time), controlled/physics slowdown, the compiled program's memory analysis
and the device memory stats (``peak_bytes_in_use`` where the backend reports it), and what the
controlled rollouts achieved (``quality``: frame RMS / max error, not-solved share, saturation,
non-finite envs), so that settings compare on more than speed. ``--trace DIR``: one more run
of each rollout under ``jax.profiler``, its device kernel time per env-step by the controller's
``hqp.*`` named scopes, and on a GPU the idle gaps between kernels keyed by the kernels on
either side, and how much kernel time the CUDA graphs hold against their span (``kernels``;
see :func:`kernel_breakdown`, :func:`idle_gaps`). ``--largest``: then the largest batch
that fits the device's memory, found from the compiled programs' memory analysis and measured
(``largest_search``; on the CPU, whose rollouts run in ``lax.map`` chunks of 64 envs, memory
grows slower than the line through unchunked batches, so the batch found there is a lower
bound). float32 unless ``--x64``.
``--json PATH`` writes everything.

    python scripts/bench_gpu.py --json out/bench_gpu.json                 # H100 / H200
    python scripts/bench_gpu.py --batches 16384 --steps 100 --trace /tmp/tr  # where it goes
    python scripts/bench_gpu.py --quick                                   # CPU smoke run
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import sys
import time

import numpy as np


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--batches", default=None,
                   help="comma-separated batch sizes (default 1024,4096,16384,65536,131072,262144;"
                        " --quick: 2,4)")
    p.add_argument("--steps", type=int, default=None, help="steps per run (default 200; quick 5)")
    p.add_argument("--formulation", default="rhqp", choices=("rhqp", "hqp", "osf"))
    p.add_argument("--solver", default="ipm", choices=("ipm", "admm"),
                   help="level QP solver (cascade.CascadeConfig.qp)")
    p.add_argument("--ipm-iters", type=int, default=None, help="interior-point iterations")
    p.add_argument("--admm-iters", type=int, default=None, help="ADMM iterations")
    p.add_argument("--admm-impl", default="auto", choices=("auto", "xla", "kernel"),
                   help="CascadeConfig.admm_impl of --solver admm (auto: the fused Pallas "
                        "kernel on a GPU, as --solver admm's settings ask for implicit "
                        "gradients)")
    p.add_argument("--no-warm-active-set", action="store_true",
                   help="CascadeConfig(warm_active_set=False): no active-set fast path (under "
                        "vmap lax.cond runs both branches)")
    p.add_argument("--no-compact", action="store_true",
                   help="CascadeConfig(batch_axis=None): every env runs the interior point "
                        "(default: only the envs whose warm active set failed)")
    p.add_argument("--fallback-capacity", type=float, default=None,
                   help="CascadeConfig.fallback_capacity: envs per interior-point round of the "
                        "compacted fallback, as a fraction of the batch (default 1/16)")
    p.add_argument("--no-fallback", action="store_true",
                   help="CascadeConfig(fallback=False): the fast path's candidate even where "
                        "not certified (no interior point; measures the fallback's cost only)")
    p.add_argument("--repair-iters", type=int, default=None,
                   help="CascadeConfig.repair_iters: active-set corrections of an uncertified "
                        "warm guess before the interior point (default 2; 0 = none)")
    p.add_argument("--held-capacity", type=int, default=None,
                   help="CascadeConfig.held_capacity: bound rows in the fast path's KKT "
                        "(default: the decision dimension)")
    p.add_argument("--kkt", default="auto", choices=("lu", "sweep", "fused", "auto"),
                   help="CascadeConfig.kkt: the fast path's KKT solve (hqp_jax.kkt)")
    p.add_argument("--null-space", default="auto", choices=("eigh", "gram_schmidt", "auto"),
                   help="CascadeConfig.null_space: the pinned rows' null spaces "
                        "(hqp_jax.nullspace)")
    p.add_argument("--native", action="store_true",
                   help="CascadeConfig(native=True): the C++ active-set kernel (CPU only)")
    p.add_argument("--repeats", type=int, default=3, help="timed runs per measurement (best)")
    p.add_argument("--chunk", type=int, default=None,
                   help="envs per lax.map chunk per device (default: whole batch on GPU, 64 CPU)")
    p.add_argument("--x64", action="store_true", help="float64 (default float32)")
    p.add_argument("--skip-physics", action="store_true", help="no physics-only baseline")
    p.add_argument("--quick", action="store_true", help="tiny sizes (CPU smoke test)")
    p.add_argument("--trace", metavar="DIR",
                   help="also run each rollout (controlled and physics-only) once under "
                        "jax.profiler and report its device kernel time by the controller's "
                        "named scopes (hqp.*) and, on a GPU, the device's idle gaps by the "
                        "kernels around them; the optimized HLO is written next to each trace "
                        "(DIR/b<batch>[_physics].hlo.txt) to map its ops later")
    p.add_argument("--largest", action="store_true",
                   help="after --batches, find the largest batch that fits and measure it: "
                        "predicted from the measured batches' compiled memory (arguments + "
                        "outputs + temporaries per device, linear in the batch), the largest "
                        "power-of-two multiple of the largest measured batch within 90 %% of "
                        "the device's memory, checked by compiling it (halved while over; "
                        "halved again on an out-of-memory run)")
    p.add_argument("--memory-limit", type=float, default=None, metavar="MIB",
                   help="device memory for --largest in MiB (default: the device's "
                        "bytes_limit; the CPU reports none)")
    p.add_argument("--json", help="write the results here")
    a = p.parse_args(argv)
    if a.batches is None:
        a.batches = "2,4" if a.quick else "1024,4096,16384,65536,131072,262144"
    a.batches = [int(b) for b in str(a.batches).split(",") if b.strip()]
    if a.steps is None:
        a.steps = 5 if a.quick else 200
    return a


def hlo_scopes(hlo: str) -> dict[str, str]:
    """Optimized-HLO instruction name → its ``op_name`` metadata (JAX's path of transforms and
    named scopes, e.g. ``jit(run)/while/body/hqp.controller/vmap(hqp.cascade)/...``).

    An instruction without one (a fusion, a copy, the ops of a library's loop) takes that of
    its fused computation's root (else first instruction with one), else that of the
    instruction that calls its computation (a fusion, a loop, a branch), transitively."""
    ins = re.compile(r"^\s+(ROOT\s+)?%?([\w.\-]+)\s*=\s")
    meta = re.compile(r'op_name="([^"]*)"')
    refs = re.compile(r"(calls|body|condition|to_apply|true_computation|false_computation)"
                      r"=%?([\w.\-]+)")
    lists = re.compile(r"(?:branch|called)_computations=\{([^}]*)\}")
    own, comp_of, callees, bodies, comp_meta, comp = {}, {}, {}, {}, {}, None
    for line in hlo.splitlines():
        if line and not line[0].isspace() and line.rstrip().endswith("{"):
            comp = re.sub(r"^(ENTRY\s+)?%?", "", line).split()[0]
            continue
        m = ins.match(line)
        if m is None:
            continue
        name, mm = m.group(2), meta.search(line)
        comp_of[name] = comp
        found = refs.findall(line)
        cs = [c for _, c in found]
        for br in lists.findall(line):
            cs += [c.strip().lstrip("%") for c in br.split(",")]
        callees[name] = cs
        fused = [c for k, c in found if k == "calls"]  # a fusion's (or wrapped op's) body
        if fused:
            bodies[name] = fused[0]
        if mm:
            own[name] = mm.group(1)
            if comp is not None and (m.group(1) or comp not in comp_meta):
                comp_meta[comp] = mm.group(1)  # the root's, else the first
    for name, c in bodies.items():  # a fusion: its computation's own metadata
        if name not in own and c in comp_meta:
            own[name] = comp_meta[c]
    caller = {}  # computation -> op_name of an instruction that calls it
    changed = True
    while changed:  # one nesting level per pass; ends: a caller is set once per computation
        changed = False
        for name, cs in callees.items():
            op = own.get(name) or caller.get(comp_of[name])
            for c in cs:
                if op and caller.get(c) is None:
                    caller[c], changed = op, True
    return {name: own.get(name) or caller.get(c) for name, c in comp_of.items()
            if own.get(name) or caller.get(c)}


def scope_key(op_name: str | None, depth: int) -> str:
    """The ``hqp.*`` named scopes of an op (also inside transforms: ``vmap(hqp.qp)``),
    outermost first, up to ``depth`` of them."""
    found = re.findall(r"hqp\.\w+", op_name or "")
    parts = [p for i, p in enumerate(found) if i == 0 or p != found[i - 1]]  # a/jvp(a) -> a
    return "/".join(parts[:depth]) if parts else "(outside hqp scopes)"


LIBRARY = "(library kernels: no hlo_op)"  # GPU kernels a custom call launches (cuBLAS, ...)


def interval_union(ivs) -> float:
    """Length of the union of ``(start, end)`` intervals."""
    total, end = 0.0, -np.inf
    for a, b in sorted(ivs):
        total += max(0.0, b - max(a, end))
        end = max(end, b)
    return total


def self_times(evs: list, nested_only_in_command_buffers: bool) -> float:
    """Turns the durations of one trace line's events into self times, in place; returns the
    line's busy time (the length of the union of its intervals) [ns].

    ``evs``: ``[start_ns, end_ns, op, duration_ns]`` lists. An event wholly inside another
    loses its duration from the innermost event that contains it, so nothing counts twice: on
    the CPU a loop thunk's body; with ``nested_only_in_command_buffers`` (GPU stream lines)
    only the kernels inside a ``command_buffer*`` event (the innermost one containing them),
    since other GPU kernels that overlap run concurrently or overlap by timestamp jitter, and
    subtracting those had left negative self times (the H100 breakdowns of 2026-12-21 before
    this rule: busy 89 ns per env-step summed that way, 459 ns as the union). Self times are
    clamped at 0."""
    evs.sort(key=lambda e: (e[0], -e[1]))
    stack = []
    for e in evs:
        while stack and stack[-1][1] <= e[0]:
            stack.pop()
        for parent in reversed(stack):  # the innermost event that contains e
            if parent[1] >= e[1] and (not nested_only_in_command_buffers
                                      or parent[2].startswith("command_buffer")):
                parent[3] = max(0.0, parent[3] - e[3])
                break
        stack.append(e)
    return interval_union((e[0], e[1]) for e in evs)


def short_scope(key: str) -> str:
    """A scope key without the ``hqp.controller/hqp.cascade/`` prefix and the ``hqp.``s."""
    return key.replace("hqp.controller/", "").replace("hqp.cascade/", "").replace("hqp.", "")


def command_buffer_cover(evs: list) -> tuple[float, float]:
    """``(span, inner)`` of one GPU's events ``(start_ns, end_ns, key)`` (as for
    :func:`idle_gaps`): the summed duration of its ``command_buffer*`` events (CUDA graphs)
    and of the kernels that lie within one's interval. ``inner > span`` means the graphs ran
    kernels concurrently (a graph keeps the HLO's dependency DAG, not its order)."""
    cbs = sorted((a, b) for a, b, key in evs if key.startswith("command_buffer"))
    starts = [c[0] for c in cbs]
    inner = 0.0
    for a, b, key in evs:
        if key.startswith("command_buffer"):
            continue
        i = int(np.searchsorted(starts, a, side="right")) - 1
        if i >= 0 and cbs[i][0] <= a and b <= cbs[i][1]:
            inner += b - a
    return float(sum(b - a for a, b in cbs)), inner


def idle_gaps(evs: list, top: int = 12) -> dict:
    """Where a device sat idle: every gap in the union of its kernels' intervals, keyed by the
    pair (the key of the event that ended last before it → the key of the event after it).

    ``evs``: ``(start_ns, end_ns, key)`` of one device, all its stream lines together (events
    inside a command buffer may be left in: they lie within its span). Returns the idle total
    [ns], the number of gaps, their histogram (``hist``: count and total per size class, µs)
    and the ``top`` pairs by idle total as ``(prev → next, ns, count)``. A gap is what the
    device waited for before the next event could start: a launch, a host round trip (a while
    loop's predicate, a conditional's branch index), a copy; reading both ends says which."""
    pairs, total, n = {}, 0.0, 0
    edges = (1e3, 5e3, 20e3, 100e3, np.inf)
    hist = {e: [0, 0.0] for e in edges}
    end, prev = -np.inf, None
    for a, b, key in sorted(evs):
        if prev is not None and a > end:
            g = a - end
            total, n = total + g, n + 1
            k = f"{prev} -> {key}"
            t, c = pairs.get(k, (0.0, 0))
            pairs[k] = (t + g, c + 1)
            cls = next(e for e in edges if g < e)
            hist[cls][0] += 1
            hist[cls][1] += g
        if b > end:
            end, prev = b, key
    names = ["<1", "1-5", "5-20", "20-100", ">100"]
    return dict(idle_ns=total, n_gaps=n,
                hist={nm: dict(n=c, ns=t) for nm, (c, t) in zip(names, hist.values(), strict=True)},
                top=[(k, t, c) for k, (t, c) in sorted(pairs.items(), key=lambda kv: -kv[1][0])
                     [:top]])


def kernel_breakdown(run, hlo: str, trace_dir: str, batch: int, steps: int,
                     untraced_s: float | None = None, depth: int = 6,
                     top_ops: int = 60) -> dict:
    """Device time of one ``run()`` by named scope, from a ``jax.profiler`` trace.

    Every kernel the device executed (GPU: the events on the ``/device:GPU:*`` planes' stream
    lines; CPU: the thunks with an ``hlo_op``) is attributed, through its ``hlo_op`` and the
    optimized HLO's metadata, to the controller's ``hqp.*`` scopes. GPU kernels without an
    ``hlo_op`` (the cuBLAS / cuSOLVER kernels a custom call launches) are counted under
    ``(library kernels: no hlo_op)``, by kernel name in ``library_top``. Returns per scope the
    summed kernel time [ns], the same per env-step and the kernel launches per time step; plus
    ``top_ops``, the ``top_ops`` HLO ops with the most device time (an op's launches summed;
    ops keyed by name, so same-named ops of other executables or devices in the trace add up;
    library kernels as the one ``(library kernels: no hlo_op)`` entry), each with its scope,
    and ``rest_ops``, the other ops together (how many, their time per env-step, launches per
    time step and mean time per launch [ns]: the long tail of small kernels);
    the busy time (the union of the kernels' intervals) and the run's wall time, so that idle
    gaps (launch latency, host work) show as their difference; on a GPU ``idle`` (one
    :func:`idle_gaps` per device) says where those gaps are, and ``command_buffer_span_ns`` /
    ``command_buffer_kernels_ns`` (:func:`command_buffer_cover`) whether the graphs' kernels
    overlap. Times are self times: an event
    that contains others on its line (a CPU loop thunk's body, a GPU command buffer's
    kernels) loses theirs (other GPU kernels that overlap are concurrent); with several
    devices they are summed over them. ``untraced_s`` (the timed run's wall time) gives
    ``profiler_slowdown``. Caveats: on the CPU the profiler costs ~2 µs per thunk (measured on
    the dev box: the traced run 2.6× the untraced one), so there the figures overstate
    thunk-heavy scopes and rank them only roughly; read the launch counts. On a GPU the
    kernel durations come from CUPTI and are not inflated; XLA's command buffers (CUDA graphs)
    show as ``command_buffer_N`` events with no scope, so for a breakdown by scope run with
    ``XLA_FLAGS=--xla_gpu_enable_command_buffer=`` (which changes the program's launches)."""
    import glob

    import jax
    from jax.profiler import ProfileData

    scopes = hlo_scopes(hlo)
    os.makedirs(trace_dir, exist_ok=True)
    jax.profiler.start_trace(trace_dir)
    try:
        t0 = time.perf_counter()
        jax.block_until_ready(run())
        wall = time.perf_counter() - t0
    finally:
        jax.profiler.stop_trace()
    found = glob.glob(os.path.join(trace_dir, "**", "*.xplane.pb"), recursive=True)
    if not found:
        return dict(error=f"jax.profiler wrote no .xplane.pb under {trace_dir}")
    path = max(found, key=os.path.getmtime)
    pd = ProfileData.from_file(path)
    gpu = [pl for pl in pd.planes if pl.name.startswith("/device:GPU")]
    by, unmatched, library, per_op, busy = {}, {}, {}, {}, 0.0
    gaps, cb_span, cb_inner = [], 0.0, 0.0
    for pl in gpu or [pl for pl in pd.planes if pl.name.startswith("/host:CPU")]:
        plane_ivs = []  # GPU busy: the union over the plane's stream lines
        keyed = []  # GPU: (start, end, key) of the plane's events, for idle_gaps
        for line in pl.lines:
            if gpu and not line.name.startswith("Stream"):
                continue  # derived lines ("XLA Ops", ...) repeat the stream's events
            evs = []
            for ev in line.events:
                if ev.name.startswith("end:"):
                    continue
                op = dict(ev.stats).get("hlo_op")
                if op is None and gpu:  # a library kernel (cuBLAS, cuSOLVER) of a custom call
                    library[ev.name] = library.get(ev.name, 0) + ev.duration_ns
                    op = LIBRARY
                if op is not None:
                    evs.append([ev.start_ns, ev.end_ns, op, ev.duration_ns])
            line_busy = self_times(evs, nested_only_in_command_buffers=bool(gpu))
            plane_ivs += [(e[0], e[1]) for e in evs]
            busy += 0.0 if gpu else line_busy  # CPU: per thread, summed
            for a0, b0, op, t_self in evs:
                key = op if op == LIBRARY else scope_key(scopes.get(op), depth)
                if gpu:  # a graph by its name (it carries no scope of its own)
                    keyed.append((a0, b0, op if op.startswith("command_buffer")
                                  else short_scope(key)))
                if op not in scopes and op != LIBRARY:
                    unmatched[op] = unmatched.get(op, 0) + t_self
                t, n = by.get(key, (0.0, 0))
                by[key] = (t + t_self, n + 1)
                t, n, _ = per_op.get(op, (0.0, 0, key))
                per_op[op] = (t + t_self, n + 1, key)
        busy += interval_union(plane_ivs) if gpu else 0.0  # GPU: per device, over its streams
        if gpu:  # over the plane's lines: a graph's kernels may run on other streams
            span, inner = command_buffer_cover(keyed)
            cb_span, cb_inner = cb_span + span, cb_inner + inner
            gaps.append(idle_gaps(keyed))
    n_env_steps = batch * steps
    rows = {k: dict(ns=t, ns_per_env_step=t / n_env_steps, launches_per_step=n / steps)
            for k, (t, n) in sorted(by.items(), key=lambda kv: -kv[1][0])}
    ranked = sorted(per_op.items(), key=lambda kv: -kv[1][0])
    tail = [(t, n) for _, (t, n, _) in ranked[top_ops:]]
    rest_t, rest_n = sum(t for t, _ in tail), sum(n for _, n in tail)
    rest = dict(n_ops=len(tail), ns_per_env_step=rest_t / n_env_steps,
                launches_per_step=rest_n / steps, ns_per_launch=rest_t / rest_n if rest_n else 0.0)
    return dict(trace=path, wall_s=wall, untraced_wall_s=untraced_s,
                profiler_slowdown=None if not untraced_s else wall / untraced_s,
                n_devices=len(gpu) or 1, busy_ns=busy, busy_ns_per_env_step=busy / n_env_steps,
                wall_ns_per_env_step=1e9 * wall / n_env_steps, by_scope=rows,
                unmatched_ns=sum(unmatched.values()),
                unmatched_top=sorted(unmatched.items(), key=lambda kv: -kv[1])[:10],
                top_ops=[dict(op=op, scope=key, ns_per_env_step=t / n_env_steps,
                              launches_per_step=n / steps)
                         for op, (t, n, key) in ranked[:top_ops]],
                rest_ops=rest,
                library_top=sorted(library.items(), key=lambda kv: -kv[1])[:10],
                command_buffer_span_ns=cb_span, command_buffer_kernels_ns=cb_inner,
                idle=gaps)


def print_idle(br: dict, n_env_steps: int, steps: int) -> None:
    """The idle gaps and the command buffers' cover of a :func:`kernel_breakdown`, printed."""
    if br["command_buffer_span_ns"]:
        print(f"    command buffers: span {br['command_buffer_span_ns'] / n_env_steps:.1f} ns, "
              f"kernels inside {br['command_buffer_kernels_ns'] / n_env_steps:.1f} ns "
              "per env-step", file=sys.stderr)
    for dev, g in enumerate(br["idle"]):
        hist = ", ".join(f"{k} µs: {h['n'] / steps:.1f}/step {h['ns'] / n_env_steps:.1f} ns"
                         for k, h in g["hist"].items() if h["n"])
        print(f"    device {dev} idle {g['idle_ns'] / n_env_steps:.1f} ns per env-step in "
              f"{g['n_gaps'] / steps:.1f} gaps per step ({hist}); largest by pair:",
              file=sys.stderr)
        for k, t, c in g["top"]:
            print(f"    {t / n_env_steps:9.1f} ns  {c / steps:7.1f} gaps/step  {k[:150]}",
                  file=sys.stderr)


def quality(mt, steps):
    """What the rollouts achieved, so that two solver settings compare on more than speed:
    the frames' RMS / max position error pooled over envs and frames [mm], the share of
    env-steps with a level QP not solved (status bit), the envs whose state went
    non-finite."""
    rms, mx_ = np.asarray(mt.rms_err), np.asarray(mt.max_err)
    return dict(rms_err_mm_median=float(np.median(rms)),
                rms_err_mm_p99=float(np.quantile(rms, 0.99)),
                max_err_mm_max=float(np.max(mx_)),
                not_solved_frac=float(np.mean(np.asarray(mt.n_not_solved))) / steps,
                sat_frac_mean=float(np.mean(np.asarray(mt.sat_frac))),
                n_nonfinite_envs=int(np.sum(np.asarray(mt.nonfinite))))


def memory_of(compiled) -> dict | None:
    """The compiled program's memory analysis (bytes per device), or None."""
    try:
        ma = compiled.memory_analysis()
    except Exception:  # noqa: BLE001 - not every backend implements it
        return None
    if ma is None:
        return None
    return {k: int(getattr(ma, k)) for k in (
        "argument_size_in_bytes", "output_size_in_bytes", "temp_size_in_bytes",
        "generated_code_size_in_bytes") if hasattr(ma, k)}


def need_bytes(mem: dict | None) -> int | None:
    """Device bytes a program needs at once: arguments + outputs + temporaries."""
    if not mem or "temp_size_in_bytes" not in mem:
        return None
    return sum(mem.get(k, 0) for k in ("argument_size_in_bytes", "output_size_in_bytes",
                                       "temp_size_in_bytes"))


def device_memory_limit(dev, override_mib: float | None) -> int | None:
    """``override_mib`` in bytes, else the device's ``bytes_limit`` (None where not reported)."""
    if override_mib is not None:
        return int(override_mib * 2**20)
    try:
        return int(dev.memory_stats()["bytes_limit"])
    except Exception:  # noqa: BLE001 - the CPU reports no memory stats
        return None


def predict_largest(fit: list[tuple[int, int]], budget: float, max_factor: int = 256) -> int:
    """The largest ``b_max * 2**k`` (0 <= k, ``2**k <= max_factor``) whose memory, on the line
    through the two largest measured ``(batch, bytes)`` points (through the origin if one, or
    if memory did not grow between them), stays within ``budget``; ``b_max`` itself if even it
    does not (it ran, so it fits)."""
    fit = sorted(fit)
    (b1, m1) = fit[-1]
    if len(fit) > 1 and fit[-2][0] < b1 and fit[-2][1] < m1:
        b0, m0 = fit[-2]
        slope = (m1 - m0) / (b1 - b0)
        base = m1 - slope * b1
    else:  # one point, or memory flat / falling between the two: through the origin
        slope, base = max(m1, 1) / b1, 0.0
    b = b1
    while b < max_factor * b1 and base + slope * 2 * b <= budget:
        b *= 2
    return b


def is_oom(e: BaseException) -> bool:
    msg = str(e)
    return any(s in msg for s in ("RESOURCE_EXHAUSTED", "Out of memory", "out of memory",
                                  "OOM", "Failed to allocate"))


def main(argv=None) -> int:
    a = parse_args(argv)
    import jax

    if a.x64:
        jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    from mujoco import mjx

    from hqp_jax import controller, dynamics, sim
    from hqp_jax import robot as robot_mod

    devices = tuple(jax.devices())
    nd = len(devices)
    robot = robot_mod.load()
    mx = dynamics.put_model(robot)
    from hqp_jax import ipm, qp

    if a.solver == "ipm":
        solver = ipm.IPMSettings() if a.ipm_iters is None else ipm.IPMSettings(iters=a.ipm_iters)
    else:
        solver = qp.ADMMSettings(grad="implicit") if a.admm_iters is None else qp.ADMMSettings(
            iters=a.admm_iters, grad="implicit")  # the benchmark takes no derivative
    fallback_kw = ({} if a.fallback_capacity is None
                   else {"fallback_capacity": a.fallback_capacity})
    if a.repair_iters is not None:
        fallback_kw["repair_iters"] = a.repair_iters
    ctrl = controller.paper_controller(robot, a.formulation, qp=solver,
                                       warm_active_set=not a.no_warm_active_set,
                                       batch_axis=None if a.no_compact else sim.BATCH_AXIS,
                                       held_capacity=a.held_capacity, kkt=a.kkt,
                                       fallback=not a.no_fallback, **fallback_kw,
                                       null_space=a.null_space, native=a.native,
                                       admm_impl=a.admm_impl)
    ref = sim.home_tracking(ctrl, mx)
    act = np.asarray(robot.act_dof)
    gear = np.asarray(robot.gear)
    steps = a.steps

    def physics_env(mx, e):
        # Gravity compensation with the previous step's bias forces (computed by mjx.forward
        # inside mjx.step anyway), so the arms do not fall; no controller.
        d0 = mjx.make_data(mx).replace(qpos=e.qpos0, qvel=e.qvel0)

        def body(d, _):
            d = mjx.step(mx, d.replace(ctrl=d.qfrc_bias[act] / jnp.asarray(gear, d.qpos.dtype)))
            return d, None

        d, _ = jax.lax.scan(body, d0, None, length=steps)
        return d.qpos, d.qvel

    info = dict(
        device=str(devices[0].device_kind), platform=devices[0].platform, n_devices=nd,
        jax=jax.__version__, host=platform.node(), formulation=a.formulation, steps=steps,
        solver=repr(solver), warm_active_set=not a.no_warm_active_set,
        compacted_fallback=not a.no_compact, held_capacity=a.held_capacity,
        fallback=not a.no_fallback, fallback_capacity=ctrl.config.fallback_capacity,
        repair_iters=ctrl.config.repair_iters,
        kkt=a.kkt, null_space=a.null_space, native=a.native,
        dtype="float64" if a.x64 else "float32", repeats=a.repeats,
        xla_flags=os.environ.get("XLA_FLAGS", ""), results=[],
    )
    print(f"[bench_gpu] {nd} x {info['device']} ({info['platform']}), jax {jax.__version__}, "
          f"{info['dtype']}, {a.formulation}, {steps} steps/run", file=sys.stderr)

    def compile_fn(fn, args):
        t0 = time.perf_counter()
        compiled = fn.lower(*args).compile()
        return compiled, time.perf_counter() - t0, memory_of(compiled)

    def measure(fn, args, batch, pre=None):
        compiled, t_compile, mem = pre if pre is not None else compile_fn(fn, args)
        hlo = compiled.as_text() or ""
        # Static instruction counts of the optimized program (every loop body once): how many
        # kernels (fusions, library and custom calls) a step launches, and the loops around them.
        kernels = {k: len(re.findall(pat, hlo)) for k, pat in (
            ("fusion", r" fusion\("), ("custom_call", r" custom-call\("), ("while", r" while\("),
            ("conditional", r" conditional\("))}
        out = jax.block_until_ready(compiled(*args))  # warm-up (allocations, autotuning)
        best = np.inf
        for _ in range(a.repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(compiled(*args))
            best = min(best, time.perf_counter() - t0)
        rec = dict(compile_s=t_compile, run_s=best, env_steps_per_s=batch * steps / best,
                   memory_analysis=mem, hlo_instructions=kernels)
        if isinstance(out, sim.Rollout):  # how often the interior point ran, and how well
            mt = out.metrics
            rec["full_solve_frac"] = float(np.mean(np.asarray(mt.n_full_solve))) / steps
            rec["quality"] = quality(mt, steps)
        if a.trace:
            name = f"b{batch}" if isinstance(out, sim.Rollout) else f"b{batch}_physics"
            os.makedirs(a.trace, exist_ok=True)  # the optimized HLO, to map a kept trace's ops
            with open(os.path.join(a.trace, f"{name}.hlo.txt"), "w") as f:
                f.write(hlo)
            rec["kernels"] = br = kernel_breakdown(
                lambda: compiled(*args), hlo, os.path.join(a.trace, name),
                batch, steps, untraced_s=best)
            if "error" in br:
                print(f"[bench_gpu] --trace: {br['error']}", file=sys.stderr)
            else:
                print(f"[bench_gpu] {name} kernel time per env-step, traced run "
                      f"(busy {br['busy_ns_per_env_step']:.0f} of wall "
                      f"{br['wall_ns_per_env_step']:.0f} ns; untraced wall "
                      f"{1e9 * best / (batch * steps):.0f} ns):", file=sys.stderr)
                for k, r in br["by_scope"].items():
                    print(f"    {r['ns_per_env_step']:9.1f} ns  "
                          f"{r['launches_per_step']:7.1f} launches/step  {k}", file=sys.stderr)
                for k, t in br["library_top"][:5]:
                    print(f"    {t / (batch * steps):9.1f} ns  library kernel {k[:90]}",
                          file=sys.stderr)
                top_ns = sum(o["ns_per_env_step"] for o in br["top_ops"])
                r = br["rest_ops"]
                print(f"    the {len(br['top_ops'])} largest ops {top_ns:.1f} ns; the other "
                      f"{r['n_ops']} {r['ns_per_env_step']:.1f} ns in "
                      f"{r['launches_per_step']:.1f} launches/step "
                      f"({r['ns_per_launch'] / 1e3:.2f} µs per launch)", file=sys.stderr)
                print_idle(br, batch * steps, steps)
        return rec

    def layout(batch):
        """``(chunk, None)``, or ``(None, why)`` when the batch cannot be laid out."""
        if batch % nd:
            return None, f"not divisible by {nd} devices"
        per_dev = batch // nd
        chunk = min(a.chunk if a.chunk else sim.default_chunk(batch, devices), per_dev)
        if per_dev % chunk:
            return None, f"{per_dev} envs/device not a multiple of chunk {chunk}"
        return chunk, None

    def controlled_fn(batch, chunk):
        inputs = sim.random_inputs(robot, batch, seed=0)
        fn = sim.rollout_fn(ctrl, steps, (), chunk if chunk < batch // nd else None, devices)
        return fn, sim.shard_args(devices, mx, inputs, ref), inputs

    def run_batch(row, chunk, pre=None):
        """Fills ``row`` (``batch``, ``chunk``): controlled (and physics) measured at its
        batch; raises on out-of-memory, leaving what was measured in ``row``.
        ``pre``: ``(fn, args, inputs, compile_fn(fn, args))`` of the controlled rollout."""
        batch = row["batch"]
        fn, args, inputs, comp = pre if pre is not None else (*controlled_fn(batch, chunk), None)
        row["controlled"] = measure(fn, args, batch, comp)
        if not a.skip_physics:
            pfn = sim.batch_fn(physics_env, chunk if chunk < batch // nd else None, devices)
            row["physics"] = measure(pfn, sim.shard_args(devices, mx, inputs), batch)
        try:
            stats = devices[0].memory_stats()
        except Exception:  # noqa: BLE001 - CPU has none
            stats = None
        if stats:
            row["memory_stats"] = {k: int(v) for k, v in stats.items()
                                   if k in ("peak_bytes_in_use", "bytes_in_use",
                                            "bytes_limit", "largest_alloc_size")}
        c = row["controlled"]
        msg = (f"[bench_gpu] batch {batch}: controlled {c['env_steps_per_s']:.3g} env-steps/s "
               f"(full solves in {c.get('full_solve_frac', float('nan')):.2%} of env-steps; "
               f"{c.get('quality')})")
        if "physics" in row:
            msg += f", physics {row['physics']['env_steps_per_s']:.3g}"
        print(msg, file=sys.stderr)
        return row

    def save():  # after every row: a run cut short by a timeout keeps what it measured
        info["largest_batch_that_fit"] = largest
        if a.json:
            with open(a.json, "w") as f:
                json.dump(info, f, indent=1)

    largest, oom = None, False
    for batch in a.batches:
        chunk, why = layout(batch)
        if why:
            print(f"[bench_gpu] skip batch {batch}: {why}", file=sys.stderr)
            continue
        row = dict(batch=batch, chunk=chunk)
        try:
            run_batch(row, chunk)
        except Exception as e:  # noqa: BLE001
            if not is_oom(e):
                raise
            row["oom"] = str(e).splitlines()[0][:300]
            info["results"].append(row)
            save()
            print(f"[bench_gpu] batch {batch}: out of memory, stopping", file=sys.stderr)
            oom = True
            break
        info["results"].append(row)
        largest = batch if largest is None else max(largest, batch)
        save()

    if a.largest and (oom or largest is None):
        info["largest_search"] = dict(error="a listed batch ran out of memory" if oom else
                                      "no listed batch ran")
        print(f"[bench_gpu] --largest: skipped, {info['largest_search']['error']}",
              file=sys.stderr)
    elif a.largest:
        limit = device_memory_limit(devices[0], a.memory_limit)
        fit = [(r["batch"], need_bytes(r["controlled"]["memory_analysis"]))
               for r in info["results"] if "controlled" in r]
        search = dict(limit_bytes=limit, measured=fit, tried=[])
        info["largest_search"] = search
        if limit is None or any(b is None for _, b in fit):
            search["error"] = ("the device reports no memory limit: pass --memory-limit"
                               if limit is None else "no compiled memory analysis on this "
                               "backend")
            print(f"[bench_gpu] --largest: {search['error']}", file=sys.stderr)
        else:
            cand = predict_largest(fit, 0.9 * limit)
            search["predicted"] = cand
            top = max(b for b, _ in fit)
            while cand > top:
                chunk, why = layout(cand)
                need = pre = None
                if not why:
                    try:
                        fn, args, inputs = controlled_fn(cand, chunk)
                        comp = compile_fn(fn, args)
                        need, pre = need_bytes(comp[2]), (fn, args, inputs, comp)
                    except Exception as e:  # noqa: BLE001
                        if not is_oom(e):
                            raise
                        why = "out of memory placing the inputs or compiling"
                    if need is not None and need > 0.9 * limit:
                        why, pre = f"needs {need / 2**20:.0f} MiB", None
                search["tried"].append(dict(batch=cand, need_bytes=need, rejected=why))
                if not why:
                    row = dict(batch=cand, chunk=chunk)
                    try:
                        info["results"].append(run_batch(row, chunk, pre))
                        largest = cand
                        save()
                        break
                    except Exception as e:  # noqa: BLE001
                        if not is_oom(e):
                            raise
                        search["tried"][-1]["rejected"] = "out of memory while running"
                        search["tried"][-1]["partial"] = {k: v for k, v in row.items()
                                                          if k in ("controlled", "physics")}
                fn = args = inputs = comp = pre = None  # free this candidate's buffers first
                print(f"[bench_gpu] --largest: batch {cand} rejected "
                      f"({search['tried'][-1]['rejected']})", file=sys.stderr)
                cand //= 2
        print(f"[bench_gpu] --largest: {largest}", file=sys.stderr)

    hdr = (f"{'batch':>8} {'ctrl compile s':>14} {'ctrl steps/s':>13} {'phys compile s':>14} "
           f"{'phys steps/s':>13} {'slowdown':>9} {'peak MiB':>9}")
    print(hdr)
    print("-" * len(hdr))
    for r in info["results"]:
        if "oom" in r:
            print(f"{r['batch']:>8}  out of memory")
            continue
        c, p = r["controlled"], r.get("physics")
        peak = r.get("memory_stats", {}).get("peak_bytes_in_use")
        print(f"{r['batch']:>8} {c['compile_s']:>14.1f} {c['env_steps_per_s']:>13.4g} "
              f"{(p['compile_s'] if p else float('nan')):>14.1f} "
              f"{(p['env_steps_per_s'] if p else float('nan')):>13.4g} "
              f"{(p['env_steps_per_s'] / c['env_steps_per_s'] if p else float('nan')):>9.1f} "
              f"{(peak / 2**20 if peak else float('nan')):>9.0f}")
    print(f"largest batch that fit: {largest}")
    save()
    return 0


if __name__ == "__main__":
    sys.exit(main())
