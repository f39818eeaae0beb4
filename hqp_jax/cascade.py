"""The HQP cascade: rHQP (paper §3), conventional HQP (paper §2) and OSF, on the same tasks.

Every priority level k supplies task rows ``A_k q̈ = b_k`` (``hqp_jax.tasks``). The cascade
returns the applied torque τ such that, lexicographically,

1. level 1 minimizes its slack ``‖w_1‖²`` with ``w_1 = b_1 − A_1 q̈`` (eqs. 3–4 / 14–15),
2. level k minimizes ``‖w_k‖²`` while every higher level keeps what it achieved (eqs. 7–8 /
   16–17),
3. a final QP picks one torque among what is left (eqs. 9–10 / 18–19),

subject to the torque box ``τ̲ ≤ τ ≤ τ̄``, the joint-acceleration box ``q̲̈ ≤ q̈ ≤ q̈̄``
(switchable) and optional slack boxes ``w̲_k ≤ w_k ≤ w̄_k``.

Formulations (same tasks, same bounds, same physical objective):

* ``"rhqp"`` — decision ``τ*`` (n) with ``q̈ = M⁻¹ τ*`` and ``τ = τ* + h`` (eqs. 13, 20). The
  torque box is on the *applied* torque, ``τ̲ − h ≤ τ* ≤ τ̄ − h``; the q̈ box is a general row
  block ``q̲̈ ≤ M⁻¹ τ* ≤ q̈̄`` (not a box on τ*, which the paper glosses over).
* ``"hqp"`` — decision ``(q̈, τ)`` (2n) with the dynamics ``M q̈ − τ = −h`` (eq. 1) as n
  equality rows of level 1; the lower levels hold them through level 1's null space, like
  every achieved task value (see :func:`_hierarchy`).
* ``"osf"`` — Khatib's operational-space formulation: recursive dynamically consistent
  null-space projection in closed form, no inequalities. Timing and accuracy baseline.

How the levels are solved (this is where we go beyond the paper; ``../shared/DESIGN.md`` §3):

* The slack is eliminated by substitution, ``w_k = b_k − G_k x`` (``G_k`` the task rows in the
  decision space), so level k minimizes ``½‖G_k x − b_k‖²``; slack boxes become rows.
* Hand-over by **null-space elimination**: the rows level k must keep — all higher task rows and
  every bound row whose multiplier was clearly non-zero at a higher level (by complementary
  slackness such a bound is active at *every* optimum of that level, so it is frozen exactly) —
  are stacked, row-normalized, and their null space ``Z`` (an orthonormal basis from ``eigh`` or
  a rank-revealing Gram–Schmidt, :mod:`hqp_jax.nullspace`; fixed shape n_x × n_x with masked
  columns) parametrizes ``x = x_{k−1} + Z z``; with Gram–Schmidt (the GPU's default) each
  level's basis continues from the previous level's row-space directions, reducing only the
  rows it adds (:func:`hqp_jax.nullspace.extend_null_basis`). The higher levels' achieved
  task values then hold by construction, to round-off, and lower levels do not face the
  degenerate feasible sets that pinned equality rows + active bounds create.
* Each reduced QP is solved by a fixed-iteration solver: by default the interior point of
  :mod:`hqp_jax.ipm` started at the higher level's solution (z = 0), behind a fast path that
  first tries the previous control step's active set (exact KKT solve + certificate); or the
  ADMM of :mod:`hqp_jax.qp` (with polish), warm-started from the previous step's solution.
* A level with nothing left to choose is not solved. Below a level whose rows have full rank
  by structure (a joint task on every dof: the paper's joint-damping level 2, whose
  ``A M⁻¹ T`` is invertible), every lower level and the final QP have an empty null space in
  exact arithmetic, so they return the higher levels' x with no computation (:func:`solve`'s
  ``full_rank``, which :class:`hqp_jax.controller.Controller` derives from its task specs).
  Elsewhere, under a named batch axis, a level that the numerical rank test finds pinned for
  every env is skipped for that step (``CascadeConfig.skip_pinned``).

Both ``hqp`` and ``rhqp`` use exactly this machinery; what differs is exactly what the paper
changes — q̈ as variables and the dynamics as equality rows (hqp) versus neither (rhqp).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from hqp_jax import batchwise, checks, ipm, kkt, nullspace, precision, triangular
from hqp_jax import qp as qpsolve
from hqp_jax.dynamics import Terms
from hqp_jax.tasks import TaskRows

FORMULATIONS = ("rhqp", "hqp", "osf")
REGULARIZATIONS = ("torque", "accel")
ADMM_IMPLS = ("auto", "xla", "kernel")

# Status bits of CascadeInfo.status (0 = all good).
OK = 0
NON_FINITE_INPUT = 1  # non-finite terms/targets/gains/bounds (an absent limit, −inf below or
# +inf above, is not: it means "no limit"): the fallback torque was returned
# (INFEASIBLE with the fallback torque: torque bounds with lower > upper were passed.)
QP_NOT_SOLVED = 2  # some level's QP did not reach tolerance (see per-level status)
CLIPPED = 4  # the safety clip changed τ by more than clip_tol
INFEASIBLE = 8  # some level's QP reported primal infeasibility, or q̲̈ > q̈̄ (contradictory)
INVALID_MODEL = 16  # M is not symmetric positive definite (Cholesky failed): fallback torque
INVALID_WEIGHT = 32  # a regularization weight is not > 0 (the last QP is not convex): fallback
# A cascade solve whose own torque came out non-finite from accepted input (never seen; a guard)
# returns the fallback torque with QP_NOT_SOLVED.

# An absent limit (``τ̲ = −inf``, ``τ̄ = +inf``, the same for q̈ and the slacks) enters the QPs
# as ``∓OPEN_BOUND``: past the solvers' "no bound" threshold (qp.INF_BOUND = 1e20) even after
# the shift by h or b_k, and finite in float32 too.
OPEN_BOUND = 1e30


@dataclasses.dataclass(frozen=True)
class CascadeConfig:
    """Static configuration of the cascade (hashable; changing it recompiles).

    Attributes:
        formulation: ``"rhqp"`` | ``"hqp"`` | ``"osf"``.
        rhqp_coordinates: how rhqp parametrizes its decision τ* = T x — ``"torque"``
            (T = I, the paper's variable as is), ``"cholesky"`` (T = L with M = L Lᵀ, the
            default: balanced conditioning) or ``"accel"`` (T = M). Same QP, same size n; only
            the numerics differ.
        accel_bounds: include the joint-acceleration rows ``q̲̈ ≤ q̈ ≤ q̈̄``.
        slack_bounds: per level (or one bool for all): include rows ``w̲_k ≤ w_k ≤ w̄_k``.
        regularization: final objective; ``"torque"`` = ``½ Σ W_i τ_i²`` of the applied torque
            (eq. 9 / 18 made consistent: ``‖τ* + h‖²`` in rhqp); ``"accel"`` = acceleration
            energy ``½ q̈ᵀ M q̈ = ½ τ*ᵀ M⁻¹ τ*`` weighted by the scalar ``reg_weight[0]``
            (OSF's metric: with it, rhqp equals osf when no inequality is active).
        qp: solver of the task levels: ``ipm.IPMSettings`` (default; fixed-iteration
            interior point, 50 fixed Newton steps, ~1e-10 whatever the conditioning) or
            ``qp.ADMMSettings`` (fixed-iteration ADMM + polish; cheaper iterations, accurate
            when warm-started close to the solution, e.g. in a 1 kHz loop).
        reg_qp: settings of the regularization QP (default: ``qp``).
        warm_active_set: try the previous step's active set first (exact KKT solve +
            certificate), falling back to the full solver (``lax.cond``) — the real-time
            fast path; results are the same either way (to the certificate's 1e-9).
        batch_axis: name of the ``vmap`` axis the cascade runs under, or ``None``. Under a
            plain ``vmap`` the fast path's ``lax.cond`` becomes a select, so every env pays
            for the interior point too. With the axis named (``sim``'s batched rollouts vmap
            over ``sim.BATCH_AXIS``), the envs whose certificate failed are gathered and the
            interior point runs only on them, in rounds of ``fallback_capacity`` × batch envs
            (none when every env certified). Same result per env as without it. Where no
            ``vmap`` of the trace binds the name (a single instance, a plain ``vmap``) the
            cascade takes the path without it (:func:`hqp_jax.checks.bound_axis`).
        fallback_capacity: envs per interior-point round, as a fraction of the batch (0, 1].
        repair_iters: with ``warm_active_set`` and ``batch_axis``, where a level's warm
            guess is not certified, up to this many primal-dual active-set corrections (drop
            the held rows whose multiplier has the wrong sign, add the rows the candidate
            violates; each guess solved exactly and certified like the warm one) for the
            failed envs, compacted like the interior point, which then runs only if one of a
            round's envs is still not certified (static; 0 = straight to the interior point).
            On a GPU a round of corrections is a few kernels where the interior point's is a
            50-iteration loop, which otherwise ran on most control steps of a large batch for
            one or two envs. Without ``batch_axis`` (a single instance, a plain vmap) the
            interior point follows the warm guess directly, as with 0.
        fallback: with ``warm_active_set``, run the interior point where a level's warm
            candidate is not certified (default). ``False`` returns the candidate as it is
            (status ``MAX_ITER``, ``LevelInfo.fast`` False) and compiles no ``lax.cond``: the
            first stage of :class:`hqp_jax.realtime.RealtimeController`, which reruns the full
            cascade on the rare steps where a level was not certified (the conditionals cost
            ~60 µs of a ~340 µs CPU step even when their fallback never runs). Use it only
            where the caller checks ``LevelInfo.fast`` the same way.
        native: solve the warm active-set candidate with :func:`hqp_jax.native.active_set_solve`
            (one C++ kernel per level, CPU only; the same certificate, x to round-off — along a
            level's non-unique directions the regularization's 1e-10 pull amplifies round-off
            to ~1e-7 relative, an equally optimal point) instead of the ~70 XLA:CPU kernels of
            :func:`hqp_jax.qp.active_set_solve`. The real-time controller's default where the
            kernel builds. Not for GPUs (no kernel there). With ``null_space="auto"`` it
            also computes the null spaces in C++ (:func:`hqp_jax.native.gram_schmidt`).
        held_capacity: most bound rows the fast path's KKT system holds (static):
            :func:`hqp_jax.qp.active_set_solve` gathers the held rows into this many slots,
            so its factorization has size ``n_x + held_capacity`` instead of ``n_x + rows``
            (rhqp: 30 instead of 45). ``None`` (default): ``n_x``, the most independent rows
            a level can hold; a warm guess holding more is not certified and takes the
            interior point. Smaller values are cheaper still (the factorization is most of a
            GPU step's cascade) and fall back more often; ≥ rows keeps every row.
        kkt: how the fast path solves its KKT system (:mod:`hqp_jax.kkt`): ``"lu"`` (pivoted
            LU), ``"sweep"`` (explicit inverse by diagonally pivoted Gauss–Jordan sweeps; one
            Pallas kernel per level on a GPU) or ``"auto"`` (default: sweep on a GPU, LU
            elsewhere; on an H100 at 16 384 envs the cascade's 503 → 383 ns per env per step).
        null_space: how the pinned rows' null space is computed (:mod:`hqp_jax.nullspace`):
            ``"eigh"`` (the Gram matrix's eigenvectors), ``"gram_schmidt"`` (row-pivoted,
            rank-revealing; one Pallas kernel per level on a GPU, one C++ kernel with
            ``native``) or ``"auto"`` (default: Gram–Schmidt on a GPU or with ``native``, eigh
            elsewhere; on an H100 at 16 384 envs the cascade's 408 → 348 ns per env per step).
        admm_impl: how ADMM levels (``qp`` / ``reg_qp`` set to ``qp.ADMMSettings``) are
            solved: ``"xla"`` (:func:`hqp_jax.qp.solve`), ``"kernel"``
            (:func:`hqp_jax.qp_kernel.solve`: the same algorithm as one fused Pallas kernel on
            a GPU, its plain-JAX form elsewhere; implicit gradients) or ``"auto"`` (default:
            the kernel on a GPU where the settings ask for implicit gradients, ``"xla"``
            otherwise, so an unrolled derivative stays unrolled).
        skip_pinned: under ``batch_axis``, skip a level below the first whose higher levels'
            task rows alone can fill the space (its reduction and QP, for the whole batch) on
            control steps where no env has a free direction left for it
            (``LevelInfo.n_free = 0`` everywhere), and give each such env the level's
            exact solution, which the solve would return too: nothing changes, the higher
            levels' x, no multiplier (fast-path levels only; :func:`_level`). With
            the paper's joint-damping level 2 the regularization is pinned on every step. On
            the Gram–Schmidt path such a level's null space is then built in two stages (the
            task rows, then the frozen bound rows in the same per-step decision). Where the
            pin is known from the rows' structure (:func:`solve`'s ``full_rank``: the
            paper's level 2 is a joint task on every dof), the levels below are not computed
            at all, on every backend, with or without the axis: on an H200 at 16 384 envs
            4.25 → 4.69 M env-steps/s, on one CPU core the controller's p50 514 → 439 µs
            (rHQP) and 717 → 548 µs (HQP) (session 35). ``False``: every level is reduced
            and solved (the tests' oracle).
        compact_frozen: under ``batch_axis`` on the Gram–Schmidt path, gather the higher
            level's frozen bound rows (usually 0–3 of 30) into the few rows its task rows
            leave free in the null-space kernel's block (below the paper's level 1: a 16-row
            block instead of 64), the full stack on control steps where some env froze more
            (:func:`_frozen_null_basis`). The same basis.
        rank_tol: threshold on the squared singular values of the row-normalized pinned rows
            (eigh: eigenvalues of their Gram matrix relative to max(1, the largest);
            Gram–Schmidt: the pivot residuals²) below which a direction counts as free.
            Raised to ``100 ε`` of the dtype (float32: 1.2e-5). The default 1e-13 (σ ≈ 3e-7)
            sits ~450 ε above float64's round-off, where rows that are dependent in exact
            arithmetic land (σ² ≲ 1e-28 with Gram–Schmidt, ≲ 1e-14 · max(1, λ_max) with eigh).
            A larger value hands a near-singular direction of the higher levels to the lower
            ones: at the demo's wrist singularity (σ_min 1.6e-6), 1e-11 let level 2 move level
            1's task (experiment 5's unlimited run: tracking RMS 10.16 mm; 10.09 with 1e-13).
        freeze_tol: a bound row is frozen for lower levels when its multiplier exceeds
            ``freeze_tol · (1 + ‖y‖_∞)`` and it is active to ``active_tol``.
        active_tol: primal activity tolerance for freezing (relative to ``1 + |bound|``).
        clip_tol: a safety clip larger than this sets the ``CLIPPED`` status bit [N m].
        fallback_damping: joint damping of the fallback torque ``h − k q̇`` [N m s/rad].
    """

    formulation: str = "rhqp"
    rhqp_coordinates: str = "cholesky"
    accel_bounds: bool = True
    slack_bounds: bool | tuple[bool, ...] = False
    regularization: str = "torque"
    qp: ipm.IPMSettings | qpsolve.ADMMSettings = ipm.IPMSettings()
    reg_qp: ipm.IPMSettings | qpsolve.ADMMSettings | None = None
    warm_active_set: bool = True
    batch_axis: str | None = None
    fallback_capacity: float = 1 / 16
    fallback: bool = True
    repair_iters: int = 2
    native: bool = False
    held_capacity: int | None = None
    kkt: str = "auto"
    null_space: str = "auto"
    admm_impl: str = "auto"
    skip_pinned: bool = True
    compact_frozen: bool = True
    rank_tol: float = 1e-13
    freeze_tol: float = 1e-7
    active_tol: float = 1e-6
    clip_tol: float = 1e-6
    fallback_damping: float = 5.0

    def __post_init__(self):
        if self.formulation not in FORMULATIONS:
            raise ValueError(f"formulation must be one of {FORMULATIONS}, got {self.formulation!r}")
        if self.rhqp_coordinates not in ("torque", "cholesky", "accel"):
            raise ValueError(
                "rhqp_coordinates must be 'torque', 'cholesky' or 'accel', got "
                f"{self.rhqp_coordinates!r}")
        if self.regularization not in REGULARIZATIONS:
            raise ValueError(
                f"regularization must be one of {REGULARIZATIONS}, got {self.regularization!r}"
            )
        for name in ("qp", "reg_qp"):
            v = getattr(self, name)
            if not (isinstance(v, ipm.IPMSettings | qpsolve.ADMMSettings) or
                    (v is None and name == "reg_qp")):
                raise TypeError(f"{name} must be IPMSettings or ADMMSettings, got {v!r}")
        if self.batch_axis is not None and not isinstance(self.batch_axis, str):
            raise TypeError(f"batch_axis must be a str or None, got {self.batch_axis!r}")
        if not 0.0 < self.fallback_capacity <= 1.0:
            raise ValueError(
                f"fallback_capacity must lie in (0, 1], got {self.fallback_capacity!r}")
        if not (isinstance(self.repair_iters, int) and not isinstance(self.repair_iters, bool)
                and self.repair_iters >= 0):
            raise ValueError(f"repair_iters must be an int >= 0, got {self.repair_iters!r}")
        if not isinstance(self.skip_pinned, bool):
            raise TypeError(f"skip_pinned must be a bool, got {self.skip_pinned!r}")
        if not isinstance(self.compact_frozen, bool):
            raise TypeError(f"compact_frozen must be a bool, got {self.compact_frozen!r}")
        if not isinstance(self.native, bool):
            raise TypeError(f"native must be a bool, got {self.native!r}")
        if self.held_capacity is not None and not (
                isinstance(self.held_capacity, int) and not isinstance(self.held_capacity, bool)
                and self.held_capacity >= 1):
            raise ValueError(f"held_capacity must be None or an int >= 1, "
                             f"got {self.held_capacity!r}")
        if self.kkt not in kkt.METHODS:
            raise ValueError(f"kkt must be one of {kkt.METHODS}, got {self.kkt!r}")
        if self.null_space not in nullspace.METHODS:
            raise ValueError(f"null_space must be one of {nullspace.METHODS}, "
                             f"got {self.null_space!r}")
        if self.admm_impl not in ADMM_IMPLS:
            raise ValueError(f"admm_impl must be one of {ADMM_IMPLS}, got {self.admm_impl!r}")
        if not self.fallback and not self.fast_path_everywhere:
            raise ValueError("fallback=False needs warm_active_set=True and interior-point "
                             "settings for every level (it drops the interior point's fallback "
                             "behind the warm active-set candidate)")
        for name in ("rank_tol", "freeze_tol", "active_tol", "clip_tol", "fallback_damping"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")

    @property
    def fast_path_everywhere(self) -> bool:
        """Every QP level (task levels and regularization) tries the warm active set first:
        ``warm_active_set`` with interior-point settings for both (see :func:`_fast_path`)."""
        return all(_fast_path(self, s) for s in (self.qp, self.reg_qp or self.qp))

    def slack_bounded(self, k: int) -> bool:
        if isinstance(self.slack_bounds, bool):
            return self.slack_bounds
        return bool(self.slack_bounds[k])


class Bounds(NamedTuple):
    """Traced limits of one control step (new values never recompile).

    ``−inf`` in a lower and ``+inf`` in an upper limit mean "no limit" (the solvers see
    ``∓OPEN_BOUND``); NaN anywhere, or an infinity of the other sign, is non-finite input.

    Attributes:
        tau_min, tau_max: (nv,) applied-torque limits [N m | N].
        qdd_min, qdd_max: (nv,) joint-acceleration limits [rad/s² | m/s²] (used when
            ``accel_bounds``).
        reg_weight: (nv,) weights W of the torque regularization (``"torque"``), or its first
            entry scales the acceleration energy (``"accel"``); must be > 0.
        slack_min, slack_max: per level, (m_k,) slack limits (used where ``slack_bounds``);
            ``()`` when no level bounds its slack.
    """

    tau_min: jax.Array
    tau_max: jax.Array
    qdd_min: jax.Array
    qdd_max: jax.Array
    reg_weight: jax.Array
    slack_min: tuple = ()
    slack_max: tuple = ()


class LevelInfo(NamedTuple):
    """What one level's QP did (task levels; the regularization has ``slack`` of size 0)."""

    slack: jax.Array  # (m_k,) w_k = b_k − A_k q̈ at the final torque
    prim_res: jax.Array  # () primal residual of the reduced QP (OSQP's definition, unscaled)
    dual_res: jax.Array  # () dual residual
    status: jax.Array  # () int32, hqp_jax.qp status code
    n_active: jax.Array  # () int32, bound rows active (|y| > freeze threshold) at this level
    n_free: jax.Array  # () int32, dimension of the null space this level optimized over
    fast: jax.Array  # () bool, the warm active set was certified: no iterative solve was needed


class CascadeInfo(NamedTuple):
    """Diagnostics of one cascade solve."""

    levels: tuple  # K task levels then the regularization QP, each a LevelInfo
    qdd: jax.Array  # (nv,) joint acceleration M⁻¹(τ − h) of the returned τ (τ − h when M
    # was rejected: then M is replaced by the identity)
    clip: jax.Array  # () max |τ_returned − τ_cascade| of the safety clip [N m]
    status: jax.Array  # () int32 status bits (OK, NON_FINITE_INPUT, ...)


class CascadeState(NamedTuple):
    """Warm start carried across control steps: each QP's solution in the decision space."""

    x: tuple  # per QP (task levels + regularization), (n_x,)
    y: tuple  # per QP, (rows,) bound-row multipliers


# ---------------------------------------------------------------------------------------------
# Formulation layouts


class _Layout(NamedTuple):
    """The decision space of one formulation at one state (all arrays traced)."""

    n_x: int
    task: object  # (TaskRows) -> (G (m, n_x), c (m,))
    rows_C: jax.Array  # (r, n_x) bound rows (torque box, accel rows; slack rows come per level)
    rows_lo: jax.Array  # (r,)
    rows_hi: jax.Array  # (r,)
    rows_eq: tuple  # static bools: equality rows (never frozen)
    reg_P: jax.Array  # (n_x, n_x) regularization objective ½xᵀPx + qᵀx
    reg_q: jax.Array
    tau: object  # x -> applied torque (nv,)


def _layout(config: CascadeConfig, terms: Terms, bounds: Bounds, L: jax.Array,
            Lit: jax.Array, Minv: jax.Array) -> _Layout:
    n = terms.M.shape[0]
    h, M = terms.h, terms.M
    eye = jnp.eye(n, dtype=M.dtype)
    if config.regularization == "torque":
        W = jnp.diag(bounds.reg_weight)
    if config.formulation == "rhqp":
        # Decision: the h-free torque τ* = T x (eqs. 13, 20), q̈ = M⁻¹ τ*, τ = τ* + h. T is a
        # fixed change of coordinates (same QP, same size n): T = I is τ* itself; T = L
        # (M = L Lᵀ) balances the task rows G = A M⁻¹ T = A L⁻ᵀ, whose Gram matrix otherwise
        # carries cond(M)² (the lift's 55 kg next to the wrists' 0.05 kg m²); T = M gives
        # acceleration coordinates.
        if config.rhqp_coordinates == "torque":
            T, MinvT = eye, Minv
        elif config.rhqp_coordinates == "cholesky":
            T, MinvT = L, Lit  # M⁻¹ L = L⁻ᵀ
        else:
            T, MinvT = M, eye
        C = [T]
        lo = [bounds.tau_min - h]
        hi = [bounds.tau_max - h]
        if config.accel_bounds:
            C.append(MinvT)
            lo.append(bounds.qdd_min)
            hi.append(bounds.qdd_max)
        if config.regularization == "torque":
            reg_P, reg_q = T.T @ W @ T, T.T @ (W @ h)  # ½(Tx + h)ᵀW(Tx + h)
        else:
            reg_P, reg_q = bounds.reg_weight[0] * (T.T @ MinvT), jnp.zeros(n, M.dtype)
        return _Layout(
            n_x=n,
            task=lambda r: (r.A @ MinvT, r.b),
            rows_C=jnp.concatenate(C),
            rows_lo=jnp.concatenate(lo),
            rows_hi=jnp.concatenate(hi),
            rows_eq=(False,) * (n * len(C)),
            reg_P=0.5 * (reg_P + reg_P.T),
            reg_q=reg_q,
            tau=lambda x: T @ x + h,
        )
    # hqp: x = (q̈, τ); dynamics M q̈ − τ = −h as equality rows (eq. 4)
    zero = jnp.zeros((n, n), M.dtype)
    C = [jnp.concatenate([M, -eye], axis=1), jnp.concatenate([zero, eye], axis=1)]
    lo = [-h, bounds.tau_min]
    hi = [-h, bounds.tau_max]
    eq = (True,) * n + (False,) * n
    if config.accel_bounds:
        C.append(jnp.concatenate([eye, zero], axis=1))
        lo.append(bounds.qdd_min)
        hi.append(bounds.qdd_max)
        eq += (False,) * n
    if config.regularization == "torque":
        reg_P = jax.scipy.linalg.block_diag(zero, W)
    else:
        reg_P = jax.scipy.linalg.block_diag(bounds.reg_weight[0] * M, zero)
    return _Layout(
        n_x=2 * n,
        task=lambda r: (jnp.concatenate([r.A, jnp.zeros((r.A.shape[0], n), M.dtype)], 1), r.b),
        rows_C=jnp.concatenate(C),
        rows_lo=jnp.concatenate(lo),
        rows_hi=jnp.concatenate(hi),
        rows_eq=eq,
        reg_P=reg_P,
        reg_q=jnp.zeros(2 * n, M.dtype),
        tau=lambda x: x[n:],
    )


def _null_basis(config: CascadeConfig, R: jax.Array, n_x: int,
                prior: nullspace.RowBasis | None = None):
    """``(Z, d, basis)`` of the pins ``R``, continuing from ``prior`` (the basis of its first
    rows, :func:`hqp_jax.nullspace.extend_null_basis`)."""
    with jax.named_scope("hqp.null_space"):
        return nullspace.extend_null_basis(R, n_x, config.rank_tol, config.null_space,
                                           config.native, prior)


class _FastPath(NamedTuple):
    """Static configuration of a level's warm active-set fast path (see :class:`CascadeConfig`
    for each field); hashable, so it travels as a static argument of the custom VJP."""

    axis: str | None = None
    fallback_capacity: float = 1.0
    fallback: bool = True
    repair_iters: int = 0
    native: bool = False
    held_capacity: int | None = None
    kkt: str = "lu"
    admm: str = "auto"


_PLAIN = _FastPath()


def _admm_solve(impl: str, problem: qpsolve.QP, settings: qpsolve.ADMMSettings,
                warm: qpsolve.QPState) -> qpsolve.QPSolution:
    """An ADMM level: :func:`hqp_jax.qp.solve` or the fused kernel (``CascadeConfig.admm_impl``)."""
    if impl == "auto":
        gpu = jax.default_backend() == "gpu"
        impl = "kernel" if gpu and settings.grad == "implicit" else "xla"
    if impl == "kernel":
        from hqp_jax import qp_kernel

        return qp_kernel.solve(problem, settings, warm)
    return qpsolve.solve(problem, settings, warm)


def _reduced_solve(P, q, C, lo, hi, x0, Z, warm_x, warm_y, settings, eq_rows=(), fast=False,
                   batch=_PLAIN):
    """Solve min ½xᵀPx + qᵀx s.t. lo ≤ C x ≤ hi over x = x0 + Z z; returns (x, sol).

    ``eq_rows`` (static) are the equality rows (the dynamics rows of hqp); ``batch`` (static)
    is the fast path's :class:`_FastPath`. ``Z=None`` is the whole space (the first level,
    ``Z = I``): the same problem without the products with the identity (on a GPU, batched
    GEMMs of their own)."""
    with jax.named_scope("hqp.reduce"):  # the level's problem on the null space
        whole = Z is None
        Pz = P if whole else Z.T @ P @ Z
        Pz = 0.5 * (Pz + Pz.T)
        qz = P @ x0 + q if whole else Z.T @ (P @ x0 + q)
        Cx0 = C @ x0
        Az = C if whole else C @ Z
        lz, uz = lo - Cx0, hi - Cx0
        # A row that is numerically zero on the null space (already held by the pins) cannot
        # change at this level: drop it (zero row, no bounds). Left in, the solver's row
        # normalization turns its round-off offset (lo − C x0 ≈ ±1e-14) divided by ‖C_i Z‖
        # (≈ 1e-15) into a spurious bound at O(1…100) along the free directions — found as a
        # level solved "optimally" at the wrong point (scripts of issue #4: 2 of 200 hard states).
        # Equality rows (hqp's dynamics at level 1) are kept.
        dead_tol = max(1e-9, 100.0 * float(jnp.finfo(C.dtype).eps))
        dead = jnp.sum(Az * Az, axis=1) <= dead_tol**2 * jnp.sum(C * C, axis=1)
        if eq_rows:
            dead = dead & ~np.isin(np.arange(C.shape[0]), eq_rows)
        Az = jnp.where(dead[:, None], 0.0, Az)
        lz = jnp.where(dead, -jnp.inf, lz)
        uz = jnp.where(dead, jnp.inf, uz)
        problem = qpsolve.QP(P=Pz, q=qz, A=Az, l=lz, u=uz)
        z_prev = warm_x - x0 if whole else Z.T @ (warm_x - x0)  # the last step's, reduced
    with jax.named_scope("hqp.qp"):
        if isinstance(settings, ipm.IPMSettings):
            # Start at the higher level's solution (z = 0), which is feasible for this level.
            zw = jnp.zeros_like(qz)
            warm = qpsolve.QPState(x=zw, z=jnp.clip(Az @ zw, lz, uz), y=jnp.zeros_like(lz))

            if not fast:
                sol = ipm.solve(problem, settings, warm, eq_rows=eq_rows)
            else:
                # The previous control step's solution centres the fast path's candidate along
                # the level's non-unique directions (see qp.active_set_solve's x_ref).
                sol = _warm_level_solve(settings, eq_rows, batch, problem, warm, warm_y, z_prev)
        else:
            warm = qpsolve.QPState(x=z_prev, z=jnp.clip(Az @ z_prev, lz, uz), y=warm_y)
            sol = _admm_solve(batch.admm, problem, settings, warm)
    return x0 + (sol.x if whole else Z @ sol.x), sol


def _warm_level_core(settings, eq_rows, batch, problem, warm, warm_y, z_ref):
    """Fast path of a level: the previous control step's active set (rows with a clearly
    non-zero multiplier), solved exactly and certified by the KKT conditions; the interior
    point runs only when the certificate fails (``lax.cond``: on a single instance only the
    taken branch runs; under a plain vmap both do and the result is selected). Under a vmap
    over the named ``batch.axis`` the failed envs first get ``batch.repair_iters``
    primal-dual active-set corrections of their guess (:func:`hqp_jax.qp.corrected_guess`),
    each solved and certified the same way, and the interior point runs only on a round with
    an env still not certified (see :func:`_compacted_fallback`). With ``batch.fallback``
    False the warm candidate is returned whether certified or not (``polished`` = certified,
    status ``MAX_ITER`` when not; no corrections)."""
    f64 = jnp.finfo(problem.q.dtype).bits >= 64
    thr = (1e-9 if f64 else 1e-4) * (1.0 + jnp.max(jnp.abs(warm_y)))
    lower, upper = warm_y < -thr, warm_y > thr

    def attempt(pr, lo, up, ref):
        if batch.native:
            from hqp_jax import native  # the C++ kernel is built on first use

            return native.active_set_solve(pr, lo, up, x_ref=ref)
        cap = pr.q.shape[0] if batch.held_capacity is None else batch.held_capacity
        return qpsolve.active_set_solve(pr, lo, up, x_ref=ref, capacity=cap,
                                        kkt_method=batch.kkt)

    def repair(pr, z, y, lo, up, ref):
        # Unrolled on a GPU (a loop there is a host round trip per iteration), a loop
        # elsewhere (XLA:CPU compile time); the same arithmetic either way.
        return qpsolve.corrected_solve(pr, z, y, lo, up, jnp.asarray(False),
                                       lambda lo2, up2: attempt(pr, lo2, up2, ref),
                                       batch.repair_iters, jax.default_backend() == "gpu")

    def certified(pr, z, y):
        zcl, prim, dual, _, _ = qpsolve._evaluate(pr, z, y)
        return qpsolve.QPSolution(z, zcl, y, prim, dual,
                                  jnp.asarray(qpsolve.SOLVED, jnp.int32), jnp.asarray(True))

    def full(pr, w):
        # ``polished`` marks the fast path's certified answer (LevelInfo.fast), not the
        # interior point's own polish. The Newton loop ends once the iterate is frozen (the
        # same values as all ``iters`` steps, see ipm.solve; this function carries its own
        # derivative, see _warm_level_solve): on 120 cascade-shaped corpus QPs frozen after a
        # median of 10–15 steps in float64, 10–23 in float32, at most 26, of the 50
        # (session 36).
        with jax.named_scope("hqp.fallback"):
            return ipm.solve(pr, settings, w, eq_rows=eq_rows, stop_when_done=True)._replace(
                polished=jnp.asarray(False))

    zc, yc, ok = attempt(problem, lower, upper, z_ref)
    if not batch.fallback:
        status = jnp.where(ok, qpsolve.SOLVED, qpsolve.MAX_ITER).astype(jnp.int32)
        return certified(problem, zc, yc)._replace(status=status, polished=ok)

    def repaired(pr, w, z, y, lo, up, ref):  # (solution, certified) of the corrections
        zr, yr, okr = repair(pr, z, y, lo, up, ref)
        return certified(pr, zr, yr), okr

    if batch.axis is None:
        # No corrections here: under a plain vmap (every branch runs, selected) they would only
        # add work, and XLA:CPU deadlocked on them there (the hang of ../shared/DESIGN.md §5:
        # reproduced with tests/test_compaction.py's batch, whether the corrections and the
        # interior point sat in nested or in consecutive conditionals).
        return jax.lax.cond(ok, lambda: certified(problem, zc, yc), lambda: full(problem, warm))
    with jax.named_scope("hqp.fallback"):
        slow = _compacted_fallback(lambda pr, w, *_: full(pr, w), batch.axis,
                                   batch.fallback_capacity, ok,
                                   (problem, warm, zc, yc, lower, upper, z_ref),
                                   first=repaired if batch.repair_iters else None)
    return jax.tree.map(lambda f, s: jnp.where(ok, f, s), certified(problem, zc, yc), slow)


def _compacted_fallback(full, axis: str, capacity: float, ok, args, first=None):
    """``full(*args)`` for the envs of the vmap axis ``axis`` whose ``ok`` is False, computed
    only for them: the failed envs' arguments are gathered (``all_gather``, an unbatched
    array of the whole batch), solved ``K = ⌈capacity · B⌉`` at a time in a loop whose trip
    count ``⌈n_failed / K⌉`` is the same for the whole batch (zero when all certified), and
    scattered back; each env then reads its own row. Envs that certified get an unused value.
    Every solve sees only its own env's data, so no env can change another's result.

    With ``first`` (``*args -> (result, done)``), a round runs ``first`` on its K envs and
    ``full`` (on all K, their results taken only where ``first`` was not done) only when one
    of them is not done: the round's ``lax.cond`` is unbatched, so a round that ``first``
    settles skips ``full`` altogether."""
    ok_all = jax.lax.all_gather(ok, axis)  # (B,), unbatched
    B = ok_all.shape[0]
    K = max(1, min(B, math.ceil(capacity * B)))
    rounds_max = -(-B // K)
    args_all = jax.lax.all_gather(args, axis)
    failed = jnp.nonzero(~ok_all, size=rounds_max * K, fill_value=B)[0]  # failed first, then B
    n_failed = jnp.sum(~ok_all)
    template = jax.eval_shape(full, *jax.tree.map(lambda a: a[0], args_all))
    buf0 = jax.tree.map(lambda t: jnp.zeros((B,) + t.shape, t.dtype), template)

    def round_(r, buf):
        idx = jax.lax.dynamic_slice(failed, (r * K,), (K,))
        sub = jax.tree.map(lambda a: a[jnp.minimum(idx, B - 1)], args_all)
        if first is None:
            out = jax.vmap(full)(*sub)
        else:
            pre, done = jax.vmap(first)(*sub)
            need = ~done & (idx < B)
            rest = jax.lax.cond(jnp.any(need), lambda: jax.vmap(full)(*sub),
                                lambda: jax.tree.map(jnp.zeros_like, pre))
            out = jax.tree.map(lambda p, f: jnp.where(
                done.reshape(done.shape + (1,) * (p.ndim - 1)), p, f), pre, rest)
        return jax.tree.map(lambda b, o: b.at[idx].set(o, mode="drop"), buf, out)

    buf = jax.lax.fori_loop(0, (n_failed + K - 1) // K, round_, buf0)
    me = jax.lax.axis_index(axis)
    return jax.tree.map(lambda b: b[me], buf)


# Reverse mode through the lax.cond above would pay for the interior point's derivative even
# when the fast branch was taken (measured: 12–75 ms instead of ~1 ms per cascade step), so
# the level solve carries its own VJP: the implicit KKT derivative at the solution it found
# (the derivative of the certified active-set solve, and the implicit one of the interior
# point's), one small linear solve per QP.
_warm_level_solve = jax.custom_vjp(_warm_level_core, nondiff_argnums=(0, 1, 2))


def _warm_level_fwd(settings, eq_rows, batch, problem, warm, warm_y, z_ref):
    sol = _warm_level_core(settings, eq_rows, batch, problem, warm, warm_y, z_ref)
    return sol, (problem, sol, warm, warm_y, z_ref)


@precision.highest
def _warm_level_bwd(settings, eq_rows, batch, res, g):
    problem, sol, warm, warm_y, z_ref = res
    grads, _ = qpsolve._solve_implicit_bwd(settings, (problem, sol, None), g)
    zeros = jax.tree.map(jnp.zeros_like, (warm, warm_y, z_ref))
    return (grads, *zeros)


_warm_level_solve.defvjp(_warm_level_fwd, _warm_level_bwd)


def _finite(tree) -> jax.Array:
    """Whether every entry of every leaf is finite — one fused reduction over all leaves
    (a reduction per leaf was ~25 separate kernels on the CPU's real-time path)."""
    leaves = jax.tree.leaves(tree)
    if not leaves:
        return jnp.asarray(True)
    dtype = jnp.result_type(*leaves)
    return jnp.all(jnp.isfinite(jnp.concatenate([jnp.ravel(x).astype(dtype) for x in leaves])))


def open_bounds(bounds: Bounds, xp=jnp) -> Bounds:
    """``bounds`` with every absent limit (``−inf`` below, ``+inf`` above) as ``∓OPEN_BOUND``;
    NaN and the other infinities are kept (non-finite input). ``xp``: the array module
    (``numpy`` keeps float64 host arrays float64 when JAX's x64 is off: ``fuzz``'s oracle)."""
    def lo(x):
        return xp.where(xp.asarray(x) == -xp.inf, -OPEN_BOUND, x)

    def hi(x):
        return xp.where(xp.asarray(x) == xp.inf, OPEN_BOUND, x)

    return bounds._replace(
        tau_min=lo(bounds.tau_min), tau_max=hi(bounds.tau_max),
        qdd_min=lo(bounds.qdd_min), qdd_max=hi(bounds.qdd_max),
        slack_min=tuple(lo(x) for x in bounds.slack_min),
        slack_max=tuple(hi(x) for x in bounds.slack_max))


def _sanitize(tree):
    return jax.tree.map(lambda x: jnp.where(jnp.isfinite(x), x, 0.0), tree)


def fallback_torque(config: CascadeConfig, terms: Terms, bounds: Bounds) -> jax.Array:
    """Safe torque for bad input: gravity/bias compensation plus joint damping, clipped.

    ``τ = clip(h − k_d q̇, min(τ̲, τ̄), τ̄)`` with non-finite entries of h, q̇ treated as 0 and
    a non-finite limit treated as absent (−inf below, +inf above), so the result is finite
    whatever the input and respects every finite limit (for τ̲_i > τ̄_i: τ_i = τ̄_i).
    """
    h = jnp.where(jnp.isfinite(terms.h), terms.h, 0.0)
    qd = jnp.where(jnp.isfinite(terms.qd), terms.qd, 0.0)
    lo = jnp.where(jnp.isfinite(bounds.tau_min), bounds.tau_min, -jnp.inf)
    hi = jnp.where(jnp.isfinite(bounds.tau_max), bounds.tau_max, jnp.inf)
    return jnp.clip(h - config.fallback_damping * qd, jnp.minimum(lo, hi), hi)


def init_state(config: CascadeConfig, nv: int, task_dims: Sequence[int]) -> CascadeState:
    """A zero warm start for a cascade with task levels of the given row counts."""
    n_x = 2 * nv if config.formulation == "hqp" else nv
    base = (2 if config.formulation == "hqp" else 1) * nv + (nv if config.accel_bounds else 0)
    xs, ys = [], []
    for k, m in enumerate(task_dims):
        xs.append(jnp.zeros(n_x))
        ys.append(jnp.zeros(base + (m if config.slack_bounded(k) else 0)))
    xs.append(jnp.zeros(n_x))
    ys.append(jnp.zeros(base))
    return CascadeState(x=tuple(xs), y=tuple(ys))


@precision.highest
def solve(
    config: CascadeConfig,
    terms: Terms,
    levels: Sequence[TaskRows],
    bounds: Bounds,
    state: CascadeState | None = None,
    full_rank: Sequence[bool] | None = None,
) -> tuple[jax.Array, CascadeInfo, CascadeState]:
    """Run the cascade: K task levels then the regularization; return (τ, info, new state).

    Args:
        config: static configuration.
        terms: dynamics terms of the current state.
        levels: K ≥ 1 task-row blocks in priority order (level 1 first); several tasks of one
            level are stacked with ``tasks.stack``.
        bounds: traced limits (see :class:`Bounds`).
        state: warm start from the previous control step (``None``: zeros).
        full_rank: static, one bool per level: its rows ``A_k`` have full column rank ``nv``
            by their structure, whatever the state (a joint task on every dof: ``A_k = I``, as
            the paper's joint-damping level 2; :meth:`hqp_jax.controller.Controller.control`
            passes it from its task specs). Then ``A_k M⁻¹ T`` (rhqp), or ``[A_k, 0]`` with
            the dynamics rows (hqp), pins every direction, and with ``config.skip_pinned``
            the levels below the first such level, the regularization among them, are not
            computed (fast-path levels only): each returns its exact solution, the one its
            solve would return on the empty null space (:func:`_level`: the higher levels'
            x, no multiplier, residuals 0, certified, ``n_free = 0``), on every backend and
            with or without the batch axis. ``None``: no level (the rank is decided
            numerically, per step). A ``True`` for rows that do not have full rank skips
            levels that had freedom: pass it only from the rows' structure.

    Returns:
        tau: (nv,) applied torque [N m | N], finite and within ``[τ̲, τ̄]`` whatever the input.
        info: :class:`CascadeInfo`.
        state: the warm start for the next step.
    """
    levels = tuple(levels)
    if not levels:
        raise ValueError("the cascade needs at least one task level")
    full_rank = (False,) * len(levels) if full_rank is None else tuple(full_rank)
    if len(full_rank) != len(levels) or not all(isinstance(f, bool) for f in full_rank):
        raise ValueError(f"full_rank must be one bool per level ({len(levels)}), "
                         f"got {full_rank!r}")
    nv = terms.M.shape[0]
    if state is None:
        state = init_state(config, nv, [r.A.shape[0] for r in levels])
    user_bounds = bounds  # the fallback torque clips to these (±inf: no limit)
    bounds = open_bounds(bounds)
    finite = _finite((terms, levels, bounds))
    ordered = jnp.all(bounds.tau_min <= bounds.tau_max)
    # The regularization must be strictly convex: W > 0 ("torque"), its scale > 0 ("accel").
    if config.formulation == "osf":
        weighted = jnp.asarray(True)
    elif config.regularization == "accel":
        weighted = bounds.reg_weight[0] > 0
    else:
        weighted = jnp.all(bounds.reg_weight > 0)
    # q̲̈ > q̈̄ makes every level infeasible however small the gap, but a gap under the solvers'
    # tolerances (~1e-8 relative) can pass as feasible (scripts/fuzz.py: 8.6e-8 rad/s² at
    # |q̈| ≈ 22 was reported OK), so it is checked here too. Unlike τ̲ > τ̄ it is not rejected:
    # the torque stays the cascade's (inside the torque box), only INFEASIBLE says so.
    qdd_ordered = (jnp.all(bounds.qdd_min <= bounds.qdd_max)
                   if config.accel_bounds and config.formulation != "osf" else True)
    safe_terms, safe_levels, safe_bounds = _sanitize((terms, levels, bounds))
    # M is symmetric by definition; a slightly (or badly) asymmetric input is used through its
    # symmetric part, so that every factorization below sees the same matrix (osf's Cholesky
    # reads one triangle only; found by scripts/fuzz.py).
    safe_terms = safe_terms._replace(M=0.5 * (safe_terms.M + safe_terms.M.T))
    # Every formulation factors M (M⁻¹, the Cholesky coordinates): a finite M that is not
    # positive definite (a corrupted model or state) is rejected like non-finite input.
    # This is the step's only factorization of M (M = L Lᵀ): M⁻¹, the Cholesky coordinates
    # and the returned q̈ all reuse it. The producer's (Terms.L: MJX's, which the physics step
    # factored already) is used after a check that it factors this M.
    L, pd = _factor(safe_terms)
    ok = finite & ordered & pd & (weighted | ~finite)
    # A rejected M may be singular: keep the solve well defined, the result is discarded.
    eye = jnp.eye(nv, dtype=terms.M.dtype)
    M = jnp.where(ok, safe_terms.M, eye)
    L = jnp.where(ok, L, eye)
    safe_terms = safe_terms._replace(M=M)
    # The step's only triangular solve: L⁻ᵀ = M⁻¹ L (the Cholesky coordinates' M⁻¹T), then
    # M⁻¹ = L⁻ᵀ L⁻¹ and the returned q̈ as matrix products (on a GPU fused, where two
    # triangular solves per M⁻¹ and per q̈ are library calls of their own).
    # (hqp_jax.triangular: one Pallas kernel per batch on a GPU, solve_triangular elsewhere)
    Lit = triangular.inverse_transpose(L)
    Minv = Lit @ Lit.T
    Minv = 0.5 * (Minv + Minv.T)
    if config.formulation == "osf":
        tau_c, info_levels, new_state = _osf(safe_terms, safe_levels, Minv), (), state
    else:
        tau_c, info_levels, new_state = _hierarchy(
            config, safe_terms, safe_levels, safe_bounds, state, L, Lit, Minv, full_rank
        )
    fallback = fallback_torque(config, terms, user_bounds)
    lo = jnp.minimum(safe_bounds.tau_min, safe_bounds.tau_max)
    tau_clip = jnp.clip(tau_c, lo, safe_bounds.tau_max)
    # A non-finite torque from accepted input is a solver failure: the fallback, QP_NOT_SOLVED.
    solved = jnp.all(jnp.isfinite(tau_c))
    clip = jnp.where(solved, jnp.max(jnp.abs(tau_clip - tau_c)), 0.0)
    tau = jnp.where(ok & solved, tau_clip, fallback)
    qdd = Lit @ (Lit.T @ (tau - safe_terms.h))
    status = jnp.where(clip > config.clip_tol, CLIPPED, OK)
    for li in info_levels:
        status |= jnp.where(li.status == qpsolve.SOLVED, OK, QP_NOT_SOLVED)
        status |= jnp.where(li.status == qpsolve.PRIMAL_INFEASIBLE, INFEASIBLE, OK)
    status |= jnp.where(qdd_ordered, OK, INFEASIBLE)
    status |= jnp.where(solved, OK, QP_NOT_SOLVED)
    # When the fallback torque is returned, the bits of the discarded solve do not apply:
    # report why the input was rejected instead.
    rejected = (jnp.where(finite, OK, NON_FINITE_INPUT) | jnp.where(ordered, OK, INFEASIBLE)
                | jnp.where(pd | ~finite, OK, INVALID_MODEL)
                | jnp.where(weighted | ~finite, OK, INVALID_WEIGHT))
    status = jnp.where(ok, status, rejected)
    # Slack of every task level at the returned torque: w_k = b_k − A_k q̈.
    info_levels = tuple(
        li._replace(slack=r.b - r.A @ qdd) if k < len(levels) else li
        for k, (li, r) in enumerate(zip(info_levels, (*safe_levels, None), strict=False))
    )
    # Bad input must not poison the warm start of the next step; an infeasible level's
    # diverging multipliers (→ inf) must not either.
    new_state = jax.tree.map(lambda a, b: jnp.where(ok & solved, a, b), _sanitize(new_state),
                             _sanitize(state))
    info = CascadeInfo(levels=info_levels, qdd=qdd, clip=clip, status=status.astype(jnp.int32))
    return tau, info, new_state


def _factor(terms: Terms) -> tuple[jax.Array, jax.Array]:
    """``(L, ok)``: the lower Cholesky factor of ``terms.M`` (symmetric, finite) and whether M
    is positive definite.

    ``terms.L`` where given and it factors M: its lower triangle L̃ with a positive diagonal
    and ``max|L̃ (L̃ᵀ v) − M v| ≤ 100 · nv · ε · max(1, max|diag M|) · max|v|`` for the fixed
    probe ``v_i = 1 + i / nv`` (a correct factor's round-off is ~nv · ε · max|M| · |v|). The
    Cholesky factor is the only lower-triangular one with a positive diagonal, and a factor
    of another M (stale, or M edited after it was taken) misses on ``v`` unless ``ΔM v = 0``,
    which no perturbation of a single entry and no generic one satisfies. Two matrix-vector
    products where the full ``L Lᵀ − M`` would cost a matrix product: fused into the input
    checks on a GPU, the full product took 6.6 ns per env-step (H200, session 32), more than
    the factorization it saves (5.7)."""
    if terms.L is None:
        L = jnp.linalg.cholesky(terms.M)
        return L, jnp.all(jnp.isfinite(L))
    M = terms.M
    L = jnp.tril(terms.L)
    n = M.shape[0]
    v = 1.0 + jnp.arange(n, dtype=M.dtype) / n
    tol = 100.0 * n * float(jnp.finfo(M.dtype).eps) * (2.0 - 1.0 / n) * jnp.maximum(
        1.0, jnp.max(jnp.abs(jnp.diagonal(M))))  # max|v| = 2 − 1/n
    ok = (jnp.all(jnp.isfinite(L)) & jnp.all(jnp.diagonal(L) > 0)
          & (jnp.max(jnp.abs(L @ (L.T @ v) - M @ v)) <= tol))
    return L, ok


def _hierarchy(config, terms, levels, bounds, state, L, Lit, Minv, full_rank):
    """The task levels and the regularization; ``L`` the lower Cholesky factor of M, ``Lit``
    its inverse transpose L⁻ᵀ, ``Minv`` = M⁻¹; ``full_rank`` (static) as :func:`solve`'s."""
    lay = _layout(config, terms, bounds, L, Lit, Minv)
    x = jnp.zeros(lay.n_x, terms.M.dtype)
    pins = []  # rows kept by lower levels (normalized later)
    task_rows = 0  # how many of them are task (and equality) rows: static
    basis = None  # the row-space basis of the pins so far (Gram–Schmidt null spaces)
    infos, xs, ys = [], [], []
    eq_mask = jnp.asarray(lay.rows_eq)
    eq_rows = tuple(i for i, e in enumerate(lay.rows_eq) if e)
    batch = _FastPath(checks.bound_axis(config.batch_axis), config.fallback_capacity,
                      config.fallback, config.repair_iters, config.native,
                      config.held_capacity, config.kkt, config.admm_impl)
    # hqp's dynamics rows are equality rows of level 1 only; below, they join the pins like
    # every achieved task value, so their rank in the reduced space is decided by the same
    # null-space threshold as in rhqp. Kept as equality rows there, they became numerically
    # dependent on the null space (singular values ~1e-15, right-hand side inconsistent by
    # level 1's 1e-10 residual) and the interior point's multipliers diverged (|ν| ~ 1e33).
    lo_low, hi_low = lay.rows_lo, lay.rows_hi
    if eq_rows:
        lo_low = jnp.where(eq_mask, -jnp.inf, lo_low)
        hi_low = jnp.where(eq_mask, jnp.inf, hi_low)
    # Below the first structurally full-rank level nothing is free (see solve's full_rank).
    pinned_below = config.skip_pinned and any(full_rank)
    for k, rows in enumerate(levels):
        if pinned_below and k > full_rank.index(True) and _fast_path(config, config.qp):
            infos.append(_static_pinned(x, lay.rows_C.shape[0]
                                        + (rows.A.shape[0] if config.slack_bounded(k) else 0)))
            xs.append(x)
            ys.append(jnp.zeros_like(state.y[k]))
            continue
        G, c = lay.task(rows)
        C = lay.rows_C
        lo, hi = (lay.rows_lo, lay.rows_hi) if k == 0 else (lo_low, hi_low)
        eqk = eq_mask
        if config.slack_bounded(k):
            # w = c − G x ∈ [w̲, w̄]  ⇔  c − w̄ ≤ G x ≤ c − w̲
            C = jnp.concatenate([C, G])
            lo = jnp.concatenate([lo, c - bounds.slack_max[k]])
            hi = jnp.concatenate([hi, c - bounds.slack_min[k]])
            eqk = jnp.concatenate([eqk, jnp.zeros(G.shape[0], bool)])
        with jax.named_scope(f"hqp.level{k + 1}"):
            x, sol, n_free, basis = _level(
                config, config.qp, batch, pins, task_rows, lay.n_x, basis, x, C.shape[0],
                k == 0, lambda x0, Z, G=G, c=c, C=C, lo=lo, hi=hi, k=k: _reduced_solve(
                    G.T @ G, -G.T @ c, C, lo, hi, x0, Z, state.x[k], state.y[k], config.qp,
                    eq_rows if k == 0 else (), config.warm_active_set, batch))
        frozen = _frozen(config, sol.y, C @ x, lo, hi, eqk)
        if k == 0 and eq_rows:
            pins.append(C * eq_mask[:, None])  # zero rows are ignored by null_basis
            task_rows += len(eq_rows)
        pins += [G, C * frozen[:, None]]  # the frozen bound rows last (see _level)
        task_rows += G.shape[0]
        infos.append(_info(sol, frozen, n_free, _fast_path(config, config.qp)))
        xs.append(x)
        ys.append(sol.y)
    C, lo, hi = lay.rows_C, lo_low, hi_low
    reg_settings = config.reg_qp or config.qp
    if pinned_below and _fast_path(config, reg_settings):
        infos.append(_static_pinned(x, C.shape[0]))
        return lay.tau(x), tuple(infos), CascadeState(x=(*xs, x),
                                                      y=(*ys, jnp.zeros_like(state.y[-1])))
    with jax.named_scope("hqp.regularization"):
        x, sol, n_free, _ = _level(
            config, reg_settings, batch, pins, task_rows, lay.n_x, basis, x, C.shape[0], False,
            lambda x0, Z: _reduced_solve(lay.reg_P, lay.reg_q, C, lo, hi, x0, Z, state.x[-1],
                                         state.y[-1], reg_settings, (), config.warm_active_set,
                                         batch))
    frozen = _frozen(config, sol.y, C @ x, lo, hi, eq_mask)
    infos.append(_info(sol, frozen, n_free, _fast_path(config, reg_settings)))
    xs.append(x)
    ys.append(sol.y)
    return lay.tau(x), tuple(infos), CascadeState(x=tuple(xs), y=tuple(ys))


def _level(config, settings, batch, pins, task_rows: int, n_x: int, prior, x0, m: int,
           first: bool, solve):
    """One level on the pins so far: its null space, then ``solve(x0, Z)`` → ``(x, sol)``;
    returns ``(x, sol, n_free, basis)``.

    ``pins``: the row blocks kept by the levels above, each level's frozen bound rows its last
    block; ``prior``: the :class:`hqp_jax.nullspace.RowBasis` of all blocks but the last
    level's; ``task_rows`` (static): how many pinned rows are task (or equality) rows; ``m``:
    the level's bound rows.

    **Pinned levels are skipped** (``CascadeConfig.skip_pinned``). A level whose null space is
    empty (``n_free = 0``: ``Z = 0`` exactly, every bound row numerically zero on it and
    dropped) has the exact solution ``x = x0``, ``z = 0``, no multiplier, residuals 0, its
    warm active set (nothing held) certified: what :func:`_reduced_solve` returns for it, at
    the cost of a whole level. Under the named batch axis the solve runs, for the whole batch,
    only on control steps where some env has ``n_free > 0`` (one decision per step, as
    :func:`hqp_jax.sim.constrained_acc` decides for MJX's constraint solver), and a pinned env
    takes that exact solution whichever branch ran, so no env's result depends on another's.
    Fast-path levels below the first only (no other solver returns this point with
    ``LevelInfo.fast`` set), and only where the task rows alone can fill the space
    (``task_rows ≥ n_x``, static); without the bound axis (a single instance, a plain ``vmap``:
    the conditional would be a select there, or cost more than it saves on a CPU) every level
    runs.

    **Two stages** where the skip applies (with the paper's levels: the regularization below
    the joint-damping level 2) and the null space is Gram–Schmidt's (the GPU's; eigh and the
    native kernel recompute from scratch): the last level's task rows first (on a GPU a 16-row
    kernel block instead of the joint stack's 64), then, in the same per-step decision, its
    frozen bound rows and the solve, only where some env still has a free direction. An env
    that the task rows already pinned keeps its empty null space, which adding rows cannot
    change. The basis spans the same subspace as one pass where the rank is clear: only the
    pivot order between the two blocks differs, the rank test is the same."""
    dtype = x0.dtype
    if not pins:  # the first level: the whole space (Z = I, passed as None)
        _, n_free, basis = _null_basis(config, jnp.zeros((0, n_x), dtype), n_x, prior)
        return (*solve(x0, None), n_free, basis)
    # Only where the task rows alone can fill the space. Elsewhere (the paper's level 2, below
    # level 1's 12 task rows) only frozen bound rows can pin a level, rarely, while the
    # decision and its per-env selects are paid on every step: level 2's own scope held 9.1 ns
    # per env-step in session 31's H100 profile at 16 384 envs, 2.9 in session 30's H200 one.
    skip = (not first and batch.axis is not None and config.skip_pinned
            and _fast_path(config, settings) and task_rows >= n_x)
    gram_schmidt = (nullspace.resolve(config.null_space, config.native) == "gram_schmidt"
                    and not (config.native and jax.default_backend() == "cpu"))
    compact = gram_schmidt and batch.axis is not None and config.compact_frozen
    if not (skip and gram_schmidt and len(pins) >= 2):
        Z, n_free, basis = _frozen_null_basis(config, compact, batch.axis, pins, n_x, prior)
        return (*_unless_pinned(skip, batch.axis, n_free, x0, m, lambda x: solve(x, Z)),
                n_free, basis)
    Z1, f1, b1 = _null_basis(config, jnp.concatenate(pins[:-1]), n_x, prior)
    first_stage = (Z1, f1, b1.Q, b1.kept)

    def rest():  # the frozen rows, then the level
        Z, f, b = _frozen_null_basis(config, compact, batch.axis, pins, n_x, b1)
        Z, f, Q, kept = batchwise.select(f1 > 0, (Z, f, b.Q, b.kept), first_stage)
        return (*_unless_pinned(True, batch.axis, f, x0, m, lambda x: solve(x, Z)), f, Q, kept)

    pinned = (*_pinned(x0, m), f1, b1.Q, b1.kept)
    x, sol, n_free, Q, kept = batchwise.where_needed(f1 > 0, batch.axis, rest, pinned)
    return x, sol, n_free, nullspace.RowBasis(Q, kept, sum(p.shape[0] for p in pins))


def _frozen_null_basis(config, compact: bool, axis, pins, n_x: int, prior):
    """:func:`_null_basis` of ``concatenate(pins)``, whose last block is the frozen bound rows
    of the level above (``C · frozen``: m rows, usually all but 0–3 of them zero).

    With ``compact`` (``CascadeConfig.compact_frozen``; the Gram–Schmidt path under the named
    batch axis) the frozen block's nonzero rows are gathered, in their order, into the
    capacity ``K`` that the rows before them leave free in their kernel block (Triton blocks
    are powers of two, at least 16): below the paper's level 1 (12 task rows) ``K = 4``, a
    16-row block instead of the 64 of 12 + 30 rows. The rank-revealing Gram–Schmidt pivots on
    the largest residual, first index on ties, and never on a zero row, so the order of the
    nonzero rows is all it sees: the basis is the same, to the bit where the sums agree. On
    control steps where some env of the batch froze more than ``K`` rows (one decision per
    step) the whole batch takes the full stack. Elsewhere, or where the gather would not
    shrink the block, the full stack."""
    R = jnp.concatenate(pins)
    F = pins[-1]
    m = F.shape[0]
    before = R.shape[0] - m - (prior.rows if prior is not None else 0)
    block = nullspace.kernel_rows
    capacity = block(before + 1) - before
    if not compact or block(before + capacity) >= block(before + m):
        return _null_basis(config, R, n_x, prior)

    def run(rows):
        Z, f, b = _null_basis(config, rows, n_x, prior)
        return Z, f, b.Q, b.kept

    live = jnp.any(F != 0, axis=1)
    idx = jnp.nonzero(live, size=capacity, fill_value=m)[0]  # m: the zero row appended below
    Fc = jnp.concatenate([F, jnp.zeros((1, n_x), F.dtype)])[idx]
    over = batchwise.any_env(jnp.sum(live) > capacity, axis)
    Z, f, Q, kept = jax.lax.cond(over, lambda: run(R),
                                 lambda: run(jnp.concatenate([*pins[:-1], Fc])))
    return Z, f, nullspace.RowBasis(Q, kept, R.shape[0])


def _pinned(x0, m: int):
    """``(x, sol)`` of a level with an empty null space (see :func:`_level`)."""
    zero = jnp.zeros((), x0.dtype)
    return x0, qpsolve.QPSolution(
        x=jnp.zeros_like(x0), z=jnp.zeros(m, x0.dtype), y=jnp.zeros(m, x0.dtype),
        prim_res=zero, dual_res=zero, status=jnp.asarray(qpsolve.SOLVED, jnp.int32),
        polished=jnp.asarray(True))


def _static_pinned(x0, m: int) -> LevelInfo:
    """The :class:`LevelInfo` of a level below a full-rank one (:func:`solve`'s
    ``full_rank``): :func:`_pinned`'s solution, nothing frozen, ``n_free = 0``."""
    _, sol = _pinned(x0, m)
    return _info(sol, jnp.zeros(m, x0.dtype), jnp.zeros((), jnp.int32), True)


def _unless_pinned(skip: bool, axis, n_free, x0, m: int, solve):
    """``solve(x0)``, or with ``skip`` only on steps where some env of the ``axis`` batch has
    ``n_free > 0``, each pinned env taking :func:`_pinned` (see :func:`_level`)."""
    if not skip:
        return solve(x0)
    return batchwise.where_needed(n_free > 0, axis, lambda: solve(x0), _pinned(x0, m))


def _frozen(config, y, Cx, lo, hi, eq):
    """Bound rows whose multiplier is clearly non-zero and that are active: kept below."""
    # Equality rows (hqp's dynamics) are excluded from the scale so that both formulations,
    # whose bound-row multipliers are the same numbers, make the same decisions.
    thr = config.freeze_tol * (1.0 + jnp.max(jnp.where(eq, 0.0, jnp.abs(y))))
    tol_lo = config.active_tol * (1.0 + jnp.abs(jnp.where(jnp.isfinite(lo), lo, 0.0)))
    tol_hi = config.active_tol * (1.0 + jnp.abs(jnp.where(jnp.isfinite(hi), hi, 0.0)))
    at_lo = (y < -thr) & (Cx - lo <= tol_lo)
    at_hi = (y > thr) & (hi - Cx <= tol_hi)
    return ((at_lo | at_hi) & ~eq).astype(Cx.dtype)


def _fast_path(config, settings) -> bool:
    """Whether the level solve tries the warm active set first (interior-point levels only)."""
    return config.warm_active_set and isinstance(settings, ipm.IPMSettings)


def _info(sol, frozen, n_free, fast_path: bool) -> LevelInfo:
    # The fast path marks its certified solution as "polished" (the interior point never does;
    # ADMM's polish is not a fast path).
    fast = sol.polished if fast_path else jnp.zeros((), bool)
    return LevelInfo(
        slack=jnp.zeros(0, sol.x.dtype),
        prim_res=sol.prim_res,
        dual_res=sol.dual_res,
        status=sol.status.astype(jnp.int32),
        n_active=jnp.sum(frozen).astype(jnp.int32),
        n_free=n_free,
        fast=fast,
    )


def _pinv_psd(S: jax.Array, tol: float = 1e-12) -> jax.Array:
    """Pseudo-inverse of a symmetric PSD matrix by eigendecomposition (relative cutoff)."""
    lam, V = jnp.linalg.eigh(0.5 * (S + S.T))
    keep = lam > tol * jnp.maximum(lam[-1], 1e-300)
    inv = jnp.where(keep, 1.0 / jnp.where(keep, lam, 1.0), 0.0)
    return (V * inv) @ V.T


def _osf(terms: Terms, levels: Sequence[TaskRows], Minv: jax.Array) -> jax.Array:
    """Operational-space formulation with recursive dynamically consistent projection.

    ``q̈ = Σ_k M⁻¹ Ã_kᵀ Λ̃_k (b_k − A_k q̈_{k−1})`` with ``Ã_k = A_k N_{k−1}``,
    ``Λ̃_k = (Ã_k M⁻¹ Ã_kᵀ)⁺`` and ``N_k = N_{k−1} − M⁻¹ Ã_kᵀ Λ̃_k Ã_k`` — each level is the
    least-squares solution in its null space with the kinetic-energy (M) metric as tie-break,
    which is what rhqp computes with the ``"accel"`` regularization when no bound is active.
    Returns the applied torque ``M q̈ + h``.
    """
    n = terms.M.shape[0]
    N = jnp.eye(n, dtype=terms.M.dtype)
    qdd = jnp.zeros(n, terms.M.dtype)
    for r in levels:
        At = r.A @ N
        MAt = Minv @ At.T
        Lam = _pinv_psd(At @ MAt)
        qdd = qdd + MAt @ (Lam @ (r.b - r.A @ qdd))
        N = N - MAt @ Lam @ At
    return terms.M @ qdd + terms.h
