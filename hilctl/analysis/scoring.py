"""A trial log scored after the fact: docs/design/model.md §9's metrics, hop by hop, its return
map, timing.

The metrics are :func:`hilctl.virtual_env.metrics.trial_metrics` on the logged columns, so a log
scores exactly as the simulation that wrote it. The return map (apex n+1 against apex n) says
whether the hopping is self-stabilising: near its fixed point a slope inside (−1, 1) means a
disturbance of the apex shrinks from hop to hop.

A damaged or cut-short file is refused (TrialFileError, naming the first tick it lacks): scored,
part of a trial would read as the trial. A readable file that holds less than the trial ran is
scored with a ``note`` saying so.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Collection
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hilctl.recording.trial_log import TrialFileError, TrialLog, read_trial_log
from hilctl.runtime.hop_trend import hop_trend
from hilctl.runtime.safety import LIMIT_REASON_NAMES, with_fault_words
from hilctl.virtual_env.controller import Phase
from hilctl.virtual_env.metrics import trial_metrics
from hilctl.virtual_env.params import ModelParams

_PERCENTILES = {"p50": 50.0, "p99": 99.0, "p999": 99.9}
#: Below this spread of apexes (m) a line through the return map is not determined.
_MIN_APEX_SPREAD_M = 1e-9


@dataclass(frozen=True)
class TrialAnalysis:
    """Everything ``hilctl analyze`` reports about one trial."""

    params: ModelParams
    initial_height_m: float
    metrics: dict
    hops: list[dict]
    return_map: dict
    timing: dict | None
    note: str | None = None  # why the file may hold less than the trial ran (TrialLog.partial)
    faults: list[dict] = field(default_factory=list)  # the trial's fault events, in words
    hop_trend: dict | None = None  # the first hops against the last (hop_trend.hop_trend)

    def summary(self) -> dict:
        """The ``analyze --json`` object: ``simulate --json``'s keys plus the analyses."""
        return {**self.metrics, "initial_height_m": self.initial_height_m, "hops": self.hops,
                "return_map": self.return_map, "timing": self.timing,
                "faults": self.faults, "hop_trend": self.hop_trend,
                "complete": self.note is None, "note": self.note}


#: The tick columns scoring reads (besides tick and phase): a long trial's other columns are
#: parsed and dropped as the file is read.
SCORED_COLUMNS = ("y_m", "ydot_m_per_s", "force_n", "stim", "model_time_s", "lateness_us",
                  "tet_us", "lag_ticks")


def analyze_file(path: str | Path, columns: Collection[str] | None = None
                 ) -> tuple[TrialLog, TrialAnalysis]:
    """Read and score one file, keeping the tick ``columns`` named (all when None, as the
    figures need; :data:`SCORED_COLUMNS` is what the scores need); TrialFileError if it is
    damaged or cut short."""
    log = read_trial_log(path, columns)
    if (problem := log.problem()) is not None:
        raise TrialFileError(problem)
    return log, analyze_log(log)


def analyze_log(log: TrialLog) -> TrialAnalysis:
    if "hilctl.params" not in log.metadata:
        raise ValueError("the log has no hilctl.params metadata record (not a hilctl trial)")
    params = ModelParams.model_validate(log.metadata["hilctl.params"])
    columns = with_model_time(log.columns, params.dt_s)
    phase = columns["phase"]
    collapsed = bool(phase.size and phase[-1] == Phase.COLLAPSED)
    metrics = trial_metrics(columns, params, collapsed)
    trial_meta = log.metadata.get("hilctl.trial", {})
    y0 = float(trial_meta.get("initial_height_m", columns["y_m"][0] if phase.size else math.nan))
    hops = hop_table(columns, params, [y0 - params.landing_height_m, *metrics["apex_heights_m"]])
    trend = hop_trend(metrics["apex_heights_m"], [h["peak_force_n"] for h in hops
                                                  if h["complete"]])
    return TrialAnalysis(params, y0, metrics, hops, return_map(metrics["apex_heights_m"]),
                         timing_summary(log, params.dt_s), log.partial(),
                         trial_faults(log.events, trend), trend)


def trial_faults(events: list[dict], trend: dict | None) -> list[dict]:
    """The fault events' objects, in words; a limit that tripped after the preparation
    fatigued says so with the file's own trend, also in files written before the loop said it."""
    faults = []
    for event in events:
        if event.get("kind") != "fault":
            continue
        fault = dict(event.get("detail") or {})
        if ("fatigue" not in fault and trend is not None and trend["fatigued"]
                and fault.get("reason") in LIMIT_REASON_NAMES):
            fault["fatigue"] = trend
        faults.append(with_fault_words(fault))
    return faults


def with_model_time(columns: dict[str, np.ndarray], dt_s: float) -> dict[str, np.ndarray]:
    """The columns, with model time rebuilt from the phases when the log does not carry it.

    Model time advances by dt on every tick except EXT_FLIGHT and COLLAPSED; the running sum is
    accumulated in tick order, as the controller does, so it is bit-identical to the original.
    """
    if "model_time_s" in columns:
        return columns
    phase = columns["phase"]
    moving = (phase != Phase.EXT_FLIGHT) & (phase != Phase.COLLAPSED)
    steps = np.where(moving, dt_s, 0.0)
    model_time = np.concatenate(([0.0], np.cumsum(steps)[:-1])) if phase.size else steps
    return {**columns, "model_time_s": model_time}


def hop_table(columns: dict[str, np.ndarray], params: ModelParams, apexes_m: list[float]
              ) -> list[dict]:
    """One row per hop: the flight that ends in a touchdown (with its apex), then the stance.

    Hop 0 is the drop from the initial height; hop n ≥ 1 starts at the n-th take-off, so its
    flight holds the n-th apex. ``apexes_m[n]`` is hop n's apex above landing (for hop 0, the
    drop height). Times are in model time (EXT_FLIGHT excluded).
    """
    phase = columns["phase"]
    if not phase.size:
        return []
    dt = params.dt_s
    stance = phase == Phase.STANCE
    takeoff = np.flatnonzero(stance[:-1] & (phase[1:] == Phase.FLIGHT)) + 1
    bounds = [0, *takeoff.tolist(), len(phase)]
    force = columns["force_n"]
    stim = columns.get("stim")
    rows = []
    for n, (a, b) in enumerate(itertools.pairwise(bounds)):
        on_ground = stance[a:b]
        has_stance = bool(on_ground.any())
        apex = apexes_m[n] if n < len(apexes_m) else math.nan
        rows.append({
            "hop": n,
            "start_tick": a,
            "apex_m": apex,
            "flight_time_s": float(np.count_nonzero(phase[a:b] == Phase.FLIGHT)) * dt,
            "contact_time_s": float(np.count_nonzero(on_ground)) * dt,
            "peak_force_n": float(force[a:b][on_ground].max()) if has_stance else math.nan,
            "peak_stim": (float(stim[a:b][on_ground].max()) if has_stance and stim is not None
                          else math.nan),
            "complete": n < len(bounds) - 2,
        })
    return rows


def return_map(apexes_m: list[float]) -> dict:
    """Least-squares line apex[n+1] = m·apex[n] + b over the hops after the first.

    The first apex carries the drop height's transient, so it is left out. The fixed point is
    b / (1 − m); the hopping is locally stable when |m| < 1.
    """
    a = np.asarray(apexes_m, dtype=float)[1:]
    x, y = a[:-1], a[1:]
    result = {"pairs": int(x.size), "slope": math.nan, "intercept_m": math.nan,
              "fixed_point_m": math.nan, "stable": None}
    if x.size < 2 or float(np.ptp(x)) < _MIN_APEX_SPREAD_M:
        return result
    slope, intercept = (float(v) for v in np.polyfit(x, y, 1))
    result.update(slope=slope, intercept_m=intercept,
                  fixed_point_m=intercept / (1.0 - slope) if slope != 1.0 else math.nan,
                  stable=abs(slope) < 1.0)
    return result


def timing_summary(log: TrialLog, dt_s: float) -> dict | None:
    """Wake lateness and tick execution time (TET) percentiles, and overruns; real-time logs only.

    An overrun is a tick whose TET exceeded the tick period, and, where the loop logs them,
    an ``overrun`` event.
    """
    cols = log.columns
    if "lateness_us" not in cols and "tet_us" not in cols:
        return None
    summary: dict = {}
    for name in ("lateness_us", "tet_us"):
        if name in cols and cols[name].size:
            values = cols[name].astype(float)
            summary[name] = {**{k: float(np.percentile(values, q))
                                for k, q in _PERCENTILES.items()},
                             "max": float(values.max())}
    budget_us = dt_s * 1e6
    summary["ticks_over_budget"] = (int(np.count_nonzero(cols["tet_us"] > budget_us))
                                    if "tet_us" in cols else None)
    summary["overrun_events"] = sum(1 for e in log.events if e.get("kind") == "overrun")
    # the share of samples that already reflected the previous tick's setpoint (phase_lock.py)
    summary["one_period_share"] = (float(np.mean(cols["lag_ticks"] == 0))
                                   if "lag_ticks" in cols and cols["lag_ticks"].size else None)
    return summary
