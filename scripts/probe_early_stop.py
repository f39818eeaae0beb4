#!/usr/bin/env python
"""Does ``qp_kernel``'s early-stopping polish compile on this GPU, and how fast is it?

``qp_kernel.solve(early_stop=True)`` is refused with ``impl="pallas"`` because Triton's compiler
aborted the whole process on a variant of its module on an H200 (jax 0.11.2, 2026-12-20: "LLVM
Fatal Error while compiling Triton kernel: Invalid out-dim size 0 for out-dim 'dim1'"). This
probe compiles the kernel through the private entry (``qp_kernel._run``, which skips that
check) **in a child process per form**, so an abort is reported instead of ending the run:
the fixed-round form (the default, known to compile) and the early-stop form with its loops
written two ways (``qp_kernel._LOOPS``: ``while`` = scf.while, ``for`` = scf.for + scf.if), on
the same ``--batch`` box-constrained 15 × 30 QPs (the cascade's rHQP level shape), float32.
Per form:
compile s, median of 5 timed calls, QPs/s, SOLVED fraction, the polish rounds run, and the
largest |x - x_xla| against the kernel's plain-JAX body on the first 64 QPs.

    python scripts/probe_early_stop.py --batch 262144 [--json PATH]    # on a GPU
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time

FORMS = {"fixed": (False, "while"), "stop": (True, "while"), "stop_for": (True, "for")}


def child(form: str, batch: int, impl: str) -> dict:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from hqp_jax import qp, qp_kernel

    early, qp_kernel._LOOPS = FORMS[form]
    rng = np.random.default_rng(0)
    n, k = 15, 64  # 64 distinct QPs tiled to the batch
    X = rng.normal(size=(k, 12, n))
    P = X.transpose(0, 2, 1) @ X + np.eye(n)
    q = rng.normal(size=(k, n))  # ~1.4 active bounds per QP
    eye = np.broadcast_to(np.eye(n), (k, n, n))
    A = np.concatenate([eye, eye * rng.uniform(0.5, 2.0, (k, n, 1))], axis=1)
    u = np.ones((k, 2 * n))
    tile = lambda v: jnp.asarray(np.tile(v, (batch // k,) + (1,) * (v.ndim - 1)), jnp.float32)  # noqa: E731
    Q = qp.QP(tile(P), tile(q), tile(A), tile(-u), tile(u))
    s = qp.ADMMSettings()

    def run(impl):
        return jax.jit(jax.vmap(lambda Q: qp_kernel._run(s, impl, 1, early, Q, None)))

    t0 = time.perf_counter()
    fn = run(impl).lower(Q).compile()
    compile_s = time.perf_counter() - t0
    sol, rounds = jax.block_until_ready(fn(Q))
    ts = []
    for _ in range(5):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(Q))
        ts.append(time.perf_counter() - t0)
    head = jax.tree.map(lambda v: v[:k], Q)
    ref = run("xla")(head)[0]
    r, c = np.unique(np.asarray(rounds), return_counts=True)
    return dict(early_stop=early, loops=qp_kernel._LOOPS, batch=batch,
                device=jax.devices()[0].device_kind,
                compile_s=compile_s, median_s=float(np.median(ts)),
                qps_per_s=batch / float(np.median(ts)),
                solved=float(np.mean(np.asarray(sol.status) == qp.SOLVED)),
                rounds={str(int(a)): int(b) for a, b in zip(r, c, strict=True)},
                max_dx_vs_xla=float(np.max(np.abs(np.asarray(sol.x[:k]) - np.asarray(ref.x)))))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--batch", type=int, default=262144, help="QPs per call (a multiple of 64)")
    p.add_argument("--timeout", type=float, default=90.0, help="seconds per form")
    p.add_argument("--impl", default="pallas", choices=("pallas", "interpret", "xla"),
                   help="qp_kernel impl under test (xla: a CPU smoke test of this script)")
    p.add_argument("--json")
    p.add_argument("--child", choices=tuple(FORMS), help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.batch < 64 or a.batch % 64:
        p.error(f"--batch must be a positive multiple of 64, got {a.batch}")
    if a.child:
        print("RESULT " + json.dumps(child(a.child, a.batch, a.impl)), flush=True)
        return 0
    out = {}
    for form in FORMS:
        try:
            r = subprocess.run([sys.executable, __file__, "--child", form, "--batch",
                                str(a.batch), "--impl", a.impl], capture_output=True,
                               text=True, timeout=a.timeout)
            stdout, stderr, rc = r.stdout, r.stderr, r.returncode
        except subprocess.TimeoutExpired as e:
            text = lambda v: v.decode(errors="replace") if isinstance(v, bytes) else v or ""  # noqa: E731
            stdout, stderr, rc = text(e.stdout), text(e.stderr), f"timed out after {a.timeout} s"
        out[form] = record(stdout, stderr, rc)
        print(form, json.dumps(out[form]), flush=True)
        if a.json:  # after every form: a later abort or timeout keeps the earlier ones
            with open(a.json, "w") as f:
                json.dump(out, f, indent=1)
    return 0


def record(stdout: str, stderr: str, rc) -> dict:
    """A child's result line, else what it left: its exit status, its error lines and the
    tail of its stderr (an abort in Triton's compiler prints only there)."""
    lines = [ln for ln in stdout.splitlines() if ln.startswith("RESULT ")]
    if lines:
        return json.loads(lines[-1][len("RESULT "):])
    err = stderr.splitlines()
    return dict(rc=rc, error=[ln for ln in err if "error" in ln.lower()][-3:],
                stderr_tail=err[-20:])


if __name__ == "__main__":
    sys.exit(main())
