"""One trial, one MCAP file: the channels, their JSON Schemas, a writer and a bulk reader.

Offline simulations (``hilctl simulate --out``) and the real-time recorder write the same
``/hil/tick`` schema, so every tool that reads one reads the other. Channels are JSON with JSON
Schema, which Foxglove and PlotJuggler open directly. Chunks are small so that a killed writer
loses well under a second of ticks.

The ecosystem's conventions, so that trial files line up and check themselves in any MCAP tool:
every message's log and publish time is the trial's wall-clock start (ns since the Unix epoch,
recorded in the ``hilctl.time`` metadata) plus tick·dt; an event's ``detail`` is a JSON object,
which Foxglove can open and plot; chunk, data-section and summary CRCs are all written.
"""

from __future__ import annotations

import hashlib
import io
import json
import struct
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path
from time import time_ns
from typing import Any

import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, Metadata
from mcap.stream_reader import get_chunk_data_stream
from mcap.writer import MCAP0_MAGIC

from hilctl import __version__
from hilctl.input_files import MAX_TRIAL_FILE_BYTES, read_input
from hilctl.recording.mcap_writer import ChunkedWriter
from hilctl.virtual_env.tick_record import FIELDS, LOOP_FIELDS, MODEL_FIELDS

TICK_TOPIC = "/hil/tick"
PARAMS_TOPIC = "/hil/params"
EVENTS_TOPIC = "/hil/events"

_INTEGER = {"type": "integer"}

def _schema(names: tuple[str, ...]) -> dict[str, dict]:
    return {n: {"type": "integer" if FIELDS[n][0] is int else "number",
                "description": FIELDS[n][1].description} for n in names}


#: Fields every tick record carries, offline and real-time (hilctl.virtual_env.tick_record).
TICK_FIELDS: dict[str, dict] = _schema(MODEL_FIELDS)
#: Fields only the real-time loop knows.
REALTIME_TICK_FIELDS: dict[str, dict] = _schema(LOOP_FIELDS)

TICK_SCHEMA: dict[str, Any] = {
    "title": "hilctl.Tick",
    "type": "object",
    "properties": {**TICK_FIELDS, **REALTIME_TICK_FIELDS},
    "required": list(TICK_FIELDS),
}
PARAMS_SCHEMA: dict[str, Any] = {
    "title": "hilctl.ParamChange",
    "type": "object",
    "properties": {
        "tick": {**_INTEGER, "description": "first tick the change applies to"},
        "changes": {"type": "object", "description": "parameter name -> new value"},
        "source": {"type": "string"},
    },
    "required": ["tick", "changes"],
}
EVENTS_SCHEMA: dict[str, Any] = {
    "title": "hilctl.Event",
    "type": "object",
    "properties": {
        "tick": _INTEGER,
        "kind": {"type": "string", "description": "touchdown, takeoff, fault, recover, ..."},
        "detail": {"type": "object", "description": "what the event says, as named fields "
                   "(free text as {\"text\": ...})"},
    },
    "required": ["tick", "kind"],
}

_CHUNK_BYTES = 64 * 1024
#: The writer's own metadata: the wall-clock start of tick 0 and the tick period, in ns.
TIME_METADATA = "hilctl.time"


def event_detail(detail: Any) -> dict:
    """``detail`` as the JSON object ``/hil/events`` carries. Producers, and files written
    before it was an object, give the text of a JSON object (decoded) or plain text (kept as
    ``{"text": ...}``), so every reader sees one form."""
    if isinstance(detail, dict):
        return detail
    text = detail if isinstance(detail, str) else json.dumps(detail)
    try:
        decoded = json.loads(text)
    except ValueError:
        return {"text": text}
    return decoded if isinstance(decoded, dict) else {"text": text}


def with_detail_object(event: Mapping[str, Any]) -> dict:
    """``event`` with its ``detail`` (if it has one) as an object: see :func:`event_detail`."""
    if "detail" not in event:
        return dict(event)
    return {**event, "detail": event_detail(event["detail"])}


def parameter_hash(params: Mapping[str, Any]) -> str:
    """sha256 of the canonical JSON of ``params`` (sorted keys, no spaces): equal parameters,
    equal hash, whatever process or dict order produced them."""
    canonical = json.dumps(params, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(canonical.encode()).hexdigest()


def tick_messages(columns: Mapping[str, np.ndarray]) -> list[bytes]:
    """Each row of ``columns`` (the tick fields it has, in record order) as the bytes
    ``json.dumps(record, allow_nan=False)`` gives for it, a non-finite value as null.

    One string per value and one ``%`` per row, not a dict and an encoder walk per row: JSON
    writes an int or a finite float as its ``repr``, which is what the template is filled with.
    """
    names = [n for n in FIELDS if n in columns]
    if not len(columns["tick"]):
        return []
    template = "{" + ", ".join(f"{json.dumps(n)}: %s" for n in names) + "}"
    texts = []
    for name in names:
        values = np.asarray(columns[name])
        if values.dtype.kind not in "iuf":
            raise TypeError(f"tick column {name!r}: numbers expected, not {values.dtype}")
        strings = list(map(repr, values.tolist()))
        if values.dtype.kind == "f":
            for i in np.flatnonzero(~np.isfinite(values)).tolist():
                strings[i] = "null"
        texts.append(strings)
    return "\n".join(map(template.__mod__, zip(*texts, strict=True))).encode().split(b"\n")


class TrialLogWriter:
    """Writes one trial's channels and metadata to an MCAP file.

    Tick k is stamped ``start_time_ns + k·dt``: the wall clock when the writer opens (the
    trial's start), unless a caller names the start to make the file reproducible. The tick
    columns do not depend on it; the file's bytes do.
    """

    def __init__(self, path: str | Path, dt_s: float, start_time_ns: int | None = None) -> None:
        self.path = Path(path)
        self._file = self.path.open("wb")
        self._writer = ChunkedWriter(self._file, _CHUNK_BYTES, library=f"hilctl {__version__}")
        self._dt_ns = round(dt_s * 1e9)
        self.start_time_ns = time_ns() if start_time_ns is None else start_time_ns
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
        self.write_metadata(TIME_METADATA, {"start_time_ns": self.start_time_ns,
                                            "dt_ns": self._dt_ns})

    def _stamp(self, tick: Any) -> Any:
        return self.start_time_ns + tick * self._dt_ns

    def write(self, topic: str, tick: int, record: Mapping[str, Any]) -> None:
        if topic == EVENTS_TOPIC:
            record = with_detail_object(record)
        t = self._stamp(tick)
        self._writer.add_message(self._channels[topic], log_time=t, publish_time=t,
                                 data=json.dumps(record, allow_nan=False).encode(), sequence=tick)

    def write_ticks(self, columns: Mapping[str, np.ndarray]) -> None:
        """A whole trial's ``/hil/tick`` messages from its columns, in their order: the file
        :meth:`write` gives once per tick, with non-finite values as null (as the recorder logs
        them), in a fraction of the time."""
        self._writer.add_messages(self._channels[TICK_TOPIC],
                                  self._stamp(np.asarray(columns["tick"], dtype=np.int64)),
                                  tick_messages(columns),
                                  np.asarray(columns["tick"], dtype=np.int64))

    def write_metadata(self, name: str, values: Mapping[str, Any]) -> None:
        """A metadata record; values are stored as JSON text so they round-trip exactly."""
        self._writer.add_metadata(name, {k: json.dumps(v) for k, v in values.items()})

    def flush(self) -> None:
        """Close the chunk in progress and hand everything to the OS, so a kill loses nothing
        written so far (a power cut still may: no fsync)."""
        self._writer.flush()

    def close(self) -> None:
        self._writer.finish()
        self._file.close()

    def __enter__(self) -> TrialLogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


#: Metadata the recorder writes when the trial ends (its END record), and ``hilctl recover``
#: when it rebuilds a file.
SUMMARY_METADATA = "hilctl.summary"
RECOVERY_METADATA = "hilctl.recovery"
#: No hilctl writer makes chunks near this size; a larger claim is a damaged chunk header.
_MAX_CHUNK_BYTES = 16 * 2**20


class TrialFileError(ValueError):
    """A trial file that cannot be used as it is: not MCAP, damaged or cut short. The message
    says what is missing and from which tick."""


@dataclass
class TrialLog:
    """A trial read back: metadata, tick columns (numpy), parameter changes and events.

    ``closed`` is False when the file has no footer (its writer was stopped before finishing it);
    ``damage`` names the first record that could not be read. Either way everything before it
    was read; :meth:`problem` says so in words.
    """

    metadata: dict[str, dict[str, Any]]
    columns: dict[str, np.ndarray]
    param_changes: list[dict] = field(default_factory=list)
    events: list[dict] = field(default_factory=list)
    closed: bool = True
    damage: str | None = None

    def problem(self) -> str | None:
        """Why this file is not the trial as it was recorded (damaged, cut short, ticks lost
        inside it), or None."""
        if self.damage is not None:
            return (f"damaged: {self.damage}; intact up to {self.ticks_held()}; run "
                    f"'hilctl recover' to rebuild the intact part")
        if not self.closed:
            return (f"incomplete: the file ends after {self.ticks_held()} (its writer was "
                    f"stopped before finishing it); run 'hilctl recover'")
        return self._gap()

    def _gap(self) -> str | None:
        """Ticks missing inside the file (a recorder that fell behind, before the loop stopped
        on it): no recovery brings them back, and the rest cannot stand for the trial."""
        ticks = self.columns.get("tick", np.empty(0, dtype=np.int64))
        steps = np.flatnonzero(np.diff(np.concatenate(([-1], ticks))) != 1)
        if not steps.size:
            return None
        first = int(steps[0])
        after = f"after tick {int(ticks[first - 1])}" if first else "at its start"
        missing = int(ticks[-1]) + 1 - len(ticks)
        if missing <= 0:
            return f"damaged: its ticks are out of sequence {after}"
        return (f"incomplete: {missing} ticks are missing inside the file, the first gap "
                f"{after} (the recorder fell behind: see its ring_full events); it holds "
                f"{len(ticks)} ticks, not the trial")

    def partial(self) -> str | None:
        """Why a readable file may hold less than the trial ran, or None: it was rebuilt by
        ``hilctl recover``, or a real-time trial's end was never recorded."""
        if RECOVERY_METADATA in self.metadata:
            return f"recovered by 'hilctl recover': it holds {self.ticks_held()}"
        if "hilctl.loop" in self.metadata and SUMMARY_METADATA not in self.metadata:
            stopped = next((e.get("detail", {}).get("text") for e in self.events
                            if e.get("kind") == "recorder_stopped"), None)
            why = f" (the recorder was stopped: {stopped})" if stopped else ""
            return f"the trial's end was not recorded{why}: it holds {self.ticks_held()}"
        return None

    def ticks_held(self) -> str:
        """'tick 507 (508 of the trial's 30000 ticks)', from the columns and the metadata."""
        ticks = self.columns.get("tick", np.empty(0))
        of = self.expected_ticks()
        total = "" if of is None else f" of the trial's {of}"
        if not len(ticks):
            return f"no tick (0{total} ticks)"
        return f"tick {int(ticks[-1])} ({len(ticks)}{total} ticks)"

    def expected_ticks(self) -> int | None:
        """The ticks the trial was to run (duration / dt), if the metadata says."""
        try:
            duration_s = float(self.metadata["hilctl.trial"]["duration_s"])
            dt_s = float(self.metadata["hilctl.params"]["dt_s"])
            return round(duration_s / dt_s)
        except (KeyError, TypeError, ValueError, ZeroDivisionError, OverflowError):
            return None


def read_trial_log(path: str | Path) -> TrialLog:
    """Read a trial's MCAP file, decoding all ticks in one pass.

    The file's records are walked once, in write order, and message payloads are cut straight
    out of each decompressed chunk: the generic reader's per-message objects, its message-index
    parsing and its log-time heap took 80 % of reading 120,000 ticks. Ticks, parameter changes
    and events are put in tick order (a sort that costs nothing when, as usual, they were
    written in order). A file whose writer was killed, or that is damaged, is read up to its
    last intact record (chunks are checked against their CRC, and a finished file's data
    section against its own, which covers the metadata) and says so (``closed``, ``damage``);
    TrialFileError if it is not an MCAP file at all. Event details are objects, also in files
    written before they were (:func:`event_detail`).
    """
    payloads: dict[int, list[bytes]] = {}
    topics: dict[int, str] = {}
    metadata: dict[str, dict[str, Any]] = {}
    data = read_input(path, "trial file", MAX_TRIAL_FILE_BYTES)
    if data[:len(MCAP0_MAGIC)] != MCAP0_MAGIC:
        raise TrialFileError(f"{path}: not an MCAP file (bad magic)")
    closed, damage = False, None
    for opcode, body, pos in _records(data, len(MCAP0_MAGIC)):
        if opcode == Opcode.DATA_END and _data_crc_fails(data, body, pos):
            damage = (f"the data section fails its CRC (checked at byte {pos}): a record "
                      f"outside the chunks, such as the metadata, is damaged")
            break
        try:
            closed = _read_record(opcode, body, payloads, topics, metadata) or closed
        except Exception as exc:  # damaged bytes fail in any decoder: zstd, struct, JSON, ...
            damage = f"{_record_name(opcode)} at byte {pos} cannot be read ({_why(exc)})"
            break
    by_topic: dict[str, list[bytes]] = {}
    for channel_id, messages in payloads.items():
        by_topic.setdefault(topics.get(channel_id, ""), []).extend(messages)
    try:
        ticks = _tick_columns(by_topic.get(TICK_TOPIC, []))
        changes = _by_tick(_decode_all(by_topic.get(PARAMS_TOPIC, [])))
        events = _by_tick([with_detail_object(e)
                           for e in _decode_all(by_topic.get(EVENTS_TOPIC, []))])
    except Exception as exc:  # intact framing around damaged content (no CRC caught it)
        raise TrialFileError(f"{path}: damaged: its messages cannot be decoded "
                             f"({_why(exc)})") from None
    return TrialLog(metadata, ticks, changes, events, closed=closed, damage=damage)


def _read_record(opcode: int, body: bytes, payloads: dict[int, list[bytes]],
                 topics: dict[int, str], metadata: dict[str, dict[str, Any]]) -> bool:
    """Take one top-level record's contents; True for the footer (the writer finished)."""
    if opcode == Opcode.CHUNK:
        chunk = Chunk.read(ReadDataStream(BytesIO(body)))
        if chunk.uncompressed_size > _MAX_CHUNK_BYTES:
            raise ValueError(f"it claims {chunk.uncompressed_size} bytes uncompressed")
        stream, size = get_chunk_data_stream(chunk, validate_crc=True)
        _take_chunk(stream.read(size), payloads, topics)
    elif opcode == Opcode.METADATA:
        m = Metadata.read(ReadDataStream(BytesIO(body)))
        metadata[m.name] = {k: json.loads(v) for k, v in m.metadata.items()}
    else:
        _take(opcode, body, payloads, topics)
    return opcode == Opcode.FOOTER


def _data_crc_fails(data: bytes, body: bytes, pos: int) -> bool:
    """The Data End record (at ``pos``) holds the CRC of everything before it; 0 means its
    writer computed none (hilctl before it did), which cannot fail."""
    expected = int.from_bytes(body[:4], "little")
    return expected != 0 and zlib.crc32(memoryview(data)[:pos]) != expected


def _record_name(opcode: int) -> str:
    try:
        return f"the {Opcode(opcode).name.lower().replace('_', ' ')} record"
    except ValueError:
        return f"a record of unknown opcode {opcode:#04x}"


def _why(exc: Exception) -> str:
    return f"{type(exc).__name__}: {exc}".rstrip(": ")


def _by_tick(records: list[dict]) -> list[dict]:
    """In tick (log-time) order, ties in write order, as a log-time-ordered reader gives them."""
    return sorted(records, key=lambda r: r.get("tick", 0))


_RECORD_HEADER = struct.Struct("<BQ")  # opcode, content length
_MESSAGE_CHANNEL = struct.Struct("<H")
_MESSAGE_HEADER_BYTES = 2 + 4 + 8 + 8  # channel id, sequence, log time, publish time


def _records(data: bytes, pos: int):
    """(opcode, content, offset) of each complete record from ``pos`` on (a truncated tail is
    dropped)."""
    header = _RECORD_HEADER.size
    size = len(data)
    while pos + header <= size:
        opcode, length = _RECORD_HEADER.unpack_from(data, pos)
        body = pos + header
        if body + length > size:
            return
        yield opcode, data[body:body + length], pos
        pos = body + length


def _take_chunk(data: bytes, payloads: dict[int, list[bytes]], topics: dict[int, str]) -> None:
    """The messages and channels of one decompressed chunk (a truncated tail is dropped).

    :func:`_records` and :func:`_take` once per message, inlined: this loop runs once per tick.
    """
    pos, size = 0, len(data)
    header, message = _RECORD_HEADER.size, int(Opcode.MESSAGE)
    unpack_header, unpack_channel = _RECORD_HEADER.unpack_from, _MESSAGE_CHANNEL.unpack_from
    while pos + header <= size:
        opcode, length = unpack_header(data, pos)
        body = pos + header
        end = body + length
        if end > size:
            return
        if opcode == message:
            (channel_id,) = unpack_channel(data, body)
            messages = payloads.get(channel_id)
            if messages is None:
                messages = payloads[channel_id] = []
            messages.append(data[body + _MESSAGE_HEADER_BYTES:end])
        else:
            _take(opcode, data[body:end], payloads, topics)
        pos = end


def _take(opcode: int, content: bytes, payloads: dict[int, list[bytes]],
          topics: dict[int, str]) -> None:
    if opcode == Opcode.MESSAGE:
        (channel_id,) = _MESSAGE_CHANNEL.unpack_from(content, 0)
        payloads.setdefault(channel_id, []).append(content[_MESSAGE_HEADER_BYTES:])
    elif opcode == Opcode.CHANNEL:
        channel = Channel.read(ReadDataStream(BytesIO(content)))
        topics[channel.id] = channel.topic


def _decode_all(messages: list[bytes]) -> list[dict]:
    """One ``json.loads`` over all messages: several times faster than one call each."""
    return json.loads(b"[" + b",".join(messages) + b"]") if messages else []


def _tick_columns(messages: list[bytes]) -> dict[str, np.ndarray]:
    """The tick columns of ``messages``, decoded as :func:`_decode_all` decodes them, by
    :func:`_tick_values` when their layout allows, else record by record."""
    if not messages:
        return {name: np.empty(0) for name in TICK_FIELDS}
    values: Mapping[str, Sequence | np.ndarray] | None = _tick_values(messages)
    if values is None:
        records = _decode_all(messages)
        values = {n: [r[n] for r in records] for n in _TICK_NAMES if n in records[0]}
    return _columns(values)


#: Tick messages as one table of text: a record's separators become spaces, its end a new line.
_AS_TABLE = bytes.maketrans(b",{}", b"  \n")


def _tick_values(messages: list[bytes]) -> dict[str, np.ndarray] | None:
    """Each key's values, in message order, if every message holds the first one's keys in its
    order, with ``json.dumps``'s separators and the same kind of number (int or float) under
    each key as the first, as every hilctl writer writes them; None otherwise.

    One ``json.loads`` of all messages spends most of its time on the numbers, one Python
    object each; here numpy's text reader parses them straight into columns, with the same
    correctly rounded conversion (floats) and the same types (int64 where the values are
    integers, float64) as ``np.array`` of the decoded values. Each record becomes a line of
    ``"key": value`` tokens; the key tokens are read too and compared with the first record's,
    so a record with other keys, another order, strings, objects, arrays or ``null`` sends the
    file down the general path. What it accepts beyond JSON are number spellings no JSON
    writer produces (``01``, ``.5``, ``+1``), read as Python's ``float()`` reads them.
    """
    try:
        first = json.loads(messages[0])
    except ValueError:
        return None
    if not isinstance(first, dict) or not first:
        return None
    layout = []
    for key, value in first.items():
        token = f"{json.dumps(key)}:".encode()
        if type(value) not in (int, float) or token.translate(_AS_TABLE) != token or (
                not token.isascii() or b" " in token):
            return None
        layout.append((key, token, np.int64 if type(value) is int else np.float64))
    # a key column one byte wider than its token: a longer token cannot compare equal
    dtype = np.dtype([field for i, (_, token, kind) in enumerate(layout)
                      for field in ((f"k{i}", f"S{len(token) + 1}"), (f"v{i}", kind))])
    try:
        text = b"".join(messages).translate(_AS_TABLE).decode("ascii")
        table = np.loadtxt(io.StringIO(text), dtype=dtype, comments=None, ndmin=1)
    except ValueError:  # not numbers of the first record's kinds, a ragged line, not ASCII
        return None
    if len(table) != len(messages) or any(
            not np.all(table[f"k{i}"] == token) for i, (_, token, _) in enumerate(layout)):
        return None
    return {key: np.ascontiguousarray(table[f"v{i}"]) for i, (key, _, _) in enumerate(layout)}


_TICK_NAMES = (*TICK_FIELDS, *REALTIME_TICK_FIELDS)


def _columns(values: Mapping[str, Sequence | np.ndarray]) -> dict[str, np.ndarray]:
    """The schema's columns among ``values``, with numpy's types for the values JSON gave."""
    columns = {n: np.array(values[n]) for n in _TICK_NAMES if n in values}
    for name in ("tick", "phase"):
        columns[name] = columns[name].astype(np.int64 if name == "tick" else np.int8)
    if np.any(np.diff(columns["tick"]) < 0):
        order = np.argsort(columns["tick"], kind="stable")
        columns = {n: c[order] for n, c in columns.items()}
    return columns
