"""Two small array checks the control step makes on every call, in their cheapest exact form."""

from __future__ import annotations

import math

import numpy as np


def clip(values, low, high, out: np.ndarray | None = None) -> np.ndarray:
    """``np.clip(values, low, high)``: the same numbers from ``np.minimum(np.maximum(...))``, at a third of
    np.clip's call cost, which the environment pays several times per control step."""
    return np.minimum(np.maximum(values, low, out=out), high, out=out)


def all_finite(values: np.ndarray) -> bool:
    """Whether every entry of a small array is finite.  A finite sum proves it in one cheap pass (a NaN or inf
    entry makes the sum NaN or inf; Python floats overflow to inf without numpy's warning); only a sum that is
    not finite needs the exact element-wise check."""
    return math.isfinite(sum(values.tolist())) or bool(np.isfinite(values).all())
