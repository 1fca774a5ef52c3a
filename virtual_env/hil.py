"""The hardware-in-the-loop tick: the hopper controller, the muscle-length coupling, pulse coding.

In a HIL run the real muscle replaces the software one. Each tick the controller takes the
calibrated load-cell force, runs :meth:`HopperController.update`, and turns its outputs into what
the rig obeys: a VCM length command and stimulus pulses. Where the tendon sits decides the command
(docs/design/model.md §8):

* ``physical`` — the tendon is on the rig: command the MTC length l_mtc(y_{k+1}).
* ``virtual`` — the thesis's split, the SE in software: command the fibre length. Two couplings:

  - ``explicit``: ``l_mtc(y_{k+1}) − l_se(F)``. Fed with the raw force it oscillates at the
    Nyquist rate; ``force_lowpass_hz`` (a first-order low-pass on the force feeding l_se) is one
    remedy.
  - ``implicit`` (docs/design/model.md §8): solve for the fibre velocity v that makes the tendon's
  force at
    the end of the tick equal the fibre's, the fibre's force predicted from the measured one by
    its force–velocity slope, ``F + c (v − v_last) = F_se(l_mtc⁺ − x_enc − v dt)``, in closed
    form; park the fibre at slack when no stretched solution exists; and command
    ``x_enc + v (dt + servo_lead)`` to make up for the servo's lag.

Stimulation u becomes pulses through the coupling's stimulation map, calibrated on the
preparation (:mod:`hilctl.virtual_env.stimulation`): each pulse on a tick, with its amplitude, a
deterministic function of the logged u and the logged map. Like the controller,
:meth:`HilController.update` is pure: same state and sample, same outputs.
"""

from __future__ import annotations

import math
from enum import StrEnum
from typing import NamedTuple

from pydantic import BaseModel, ConfigDict, Field

from hilctl.virtual_env.controller import ControllerState, HopperController, TickOutput
from hilctl.virtual_env.muscle import HillMuscle
from hilctl.virtual_env.params import ModelParams, Trial
from hilctl.virtual_env.stimulation import NO_TRAIN, StimulationCode, StimulationMap


class SeriesElastic(StrEnum):
    PHYSICAL = "physical"
    VIRTUAL = "virtual"


class VirtualCoupling(StrEnum):
    EXPLICIT = "explicit"
    IMPLICIT = "implicit"


#: Muscle length at VCM position 0, chosen so each tendon's working span sits inside the ±3 mm
#: travel. Physical tendon: the MTC is held at its takeoff length through flight, 31.34–31.39
#: mm (bounded by the leg's geometry), and the default preparation's stances stretch it to
#: 36.4 mm (G_n 1–8 × offset 0.1–0.3): the travel is [31.3, 37.3] mm. Virtual tendon: the fibre
#: is shortest in flight, 24.07–24.27 mm in the hopping cells of the preparations of seeds 0–3
#: (G_n 1–4 × offset 0.05–0.1), where the still-active muscle stretches the tendon at its full
#: force, and longest in their deepest stances, 28.4–29.87 mm. The travel, [23.95, 29.95] mm, is
#: centred on that span, ≈ 0.1 mm to spare at each end; the default preparation keeps 0.13 mm
#: at the short end and 0.75 mm at the long one. (At 27.05 mm its flight length came within
#: 40 µm of the stop, and a real-time trial's first flight could end on ``vcm_range``.)
DEFAULT_VCM_ZERO_M = {SeriesElastic.PHYSICAL: 0.0343, SeriesElastic.VIRTUAL: 0.02695}


def vcm_zero_defaults_mm() -> str:
    """The defaults as the CLI's help states them, e.g. '34.3 physical, 26.95 virtual'."""
    return ", ".join(f"{zero_m * 1e3:g} {tendon.value}" for tendon, zero_m in
                     DEFAULT_VCM_ZERO_M.items())


class CouplingParams(BaseModel):
    """How controller outputs become rig commands."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    series_elastic: SeriesElastic = SeriesElastic.PHYSICAL
    vcm_zero_m: float | None = Field(None, gt=0.0, le=1.0,
                                     description="muscle length at VCM position 0 (MTC or CE); "
                                                 "default by series_elastic")
    force_lowpass_hz: float = Field(0.0, ge=0.0, le=1000.0,
                                    description="low-pass on the force feeding the virtual SE "
                                                "(0 = off)")
    stimulation: StimulationMap = Field(default_factory=lambda: default_stimulation_map(),
                                        description="u → pulses, from the preparation's "
                                                    "calibration")
    virtual_coupling: VirtualCoupling = Field(
        VirtualCoupling.EXPLICIT, description="how the virtual SE turns force into a fibre "
                                              "command (virtual series_elastic only)")
    servo_lead_ms: float = Field(0.0, ge=0.0, le=20.0,
                                 description="implicit coupling's lead for the servo lag, "
                                             "2ζ/ω_n of the drive (1.5 ms: 150 Hz, ζ = 0.7)")

    @property
    def zero_m(self) -> float:
        return DEFAULT_VCM_ZERO_M[self.series_elastic] if self.vcm_zero_m is None else (
            self.vcm_zero_m)

    @property
    def f_max_pps(self) -> float:
        """The highest pulse rate the stimulation code asks for (the link must carry it)."""
        return self.stimulation.max_rate_pps


def default_stimulation_map() -> StimulationMap:
    """The simulated rigs' default: the calibration of their default preparation (seed 0)."""
    from hilctl.virtual_env.calibration_data import default_calibration

    return default_calibration().stimulation_map()


class HilState:
    """Controller state plus the coupling's own memory."""

    __slots__ = ("activation_est", "ce_velocity_m_per_s", "controller", "force_filtered_n",
                 "pulse_phase")

    def __init__(self, controller: ControllerState) -> None:
        self.controller = controller
        self.force_filtered_n = 0.0
        self.pulse_phase = NO_TRAIN  # the stimulation code's train phase
        self.activation_est = 0.0  # the implicit coupling's estimate, from the stimulation
        self.ce_velocity_m_per_s = 0.0  # the implicit coupling's last solution


class HilOutput(NamedTuple):
    tick: TickOutput
    pulse: bool
    amplitude_mv: int  # the pulse's amplitude (0 without a pulse)
    l_cmd_m: float  # the length the VCM must produce (MTC or CE, by coupling)
    setpoint_um: float  # the same, as VCM position relative to its zero


class HilController:
    """One validated parameter set compiled for the real-time tick."""

    __slots__ = ("code", "controller", "coupling", "implicit", "kappa", "lead_s", "lp_alpha",
                 "muscle", "virtual", "zero_m")

    def __init__(self, params: ModelParams, coupling: CouplingParams) -> None:
        self.controller = HopperController(params)
        self.coupling = coupling
        self.muscle = HillMuscle(params)
        self.virtual = coupling.series_elastic == SeriesElastic.VIRTUAL
        self.implicit = self.virtual and coupling.virtual_coupling == VirtualCoupling.IMPLICIT
        self.zero_m = coupling.zero_m
        self.code = StimulationCode(coupling.stimulation, params.dt_s)
        self.lead_s = params.dt_s + coupling.servo_lead_ms * 1e-3
        self.kappa = self.muscle.k_se / (params.l_slack_m * params.l_slack_m)  # F_se = κ σ²
        fc = coupling.force_lowpass_hz
        self.lp_alpha = 1.0 - math.exp(-2.0 * math.pi * fc * params.dt_s) if fc > 0.0 else 1.0

    @property
    def params(self) -> ModelParams:
        return self.controller.params

    def initial_state(self, trial: Trial) -> HilState:
        return HilState(self.controller.initial_state(trial))

    def update(self, s: HilState, force_n: float, position_um: float
               ) -> tuple[HilState, HilOutput]:
        """One tick from the load-cell force and the encoder's VCM position."""
        _, out = self.controller.update(s.controller, force_n)
        s.pulse_phase, pulse, amplitude_mv = self.code.pulse(s.pulse_phase, out.stim)
        if self.implicit:
            l_cmd = self._implicit_command(s, force_n, self.zero_m + position_um * 1e-6,
                                           out.l_mtc_cmd_m, out.stim)
        elif self.virtual:
            s.force_filtered_n += self.lp_alpha * (force_n - s.force_filtered_n)
            l_cmd = out.l_mtc_cmd_m - self.muscle.se_length(s.force_filtered_n)
        else:
            l_cmd = out.l_mtc_cmd_m
        return s, HilOutput(out, pulse, amplitude_mv, l_cmd, (l_cmd - self.zero_m) * 1e6)

    def _implicit_command(self, s: HilState, force_n: float, l_ce_m: float, l_mtc_next_m: float,
                          stim: float) -> float:
        """The fibre command of the implicit coupling (see the module docstring).

        With stretch σ = l_mtc⁺ − x_enc − l_slack − v dt and F_se = κ σ², the balance is the
        quadratic κ σ² + (c/dt) σ − q = 0, q = F + c ((l_mtc⁺ − x_enc − l_slack)/dt − v_last);
        its positive root is taken in the form that does not cancel when c is large.
        """
        m = self.muscle
        dt = m.dt_s
        s.activation_est = m.activate(s.activation_est, stim)  # the code makes force ≈ u
        v_last = s.ce_velocity_m_per_s
        c = (max(s.activation_est, m.a_min) * m.f_max_n * m.force_length(l_ce_m)
             * m.force_velocity_slope(v_last))
        slack_v = (l_mtc_next_m - l_ce_m - m.l_slack_m) / dt  # v that leaves the tendon slack
        q = force_n + c * (slack_v - v_last)
        if q > 0.0:
            b = c / dt
            stretch = 2.0 * q / (b + math.sqrt(b * b + 4.0 * self.kappa * q))
            v = slack_v - stretch / dt
        else:  # no stretched solution: park the fibre with the tendon just slack
            v = slack_v
        s.ce_velocity_m_per_s = v
        return l_ce_m + v * self.lead_s

    def with_params(self, params: ModelParams) -> HilController:
        return HilController(params, self.coupling)
