"""Construction-time input checks: the values known before anything is traced.

A check of a user's number (a gain, a duration, spline knots) can run only when the number is
concrete; under ``jit``/``vmap``/``grad`` it is a tracer and the check is skipped (the
compiled path reports bad values through its status bits instead).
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
