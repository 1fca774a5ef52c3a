"""Fit the preparation model to a calibration: what this muscle will do on the rig.

The hopper model's first-order activation cannot follow a pulse-driven muscle (a quick study fitted
its time constant to a tetanus rise, and the model still missed the HIL's hops by 12–57 %), so the
model takes the preparation's own structure (:class:`hilctl.virtual_env.preparation.Preparation`)
and this module fits its parameters to what the calibration measured, by least squares
(scipy.optimize.least_squares):

* size and excitation–contraction coupling (F_max, τ_c, K_m, τ_1, τ_2, the latency) to the
  twitch's peak, time to peak, 10–90 % rise time and half-relaxation and to each tetanus's
  plateau and ripple, the contractions simulated isometrically at the rig's reference length
  and measured by the protocol's definitions (the latency on a grid: it shifts the response by
  whole sub-steps, which a gradient cannot see). Two timing figures leave the latency and the
  rise's time constants free to trade against each other (seed 2 fitted 10.0 ms for its
  10.65 ms, and its prediction hopped 3 % low); the rise time separates them. The tetanus's
  rise is not fitted: at the default preparation's true parameters the isometric simulation's
  is 1.5–1.8 ms shorter than the offline rig's, so fitting it pulls K_m off by half;
* recruitment (the sigmoid's half-amplitude and width) to the amplitude sweep, whose fused
  forces are the recruited fraction times one fused force.

Fatigue cannot be seen in a calibration (its contractions are short and rested) and keeps the
model's defaults. The fit's error is the RMS of its force residuals, in newtons.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.optimize import least_squares

from hilctl.virtual_env.force_levels import final_fall, first_rise
from hilctl.virtual_env.preparation import Preparation, PreparationParams
from hilctl.virtual_env.stimulation import Calibration, ModelFit

#: The preparation's parameters the timing fit moves, with their bounds.
TIMING_BOUNDS: dict[str, tuple[float, float]] = {
    "f_max_n": (0.2, 10.0),
    "tau_c_s": (0.001, 0.03),
    "k_m": (0.005, 1.0),
    "tau_1_s": (0.002, 0.06),
    "tau_2_s": (0.0, 0.08),
}
#: The latency moves the response by whole sub-steps, so the solver sees no slope in it: it is
#: chosen on this grid first, then the rest is fitted with it held.
LATENCY_GRID_S = tuple(k * 0.5e-3 for k in range(8, 33))
#: The fit's contractions run at this sub-step, at the reference MTC length.
FIT_STEP_S = 0.5e-3
REFERENCE_MTC_M = 0.0314
#: A timing residual of this size weighs as much as a force residual of the largest plateau.
TIME_SCALE_S = 0.005
_TWITCH_RECORD_S = 0.25
_TRAIN_S = 0.2


def simulate_contraction(params: PreparationParams, rate_pps: float | None, amplitude_v: float,
                         width_s: float, train_s: float = _TRAIN_S,
                         l_mtc_m: float = REFERENCE_MTC_M) -> tuple[np.ndarray, list[float]]:
    """(force at each sub-step, pulse times) of an isometric twitch or tetanus from rest."""
    prep = Preparation(params, FIT_STEP_S, l_mtc_m - 0.007)
    times = [0.0] if not rate_pps else [i / rate_pps
                                        for i in range(max(1, math.floor(train_s * rate_pps
                                                                         + 1e-9)))]
    record_s = (times[-1] if rate_pps else 0.0) + _TWITCH_RECORD_S
    n = round(record_s / FIT_STEP_S)
    pulse_steps = {round(t / FIT_STEP_S) for t in times}
    force = np.empty(n)
    for k in range(n):
        if k in pulse_steps:
            prep.pulse(amplitude_v, width_s)
        force[k] = prep.advance(l_mtc_m)
    return force, times


def contraction_features(force: np.ndarray, times: list[float], rate_pps: float | None
                         ) -> dict[str, float]:
    """Peak, time to peak, rise time and half-relaxation (twitch); plateau and ripple (tetanus):
    the figures :mod:`hilctl.protocols.isometric` measures on the rig, by its definitions
    (:mod:`hilctl.virtual_env.force_levels`), the first pulse at t = 0 on a zero baseline."""
    t = np.arange(len(force)) * FIT_STEP_S
    k = int(np.argmax(force))
    peak = float(force[k])
    if not rate_pps:
        rise = first_rise(t, force, 0, 0.9 * peak) - first_rise(t, force, 0, 0.1 * peak)
        half = final_fall(t, force, 0.5 * peak) - float(t[k])
        return {"peak_force_n": peak, "time_to_peak_s": float(t[k]), "rise_time_s": rise,
                "half_relaxation_s": half}
    end = times[-1] + 1.0 / rate_pps
    window = force[(t >= 0.5 * end) & (t < end)]
    mean = float(window.mean())
    return {"plateau_force_n": mean, "ripple": float((window.max() - window.min()) / mean)}


def fit_preparation(calibration: Calibration, start: PreparationParams | None = None
                    ) -> ModelFit:
    """Fit a preparation to ``calibration``; returns its parameters and RMS force error."""
    start = start or PreparationParams()
    width_s = calibration.pulse_width_us * 1e-6
    recruit = _fit_recruitment(calibration, start)
    names = list(TIMING_BOUNDS)
    lo = np.array([TIMING_BOUNDS[n][0] for n in names])
    hi = np.array([TIMING_BOUNDS[n][1] for n in names])
    x0 = np.clip([getattr(start, n) for n in names], lo, hi)
    x0[0] = calibration.force_frequency[-1].plateau_force_n / 0.85  # F_max from the tetanus

    latency = {"latency_s": start.latency_s}

    def candidate(x: np.ndarray) -> PreparationParams:
        return start.model_copy(update={**dict(zip(names, x.tolist(), strict=True)), **recruit,
                                        **latency})

    def residuals(x: np.ndarray) -> np.ndarray:
        return fit_residuals(candidate(x), calibration, width_s)[0]

    def cost(latency_s: float, x: np.ndarray) -> float:
        latency["latency_s"] = latency_s
        return float(np.sum(np.square(residuals(x))))

    def solve(latency_s: float) -> tuple[float, np.ndarray]:
        latency["latency_s"] = latency_s
        result = least_squares(residuals, x0, bounds=(lo, hi), x_scale=np.maximum(x0, 1e-3),
                               # scipy-stubs want an array for diff_step; a scalar is one too
                               diff_step=1e-3,  # type: ignore[arg-type]
                               max_nfev=100)
        return 2.0 * float(result.cost), result.x

    # The grid's first choice is made with the other parameters at their start, which can be a
    # sub-step or more off (seed 2's twitch: 10.0 ms where 10.5 ms fits its timing better): solve
    # there and at the start's latency, then look along the grid again with the best solution's
    # other parameters, until that look finds no latency not yet solved. Fits are compared by the
    # whole weighted cost, timing included, not by their force error alone.
    solved = {t: solve(t) for t in dict.fromkeys((min(LATENCY_GRID_S, key=lambda t: cost(t, x0)),
                                                  start.latency_s))}
    while True:
        best = min(solved, key=lambda t: solved[t][0])
        again = min(LATENCY_GRID_S, key=lambda t: cost(t, solved[best][1]))
        if again in solved:
            break
        solved[again] = solve(again)
    latency["latency_s"] = best
    fitted = PreparationParams.model_validate(candidate(solved[best][1]).model_dump())
    _, force_errors = fit_residuals(fitted, calibration, width_s)
    rms = float(np.sqrt(np.mean(np.square(force_errors))))
    return ModelFit(params=fitted.model_dump(), rms_error_n=rms)


def fit_residuals(params: PreparationParams, cal: Calibration, width_s: float
               ) -> tuple[np.ndarray, list[float]]:
    """(weighted residuals for the solver, force residuals in N for the error report)."""
    scale = max(p.plateau_force_n for p in cal.force_frequency)
    force, times = simulate_contraction(params, None, cal.amplitude_v, width_s)
    tw = contraction_features(force, times, None)
    res = [(tw["peak_force_n"] - cal.twitch.peak_force_n) / scale,
           (tw["time_to_peak_s"] - cal.twitch.time_to_peak_s) / TIME_SCALE_S,
           (_finite(tw["half_relaxation_s"]) - cal.twitch.half_relaxation_s) / TIME_SCALE_S,
           *_rise_residual(tw, cal.twitch.rise_time_s)]
    forces = [tw["peak_force_n"] - cal.twitch.peak_force_n]
    for point in cal.force_frequency:
        force, times = simulate_contraction(params, point.rate_pps, cal.amplitude_v, width_s)
        tet = contraction_features(force, times, point.rate_pps)
        res += [(tet["plateau_force_n"] - point.plateau_force_n) / scale * 3.0,
                (tet["ripple"] - point.ripple) * 0.5]
        forces.append(tet["plateau_force_n"] - point.plateau_force_n)
    forces += [params.recruited(p.amplitude_v, width_s) * _recruitment_scale(cal) - p.force_n
               for p in cal.recruitment]
    return np.array(res), forces


def _rise_residual(simulated: dict[str, float], measured_s: float | None) -> list[float]:
    """The rise time's residual, or none for a calibration made before it was kept."""
    if measured_s is None:
        return []
    return [(_finite(simulated["rise_time_s"]) - measured_s) / TIME_SCALE_S]


def _finite(value: float) -> float:
    return value if math.isfinite(value) else 1.0


def _recruitment_scale(cal: Calibration) -> float:
    """The fused force of the recruitment sweep's train with every unit recruited."""
    return max(p.force_n for p in cal.recruitment)


def _fit_recruitment(cal: Calibration, start: PreparationParams) -> dict[str, float]:
    """The recruitment sigmoid fitted to the sweep's forces, each a fraction of the largest."""
    width_s = cal.pulse_width_us * 1e-6
    scale = _recruitment_scale(cal)
    amps = np.array([p.amplitude_v for p in cal.recruitment])
    measured = np.array([p.force_n for p in cal.recruitment]) / scale

    def residuals(x: np.ndarray) -> np.ndarray:
        trial = start.model_copy(update={"recruit_half_v": x[0], "recruit_slope_v": x[1]})
        return np.array([trial.recruited(a, width_s) for a in amps]) - measured

    result = least_squares(residuals, [start.recruit_half_v, start.recruit_slope_v],
                           bounds=([0.1, 0.02], [50.0, 20.0]))
    return {"recruit_half_v": float(result.x[0]), "recruit_slope_v": float(result.x[1])}
