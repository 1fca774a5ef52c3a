"""The pure model of docs/design/model.md: ode5, the Hill muscle, the leg, the reflex and the phase
machine.

No I/O and no clock: the same code runs offline, in the 2 kHz loop and in replay.
"""

from hilctl.virtual_env.controller import (
    ControllerState,
    Event,
    HopperController,
    Phase,
    TickOutput,
)
from hilctl.virtual_env.muscle import HillMuscle
from hilctl.virtual_env.ode5 import DormandPrince5, ExplicitRungeKutta
from hilctl.virtual_env.params import FlightMuscle, ModelParams, Trial, with_overrides

__all__ = [
    "ControllerState",
    "DormandPrince5",
    "Event",
    "ExplicitRungeKutta",
    "FlightMuscle",
    "HillMuscle",
    "HopperController",
    "ModelParams",
    "Phase",
    "TickOutput",
    "Trial",
    "with_overrides",
]
