"""The input rules every QP solver shares (qp.solve, ipm.solve, qp_kernel.solve, native.solve,
realtime.RealtimeQP): ``l_i > u_i`` is PRIMAL_INFEASIBLE, never SOLVED; an infinity on the wrong
side of a bound (``l_i = +inf``, ``u_i = −inf``) is NON_FINITE with finite output (they used to
give SOLVED at an infinite residual, or NaN); shapes that are not one problem raise a clear
ValueError; settings must be finite. Tiny problems (n = 2, m = 2), float64."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hqp_jax import ipm, native, qp, qp_kernel, realtime

P = np.eye(2)
Q = np.array([1.0, 1.0])
A = np.eye(2)
L = np.array([-1.0, -1.0])
U = np.array([1.0, 1.0])


def _solvers():
    out = {
        "admm": jax.jit(qp.solve),
        "ipm": jax.jit(ipm.solve),
        "kernel": jax.jit(lambda p: qp_kernel.solve(p, impl="xla")),
    }
    if native.available():
        out["native"] = jax.jit(native.solve)
        rt = realtime.RealtimeQP(2, 2, solver="direct", warm_start=False)
        out["realtime"] = lambda p: rt.solve(*(np.asarray(v) for v in p))
    return out


SOLVERS = _solvers()


def _qp(l=L, u=U):
    return qp.QP(*(jnp.asarray(v, jnp.float64) for v in (P, Q, A, l, u)))


@pytest.mark.offload  # ~1 min of compiling five solvers: runs in the child pytest (conftest.py)
@pytest.mark.timeout(400)
def test_crossed_bounds_and_wrong_side_infinities():
    for name in sorted(SOLVERS):
        _check_rules(name, SOLVERS[name])


def _check_rules(name, solve):
    ok = solve(_qp())
    assert int(ok.status) == qp.SOLVED
    np.testing.assert_allclose(np.asarray(ok.x), [-1.0, -1.0], atol=1e-8)
    # l_0 = 1 > u_0 = 0: no x satisfies row 0 (the ADMM's clip made it A x = u, "SOLVED").
    bad = solve(_qp(l=[1.0, -1.0], u=[0.0, 1.0]))
    assert int(bad.status) == qp.PRIMAL_INFEASIBLE, (name, int(bad.status))
    for l, u in (([np.inf, -1.0], U), (L, [1.0, -np.inf]), ([np.inf, -np.inf], [np.inf, np.inf])):
        s = solve(_qp(l=l, u=u))
        assert int(s.status) == qp.NON_FINITE, (name, l, u, int(s.status))
        for v in (s.x, s.z, s.y, s.prim_res, s.dual_res):
            assert np.all(np.isfinite(np.asarray(v))), (name, l, u)
    # −inf below and +inf above are "no bound": the unconstrained optimum x = −q.
    free = solve(_qp(l=[-np.inf, -np.inf], u=[np.inf, np.inf]))
    assert int(free.status) == qp.SOLVED
    np.testing.assert_allclose(np.asarray(free.x), -Q, atol=1e-8)


@pytest.mark.timeout(120)
def test_shapes_settings_and_dtype_errors():
    good = _qp()
    for solve in (qp.solve, ipm.solve):
        with pytest.raises(ValueError, match="one QP per call"):
            solve(good._replace(l=good.l[:1]))
        with pytest.raises(ValueError, match="one QP per call"):
            solve(good._replace(q=good.q[:, None]))
        with pytest.raises(ValueError, match="warm start shapes"):
            solve(good, warm=qp.QPState(jnp.zeros(3), jnp.zeros(2), jnp.zeros(2)))
    for name in ("sigma", "rho", "eps_abs"):
        with pytest.raises(ValueError, match=f"{name} must be a finite number"):
            qp.ADMMSettings(**{name: float("inf")})
    qp.ADMMSettings(rho=np.float32(0.1), eps_abs=np.float64(1e-6))  # numpy numbers are numbers
    if native.available():
        with pytest.raises(ValueError, match="float32 or float64 data only"):
            native.solve(qp.QP(*(jnp.asarray(v, jnp.float16) for v in (P, Q, A, L, U))))


@pytest.mark.timeout(120)
def test_ipm_declared_equality_row_must_be_one():
    """``eq_rows`` naming a free row used to pin it to A x = 0 and report SOLVED at the wrong
    point; now such a solve is never SOLVED."""
    p = qp.QP(*(jnp.asarray(v) for v in (P, [0.5, 0.5], A, [-np.inf, -np.inf], [np.inf, np.inf])))
    s = ipm.solve(p, ipm.IPMSettings(polish=False), eq_rows=(1,))
    assert int(s.status) != qp.SOLVED
    s = ipm.solve(p._replace(l=p.l.at[1].set(0.0), u=p.u.at[1].set(0.0)),
                  ipm.IPMSettings(polish=False), eq_rows=(1,))
    assert int(s.status) == qp.SOLVED
    np.testing.assert_allclose(np.asarray(s.x), [-0.5, 0.0], atol=1e-8)
