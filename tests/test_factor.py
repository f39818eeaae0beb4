"""The producer's Cholesky factor of M (``Terms.L``: MJX's, taken for the physics step) replaces
the cascade's own, float64.

Oracles: ``numpy.linalg.cholesky`` of the same M; the same controller on the same terms
without ``L`` (it factors M itself), whose torques, diagnostics and warm starts must agree to
1e-12 (relative to 1 + |value|; MJX's factor and the cascade's are the same LAPACK-style
Cholesky of the same symmetric matrix, so in practice they are equal bit for bit); the same
rollout with the factor withheld. A factor of another M is rejected (INVALID_MODEL, the
finite fallback torque), never used.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from mujoco import mjx

from hqp_jax import cascade, controller, dynamics, robot, sim

ROBOT = robot.load()
NV = ROBOT.nv
CTRL = controller.paper_controller(ROBOT)
MX = dynamics.put_model(ROBOT)


@jax.jit
def _terms(q, qd):
    d = mjx.make_data(MX).replace(qpos=q, qvel=qd)
    return dynamics.terms_from_mjx_data(ROBOT, MX, sim.smooth(MX, d), factor=True)


def _state(seed):
    rng = np.random.default_rng(seed)
    lo, hi = ROBOT.model.jnt_range.T
    q = np.clip(ROBOT.home + rng.normal(scale=0.3, size=NV), lo, hi)
    return jnp.asarray(q), jnp.asarray(rng.normal(scale=0.5, size=NV))


_control = jax.jit(CTRL.control)


def _run(terms):
    params = CTRL.default_params(terms)
    return _control(terms, params, CTRL.init_state())


def _close(a, b, tol=1e-12):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        x, y = np.asarray(x), np.asarray(y)
        if np.issubdtype(x.dtype, np.floating):
            np.testing.assert_array_less(np.abs(x - y), tol * (1.0 + np.abs(y)))
        else:
            np.testing.assert_array_equal(x, y)


@pytest.mark.timeout(300)
def test_mjx_factor_is_the_cholesky_of_m():
    for seed in range(3):
        t = _terms(*_state(seed))
        L, M = np.asarray(t.L), np.asarray(t.M)
        assert np.array_equal(L, np.tril(L))
        np.testing.assert_allclose(L, np.linalg.cholesky(M), rtol=0, atol=1e-12 * np.abs(M).max())


@pytest.mark.timeout(300)
def test_same_solve_as_without_the_factor():
    for seed in range(3):
        t = _terms(*_state(seed))
        out = _run(t)
        assert int(out[1].status) == cascade.OK
        _close(out, _run(t._replace(L=None)))


@pytest.mark.timeout(300)
def test_a_factor_of_another_m_is_rejected():
    t = _terms(*_state(0))
    other = _terms(*_state(1))
    params = CTRL.default_params(t)
    lo, hi = np.asarray(params.bounds.tau_min), np.asarray(params.bounds.tau_max)
    stale = t._replace(L=other.L)
    edited = t._replace(M=t.M * 1.001)  # M changed after its factor was taken
    d = 1e-6 * float(jnp.max(jnp.abs(t.M)))  # one symmetric pair of entries edited
    entry = t._replace(M=t.M.at[3, 5].add(d).at[5, 3].add(d))
    for bad in (stale, edited, entry, t._replace(L=-t.L)):  # −L: L Lᵀ = M, not a Cholesky factor
        tau, info, state = _control(bad, params, CTRL.init_state())
        assert int(info.status) == cascade.INVALID_MODEL, int(info.status)
        tau = np.asarray(tau)
        assert np.all(np.isfinite(tau)) and np.all(tau >= lo) and np.all(tau <= hi)
        assert all(np.all(np.isfinite(x)) for x in jax.tree.leaves(state))
    tau, info, _ = _control(t._replace(L=t.L.at[3, 2].set(jnp.nan)), params, CTRL.init_state())
    assert int(info.status) == cascade.NON_FINITE_INPUT
    assert np.all(np.isfinite(np.asarray(tau)))


@pytest.mark.timeout(300)
def test_rollout_uses_the_factor(monkeypatch):
    """A short controlled rollout passes MJX's factor (recorded where the cascade factors) and
    follows the same trajectory as with the factor withheld, to 1e-12."""
    q0, qd0 = _state(2)
    seen = []
    factor = cascade._factor

    def recorded(terms):
        seen.append(terms.L is not None)
        return factor(terms)

    monkeypatch.setattr(cascade, "_factor", recorded)

    def run():
        params = CTRL.default_params(_terms(q0, qd0))
        return jax.jit(lambda: sim.rollout(CTRL, MX, q0, qd0, params, 20, traces=("qpos", "tau")))()

    with_factor = run()
    assert seen == [True]
    terms_from_mjx_data = dynamics.terms_from_mjx_data
    monkeypatch.setattr(sim, "terms_from_mjx_data",
                        lambda r, mx, d, factor=False: terms_from_mjx_data(r, mx, d))
    without = run()
    assert seen == [True, False]
    _close(with_factor, without)
