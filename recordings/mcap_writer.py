"""The MCAP writer of recordings: chunked and indexed, at the speed of the disk (SPEC section 6).

The ``mcap`` library's writer copies a message four times on its way to the file (into
the chunk buffer, out of it, into the chunk record, out of that), checksums it with
zlib's CRC and compresses it: for a 3.54 MB rf frame of noise-like int16 that saves
nothing and ran at 0.3-0.4 of a raw write of the same bytes (docs/benchmarks.md). Here a
chunk is a list of buffers that the kernel gets in one ``writev``: a large message's
bytes are never copied or compressed, its CRC is isal's (zlib's value, ~10x faster) or,
where the caller hands in the message's CRC (a frame it has just checked), combined
from that without reading the bytes again, and only chunks of small messages are
compressed. Every record other than the chunk
(header, schemas, channels, metadata, indexes, statistics, footer) is serialized by the
``mcap`` library's own record classes, so the layout is the library's.

The data end record carries the CRC-32 of every byte before it, leading magic included
(the value the ``mcap`` library's stream reader checks). It is kept as the file is
written: a chunk of uncompressed records adds its records' CRC, already known (see
above), with ``crc32_combine``; only small things (record heads, message indexes,
compressed bodies, the other records) are read for it.

The output is a file object with ``write``, ``writev`` and ``tell`` that writes each
call whole or not at all (:class:`recordings.mcap_io._RecordFile`), so a file cut by a
full disk ends on a complete record.
"""

from __future__ import annotations

import struct
from collections import defaultdict

import lz4.frame
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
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

from recordings.frame import crc32, crc32_combine

# A message at least this large is handed to the kernel as it is and its chunk is not
# compressed: channel data and volumes do not compress, and copying them is the cost.
LARGE_MESSAGE = 64 * 1024

COMPRESSORS = {"none": None, "lz4": lz4.frame.compress, "zstd": zstandard.compress}

_MESSAGE_HEAD = struct.Struct("<BQHIQQ")  # opcode, length, channel id, sequence, log time, publish time
_MESSAGE_FIELDS = _MESSAGE_HEAD.size - 9
_CHUNK_HEAD = struct.Struct("<BQQQQI")  # opcode, length, start time, end time, uncompressed size, CRC
_INDEX_ENTRY = struct.Struct("<QQ")  # log time, offset in the chunk's records


def check_writer_args(compression: str, chunk_size: int) -> None:
    if compression not in COMPRESSORS:
        raise ValueError(f"compression must be one of {', '.join(COMPRESSORS)}, got {compression!r}")
    if not isinstance(chunk_size, int) or chunk_size <= 0:
        raise ValueError(f"chunk_size must be a positive number of bytes, got {chunk_size!r}")


class _Chunk:
    """Messages gathered for the next chunk: buffers in order, small ones coalesced."""

    def __init__(self) -> None:
        self.parts: list = []  # bytes-like, in order; their concatenation is the records
        self.crcs: list[int | None] = []  # per part: its CRC-32 where the caller knew it
        self.tail = bytearray()  # small records since the last large message
        self.size = 0
        self.large = False
        self.start = self.end = 0
        self.index: dict[int, list[tuple[int, int]]] = defaultdict(list)

    def add(self, head: bytes, data, log_time: int, channel_id: int, crc: int | None) -> None:
        if not self.index:
            self.start = self.end = log_time
        self.start, self.end = min(self.start, log_time), max(self.end, log_time)
        self.index[channel_id].append((log_time, self.size))
        self.tail += head
        if len(data) >= LARGE_MESSAGE:
            self.parts += [self.tail, data]
            self.crcs += [None, crc]
            self.tail = bytearray()
            self.large = True
        else:
            self.tail += data
        self.size += len(head) + len(data)

    def records(self) -> list:
        return [*self.parts, self.tail] if self.tail else list(self.parts)

    def crc(self) -> int:
        """CRC-32 of the records: a part whose CRC is known is combined in, not read."""
        crc = 0
        for part, known in zip(self.records(), [*self.crcs, None]):
            crc = _folded(crc, (part,), known)
        return crc


def _folded(crc: int, buffers, known: int | None) -> int:
    """``crc`` carried over ``buffers`` joined: their CRC ``known`` combined in where it is
    (and isal can), else the bytes read."""
    combined = None if known is None else crc32_combine(crc, known, sum(len(b) for b in buffers))
    if combined is not None:
        return combined
    for b in buffers:
        crc = crc32(b, crc)
    return crc


class McapWriter:
    """Writes an MCAP file with chunks, message and chunk indexes, statistics and a
    summary; the method names and arguments are those of ``mcap.writer.Writer``.

    Parameters
    ----------
    out : the file (see the module docstring).
    compression : "none", "lz4" or "zstd", for chunks of small messages only.
    chunk_size : records gathered before a chunk is written, bytes.
    """

    def __init__(self, out, compression: str = "lz4", chunk_size: int = 4 * 1024 * 1024):
        check_writer_args(compression, chunk_size)
        self._out = out
        self._compress = COMPRESSORS[compression]
        self._compression = "" if compression == "none" else compression
        self._chunk_size = chunk_size
        self._chunk = _Chunk()
        self._crc = 0  # CRC-32 of the bytes written so far, up to the data end record
        self._schemas: dict[int, Schema] = {}
        self._channels: dict[int, Channel] = {}
        self._chunk_indexes: list[ChunkIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._attachment_indexes: list[AttachmentIndex] = []
        self._stats = Statistics(
            message_count=0, schema_count=0, channel_count=0, attachment_count=0, metadata_count=0,
            chunk_count=0, message_start_time=0, message_end_time=0, channel_message_counts=defaultdict(int),
        )  # fmt: skip

    def _write(self, *groups: tuple[list, int | None]) -> None:
        """Write the groups' buffers to the output in one call and fold them into the data
        section's CRC. A group is (buffers, crc): ``crc``, where not None, is the CRC-32 of
        the buffers joined (a chunk's records), combined in instead of read again."""
        self._out.writev([b for buffers, _ in groups for b in buffers])
        crc = self._crc  # updated once written: a write that failed wrote nothing
        for buffers, known in groups:
            crc = _folded(crc, buffers, known)
        self._crc = crc

    def _write_record(self, record) -> tuple[int, int]:
        """One record outside any chunk: (offset, length)."""
        builder = RecordBuilder()
        record.write(builder)
        data = builder.end()
        offset = self._out.tell()
        self._write(([data], None))
        return offset, len(data)

    def start(self, profile: str = "", library: str = "") -> None:
        self._write(([MCAP0_MAGIC], None))
        self._write_record(Header(profile=profile, library=library))

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        schema = Schema(id=len(self._schemas) + 1, name=name, encoding=encoding, data=data)
        self._write_record(schema)
        self._schemas[schema.id] = schema
        self._stats.schema_count += 1
        return schema.id

    def register_channel(self, topic: str, message_encoding: str, schema_id: int, metadata: dict[str, str] | None = None) -> int:
        channel = Channel(id=len(self._channels) + 1, topic=topic, message_encoding=message_encoding, schema_id=schema_id, metadata=dict(metadata or {}))
        self._write_record(channel)
        self._channels[channel.id] = channel
        self._stats.channel_count += 1
        return channel.id

    def add_message(self, channel_id: int, log_time: int, data, publish_time: int, sequence: int = 0, crc: int | None = None) -> None:
        """Add a message to the chunk in progress; ``data`` (any bytes-like object) is
        held, not copied, until the chunk is written: do not change it before that.
        ``crc``: the CRC-32 of ``data`` where the caller has it (a frame whose own CRC was
        just checked), so that the chunk's CRC need not read a large message again."""
        size = len(data)
        head = _MESSAGE_HEAD.pack(Opcode.MESSAGE, _MESSAGE_FIELDS + size, channel_id, sequence, log_time, publish_time)
        s = self._stats
        s.message_start_time = log_time if s.message_count == 0 else min(s.message_start_time, log_time)
        s.message_end_time = max(s.message_end_time, log_time)
        s.message_count += 1
        s.channel_message_counts[channel_id] += 1
        self._chunk.add(head, data, log_time, channel_id, crc)
        if self._chunk.size >= self._chunk_size:
            self.flush()

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        offset, length = self._write_record(Metadata(name=name, metadata=data))
        self._metadata_indexes.append(MetadataIndex(offset=offset, length=length, name=name))
        self._stats.metadata_count += 1

    def add_attachment(self, create_time: int, log_time: int, name: str, media_type: str, data: bytes) -> None:
        offset, length = self._write_record(Attachment(create_time=create_time, log_time=log_time, name=name, media_type=media_type, data=data))
        self._attachment_indexes.append(AttachmentIndex(offset=offset, length=length, create_time=create_time, log_time=log_time, data_size=len(data), name=name, media_type=media_type))
        self._stats.attachment_count += 1

    def flush(self) -> None:
        """Write the chunk in progress (none when it holds no message), with its message
        indexes, in one call to the output."""
        chunk, self._chunk = self._chunk, _Chunk()
        if not chunk.index:
            return
        records = chunk.records()
        crc = chunk.crc()
        compression = self._compression if self._compress is not None and not chunk.large else ""
        body = [self._compress(b"".join(records))] if compression else records
        body_size = sum(len(b) for b in body)
        name = compression.encode()
        head = _CHUNK_HEAD.pack(Opcode.CHUNK, 8 + 8 + 8 + 4 + 4 + len(name) + 8 + body_size, chunk.start, chunk.end, chunk.size, crc)
        head += struct.pack("<I", len(name)) + name + struct.pack("<Q", body_size)
        start = self._out.tell()
        index_start = start + len(head) + body_size
        offsets, indexes = {}, bytearray()
        for channel_id, entries in chunk.index.items():
            offsets[channel_id] = index_start + len(indexes)
            array = b"".join(_INDEX_ENTRY.pack(t, o) for t, o in entries)
            indexes += struct.pack("<BQHI", Opcode.MESSAGE_INDEX, 2 + 4 + len(array), channel_id, len(array)) + array
        self._write(([head], None), (body, None if compression else crc), ([indexes], None))
        self._chunk_indexes.append(
            ChunkIndex(
                message_start_time=chunk.start, message_end_time=chunk.end, chunk_start_offset=start,
                chunk_length=len(head) + body_size, message_index_offsets=offsets,
                message_index_length=len(indexes), compression=compression,
                compressed_size=body_size, uncompressed_size=chunk.size,
            )
        )  # fmt: skip
        self._stats.chunk_count += 1

    def finish(self) -> None:
        """The last chunk, the data end, the summary (schemas, channels, statistics,
        chunk, attachment and metadata indexes, summary offsets), the footer."""
        self.flush()
        self._write_record(DataEnd(data_section_crc=self._crc))
        summary_start = self._out.tell()
        builder = RecordBuilder()
        offsets = []
        groups = [
            (Opcode.SCHEMA, list(self._schemas.values())),
            (Opcode.CHANNEL, list(self._channels.values())),
            (Opcode.STATISTICS, [self._stats]),
            (Opcode.CHUNK_INDEX, self._chunk_indexes),
            (Opcode.ATTACHMENT_INDEX, self._attachment_indexes),
            (Opcode.METADATA_INDEX, self._metadata_indexes),
        ]
        for opcode, records in groups:
            group_start = builder.count
            for record in records:
                record.write(builder)
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + group_start, group_length=builder.count - group_start))
        summary_offset_start = summary_start + builder.count
        for offset in offsets:
            offset.write(builder)
        summary = builder.end()
        footer_fields = struct.pack("<BQQQ", Opcode.FOOTER, 8 + 8 + 4, summary_start, summary_offset_start)
        summary_crc = crc32(footer_fields, crc32(summary))
        footer = RecordBuilder()
        Footer(summary_start=summary_start, summary_offset_start=summary_offset_start, summary_crc=summary_crc).write(footer)
        self._out.writev([summary, footer.end(), MCAP0_MAGIC])
