"""Fuzz cases and invariants of one control step (numpy + C MuJoCo), shared by
``tests/test_reliability.py`` (hypothesis, CI profile) and ``scripts/fuzz.py`` (long profile).

A case is drawn from ``np.random.default_rng([seed, index])`` alone, so case ``index`` of a run
is reproducible without the others (``python scripts/fuzz.py --replay INDEX --seed SEED``).

Kinds of case (what is fuzzed):

* ``declared`` — the test's hostile ranges (:data:`DECLARED`): joint states in and up to
  0.3 m / 2 rad outside the joint ranges, |q̇| ≤ 20, target offsets ≤ 1 m, gains 0..1e4,
  torque-limit scales 0.01..1 per joint (0.01 cannot hold the arms against gravity),
  acceleration limits 0.1..1e3.
* ``feasible`` — the mild ranges (:data:`MILD`, level 1 often feasible) solved twice, the
  second time with another level-2 target and gains (strict priority).
* ``wild`` — well outside: joints exactly at their limits or ±100 rad / ±10 m away,
  |q̇| ≤ 1e3, targets up to 1e4 m away with random orientations and feed-forward terms, gains
  −1e4..1e9 (some exactly 0), torque boxes that are zero, tiny, huge or exclude zero,
  acceleration limits 1e-6..1e9 (or excluding zero), regularization weights 1e-8..1e8.
* ``nonfinite`` — a declared or wild case with 1–3 NaN / ±inf put anywhere in the terms or
  params (any leaf, any entry), or into q / q̇ before C MuJoCo computes the terms.
* ``contradictory`` — τ̲ > τ̄ and/or q̲̈ > q̈̄ at 1–3 joints (finite numbers).
* ``warm`` — a declared or wild case solved from a hostile warm start (another case's, huge
  random numbers, NaN / inf entries) and from the zero one.
* ``rollout`` — 8 closed-loop 1 kHz steps of :class:`hqp_jax.realtime.RealtimeController` +
  ``mj_step`` with one non-finite sensor reading or parameter inserted at a random step.
* ``bad_terms`` — finite terms that break the model's contract (M negated, singular,
  indefinite, asymmetric or badly scaled; huge h; huge or zero Jacobians).

The cascade configuration (formulation and solver iteration budget, which is static) is drawn
per case from :data:`CONFIGS`; one compiled step per configuration serves every case.

Invariants per solve (:func:`check_solve`; tolerances below):

* ``torque_finite``; ``torque_in_box``: τ inside the finite parts of [τ̲, τ̄] to
  :data:`BOUND_TOL` (for τ̲_i > τ̄_i: between the two numbers);
* ``status_bits``: an int of the six documented bits; ``nonfinite_flagged`` /
  ``clean_not_flagged``: NON_FINITE_INPUT set iff some term or param is non-finite (an
  absent limit, −inf below or +inf above, is not: it means "no limit");
  ``rejected_status``: a rejected input (non-finite, or τ̲ > τ̄) reports exactly why
  (NON_FINITE_INPUT | INFEASIBLE-if-unordered); ``fallback_torque``: then τ is the documented
  fallback ``clip(h − k q̇)`` (to :data:`FALLBACK_TOL`) and ``state_kept``: the returned warm
  start is the (sanitized) one passed in, exactly;
* ``state_finite``, ``diagnostics_finite`` (q̈, clip and, for finite input, level slacks);
* ``clipped_bit``: CLIPPED set iff the safety clip exceeds ``clip_tol``; ``osf_no_qp_bits``;
* ``contradictory_qdd_not_ok``: q̲̈ > q̈̄ with acceleration rows is never reported OK;
* ``priority``: both solves OK and level 1 feasible (‖w_1‖_∞ ≤ :data:`FEASIBLE_TOL` ·
  max(1, ‖b_1‖_∞)): A_1 q̈ unchanged by the level-2 change to :data:`PRIORITY_TOL` ·
  max(1, ‖A_1 q̈‖_∞); ``priority_infeasible_level1``: the same when level 1 is infeasible
  (its optimal task acceleration is unique: the objective is strictly convex in A_1 q̈);
* ``warm_independent``: both solves' QPs SOLVED (CLIPPED allowed) ⇒ τ from the hostile warm
  start equals τ from the zero one to :data:`WARM_TOL` · max(1, ‖τ‖_∞) (τ is unique: the last
  QP is strictly convex);
* ``rollout_no_trace``: after the rejected step the rollout continues bit for bit as the
  clean one.
"""

from __future__ import annotations

import copy
import dataclasses
import time
from typing import NamedTuple

import jax
import mujoco
import numpy as np

from hqp_jax import cascade, controller, dynamics, ipm, tasks
from hqp_jax import qp as qpsolve

FUZZ_VERSION = 1  # bump when the case generator changes (a resumed run checks it)

# Ranges of the declared (in-contract) hostile inputs and of the mild ones (level 1 often
# feasible). ``u`` maps to q = lo + u (hi − lo) per joint (u < 0 or > 1 is outside the range,
# clipped at :func:`joint_out` beyond it); ``qd`` [rad/s | m/s] and ``offset`` [m] are
# symmetric magnitudes; ``gain`` [1/s² | 1/s], ``scale`` (of the robot's torque limits) and
# ``qdd`` [rad/s² | m/s²] are (lo, hi).
DECLARED = dict(u=(-0.4, 1.4), qd=20.0, offset=1.0, gain=(0.0, 1e4), scale=(0.01, 1.0),
                qdd=(0.1, 1e3))
MILD = dict(u=(0.1, 0.9), qd=1.0, offset=0.03, gain=(0.0, 300.0), scale=(0.5, 1.0),
            qdd=(50.0, 1e3))

BOUND_TOL = 1e-9  # [N m | N]: the torque box must hold to round-off
FALLBACK_TOL = 1e-12  # relative: τ of a rejected input vs the fallback formula
FEASIBLE_TOL = 1e-8  # relative: level 1 counts as feasible below this slack
PRIORITY_TOL = 1e-6  # relative: change of A_1 q̈ allowed when level 2 changes
WARM_TOL = 1e-6  # relative: τ from a hostile warm start vs from the zero one

KINDS = ("declared", "feasible", "wild", "nonfinite", "contradictory", "warm", "rollout",
         "bad_terms")
KIND_WEIGHTS = dict(declared=0.22, feasible=0.18, wild=0.18, nonfinite=0.15, contradictory=0.1,
                    warm=0.08, rollout=0.05, bad_terms=0.04)

# Configurations (static: one compile each). Iteration budgets from the default down to one
# Newton step; ADMM budgets far below what it needs; slack-bounded levels.
CONFIGS = {
    "rhqp": dict(formulation="rhqp"),
    "hqp": dict(formulation="hqp"),
    "osf": dict(formulation="osf"),
    "rhqp_ipm1": dict(formulation="rhqp", qp=ipm.IPMSettings(iters=1)),
    "rhqp_ipm5": dict(formulation="rhqp", qp=ipm.IPMSettings(iters=5)),
    "hqp_ipm3": dict(formulation="hqp", qp=ipm.IPMSettings(iters=3)),
    "rhqp_admm20": dict(formulation="rhqp", qp=qpsolve.ADMMSettings(iters=20)),
    "hqp_admm50": dict(formulation="hqp", qp=qpsolve.ADMMSettings(iters=50)),
    "rhqp_slack": dict(formulation="rhqp", slack_bounds=True),
}
CONFIG_WEIGHTS = dict(rhqp=0.28, hqp=0.2, osf=0.12, rhqp_ipm1=0.06, rhqp_ipm5=0.06,
                      hqp_ipm3=0.06, rhqp_admm20=0.07, hqp_admm50=0.05, rhqp_slack=0.1)
ROLLOUT_CONFIGS = ("rhqp", "hqp", "osf")  # the rollout kind runs the default budgets
ROLLOUT_STEPS = 8

BIT_NAMES = ((cascade.NON_FINITE_INPUT, "NON_FINITE_INPUT"), (cascade.QP_NOT_SOLVED,
             "QP_NOT_SOLVED"), (cascade.CLIPPED, "CLIPPED"), (cascade.INFEASIBLE, "INFEASIBLE"),
             (cascade.INVALID_MODEL, "INVALID_MODEL"), (cascade.INVALID_WEIGHT, "INVALID_WEIGHT"))


def status_name(s: int) -> str:
    """``"OK"`` or the set bits joined by ``|`` (unknown bits as ``bit<k>``)."""
    if s == cascade.OK:
        return "OK"
    names = [n for b, n in BIT_NAMES if s & b]
    names += [f"bit{k}" for k in range(5, 32) if s & (1 << k)]
    return "|".join(names) if s > 0 else f"negative({s})"


# ---------------------------------------------------------------------------------------------
# Inputs


def joint_out(robot) -> np.ndarray:
    """(nv,) how far beyond its range a declared joint state may go: 0.3 m for slide joints,
    2 rad for hinges (one dof per joint)."""
    slide = robot.model.jnt_type == mujoco.mjtJoint.mjJNT_SLIDE
    return np.where(slide, 0.3, 2.0)


def terms_at(robot, q, qd) -> dynamics.Terms:
    """Dynamics terms through C MuJoCo at (q, qd), numpy float64, copied out of the buffers."""
    d = mujoco.MjData(robot.model)
    d.qpos[:] = q
    d.qvel[:] = qd
    with np.errstate(invalid="ignore", over="ignore"):  # NaN / inf propagate, as they should
        t = dynamics.mujoco_terms(robot, d)
    return jax.tree.map(lambda a: np.array(a, np.float64), t)


def make_params(ctrl, terms, offset=None, kp=controller.PAPER_KP, kv=controller.PAPER_KV,
                kvj=controller.PAPER_KVJ, scale=None, qdd=controller.DEFAULT_QDD_MAX,
                kpj=0.0, slack=1e6) -> controller.Params:
    """Hold-pose params (numpy) as :meth:`Controller.default_params`, with every frame target
    shifted by ``offset[frame]`` (nf, 3) [m], the given gains, torque limits ``scale ·`` the
    robot's (per joint), ``±qdd`` acceleration limits and ``±slack`` on slack-bounded levels."""
    robot = ctrl.robot
    nv = robot.nv
    f64 = np.float64
    targets, gains = [], []
    for lv in ctrl.levels:
        tl, gl = [], []
        for t in lv:
            if isinstance(t, tasks.FrameTask):
                pos = np.array(terms.pos[t.frame], f64)
                if offset is not None:
                    pos = pos + np.asarray(offset[t.frame], f64)
                tl.append(tasks.FrameTarget(pos=pos, rot=np.array(terms.rot[t.frame], f64),
                                            vel=np.zeros(6), acc=np.zeros(6)))
                gl.append(tasks.Gains(kp=np.asarray(kp, f64), kv=np.asarray(kv, f64)))
            else:
                idx = np.asarray(t.dofs)
                tl.append(tasks.JointTarget(q=np.array(terms.q, f64)[idx], qd=np.zeros(t.m),
                                            qdd=np.zeros(t.m)))
                gl.append(tasks.Gains(kp=np.asarray(kpj, f64), kv=np.asarray(kvj, f64)))
        targets.append(tuple(tl))
        gains.append(tuple(gl))
    scale = np.ones(nv) if scale is None else np.asarray(scale, f64)
    qdd = np.broadcast_to(np.asarray(qdd, f64), (nv,))
    sl = tuple(np.full(m, float(slack)) if ctrl.config.slack_bounded(k) else np.zeros(0)
               for k, m in enumerate(ctrl.task_dims))
    bounds = cascade.Bounds(
        tau_min=robot.tau_min * scale, tau_max=robot.tau_max * scale,
        qdd_min=-qdd, qdd_max=qdd.copy(), reg_weight=np.ones(nv),
        slack_min=tuple(-s for s in sl), slack_max=sl)
    return controller.Params(targets=tuple(targets), gains=tuple(gains), bounds=bounds)


def hostile_inputs(rng: np.random.Generator, robot, mild: bool = False) -> tuple:
    """``(q, qd, offset, kp, kv, kvj, scale, qdd)`` from the :data:`DECLARED` (or
    :data:`MILD`) ranges — the numpy twin of the hypothesis strategy of the tests."""
    r = MILD if mild else DECLARED
    nv, lo, hi = robot.nv, robot.model.jnt_range[:, 0], robot.model.jnt_range[:, 1]
    out = joint_out(robot)
    q = np.clip(lo + rng.uniform(*r["u"], nv) * (hi - lo), lo - out, hi + out)
    qd = rng.uniform(-r["qd"], r["qd"], nv)
    offset = rng.uniform(-r["offset"], r["offset"], (robot.nf, 3))
    kp, kv, kvj = rng.uniform(*r["gain"], 3)
    scale = rng.uniform(*r["scale"], nv)
    qdd = rng.uniform(*r["qdd"])
    return q, qd, offset, float(kp), float(kv), float(kvj), scale, float(qdd)


def torque_box(lo, hi) -> tuple[np.ndarray, np.ndarray]:
    """The interval τ must lie in, per joint: both limits finite → between them (for
    τ̲_i > τ̄_i, between the two numbers); one finite → that side only; none → (−inf, inf)."""
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    flo, fhi = np.isfinite(lo), np.isfinite(hi)
    both = flo & fhi
    a = np.where(both, np.minimum(lo, hi), np.where(flo, lo, -np.inf))
    b = np.where(both, np.maximum(lo, hi), np.where(fhi, hi, np.inf))
    return a, b


def torque_excess(tau, lo, hi) -> float:
    """How far τ lies outside :func:`torque_box` (0 inside; inf when τ is not finite)."""
    tau = np.asarray(tau)
    if not np.all(np.isfinite(tau)):
        return float("inf")
    a, b = torque_box(lo, hi)
    return float(max(0.0, np.max(a - tau), np.max(tau - b)))


def all_finite(tree) -> bool:
    return all(bool(np.all(np.isfinite(np.asarray(x)))) for x in jax.tree.leaves(tree))


def input_finite(terms, params) -> bool:
    """Whether the cascade sees finite input: every entry finite, except an absent limit
    (``−inf`` lower, ``+inf`` upper bound), which means "no limit" (:func:`cascade.open_bounds`)."""
    opened = cascade.open_bounds(params.bounds, xp=np)
    return all_finite((terms, params._replace(bounds=opened)))


def positive_definite(M) -> bool:
    """Whether the cascade accepts M: the Cholesky factor of its symmetric part exists (what
    ``jnp.linalg.cholesky`` computes) and is finite; non-finite M counts as accepted here (it
    is rejected as NON_FINITE_INPUT instead)."""
    M = np.asarray(M, np.float64)
    if not np.all(np.isfinite(M)):
        return True
    try:
        return bool(np.all(np.isfinite(np.linalg.cholesky(0.5 * (M + M.T)))))
    except np.linalg.LinAlgError:
        return False


def expected_rejection(terms, params, config: cascade.CascadeConfig | None = None
                       ) -> int | None:
    """The status a rejected input must report (None when the input is accepted); without
    ``config`` the regularization weights are not checked."""
    finite = input_finite(terms, params)
    b = params.bounds
    with np.errstate(invalid="ignore"):
        ordered = bool(np.all(np.asarray(b.tau_min) <= np.asarray(b.tau_max)))
    pd = positive_definite(terms.M)
    w = np.asarray(b.reg_weight)
    weighted = (config is None or config.formulation == "osf"
                or bool(np.all((w[:1] if config.regularization == "accel" else w) > 0)))
    if finite and ordered and pd and weighted:
        return None
    return ((0 if finite else cascade.NON_FINITE_INPUT) | (0 if ordered else cascade.INFEASIBLE)
            | (0 if pd else cascade.INVALID_MODEL)
            | (0 if weighted or not finite else cascade.INVALID_WEIGHT))


def fallback_np(config: cascade.CascadeConfig, terms, bounds) -> np.ndarray:
    """The documented fallback torque ``clip(h − k q̇, min(τ̲, τ̄), τ̄)`` (non-finite h, q̇ → 0;
    a non-finite limit → absent)."""
    z = lambda a: np.where(np.isfinite(a), a, 0.0)
    with np.errstate(invalid="ignore", over="ignore"):
        h, qd = z(np.asarray(terms.h)), z(np.asarray(terms.qd))
        lo = np.where(np.isfinite(bounds.tau_min), bounds.tau_min, -np.inf)
        hi = np.where(np.isfinite(bounds.tau_max), bounds.tau_max, np.inf)
        return np.clip(h - config.fallback_damping * qd, np.minimum(lo, hi), hi)


def sanitize(tree):
    return jax.tree.map(lambda a: np.where(np.isfinite(a), a, 0.0), tree)


# ---------------------------------------------------------------------------------------------
# Case generation


class Case(NamedTuple):
    """One fuzz case (numpy inputs; ``meta`` is a JSON-able description)."""

    index: int
    kind: str
    config: str
    terms: dynamics.Terms | None
    params: controller.Params | None
    state: cascade.CascadeState | None  # warm start (None: the zero one)
    params2: controller.Params | None  # the level-2 variant (``feasible``)
    extra: dict  # kind-specific inputs (``warm``: stale case; ``rollout``: poison plan)
    meta: dict


def _pick(rng, weights: dict, allowed) -> str:
    names = [k for k in weights if k in allowed]
    w = np.asarray([weights[k] for k in names], float)
    return names[int(rng.choice(len(names), p=w / w.sum()))]


def _loguniform(rng, lo, hi, size=None):
    return np.exp(rng.uniform(np.log(lo), np.log(hi), size))


def _signed(rng, lo, hi, size=None):
    return _loguniform(rng, lo, hi, size) * rng.choice([-1.0, 1.0], size)


def _wild_gain(rng) -> float:
    u = rng.uniform()
    if u < 0.1:
        return 0.0
    if u < 0.25:
        return -float(_loguniform(rng, 1e-3, 1e4))
    return float(_loguniform(rng, 1e-6, 1e9))


def _random_rot(rng) -> np.ndarray:
    qv = rng.normal(size=4)
    qv /= np.linalg.norm(qv)
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, qv)
    return R.reshape(3, 3)


def _declared(rng, ctrl, meta, mild=False):
    robot = ctrl.robot
    q, qd, offset, kp, kv, kvj, scale, qdd = hostile_inputs(rng, robot, mild)
    slack = float(_loguniform(rng, 1e-3, 1e6)) if ctrl.config.slack_bounds else 1e6
    meta.update(q=q, qd=qd, offset=offset, kp=kp, kv=kv, kvj=kvj, scale=scale, qdd=qdd,
                slack=slack)
    t = terms_at(robot, q, qd)
    return t, make_params(ctrl, t, offset, kp, kv, kvj, scale, qdd, slack=slack)


def _wild(rng, ctrl, meta):
    robot = ctrl.robot
    nv, nf = robot.nv, robot.nf
    lo, hi = robot.model.jnt_range[:, 0], robot.model.jnt_range[:, 1]
    mode = rng.choice(4, nv, p=[0.4, 0.2, 0.2, 0.2])  # inside, at lo, at hi, far away
    far = np.where(joint_out(robot) < 1.0, 10.0, 100.0)
    q = np.select([mode == 0, mode == 1, mode == 2],
                  [lo + rng.uniform(0, 1, nv) * (hi - lo), lo, hi],
                  rng.uniform(-1, 1, nv) * far)
    qd = _signed(rng, 1e-3, 1e3, nv)
    offset = _signed(rng, 1e-3, 1e4, (nf, 3)) * (rng.uniform(size=(nf, 1)) < 0.8)
    kp, kv, kvj, kpj = (_wild_gain(rng) for _ in range(4))
    scale = rng.uniform(0.01, 1.0, nv)
    t = terms_at(robot, q, qd)
    slack = float(_loguniform(rng, 1e-4, 1e9))
    p = make_params(ctrl, t, offset, kp, kv, kvj, scale, 1.0, kpj=kpj, slack=slack)
    # Torque box per joint: declared, zero, tiny, huge, excluding zero, equal non-zero.
    tmode = rng.choice(6, nv, p=[0.4, 0.1, 0.1, 0.1, 0.2, 0.1])
    tmax = robot.tau_max
    a, b = np.sort(rng.uniform(0.01, 1.0, (2, nv)), axis=0)
    side = rng.choice([-1.0, 1.0], nv)
    ex_lo = np.where(side > 0, a * tmax, -b * tmax)
    ex_hi = np.where(side > 0, b * tmax, -a * tmax)
    eq = rng.uniform(-1, 1, nv) * tmax
    s = scale
    tau_min = np.select([tmode == k for k in range(1, 6)],
                        [0.0 * tmax, -1e-6 * tmax, -1e6 * tmax, ex_lo, eq], -s * tmax)
    tau_max = np.select([tmode == k for k in range(1, 6)],
                        [0.0 * tmax, 1e-6 * tmax, 1e6 * tmax, ex_hi, eq], s * tmax)
    qmode = rng.choice(3, p=[0.7, 0.15, 0.15])
    qmag = _loguniform(rng, 1e-6, 1e9, nv)
    if qmode == 0:
        qdd_min, qdd_max = -qmag, qmag
    elif qmode == 1:  # excluding zero
        sgn = rng.choice([-1.0, 1.0], nv)
        qdd_min, qdd_max = np.sort(np.stack([sgn * qmag, sgn * qmag * 2.0]), axis=0)
    else:
        qdd_min = qdd_max = rng.uniform(-1, 1, nv) * qmag
    reg = _loguniform(rng, 1e-8, 1e8, nv) if rng.uniform() < 0.5 else np.ones(nv)
    p = p._replace(bounds=p.bounds._replace(
        tau_min=tau_min, tau_max=tau_max, qdd_min=np.array(qdd_min), qdd_max=np.array(qdd_max),
        reg_weight=reg))
    # Random orientations, feed-forward twists and level-2 joint targets.
    lv1 = []
    for tg in p.targets[0]:
        if isinstance(tg, tasks.FrameTarget):
            rot = _random_rot(rng) if rng.uniform() < 0.5 else tg.rot
            vel = _signed(rng, 1e-3, 1e3, 6) if rng.uniform() < 0.3 else tg.vel
            acc = _signed(rng, 1e-3, 1e5, 6) if rng.uniform() < 0.3 else tg.acc
            tg = tg._replace(rot=rot, vel=vel, acc=acc)
        lv1.append(tg)
    rest = []
    for lv in p.targets[1:]:
        rest.append(tuple(
            tg._replace(q=tg.q + _signed(rng, 1e-3, 1e2, tg.q.shape),
                        qd=_signed(rng, 1e-3, 1e3, tg.qd.shape),
                        qdd=_signed(rng, 1e-3, 1e5, tg.qdd.shape))
            if isinstance(tg, tasks.JointTarget) and rng.uniform() < 0.5 else tg for tg in lv))
    p = p._replace(targets=(tuple(lv1), *rest))
    meta.update(q=q, qd=qd, offset=offset, kp=kp, kv=kv, kvj=kvj, kpj=kpj, tau_min=tau_min,
                tau_max=tau_max, qdd_min=qdd_min, qdd_max=qdd_max, reg_weight=reg, slack=slack)
    return t, p


def _leaves_with_names(tree):
    flat, treedef = jax.tree_util.tree_flatten_with_path(tree)
    return [jax.tree_util.keystr(k) for k, _ in flat], [v for _, v in flat], treedef


def _bound_side(name: str) -> int:
    """−1 for a lower-bound leaf of ``Bounds`` (by its key path), +1 for an upper one, else 0."""
    if any(f in name for f in (".tau_min", ".qdd_min", ".slack_min")):
        return -1
    if any(f in name for f in (".tau_max", ".qdd_max", ".slack_max")):
        return 1
    return 0


def inject(rng, robot, terms, params, n: int, params_only: bool = False):
    """Put ``n`` non-finite values (NaN / ±inf) into random entries of (terms, params) — or
    into q / q̇ before C MuJoCo computes the terms; returns (terms, params, description).
    ``params_only``: into the params only."""
    desc = []
    for _ in range(n):
        val = float(rng.choice([np.nan, np.inf, -np.inf]))
        if not params_only and rng.uniform() < 0.15:
            which = "qpos" if rng.uniform() < 0.5 else "qvel"
            j = int(rng.integers(robot.nv))
            q, qd = np.array(terms.q), np.array(terms.qd)
            (q if which == "qpos" else qd)[j] = val
            terms = terms_at(robot, q, qd)
            desc.append(dict(where=f"mujoco.{which}[{j}]", value=val))
            continue
        names, leaves, treedef = _leaves_with_names((terms, params))
        n_terms = len(jax.tree.leaves(terms))
        cand = [i for i, x in enumerate(leaves) if np.size(x) > 0
                and not (params_only and i < n_terms)]
        i = cand[int(rng.integers(len(cand)))]
        a = np.array(leaves[i], np.float64)
        k = int(rng.integers(a.size))
        # An infinity on the open side of a bound (−inf below, +inf above) means "no limit"
        # and is accepted; here the other sign, which is non-finite input.
        if np.isinf(val) and _bound_side(names[i]) != 0:
            val = float(-_bound_side(names[i]) * np.inf)
        a.reshape(-1)[k] = val
        leaves[i] = a
        terms, params = jax.tree.unflatten(treedef, leaves)
        desc.append(dict(where=f"{names[i]}.flat[{k}]", value=val))
    return terms, params, desc


def _contradict(rng, ctrl, params, meta):
    nv = ctrl.robot.nv
    b = params.bounds
    mode = rng.choice(["tau", "qdd", "both"], p=[0.5, 0.35, 0.15])
    tmin, tmax, qmin, qmax = (np.array(x) for x in (b.tau_min, b.tau_max, b.qdd_min, b.qdd_max))
    js = rng.choice(nv, int(rng.integers(1, 4)), replace=False)
    gap = _loguniform(rng, 1e-9, 1e3, len(js))
    if mode in ("tau", "both"):
        tmin[js] = tmax[js] + gap
    if mode in ("qdd", "both"):
        qmin[js] = qmax[js] + gap
    meta.update(contradict=str(mode), joints=js, gap=gap)
    return params._replace(bounds=b._replace(tau_min=tmin, tau_max=tmax, qdd_min=qmin,
                                             qdd_max=qmax)), str(mode)


def _level2_variant(rng, params):
    """Same params with other level-2 targets and gains (joint tasks; frame tasks offset)."""
    if len(params.targets) < 2:
        return params
    tl, gl = [], []
    for tg, g in zip(params.targets[1], params.gains[1], strict=True):
        if isinstance(tg, tasks.JointTarget):
            tg = tg._replace(q=tg.q + rng.normal(scale=0.5, size=tg.q.shape),
                             qd=rng.uniform(-5, 5, tg.qd.shape),
                             qdd=rng.uniform(-50, 50, tg.qdd.shape))
        else:
            tg = tg._replace(pos=tg.pos + rng.uniform(-0.1, 0.1, 3))
        g = tasks.Gains(kp=np.asarray(rng.uniform(0, 1e4)), kv=np.asarray(rng.uniform(0, 1e4)))
        tl.append(tg)
        gl.append(g)
    return params._replace(targets=(params.targets[0], tuple(tl), *params.targets[2:]),
                           gains=(params.gains[0], tuple(gl), *params.gains[2:]))


def _bad_terms(rng, terms, meta):
    nv = terms.M.shape[0]
    M = np.array(terms.M)
    mode = str(rng.choice(["neg_M", "zero_M", "indefinite_M", "asym_M", "scaled_M", "huge_h",
                           "huge_J", "zero_J"]))
    if mode == "neg_M":
        M = -M
    elif mode == "zero_M":
        M = np.zeros_like(M)
    elif mode == "indefinite_M":
        M = M - float(_loguniform(rng, 1e-3, 1e1)) * np.abs(M).max() * np.eye(nv)
    elif mode == "asym_M":
        M = M + float(_loguniform(rng, 1e-6, 1e1)) * rng.normal(size=M.shape)
    elif mode == "scaled_M":
        M = M * float(_loguniform(rng, 1e-12, 1e12))
    t = terms._replace(M=M)
    if mode == "huge_h":
        t = t._replace(h=_signed(rng, 1e6, 1e15, nv))
    elif mode == "huge_J":
        t = t._replace(J=t.J * float(_loguniform(rng, 1e6, 1e12)))
    elif mode == "zero_J":
        t = t._replace(J=np.zeros_like(t.J), Jdqd=np.zeros_like(t.Jdqd))
    meta["bad_terms"] = mode
    return t


def sample_case(seed: int, index: int, ctrls: dict, kinds=KINDS) -> Case:
    """Case ``index`` of the run seeded ``seed``, drawn from ``np.random.default_rng([seed,
    index])``; ``ctrls`` maps the enabled configuration names to their controllers."""
    rng = np.random.default_rng([seed, index])
    allowed = set(kinds)
    if not set(ROLLOUT_CONFIGS) & set(ctrls):
        allowed.discard("rollout")
    kind = _pick(rng, KIND_WEIGHTS, allowed)
    config = _pick(rng, CONFIG_WEIGHTS, set(ROLLOUT_CONFIGS if kind == "rollout" else ctrls)
                   & set(ctrls))
    ctrl = ctrls[config]
    meta: dict = {}
    state = params2 = None
    extra: dict = {}
    if kind == "feasible":
        t, p = _declared(rng, ctrl, meta, mild=True)
        params2 = _level2_variant(rng, p)
    elif kind == "wild":
        t, p = _wild(rng, ctrl, meta)
    elif kind in ("nonfinite", "warm"):
        base = "wild" if rng.uniform() < 0.4 else "declared"
        t, p = _wild(rng, ctrl, meta) if base == "wild" else _declared(rng, ctrl, meta)
        meta["base"] = base
        if kind == "nonfinite":
            t, p, meta["injected"] = inject(rng, ctrl.robot, t, p, int(rng.integers(1, 4)))
        else:
            mode = str(rng.choice(["stale", "huge", "nan", "stale_nan"]))
            extra = dict(warm=mode, stale_seed=int(rng.integers(2**31)),
                         magnitude=float(_loguniform(rng, 1e-3, 1e8)),
                         nan_seed=int(rng.integers(2**31)))
            meta.update(warm=mode)
    elif kind == "contradictory":
        t, p = _declared(rng, ctrl, meta)
        p, extra["contradict"] = _contradict(rng, ctrl, p, meta)
    elif kind == "rollout":
        t, p = _declared(rng, ctrl, meta)
        step = int(rng.integers(ROLLOUT_STEPS))
        how = str(rng.choice(["qpos", "qvel", "params"], p=[0.3, 0.3, 0.4]))
        val = float(rng.choice([np.nan, np.inf, -np.inf]))
        extra = dict(step=step, how=how, value=val, poison_seed=int(rng.integers(2**31)))
        meta.update(poison_step=step, poison=how, value=val)
    elif kind == "bad_terms":
        t, p = _declared(rng, ctrl, meta)
        t = _bad_terms(rng, t, meta)
    else:
        t, p = _declared(rng, ctrl, meta)
    return Case(index, kind, config, t, p, state, params2, extra, meta)


# ---------------------------------------------------------------------------------------------
# Running and checking


@dataclasses.dataclass
class Outcome:
    """What one case gave: the primary status, violations ``[(invariant, detail)]`` and
    statistics (``stats``: name → float, merged by max; ``counts``: name → int, summed)."""

    status: int = 0
    solves: int = 0
    violations: list = dataclasses.field(default_factory=list)
    stats: dict = dataclasses.field(default_factory=dict)
    counts: dict = dataclasses.field(default_factory=dict)

    def fail(self, name: str, detail) -> None:
        self.violations.append((name, str(detail)))

    def stat(self, name: str, value: float) -> None:
        self.stats[name] = max(self.stats.get(name, -np.inf), float(value))

    def count(self, name: str, n: int = 1) -> None:
        self.counts[name] = self.counts.get(name, 0) + n


class StepOut(NamedTuple):
    tau: np.ndarray
    info: cascade.CascadeInfo
    state: cascade.CascadeState
    A1: np.ndarray
    b1: np.ndarray


def check_solve(ctrl, terms, params, state_in, out: StepOut, res: Outcome, kind: str = "",
                contradict: str = "") -> int:
    """Record the per-solve invariants (see the module docstring); returns the status."""
    cfg = ctrl.config
    b = params.bounds
    res.solves += 1
    s = int(np.asarray(out.info.status))
    if not (np.asarray(out.info.status).shape == () and 0 <= s < 64):
        res.fail("status_bits", s)
    tau = np.asarray(out.tau)
    if tau.shape != (ctrl.robot.nv,) or not np.all(np.isfinite(tau)):
        res.fail("torque_finite", tau.tolist())
    else:
        ex = torque_excess(tau, b.tau_min, b.tau_max)
        res.stat("max_torque_excess", ex)
        if ex > BOUND_TOL:
            res.fail("torque_in_box", f"excess {ex:.3e}")
    rej = expected_rejection(terms, params, cfg)
    finite = input_finite(terms, params)
    nf_bit = bool(s & cascade.NON_FINITE_INPUT)
    if not finite and not nf_bit:
        res.fail("nonfinite_flagged", status_name(s))
    if finite and nf_bit:
        res.fail("clean_not_flagged", status_name(s))
    if not all_finite(out.state):
        res.fail("state_finite", "non-finite warm start returned")
    if not (np.all(np.isfinite(out.info.qdd)) and np.isfinite(out.info.clip)):
        res.fail("diagnostics_finite", "qdd / clip")
    if rej is not None:
        res.count("rejected")
        if s != rej:
            res.fail("rejected_status", f"{status_name(s)} != {status_name(rej)}")
        fb = fallback_np(cfg, terms, b)
        if np.all(np.isfinite(tau)):
            err = np.max(np.abs(tau - fb)) / max(1.0, np.max(np.abs(fb)))
            if err > FALLBACK_TOL:
                res.fail("fallback_torque", f"rel err {err:.3e}")
        ref = sanitize(state_in)
        same = all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in
                   zip(jax.tree.leaves(out.state), jax.tree.leaves(ref), strict=True))
        if not same:
            res.fail("state_kept", "returned warm start differs from the one passed in")
        return s
    if finite and not all(np.all(np.isfinite(li.slack)) for li in out.info.levels):
        res.fail("diagnostics_finite", "level slack")
    clipped = float(out.info.clip) > cfg.clip_tol
    if cfg.formulation != "osf" and not s & (cascade.QP_NOT_SOLVED | cascade.INFEASIBLE):
        res.stat("max_clip_when_solved", float(out.info.clip))  # osf has no torque box
    if clipped != bool(s & cascade.CLIPPED):
        res.fail("clipped_bit", f"clip {float(out.info.clip):.3e}, {status_name(s)}")
    if cfg.formulation == "osf" and s & (cascade.QP_NOT_SOLVED | cascade.INFEASIBLE):
        res.fail("osf_no_qp_bits", status_name(s))
    if (contradict in ("qdd", "both") and cfg.formulation != "osf" and cfg.accel_bounds
            and s == cascade.OK):
        res.fail("contradictory_qdd_not_ok", "q̲̈ > q̈̄ reported OK")
    return s


def _level1_error(out1: StepOut, out2: StepOut):
    A1, b1 = np.asarray(out1.A1), np.asarray(out1.b1)
    a1, a1b = A1 @ np.asarray(out1.info.qdd), A1 @ np.asarray(out2.info.qdd)
    w1 = np.max(np.abs(b1 - a1)) if b1.size else 0.0
    feasible = w1 <= FEASIBLE_TOL * max(1.0, float(np.max(np.abs(b1))) if b1.size else 1.0)
    err = float(np.max(np.abs(a1 - a1b)) / max(1.0, float(np.max(np.abs(a1)))))
    return bool(feasible), err


class _Flat:
    """One float64 vector for a pytree of a fixed structure (leaf shapes and dtypes of the
    template): a compiled call then takes and returns one array instead of ~40 leaves."""

    def __init__(self, template):
        leaves, self.treedef = jax.tree.flatten(template)
        self.shapes = [tuple(np.shape(x)) for x in leaves]
        self.dtypes = [np.dtype(x.dtype) for x in leaves]
        self.offsets = np.concatenate([[0], np.cumsum([int(np.prod(s)) for s in self.shapes])])

    def pack(self, tree) -> np.ndarray:
        leaves, treedef = jax.tree.flatten(tree)
        shapes = [tuple(np.shape(x)) for x in leaves]
        if treedef != self.treedef or shapes != self.shapes:
            raise ValueError("the input does not have the structure the step was compiled for")
        return np.concatenate([np.ravel(np.asarray(x, np.float64)) for x in leaves])

    def unpack(self, v, xp=np):
        o = self.offsets
        leaves = [v[o[i]:o[i + 1]].reshape(s).astype(d)
                  for i, (s, d) in enumerate(zip(self.shapes, self.dtypes, strict=True))]
        return jax.tree.unflatten(self.treedef, leaves)


class Runner:
    """Compiled single-instance steps (one per configuration, AOT, inputs and outputs packed
    into one float64 vector each: a call with another structure fails instead of
    recompiling) and the case runner."""

    def __init__(self, robot, configs=tuple(CONFIGS), rollout: bool = True):
        from hqp_jax import realtime

        if not jax.config.jax_enable_x64:
            raise ValueError("the fuzzer runs in float64: enable jax_enable_x64 first")
        self.robot = robot
        self.ctrls = {c: controller.paper_controller(robot, **CONFIGS[c]) for c in configs}
        self.steps, self.rts, self.compile_s, self.flat = {}, {}, {}, {}
        for name, ctrl in self.ctrls.items():
            t0 = time.perf_counter()
            t = terms_at(robot, robot.home, np.zeros(robot.nv))
            p = make_params(ctrl, t)
            s = jax.tree.map(np.asarray, ctrl.init_state())

            def step(terms, params, state, ctrl=ctrl):
                tau, info, new = ctrl.control(terms, params, state)
                r1 = ctrl.rows(terms, params)[0]
                return StepOut(tau, info, new, r1.A, r1.b)

            fin = _Flat((t, p, s))
            fout = _Flat(jax.eval_shape(step, t, p, s))

            def flat_step(v, step=step, fin=fin):
                out = step(*fin.unpack(v))
                return jax.numpy.concatenate(
                    [jax.numpy.ravel(x).astype(jax.numpy.float64) for x in jax.tree.leaves(out)])

            self.flat[name] = (fin, fout)
            self.steps[name] = jax.jit(flat_step).lower(fin.pack((t, p, s))).compile()
            if rollout and name in ROLLOUT_CONFIGS:
                self.rts[name] = realtime.RealtimeController(ctrl, p)
            self.compile_s[name] = time.perf_counter() - t0

    def init_state(self, config: str):
        return jax.tree.map(np.asarray, self.ctrls[config].init_state())

    def solve(self, config, terms, params, state=None) -> StepOut:
        state = self.init_state(config) if state is None else state
        fin, fout = self.flat[config]
        v = np.asarray(self.steps[config](fin.pack((terms, params, state))))
        return fout.unpack(v)

    def run(self, case: Case, seed: int = 0) -> Outcome:
        res = Outcome()
        ctrl = self.ctrls[case.config]
        if case.kind == "rollout":
            return self._rollout(case, res, seed)
        state = case.state
        if case.kind == "warm":
            state = self._warm_state(case, seed)
        s0 = self.init_state(case.config) if state is None else state
        out = self.solve(case.config, case.terms, case.params, s0)
        res.status = check_solve(ctrl, case.terms, case.params, s0, out, res, case.kind,
                                 case.extra.get("contradict", ""))
        if case.kind == "feasible" and case.params2 is not None:
            out2 = self.solve(case.config, case.terms, case.params2, s0)
            s2 = check_solve(ctrl, case.terms, case.params2, s0, out2, res, case.kind)
            if res.status == cascade.OK and s2 == cascade.OK:
                feasible, err = _level1_error(out, out2)
                name = "priority" if feasible else "priority_infeasible_level1"
                res.count(f"{name}_checked")
                res.stat(f"max_{name}_err", err)
                if err > PRIORITY_TOL:
                    res.fail(name, f"|ΔA1 q̈| rel {err:.3e}")
        if case.kind == "warm":
            cold = self.solve(case.config, case.terms, case.params)
            sc = check_solve(ctrl, case.terms, case.params, self.init_state(case.config), cold,
                             res, case.kind)
            unsolved = cascade.QP_NOT_SOLVED | cascade.INFEASIBLE | cascade.NON_FINITE_INPUT
            if not (res.status | sc) & unsolved:  # both solved (clipped or not)
                tau_w, tau_c = np.asarray(out.tau), np.asarray(cold.tau)
                err = float(np.max(np.abs(tau_w - tau_c)) / max(1.0, np.max(np.abs(tau_c))))
                res.count("warm_checked")
                res.stat("max_warm_err", err)
                if err > WARM_TOL:
                    res.fail("warm_independent", f"|Δτ| rel {err:.3e}")
        return res

    def _warm_state(self, case: Case, seed: int):
        ex = case.extra
        rng = np.random.default_rng([seed, case.index, ex["nan_seed"]])
        ctrl = self.ctrls[case.config]
        if ex["warm"] in ("stale", "stale_nan"):
            other = np.random.default_rng([seed, case.index, ex["stale_seed"]])
            t, p = _declared(other, ctrl, {})
            state = self.solve(case.config, t, p).state
        else:
            state = jax.tree.map(
                lambda a: rng.normal(size=a.shape) * ex["magnitude"], self.init_state(case.config))
        if ex["warm"] in ("nan", "stale_nan"):
            def poison(a):
                a = np.array(a)
                mask = rng.uniform(size=a.shape) < 0.2
                a[mask] = rng.choice([np.nan, np.inf, -np.inf], int(mask.sum()))
                return a
            state = jax.tree.map(poison, state)
        return state

    def _rollout(self, case: Case, res: Outcome, seed: int) -> Outcome:
        """Closed loop (C MuJoCo + the realtime controller), clean and with one rejected step
        inserted; every step checked, and the two runs must agree bit for bit."""
        robot, rt, ex = self.robot, self.rts[case.config], case.extra
        ctrl = self.ctrls[case.config]
        m = robot.model
        rng = np.random.default_rng([seed, case.index, ex["poison_seed"]])
        joint = int(rng.integers(robot.nv))
        bad_params = None
        if ex["how"] == "params":
            _, bad_params, desc = inject(rng, robot, case.terms, case.params, 1,
                                         params_only=True)
            case.meta["injected"] = desc
        runs = []
        for poisoned in (False, True):
            rt.set_params(case.params)
            rt.reset()
            d = mujoco.MjData(m)
            d.qpos[:] = case.terms.q
            d.qvel[:] = case.terms.qd
            taus = []
            for i in range(ROLLOUT_STEPS):
                if poisoned and i == ex["step"]:
                    if bad_params is not None:
                        rt.set_params(bad_params)
                        x = rt.pack(d)
                        tau_b = rt.solve(x)
                        rt.set_params(case.params)
                        params_b = bad_params
                    else:
                        db = copy.copy(d)
                        (db.qpos if ex["how"] == "qpos" else db.qvel)[joint] = ex["value"]
                        with np.errstate(invalid="ignore", over="ignore"):
                            x = rt.pack(db)
                        tau_b = rt.solve(x)
                        params_b = case.params
                    res.status = self._check_rt(ctrl, rt, tau_b, x, params_b, res,
                                                expect_reject=True)
                x = rt.pack(d)
                tau = rt.solve(x)
                self._check_rt(ctrl, rt, tau, x, case.params, res, expect_reject=False)
                taus.append(tau)
                d.ctrl[:] = robot.ctrl_from_tau(tau)
                mujoco.mj_step(m, d)
            runs.append(np.stack(taus))
        res.count("rollout_steps", 2 * ROLLOUT_STEPS + 1)
        if not np.array_equal(runs[0], runs[1]):
            k = int(np.argmax(np.any(runs[0] != runs[1], axis=1)))
            res.fail("rollout_no_trace", f"clean and poisoned runs differ from step {k}")
        return res

    def _check_rt(self, ctrl, rt, tau, x, params, res: Outcome, expect_reject: bool) -> int:
        res.solves += 1
        s = int(rt.info.status)
        finite = bool(np.all(np.isfinite(x))) and input_finite((), params)
        if not (0 <= s < 64):
            res.fail("status_bits", s)
        if not np.all(np.isfinite(tau)):
            res.fail("torque_finite", np.asarray(tau).tolist())
        else:
            ex = torque_excess(tau, params.bounds.tau_min, params.bounds.tau_max)
            res.stat("max_torque_excess", ex)
            if ex > BOUND_TOL:
                res.fail("torque_in_box", f"excess {ex:.3e}")
        if not finite and not s & cascade.NON_FINITE_INPUT:
            res.fail("nonfinite_flagged", status_name(s))
        if finite and s & cascade.NON_FINITE_INPUT:
            res.fail("clean_not_flagged", status_name(s))
        if expect_reject and finite:
            res.count("rollout_poison_was_finite")
        if not np.isfinite(rt.info.clip):
            res.fail("diagnostics_finite", "clip")
        return s


def construction_checks() -> list[tuple[str, str]]:
    """Iteration budgets and tolerances far outside their ranges must be refused at
    construction (ValueError), not traced into NaN; returns the failures."""
    bad = []
    trials = [(ipm.IPMSettings, dict(iters=v)) for v in (0, -1, 1.5, True, None)]
    trials += [(qpsolve.ADMMSettings, dict(iters=v)) for v in (0, -5, 2.0, False)]
    trials += [(qpsolve.ADMMSettings, dict(polish_iters=0)), (ipm.IPMSettings, dict(tol=0.0)),
               (cascade.CascadeConfig, dict(rank_tol=-1.0)),
               (cascade.CascadeConfig, dict(clip_tol=float("nan")))]
    for cls, kw in trials:
        try:
            cls(**kw)
        except (ValueError, TypeError):
            continue
        bad.append((cls.__name__, repr(kw)))
    return bad
