r"""Fixed-iteration primal-dual interior-point solver (Mehrotra predictor–corrector).

Same problem, record and status codes as :mod:`hqp_jax.qp` (except ``DUAL_INFEASIBLE``: an
unbounded problem ends as ``MAX_ITER``; ``PRIMAL_INFEASIBLE`` needs OSQP's certificate on the
normalized multipliers and ``‖y‖_∞ > 1e6``, or some ``l_i > u_i``)::

    minimize    1/2 x' P x + q' x
    subject to  l <= A x <= u          (l_i = u_i: equality; ±inf or |b| >= 1e20: no bound)

with the same dual convention (``P x + q + A' y = 0``; ``y_i > 0`` at an upper bound, ``< 0``
at a lower one). Why a second solver: ADMM is a first-order method — cheap iterations but slow
on the ill-conditioned, degenerate level QPs of a torque cascade (``G = J M⁻¹`` squares the
spread of the inertia matrix), where a fixed budget of a few hundred iterations often leaves the
wrong active set and the polish cannot repair it. An interior-point method converges in a
fixed, small number of Newton steps (25–40) to ~1e-10 whatever the conditioning, which is what a
strict hierarchy needs (each level's optimum is pinned exactly for the levels below).

Algorithm (per iteration, all shapes static): inequality rows ``G x + s = h`` with
``G = [A; −A]`` on the finite upper / lower bounds, slacks ``s > 0``, multipliers ``z > 0``;
equality rows ``E x = e`` with multipliers ``ν``. The Newton system is reduced to
``(P + Gᵀ diag(z/s) G + δI) Δx + Eᵀ Δν = r`` (one n × n Cholesky per iteration, shared by the
predictor and the corrector) and, when there are equality rows, a Schur complement
``E H⁻¹ Eᵀ`` (one more Cholesky). Rows are normalized and the objective scaled before the
iterations (the solution does not depend on it). Once the residuals and the complementarity gap
are below ``tol`` the state is frozen (``jnp.where``), so the remaining iterations are no-ops and
the output stays finite; ``solve(..., stop_when_done=True)`` ends the loop there instead (a while
loop: the same values, for callers that do not reverse-differentiate through the iterations).

Gradients: ``grad="unrolled"`` differentiates the iterations (exact derivative of what was
computed; memory ∝ iters), ``grad="implicit"`` reuses :mod:`hqp_jax.qp`'s custom VJP through
the KKT system of the identified active set (exact derivative of the converged solution; needs
strict complementarity).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.scipy.linalg import cho_factor, cho_solve

from hqp_jax import precision
from hqp_jax import qp as qpmod
from hqp_jax.qp import (
    INF_BOUND,
    MAX_ITER,
    NON_FINITE,
    PRIMAL_INFEASIBLE,
    QP,
    SOLVED,
    QPSolution,
    QPState,
)

_FLOOR = 1e-60  # lower bound of slacks, multipliers and the gap (far above subnormals)
_HOLD = 1e-6  # float32: past this residual and gap the unrolled derivative is held (body)


@dataclasses.dataclass(frozen=True)
class IPMSettings:
    """Static settings of the interior-point solver (hashable).

    Attributes:
        iters: Newton iterations (fixed, Python int >= 1; at most, with ``solve``'s
            ``stop_when_done``).
        tol: relative residual / gap below which the state is frozen (float64).
        tol_float32: the same in float32 (default 1e-8; it was a fixed 1e-6 before session
            22). Frozen at 1e-6 the float32 iterate had not yet told active rows from
            inactive ones, so the polish took a wrong active set: on the corpus's level-1
            kinds 181 of 210 QPs within 1e-3 at 1e-6, 198 at 1e-8. Below 1e-6 the
            iterations move the values but not the unrolled derivative (it is held at the
            1e-6 point). In float32 use ``grad="implicit"``: unrolled float32 derivatives
            overflow on many of these problems (non-finite on 12 of 20 rhqp level-1 QPs; 9
            of 20 frozen at 1e-6; implicit: 0, within 7e-4 of float64).
        delta: relative proximal regularization of the reduced Newton matrix.
        step: fraction of the step to the boundary (0 < step < 1).
        eps_abs, eps_rel: tolerances of the SOLVED status (OSQP's definitions, unscaled; in
            float32 at least 1e-5 each, below which float32 cannot resolve the residuals).
        eps_prim_inf: tolerance of the primal-infeasibility certificate.
        grad: ``"unrolled"`` or ``"implicit"``.
        polish: after the iterations, solve the KKT system of the identified active set
            (row i active where its multiplier exceeds its slack, ``z_i > s_i``) with
            :func:`hqp_jax.qp.active_set_solve`, centred on the interior point's x, and keep
            that point when it is certified a KKT point of the whole problem (1e-9 relative in
            float64, 1e-4 in float32) with KKT residuals no larger than the interior point's:
            its ~1e-8 becomes round-off where the active set is right, and nothing changes
            where it is not. Costs one (n + m)² LU. In the cascade it makes the interior-point
            levels exact where the active set is right (rHQP and HQP torques then agree to
            ~1e-14 median; 0 of 600 hard states differ by more than 1e-6, 3 without it).
        polish_corrections: where the polish is not certified, up to this many primal-dual
            active-set corrections of its active set (:func:`hqp_jax.qp.corrected_guess`:
            drop held rows with wrong-signed multipliers, add violated rows), each solved and
            certified the same way (static; one more LU each, run only where the polish
            failed on a single instance, always under vmap). float32, the 500-QP corpus
            (``bench_qp.py --dtype float32 --solver ipm``): within 1e-3 83.0 % with none,
            87.2 % with 4 (the default; 2: +9 QPs, 4: +18), the weakly identified active sets
            of the float32 iterate being mostly one or two rows off.
    """

    iters: int = 50
    tol: float = 1e-13
    tol_float32: float = 1e-8
    delta: float = 1e-12
    step: float = 0.99
    eps_abs: float = 1e-7
    eps_rel: float = 1e-7
    eps_prim_inf: float = 1e-5
    grad: str = "unrolled"
    polish: bool = True
    polish_corrections: int = 4

    def __post_init__(self):
        if not (isinstance(self.polish_corrections, int)
                and not isinstance(self.polish_corrections, bool)
                and self.polish_corrections >= 0):
            raise ValueError("IPMSettings.polish_corrections must be an int >= 0, got "
                             f"{self.polish_corrections!r}")
        if not isinstance(self.polish, bool):
            raise ValueError(f"IPMSettings.polish must be a bool, got {self.polish!r}")
        if not isinstance(self.iters, int) or isinstance(self.iters, bool) or self.iters < 1:
            raise ValueError(f"IPMSettings.iters must be a Python int >= 1, got {self.iters!r}")
        for name in ("tol", "tol_float32", "delta", "eps_prim_inf"):
            if not getattr(self, name) > 0:
                raise ValueError(f"IPMSettings.{name} must be > 0, got {getattr(self, name)!r}")
        for name in ("eps_abs", "eps_rel"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"IPMSettings.{name} must be >= 0, got {getattr(self, name)!r}")
        if not 0.0 < self.step < 1.0:
            raise ValueError(f"IPMSettings.step must lie in (0, 1), got {self.step!r}")
        if self.grad not in ("unrolled", "implicit"):
            raise ValueError(
                f"IPMSettings.grad must be 'unrolled' or 'implicit', got {self.grad!r}")


def _core(settings: IPMSettings, qp: QP, warm: QPState | None, eq_rows,
          stop_when_done: bool = False) -> QPSolution:
    qp = qpmod._cast(qp)
    ok, qp, warm0 = qpmod._sanitize(qp, warm)
    P, q, A, l, u = qp
    n, m = q.shape[0], l.shape[0]
    dtype = q.dtype
    f64 = jnp.finfo(dtype).bits >= 64
    tol = settings.tol if f64 else max(settings.tol, settings.tol_float32)
    hold = tol < _HOLD  # float32 past _HOLD: values move on, the derivative is held (body)
    l_fin = l > -INF_BOUND
    u_fin = u < INF_BOUND
    if eq_rows is None:
        eq = (l == u) & l_fin & u_fin
    else:
        eq = jnp.zeros(m, bool).at[np.asarray(eq_rows, dtype=int)].set(True)
    mu_ = u_fin & ~eq  # inequality rows with an upper bound
    ml_ = l_fin & ~eq
    # Row normalization and cost scaling (the solution is invariant).
    rn2 = jnp.sum(A * A, axis=1)  # (zero rows: no sqrt at 0, whose derivative is infinite)
    r = jnp.where(rn2 > 0, 1.0 / jnp.sqrt(jnp.where(rn2 > 0, rn2, 1.0)), 1.0)
    An = r[:, None] * A
    lf = jnp.where(l_fin, l, 0.0) * r
    uf = jnp.where(u_fin, u, 0.0) * r
    c = 1.0 / jnp.maximum(1.0, jnp.maximum(qpmod._inf_norm(P), qpmod._inf_norm(q)))
    Pn, qn = c * P, c * q
    fu, fl, fe = mu_.astype(dtype), ml_.astype(dtype), eq.astype(dtype)
    n_ineq = jnp.maximum(1.0, jnp.sum(fu) + jnp.sum(fl))
    has_eq = eq_rows is None or len(eq_rows) > 0
    eye = jnp.eye(n, dtype=dtype)

    x0 = warm0.x
    Ax0 = An @ x0
    s_u = jnp.where(mu_, jnp.maximum(uf - Ax0, 1.0), 1.0)
    s_l = jnp.where(ml_, jnp.maximum(Ax0 - lf, 1.0), 1.0)
    z_u, z_l = fu, fl
    # Equality rows enter through a static selection (only the listed rows when eq_rows is
    # given, so the Schur complement is k × k, not m × m).
    Sel = np.eye(m)[np.asarray(eq_rows, dtype=int)] if eq_rows is not None else np.eye(m)
    Sel = jnp.asarray(Sel, dtype)
    k_eq = Sel.shape[0]
    fe_k = Sel @ fe
    nu = jnp.zeros(k_eq, dtype)

    data = (Pn, qn, An, lf, uf)

    def residuals(x, s_u, s_l, z_u, z_l, nu, D=data):
        Pn, qn, An, lf, uf = D
        Ax = An @ x
        rd = Pn @ x + qn + An.T @ (z_u - z_l + fe * (Sel.T @ nu))
        rpu = fu * (Ax + s_u - uf)
        rpl = fl * (-Ax + s_l + lf)
        re = Sel @ (fe * (Ax - lf))
        return rd, rpu, rpl, re

    def newton(x, s_u, s_l, z_u, z_l, rd, rpu, rpl, re, rcu, rcl, chol, S_chol, An):
        # Δz = w (G Δx) + (z r_p − r_c) / s ; H Δx + Eᵀ Δν = −r_d − Gᵀ((z r_p − r_c)/s)
        tu = fu * (z_u * rpu - rcu) / s_u
        tl = fl * (z_l * rpl - rcl) / s_l
        b1 = -rd - An.T @ (tu - tl)
        Hb = cho_solve(chol, b1)
        if has_eq:
            AE = Sel @ (fe[:, None] * An)
            dnu = fe_k * cho_solve(S_chol, AE @ Hb + re)
            dx = Hb - cho_solve(chol, AE.T @ dnu)
        else:
            dnu = jnp.zeros(k_eq, dtype)
            dx = Hb
        Adx = An @ dx
        ds_u = fu * (-rpu - Adx)
        ds_l = fl * (-rpl + Adx)
        dz_u = fu * ((z_u / s_u) * Adx + tu)
        dz_l = fl * (-(z_l / s_l) * Adx + tl)
        return dx, ds_u, ds_l, dz_u, dz_l, dnu

    def max_step(v, dv, mask):
        ratio = jnp.where((dv < 0) & (mask > 0), -v / jnp.where(dv < 0, dv, -1.0), jnp.inf)
        return jnp.minimum(1.0, jnp.min(ratio, initial=jnp.inf))

    def body(_, st):
        x_, s_u_, s_l_, z_u_, z_l_, nu_, done, held = st
        # Once frozen, the step below is computed on a benign stand-in (s = z = 1) and
        # discarded: on the converged state itself (s or z at the 1e-60 floor) its derivative
        # overflows, and reverse mode multiplies that by the zero cotangent of the discarded
        # branch — NaN (the double-where rule). Forward values are unchanged.
        # ``held`` (float32 with tol_float32 < 1e-6 only): past the 1e-6 point the iterations
        # still move the values but no longer the derivative — their inputs are stop-gradient
        # copies (a select drops whatever their linearization gives) and their outputs carry
        # the held state's tangent. Unrolled float32 derivatives through those last, nearly
        # singular Newton steps overflowed (19 of 20 level-1 problems vs 9 frozen at 1e-6).
        ins = (x_, s_u_, s_l_, z_u_, z_l_, nu_, *data)
        if hold:  # the problem's data too: the step's linearization reaches q, P, A, l, u
            ins = tuple(jnp.where(held, lax.stop_gradient(v), v) for v in ins)
        x, s_u, s_l, z_u, z_l, nu = ins[:6]
        D = ins[6:]
        Pn, _, An, _, _ = D
        s_u, s_l, z_u, z_l = (jnp.where(done, 1.0, v) for v in (s_u, s_l, z_u, z_l))
        rd, rpu, rpl, re = residuals(x, s_u, s_l, z_u, z_l, nu, D)
        gap = (jnp.sum(fu * s_u * z_u) + jnp.sum(fl * s_l * z_l)) / n_ineq
        w = fu * z_u / s_u + fl * z_l / s_l
        H = Pn + An.T @ (w[:, None] * An)
        H = 0.5 * (H + H.T)
        H = H + settings.delta * eye  # Pn is scaled to ‖Pn‖∞ ≤ 1: δ is absolute
        chol = cho_factor(H, lower=True)
        S_chol = None
        if has_eq:
            AE = Sel @ (fe[:, None] * An)
            S = AE @ cho_solve(chol, AE.T)
            # Equality rows may be linearly dependent in the reduced space (e.g. hqp's
            # dynamics rows after the null-space hand-over): a relative δ keeps the Schur
            # complement definite; consistent dependent rows then get the min-norm Δν.
            S = S + jnp.diag(1.0 - fe_k) + 1e-13 * (1.0 + jnp.max(jnp.diag(S))) * jnp.eye(
                k_eq, dtype=dtype)
            S_chol = cho_factor(0.5 * (S + S.T), lower=True)
        # Predictor (affine scaling).
        aff = newton(x, s_u, s_l, z_u, z_l, rd, rpu, rpl, re, s_u * z_u * fu, s_l * z_l * fl,
                     chol, S_chol, An)
        _, dsu_a, dsl_a, dzu_a, dzl_a, _ = aff
        a_aff = jnp.minimum(
            jnp.minimum(max_step(s_u, dsu_a, fu), max_step(s_l, dsl_a, fl)),
            jnp.minimum(max_step(z_u, dzu_a, fu), max_step(z_l, dzl_a, fl)),
        )
        gap_aff = (jnp.sum(fu * (s_u + a_aff * dsu_a) * (z_u + a_aff * dzu_a))
                   + jnp.sum(fl * (s_l + a_aff * dsl_a) * (z_l + a_aff * dzl_a))) / n_ineq
        # Ratios and slacks are floored: once converged, s, z and the gap keep shrinking
        # geometrically and would reach subnormal numbers, which are ~100× slower on a CPU.
        sigma = jnp.clip(gap_aff / jnp.maximum(gap, _FLOOR), 1e-12, 1.0) ** 3
        # Corrector (Mehrotra): r_c = s z + Δs_aff Δz_aff − σ μ.
        rcu = fu * (s_u * z_u + dsu_a * dzu_a - sigma * gap)
        rcl = fl * (s_l * z_l + dsl_a * dzl_a - sigma * gap)
        dx, dsu, dsl, dzu, dzl, dnu = newton(x, s_u, s_l, z_u, z_l, rd, rpu, rpl, re, rcu, rcl,
                                            chol, S_chol, An)
        a = jnp.minimum(1.0, settings.step * jnp.minimum(
            jnp.minimum(max_step(s_u, dsu, fu), max_step(s_l, dsl, fl)),
            jnp.minimum(max_step(z_u, dzu, fu), max_step(z_l, dzl, fl)),
        ))
        new = (x + a * dx, s_u + a * dsu, s_l + a * dsl, z_u + a * dzu, z_l + a * dzl,
               nu + a * dnu)
        new = (new[0], jnp.maximum(new[1], _FLOOR), jnp.maximum(new[2], _FLOOR),
               jnp.maximum(new[3], _FLOOR), jnp.maximum(new[4], _FLOOR), new[5])
        finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(v)) for v in new]))
        keep = done | ~finite
        old = (x_, s_u_, s_l_, z_u_, z_l_, nu_)
        new = tuple(jnp.where(keep, o, v) for o, v in zip(old, new, strict=True))
        if hold:
            new = tuple(jnp.where(held, o + lax.stop_gradient(v - o), v)
                        for o, v in zip(old, new, strict=True))
        rd2, rpu2, rpl2, re2 = residuals(*new, D)
        gap2 = (jnp.sum(fu * new[1] * new[3]) + jnp.sum(fl * new[2] * new[4])) / n_ineq
        scale = 1.0 + qpmod._inf_norm(D[1]) + qpmod._inf_norm(new[0])
        res = jnp.maximum(jnp.maximum(qpmod._inf_norm(rd2), qpmod._inf_norm(rpu2)),
                          jnp.maximum(qpmod._inf_norm(rpl2), qpmod._inf_norm(re2)))
        conv = (res <= tol * scale) & (gap2 <= tol * scale)
        held = held | ((res <= _HOLD * scale) & (gap2 <= _HOLD * scale)) if hold else held
        return (*new, done | conv | ~finite, held)

    st = (x0, s_u, s_l, z_u, z_l, nu, jnp.zeros((), bool), jnp.zeros((), bool))
    if stop_when_done:
        # A frozen state is a fixed point of ``body`` (``keep``), so ending the loop there
        # changes no value; under vmap it runs until every problem is frozen (or ``iters``).
        _, st = lax.while_loop(lambda c: (c[0] < settings.iters) & ~c[1][6],
                               lambda c: (c[0] + 1, body(c[0], c[1])), (jnp.int32(0), st))
    else:
        st = lax.fori_loop(0, settings.iters, body, st)
    x, s_u, s_l, z_u, z_l, nu, _, _ = st
    # Back to the caller's scaling: y = ŷ r / c.
    y = (z_u - z_l + fe * (Sel.T @ nu)) * r / c

    def point(x_, y_):
        """(x, z, y, prim, dual, prim_tol, dual_tol) of a candidate."""
        z_, *res = qpmod._evaluate(qp, x_, y_)
        return (x_, z_, y_, *res)

    cand = point(x, y)
    polished = jnp.zeros((), bool)
    if settings.polish:
        # Identified active set: the larger of each complementary pair (s_i, z_i) says whether
        # row i is at its bound; equality rows are always held.
        lower = ml_ & (z_l > s_l)
        upper = mu_ & (z_u > s_u) & ~lower
        lower = lower | eq
        xp, yp, cert = qpmod.active_set_solve(qp, lower, upper, x_ref=x)
        if settings.polish_corrections:
            def correct(st):
                # A loop, not unrolled: the interior point is compiled into every cascade, and
                # four unrolled KKT solves made one QP's XLA:CPU compile ~34 % longer.
                return qpmod.corrected_solve(
                    qp, *st, lambda lo, up: qpmod.active_set_solve(qp, lo, up, x_ref=x),
                    settings.polish_corrections)

            # On one instance the corrections run only where the polish failed (under vmap
            # the conditional is a select and they always run).
            xp, yp, cert = jax.lax.cond(cert, lambda st: (st[0], st[1], st[4]), correct,
                                        (xp, yp, lower, upper, cert))
        pol = point(xp, yp)

        def kkt_error(c_):
            return jnp.maximum(c_[3] / (1.0 + c_[5]), c_[4] / (1.0 + c_[6]))

        # Kept only where it is also the better KKT point: on an ill-conditioned problem the
        # certificate's 1e-9 can be looser than what the interior point already reached.
        polished = cert & ok & (kkt_error(pol) <= kkt_error(cand))
        cand = tuple(jnp.where(polished, a, b) for a, b in zip(pol, cand, strict=True))
    x, z, y, prim, dual, ptol, dtol = cand
    # float32 cannot resolve residuals below ~1e-6 of the data's scale: its SOLVED test uses
    # tolerances of at least 1e-5 (float64 keeps the settings as given).
    e_abs = settings.eps_abs if f64 else max(settings.eps_abs, 1e-5)
    e_rel = settings.eps_rel if f64 else max(settings.eps_rel, 1e-5)
    solved = (prim <= e_abs + e_rel * ptol) & (dual <= e_abs + e_rel * dtol)
    ny = qpmod._inf_norm(y)
    yn = y / jnp.maximum(ny, 1e-300)
    cert = qpmod.ADMMSettings(eps_prim_inf=settings.eps_prim_inf)
    pinf, _ = qpmod._certificates(qp, jnp.zeros_like(x), yn, cert)
    cross = qpmod.crossed(l, u)
    if eq_rows:  # a declared equality row must hold finite l = u, else nothing is certified
        ie = np.asarray(eq_rows, dtype=int)
        solved = solved & jnp.all((l[ie] == u[ie]) & l_fin[ie])
    status = jnp.where(~ok, NON_FINITE, jnp.where(
        solved & ~cross, SOLVED,
        jnp.where((pinf & (ny > 1e6)) | cross, PRIMAL_INFEASIBLE, MAX_ITER)))
    x = jnp.where(ok, x, warm0.x)
    z = jnp.where(ok, z, warm0.z)
    y = jnp.where(ok, y, warm0.y)
    return QPSolution(x, z, y, jnp.where(ok, prim, 0.0), jnp.where(ok, dual, 0.0),
                      status.astype(jnp.int32), polished)


def _implicit_fwd(settings, eq_rows, stop_when_done, qp, warm):
    sol = _core(settings, qp, warm, eq_rows, stop_when_done)
    return sol, (qp, sol, warm)


@precision.highest
def _implicit_bwd(settings, eq_rows, stop_when_done, res, g):
    return qpmod._solve_implicit_bwd(settings, res, g)


_implicit = jax.custom_vjp(lambda s, e, stop, qp, warm: _core(s, qp, warm, e, stop),
                           nondiff_argnums=(0, 1, 2))
_implicit.defvjp(_implicit_fwd, _implicit_bwd)


@precision.highest
def solve(qp: QP, settings: IPMSettings = IPMSettings(), warm: QPState | None = None,
          eq_rows: tuple[int, ...] | None = None, stop_when_done: bool = False) -> QPSolution:
    """Solve ``min ½xᵀPx + qᵀx s.t. l ≤ Ax ≤ u`` with a fixed number of Newton steps (at most
    that many with ``stop_when_done``).

    Args:
        qp: the problem (see :class:`hqp_jax.qp.QP`).
        settings: static :class:`IPMSettings`.
        warm: optional start; only ``x`` is used (interior-point methods restart their slacks).
        eq_rows: static indices of the equality rows, which must hold finite ``l = u`` (else
            the status is not SOLVED); ``None`` detects ``l == u`` at run time (then every row
            takes part in the Schur complement).
        stop_when_done: static; end the Newton loop once the state is frozen (converged to
            ``tol``, or non-finite), at most ``settings.iters`` steps, instead of always
            running all of them. The same values: a frozen state is a fixed point of the
            step. Bit for bit where XLA compiles the two loops' arithmetic alike (with its
            default flags on a CPU: tests/test_ipm_early_stop.py; the test suite's LLVM -O0
            with the classic emitters rounds them differently). Under ``vmap`` the loop runs
            until every problem is frozen. A while loop, so reverse mode needs
            ``grad="implicit"`` or a caller that carries its own derivative (the cascade's
            fast-path fallback does).

    Returns:
        :class:`hqp_jax.qp.QPSolution` (``polished``: the active-set polish was accepted).
    """
    eq = None if eq_rows is None else tuple(int(i) for i in eq_rows)
    if settings.grad == "implicit":
        return _implicit(settings, eq, bool(stop_when_done), qp, warm)
    return _core(settings, qp, warm, eq, bool(stop_when_done))
