"""Work-loop and isometric (twitch, tetanus) analysis as the muscle-physiology field does it.

The definitions are those of rOpenSci's workloopR (``select_cycles``, ``fix_GR``,
``analyze_workloop``, ``isometric_timing``), reproduced step by step, so that a trial analysed
here and there gives the same work and power per cycle:

- cycles are found on position low-pass filtered by a 2nd-order Butterworth (critical frequency
  0.05 of Nyquist) applied forward and backward the way R's ``signal::filtfilt`` does it (zero
  state, zero padding at the end - not SciPy's odd-extension ``filtfilt``, which moves the peaks);
- peaks are runs of at least a quarter cycle of rises followed by as many falls
  (``pracma::findpeaks`` with ``nups``); ``p2p`` cuts at peaks, ``t2t`` at the troughs before
  them, ``lo`` half way (in samples) between trough and peak, i.e. at L0 on the lengthening edge;
- the gear ratio divides position and multiplies force; work per cycle is
  ``-∮ F dx`` by the trapezoidal rule (mm, mN -> m, N); velocity is ``M · Δx · fs`` (M = -1
  makes shortening positive), smoothed by the same Butterworth, and instantaneous power is force
  times smoothed velocity; net power is its mean over the cycle.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

import numpy as np

from hilctl.errors import UserError

CYCLE_DEFINITIONS = ("lo", "p2p", "t2t")


def r_filtfilt(x: np.ndarray, order: int = 2, critical_freq: float = 0.05) -> np.ndarray:
    """Zero-phase Butterworth low-pass exactly as R ``signal::filtfilt(butter(order, W), x)``.

    R pads the end with ``2 * max(len(a), len(b))`` zeros, runs the filter from rest forward and
    then backward, and cuts back to the input length. The start is therefore pulled towards
    zero, which is why workloopR's first cycle is ill-defined; we keep that behaviour rather than
    "improve" it, because the cycle boundaries (and hence work per cycle) depend on it.
    """
    from scipy import signal  # imported here: it costs the whole CLI 0.9 s at start-up

    b, a = signal.butter(order, critical_freq)
    padded = np.concatenate([x, np.zeros(2 * max(len(a), len(b)))])
    forward = signal.lfilter(b, a, padded)
    return signal.lfilter(b, a, forward[::-1])[::-1][: x.size]


@dataclass(frozen=True)
class Peak:
    """One peak of a signal: the index of its maximum and of the trough runs around it."""

    peak: int
    start: int
    end: int


def find_peaks(x: np.ndarray, min_rises: int) -> list[Peak]:
    """Peaks as ``pracma::findpeaks(x, nups=min_rises)`` finds them (0-based indices).

    The signal's successive differences are written as ``+``, ``-`` or ``0`` and a peak is a run
    of at least ``min_rises`` ``+`` followed by at least as many ``-``; a flat step breaks a run.
    """
    steps = "".join("+" if d > 0 else "-" if d < 0 else "0" for d in np.sign(np.diff(x)))
    peaks = []
    for match in re.finditer(f"[+]{{{min_rises},}}[-]{{{min_rises},}}", steps):
        start, end = match.start(), match.end()
        peaks.append(Peak(peak=start + int(np.argmax(x[start:end + 1])), start=start, end=end))
    return peaks


@dataclass(frozen=True)
class CycleSelection:
    """Cycle label of every sample (0 = outside a complete cycle) and the cycles kept."""

    cycle_def: str
    labels: np.ndarray
    total_cycles: int
    kept: tuple[int, ...]

    def mask(self, cycle: int) -> np.ndarray:
        return self.labels == cycle


def select_cycles(position_mm: np.ndarray, sample_rate_hz: float, cycle_frequency_hz: float,
                  cycle_def: str, keep_cycles: tuple[int, ...]) -> CycleSelection:
    """Split a work-loop trial into position cycles and keep some of them (workloopR rules).

    Cycle *k* runs from the *k*-th boundary (exclusive) to the next (inclusive); samples before
    the first boundary and after the last complete cycle are cycle 0. Asking for a cycle that
    does not exist is an error here (workloopR only warns), so that a typo cannot silently
    analyse fewer cycles than asked for.
    """
    if cycle_def not in CYCLE_DEFINITIONS:
        raise UserError(f"cycle definition is {cycle_def!r}; expected one of "
                        f"{', '.join(CYCLE_DEFINITIONS)} (L0-to-L0, peak-to-peak, "
                        f"trough-to-trough)")
    if not (math.isfinite(cycle_frequency_hz) and cycle_frequency_hz > 0):
        raise UserError(f"cycle frequency is {cycle_frequency_hz} Hz; expected > 0")
    min_rises = math.floor(0.25 / cycle_frequency_hz * sample_rate_hz) - 1
    if min_rises < 1:
        raise UserError(f"cycle frequency {cycle_frequency_hz} Hz is too high for sampling at "
                        f"{sample_rate_hz} Hz (need at least 8 samples per cycle)")
    peaks = find_peaks(r_filtfilt(position_mm), min_rises)
    if not peaks:
        raise UserError(f"no position cycles found at {cycle_frequency_hz} Hz; "
                        f"is this a sinusoidal work-loop trial?")
    # Boundaries as 1-based sample counts, as workloopR forms them.
    starts = np.array([p.start + 1 for p in peaks])
    tops = np.array([p.peak + 1 for p in peaks])
    if cycle_def == "lo":
        inner = np.round((starts + tops) / 2).astype(int)  # half to even, as R rounds
        inner[0] = starts[0]
        inner[-1] = tops[-1]
    elif cycle_def == "p2p":
        inner = tops
    else:
        inner = np.append(starts, peaks[-1].end + 1)
    bounds = np.concatenate([[0], inner, [position_mm.size]])
    labels = np.repeat(np.arange(bounds.size - 1), np.diff(bounds))
    labels[labels == labels.max()] = 0
    total = int(labels.max())
    bad = [c for c in keep_cycles if not 1 <= c <= total]
    if bad:
        raise UserError(f"keep-cycles {bad} out of range; this trial has cycles 1-{total} "
                        f"({cycle_def})")
    return CycleSelection(cycle_def=cycle_def, labels=labels, total_cycles=total,
                          kept=tuple(keep_cycles))


def fix_gear_ratio(position_mm: np.ndarray, force_mn: np.ndarray,
                   gear_ratio: float) -> tuple[np.ndarray, np.ndarray]:
    """Correct a lever arm whose gear ratio the software did not record: x / GR, F * GR."""
    if not (math.isfinite(gear_ratio) and gear_ratio > 0):
        raise UserError(f"gear ratio is {gear_ratio}; expected a number > 0")
    return position_mm / gear_ratio, force_mn * gear_ratio


def trapezoid(x: np.ndarray, f: np.ndarray) -> float:
    """∫ f dx along the path x (x need not be monotonic: a closed loop gives its area)."""
    return float(0.5 * np.sum(np.diff(x) * (f[1:] + f[:-1])))


@dataclass(frozen=True)
class CycleResult:
    """Work and power of one kept cycle; series are per sample of the cycle."""

    cycle: int
    work_j: float
    net_power_w: float
    time_s: np.ndarray
    position_mm: np.ndarray
    force_mn: np.ndarray
    velocity_m_per_s: np.ndarray
    filtered_velocity_m_per_s: np.ndarray
    power_w: np.ndarray


def analyze_cycles(time_s: np.ndarray, position_mm: np.ndarray, force_mn: np.ndarray,
                   sample_rate_hz: float, selection: CycleSelection, gear_ratio: float = 1.0,
                   velocity_sign: float = -1.0, velocity_filter: float = 0.05
                   ) -> list[CycleResult]:
    """Work (J) and net power (W) of each kept cycle, workloopR's ``analyze_workloop``.

    The first sample of each cycle has no velocity (NaN), so it has no instantaneous power and
    the net power is the mean over the others.
    """
    position_mm, force_mn = fix_gear_ratio(position_mm, force_mn, gear_ratio)
    results = []
    for cycle in sorted(set(selection.kept)):
        mask = selection.mask(cycle)
        x_mm, f_mn = position_mm[mask], force_mn[mask]
        work_j = -trapezoid(x_mm / 1000.0, f_mn / 1000.0)
        velocity = np.concatenate([[np.nan], np.diff(x_mm) * sample_rate_hz / 1000.0])
        velocity *= velocity_sign
        filtered = np.concatenate([[np.nan], r_filtfilt(velocity[1:], 2, velocity_filter)])
        power_w = f_mn * filtered / 1000.0
        results.append(CycleResult(cycle=cycle, work_j=work_j,
                                   net_power_w=float(np.nanmean(power_w)),
                                   time_s=time_s[mask], position_mm=x_mm, force_mn=f_mn,
                                   velocity_m_per_s=velocity,
                                   filtered_velocity_m_per_s=filtered, power_w=power_w))
    return results


def parse_cycle_range(text: str) -> tuple[int, ...]:
    """``"3-5"`` -> (3, 4, 5); ``"2,4"`` and ``"4"`` also work; cycles count from 1."""
    cycles: list[int] = []
    for part in text.split(","):
        first, sep, last = part.strip().partition("-")
        try:
            lo, hi = int(first), int(last if sep else first)
        except ValueError:
            raise UserError(f"keep-cycles is {text!r}; expected e.g. 3-5, 2,4 or 4") from None
        if lo < 1 or hi < lo:
            raise UserError(f"keep-cycles range {part.strip()!r} is invalid; expected "
                            f"1 <= first <= last")
        cycles.extend(range(lo, hi + 1))
    return tuple(dict.fromkeys(cycles))


@dataclass(frozen=True)
class SetPoint:
    """Time and force where force first (rising) or last (relaxing) exceeds a set level."""

    percent: float
    time_s: float
    force_mn: float


@dataclass(frozen=True)
class IsometricTiming:
    """Twitch or tetanus kinetics, as workloopR's ``isometric_timing``; times from recording start.

    Set-point levels are ``force_stim + p/100 · (force_peak - force_stim)``.
    """

    time_stim_s: float
    force_stim_mn: float
    time_peak_s: float
    force_peak_mn: float
    rising: tuple[SetPoint, ...]
    relaxing: tuple[SetPoint, ...]

    @property
    def time_to_peak_s(self) -> float:
        return self.time_peak_s - self.time_stim_s


def isometric_timing(time_s: np.ndarray, force_mn: np.ndarray, stim: np.ndarray,
                     rising_pct: tuple[float, ...] = (10.0, 90.0),
                     relaxing_pct: tuple[float, ...] = (90.0, 50.0)) -> IsometricTiming:
    """Stimulus onset, peak force and the rise/relaxation set points of an isometric trial.

    Pass ``relaxing_pct=()`` for a tetanus (workloopR reports no relaxation there: force has not
    relaxed within the stimulus train).
    """
    for name, points in (("rising", rising_pct), ("relaxing", relaxing_pct)):
        bad = [p for p in points if not 0 < p < 100]
        if bad:
            raise UserError(f"{name} set points {bad} out of range; expected 0 < percent < 100")
    if not np.any(stim > 0):
        raise UserError("the trial has no stimulus pulse (Stim column is all zero)")
    stim_i = int(np.argmax(stim))
    peak_i = int(np.argmax(force_mn))
    f_stim, f_peak = float(force_mn[stim_i]), float(force_mn[peak_i])
    if f_peak <= f_stim:
        raise UserError(f"force never rises above its value at the stimulus ({f_stim:g} mN); "
                        f"no twitch or tetanus to time")

    def set_point(pct: float, rising: bool) -> SetPoint:
        above = np.flatnonzero(force_mn > f_stim + pct / 100.0 * (f_peak - f_stim))
        i = int(above[0] if rising else above[-1])
        return SetPoint(percent=pct, time_s=float(time_s[i]), force_mn=float(force_mn[i]))

    return IsometricTiming(
        time_stim_s=float(time_s[stim_i]), force_stim_mn=f_stim,
        time_peak_s=float(time_s[peak_i]), force_peak_mn=f_peak,
        rising=tuple(set_point(p, True) for p in rising_pct),
        relaxing=tuple(set_point(p, False) for p in relaxing_pct),
    )
