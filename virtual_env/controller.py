"""The controller tick of docs/design/model.md §6: phase machine, delay line, reflex, leg step.

``HopperController.update(state, force_n)`` is the one function that runs in the 2 kHz loop, in
offline simulation and in replay. It reads only its arguments and the controller's frozen
parameters, and writes only ``state``, which it advances in place rather than copying (the delay
line alone is D floats): given the same state, sample and parameters it returns the same outputs,
bit for bit. It never reads a clock; the virtual time advances by exactly dt per tick.
"""

from __future__ import annotations

from enum import IntEnum
from typing import NamedTuple

from hilctl.virtual_env.leg import Leg
from hilctl.virtual_env.params import ModelParams, Trial


class Phase(IntEnum):
    FLIGHT = 0
    STANCE = 1
    EXT_FLIGHT = 2
    COLLAPSED = 3


class Event(IntEnum):
    NONE = 0
    TOUCHDOWN = 1
    STANCE_START = 2  # end of the extended flight
    TAKEOFF = 3
    COLLAPSE = 4


class ControllerState:
    """Everything the controller remembers between ticks (docs/design/model.md §1)."""

    __slots__ = (
        "delay_buf", "ext_left", "l_mtc_frozen_m", "model_time_s", "phase", "saved_ydot_m_per_s",
        "tick", "y_m", "ydot_m_per_s",
    )

    def __init__(self, y_m: float, ydot_m_per_s: float, l_mtc_frozen_m: float, delay_ticks: int
                 ) -> None:
        self.tick = 0
        self.model_time_s = 0.0
        self.phase = Phase.FLIGHT
        self.y_m = y_m
        self.ydot_m_per_s = ydot_m_per_s
        self.saved_ydot_m_per_s = 0.0
        self.ext_left = 0
        self.l_mtc_frozen_m = l_mtc_frozen_m
        self.delay_buf = [0.0] * delay_ticks

    def copy(self) -> ControllerState:
        other = ControllerState.__new__(ControllerState)
        for name in ControllerState.__slots__:
            setattr(other, name, getattr(self, name))
        other.delay_buf = list(self.delay_buf)
        return other

    def resize_delay(self, delay_ticks: int) -> None:
        """Re-lay the delay line for a new length, keeping the samples it still needs.

        At tick k slot ``k mod D`` holds F_{k−D}; the new line must hold F_{k−i} at
        ``(k − i) mod D'`` for i = 1..D'. Samples older than the old line are zeros, as at start.
        """
        old, k = self.delay_buf, self.tick
        new = [0.0] * delay_ticks
        for i in range(1, min(len(old), delay_ticks) + 1):
            new[(k - i) % delay_ticks] = old[(k - i) % len(old)]
        self.delay_buf = new

    def __eq__(self, other: object) -> bool:
        return isinstance(other, ControllerState) and all(
            getattr(self, n) == getattr(other, n) for n in ControllerState.__slots__
        )

    __hash__ = None  # type: ignore[assignment]


class TickOutput(NamedTuple):
    """What one tick sends out: the stimulation and the MTC length the muscle must reach."""

    phase: Phase
    event: Event
    y_m: float  # this tick's height and velocity, after the phase switches
    ydot_m_per_s: float
    stim: float
    force_delayed_n: float
    l_mtc_m: float  # this tick's MTC length (the sensor length of docs/design/model.md §6 step 2)
    l_mtc_cmd_m: float  # MTC length at the end of the tick: the next position command


class HopperController:
    """The virtual hopper's controller, compiled from one validated parameter set."""

    __slots__ = (
        "collapse_height_m", "delay_ticks", "dt_s", "ext_ticks", "gain_per_n", "leg", "offset",
        "params", "y_land_m",
    )

    def __init__(self, params: ModelParams) -> None:
        self.params = params
        self.leg = Leg(params)
        self.dt_s = params.dt_s
        self.y_land_m = params.landing_height_m
        self.collapse_height_m = params.collapse_height_m
        self.gain_per_n = params.gain / params.f_max_n
        self.offset = params.offset
        self.delay_ticks = params.delay_ticks
        self.ext_ticks = params.ext_ticks

    def initial_state(self, trial: Trial) -> ControllerState:
        """Dropped from rest at the initial height, in flight, leg at its landing configuration."""
        return ControllerState(
            trial.initial_height_m, 0.0, self.leg.mtc_length(self.y_land_m), self.delay_ticks
        )

    # -- the tick ----------------------------------------------------------------------------------

    def update(self, s: ControllerState, force_n: float) -> tuple[ControllerState, TickOutput]:
        """One tick: phase transitions, delay line, stimulation, one ode5 leg step (§6 1–5, 7)."""
        event = self.transition(s)
        phase = s.phase
        stance = phase == Phase.STANCE
        y, ydot = s.y_m, s.ydot_m_per_s
        l_mtc = self.leg.mtc_length(y) if stance else s.l_mtc_frozen_m
        f_del, stim = self.reflex(s, force_n)
        if stance or phase == Phase.FLIGHT:
            s.y_m, s.ydot_m_per_s = self.leg.step(y, ydot, force_n, stance, self.dt_s)
        l_cmd = self.leg.mtc_length(s.y_m) if stance else s.l_mtc_frozen_m
        self.advance_clock(s)
        return s, TickOutput(phase, event, y, ydot, stim, f_del, l_mtc, l_cmd)

    def transition(self, s: ControllerState) -> Event:
        """§5's switches, checked once on the state at the start of the tick, in order."""
        event = Event.NONE
        phase = s.phase
        if phase == Phase.FLIGHT and s.y_m <= self.y_land_m and s.ydot_m_per_s < 0.0:
            event = Event.TOUCHDOWN
            if self.ext_ticks > 0:
                phase = Phase.EXT_FLIGHT
                s.ext_left = self.ext_ticks
                s.saved_ydot_m_per_s = s.ydot_m_per_s
                s.ydot_m_per_s = 0.0
            else:
                phase = Phase.STANCE
        if phase == Phase.EXT_FLIGHT and s.ext_left == 0:
            event = Event.STANCE_START
            phase = Phase.STANCE
            s.ydot_m_per_s = s.saved_ydot_m_per_s
        if phase == Phase.STANCE and s.y_m >= self.y_land_m and s.ydot_m_per_s > 0.0:
            event = Event.TAKEOFF
            phase = Phase.FLIGHT
            s.l_mtc_frozen_m = self.leg.mtc_length(s.y_m)
        if not (s.y_m >= self.collapse_height_m and abs(s.ydot_m_per_s) < float("inf")):
            event = Event.COLLAPSE if phase != Phase.COLLAPSED else Event.NONE
            phase = Phase.COLLAPSED
        s.phase = phase
        return event

    def reflex(self, s: ControllerState, force_n: float) -> tuple[float, float]:
        """Delay line (read, then write) and positive force feedback, clamped to [0, 1]."""
        buf = s.delay_buf
        if buf:
            j = s.tick % len(buf)
            f_del = buf[j]
            buf[j] = force_n
        else:
            f_del = force_n
        if s.phase != Phase.STANCE:
            return f_del, 0.0
        stim = self.offset + self.gain_per_n * f_del
        return f_del, (0.0 if stim < 0.0 else 1.0 if stim > 1.0 else stim)

    def advance_clock(self, s: ControllerState) -> None:
        """Model time excludes the extended flight, which only counts down its ticks."""
        if s.phase == Phase.EXT_FLIGHT:
            s.ext_left -= 1
        elif s.phase != Phase.COLLAPSED:
            s.model_time_s += self.dt_s
        s.tick += 1
