"""How the reflex's stimulation u ∈ [0, 1] becomes nerve pulses: a code calibrated per preparation.

The hopper model's muscle takes u as a steady activation: u = 0.5 means half the maximal force.
A nerve takes pulses, and a preparation's force is neither linear in the pulse rate (it saturates
as the twitches fuse) nor in the pulse charge (recruitment is a sigmoid). So the map from u to
pulses is built from what the stimulation calibration measured on *this* preparation
(:class:`Calibration`), and inverts it:

* ``rate`` — the thesis's frequency modulation: pulses at the rate whose fused force is u of the
  maximal one, read off the measured force–frequency curve (linear between its points, through
  the origin), up to the calibration's maximal rate; amplitude fixed at the calibration's.
* ``recruitment`` — a fused train at the calibration's maximal rate, each pulse's amplitude the
  one whose force is u of the maximal one on the measured recruitment curve.

Both are deterministic functions of the logged u and the logged map (:class:`StimulationMap`
travels in the trial's coupling metadata), so a replay recomputes every pulse and its amplitude.
A train (u > 0) fires its first pulse on its first tick, then keeps its rate with a phase
accumulator, so every pulse falls on a tick.
"""

from __future__ import annotations

import bisect
from enum import StrEnum

from pydantic import BaseModel, ConfigDict, Field, model_validator


class StimCode(StrEnum):
    RATE = "rate"
    RECRUITMENT = "recruitment"


#: The code a trial uses unless told otherwise (the one the experiment was measured with).
DEFAULT_STIM_CODE = StimCode.RECRUITMENT


class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)


class TwitchFigures(_Frozen):
    time_to_peak_s: float = Field(ge=0.0, le=1.0)
    half_relaxation_s: float = Field(ge=0.0, le=1.0)
    peak_force_n: float = Field(ge=0.0, le=100.0)
    rise_time_s: float | None = Field(None, ge=0.0, le=1.0, description=(
        "10–90 % of the peak; null in calibrations made before it was kept, whose model fit "
        "goes without it"))


class ForceFrequencyPoint(_Frozen):
    rate_pps: float = Field(gt=0.0, le=1000.0)
    plateau_force_n: float = Field(ge=0.0, le=100.0)
    ripple: float = Field(ge=0.0, le=100.0, description="(max − min)/mean over the train's "
                                                         "second half")


class RecruitmentPoint(_Frozen):
    amplitude_v: float = Field(gt=0.0, le=100.0)
    force_n: float = Field(ge=0.0, le=100.0)


class ModelFit(_Frozen):
    """The preparation model's parameters fitted to the calibration's contractions."""

    params: dict[str, float]
    rms_error_n: float = Field(ge=0.0)


class Calibration(_Frozen):
    """What one run of the stimulation calibration measured on a preparation."""

    run_id: str = Field(min_length=1, max_length=200)
    created: str = Field(description="ISO 8601 time the calibration was made")
    rig: str = Field("", description="the rig it was measured on (sim, lockstep, a TOML file)")
    pulse_width_us: int = Field(200, ge=10, le=2000)
    amplitude_v: float = Field(10.0, gt=0.0, le=10.0, description="the force–frequency "
                                                                  "curve's amplitude")
    twitch: TwitchFigures
    force_frequency: list[ForceFrequencyPoint] = Field(min_length=2)
    recruitment: list[RecruitmentPoint] = Field(min_length=2)
    recruitment_rate_pps: float = Field(gt=0.0, le=1000.0)
    model_fit: ModelFit | None = None

    @model_validator(mode="after")
    def _check_curves(self) -> Calibration:
        rates = [p.rate_pps for p in self.force_frequency]
        if rates != sorted(set(rates)):
            raise ValueError(f"force_frequency rates = {rates}: must be strictly increasing")
        amps = [p.amplitude_v for p in self.recruitment]
        if amps != sorted(set(amps)):
            raise ValueError(f"recruitment amplitudes = {amps}: must be strictly increasing")
        if max(p.plateau_force_n for p in self.force_frequency) <= 0.0:
            raise ValueError("force_frequency: no rate produced force (check the nerve contact)")
        if max(p.force_n for p in self.recruitment) <= 0.0:
            raise ValueError("recruitment: no amplitude produced force (check the nerve contact)")
        return self

    def stimulation_map(self, code: StimCode = DEFAULT_STIM_CODE) -> StimulationMap:
        return StimulationMap(
            code=code, calibration_id=self.run_id, pulse_width_us=self.pulse_width_us,
            amplitude_v=self.amplitude_v, max_rate_pps=self.force_frequency[-1].rate_pps,
            force_frequency=[(p.rate_pps, p.plateau_force_n) for p in self.force_frequency],
            recruitment=[(p.amplitude_v, p.force_n) for p in self.recruitment])


class StimulationMap(_Frozen):
    """The part of a calibration a stimulation code needs, logged with every trial."""

    code: StimCode = DEFAULT_STIM_CODE
    calibration_id: str
    pulse_width_us: int = Field(200, ge=10, le=2000)
    amplitude_v: float = Field(gt=0.0, le=10.0)
    max_rate_pps: float = Field(gt=0.0, le=1000.0)
    force_frequency: list[tuple[float, float]] = Field(min_length=2)
    recruitment: list[tuple[float, float]] = Field(min_length=2)


def _monotone(points: list[tuple[float, float]]) -> tuple[list[float], list[float]]:
    """(x, y) through the origin with y made non-decreasing (a running maximum), so that the
    inverse exists; measurement noise on a plateau must not fold the curve back."""
    xs, ys = [0.0], [0.0]
    for x, y in points:
        xs.append(x)
        ys.append(max(ys[-1], y))
    return xs, ys


def _inverse(xs: list[float], ys: list[float], y: float) -> float:
    """The smallest x at which the piecewise-linear curve reaches ``y`` (clamped to its ends)."""
    if y <= 0.0:
        return 0.0
    if y >= ys[-1]:
        return xs[ys.index(ys[-1])]
    j = bisect.bisect_left(ys, y)
    x0, x1, y0, y1 = xs[j - 1], xs[j], ys[j - 1], ys[j]
    return x0 + (y - y0) / (y1 - y0) * (x1 - x0)


class StimulationCode:
    """One map compiled for the tick. Pure: the train's phase is state the caller keeps."""

    __slots__ = ("_amplitude_mv", "_amps", "_forces_ff", "_forces_rec", "_max_ff", "_max_rec",
                 "_rates", "dt_s", "map")

    def __init__(self, stimulation: StimulationMap, dt_s: float) -> None:
        self.map = stimulation
        self.dt_s = dt_s
        self._rates, self._forces_ff = _monotone(stimulation.force_frequency)
        self._amps, self._forces_rec = _monotone(stimulation.recruitment)
        self._max_ff, self._max_rec = self._forces_ff[-1], self._forces_rec[-1]
        self._amplitude_mv = round(stimulation.amplitude_v * 1e3)

    def rate_pps(self, u: float) -> float:
        if self.map.code is StimCode.RECRUITMENT:
            return self.map.max_rate_pps
        return _inverse(self._rates, self._forces_ff, u * self._max_ff)

    def amplitude_mv(self, u: float) -> int:
        if self.map.code is StimCode.RATE:
            return self._amplitude_mv
        return round(_inverse(self._amps, self._forces_rec, u * self._max_rec) * 1e3)

    def pulse(self, phase: float, u: float) -> tuple[float, bool, int]:
        """This tick's pulse for stimulation ``u``: (the train's new phase, fire?, amplitude in
        mV). ``phase`` counts pulses accumulated in the running train; negative: no train."""
        if u <= 0.0:
            return NO_TRAIN, False, 0
        phase = 1.0 if phase < 0.0 else phase + self.rate_pps(u) * self.dt_s
        if phase < 1.0:
            return phase, False, 0
        return phase - 1.0, True, self.amplitude_mv(u)


#: The phase of a stimulation code when no train is running.
NO_TRAIN = -1.0
