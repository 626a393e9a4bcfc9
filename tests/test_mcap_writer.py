"""The recording writer's files, checked record by record against the MCAP specification
with the ``mcap`` library's readers and zlib's CRC (not with the writer's own code)."""

from __future__ import annotations

import io
import struct
import zlib

import lz4.frame
import numpy as np
import pytest
from mcap.data_stream import ReadDataStream, RecordBuilder
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Chunk, Footer, Message, MessageIndex, Statistics
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import MCAP0_MAGIC

from recordings.mcap_writer import LARGE_MESSAGE, McapWriter

FOOTER_RECORD = 1 + 8 + 8 + 8 + 4  # opcode, length, summary start, summary offset start, CRC


class _Out:
    """A file object as the writer expects it (``write``, ``writev``, ``tell``), in memory."""

    def __init__(self) -> None:
        self.buffer = io.BytesIO()

    def write(self, data) -> int:
        return self.buffer.write(data)

    def writev(self, buffers) -> int:
        return sum(self.buffer.write(b) for b in buffers)

    def tell(self) -> int:
        return self.buffer.tell()


def written(compression: str, messages, chunk_size: int = 1 << 20, crc_of=lambda data: None) -> bytes:
    """A file of ``messages`` ((topic, log_time, data) in order), one channel per topic;
    ``crc_of(data)``: the CRC handed to the writer with each message."""
    out = _Out()
    w = McapWriter(out, compression, chunk_size)
    w.start(profile="p", library="test")
    channels: dict[str, int] = {}
    schema = w.register_schema("s", "jsonschema", b"{}")
    for topic, t, data in messages:
        if topic not in channels:
            channels[topic] = w.register_channel(topic, "application/x-test", schema if topic == "small" else 0, {"k": topic})
        w.add_message(channels[topic], t, data, t + 1, sequence=t, crc=crc_of(data))
    w.add_metadata("ulaop.session", {"config": "{}"})
    w.add_attachment(5, 6, "a.txt", "text/plain", b"attached")
    w.finish()
    return out.buffer.getvalue()


def session(seed: int = 0):
    """Large noise-like frames (channel data) mixed with small compressible ones."""
    rng = np.random.default_rng(seed)
    out = []
    for t in range(40):
        out.append(("large", 1000 + t, rng.integers(-2000, 2000, 3 * LARGE_MESSAGE // 2, dtype=np.int16).tobytes()))
        out.append(("small", 1000 + t, b"status " * (t + 1)))
    return out


@pytest.mark.parametrize("compression", ["none", "lz4", "zstd"])
def test_every_message_reads_back_through_the_index_and_the_stream_with_crcs_checked(compression):
    messages = session()
    data = written(compression, messages, chunk_size=200_000)
    reader = make_reader(io.BytesIO(data), validate_crcs=True)
    got = [(c.topic, m.log_time, m.data, m.publish_time, m.sequence) for _, c, m in reader.iter_messages(log_time_order=False)]
    assert sorted(got) == sorted((topic, t, d, t + 1, t) for topic, t, d in messages)
    header = reader.get_header()
    assert (header.profile, header.library) == ("p", "test")
    assert [m.name for m in reader.iter_metadata()] == ["ulaop.session"]
    assert [a.data for a in reader.iter_attachments()] == [b"attached"]
    streamed = []
    for record in StreamReader(io.BytesIO(data), skip_magic=False, emit_chunks=True).records:
        if isinstance(record, Chunk):
            streamed += [r for r in breakup_chunk(record, validate_crc=True) if isinstance(r, Message)]
    assert [(m.log_time, m.data) for m in streamed] == [(t, d) for _, t, d in messages]  # arrival order in the file


def test_only_chunks_without_a_large_message_are_compressed_and_each_crc_is_zlibs():
    messages = session()[:8] + [("small", 2000 + k, b"quiet " * 200) for k in range(50)]
    data = written("zstd", messages, chunk_size=200_000)
    chunks = [r for r in StreamReader(io.BytesIO(data), skip_magic=False, emit_chunks=True).records if isinstance(r, Chunk)]
    kinds = []
    for chunk in chunks:
        records = breakup_chunk(chunk, validate_crc=False)
        raw = b"".join(_serialized(r) for r in records)
        assert len(raw) == chunk.uncompressed_size and zlib.crc32(raw) == chunk.uncompressed_crc
        large = any(isinstance(r, Message) and len(r.data) >= LARGE_MESSAGE for r in records)
        kinds.append((large, chunk.compression))
    assert (True, "") in kinds and (False, "zstd") in kinds
    assert all(compression == ("" if large else "zstd") for large, compression in kinds)


def test_large_messages_given_with_their_crc_make_the_same_chunk_crcs_as_zlib_over_the_records():
    def large_only(data):
        return zlib.crc32(data) if len(data) >= LARGE_MESSAGE else None

    messages = session()
    data = written("lz4", messages, chunk_size=200_000, crc_of=large_only)
    assert data == written("lz4", messages, chunk_size=200_000)  # byte for byte as when read
    chunks = [r for r in StreamReader(io.BytesIO(data), skip_magic=False, emit_chunks=True).records if isinstance(r, Chunk)]
    for chunk in chunks:
        raw = b"".join(_serialized(r) for r in breakup_chunk(chunk, validate_crc=False))
        assert zlib.crc32(raw) == chunk.uncompressed_crc


def test_a_wrong_crc_handed_in_is_used_as_given_so_readers_see_a_chunk_crc_mismatch():
    # The writer combines the CRC it is given instead of reading the message: a caller
    # must hand it the CRC of those very bytes (a frame's, just checked), or the chunk is bad.
    messages = session()[:2]
    data = written("none", messages, crc_of=lambda d: (zlib.crc32(d) ^ 1) if len(d) >= LARGE_MESSAGE else None)
    (chunk,) = [r for r in StreamReader(io.BytesIO(data), skip_magic=False, emit_chunks=True).records if isinstance(r, Chunk)]
    with pytest.raises(Exception, match="(?i)crc"):
        breakup_chunk(chunk, validate_crc=True)


def test_the_summary_indexes_point_at_their_records_and_the_footer_crc_is_zlibs():
    messages = session(1)
    data = written("lz4", messages, chunk_size=300_000)
    f = io.BytesIO(data)
    summary = make_reader(f).get_summary()
    stats: Statistics = summary.statistics
    assert stats.message_count == len(messages) and stats.chunk_count == len(summary.chunk_indexes)
    assert (stats.message_start_time, stats.message_end_time) == (1000, 1039)
    assert sorted(stats.channel_message_counts.values()) == [40, 40]
    assert stats.metadata_count == stats.attachment_count == 1
    by_channel = {c.id: c.topic for c in summary.channels.values()}
    found = 0
    for index in summary.chunk_indexes:
        chunk = _record_at(data, index.chunk_start_offset)
        assert isinstance(chunk, Chunk) and len(_raw_at(data, index.chunk_start_offset)) == index.chunk_length
        assert (chunk.message_start_time, chunk.message_end_time) == (index.message_start_time, index.message_end_time)
        raw = lz4_or_plain(chunk)
        for channel_id, offset in index.message_index_offsets.items():
            mi = _record_at(data, offset)
            assert isinstance(mi, MessageIndex) and mi.channel_id == channel_id
            for log_time, at in mi.records:
                message = _record_at(raw, at)
                assert isinstance(message, Message) and (message.channel_id, message.log_time) == (channel_id, log_time)
                assert by_channel[channel_id] in ("large", "small")
                found += 1
    assert found == len(messages)
    at = len(data) - len(MCAP0_MAGIC) - FOOTER_RECORD
    footer = _record_at(data, at)
    assert isinstance(footer, Footer)
    # the summary CRC covers the summary and the footer up to (not including) the CRC itself
    assert zlib.crc32(data[footer.summary_start : at + FOOTER_RECORD - 4]) == footer.summary_crc


# -- reading records by hand ----------------------------------------------------------


def _serialized(record) -> bytes:
    b = RecordBuilder()
    record.write(b)
    return b.end()


def _raw_at(data: bytes, offset: int) -> bytes:
    _, length = struct.unpack_from("<BQ", data, offset)
    return data[offset : offset + 9 + length]


_KINDS = {Opcode.CHUNK: Chunk, Opcode.MESSAGE_INDEX: MessageIndex, Opcode.MESSAGE: Message, Opcode.FOOTER: Footer}


def _record_at(data: bytes, offset: int):
    """The record at ``offset``, parsed by the mcap library's record class for its opcode."""
    opcode, length = struct.unpack_from("<BQ", data, offset)
    stream = ReadDataStream(io.BytesIO(data[offset + 9 : offset + 9 + length]))
    kind = _KINDS[opcode]
    return kind.read(stream, length) if kind is Message else kind.read(stream)


def lz4_or_plain(chunk: Chunk) -> bytes:
    return lz4.frame.decompress(chunk.data) if chunk.compression == "lz4" else chunk.data
