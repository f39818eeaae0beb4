"""The CPU real-time path (:class:`hqp_jax.realtime.RealtimeController`), float64.

Oracle: the jitted controller (``jax.jit(ctrl.control)``) on the same C MuJoCo terms, params and
warm start. The loop is the paper's tracking task at a quick 0.6 s loop with the wrist-pitch
torques limited to ±1 N m, so that torque bounds enter and leave the active set and some
steps' warm active-set candidates fail their certificate: both of the real-time controller's
compiled stages run. It runs with the native active-set kernel (``hqp_jax.native``) and with
the XLA one, whichever is the default here, and compares them too.
"""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from hqp_jax import controller, dynamics, experiments, native, realtime

STEPS = 300
pytestmark = pytest.mark.timeout(600)


@pytest.mark.offload  # ~35 s, four compiles: runs in the child pytest (conftest.py)
def test_realtime_two_stages_match_the_jitted_controller():
    rb = experiments._robot()
    m = rb.model
    # Gram–Schmidt null spaces everywhere (the native kernel's algorithm, which "auto" picks
    # with the native kernels): with eigh's bases instead the same steps differ by round-off,
    # and a status bit decided by a threshold on round-off (CLIPPED: clip 2.0e-6 > 1e-6 N m
    # with eigh on step 1, 1e-14 with Gram–Schmidt) can differ.
    ctrl = controller.paper_controller(rb, "rhqp", null_space="gram_schmidt")
    data = experiments._home_data(rb)
    terms0 = jax.tree.map(lambda a: jnp.asarray(np.copy(a)), dynamics.mujoco_terms(rb, data))
    ep = experiments._experiment_params(ctrl, terms0, amplitude=0.1, angle=0.4, duration=0.6,
                                        wrist_limit=1.0)
    params_fn = experiments._params_fn(ctrl)
    rt = realtime.RealtimeController(ctrl, ep, params_fn=params_fn)
    one = realtime.RealtimeController(ctrl, ep, params_fn=params_fn, two_stage=False)
    assert rt._first is not None and one._first is None
    # The default takes the native active-set kernel where it builds; the XLA one otherwise.
    assert rt.native == native.available()
    other = realtime.RealtimeController(ctrl, ep, params_fn=params_fn, native=not rt.native)

    @jax.jit
    def ref_step(terms, ep, t, state):
        tau, info, state = ctrl.control(terms, params_fn(ep, t), state)
        return tau, info.status, state

    state = ctrl.init_state()
    full_steps, worst_one, worst_ref, worst_other, worst_xla = 0, 0.0, 0.0, 0.0, 0.0
    wrist = np.asarray(rb.dofs(["left_wrist_pitch", "right_wrist_pitch"]))
    saturated = 0
    for _ in range(STEPS):
        t = data.time
        x = rt.pack(data, t)
        tau = rt.solve(x)
        full_steps += rt.info.full_stage
        tau_one = one.solve(x.copy())
        tau_other = other.solve(x.copy())
        terms = jax.tree.map(jnp.asarray, dynamics.mujoco_terms(rb, data))
        tau_ref, status_ref, state = ref_step(terms, ep, jnp.asarray(t), state)
        scale = max(1.0, float(np.max(np.abs(tau_ref))))
        worst_one = max(worst_one, float(np.max(np.abs(tau - tau_one))) / scale)
        worst_other = max(worst_other, float(np.max(np.abs(tau - tau_other))) / scale)
        worst_ref = max(worst_ref, float(np.max(np.abs(tau - np.asarray(tau_ref)))) / scale)
        worst_xla = max(worst_xla,
                        float(np.max(np.abs(tau_other - np.asarray(tau_ref)))) / scale)
        assert rt.info.status == one.info.status == other.info.status == int(status_ref)
        assert not one.info.full_stage
        saturated += bool(np.any(np.abs(np.abs(tau[wrist]) - 1.0) < 1e-6))
        data.ctrl[:] = rb.ctrl_from_tau(tau)
        mujoco.mj_step(m, data)
    # Both stages ran, the wrist limit was active on some steps, every status was OK.
    assert 0 < full_steps < STEPS // 2, full_steps
    assert saturated > 0
    assert rt.info.status == realtime.cascade.OK
    # Same cascade compiled four ways: two stages / one (the same kernels) and the XLA kernels
    # in the real-time controller / the jitted controller agree to round-off (1e-10 relative;
    # two stages / one 1e-9: 1.7e-10 measured with XLA:CPU's classic fusion emitters, which
    # the suite uses, below 1e-10 with the default ones).
    assert worst_one <= 1e-9, worst_one
    assert worst_xla <= 1e-10, worst_xla
    # The native kernels against the XLA ones: the same subspaces, but the native null space
    # completes its basis by Householder reflections, the XLA one by Gram–Schmidt, so every
    # reduced level QP is solved in rotated coordinates and its round-off (amplified by the
    # level-2 KKT system's conditioning) is uncorrelated between the two: measured 2.5e-8 (with
    # the same basis, as with eigh in both, they agreed to 1e-10).
    assert worst_other <= 1e-7, worst_other
    assert worst_ref <= 1e-7, worst_ref
