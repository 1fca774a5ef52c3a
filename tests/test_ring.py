"""The shared-memory tick ring: exact contents across wraparound, a full ring, lossy readers."""

from __future__ import annotations

import math
import multiprocessing
import os
from multiprocessing import shared_memory

import pytest

from hilctl.recording.ring import TICK_RECORD_FIELDS, RecordKind, RingReader, TickRing
from hilctl.recording.trial_log import REALTIME_TICK_FIELDS, TICK_FIELDS

_INTEGER_FIELDS = {n for n, s in {**TICK_FIELDS, **REALTIME_TICK_FIELDS}.items()
                   if s["type"] == "integer"}


def tick_values(k: int) -> tuple:
    """A tick whose floats have no short decimal form, so any rounding would show."""
    return tuple(k if name == "tick" else (k * 7 + i) % 5 - 2 if name in _INTEGER_FIELDS
                 else math.pi * k / (i + 3) - 1 / 3 for i, name in enumerate(TICK_RECORD_FIELDS))


@pytest.fixture
def small_ring():
    with TickRing.create(capacity=8) as ring:
        yield ring


def test_wraparound_keeps_every_record_exact(small_ring):
    popped = []
    for k in range(50):  # 50 records through 8 slots, popped in uneven batches
        assert small_ring.push_tick(tick_values(k))
        if k % 3 == 2:
            popped += small_ring.pop_batch(5)
    popped += small_ring.pop_batch(100)
    assert popped == [(RecordKind.TICK, tick_values(k)) for k in range(50)]
    assert small_ring.write_seq == small_ring.recorder_read_seq == 50
    assert small_ring.drops == 0


def test_json_records_round_trip_in_order(small_ring):
    small_ring.push_tick(tick_values(0))
    small_ring.push_params({"tick": 1, "changes": {"gain": 1.25}, "source": "api"})
    small_ring.push_event({"tick": 1, "kind": "touchdown", "detail": "ö"})
    small_ring.push_end({"ticks": 1})
    kinds = [kind for kind, _ in small_ring.pop_batch(10)]
    assert kinds == [RecordKind.TICK, RecordKind.PARAMS, RecordKind.EVENT, RecordKind.END]


def test_full_ring_refuses_and_counts_without_waiting(small_ring):
    for k in range(6):  # 8 slots, 2 of them the end reserve
        assert small_ring.push_tick(tick_values(k))
    refused = [small_ring.push_tick(tick_values(k)) for k in range(6, 18)]
    assert refused == [False] * 12
    assert small_ring.push_last_tick(tick_values(6))
    assert small_ring.push_event({"tick": 6, "kind": "fault", "detail": ""})
    assert not small_ring.push_event({"tick": 6, "kind": "fault", "detail": ""})
    assert small_ring.drops == 13
    assert small_ring.write_seq == 8
    assert [v[0] for _, v in small_ring.pop_batch(5)] == [0, 1, 2, 3, 4]
    assert small_ring.push_tick(tick_values(20))  # room again after the recorder moved on
    assert [r[0] for r in small_ring.pop_batch(10)] == [RecordKind.TICK] * 2 + [
        RecordKind.EVENT, RecordKind.TICK]


def test_oversized_json_is_refused_before_the_ring_changes(small_ring):
    with pytest.raises(ValueError, match=r"PARAMS record is \d+ bytes of JSON; .* at most 248"):
        small_ring.push_params({"tick": 0, "changes": {f"p{i}": 1.0 for i in range(40)}})
    assert small_ring.write_seq == 0 and small_ring.drops == 0


def test_lossy_reader_skips_ahead_and_reports_lost(small_ring):
    reader = RingReader(small_ring)
    for k in range(20):
        small_ring.push_tick(tick_values(k))
        small_ring.pop_batch(1)  # the recorder keeps up; the lossy reader does not read
    records, lost = reader.read_new(100)
    # slot of record 12 is the next one the producer rewrites, so 13..19 are what is intact
    assert [v[0] for _, v in records] == list(range(13, 20))
    assert lost == 13
    small_ring.push_tick(tick_values(20))
    assert reader.read_new(100) == ([(RecordKind.TICK, tick_values(20))], 0)


def test_lossy_reader_does_not_consume_for_the_recorder(small_ring):
    for k in range(5):
        small_ring.push_tick(tick_values(k))
    records, lost = RingReader(small_ring).read_new(3)
    assert ([v[0] for _, v in records], lost) == ([0, 1, 2], 0)
    assert small_ring.recorder_read_seq == 0
    assert len(small_ring.pop_batch(10)) == 5


def test_attach_sees_the_same_ring(small_ring):
    other = TickRing.attach(small_ring.name)
    try:
        small_ring.push_tick(tick_values(3))
        assert other.pop_batch(10) == [(RecordKind.TICK, tick_values(3))]
        assert small_ring.recorder_read_seq == 1
    finally:
        other.close()
    assert small_ring.push_tick(tick_values(4))  # detaching did not unlink the creator's ring


def test_bad_geometry_and_foreign_memory_are_rejected():
    with pytest.raises(ValueError, match="capacity = 100: must be a power of two"):
        TickRing.create(capacity=100)
    with pytest.raises(ValueError, match="slot_bytes = 64: must be a multiple of 8 and ≥ 176"):
        TickRing.create(capacity=8, slot_bytes=64)
    foreign = shared_memory.SharedMemory(create=True, size=4096)
    try:
        with pytest.raises(ValueError, match="is not a hilctl tick ring"):
            TickRing.attach(foreign.name)
    finally:
        foreign.close()
        foreign.unlink()


def _drain(name: str, ticks: int) -> None:
    """The recorder's side, in its own process: pop until every tick has arrived."""
    ring = TickRing.attach(name)
    seen = 0
    while seen < ticks:
        seen += sum(kind is RecordKind.TICK for kind, _ in ring.pop_batch(4))
    ring.close()


def test_counters_are_never_torn_across_processes():
    """The producer reads the recorder's cursor while the recorder moves it on another core: it
    must only ever see it grow (a torn 8-byte read goes backwards and looks like a full ring)."""
    if len(os.sched_getaffinity(0)) < 2:
        pytest.skip("needs two CPUs: on one, the processes never run side by side")
    ticks = 200_000
    with TickRing.create(capacity=2**12) as ring:
        consumer = multiprocessing.get_context("spawn").Process(target=_drain,
                                                               args=(ring.name, ticks))
        consumer.start()
        backwards, advances, last, k = 0, 0, 0, 0
        while ring.recorder_read_seq < ticks and consumer.exitcode is None:
            k += ring.push_tick(tick_values(k)) if k < ticks else 0
            cursor = ring.recorder_read_seq
            backwards += cursor < last
            advances += cursor > last
            last = max(last, cursor)
        consumer.join(timeout=60)
        assert consumer.exitcode == 0
        assert advances > 1000, "the two processes did run side by side"
        assert backwards == 0
