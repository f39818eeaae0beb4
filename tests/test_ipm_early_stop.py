"""The interior point's early stop (``ipm.solve(..., stop_when_done=True)``), float64 and float32.

Oracle: the same solve with the fixed ``settings.iters`` Newton steps. A frozen iterate (converged
to ``tol``, or non-finite) is a fixed point of the step, so ending the loop there must give the
same bits, alone, for a whole batch (the loop then runs until every problem is frozen) and in
the cascade's fast-path fallback, which uses it; and the loop must really end earlier.

Both programs are compiled with XLA's default fusion emitters (``states.default_emitters_jit``).
Under the suite's own XLA:CPU flags (LLVM -O0 *and* the classic emitters, tests/conftest.py;
either flag alone keeps the bits) XLA rounds the two loops' arithmetic differently: the float64
solutions then differ by up to 8e-9 relative, and on ill-conditioned float32 problems the polish
can accept in one and not the other (session 36, 16 corpus QPs).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax
from states import batched_runner, default_emitters_jit, tight_limit_problem

from hqp_jax import cascade, ipm, qp_corpus, sim
from hqp_jax.qp import QP

KINDS = ("rhqp_level1", "rhqp_level2", "hqp_level1", "hqp_level2", "regularization")


def _counting_lax(monkeypatch, counts):
    """``ipm``'s ``lax`` with a ``while_loop`` that records its final step count (at run time)."""

    class Lax:
        def __getattr__(self, name):
            return getattr(lax, name)

        @staticmethod
        def while_loop(cond, body, init):
            out = lax.while_loop(cond, body, init)
            jax.debug.callback(lambda i: counts.append(np.asarray(i)), out[0])
            return out

    monkeypatch.setattr(ipm, "lax", Lax())


def _assert_same_bits(a, b):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@pytest.mark.timeout(600)
@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32])
def test_same_bits_as_every_step_and_fewer_steps(monkeypatch, dtype):
    """Cascade-shaped corpus QPs (3 of each kind, padded to one shape) and an infeasible one:
    the solution, its residuals and status are equal bit for bit to the 50-step loop's, and
    every feasible problem was frozen in fewer than 50 steps. ``grad="implicit"`` (the
    derivative at the solution) gives the same gradient bits too."""
    counts = []
    _counting_lax(monkeypatch, counts)
    settings = ipm.IPMSettings()
    early = default_emitters_jit(lambda Q: ipm.solve(Q, settings, stop_when_done=True))
    fixed = default_emitters_jit(lambda Q: ipm.solve(Q, settings))
    problems = qp_corpus.make_corpus(3 * len(KINDS), seed=3, kinds=KINDS)
    problems.append(qp_corpus.make_problem("infeasible", np.random.default_rng(0)))
    n = max(p["q"].shape[0] for p in problems)
    m = max(p["l"].shape[0] for p in problems)
    problems = [qp_corpus.pad(p, n, m) for p in problems]  # one shape: two compiles
    for p in problems:
        Q = QP(*(jnp.asarray(p[k], dtype) for k in ("P", "q", "A", "l", "u")))
        counts.clear()
        a = jax.block_until_ready(early(Q))
        _assert_same_bits(a, fixed(Q))
        assert len(counts) == 1 and 1 <= counts[0] <= settings.iters
        if p["kind"] != "infeasible":
            assert counts[0] < settings.iters, (p["kind"], counts[0])
    implicit = ipm.IPMSettings(grad="implicit")

    def loss(q, stop):
        return jnp.sum(ipm.solve(Q._replace(q=q), implicit, stop_when_done=stop).x ** 2)

    Q = QP(*(jnp.asarray(problems[0][k], dtype) for k in ("P", "q", "A", "l", "u")))
    g_early = default_emitters_jit(jax.grad(lambda q: loss(q, True)))(Q.q)
    g_fixed = default_emitters_jit(jax.grad(lambda q: loss(q, False)))(Q.q)
    assert np.all(np.isfinite(np.asarray(g_fixed)))
    np.testing.assert_array_equal(np.asarray(g_early), np.asarray(g_fixed))


@pytest.mark.timeout(600)
def test_cascade_fallback_same_bits_as_every_step(monkeypatch):
    """The batched cascade (named env axis: the compacted fallback vmaps the interior point, so
    its loop runs until all gathered envs are frozen) from a cold start with torque limits at
    0.3×, where the empty warm active set fails and the interior point runs: torques,
    diagnostics and warm starts of two steps equal bit for bit to those of the same cascade
    with the fixed 50-step loop."""
    B = 4
    rob, problem, rows = tight_limit_problem(B)
    cfg = cascade.CascadeConfig(batch_axis=sim.BATCH_AXIS)
    ran = []
    orig = ipm.solve

    def solve(*args, **kwargs):
        jax.debug.callback(lambda: ran.append(1))
        return orig(*args, **kwargs)

    def run():  # a cold step, then a warm one
        return batched_runner(cfg, rob.nv, rows, B, jit=default_emitters_jit)(problem)

    monkeypatch.setattr(cascade.ipm, "solve", solve)
    early = run()
    assert ran, "the interior point never ran: the test needs a failing warm start"
    monkeypatch.setattr(cascade.ipm, "solve", lambda *a, stop_when_done=False, **k:
                        orig(*a, **k))
    fixed = run()
    assert int(np.max(np.asarray(early[0][1].levels[0].n_active))) > 0  # bounds are active
    _assert_same_bits(early, fixed)
