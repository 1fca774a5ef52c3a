"""What a trial's ``update()`` does: the two controllers a trial can run on the same tick loop.

Each tick the trial hands the controller the rig's sample and gets a :class:`Command` back: the
VCM setpoint, whether to pulse, and the model's view of the tick for the record. The trial does
the rest (deadlines, safety, the record) the same way for both.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple, Protocol

from hilctl.virtual_env.hil import HilController, HilState, SeriesElastic
from hilctl.virtual_env.params import Trial

if TYPE_CHECKING:
    from hilctl.drivers.rig import RigSample


class Command(NamedTuple):
    setpoint_um: float
    pulse: bool
    amplitude_mv: int | None  # the pulse's amplitude; None: the stimulator's own
    phase: int
    y_m: float
    ydot_m_per_s: float
    l_mtc_m: float
    stim: float


class TickController(Protocol):
    """One trial's controller: its first setpoint, its update, and what it holds on a fault."""

    hil: HilController

    @property
    def model_time_s(self) -> float: ...

    def first_setpoint_um(self) -> float: ...
    def update(self, k: int, sample: RigSample) -> Command: ...
    def held(self, setpoint_um: float) -> Command: ...
    def retune(self, hil: HilController) -> None: ...


def first_length_m(hil: HilController, hs: HilState) -> float:
    """The length the first tick will command: the leg at landing, the tendon slack."""
    l_mtc = hs.controller.l_mtc_frozen_m
    if hil.coupling.series_elastic == SeriesElastic.VIRTUAL:
        return l_mtc - hil.muscle.se_length(0.0)
    return l_mtc


class HoppingControl:
    """The virtual hopper: the HIL controller steps the leg from the measured force."""

    def __init__(self, hil: HilController, trial: Trial) -> None:
        self.hil = hil
        self.state = hil.initial_state(trial)

    @property
    def model_time_s(self) -> float:
        return self.state.controller.model_time_s

    def first_setpoint_um(self) -> float:
        return (first_length_m(self.hil, self.state) - self.hil.zero_m) * 1e6

    def update(self, k: int, sample: RigSample) -> Command:
        self.state, out = self.hil.update(self.state, sample.force_n, sample.position_um)
        t = out.tick
        return Command(out.setpoint_um, out.pulse, out.amplitude_mv if out.pulse else None,
                       int(t.phase), t.y_m, t.ydot_m_per_s, t.l_mtc_m, t.stim)

    def held(self, setpoint_um: float) -> Command:
        """The leg as it stood before this tick: a refused sample steps nothing."""
        c = self.state.controller
        return Command(setpoint_um, False, None, int(c.phase), c.y_m, c.ydot_m_per_s,
                       c.l_mtc_frozen_m, 0.0)

    def retune(self, hil: HilController) -> None:
        """A live change of parameters, applied at this tick boundary."""
        if hil.controller.delay_ticks != self.hil.controller.delay_ticks:
            self.state.controller.resize_delay(hil.controller.delay_ticks)
        self.hil = hil


class IsometricHold:
    """An isometric contraction: the VCM held at the landing length, pulses on given ticks.

    The calibration steps of a protocol (twitch, tetanus, force–frequency) are this controller on
    the same tick loop, deadlines, safety checks and recorder as a hopping trial.
    """

    model_time_s = 0.0  # the leg does not move

    def __init__(self, hil: HilController, trial: Trial, pulse_ticks: frozenset[int],
                 amplitude_mv: int) -> None:
        self.hil = hil
        self.leg = hil.initial_state(trial).controller
        self.pulse_ticks = pulse_ticks
        self.amplitude_mv = amplitude_mv
        self.setpoint_um = (first_length_m(hil, HilState(self.leg)) - hil.zero_m) * 1e6

    def first_setpoint_um(self) -> float:
        return self.setpoint_um

    def update(self, k: int, sample: RigSample) -> Command:
        if k in self.pulse_ticks:
            return self._hold(self.setpoint_um, self.amplitude_mv)
        return self._hold(self.setpoint_um, None)

    def held(self, setpoint_um: float) -> Command:
        return self._hold(setpoint_um, None)

    def _hold(self, setpoint_um: float, amplitude_mv: int | None) -> Command:
        leg = self.leg
        return Command(setpoint_um, amplitude_mv is not None, amplitude_mv, int(leg.phase),
                       leg.y_m, 0.0, leg.l_mtc_frozen_m, 0.0)

    def retune(self, hil: HilController) -> None:
        self.hil = hil  # the status shows the new parameters; the hold does not use them
