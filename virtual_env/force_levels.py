"""Where a force trace crosses a level: the definitions a contraction's timing figures use.

One copy for the rig's recorded contractions (:mod:`hilctl.protocols.isometric`) and the fit's
simulated ones (:mod:`hilctl.virtual_env.preparation_fit`): a fit to a figure measured another way
would pull the model's timing off by the difference between the two definitions.
"""

from __future__ import annotations

import math

import numpy as np


def first_rise(t: np.ndarray, f: np.ndarray, start: int, level: float) -> float:
    """First time from ``t[start]`` at which ``f`` reaches ``level``, interpolated."""
    hits = np.flatnonzero(f[start:] >= level)
    if hits.size == 0:
        return math.nan
    j = start + int(hits[0])
    if j == start:
        return float(t[j])
    return interpolate(t, f, j - 1, level)


def final_fall(t: np.ndarray, f: np.ndarray, level: float) -> float:
    """Time at which ``f`` last drops below ``level``; NaN if it ends the record above it."""
    above = np.flatnonzero(f >= level)
    if above.size == 0 or above[-1] == len(f) - 1:
        return math.nan
    return interpolate(t, f, int(above[-1]), level)


def interpolate(t: np.ndarray, f: np.ndarray, j: int, level: float) -> float:
    """Where the segment from sample ``j`` to ``j + 1`` crosses ``level``."""
    f0, f1 = f[j], f[j + 1]
    return float(t[j] + (level - f0) / (f1 - f0) * (t[j + 1] - t[j]))
