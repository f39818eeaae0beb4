"""Tests of hqp_jax.qp_kernel (the ADMM of hqp_jax.qp as one fused Pallas kernel).

Oracles: hqp_jax.qp.solve (the same algorithm as separate XLA ops), DAQP (exact). On the CPU
the kernel runs in Pallas's interpret mode (``impl="interpret"``) and its body as plain JAX ops
(``impl="xla"``, the default off a GPU); its Triton module is lowered and verified here
(tests/triton_verify.py) and compiled and run by ``scripts/bench_qp.py --device gpu --solver
kernel`` on a GPU (CI has none). Tolerances are
stated at each assertion.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from qp_problems import (
    assert_refines_slow_direction,
    assert_same_solve,
    padded_corpus_batch,
    small_problem,
)
from triton_verify import verified

from hqp_jax import qp, qp_corpus, qp_kernel, reference

FIELDS = ("P", "q", "A", "l", "u")


def _qp(p, dtype=jnp.float64):
    return qp.QP(*(jnp.asarray(p[k], dtype) for k in FIELDS))


@pytest.mark.timeout(400)
@pytest.mark.parametrize("early_stop", [False, True])
def test_matches_xla_admm_on_corpus(early_stop):
    """Both polish forms: same statuses as hqp_jax.qp.solve on 48 corpus QPs (feasible, infeasible,
    unbounded; 15–45 variables, 21–86 rows, each padded to 45 × 86 with qp_corpus.pad, which
    keeps its solution: one compiled batch per solver; the kernel pads again, to 64 × 128) and
    on a primal infeasible one; on the solved ones x as close to DAQP's exact solution as XLA's
    (+1e-6 relative) where P is definite, P x and the objective within 1e-6 relative of XLA's
    where it is singular (non-unique minimizer)."""
    C = qp_corpus.make_corpus(48, seed=1, kinds=qp_corpus.FEASIBLE_KINDS
                              + qp_corpus.INFEASIBLE_KINDS)
    Q = padded_corpus_batch(C)
    s = qp.ADMMSettings()
    a = jax.jit(jax.vmap(lambda Q: qp.solve(Q, s)))(Q)
    b = jax.jit(jax.vmap(lambda Q: qp_kernel.solve(Q, s, impl="xla", early_stop=early_stop)))(Q)
    n_solved = assert_same_solve(C, a, b)
    statuses = set(np.asarray(b.status).tolist())
    assert n_solved >= 12, n_solved  # the comparison above is not vacuous
    assert {qp.SOLVED, qp.MAX_ITER, qp.DUAL_INFEASIBLE} <= statuses, statuses
    # x1 >= 1 and x1 <= -1: primal infeasible, flagged as such by both
    bad = qp.QP(jnp.eye(2), jnp.array([1.0, -1.0]), jnp.array([[1.0, 0.0], [1.0, 0.0],
                [0.0, 1.0]]), jnp.array([1.0, -jnp.inf, -1.0]), jnp.array([jnp.inf, -1.0, 1.0]))
    assert (int(qp_kernel.solve(bad, early_stop=early_stop).status) == int(qp.solve(bad).status)
            == qp.PRIMAL_INFEASIBLE)


@pytest.mark.timeout(300)
def test_interpret_kernel_equals_its_body():
    """The Pallas kernel (interpret mode, vmapped: one program per QP) computes what its body
    computes as plain JAX ops (to 1e-8: the two are compiled differently, so they round
    differently, and 50 iterations amplify it), on padded shapes (8 × 12 → 16 × 16,
    15 × 30 → 16 × 32) with an equality, one-sided and free rows; and it solves them
    (SOLVED, DAQP within 1e-6)."""
    s = qp.ADMMSettings()
    probs = [small_problem(0), small_problem(1)]
    rng = np.random.default_rng(4)
    B = rng.normal(size=(15, 15))
    A = rng.normal(size=(30, 15))
    x0 = rng.normal(size=15) * 0.1
    probs.append(dict(P=B @ B.T / 15 + 0.1 * np.eye(15), q=0.3 * rng.normal(size=15), A=A,
                      l=np.where(np.arange(30) % 7 == 0, -np.inf, A @ x0 - 1.0),
                      u=A @ x0 + 1.0))
    eq = np.arange(30) % 13 == 1  # two equalities; x0 is feasible
    probs[-1]["l"][eq] = probs[-1]["u"][eq] = (A @ x0)[eq]
    probs[-1]["u"][29] = np.inf
    probs[-1]["l"][29] = -np.inf
    for p in probs:
        Q = qp.QP(*(jnp.stack([jnp.asarray(p[k])] * 2) for k in FIELDS))
        a = jax.jit(jax.vmap(lambda Q: qp_kernel.solve(Q, s, impl="interpret")))(Q)
        b = jax.jit(jax.vmap(lambda Q: qp_kernel.solve(Q, s, impl="xla")))(Q)
        np.testing.assert_allclose(np.asarray(a.x), np.asarray(b.x), rtol=0, atol=1e-8)
        np.testing.assert_array_equal(np.asarray(a.status), np.asarray(b.status))
        assert np.all(np.asarray(a.status) == qp.SOLVED)
        # the early-stop form too: x, status and the rounds the kernel reports (its packed
        # info vector) are its body's
        ea, ra = jax.jit(jax.vmap(lambda Q: qp_kernel._run(s, "interpret", 1, True, Q, None)))(Q)
        eb, rb = jax.jit(jax.vmap(lambda Q: qp_kernel._run(s, "xla", 1, True, Q, None)))(Q)
        np.testing.assert_allclose(np.asarray(ea.x), np.asarray(eb.x), rtol=0, atol=1e-8)
        np.testing.assert_array_equal(np.asarray(ea.status), np.asarray(eb.status))
        np.testing.assert_array_equal(np.asarray(ra), np.asarray(rb))
        assert np.all((np.asarray(ra) >= 1) & (np.asarray(ra) <= s.polish_rounds))
        xr = reference.solve_reference(*(p[k] for k in FIELDS), solver="daqp")[0]
        assert np.max(np.abs(np.asarray(a.x[0]) - xr)) <= 1e-6 * max(1.0, np.max(np.abs(xr)))


def _box_qp(rng):
    """A strictly convex 8-variable QP: a ±0.5 box (several bounds active at the solution)
    and 4 general rows within ±10 (inactive)."""
    B = rng.normal(size=(8, 8))
    A = np.vstack([np.eye(8), rng.normal(size=(4, 8))])
    lim = np.r_[np.full(8, 0.5), np.full(4, 10.0)]
    return qp.QP(*(jnp.asarray(v) for v in (B @ B.T / 8 + 0.5 * np.eye(8),
                                             2.0 * rng.normal(size=8), A, -lim, lim)))


def _rounds(Q, s, early_stop=True):
    """The polish rounds the kernel's body ran on one QP (its diagnostic output)."""
    return int(qp_kernel.polish_rounds_run(Q, s, impl="xla", early_stop=early_stop))


@pytest.mark.timeout(200)
@pytest.mark.parametrize("loops", ["while", "for"])
def test_polish_stops_early_as_native_does(loops, monkeypatch):
    """The polish's rounds stop once an accepted round's active set comes back with its
    refinement converged (hqp_jax.native's rule; qp.solve runs its 3 rounds on to no effect).
    Box-constrained QPs with active bounds (the cascade's rHQP levels are box-like and stop
    there too): one round, the same bits with a budget of 3 or 20 rounds, x equal to
    qp.solve's and to the fixed-round form's (early_stop=False: all 3 rounds) to 1e-10.
    General active rows leave round-off of the penalized factor (ρ_p = 1e6) in P~Δx above the
    16 ε test, so small_problem's rounds do not stop: all 3 run, as in qp.solve. The
    refinement's own stop is not fooled by a direction P sees only at 1e-14 (below δ = 1e-9)
    with a gradient on it, where each step moves x3 by ~g / δ: x as qp.solve's full refinement
    to 1e-12 there. Both ways of writing the stops' loops (qp_kernel._LOOPS)."""
    monkeypatch.setattr(qp_kernel, "_LOOPS", loops)
    s, s20 = qp.ADMMSettings(), qp.ADMMSettings(polish_rounds=20)
    rng = np.random.default_rng(0)
    for _ in range(3):
        Q = _box_qp(rng)
        a, b = (qp_kernel.solve(Q, v, impl="xla", early_stop=True) for v in (s, s20))
        assert int(a.status) == qp.SOLVED and _rounds(Q, s) == _rounds(Q, s20) == 1
        assert np.sum(np.abs(np.asarray(a.x)) >= 0.5 - 1e-9) >= 3  # bounds are active
        np.testing.assert_array_equal(np.asarray(a.x), np.asarray(b.x))
        np.testing.assert_allclose(np.asarray(a.x), np.asarray(qp.solve(Q, s).x), rtol=0,
                                   atol=1e-10)
        fixed = qp_kernel.solve(Q, s, impl="xla", early_stop=False)
        assert _rounds(Q, s, early_stop=False) == 3 and int(fixed.status) == qp.SOLVED
        np.testing.assert_allclose(np.asarray(a.x), np.asarray(fixed.x), rtol=0, atol=1e-10)
    assert _rounds(_qp(small_problem(0)), s) == 3
    assert_refines_slow_direction(jax.jit(functools.partial(qp_kernel.solve, early_stop=True)))


@pytest.mark.timeout(200)
@pytest.mark.parametrize("loops", ["while", "for"])
def test_polish_early_stop_refactors_a_changed_active_set(loops, monkeypatch):
    """After 2 ADMM iterations the first polish round reads a wrong active set off the iterate
    (one round: not SOLVED); the next rounds change it, so each must factor its own K_p (a
    stale factor gives another x), and they stop once it settles: 2–5 rounds of a budget of 6,
    x equal to the fixed 6-round form's and qp.solve's to 1e-10, SOLVED (both loop forms)."""
    monkeypatch.setattr(qp_kernel, "_LOOPS", loops)
    for seed in range(3):
        Q = _box_qp(np.random.default_rng(seed))
        s1, s6 = (qp.ADMMSettings(iters=2, polish_rounds=r) for r in (1, 6))
        assert int(qp_kernel.solve(Q, s1, impl="xla").status) != qp.SOLVED
        a = qp_kernel.solve(Q, s6, impl="xla", early_stop=True)
        fixed = qp_kernel.solve(Q, s6, impl="xla", early_stop=False)
        assert int(a.status) == int(fixed.status) == qp.SOLVED
        assert 2 <= _rounds(Q, s6) <= 5
        for other in (fixed.x, qp.solve(Q, s6).x):
            np.testing.assert_allclose(np.asarray(a.x), np.asarray(other), rtol=0, atol=1e-10)


@pytest.mark.timeout(200)
def test_warm_start_and_float32():
    """A warm start from the solution stays there (1e-9); float32 has the XLA solver's
    float32 status and x within 1e-3 of float64. (Batches under vmap: the corpus test.)"""
    s = qp.ADMMSettings()
    single = jax.jit(lambda Q, w=None: qp_kernel.solve(Q, s, w))
    p = small_problem()
    sol = single(_qp(p))
    assert int(sol.status) == qp.SOLVED
    again = single(_qp(p), qp.warm_state(sol))
    assert float(jnp.max(jnp.abs(again.x - sol.x))) <= 1e-9
    s32 = jax.jit(qp_kernel.solve)(_qp(p, jnp.float32))
    assert s32.x.dtype == jnp.float32
    assert int(s32.status) == int(jax.jit(qp.solve)(_qp(p, jnp.float32)).status)
    assert float(jnp.max(jnp.abs(s32.x - sol.x.astype(jnp.float32)))) <= 1e-3


@pytest.mark.timeout(200)
def test_non_finite_input_gradients_and_errors():
    """NaN / inf input: NON_FINITE, the warm start (zeros) as output, finite zero gradients;
    gradients equal hqp_jax.qp's implicit mode (1e-7 relative); bad shapes and settings raise."""
    p = small_problem()
    Q = _qp(p)
    solve = jax.jit(qp_kernel.solve)
    grad = jax.jit(jax.grad(lambda Q: jnp.sum(qp_kernel.solve(Q).x)))
    for field, val in (("q", np.nan), ("P", np.inf), ("A", np.nan), ("l", np.nan)):
        bad = Q._replace(**{field: getattr(Q, field).at[0].set(val)})
        sol = solve(bad)
        assert int(sol.status) == qp.NON_FINITE
        assert np.all(np.asarray(sol.x) == 0.0) and float(sol.prim_res) == 0.0
        assert all(np.all(np.isfinite(np.asarray(v))) for v in grad(bad))
    c = jnp.asarray(np.random.default_rng(3).normal(size=8))
    g = jax.jit(jax.grad(lambda Q: jnp.dot(qp_kernel.solve(Q).x, c)))(Q)
    gx = jax.jit(jax.grad(lambda Q: jnp.dot(
        qp.solve(Q, qp.ADMMSettings(grad="implicit")).x, c)))(Q)
    for a, b in zip(g, gx, strict=True):
        assert np.allclose(np.asarray(a), np.asarray(b), rtol=1e-7, atol=1e-7)
    with pytest.raises(ValueError, match="one QP per call"):
        qp_kernel.solve(qp.QP(*(jnp.stack([v, v]) for v in Q)))
    with pytest.raises(ValueError, match="impl must be one of"):
        qp_kernel.solve(Q, impl="cuda")
    with pytest.raises(ValueError, match="num_warps"):
        qp_kernel.solve(Q, num_warps=0)
    with pytest.raises(ValueError, match="early_stop"):
        qp_kernel.solve(Q, early_stop=1)
    # the early-stop form aborted Triton's compiler on an H200: refused on the GPU path
    for fn in (qp_kernel.solve, qp_kernel.polish_rounds_run):
        with pytest.raises(ValueError, match="early_stop=True is not available"):
            fn(Q, impl="pallas", early_stop=True)


@pytest.mark.timeout(120)
@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_lowers_to_one_triton_kernel_for_cuda(dtype):
    """The batched solve lowers for a CUDA GPU (cross-platform lowering on this CPU: Pallas's
    Triton lowering runs, the Triton compile itself needs a GPU) to exactly one Triton kernel
    call: no per-iteration XLA ops remain outside it, and MLIR's verifier accepts the Triton
    module (tests/triton_verify.py: an ill-typed select lowered here and failed on an H100)."""
    B, n, m = 4, 15, 30
    z = lambda *s: jnp.zeros(s, dtype)  # noqa: E731
    Q = qp.QP(z(B, n, n), z(B, n), z(B, m, n), z(B, m), z(B, m))
    fn = jax.jit(jax.vmap(lambda Q: qp_kernel.solve(Q, impl="pallas")))
    with verified() as errors, jax.enable_x64(dtype == jnp.float64):  # float32: as on a GPU
        text = fn.trace(Q).lower(lowering_platforms=("cuda",)).as_text()
    assert errors.lowered == 1 and errors == []
    assert text.count("__gpu$xla.gpu.triton") == 1
    # the iterations are inside the kernel (its Triton module, serialized in the text, has
    # the ADMM's and the polish's loops as scf loops, not stablehlo.while)
    assert "stablehlo.while" not in text


@pytest.mark.timeout(120)
@pytest.mark.parametrize("loops,dtype", [("while", jnp.float32), ("for", jnp.float32),
                                         ("while", jnp.float64)])
def test_early_stop_forms_lower_for_cuda(loops, dtype, monkeypatch):
    """The early-stop form (refused by solve with impl="pallas"; scripts/probe_early_stop.py
    compiles it on a GPU through qp_kernel._run) lowers to one Triton module that MLIR's
    verifier accepts, in both loop forms: scf.while for "while", none for "for" (scf.for +
    scf.if), so a GPU probe spends device time only on Triton's own compile."""
    monkeypatch.setattr(qp_kernel, "_LOOPS", loops)
    B, n, m = 4, 15, 30
    z = lambda *s: jnp.zeros(s, dtype)  # noqa: E731
    Q = qp.QP(z(B, n, n), z(B, n), z(B, m, n), z(B, m), z(B, m))
    fn = jax.jit(jax.vmap(lambda Q: qp_kernel._run(qp.ADMMSettings(), "pallas", 1, True, Q,
                                                   None)[0].x))
    with verified() as errors, jax.enable_x64(dtype == jnp.float64):
        fn.trace(Q).lower(lowering_platforms=("cuda",))
    assert errors.lowered == 1 and errors == []
    assert len(errors.modules) == 1
    text = str(errors.modules[0])
    assert ("scf.while" in text) == (loops == "while")
    assert "scf.if" in text


@pytest.mark.timeout(180)
def test_probe_early_stop_script_runs(tmp_path):
    """scripts/probe_early_stop.py (the GPU probe of the early-stop form, one child process per
    form so that a compiler abort is reported) runs end to end on the CPU with impl="xla": all
    three forms report a throughput, rounds within the budget (the fixed form all 3, the two
    early-stop loop forms the same), and x equal to the plain-JAX body's on the first 64 QPs
    to 1e-5 (float32)."""
    import json
    import pathlib
    import subprocess
    import sys

    script = pathlib.Path(__file__).resolve().parents[1] / "scripts" / "probe_early_stop.py"
    out = tmp_path / "probe.json"
    subprocess.run([sys.executable, str(script), "--batch", "128", "--impl", "xla", "--json",
                    str(out)], check=True, timeout=170)
    rec = json.loads(out.read_text())
    for form in ("fixed", "stop", "stop_for"):
        r = rec[form]
        assert r["early_stop"] == (form != "fixed") and r["qps_per_s"] > 0
        assert sum(r["rounds"].values()) == 128 and r["max_dx_vs_xla"] <= 1e-5
        assert all(1 <= int(k) <= 3 for k in r["rounds"])
    assert rec["fixed"]["rounds"] == {"3": 128}
    assert rec["stop"]["rounds"] == rec["stop_for"]["rounds"]
    assert (rec["stop"]["loops"], rec["stop_for"]["loops"]) == ("while", "for")
