"""Null-space bases of the pinned rows (hqp_jax.nullspace): the rank-revealing Gram–Schmidt
(plain JAX and its Pallas kernel in interpret mode) against ``eigh`` on rank-deficient row
stacks shaped like the cascade's, their derivative against central finite differences, and
the cascade's torque with either method (float64 unless stated; tolerances per test)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from triton_verify import verified

from hqp_jax import cascade, nullspace


def _stacks(count, n=15, r=40, seed=0):
    """Row stacks like a level's pins: r rows of rank 1…n−1 with ~30 % zero rows (unfrozen
    bound rows), duplicated rows and rows of very different scales (task vs bound rows). Only
    stacks whose rank is clear in float32 too are kept (smallest non-zero singular value of
    the normalized rows ≥ 0.03, i.e. σ² ≥ 75× float32's threshold): near a rank change the
    methods may decide differently (hqp_jax.nullspace)."""
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < count:
        rank = int(rng.integers(1, n))
        A = rng.normal(size=(r, rank)) @ rng.normal(size=(rank, n))
        A *= 10.0 ** rng.uniform(-2, 2, size=(r, 1))
        A[rng.uniform(size=r) < 0.3] = 0.0
        A[-1] = 3.0 * A[0]
        Rn = A / np.maximum(np.linalg.norm(A, axis=1, keepdims=True), 1e-300)
        s = np.linalg.svd(Rn, compute_uv=False)
        if np.linalg.matrix_rank(A) == rank and s[rank - 1] >= 0.03:
            out.append(A)
    return np.stack(out)


def _cols(A):
    """Projectors onto the column spans of a batch (b, n, k): A Aᵀ."""
    return np.einsum("bij,bkj->bik", A, A)


def _rows(A):
    """Projectors onto the row spans of a batch (b, k, n): Aᵀ A."""
    return np.einsum("bji,bjk->bik", A, A)


def _require_native():
    from hqp_jax import native

    if not native.available():
        pytest.skip("no C++ compiler for the native kernels")


def _impl(method):
    """A test's ``method`` parameter → (``null_basis`` method, ``native``): ``"native"`` is
    the Gram–Schmidt run as the C++ kernel."""
    if method != "native":
        return method, False
    _require_native()
    return "gram_schmidt", True


def _check(R, Z, d, tol):
    n = R.shape[1]
    true_rank = np.linalg.matrix_rank(R)
    assert int(d) == n - true_rank
    mask = (np.arange(n) < int(d)).astype(float)
    Z = np.asarray(Z, float)
    assert np.max(np.abs(Z.T @ Z - np.diag(mask))) <= tol  # orthonormal, the rest zero
    Rn = R / np.maximum(np.linalg.norm(R, axis=1, keepdims=True), 1e-300)
    assert np.max(np.abs(Rn @ Z)) <= tol  # in the null space


@pytest.mark.timeout(300)
@pytest.mark.parametrize("n", [15, 30])
@pytest.mark.parametrize("dtype,tol", [(jnp.float64, 1e-12), (jnp.float32, 1e-4)])
def test_gram_schmidt_equals_eigh(dtype, tol, n):
    """On 24 stacks n wide (rhqp's 15, hqp's 30): both methods find the true rank,
    orthonormal columns in the rows' null space and the same projector ZZᵀ, each to ``tol``
    (1e-12 float64, 1e-4 float32). Measured at n = 15, eigh / Gram–Schmidt: orthonormality
    2.3e-15 / 5.6e-16 and 1.1e-6 / 2.4e-7, ‖R̂Z‖ 2.3e-15 / 2.8e-16 and 9.9e-7 / 1.2e-7,
    projectors 1.7e-14 and 4.5e-6 apart. The Pallas kernel (interpret mode) spans the
    plain-JAX Gram–Schmidt's subspaces (ZZᵀ and QᵀQ) to 1e-12 with the same masks (float64)."""
    Rs = _stacks(24, n=n, r=3 * n)
    R = jnp.asarray(Rs, dtype)
    basis = jax.jit(jax.vmap(lambda R, m: nullspace.null_basis(R, n, 1e-11, m),
                             in_axes=(0, None)), static_argnums=1)
    Ze, de = basis(R, "eigh")
    Zg, dg = basis(R, "gram_schmidt")
    for i in range(len(Rs)):
        _check(Rs[i], Ze[i], de[i], tol)
        _check(Rs[i], Zg[i], dg[i], tol)
        P_e, P_g = (np.asarray(Z, float) @ np.asarray(Z, float).T for Z in (Ze[i], Zg[i]))
        assert np.max(np.abs(P_e - P_g)) <= tol
    if dtype == jnp.float64:
        Rn = R / jnp.linalg.norm(R, axis=2, keepdims=True).clip(1e-300)
        plain = jax.vmap(lambda R: nullspace.gram_schmidt(R, 1e-11))(Rn)
        kern = jax.vmap(lambda R: nullspace.gram_schmidt_pallas(R, 1e-11, interpret=True))(Rn)
        # Tied pivots (the duplicated rows) may be broken differently by the kernel's padded
        # reductions: compare the masks and the spanned subspaces, not the bases.
        (Zp, fp, Qp, kp), (Zk, fk, Qk, kk) = plain, kern
        assert np.array_equal(np.asarray(fp), np.asarray(fk))
        assert np.array_equal(np.asarray(kp), np.asarray(kk))
        np.testing.assert_allclose(_cols(np.asarray(Zk)), _cols(np.asarray(Zp)), rtol=0,
                                   atol=1e-12)
        np.testing.assert_allclose(_rows(np.asarray(Qk)), _rows(np.asarray(Qp)), rtol=0,
                                   atol=1e-12)

@pytest.mark.timeout(300)
@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32])
def test_native_kernel_spans_the_same_subspaces(dtype):
    """hqp_jax.native.gram_schmidt (C++, Householder complement) vs the plain-JAX Gram–Schmidt
    on 24 stacks of 57 rows: the same masks, ZZᵀ and QᵀQ to 1e-12 (float64) / 1e-5 (float32),
    Z orthonormal to the same tolerance."""
    from hqp_jax import native

    _require_native()
    tol = 1e-12 if dtype == jnp.float64 else 1e-5
    Rs = jnp.asarray(_stacks(24, r=57), dtype)
    Rn = Rs / jnp.linalg.norm(Rs, axis=2, keepdims=True).clip(1e-30)
    thr = 1e-11 if dtype == jnp.float64 else 100 * float(jnp.finfo(dtype).eps)
    ref = jax.vmap(lambda R: nullspace.gram_schmidt(R, thr))(Rn)
    nat = jax.jit(jax.vmap(lambda R: native.gram_schmidt(R, thr)))(Rn)
    assert np.array_equal(np.asarray(ref[1]), np.asarray(nat[1]))
    assert np.array_equal(np.asarray(ref[3]), np.asarray(nat[3]))
    Zr, Zn = np.asarray(ref[0], float), np.asarray(nat[0], float)
    assert np.max(np.abs(_cols(Zn) - _cols(Zr))) <= tol
    Qr, Qn = np.asarray(ref[2], float), np.asarray(nat[2], float)
    assert np.max(np.abs(_rows(Qn) - _rows(Qr))) <= tol
    gram = _rows(Zn)
    mask = np.asarray(nat[1], float)
    assert np.max(np.abs(gram - mask[:, :, None] * np.eye(Rs.shape[2]))) <= tol
    # One workspace serves calls with fewer and then more rows (as the cascade's levels make):
    # 57, 12 and 80 rows in one program, each as a fresh plain-JAX call finds it.
    more = jnp.concatenate([Rn, Rn[:, :23]], axis=1)

    def three(R57, R12, R80):
        return [native.gram_schmidt(R, thr) for R in (R57, R12, R80)]

    outs = jax.jit(jax.vmap(three))(Rn, Rn[:, :12], more)
    for R, (Z, free, _, _) in zip((Rn, Rn[:, :12], more), outs, strict=True):
        Zp, fp, _, _ = jax.vmap(lambda R: nullspace.gram_schmidt(R, thr))(R)
        assert np.array_equal(np.asarray(free), np.asarray(fp))
        assert np.max(np.abs(_cols(np.asarray(Z, float)) - _cols(np.asarray(Zp, float)))) <= tol


@pytest.mark.timeout(300)
@pytest.mark.parametrize("dtype,tol", [(jnp.float64, 1e-12), (jnp.float32, 1e-4)])
def test_extended_basis_spans_the_direct_one(dtype, tol):
    """extend_null_basis continued from the RowBasis of a stack's first rows (the cascade's
    regularization level after level 2) gives the direct Gram–Schmidt's d and projector ZZᵀ,
    and the prior's directions stay its first rows, on 24 stacks of 42 + 45 rows (the rhqp
    pins' sizes; the second part adds 0 … n − r₁ directions; both parts of clear rank): ZZᵀ
    to ``tol`` (1e-12 float64, 1e-4 float32; measured 8.6e-15 and 1.9e-6; 9 of
    the 24 add directions). The Pallas kernel (interpret mode) continues the same way (the same
    d, ZZᵀ to 1e-12, float64)."""
    n = 15
    rng = np.random.default_rng(11)
    stacks = []
    while len(stacks) < 24:  # 42 rows of rank r₁, then 45 rows adding 0…n − r₁ directions
        A1 = _stacks(1, n=n, r=42, seed=int(rng.integers(1 << 30)))[0]
        r1 = np.linalg.matrix_rank(A1)
        r2 = int(rng.integers(0, n - r1 + 1))
        basis = np.vstack([A1, rng.normal(size=(r2, n))])
        A2 = rng.normal(size=(45, len(basis))) @ basis
        A2 *= 10.0 ** rng.uniform(-2, 2, size=(45, 1))
        A2[rng.uniform(size=45) < 0.3] = 0.0
        A = np.vstack([A1, A2])
        An = A / np.maximum(np.linalg.norm(A, axis=1, keepdims=True), 1e-300)
        rank = np.linalg.matrix_rank(A)
        if rank == r1 + r2 and np.linalg.svd(An, compute_uv=False)[rank - 1] >= 0.03:
            stacks.append(A)
    R = jnp.asarray(np.stack(stacks), dtype)
    thr = 1e-11

    def both(R):
        _, _, prior = nullspace.extend_null_basis(R[:42], n, thr, "gram_schmidt")
        Ze, de, basis = nullspace.extend_null_basis(R, n, thr, "gram_schmidt", prior=prior)
        Zd, dd = nullspace.null_basis(R, n, thr, "gram_schmidt")
        return Ze, de, Zd, dd, prior.Q, basis.Q, basis.kept

    Ze, de, Zd, dd, Q0, Q, kept = jax.jit(jax.vmap(both))(R)
    assert np.array_equal(np.asarray(de), np.asarray(dd))
    for i in range(24):
        _check(stacks[i], Ze[i], de[i], tol)
    np.testing.assert_allclose(_cols(np.asarray(Ze, float)), _cols(np.asarray(Zd, float)),
                               rtol=0, atol=tol)
    for i in range(24):  # the prior's directions carried over as they were
        k0 = int(np.count_nonzero(np.abs(np.asarray(Q0[i])).sum(1)))
        np.testing.assert_array_equal(np.asarray(Q[i, :k0]), np.asarray(Q0[i, :k0]))
    assert np.array_equal(np.asarray(kept).sum(1), n - np.asarray(de))
    if dtype == jnp.float64:
        def kern(R):
            _, _, prior = nullspace.extend_null_basis(R[:42], n, thr, "gram_schmidt")
            Rn = R / jnp.linalg.norm(R, axis=1, keepdims=True).clip(1e-300)
            return nullspace.gram_schmidt_pallas(Rn[42:], thr, interpret=True,
                                                 init=(prior.Q, prior.kept))

        Zk, fk, _, _ = jax.jit(jax.vmap(kern))(R)
        assert np.array_equal(n - np.asarray(fk).sum(1), n - np.asarray(de))
        np.testing.assert_allclose(_cols(np.asarray(Zk)), _cols(np.asarray(Ze)), rtol=0,
                                   atol=1e-12)


@pytest.mark.timeout(120)
def test_extended_basis_derivative_matches_finite_differences():
    """The projector of an extended basis, d(ZZᵀ)/dR along a rank-preserving direction of
    the whole stack (first part and second), vs central differences (step 1e-6) to 1e-6
    relative to the largest entry, on 5 stacks of rank 4 + 5 in 15 columns: the derivative
    flows through the prior rows too (the RowBasis itself carries none). A prior that already
    covers every row gives the direct basis (d = 6, ZZᵀ to 1e-12), and one claiming more rows
    than the stack has is refused."""
    rng = np.random.default_rng(4)
    n = 15

    def proj(R):
        _, _, prior = nullspace.extend_null_basis(R[:8], n, 1e-11, "gram_schmidt")
        Z = nullspace.extend_null_basis(R, n, 1e-11, "gram_schmidt", prior=prior)[0]
        return Z @ Z.T

    proj = jax.jit(proj)
    for _ in range(5):
        B, C = rng.normal(size=(4, n)), rng.normal(size=(5, n))
        W, V = rng.normal(size=(4, 4)), rng.normal(size=(3, 9))
        dB, dC = rng.normal(size=B.shape), rng.normal(size=C.shape)

        def stack(B, C, W=W, V=V):
            return np.vstack([B, W @ B, C, V @ np.vstack([B, C])])

        R, dR = stack(B, C), stack(dB, dC)
        _, t = jax.jvp(proj, (jnp.asarray(R),), (jnp.asarray(dR),))
        eps = 1e-6
        fd = (proj(jnp.asarray(R + eps * dR)) - proj(jnp.asarray(R - eps * dR))) / (2 * eps)
        err = float(jnp.max(jnp.abs(t - fd)))
        assert err <= 1e-6 * float(jnp.max(jnp.abs(fd))), err
        # a prior that already covers every row: the same basis as a direct run
        _, _, full = nullspace.extend_null_basis(jnp.asarray(R), n, 1e-11, "gram_schmidt")
        Zs, ds, _ = nullspace.extend_null_basis(jnp.asarray(R), n, 1e-11, "gram_schmidt",
                                                prior=full)
        Zd, dd = nullspace.null_basis(jnp.asarray(R), n, 1e-11, "gram_schmidt")
        assert int(ds) == int(dd) == n - 9
        np.testing.assert_allclose(np.asarray(Zs @ Zs.T), np.asarray(Zd @ Zd.T), atol=1e-12)
        with pytest.raises(ValueError, match="prior.rows"):
            _, _, prior = nullspace.extend_null_basis(jnp.asarray(R), n, 1e-11, "gram_schmidt")
            nullspace.extend_null_basis(jnp.asarray(R[:5]), n, 1e-11, "gram_schmidt",
                                        prior=prior)


def test_empty_and_full_rank_rows():
    """No pins → the identity; full-rank pins → d = 0 and Z = 0; zero rows are ignored."""
    n = 6
    for m in ("eigh", "gram_schmidt"):
        Z, d = nullspace.null_basis(jnp.zeros((0, n)), n, 1e-11, m)
        assert int(d) == n and np.array_equal(np.asarray(Z), np.eye(n))
        R = jnp.concatenate([jnp.asarray(np.random.default_rng(1).normal(size=(n, n))),
                             jnp.zeros((3, n))])
        Z, d = nullspace.null_basis(R, n, 1e-11, m)
        assert int(d) == 0 and np.max(np.abs(np.asarray(Z))) == 0.0
        Z, d = nullspace.null_basis(jnp.zeros((4, n)), n, 1e-11, m)
        assert int(d) == n and np.allclose(np.asarray(Z) @ np.asarray(Z).T, np.eye(n))


@pytest.mark.timeout(120)
@pytest.mark.parametrize("method", ["eigh", "gram_schmidt", "native"])
def test_default_threshold_keeps_a_near_singular_direction(method):
    """The cascade's default rank threshold (float64) keeps a direction with σ ≈ 1.4e-6 (as at
    the demo's wrist singularity, σ_min 1.6e-6) pinned, so a lower level cannot move the higher
    task along it, while rows dependent in exact arithmetic still count as dependent: on 10
    stacks of 9 random rows + one row 2e-6 away from another + 2 exact combinations (15
    columns, rank 10), d = 5 and ‖R̂Z‖ ≤ 1e-9; the former 1e-11 gave d = 6 (σ² ≈ 2e-12)."""
    method, native = _impl(method)
    n = 15
    tol = cascade.CascadeConfig().rank_tol
    rng = np.random.default_rng(7)
    for _ in range(10):
        A = rng.normal(size=(9, n))
        w = rng.normal(size=n)
        w -= np.linalg.lstsq(A.T, w, rcond=None)[0] @ A  # off the rows' span: σ ≈ 1.4e-6
        near = A[0] + 2e-6 * np.linalg.norm(A[0]) * w / np.linalg.norm(w)
        R = np.vstack([A, near, A[1] + A[2], 0.5 * A[3] - A[4]])[rng.permutation(12)]
        Z, d = nullspace.null_basis(jnp.asarray(R), n, tol, method, native)
        assert int(d) == n - 10, (method, int(d))
        Rn = R / np.linalg.norm(R, axis=1, keepdims=True)
        assert np.max(np.abs(Rn @ np.asarray(Z))) <= 1e-9
        _, d_old = nullspace.null_basis(jnp.asarray(R), n, 1e-11, method, native)
        assert int(d_old) == n - 9


@pytest.mark.timeout(300)
@pytest.mark.parametrize("method", ["eigh", "gram_schmidt", "native"])
def test_projector_derivative_matches_finite_differences(method):
    """d(ZZᵀ)/dR along a rank-preserving direction (the dependent rows move with the ones they
    depend on) vs central differences (step 1e-6): 1e-6 relative to the largest entry, on 5
    stacks of rank 9 in 15 columns (``native``: the Gram–Schmidt's C++ kernel as primal)."""
    method, native = _impl(method)
    rng = np.random.default_rng(3)
    n = 15
    proj = jax.jit(lambda R: (lambda Z: Z @ Z.T)(
        nullspace.null_basis(R, n, 1e-11, method, native)[0]))
    for _ in range(5):
        B = rng.normal(size=(9, n))
        W = rng.normal(size=(4, 9))
        R = np.vstack([B, W @ B, np.zeros((3, n))])
        dB = rng.normal(size=B.shape)
        dR = np.vstack([dB, W @ dB, np.zeros((3, n))])
        _, t = jax.jvp(proj, (jnp.asarray(R),), (jnp.asarray(dR),))
        eps = 1e-6
        fd = (proj(jnp.asarray(R + eps * dR)) - proj(jnp.asarray(R - eps * dR))) / (2 * eps)
        err = float(jnp.max(jnp.abs(t - fd)))
        assert err <= 1e-6 * float(jnp.max(jnp.abs(fd))), err


@pytest.mark.timeout(120)
@pytest.mark.parametrize("rows,n,init", [(87, 15, False), (57, 30, False), (45, 15, True)])
def test_pallas_kernel_lowers_to_triton(rows, n, init):
    """The kernel lowers for CUDA on this CPU-only machine (``jax.export``: the Pallas → Triton
    lowering runs here; only the GPU compile of its IR needs the device) at the cascade's
    sizes: the rhqp regularization level's pins (87 × 15, block 128 × 16), hqp's (57 × 30,
    block 64 × 32) and the rhqp regularization level continued from level 2 (45 new rows,
    block 64 × 16, with the prior's Q and mask as inputs: the kernel projects the rows and the
    coordinate candidates off Q with Triton ``dot``s, which must be IEEE float32, not TF32 —
    Triton prints ``inputPrecision = tf32`` on a TF32 dot and nothing on an IEEE one)."""
    from jax import export

    R = jnp.zeros((4, rows, n), jnp.float32)
    if init:
        def one(R):
            eye = jnp.eye(n, dtype=R.dtype)
            return nullspace.gram_schmidt_pallas(R, 1e-5, init=(0 * eye, eye[0]))
    else:
        def one(R):
            return nullspace.gram_schmidt_pallas(R, 1e-5)
    fn = jax.jit(jax.vmap(one))
    with verified() as errors, jax.enable_x64(False):  # float32 as on a GPU
        exp = export.export(fn, platforms=["cuda"], disabled_checks=[
            export.DisabledSafetyCheck.custom_call("__gpu$xla.gpu.triton")])(R)
    assert errors.lowered == 1 and errors == []
    assert exp.mlir_module().count("xla.gpu.triton") == 1
    triton = str(errors.modules[0])
    # rows: 2 passes × 2 products; candidates: E − QᵀQ (1), then a pass (2)
    assert triton.count("tt.dot ") == (7 if init else 0)
    assert "tf32" not in triton


def test_resolve():
    assert nullspace.resolve("auto") == (
        "gram_schmidt" if jax.default_backend() == "gpu" else "eigh")
    assert nullspace.resolve("auto", native=True) == "gram_schmidt"
    assert nullspace.resolve("eigh", native=True) == "eigh"
    with pytest.raises(ValueError, match="null-space method"):
        nullspace.resolve("svd")


@pytest.mark.timeout(900)
@pytest.mark.parametrize("formulation,native", [("rhqp", True), ("hqp", True)])
def test_cascade_torque_is_the_same_with_either_method(formulation, native):
    """The cascade's τ with ``null_space="gram_schmidt"`` (plain JAX, or with ``native`` the
    C++ kernels of the real-time path: active set and null spaces) equals ``"eigh"``'s (with
    the same active-set kernel) to 1e-8 relative (‖Δτ‖∞ / max(1, ‖τ‖∞)) on 40 random states
    with tight bounds (active bounds in most, level 1 often infeasible), with the same
    null-space dimension at every level and the same status (measured on these 40: native
    rhqp 4.2e-11, native hqp 1.1e-11). The plain-JAX Gram–Schmidt in the cascade is not in
    this parametrization (CI time): in CI the float32 test and the 15- and 30-wide stacks above
    cover it, out of CI the slow cascade gradient test (on these states it measured rhqp
    4.2e-12, hqp 1.0e-11)."""
    import test_cascade as tc

    if native:
        _require_native()
    states = tc.random_terms(40, seed=0)
    params = tc.random_params(tc.BASE, states, seed=1)
    out = {}
    for m in ("eigh", "gram_schmidt"):
        ctrl = tc.config(formulation, null_space=m, native=native)
        tau, info, _ = tc.batched(ctrl)(states, params)
        out[m] = (np.asarray(tau), info)
    (te, ie), (tg, ig) = out["eigh"], out["gram_schmidt"]
    rel = np.max(np.abs(te - tg), axis=1) / np.maximum(1.0, np.max(np.abs(te), axis=1))
    print(f"{formulation} native={native}: eigh vs gram_schmidt max {rel.max():.2e}, "
          f"median {np.median(rel):.2e}")
    assert rel.max() <= 1e-8
    for a, b in zip(ie.levels, ig.levels, strict=True):
        assert np.array_equal(np.asarray(a.n_free), np.asarray(b.n_free))
    assert np.all(np.asarray(ig.status) == np.asarray(ie.status))
