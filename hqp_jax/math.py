"""Rotation utilities on SO(3), safe under ``jit``, ``vmap`` and ``grad``.

Conventions:
  * Quaternions are ``(w, x, y, z)`` (MuJoCo order), Hamilton product, and ``quat_to_mat(q)``
    gives the matrix ``R`` that maps body-frame vectors to world (MuJoCo's ``xmat`` from
    ``xquat``).
  * Rotation vectors ``phi = theta * n`` (axis ``n``, angle ``theta`` [rad]); ``so3_exp`` is
    Rodrigues' formula, ``so3_log`` returns ``theta`` in ``[0, pi]``.
  * Every function accepts leading batch dimensions (``(..., 3)``, ``(..., 3, 3)``,
    ``(..., 4)``) and keeps the input dtype (float32 or float64).

Removable singularities (``sin(theta) / theta`` at ``theta = 0``) are evaluated with the
double-``where`` trick: the unselected branch is fed a harmless argument, so neither the value
nor any derivative (of any order) of the selected branch is polluted by ``0 / 0``. Near
``theta = pi`` the logarithm goes through a Shepperd quaternion extraction, which never divides
by a small number, so it is accurate and has finite derivatives there too.
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import Array

__all__ = [
    "mat_to_quat",
    "orientation_error",
    "quat_conj",
    "quat_mul",
    "quat_to_mat",
    "skew",
    "so3_exp",
    "so3_left_jacobian",
    "so3_log",
    "vee",
]

# Below these squared arguments the Taylor branches are used. With the terms kept below, the
# truncation error is < 1e-17 (relative) in both branches, i.e. below float64 round-off, and the
# closed-form branch is only evaluated where its derivatives do not suffer from cancellation.
_SINC_SMALL_SQ = 1e-2
_ATAN_SMALL_SQ = 1e-4


def skew(v: Array) -> Array:
    """Cross-product matrix ``[v]_x`` with ``[v]_x u = v x u``.

    Args:
      v: ``(..., 3)`` vector.

    Returns:
      ``(..., 3, 3)`` skew-symmetric matrix.
    """
    v = jnp.asarray(v)
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    o = jnp.zeros_like(x)
    rows = [
        jnp.stack([o, -z, y], axis=-1),
        jnp.stack([z, o, -x], axis=-1),
        jnp.stack([-y, x, o], axis=-1),
    ]
    return jnp.stack(rows, axis=-2)


def vee(W: Array) -> Array:
    """Inverse of :func:`skew` applied to the skew-symmetric part of ``W``.

    Args:
      W: ``(..., 3, 3)`` matrix.

    Returns:
      ``(..., 3)`` vector ``w`` with ``[w]_x = (W - W^T) / 2``.
    """
    W = jnp.asarray(W)
    return 0.5 * jnp.stack(
        [
            W[..., 2, 1] - W[..., 1, 2],
            W[..., 0, 2] - W[..., 2, 0],
            W[..., 1, 0] - W[..., 0, 1],
        ],
        axis=-1,
    )


def _sinc_sq(x2: Array) -> Array:
    """``sin(x) / x`` as a function of ``x2 = x**2`` (smooth, all derivatives finite at 0)."""
    small = x2 < _SINC_SMALL_SQ
    x = jnp.sqrt(jnp.where(small, jnp.ones_like(x2), x2))
    taylor = 1.0 + x2 * (-1.0 / 6.0 + x2 * (1.0 / 120.0 + x2 * (-1.0 / 5040.0 + x2 / 362880.0)))
    return jnp.where(small, taylor, jnp.sin(x) / x)


def so3_exp(phi: Array) -> Array:
    """Exponential map: rotation vector -> rotation matrix (Rodrigues).

    ``R = I + A [phi]_x + B [phi]_x^2`` with ``A = sin(t)/t``, ``B = (1 - cos t)/t^2
    = sinc(t/2)^2 / 2``, ``t = |phi|``. The half-angle form of ``B`` avoids the cancellation in
    ``1 - cos t``.

    Args:
      phi: ``(..., 3)`` rotation vector [rad].

    Returns:
      ``(..., 3, 3)`` rotation matrix.
    """
    phi = jnp.asarray(phi)
    t2 = jnp.sum(phi * phi, axis=-1)
    A = _sinc_sq(t2)[..., None, None]
    B = 0.5 * (_sinc_sq(0.25 * t2) ** 2)[..., None, None]
    K = skew(phi)
    eye = jnp.eye(3, dtype=phi.dtype)
    return eye + A * K + B * (K @ K)


def so3_left_jacobian(phi: Array) -> Array:
    """Left Jacobian of SO(3): ``d/dt exp(phi) = [J_l(phi) dphi/dt]_x exp(phi)``.

    ``J_l = I + B [phi]_x + C [phi]_x^2`` with ``B = (1 - cos t)/t^2 = sinc(t/2)^2 / 2`` and
    ``C = (t - sin t)/t^3 = (1 - sinc t)/t^2``, ``t = |phi|``; ``C`` uses its Taylor series
    ``1/6 - t^2/120 + t^4/5040 - t^6/362880`` for small ``t``. So for ``R(t) = exp(phi(t)) R0``
    the world angular velocity is ``omega = J_l(phi) dphi/dt``.

    Args:
      phi: ``(..., 3)`` rotation vector [rad].

    Returns:
      ``(..., 3, 3)`` matrix (``I`` at ``phi = 0``; singular at ``|phi| = 2 pi k``, ``k >= 1``).
    """
    phi = jnp.asarray(phi)
    t2 = jnp.sum(phi * phi, axis=-1)
    small = t2 < _SINC_SMALL_SQ
    t2_safe = jnp.where(small, jnp.ones_like(t2), t2)
    taylor = 1.0 / 6.0 + t2 * (-1.0 / 120.0 + t2 * (1.0 / 5040.0 - t2 / 362880.0))
    C = jnp.where(small, taylor, (1.0 - _sinc_sq(t2_safe)) / t2_safe)[..., None, None]
    B = 0.5 * (_sinc_sq(0.25 * t2) ** 2)[..., None, None]
    K = skew(phi)
    return jnp.eye(3, dtype=phi.dtype) + B * K + C * (K @ K)


def quat_to_mat(q: Array) -> Array:
    """Quaternion ``(w, x, y, z)`` -> rotation matrix (MuJoCo ``mju_quat2Mat``).

    The quaternion need not be unit: the formula uses ``s = 2 / |q|^2``, so ``q`` and ``c q``
    give the same rotation (``q != 0``).

    Args:
      q: ``(..., 4)`` quaternion.

    Returns:
      ``(..., 3, 3)`` rotation matrix.
    """
    q = jnp.asarray(q)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    s = 2.0 / jnp.sum(q * q, axis=-1)
    rows = [
        jnp.stack([1.0 - s * (y * y + z * z), s * (x * y - w * z), s * (x * z + w * y)], -1),
        jnp.stack([s * (x * y + w * z), 1.0 - s * (x * x + z * z), s * (y * z - w * x)], -1),
        jnp.stack([s * (x * z - w * y), s * (y * z + w * x), 1.0 - s * (x * x + y * y)], -1),
    ]
    return jnp.stack(rows, axis=-2)


def mat_to_quat(R: Array) -> Array:
    """Rotation matrix -> unit quaternion ``(w, x, y, z)`` with ``w >= 0``.

    Shepperd's method: of the four candidate square roots ``1 + tr R`` and
    ``1 + 2 R_ii - tr R`` the largest is used, which is always ``>= 2/3``, so there is no
    division by a small number anywhere (in particular not at angle ``pi``). The unused
    candidates are fed a harmless ``1`` (double ``where``) so their derivatives stay finite.
    The sign is fixed to ``w >= 0`` (angle in ``[0, pi]``); MuJoCo does not fix it, so compare
    quaternions up to sign.

    Args:
      R: ``(..., 3, 3)`` rotation matrix.

    Returns:
      ``(..., 4)`` unit quaternion.
    """
    R = jnp.asarray(R)
    r00, r01, r02 = R[..., 0, 0], R[..., 0, 1], R[..., 0, 2]
    r10, r11, r12 = R[..., 1, 0], R[..., 1, 1], R[..., 1, 2]
    r20, r21, r22 = R[..., 2, 0], R[..., 2, 1], R[..., 2, 2]
    tr = r00 + r11 + r22
    k = jnp.argmax(jnp.stack([tr, r00, r11, r22], axis=-1), axis=-1)
    radicands = [1.0 + tr, 1.0 + r00 - r11 - r22, 1.0 - r00 + r11 - r22, 1.0 - r00 - r11 + r22]
    one = jnp.ones_like(tr)
    s = [2.0 * jnp.sqrt(jnp.where(k == i, rad, one)) for i, rad in enumerate(radicands)]
    cands = [
        jnp.stack([0.25 * s[0], (r21 - r12) / s[0], (r02 - r20) / s[0], (r10 - r01) / s[0]], -1),
        jnp.stack([(r21 - r12) / s[1], 0.25 * s[1], (r01 + r10) / s[1], (r02 + r20) / s[1]], -1),
        jnp.stack([(r02 - r20) / s[2], (r01 + r10) / s[2], 0.25 * s[2], (r12 + r21) / s[2]], -1),
        jnp.stack([(r10 - r01) / s[3], (r02 + r20) / s[3], (r12 + r21) / s[3], 0.25 * s[3]], -1),
    ]
    kk = k[..., None]
    q = jnp.where(
        kk == 0, cands[0], jnp.where(kk == 1, cands[1], jnp.where(kk == 2, cands[2], cands[3]))
    )
    # Re-normalise: absorbs round-off of a slightly non-orthonormal R; |q| >= 1/2 here.
    q = q / jnp.linalg.norm(q, axis=-1, keepdims=True)
    return jnp.where(q[..., :1] < 0, -q, q)


def quat_mul(p: Array, q: Array) -> Array:
    """Hamilton product ``p * q`` (``quat_to_mat(p*q) = quat_to_mat(p) @ quat_to_mat(q)``).

    Args:
      p: ``(..., 4)`` quaternion ``(w, x, y, z)``.
      q: ``(..., 4)`` quaternion ``(w, x, y, z)``.

    Returns:
      ``(..., 4)`` quaternion.
    """
    p, q = jnp.asarray(p), jnp.asarray(q)
    pw, pv = p[..., :1], p[..., 1:]
    qw, qv = q[..., :1], q[..., 1:]
    w = pw * qw - jnp.sum(pv * qv, axis=-1, keepdims=True)
    v = pw * qv + qw * pv + jnp.cross(pv, qv)
    return jnp.concatenate([w, v], axis=-1)


def quat_conj(q: Array) -> Array:
    """Conjugate ``(w, -x, -y, -z)`` (the inverse rotation for a unit quaternion).

    Args:
      q: ``(..., 4)`` quaternion.

    Returns:
      ``(..., 4)`` quaternion.
    """
    q = jnp.asarray(q)
    return jnp.concatenate([q[..., :1], -q[..., 1:]], axis=-1)


def so3_log(R: Array) -> Array:
    """Logarithm map: rotation matrix -> rotation vector with angle in ``[0, pi]``.

    Computed from the Shepperd quaternion ``q = (w, v)``, ``w >= 0``:
    ``phi = 2 atan2(|v|, w) v / |v|``. The factor ``f = 2 atan2(n, w) / n`` uses its Taylor
    series ``(2/w)(1 - x/3 + x^2/5 - x^3/7 + x^4/9)``, ``x = n^2 / w^2``, for small ``n``, so the
    gradient at the identity is finite (it is ``2 dv``, as it should be). At angle ``pi``
    (``w = 0``) the axis sign is arbitrary; the value is still a valid logarithm and the
    derivatives are finite.

    Args:
      R: ``(..., 3, 3)`` rotation matrix.

    Returns:
      ``(..., 3)`` rotation vector [rad], ``|phi| <= pi``.
    """
    q = mat_to_quat(R)
    w, v = q[..., 0], q[..., 1:]
    n2 = jnp.sum(v * v, axis=-1)
    small = n2 < _ATAN_SMALL_SQ
    n = jnp.sqrt(jnp.where(small, jnp.ones_like(n2), n2))
    # In the small branch w = sqrt(1 - n2) >= 0.99995, so 1 / w is safe; guard it anyway so the
    # unselected branch never divides by zero at angle pi.
    w_safe = jnp.where(small, w, jnp.ones_like(w))
    x = n2 / (w_safe * w_safe)
    taylor = (2.0 / w_safe) * (
        1.0 + x * (-1.0 / 3.0 + x * (1.0 / 5.0 + x * (-1.0 / 7.0 + x / 9.0)))
    )
    f = jnp.where(small, taylor, 2.0 * jnp.arctan2(n, w) / n)
    return f[..., None] * v


def orientation_error(R_d: Array, R: Array) -> Array:
    """World-frame rotation vector taking ``R`` to ``R_d``: ``so3_log(R_d R^T)``.

    ``R_d = so3_exp(e) @ R``. Its rate satisfies ``J_l(e) de/dt = omega_d - exp(e) omega``
    with the left Jacobian ``J_l`` of SO(3) (``J_l(0) = I``), i.e. ``de/dt = omega_d - omega``
    to first order in ``e``; this is why a PD law on ``e`` with angular-velocity damping
    ``omega_d - omega`` is the usual task-space orientation servo (paper eq. 21).

    Args:
      R_d: ``(..., 3, 3)`` desired orientation.
      R: ``(..., 3, 3)`` current orientation.

    Returns:
      ``(..., 3)`` rotation vector [rad], world frame, ``|e| <= pi``.
    """
    R_d, R = jnp.asarray(R_d), jnp.asarray(R)
    return so3_log(R_d @ jnp.swapaxes(R, -1, -2))
