"""Decimated tick data for WebSocket clients, read losslessly-or-not from the loop's ring.

One reader task drains the shared-memory ring (a lossy :class:`~hilctl.recording.ring.RingReader`,
so the loop is never held back) and hands each subscriber the ticks its rate asks for. Every
subscriber has a bounded queue of batches: when a client is too slow, its oldest batch is dropped
and the samples lost are counted and sent with its next batch. Nobody waits for a slow client.

With nothing to send (no trial running) a subscriber still gets an empty batch every
:data:`_HEARTBEAT_READS` reads: its socket's handler only learns that the client is gone when a
send fails, and a closed browser tab must not leave a handler waiting for ever (it held up the
service's shutdown by the graceful timeout, then was cancelled with tracebacks).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from hilctl.recording.ring import TICK_RECORD_FIELDS, RecordKind, RingReader, TickRing
from hilctl.virtual_env.params import TICK_S

log = logging.getLogger(__name__)

TICK_HZ = round(1.0 / TICK_S)
DEFAULT_HZ = 100
MAX_HZ = 500
#: The fields sent to the page: traces and enough to place them in time.
STREAM_FIELDS = ("tick", "time_s", "phase", "y_m", "force_n", "stim", "l_ce_m", "lateness_us",
                 "tet_us")
_QUEUE_BATCHES = 8
_READ_PERIOD_S = 0.02  # batches at ≈ 50 per second
_MAX_READ = 4096
_HEARTBEAT_READS = 25  # an empty batch after ≈ 0.5 s without data


@dataclass(eq=False)
class Subscriber:
    every: int  # send one tick in ``every``
    fields: tuple[str, ...] = STREAM_FIELDS  # the tick fields sent, in this order
    queue: asyncio.Queue[dict[str, Any]] = field(
        default_factory=lambda: asyncio.Queue(_QUEUE_BATCHES))
    dropped: int = 0  # samples this client lost because it was slow
    ring_lost: int = 0  # samples the ring reader lost (lapped by the loop)
    countdown: int = 0
    idle_reads: int = 0  # reads since this subscriber was last sent a batch

    def __post_init__(self) -> None:
        self.index = [TICK_RECORD_FIELDS.index(n) for n in self.fields]

    def offer(self, batch: dict[str, Any]) -> None:
        """Queue ``batch``; a full queue loses its oldest batch, counted in ``dropped``."""
        if self.queue.full():
            old = self.queue.get_nowait()
            self.dropped += len(old["ticks"])
        batch["dropped"] = self.dropped
        self.queue.put_nowait(batch)


def decimation(rate_hz: int) -> int:
    return max(1, round(TICK_HZ / rate_hz))


class TelemetryHub:
    """Owns the ring reader; ``ring_name`` is asked of the loop status each time it attaches."""

    def __init__(self, ring_name: Callable[[], str | None]) -> None:
        self._ring_name = ring_name
        self._subscribers: set[Subscriber] = set()
        self._task: asyncio.Task[None] | None = None
        self._ring: TickRing | None = None
        self._reader: RingReader | None = None
        self._attached: str | None = None

    def subscribe(self, rate_hz: int, fields: tuple[str, ...] = STREAM_FIELDS) -> Subscriber:
        """A new subscriber to ``fields`` of one tick in ``TICK_HZ / rate_hz`` (the page's
        traces by default; the Foxglove bridge takes every field)."""
        sub = Subscriber(every=decimation(rate_hz), fields=fields)
        self._subscribers.add(sub)
        if self._task is None or self._task.done():
            self._task = asyncio.create_task(self._run())
        return sub

    def unsubscribe(self, sub: Subscriber) -> None:
        self._subscribers.discard(sub)

    async def close(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
        self._detach()

    def _attach(self) -> bool:
        name = self._ring_name()
        if name is None:
            self._detach()
            return False
        if name != self._attached:
            self._detach()
            try:
                self._ring = TickRing.attach(name)
            except (FileNotFoundError, ValueError) as exc:
                log.warning("telemetry: cannot attach ring %r: %s", name, exc)
                return False
            self._reader = RingReader(self._ring)
            self._reader.read_new(self._ring.capacity)  # start at now, not the ring's backlog
            self._attached = name
        return True

    def _detach(self) -> None:
        if self._ring is not None:
            self._ring.close()
        self._ring = self._reader = self._attached = None

    async def _run(self) -> None:
        while self._subscribers:
            await asyncio.sleep(_READ_PERIOD_S)
            self.pump()

    def pump(self) -> None:
        """Read what the loop published since the last call and hand it to every subscriber."""
        reader = self._reader if self._attach() else None
        records, lost = reader.read_new(_MAX_READ) if reader is not None else ([], 0)
        ticks = [values for kind, values in records if kind == RecordKind.TICK]
        # an event's own "kind" stays its own: the record's is "record"
        others = [{**values, "record": kind.name.lower()} for kind, values in records
                  if kind != RecordKind.TICK]
        for sub in list(self._subscribers):
            self._deliver(sub, ticks, others, lost)

    @staticmethod
    def _deliver(sub: Subscriber, ticks: list[tuple], others: list[dict], lost: int) -> None:
        sub.ring_lost += lost // sub.every
        rows = []
        for values in ticks:
            if sub.countdown == 0:
                rows.append([_finite(values[i]) for i in sub.index])
                sub.countdown = sub.every
            sub.countdown -= 1
        sub.idle_reads += 1
        if rows or others or sub.idle_reads >= _HEARTBEAT_READS:
            sub.idle_reads = 0
            sub.offer({"type": "batch", "fields": sub.fields, "ticks": rows,
                       "records": others, "ring_lost": sub.ring_lost})


def _finite(value: float) -> float | None:
    """JSON (and the browser's parser) has no NaN."""
    return value if value == value and value not in (_INF, -_INF) else None


_INF = float("inf")
