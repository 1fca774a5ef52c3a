"""The controller tick of docs/design/model.md §6: phase machine, delay line, reflex, leg step.

``HopperController.update(state, force_n)`` is the one function that runs in the 2 kHz loop, in
offline simulation and in replay. It reads only its arguments and the controller's frozen
parameters, and writes only ``state``, which it advances in place rather than copying (the delay
line alone is D floats): given the same state, sample and parameters it returns the same outputs,
bit for bit. It never reads a clock; the virtual time advances by exactly dt per tick.

The arithmetic is in the module's functions, :func:`hopper_tick` and the pieces it is made of,
over plain floats and the integer codes of :class:`Phase` and :class:`Event`, so that the
compiled engine (:mod:`hilctl.offline.sweep_engine`) runs this very code; the classes hold the
state and the constants and pass them in.
"""

from __future__ import annotations

import math
from collections.abc import MutableSequence
from enum import IntEnum
from typing import NamedTuple

from hilctl.virtual_env.leg import Leg, leg_step, mtc_length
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


#: The codes the functions below carry for :class:`Phase` and :class:`Event`.
FLIGHT, STANCE, EXT_FLIGHT, COLLAPSED = (int(p) for p in Phase)
NO_EVENT, TOUCHDOWN, STANCE_START, TAKEOFF, COLLAPSE = (int(e) for e in Event)
_PHASES = tuple(Phase)  # code → member, without Phase(code)'s lookup in the tick
_EVENTS = tuple(Event)


# -- the tick's arithmetic --------------------------------------------------------------------

def switch_phase(phase: int, y: float, ydot: float, saved_ydot: float, ext_left: int,
                 l_frozen: float, y_land: float, collapse_height: float, ext_ticks: int,
                 l_at_theta0: float, r: float, half_inv_ls: float
                 ) -> tuple[int, int, float, float, int, float]:
    """§5's switches, checked once on the state at the start of the tick, in order.

    Returns (phase, event, ẏ, the ẏ saved over the extended flight, its ticks left, the frozen
    MTC length): touchdown holds the leg for ``ext_ticks`` when there is an extended flight,
    takeoff freezes the MTC at the length it leaves the ground with, and a height below the
    collapse height or a non-finite ẏ ends the trial from any phase.
    """
    event = NO_EVENT
    if phase == FLIGHT and y <= y_land and ydot < 0.0:
        event = TOUCHDOWN
        if ext_ticks > 0:
            phase = EXT_FLIGHT
            ext_left = ext_ticks
            saved_ydot = ydot
            ydot = 0.0
        else:
            phase = STANCE
    if phase == EXT_FLIGHT and ext_left == 0:
        event = STANCE_START
        phase = STANCE
        ydot = saved_ydot
    if phase == STANCE and y >= y_land and ydot > 0.0:
        event = TAKEOFF
        phase = FLIGHT
        l_frozen = mtc_length(y, l_at_theta0, r, half_inv_ls)
    if not (y >= collapse_height and abs(ydot) < math.inf):
        event = COLLAPSE if phase != COLLAPSED else NO_EVENT
        phase = COLLAPSED
    return phase, event, ydot, saved_ydot, ext_left, l_frozen


def reflex(phase: int, delay_buf: MutableSequence[float], tick: int, force: float,
           offset: float, gain_per_n: float) -> tuple[float, float]:
    """The delay line and positive force feedback: (F delayed, stim).

    ``delay_buf`` (the one argument that is not a number: a list in the tick, an array in the
    engine) holds the last D = len(delay_buf) samples, slot ``tick mod D`` the oldest: it is read,
    then this tick's force written in its place. The stimulation, offset + gain F_del / F_max, is
    clamped to [0, 1] and applied in stance only.
    """
    if len(delay_buf) > 0:
        j = tick % len(delay_buf)
        f_del = delay_buf[j]
        delay_buf[j] = force
    else:
        f_del = force
    if phase != STANCE:
        return f_del, 0.0
    stim = offset + gain_per_n * f_del
    return f_del, (0.0 if stim < 0.0 else 1.0 if stim > 1.0 else stim)


def advance_clock(phase: int, ext_left: int, model_time: float, dt: float
                  ) -> tuple[int, float]:
    """(extended-flight ticks left, model time) after the tick: model time excludes the
    extended flight, which only counts down its ticks, and stops at a collapse."""
    if phase == EXT_FLIGHT:
        return ext_left - 1, model_time
    if phase != COLLAPSED:
        return ext_left, model_time + dt
    return ext_left, model_time


def hopper_tick(phase: int, y: float, ydot: float, saved_ydot: float, ext_left: int,
                l_frozen: float, model_time: float, tick: int, delay_buf: MutableSequence[float],
                force: float, dt: float, y_land: float, collapse_height: float, ext_ticks: int,
                offset: float, gain_per_n: float, l_at_theta0: float, r: float,
                half_inv_ls: float, r_over_m_ls: float, g: float) -> tuple:
    """One controller tick (§6 1–5, 7): the state (the arguments from ``phase`` to ``delay_buf``,
    which is advanced in place), this tick's force sample, then the controller's constants
    (``HopperController.tick_constants``).

    Returns what the tick sends out, as :class:`TickOutput` orders it (phase, event, y, ẏ after
    the switches, stim, F delayed, this tick's MTC length, the next position command), then the
    state after the tick (y, ẏ, saved ẏ, extended-flight ticks left, frozen MTC length, model
    time). The leg moves in flight and stance only; in stance the MTC follows it, otherwise it
    stays at its frozen length.
    """
    phase, event, ydot, saved_ydot, ext_left, l_frozen = switch_phase(
        phase, y, ydot, saved_ydot, ext_left, l_frozen, y_land, collapse_height, ext_ticks,
        l_at_theta0, r, half_inv_ls)
    stance = phase == STANCE
    l_mtc = mtc_length(y, l_at_theta0, r, half_inv_ls) if stance else l_frozen
    f_del, stim = reflex(phase, delay_buf, tick, force, offset, gain_per_n)
    y_next, ydot_next = y, ydot
    if stance or phase == FLIGHT:
        y_next, ydot_next = leg_step(y, ydot, force, stance, dt, r_over_m_ls, g, half_inv_ls)
    l_cmd = mtc_length(y_next, l_at_theta0, r, half_inv_ls) if stance else l_frozen
    ext_left, model_time = advance_clock(phase, ext_left, model_time, dt)
    return (phase, event, y, ydot, stim, f_del, l_mtc, l_cmd,
            y_next, ydot_next, saved_ydot, ext_left, l_frozen, model_time)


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
        "params", "switch_constants", "tick_constants", "y_land_m",
    )

    def __init__(self, params: ModelParams) -> None:
        self.params = params
        self.leg = leg = Leg(params)
        self.dt_s = params.dt_s
        self.y_land_m = params.landing_height_m
        self.collapse_height_m = params.collapse_height_m
        self.gain_per_n = params.gain / params.f_max_n
        self.offset = params.offset
        self.delay_ticks = params.delay_ticks
        self.ext_ticks = params.ext_ticks
        #: What :func:`switch_phase` takes after the state, in its order.
        self.switch_constants = (self.y_land_m, self.collapse_height_m, self.ext_ticks,
                                 leg.l_at_theta0, leg.r, leg.half_inv_ls)
        #: What :func:`hopper_tick` takes after the state and the force, in its order.
        self.tick_constants = (self.dt_s, self.y_land_m, self.collapse_height_m, self.ext_ticks,
                               self.offset, self.gain_per_n, leg.l_at_theta0, leg.r,
                               leg.half_inv_ls, leg.r_over_m_ls, leg.g)

    def initial_state(self, trial: Trial) -> ControllerState:
        """Dropped from rest at the initial height, in flight, leg at its landing configuration."""
        return ControllerState(
            trial.initial_height_m, 0.0, self.leg.mtc_length(self.y_land_m), self.delay_ticks
        )

    # -- the tick ----------------------------------------------------------------------------------

    def update(self, s: ControllerState, force_n: float) -> tuple[ControllerState, TickOutput]:
        """One tick: phase transitions, delay line, stimulation, one ode5 leg step (§6 1–5, 7)."""
        (phase, event, y, ydot, stim, f_del, l_mtc, l_cmd, s.y_m, s.ydot_m_per_s,
         s.saved_ydot_m_per_s, s.ext_left, s.l_mtc_frozen_m, s.model_time_s) = hopper_tick(
            s.phase, s.y_m, s.ydot_m_per_s, s.saved_ydot_m_per_s, s.ext_left, s.l_mtc_frozen_m,
            s.model_time_s, s.tick, s.delay_buf, force_n, *self.tick_constants)
        s.phase = phase = _PHASES[phase]
        s.tick += 1
        return s, TickOutput(phase, _EVENTS[event], y, ydot, stim, f_del, l_mtc, l_cmd)

    def transition(self, s: ControllerState) -> Event:
        """§5's switches (:func:`switch_phase`) on ``s``; returns the event."""
        phase, event, s.ydot_m_per_s, s.saved_ydot_m_per_s, s.ext_left, s.l_mtc_frozen_m = (
            switch_phase(s.phase, s.y_m, s.ydot_m_per_s, s.saved_ydot_m_per_s, s.ext_left,
                         s.l_mtc_frozen_m, *self.switch_constants))
        s.phase = _PHASES[phase]
        return _EVENTS[event]

    def reflex(self, s: ControllerState, force_n: float) -> tuple[float, float]:
        """The delay line and the reflex (:func:`reflex`) on ``s``: (F delayed, stim)."""
        return reflex(s.phase, s.delay_buf, s.tick, force_n, self.offset, self.gain_per_n)

    def advance_clock(self, s: ControllerState) -> None:
        """:func:`advance_clock` on ``s``, and the tick count."""
        s.ext_left, s.model_time_s = advance_clock(s.phase, s.ext_left, s.model_time_s,
                                                   self.dt_s)
        s.tick += 1
