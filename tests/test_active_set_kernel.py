"""Tests of hqp_jax.active_set_kernel (the warm active-set step as one fused Pallas kernel).

Oracle: hqp_jax.qp.active_set_solve with ``kkt_method="sweep"`` (the same arithmetic as
separate XLA ops around the sweep kernel's plain-JAX form). On the CPU the kernel runs in
Pallas's interpret mode and its body as plain JAX ops; the Triton lowering is checked by a
cross-platform lowering for CUDA. Tolerances are stated at each assertion.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from triton_verify import verified

from hqp_jax import active_set_kernel, qp, qp_corpus

FIELDS = ("P", "q", "A", "l", "u")


def _guesses(n_problems, seed):
    """Corpus level QPs with the active set of a long ADMM run (often right) or that set with
    10 % of its rows flipped (often wrong), and a random regularization centre."""
    C = qp_corpus.make_corpus(n_problems, seed=seed, kinds=("rhqp_level1",))
    out = []
    for i, p in enumerate(C):
        Q = qp.QP(*(jnp.asarray(p[k]) for k in FIELDS))
        y = np.asarray(jax.jit(lambda Q: qp.solve(Q, qp.ADMMSettings(iters=400)))(Q).y)
        rng = np.random.default_rng(i)
        lo, up = y < -1e-7, y > 1e-7
        if i % 2:
            lo = lo ^ (rng.uniform(size=lo.shape) < 0.1)
        out.append((Q, lo, up, jnp.asarray(rng.normal(size=Q.q.shape[0]))))
    return out


@pytest.mark.timeout(300)
def test_matches_active_set_solve_sweep():
    """x and y within 1e-10 relative of qp.active_set_solve(kkt_method="sweep") and the same
    certificate, at capacity n (the cascade's) and with every row; a guess holding more rows
    than the capacity is refused by both; kkt_method="fused" dispatches here."""
    cases = _guesses(12, seed=3)
    n_cert = 0
    for cap in (None, 27):
        ref = jax.jit(lambda Q, lo, up, xr, c=cap: qp.active_set_solve(
            Q, lo, up, x_ref=xr, capacity=c, kkt_method="sweep"))
        fused = jax.jit(lambda Q, lo, up, xr, c=cap: qp.active_set_solve(
            Q, lo, up, x_ref=xr, capacity=c, kkt_method="fused"))
        for Q, lo, up, xr in cases:
            (xa, ya, oka), (xb, yb, okb) = ref(Q, lo, up, xr), fused(Q, lo, up, xr)
            assert bool(oka) == bool(okb)
            n_cert += bool(oka)
            for a, b in ((xa, xb), (ya, yb)):
                assert float(jnp.max(jnp.abs(a - b))) <= 1e-10 * max(1.0, float(
                    jnp.max(jnp.abs(a))))
    assert 4 <= n_cert <= 20, n_cert  # both outcomes are exercised
    Q, lo, up, xr = cases[0]
    many = jnp.ones_like(lo)  # every row held at its lower bound: more than 3 slots
    for k in ("sweep", "fused"):
        assert not bool(qp.active_set_solve(Q, many, ~many, capacity=3, kkt_method=k)[2])


@pytest.mark.timeout(200)
def test_interpret_kernel_equals_its_body_and_float32():
    """The Pallas kernel (interpret mode, vmapped) equals its plain-JAX body (1e-10 in
    float64); in float32 it gives the sweep method's certificate and x within 1e-3."""
    cases = _guesses(4, seed=5)
    Q = qp.QP(*(jnp.stack([c[0][i] for c in cases]) for i in range(5)))
    lo, up, xr = (jnp.stack([c[j] for c in cases]) for j in (1, 2, 3))

    def run(impl, Q, lo, up, xr):
        return jax.jit(jax.vmap(lambda *a: active_set_kernel.solve(
            *a[:3], x_ref=a[3], capacity=27, impl=impl)))(Q, lo, up, xr)

    a, b = run("interpret", Q, lo, up, xr), run("xla", Q, lo, up, xr)
    np.testing.assert_array_equal(np.asarray(a[2]), np.asarray(b[2]))
    np.testing.assert_allclose(np.asarray(a[0]), np.asarray(b[0]), rtol=0, atol=1e-10)
    Q32 = qp.QP(*(v.astype(jnp.float32) for v in Q))
    f = run("interpret", Q32, lo, up, xr.astype(jnp.float32))
    s = jax.jit(jax.vmap(lambda *a: qp.active_set_solve(*a[:3], x_ref=a[3], capacity=27,
                                                        kkt_method="sweep")))(
        Q32, lo, up, xr.astype(jnp.float32))
    assert f[0].dtype == jnp.float32
    np.testing.assert_array_equal(np.asarray(f[2]), np.asarray(s[2]))
    assert float(jnp.max(jnp.abs(f[0] - s[0]))) <= 1e-3 * max(1.0, float(jnp.max(jnp.abs(s[0]))))


@pytest.mark.timeout(120)
def test_lowers_to_one_triton_kernel_for_cuda():
    """The batched step lowers for a CUDA GPU (cross-platform lowering on this CPU) to exactly
    one Triton kernel call, at the cascade's rhqp level size (15 variables, 45 rows,
    capacity 15), and MLIR's verifier accepts the Triton module (tests/triton_verify.py)."""
    B, n, m = 4, 15, 45
    z = lambda *s: jnp.zeros(s, jnp.float32)  # noqa: E731
    Q = qp.QP(z(B, n, n), z(B, n), z(B, m, n), z(B, m), z(B, m))
    mask = jnp.zeros((B, m), bool)
    fn = jax.jit(jax.vmap(lambda Q, lo, up, xr: active_set_kernel.solve(
        Q, lo, up, x_ref=xr, capacity=n, impl="pallas")))
    with verified() as errors, jax.enable_x64(False):  # as on a GPU (x64 hid the bad select)
        text = fn.trace(Q, mask, mask, z(B, n)).lower(lowering_platforms=("cuda",)).as_text()
    assert errors.lowered == 1 and errors == []
    assert text.count("__gpu$xla.gpu.triton") == 1
    with pytest.raises(ValueError, match="impl must be one of"):
        active_set_kernel.solve(Q, mask, mask, impl="cuda")
    with pytest.raises(ValueError, match="one QP per call"):
        active_set_kernel.solve(Q, mask, mask)  # a batch without vmap


@pytest.mark.timeout(400)
def test_cascade_with_the_fused_step_equals_sweep():
    """``CascadeConfig(kkt="fused")`` (its plain-JAX form on this CPU) gives the torques of
    ``kkt="sweep"`` to 1e-9 relative, the same statuses and the same fast-path certificates,
    cold and warm-started, on 10 states with active bounds."""
    from test_cascade import BASE, config, random_params, random_terms

    terms = random_terms(10, seed=7)
    params = random_params(BASE, terms, seed=8)
    fns = {k: jax.jit(config("rhqp", kkt=k).control) for k in ("sweep", "fused")}
    s0 = jax.tree.map(np.asarray, BASE.init_state())
    n_fast = 0
    for i in range(10):
        t, p = jax.tree.map(lambda a: np.asarray(a[i]), (terms, params))
        res = {}
        for k, f in fns.items():
            tau0, _, s = f(t, p, s0)
            tau1, info, _ = f(t, p, s)
            res[k] = (tau0, tau1, int(info.status), [bool(lv.fast) for lv in info.levels])
        (a0, a1, sa, fa), (b0, b1, sb, fb) = res["sweep"], res["fused"]
        assert sa == sb and fa == fb, (i, sa, sb, fa, fb)
        n_fast += sum(fa)
        for a, b in ((a0, b0), (a1, b1)):
            assert np.max(np.abs(a - b)) <= 1e-9 * max(1.0, np.max(np.abs(a))), i
    assert n_fast >= 10, n_fast  # the fast path ran (3 levels × 10 warm steps at most 30)
