"""A shared-memory ring of fixed-size records: how tick data leaves the 2 kHz loop.

The loop must never block, allocate much or touch the disk in a tick, so it copies each tick into a
slot of a ring in shared memory (one ``struct.pack_into``, ≈ 4 µs) and moves on. Two kinds of
reader take records out of the ring in other processes:

- the recorder (one per ring) reads losslessly: the producer never overwrites a slot the recorder
  has not consumed. A tick is refused (counted in ``drops``, never blocking) once fewer than
  :func:`end_reserve_slots` slots are free: those are kept for the records that end a trial —
  the tick that found the ring full (:meth:`TickRing.push_last_tick`), the fault event and END —
  so a loop whose recorder fell behind can stop with every tick up to the fault kept.
- lossy readers (the api's decimated telemetry) keep their own cursor and never hold the producer
  back; when the producer laps them they skip ahead and say how many records they lost.

Layout (native byte order: producer and readers share one machine). The three counters sit on
separate 64-byte cache lines so the producer and the recorder do not false-share::

    offset   0  magic u32, version u32, capacity u32, slot_bytes u32
    offset  64  write_seq u64 (records published), drops u64 (pushes refused)   — producer writes
    offset 128  recorder_read_seq u64 (records consumed by the recorder)         — recorder writes
    offset 192  capacity slots of slot_bytes: kind u8, 3 pad, payload_len u32, payload

Slot ``seq % capacity`` holds record ``seq``. A TICK payload is :data:`TICK_STRUCT` (the fields of
:data:`TICK_RECORD_FIELDS` in order); PARAMS, EVENT and END payloads are UTF-8 JSON.

Memory ordering. There is one producer. It writes a slot completely, then stores ``write_seq``;
a reader loads ``write_seq``, then the slots below it. Counters are aligned native u64s, read and
written as items of a ``memoryview`` cast to ``'Q'``: one 8-byte load or store, never torn.
(``struct.pack_into``/``unpack_from`` are not single accesses: a reader on the other core saw
such a counter go backwards 360,000 times in 5 s here, and the producer took the torn value for
a full ring.) On x86-64 (TSO) stores become visible in program order and loads are not reordered
with loads, so this publish order is enough. On ARM (weakly ordered) it is NOT guaranteed: a reader
could see the new ``write_seq`` before the slot bytes. Python has no fence primitive; running the
loop on ARM needs a release/acquire pair around ``write_seq`` (a small C extension or atomics
library) — the lossy reader's overwrite check below has the same requirement.
"""

from __future__ import annotations

import json
import struct
import sys
from collections.abc import Mapping, Sequence
from enum import IntEnum
from multiprocessing import resource_tracker, shared_memory
from typing import Any

from hilctl.virtual_env.tick_record import FIELDS, TickRecord

MAGIC = 0x48494C52  # "HILR"
VERSION = 1
DEFAULT_CAPACITY = 2**15  # ≈ 16 s of ticks at 2 kHz: a recorder may stall 10 s and lose nothing
#: Slots a tick may not take, kept for the records that end a trial (at most this many).
END_RESERVE_SLOTS = 64
DEFAULT_SLOT_BYTES = 256

_CONFIG = struct.Struct("=IIII")
# the counters, as indices of the header viewed as u64s (offsets 64, 72 and 128)
_WRITE_SEQ, _DROPS, _READ_SEQ = 8, 9, 16
_HEADER_BYTES = 192
_SLOT_HEADER = struct.Struct("<BxxxI")


class RecordKind(IntEnum):
    TICK = 1
    PARAMS = 2
    EVENT = 3
    END = 4


#: Every ``/hil/tick`` field, in the order a TICK payload packs them.
TICK_RECORD_FIELDS: tuple[str, ...] = TickRecord._fields
_TICK_FORMAT = "".join("q" if kind is int else "d" for kind, _ in FIELDS.values())
#: The TICK payload: integers as int64, numbers as float64, little-endian.
TICK_STRUCT = struct.Struct("<" + _TICK_FORMAT)
#: Slot header and TICK payload in one struct, so a tick is one ``pack_into`` call.
_TICK_SLOT = struct.Struct(_SLOT_HEADER.format + _TICK_FORMAT)

Record = tuple[RecordKind, Any]  # (TICK, tuple of values) or (other kind, dict)


class TickRing:
    """The ring in one process: ``TickRing.create`` in the producer, ``TickRing.attach`` elsewhere.

    Only the creator unlinks the shared memory (``close()``); attached processes just unmap it.
    """

    def __init__(self, shm: shared_memory.SharedMemory, owner: bool) -> None:
        self._shm = shm
        self._owner = owner
        self._buf = _mapping(shm)
        magic, version, capacity, slot_bytes = _CONFIG.unpack_from(self._buf, 0)
        if magic != MAGIC or version != VERSION:
            shm.close()
            raise ValueError(f"shared memory {shm.name!r} is not a hilctl tick ring "
                             f"(magic {magic:#x}, version {version}; expected {MAGIC:#x}, "
                             f"{VERSION})")
        self._counters = self._buf[:_HEADER_BYTES].cast("Q")
        self.capacity = capacity
        self.slot_bytes = slot_bytes
        self.max_payload_bytes = slot_bytes - _SLOT_HEADER.size
        self._mask = capacity - 1
        #: A tick is refused once this many records are unconsumed.
        self.tick_capacity = capacity - end_reserve_slots(capacity)
        # The producer's own copies: it is the only writer of write_seq and drops.
        self._write_seq = self.write_seq
        self._drops = self.drops

    @classmethod
    def create(cls, name: str | None = None, capacity: int = DEFAULT_CAPACITY,
               slot_bytes: int = DEFAULT_SLOT_BYTES) -> TickRing:
        if capacity < 2 or capacity & (capacity - 1):
            raise ValueError(f"capacity = {capacity}: must be a power of two ≥ 2")
        minimum = _TICK_SLOT.size
        if slot_bytes < minimum or slot_bytes % 8:
            raise ValueError(f"slot_bytes = {slot_bytes}: must be a multiple of 8 and ≥ "
                             f"{minimum} (one tick record)")
        shm = shared_memory.SharedMemory(name=name, create=True,
                                         size=_HEADER_BYTES + capacity * slot_bytes)
        buf = _mapping(shm)
        buf[:_HEADER_BYTES] = bytes(_HEADER_BYTES)
        _CONFIG.pack_into(buf, 0, MAGIC, VERSION, capacity, slot_bytes)
        return cls(shm, owner=True)

    @classmethod
    def attach(cls, name: str) -> TickRing:
        shm = _attach_untracked(name)
        return cls(shm, owner=False)

    @property
    def name(self) -> str:
        return self._shm.name

    @property
    def write_seq(self) -> int:
        return self._counters[_WRITE_SEQ]

    @property
    def recorder_read_seq(self) -> int:
        return self._counters[_READ_SEQ]

    @property
    def drops(self) -> int:
        return self._counters[_DROPS]

    @property
    def backlog(self) -> int:
        """Records published but not yet consumed by the recorder (``capacity`` = full)."""
        return self.write_seq - self.recorder_read_seq

    # --- producer (single process, hot path) -------------------------------------------------

    def reader_gone(self) -> str | None:
        """A bare ring does not watch its reader: that is a recorder in this process (the tests)
        or a recorder process, which :class:`~hilctl.recording.recorder.RecorderLink` watches."""
        return None

    def push_tick(self, values: Sequence[float | int]) -> bool:
        """Publish one tick (values in :data:`TICK_RECORD_FIELDS` order); False if the ring is full
        (only the end reserve left): the recorder has fallen behind.

        Never blocks: a full ring costs one counter increment.
        """
        seq = self._write_seq
        counters = self._counters
        if seq - counters[_READ_SEQ] >= self.tick_capacity:
            self._drops += 1
            counters[_DROPS] = self._drops
            return False
        self._write_tick(seq, values)
        return True

    def push_last_tick(self, values: Sequence[float | int]) -> bool:
        """Publish the tick :meth:`push_tick` refused, into the end reserve: the loop stops the
        trial on it, so the file still holds every tick up to the fault. False only if the
        reserve is gone too."""
        seq = self._write_seq
        if seq - self.recorder_read_seq >= self.capacity:
            return False
        self._write_tick(seq, values)
        return True

    def _write_tick(self, seq: int, values: Sequence[float | int]) -> None:
        _TICK_SLOT.pack_into(self._buf, _HEADER_BYTES + (seq & self._mask) * self.slot_bytes,
                             RecordKind.TICK, TICK_STRUCT.size, *values)
        self._write_seq = seq + 1
        self._counters[_WRITE_SEQ] = seq + 1

    def push_params(self, change: Mapping[str, Any]) -> bool:
        """A parameter change ``{"tick", "changes", "source"}``; ValueError if it cannot fit."""
        return self._push_json(RecordKind.PARAMS, change)

    def push_event(self, event: Mapping[str, Any]) -> bool:
        """An event ``{"tick", "kind", "detail"}``; ValueError if it cannot fit."""
        return self._push_json(RecordKind.EVENT, event)

    def push_end(self, summary: Mapping[str, Any]) -> bool:
        """The trial is over; the recorder writes ``summary`` and finishes the file.

        JSON records may use the end reserve, so END fits after the tick that found the ring
        full; without END the recorder records until SIGTERM.
        """
        return self._push_json(RecordKind.END, summary)

    def encode_json(self, kind: RecordKind, record: Mapping[str, Any]) -> bytes:
        """The payload for a JSON record; checks its size so a push never fails on it later."""
        payload = json.dumps(record, allow_nan=False, separators=(",", ":")).encode()
        if len(payload) > self.max_payload_bytes:
            raise ValueError(f"{kind.name} record is {len(payload)} bytes of JSON; a ring slot "
                             f"holds at most {self.max_payload_bytes} (split the record or "
                             f"create the ring with a larger slot_bytes)")
        return payload

    def _push_json(self, kind: RecordKind, record: Mapping[str, Any]) -> bool:
        payload = self.encode_json(kind, record)
        seq = self._write_seq
        if seq - self.recorder_read_seq >= self.capacity:
            self._drops += 1
            self._counters[_DROPS] = self._drops
            return False
        offset = _HEADER_BYTES + (seq & self._mask) * self.slot_bytes
        _SLOT_HEADER.pack_into(self._buf, offset, kind, len(payload))
        start = offset + _SLOT_HEADER.size
        self._buf[start:start + len(payload)] = payload
        self._write_seq = seq + 1
        self._counters[_WRITE_SEQ] = seq + 1
        return True

    # --- readers -------------------------------------------------------------------------------

    def read_slot(self, seq: int) -> Record:
        """Decode record ``seq`` from its slot (the caller knows it is published)."""
        offset = _HEADER_BYTES + (seq & self._mask) * self.slot_bytes
        kind, length = _SLOT_HEADER.unpack_from(self._buf, offset)
        start = offset + _SLOT_HEADER.size
        if kind == RecordKind.TICK:
            return RecordKind.TICK, TICK_STRUCT.unpack_from(self._buf, start)
        try:
            return RecordKind(kind), json.loads(bytes(self._buf[start:start + length]))
        except ValueError as exc:  # an unknown kind or torn JSON: a lossy reader was lapped
            raise _TornSlot(seq) from exc

    def pop_batch(self, max_n: int) -> list[Record]:
        """The recorder's lossless read: up to ``max_n`` records, oldest first.

        The slots are decoded before ``recorder_read_seq`` moves, so the producer cannot reuse
        them while they are being copied.
        """
        read_seq = self.recorder_read_seq
        end = min(self.write_seq, read_seq + max_n)
        records = [self.read_slot(seq) for seq in range(read_seq, end)]
        if records:
            self._counters[_READ_SEQ] = end
        return records

    def close(self) -> None:
        """Unmap the ring; the creator also removes it from the system."""
        self._counters.release()
        del self._counters, self._buf  # the segment closes only once no view of it is left
        self._shm.close()
        if self._owner:
            self._shm.unlink()

    def __enter__(self) -> TickRing:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class RingReader:
    """A lossy reader with its own cursor (telemetry): never holds back the producer.

    It starts at the oldest record still in the ring. When the producer has lapped it, it skips to
    the oldest record that is still intact and reports the records it missed.
    """

    def __init__(self, ring: TickRing) -> None:
        self._ring = ring
        self._cursor = max(0, ring.write_seq - ring.capacity + 1)

    def read_new(self, max_n: int) -> tuple[list[Record], int]:
        """Up to ``max_n`` records published since the last call, and how many were lost."""
        ring = self._ring
        write_seq = ring.write_seq
        lost = 0
        oldest = write_seq - ring.capacity + 1  # slot write_seq - capacity may be mid-rewrite
        if self._cursor < oldest:
            lost = oldest - self._cursor
            self._cursor = oldest
        end = min(write_seq, self._cursor + max_n)
        copied: list[Record | None] = []
        for seq in range(self._cursor, end):
            try:
                copied.append(ring.read_slot(seq))
            except _TornSlot:
                copied.append(None)
        # A slot copied while the producer was rewriting it is invalid: the producer starts
        # rewriting the slot of record s once write_seq reaches s + capacity.
        overwritten = max(0, ring.write_seq - ring.capacity + 1 - self._cursor)
        self._cursor = end
        records = [r for r in copied[overwritten:] if r is not None]
        return records, lost + len(copied) - len(records)


def end_reserve_slots(capacity: int) -> int:
    """The slots only the records that end a trial may use: :data:`END_RESERVE_SLOTS`, or a
    quarter of a small ring."""
    return min(END_RESERVE_SLOTS, capacity // 4)


class _TornSlot(Exception):
    def __init__(self, seq: int) -> None:
        super().__init__(f"ring slot of record {seq} was being rewritten")


def _mapping(shm: shared_memory.SharedMemory) -> memoryview:
    """The segment's bytes; ``shm.buf`` is None only once the segment is closed, which a ring
    never hands out."""
    buf = shm.buf
    if buf is None:
        raise ValueError(f"shared memory {shm.name!r} is closed")
    return buf


def _attach_untracked(name: str) -> shared_memory.SharedMemory:
    """Attach without registering with a resource tracker.

    Before Python 3.13 every process that opens a segment registers it, and the tracker unlinks it
    when that process exits: a recorder exiting would destroy the loop's ring. Unregistering after
    the fact is wrong too (a multiprocessing child shares its parent's tracker and would cancel the
    creator's registration), so registration is switched off for the moment of the attach.
    """
    if sys.version_info >= (3, 13):
        return shared_memory.SharedMemory(name=name, track=False)
    register = resource_tracker.register
    resource_tracker.register = lambda *_: None
    try:
        return shared_memory.SharedMemory(name=name)
    finally:
        resource_tracker.register = register
