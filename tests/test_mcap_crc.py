"""The data end record's CRC-32 of the data section (SPEC section 6.1): what our writer
stores is checked against zlib over the file's own bytes and against the ``mcap``
library's stream reader, which verifies it (``validate_crcs``); a changed byte is found
by that reader and by :func:`recordings.mcap_io.inspect`."""

from __future__ import annotations

import struct
import zlib

import numpy as np
import pytest
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import DataEnd, Message
from mcap.stream_reader import CRCValidationError, StreamReader
from mcap.writer import Writer

import recordings.mcap_writer
from recordings import topics
from recordings.frame import encode
from recordings.mcap_io import DataCrc, FrameWriter, format_info, inspect, repair
from recordings.mcap_writer import LARGE_MESSAGE, McapWriter
from recordings.record_file import open_record_file

SESSION = "t"
T0_NS = 1_765_000_000_000_000_000
FOOTER = struct.Struct("<BQQQI")  # MCAP spec: opcode, length, summary start, summary offset start, CRC
DATA_END = struct.Struct("<BQI")  # opcode, length, data section CRC


def rf_like(volume: int) -> bytes:
    """An rf frame of int16 noise, 128 KiB of payload: a large message (stored as it is)."""
    payload = np.random.default_rng(volume).integers(-3000, 3000, size=(2, 256, 128), dtype=np.int16)
    header = {
        "kind": "rf", "session": SESSION, "seq": volume, "stamp_ns": T0_NS + volume, "unit": "A",
        "volume": volume, "event0": 2 * volume, "tx_index": [2 * volume, 2 * volume + 1], "trigger_ns": [0, 1000],
        "unit_clock_ns": [7, 1007], "fs_hz": 15.625e6, "t0_s": 1e-5,
    }  # fmt: skip
    data = encode(header, payload)
    assert len(data) >= LARGE_MESSAGE
    return data


def event(seq: int) -> bytes:
    return encode({"kind": "event", "session": SESSION, "seq": seq, "stamp_ns": T0_NS + seq, "level": "info", "code": "x", "message": "m" * 40})


def write(path, compression: str) -> list[bytes]:
    """Large frames (most handed in with their CRC, from zlib), small events, a /viz
    message with a schema, the session metadata; chunks of large and of small messages
    only. Returns the large frames."""
    frames = [rf_like(v) for v in range(8)]
    with FrameWriter(path, compression=compression, chunk_size=300_000) as w:
        w.set_session('{"name": "t"}')
        t = T0_NS
        for v, data in enumerate(frames):
            t += 1000
            w.write_frame(topics.rf(SESSION, "A"), data, t, t, crc=None if v == 5 else zlib.crc32(data))
            for k in range(3):
                w.write_frame(topics.event(SESSION), event(3 * v + k), t + k, t)
        w.flush()
        for k in range(400):  # a chunk of small messages only: compressed with lz4
            w.write_message("/viz/log", "foxglove.Log", "protobuf", b"descriptor", "protobuf", b"log line %d" % k, t + 10 + k, t)
    return frames


def data_end_at(data: bytes) -> int:
    """Where the data end record starts: right before the summary, by the footer."""
    opcode, length, summary_start, _, _ = FOOTER.unpack_from(data, len(data) - 8 - FOOTER.size)
    assert (opcode, length) == (Opcode.FOOTER, 20)
    opcode, length, _ = DATA_END.unpack_from(data, summary_start - DATA_END.size)
    assert (opcode, length) == (Opcode.DATA_END, 4)
    return summary_start - DATA_END.size


def stored_crc(data: bytes) -> int:
    return DATA_END.unpack_from(data, data_end_at(data))[2]


def official_records(path, emit_chunks: bool = False) -> list:
    with open(path, "rb") as f:
        return list(StreamReader(f, validate_crcs=True, emit_chunks=emit_chunks).records)


@pytest.mark.parametrize("compression", ["none", "lz4"])
def test_the_data_end_holds_zlibs_crc_of_the_bytes_before_it_and_the_mcap_reader_checks_it(tmp_path, compression):
    path = tmp_path / "s.mcap"
    frames = write(path, compression)
    data = path.read_bytes()
    crc = stored_crc(data)
    assert crc == zlib.crc32(data[: data_end_at(data)]) != 0
    records = official_records(path)  # raises CRCValidationError on a wrong data end or chunk CRC
    assert [r.data_section_crc for r in records if isinstance(r, DataEnd)] == [crc]
    messages = [r for r in records if isinstance(r, Message)]
    assert len(messages) == 8 * 4 + 400
    assert [m.data for m in messages if len(m.data) >= LARGE_MESSAGE] == frames
    with open(path, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    assert {c.compression for c in chunks} == ({"", "lz4"} if compression == "lz4" else {""})
    info = inspect(path)
    assert (info.data_crc, info.data_crc_stored, info.data_crc_read, info.bad_frames) == (DataCrc.OK, crc, crc, 0)
    assert f"data section CRC: ok (0x{crc:08x})" in format_info(info).splitlines()


def test_records_outside_chunks_are_in_the_crc_too(tmp_path):
    # Schemas, channels, metadata and attachments, written by McapWriter itself.
    path = tmp_path / "a.mcap"
    out = open_record_file(path)
    w = McapWriter(out, "lz4", chunk_size=1 << 20)
    w.start(profile="p", library="test")
    schema = w.register_schema("s", "jsonschema", b"{}")
    channel = w.register_channel("/x", "json", schema, {"k": "v"})
    big = np.random.default_rng(1).bytes(3 * LARGE_MESSAGE)
    w.add_message(channel, 1, big, 1, crc=zlib.crc32(big))
    w.add_attachment(5, 6, "a.bin", "application/octet-stream", np.random.default_rng(2).bytes(2 * LARGE_MESSAGE))
    w.add_metadata("m", {"a": "b"})
    w.add_message(channel, 2, b"{}", 2)
    w.finish()
    out.close()
    data = path.read_bytes()
    assert stored_crc(data) == zlib.crc32(data[: data_end_at(data)]) != 0
    assert sum(isinstance(r, Message) for r in official_records(path)) == 2


@pytest.mark.parametrize("compression", ["none", "lz4"])
def test_a_byte_changed_in_a_large_payload_fails_the_mcap_reader_and_inspect(tmp_path, compression):
    path = tmp_path / "s.mcap"
    frames = write(path, compression)
    data = bytearray(path.read_bytes())
    crc = stored_crc(data)
    at = data.find(frames[3])  # stored verbatim: a large message's chunk is never compressed
    assert at > 0
    data[at + len(frames[3]) // 2] ^= 0x01
    path.write_bytes(bytes(data))
    with pytest.raises(CRCValidationError):
        official_records(path)  # the chunk's CRC, the first to be checked
    with pytest.raises(CRCValidationError) as caught:
        official_records(path, emit_chunks=True)  # chunks not opened: the data end's CRC
    assert isinstance(caught.value.record, DataEnd)
    info = inspect(path)
    read = zlib.crc32(bytes(data[: data_end_at(data)]))
    assert (info.data_crc, info.data_crc_stored, info.data_crc_read) == (DataCrc.MISMATCH, crc, read)
    assert info.bad_frames == 1  # the frame's own CRC too
    line = f"data section CRC: MISMATCH: stored 0x{crc:08x}, read 0x{read:08x}: bytes changed after the file was written"
    assert line in format_info(info).splitlines()


def test_a_changed_message_time_is_found_by_the_data_crc_alone(tmp_path):
    # A publish time is outside every frame: their CRCs all pass, the data section's does not.
    path = tmp_path / "s.mcap"
    frames = write(path, "none")
    data = bytearray(path.read_bytes())
    at = data.find(frames[2])
    data[at - 8] ^= 0x01  # the message record's publish time ends right before its data
    path.write_bytes(bytes(data))
    info = inspect(path)
    assert (info.bad_frames, info.data_crc) == (0, DataCrc.MISMATCH)


def test_the_crc_is_the_same_without_isals_combine(tmp_path, monkeypatch):
    combined = []
    real = recordings.mcap_writer.crc32_combine
    monkeypatch.setattr(recordings.mcap_writer, "crc32_combine", lambda *a: combined.append(a) or real(*a))
    write(tmp_path / "with.mcap", "lz4")
    assert combined  # the known CRCs were combined, not read
    monkeypatch.setattr(recordings.mcap_writer, "crc32_combine", lambda *a: None)
    write(tmp_path / "without.mcap", "lz4")
    with_combine, without = (tmp_path / "with.mcap").read_bytes(), (tmp_path / "without.mcap").read_bytes()
    assert stored_crc(without) == stored_crc(with_combine) == zlib.crc32(without[: data_end_at(without)])
    assert without == with_combine
    official_records(tmp_path / "without.mcap")


def test_a_repaired_recording_gets_the_crc(tmp_path):
    path = tmp_path / "s.mcap"
    write(path, "lz4")
    data = path.read_bytes()
    (tmp_path / "cut.mcap").write_bytes(data[: len(data) * 2 // 3])
    repair(tmp_path / "cut.mcap", tmp_path / "fixed.mcap")
    fixed = (tmp_path / "fixed.mcap").read_bytes()
    assert stored_crc(fixed) == zlib.crc32(fixed[: data_end_at(fixed)]) != 0
    official_records(tmp_path / "fixed.mcap")
    assert inspect(tmp_path / "cut.mcap").data_crc is None  # cut: no data end to check


@pytest.mark.parametrize("data_crcs", [True, False])
def test_inspect_reads_the_crc_of_the_mcap_librarys_writer(tmp_path, data_crcs):
    path = tmp_path / "o.mcap"
    with open(path, "wb") as f:
        w = Writer(f, enable_data_crcs=data_crcs)
        w.start()
        channel = w.register_channel(topics.rf(SESSION, "A"), "ulaop.frame/1", 0)
        for v in range(3):
            w.add_message(channel, T0_NS + v, rf_like(v), T0_NS + v)
        w.finish()
    info = inspect(path)
    assert info.bad_frames == 0
    if data_crcs:
        data = path.read_bytes()
        assert info.data_crc == DataCrc.OK and info.data_crc_read == zlib.crc32(data[: data_end_at(data)])
    else:
        assert info.data_crc == DataCrc.NOT_STORED
        assert "data section CRC: not stored" in format_info(info)


def test_the_data_end_is_found_by_its_records_when_the_footer_does_not_say(tmp_path):
    from recordings.mcap_io import _data_end

    path = tmp_path / "s.mcap"
    write(path, "lz4")
    data = bytearray(path.read_bytes())
    at, crc = data_end_at(data), stored_crc(data)
    footer = len(data) - 8 - FOOTER.size
    data[footer + 9 : footer + 17] = bytes(8)  # summary start 0: "no summary"
    path.write_bytes(bytes(data))
    with open(path, "rb") as f:
        assert _data_end(f) == (at, crc)
