"""Small QPs with known structure shared by the solver tests (test_qp, test_native)."""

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
