"""hqp_jax.realtime.RealtimeQP (one QP shape compiled for a loop, one array in and out),
float64. Oracle: the solver it wraps (``qp.solve``, or ``native.solve`` for the native kernel's
XLA and direct C entries) jitted on its own, on the same problems and warm starts; the
comparisons are at 1e-12 (the same arithmetic in two compiled programs)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from qp_problems import FIELDS, small_problem

from hqp_jax import native, qp, realtime

pytestmark = pytest.mark.timeout(300)
N, M = 8, 12


def _qp(p):
    return qp.QP(*(jnp.asarray(p[k]) for k in FIELDS))


def _same(sol, ref):
    x = np.asarray(ref.x)
    assert sol.status == int(ref.status)
    assert sol.polished == bool(ref.polished)
    assert np.max(np.abs(sol.x - x)) <= 1e-12 * (1 + np.max(np.abs(x)))
    for a, b in ((sol.z, ref.z), (sol.y, ref.y)):
        b = np.asarray(b)
        assert np.max(np.abs(a - b)) <= 1e-12 * (1 + np.max(np.abs(b)))
    assert abs(sol.prim_res - float(ref.prim_res)) <= 1e-12
    assert abs(sol.dual_res - float(ref.dual_res)) <= 1e-12


@pytest.mark.parametrize("solver", ["xla", "native", "direct"])
def test_cold_and_warm_solves_equal_the_wrapped_solver(solver):
    if solver != "xla" and not native.available():
        pytest.skip("the native kernel does not build here")
    settings = qp.ADMMSettings(iters=30)
    wrapped = qp.solve if solver == "xla" else native.solve
    ref = jax.jit(lambda q, w=None: wrapped(q, settings, w))
    p0, p1 = small_problem(0), small_problem(1)
    rt = realtime.RealtimeQP(N, M, settings, solver=solver)
    assert rt.solver == solver
    r0 = ref(_qp(p0))
    s0 = rt.solve(*(p0[k] for k in FIELDS))  # cold: zeros
    _same(s0, r0)
    assert s0.status == qp.SOLVED
    # Warm: the second problem starts from the first answer.
    s1 = rt.solve(*(p1[k] for k in FIELDS))
    r1 = ref(_qp(p1), qp.QPState(r0.x, r0.z, r0.y))
    _same(s1, r1)
    # A third solve warm starts from the second answer (direct: its buffers alternate).
    s2 = rt.solve(*(p0[k] for k in FIELDS))
    _same(s2, ref(_qp(p0), qp.QPState(r1.x, r1.z, r1.y)))
    rt.reset()
    _same(rt.solve(*(p1[k] for k in FIELDS)), ref(_qp(p1)))
    cold = realtime.RealtimeQP(N, M, settings, solver=solver, warm_start=False)
    cold.solve(*(p0[k] for k in FIELDS))
    _same(cold.solve(*(p1[k] for k in FIELDS)), ref(_qp(p1)))


@pytest.mark.parametrize("solver", ["xla", "direct"])
def test_non_finite_input_and_errors(solver):
    if solver == "direct" and not native.available():
        pytest.skip("the native kernel does not build here")
    rt = realtime.RealtimeQP(N, M, solver=solver)
    p = small_problem(0)
    bad = dict(p, P=p["P"].copy())
    bad["P"][0, 1] = np.nan
    s = rt.solve(*(bad[k] for k in FIELDS))
    assert s.status == qp.NON_FINITE
    assert np.all(np.isfinite(s.x)) and np.all(np.isfinite(s.y))
    s = rt.solve(*(p[k] for k in FIELDS))  # the loop goes on from the sanitized warm start
    assert s.status == qp.SOLVED
    with pytest.raises(ValueError, match="broadcast"):
        rt.solve(p["P"], p["q"], p["A"][:5], p["l"], p["u"])
    with pytest.raises(ValueError, match="n must be"):
        realtime.RealtimeQP(0, M)
    with pytest.raises(ValueError, match="dtype"):
        realtime.RealtimeQP(N, M, dtype=np.int32)
    with pytest.raises(ValueError, match="solver"):
        realtime.RealtimeQP(N, M, solver="osqp")


def test_direct_float32_equals_the_native_custom_call():
    """float32: the direct C entry and the XLA custom call run the same kernel, bit for bit."""
    if not native.available():
        pytest.skip("the native kernel does not build here")
    a = realtime.RealtimeQP(N, M, solver="direct", dtype=np.float32)
    b = realtime.RealtimeQP(N, M, solver="native", dtype=np.float32)
    for i in range(3):
        p = small_problem(i)
        sa, sb = a.solve(*(p[k] for k in FIELDS)), b.solve(*(p[k] for k in FIELDS))
        assert sa.x.dtype == np.float32
        for u, v in zip(sa, sb, strict=True):
            np.testing.assert_array_equal(u, v)


def test_solve_packed_rejects_mismatched_buffers():
    if not native.available():
        pytest.skip("the native kernel does not build here")
    k = N * N + N + M * N + 2 * M
    with pytest.raises(ValueError, match="solve_packed"):
        native.solve_packed(jnp.zeros(k - 1), jnp.zeros(N + 2 * M + 4), N, M)
    with pytest.raises(ValueError, match="solve_packed"):
        native.solve_packed(jnp.zeros(k), jnp.zeros(N + 2 * M + 4, jnp.float32), N, M)


def test_direct_solves_of_many_shapes_interleaved_match_solo_solves():
    """The kernel keeps a thread's workspaces for its last 8 shapes: ten shapes solved in turn
    (each evicting another) give bit for bit the answers of each shape solved alone."""
    if not native.available():
        pytest.skip("the native kernel does not build here")
    shapes = [(N + i, M + 2 * i) for i in range(10)]
    probs = []
    for i, (n, m) in enumerate(shapes):
        p = small_problem(i)
        P = np.eye(n)
        P[:N, :N] = p["P"]
        A = np.zeros((m, n))
        A[:M, :N] = p["A"]
        A[M:, N:N + (m - M) // 2] = np.eye(m - M)[:, : (m - M) // 2]  # boxes on the new vars
        probs.append((P, np.r_[p["q"], np.ones(n - N)], A, np.r_[p["l"], -np.ones(m - M)],
                      np.r_[p["u"], np.ones(m - M)]))
    solo = []
    for (n, m), pr in zip(shapes, probs, strict=True):
        rt = realtime.RealtimeQP(n, m, solver="direct", warm_start=False)
        solo.append(np.array(rt.solve(*pr).x))
    rts = [realtime.RealtimeQP(n, m, solver="direct", warm_start=False) for n, m in shapes]
    for _ in range(2):
        for rt, pr, ref in zip(rts, probs, solo, strict=True):
            np.testing.assert_array_equal(rt.solve(*pr).x, ref)
