"""The simulated rig's physics: muscle, VCM position servo, load cell and encoder.

It runs on its own sub-step (default 0.25 ms, finer for the servo) so that it is a plant sampled
by the controller, not a copy of the controller's discretisation. The muscle is
:class:`virtual_env.muscle.HillMuscle` built for the sub-step.

Two ways to place the series elastic element (MODEL.md §8):

* ``physical`` — the tendon is in the plant: the VCM sets the MTC length, the load cell reads the
  SE force. The controller closes no stiff loop and the coupling is stable.
* ``virtual`` — the thesis's split: the VCM moves the CE itself and the controller owns the SE in
  software; the load cell reads A·F_max·f_l(l_ce)·f_v(v_vcm).

Stimulation: each pulse adds an impulse of area 1/f_max to τ dA/dt = s − A, i.e. A jumps by
1/(f_max·τ), so a steady train at u·f_max pulses/s gives mean activation u (DESIGN.md). The
mapping is linear as specified: with τ = 17 ms one pulse adds 0.49, so trains near f_max ripple
and their peaks exceed 1; no saturation is modelled.
"""

from __future__ import annotations

import math
import random

from pydantic import BaseModel, ConfigDict, Field

from virtual_env.hil import DEFAULT_VCM_ZERO_M, SeriesElastic
from virtual_env.muscle import HillMuscle
from virtual_env.params import ModelParams, with_overrides

ADC_MIN, ADC_MAX = -(1 << 23), (1 << 23) - 1




class PlantConfig(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    series_elastic: SeriesElastic = SeriesElastic.PHYSICAL
    vcm_zero_m: float | None = Field(None, gt=0.0, le=1.0, description="default by SE mode")
    substep_s: float = Field(0.25e-3, gt=0.0, le=0.5e-3, description="muscle sub-step")
    servo_substeps: int = Field(5, ge=1, le=100, description="servo steps per muscle sub-step")
    servo_bandwidth_hz: float = Field(150.0, gt=0.0, le=5000.0)
    servo_damping: float = Field(0.7, gt=0.0, le=10.0)
    slew_m_per_s: float = Field(0.5, gt=0.0, le=10.0)
    travel_m: float = Field(3e-3, gt=0.0, le=0.05)
    f_max_pps: float = Field(120.0, gt=0.0, le=1000.0)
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
        self.muscle = HillMuscle(with_overrides(params, dt_s=config.substep_s))
        self._rng = random.Random(seed)
        self._omega = 2.0 * math.pi * config.servo_bandwidth_hz
        self._pulse_jump = 1.0 / (config.f_max_pps * params.tau_act_s)
        self._physical = config.series_elastic is SeriesElastic.PHYSICAL
        self._zero_m = config.zero_m
        self.position_m = 0.0
        self.velocity_m_per_s = 0.0
        self.target_m = 0.0
        self.enabled = False
        self.slew_limited = False
        self.activation = 0.0
        self.l_ce_m = self._zero_m - (params.l_slack_m if self._physical else 0.0)
        self.force_n = self._force()
        self.pulses_seen = 0
        self._pending_pulses = 0

    # -- inputs ------------------------------------------------------------------------------------

    def command(self, target_m: float, enabled: bool) -> None:
        """The drive's setpoint, already clamped to its travel."""
        self.target_m = target_m
        self.enabled = enabled

    def pulse(self, count: int = 1) -> None:
        """Nerve pulses delivered now; they act at the start of the next sub-step."""
        self._pending_pulses += count

    # -- physics -----------------------------------------------------------------------------------

    def advance(self, dt_s: float) -> None:
        for _ in range(max(1, round(dt_s / self.config.substep_s))):
            self._substep()

    def _substep(self) -> None:
        cfg = self.config
        if self._pending_pulses:
            self.activation += self._pending_pulses * self._pulse_jump
            self.pulses_seen += self._pending_pulses
            self._pending_pulses = 0
        self.activation = self.muscle.activate(self.activation, 0.0)
        if self.enabled:
            self._servo(cfg.substep_s / cfg.servo_substeps, cfg.servo_substeps)
        else:
            self.velocity_m_per_s = 0.0  # coil off: the model has no passive VCM dynamics
        if self._physical:
            l_mtc = self._zero_m + self.position_m
            self.l_ce_m = self.muscle.contract(self.l_ce_m, self.activation, l_mtc)
        else:
            self.l_ce_m = self._zero_m + self.position_m
        self.force_n = self._force()

    def _servo(self, h: float, steps: int) -> None:
        """Second-order position servo, semi-implicit Euler, slew limit and hard stops."""
        w2, two_zw = self._omega * self._omega, 2.0 * self.config.servo_damping * self._omega
        slew, travel = self.config.slew_m_per_s, self.config.travel_m
        x, v, u = self.position_m, self.velocity_m_per_s, self.target_m
        limited = False
        for _ in range(steps):
            v += (w2 * (u - x) - two_zw * v) * h
            if v > slew or v < -slew:
                v = slew if v > 0 else -slew
                limited = True
            x += v * h
            if x > travel or x < -travel:
                x = travel if x > 0 else -travel
                v = 0.0
        self.position_m, self.velocity_m_per_s, self.slew_limited = x, v, limited

    def _force(self) -> float:
        m = self.muscle
        if self._physical:
            return m.se_force(self._zero_m + self.position_m - self.l_ce_m)
        f = self.activation * m.f_max_n * m.force_length(self.l_ce_m) * m.force_velocity(
            self.velocity_m_per_s)
        return max(f, 0.0)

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
