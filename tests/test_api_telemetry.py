"""Telemetry fan-out from a real shared-memory ring: decimation, and a slow client that loses
only its own samples (counted, and told in its next batch) while a fast one gets everything."""

from __future__ import annotations

import asyncio

import pytest

from hilctl.api.telemetry_hub import _QUEUE_BATCHES, STREAM_FIELDS, TelemetryHub
from hilctl.recording.ring import TICK_RECORD_FIELDS, TickRing
from hilctl.recording.trial_log import TICK_SCHEMA

TICK = STREAM_FIELDS.index("tick")


def _tick(k: int) -> tuple:
    values = {n: 0 if TICK_SCHEMA["properties"][n]["type"] == "integer" else 0.0
              for n in TICK_RECORD_FIELDS}
    values["tick"], values["y_m"] = k, 1.0 + k * 1e-6
    return tuple(values[n] for n in TICK_RECORD_FIELDS)


@pytest.fixture
def ring():
    r = TickRing.create(capacity=1024)
    yield r
    r.close()


def _drain(sub) -> list[dict]:
    out = []
    while not sub.queue.empty():
        out.append(sub.queue.get_nowait())
    return out


def test_decimation_and_slow_client_isolation(ring):
    async def scenario():
        hub = TelemetryHub(lambda: ring.name)
        fast, slow = hub.subscribe(500), hub.subscribe(100)
        hub.pump()  # attach: starts at the present, not at the ring's backlog
        fast_ticks: list[int] = []
        k = 0
        for _ in range(3 * _QUEUE_BATCHES):
            for _ in range(40):  # 20 ms of ticks
                ring.push_tick(_tick(k))
                ring.pop_batch(1000)  # the recorder keeps up
                k += 1
            hub.pump()
            for batch in _drain(fast):
                assert batch["dropped"] == 0
                fast_ticks += [row[TICK] for row in batch["ticks"]]
        slow_batches = _drain(slow)
        await hub.close()
        return fast_ticks, slow_batches, k

    fast_ticks, slow_batches, k = asyncio.run(scenario())
    assert fast_ticks == list(range(0, k, 4))  # 2000 Hz / 500 Hz, nothing lost
    assert len(slow_batches) == _QUEUE_BATCHES  # only the newest batches were kept
    per_batch = 40 // 20
    lost = (3 * _QUEUE_BATCHES - _QUEUE_BATCHES) * per_batch
    assert slow_batches[-1]["dropped"] == lost  # counted and told
    assert slow_batches[-1]["ticks"][-1][TICK] == k - 40 + 20 * (per_batch - 1)


def test_lapped_reader_reports_ring_loss(ring):
    async def scenario():
        hub = TelemetryHub(lambda: ring.name)
        sub = hub.subscribe(2000)
        hub.pump()
        for k in range(3000):  # more than the ring holds between two reads
            ring.push_tick(_tick(k))
            ring.pop_batch(1000)
        hub.pump()
        batches = _drain(sub)
        await hub.close()
        return batches

    (batch,) = asyncio.run(scenario())
    assert batch["ring_lost"] == 3000 - len(batch["ticks"])
    assert batch["ticks"][-1][TICK] == 2999
