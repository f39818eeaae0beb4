"""``L⁻ᵀ`` of a Cholesky factor (hqp_jax.triangular): the Pallas kernel in interpret mode
against ``solve_triangular`` (float64 and float32, tolerances per test), its derivative
against ``solve_triangular``'s, its Triton module lowered and verified for CUDA, and the
cascade with the kernel against the cascade without."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from triton_verify import verified

from hqp_jax import cascade, triangular


def _factors(count, n=15, seed=0, garbage=True):
    """Cholesky factors of random SPD matrices with condition numbers up to ~1e4 (as a robot's
    M), and, with ``garbage``, nonzero entries above the diagonal, which must not be read."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(count):
        Q, _ = np.linalg.qr(rng.normal(size=(n, n)))
        M = Q @ np.diag(np.logspace(-2, 2, n)) @ Q.T
        L = np.linalg.cholesky(M)
        if garbage:
            L = L + np.triu(rng.normal(size=(n, n)), 1)
        out.append(L)
    return np.stack(out)


def _reference(L):
    L = np.tril(L)
    return np.stack([np.linalg.inv(x).T for x in L])


@pytest.mark.timeout(120)
@pytest.mark.parametrize("n", [15, 7, 16, 20])
def test_kernel_is_the_inverse_transpose_float64(n):
    """float64: the kernel (interpret mode, padded to 16 or 32) and ``solve_triangular``
    (``impl="xla"``) agree with numpy's inverse to 1e-12 relative to max|L⁻ᵀ| (measured
    ~1e-15 at condition numbers 1e4), with garbage above the diagonal of L ignored."""
    L = jnp.asarray(_factors(8, n, seed=n))
    ref = _reference(np.asarray(L))
    for impl in ("interpret", "xla"):
        X = np.asarray(jax.jit(jax.vmap(lambda x, i=impl: triangular.inverse_transpose(x, i)))(L))
        assert np.max(np.abs(X - ref)) <= 1e-12 * np.max(np.abs(ref)), impl
        assert np.all(np.tril(X, -1) == 0.0), impl  # upper triangular, exactly


@pytest.mark.timeout(120)
def test_kernel_float32_matches_solve_triangular():
    """float32: the kernel is as accurate as ``solve_triangular``: both within 1e-4 of the
    float64 inverse relative to its max (condition numbers up to 1e4)."""
    L64 = _factors(8, seed=3)
    ref = _reference(L64)
    with jax.enable_x64(False):
        L = jnp.asarray(L64, jnp.float32)
        for impl in ("interpret", "xla"):
            X = np.asarray(jax.vmap(lambda x, i=impl: triangular.inverse_transpose(x, i))(L))
            assert X.dtype == np.float32
            assert np.max(np.abs(X - ref)) <= 1e-4 * np.max(np.abs(ref)), impl


@pytest.mark.timeout(120)
def test_derivative_is_solve_triangulars():
    """Forward and reverse mode through the kernel equal ``solve_triangular``'s to 1e-12
    relative (float64): ``dX = −X tril(dL)ᵀ X``, the tangent above the diagonal ignored."""
    L = jnp.asarray(_factors(4, seed=5))
    dL = jnp.asarray(np.random.default_rng(6).normal(size=L.shape))

    def f(impl):
        return lambda x: jax.vmap(lambda y: triangular.inverse_transpose(y, impl))(x)

    (X1, t1), (X2, t2) = (jax.jvp(f(i), (L,), (dL,)) for i in ("interpret", "xla"))
    assert np.max(np.abs(t1 - t2)) <= 1e-12 * np.max(np.abs(t2))
    loss = [lambda x, i=i: jnp.sum(jnp.sin(f(i)(x))) for i in ("interpret", "xla")]
    g1, g2 = (jax.grad(fn)(L) for fn in loss)
    assert np.max(np.abs(g1 - g2)) <= 1e-12 * np.max(np.abs(g2))
    assert np.all(np.triu(np.asarray(g1), 1) == 0.0)


def test_bad_input_raises():
    with pytest.raises(ValueError, match="impl"):
        triangular.inverse_transpose(jnp.eye(3), "cuda")
    with pytest.raises(ValueError, match="square"):
        triangular.inverse_transpose(jnp.ones((3, 4)))
    assert triangular.resolve("auto") == ("pallas" if jax.default_backend() == "gpu" else "xla")


@pytest.mark.timeout(120)
def test_kernel_lowers_to_triton():
    """The kernel lowers for CUDA on this CPU-only machine (``jax.export`` runs the Pallas →
    Triton lowering) and MLIR's verifier accepts it, float32 as on a GPU, at the robot's size."""
    from jax import export

    fn = jax.jit(jax.vmap(lambda x: triangular.inverse_transpose(x, "pallas")))
    with verified() as errors, jax.enable_x64(False):
        exp = export.export(fn, platforms=["cuda"], disabled_checks=[
            export.DisabledSafetyCheck.custom_call("__gpu$xla.gpu.triton")])(
                jnp.zeros((4, 15, 15), jnp.float32))
    assert errors.lowered == 1 and errors == []
    assert exp.mlir_module().count("xla.gpu.triton") == 1
    assert not any("scf.while" in str(m) for m in errors.modules)


@pytest.mark.timeout(300)
def test_cascade_with_the_kernel(monkeypatch):
    """The batched cascade (rHQP, named env axis, 4 random states, torque limits at 0.3× so
    that bounds are held, a cold step and a warm one) with the kernel (interpret mode, as
    ``impl="auto"`` picks on a GPU) returns the torques and q̈ of the cascade with
    ``solve_triangular`` to 1e-7 relative (float64; measured 2e-9: round-off of the 15 × 15
    inverse, ~1e-15, amplified by the levels' reduced problems as between any two correct
    implementations of a level solve, cf. ``CascadeConfig.native``)."""
    from states import batched_runner, tight_limit_problem

    from hqp_jax import sim

    B = 4
    rob, problem, rows = tight_limit_problem(B)
    cfg = cascade.CascadeConfig(batch_axis=sim.BATCH_AXIS)

    def run():
        return batched_runner(cfg, rob.nv, rows, B)(problem)

    base = run()
    monkeypatch.setattr(triangular, "resolve", lambda impl: "interpret")
    with_kernel = run()
    assert int(np.max(np.asarray(base[1][1].levels[0].n_active))) > 0  # bounds are held
    for (t0, i0, _), (t1, i1, _) in zip(base, with_kernel, strict=True):
        for a, b in ((t0, t1), (i0.qdd, i1.qdd)):
            a, b = np.asarray(a), np.asarray(b)
            assert np.max(np.abs(b - a)) <= 1e-7 * (1.0 + np.max(np.abs(a)))
