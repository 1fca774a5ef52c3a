"""Make a trial file that a killed recorder left behind readable and indexed again.

A killed writer leaves an MCAP with no summary, index or footer, and perhaps half a chunk at the
end. Everything before that point is intact: the stream reader walks the file record by record,
and every complete chunk (its CRC checks) yields its schemas, channels and messages; metadata
records sit between chunks. Those are rewritten as a complete, indexed file, with a
``hilctl.recovery`` metadata record saying what was kept. As the recorder flushes every
0.25 s, the loss is the last fraction of a second.

The same walk finds damage (bit flips) anywhere in the file: a chunk whose CRC fails ends the
intact data like a cut; a data section that fails its CRC (damage outside the chunks) is rebuilt
from what reads; a metadata record that is not JSON is dropped, and said so, and the walk
goes on (the trial's parameters sit in the first records: stopping there would keep nothing).

In place (the default), the rebuilt file replaces the original atomically and the original bytes
are kept next to it as ``TRIAL.mcap.bak``: nothing is lost even if recovery misjudged. A file that
is complete and undamaged is left alone.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

from mcap.exceptions import EndOfFile
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, Header, Message, Metadata, Schema
from mcap.stream_reader import MAGIC_SIZE, StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

from hilctl.input_files import MAX_TRIAL_FILE_BYTES, check_input
from hilctl.recording.trial_log import (
    EVENTS_TOPIC,
    PARAMS_TOPIC,
    RECOVERY_METADATA,
    TICK_TOPIC,
    with_detail_object,
)

_MAGIC = b"\x89MCAP0\r\n"
_CHUNK_BYTES = 64 * 1024


@dataclass
class RecoveryReport:
    """What ``recover_trial_log`` found and did."""

    path: Path
    status: str  # "complete" (left alone), "recovered", or "unfinished" (surveyed only)
    ticks: int = 0
    last_tick: int | None = None
    expected_ticks: int | None = None  # the ticks the trial was to run, if its metadata says
    param_changes: int = 0
    events: list[dict] = field(default_factory=list)
    metadata: list[str] = field(default_factory=list)
    kept_bytes: int = 0
    discarded_bytes: int = 0
    backup: Path | None = None
    problem: str | None = None  # why reading stopped before the end of the file
    dropped_metadata: list[str] = field(default_factory=list)  # damaged records left out

    def describe(self) -> str:
        last = "none" if self.last_tick is None else str(self.last_tick)
        of = "" if self.expected_ticks is None else f" of the trial's {self.expected_ticks}"
        held = f"{self.ticks}{of} ticks (last tick {last})"
        if self.status == "complete":
            return f"{self.path}: complete and indexed, {held}; left alone"
        lines = [f"{self.path}: recovered {held}, {self.param_changes} parameter changes, "
                 f"{len(self.events)} events, metadata {', '.join(self.metadata) or 'none'}",
                 f"  kept {self.kept_bytes} bytes, discarded {self.discarded_bytes} "
                 f"({self.problem or 'the file ends after a complete record'})"]
        if self.dropped_metadata:
            lines.append(f"  damaged metadata left out: {', '.join(self.dropped_metadata)}")
        if self.backup:
            lines.append(f"  original kept as {self.backup}")
        return "\n".join(lines)


def is_complete(path: str | Path) -> bool:
    """True if the file ends with a footer and its summary (the index) reads back."""
    with Path(path).open("rb") as f:
        size = f.seek(0, os.SEEK_END)
        if size < 2 * MAGIC_SIZE:
            return False
        f.seek(size - MAGIC_SIZE)
        if f.read(MAGIC_SIZE) != _MAGIC:
            return False
        f.seek(0)
        try:
            return make_reader(f).get_summary() is not None
        except Exception:  # a damaged summary fails in any of its decoders: not complete
            return False


def survey_trial_log(path: str | Path) -> RecoveryReport:
    """What ``path`` holds intact (its ticks and the trial's expected count), writing nothing: how
    a trial whose recorder died says how much of it the file keeps before anyone recovers it.
    Raises ValueError if ``path`` is not an MCAP file at all."""
    path = Path(path)
    contents = _read_intact(path)
    complete = contents.problem is None and not contents.dropped_metadata and is_complete(path)
    return _tally_all(RecoveryReport(path, "complete" if complete else "unfinished",
                                     kept_bytes=contents.kept_bytes,
                                     discarded_bytes=contents.size - contents.kept_bytes,
                                     problem=contents.problem), contents)


def recover_trial_log(path: str | Path, out: str | Path | None = None) -> RecoveryReport:
    """Rebuild ``path`` (in place, keeping ``.bak``; or into ``out``) if it is incomplete.

    A complete file is left alone and nothing is written. Raises ValueError if ``path`` is not an
    MCAP file at all. The api service calls this on every trial file when it starts.
    """
    path = Path(path)
    check_input(path, "trial file", MAX_TRIAL_FILE_BYTES)
    contents = _read_intact(path)
    if contents.problem is None and not contents.dropped_metadata and is_complete(path):
        return _tally_all(RecoveryReport(path, "complete"), contents)
    target = path if out is None else Path(out)
    tmp = target.with_name(target.name + ".recovering")
    try:
        report = _write_recovered(tmp, contents, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    if out is None:
        report.backup = _keep_original(path)
        os.replace(tmp, path)
    else:
        os.replace(tmp, target)
    return report


def _keep_original(path: Path) -> Path:
    """A second name for the original bytes, made before the rebuilt file replaces them."""
    backup = path.with_name(path.name + ".bak")
    backup.unlink(missing_ok=True)
    try:
        os.link(path, backup)
    except OSError:  # a filesystem without hard links
        shutil.copy2(path, backup)
    return backup


@dataclass
class _Contents:
    header: Header | None = None
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    messages: list[Message] = field(default_factory=list)
    metadata: list[Metadata] = field(default_factory=list)
    kept_bytes: int = 0
    size: int = 0
    problem: str | None = None
    dropped_metadata: list[str] = field(default_factory=list)


def _read_intact(path: Path) -> _Contents:
    """Every record up to the first truncated or corrupt one."""
    contents = _Contents(size=path.stat().st_size)
    with path.open("rb") as f:
        if f.read(MAGIC_SIZE) != _MAGIC:
            raise ValueError(f"{path}: not an MCAP file (bad magic)")
        f.seek(0)
        records = StreamReader(f, emit_chunks=True, validate_crcs=True,
                               record_size_limit=contents.size).records
        while True:
            try:
                record = next(records)
                if isinstance(record, Chunk):
                    inner = breakup_chunk(record, validate_crc=True)
            except StopIteration:
                break
            except EndOfFile:
                if f.tell() > contents.kept_bytes:
                    contents.problem = "a record cut short"
                break
            except Exception as exc:  # any failure marks the end of intact data
                contents.problem = f"{type(exc).__name__}: {exc}".rstrip(": ")
                break
            contents.kept_bytes = f.tell()
            for item in inner if isinstance(record, Chunk) else (record,):
                _collect(contents, item)
    return contents


def _collect(contents: _Contents, record: object) -> None:
    if isinstance(record, Metadata) and not _is_json_metadata(record):
        contents.dropped_metadata.append(record.name)
    elif isinstance(record, Header):
        contents.header = record
    elif isinstance(record, Schema):
        contents.schemas[record.id] = record
    elif isinstance(record, Channel):
        contents.channels[record.id] = record
    elif isinstance(record, Message):
        contents.messages.append(record)
    elif isinstance(record, Metadata):
        contents.metadata.append(record)


def _is_json_metadata(record: Metadata) -> bool:
    """Every value is JSON text, as the trial writer stores it (else a bit flip damaged it)."""
    try:
        for value in record.metadata.values():
            json.loads(value)
    except ValueError:
        return False
    return True


def _tally_all(report: RecoveryReport, contents: _Contents) -> RecoveryReport:
    """``report`` with the ticks, changes, events and expected length of ``contents``."""
    topics = {c.id: c.topic for c in contents.channels.values()}
    for m in contents.messages:
        if m.channel_id in topics:
            _tally(report, topics[m.channel_id], m)
    report.expected_ticks = _expected_ticks(contents.metadata)
    return report


def _expected_ticks(metadata: list[Metadata]) -> int | None:
    """The ticks the trial was to run (duration / dt), from its metadata records."""
    records = {m.name: m.metadata for m in metadata}
    try:
        duration_s = float(json.loads(records["hilctl.trial"]["duration_s"]))
        dt_s = float(json.loads(records["hilctl.params"]["dt_s"]))
        return round(duration_s / dt_s)
    except (KeyError, TypeError, ValueError, ZeroDivisionError, OverflowError):
        return None


def _write_recovered(tmp: Path, contents: _Contents, source: Path) -> RecoveryReport:
    report = RecoveryReport(source, "recovered", kept_bytes=contents.kept_bytes,
                            discarded_bytes=contents.size - contents.kept_bytes,
                            problem=contents.problem,
                            dropped_metadata=contents.dropped_metadata,
                            expected_ticks=_expected_ticks(contents.metadata))
    with tmp.open("wb") as f:
        writer = Writer(f, chunk_size=_CHUNK_BYTES, compression=CompressionType.ZSTD,
                        enable_data_crcs=True)
        header = contents.header
        writer.start(profile=header.profile if header else "",
                     library=header.library if header else "hilctl recover")
        schema_ids = {old: writer.register_schema(s.name, s.encoding, s.data)
                      for old, s in contents.schemas.items()}
        channel_ids = {}
        topics = {}
        for old, c in contents.channels.items():
            channel_ids[old] = writer.register_channel(
                c.topic, c.message_encoding, schema_ids.get(c.schema_id, 0), c.metadata)
            topics[old] = c.topic
        for m in contents.metadata:
            writer.add_metadata(m.name, m.metadata)
            report.metadata.append(m.name)
        for msg in contents.messages:
            if msg.channel_id not in channel_ids:
                continue  # its channel was in a chunk that did not survive
            writer.add_message(channel_ids[msg.channel_id], msg.log_time, msg.data,
                               msg.publish_time, msg.sequence)
            _tally(report, topics[msg.channel_id], msg)
        writer.add_metadata(RECOVERY_METADATA, {k: json.dumps(v) for k, v in {
            "source_bytes": contents.size, "kept_bytes": contents.kept_bytes,
            "ticks": report.ticks, "last_tick": report.last_tick,
            "problem": contents.problem}.items()})
        report.metadata.append(RECOVERY_METADATA)
        writer.finish()
        f.flush()
        os.fsync(f.fileno())
    return report


def _tally(report: RecoveryReport, topic: str, message: Message) -> None:
    if topic == TICK_TOPIC:
        report.ticks += 1
        report.last_tick = message.sequence  # the trial writer's sequence is the tick index
    elif topic == PARAMS_TOPIC:
        report.param_changes += 1
    elif topic == EVENTS_TOPIC:
        # a chunk CRC of 0 means unchecked: the event may be damaged
        with contextlib.suppress(ValueError, TypeError):
            report.events.append(with_detail_object(json.loads(message.data)))
