"""Reliability of one control step under hostile input (float64; tolerances stated per test).

The contract of :func:`hqp_jax.cascade.solve` is that whatever the input — states far outside
the joint ranges, huge gains, torque limits too tight to hold gravity, NaN / inf anywhere,
contradictory limits, kinematic singularities — the returned torque is finite and inside the
torque box ``τ̲ ≤ τ ≤ τ̄``, the status bits say what went wrong, and the returned warm start
does not poison the next step. The oracles are those invariants themselves (plus, for the
strict-priority property, a second run of the same step with other level-2 gains).

One jitted single-instance step per formulation is compiled once per module and reused (on
this 2-core XLA:CPU a vmapped cascade can deadlock; see tests/test_cascade.py). Hypothesis
runs ``HQP_FUZZ_EXAMPLES`` examples per property (default 30, derandomized for CI; set e.g.
``HQP_FUZZ_EXAMPLES=2000`` for a long fuzzing run). The input ranges, the terms / params
builders and the torque-box oracle are shared with the long profile ``scripts/fuzz.py``
(≥ 1e5 cases, more kinds and iteration budgets) through :mod:`hqp_jax.fuzz`.
"""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from hqp_jax import cascade, controller, fuzz, ipm, robot, tasks

ROBOT = robot.load()
NV = ROBOT.nv
FORMULATIONS = ("rhqp", "hqp", "osf")
CTRLS = {f: controller.paper_controller(ROBOT, f) for f in FORMULATIONS}
FUZZ_EXAMPLES = int(os.environ.get("HQP_FUZZ_EXAMPLES", "30"))
FUZZ = settings(
    max_examples=FUZZ_EXAMPLES,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
BOUND_TOL = fuzz.BOUND_TOL  # [N m | N]: the torque box must hold to round-off (1e-9)
JNT_LO, JNT_HI = ROBOT.model.jnt_range[:, 0], ROBOT.model.jnt_range[:, 1]
_STEPS: dict = {}
PRIORITY_CHECKED: dict = {}  # formulation -> examples where the priority property was checked


def step(formulation):
    """The jitted ``control(terms, params, state)`` of a formulation, compiled once per module
    (the same shapes and dtypes every call, so there is no retrace)."""
    if formulation not in _STEPS:
        _STEPS[formulation] = jax.jit(CTRLS[formulation].control)
    return _STEPS[formulation]


def terms_at(q, qd):
    """Dynamics terms through C MuJoCo at (q, qd), copied out of MuJoCo's buffers."""
    return jax.tree.map(jnp.asarray, fuzz.terms_at(ROBOT, q, qd))


def make_params(ctrl, t, offset=None, kp=100.0, kv=5.0, kvj=10.0, scale=None, qdd=200.0):
    """Hold-pose params with frame targets shifted by ``offset`` (nf, 3) [m], the given gains,
    torque limits ``scale ·`` the robot's (per joint) and ``±qdd`` acceleration limits."""
    t = jax.tree.map(np.asarray, t)
    return jax.tree.map(jnp.asarray, fuzz.make_params(ctrl, t, offset, kp, kv, kvj, scale, qdd))


def assert_safe_torque(tau, bounds):
    """τ finite and inside the finite parts of [τ̲, τ̄] to BOUND_TOL: per joint, both limits
    finite → τ_i between them (for a contradictory pair τ̲_i > τ̄_i, between the two numbers);
    one finite → that side only; none → no constraint."""
    tau = np.asarray(tau)
    assert tau.shape == (NV,)
    assert np.all(np.isfinite(tau)), tau
    a, b = fuzz.torque_box(bounds.tau_min, bounds.tau_max)
    assert np.all(tau >= a - BOUND_TOL), (tau - a).min()
    assert np.all(tau <= b + BOUND_TOL), (tau - b).max()


def assert_finite_tree(tree):
    for leaf in jax.tree.leaves(tree):
        assert np.all(np.isfinite(np.asarray(leaf)))


def status_of(info) -> int:
    s = np.asarray(info.status)
    assert s.shape == () and np.issubdtype(s.dtype, np.integer), (s.shape, s.dtype)
    s = int(s)
    assert 0 <= s < 64, s  # only the six documented bits
    return s


# ---------------------------------------------------------------------------------------------
# 1. Property fuzz


def _vec(lo, hi):
    return hnp.arrays(np.float64, NV, elements=st.floats(lo, hi, allow_nan=False))


@st.composite
def hostile_inputs(draw, mild=False):
    """Joint states in and up to 2 rad / 0.3 m outside the joint ranges, velocities up to
    ±20 rad/s, target offsets up to 1 m, gains 0..1e4, torque-limit scales 0.01..1 per joint
    (0.01 cannot hold the arms against gravity), acceleration limits 0.1..1e3
    (``fuzz.DECLARED``).

    ``mild``: inside the joint ranges, |q̇| ≤ 1, offsets ≤ 3 cm, gains ≤ 300, scales 0.5..1,
    acceleration limits 50..1e3 — where level 1 is often feasible (for the priority test;
    ``fuzz.MILD``)."""
    r = fuzz.MILD if mild else fuzz.DECLARED
    u = draw(_vec(*r["u"]))  # <0 or >1 is outside the range
    q = JNT_LO + u * (JNT_HI - JNT_LO)
    out = fuzz.joint_out(ROBOT)  # 0.3 m for the lift, 2 rad for the arm joints
    q = np.clip(q, JNT_LO - out, JNT_HI + out)
    qd = draw(_vec(-r["qd"], r["qd"]))
    offset = draw(hnp.arrays(np.float64, (ROBOT.nf, 3),
                             elements=st.floats(-r["offset"], r["offset"])))
    gain = st.floats(*r["gain"])
    kp, kv, kvj = draw(gain), draw(gain), draw(gain)
    scale = draw(_vec(*r["scale"]))
    qdd = draw(st.floats(*r["qdd"]))
    return q, qd, offset, kp, kv, kvj, scale, qdd


@pytest.mark.timeout(240)
@pytest.mark.parametrize("formulation", FORMULATIONS)
@FUZZ
@given(inp=hostile_inputs())
def test_fuzz_torque_is_finite_and_bounded(formulation, inp):
    """τ finite and in [τ̲, τ̄] to 1e-9 N m; status an int of documented bits; without the
    NON_FINITE bit every task level's slack is finite (hqp/rhqp; osf reports no levels)."""
    q, qd, offset, kp, kv, kvj, scale, qdd = inp
    ctrl = CTRLS[formulation]
    t = terms_at(q, qd)
    p = make_params(ctrl, t, offset, kp, kv, kvj, scale, qdd)
    tau, info, state = step(formulation)(t, p, ctrl.init_state())
    assert_safe_torque(tau, p.bounds)
    s = status_of(info)
    assert not s & cascade.NON_FINITE_INPUT  # every input here is finite
    for li in info.levels[:-1]:
        assert np.all(np.isfinite(np.asarray(li.slack)))
    assert_finite_tree(state)
    assert np.isfinite(float(info.clip))


@FUZZ
@given(inp=hostile_inputs(mild=True), kvj2=st.floats(0.0, 1e4))
def _priority_property(formulation, inp, kvj2):
    q, qd, offset, kp, kv, kvj, scale, qdd = inp
    ctrl = CTRLS[formulation]
    t = terms_at(q, qd)
    p = make_params(ctrl, t, offset, kp, kv, kvj, scale, qdd)
    tau, info, _ = step(formulation)(t, p, ctrl.init_state())
    tau, lo, hi = (np.asarray(x) for x in (tau, p.bounds.tau_min, p.bounds.tau_max))
    margin = 1e-6 * np.abs(hi)
    feasible = (
        status_of(info) == cascade.OK
        and float(jnp.linalg.norm(info.levels[0].slack)) <= 1e-8
        and np.all(tau > lo + margin) and np.all(tau < hi - margin)
    )
    PRIORITY_CHECKED[formulation] = PRIORITY_CHECKED.get(formulation, 0) + int(feasible)
    if not feasible:
        return
    p2 = p._replace(gains=(p.gains[0], jax.tree.map(lambda g: jnp.full_like(g, kvj2),
                                                      p.gains[1])))
    tau2, info2, _ = step(formulation)(t, p2, ctrl.init_state())
    assert_safe_torque(tau2, p2.bounds)
    A1 = np.asarray(ctrl.rows(t, p)[0].A)
    a1, a1b = A1 @ np.asarray(info.qdd), A1 @ np.asarray(info2.qdd)
    err = np.max(np.abs(a1 - a1b)) / max(1.0, np.max(np.abs(a1)))
    assert err <= 1e-6, err


@pytest.mark.timeout(240)
@pytest.mark.parametrize("formulation", ["rhqp", "hqp"])
def test_fuzz_level_2_gains_do_not_move_level_1(formulation):
    """Strict priority under fuzz: where level 1 is feasible (‖w_1‖ ≤ 1e-8), no torque bound is
    active (margin 1e-6 · |τ̄|) and the step reports OK, changing the level-2 damping gain
    leaves the level-1 task accelerations A_1 q̈ unchanged to 1e-6 · max(1, |A_1 q̈|). At least
    a fifth of the examples must reach the comparison (else the property is vacuous)."""
    PRIORITY_CHECKED[formulation] = 0
    _priority_property(formulation)
    assert PRIORITY_CHECKED[formulation] >= max(1, FUZZ_EXAMPLES // 5), PRIORITY_CHECKED


# ---------------------------------------------------------------------------------------------
# 2. Non-finite input


def _clean(formulation):
    ctrl = CTRLS[formulation]
    rng = np.random.default_rng(1)
    q = np.clip(ROBOT.home + rng.normal(scale=0.3, size=NV), JNT_LO, JNT_HI)
    t = terms_at(q, rng.normal(scale=0.5, size=NV))
    p = make_params(ctrl, t, offset=np.full((ROBOT.nf, 3), 0.02))
    return ctrl, t, p


def _poison(name, t, p, val):
    """Put ``val`` (nan / ±inf) into one place of the inputs; returns (terms, params)."""
    if name == "q_via_mujoco":
        q = np.asarray(t.q).copy()
        q[4] = val
        with np.errstate(invalid="ignore"):  # NaN propagates through MuJoCo, as it should
            return terms_at(q, np.asarray(t.qd)), p
    if name == "qd_via_mujoco":
        qd = np.asarray(t.qd).copy()
        qd[9] = val
        with np.errstate(invalid="ignore"):
            return terms_at(np.asarray(t.q), qd), p
    if name == "q":
        return t._replace(q=t.q.at[2].set(val)), p
    if name == "qd":
        return t._replace(qd=t.qd.at[11].set(val)), p
    if name == "M":
        return t._replace(M=t.M.at[3, 5].set(val)), p
    if name == "h":
        return t._replace(h=t.h.at[1].set(val)), p
    if name == "target_pos":
        tg = p.targets[0][1]._replace(pos=p.targets[0][1].pos.at[0].set(val))
        return t, p._replace(targets=((p.targets[0][0], tg), *p.targets[1:]))
    if name == "joint_target":
        tg = p.targets[1][0]._replace(qd=p.targets[1][0].qd.at[6].set(val))
        return t, p._replace(targets=(p.targets[0], (tg,)))
    if name == "gain_kp":
        g = p.gains[0][0]._replace(kp=jnp.asarray(val, p.gains[0][0].kp.dtype))
        return t, p._replace(gains=((g, p.gains[0][1]), *p.gains[1:]))
    if name == "gain_kvj":
        g = p.gains[1][0]._replace(kv=jnp.asarray(val, p.gains[1][0].kv.dtype))
        return t, p._replace(gains=(p.gains[0], (g,)))
    if name == "tau_max":
        return t, p._replace(bounds=p.bounds._replace(tau_max=p.bounds.tau_max.at[7].set(val)))
    if name == "tau_min":
        return t, p._replace(bounds=p.bounds._replace(tau_min=p.bounds.tau_min.at[0].set(val)))
    if name == "qdd_max":
        return t, p._replace(bounds=p.bounds._replace(qdd_max=p.bounds.qdd_max.at[5].set(val)))
    if name == "reg_weight":
        b = p.bounds._replace(reg_weight=p.bounds.reg_weight.at[3].set(val))
        return t, p._replace(bounds=b)
    raise AssertionError(name)


POISON = ["q_via_mujoco", "qd_via_mujoco", "q", "qd", "M", "h", "target_pos", "joint_target",
          "gain_kp", "gain_kvj", "tau_max", "tau_min", "qdd_max", "reg_weight"]


@pytest.mark.timeout(180)
@pytest.mark.parametrize("formulation", FORMULATIONS)
def test_non_finite_input_fallback_and_no_poisoned_warm_start(formulation):
    """NaN, +inf or −inf anywhere in the inputs: finite τ within the finite parts of the limits,
    the NON_FINITE_INPUT bit set, and the returned warm start equals the one passed in
    (exactly), so the next clean step equals a clean step from that warm start (exactly: same
    compiled function, same inputs) and reports OK. The exception is an absent limit (−inf
    below, +inf above): "no limit", accepted without the bit (see the open-bounds tests)."""
    ctrl, t, p = _clean(formulation)
    f = step(formulation)
    _, _, warm = f(t, p, ctrl.init_state())  # a non-zero warm start
    tau_ref, info_ref, state_ref = f(t, p, warm)
    assert status_of(info_ref) == cascade.OK
    failures = []
    for name in POISON:
        for val in (np.nan, np.inf, -np.inf):
            bt, bp = _poison(name, t, p, val)
            tau, info, state = f(bt, bp, warm)
            assert_safe_torque(tau, bp.bounds)
            if (name, val) in (("tau_max", np.inf), ("tau_min", -np.inf), ("qdd_max", np.inf)):
                if status_of(info) & cascade.NON_FINITE_INPUT:
                    failures.append((name, val, "open limit flagged"))
                continue
            if not status_of(info) & cascade.NON_FINITE_INPUT:
                failures.append((name, val, "bit"))
            assert_finite_tree(state)
            for a, b in zip(jax.tree.leaves(state), jax.tree.leaves(warm), strict=True):
                np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
            tau2, info2, state2 = f(t, p, state)
            np.testing.assert_array_equal(np.asarray(tau2), np.asarray(tau_ref))
            assert status_of(info2) == cascade.OK
    assert not failures, failures


@pytest.mark.timeout(120)
def test_non_finite_state_fed_back_is_sanitized():
    """A NaN warm start (e.g. from a user's buggy bookkeeping) still gives a finite bounded
    torque and a finite returned state."""
    ctrl, t, p = _clean("rhqp")
    bad = jax.tree.map(lambda a: jnp.full_like(a, jnp.nan), ctrl.init_state())
    tau, info, state = step("rhqp")(t, p, bad)
    assert_safe_torque(tau, p.bounds)
    status_of(info)
    assert_finite_tree(state)


# ---------------------------------------------------------------------------------------------
# 3. Contradictory bounds


@pytest.mark.timeout(120)
@pytest.mark.parametrize("formulation", FORMULATIONS)
def test_contradictory_torque_bounds(formulation):
    """τ̲_j > τ̄_j for one joint (traced, inside jit): finite τ, every other joint in its box,
    joint j between the two numbers, a non-OK status, no NaN in the diagnostics."""
    ctrl, t, p = _clean(formulation)
    j = 4
    b = p.bounds._replace(tau_min=p.bounds.tau_min.at[j].set(30.0),
                          tau_max=p.bounds.tau_max.at[j].set(-30.0))
    tau, info, state = step(formulation)(t, p._replace(bounds=b), ctrl.init_state())
    assert_safe_torque(tau, b)
    assert status_of(info) != cascade.OK
    assert_finite_tree(state)
    assert_finite_tree((info.qdd, info.clip))
    for li in info.levels:
        assert_finite_tree(li)


@pytest.mark.timeout(120)
@pytest.mark.parametrize("formulation", ["rhqp", "hqp"])
def test_contradictory_acceleration_bounds(formulation):
    """q̲̈_j > q̈̄_j for one joint: the QPs are infeasible; τ must still be finite and inside the
    torque box, the status must not be OK and the diagnostics must be finite."""
    ctrl, t, p = _clean(formulation)
    j = 6
    b = p.bounds._replace(qdd_min=p.bounds.qdd_min.at[j].set(5.0),
                          qdd_max=p.bounds.qdd_max.at[j].set(-5.0))
    tau, info, state = step(formulation)(t, p._replace(bounds=b), ctrl.init_state())
    assert_safe_torque(tau, b)
    assert status_of(info) != cascade.OK
    assert_finite_tree(state)
    assert_finite_tree((info.qdd, info.clip))
    # A gap below the solvers' tolerances is flagged too (scripts/fuzz.py found 8.6e-8 passing
    # as OK): the INFEASIBLE bit is set from the bounds themselves.
    _, info_clean, _ = step(formulation)(t, p, ctrl.init_state())
    qdd = float(info_clean.qdd[j])  # the gap sits at the unconstrained solution
    for gap in (8.6e-8, 1e-12):
        b = p.bounds._replace(qdd_min=p.bounds.qdd_min.at[j].set(qdd + gap),
                              qdd_max=p.bounds.qdd_max.at[j].set(qdd))
        tau, info_g, _ = step(formulation)(t, p._replace(bounds=b), ctrl.init_state())
        assert_safe_torque(tau, b)
        assert status_of(info_g) & cascade.INFEASIBLE, (gap, status_of(info_g))


# ---------------------------------------------------------------------------------------------
# 4. Singular configurations


@pytest.mark.timeout(120)
@pytest.mark.parametrize("formulation", FORMULATIONS)
@pytest.mark.parametrize(
    "case",
    ["hold", "pull_beyond_reach", "near_singular_moving"],
)
def test_singular_stretched_arms(formulation, case):
    """q = 0 is both arms hanging straight down (elbow 0: the elbow singularity; the 6-D pose
    task loses rank). Holding the pose, pulling the hands 0.5 m further down (unreachable) and
    moving through elbow = 1e-7 at speed: finite τ in the box, finite diagnostics.

    For ``hold`` at rest the level-1 task is exactly feasible (q̈ = 0) and τ must be the
    gravity torque h to 1e-6 · max(1, |h|) (for osf the pseudo-inverse gives the same)."""
    ctrl = CTRLS[formulation]
    q, qd = np.zeros(NV), np.zeros(NV)
    offset = np.zeros((ROBOT.nf, 3))
    if case == "pull_beyond_reach":
        offset[:, 2] = -0.5
    elif case == "near_singular_moving":
        q[list(ROBOT.dofs(["left_elbow", "right_elbow"]))] = 1e-7
        qd = np.linspace(-3.0, 3.0, NV)
    t = terms_at(q, qd)
    p = make_params(ctrl, t, offset)
    tau, info, state = step(formulation)(t, p, ctrl.init_state())
    assert_safe_torque(tau, p.bounds)
    s = status_of(info)
    assert not s & cascade.NON_FINITE_INPUT
    assert_finite_tree(state)
    assert_finite_tree((info.qdd, info.clip))
    for li in info.levels:
        assert_finite_tree(li)
    if case == "hold":
        h = np.asarray(t.h)
        np.testing.assert_allclose(np.asarray(tau), h, atol=1e-6 * max(1.0, np.abs(h).max()))
        if info.levels:
            assert float(jnp.linalg.norm(info.levels[0].slack)) <= 1e-8


# ---------------------------------------------------------------------------------------------
# 5. Construction-time errors (those not already in test_dynamics / test_cascade / test_tasks)

_ACT = '<motor joint="j" ctrlrange="-1 1"/>'


def _xml(tmp_path, joint='<joint name="j" type="hinge"/>', actuators=_ACT):
    path = tmp_path / "m.xml"
    path.write_text(
        f'<mujoco><worldbody><body>{joint}<geom size="0.1"/><site name="s"/></body>'
        f"</worldbody><actuator>{actuators}</actuator></mujoco>"
    )
    return path


@pytest.mark.timeout(60)
def test_robot_load_errors(tmp_path):
    with pytest.raises(ValueError, match="frames must name at least one site"):
        robot.load(frames=())
    with pytest.raises(ValueError, match="site 'left_hand' not found"):
        robot.load(frames="left_hand")  # a single name given as str
    with pytest.raises(ValueError, match="duplicates"):
        robot.load(frames=("left_ee", "left_ee"))
    with pytest.raises(ValueError, match=r"tau_max must have shape \(15,\), got \(15, 1\)"):
        robot.load(tau_max=np.ones((15, 1)))
    with pytest.raises(ValueError, match=r"tau_min must have shape \(15,\), got \(16,\)"):
        robot.load(tau_min=-np.ones(16))
    lo, hi = -np.ones(15), np.ones(15)
    lo[4] = 2.0
    with pytest.raises(ValueError, match=r"lower > upper at dofs \['left_elbow'\]"):
        robot.load(tau_min=lo, tau_max=hi)
    with pytest.raises(ValueError, match=r"nq=7 != nv=6"):
        robot.load(_xml(tmp_path, joint='<freejoint name="j"/>', actuators=""), frames="s")
    with pytest.raises(ValueError, match="must be a torque 'motor'"):
        robot.load(_xml(tmp_path, actuators='<position joint="j" kp="10"/>'), frames="s")
    with pytest.raises(ValueError, match="more than one actuator on a dof"):
        robot.load(_xml(tmp_path, actuators=_ACT * 2), frames="s")
    with pytest.raises(ValueError, match="gear must be non-zero"):
        robot.load(_xml(tmp_path, actuators='<motor joint="j" gear="0"/>'), frames="s")
    with pytest.raises(ValueError, match="'nope' is not a task frame"):
        ROBOT.frame("nope")
    # NaN limits passed every check (NaN > x is false) and made every step a fallback.
    with pytest.raises(ValueError, match=r"tau_min must be finite or -inf \(no limit\)"):
        robot.load(tau_min=np.full(15, np.nan))
    with pytest.raises(ValueError, match=r"tau_max must be finite or inf \(no limit\).*'lift'"):
        robot.load(tau_max=np.r_[-np.inf, np.ones(14)])


@pytest.mark.timeout(60)
def test_controller_construction_errors():
    lv1 = CTRLS["rhqp"].levels[0]
    with pytest.raises(ValueError, match="non-empty task tuples"):
        controller.Controller(ROBOT, (lv1, ()))
    with pytest.raises(ValueError, match="level 2: frame index 2 out of range"):
        controller.Controller(ROBOT, (lv1, (tasks.FrameTask(frame=2),)))
    with pytest.raises(ValueError, match=r"level 2: dofs \(3, 99\) out of range"):
        controller.Controller(ROBOT, (lv1, (tasks.JointTask(dofs=(3, 99)),)))
    with pytest.raises(TypeError, match="level 1: not a FrameTask or JointTask"):
        controller.Controller(ROBOT, (("left_ee",),))
    with pytest.raises(TypeError, match="config must be a CascadeConfig, got dict"):
        controller.Controller(ROBOT, (lv1,), {"formulation": "rhqp"})
    with pytest.raises(ValueError, match="slack_bounds must have one entry per level"):
        controller.Controller(ROBOT, (lv1,), cascade.CascadeConfig(slack_bounds=(True, False)))


@pytest.mark.timeout(60)
def test_default_params_and_bounds_reject_bad_gains_and_limits():
    ctrl, t, _ = _clean("rhqp")
    for kw in (dict(kp=-1.0), dict(kv=np.nan), dict(kpj=np.inf), dict(kvj=-1e-3)):
        (name,) = kw
        with pytest.raises(ValueError, match=f"{name} must be finite and >= 0"):
            ctrl.default_params(t, **kw)
    for bad in (0.0, -1.0, np.nan):
        with pytest.raises(ValueError, match=r"qdd_max must be finite and > 0 \(or inf\)"):
            ctrl.default_bounds(qdd_max=bad)
    assert np.all(np.isinf(np.asarray(ctrl.default_bounds(qdd_max=np.inf).qdd_max)))
    # Traced gains are not checked (and not refused).
    jax.jit(lambda kp: ctrl.default_params(t, kp=kp).gains[0][0].kp)(1.0)


@pytest.mark.timeout(60)
def test_params_and_state_are_checked_against_the_levels():
    """Params or a warm start that do not fit the controller give a ValueError naming the
    level, task and field at trace time (jax.eval_shape: nothing is compiled), not a
    broadcasting error from inside the cascade."""
    ctrl, t, p = _clean("rhqp")
    ctrl3 = controller.Controller(ROBOT, (*ctrl.levels, (tasks.JointTask(dofs=(3, 4)),)))
    p3 = ctrl3.default_params(t)

    def raises(match, params=p, state=None, c=ctrl):
        with pytest.raises(ValueError, match=match):
            jax.eval_shape(c.control, t, params, state)

    raises(r"params.targets must hold, per level, one entry per task \(\[2, 1, 1\] tasks\)",
           params=p, c=ctrl3)
    raises(r"state does not fit this controller", state=ctrl3.init_state())
    raises(r"state does not fit", params=p3, state=ctrl.init_state(), c=ctrl3)
    g = p.gains[0][0]._replace(kp=jnp.ones(5))
    raises(r"level 1, task 1 .*gains.kp shape \(5,\), expected \(\) or \(6,\)",
           params=p._replace(gains=((g, p.gains[0][1]), *p.gains[1:])))
    tg = p.targets[1][0]._replace(q=jnp.zeros(3))
    raises(r"level 2, task 1.*target.q: shape \(3,\), expected \(15,\)",
           params=p._replace(targets=(p.targets[0], (tg,))))
    tg = p.targets[0][0]._replace(rot=jnp.zeros(4))  # a quaternion
    raises(r"level 1, task 1.*target.rot: shape \(4,\), expected \(3, 3\)",
           params=p._replace(targets=((tg, p.targets[0][1]), *p.targets[1:])))
    raises(r"a FrameTask needs a FrameTarget, got JointTarget",
           params=p._replace(targets=((p.targets[1][0], p.targets[0][1]), *p.targets[1:])))
    raises(r"bounds.tau_min: shape \(14,\), expected \(15,\)",
           params=p._replace(bounds=p.bounds._replace(tau_min=p.bounds.tau_min[:14])))
    slack = controller.Controller(ROBOT, ctrl.levels, cascade.CascadeConfig(slack_bounds=True))
    raises(r"bounds.slack_min\[0\] \(level 1\): shape \(0,\), expected \(12,\)", params=p, c=slack)
    # The right ones trace.
    jax.eval_shape(ctrl3.control, t, p3, ctrl3.init_state())
    jax.eval_shape(slack.control, t, slack.default_params(t), None)


@pytest.mark.timeout(60)
@pytest.mark.parametrize("name", ["rank_tol", "freeze_tol", "active_tol", "clip_tol",
                                  "fallback_damping"])
@pytest.mark.parametrize("value", [-1e-9, float("nan")])
def test_cascade_config_rejects_negative_or_nan_tolerances(name, value):
    with pytest.raises(ValueError, match=f"{name} must be >= 0"):
        cascade.CascadeConfig(**{name: value})


@pytest.mark.timeout(60)
def test_cascade_config_and_solve_errors():
    with pytest.raises(ValueError, match="rhqp_coordinates must be"):
        cascade.CascadeConfig(rhqp_coordinates="lu")
    with pytest.raises(TypeError, match="qp must be IPMSettings or ADMMSettings"):
        cascade.CascadeConfig(qp="ipm")
    with pytest.raises(TypeError, match="reg_qp must be IPMSettings or ADMMSettings"):
        cascade.CascadeConfig(reg_qp=ipm)
    ctrl, t, p = _clean("rhqp")
    with pytest.raises(ValueError, match="at least one task level"):
        cascade.solve(ctrl.config, t, [], p.bounds)


@pytest.mark.timeout(60)
def test_task_spec_errors():
    with pytest.raises(ValueError, match=r"rows must be a subset of 0\.\.5, got \(7,\)"):
        tasks.FrameTask(0, rows=(7,))
    with pytest.raises(ValueError, match="rows must be a sequence of ints"):
        tasks.FrameTask(0, rows=3)
    with pytest.raises(ValueError, match="rows must be non-empty"):
        tasks.stack([])
    _, t, _ = _clean("rhqp")
    jt = tasks.JointTask(dofs=(15,))
    z = jnp.zeros(1)
    with pytest.raises(ValueError, match=r"dofs \(15,\) out of range for nv = 15"):
        tasks.joint_rows(jt, t, tasks.JointTarget(q=z, qd=z, qdd=z),
                         tasks.Gains(kp=jnp.asarray(1.0), kv=jnp.asarray(1.0)))


@pytest.mark.timeout(180)
@pytest.mark.parametrize("formulation", FORMULATIONS)
def test_not_positive_definite_mass_matrix_is_rejected(formulation):
    """A finite M that is not positive definite (negated, zero, indefinite: a corrupted model
    or state; found by scripts/fuzz.py) gives the finite, limit-respecting fallback torque and
    the INVALID_MODEL bit, never NaN; an asymmetric one is used through its symmetric part."""
    ctrl, t, p = _clean(formulation)
    f = step(formulation)
    M = np.asarray(t.M)
    indefinite = M.copy()
    indefinite[4, 4] = -abs(indefinite[4, 4])
    for bad in (-M, np.zeros_like(M), indefinite):
        tau, info, state = f(t._replace(M=jnp.asarray(bad)), p, ctrl.init_state())
        assert_safe_torque(tau, p.bounds)
        assert status_of(info) == cascade.INVALID_MODEL, status_of(info)
        assert_finite_tree((state, info.qdd, info.clip))
    # Asymmetric M with a positive-definite symmetric part (osf gave NaN: its Cholesky read one
    # triangle; found by scripts/fuzz.py): used through the symmetric part, finite and bounded.
    K = np.triu(np.ones_like(M), 1) * 0.5 * np.max(np.abs(M))
    tau, info, state = f(t._replace(M=jnp.asarray(M + K - K.T)), p, ctrl.init_state())
    assert_safe_torque(tau, p.bounds)
    assert not status_of(info) & (cascade.INVALID_MODEL | cascade.NON_FINITE_INPUT)
    assert_finite_tree((state, info.qdd, info.clip))


@pytest.mark.timeout(120)
def test_fallback_respects_the_finite_side_of_a_half_poisoned_bound():
    """τ̲_j finite and τ̄_j NaN / −inf: the fallback keeps τ_j ≥ τ̲_j (found by scripts/fuzz.py:
    a non-finite limit used to be replaced by 0); τ̄_j = +inf (no upper limit) is accepted and
    the cascade's τ_j ≥ τ̲_j too."""
    ctrl, t, p = _clean("rhqp")
    f = step("rhqp")
    j = 2
    lo = p.bounds.tau_min.at[j].set(10.0)
    for val in (np.nan, np.inf, -np.inf):
        b = p.bounds._replace(tau_min=lo, tau_max=p.bounds.tau_max.at[j].set(val))
        tau, info, _ = f(t, p._replace(bounds=b), ctrl.init_state())
        assert np.all(np.isfinite(np.asarray(tau)))
        assert float(tau[j]) >= 10.0 - BOUND_TOL
        assert bool(status_of(info) & cascade.NON_FINITE_INPUT) == (val != np.inf), val


@pytest.mark.timeout(180)
@pytest.mark.parametrize("formulation", ["rhqp", "hqp"])
def test_absent_limits_mean_no_limit(formulation):
    """−inf lower and +inf upper limits (torque and acceleration) are "no limit": the step is
    accepted (no NON_FINITE_INPUT) and gives the torque of the same step with those limits at
    ±1e12, a finite limit that is never active here (to 1e-9 relative, float64)."""
    ctrl, t, p = _clean(formulation)
    f = step(formulation)
    b = p.bounds

    def opened(big):
        return b._replace(tau_min=b.tau_min.at[0].set(-big), tau_max=b.tau_max.at[7].set(big),
                          qdd_min=jnp.full(NV, -big), qdd_max=jnp.full(NV, big))

    tau_inf, info_inf, state_inf = f(t, p._replace(bounds=opened(jnp.inf)), ctrl.init_state())
    tau_big, info_big, _ = f(t, p._replace(bounds=opened(1e12)), ctrl.init_state())
    assert status_of(info_inf) == status_of(info_big) == cascade.OK
    scale = float(jnp.max(jnp.abs(tau_big)))
    np.testing.assert_allclose(np.asarray(tau_inf), np.asarray(tau_big), rtol=0,
                               atol=1e-9 * scale)
    assert_finite_tree((state_inf, info_inf))


@pytest.mark.timeout(120)
def test_actuator_without_ctrlrange_is_controlled(tmp_path):
    """A motor without ``ctrlrange`` has ±inf torque limits; the controller used to reject
    every step of such a robot as non-finite input and return the fallback torque. Now the
    joint task is tracked: τ = M q̈_d + h with q̈_d = kp (q_d − q) − kv q̇ (1 dof, float64,
    1e-9 relative)."""
    rb = robot.load(_xml(tmp_path, actuators='<motor joint="j"/>'), frames="s")
    assert np.all(np.isneginf(rb.tau_min)) and np.all(np.isposinf(rb.tau_max))
    ctrl = controller.Controller(rb, ((tasks.JointTask(dofs=(0,)),),))
    q, qd = np.array([0.3]), np.array([-0.2])
    t = jax.tree.map(jnp.asarray, fuzz.terms_at(rb, q, qd))
    p = ctrl.default_params(t, kpj=50.0, kvj=4.0)
    p = p._replace(targets=((tasks.JointTarget(q=jnp.array([1.0]), qd=jnp.zeros(1),
                                               qdd=jnp.zeros(1)),),))
    tau, info, _ = jax.jit(ctrl.control)(t, p)
    assert int(info.status) == cascade.OK
    qdd_d = 50.0 * (1.0 - q) - 4.0 * qd
    want = np.asarray(t.M) @ qdd_d + np.asarray(t.h)
    np.testing.assert_allclose(np.asarray(tau), want, rtol=1e-9)


@pytest.mark.timeout(180)
@pytest.mark.parametrize("formulation", ["rhqp", "hqp"])
def test_nonpositive_regularization_weight_is_rejected(formulation):
    """``reg_weight_i <= 0`` makes the last QP non-convex (it used to report OK at the
    maximizer): the INVALID_WEIGHT bit alone, the documented fallback torque (1e-12), and the
    warm start passed in returned unchanged."""
    ctrl, t, p = _clean(formulation)
    f = step(formulation)
    _, _, warm = f(t, p, ctrl.init_state())
    for w in (0.0, -1.0):
        b = p.bounds._replace(reg_weight=p.bounds.reg_weight.at[3].set(w))
        tau, info, state = f(t, p._replace(bounds=b), warm)
        assert status_of(info) == cascade.INVALID_WEIGHT, status_of(info)
        fb = fuzz.fallback_np(ctrl.config, jax.tree.map(np.asarray, t), b)
        np.testing.assert_allclose(np.asarray(tau), fb, rtol=0, atol=1e-12 * np.abs(fb).max())
        for a, c in zip(jax.tree.leaves(state), jax.tree.leaves(warm), strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(c))


@pytest.mark.timeout(180)
def test_slack_bounded_controller_works_with_its_default_params():
    """``slack_bounds=True`` with ``default_params`` (unbounded slack) solves normally (the
    default used to be ±inf, which the cascade rejects as non-finite input; found by the
    fuzzer), and a finite slack box on level 1 is respected where it is feasible."""
    ctrl = controller.paper_controller(ROBOT, slack_bounds=True)
    _, t, _ = _clean("rhqp")
    p = make_params(ctrl, t, offset=np.full((ROBOT.nf, 3), 0.02))
    p = p._replace(bounds=ctrl.default_bounds())
    tau, info, _ = jax.jit(ctrl.control)(t, p, ctrl.init_state())
    assert status_of(info) == cascade.OK, status_of(info)
    assert_safe_torque(tau, p.bounds)
