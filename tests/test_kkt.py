"""The fast path's KKT solve (hqp_jax.kkt): the sweep method (plain JAX and its Pallas kernel
in interpret mode) against pivoted LU on random quasi-definite systems shaped like the
cascade's (float64 and float32; tolerances per test)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from triton_verify import verified

from hqp_jax import kkt


def _systems(count, n=15, k=15, seed=0, delta=1e-10):
    """KKT matrices of level QPs: P = XᵀX of rank 12 (singular, as a level's GᵀG), k slots of
    which a random number are held rows, the rest decoupled (−1 on the diagonal); K₀ itself is
    singular where fewer than 3 rows are held, the right-hand side in its range."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(count):
        X = rng.normal(size=(12, n))
        A = rng.normal(size=(k, n)) * rng.uniform(0.1, 10.0, size=(k, 1))
        act = (rng.uniform(size=k) < rng.uniform(0.0, 0.6)).astype(float)
        Aw = act[:, None] * A
        K0 = np.block([[X.T @ X, Aw.T], [Aw, -np.diag(1.0 - act)]])
        # δ relative to the matrix scale, as qp.active_set_solve sets it.
        d = delta * max(1.0, np.max(np.sum(np.abs(K0[:n, :n]), 1)), np.max(np.abs(A)))
        reg = np.concatenate([np.full(n, d), -d * act])
        rhs = K0 @ rng.normal(size=n + k)  # consistent, as a level's [−Gᵀc; b] is
        pull = np.concatenate([delta * rng.normal(size=n), np.zeros(k)])
        out.append((K0, reg, rhs, pull))
    return [np.stack(z) for z in zip(*out, strict=True)]


def _residual(K0, w, rhs):
    return np.max(np.abs(np.einsum("bij,bj->bi", K0, w) - rhs), axis=1) / (
        1.0 + np.max(np.abs(rhs), axis=1))


@pytest.mark.timeout(300)
def test_sweep_matches_lu_float64():
    """float64, δ = 1e-10 (relative), one refinement step: the KKT residual ‖K₀w − r‖∞ of the
    sweep (plain JAX, and the Pallas kernel in interpret mode) ≤ 1e-12 relative on 32 systems
    of 30×30 and 23×23 (the kernel pads those to 32), as LU's. (w itself is not unique where
    K₀ is singular, so it is compared through the residual.)"""
    for n, k in ((15, 15), (15, 8)):
        K0, reg, rhs, pull = _systems(32, n, k, seed=n + k)
        lu = jax.vmap(lambda *a: kkt.solve(*a, 1, "lu"))(K0, reg, rhs, pull)
        sw = jax.vmap(lambda *a: kkt.sweep_jax(*a, 1))(K0, reg, rhs, pull)
        pa = jax.vmap(lambda *a: kkt.sweep_pallas(*a, 1, interpret=True))(K0, reg, rhs, pull)
        for w in (lu, sw, pa):
            assert _residual(K0, np.asarray(w), rhs).max() <= 1e-12


@pytest.mark.timeout(300)
@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32])
def test_skipping_decoupled_indices_changes_nothing(dtype):
    """The sweep with its decoupled indices inverted in closed form and skipped (the default:
    empty slots, and reduced variables beyond a level's null-space dimension, made here by
    zeroing 0…14 of the 15 variables' rows and columns of P and A) returns the same inverse as
    all ``n`` sweeps in the same loop, bit for bit (a decoupled sweep subtracts exact
    zeros elsewhere), in float64 and float32, plain JAX and the Pallas kernel (interpret
    mode)."""
    delta = 1e-10 if dtype == jnp.float64 else 1e-6  # as qp.active_set_solve sets it
    K0, reg, rhs, pull = _systems(16, 15, 15, seed=9, delta=delta)
    rng = np.random.default_rng(9)
    for b in range(16):  # the variables beyond a null-space dimension d: zero rows/columns
        d = int(rng.integers(0, 16))
        K0[b, d:15, :] = 0.0
        K0[b, :, d:15] = 0.0
    K0, reg, rhs, pull = (jnp.asarray(a, dtype) for a in (K0, reg, rhs, pull))
    eye = jnp.eye(30, dtype=dtype)
    Kr = K0 + eye * reg[:, None, :]
    full = jax.vmap(lambda a: kkt._sweep_inverse(a, 30, skip_decoupled=False))(Kr)
    skip = jax.vmap(lambda a: kkt._sweep_inverse(a, 30))(Kr)
    np.testing.assert_array_equal(np.asarray(skip), np.asarray(full))
    ref = jax.vmap(lambda *a: kkt._sweep_solve(*a, 1, 30, skip_decoupled=False))(
        K0, reg, rhs, pull)
    pa = jax.vmap(lambda *a: kkt.sweep_pallas(*a, 1, interpret=True))(K0, reg, rhs, pull)
    # The kernel against its plain-JAX reference: last-bit differences of the interpreter's
    # own fusion (measured 4.3e-17 / 1.5e-8 relative to max |w|).
    err = np.max(np.abs(np.asarray(pa) - np.asarray(ref))) / np.max(np.abs(np.asarray(ref)))
    assert err <= (1e-14 if dtype == jnp.float64 else 1e-6), err


@pytest.mark.timeout(300)
def test_sweep_float32():
    """float32, δ = 1e-6 (relative), three refinement steps (the GPU setting): the sweep's
    residual ≤ 1e-5 relative on every one of 32 systems and its median within 3× of LU's."""
    K0, reg, rhs, pull = (jnp.asarray(a, jnp.float32) for a in _systems(32, seed=3, delta=1e-6))
    lu = jax.vmap(lambda *a: kkt.solve(*a, 3, "lu"))(K0, reg, rhs, pull)
    sw = jax.vmap(lambda *a: kkt.sweep_jax(*a, 3))(K0, reg, rhs, pull)
    r_lu, r_sw = (_residual(np.asarray(K0, float), np.asarray(w, float), np.asarray(rhs, float))
                  for w in (lu, sw))
    assert r_sw.max() <= 1e-5 and np.median(r_sw) <= 3 * np.median(r_lu), (r_sw, r_lu)


def test_resolve():
    assert kkt.resolve("lu") == "lu" and kkt.resolve("sweep") == "sweep"
    assert kkt.resolve("auto") == ("sweep" if jax.default_backend() == "gpu" else "lu")
    with pytest.raises(ValueError, match="KKT method"):
        kkt.resolve("cholesky")


@pytest.mark.timeout(120)
def test_sweep_kernel_lowers_to_triton():
    """The sweep kernel lowers for CUDA on this CPU-only machine (``jax.export`` runs the
    Pallas → Triton lowering; only the GPU compile of its IR needs the device), at the fast
    path's size (n + held capacity = 30, block 32)."""
    from jax import export

    K = jnp.zeros((4, 30, 30), jnp.float32)
    v = jnp.zeros((4, 30), jnp.float32)
    fn = jax.jit(jax.vmap(lambda K, d, r, p: kkt.sweep_pallas(K, d, r, p, 2)))
    with verified() as errors, jax.enable_x64(False):  # float32 as on a GPU
        exp = export.export(fn, platforms=["cuda"], disabled_checks=[
            export.DisabledSafetyCheck.custom_call("__gpu$xla.gpu.triton")])(K, v, v, v)
    assert errors.lowered == 1 and errors == []
    assert exp.mlir_module().count("xla.gpu.triton") == 1
