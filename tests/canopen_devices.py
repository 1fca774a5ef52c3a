"""CANopen devices that hilctl did not write, for the acceptance test of issue 22.

A CiA 402 drive (node 1) and a CiA 401 I/O module (node 2), each a ``canopen.LocalNode`` on the
shipped EDS files, behind the device end of an SLCAN adapter on a pseudo-terminal. Nothing here
comes from hilctl's simulator: everything CANopen is the library's (its network and notifier
thread, SDO server, NMT slave with its heartbeat timer, EMCY producer, and the PDO maps read
from the dictionary as the master configured them), and the rest is what a device's firmware
adds: the drive's state machine applying its target at SYNC, a load that answers the position
with a force, and the synchronous TPDOs. Each SYNC is logged, so that a test can say what the
devices saw.
"""

from __future__ import annotations

import contextlib
import functools
import os
import select
import struct
import threading
import tty
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar, Literal

import can
import canopen

EDS = Path(__file__).resolve().parents[1] / "docs" / "examples" / "eds"
DRIVE_EDS, IO_EDS = EDS / "generic-cia402-drive.eds", EDS / "generic-cia401-io.eds"
DRIVE_ID, IO_ID = 1, 2
SYNC_ID = 0x080
TARGET, CONTROLWORD, MODE = 0x607A, 0x6040, 0x6060
#: The load on the drive: a tendon slack at the travel's short end, then a spring of 0.6 N/mm (a
#: passive muscle's, roughly: 1.8 N at the VCM's zero), read by a ±10 V amplifier at 1.5e-4 N
#: per count, as the example rig file's force signal says.
SLACK_UM, SPRING_N_PER_UM, N_PER_COUNT = -3000, 0.6e-3, 1.5e-4
#: What the devices can be made to do wrong: an EMCY from the drive (which stays enabled: a
#: warning-class over-current), its heartbeat stopping, its state machine faulting silently.
Failure = Literal["emcy", "heartbeat", "fault"]
EMCY_CODE = 0x2310
#: The devices' reader's SCHED_FIFO priority: below the loop's (hilctl.runtime.rt), above the
#: rest of the machine.
DEVICE_PRIORITY = 50


class PtySlcanBus(can.BusABC):
    """A python-can bus on the adapter's side of a pseudo-terminal: the host's ``t`` lines arrive
    as messages, messages sent go to the host as ``t`` lines, and the adapter's commands (bit
    rate, open, close, version) are answered as a Lawicel adapter answers them; a line it cannot
    parse gets a BELL. What goes to the host is written in as few writes as it can (a pty write
    wakes the host's reader, and costs a context switch): the frames of one :meth:`batch`
    together, each received frame's ``z`` with the next write. A write the host leaves no room
    for is dropped whole, as by an adapter whose host stalls."""

    def __init__(self) -> None:
        self._fd, self._slave_fd = os.openpty()
        tty.setraw(self._slave_fd)
        os.set_blocking(self._fd, False)
        self.path = os.ttyname(self._slave_fd)
        self.dropped = self.errors = 0
        self._buf = b""
        self._acks = 0
        self._batch: list[bytes] | None = None
        self._batch_thread = 0
        self._send_lock = threading.Lock()
        self.realtime: bool | None = None  # whether the reader got its real-time priority
        self.channel_info = f"SLCAN adapter on {self.path}"
        super().__init__(channel=self.path)

    def _write(self, data: bytes) -> None:
        with self._send_lock:
            data, self._acks = b"z\r" * self._acks + data, 0
            try:
                written = os.write(self._fd, data)
            except BlockingIOError:
                written = 0
            if written == 0:
                self.dropped += 1
            elif written < len(data):  # the tail of a line must follow, or the host reads junk
                select.select([], [self._fd], [], 1.0)
                os.write(self._fd, data[written:])

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        line = b"t%03X%d%s\r" % (msg.arbitration_id, msg.dlc,
                                 bytes(msg.data).hex().upper().encode())
        if self._batch is not None and threading.get_ident() == self._batch_thread:
            self._batch.append(line)
        else:
            self._write(line)

    @contextlib.contextmanager
    def batch(self) -> Iterator[None]:
        """The frames this thread sends meanwhile go to the host in one write."""
        self._batch, self._batch_thread = [], threading.get_ident()
        try:
            yield
        finally:
            lines, self._batch = self._batch, None
            if lines:
                self._write(b"".join(lines))

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self.realtime is None:
            self.realtime = _own_processor()
        while b"\r" not in self._buf:
            if self._acks:  # nothing more to act on: the acks go now
                self._write(b"")
            ready, _, _ = select.select([self._fd], [], [], timeout)
            if not ready:
                return None, False
            try:
                self._buf += os.read(self._fd, 4096)
            except OSError:
                return None, False
        line, _, self._buf = self._buf.partition(b"\r")
        if line[:1] == b"t":
            try:
                frame_id, dlc = int(line[1:4], 16), int(line[4:5])
                data = bytes.fromhex(line[5:].decode())
            except ValueError:
                frame_id, dlc, data = 0, -1, b""
            if len(data) != dlc:
                self.errors += 1
                self._write(b"\a")
                return None, False
            with self._send_lock:
                self._acks += 1
            return can.Message(arbitration_id=frame_id, is_extended_id=False, data=data), False
        replies = {b"V": b"V1013\r", b"v": b"v1013\r", b"N": b"NA001\r", b"F": b"F00\r"}
        self._write(replies.get(line, b"\r"))
        return None, False

    def shutdown(self) -> None:
        super().shutdown()
        for fd in (self._fd, self._slave_fd):
            os.close(fd)


def _own_processor() -> bool:
    """Give the calling thread (the devices' reader, which does all their work) a real-time
    priority below the loop's, where the machine allows it: bought devices have processors of
    their own, and on a shared machine a normal thread can fall seconds behind a 2 kHz bus."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(DEVICE_PRIORITY))
    except (PermissionError, OSError):
        return False
    return True


@dataclass
class DeviceLog:
    """What the devices saw, one entry per SYNC while the drive is NMT operational."""

    targets: list[int] = field(default_factory=list)  # the drive's target applied at the SYNC
    target_frames: list[int] = field(default_factory=list)  # target RPDOs since the last SYNC
    enabled_csp: list[bool] = field(default_factory=list)  # operation enabled, in mode 8
    states: list[tuple[int, str]] = field(default_factory=list)  # (SYNCs so far, new state)
    controlwords: list[tuple[int, int]] = field(default_factory=list)  # (SYNCs, new word)
    triggers: int = 0
    failed_at_sync: int | None = None  # the index of the SYNC at which the drive failed

    @property
    def syncs(self) -> int:
        return len(self.targets)


class Devices:
    """The drive and the I/O module on one library network; ``failure`` is done to the drive
    at the SYNC of index ``fail_at_sync`` (0 the first after NMT start), from the bus's own
    thread, before the TPDOs answering it."""

    _STATUS: ClassVar[dict[str, int]] = {
        "switch on disabled": 0x0250, "ready to switch on": 0x0231, "switched on": 0x0233,
        "operation enabled": 0x0237, "quick stop active": 0x0217, "fault": 0x0218}

    def __init__(self, failure: Failure | None = None, fail_at_sync: int = 0) -> None:
        self.failure, self.fail_at_sync = failure, fail_at_sync
        self.log = DeviceLog()
        self.bus = PtySlcanBus()
        self.network = canopen.Network(self.bus)
        self.drive = self.network.create_node(DRIVE_ID, str(DRIVE_EDS))
        self.io = self.network.create_node(IO_ID, str(IO_EDS))
        self.nodes = (self.drive, self.io)
        self._state = "switch on disabled"
        self._controlword = self._target = self._mode = 0
        self._target_frames = 0
        self._last_output = 0
        self._counted: set[int] = set()  # RPDO maps whose arrivals are counted
        self.drive.add_write_callback(self._on_write)
        self.drive.add_read_callback(self._on_read)
        for node in self.nodes:
            node.add_write_callback(functools.partial(self._on_node_write, node))
        self.network.subscribe(0x000, self._on_nmt)  # after the library's NMT slave
        self.network.subscribe(SYNC_ID, self._on_sync)
        self.network.connect()
        for node in self.nodes:
            self._boot(node)

    @property
    def path(self) -> str:
        """The adapter's serial port, for the host's ``[can] channel``."""
        return self.bus.path

    def close(self) -> None:
        for node in self.nodes:
            node.nmt.stop_heartbeat()
        self.network.disconnect()

    @staticmethod
    def _boot(node: canopen.LocalNode) -> None:
        """Boot-up message, then pre-operational and the heartbeat (the library's NMT slave)."""
        node.nmt.send_command(0x81)
        node.nmt.send_command(0x80)

    def _on_node_write(self, node: canopen.LocalNode, *, index: int, subindex: int, od: object,
                       data: bytes) -> None:
        """A PDO's COB-ID written (the last step of its configuration, CiA 301 7.5.2.35-38):
        the PDO read from the dictionary as it now stands, subscribed if it is an RPDO, so
        that the node answers the first SYNC after NMT start at once."""
        comm = index & 0xFF00
        if subindex != 1 or comm not in (0x1400, 0x1800) or index & 0xFF > 3:
            return
        node.data_store.setdefault(index, {})[subindex] = bytes(data)  # the library stores
        pdo = (node.rpdo if comm == 0x1400 else node.tpdo).map[(index & 0xFF) + 1]  # it after
        pdo.read()  # reading the dictionary, and subscribing an RPDO
        if node is self.drive and comm == 0x1400 and id(pdo) not in self._counted:
            self._counted.add(id(pdo))
            pdo.add_callback(self._on_drive_rpdo)

    def _on_nmt(self, can_id: int, data: bytearray, timestamp: float) -> None:
        """After the library's NMT slave took the command: a reset boots the node again."""
        command, target = data[0], data[1]
        for node in self.nodes:
            if target not in (0, node.id):
                continue
            if command in (0x81, 0x82):
                for index in list(node.data_store):
                    if command == 0x81 or 0x1000 <= index < 0x2000:
                        del node.data_store[index]
                if node is self.drive and command == 0x81:  # the application restarts too
                    self._controlword = self._target = self._mode = 0
                    self._enter("switch on disabled")
                self._boot(node)

    # -- the drive's firmware: CiA 402 state machine, CSP at SYNC ---------------------------------

    def _on_read(self, index: int, subindex: int, od: object) -> int | None:
        if index == 0x6041:
            return self._STATUS[self._state]
        if index == 0x6061:
            return self._mode
        if index == 0x6064:
            return self._target  # a stiff servo: at its target at each SYNC
        return None

    def _on_write(self, index: int, subindex: int, od: object, data: bytes) -> None:
        if index == CONTROLWORD:
            self._command(struct.unpack("<H", data)[0])
        elif index == TARGET:
            self._target = struct.unpack("<i", data)[0]
        elif index == MODE:
            self._mode = struct.unpack("<b", data)[0]

    def _on_drive_rpdo(self, pdo: canopen.pdo.PdoMap) -> None:
        if any(var.index == TARGET for var in pdo.map):
            self._target_frames += 1

    def _command(self, control: int) -> None:
        rising_reset = control & 0x80 and not self._controlword & 0x80
        if control != self._controlword:
            self.log.controlwords.append((self.log.syncs, control))
        self._controlword = control
        state = self._state
        if state == "fault":
            state = "switch on disabled" if rising_reset else state
        elif not control & 0x02:
            state = "switch on disabled"
        elif not control & 0x04:
            state = "quick stop active" if state in ("operation enabled",
                                                     "quick stop active") \
                else "switch on disabled"
        elif control & 0x0F == 0x06:
            state = state if state == "quick stop active" else "ready to switch on"
        elif control & 0x0F == 0x07 and state in ("ready to switch on", "operation enabled"):
            state = "switched on"
        elif control & 0x0F == 0x0F and state in ("ready to switch on", "switched on",
                                                   "quick stop active"):
            state = "operation enabled"
        self._enter(state)

    def _enter(self, state: str) -> None:
        if state != self._state:
            self._state = state
            self.log.states.append((self.log.syncs, state))

    def _on_sync(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if self.drive.nmt.state != "OPERATIONAL":
            return
        log = self.log
        for node in self.nodes:  # the RPDOs received since the last SYNC apply now
            for pdo in node.rpdo.map.values():
                if pdo.enabled and pdo.is_received:
                    pdo.is_received = False
                    for var in pdo.map:
                        node.set_data(var.index, var.subindex, var.get_data())
        log.targets.append(self._target)
        log.target_frames.append(self._target_frames)
        self._target_frames = 0
        log.enabled_csp.append(self._state == "operation enabled" and self._mode == 8)
        output = self.io.data_store.get(0x6200, {}).get(1, b"\0")[0]
        log.triggers += bool(output & 1 and not self._last_output & 1)
        self._last_output = output
        force_n = max(0, self._target - SLACK_UM) * SPRING_N_PER_UM
        self.io.set_data(0x6401, 1, struct.pack("<h", min(32767, round(force_n / N_PER_COUNT))))
        if self.failure is not None and log.syncs - 1 == self.fail_at_sync:
            log.failed_at_sync = self.fail_at_sync
            self._fail(self.failure)
        with self.bus.batch():
            for node in self.nodes:
                if node.nmt.state != "OPERATIONAL":
                    continue
                for pdo in node.tpdo.map.values():
                    if pdo.enabled and pdo.trans_type is not None and 1 <= pdo.trans_type <= 240:
                        for var in pdo.map:
                            var.set_data(node.get_data(var.index, var.subindex))
                        pdo.transmit()

    def _fail(self, failure: Failure) -> None:
        if failure == "emcy":
            self.drive.emcy.send(EMCY_CODE, 0x03)  # generic + current in the error register
        elif failure == "heartbeat":
            self.drive.nmt.stop_heartbeat()
        else:
            self._enter("fault")
