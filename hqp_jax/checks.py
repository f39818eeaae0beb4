"""Construction- and trace-time checks: what is known before anything runs.

A check of a user's number (a gain, a duration, spline knots) can run only when the number is
concrete; under ``jit``/``vmap``/``grad`` it is a tracer and the check is skipped (the
compiled path reports bad values through its status bits instead). Which named ``vmap`` axes
enclose a computation is known while it is traced (:func:`bound_axis`).
"""

from __future__ import annotations

import jax
import numpy as np


def concrete(x) -> np.ndarray | None:
    """``x`` as a float numpy array, or ``None`` when it is traced."""
    try:
        return np.asarray(x, dtype=float)
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
        return None


def bound_axis(name: str | None) -> str | None:
    """``name`` when the current trace binds that axis name, else ``None``.

    A trace-time question (``jax.lax.axis_size`` raises ``NameError`` for an unbound name):
    lets a controller built for a named batch axis (``CascadeConfig.batch_axis``) run as a
    single instance or under a plain ``vmap`` too, on its per-instance path. Any bound name
    counts, a ``shard_map``/``pmap`` axis too: name the env axis only on the env ``vmap``.
    """
    if name is None:
        return None
    try:
        jax.lax.axis_size(name)
    except NameError:
        return None
    return name
