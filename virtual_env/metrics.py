"""The metrics of docs/design/model.md §9, computed from a trial's time series.

They take plain numpy columns, so the same code scores an offline simulation, a real-time trial
read back from its MCAP file, and a replay.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

from hilctl.virtual_env.controller import Phase
from hilctl.virtual_env.leg import Leg
from hilctl.virtual_env.params import ModelParams

_STEADY_HOPS = 5
_MAX_CYCLE = 4
_CYCLE_TOL_M = 1e-3
_CYCLE_TOL_REL = 0.02
_LOBE_GRID = 200


def trial_metrics(columns: Mapping[str, np.ndarray], params: ModelParams, collapsed: bool
                  ) -> dict:
    """Every §9 metric, with the JSON keys of ``hilctl simulate --json`` (NaN where undefined)."""
    phase = np.asarray(columns["phase"])
    y = np.asarray(columns["y_m"])
    ydot = np.asarray(columns["ydot_m_per_s"])
    g = params.g_m_per_s2
    y_land = params.landing_height_m

    apexes = apex_heights(phase, y, ydot, g) - y_land
    steady = apexes[-_STEADY_HOPS:]
    leg_force = _leg_force(params, np.asarray(columns["force_n"]), y)
    stance = last_complete_stance(phase)
    loop = work_loop(leg_force, y, y_land, stance)
    if stance is not None:
        x = y_land - y[stance]
        max_compression_m = float(x.max())
        stiffness = float(leg_force[stance].max()) / max_compression_m
    else:
        max_compression_m = stiffness = math.nan
    return {
        "steady_apex_m": float(steady.mean()) if steady.size else math.nan,
        "apex_spread_m": float(steady.max() - steady.min()) if steady.size else math.nan,
        "apex_heights_m": [float(a) for a in apexes],
        "cycle": cycle_period(apexes),
        "hop_frequency_hz": hop_frequency(phase, np.asarray(columns["model_time_s"])),
        "leg_stiffness_n_per_m": stiffness,
        "max_compression": max_compression_m / y_land,
        "collapsed": bool(collapsed),
        "ticks": len(phase),
        "work_loop": loop,
    }


def apex_heights(phase: np.ndarray, y: np.ndarray, ydot: np.ndarray, g: float) -> np.ndarray:
    """y + ẏ²/2g at each flight tick where ẏ turns from rising to falling (one per hop)."""
    flight = phase == Phase.FLIGHT
    turn = np.flatnonzero(flight[1:] & flight[:-1] & (ydot[:-1] > 0.0) & (ydot[1:] <= 0.0)) + 1
    return y[turn] + ydot[turn] ** 2 / (2.0 * g)


def cycle_period(apexes: np.ndarray) -> int:
    """Smallest p ≤ 4 with |apex_i − apex_{i−p}| < max(1 mm, 2 %) over the last 3p hops; else 0."""
    for p in range(1, _MAX_CYCLE + 1):
        if apexes.size < 4 * p:
            break
        recent = apexes[-3 * p:]
        earlier = apexes[-4 * p:-p]
        tol = np.maximum(_CYCLE_TOL_M, _CYCLE_TOL_REL * np.abs(recent))
        if np.all(np.abs(recent - earlier) < tol):
            return p
    return 0


def touchdown_ticks(phase: np.ndarray) -> np.ndarray:
    """Ticks at which the hopper left FLIGHT for the ground (STANCE or EXT_FLIGHT)."""
    landed = (phase == Phase.STANCE) | (phase == Phase.EXT_FLIGHT)
    return np.flatnonzero((phase[:-1] == Phase.FLIGHT) & landed[1:]) + 1


def hop_frequency(phase: np.ndarray, model_time_s: np.ndarray) -> float:
    """1 / mean of the last five touchdown-to-touchdown periods, in model time."""
    td = touchdown_ticks(phase)
    periods = np.diff(model_time_s[td])[-_STEADY_HOPS:]
    return float(1.0 / periods.mean()) if periods.size else math.nan


def last_complete_stance(phase: np.ndarray) -> slice | None:
    """The last run of STANCE ticks that ended in a take-off."""
    stance = (phase == Phase.STANCE).astype(np.int8)
    edges = np.diff(stance)
    starts = np.flatnonzero(edges == 1) + 1
    ends = np.flatnonzero((edges == -1) & (phase[1:] == Phase.FLIGHT)) + 1
    if not ends.size:
        return None
    end = ends[-1]
    before = starts[starts < end]
    return slice(int(before[-1]), int(end)) if before.size else None


def work_loop(leg_force_n: np.ndarray, y: np.ndarray, y_land: float, stance: slice | None
              ) -> dict:
    """Leg work loop of one stance: F_leg against compression x = y_land − y
    (docs/design/model.md §9)."""
    keys = ("w_in_j", "w_out_j", "net_j", "lobe_absorb_j", "lobe_return_j", "hysteresis",
            "linearity_r2")
    if stance is None or stance.stop - stance.start < 4:
        return dict.fromkeys(keys, math.nan)
    f = leg_force_n[stance]
    x = y_land - y[stance]
    turn = int(np.argmax(x))
    x_load, f_load = x[: turn + 1], f[: turn + 1]
    x_unload, f_unload = x[turn:], f[turn:]
    w_in = float(np.trapezoid(f_load, x_load))
    w_out = -float(np.trapezoid(f_unload, x_unload))
    grid = np.linspace(max(x_load.min(), x_unload.min()), x[turn], _LOBE_GRID)
    load_on_grid = _branch_on_grid(x_load, f_load, grid)
    unload_on_grid = _branch_on_grid(x_unload, f_unload, grid)
    diff = load_on_grid - unload_on_grid
    absorb = float(np.trapezoid(np.maximum(diff, 0.0), grid))
    ret = float(np.trapezoid(np.maximum(-diff, 0.0), grid))
    slope, intercept = np.polyfit(x, f, 1)
    residual = f - (slope * x + intercept)
    total = float(np.sum((f - f.mean()) ** 2))
    return {
        "w_in_j": w_in,
        "w_out_j": w_out,
        "net_j": w_in - w_out,
        "lobe_absorb_j": absorb,
        "lobe_return_j": ret,
        "hysteresis": (absorb + ret) / w_in if w_in > 0.0 else math.nan,
        "linearity_r2": 1.0 - float(np.sum(residual**2)) / total if total > 0.0 else math.nan,
    }


def _branch_on_grid(x: np.ndarray, f: np.ndarray, grid: np.ndarray) -> np.ndarray:
    order = np.argsort(x, kind="stable")
    return np.interp(grid, x[order], f[order])


def _leg_force(params: ModelParams, force_n: np.ndarray, y: np.ndarray) -> np.ndarray:
    """F_leg = r F / (L_s cos(θ/2)) for every tick (0 off the ground)."""
    leg = Leg(params)
    q = np.clip(y * leg.half_inv_ls, -1.0, 1.0)
    cos_half = np.sqrt(np.maximum(1.0 - q * q, 1e-12))
    return leg.r * force_n / (params.segment_length_m * cos_half)
