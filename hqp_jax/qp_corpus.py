"""Reproducible corpus of cascade-shaped QPs for solver tests and benchmarks (numpy + C MuJoCo).

Every problem is a dict ``{P, q, A, l, u, kind}`` in the canonical form of :mod:`hqp_jax.qp`
(``min 1/2 x'Px + q'x  s.t.  l <= A x <= u``; +-inf for missing bounds). Robot-shaped kinds
come from random joint states of ``models/dual_arm.xml`` (15 DoF, two 6-D end-effector tasks):

* ``rhqp_level1``: x = (tau*, w) in R^(15+12); rows ``J M^-1 tau* - w = b`` (12 equalities,
  ``b = xdd_d - Jdot qd``), torque box ``tau_lo - h <= tau* <= tau_hi - h``, joint-acceleration
  rows ``qdd_lo <= M^-1 tau* <= qdd_hi``, slack box; cost ``1/2 |w|^2 + reg/2 |tau*|^2``.
* ``rhqp_level2``: x = (tau*, w) in R^(15+15); the 12 level-1 task rows pinned at values achieved
  by a feasible (often bound-saturated) level-1 torque, plus a 15-row joint-damping task.
* ``hqp_level1`` / ``hqp_level2``: x = (qdd, tau, w) in R^(30 + m_k) with dynamics rows
  ``M qdd - tau = -h``; level 2 pins the level-1 task rows.
* ``regularization``: ``min |tau|^2`` (+ tiny ``|qdd|^2``) over (qdd, tau) with the level-1
  task rows pinned, or over tau* (rhqp form) with ``|tau* + h|^2``.
* ``degenerate``: rank-deficient task rows (duplicated / combined rows) and strongly shrunk
  torque limits so that many bounds are active.
* ``random``: general convex QPs with mixed equality / inequality / one-sided / free rows.
* ``infeasible`` and ``unbounded``: known primal-infeasible / dual-infeasible problems (for the
  certificate tests; not part of the default accuracy corpus unless requested).

Units follow the model: torques [N m | N], accelerations [rad/s^2 | m/s^2].
"""

from __future__ import annotations

import pathlib

import numpy as np

MODEL_PATH = pathlib.Path(__file__).resolve().parent.parent / "models" / "dual_arm.xml"

FEASIBLE_KINDS = (
    "rhqp_level1",
    "rhqp_level2",
    "hqp_level1",
    "hqp_level2",
    "regularization",
    "degenerate",
    "random",
)
INFEASIBLE_KINDS = ("infeasible", "unbounded")
# Relative share of each feasible kind in the default mix.
_WEIGHTS = {
    "rhqp_level1": 3,
    "rhqp_level2": 2,
    "hqp_level1": 2,
    "hqp_level2": 1,
    "regularization": 1,
    "degenerate": 1,
    "random": 2,
}


class _Robot:
    """C-MuJoCo sampler of (M, h, J, Jdot qd, limits) at random joint states."""

    def __init__(self):
        import mujoco

        self.mj = mujoco
        self.m = mujoco.MjModel.from_xml_path(str(MODEL_PATH))
        self.d = mujoco.MjData(self.m)
        self.sites = [
            mujoco.mj_name2id(self.m, mujoco.mjtObj.mjOBJ_SITE, s) for s in ("left_ee", "right_ee")
        ]
        self.nv = self.m.nv
        self.tau_lim = self.m.actuator_ctrlrange[:, 1].copy()

    def sample(self, rng: np.random.Generator):
        mj, m, d = self.mj, self.m, self.d
        lo, hi = m.jnt_range[:, 0], m.jnt_range[:, 1]
        d.qpos[:] = lo + (hi - lo) * rng.uniform(0.1, 0.9, m.nq)
        d.qvel[:] = rng.normal(0.0, 0.5, m.nv)
        mj.mj_forward(m, d)
        M = np.zeros((m.nv, m.nv))
        mj.mj_fullM(m, d, M)
        h = d.qfrc_bias.copy()
        J, Jdqd = [], []
        for s in self.sites:
            jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
            mj.mj_jacSite(m, d, jp, jr, s)
            dp, dr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
            body = m.site_bodyid[s]
            mj.mj_jacDot(m, d, dp, dr, d.site_xpos[s], body)
            J.append(np.vstack([jp, jr]))
            Jdqd.append(np.concatenate([dp @ d.qvel, dr @ d.qvel]))
        return M, h, np.vstack(J), np.concatenate(Jdqd), d.qvel.copy()


def _limits(rob: _Robot, rng, h, shrink: float):
    """Torque limits (applied torque), widened so that tau = h (qdd = 0) stays feasible."""
    lim = rob.tau_lim * shrink
    margin = 0.05 * rob.tau_lim
    tau_hi = np.maximum(lim, h + margin)
    tau_lo = np.minimum(-lim, h - margin)
    qdd_lim = rng.choice([5.0, 20.0, 100.0]) * np.ones(rob.nv)
    return tau_lo, tau_hi, qdd_lim


def _stack(blocks):
    A = np.vstack([b[0] for b in blocks])
    lo = np.concatenate([b[1] for b in blocks])
    hi = np.concatenate([b[2] for b in blocks])
    return A, lo, hi


def _task_rhs(rng, J, Jdqd, scale):
    return rng.normal(0.0, scale, J.shape[0]) - Jdqd


def _rhqp(rob, rng, level: int, degenerate: bool = False):
    M, h, J, Jdqd, qd = rob.sample(rng)
    nv = rob.nv
    if degenerate:
        # Rank-deficient task: the right arm's rows replaced by combinations of the left's.
        J = J.copy()
        J[6:9] = J[0:3]
        J[9:12] = 0.5 * (J[3:6] + J[0:3])
        Jdqd = Jdqd.copy()
        Jdqd[6:12] = 0.0
    shrink = rng.choice([0.02, 0.05]) if degenerate else rng.choice([1.0, 0.3, 0.1])
    tau_lo, tau_hi, qdd_lim = _limits(rob, rng, h, shrink)
    Minv = np.linalg.inv(M)
    JMi = J @ Minv
    reg = rng.choice([1e-4, 1e-6])
    b1 = _task_rhs(rng, J, Jdqd, rng.choice([1.0, 10.0, 50.0]))
    wmax = rng.choice([np.inf, 1e3])
    if level == 1:
        mk = 12
        task = (np.hstack([JMi, -np.eye(mk)]), b1, b1)
        P = np.diag(np.concatenate([reg * np.ones(nv), np.ones(mk)]))
        pinned = []
    else:
        mk = nv
        # Level-1 torque: least squares, saturated into the box (degenerate hand-over).
        ts = np.linalg.lstsq(JMi, b1, rcond=None)[0]
        ts = np.clip(ts, tau_lo - h, tau_hi - h)
        qdd_lim = np.maximum(qdd_lim, 1.01 * np.abs(Minv @ ts))
        a1 = JMi @ ts
        pinned = [(np.hstack([JMi, np.zeros((12, mk))]), a1, a1)]
        kd = rng.uniform(1.0, 20.0)
        qdd_d = -kd * qd
        task = (np.hstack([Minv, -np.eye(mk)]), qdd_d, qdd_d)
        P = np.diag(np.concatenate([reg * np.ones(nv), np.ones(mk)]))
    Z = np.zeros((nv, mk))
    blocks = pinned + [
        task,
        (np.hstack([np.eye(nv), Z]), tau_lo - h, tau_hi - h),
        (np.hstack([Minv, Z]), -qdd_lim, qdd_lim),
        (np.hstack([np.zeros((mk, nv)), np.eye(mk)]), -wmax * np.ones(mk), wmax * np.ones(mk)),
    ]
    A, lo, hi = _stack(blocks)
    return P, np.zeros(P.shape[0]), A, lo, hi


def _hqp(rob, rng, level: int):
    M, h, J, Jdqd, qd = rob.sample(rng)
    nv = rob.nv
    tau_lo, tau_hi, qdd_lim = _limits(rob, rng, h, rng.choice([1.0, 0.3, 0.1]))
    reg = rng.choice([1e-4, 1e-6])
    b1 = _task_rhs(rng, J, Jdqd, rng.choice([1.0, 10.0, 50.0]))
    if level == 1:
        mk, Jk, bk = 12, J, b1
        pinned = []
    else:
        mk = nv
        Minv = np.linalg.inv(M)
        ts = np.clip(np.linalg.lstsq(J @ Minv, b1 + J @ Minv @ h, rcond=None)[0], tau_lo, tau_hi)
        qdd1 = Minv @ (ts - h)
        qdd_lim = np.maximum(qdd_lim, 1.01 * np.abs(qdd1))
        a1 = J @ qdd1
        Jk, bk = np.eye(nv), -rng.uniform(1.0, 20.0) * qd
        pinned = [(np.hstack([J, np.zeros((12, nv + mk))]), a1, a1)]
    n = 2 * nv + mk
    I, Z = np.eye(nv), np.zeros((nv, mk))
    blocks = pinned + [
        (np.hstack([M, -I, Z]), -h, -h),
        (np.hstack([Jk, np.zeros((mk, nv)), -np.eye(mk)]), bk, bk),
        (np.hstack([np.zeros((nv, nv)), I, Z]), tau_lo, tau_hi),
        (np.hstack([I, np.zeros((nv, nv)), Z]), -qdd_lim, qdd_lim),
    ]
    A, lo, hi = _stack(blocks)
    P = np.diag(np.concatenate([reg * np.ones(2 * nv), np.ones(mk)]))
    return P, np.zeros(n), A, lo, hi


def _regularization(rob, rng):
    M, h, J, Jdqd, qd = rob.sample(rng)
    nv = rob.nv
    tau_lo, tau_hi, qdd_lim = _limits(rob, rng, h, rng.choice([1.0, 0.3, 0.1]))
    Minv = np.linalg.inv(M)
    b1 = _task_rhs(rng, J, Jdqd, rng.choice([1.0, 10.0, 50.0]))
    ts = np.clip(np.linalg.lstsq(J @ Minv, b1, rcond=None)[0], tau_lo - h, tau_hi - h)
    qdd_lim = np.maximum(qdd_lim, 1.01 * np.abs(Minv @ ts))
    a1 = J @ Minv @ ts
    if rng.uniform() < 0.5:  # rhqp form: x = tau*, cost |tau* + h|^2
        A, lo, hi = _stack(
            [
                (J @ Minv, a1, a1),
                (np.eye(nv), tau_lo - h, tau_hi - h),
                (Minv, -qdd_lim, qdd_lim),
            ]
        )
        return np.eye(nv), h.copy(), A, lo, hi
    I = np.eye(nv)  # hqp form: x = (qdd, tau)
    A, lo, hi = _stack(
        [
            (np.hstack([M, -I]), -h, -h),
            (np.hstack([J, np.zeros((12, nv))]), a1, a1),
            (np.hstack([np.zeros((nv, nv)), I]), tau_lo, tau_hi),
            (np.hstack([I, np.zeros((nv, nv))]), -qdd_lim, qdd_lim),
        ]
    )
    P = np.diag(np.concatenate([1e-6 * np.ones(nv), np.ones(nv)]))
    return P, np.zeros(2 * nv), A, lo, hi


def _random(rng):
    n = int(rng.integers(27, 46))
    m = int(rng.integers(n, 2 * n + 1))
    r = int(rng.integers(n // 2, n + 1))
    B = rng.normal(size=(n, r))
    P = B @ B.T / r + 1e-3 * np.eye(n)
    q = rng.normal(size=n)
    A = rng.normal(size=(m, n)) * rng.choice([0.1, 1.0, 10.0], size=(m, 1))
    x0 = rng.normal(size=n)
    Ax0 = A @ x0
    kind = rng.choice(4, size=m, p=[0.15, 0.55, 0.2, 0.1])  # eq, box, one-sided, free
    width = rng.uniform(0.0, 1.0, m) * np.abs(Ax0).mean()
    lo = Ax0 - width
    hi = Ax0 + rng.uniform(0.0, 1.0, m) * np.abs(Ax0).mean()
    lo[kind == 0] = hi[kind == 0] = Ax0[kind == 0]
    side = rng.uniform(size=m) < 0.5
    lo[(kind == 2) & side] = -np.inf
    hi[(kind == 2) & ~side] = np.inf
    lo[kind == 3], hi[kind == 3] = -np.inf, np.inf
    return P, q, A, lo, hi


def _infeasible(rng):
    P, q, A, lo, hi = _random(rng)
    # Two copies of one row with disjoint intervals: no x satisfies both.
    a = A[0]
    v = rng.normal()
    A = np.vstack([A, a, a])
    lo = np.concatenate([lo, [v + 1.0, -np.inf]])
    hi = np.concatenate([hi, [np.inf, v - 1.0]])
    return P, q, A, lo, hi


def _unbounded(rng):
    n = int(rng.integers(27, 46))
    m = int(rng.integers(n // 2, n))
    B = rng.normal(size=(n, n - 2))
    P = B @ B.T / n  # rank n - 2
    # A direction d in null(P) with A d = 0 on two-sided rows and q'd < 0: unbounded below.
    U, _, _ = np.linalg.svd(B)
    d = U[:, -1]
    A = rng.normal(size=(m, n))
    A -= np.outer(A @ d, d)
    q = rng.normal(size=n) - 5.0 * d
    x0 = rng.normal(size=n)
    lo, hi = A @ x0 - 1.0, A @ x0 + 1.0
    return P, q, A, lo, hi


def make_problem(kind: str, rng: np.random.Generator, robot: _Robot | None = None) -> dict:
    """One problem of ``kind`` (see the module docstring) drawn with ``rng``."""
    if kind in ("random", "infeasible", "unbounded"):
        P, q, A, lo, hi = {"random": _random, "infeasible": _infeasible, "unbounded": _unbounded}[
            kind
        ](rng)
    else:
        robot = robot or _Robot()
        if kind == "rhqp_level1":
            P, q, A, lo, hi = _rhqp(robot, rng, 1)
        elif kind == "rhqp_level2":
            P, q, A, lo, hi = _rhqp(robot, rng, 2)
        elif kind == "degenerate":
            P, q, A, lo, hi = _rhqp(robot, rng, int(rng.integers(1, 3)), degenerate=True)
        elif kind == "hqp_level1":
            P, q, A, lo, hi = _hqp(robot, rng, 1)
        elif kind == "hqp_level2":
            P, q, A, lo, hi = _hqp(robot, rng, 2)
        elif kind == "regularization":
            P, q, A, lo, hi = _regularization(robot, rng)
        else:
            raise ValueError(
                f"unknown QP kind {kind!r}; known: {FEASIBLE_KINDS + INFEASIBLE_KINDS}"
            )
    return dict(P=P, q=q, A=A, l=lo, u=hi, kind=kind)


def make_corpus(
    n_problems: int = 500, seed: int = 0, kinds: tuple[str, ...] = FEASIBLE_KINDS
) -> list[dict]:
    """A reproducible list of ``n_problems`` QPs, kinds mixed by fixed weights (round robin).

    Args:
        n_problems: number of problems.
        seed: numpy seed (same seed, same corpus).
        kinds: kinds to draw from (``FEASIBLE_KINDS`` by default; add ``INFEASIBLE_KINDS`` for
            the certificate tests).

    Returns:
        list of dicts with float64 numpy ``P, q, A, l, u`` and the ``kind`` string.
    """
    for k in kinds:
        if k not in FEASIBLE_KINDS + INFEASIBLE_KINDS:
            raise ValueError(f"unknown QP kind {k!r}; known: {FEASIBLE_KINDS + INFEASIBLE_KINDS}")
    rng = np.random.default_rng(seed)
    robot = _Robot() if any(k not in ("random",) + INFEASIBLE_KINDS for k in kinds) else None
    cycle = [k for k in kinds for _ in range(_WEIGHTS.get(k, 1))]
    return [make_problem(cycle[i % len(cycle)], rng, robot) for i in range(n_problems)]


def group_by_shape(corpus: list[dict]) -> dict[tuple[int, int], list[int]]:
    """Indices of the corpus grouped by ``(n, m)`` (for one ``vmap`` per shape)."""
    groups: dict[tuple[int, int], list[int]] = {}
    for i, p in enumerate(corpus):
        groups.setdefault(p["A"].shape, []).append(i)
    return {(m_n[1], m_n[0]): idx for m_n, idx in groups.items()}


def pad(problem: dict, n: int, m: int) -> dict:
    """Pad a problem to (n, m) without changing its solution (padded x: P = 1, free rows)."""
    P, q, A, lo, hi = (problem[k] for k in ("P", "q", "A", "l", "u"))
    n0, m0 = q.shape[0], lo.shape[0]
    Pp = np.eye(n)
    Pp[:n0, :n0] = P
    qp = np.zeros(n)
    qp[:n0] = q
    Ap = np.zeros((m, n))
    Ap[:m0, :n0] = A
    lp = np.full(m, -np.inf)
    up = np.full(m, np.inf)
    lp[:m0], up[:m0] = lo, hi
    return dict(P=Pp, q=qp, A=Ap, l=lp, u=up, kind=problem["kind"])
