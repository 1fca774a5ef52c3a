"""Isometric contractions (twitch, tetanus): their schedule and their metrics.

The same functions score an offline contraction and one recorded on the rig, so the registry
holds comparable numbers: peak force above the pre-stimulus baseline, time to peak from the first
pulse, 10–90 % rise time, 90–10 % relaxation time and half-relaxation time (NaN where the trace
does not reach the level — a tetanus recorded without enough relaxation, for instance); for a
train, its plateau (the mean force over the train's second half) and ripple ((max − min)/mean
there), the figures a force–frequency curve is made of.
"""

from __future__ import annotations

import math

import numpy as np

from hilctl.virtual_env.force_levels import final_fall, first_rise

#: Quiet recording before the first pulse, for the force baseline.
PRE_STIMULUS_S = 0.02


def contraction_metrics(time_s: np.ndarray, force_n: np.ndarray, onset_s: float,
                        last_pulse_s: float | None = None, train_end_s: float | None = None
                        ) -> dict[str, float]:
    """Metrics of a force trace whose pulses run from ``onset_s`` to ``last_pulse_s``.

    Relaxation is taken on the final descent, so the ripple of an unfused tetanus does not count
    as relaxing; half-relaxation runs from the later of the peak and the last pulse. With
    ``train_end_s`` (one pulse period after the last pulse) the plateau and ripple are measured
    over the train's second half.
    """
    t = np.asarray(time_s, dtype=float)
    f = np.asarray(force_n, dtype=float)
    before = f[t < onset_s]
    baseline = float(before.mean()) if before.size else float(f[0])
    active = f - baseline
    after = np.flatnonzero(t >= onset_s)
    nan = math.nan
    if after.size == 0 or active[after].max() <= 0.0:
        return {"baseline_force_n": baseline, "peak_force_n": 0.0, "time_to_peak_s": nan,
                "rise_time_s": nan, "relaxation_time_s": nan, "half_relaxation_s": nan}
    k_peak = int(after[0] + np.argmax(active[after]))
    peak = float(active[k_peak])
    t_peak = float(t[k_peak])
    rise = first_rise(t, active, after[0], 0.9 * peak) - first_rise(t, active, after[0],
                                                                       0.1 * peak)
    end = max(t_peak, onset_s if last_pulse_s is None else last_pulse_s)
    plateau = _plateau(t, active, onset_s, train_end_s) if train_end_s is not None else {}
    return {**plateau,
        "baseline_force_n": baseline,
        "peak_force_n": peak,
        "time_to_peak_s": t_peak - onset_s,
        "rise_time_s": rise,
        "relaxation_time_s": final_fall(t, active, 0.1 * peak) - final_fall(t, active,
                                                                             0.9 * peak),
        "half_relaxation_s": final_fall(t, active, 0.5 * peak) - end,
    }


def _plateau(t: np.ndarray, active: np.ndarray, onset_s: float, train_end_s: float
             ) -> dict[str, float]:
    window = active[(t >= 0.5 * (onset_s + train_end_s)) & (t < train_end_s)]
    mean = float(window.mean()) if window.size else 0.0
    ripple = float((window.max() - window.min()) / mean) if mean > 0.0 else math.nan
    return {"plateau_force_n": mean, "ripple": ripple}


def isometric_recording(rate_pps: float | None, train_s: float | None, duration_s: float,
                        dt_s: float) -> tuple[float, frozenset[int], float]:
    """(record length, pulse ticks, last pulse time) of a contraction run through the loop:
    ``PRE_STIMULUS_S`` of baseline, then the pulse train on ticks, recorded for ``duration_s``."""
    times = pulse_times(rate_pps, train_s)
    ticks = frozenset(round((PRE_STIMULUS_S + t) / dt_s) for t in times)
    return PRE_STIMULUS_S + duration_s, ticks, PRE_STIMULUS_S + times[-1]


def isometric_results(time_s: np.ndarray, force_n: np.ndarray, last_pulse_s: float,
                      rate_pps: float | None = None) -> dict[str, float]:
    """Twitch/tetanus metrics of a contraction recorded by :func:`isometric_recording`; a
    tetanus at ``rate_pps`` also gets its plateau and ripple."""
    train_end_s = last_pulse_s + 1.0 / rate_pps if rate_pps else None
    return contraction_metrics(time_s, force_n, PRE_STIMULUS_S, last_pulse_s, train_end_s)


def pulse_amplitude_mv(amplitude_v: float | None) -> int | None:
    """A contraction's pulse amplitude for the stimulator (None: the configured one)."""
    return None if amplitude_v is None else round(amplitude_v * 1e3)


def pulse_times(rate_pps: float | None, train_s: float | None) -> list[float]:
    """Pulse times from the first pulse: one for a twitch, ``rate·train`` for a tetanus."""
    if not rate_pps:
        return [0.0]
    count = max(1, math.floor((train_s or 0.0) * rate_pps + 1e-9))
    return [i / rate_pps for i in range(count)]
