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
import os
import struct
import zlib
from collections.abc import Callable, Collection, Iterator, Mapping
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path
from time import time_ns
from typing import IO, Any

import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, Metadata
from mcap.stream_reader import get_chunk_data_stream

from hilctl.input_files import MAX_TRIAL_FILE_BYTES, open_input
from hilctl.runtime.safety import with_fault_words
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
#: The MCAP magic that opens (and closes) every file: mcap.writer's MCAP0_MAGIC.
MCAP_MAGIC = b"\x89MCAP0\r\n"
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
        # here, not at the top: the readers need no writer, and mcap.writer and the version
        # import importlib.metadata, a tenth of a second of every `hilctl analyze`
        from hilctl import __version__
        from hilctl.recording.mcap_writer import ChunkedWriter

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
            if record.get("kind") == "fault":  # the loop's ring slot had no room for the words
                record = {**record, "detail": with_fault_words(record["detail"])}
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


def read_trial_log(path: str | Path, columns: Collection[str] | None = None) -> TrialLog:
    """Read a trial's MCAP file, decoding its ticks block by block as it goes.

    The file's records are read once, in write order, and message payloads are cut straight
    out of each decompressed chunk: the generic reader's per-message objects, its message-index
    parsing and its log-time heap took 80 % of reading 120,000 ticks. Every
    :data:`TICK_BLOCK` tick messages are parsed into columns and dropped, keeping only the
    ``columns`` named (``tick`` and ``phase`` always; all when None), so a 10-minute trial is
    read in the memory of the columns its reader uses, not of its file or its text. Ticks,
    parameter changes and events are put in tick order (a sort that costs nothing when, as
    usual, they were written in order). A file whose writer was killed, or that is damaged, is
    read up to its last intact record (chunks are checked against their CRC, and a finished
    file's data section against its own, which covers the metadata) and says so (``closed``,
    ``damage``); TrialFileError if it is not an MCAP file at all. Event details are objects,
    also in files written before they were (:func:`event_detail`).
    """
    walk = _Walk(path, None if columns is None else {"tick", "phase", *columns}, TICK_BLOCK)
    return walk.log(_joined(list(walk.tick_blocks())))


def stream_trial_log(path: str | Path, batch_ticks: int = 16384
                     ) -> tuple[Iterator[dict[str, np.ndarray]], Callable[[], TrialLog]]:
    """A trial's tick columns in batches of about ``batch_ticks``, for a consumer that writes
    them on as they come (an export), and the function that gives the rest of the
    :class:`TrialLog` once the batches are spent (its ``columns`` hold the ``tick`` column
    only).

    The same walk as :func:`read_trial_log`, handing each block on instead of joining them:
    memory holds one batch, the events and parameter changes, and the tick numbers. A batch's
    ticks are in order; across batches they are in file order (hilctl's writers write them in
    order; :meth:`TrialLog.problem` finds them out of order).
    """
    walk = _Walk(path, None, batch_ticks)
    ticks: list[np.ndarray] = []

    def batches() -> Iterator[dict[str, np.ndarray]]:
        for block in walk.tick_blocks():
            ticks.append(block["tick"])
            yield block

    def rest() -> TrialLog:
        return walk.log({"tick": np.concatenate(ticks) if ticks else np.empty(0, np.int64)})

    return batches(), rest


def _opened(path: str | Path) -> IO[bytes]:
    """``path`` opened as a trial file: a regular file within the size limit
    (:mod:`hilctl.input_files` refuses a FIFO, a device or a directory by name)."""
    return open_input(path, "trial file", MAX_TRIAL_FILE_BYTES)


def _past_magic(f: IO[bytes], path: str | Path) -> None:
    if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
        raise TrialFileError(f"{path}: not an MCAP file (bad magic)")


def read_trial_metadata(path: str | Path) -> dict[str, dict[str, Any]]:
    """A trial file's metadata records alone, its chunks skipped unread: what a file is (a
    hopping trial, an isometric step, another program's MCAP) in a fraction of a read. Nothing
    is checked here that :func:`read_trial_log` would check; TrialFileError if it is not MCAP.
    """
    metadata: dict[str, dict[str, Any]] = {}
    with _opened(path) as f:
        _past_magic(f, path)
        for opcode, body, _, _ in _file_records(f, skip_chunks=True):
            if opcode == Opcode.METADATA:
                try:
                    _read_record(opcode, body, {}, {}, metadata)
                except Exception as exc:  # damaged bytes fail in any decoder
                    raise TrialFileError(f"{path}: damaged: its metadata cannot be read "
                                         f"({_why(exc)})") from None
            elif opcode == Opcode.DATA_END:
                break
    return metadata


#: Tick messages parsed into columns at a time by :func:`read_trial_log`: ≈ 6 MB of text,
#: which the parse copies a few times; larger blocks are no faster.
TICK_BLOCK = 1 << 13


class _Walk:
    """One pass over a trial file, record by record, in write order: what
    :func:`read_trial_log` and :func:`stream_trial_log` share. The file is read, not mapped or
    held: a mapped file's pages count in the reader's resident memory as it is walked.

    Tick messages are parsed into columns ``block_ticks`` at a time, keeping only the columns
    in ``keep`` (all when None), and dropped. A file whose writer was killed, or that is
    damaged, is taken up to its last intact record (chunks are checked against their CRC, and
    a finished file's data section against its own, which covers the metadata) and says so
    (``closed``, ``damage``)."""

    def __init__(self, path: str | Path, keep: set[str] | None, block_ticks: int) -> None:
        self.path = path
        self._keep = keep
        self._block_ticks = block_ticks
        self.payloads: dict[int, list[bytes]] = {}
        self.topics: dict[int, str] = {}
        self.metadata: dict[str, dict[str, Any]] = {}
        self.closed = False
        self.damage: str | None = None

    def tick_blocks(self) -> Iterator[dict[str, np.ndarray]]:
        """Take every record of the file, yielding the tick columns each time a block's worth
        of messages has come, then those left over (an empty block if the file has no tick);
        TrialFileError if it is not an MCAP file at all."""
        yielded = False
        with _opened(self.path) as f:
            _past_magic(f, self.path)
            for opcode, body, pos, crc in _file_records(f):
                if opcode == Opcode.DATA_END and _data_crc_fails(body, crc):
                    self.damage = (f"the data section fails its CRC (checked at byte {pos}): "
                                   f"a record outside the chunks, such as the metadata, is "
                                   f"damaged")
                    break
                try:
                    self.closed = _read_record(opcode, body, self.payloads, self.topics,
                                               self.metadata) or self.closed
                except Exception as exc:  # damaged bytes fail in any decoder: zstd, struct
                    self.damage = (f"{_record_name(opcode)} at byte {pos} cannot be read "
                                   f"({_why(exc)})")
                    break
                if opcode == Opcode.CHUNK and self._count(TICK_TOPIC) >= self._block_ticks:
                    yielded = True
                    yield self._parsed(self.take(TICK_TOPIC))
        rest = self.take(TICK_TOPIC)
        if rest or not yielded:
            yield self._parsed(rest)

    def _count(self, topic: str) -> int:
        return sum(len(m) for c, m in self.payloads.items() if self.topics.get(c) == topic)

    def take(self, topic: str) -> list[bytes]:
        """The payloads of ``topic`` taken so far, in write order, and forgotten here."""
        taken: list[bytes] = []
        for channel_id in [c for c in self.payloads if self.topics.get(c, "") == topic]:
            taken.extend(self.payloads.pop(channel_id))
        return taken

    def _parsed(self, messages: list[bytes]) -> dict[str, np.ndarray]:
        return self.decoded(messages, lambda m: _tick_columns(m, self._keep))

    def decoded(self, messages: list[bytes], decode: Callable[[list[bytes]], Any]) -> Any:
        try:
            return decode(messages)
        except Exception as exc:  # intact framing around damaged content (no CRC caught it)
            raise TrialFileError(f"{self.path}: damaged: its messages cannot be decoded "
                                 f"({_why(exc)})") from None

    def log(self, ticks: dict[str, np.ndarray]) -> TrialLog:
        changes = self.decoded(self.take(PARAMS_TOPIC), lambda m: _by_tick(_decode_all(m)))
        events = self.decoded(self.take(EVENTS_TOPIC), lambda m: _by_tick(
            [with_detail_object(e) for e in _decode_all(m)]))
        return TrialLog(self.metadata, ticks, changes, events, closed=self.closed,
                        damage=self.damage)


def _joined(blocks: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """The blocks' columns joined, in tick order."""
    names = list(blocks[0])
    if any(list(b) != names for b in blocks):
        raise ValueError("tick messages do not all carry the same fields")
    joined = {}
    for name in names:  # one column at a time: the blocks' copies go as it is joined
        joined[name] = np.concatenate([b.pop(name) for b in blocks])
    return _in_tick_order(joined)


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


def _data_crc_fails(body: bytes, crc_before: int) -> bool:
    """The Data End record holds the CRC of everything before it (``crc_before``, as read); 0
    means its writer computed none (hilctl before it did), which cannot fail."""
    expected = int.from_bytes(body[:4], "little")
    return expected != 0 and crc_before != expected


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


def _file_records(f: IO[bytes], skip_chunks: bool = False
                  ) -> Iterator[tuple[int, bytes, int, int]]:
    """(opcode, content, offset, CRC-32 of the file before the record) of each complete record
    from where ``f`` stands (a truncated tail, or a length beyond the file's end, is dropped).
    With ``skip_chunks`` a chunk's content is passed over unread (given as ``b""``), and the
    CRCs from it on are not the file's."""
    header = _RECORD_HEADER.size
    pos = f.tell()
    size = os.fstat(f.fileno()).st_size
    crc = zlib.crc32(MCAP_MAGIC) if pos == len(MCAP_MAGIC) else 0
    while pos + header <= size:
        head = f.read(header)
        opcode, length = _RECORD_HEADER.unpack(head)
        if pos + header + length > size:
            return
        if skip_chunks and opcode == Opcode.CHUNK:
            f.seek(length, os.SEEK_CUR)
            body = b""
        else:
            body = f.read(length)
            if len(body) < length:
                return
        yield opcode, body, pos, crc
        crc = zlib.crc32(body, zlib.crc32(head, crc))
        pos += header + length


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


def _tick_columns(messages: list[bytes], keep: Collection[str] | None = None
                  ) -> dict[str, np.ndarray]:
    """The tick columns of ``messages`` in ``keep`` (all when None), in tick order, decoded as
    :func:`_decode_all` decodes them: by :func:`_tick_values` when their layout allows, else
    record by record."""
    if not messages:
        return {name: np.empty(0, dtype=_DTYPES.get(name)) for name in TICK_FIELDS}
    values = _tick_values(messages)
    if values is None:
        records = _decode_all(messages)
        names = [n for n in _TICK_NAMES if n in records[0]]
        values = {n: np.array([r[n] for r in records]) for n in names
                  if keep is None or n in keep}
    elif keep is not None:
        values = {n: v for n, v in values.items() if n in keep}
    return _in_tick_order({n: np.asarray(v, dtype=_DTYPES.get(n)) for n, v in values.items()
                           if n in _TICK_SET})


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


_TICK_SET = frozenset(_TICK_NAMES)
#: numpy's types for the integer columns JSON gives as numbers.
_DTYPES = {"tick": np.int64, "phase": np.int8}


def _in_tick_order(columns: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    if np.any(np.diff(columns["tick"]) < 0):
        order = np.argsort(columns["tick"], kind="stable")
        columns = {n: c[order] for n, c in columns.items()}
    return columns
