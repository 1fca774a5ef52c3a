"""Bring-up and shutdown of a CANopen rig, on the ``canopen`` library: NMT, SDO, CiA 402.

Outside the tick the rig's bus is shared with the library's network (its notifier thread reads
the bus); :meth:`Master.detach` stops that thread before the first tick, so the tick alone reads
the bus, and :meth:`Master.attach` starts it again for shutdown. Every step is kept as a
:class:`Step` (which node, which object, what it answered) for the trial's log and the CLI, and
a step that fails raises :class:`BringupError` naming it.
"""

from __future__ import annotations

import functools
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any, NoReturn

import can
import canopen
from canopen.sdo import SdoAbortedError, SdoArray, SdoCommunicationError, SdoRecord, SdoVariable

from hilctl.drivers.canopen import objects as o
from hilctl.drivers.canopen.cia402 import RESULT, Command, State, next_command, state_of
from hilctl.drivers.canopen.config import CanopenConfig
from hilctl.drivers.canopen.eds import find
from hilctl.drivers.canopen.plan import CanopenPlan, Node
from hilctl.drivers.interfaces import ConfigurationError

#: Every step as a line of the process's log (``hilctl run: node 1 (drive) 0x6060:00: ...``).
log = logging.getLogger(__name__)
#: NMT command specifiers (CiA 301).
NMT_START, NMT_PRE_OPERATIONAL, NMT_RESET_NODE = 0x01, 0x80, 0x81
#: The notifier's read timeout: how long detaching may wait for its thread.
_NOTIFIER_CYCLE_S = 0.02
#: Polls of the statusword while a transition is awaited, at most this often.
_POLL_S = 0.002
#: Waits for a heartbeat in steps this long, the in-process rig pumped between them.
_HEARTBEAT_POLL_S = 0.01


@dataclass(frozen=True, slots=True)
class Step:
    """One bring-up step: ``action`` on ``object`` of a node, and what the node answered."""

    node: str
    node_id: int
    object: str  # "0x6060:00", or "NMT"
    action: str  # "write 8", "reset node", "controlword shutdown", ...
    answer: str
    ok: bool

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)

    def __str__(self) -> str:
        mark = "ok" if self.ok else "FAILED"
        return (f"node {self.node_id} ({self.node}) {self.object}: {self.action} → "
                f"{self.answer} [{mark}]")


class BringupError(ConfigurationError):
    """A bring-up or shutdown step failed; ``steps`` are all steps up to it. A configuration
    error: the devices on the bus do not do what the rig file and their EDS say."""

    def __init__(self, step: Step, steps: list[Step]) -> None:
        super().__init__(f"CANopen bring-up: node {step.node_id} ({step.node}) {step.object}: "
                         f"{step.action} → {step.answer}")
        self.steps = steps


def interpolation_period(tick_s: float) -> tuple[int, int]:
    """0x60C2's (value, index): the tick as value · 10^index s, value in [1, 255]."""
    for index in range(0, -7, -1):
        value = round(tick_s / 10.0**index)
        if 1 <= value <= 255 and abs(value * 10.0**index - tick_s) < 1e-12:
            return value, index
    raise ValueError(f"tick {tick_s} s is not a whole number of 10^-k s steps under 256")


class Master:
    """The library's network on the rig's bus and the steps of bring-up and shutdown."""

    def __init__(self, bus: can.BusABC, plan: CanopenPlan, config: CanopenConfig,
                 tick_s: float, pump: Callable[[], None] | None = None) -> None:
        self.plan, self.config, self.tick_s, self._pump = plan, config, tick_s, pump
        self.steps: list[Step] = []
        #: The drive's position actual value when it was enabled: its first target.
        self.start_position = 0
        self.network = canopen.Network(bus)
        self.network.NOTIFIER_CYCLE = _NOTIFIER_CYCLE_S
        self.remote: dict[str, canopen.RemoteNode] = {}
        for node in plan.nodes:
            remote = canopen.RemoteNode(node.node_id, node.od)
            remote.sdo.RESPONSE_TIMEOUT = config.sdo_timeout_s
            self.network.add_node(remote)
            self.remote[node.name] = remote

    # -- the bus ---------------------------------------------------------------------------------

    def attach(self) -> None:
        """Let the library read the bus (its notifier thread) for NMT and SDO."""
        if self.network.notifier is None:
            self.network.connect()

    def detach(self) -> None:
        """Stop the library reading the bus: from here on the tick alone reads it."""
        if self.network.notifier is not None:
            self.network.notifier.stop(self.network.NOTIFIER_SHUTDOWN_TIMEOUT)
            self.network.notifier = None

    # -- the phases ------------------------------------------------------------------------------

    def configure(self) -> None:
        """NMT reset, pre-operational; the PDO mappings, heartbeat producer, and the drive's
        mode, interpolation period and following-error window, each read back."""
        plan, config = self.plan, self.config
        for node in plan.nodes:
            self._reset(node)
        for node in plan.nodes:
            # its SDO answers confirm it; its heartbeat, once 0x1017 is written
            self._nmt(node, NMT_PRE_OPERATIONAL, "PRE-OPERATIONAL", confirm=False)
            self._map_pdos(node)
            self.write(node, o.PRODUCER_HEARTBEAT, config.heartbeat_ms)
            self._heartbeat_state(node, "PRE-OPERATIONAL", str(o.PRODUCER_HEARTBEAT),
                                  "await heartbeat")
        drive = plan.drive
        self.write(drive, o.MODES_OF_OPERATION, o.CSP_MODE)
        self._await_value(drive, o.MODES_OF_OPERATION_DISPLAY, o.CSP_MODE)
        value, index = interpolation_period(self.tick_s)
        self.write(drive, o.INTERPOLATION_PERIOD_VALUE, value)
        self.write(drive, o.INTERPOLATION_PERIOD_INDEX, index)
        self.write(drive, o.FOLLOWING_ERROR_WINDOW, plan.following_error_counts)

    def enable(self) -> None:
        """Each node watches hilctl's heartbeat; the drive's target is its position and its
        state machine walked to *operation enabled*; then NMT start."""
        consumer = self.config.master_node_id << 16 | self.config.heartbeat_timeout_ms
        for node in self.plan.nodes:
            self.write(node, o.CONSUMER_HEARTBEAT, consumer)
        drive = self.plan.drive
        if find(drive.od, o.POSITION_ACTUAL) is not None:
            self.start_position = self.read(drive, o.POSITION_ACTUAL)
            self.write(drive, o.TARGET_POSITION, self.start_position)
        self.walk(State.OPERATION_ENABLED)
        for node in self.plan.nodes:
            self._nmt(node, NMT_START, "OPERATIONAL")

    def disable(self) -> None:
        """The drive walked to *switch on disabled*, the heartbeat watch off, every node
        pre-operational; every step is tried even after one failed, the first failure raised
        after the rest."""
        first: BringupError | None = None
        steps: list[Callable[[], None]] = [functools.partial(self.walk,
                                                             State.SWITCH_ON_DISABLED)]
        for node in self.plan.nodes:
            steps.append(functools.partial(self.write, node, o.CONSUMER_HEARTBEAT, 0))
            steps.append(functools.partial(self._nmt, node, NMT_PRE_OPERATIONAL,
                                           "PRE-OPERATIONAL"))
        for step in steps:
            try:
                step()
            except BringupError as exc:
                first = first or exc
        if first is not None:
            raise first

    # -- CiA 402 ---------------------------------------------------------------------------------

    def walk(self, goal: State) -> None:
        """Controlword commands, each checked in the statusword, until the drive is in ``goal``
        (a drive in *fault* is reset first)."""
        drive = self.plan.drive
        for _ in range(2 * len(State)):
            statusword = self.read(drive, o.STATUSWORD)
            state = state_of(statusword)
            if state is goal:
                return
            command = next_command(state, goal)
            if command is None:  # a state the drive leaves by itself
                self._await_change(drive, state)
                continue
            self.write(drive, o.CONTROLWORD, int(command), check=False,
                       action=f"controlword {command.name.lower().replace('_', ' ')}")
            self._await_state(drive, command, RESULT[command], goal)
        self._fail(drive, str(o.STATUSWORD), f"walk to {goal.value}",
                   f"still {self._state_text(self.read(drive, o.STATUSWORD))}")

    def _await_state(self, drive: Node, command: Command, expected: State, goal: State) -> None:
        deadline = time.monotonic() + self.config.state_timeout_s
        accept = {expected, goal}
        if command is Command.QUICK_STOP:  # with quick stop option 1-3 the drive goes on
            accept.add(State.SWITCH_ON_DISABLED)
        while True:
            statusword = self._upload(drive, o.STATUSWORD)
            if state_of(statusword) in accept:
                self._record(drive, str(o.STATUSWORD), "read", self._state_text(statusword))
                return
            if time.monotonic() > deadline:
                self._fail(drive, str(o.STATUSWORD), f"await {expected.value}",
                           f"{self._state_text(statusword)} after "
                           f"{self.config.state_timeout_s:g} s")
            self._idle()

    def _await_value(self, node: Node, address: o.Address, wanted: int) -> None:
        """Poll ``address`` until it reads ``wanted`` (a display that follows a setting)."""
        deadline = time.monotonic() + self.config.state_timeout_s
        while (value := self._upload(node, address)) != wanted:
            if time.monotonic() > deadline:
                self._fail(node, str(address), f"await {wanted}",
                           f"{value} after {self.config.state_timeout_s:g} s")
            self._idle()
        self._record(node, str(address), "read", str(value))

    def _await_change(self, drive: Node, state: State | None) -> State | None:
        deadline = time.monotonic() + self.config.state_timeout_s
        while time.monotonic() <= deadline:
            now = state_of(self._upload(drive, o.STATUSWORD))
            if now is not state:
                return now
            self._idle()
        self._fail(drive, str(o.STATUSWORD), "await a transition",
                   f"still {state.value if state else 'an undefined state'} after "
                   f"{self.config.state_timeout_s:g} s")

    @staticmethod
    def _state_text(statusword: int) -> str:
        state = state_of(statusword)
        return f"0x{statusword:04X} ({state.value if state else 'undefined state'})"

    # -- NMT -------------------------------------------------------------------------------------

    def _reset(self, node: Node) -> None:
        booted = threading.Event()

        def on_heartbeat(can_id: int, data: bytearray, timestamp: float) -> None:
            if data[:1] == b"\x00":
                booted.set()

        cob_id = o.HEARTBEAT_BASE + node.node_id
        self.network.subscribe(cob_id, on_heartbeat)
        try:
            self.remote[node.name].nmt.send_command(NMT_RESET_NODE)
            answered = self._wait(booted)
        finally:
            self.network.unsubscribe(cob_id, on_heartbeat)
        if not answered:
            self._fail(node, "NMT", "reset node",
                       f"no boot-up message in {self.config.state_timeout_s:g} s")
        self._record(node, "NMT", "reset node", "boot-up")

    def _nmt(self, node: Node, command: int, wanted: str, confirm: bool = True) -> None:
        """An NMT command, and (``confirm``) the node's heartbeat reporting ``wanted``."""
        action = f"enter {wanted.lower()}"
        self.remote[node.name].nmt.send_command(command)
        if confirm:
            self._heartbeat_state(node, wanted, "NMT", action)
        else:
            self._record(node, "NMT", action, "sent")

    def _heartbeat_state(self, node: Node, wanted: str, address: str, action: str) -> None:
        """Heartbeats until one reports ``wanted``, for at most the consumer time."""
        nmt = self.remote[node.name].nmt
        deadline = time.monotonic() + self.config.heartbeat_timeout_ms / 1000.0
        state = "none"
        while state != wanted:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                self._fail(node, address, action, f"heartbeat state {state} after "
                                                  f"{self.config.heartbeat_timeout_ms} ms")
            try:
                state = nmt.wait_for_heartbeat(min(remaining, _HEARTBEAT_POLL_S))
            except canopen.nmt.NmtError:
                state = "none"
                self._idle()
        self._record(node, address, action, f"heartbeat state {state}")

    def _wait(self, event: threading.Event) -> bool:
        deadline = time.monotonic() + self.config.state_timeout_s
        while not event.wait(_POLL_S):
            if time.monotonic() > deadline:
                return False
            self._idle()
        return True

    def _idle(self) -> None:
        if self._pump is not None:
            self._pump()

    # -- PDOs ------------------------------------------------------------------------------------

    def _map_pdos(self, node: Node) -> None:
        """Every PDO of the node off; the plan's mapped (off, entries, count) and switched on
        with transmission type 1, in the order CiA 301 asks for."""
        planned = {(p.comm_index, p.map_index): p for p in self.plan.pdos_of(node.name)}
        for comm in (*range(o.RPDO_COMM, o.RPDO_COMM + 4), *range(o.TPDO_COMM, o.TPDO_COMM + 4)):
            address = o.Address(comm, 1)
            if find(node.od, address) is not None:
                self.write(node, address, self.read(node, address) | o.PDO_INVALID)
        for (comm, mapping), pdo in planned.items():
            self.write(node, o.Address(mapping, 0), 0)
            for sub, entry in enumerate(pdo.entries, 1):
                self.write(node, o.Address(mapping, sub), entry.mapping_value)
            self.write(node, o.Address(mapping, 0), len(pdo.entries))
            self.write(node, o.Address(comm, 2), o.SYNCHRONOUS)
            self.write(node, o.Address(comm, 1), pdo.cob_id)

    # -- SDO -------------------------------------------------------------------------------------

    def read(self, node: Node, address: o.Address) -> int:
        value = self._upload(node, address)
        self._record(node, str(address), "read", str(value))
        return value

    def write(self, node: Node, address: o.Address, value: int, check: bool = True,
              action: str | None = None) -> None:
        """SDO download, then (``check``) upload and compare."""
        action = action or f"write {value}"
        var = self._variable(node, address)
        try:
            var.raw = value
            answer = "written"
            if check:
                back = var.raw
                if back != value:
                    self._fail(node, str(address), action, f"read back {back}")
                answer = f"read back {back}"
        except (SdoAbortedError, SdoCommunicationError) as exc:
            self._fail(node, str(address), action, _sdo_answer(exc))
        self._record(node, str(address), action, answer)

    def _upload(self, node: Node, address: o.Address) -> int:
        try:
            value = self._variable(node, address).raw
        except (SdoAbortedError, SdoCommunicationError) as exc:
            self._fail(node, str(address), "read", _sdo_answer(exc))
        if not isinstance(value, int):
            self._fail(node, str(address), "read", f"not an integer: {value!r}")
        return value

    def _variable(self, node: Node, address: o.Address) -> SdoVariable:
        entry = self.remote[node.name].sdo[address.index]
        if isinstance(entry, SdoRecord | SdoArray):
            return entry[address.subindex]
        return entry

    # -- records ---------------------------------------------------------------------------------

    def _record(self, node: Node, address: str, action: str, answer: str, ok: bool = True
                ) -> Step:
        step = Step(node.name, node.node_id, address, action, answer, ok)
        self.steps.append(step)
        log.info("CANopen %s", step)
        return step

    def _fail(self, node: Node, address: str, action: str, answer: str) -> NoReturn:
        step = self._record(node, address, action, answer, ok=False)
        raise BringupError(step, list(self.steps))


def _sdo_answer(exc: Exception) -> str:
    if isinstance(exc, SdoAbortedError):
        return f"SDO abort {exc}"
    return f"no SDO answer ({exc})"
