"""A live view in Foxglove: the service's telemetry on Foxglove's WebSocket protocol.

``hilctl serve --foxglove`` starts a ``foxglove-sdk`` WebSocket server beside the API and feeds
it from the :class:`~hilctl.api.telemetry_hub.TelemetryHub`, as one more subscriber: the lossy
ring reader the page's telemetry uses, never the loop. The channels are the trial file's, with
the same topics and JSON schemas (``/hil/tick`` with every tick field, ``/hil/params``,
``/hil/events``), so the layout made for files (docs/foxglove/hilctl-trial.json) works live.

Nothing here can hold the loop back: the hub's queue for the bridge drops its oldest batch when
the bridge falls behind, and the SDK keeps a bounded backlog per Foxglove client and drops its
oldest message when a client stops reading.

Messages are stamped on the wall clock as the trial's file is (its start plus ``tick · dt``),
the start taken as the wall clock when the trial's first tick arrives here.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import time
from typing import Any

import foxglove

from hilctl.api.telemetry_hub import DEFAULT_HZ, Subscriber, TelemetryHub
from hilctl.recording.ring import TICK_RECORD_FIELDS
from hilctl.recording.trial_log import (
    EVENTS_SCHEMA,
    EVENTS_TOPIC,
    PARAMS_SCHEMA,
    PARAMS_TOPIC,
    TICK_SCHEMA,
    TICK_TOPIC,
    with_detail_object,
)
from hilctl.virtual_env.params import TICK_S

#: Ticks a second sent to Foxglove: the page's telemetry rate.
RATE_HZ = DEFAULT_HZ
#: Messages kept per Foxglove client that is slow to read; past it the oldest are dropped.
CLIENT_BACKLOG = 1024
_DT_NS = round(TICK_S * 1e9)


def _channel(topic: str, schema: dict[str, Any], context: foxglove.Context) -> foxglove.Channel:
    return foxglove.Channel(topic, schema=foxglove.Schema(
        name=schema["title"], encoding="jsonschema", data=json.dumps(schema).encode()),
        message_encoding="json", context=context)


class FoxgloveBridge:
    """The Foxglove WebSocket server on ``host:port`` and the task that feeds it."""

    def __init__(self, hub: TelemetryHub, host: str, port: int) -> None:
        self._hub = hub
        self._context = foxglove.Context()
        self._server = foxglove.start_server(name="hilctl", host=host, port=port,
                                             context=self._context,
                                             message_backlog_size=CLIENT_BACKLOG)
        self._channels = {topic: _channel(topic, schema, self._context) for topic, schema in
                          ((TICK_TOPIC, TICK_SCHEMA), (PARAMS_TOPIC, PARAMS_SCHEMA),
                           (EVENTS_TOPIC, EVENTS_SCHEMA))}
        self._subscriber: Subscriber = hub.subscribe(RATE_HZ, TICK_RECORD_FIELDS)
        self._task = asyncio.create_task(self._forward())
        self._start_ns: int | None = None  # the wall clock of tick 0 of the trial streaming
        self._last_tick = -1

    @property
    def port(self) -> int:
        return int(self._server.port)

    async def close(self) -> None:
        self._task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await self._task
        self._hub.unsubscribe(self._subscriber)
        self._server.stop()

    async def _forward(self) -> None:
        while True:
            self.publish(await self._subscriber.queue.get())

    def publish(self, batch: dict[str, Any]) -> None:
        """One hub batch to the Foxglove channels: its ticks as ``/hil/tick`` messages, its
        parameter changes and events on theirs, and a trial's end as an ``end`` event whose
        detail is the trial's summary."""
        fields = batch["fields"]
        tick_channel = self._channels[TICK_TOPIC]
        for row in batch["ticks"]:
            message = dict(zip(fields, row, strict=True))
            tick = message["tick"]
            if self._start_ns is None or tick < self._last_tick:  # a new trial
                self._start_ns = time.time_ns() - tick * _DT_NS
            self._last_tick = tick
            tick_channel.log(message, log_time=self._stamp(tick))
        for record in batch["records"]:  # shared with the hub's other subscribers: not changed
            values = {k: v for k, v in record.items() if k != "record"}
            log_time = self._stamp(int(values.get("tick", self._last_tick)))
            if record["record"] == "params":
                self._channels[PARAMS_TOPIC].log(values, log_time=log_time)
                continue
            # a trial's end (its file's hilctl.summary) is an event here: a live view has no
            # metadata to show it in
            event = (with_detail_object(values) if record["record"] == "event" else
                     {"tick": int(values.get("tick", self._last_tick)), "kind": "end",
                      "detail": values})
            self._channels[EVENTS_TOPIC].log(event, log_time=log_time)

    def _stamp(self, tick: int) -> int:
        if self._start_ns is None:  # a record before any tick: the trial starts now
            self._start_ns = time.time_ns() - tick * _DT_NS
        return self._start_ns + tick * _DT_NS
