"""The CiA 402 power state machine as the master sees it: states from the statusword 0x6041,
commands in the controlword 0x6040, and the next command on the way to a wanted state.

Only the master's side is here (a drive runs the machine; hilctl asks it to move and checks
where it went), so the simulated drive's machine is another implementation, not this one.
"""

from __future__ import annotations

from enum import Enum, IntEnum


class State(Enum):
    NOT_READY_TO_SWITCH_ON = "not ready to switch on"
    SWITCH_ON_DISABLED = "switch on disabled"
    READY_TO_SWITCH_ON = "ready to switch on"
    SWITCHED_ON = "switched on"
    OPERATION_ENABLED = "operation enabled"
    QUICK_STOP_ACTIVE = "quick stop active"
    FAULT_REACTION_ACTIVE = "fault reaction active"
    FAULT = "fault"


#: (mask, value) of the statusword's bits 0-3, 5 and 6 for each state (CiA 402, statusword).
_PATTERNS = (
    (0x4F, 0x00, State.NOT_READY_TO_SWITCH_ON),
    (0x4F, 0x40, State.SWITCH_ON_DISABLED),
    (0x6F, 0x21, State.READY_TO_SWITCH_ON),
    (0x6F, 0x23, State.SWITCHED_ON),
    (0x6F, 0x27, State.OPERATION_ENABLED),
    (0x6F, 0x07, State.QUICK_STOP_ACTIVE),
    (0x4F, 0x0F, State.FAULT_REACTION_ACTIVE),
    (0x4F, 0x08, State.FAULT),
)
#: Statusword bits the tick checks (plain ints: an IntFlag's ``&`` costs the tick microseconds).
FAULT_BIT = 1 << 3
#: In cyclic synchronous position, bit 13 reports a following error.
FOLLOWING_ERROR_BIT = 1 << 13
#: statusword & ENABLED_MASK == ENABLED_VALUE exactly in *operation enabled*.
ENABLED_MASK, ENABLED_VALUE = 0x6F, 0x27


class Command(IntEnum):
    """Controlword values of the device control commands."""

    SHUTDOWN = 0x0006
    SWITCH_ON = 0x0007
    ENABLE_OPERATION = 0x000F
    DISABLE_VOLTAGE = 0x0000
    QUICK_STOP = 0x0002
    FAULT_RESET = 0x0080


def state_of(statusword: int) -> State | None:
    """The state the statusword reports, or None for a pattern CiA 402 does not define."""
    for mask, value, state in _PATTERNS:
        if statusword & mask == value:
            return state
    return None


#: Where each command leads from the state it is given in.
RESULT = {Command.SHUTDOWN: State.READY_TO_SWITCH_ON, Command.SWITCH_ON: State.SWITCHED_ON,
          Command.ENABLE_OPERATION: State.OPERATION_ENABLED,
          Command.DISABLE_VOLTAGE: State.SWITCH_ON_DISABLED,
          Command.QUICK_STOP: State.QUICK_STOP_ACTIVE,
          Command.FAULT_RESET: State.SWITCH_ON_DISABLED}

_TO_ENABLED = {State.FAULT: Command.FAULT_RESET, State.SWITCH_ON_DISABLED: Command.SHUTDOWN,
               State.READY_TO_SWITCH_ON: Command.SWITCH_ON,
               State.SWITCHED_ON: Command.ENABLE_OPERATION,
               State.QUICK_STOP_ACTIVE: Command.DISABLE_VOLTAGE}
_TO_DISABLED = {State.OPERATION_ENABLED: Command.QUICK_STOP,
                State.QUICK_STOP_ACTIVE: Command.DISABLE_VOLTAGE,
                State.SWITCHED_ON: Command.DISABLE_VOLTAGE,
                State.READY_TO_SWITCH_ON: Command.DISABLE_VOLTAGE,
                State.FAULT: Command.FAULT_RESET}


def next_command(state: State | None, goal: State) -> Command | None:
    """The command that moves ``state`` one step towards ``goal`` (*operation enabled* or
    *switch on disabled*); None when there is none to give: at the goal, or in a state the
    drive leaves by itself (not ready to switch on, fault reaction active)."""
    if state is goal or state is None:
        return None
    table = _TO_ENABLED if goal is State.OPERATION_ENABLED else _TO_DISABLED
    return table.get(state)
