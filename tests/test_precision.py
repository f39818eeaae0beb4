"""Every matrix product of the controller is traced at full precision (no TF32 on GPUs).

CI has no GPU, so the property is checked on the traced program: each ``dot_general`` of the
control step, of its reverse-mode derivative (custom VJP rules are traced after the caller's
context has closed) and of the MJX terms producer must carry ``Precision.HIGHEST``. On an
H200 the default (TF32) precision made the float32 warm active set fail its certificates and
the batched cascade 6× slower (``hqp_jax/precision.py``).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax
from test_cascade import BASE, ROBOT, config, random_params, random_terms

from hqp_jax import dynamics, ipm, qp


def dot_precisions(jaxpr) -> list:
    """The ``precision`` parameter of every dot_general in ``jaxpr`` and its sub-jaxprs."""
    out = []

    def walk(j):
        for eqn in j.eqns:
            if eqn.primitive.name == "dot_general":
                out.append(eqn.params["precision"])
            for v in eqn.params.values():
                for u in v if isinstance(v, tuple | list) else (v,):
                    if hasattr(u, "eqns"):
                        walk(u)
                    elif hasattr(u, "jaxpr") and hasattr(u.jaxpr, "eqns"):
                        walk(u.jaxpr)

    walk(jaxpr.jaxpr)
    return out


def assert_highest(jaxpr, what):
    precs = dot_precisions(jaxpr)
    assert precs, f"{what}: no dot_general traced (the walk missed the program)"
    bad = [p for p in precs if p is None or any(x != lax.Precision.HIGHEST for x in p)]
    assert not bad, f"{what}: {len(bad)} of {len(precs)} products below HIGHEST: {bad[:3]}"


@pytest.fixture(scope="module")
def case():
    t = jax.tree.map(lambda a: a[0], random_terms(1, seed=3))
    p = random_params(BASE, jax.tree.map(lambda a: a[None], t), seed=4)
    return t, jax.tree.map(lambda a: a[0], p)


@pytest.mark.timeout(300)
@pytest.mark.parametrize("formulation", ["rhqp", "hqp", "osf"])
def test_control_step_and_its_gradient_use_highest_precision(case, formulation):
    t, p = case
    ctrl = config(formulation)
    assert_highest(jax.make_jaxpr(ctrl.control)(t, p), f"{formulation} control")

    def loss(kp):
        gains = list(p.gains)
        gains[0] = tuple(g._replace(kp=kp) for g in gains[0])
        tau, _, _ = ctrl.control(t, p._replace(gains=tuple(gains)))
        return jnp.sum(tau**2)

    assert_highest(jax.make_jaxpr(jax.grad(loss))(jnp.asarray(100.0)), f"{formulation} grad")


@pytest.mark.timeout(300)
def test_solvers_and_terms_producer_use_highest_precision():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(6, 4))
    prob = qp.QP(P=jnp.eye(4), q=jnp.ones(4), A=jnp.asarray(A), l=-jnp.ones(6), u=jnp.ones(6))
    assert_highest(jax.make_jaxpr(lambda pr: qp.solve(pr).x)(prob), "qp.solve")
    assert_highest(jax.make_jaxpr(lambda pr: ipm.solve(pr).x)(prob), "ipm.solve")
    assert_highest(jax.make_jaxpr(jax.grad(lambda pr: jnp.sum(qp.solve(pr).x)))(prob),
                   "qp.solve grad")
    terms = dynamics.make_mjx_terms(ROBOT)
    q, v = jnp.asarray(ROBOT.home), jnp.zeros(ROBOT.nv)
    assert_highest(jax.make_jaxpr(terms)(q, v), "mjx terms")
