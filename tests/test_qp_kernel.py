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
        # both polish forms (the default early stop, then the fixed rounds): x, status and
        # the rounds the kernel reports (its packed info vector) are its body's
        for early in (True, False):
            run = lambda impl, e=early: jax.jit(jax.vmap(  # noqa: E731
                lambda Q: qp_kernel._run(s, impl, 1, e, Q, None)))(Q)
            (ea, ra), (eb, rb) = run("interpret"), run("xla")
            np.testing.assert_allclose(np.asarray(ea.x), np.asarray(eb.x), rtol=0, atol=1e-8)
            np.testing.assert_array_equal(np.asarray(ea.status), np.asarray(eb.status))
            np.testing.assert_array_equal(np.asarray(ra), np.asarray(rb))
            assert np.all(np.asarray(ea.status) == qp.SOLVED)
            assert np.all((np.asarray(ra) >= 1) & (np.asarray(ra) <= s.polish_rounds))
            if early:
                a = ea
            else:
                assert np.all(np.asarray(ra) == s.polish_rounds)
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
def test_polish_stops_early_as_native_does():
    """The polish's rounds stop once an accepted round's active set comes back with its
    refinement converged (hqp_jax.native's rule; qp.solve runs its 3 rounds on to no effect).
    Box-constrained QPs with active bounds (the cascade's rHQP levels are box-like and stop
    there too): one round, the same bits with a budget of 3 or 20 rounds, x equal to
    qp.solve's and to the fixed-round form's (early_stop=False: all 3 rounds) to 1e-10.
    General active rows leave round-off of the penalized factor (ρ_p = 1e6) in P~Δx above the
    16 ε test, so small_problem's rounds do not stop: all 3 run, as in qp.solve. The
    refinement's own stop is not fooled by a direction P sees only at 1e-14 (below δ = 1e-9)
    with a gradient on it, where each step moves x3 by ~g / δ: x as qp.solve's full refinement
    to 1e-12 there."""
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
def test_polish_early_stop_refactors_a_changed_active_set():
    """After 2 ADMM iterations the first polish round reads a wrong active set off the iterate
    (one round: not SOLVED); the next rounds change it, so each must factor its own K_p (a
    stale factor gives another x), and they stop once it settles: 2–5 rounds of a budget of 6,
    x equal to the fixed 6-round form's and qp.solve's to 1e-10, SOLVED."""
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


@pytest.mark.timeout(120)
@pytest.mark.parametrize("early_stop,dtype", [(True, jnp.float32), (True, jnp.float64),
                                              (False, jnp.float32), (False, jnp.float64)])
def test_lowers_to_one_triton_kernel_for_cuda(early_stop, dtype):
    """The batched solve (early stop and fixed rounds) lowers for a CUDA GPU (cross-platform
    lowering on this CPU: Pallas's Triton lowering runs, the Triton compile itself needs a GPU)
    to exactly one Triton kernel call: no per-iteration XLA ops remain outside it, and MLIR's
    verifier accepts the Triton module (tests/triton_verify.py: an ill-typed select lowered
    here and failed on an H100). The module has no scf.while: the early stop's loops written
    as while_loops verified here too but aborted Triton's compiler on an H200; as scf.for with
    scf.if skips (what it has) they compiled and ran there."""
    B, n, m = 4, 15, 30
    z = lambda *s: jnp.zeros(s, dtype)  # noqa: E731
    Q = qp.QP(z(B, n, n), z(B, n), z(B, m, n), z(B, m), z(B, m))
    fn = jax.jit(jax.vmap(lambda Q: qp_kernel.solve(Q, impl="pallas", early_stop=early_stop)))
    with verified() as errors, jax.enable_x64(dtype == jnp.float64):  # float32: as on a GPU
        text = fn.trace(Q).lower(lowering_platforms=("cuda",)).as_text()
    assert errors.lowered == 1 and errors == []
    assert text.count("__gpu$xla.gpu.triton") == 1
    # the iterations are inside the kernel (its Triton module, serialized in the text, has
    # the ADMM's and the polish's loops as scf loops, not stablehlo.while)
    assert "stablehlo.while" not in text
    module = str(errors.modules[0])
    assert "scf.for" in module and "scf.while" not in module
    assert ("scf.if" in module) == early_stop
