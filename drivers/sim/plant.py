"""The simulated rig's physics: muscle, VCM position servo, load cell and encoder.

It runs on its own sub-step (default 0.25 ms, finer for the servo) so that it is a plant sampled
by the controller, not a copy of the controller's discretisation. The muscle is a frog
preparation (:class:`hilctl.virtual_env.preparation.Preparation`) built for the sub-step: nerve
pulses of a given amplitude and width in, twitches that sum, fuse, recruit and fatigue out. Which
preparation is drawn from the seed (:func:`hilctl.virtual_env.preparation.draw_preparation`) unless
the configuration names one.

Two ways to place the series elastic element (docs/design/model.md §8):

* ``physical`` — the tendon is in the plant: the VCM sets the MTC length, the load cell reads the
  SE force. The controller closes no stiff loop and the coupling is stable.
* ``virtual`` — the thesis's split: the VCM moves the CE itself and the controller owns the SE in
  software; the load cell reads A·F_max·f_l(l_ce)·f_v(v_vcm).

The preparation keeps running between trials (its fatigue recovers with rest): rig-sim advances
it on its own clock, an in-process rig when it is stepped or told to :meth:`Plant.rest`.
"""

from __future__ import annotations

import random

from pydantic import BaseModel, ConfigDict, Field

from hilctl.drivers.sim.plant_step import substep_function
from hilctl.virtual_env.hil import DEFAULT_VCM_ZERO_M, SeriesElastic
from hilctl.virtual_env.params import ModelParams
from hilctl.virtual_env.preparation import Preparation, PreparationParams, draw_preparation
from hilctl.virtual_env.servo import PositionServo, ServoParams

ADC_MIN, ADC_MAX = -(1 << 23), (1 << 23) - 1


class PlantConfig(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    series_elastic: SeriesElastic = SeriesElastic.PHYSICAL
    vcm_zero_m: float | None = Field(None, gt=0.0, le=1.0, description="default by SE mode")
    substep_s: float = Field(0.25e-3, gt=0.0, le=0.5e-3, description="muscle sub-step")
    servo: ServoParams = Field(default_factory=ServoParams, description="the VCM drive's "
                                                                        "position loop")
    travel_m: float = Field(3e-3, gt=0.0, le=0.05)
    f_max_pps: float = Field(120.0, gt=0.0, le=1000.0, description="top pulse rate the "
                                                                    "stimulator link carries")
    preparation: PreparationParams | None = Field(None, description="default: drawn from the "
                                                                     "seed")
    loadcell_offset_counts: int = Field(12_345, ge=ADC_MIN, le=ADC_MAX)
    loadcell_n_per_count: float = Field(5.0 / (1 << 23), gt=0.0)
    loadcell_noise_n: float = Field(0.5e-3, ge=0.0, description="gaussian σ")
    encoder_um_per_count: float = Field(1.0, gt=0.0)

    def load_cell_section(self) -> dict:
        """The load cell's calibration as its sheet gives it: a rig configuration's
        ``load_cell`` section, so the drivers read this plant's force, not its bridge offset."""
        return {"offset_counts": self.loadcell_offset_counts,
                "n_per_count": self.loadcell_n_per_count}

    @property
    def zero_m(self) -> float:
        if self.vcm_zero_m is None:
            return DEFAULT_VCM_ZERO_M[self.series_elastic]
        return self.vcm_zero_m


class Plant:
    """State and physics of the rig; advanced in whole sub-steps, sampled between them."""

    def __init__(self, config: PlantConfig, seed: int, params: ModelParams | None = None) -> None:
        self.config = config
        params = params or ModelParams()
        self._rng = random.Random(seed)
        self._physical = config.series_elastic is SeriesElastic.PHYSICAL
        self._zero_m = config.zero_m
        self.servo = PositionServo(config.servo, travel_m=config.travel_m)
        self.target_m = 0.0
        self.enabled = False
        l_ce_m = self._zero_m - (params.l_slack_m if self._physical else 0.0)
        self.preparation = Preparation(config.preparation or draw_preparation(seed),
                                       config.substep_s, l_ce_m, base=params)
        self.muscle = self.preparation.muscle
        self.force_n = 0.0
        self._step = substep_function()
        self._servo_constants = self.servo.constants
        self._contract_constants = self.muscle.contract_constants
        self._substep_s = self.muscle.dt_s
        self.pulses_seen = 0

    # -- inputs ------------------------------------------------------------------------------------

    def command(self, target_m: float, enabled: bool) -> None:
        """The drive's setpoint, already clamped to its travel."""
        self.target_m = target_m
        self.enabled = enabled

    def pulse(self, amplitude_v: float, width_s: float, count: int = 1) -> None:
        """Nerve pulses delivered now; they act at the start of the next sub-step."""
        for _ in range(count):
            self.preparation.pulse(amplitude_v, width_s)
        self.pulses_seen += count

    def rest(self, duration_s: float) -> None:
        """Time passes with the rig idle (a protocol's rest on an in-process rig)."""
        self.preparation.rest(duration_s)

    # -- physics -----------------------------------------------------------------------------------

    def advance(self, dt_s: float) -> None:
        """Advance ``dt_s`` in whole sub-steps: as many in one call as no pulse arrives in."""
        prep = self.preparation
        left = max(1, round(dt_s / self.config.substep_s))
        while left:
            prep.deliver_pulses()
            run = prep.pulse_free_substeps(left)
            self._substeps(run)
            left -= run

    def _substeps(self, n: int) -> None:
        """:func:`~hilctl.drivers.sim.plant_step.plant_substeps` on this plant's state (compiled
        unless ``HILCTL_RIG_STEP=interpreted``), the pulses of the first already delivered."""
        servo, prep = self.servo, self.preparation
        (servo.position_m, servo.velocity_m_per_s, servo.slew_limited, prep.l_ce_m, force,
         prep.e, prep.c, prep.a, prep.recruited, prep.fatigue_fast, prep.fatigue_slow,
         prep.activation) = self._step(
            n, self.enabled, self._physical, self.target_m, self.config.substep_s, self._zero_m,
            servo.position_m, servo.velocity_m_per_s, servo.slew_limited, self._servo_constants,
            prep.l_ce_m, *prep.excite_state(), prep.excite_constants,
            self._contract_constants)
        prep.force_n = self.force_n = force
        h = self._substep_s
        for _ in range(n):  # the clock the pulses are timed on, summed as one sub-step at a time
            prep.time_s += h

    @property
    def position_m(self) -> float:
        return self.servo.position_m

    @property
    def velocity_m_per_s(self) -> float:
        return self.servo.velocity_m_per_s

    @property
    def slew_limited(self) -> bool:
        return self.servo.slew_limited

    # -- sensors -----------------------------------------------------------------------------------

    def encoder_counts(self) -> int:
        return round(self.position_m * 1e6 / self.config.encoder_um_per_count)

    def loadcell_counts(self) -> tuple[int, bool]:
        """(counts, over-range) of one bridge conversion: offset, gain, noise, 24 bits."""
        cfg = self.config
        force = self.force_n + self._rng.gauss(0.0, cfg.loadcell_noise_n)
        counts = round(cfg.loadcell_offset_counts + force / cfg.loadcell_n_per_count)
        if counts > ADC_MAX or counts < ADC_MIN:
            return (ADC_MAX if counts > 0 else ADC_MIN), True
        return counts, False
