"""The master's tick on a CANopen rig: one SYNC, the RPDOs and the TPDOs each tick.

:class:`CanopenRig` is what the loop sees (``read()``, ``drain()``, ``write()``, the lifecycle),
as :class:`hilctl.drivers.rig.RigIO` is on hilctl's own frames. Bring-up and shutdown go through
the ``canopen`` library (:mod:`hilctl.drivers.canopen.bringup`); the tick reads and writes the
python-can bus itself, with the PDO codecs compiled from the mapping, no SDO and no thread.

Order within a tick: ``read()`` takes in the TPDOs that answered the last SYNC, and the EMCY and
heartbeat frames; ``write()`` sends the drive's target, any RPDO whose content changed, hilctl's
heartbeat when it is due, and then the SYNC, at which the nodes apply the RPDOs and sample their
inputs. A fault (an EMCY, the drive's fault bit or its leaving *operation enabled*, a following
error, a heartbeat or TPDO that stops) is flagged on the tick it is seen (``DEVICE``, the link
still up), with its reason in words as :attr:`CanopenRig.device_error`, and the rig made safe at
once: quick stop, the trigger
low, the amplitude zero; shutdown then disables the voltage and walks the nodes back.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from typing import TYPE_CHECKING

from can import CanError

from hilctl.drivers.can.devices import frame_io, frames_sender, open_bus
from hilctl.drivers.canopen import objects as o
from hilctl.drivers.canopen.bringup import BringupError, Master, Step
from hilctl.drivers.canopen.cia402 import (
    ENABLED_MASK,
    ENABLED_VALUE,
    FAULT_BIT,
    FOLLOWING_ERROR_BIT,
    Command,
    state_of,
)
from hilctl.drivers.canopen.codec import pdo_codec
from hilctl.drivers.canopen.fault_words import emcy_words
from hilctl.drivers.interfaces import ConfigurationError, Fault, LifecycleError, LifecycleState
from hilctl.drivers.rig import RigCounters, RigIO, RigSample

if TYPE_CHECKING:
    import can

    from hilctl.drivers.config import RigConfig

#: The inputs the TPDOs carry, as slots of :attr:`CanopenRig.inputs`.
_STATUSWORD, _POSITION, _FORCE = 0, 1, 2
_SLOTS = {"statusword": _STATUSWORD, "position": _POSITION, "force": _FORCE}
#: Heartbeat state byte of an NMT-operational node.
_OPERATIONAL = 0x05
_SYNC = (o.SYNC_ID, b"")
#: The controlword of a tick, as plain ints (an IntEnum's conversion costs the tick).
_ENABLE_OPERATION, _SWITCH_ON = int(Command.ENABLE_OPERATION), int(Command.SWITCH_ON)
_NMT_STATE_NAMES = {0x00: "boot-up", 0x04: "stopped", 0x05: "operational",
                    0x7F: "pre-operational"}


class _Tpdo:
    """One TPDO's codec, the input slots of its entries and its arrival count."""

    __slots__ = ("checked", "decode", "frames", "last_tick", "length", "name", "slots", "span")

    def __init__(self, name: str, decode: Callable[[bytes | bytearray], tuple[int, ...]],
                 length: int, slots: tuple[int, ...]) -> None:
        self.name, self.decode, self.length, self.slots = name, decode, length, slots
        #: the slots as one slice when they follow each other (the drive's: statusword,
        #: position), so that a frame is stored in one assignment
        contiguous = list(slots) == list(range(slots[0], slots[0] + len(slots)))
        self.span = slice(slots[0], slots[0] + len(slots)) if contiguous else None
        self.frames = 0  # arrivals so far
        self.checked = 0  # arrivals at the last check
        self.last_tick = 0  # tick of the newest arrival seen by a check


class _Rpdo:
    """One RPDO's COB-ID, codec and keys of its entries; the values last sent."""

    __slots__ = ("cob_id", "encode", "every_tick", "keys", "last", "ranges")

    def __init__(self, cob_id: int, encode: Callable[..., bytes], keys: tuple[str, ...],
                 ranges: tuple[tuple[int, int], ...], every_tick: bool) -> None:
        self.cob_id, self.encode, self.keys, self.ranges = cob_id, encode, keys, ranges
        self.every_tick = every_tick
        self.last: list[int] | None = None  # the values last sent


class CanopenRig(RigIO):
    """A CANopen drive and I/O nodes behind the loop's ``read()``/``write()``: a RigIO whose
    links are the CANopen nodes (it has neither hilctl's CAN node ``can`` nor the serial
    ``stimulator``; every method of RigIO is its own)."""

    def __init__(self, config: RigConfig, pump: Callable[[], None] | None = None) -> None:

        if config.canopen is None:
            raise ConfigurationError(f"rig.kind = {config.rig.kind!r}: not a CANopen rig")
        self.config, self.pump = config, pump
        self.co = co = config.canopen
        self.plan = plan = config.canopen_plan()
        self.tick_s = 1.0 / config.timing.loop_hz
        self.counters = RigCounters()
        self.tick = 0
        self.link_error: str | None = None
        self.device_error: str | None = None
        self.bus: can.BusABC | None = None
        self.master: Master | None = None
        self._steps: list[Step] = []
        signals = co.signals
        self.load_cell_cal = co.load_cell(config.load_cell)
        self._position = signals.position
        self._target = signals.target
        self._trigger_mask = 1 << signals.trigger.bit
        self._amplitude = signals.amplitude
        self._travel_um = config.travel_um
        self._default_amplitude_mv = config.stimulator.amplitude_mv
        self._timing = config.timing
        self._tpdos: dict[int, _Tpdo] = {}
        self._rpdos: list[_Rpdo] = []
        for pdo in plan.pdos:
            codec = pdo_codec(pdo)
            keys = tuple(e.key for e in pdo.entries)
            if pdo.receive:
                self._rpdos.append(_Rpdo(codec.cob_id, codec.encode, keys, codec.ranges,
                                         pdo.every_tick))
            else:
                self._tpdos[codec.cob_id] = _Tpdo(f"{pdo.name} of node {pdo.node_id} "
                                                  f"({pdo.node})", codec.decode, codec.length,
                                                  tuple(_SLOTS[k] for k in keys))
        drive_tpdo = next(p for p in plan.pdos_of(plan.drive.name) if not p.receive)
        self._reference = self._tpdos[drive_tpdo.cob_id]  # its arrivals answer the SYNCs
        self._force_tpdo = next(t for t in self._tpdos.values() if _FORCE in t.slots)
        self._names = {n.node_id: n.name for n in plan.nodes}
        self._emcy_ids = {o.EMCY_BASE + n.node_id: n.node_id for n in plan.nodes}
        self._heartbeat_ids = {o.HEARTBEAT_BASE + n.node_id: n.node_id for n in plan.nodes}
        self._heartbeat_timeout_ticks = max(1, round(co.heartbeat_timeout_ms * 1e-3
                                                     * config.timing.loop_hz))
        self._heartbeat_every = max(1, round(co.heartbeat_ms * 1e-3 * config.timing.loop_hz))
        self._master_heartbeat = (o.HEARTBEAT_BASE + co.master_node_id, bytes([_OPERATIONAL]))
        self._following_error_um = plan.following_error_counts * self._position.m_per_count * 1e6
        self._reset_tick_state()

    def _reset_tick_state(self) -> None:
        self.inputs = [0, 0, 0]
        self.outputs = {"target": 0, "controlword": int(Command.ENABLE_OPERATION),
                        "trigger": 0, "amplitude": 0}
        self.syncs = 0
        self.emcy: tuple[int, int] | None = None  # (node id, error code) of the first EMCY
        self.nmt_news: tuple[int, int] | None = None  # (node id, state) not operational
        self.heartbeat_ticks = dict.fromkeys(self._heartbeat_ids.values(), self.tick)
        self._heartbeat_deadline = self._next_heartbeat_deadline()
        self.error_code = 0
        self.unknown_frames = 0
        self._force_frames = 0
        for tpdo in self._tpdos.values():
            tpdo.frames, tpdo.checked, tpdo.last_tick = 0, 0, self.tick
        for rpdo in self._rpdos:
            rpdo.last = None

    def _next_heartbeat_deadline(self) -> int:
        """The last tick before the oldest heartbeat is missed: the tick compares against it
        alone, and looks at each node only past it."""
        return min(self.heartbeat_ticks.values()) + self._heartbeat_timeout_ticks

    # -- lifecycle --------------------------------------------------------------------------------

    @property
    def bringup(self) -> list[Step]:
        """Every bring-up and shutdown step so far: node, object, answer."""
        return list(self.master.steps) if self.master is not None else list(self._steps)

    def _on_configure(self) -> None:
        self.bus = bus = open_bus(self.config.can)
        self._send_frames, self._recv_frames = frames_sender(bus), frame_io(bus)[1]
        self.master = Master(bus, self.plan, self.co, self.tick_s, self.pump)
        try:
            self.master.attach()
            self.master.configure()
        except BaseException:
            self._release()
            raise

    def _on_activate(self) -> None:
        assert self.master is not None
        self.link_error = self.device_error = None
        self.master.attach()
        try:
            self.master.enable()
        except BringupError:
            with contextlib.suppress(BringupError):  # part-way up; the failed step is the news
                self._walk_back()
            raise
        self.master.detach()
        self._recv_frames()  # what came during bring-up was the library's
        self._reset_tick_state()
        self.outputs["target"] = self.master.start_position  # the drive holds where it is

    def _on_deactivate(self) -> None:
        """Safe outputs by PDO at once, then the state machine and NMT by SDO."""
        self._make_safe(Command.QUICK_STOP)
        self._make_safe(Command.DISABLE_VOLTAGE)
        try:
            self._walk_back()
        except BringupError as exc:
            self.link_error = self.link_error or str(exc)
            self.counters.link_errors += 1

    def _walk_back(self) -> None:
        """The drive to *switch on disabled*, the nodes to pre-operational, by SDO and NMT."""
        assert self.master is not None
        self.master.attach()
        self.master.disable()

    def _on_close(self) -> None:
        self._release()

    def _release(self) -> None:
        if self.master is not None:
            self._steps = list(self.master.steps)
            self.master.detach()
        if self.bus is not None:
            self.bus.shutdown()
            self.bus = None

    # -- the tick ---------------------------------------------------------------------------------

    def _poll(self) -> None:
        """Take in every frame that has arrived; never waits."""
        tpdos, inputs, tick = self._tpdos, self.inputs, self.tick
        for frame_id, data, extended in self._recv_frames():
            tpdo = tpdos.get(frame_id)
            if tpdo is not None and not extended and len(data) == tpdo.length:
                if tpdo.span is not None:
                    inputs[tpdo.span] = tpdo.decode(data)
                else:
                    for slot, value in zip(tpdo.slots, tpdo.decode(data), strict=True):
                        inputs[slot] = value
                tpdo.frames += 1
            elif frame_id in self._heartbeat_ids and data:
                node_id = self._heartbeat_ids[frame_id]
                self.heartbeat_ticks[node_id] = tick
                self._heartbeat_deadline = self._next_heartbeat_deadline()
                if data[0] != _OPERATIONAL and self.nmt_news is None:
                    self.nmt_news = (node_id, data[0])
            elif frame_id in self._emcy_ids and len(data) >= 2:
                code = data[0] | data[1] << 8
                if code and self.emcy is None:  # 0x0000: the node's "error reset"
                    self.emcy = (self._emcy_ids[frame_id], code)
                    self.error_code = code
            else:
                self.unknown_frames += 1

    def drain(self) -> None:
        """Take in what has arrived so far, between ticks; an I/O error takes the link down."""
        if self.bus is not None and self.link_error is None:
            try:
                self._poll()
            except (CanError, OSError) as exc:
                self._down(f"{type(exc).__name__}: {exc}", Fault.LINK_DOWN)

    def read(self) -> RigSample:
        """The newest inputs and this tick's faults (a fault also makes the rig safe)."""
        self.tick = tick = self.tick + 1
        self.drain()
        faults = Fault.NONE
        active = self._state is LifecycleState.ACTIVE
        if self.link_error is None and self.device_error is None and active:
            faults = self._check(tick)
        if self.link_error is not None:
            faults |= Fault.LINK_DOWN | self._fault_flags
        elif self.device_error is not None:
            faults |= Fault.DEVICE | self._fault_flags
        force = self._force_tpdo
        fresh = force.frames != self._force_frames
        self._force_frames = force.frames
        lag = max(0, self.syncs - self._reference.frames)  # SYNCs not answered yet
        if fresh and lag > self._timing.max_lag_ticks:
            faults |= Fault.LATE
            self.counters.late_samples += 1
        counts = self.inputs[_FORCE]
        statusword = self.inputs[_STATUSWORD]
        return RigSample(tick, self.load_cell_cal.force_n(counts), counts,
                         self._position_um(self.inputs[_POSITION]), statusword,
                         self.error_code, lag, fresh, faults)

    def _check(self, tick: int) -> Fault:
        """The first fault seen this tick, made safe and worded; else the counted ones."""
        if self.emcy is not None:
            node_id, code = self.emcy
            drive = node_id == self.plan.drive.node_id
            return self._latch(emcy_words(code, node_id, self._names[node_id]),
                               Fault.DRIVE_FAULT if drive else Fault.NONE)
        if self.nmt_news is not None:
            node_id, state = self.nmt_news
            return self._latch(
                f"node {node_id} ({self._names[node_id]}) left NMT operational: its heartbeat "
                f"reports {_NMT_STATE_NAMES.get(state, f'state 0x{state:02X}')}",
                Fault.DRIVE_FAULT)
        for node_id, seen in (self.heartbeat_ticks.items()
                              if tick > self._heartbeat_deadline else ()):
            if tick - seen > self._heartbeat_timeout_ticks:
                return self._latch(
                    f"heartbeat of node {node_id} ({self._names[node_id]}) missed for "
                    f"{(tick - seen) * self.tick_s * 1e3:g} ms, past the consumer time "
                    f"{self.co.heartbeat_timeout_ms} ms", Fault.TIMEOUT)
        for tpdo in self._tpdos.values():
            if tpdo.frames != tpdo.checked:
                tpdo.last_tick, tpdo.checked = tick, tpdo.frames
            elif tick - tpdo.last_tick > self.co.tpdo_timeout_ticks:
                self.counters.timeouts += 1
                return self._latch(f"{tpdo.name} missing for {tick - tpdo.last_tick} "
                                       f"ticks (canopen.tpdo_timeout_ticks = "
                                       f"{self.co.tpdo_timeout_ticks})", Fault.TIMEOUT)
        if self._reference.last_tick == tick:
            return self._check_statusword(self.inputs[_STATUSWORD])
        return Fault.NONE

    def _check_statusword(self, statusword: int) -> Fault:
        """Three bit tests each tick; the words only for a fault."""
        if not statusword & (FAULT_BIT | FOLLOWING_ERROR_BIT) and \
                statusword & ENABLED_MASK == ENABLED_VALUE:
            return Fault.NONE
        drive = f"node {self.plan.drive.node_id} ({self.plan.drive.name})"
        state = state_of(statusword)
        shown = f"0x{statusword:04X} ({state.value if state else 'undefined state'})"
        if statusword & FAULT_BIT:
            return self._latch(f"drive {drive} reports a fault: statusword {shown}",
                               Fault.DRIVE_FAULT)
        if statusword & FOLLOWING_ERROR_BIT:
            return self._latch(
                f"following error: drive {drive} is more than "
                f"{self.plan.following_error_counts} counts ({self._following_error_um:g} µm) "
                f"behind its target (statusword {shown})", Fault.DRIVE_FAULT)
        return self._latch(f"drive {drive} left operation enabled: statusword {shown}",
                           Fault.DRIVE_FAULT)

    def _latch(self, reason: str, flag: Fault) -> Fault:
        """Latch a device's fault: its reason in words, its flag (with DEVICE, which ends the
        trial on this tick) on every read from now on; the outputs made safe on this tick."""
        self.device_error, self._fault_flags = reason, flag
        self.counters.link_errors += 1
        self._make_safe(Command.QUICK_STOP)
        return flag | Fault.DEVICE

    def _down(self, reason: str, flag: Fault) -> None:
        self.link_error = reason
        self._fault_flags = flag
        self.counters.link_errors += 1

    _fault_flags = Fault.NONE

    def _make_safe(self, command: Command) -> None:
        """``command`` in the controlword, the trigger low, the amplitude zero, applied at a
        SYNC of their own; a bus that fails here stays as it is (shutdown tries again)."""
        if self.bus is None:
            return
        outputs = self.outputs
        outputs["controlword"], outputs["trigger"], outputs["amplitude"] = int(command), 0, 0
        with contextlib.suppress(CanError, OSError):
            self._send_outputs()

    def write(self, setpoint_um: float, enable: bool, pulse: bool,
              amplitude_mv: int | None = None) -> None:
        """The target (clamped to the travel), the controlword, one trigger tick at
        ``amplitude_mv`` (the configured amplitude when None), then the SYNC. After a fault the
        outputs stay safe and nothing is sent."""
        if enable and self._state is not LifecycleState.ACTIVE:
            raise LifecycleError(f"CanopenRig.write(enable=True) in state {self._state.value}")
        if self.link_error is not None or self.device_error is not None or self.bus is None:
            return
        outputs = self.outputs
        outputs["target"] = self._target_counts(setpoint_um)
        outputs["controlword"] = _ENABLE_OPERATION if enable else _SWITCH_ON
        outputs["trigger"] = self._trigger_mask if pulse else 0
        if pulse and self._amplitude is not None:
            mv = self._default_amplitude_mv if amplitude_mv is None else amplitude_mv
            outputs["amplitude"] = round(mv * 1e-3 / self._amplitude.v_per_count)
        try:
            self._send_outputs(self.tick % self._heartbeat_every == 0)
        except (CanError, OSError) as exc:
            self._down(f"{type(exc).__name__}: {exc}", Fault.LINK_DOWN)

    def _send_outputs(self, heartbeat: bool = False) -> None:
        """Each RPDO that goes every tick or whose values changed, hilctl's heartbeat if due,
        then the SYNC: the tick's frames in one send (one write on the fast SLCAN bus)."""
        outputs = self.outputs
        frames = []
        for rpdo in self._rpdos:
            values = [outputs[k] for k in rpdo.keys]
            if rpdo.every_tick or values != rpdo.last:
                frames.append((rpdo.cob_id, rpdo.encode(*[
                    lo if v < lo else hi if v > hi else v
                    for v, (lo, hi) in zip(values, rpdo.ranges, strict=True)])))
                rpdo.last = values
        if heartbeat:
            frames.append(self._master_heartbeat)
        frames.append(_SYNC)
        self._send_frames(frames)
        self.syncs += 1

    # -- units ------------------------------------------------------------------------------------

    def _position_um(self, counts: int) -> float:
        return (counts - self._position.zero_counts) * self._position.m_per_count * 1e6

    def _target_counts(self, setpoint_um: float) -> int:
        travel = self._travel_um
        setpoint_um = travel if setpoint_um > travel else max(setpoint_um, -travel)
        return round(setpoint_um * 1e-6 / self._target.m_per_count) + self._target.zero_counts
