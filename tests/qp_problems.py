"""Small QPs with known structure and corpus comparisons shared by the solver tests."""

import numpy as np


def small_problem(seed=0):
    """A strictly convex QP with a unique, strictly complementary solution (checked by DAQP)."""
    rng = np.random.default_rng(seed)
    n, m = 8, 12
    B = rng.normal(size=(n, n))
    P = B @ B.T / n + 0.5 * np.eye(n)
    q = rng.normal(size=n)
    A = rng.normal(size=(m, n))
    x0 = rng.normal(size=n) * 0.1
    l = A @ x0 - rng.uniform(0.1, 1.0, m)
    u = A @ x0 + rng.uniform(0.1, 1.0, m)
    l[0] = u[0] = A[0] @ x0  # one equality
    u[3] = np.inf
    l[4] = -np.inf
    return dict(P=P, q=q, A=A, l=l, u=u)


FIELDS = ("P", "q", "A", "l", "u")


def assert_refines_slow_direction(solve):
    """``solve`` (a jitted QP → QPSolution) keeps refining along a direction P sees only at
    1e-14 (below the polish's δ = 1e-9) with a gradient on it, where each refinement step moves
    x3 by ~g / δ: a stop that tested P Δx alone left x3 at -3.0e-4 where hqp_jax.qp.solve's
    full refinement reaches -1.2e-3. Both SOLVED, x equal to qp.solve's to 1e-12."""
    import jax
    import jax.numpy as jnp

    from hqp_jax import qp

    P = np.diag([1.0, 1.0, 1e-14])
    q = np.array([1.0, -1.0, 1e-13])
    u = np.array([0.5, 0.5, 100.0])
    Q = qp.QP(*(jnp.asarray(v) for v in (P, q, np.eye(3), -u, u)))
    a, b = jax.jit(qp.solve)(Q), solve(Q)
    assert int(a.status) == int(b.status) == qp.SOLVED
    assert float(a.x[2]) < -1e-3  # qp.solve's refinement did move x3
    np.testing.assert_allclose(np.asarray(b.x), np.asarray(a.x), rtol=0, atol=1e-12)


def padded_corpus_batch(C):
    """Corpus QPs (dicts) padded to one shape with ``qp_corpus.pad`` (each solution
    unchanged) and stacked: one compiled batch per solver instead of one compile per shape."""
    import jax.numpy as jnp

    from hqp_jax import qp, qp_corpus

    n, m = (max(p[k].shape[0] for p in C) for k in ("q", "l"))
    padded = [qp_corpus.pad(p, n, m) for p in C]
    return qp.QP(*(jnp.asarray(np.stack([p[k] for p in padded])) for k in FIELDS))


def assert_same_solve(C, a, b):
    """``b`` (a batched QPSolution over the padded ``C``) against the reference solver's ``a``:
    the same statuses, finite x; on the SOLVED problems x as close to DAQP's exact solution as
    ``a``'s (+1e-6 relative, + the spread between DAQP and Clarabel where it matters) where P
    is definite (SOLVED bounds the residuals, not |x − x*|, and these levels are
    ill-conditioned), P x and the objective within 1e-6 relative of ``a``'s
    where P is singular (the minimizer is not unique); primal residuals within 1e-6.
    Returns the number of SOLVED problems."""
    from hqp_jax import qp, reference

    np.testing.assert_array_equal(np.asarray(a.status), np.asarray(b.status))
    assert np.all(np.isfinite(np.asarray(b.x)))
    n_solved = 0
    for i, p in enumerate(C):
        k = p["q"].shape[0]
        xa, xb = np.asarray(a.x[i, :k]), np.asarray(b.x[i, :k])
        if int(b.status[i]) == qp.SOLVED:
            n_solved += 1
            P = p["P"]
            if np.linalg.eigvalsh(P)[0] > 1e-8:
                xr = reference.solve_reference(*(p[f] for f in FIELDS), solver="daqp")[0]
                rel = lambda x, xr=xr: np.max(np.abs(x - xr)) / max(1.0, np.max(np.abs(xr)))
                allowed = max(1e-6, rel(xa) + 1e-6)
                if rel(xb) > allowed:
                    # On the worst-conditioned levels (cond P ~1e6) the exact solvers disagree
                    # by more than 1e-6 themselves (corpus seed 1, #44: DAQP vs Clarabel
                    # 3.0e-6, vs ProxSuite 4.5e-6): allow that spread too.
                    xc = reference.solve_reference(*(p[f] for f in FIELDS), solver="clarabel")[0]
                    allowed += rel(xc)
                assert rel(xb) <= allowed, (p["kind"], rel(xb), rel(xa), allowed)
            else:
                f = lambda x, P=P, q=p["q"]: 0.5 * x @ P @ x + q @ x  # noqa: E731
                assert np.max(np.abs(P @ (xa - xb))) <= 1e-6 * max(1.0, np.max(np.abs(P @ xa)))
                assert abs(f(xa) - f(xb)) <= 1e-6 * max(1.0, abs(f(xa))), p["kind"]
        pa, pb = float(a.prim_res[i]), float(b.prim_res[i])
        assert abs(pa - pb) <= 1e-6 * max(1.0, pa)
    return n_solved
