"""One simulated CANopen slave (CiA 301) on the ``canopen`` library's ``LocalNode``.

The library gives the object dictionary (loaded from the device's EDS) and the SDO server; this
module adds what a slave's firmware does around them, stepped by its caller instead of by
threads so that a lock-step rig stays deterministic: NMT (boot-up, pre-operational, operational,
stopped, resets), RPDOs latched on arrival and applied at SYNC, synchronous TPDOs sent in answer
to the SYNC, the heartbeat producer (0x1017) and EMCY (0x1014).

The PDO layout is whatever the master wrote into 0x1400-0x1A03 by SDO: it is read from the
object dictionary when the node enters operational, never assumed. The application behind the
dictionary (a CiA 402 drive, a CiA 401 I/O module) is a :class:`SlaveApplication`: it owns the
objects it serves live, and the SDO server reaches them through the node's read and write
callbacks, as a PDO does through the codecs built here.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from enum import IntEnum
from pathlib import Path
from typing import Any, Protocol

import canopen
from canopen.objectdictionary import ODVariable

from hilctl.virtual_env.params import TICK_S

Frame = tuple[int, bytes]

NMT_COB_ID = 0x000
DEFAULT_SYNC_COB_ID = 0x080
HEARTBEAT_BASE = 0x700
_COB_ID_INVALID = 1 << 31
_COB_ID_MASK = 0x7FF
_PDO_SLOTS = 4
_RPDO_COMM, _RPDO_MAP, _TPDO_COMM, _TPDO_MAP = 0x1400, 0x1600, 0x1800, 0x1A00
#: Transmission types (CiA 301 7.5.2.35): 0 acyclic synchronous, 1-240 every n-th SYNC,
#: 254/255 event-driven.
_SYNC_EVERY_MAX = 240


class NmtState(IntEnum):
    """The NMT states as the heartbeat reports them (CiA 301 7.2.8.3.2.1)."""

    BOOT_UP = 0
    STOPPED = 4
    OPERATIONAL = 5
    PRE_OPERATIONAL = 127


class NmtCommand(IntEnum):
    START = 0x01
    STOP = 0x02
    ENTER_PRE_OPERATIONAL = 0x80
    RESET_NODE = 0x81
    RESET_COMMUNICATION = 0x82


class SlaveApplication(Protocol):
    """The device behind the object dictionary: the objects it serves live, and its step."""

    def owns(self, index: int, subindex: int) -> bool: ...
    def read_object(self, index: int, subindex: int) -> int: ...
    def write_object(self, index: int, subindex: int, value: int) -> None: ...
    def at_sync(self) -> None:
        """The RPDOs latched before this SYNC have been applied: act on them."""
    def after_step(self, now_s: float, sampled: bool = True) -> None:
        """The tick has ended at ``now_s``: sample the plant, check, raise what is to be raised;
        with ``sampled`` false the plant's clock stood still (bring-up on an in-process rig), and
        only what the device does in its own time goes on (a drive's fault reaction)."""
    def reset(self) -> None: ...


@dataclass(frozen=True, slots=True)
class _Entry:
    index: int
    subindex: int
    layout: struct.Struct


@dataclass(slots=True)
class _Pdo:
    """One PDO as the master configured it: COB-ID, transmission type, mapped objects."""

    cob_id: int
    transmission_type: int
    entries: tuple[_Entry, ...]
    size: int
    latched: bytes | None = None  # RPDO: the newest frame, applied at the next SYNC
    last_sent: bytes | None = None  # TPDO: for acyclic and event-driven types
    syncs: int = 0  # TPDO: SYNCs counted towards "every n-th"


class CanopenSlave:
    """A slave: frames in with :meth:`receive`, the plant stepped by the caller, then
    :meth:`transmit` for what the slave sends at the end of the tick."""

    def __init__(self, node_id: int, eds: str | Path, application: SlaveApplication) -> None:
        self.node = canopen.LocalNode(node_id, str(eds))
        self.node_id = node_id
        self.application = application
        self._outbox: list[Frame] = []
        self.network = _OutboxNetwork(self._outbox)
        self.network.add_node(self.node)  # the library's SDO server on 0x600 + id
        # NMT and the heartbeat are stepped here, not on the library's timer threads
        self.network.unsubscribe(NMT_COB_ID, self.node.nmt.on_command)
        self.node._write_callbacks.remove(self.node.nmt.on_write)
        self.node.add_read_callback(self._read_live)
        self.node.add_write_callback(self._write_live)
        self.nmt_state = NmtState.BOOT_UP
        self.heartbeat_enabled = True  # fault injection silences it
        self.tpdo_enabled = True  # fault injection drops them
        self.syncs_seen = 0
        self._rpdos: dict[int, _Pdo] = {}
        self._tpdos: list[_Pdo] = []
        self._sync_cob_id = DEFAULT_SYNC_COB_ID
        self._pending_syncs = 0
        self._heartbeat_ticks = 0
        self._ticks_since_heartbeat = 0
        self._boot()

    # -- the object dictionary ---------------------------------------------------------------------

    def value(self, index: int, subindex: int = 0) -> Any:
        """An object's value as the dictionary holds it (the application's live ones too)."""
        obj = self.node._find_object(index, subindex)
        return obj.decode_raw(self.node.get_data(index, subindex))

    def _read_live(self, *, index: int, subindex: int, od: ODVariable) -> int | None:
        app = self.application
        return app.read_object(index, subindex) if app.owns(index, subindex) else None

    def _write_live(self, *, index: int, subindex: int, od: ODVariable, data: bytes) -> None:
        if self.application.owns(index, subindex):
            self.application.write_object(index, subindex, int(od.decode_raw(data)))
        elif index == 0x1017:
            self._set_heartbeat(int(od.decode_raw(data)))
        elif index == 0x1005:
            self._sync_cob_id = int(od.decode_raw(data)) & _COB_ID_MASK

    def _has(self, index: int, subindex: int = 0) -> bool:
        try:
            self.node._find_object(index, subindex)
        except canopen.SdoAbortedError:
            return False
        return True

    # -- NMT ---------------------------------------------------------------------------------------

    def _boot(self) -> None:
        """Power-on or reset: boot-up message, then pre-operational."""
        self._outbox.append((HEARTBEAT_BASE + self.node_id, bytes((NmtState.BOOT_UP,))))
        self.nmt_state = NmtState.PRE_OPERATIONAL
        self._rpdos, self._tpdos, self._pending_syncs = {}, [], 0
        self._sync_cob_id = (self.value(0x1005) & _COB_ID_MASK if self._has(0x1005)
                             else DEFAULT_SYNC_COB_ID)
        self._set_heartbeat(self.value(0x1017) if self._has(0x1017) else 0)

    def _set_heartbeat(self, period_ms: int) -> None:
        self._heartbeat_ticks = round(period_ms * 1e-3 / TICK_S)
        self._ticks_since_heartbeat = 0

    def _nmt(self, data: bytes) -> None:
        if len(data) != 2 or data[1] not in (0, self.node_id):
            return
        command = data[0]
        if command == NmtCommand.START:
            self._configure_pdos()
            self.nmt_state = NmtState.OPERATIONAL
        elif command == NmtCommand.STOP:
            self.nmt_state = NmtState.STOPPED
        elif command == NmtCommand.ENTER_PRE_OPERATIONAL:
            self.nmt_state = NmtState.PRE_OPERATIONAL
        elif command == NmtCommand.RESET_NODE:
            self.node.data_store.clear()
            self.application.reset()
            self._boot()
        elif command == NmtCommand.RESET_COMMUNICATION:
            for index in [i for i in self.node.data_store if 0x1000 <= i < 0x2000]:
                del self.node.data_store[index]
            self._boot()

    # -- PDOs --------------------------------------------------------------------------------------

    def _configure_pdos(self) -> None:
        """The PDOs as 0x1400-0x1A03 say now (the master wrote them in pre-operational)."""
        rpdos = [self._pdo(_RPDO_COMM + n, _RPDO_MAP + n) for n in range(_PDO_SLOTS)]
        self._rpdos = {p.cob_id: p for p in rpdos if p is not None}
        self._tpdos = [p for n in range(_PDO_SLOTS)
                       if (p := self._pdo(_TPDO_COMM + n, _TPDO_MAP + n)) is not None]

    def _pdo(self, comm: int, mapping: int) -> _Pdo | None:
        if not (self._has(comm, 1) and self._has(mapping, 0)):
            return None
        cob_id = self.value(comm, 1)
        if cob_id & _COB_ID_INVALID:
            return None
        transmission_type = self.value(comm, 2) if self._has(comm, 2) else 255
        entries = []
        for sub in range(1, self.value(mapping, 0) + 1):
            word = self.value(mapping, sub)
            index, subindex, bits = word >> 16, (word >> 8) & 0xFF, word & 0xFF
            obj = self.node._find_object(index, subindex)
            layout = ODVariable.STRUCT_TYPES[obj.data_type]
            if not isinstance(layout, struct.Struct) or layout.size * 8 != bits:
                raise ValueError(f"node {self.node_id}: 0x{mapping:04X}:{sub:02X} maps "
                                 f"0x{index:04X}:{subindex:02X} as {bits} bits; this slave "
                                 f"maps whole objects of 8, 16, 32 or 64 bits")
            entries.append(_Entry(index, subindex, layout))
        return _Pdo(cob_id & _COB_ID_MASK, transmission_type, tuple(entries),
                    sum(e.layout.size for e in entries))

    def _apply_rpdos(self) -> None:
        write, owns = self.application.write_object, self.application.owns
        for pdo in self._rpdos.values():
            data, pdo.latched = pdo.latched, None
            if data is None:
                continue
            offset = 0
            for entry in pdo.entries:
                (value,) = entry.layout.unpack_from(data, offset)
                offset += entry.layout.size
                if owns(entry.index, entry.subindex):
                    write(entry.index, entry.subindex, value)
                else:
                    self.node.set_data(entry.index, entry.subindex, entry.layout.pack(value))

    def _tpdo_payload(self, pdo: _Pdo) -> bytes:
        app, node = self.application, self.node
        return b"".join(
            entry.layout.pack(app.read_object(entry.index, entry.subindex))
            if app.owns(entry.index, entry.subindex)
            else node.get_data(entry.index, entry.subindex)
            for entry in pdo.entries)

    def _tpdos_due(self, syncs: int) -> list[Frame]:
        frames = []
        for pdo in self._tpdos:
            kind = pdo.transmission_type
            if kind > _SYNC_EVERY_MAX:  # event-driven: sent when its data changes
                payload = self._tpdo_payload(pdo)
                if payload != pdo.last_sent:
                    pdo.last_sent = payload
                    frames.append((pdo.cob_id, payload))
                continue
            for _ in range(syncs):
                payload = self._tpdo_payload(pdo)
                if kind == 0:
                    if payload != pdo.last_sent:
                        frames.append((pdo.cob_id, payload))
                else:
                    pdo.syncs += 1
                    if pdo.syncs >= kind:
                        pdo.syncs = 0
                        frames.append((pdo.cob_id, payload))
                pdo.last_sent = payload
        return frames

    # -- the tick ----------------------------------------------------------------------------------

    def receive(self, frame_id: int, data: bytes) -> None:
        """One frame from the bus. An RPDO is latched; a SYNC applies the latched RPDOs and
        asks for the synchronous TPDOs, which :meth:`transmit` sends."""
        state = self.nmt_state
        if frame_id == NMT_COB_ID:
            self._nmt(data)
        elif frame_id == self._sync_cob_id:
            if state is NmtState.OPERATIONAL:
                self.syncs_seen += 1
                self._apply_rpdos()
                self.application.at_sync()
                self._pending_syncs += 1
        elif (pdo := self._rpdos.get(frame_id)) is not None:
            if state is NmtState.OPERATIONAL and len(data) >= pdo.size:
                pdo.latched = data
        elif state is not NmtState.STOPPED:
            self.network.notify(frame_id, bytearray(data), 0.0)  # the SDO server

    def emergency(self, code: int, register: int, detail: bytes = b"") -> None:
        """An EMCY (if 0x1014 is valid), with the error register 0x1001 set to ``register``."""
        if self._has(0x1001):
            self.node.data_store.setdefault(0x1001, {})[0] = bytes((register,))
        cob_id = self.value(0x1014) if self._has(0x1014) else 0x80 + self.node_id
        if cob_id & _COB_ID_INVALID or self.nmt_state is NmtState.STOPPED:
            return
        self.node.emcy.cob_id = cob_id & _COB_ID_MASK
        self.node.emcy.send(code, register, detail)

    def restart_heartbeat(self) -> None:
        """The heartbeat's period counted from now (a node powered on at this instant)."""
        self._ticks_since_heartbeat = 0

    def transmit(self, now_s: float, sample: bool = True) -> list[Frame]:
        """What the slave sends at the end of the tick that ended at ``now_s``: SDO answers,
        EMCYs, the TPDOs answering this tick's SYNCs (sampled now, unless ``sample`` is
        false: the plant did not move), a heartbeat when due."""
        self.application.after_step(now_s, sample)
        if self.nmt_state is NmtState.OPERATIONAL:
            syncs, self._pending_syncs = self._pending_syncs, 0
            frames = self._tpdos_due(syncs)
            if self.tpdo_enabled:
                self._outbox.extend(frames)
        if self._heartbeat_ticks:
            self._ticks_since_heartbeat += 1
            if self._ticks_since_heartbeat >= self._heartbeat_ticks:
                self._ticks_since_heartbeat = 0
                if self.heartbeat_enabled:
                    self._outbox.append((HEARTBEAT_BASE + self.node_id,
                                         bytes((self.nmt_state,))))
        out = self._outbox[:]
        self._outbox.clear()
        return out


class _OutboxNetwork(canopen.Network):
    """The library's network with its sends collected for the tick instead of put on a bus:
    the slave's transport is its caller's (a virtual bus, an SLCAN adapter)."""

    def __init__(self, outbox: list[Frame]) -> None:
        super().__init__()
        self._outbox = outbox

    def send_message(self, can_id: int, data: bytes, remote: bool = False) -> None:
        self._outbox.append((can_id, bytes(data)))

    def send_periodic(self, can_id: int, data: bytes, period: float, remote: bool = False
                      ) -> canopen.network.PeriodicMessageTask:
        raise RuntimeError("a simulated slave sends nothing on a timer thread")

