"""What hilctl's TrialLogWriter wrote before it had its own MCAP writer: the ``mcap`` library's
Writer, one ``json.dumps`` and one ``add_message`` per record. The tests hold the new writer to
its bytes; bench/bench_model.py times it as the baseline of ``simulate --out``.
"""

from __future__ import annotations

import json

from mcap.writer import CompressionType, Writer

from hilctl import __version__
from hilctl.recording.trial_log import (
    _CHUNK_BYTES,
    EVENTS_SCHEMA,
    EVENTS_TOPIC,
    PARAMS_SCHEMA,
    PARAMS_TOPIC,
    TICK_SCHEMA,
    TICK_TOPIC,
    TIME_METADATA,
)


class LibraryLog:
    """What TrialLogWriter wrote before it had its own writer: the library's Writer, one
    ``json.dumps`` and one ``add_message`` per record."""

    def __init__(self, path, dt_s: float, start_time_ns: int) -> None:
        self._file = open(path, "wb")  # noqa: SIM115 (closed in close)
        self._writer = Writer(self._file, chunk_size=_CHUNK_BYTES,
                              compression=CompressionType.ZSTD, enable_data_crcs=True)
        self._writer.start(profile="", library=f"hilctl {__version__}")
        self._dt_ns = round(dt_s * 1e9)
        self._start = start_time_ns
        self._channels = {
            topic: self._writer.register_channel(
                topic=topic, message_encoding="json",
                schema_id=self._writer.register_schema(name=schema["title"],
                                                       encoding="jsonschema",
                                                       data=json.dumps(schema).encode()))
            for topic, schema in ((TICK_TOPIC, TICK_SCHEMA), (PARAMS_TOPIC, PARAMS_SCHEMA),
                                  (EVENTS_TOPIC, EVENTS_SCHEMA))}
        self.write_metadata(TIME_METADATA, {"start_time_ns": start_time_ns,
                                            "dt_ns": self._dt_ns})

    def write(self, topic, tick, record) -> None:
        t = self._start + tick * self._dt_ns
        self._writer.add_message(self._channels[topic], log_time=t, publish_time=t,
                                 data=json.dumps(record, allow_nan=False).encode(),
                                 sequence=tick)

    def write_metadata(self, name, values) -> None:
        self._writer.add_metadata(name, {k: json.dumps(v) for k, v in values.items()})

    def flush(self) -> None:
        self._writer.flush()

    def close(self) -> None:
        self._writer.finish()
        self._file.close()
