#!/usr/bin/env python
"""Where a batched control step spends its time: physics, dynamics terms, cascade, kernels.

For one batch size (``--batch``) and the same random states of the bundled dual-arm model, each
component below is ``jit(vmap(...))``-compiled ahead of time (compile time reported separately)
and timed as the median of ``--repeats`` calls after a warm-up call:

* ``physics``: one ``mjx.step`` (the physics-only rollout's per-step cost);
* ``terms``: the MJX smooth stages + ``dynamics.Terms`` (M, h, frame Jacobians, J̇q̇);
* ``rows``: the paper's task rows from the terms;
* ``cascade[VARIANT]``: ``cascade.solve`` on those rows for every ``--variants`` entry
  (``ipm`` = default interior point 50 it. + warm active set, ``ipm-compact`` = the same with
  the interior point only for the envs whose warm active set failed, ``ipm-nowarm``,
  ``ipmN-nowarm`` = N iterations, ``admm``, ``admmN``, ``osf``; a ``-capK`` suffix sets
  ``CascadeConfig.held_capacity = K``, ``-cap99`` keeps every row, ``-sweep`` / ``-lu`` /
  ``-fused`` set ``kkt``, ``-gs`` / ``-eigh`` set ``null_space`` to ``"gram_schmidt"`` /
  ``"eigh"``; unset, both are ``"auto"``; ADMM variants run their levels through the fused
  kernel on a GPU, ``-xla`` through ``hqp_jax.qp.solve``), ``hqp`` variants with an ``hqp:``
  prefix; each controls the same states twice (a cold step, then timed: the step
  warm-started from the cold step's state, as in a rollout);
* kernels at the level-QP sizes: the null space of a level's pins (57 × 15 rows,
  ``nullspace.null_basis`` by ``eigh`` and by Gram–Schmidt), ``eigh``, ``cholesky``,
  ``cho_solve``, ``lu_solve`` of 15×15 and 45×45 (the fast path's KKT) matrices, and one
  level-1 QP (15 vars, 30 rows) by the interior point.

Per component: µs per batched call and ns per env. A step of the controlled rollout costs about
``terms + rows + cascade + physics``. ``--json PATH`` writes everything.

    python scripts/profile_step.py --batch 16384 --json out/profile_gpu.json     # H100 / H200
    python scripts/profile_step.py --batch 64 --repeats 5                          # dev CPU
"""

from __future__ import annotations

import argparse
import json
import pathlib
import platform
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

DEFAULT_VARIANTS = "ipm,ipm-compact,ipm-nowarm,ipm20-nowarm,admm,admm100,osf"


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--batch", type=int, default=4096)
    p.add_argument("--variants", default=DEFAULT_VARIANTS,
                   help=f"comma-separated cascade variants (default {DEFAULT_VARIANTS})")
    p.add_argument("--repeats", type=int, default=20)
    p.add_argument("--no-kernels", action="store_true", help="skip the kernel micro-benchmarks")
    p.add_argument("--x64", action="store_true")
    p.add_argument("--json")
    return p.parse_args(argv)


def config_of(variant: str) -> tuple[str, dict]:
    """``[hqp:]NAME`` -> (formulation, CascadeConfig keyword arguments)."""
    from hqp_jax import ipm, qp

    formulation, _, name = variant.rpartition(":")
    formulation = formulation or "rhqp"
    if name == "osf":
        return "osf", {}
    from hqp_jax import sim

    base, *flags = name.split("-")
    warm = "nowarm" not in flags
    compact = "compact" in flags
    caps = [int(f[3:]) for f in flags if f.startswith("cap") and f[3:].isdigit()]
    if set(flags) - {"nowarm", "compact", "sweep", "lu", "fused", "gs", "eigh", "xla"} - {
            f"cap{c}" for c in caps}:
        raise SystemExit(f"unknown variant {variant!r}")
    if base.startswith("ipm"):
        it = int(base[3:]) if base[3:] else None
        solver = ipm.IPMSettings() if it is None else ipm.IPMSettings(iters=it)
    elif base.startswith("admm"):
        it = int(base[4:]) if base[4:] else None
        # implicit gradients (none are taken here): on a GPU the levels then run through the
        # fused kernel (CascadeConfig.admm_impl="auto"; "-xla" keeps hqp_jax.qp.solve)
        solver = qp.ADMMSettings(grad="implicit", **({} if it is None else dict(iters=it)))
    else:
        raise SystemExit(f"unknown variant {variant!r}")
    kw = dict(qp=solver, warm_active_set=warm, batch_axis=sim.BATCH_AXIS if compact else None)
    if caps:
        kw["held_capacity"] = caps[-1]
    if "xla" in flags:
        kw["admm_impl"] = "xla"
    for flag, key, value in (("sweep", "kkt", "sweep"), ("lu", "kkt", "lu"),
                             ("fused", "kkt", "fused"), ("gs", "null_space", "gram_schmidt"),
                             ("eigh", "null_space", "eigh")):
        if flag in flags:
            kw[key] = value
    return formulation, kw


def main(argv=None) -> int:
    a = parse_args(argv)
    import jax

    if a.x64:
        jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np
    from mujoco import mjx

    from hqp_jax import active_set_kernel, controller, dynamics, ipm, qp_kernel, sim
    from hqp_jax import qp as qpmod
    from hqp_jax import robot as robot_mod

    robot = robot_mod.load()
    mx = dynamics.put_model(robot)
    B = a.batch
    inputs = sim.random_inputs(robot, B, seed=0, qpos_noise=0.3)
    rng = np.random.default_rng(1)
    dtype = inputs.qpos0.dtype
    qvel = jnp.asarray(rng.normal(0, 0.3, (B, robot.nv)), dtype)
    dev = jax.devices()[0]
    out = dict(device=str(dev.device_kind), platform=dev.platform, jax=jax.__version__,
               host=platform.node(), batch=B, dtype=str(dtype), repeats=a.repeats,
               components={})
    print(f"[profile] {dev.device_kind} ({dev.platform}), batch {B}, {dtype}", file=sys.stderr)

    def timeit(name, fn, *args, prepare=None):
        """Compile ``fn`` for ``args`` (timed separately), optionally replace the arguments by
        ``prepare(compiled, args)``, then time the compiled call."""
        t0 = time.perf_counter()
        compiled = jax.jit(fn).lower(*args).compile()
        t_compile = time.perf_counter() - t0
        if prepare is not None:
            args = prepare(compiled, args)
        jax.block_until_ready(compiled(*args))
        ts = []
        for _ in range(a.repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(compiled(*args))
            ts.append(time.perf_counter() - t0)
        med = float(np.median(ts))
        rec = dict(median_us=med * 1e6, min_us=float(np.min(ts)) * 1e6, compile_s=t_compile,
                   ns_per_env=med * 1e9 / B)
        out["components"][name] = rec
        print(f"{name:>26}: {med * 1e6:10.1f} µs/call  {rec['ns_per_env']:9.1f} ns/env  "
              f"(compile {t_compile:.1f} s)", flush=True)
        return compiled(*args)

    def failed(name, e):
        msg = f"{type(e).__name__}: {str(e)[:2000]}"
        out["components"][name] = dict(error=msg)
        print(f"{name:>26}: FAILED {msg[:400]}", flush=True)

    d0 = mjx.make_data(mx)

    def physics(q, v):
        d = mjx.step(mx, d0.replace(qpos=q, qvel=v))
        return d.qpos, d.qvel

    timeit("physics", jax.vmap(physics), inputs.qpos0, qvel)
    terms_fn = dynamics.make_mjx_terms(robot, mx)
    terms = timeit("terms", jax.vmap(terms_fn), inputs.qpos0, qvel)

    base = controller.paper_controller(robot)
    params = jax.vmap(lambda t: base.default_params(t))(terms)
    # Targets off the current pose (a tracking error, so the torque box can be active).
    off = jnp.asarray(rng.normal(0, 0.05, (B, 3)), dtype)
    targets = list(params.targets)
    targets[0] = tuple(t._replace(pos=t.pos + off) for t in targets[0])
    params = params._replace(targets=tuple(targets))
    timeit("rows", jax.vmap(base.rows), terms, params)

    for variant in [v for v in a.variants.split(",") if v]:
        formulation, kw = config_of(variant)
        ctrl = controller.paper_controller(robot, formulation, **kw)
        state = jax.vmap(lambda _, c=ctrl: c.init_state())(jnp.arange(B))

        def step(t, p, s, ctrl=ctrl):
            tau, info, s2 = ctrl.control(t, p, s)
            fast = jnp.stack([li.fast for li in info.levels]) if info.levels else jnp.zeros(0)
            return tau, fast, s2

        def cold_step(compiled, args):  # the timed call is warm-started from a cold step
            t, p, s = args
            return t, p, compiled(t, p, s)[2]

        try:
            _, fast, _ = timeit(f"cascade[{variant}]", jax.vmap(step, axis_name=sim.BATCH_AXIS),
                                terms, params, state, prepare=cold_step)
        except Exception as e:  # noqa: BLE001 - one failing variant must not lose the rest
            failed(f"cascade[{variant}]", e)
            continue
        if fast.size:
            out["components"][f"cascade[{variant}]"]["fast_fraction"] = float(jnp.mean(fast))

    if not a.no_kernels:
        # The pins of the regularization level: two frame tasks (12 rows), joint damping (15)
        # (half of its rows zero here) and 30 bound rows of which ~10 % are frozen.
        from hqp_jax import nullspace

        Rk = np.asarray(rng.normal(size=(B, 57, 15)))
        Rk[:, 27:] *= rng.uniform(size=(B, 30, 1)) < 0.1
        Rk[:, 12:27] *= rng.uniform(size=(B, 15, 1)) < 0.5
        Rk = jnp.asarray(Rk, dtype)
        for meth in ("eigh", "gram_schmidt"):
            timeit(f"null_basis 57x15 ({meth})", jax.vmap(
                lambda R, m=meth: nullspace.null_basis(R, 15, 1e-11, m)), Rk)
        for n in (15, 45):  # level-QP Hessians, the fast path's KKT matrices (n + m)
            X = jnp.asarray(rng.normal(size=(B, n, n)), dtype)
            S = X @ jnp.swapaxes(X, 1, 2) + n * jnp.eye(n, dtype=dtype)
            b = jnp.asarray(rng.normal(size=(B, n)), dtype)
            timeit(f"eigh {n}x{n}", jax.vmap(jnp.linalg.eigh), S)
            timeit(f"cholesky {n}x{n}", jax.vmap(jnp.linalg.cholesky), S)
            L = jax.vmap(jnp.linalg.cholesky)(S)
            timeit(f"cho_solve {n}x{n}", jax.vmap(
                lambda L, b: jax.scipy.linalg.cho_solve((L, True), b)), L, b)
            timeit(f"lu_solve {n}x{n}", jax.vmap(jnp.linalg.solve), S, b)
            timeit(f"matvec {n}x{n}", jax.vmap(jnp.dot), S, b)
        # One level-1 rhqp QP: 15 variables, torque box + acceleration rows (30).
        n, m = 15, 30
        A = jnp.asarray(rng.normal(size=(B, m, n)), dtype)
        X = jnp.asarray(rng.normal(size=(B, 12, n)), dtype)
        P = X.transpose(0, 2, 1) @ X + 1e-3 * jnp.eye(n, dtype=dtype)
        q = jnp.asarray(rng.normal(size=(B, n)), dtype)
        lo = -jnp.ones((B, m), dtype)
        problem = qpmod.QP(P=P, q=q, A=A, l=lo, u=-lo)
        lower = jnp.zeros((B, m), bool).at[:, :3].set(True)  # 3 held rows
        for cap, meth in ((None, "lu"), (15, "lu"), (8, "lu"), (15, "sweep"), (8, "sweep"),
                          (15, "fused")):
            name = f"active_set level QP (capacity {cap or m}, {meth})"
            try:
                timeit(name, jax.vmap(lambda pr, lo, c=cap, k=meth: qpmod.active_set_solve(
                    pr, lo, jnp.zeros_like(lo), capacity=c, kkt_method=k)[0]), problem, lower)
            except Exception as e:  # noqa: BLE001
                failed(name, e)
        # The fused step at one warp per env (its default is 2; the sweep kernel runs 1, and
        # for qp_kernel 1 warp was the fastest of 1/2/4 on an H200, 2026-12-15).
        name = "active_set level QP (capacity 15, fused, 1 warp)"
        try:
            timeit(name, jax.vmap(lambda pr, lo: active_set_kernel.solve(
                pr, lo, jnp.zeros_like(lo), capacity=15, num_warps=1)[0]), problem, lower)
        except Exception as e:  # noqa: BLE001
            failed(name, e)
        # The two KKT methods on the same guesses: same certificate, x to float32 round-off.
        try:
            both = [jax.jit(jax.vmap(lambda pr, lo, k=k: qpmod.active_set_solve(
                pr, lo, jnp.zeros_like(lo), capacity=15, kkt_method=k)))(problem, lower)
                for k in ("lu", "sweep", "fused")]
            (xl, _, okl), (xs, _, oks), (xf, _, okf) = both
            scale = 1.0 + jnp.max(jnp.abs(xl), axis=1)
            out["kkt_agreement"] = dict(
                same_certificate=float(jnp.mean(okl == oks)), certified_lu=float(jnp.mean(okl)),
                max_x_diff_rel=float(jnp.max(jnp.abs(xl - xs).max(axis=1) / scale)),
                median_x_diff_rel=float(jnp.median(jnp.abs(xl - xs).max(axis=1) / scale)),
                fused_same_certificate_as_sweep=float(jnp.mean(okf == oks)),
                fused_max_x_diff_rel_to_sweep=float(jnp.max(jnp.abs(xf - xs).max(axis=1)
                                                            / scale)))
            print(f"[profile] kkt lu vs sweep: {out['kkt_agreement']}", flush=True)
        except Exception as e:  # noqa: BLE001
            failed("kkt_agreement", e)
        for it in (50, 20):
            s = ipm.IPMSettings(iters=it)
            timeit(f"ipm level QP ({it} it.)",
                   jax.vmap(lambda pr, s=s: ipm.solve(pr, s).x), problem)
        timeit("admm level QP (default)",
               jax.vmap(lambda pr: qpmod.solve(pr, qpmod.ADMMSettings()).x), problem)
        # The same ADMM as one kernel (hqp_jax.qp_kernel): its default (3 polish rounds that
        # stop per QP), the fixed 3 rounds and the fixed 1 round (the rounds were most of its
        # time on a GPU).
        for rounds, early in ((3, True), (3, False), (1, False)):
            s = qpmod.ADMMSettings(polish_rounds=rounds)
            name = (f"admm level QP (qp_kernel, {rounds} polish rounds"
                    f"{', early stop' if early else ', fixed'})")
            try:
                timeit(name, jax.vmap(lambda pr, s=s, es=early: qp_kernel.solve(
                    pr, s, early_stop=es).x), problem)
            except Exception as e:  # noqa: BLE001
                failed(name, e)

    if a.json:
        pathlib.Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        with open(a.json, "w") as f:
            json.dump(out, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
