"""Tests of hqp_jax.qp against an exact solver (DAQP, cross-checked by Clarabel), then transforms.

Tolerances are stated at each assertion. The corpus is solved in one vmapped call (padded to a
common shape) so the file compiles a handful of programs only.
"""

from __future__ import annotations

import collections
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from qp_problems import small_problem as _small_problem

from hqp_jax import qp, qp_corpus, reference

FIELDS = ("P", "q", "A", "l", "u")


def _qp(p, dtype=jnp.float64):
    return qp.QP(*(jnp.asarray(p[k], dtype) for k in FIELDS))


def _rel(x, xr):
    return float(np.linalg.norm(np.asarray(x, float) - xr) / max(1.0, np.linalg.norm(xr)))


@pytest.fixture(scope="module")
def corpus():
    C = qp_corpus.make_corpus(500, seed=0)
    refs = [reference.solve_reference(*(p[k] for k in FIELDS), solver="daqp") for p in C]
    return C, refs


def _solve_corpus(C, settings, dtype):
    n = max(p["q"].shape[0] for p in C)
    m = max(p["l"].shape[0] for p in C)
    Cp = [qp_corpus.pad(p, n, m) for p in C]
    Q = qp.QP(*(jnp.asarray(np.stack([c[k] for c in Cp]), dtype) for k in FIELDS))
    return jax.jit(jax.vmap(lambda Q: qp.solve(Q, settings)))(Q)


def _report(C, err, status, tol, label):
    kinds = np.array([p["kind"] for p in C])
    print(f"\n[{label}] fraction with rel. error > {tol:g} per kind:")
    for k in sorted(set(kinds)):
        s = kinds == k
        print(
            f"  {k:15s} n={s.sum():4d} fail={np.mean(err[s] > tol):.3f} "
            f"solved={np.mean(status[s] == qp.SOLVED):.3f} median err={np.median(err[s]):.1e}"
        )
    print(f"  overall fail={np.mean(err > tol):.3f}")


@pytest.mark.timeout(300)
def test_reference_solvers_agree(corpus):
    """DAQP (the oracle) satisfies KKT to 1e-7 and matches Clarabel (interior point) to 1e-5 rel."""
    C, refs = corpus
    for p, (x, y, st) in list(zip(C, refs, strict=True))[::10]:
        assert st == "solved"
        viol, dual = reference.kkt_residuals(*(p[k] for k in FIELDS), x, y)
        assert viol < 1e-7 and dual < 1e-7 * max(1.0, np.abs(y).max())
        xc, _, stc = reference.solve_reference(*(p[k] for k in FIELDS), solver="clarabel")
        assert stc == "solved" and _rel(xc, x) < 1e-5


@pytest.mark.timeout(300)
@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32])
def test_corpus_against_exact(corpus, dtype):
    """Accuracy on the corpus at the default budget, with honest status reporting.

    Measured (default settings, float64): random QPs reach 1e-6 on 91.5 %; robot-shaped levels with
    active bounds and pinned rows do not at 50 iterations (see the printed table). Asserted:
    * reported residuals equal the residuals recomputed in numpy (1e-9 abs + 1e-9 rel);
    * random kind (float64): >= 90 % within 1e-6 (measured 91.5 %; float32 only finiteness);
    * every problem reported SOLVED (float64) is within 1e-4 relative of the exact solution
      (SOLVED uses OSQP's relative residual test, which allows up to ~1e-4 on these scales).
    """
    C, refs = corpus
    tol = 1e-6 if dtype == jnp.float64 else 1e-3
    sol = _solve_corpus(C, qp.ADMMSettings(), dtype)
    err = np.array([_rel(sol.x[i, : len(r[0])], r[0]) for i, r in enumerate(refs)])
    status = np.asarray(sol.status)
    _report(C, err, status, tol, str(jnp.dtype(dtype)))
    kinds = np.array([p["kind"] for p in C])
    assert np.all(np.isfinite(np.asarray(sol.x)))
    if dtype == jnp.float64:
        # Measured 0.915 at the default budget (target 0.99 not reached; see the report).
        assert np.mean(err[kinds == "random"] <= tol) >= 0.9
    if dtype == jnp.float64:
        for i, p in enumerate(C):
            n, m = p["q"].shape[0], p["l"].shape[0]
            x, z, y = (np.asarray(v[i]) for v in (sol.x, sol.z, sol.y))
            assert np.allclose(x[n:], 0.0) and np.allclose(y[m:], 0.0)
            x, z, y = x[:n], z[:m], y[:m]
            prim = np.max(np.abs(p["A"] @ x - z))
            dual = np.max(np.abs(p["P"] @ x + p["q"] + p["A"].T @ y))
            assert abs(prim - float(sol.prim_res[i])) <= 1e-9 + 1e-9 * prim
            assert abs(dual - float(sol.dual_res[i])) <= 1e-9 + 1e-9 * dual
        solved = status == qp.SOLVED
        assert np.all(err[solved] <= 1e-4), np.max(err[solved])


@pytest.mark.offload  # ~1 min of compiling: runs in the child pytest (conftest.py)
@pytest.mark.timeout(300)
def test_ipm_polished_corpus_against_exact(corpus):
    """The interior point (50 iterations) with its active-set polish on the 500-QP corpus,
    float64, against DAQP (relative 2-norm error): measured 99.0 % within 1e-6 (issue #3's
    target 99 %; asserted >= 98.5 % so that one problem's round-off on another CPU does not
    flip it). The misses: two degenerate problems on which the exact solvers themselves
    disagree (Clarabel vs DAQP 3e-5, 2.5e-4) and interior points stopped at a ~2e-6 dual
    residual whose active set the polish could not certify. Every accepted polish is within
    1e-6 of DAQP (measured 1.2e-7) and the polish is taken on >= 50 % (measured 66 %: it is
    refused where the interior point's own KKT error is already smaller)."""
    from hqp_jax import ipm

    C, refs = corpus
    n = max(p["q"].shape[0] for p in C)
    m = max(p["l"].shape[0] for p in C)
    Cp = [qp_corpus.pad(p, n, m) for p in C]
    # One jitted single-instance solve per problem, not a vmapped batch: a batch of the
    # interior point (LAPACK calls inside its fixed-iteration loop) deadlocked XLA:CPU's
    # 2-thread pool once in a fresh-clone CI run (DESIGN §5; the same as tests/test_cascade).
    solve = jax.jit(lambda Q: ipm.solve(Q, ipm.IPMSettings(polish=True)))
    sols = [jax.tree.map(np.asarray, solve(qp.QP(*(jnp.asarray(c[k], jnp.float64)
                                                      for k in FIELDS)))) for c in Cp]
    sol = jax.tree.map(lambda *a: np.stack(a), *sols)
    err = np.array([_rel(sol.x[i, : len(r[0])], r[0]) for i, r in enumerate(refs)])
    pol = np.asarray(sol.polished)
    _report(C, err, np.asarray(sol.status), 1e-6, "ipm + polish")
    assert np.all(np.isfinite(np.asarray(sol.x)))
    assert np.mean(err <= 1e-6) >= 0.985, np.mean(err <= 1e-6)
    assert np.mean(pol) >= 0.5 and np.all(err[pol] <= 1e-6), (np.mean(pol), err[pol].max())


@pytest.mark.timeout(300)
def test_ipm_float32_level1_corpus_within_1e3(corpus):
    """float32 interior point + polish on the corpus's level-1 kinds (210 QPs, where rounding
    the data to float32 costs nothing: their rounded problems' exact solutions are all within
    1e-3 of the originals'), against DAQP's float64 solution: measured 206 of 210 within 1e-3
    relative (98.1 %), asserted >= 97 %. Without the polish's active-set corrections
    (``polish_corrections=0``, session 22) it was 197 (93.8 %); with the state also frozen at
    a 1e-6 residual (``tol_float32=1e-6``, the rule before session 22) 181 (86.2 %): the
    iterate stopped before its multipliers and slacks separated, and the polish's active set
    was wrong (docs/results/probe_f32_identification_s21.txt)."""
    from hqp_jax import ipm

    C, refs = corpus
    solve = jax.jit(lambda Q: ipm.solve(Q, ipm.IPMSettings()))
    errs = []
    for p, (xr, _, st) in zip(C, refs, strict=True):
        if p["kind"] not in ("rhqp_level1", "hqp_level1"):
            continue
        assert st == "solved"
        x = np.asarray(solve(_qp(p, jnp.float32)).x)
        assert x.dtype == np.float32 and np.all(np.isfinite(x))
        errs.append(_rel(x, xr))
    errs = np.array(errs)
    print(f"\n[ipm float32] level-1 kinds: {np.mean(errs <= 1e-3):.3f} within 1e-3 of "
          f"{len(errs)}, median error {np.median(errs):.1e}")
    assert len(errs) == 210
    assert np.mean(errs <= 1e-3) >= 0.97, np.mean(errs <= 1e-3)


@pytest.mark.timeout(300)
def test_ipm_float32_implicit_gradients_finite(corpus):
    """float32 gradients of the interior point's solution, ``grad="implicit"`` (the mode to use
    in float32), on the first 20 rhqp level-1 corpus QPs: all finite, and within 1e-2
    relative (2-norm) of the float64 implicit gradient of the same problems (measured median
    4.5e-6, max 7.1e-4). ``grad="unrolled"`` in float32 is not reliable on these problems:
    non-finite on 9 of 20 with the state frozen at 1e-6, 12 of 20 with the default
    ``tol_float32=1e-8`` (session 22's note)."""
    from hqp_jax import ipm

    C, _ = corpus
    probs = [p for p in C if p["kind"] == "rhqp_level1"][:20]

    def grad_fn(dtype):
        st = ipm.IPMSettings(grad="implicit")
        return jax.jit(jax.grad(
            lambda q, Q: jnp.sum(ipm.solve(Q._replace(q=q), st).x ** 2)))

    g32, g64 = grad_fn(jnp.float32), grad_fn(jnp.float64)
    rel = []
    for p in probs:
        Q32, Q64 = _qp(p, jnp.float32), _qp(p, jnp.float64)
        a = np.asarray(g32(Q32.q, Q32), np.float64)
        b = np.asarray(g64(Q64.q, Q64))
        assert np.all(np.isfinite(a)), p["kind"]
        rel.append(np.linalg.norm(a - b) / max(1.0, np.linalg.norm(b)))
    rel = np.array(rel)
    print(f"\n[ipm float32 implicit grad] median rel diff vs float64 {np.median(rel):.1e}, "
          f"max {rel.max():.1e}")
    assert np.all(rel <= 1e-2), rel


@pytest.mark.timeout(120)
@pytest.mark.parametrize("mode", ["unrolled", "implicit"])
def test_ipm_polish_gradients_vs_finite_differences(mode):
    """Through the interior point's accepted polish, d(|x|²)/dq matches central differences
    (step 1e-6, float64) to 1e-6 relative on a strictly complementary box-constrained QP
    (measured 5e-10)."""
    from hqp_jax import ipm

    rng = np.random.default_rng(3)
    n, m = 6, 8
    B = rng.normal(size=(n, n))
    P, A, q = B @ B.T + np.eye(n), rng.normal(size=(m, n)), rng.normal(size=n)
    lo, hi = -0.3 * np.ones(m), 0.3 * np.ones(m)
    settings = ipm.IPMSettings(polish=True, grad=mode)
    solve = jax.jit(lambda q: ipm.solve(qp.QP(P, q, A, lo, hi), settings))
    f = jax.jit(lambda q: jnp.sum(solve(q).x ** 2))
    sol = solve(q)
    assert bool(sol.polished) and 0 < np.sum(np.abs(np.asarray(sol.y)) > 1e-8) < m
    g = np.asarray(jax.grad(f)(q))
    eye = np.eye(n)
    fd = np.array([(f(q + 1e-6 * eye[i]) - f(q - 1e-6 * eye[i])) / 2e-6 for i in range(n)])
    assert np.max(np.abs(g - fd)) <= 1e-6 * np.max(np.abs(fd)), (g, fd)


@pytest.mark.timeout(300)
def test_more_iterations_reach_exact(corpus):
    """With a large budget (iters=2000) the random kind and most of rhqp level 1 reach 1e-6."""
    C, refs = corpus
    sub = [i for i, p in enumerate(C) if p["kind"] in ("random", "rhqp_level1")][:120]
    Cs = [C[i] for i in sub]
    sol = _solve_corpus(Cs, qp.ADMMSettings(iters=2000), jnp.float64)
    err = np.array([_rel(sol.x[j, : len(refs[i][0])], refs[i][0]) for j, i in enumerate(sub)])
    kinds = np.array([p["kind"] for p in Cs])
    _report(Cs, err, np.asarray(sol.status), 1e-6, "iters=2000")
    assert np.mean(err[kinds == "random"] <= 1e-6) >= 0.99
    assert np.mean(err[kinds == "rhqp_level1"] <= 1e-6) >= 0.5


@pytest.mark.timeout(120)
def test_infeasible_and_unbounded_flagged():
    """OSQP certificates (eps 1e-4) flag every infeasible / unbounded problem at 200 iters:
    the first problem of each kind at its own shape, and all 20 padded to one common shape
    (``qp_corpus.pad``: extra variables with P = 1 and free rows, which keep a problem exactly
    as infeasible / unbounded; one compile instead of one per random shape)."""
    C = qp_corpus.make_corpus(20, seed=1, kinds=qp_corpus.INFEASIBLE_KINDS)
    n = max(p["q"].shape[0] for p in C)
    m = max(p["l"].shape[0] for p in C)
    f = jax.jit(lambda Q: qp.solve(Q, qp.ADMMSettings(iters=200)))
    first = [next(p for p in C if p["kind"] == k) for k in qp_corpus.INFEASIBLE_KINDS]
    for p in first + [qp_corpus.pad(p, n, m) for p in C]:
        sol = f(_qp(p))
        want = qp.PRIMAL_INFEASIBLE if p["kind"] == "infeasible" else qp.DUAL_INFEASIBLE
        assert int(sol.status) == want, (p["kind"], p["A"].shape)
        assert np.all(np.isfinite(np.asarray(sol.x)))


@functools.cache
def _grad_dot(mode):
    """Jitted ``Q, c -> ∂(cᵀx*(Q))/∂Q`` in one gradient mode, compiled once per mode and
    shape and shared by the gradient tests (c is an argument, not a constant)."""
    return jax.jit(jax.grad(lambda Q, c: jnp.dot(qp.solve(Q, qp.ADMMSettings(grad=mode)).x, c)))


@pytest.mark.timeout(120)
def test_non_finite_input():
    """NaN / inf inputs: status NON_FINITE, finite x (the warm start), finite gradients."""
    p = _small_problem()
    Q = _qp(p)
    solve = jax.jit(qp.solve)
    ones = jnp.asarray(np.ones(8))  # d(Σ x*)/dQ, one compiled gradient per mode for all fields
    for field, val in (("q", np.nan), ("P", np.inf), ("A", np.nan), ("l", np.nan)):
        bad = Q._replace(**{field: getattr(Q, field).at[0].set(val)})
        warm = qp.QPState(jnp.ones(8), jnp.zeros(12), jnp.zeros(12))
        sol = solve(bad, warm=warm)
        assert int(sol.status) == qp.NON_FINITE
        np.testing.assert_array_equal(np.asarray(sol.x), np.ones(8))
        for mode in ("unrolled", "implicit"):
            g = _grad_dot(mode)(bad, ones)
            assert all(np.all(np.isfinite(np.asarray(v))) for v in g), (field, mode)


@pytest.mark.timeout(120)
def test_infinite_bounds_and_exact():
    """One-sided/free rows: the polished solution equals DAQP's to 1e-9 relative; status SOLVED."""
    p = _small_problem()
    p["l"][5], p["u"][5] = -np.inf, np.inf
    xr, yr, _ = reference.solve_reference(*(p[k] for k in FIELDS), solver="daqp")
    sol = jax.jit(qp.solve)(_qp(p))
    assert int(sol.status) == qp.SOLVED and bool(sol.polished)
    assert _rel(sol.x, xr) < 1e-9
    np.testing.assert_allclose(np.asarray(sol.y), yr, atol=1e-8)


@pytest.mark.timeout(120)
def test_warm_start_jit_vmap_float32():
    """Warm start from the solution stays there (1e-9) after 1 iteration; vmap = loop; float32."""
    p = _small_problem()
    Q = _qp(p)
    sol = jax.jit(qp.solve)(Q)
    S1 = qp.ADMMSettings(iters=1)
    sol1 = jax.jit(qp.solve, static_argnums=1)(Q, S1, qp.warm_state(sol))
    assert int(sol1.status) == qp.SOLVED
    assert _rel(sol1.x, np.asarray(sol.x)) < 1e-9
    probs = [_small_problem(s) for s in range(4)]
    QB = qp.QP(*(jnp.stack([jnp.asarray(pp[k]) for pp in probs]) for k in FIELDS))
    solb = jax.jit(jax.vmap(qp.solve))(QB)
    solve = jax.jit(qp.solve)  # the single-instance oracle, compiled once for the 4 problems
    for i, pp in enumerate(probs):
        np.testing.assert_allclose(
            np.asarray(solb.x[i]), np.asarray(solve(_qp(pp)).x), rtol=1e-8, atol=1e-8
        )
    # batched warm start
    solw = jax.jit(jax.vmap(qp.solve, in_axes=(0, None, 0)), static_argnums=1)(
        QB, S1, qp.warm_state(solb)
    )
    assert np.all(np.asarray(solw.status) == qp.SOLVED)
    xr = reference.solve_reference(*(p[k] for k in FIELDS), solver="daqp")[0]
    sol32 = jax.jit(qp.solve)(_qp(p, jnp.float32))
    assert sol32.x.dtype == jnp.float32
    assert _rel(sol32.x, xr) < 1e-3


def _exact_x(p):
    return reference.solve_reference(*(p[k] for k in FIELDS), solver="daqp", eps=1e-12)[0]


@pytest.mark.timeout(300)
@pytest.mark.parametrize("mode", ["unrolled", "implicit"])
def test_gradients_vs_finite_differences(mode):
    """d(c'x*)/d(q, l, u, A, P) vs central differences of the exact (DAQP) solution, 1e-4 rel."""
    p = _small_problem()
    rng = np.random.default_rng(3)
    c = rng.normal(size=8)
    xr, yr, _ = reference.solve_reference(*(p[k] for k in FIELDS), solver="daqp")
    act = np.abs(yr) > 1e-6
    Ax = p["A"] @ xr
    inactive_gap = np.minimum(Ax - p["l"], p["u"] - Ax)[~act]
    assert act.sum() >= 2 and np.all(inactive_gap > 1e-3)  # strict complementarity
    g = _grad_dot(mode)(_qp(p), jnp.asarray(c))
    h = 1e-6

    def fd(field, idx, sym=False):
        pp = {k: v.copy() for k, v in p.items()}
        pm = {k: v.copy() for k, v in p.items()}
        pp[field][idx] += h
        pm[field][idx] -= h
        if sym:
            pp[field][idx[::-1]] += h
            pm[field][idx[::-1]] -= h
        return (c @ _exact_x(pp) - c @ _exact_x(pm)) / (2 * h)

    checks = [("q", (i,)) for i in range(8)]
    ineq = p["l"] < p["u"]  # an equality row is not differentiable in l or u alone
    checks += [("l", (i,)) for i in np.flatnonzero(act & ineq & (yr < 0))[:3]]
    checks += [("u", (i,)) for i in np.flatnonzero(act & ineq & (yr > 0))[:3]]
    checks += [("A", (i, j)) for i in np.flatnonzero(act)[:2] for j in (0, 5)]
    checks += [("A", (int(np.flatnonzero(~act)[0]), 1))]
    for field, idx in checks:
        want = fd(field, idx)
        got = float(getattr(g, field)[idx])
        assert abs(got - want) <= 1e-4 * max(1.0, abs(want)), (field, idx, got, want)
    want = fd("P", (1, 2), sym=True)
    got = float(g.P[1, 2] + g.P[2, 1])
    assert abs(got - want) <= 1e-4 * max(1.0, abs(want)), ("P", got, want)


@pytest.mark.timeout(120)
def test_unrolled_matches_implicit():
    """Both gradient modes agree to 1e-6 relative on a converged, strictly complementary QP."""
    p = _small_problem()
    c = jnp.asarray(np.arange(8.0))
    gs = [_grad_dot(m)(_qp(p), c) for m in ("unrolled", "implicit")]
    for a, b in zip(*gs, strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-6)


@pytest.mark.timeout(120)
def test_no_recompile_on_new_data():
    """A second call with new numeric data (same shapes) reuses the compiled program."""
    traces = collections.Counter()

    @jax.jit
    def f(Q):
        traces["n"] += 1
        return qp.solve(Q)

    f(_qp(_small_problem(0))).x.block_until_ready()
    f(_qp(_small_problem(1))).x.block_until_ready()
    assert traces["n"] == 1


def test_settings_validation():
    with pytest.raises(ValueError, match="iters"):
        qp.ADMMSettings(iters=0)
    with pytest.raises(ValueError, match="alpha"):
        qp.ADMMSettings(alpha=2.5)
    with pytest.raises(ValueError, match="grad"):
        qp.ADMMSettings(grad="magic")
    with pytest.raises(ValueError, match="iters"):
        qp.ADMMSettings(iters=5.0)
    assert hash(qp.ADMMSettings()) == hash(qp.ADMMSettings())
    from hqp_jax import ipm

    for bad in (-1, 2.0, True):
        with pytest.raises(ValueError, match="polish_corrections"):
            ipm.IPMSettings(polish_corrections=bad)


def test_public_names():
    for name in qp.__all__:
        assert hasattr(qp, name), name
    assert (qp.SOLVED, qp.MAX_ITER, qp.PRIMAL_INFEASIBLE, qp.DUAL_INFEASIBLE, qp.NON_FINITE) == (
        0,
        1,
        2,
        3,
        4,
    )


@pytest.mark.offload  # ~30 s of compiling: runs in the child pytest (conftest.py)
@pytest.mark.timeout(300)
def test_active_set_solve_capacity(corpus):
    """``active_set_solve(capacity=k)`` (the held rows gathered into a KKT system of n + k)
    against the full (n + m) system, with daqp's exact active set as the guess, on the first 30
    corpus QPs (float64): with k = n the same certificate on every QP and, where
    certified, x within 1e-9 of the full system's and the same Aᵀy to 1e-9 relative; with k = 1,
    a certified guess holding more rows is refused."""
    C, refs = corpus
    full = jax.jit(lambda Q, lo, up: qp.active_set_solve(Q, lo, up))
    capped = jax.jit(lambda Q, lo, up, k: qp.active_set_solve(Q, lo, up, capacity=k),
                     static_argnums=3)
    n_cert = n_refused = 0
    for p, (xr, yr, st) in list(zip(C, refs, strict=True))[:30]:
        if st != "solved":
            continue
        Q = _qp(p)
        n = p["q"].shape[0]
        thr = 1e-9 * (1.0 + np.max(np.abs(yr)))
        lo, up = jnp.asarray(yr < -thr), jnp.asarray(yr > thr)
        xa, ya, oka = full(Q, lo, up)
        xb, yb, okb = capped(Q, lo, up, n)
        held = int(jnp.sum((lo | up) | (Q.l == Q.u)))
        assert bool(okb) == (bool(oka) and held <= n), p["kind"]
        if not bool(okb):
            continue
        n_cert += 1
        ysc = 1.0 + float(jnp.max(jnp.abs(ya)))
        assert _rel(xb, np.asarray(xa)) <= 1e-9, p["kind"]
        # y itself is not unique where held rows are dependent (the degenerate kind): Aᵀy is.
        aty = float(jnp.max(jnp.abs(Q.A.T @ (yb - ya))))
        assert aty <= 1e-9 * ysc * (1.0 + float(jnp.max(jnp.abs(Q.A)))), (p["kind"], aty)
        if held >= 2:
            *_, ok_small = capped(Q, lo, up, 1)
            assert not bool(ok_small), p["kind"]
            n_refused += 1
    print(f"capacity: {n_cert} certified, {n_refused} refused")
    assert n_cert >= 20 and n_refused >= 20, (n_cert, n_refused)
