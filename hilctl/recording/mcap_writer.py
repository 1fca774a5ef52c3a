"""A chunked MCAP writer that lays a file out byte for byte as the ``mcap`` library's ``Writer``
does (zstd chunks, message and chunk indexes, statistics, summary offsets, chunk, data-section
and summary CRCs), with a bulk path.

The library builds each message through half a dozen Python calls into a BytesIO: a 15 s trial
is 30,000 messages and 2-4 s of writing for a model that computes it in 40 ms. Here a message is
one ``struct.pack``, and :meth:`ChunkedWriter.add_messages` takes a whole channel's messages at
once and cuts chunks where the library would (after the message that takes a chunk past
``chunk_size``), with one ``join`` per chunk. Mixing the two, in any order, still gives the
library's bytes for the same calls: the tests hold both paths to it, so any MCAP reader or tool
that opens the library's files opens these.
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Sequence
from typing import BinaryIO

import numpy as np
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.writer import MCAP0_MAGIC

#: A message record's header: opcode, record length, channel, sequence, log and publish time.
_MESSAGE = struct.Struct("<BQHIQQ")
_MESSAGE_INDEX = struct.Struct("<BQHI")  # opcode, record length, channel, entries' byte length
_FOOTER_PREFIX = struct.Struct("<BQQQ")


class ChunkedWriter:
    """Writes one MCAP file to ``stream`` (opened for writing, at its start)."""

    _chunk_start: int  # the chunk in progress's first and last log times (_reset_chunk)
    _chunk_end: int

    def __init__(self, stream: BinaryIO, chunk_size: int, library: str, profile: str = "") -> None:
        self._stream = stream
        self._chunk_size = chunk_size
        self._offset = 0
        self._data_crc = 0
        self._schemas: list[Schema] = []
        self._channels: list[Channel] = []
        self._chunk_indexes: list[ChunkIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._message_counts: dict[int, int] = {}  # per channel, in order of first message
        self._start_time = self._end_time = 0
        self._metadata_count = 0
        self._reset_chunk()
        self._emit(MCAP0_MAGIC)
        self._emit_record(Header(profile, library))

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        schema = Schema(id=len(self._schemas) + 1, name=name, encoding=encoding, data=data)
        self._schemas.append(schema)
        self._chunk_record(schema)
        return schema.id

    def register_channel(self, topic: str, message_encoding: str, schema_id: int) -> int:
        channel = Channel(id=len(self._channels) + 1, topic=topic,
                          message_encoding=message_encoding, schema_id=schema_id, metadata={})
        self._channels.append(channel)
        self._chunk_record(channel)
        return channel.id

    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int,
                    sequence: int = 0) -> None:
        self._count_messages(channel_id, 1, log_time, log_time)
        self._start_chunk_times(log_time, log_time)
        times, offsets = self._chunk_index.setdefault(channel_id, ([], []))
        times.append(log_time)
        offsets.append(self._chunk_bytes)
        record = _MESSAGE.pack(Opcode.MESSAGE, 22 + len(data), channel_id, sequence, log_time,
                               publish_time)
        self._chunk_parts += (record, data)
        self._chunk_bytes += len(record) + len(data)
        self._chunk_messages += 1
        if self._chunk_bytes > self._chunk_size:
            self._finish_chunk()

    def add_messages(self, channel_id: int, log_times: np.ndarray, data: Sequence[bytes],
                     sequences: np.ndarray) -> None:
        """Messages of one channel in this order, each published when logged: the same file as
        :meth:`add_message` once per message."""
        n = len(data)
        if not n:
            return
        lengths = np.fromiter(map(len, data), dtype=np.int64, count=n)
        headers = map(_MESSAGE.pack, [Opcode.MESSAGE] * n, (lengths + 22).tolist(),
                      [channel_id] * n, sequences.tolist(), log_times.tolist(), log_times.tolist())
        parts: list[bytes] = [b""] * (2 * n)
        parts[0::2] = headers
        parts[1::2] = data
        blob = b"".join(parts)
        ends = np.cumsum(lengths + _MESSAGE.size)
        starts = ends - (lengths + _MESSAGE.size)
        times = np.asarray(log_times, dtype=np.int64)
        self._count_messages(channel_id, n, int(times.min()), int(times.max()))
        first = 0
        while first < n:
            # the first message after which this chunk holds more than chunk_size bytes
            room = self._chunk_size - self._chunk_bytes + int(starts[first])
            last = min(int(np.searchsorted(ends, room, side="right")), n - 1)
            span_times = times[first:last + 1]
            self._start_chunk_times(int(span_times.min()), int(span_times.max()))
            index_times, index_offsets = self._chunk_index.setdefault(channel_id, ([], []))
            index_times += span_times.tolist()
            index_offsets += (starts[first:last + 1] - starts[first]
                              + self._chunk_bytes).tolist()
            self._chunk_parts.append(blob[starts[first]:ends[last]])
            self._chunk_bytes += int(ends[last] - starts[first])
            self._chunk_messages += last + 1 - first
            if self._chunk_bytes > self._chunk_size:
                self._finish_chunk()
            first = last + 1

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self._metadata_count += 1
        offset = self._offset
        length = self._emit_record(Metadata(name=name, metadata=data))
        self._metadata_indexes.append(MetadataIndex(offset=offset, length=length, name=name))

    def flush(self) -> None:
        """Finish the chunk in progress (if it holds a message) and flush the stream."""
        self._finish_chunk()
        self._stream.flush()

    def finish(self) -> None:
        """The data end, the summary and the footer; the stream is left open."""
        self._finish_chunk()
        self._emit_record(DataEnd(self._data_crc))
        summary_start = self._offset
        summary = RecordBuilder()
        offsets = []

        def group(opcode: Opcode, records: Sequence) -> None:
            start = summary.count
            for record in records:
                record.write(summary)
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + start,
                                         group_length=summary.count - start))

        group(Opcode.SCHEMA, self._schemas)
        group(Opcode.CHANNEL, self._channels)
        group(Opcode.STATISTICS, [Statistics(
            attachment_count=0, channel_count=len(self._channels),
            channel_message_counts=self._message_counts, chunk_count=len(self._chunk_indexes),
            message_count=sum(self._message_counts.values()),
            metadata_count=self._metadata_count, message_start_time=self._start_time,
            message_end_time=self._end_time, schema_count=len(self._schemas))])
        group(Opcode.CHUNK_INDEX, self._chunk_indexes)
        group(Opcode.ATTACHMENT_INDEX, [])
        group(Opcode.METADATA_INDEX, self._metadata_indexes)
        summary_offset_start = summary_start + summary.count
        for offset in offsets:
            offset.write(summary)
        data = summary.end()
        crc = zlib.crc32(_FOOTER_PREFIX.pack(Opcode.FOOTER, 20, summary_start,
                                             summary_offset_start), zlib.crc32(data))
        self._emit(data)
        self._emit_record(Footer(summary_start=summary_start,
                                 summary_offset_start=summary_offset_start, summary_crc=crc))
        self._emit(MCAP0_MAGIC)

    def _emit(self, data: bytes) -> None:
        """Bytes to the file; those of the data section are what its CRC covers (the summary's
        are written once the data end has taken the CRC, so including them changes nothing)."""
        self._data_crc = zlib.crc32(data, self._data_crc)
        self._stream.write(data)
        self._offset += len(data)

    def _emit_record(self, record: object) -> int:
        builder = RecordBuilder()
        record.write(builder)  # type: ignore[attr-defined]
        data = builder.end()
        self._emit(data)
        return len(data)

    def _chunk_record(self, record: Schema | Channel) -> None:
        """Schemas and channels go into the chunk in progress, as the library puts them."""
        builder = RecordBuilder()
        record.write(builder)
        data = builder.end()
        self._chunk_parts.append(data)
        self._chunk_bytes += len(data)
        if self._chunk_bytes > self._chunk_size:
            self._finish_chunk()

    def _count_messages(self, channel_id: int, n: int, first_ns: int, last_ns: int) -> None:
        if not self._message_counts:
            self._start_time = first_ns
        self._start_time = min(self._start_time, first_ns)
        self._end_time = max(self._end_time, last_ns)
        self._message_counts[channel_id] = self._message_counts.get(channel_id, 0) + n

    def _start_chunk_times(self, first_ns: int, last_ns: int) -> None:
        if not self._chunk_messages:
            self._chunk_start = first_ns
        self._chunk_start = min(self._chunk_start, first_ns)
        self._chunk_end = max(self._chunk_end, last_ns)

    def _reset_chunk(self) -> None:
        self._chunk_parts: list[bytes] = []
        self._chunk_bytes = 0
        self._chunk_messages = 0
        self._chunk_start = self._chunk_end = 0
        self._chunk_index: dict[int, tuple[list[int], list[int]]] = {}

    def _finish_chunk(self) -> None:
        """Write the chunk in progress and its message indexes; one without messages stays
        open (it holds only schemas and channels), as in the library."""
        if not self._chunk_messages:
            return
        data = b"".join(self._chunk_parts)
        compressed = zstandard.compress(data)
        chunk_offset = self._offset
        chunk_length = self._emit_record(Chunk(
            compression="zstd", data=compressed, message_start_time=self._chunk_start,
            message_end_time=self._chunk_end, uncompressed_crc=zlib.crc32(data),
            uncompressed_size=len(data)))
        index_start = self._offset
        index_offsets = {}
        for channel_id, (times, offsets) in self._chunk_index.items():
            index_offsets[channel_id] = self._offset
            entries = np.array([times, offsets], dtype="<u8").T.tobytes()
            self._emit(_MESSAGE_INDEX.pack(Opcode.MESSAGE_INDEX, 6 + len(entries), channel_id,
                                           len(entries)) + entries)
        self._chunk_indexes.append(ChunkIndex(
            message_start_time=self._chunk_start, message_end_time=self._chunk_end,
            chunk_start_offset=chunk_offset, chunk_length=chunk_length,
            message_index_offsets=index_offsets, message_index_length=self._offset - index_start,
            compression="zstd", compressed_size=len(compressed), uncompressed_size=len(data)))
        self._reset_chunk()
