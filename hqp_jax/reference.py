"""Exact reference QP solvers (tests and benchmarks only; backends are imported lazily).

All take the canonical form of :mod:`hqp_jax.qp`, ``min 1/2 x'Px + q'x  s.t.  l <= A x <= u``
(numpy, +-inf allowed, ``l == u`` equality), and return the dual ``y`` in the same convention:
``P x + q + A' y = 0``, ``y_i > 0`` at an upper bound, ``y_i < 0`` at a lower bound.

Backends: ``proxsuite`` (dense ProxQP), ``daqp`` (dual active set; needs P positive definite),
``clarabel`` (interior point), ``osqp`` (ADMM + polish, sparse).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

SOLVERS = ("proxsuite", "daqp", "clarabel", "osqp")
_BIG = 1e20


def _split(A, l, u):
    """Row classes: equality, finite lower, finite upper (free rows drop out)."""
    l = np.asarray(l, float)
    u = np.asarray(u, float)
    lf = np.isfinite(l) & (l > -_BIG)
    uf = np.isfinite(u) & (u < _BIG)
    eq = lf & uf & (l == u)
    return eq, lf & ~eq, uf & ~eq


def prepare(P, q, A, l, u, solver: str = "proxsuite", eps: float = 1e-10) -> Callable[[], tuple]:
    """Convert the problem once and return ``run() -> (x, y, status_str)`` for timing.

    ``run`` performs the full solve of this problem from the prepared arrays (for proxsuite the
    dense ``init`` + ``solve`` on a preallocated object, i.e. the factorisation is included, like
    in :func:`hqp_jax.qp.solve`); only the Python-side conversion is hoisted out.
    """
    P = np.ascontiguousarray(0.5 * (np.asarray(P, float) + np.asarray(P, float).T))
    q = np.ascontiguousarray(q, float)
    A = np.ascontiguousarray(A, float)
    l = np.asarray(l, float)
    u = np.asarray(u, float)
    n, m = q.shape[0], A.shape[0]
    eq, lo, up = _split(A, l, u)
    if solver == "proxsuite":
        import proxsuite

        ineq = lo | up
        ie = np.flatnonzero(eq)
        ii = np.flatnonzero(ineq)
        Ae, be = A[ie], l[ie]
        C = A[ii]
        cl = np.where(lo[ii], l[ii], -_BIG)
        cu = np.where(up[ii], u[ii], _BIG)
        qp = proxsuite.proxqp.dense.QP(n, len(ie), len(ii))
        qp.settings.eps_abs = eps
        qp.settings.eps_rel = 0.0
        qp.settings.max_iter = 10_000
        qp.settings.verbose = False

        def run():
            qp.init(
                P,
                q,
                Ae if len(ie) else None,
                be if len(ie) else None,
                C if len(ii) else None,
                cl if len(ii) else None,
                cu if len(ii) else None,
            )
            qp.solve()
            y = np.zeros(m)
            y[ie] = qp.results.y
            y[ii] = qp.results.z
            st = str(qp.results.info.status).split(".")[-1]
            return qp.results.x.copy(), y, st

        return run
    if solver == "daqp":
        import daqp

        keep = np.flatnonzero(eq | lo | up)
        Ak = np.ascontiguousarray(A[keep])
        bu = np.ascontiguousarray(np.where(up[keep] | eq[keep], u[keep], 1e30))
        bl = np.ascontiguousarray(np.where(lo[keep] | eq[keep], l[keep], -1e30))
        sense = np.where(eq[keep], 5, 0).astype(np.int32)

        def run():
            x, _, flag, info = daqp.solve(P, q, Ak, bu, bl, sense)
            y = np.zeros(m)
            y[keep] = info["lam"]
            st = {
                1: "solved",
                2: "solved",
                -1: "primal_infeasible",
                -2: "cycling",
                -3: "unbounded",
            }.get(int(flag), f"flag{int(flag)}")
            return np.asarray(x, float).copy(), y, st

        return run
    if solver == "clarabel":
        import clarabel
        from scipy import sparse

        ie, iu, il = np.flatnonzero(eq), np.flatnonzero(up), np.flatnonzero(lo)
        Ac = sparse.csc_matrix(np.vstack([A[ie], A[iu], -A[il]]))
        bc = np.concatenate([l[ie], u[iu], -l[il]])
        cones = []
        if len(ie):
            cones.append(clarabel.ZeroConeT(len(ie)))
        if len(iu) + len(il):
            cones.append(clarabel.NonnegativeConeT(len(iu) + len(il)))
        st = clarabel.DefaultSettings()
        st.verbose = False
        st.tol_gap_abs = st.tol_gap_rel = st.tol_feas = eps
        st.tol_ktratio = 1e-8
        Pc = sparse.csc_matrix(np.triu(P))

        def run():
            sol = clarabel.DefaultSolver(Pc, q, Ac, bc, cones, st).solve()
            zc = np.asarray(sol.z)
            y = np.zeros(m)
            y[ie] = zc[: len(ie)]
            y[iu] += zc[len(ie) : len(ie) + len(iu)]
            y[il] -= zc[len(ie) + len(iu) :]
            s = str(sol.status).lower()
            s = "solved" if s == "solved" else s
            return np.asarray(sol.x, float), y, s

        return run
    if solver == "osqp":
        import osqp
        from scipy import sparse

        lo_o = np.where(np.isfinite(l) & (l > -_BIG), l, -np.inf)
        up_o = np.where(np.isfinite(u) & (u < _BIG), u, np.inf)
        Ps = sparse.csc_matrix(np.triu(P))
        As = sparse.csc_matrix(A)

        def run():
            prob = osqp.OSQP()
            prob.setup(
                P=Ps,
                q=q,
                A=As,
                l=lo_o,
                u=up_o,
                eps_abs=eps,
                eps_rel=0.0,
                max_iter=100_000,
                polishing=True,
                verbose=False,
            )
            r = prob.solve()
            s = str(r.info.status).lower()
            return np.asarray(r.x, float), np.asarray(r.y, float), s

        return run
    raise ValueError(f"unknown reference solver {solver!r}; choose one of {SOLVERS}")


def solve_reference(P, q, A, l, u, solver: str = "proxsuite", eps: float = 1e-10):
    """Solve one QP with an exact solver.

    Args:
        P, q, A, l, u: numpy problem data in the canonical form (+-inf allowed).
        solver: one of :data:`SOLVERS`.
        eps: absolute accuracy requested from the backend.

    Returns:
        ``(x, y, status)``: primal (n,), dual (m,) in the convention of :mod:`hqp_jax.qp`, and the
        backend's status as a lower-case string (``"solved"`` on success for every backend).
    """
    x, y, st = prepare(P, q, A, l, u, solver, eps)()
    st = st.lower()
    if "solved" in st and "inaccurate" not in st and "not" not in st:
        st = "solved"
    return x, y, st


def kkt_residuals(P, q, A, l, u, x, y) -> tuple[float, float]:
    """(primal violation, dual residual) in the infinity norm of a candidate (x, y)."""
    Ax = A @ x
    viol = np.max(np.maximum(np.maximum(l - Ax, Ax - u), 0.0), initial=0.0)
    dual = np.max(np.abs(P @ x + q + A.T @ y), initial=0.0)
    return float(viol), float(dual)
