"""Cascade properties on the dual-arm model (float64; tolerances stated per test).

Oracles: the formulations against each other (rhqp vs hqp vs osf), an exact active-set QP
solver (daqp) for the lexicographic slacks, and central finite differences for gradients.
"""

import json
import pathlib
import sys

import background
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from hqp_jax import cascade, controller, dynamics, robot, tasks

ROBOT = robot.load()
NV = ROBOT.nv
BASE = controller.paper_controller(ROBOT)


def random_terms(n, seed, spread=0.3, speed=0.5):
    """Random states through C MuJoCo: the home pose plus N(0, spread²) [rad] on every joint
    (clipped to the joint ranges), velocities N(0, speed²) — the working region of the arms,
    away from the kinematic singularities where a task row degenerates."""
    rng = np.random.default_rng(seed)
    m = ROBOT.model
    lo, hi = m.jnt_range[:, 0], m.jnt_range[:, 1]
    out = []
    d = mujoco.MjData(m)
    for _ in range(n):
        d.qpos[:] = np.clip(ROBOT.home + rng.normal(scale=spread, size=m.nq), lo, hi)
        d.qpos[0] = rng.uniform(-0.15, 0.15)
        d.qvel[:] = rng.normal(scale=speed, size=m.nv)
        out.append(jax.tree.map(np.copy, dynamics.mujoco_terms(ROBOT, d)))
    return jax.tree.map(lambda *a: jnp.asarray(np.stack(a)), *out)


def random_params(ctrl, terms, seed, tight=True):
    """Targets 1–2 cm / 0.2 rad away, gains ×0.5–2 of the paper's; with ``tight``, a random
    third of the joints get torque limits of 20–60 % and another third acceleration limits of
    2–10 rad/s², so that bounds are active in many states (and level 1 often infeasible)."""
    rng = np.random.default_rng(seed)

    def one(i):
        t = jax.tree.map(lambda a: a[i], terms)
        p = ctrl.default_params(t)
        targets = []
        for lv, tl in zip(ctrl.levels, p.targets, strict=True):
            new = []
            for task, tg in zip(lv, tl, strict=True):
                if isinstance(task, tasks.FrameTask):
                    new.append(tg._replace(pos=tg.pos + rng.normal(scale=0.015, size=3)))
                else:
                    new.append(tg._replace(q=tg.q + rng.normal(scale=0.2, size=task.m)))
            targets.append(tuple(new))
        b = p.bounds
        if tight:
            s = np.where(rng.uniform(size=NV) < 1 / 3, rng.uniform(0.2, 0.6, NV), 1.0)
            a = np.where(rng.uniform(size=NV) < 1 / 3, rng.uniform(2.0, 10.0, NV), 200.0)
            b = b._replace(tau_min=b.tau_min * s, tau_max=b.tau_max * s,
                           qdd_min=-jnp.asarray(a), qdd_max=jnp.asarray(a))
        gains = jax.tree.map(lambda g: g * rng.uniform(0.5, 2.0), p.gains)
        return p._replace(targets=tuple(targets), bounds=b, gains=gains)

    ps = [one(i) for i in range(terms.q.shape[0])]
    return jax.tree.map(lambda *a: jnp.stack(a), *ps)


def batched(ctrl):
    """Solve a batch state by state with one jitted single-instance function.

    (On this 2-core XLA:CPU a vmapped batch of the cascade — batched LAPACK calls inside the
    fixed-iteration loops — can deadlock on the shared thread pool, DESIGN §5; one compiled
    single-instance call per state is also faster here.)

    Every state starts from the zero warm start ``ctrl.init_state()``, passed in: the same
    program as ``jax.jit(ctrl.control)`` in test_reliability.py and tests/f32_accuracy.py,
    which the session's compilation cache then compiles once (tests/conftest.py)."""
    f = jax.jit(ctrl.control)
    s0 = jax.tree.map(np.asarray, ctrl.init_state())

    def run(terms, params):
        # Sliced and stacked in numpy (the same float64 values; per-state eager JAX slicing
        # of ~50 leaves cost more than the solves).
        terms, params = jax.tree.map(np.asarray, (terms, params))
        n = terms.q.shape[0]
        outs = [jax.tree.map(np.asarray, f(*jax.tree.map(lambda a: a[i], (terms, params)), s0))
                for i in range(n)]
        return jax.tree.map(lambda *a: np.stack(a), *outs)

    return run


def config(formulation, **kw):
    return controller.Controller(ROBOT, BASE.levels, cascade.CascadeConfig(formulation, **kw))


@pytest.fixture(scope="module")
def states():
    return random_terms(200, seed=0)


@pytest.mark.timeout(900)
def test_rhqp_equals_hqp_on_200_states_with_active_bounds(states):
    """Same tasks, bounds, objective → same τ: ≤ 1e-6 relative (‖Δτ‖∞ / max(1, ‖τ‖∞)) on all
    200 random states, where most have active torque / acceleration bounds and level 1 is
    infeasible in about half (measured: max 6.3e-8, median 1.2e-11). Two states (162, 190)
    differed by 2e-3 / 2e-2 until hqp's dynamics rows were handed to the lower levels as pins
    and rows dead on the null space were dropped (``cascade._hierarchy``,
    ``cascade._reduced_solve``). On other seeds (10, 20, 30) 597 of 600 states agreed, the
    other 3 at 1.3e-6…2.4e-6 (one formulation's level 1 stopped at |w₁| ~ 1e-6 of an exactly
    feasible task), until the interior point's active-set polish (``IPMSettings.polish``):
    now 600 of 600, max 3.7e-7, median 1e-14."""
    params = random_params(BASE, states, seed=1)
    out = {}
    for f in ("rhqp", "hqp"):
        tau, info, _ = batched(config(f))(states, params)
        out[f] = (np.asarray(tau), info)
    rel = np.max(np.abs(out["rhqp"][0] - out["hqp"][0]), axis=1) / np.maximum(
        1.0, np.max(np.abs(out["hqp"][0]), axis=1))
    info = out["rhqp"][1]
    n_active = sum(np.asarray(lv.n_active) for lv in info.levels[:-1])
    assert np.mean(n_active > 0) >= 0.3, "too few states with active bounds to mean anything"
    frac = np.mean(rel <= 1e-6)
    print(f"rhqp vs hqp: {frac:.3f} within 1e-6; median {np.median(rel):.2e}, max {rel.max():.2e}"
          f"; states with active bounds {np.mean(n_active > 0):.2f}")
    assert frac == 1.0, (np.argsort(rel)[-5:], np.sort(rel)[-5:])
    for f in ("rhqp", "hqp"):
        tau = out[f][0]
        p = params.bounds
        assert np.all(tau <= np.asarray(p.tau_max) + 1e-9)
        assert np.all(tau >= np.asarray(p.tau_min) - 1e-9)
        assert float(np.max(out[f][1].clip)) <= 1e-6, f"{f}: safety clip {np.max(out[f][1].clip)}"


@pytest.mark.timeout(600)
@pytest.mark.parametrize("formulation", ["rhqp", "hqp", "rhqp:sweep"])
def test_warm_active_set_certifies_a_repeated_hard_state(states, formulation):
    """Solving the same hard state again from its own solution must take the fast path: the
    previous active set is right. Level 1 of these states is often infeasible with a
    non-unique optimum (GᵀG singular on the task's null space); the candidate used to be the
    minimum-norm point of the optimal set, which crossed a bound in 47 % (rhqp) / 71 % (hqp)
    of 100 states with no strongly active bound, so the interior point ran. Centred on the
    previous solution (``qp.active_set_solve(x_ref=...)``): 93 % / 98 % measured; ≥ 85 %
    asserted, the same torque as the cold solve to 1e-6. ``rhqp:sweep``: the fast path's KKT
    solved by the GPU method (``kkt="sweep"``, hqp_jax.kkt) in plain JAX: the same bounds."""
    n = 100
    sub = jax.tree.map(lambda a: a[:n], states)
    params = random_params(BASE, sub, seed=1)
    formulation, _, method = formulation.partition(":")
    ctrl = config(formulation, kkt=method or "lu")
    f = jax.jit(ctrl.control)
    fast, rel = [], []
    for i in range(n):
        t, p = jax.tree.map(lambda a: np.asarray(a[i]), (sub, params))
        tau0, _, s = f(t, p, jax.tree.map(np.asarray, ctrl.init_state()))
        tau1, info, _ = f(t, p, s)
        fast.append([bool(lv.fast) for lv in info.levels])
        rel.append(float(np.max(np.abs(tau1 - tau0)) / max(1.0, float(np.max(np.abs(tau0))))))
    frac = np.mean(fast, axis=0)
    print(f"{formulation}: warm re-solve certified per level {frac}, max Δτ {max(rel):.1e}")
    assert frac[0] >= 0.85 and np.all(frac[1:] >= 0.95), frac
    assert max(rel) <= 1e-6, max(rel)


@pytest.mark.timeout(600)
def test_osf_equals_rhqp_when_no_inequality_is_active(states):
    """With wide bounds and the acceleration-energy regularization, rhqp is OSF: 1e-6 rel."""
    sub = jax.tree.map(lambda a: a[:40], states)
    params = random_params(BASE, sub, seed=2, tight=False)
    params = params._replace(bounds=params.bounds._replace(
        tau_min=jnp.full_like(params.bounds.tau_min, -1e5),
        tau_max=jnp.full_like(params.bounds.tau_max, 1e5)))
    r, _, _ = batched(config("rhqp", regularization="accel"))(sub, params)
    o, _, _ = batched(config("osf"))(sub, params)
    rel = np.max(np.abs(np.asarray(r) - np.asarray(o)), axis=1) / np.maximum(
        1.0, np.max(np.abs(np.asarray(o)), axis=1))
    assert np.max(rel) <= 1e-6, rel


def level1_accels(ctrl, terms, params, tau):
    """Level-1 task accelerations A_1 q̈ at the returned torques, for a batch of states
    (q̈ = M⁻¹(τ − h); the rows of the batch in one vmapped evaluation)."""
    A1 = np.asarray(jax.vmap(lambda t, p: ctrl.rows(t, p)[0].A)(terms, params))
    M, h = np.asarray(terms.M), np.asarray(terms.h)
    qdd = np.linalg.solve(M, (np.asarray(tau) - h)[..., None])[..., 0]
    return np.einsum("bij,bj->bi", A1, qdd)


@pytest.mark.timeout(600)
@pytest.mark.parametrize("formulation", [  # hqp: ~30 s of compiling, in the child pytest
    "rhqp", pytest.param("hqp", marks=pytest.mark.offload)])
def test_strict_priority_lower_level_changes_do_not_move_level_1(states, formulation):
    """Changing, adding or removing a lower-priority task leaves level-1 task accelerations
    unchanged to 1e-6 (relative to max(1, |ẍ_1|)) whenever level 1 is feasible."""
    lv1 = BASE.levels[0]
    posture = tasks.JointTask(dofs=ROBOT.dofs(["left_shoulder_yaw", "right_shoulder_yaw"]))
    elbow = tasks.JointTask(dofs=ROBOT.dofs(["left_elbow"]))
    variants = {
        "1 level": (lv1,),
        "damping": (lv1, BASE.levels[1]),
        "posture": (lv1, (posture,)),
        "posture+elbow 3 levels": (lv1, (posture,), (elbow,)),
    }
    cfg = cascade.CascadeConfig(formulation)
    n = 30
    terms = jax.tree.map(lambda a: a[:n], states)
    results = {}
    for name, levels in variants.items():
        ctrl = controller.Controller(ROBOT, levels, cfg)
        p = jax.vmap(ctrl.default_params)(terms)  # per state, as a batch
        tg = list(p.targets)
        tg[0] = tuple(x._replace(pos=x.pos + 0.03) for x in tg[0])
        if len(tg) > 1:
            tg[1] = tuple(x._replace(q=x.q + 0.3) for x in tg[1])
        b = p.bounds._replace(tau_min=p.bounds.tau_min * 0.6, tau_max=p.bounds.tau_max * 0.6)
        params = p._replace(targets=tuple(tg), bounds=b)
        tau, info, _ = batched(ctrl)(terms, params)
        results[name] = (ctrl, params, np.asarray(tau), info)
    ref_ctrl, ref_params, ref_tau, ref_info = results["1 level"]
    feasible = np.asarray(jnp.linalg.norm(ref_info.levels[0].slack, axis=-1)) < 1e-8
    assert feasible.sum() >= 10
    idx = np.flatnonzero(feasible)
    sub = lambda tree: jax.tree.map(lambda a: a[idx], tree)
    a1_ref = level1_accels(ref_ctrl, sub(terms), sub(ref_params), ref_tau[idx])
    for name, (ctrl, params, tau, _) in results.items():
        a1 = level1_accels(ctrl, sub(terms), sub(params), tau[idx])
        err = np.max(np.abs(a1 - a1_ref), axis=1) / np.maximum(1.0, np.max(np.abs(a1_ref), axis=1))
        assert np.all(err <= 1e-6), (name, idx[err > 1e-6], err.max())


def lexicographic_oracle(ctrl, terms, params):
    """Exact lexicographic slack norms (rhqp variables τ*) from two exact solvers (daqp,
    active set; clarabel, interior point), each level pinning the higher task values to a
    ±1e-9 band around the oracle's own previous solution. Per level the lower of the two
    feasible optima is kept: a solver's tolerance can only leave the objective too high."""
    from hqp_jax import reference

    M, h = np.asarray(terms.M), np.asarray(terms.h)
    Minv = np.linalg.inv(M)
    b = params.bounds
    rows = ctrl.rows(terms, params)
    C = [np.eye(NV), Minv]
    lo = [np.asarray(b.tau_min) - h, np.asarray(b.qdd_min)]
    hi = [np.asarray(b.tau_max) - h, np.asarray(b.qdd_max)]
    norms = []
    for r in rows:
        G, c = np.asarray(r.A) @ Minv, np.asarray(r.b)
        P = G.T @ G + 1e-12 * np.eye(NV)
        Cs, ls, hs = np.vstack(C), np.concatenate(lo), np.concatenate(hi)
        best = None
        for solver in ("daqp", "clarabel"):
            x, _, status = reference.solve_reference(P, -G.T @ c, Cs, ls, hs, solver=solver)
            viol = np.max(np.maximum(np.maximum(ls - Cs @ x, Cs @ x - hs), 0.0))
            if status == "solved" and viol <= 1e-7 and (
                    best is None or np.linalg.norm(c - G @ x) < np.linalg.norm(c - G @ best)):
                best = x
        assert best is not None, "no exact solver solved the level"
        x = best
        w = c - G @ x
        norms.append(np.linalg.norm(w))
        v = G @ x
        C.append(G)
        lo.append(v - 1e-9)
        hi.append(v + 1e-9)
    return norms


@pytest.mark.timeout(600)
def test_level_slacks_equal_exact_lexicographic_solution(states):
    """‖w_k‖ of every level equals the exact lexicographic optimum (daqp / clarabel) to 1e-5
    absolute + 1e-5 relative, on 40 states with tight bounds (so level 1 often has a slack)."""
    pytest.importorskip("daqp")
    pytest.importorskip("clarabel")
    n = 40
    terms = jax.tree.map(lambda a: a[:n], states)
    params = random_params(BASE, terms, seed=4)
    _, info, _ = batched(config("rhqp"))(terms, params)
    ours = [np.linalg.norm(np.asarray(lv.slack), axis=-1) for lv in info.levels[:-1]]
    n_slack = 0
    for i in range(n):
        t = jax.tree.map(lambda a: a[i], terms)
        p = jax.tree.map(lambda a: a[i], params)
        exact = lexicographic_oracle(BASE, t, p)
        n_slack += exact[0] > 1e-6
        for k, e in enumerate(exact):
            assert abs(ours[k][i] - e) <= 1e-5 + 1e-5 * e, (i, k, ours[k][i], e)
    assert n_slack >= 5, "level 1 should be infeasible in several states"


@pytest.mark.timeout(600)
def test_torque_bounds_hold_and_wrist_limit_is_respected(states):
    """Returned τ never exceeds its limits (a ±2.3 N m wrist-pitch box included) and the
    safety clip stays ≤ 1e-6 N m."""
    n = 50
    terms = jax.tree.map(lambda a: a[:n], states)
    params = random_params(BASE, terms, seed=5, tight=False)
    wp = np.asarray(ROBOT.dofs(["left_wrist_pitch", "right_wrist_pitch"]))
    b = params.bounds
    b = b._replace(tau_min=b.tau_min.at[:, wp].set(-2.3), tau_max=b.tau_max.at[:, wp].set(2.3))
    params = params._replace(bounds=b)
    for f in ("rhqp", "hqp"):
        tau, info, _ = batched(config(f))(terms, params)
        tau = np.asarray(tau)
        assert np.all(np.abs(tau[:, wp]) <= 2.3 + 1e-9)
        assert np.all(tau <= np.asarray(b.tau_max) + 1e-9)
        assert np.all(tau >= np.asarray(b.tau_min) - 1e-9)
        assert float(np.max(info.clip)) <= 1e-6


@pytest.mark.timeout(300)
def test_one_and_three_levels_with_mixed_tasks():
    """K = 1 and K = 3 with frame and joint tasks mixed in a level run, are finite, and the
    exactly feasible top level is met (‖w_1‖ ≤ 1e-8 · (1 + ‖b_1‖))."""
    t = jax.tree.map(lambda a: a[0], random_terms(1, seed=6))
    yaw = tasks.JointTask(dofs=ROBOT.dofs(["left_shoulder_yaw"]))
    lv_a = (tasks.FrameTask(frame=0, rows=(0, 1, 2)), yaw)
    for levels in [(lv_a,), (lv_a, (tasks.FrameTask(frame=1),), BASE.levels[1])]:
        ctrl = controller.Controller(ROBOT, levels)
        p = ctrl.default_params(t)
        tau, info, _ = jax.jit(ctrl.control)(t, p)
        assert np.all(np.isfinite(np.asarray(tau)))
        assert len(info.levels) == len(levels) + 1
        b1 = ctrl.rows(t, p)[0].b
        assert float(jnp.linalg.norm(info.levels[0].slack)) <= 1e-8 * (1 + float(
            jnp.linalg.norm(b1)))
        assert int(info.status) == cascade.OK


@pytest.mark.timeout(300)
@pytest.mark.parametrize("null_space", [
    "eigh",
    # slow (out of CI): tests/test_nullspace.py checks the Gram–Schmidt's derivative rule
    # against finite differences directly, in ~1 s instead of ~25.
    pytest.param("gram_schmidt", marks=pytest.mark.slow)])
def test_grad_through_cascade_matches_finite_difference(null_space):
    """d(Σ τ²)/d kp through the cascade vs central differences: 1e-4 rel, with either
    null-space method (each with its own derivative rule, hqp_jax.nullspace)."""
    t = jax.tree.map(lambda a: a[0], random_terms(1, seed=7))
    ctrl = config("rhqp", null_space=null_space)
    p0 = random_params(ctrl, jax.tree.map(lambda a: a[None], t), seed=8, tight=False)
    p0 = jax.tree.map(lambda a: a[0], p0)

    def loss(kp):
        gains = list(p0.gains)
        gains[0] = tuple(g._replace(kp=kp) for g in gains[0])
        tau, _, _ = ctrl.control(t, p0._replace(gains=tuple(gains)))
        return jnp.sum(tau**2)

    kp = jnp.asarray(100.0)
    g = jax.jit(jax.grad(loss))(kp)
    f = jax.jit(loss)
    eps = 1e-3
    fd = (f(kp + eps) - f(kp - eps)) / (2 * eps)
    assert np.isfinite(g)
    assert abs(g - fd) <= 1e-4 * max(1.0, abs(fd)), (g, fd)


@pytest.mark.timeout(300)
def test_new_gains_and_bounds_do_not_recompile():
    t = jax.tree.map(lambda a: a[0], random_terms(1, seed=9))
    traces = []

    def f(terms, params):
        traces.append(1)
        return BASE.control(terms, params)

    jf = jax.jit(f)
    p = BASE.default_params(t)
    jf(t, p)
    p2 = p._replace(gains=jax.tree.map(lambda g: g * 1.7, p.gains),
                    bounds=p.bounds._replace(tau_max=p.bounds.tau_max * 0.5))
    jf(t, p2)
    assert len(traces) == 1


@pytest.mark.timeout(120)
def test_non_finite_input_gives_finite_limited_fallback():
    t = jax.tree.map(lambda a: a[0], random_terms(1, seed=10))
    p = BASE.default_params(t)
    bad = t._replace(qd=t.qd.at[3].set(jnp.nan))
    one = lambda tree: jax.tree.map(lambda a: jnp.asarray(a)[None], tree)
    tau, info, _ = jax.tree.map(lambda a: a[0], batched(BASE)(one(bad), one(p)))
    tau = np.asarray(tau)
    assert np.all(np.isfinite(tau))
    assert int(info.status) & cascade.NON_FINITE_INPUT
    assert np.all(tau <= ROBOT.tau_max) and np.all(tau >= ROBOT.tau_min)


def test_config_validation():
    with pytest.raises(ValueError, match="formulation must be one of"):
        cascade.CascadeConfig(formulation="qp")
    with pytest.raises(ValueError, match="regularization must be one of"):
        cascade.CascadeConfig(regularization="energy")
    with pytest.raises(ValueError, match="frame index 5 out of range"):
        controller.Controller(ROBOT, ((tasks.FrameTask(frame=5),),))
    with pytest.raises(ValueError, match="out of range for nv"):
        controller.Controller(ROBOT, ((tasks.JointTask(dofs=(15,)),),))
    with pytest.raises(ValueError, match="non-empty"):
        controller.Controller(ROBOT, ())
    for bad in (0, True, 2.0):  # a bool is an int in Python: refused, not taken as 1
        with pytest.raises(ValueError, match="held_capacity must be None or an int"):
            cascade.CascadeConfig(held_capacity=bad)
    with pytest.raises(ValueError, match="kkt must be one of"):
        cascade.CascadeConfig(kkt="cholesky")
    with pytest.raises(ValueError, match="null_space must be one of"):
        cascade.CascadeConfig(null_space="svd")
    with pytest.raises(ValueError, match="admm_impl must be one of"):
        cascade.CascadeConfig(admm_impl="pallas")


@pytest.mark.timeout(600)
def test_admm_levels_through_the_fused_kernel_equal_xla(states):
    """ADMM levels (``qp.ADMMSettings``) solved by hqp_jax.qp_kernel (``admm_impl="kernel"``:
    its plain-JAX form on this CPU, the same arithmetic as the GPU kernel) give the torques of
    hqp_jax.qp.solve (``"xla"``) to 1e-6 relative where the statuses agree, on 8 states with
    active bounds."""
    from hqp_jax import qp

    s = qp.ADMMSettings(grad="implicit")
    ctrls = {impl: config("rhqp", qp=s, admm_impl=impl) for impl in ("kernel", "xla")}
    terms = jax.tree.map(lambda a: a[:8], states)
    params = random_params(ctrls["xla"], terms, seed=11)
    out = {impl: batched(c)(terms, params) for impl, c in ctrls.items()}
    tk, tx = out["kernel"][0], out["xla"][0]
    sk, sx = out["kernel"][1].status, out["xla"][1].status
    same = sk == sx
    # Where they differ, only because a polish round was accepted in one and not in the
    # other (round-off of Cholesky vs sweep factors on ρ_p-penalized systems), the kernel
    # must be the one that solved: measured, 1 of 8 (XLA's level 1 at 3.9e-3 primal
    # residual, MAX_ITER; the kernel's 6e-14, SOLVED), the same state and statuses with the
    # kernel's default early stop and its fixed rounds (2026-12-20: torques of the other 7
    # within 1.8e-9 and 1.6e-9 relative of XLA's).
    assert np.all(same | (sk == cascade.OK)), (sk, sx)
    assert np.sum(same) >= 6, (sk, sx)
    scale = np.maximum(1.0, np.max(np.abs(tx), axis=1))
    assert np.max((np.max(np.abs(tk - tx), axis=1) / scale)[same]) <= 1e-6


@background.job("f32_accuracy")
def _f32_accuracy_run(folder):
    script = pathlib.Path(__file__).with_name("f32_accuracy.py")
    return background.run([sys.executable, str(script)], capture_output=True, text=True,
                          timeout=280)


@pytest.mark.background("f32_accuracy")
@pytest.mark.timeout(900)
def test_float32_matches_float64(background_result):
    """The float32 cascade (the GPU setting) on 20 random states with level-1 targets 2 cm off:
    torque within 1e-4 relative of float64 (measured 5e-6), the same null-space dimension at
    every level and status OK, with either null-space method (the rank and active-set
    thresholds scale with the dtype's ε; float64-sized ones once made float32 lose level 2's
    freedom: 8 % median torque error).
    Run in a subprocess (the test session has x64 on), a background job."""
    res = background_result
    assert res.returncode == 0, res.stderr[-2000:]
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert out["max_rel_err"] <= 1e-4, out
    assert out["same_null_space"], out
    assert all(s == cascade.OK for s in out["status"]), out
    # The same with the GPU's null spaces (null_space="gram_schmidt"): measured 5e-6.
    assert out["max_rel_err_gs"] <= 1e-4, out
    assert out["same_null_space_gs"], out
    assert all(s == cascade.OK for s in out["status_gs"]), out


@pytest.mark.timeout(300)
@pytest.mark.parametrize("fast", [False, True])
def test_first_level_without_identity_products_is_the_same(fast):
    """The first level's problem on the whole space (``Z=None``) is the one with ``Z = I``
    (``IᵀPI``, ``Iᵀq``, ``CI`` are exact in floating point), so the solution, multipliers and
    residuals agree to 1e-9 and the status is equal, for the interior point and for its warm
    fast path (float64, a 15-variable level with 12 task rows and 15 two-sided bound rows, 3
    of them binding). The two programs compile differently, so the interior point's sums
    round differently; that flipped its polish's acceptance here (``polished``, not
    compared: the polished and the unpolished point are 8e-12 apart)."""
    rng = np.random.default_rng(5)
    n = 15
    G, c = rng.normal(size=(12, n)), rng.normal(size=12)
    C = np.linalg.qr(rng.normal(size=(n, n)))[0] + 0.1 * rng.normal(size=(n, n))
    free = np.linalg.lstsq(G, c, rcond=None)[0]
    half = np.abs(C @ free) + 0.5
    half[:3] = 0.5 * np.abs(C @ free)[:3]  # three rows bind
    args = [jnp.asarray(a) for a in (G.T @ G, -G.T @ c, C, -half, half)]
    x0 = jnp.zeros(n)
    warm_x, warm_y = jnp.asarray(0.1 * rng.normal(size=n)), jnp.zeros(n)
    settings = cascade.CascadeConfig().qp
    run = jax.jit(lambda Z: cascade._reduced_solve(*args, x0, Z, warm_x, warm_y, settings,
                                                   fast=fast))
    whole, eye = run(None), run(jnp.eye(n))
    assert bool(jnp.all(whole[1].status == eye[1].status))
    for a, b in zip(jax.tree.leaves((whole[0], whole[1]._replace(polished=None))),
                    jax.tree.leaves((eye[0], eye[1]._replace(polished=None))), strict=True):
        a, b = np.asarray(a), np.asarray(b)
        if np.issubdtype(a.dtype, np.floating):
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-9 * (1 + np.max(np.abs(b))))
        else:
            np.testing.assert_array_equal(a, b)
    assert float(jnp.max(jnp.abs(C @ whole[0]) - half)) <= 1e-9  # the bounds hold
