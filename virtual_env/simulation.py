"""Offline trials: the controller tick against the software muscle, and the ode5 reference.

:func:`simulate` is the thesis's simulation study and the shape of every real-time run: each tick
the plant is *read* (the force the muscle exerts now), the controller *updates*, and the plant is
*written* (stimulation and the MTC length to reach by the next tick). A rig cannot move before it
measures, so the force at the touchdown tick is the one at the length the leg had in flight.

:func:`simulate_reference` integrates leg and muscle together with ``n_sub`` ode5 steps per tick
(docs/design/model.md §7's accuracy reference): same phase machine and reflex, no sample-and-hold
of the force.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from hilctl.virtual_env.controller import Event, HopperController, Phase
from hilctl.virtual_env.muscle import HillMuscle
from hilctl.virtual_env.ode5 import DormandPrince5
from hilctl.virtual_env.params import FlightMuscle, ModelParams, Trial
from hilctl.virtual_env.preparation import Preparation, PreparationParams
from hilctl.virtual_env.servo import PositionServo, ServoParams
from hilctl.virtual_env.stimulation import NO_TRAIN, StimulationCode, StimulationMap

#: Columns of a trial's time series, one row per tick, in the units their names give.
COLUMNS = (
    "tick", "time_s", "model_time_s", "phase", "y_m", "ydot_m_per_s", "force_n", "l_mtc_m",
    "l_ce_m", "activation", "stim",
)


@dataclass(frozen=True)
class TrialSeries:
    """A trial's ticks as numpy columns (see :data:`COLUMNS`), and the parameters that made it."""

    params: ModelParams
    columns: dict[str, np.ndarray]
    collapsed: bool
    events: list[tuple[int, str]] = field(default_factory=list)

    def __getitem__(self, name: str) -> np.ndarray:
        return self.columns[name]

    def __len__(self) -> int:
        return len(self.columns["tick"])

    @classmethod
    def from_rows(cls, params: ModelParams, rows: list[tuple], collapsed: bool,
                  events: list[tuple[int, str]]) -> TrialSeries:
        table = np.array(rows, dtype=np.float64).reshape(-1, len(COLUMNS))
        columns = {name: table[:, i] for i, name in enumerate(COLUMNS)}
        columns["tick"] = columns["tick"].astype(np.int64)
        columns["phase"] = columns["phase"].astype(np.int8)
        return cls(params, columns, collapsed, events)


class SoftwareMuscle:
    """The simulated muscle–tendon complex as a plant with ``read()`` and ``write()``."""

    __slots__ = ("activation", "l_ce_m", "l_mtc_m", "muscle")

    def __init__(self, params: ModelParams, l_mtc_m: float) -> None:
        self.muscle = HillMuscle(params)
        self.l_mtc_m = l_mtc_m
        self.rest()

    def rest(self) -> None:
        """The rested state: tendon just slack, no activation."""
        self.l_ce_m = self.l_mtc_m - self.muscle.l_slack_m
        self.activation = 0.0

    def read(self) -> float:
        """The tendon force now."""
        return self.muscle.se_force(self.l_mtc_m - self.l_ce_m)

    def write(self, l_mtc_next_m: float, stim: float) -> None:
        """Advance one tick with ``stim`` held while the MTC moves to ``l_mtc_next_m``."""
        self.l_ce_m, self.activation = self.muscle.step(
            self.l_ce_m, self.activation, l_mtc_next_m, stim
        )
        self.l_mtc_m = l_mtc_next_m


class PulsedPreparation:
    """A simulated preparation as the hopper's plant: u through a stimulation code into pulses,
    the preparation advanced in the rig's sub-steps with the MTC where the VCM drive's position
    loop takes it toward each tick's setpoint.

    It is the prediction of a HIL trial (``hilctl simulate --calibration``): the same code, the
    same kind of muscle and the same drive as on the rig, without the rig's load-cell noise and
    the setpoint's 1 µm steps: with a preparation's true parameters it is within 0.2 % of the
    lock-step trial's apex (bench/probe_prediction_gap.py).
    """

    __slots__ = ("_pulse_width_s", "_substep_s", "_substeps", "code", "l_mtc_m", "phase",
                 "preparation", "servo")

    def __init__(self, params: ModelParams, l_mtc_m: float, preparation: PreparationParams,
                 stimulation: StimulationMap, servo: ServoParams,
                 substep_s: float = 0.25e-3) -> None:
        self._substeps = max(1, round(params.dt_s / substep_s))
        self._substep_s = params.dt_s / self._substeps
        self.preparation = Preparation(preparation, self._substep_s,
                                       l_mtc_m - params.l_slack_m, base=params)
        # the loop's approach leaves the drive at rest at the first length
        self.servo = PositionServo(servo, l_mtc_m)
        self.code = StimulationCode(stimulation, params.dt_s)
        self._pulse_width_s = stimulation.pulse_width_us * 1e-6
        self.phase = NO_TRAIN
        self.l_mtc_m = l_mtc_m

    @property
    def activation(self) -> float:
        return self.preparation.activation

    @property
    def l_ce_m(self) -> float:
        return self.preparation.l_ce_m

    def rest(self) -> None:
        """No imposed rest: the preparation relaxes by itself (``flight_muscle`` relax only)."""

    def read(self) -> float:
        return self.preparation.force_n

    def write(self, l_mtc_next_m: float, stim: float) -> None:
        self.phase, pulse, amplitude_mv = self.code.pulse(self.phase, stim)
        if pulse:
            self.preparation.pulse(amplitude_mv * 1e-3, self._pulse_width_s)
        advance, servo, h = self.preparation.advance, self.servo.advance, self._substep_s
        for _ in range(self._substeps):
            advance(servo(l_mtc_next_m, h))
        self.l_mtc_m = l_mtc_next_m


def simulate(trial: Trial, preparation: PreparationParams | None = None,
             stimulation: StimulationMap | None = None,
             servo: ServoParams | None = None) -> TrialSeries:
    """Run ``trial`` offline with the default (per-tick implicit muscle) scheme; with a
    ``preparation`` and its ``stimulation`` map, on that pulse-driven muscle instead, its length
    moved by ``servo`` (default: the simulated rigs' drive)."""
    p = trial.params
    controller = HopperController(p)
    state = controller.initial_state(trial)
    if preparation is not None and stimulation is not None:
        if p.flight_muscle != FlightMuscle.RELAX:
            raise ValueError(f"flight_muscle = {p.flight_muscle.value!r}: a preparation relaxes "
                             f"by itself; only 'relax' applies")
        plant: SoftwareMuscle | PulsedPreparation = PulsedPreparation(
            p, state.l_mtc_frozen_m, preparation, stimulation, servo or ServoParams())
    else:
        plant = SoftwareMuscle(p, state.l_mtc_frozen_m)
    flight_mode = p.flight_muscle
    dt = p.dt_s
    rows: list[tuple] = []
    events: list[tuple[int, str]] = []
    for k in range(trial.ticks):
        model_time = state.model_time_s
        force = plant.read()
        l_ce, activation = plant.l_ce_m, plant.activation
        state, out = controller.update(state, force)
        rows.append((k, k * dt, model_time, out.phase, out.y_m, out.ydot_m_per_s, force,
                     out.l_mtc_m, l_ce, activation, out.stim))
        if out.event:
            events.append((k, out.event.name.lower()))
        if out.phase == Phase.COLLAPSED:
            break
        airborne = out.phase != Phase.STANCE
        if flight_mode == FlightMuscle.FREEZE and airborne:
            plant.l_mtc_m = out.l_mtc_cmd_m
        else:
            plant.write(out.l_mtc_cmd_m, out.stim)
        if flight_mode == FlightMuscle.RESET and out.event in (Event.TOUCHDOWN, Event.TAKEOFF):
            plant.rest()
    return TrialSeries.from_rows(p, rows, state.phase == Phase.COLLAPSED, events)


def simulate_reference(trial: Trial, n_sub: int) -> TrialSeries:
    """Run ``trial`` with the monolithic ode5 over (y, ẏ, l_ce, A), ``n_sub`` steps per tick."""
    if n_sub < 1:
        raise ValueError(f"n_sub = {n_sub!r}: must be a whole number ≥ 1")
    p = trial.params
    controller = HopperController(p)
    leg, muscle = controller.leg, HillMuscle(p)
    state = controller.initial_state(trial)
    x = [0.0, 0.0, state.l_mtc_frozen_m - p.l_slack_m, 0.0]  # y, ẏ slots unused in the muscle
    h = p.dt_s / n_sub
    rows: list[tuple] = []
    events: list[tuple[int, str]] = []
    for k in range(trial.ticks):
        model_time = state.model_time_s
        event = controller.transition(state)
        phase = state.phase
        stance = phase == Phase.STANCE
        l_mtc = leg.mtc_length(state.y_m) if stance else state.l_mtc_frozen_m
        force = muscle.se_force(l_mtc - x[2])
        rows.append((k, k * p.dt_s, model_time, phase, state.y_m, state.ydot_m_per_s, force,
                     l_mtc, x[2], x[3], 0.0))
        if event:
            events.append((k, event.name.lower()))
        if phase == Phase.COLLAPSED:
            break
        _, stim = controller.reflex(state, force)
        rows[-1] = (*rows[-1][:-1], stim)
        x[0], x[1] = state.y_m, state.ydot_m_per_s
        rhs = _coupled_rhs(leg, muscle, stim, phase, state.l_mtc_frozen_m)
        for i in range(n_sub):
            x = DormandPrince5.step(rhs, k * p.dt_s + i * h, x, h)
        if phase != Phase.EXT_FLIGHT:
            state.y_m, state.ydot_m_per_s = x[0], x[1]
        controller.advance_clock(state)
    return TrialSeries.from_rows(p, rows, state.phase == Phase.COLLAPSED, events)


def _coupled_rhs(leg, muscle: HillMuscle, stim: float, phase: Phase, l_mtc_frozen_m: float):
    """d(y, ẏ, l_ce, A)/dt for one tick's phase, stimulation held."""
    stance = phase == Phase.STANCE
    moving = phase != Phase.EXT_FLIGHT

    def rhs(t: float, x):
        y, ydot, l_ce, a = x
        l_mtc = leg.mtc_length(y) if stance else l_mtc_frozen_m
        ydd = leg.stance_acceleration(muscle.se_force(l_mtc - l_ce), y) if stance else -leg.g
        return [ydot if moving else 0.0, ydd if moving else 0.0,
                muscle.ce_velocity(l_ce, l_mtc, a), muscle.activation_rate(a, stim)]

    return rhs
