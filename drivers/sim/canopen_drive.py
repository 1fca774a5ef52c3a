"""The simulated CiA 402 servo drive: the VCM's position loop behind a CANopen drive profile.

The power state machine (CiA 402 §6.3: controlword 0x6040 in, statusword 0x6041 out) decides
whether the plant's servo is powered; in mode 8, cyclic synchronous position, the target 0x607A
latched from the RPDO is applied at each SYNC, and the position actual 0x6064 is the plant's
encoder. A position error beyond the following-error window 0x6065 is a fault, as on a drive:
fault reaction (the axis held), then *fault* with power off, an EMCY 0x8611 and statusword bit 13.
"""

from __future__ import annotations

from enum import Enum, IntFlag

from hilctl.drivers.sim.canopen_slave import CanopenSlave
from hilctl.drivers.sim.plant import Plant

CONTROLWORD, STATUSWORD = 0x6040, 0x6041
MODES_OF_OPERATION, MODES_OF_OPERATION_DISPLAY = 0x6060, 0x6061
POSITION_ACTUAL, FOLLOWING_ERROR_WINDOW, TARGET_POSITION = 0x6064, 0x6065, 0x607A
#: Mode 8 of 0x6060: cyclic synchronous position, the only mode this drive implements.
CSP = 8
#: 0x6065 = 0xFFFFFFFF switches the following-error check off (CiA 402 §12.3).
WINDOW_OFF = 0xFFFF_FFFF
#: CiA 301 EMCY codes this drive sends; 0x0000 is "error reset or no error".
EMCY_ERROR_RESET, EMCY_FOLLOWING_ERROR = 0x0000, 0x8611
#: Error register 0x1001 bits (CiA 301 7.5.2.2).
REGISTER_GENERIC, REGISTER_CURRENT = 0x01, 0x02


class Control(IntFlag):
    """Controlword bits (CiA 402 §6.3.1)."""

    SWITCH_ON = 0x01
    ENABLE_VOLTAGE = 0x02
    QUICK_STOP = 0x04  # low active: 0 commands a quick stop
    ENABLE_OPERATION = 0x08
    FAULT_RESET = 0x80


class Status(IntFlag):
    """Statusword bits (CiA 402 §6.3.2; 12 and 13 as in cyclic synchronous position)."""

    READY_TO_SWITCH_ON = 0x0001
    SWITCHED_ON = 0x0002
    OPERATION_ENABLED = 0x0004
    FAULT = 0x0008
    VOLTAGE_ENABLED = 0x0010
    QUICK_STOP = 0x0020  # low active: 0 while a quick stop is active
    SWITCH_ON_DISABLED = 0x0040
    WARNING = 0x0080
    REMOTE = 0x0200
    INTERNAL_LIMIT = 0x0800
    FOLLOWS_COMMAND = 0x1000
    FOLLOWING_ERROR = 0x2000


class PowerState(Enum):
    """The states of the power drive system, each with its statusword pattern."""

    NOT_READY_TO_SWITCH_ON = 0x0000
    SWITCH_ON_DISABLED = 0x0040
    READY_TO_SWITCH_ON = 0x0021
    SWITCHED_ON = 0x0023
    OPERATION_ENABLED = 0x0027
    QUICK_STOP_ACTIVE = 0x0007
    FAULT_REACTION_ACTIVE = 0x000F
    FAULT = 0x0008

    @property
    def label(self) -> str:
        return self.name.lower().replace("_", " ")


_S = PowerState
#: States in which the drive powers the motor (the voltage-enabled bit).
_POWERED = {_S.READY_TO_SWITCH_ON, _S.SWITCHED_ON, _S.OPERATION_ENABLED, _S.QUICK_STOP_ACTIVE,
            _S.FAULT_REACTION_ACTIVE}


def next_state(state: PowerState, control: int) -> PowerState:
    """The state a controlword commands from ``state`` (CiA 402 figure 6.3, transitions 2-12,
    15 and 16; the fault reset's rising edge is the caller's). Unlisted commands leave it."""
    enable_voltage = bool(control & Control.ENABLE_VOLTAGE)
    quick_stop = enable_voltage and not control & Control.QUICK_STOP
    shutdown = enable_voltage and not quick_stop and not control & Control.SWITCH_ON
    switch_on = enable_voltage and not quick_stop and bool(control & Control.SWITCH_ON)
    enable_operation = switch_on and bool(control & Control.ENABLE_OPERATION)
    if state in (_S.NOT_READY_TO_SWITCH_ON, _S.FAULT_REACTION_ACTIVE, _S.FAULT):
        return state
    if not enable_voltage:
        return _S.SWITCH_ON_DISABLED  # 7, 9, 10, 12
    if state is _S.SWITCH_ON_DISABLED:
        return _S.READY_TO_SWITCH_ON if shutdown else state  # 2
    if state is _S.QUICK_STOP_ACTIVE:
        return _S.OPERATION_ENABLED if enable_operation else state  # 16
    if quick_stop:
        return _S.QUICK_STOP_ACTIVE if state is _S.OPERATION_ENABLED else _S.SWITCH_ON_DISABLED
    if shutdown:
        return _S.READY_TO_SWITCH_ON  # 6, 8
    return _S.OPERATION_ENABLED if enable_operation else _S.SWITCHED_ON  # 3, 4, 5


class Cia402Drive:
    """The drive's application: its CiA 402 objects over the plant's servo and encoder."""

    def __init__(self, plant: Plant) -> None:
        self.plant = plant
        self.slave: CanopenSlave | None = None  # set by :func:`drive_slave`
        self.reset()

    def reset(self) -> None:
        self.state = PowerState.SWITCH_ON_DISABLED  # transition 1 follows power-on at once
        self.controlword = 0
        self.mode = 0
        self.target = 0
        self.window = WINDOW_OFF
        self.limited = False
        self.following_error = False
        self.encoder_slip = 0  # counts added to the encoder: fault injection
        self.states_seen: list[PowerState] = [self.state]
        self.plant.command(self.plant.position_m, False)

    # -- the objects -------------------------------------------------------------------------------

    _OWNED = frozenset({(CONTROLWORD, 0), (STATUSWORD, 0), (MODES_OF_OPERATION, 0),
                        (MODES_OF_OPERATION_DISPLAY, 0), (POSITION_ACTUAL, 0),
                        (FOLLOWING_ERROR_WINDOW, 0), (TARGET_POSITION, 0)})

    def owns(self, index: int, subindex: int) -> bool:
        return (index, subindex) in self._OWNED

    def read_object(self, index: int, subindex: int) -> int:
        if index == STATUSWORD:
            return self.statusword
        if index == POSITION_ACTUAL:
            return self.position_actual
        if index == MODES_OF_OPERATION_DISPLAY:
            return self.mode
        return {CONTROLWORD: self.controlword, MODES_OF_OPERATION: self.mode,
                TARGET_POSITION: self.target, FOLLOWING_ERROR_WINDOW: self.window}[index]

    def write_object(self, index: int, subindex: int, value: int) -> None:
        if index == CONTROLWORD:
            self.command(value)
        elif index == TARGET_POSITION:
            self.target = value
        elif index == MODES_OF_OPERATION:
            self.mode = value
        elif index == FOLLOWING_ERROR_WINDOW:
            self.window = value

    @property
    def statusword(self) -> int:
        state = self.state
        word = state.value | Status.REMOTE
        if state in _POWERED:
            word |= Status.VOLTAGE_ENABLED
        if state is not PowerState.QUICK_STOP_ACTIVE and state is not PowerState.FAULT and \
                state is not PowerState.FAULT_REACTION_ACTIVE:
            word |= Status.QUICK_STOP
        if self.limited:
            word |= Status.INTERNAL_LIMIT
        if state is PowerState.OPERATION_ENABLED and self.mode == CSP:
            word |= Status.FOLLOWS_COMMAND
        if self.following_error:
            word |= Status.FOLLOWING_ERROR
        return word

    @property
    def position_actual(self) -> int:
        return self.plant.encoder_counts() + self.encoder_slip

    # -- the state machine -------------------------------------------------------------------------

    def command(self, control: int) -> None:
        """A controlword, by SDO or PDO: acted on at once, as a drive's state machine does."""
        rising = control & ~self.controlword
        self.controlword = control
        if self.state is PowerState.FAULT and rising & Control.FAULT_RESET:
            self.following_error = False
            self._enter(PowerState.SWITCH_ON_DISABLED)  # 15
            if self.slave is not None:
                self.slave.emergency(EMCY_ERROR_RESET, 0)
            return
        self._enter(next_state(self.state, control))

    def fault(self, code: int, register: int = REGISTER_GENERIC, *, emcy: bool = True) -> None:
        """A fault the drive detected (or was told of): fault reaction, then *fault* at the
        end of the tick; an EMCY unless ``emcy`` is false (a drive with EMCY off)."""
        if self.state in (PowerState.FAULT_REACTION_ACTIVE, PowerState.FAULT):
            return
        self._enter(PowerState.FAULT_REACTION_ACTIVE)
        if emcy and self.slave is not None:
            self.slave.emergency(code, register)

    def _enter(self, state: PowerState) -> None:
        if state is self.state:
            return
        self.state = state
        self.states_seen.append(state)
        plant = self.plant
        if state is PowerState.OPERATION_ENABLED:
            plant.command(plant.position_m, True)
        elif state in (PowerState.QUICK_STOP_ACTIVE, PowerState.FAULT_REACTION_ACTIVE):
            plant.command(plant.position_m, True)  # the axis held where it is
        else:
            plant.command(plant.position_m, False)

    # -- the tick ----------------------------------------------------------------------------------

    def at_sync(self) -> None:
        """Cyclic synchronous position: the target latched before this SYNC is the setpoint."""
        if self.state is not PowerState.OPERATION_ENABLED or self.mode != CSP:
            return
        plant = self.plant
        target_m = self.target * plant.config.encoder_um_per_count * 1e-6
        travel_m = plant.config.travel_m
        clamped_m = max(-travel_m, min(travel_m, target_m))
        self.limited = clamped_m != target_m
        plant.command(clamped_m, True)

    def after_step(self, now_s: float, sampled: bool = True) -> None:
        if self.state is PowerState.FAULT_REACTION_ACTIVE:
            self._enter(PowerState.FAULT)  # 14: the reaction (hold) took its tick, frozen too
            return
        if not sampled or self.state is not PowerState.OPERATION_ENABLED or self.mode != CSP or \
                self.window == WINDOW_OFF:
            return
        demand = round(self.plant.target_m * 1e6 / self.plant.config.encoder_um_per_count)
        if abs(demand - self.position_actual) > self.window:
            self.following_error = True
            self.fault(EMCY_FOLLOWING_ERROR)
