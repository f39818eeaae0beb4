"""Tests of hqp_jax.native (the ADMM of hqp_jax.qp as one C++ XLA FFI kernel).

Oracles: hqp_jax.qp.solve (the same algorithm in XLA), DAQP (exact), central finite differences
of the exact solution. Tolerances are stated at each assertion. The kernel is compiled on first
use (~8 s); without a C++ compiler the module skips, a compile error fails.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from qp_problems import assert_refines_slow_direction, assert_same_solve, padded_corpus_batch
from qp_problems import small_problem as _small_problem

from hqp_jax import native, qp, qp_corpus, reference

FIELDS = ("P", "q", "A", "l", "u")


@pytest.fixture(scope="module", autouse=True)
def kernel():
    try:
        native._compiler()
    except native.NativeBuildError as e:
        pytest.skip(f"no C++ compiler: {e}")
    return native.build()  # a compile error fails the tests here


def _qp(p, dtype=jnp.float64):
    return qp.QP(*(jnp.asarray(p[k], dtype) for k in FIELDS))


@pytest.mark.timeout(300)
def test_matches_xla_admm_on_corpus():
    """Same statuses as hqp_jax.qp.solve on 48 corpus QPs (feasible, infeasible, unbounded;
    padded to one shape, solutions unchanged); on the solved ones x as close to DAQP's exact
    solution as the XLA solver's (+1e-6 relative) where P is definite, P x and the objective
    within 1e-6 relative of it where P is singular (non-unique minimizer)."""
    C = qp_corpus.make_corpus(48, seed=1, kinds=qp_corpus.FEASIBLE_KINDS
                              + qp_corpus.INFEASIBLE_KINDS)
    Q = padded_corpus_batch(C)
    s = qp.ADMMSettings()
    a = jax.jit(jax.vmap(lambda Q: qp.solve(Q, s)))(Q)
    b = jax.jit(jax.vmap(lambda Q: native.solve(Q, s)))(Q)
    n_solved = assert_same_solve(C, a, b)
    assert n_solved >= 12, n_solved  # the comparison above is not vacuous


@pytest.mark.timeout(120)
def test_polish_early_stop_keeps_refining_a_slow_direction():
    """The native polish stops refining at its fixed point; a direction that P sees only at
    1e-14 (below the polish's delta = 1e-9) with a gradient on it is not one: the
    stationarity residual delta |dx| keeps it refining (qp_problems' helper: x as
    hqp_jax.qp.solve's to 1e-12)."""
    assert_refines_slow_direction(jax.jit(native.solve))


@pytest.mark.timeout(120)
def test_vmap_equals_single_and_warm_start():
    """A vmapped batch is one kernel call looping over the problems: bitwise equal to the
    single solves. A warm start from the solution stays there (1e-9)."""
    C = qp_corpus.make_corpus(6, seed=2, kinds=("rhqp_level1",))
    Q = qp.QP(*(jnp.asarray(np.stack([p[k] for p in C])) for k in FIELDS))
    s = qp.ADMMSettings()
    batched = jax.jit(jax.vmap(lambda Q: native.solve(Q, s)))(Q)
    single = jax.jit(lambda Q: native.solve(Q, s))
    for i, p in enumerate(C):
        one = single(_qp(p))
        np.testing.assert_array_equal(np.asarray(batched.x[i]), np.asarray(one.x))
        np.testing.assert_array_equal(np.asarray(batched.status[i]), np.asarray(one.status))
    p = _small_problem()
    sol = single(_qp(p))
    assert int(sol.status) == qp.SOLVED
    again = jax.jit(lambda Q, w: native.solve(Q, s, w))(_qp(p), qp.warm_state(sol))
    assert float(jnp.max(jnp.abs(again.x - sol.x))) <= 1e-9


@pytest.mark.timeout(120)
def test_non_finite_input_and_shapes():
    """NaN / inf input: status NON_FINITE, the warm start as output, zero (finite) gradients;
    shapes that are not one QP raise at trace time."""
    p = _small_problem()
    Q = _qp(p)
    solve = jax.jit(native.solve)
    grad = jax.jit(jax.grad(lambda Q: jnp.sum(native.solve(Q).x)))
    for field, val in (("q", np.nan), ("P", np.inf), ("A", np.nan), ("l", np.nan)):
        bad = Q._replace(**{field: getattr(Q, field).at[0].set(val)})
        sol = solve(bad)
        assert int(sol.status) == qp.NON_FINITE
        assert np.all(np.asarray(sol.x) == 0.0) and float(sol.prim_res) == 0.0
        g = grad(bad)
        assert all(np.all(np.isfinite(np.asarray(v))) for v in g)
    with pytest.raises(ValueError, match="one QP per call"):
        native.solve(qp.QP(*(jnp.stack([v, v]) for v in Q)))


@pytest.mark.timeout(300)
def test_gradients_vs_finite_differences_and_xla():
    """d(c'x*)/d(q, l, u, P) through the native solve (implicit KKT adjoint) vs central
    differences of DAQP's exact solution, 1e-4 relative, and vs hqp_jax.qp's implicit mode
    (1e-7 relative)."""
    p = _small_problem()
    c = jnp.asarray(np.random.default_rng(3).normal(size=8))
    xr, yr, _ = reference.solve_reference(*(p[k] for k in FIELDS), solver="daqp")
    act = np.abs(yr) > 1e-6
    g = jax.jit(jax.grad(lambda Q: jnp.dot(native.solve(Q).x, c)))(_qp(p))
    gx = jax.jit(jax.grad(lambda Q: jnp.dot(
        qp.solve(Q, qp.ADMMSettings(grad="implicit")).x, c)))(_qp(p))
    for a, b in zip(g, gx, strict=True):
        assert np.allclose(np.asarray(a), np.asarray(b), rtol=1e-7, atol=1e-7)
    h = 1e-6

    def fd(field, idx, sym=False):
        pp = {k: v.copy() for k, v in p.items()}
        pm = {k: v.copy() for k, v in p.items()}
        for d, sgn in ((pp, 1), (pm, -1)):
            d[field][idx] += sgn * h
            if sym:
                d[field][idx[::-1]] += sgn * h
        xp = reference.solve_reference(*(pp[k] for k in FIELDS), solver="daqp", eps=1e-12)[0]
        xm = reference.solve_reference(*(pm[k] for k in FIELDS), solver="daqp", eps=1e-12)[0]
        return float(np.asarray(c) @ (xp - xm) / (2 * h))

    ineq = p["l"] < p["u"]
    checks = [("q", (i,)) for i in range(8)]
    checks += [("l", (i,)) for i in np.flatnonzero(act & ineq & (yr < 0))[:3]]
    checks += [("u", (i,)) for i in np.flatnonzero(act & ineq & (yr > 0))[:3]]
    assert len(checks) >= 10
    for field, idx in checks:
        want = fd(field, idx)
        got = float(getattr(g, field)[idx])
        assert abs(got - want) <= 1e-4 * max(1.0, abs(want)), (field, idx, got, want)
    want = fd("P", (1, 2), sym=True)
    assert abs(float(g.P[1, 2] + g.P[2, 1]) - want) <= 1e-4 * max(1.0, abs(want))


@pytest.mark.timeout(120)
def test_float32():
    """float32 kernel: the XLA solver's float32 status, x within 1e-3 of the float64 solution
    (the default eps 1e-6 is below float32's resolution of these residuals, so neither reports
    SOLVED)."""
    p = _small_problem()
    s32 = jax.jit(native.solve)(_qp(p, jnp.float32))
    s64 = jax.jit(native.solve)(_qp(p))
    assert s32.x.dtype == jnp.float32
    assert int(s32.status) == int(jax.jit(qp.solve)(_qp(p, jnp.float32)).status)
    assert int(s64.status) == qp.SOLVED
    assert float(jnp.max(jnp.abs(s32.x - s64.x.astype(jnp.float32)))) <= 1e-3


@pytest.mark.timeout(300)
def test_bench_qp_native_smoke(tmp_path):
    """``scripts/bench_qp.py --solver native`` runs end to end and reports every batched
    solution as checked against the exact reference (figures are not asserted: timings)."""
    import json
    import pathlib
    import subprocess
    import sys

    root = pathlib.Path(__file__).resolve().parents[1]
    out = tmp_path / "bench.json"
    subprocess.run([sys.executable, str(root / "scripts" / "bench_qp.py"), "--quick",
                    "--solver", "native", "--refs", "daqp", "--n-solves", "40",
                    "--batches", "1,16", "--json", str(out)], check=True, cwd=root, timeout=280)
    rep = json.loads(out.read_text())
    assert rep["config"]["solver"] == "native"
    lat = rep["latency"]["rhqp_level1"]
    assert lat["ours"]["n"] > 0 and "daqp" in lat["refs"]
    for rows in rep["throughput"].values():
        assert [r["batch"] for r in rows] == [1, 16]
        assert all(r["checked"] >= 1 and r["finite"] for r in rows)


@pytest.mark.timeout(300)
def test_active_set_solve_matches_xla():
    """native.active_set_solve vs hqp_jax.qp.active_set_solve on 36 corpus QPs (padded to one
    shape, solutions unchanged), with the active set read off an ADMM solution (mostly right)
    and an empty guess (mostly wrong): the same certificate on every guess; where certified,
    the same objective (1e-9 relative), the same P x (1e-7: x itself may move along P's null
    space, where only the 1e-10 regularization pins it) and feasible."""
    C = qp_corpus.make_corpus(36, seed=4)
    Q = padded_corpus_batch(C)
    s = qp.ADMMSettings(iters=200)
    sol = jax.jit(jax.vmap(lambda Q: qp.solve(Q, s)))(Q)
    xla = jax.jit(jax.vmap(lambda Q, lo, up, xr: qp.active_set_solve(Q, lo, up, x_ref=xr)))
    ours = jax.jit(jax.vmap(lambda Q, lo, up, xr: native.active_set_solve(Q, lo, up,
                                                                          x_ref=xr)))
    thr = 1e-9 * (1.0 + jnp.max(jnp.abs(sol.y), axis=1, keepdims=True))
    none = jnp.zeros_like(sol.y, bool)
    xr = sol.x + 0.01
    n_cert = n_fail = 0
    for lo, up in ((sol.y < -thr, sol.y > thr), (none, none)):
        (XA, _, OKA), (XB, _, OKB) = xla(Q, lo, up, xr), ours(Q, lo, up, xr)
        np.testing.assert_array_equal(np.asarray(OKA), np.asarray(OKB))
        for i, p in enumerate(C):
            if not bool(OKB[i]):
                n_fail += 1
                continue
            n_cert += 1
            k = p["q"].shape[0]
            xa, xb = np.asarray(XA[i, :k]), np.asarray(XB[i, :k])
            P, q = p["P"], p["q"]
            f = lambda x, P=P, q=q: float(0.5 * x @ P @ x + q @ x)  # noqa: E731
            assert abs(f(xa) - f(xb)) <= 1e-9 * (1.0 + abs(f(xa))), p["kind"]
            px = float(np.max(np.abs(P @ (xa - xb))))
            assert px <= 1e-7 * (1.0 + float(np.max(np.abs(P @ xa)))), (p["kind"], px)
            Ax = p["A"] @ xb
            assert np.all(Ax >= p["l"] - 1e-7 * (1 + np.abs(p["l"])))
            assert np.all(Ax <= p["u"] + 1e-7 * (1 + np.abs(p["u"])))
    assert n_cert >= 12 and n_fail >= 3, (n_cert, n_fail)
