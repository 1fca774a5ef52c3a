"""One trial, one MCAP file: the channels, their JSON Schemas, a writer and a bulk reader.

Offline simulations (``hilctl simulate --out``) and the real-time recorder write the same
``/hil/tick`` schema, so every tool that reads one reads the other. Channels are JSON with JSON
Schema, which Foxglove and PlotJuggler open directly. Chunks are small so that a killed writer
loses well under a second of ticks.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from hilctl import __version__

TICK_TOPIC = "/hil/tick"
PARAMS_TOPIC = "/hil/params"
EVENTS_TOPIC = "/hil/events"

_NUMBER = {"type": "number"}
_INTEGER = {"type": "integer"}

#: Fields every tick record carries, offline and real-time.
TICK_FIELDS: dict[str, dict] = {
    "tick": {**_INTEGER, "description": "tick index k"},
    "time_s": {**_NUMBER, "description": "nominal time k·dt since trial start"},
    "phase": {**_INTEGER, "description": "0 FLIGHT, 1 STANCE, 2 EXT_FLIGHT, 3 COLLAPSED"},
    "y_m": {**_NUMBER, "description": "centre-of-mass height"},
    "ydot_m_per_s": {**_NUMBER, "description": "centre-of-mass velocity"},
    "force_n": {**_NUMBER, "description": "muscle force sample (calibrated load cell in HIL)"},
    "l_mtc_m": {**_NUMBER, "description": "muscle-tendon length of the virtual leg"},
    "l_ce_m": {**_NUMBER, "description": "fibre length (commanded/measured in HIL)"},
    "activation": {**_NUMBER, "description": "activation (NaN-free; 0 when unknown in HIL)"},
    "stim": {**_NUMBER, "description": "stimulation u in [0, 1]"},
}

#: Fields only the real-time loop knows (DESIGN.md, Logging).
REALTIME_TICK_FIELDS: dict[str, dict] = {
    "model_time_s": {**_NUMBER, "description": "model time (excludes extended flight)"},
    "actual_time_s": {**_NUMBER, "description": "monotonic wake time since trial start"},
    "lateness_us": {**_NUMBER, "description": "wake lateness against the deadline"},
    "tet_us": {**_NUMBER, "description": "tick execution time"},
    "force_raw_counts": {**_INTEGER, "description": "load-cell ADC counts"},
    "encoder_um": {**_NUMBER, "description": "measured VCM position"},
    "l_cmd_m": {**_NUMBER, "description": "commanded muscle length"},
    "pulse": {**_INTEGER, "description": "1 when a stimulus pulse was triggered this tick"},
    "fault_bits": {**_INTEGER, "description": "drive and sensor fault bits"},
}

TICK_SCHEMA = {
    "title": "hilctl.Tick",
    "type": "object",
    "properties": {**TICK_FIELDS, **REALTIME_TICK_FIELDS},
    "required": list(TICK_FIELDS),
}
PARAMS_SCHEMA = {
    "title": "hilctl.ParamChange",
    "type": "object",
    "properties": {
        "tick": {**_INTEGER, "description": "first tick the change applies to"},
        "changes": {"type": "object", "description": "parameter name -> new value"},
        "source": {"type": "string"},
    },
    "required": ["tick", "changes"],
}
EVENTS_SCHEMA = {
    "title": "hilctl.Event",
    "type": "object",
    "properties": {
        "tick": _INTEGER,
        "kind": {"type": "string", "description": "touchdown, takeoff, fault, recover, ..."},
        "detail": {"type": "string"},
    },
    "required": ["tick", "kind"],
}

_CHUNK_BYTES = 64 * 1024


class TrialLogWriter:
    """Writes one trial's channels and metadata to an MCAP file."""

    def __init__(self, path: str | Path, dt_s: float, start_time_ns: int = 0) -> None:
        self.path = Path(path)
        self._file = self.path.open("wb")
        self._writer = Writer(self._file, chunk_size=_CHUNK_BYTES,
                              compression=CompressionType.ZSTD)
        self._writer.start(profile="", library=f"hilctl {__version__}")
        self._dt_ns = round(dt_s * 1e9)
        self._start_ns = start_time_ns
        self._channels = {
            topic: self._writer.register_channel(
                topic=topic,
                message_encoding="json",
                schema_id=self._writer.register_schema(
                    name=schema["title"], encoding="jsonschema",
                    data=json.dumps(schema).encode(),
                ),
            )
            for topic, schema in ((TICK_TOPIC, TICK_SCHEMA), (PARAMS_TOPIC, PARAMS_SCHEMA),
                                  (EVENTS_TOPIC, EVENTS_SCHEMA))
        }

    def _stamp(self, tick: int) -> int:
        return self._start_ns + tick * self._dt_ns

    def write(self, topic: str, tick: int, record: Mapping[str, Any]) -> None:
        t = self._stamp(tick)
        self._writer.add_message(self._channels[topic], log_time=t, publish_time=t,
                                 data=json.dumps(record, allow_nan=False).encode(), sequence=tick)

    def write_metadata(self, name: str, values: Mapping[str, Any]) -> None:
        """A metadata record; values are stored as JSON text so they round-trip exactly."""
        self._writer.add_metadata(name, {k: json.dumps(v) for k, v in values.items()})

    def close(self) -> None:
        self._writer.finish()
        self._file.close()

    def __enter__(self) -> TrialLogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass
class TrialLog:
    """A trial read back: metadata, tick columns (numpy), parameter changes and events."""

    metadata: dict[str, dict[str, Any]]
    columns: dict[str, np.ndarray]
    param_changes: list[dict] = field(default_factory=list)
    events: list[dict] = field(default_factory=list)


def read_trial_log(path: str | Path) -> TrialLog:
    """Read a trial's MCAP file, decoding all ticks in one pass."""
    ticks: list[bytes] = []
    others: dict[str, list[bytes]] = {PARAMS_TOPIC: [], EVENTS_TOPIC: []}
    with Path(path).open("rb") as f:
        reader = make_reader(f)
        metadata = {m.name: {k: json.loads(v) for k, v in m.metadata.items()}
                    for m in reader.iter_metadata()}
        for _schema, channel, message in reader.iter_messages():
            if channel.topic == TICK_TOPIC:
                ticks.append(message.data)
            elif channel.topic in others:
                others[channel.topic].append(message.data)
    return TrialLog(metadata, _columns(_decode_all(ticks)),
                    _decode_all(others[PARAMS_TOPIC]), _decode_all(others[EVENTS_TOPIC]))


def _decode_all(messages: list[bytes]) -> list[dict]:
    """One ``json.loads`` over all messages: several times faster than one call each."""
    return json.loads(b"[" + b",".join(messages) + b"]") if messages else []


def _columns(records: Iterable[dict]) -> dict[str, np.ndarray]:
    records = list(records)
    if not records:
        return {name: np.empty(0) for name in TICK_FIELDS}
    names = [n for n in (*TICK_FIELDS, *REALTIME_TICK_FIELDS) if n in records[0]]
    columns = {n: np.array([r[n] for r in records]) for n in names}
    for name in ("tick", "phase"):
        columns[name] = columns[name].astype(np.int64 if name == "tick" else np.int8)
    return columns
