"""MCAP recordings of frames (SPEC section 6): write, read back, inspect, repair.

A recording holds one channel per topic. On a frame topic the message data are the frame
bytes exactly as they crossed zenoh (``message_encoding = topics.FRAME_ENCODING``, no
schema), so replay is byte-identical; ``log_time`` is the receive time and
``publish_time`` the frame's ``stamp_ns``. The ``/viz/...`` topics carry Foxglove
protobuf messages with their schemas. The metadata record ``topics.SESSION_METADATA``
holds the session config JSON and the software version.

A recording cut off by a crash or a full disk has no summary and no footer, so the
indexed reader cannot open it. Everything up to the last complete record is still
readable: :func:`iter_frames` falls back to reading records in file order and stops at
the first incomplete one, and :func:`repair` copies what is readable into a new indexed
file.
"""

from __future__ import annotations

import json
import os
import struct
from collections.abc import Iterable, Iterator
from dataclasses import asdict, dataclass, field, fields
from enum import StrEnum
from pathlib import Path
from typing import IO

import zstandard
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import McapReader, make_reader
from mcap.records import Attachment, Channel, Chunk, DataEnd, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import MCAP0_MAGIC

from recordings import topics as topic_names
from recordings.frame import FrameError, crc32, decode, peek_header
from recordings.mcap_writer import McapWriter, check_writer_args
from recordings.record_file import open_record_file
from recordings.vocabulary import FrameKind

MiB = 1024 * 1024

_RECORD_PREFIX = struct.Struct("<BQ")  # every MCAP record starts with opcode u8, length u64
_MAGIC_SIZE = len(MCAP0_MAGIC)
_DATA_END = struct.Struct("<BQI")  # opcode, length 4, data section CRC
_FOOTER = struct.Struct("<BQQQI")  # opcode, length 20, summary start, summary offset start, summary CRC
_CRC_BLOCK = 16 * MiB

# What the mcap library raises on bytes that are not what it expects: its own errors, short
# reads turned into struct.error, bad UTF-8 (ValueError), lz4's RuntimeError, zstd's error,
# lookups of ids that are not there, and allocations sized by a garbage length field.
_PARSE_ERRORS = (
    McapError,
    struct.error,
    ValueError,
    RuntimeError,
    EOFError,
    OSError,
    KeyError,
    IndexError,
    OverflowError,
    MemoryError,
    zstandard.ZstdError,
)

# Opcode 0 is not an MCAP record; it is what a zero-filled tail reads as (some file systems
# extend a file with zeros when the machine loses power before the data blocks are written).
_ZERO_OPCODE = 0x00
_PRIVATE_OPCODES = range(0x80, 0x100)  # reserved by MCAP for private records; skipped
_KNOWN_OPCODES = frozenset(int(op) for op in Opcode)


class RecordingError(ValueError):
    """A file that is not a readable recording: missing, empty, not MCAP, or corrupt."""


@dataclass(frozen=True)
class RecordedFrame:
    """One message of a recording.

    Attributes
    ----------
    topic : the MCAP topic (= zenoh key of a frame topic).
    log_time_ns : receive time, ns since the Unix epoch.
    publish_time_ns : the sender's time (a frame's ``stamp_ns``).
    data : the message bytes; for ``message_encoding == topics.FRAME_ENCODING`` a whole frame.
    message_encoding : the channel's message encoding.
    """

    topic: str
    log_time_ns: int
    publish_time_ns: int
    data: bytes = field(repr=False)  # megabytes: keep them out of reprs and tracebacks
    message_encoding: str


@dataclass
class _ChannelState:
    id: int
    schema_id: int
    message_encoding: str
    next_sequence: int = 0


class FrameWriter:
    """Writes frames (and ``/viz`` messages) to a chunked, indexed MCAP file.

    Parameters
    ----------
    path : the file to create (an existing file is replaced).
    compression : "lz4" (the default), "zstd" or "none", for chunks of small messages
        only: a chunk holding a large one (channel data, volumes) is stored as it is
        (:mod:`recordings.mcap_writer`).
    chunk_size : bytes of messages gathered before a chunk is compressed and written. A
        killed writer loses the chunk in progress (see :meth:`flush`).
    software_version : written into the header's library string and the session metadata.

    Examples
    --------
    >>> with FrameWriter("run.mcap", software_version="0.1.0") as w:  # doctest: +SKIP
    ...     w.set_session(config_json)
    ...     w.write_frame(topic, frame_bytes, log_time_ns=now_ns, publish_time_ns=stamp_ns)
    """

    def __init__(self, path, compression: str = "lz4", chunk_size: int = 4 * MiB, software_version: str = "unknown"):
        self.path = Path(path)
        self.software_version = software_version
        self.messages_written = 0
        # Checked before the file is opened, so a typo replaces no existing recording.
        check_writer_args(compression, chunk_size)
        self._file = open_record_file(self.path)
        try:
            self._writer = McapWriter(self._file, compression, chunk_size)
            self._writer.start(profile="", library=f"ulaop-stream/{software_version}")
        except BaseException:
            self._file.close()
            raise
        self._channels: dict[str, _ChannelState] = {}
        self._tally = _Tally()  # stored at close: what `ulaop info` reads without a scan
        self._schemas: dict[str, tuple[int, str, bytes]] = {}  # name -> (id, encoding, data)
        self._session_written = False
        self.closed = False

    @property
    def bytes_written(self) -> int:
        """Bytes in the file so far (the chunk in progress is not among them)."""
        return self._size_at_close if self.closed else self._file.tell()

    def __enter__(self) -> FrameWriter:
        return self

    def __exit__(self, *exc_info) -> None:
        # Finish the file even when the caller failed: what was written stays indexed.
        self.close()

    def _check_open(self) -> None:
        if self.closed:
            raise ValueError(f"{self.path}: the recording is closed")

    def _channel(self, topic: str, schema_id: int, message_encoding: str) -> _ChannelState:
        state = self._channels.get(topic)
        if state is None:
            channel_id = self._writer.register_channel(topic, message_encoding, schema_id)
            state = self._channels[topic] = _ChannelState(channel_id, schema_id, message_encoding)
        elif (state.schema_id, state.message_encoding) != (schema_id, message_encoding):
            raise ValueError(
                f"{self.path}: topic {topic!r} already has encoding {state.message_encoding!r} with schema id {state.schema_id}, cannot write {message_encoding!r} with schema id {schema_id}"
            )
        return state

    def _add(self, state: _ChannelState, data, log_time_ns: int, publish_time_ns: int, crc: int | None = None) -> None:
        # MCAP's sequence is a u32 per channel; the frame's own seq stays in its header.
        self._writer.add_message(state.id, log_time=log_time_ns, data=data, publish_time=publish_time_ns, sequence=state.next_sequence, crc=crc)
        state.next_sequence = (state.next_sequence + 1) & 0xFFFFFFFF
        self.messages_written += 1

    def write_frame(self, topic: str, data: bytes, log_time_ns: int, publish_time_ns: int, header: dict | None = None, crc: int | None = None) -> None:
        """Record one frame on ``topic``, its bytes verbatim.

        The frame is not checked: a recorder keeps what arrived, bad frames included, and
        :func:`inspect` counts them. ``data`` is handed to the kernel as it is (any
        bytes-like object, not copied). ``header`` and ``crc``: the frame's header and the
        CRC-32 of its bytes, if the caller decoded it already (:class:`recordings.frame.Frame`):
        the header is then not parsed again for the per-topic tally, nor the bytes read
        again for the chunk's CRC.
        """
        self._check_open()
        self._add(self._channel(topic, 0, topic_names.FRAME_ENCODING), data, log_time_ns, publish_time_ns, crc)
        if header is None:
            try:
                header = peek_header(data)
            except FrameError:
                header = None
        self._tally.add(topic, topic_names.FRAME_ENCODING, len(data), log_time_ns, header)

    def write_message(
        self,
        topic: str,
        schema_name: str,
        schema_encoding: str,
        schema_data: bytes,
        message_encoding: str,
        data: bytes,
        log_time_ns: int,
        publish_time_ns: int,
    ) -> None:
        """Record one message with a schema (the ``/viz`` topics: Foxglove protobuf).

        The schema is registered once per name; a later schema of the same name must be
        identical, otherwise a reader would decode earlier messages with the wrong one.
        """
        self._check_open()
        known = self._schemas.get(schema_name)
        if known is None:
            schema_id = self._writer.register_schema(schema_name, schema_encoding, bytes(schema_data))
            self._schemas[schema_name] = (schema_id, schema_encoding, bytes(schema_data))
        elif known[1:] != (schema_encoding, bytes(schema_data)):
            raise ValueError(f"{self.path}: schema {schema_name!r} is already registered with other contents")
        else:
            schema_id = known[0]
        self._add(self._channel(topic, schema_id, message_encoding), data, log_time_ns, publish_time_ns)
        self._tally.add(topic, message_encoding, len(data), log_time_ns, None)

    def set_session(self, config_json: str) -> None:
        """Write the ``topics.SESSION_METADATA`` record: the config JSON and software version.

        Only the first call writes; a recording describes one session.
        """
        self._check_open()
        if self._session_written:
            return
        try:
            config = json.loads(config_json)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{self.path}: session config is not JSON ({exc})") from None
        if not isinstance(config, dict):
            raise ValueError(f"{self.path}: session config is a JSON {type(config).__name__}, not an object")
        self._writer.add_metadata(topic_names.SESSION_METADATA, {"config": config_json, "software_version": self.software_version})
        self._session_written = True

    def flush(self, sync: bool = False, background: bool = False) -> int | None:
        """Write the chunk in progress to the file now (and with ``sync``, to the disk itself).

        What a killed writer loses is what it wrote since its last flush (the chunk in
        progress, and the file's staged bytes: :mod:`recordings.record_file`); what a
        power cut loses is also what the operating system has not written back. A recorder calls this with
        ``sync`` every ``recording.flush_interval_s``, which bounds both. Each flush ends a
        chunk, so calling it per frame would cost compression and index size.

        ``background``: the sync runs in a thread of this writer while the caller goes on
        writing (a sync of a second of paper data takes a good part of a second, and a
        recorder that waited for it would not be writing meanwhile); an error of that
        sync is raised by a later write, flush or close.

        Returns, with ``sync``, the sync's number: it is done once :attr:`synced` has
        reached it.
        """
        self._check_open()
        self._writer.flush()
        if sync:
            return self._file.sync(wait=not background)
        self._file.flush()
        return None

    @property
    def synced(self) -> int:
        """The number of the last sync done (see :meth:`flush`)."""
        return self._file.synced

    def check(self) -> None:
        """Raise the write or sync error that the file's own thread met since the last
        call, if any: with no call of the writer meanwhile it would wait for the next."""
        self._check_open()
        self._file.check()

    def close(self) -> None:
        """Write the last chunk, the per-topic tally (``ulaop.topics``), the summary and
        the footer, sync the file to the disk and close it. Idempotent.

        If that fails (disk full), the file keeps every record written before, ending on
        a complete one: a cut recording that :func:`iter_frames` and :func:`repair` read.
        """
        if self.closed:
            return
        self.closed = True  # even if finishing fails (disk full): the file is done either way
        try:
            self._writer.add_metadata(topic_names.TOPICS_METADATA, {"topics": _topics_to_json(self._tally.result())})
            self._writer.finish()
            self._file.sync()  # a closed recording is on the disk, not only in the page cache
        finally:
            self._size_at_close = self._file.tell()
            self._file.close()


# -- reading ---------------------------------------------------------------------------


def _open(path) -> IO[bytes]:
    try:
        return open(path, "rb")
    except OSError as exc:
        raise RecordingError(f"{path}: cannot open ({exc.strerror or exc})") from None


def _read_start(path, f: IO[bytes]) -> Header:
    """Check the magic and read the Header record, or raise RecordingError."""
    magic = f.read(_MAGIC_SIZE)
    if not magic:
        raise RecordingError(f"{path}: empty file, not an MCAP recording")
    if magic != MCAP0_MAGIC:
        raise RecordingError(f"{path}: not an MCAP file (starts with {magic!r})")
    prefix = f.read(_RECORD_PREFIX.size)
    if len(prefix) == _RECORD_PREFIX.size:
        opcode, length = _RECORD_PREFIX.unpack(prefix)
        if opcode != Opcode.HEADER:
            raise RecordingError(f"{path}: not an MCAP recording (first record is opcode 0x{opcode:02x}, not a header)")
        if _MAGIC_SIZE + _RECORD_PREFIX.size + length <= _size(f):
            f.seek(_MAGIC_SIZE)
            try:
                return next(StreamReader(f, skip_magic=True).records)
            except _PARSE_ERRORS as exc:
                raise RecordingError(f"{path}: corrupt MCAP header ({exc})") from None
    raise RecordingError(f"{path}: ends inside the MCAP header, no data recorded")


def _size(f: IO[bytes]) -> int:
    return os.fstat(f.fileno()).st_size


def _indexed_reader(f: IO[bytes]) -> McapReader | None:
    """A reader of a complete file whose summary reads, or None (cut, or no summary)."""
    size = _size(f)
    # The library reads whatever 28 bytes sit before the end as a footer; on a cut file
    # those are chunk data (it then fails with anything from EndOfFile to a record length
    # of exabytes), so check the closing magic first.
    if size < 2 * _MAGIC_SIZE:
        return None
    f.seek(size - _MAGIC_SIZE)
    if f.read(_MAGIC_SIZE) != MCAP0_MAGIC:
        return None
    f.seek(0)
    try:
        reader = make_reader(f)
        summary = reader.get_summary()  # kept by the reader for its own queries
    except _PARSE_ERRORS:
        return None
    return None if summary is None else reader


def _records(path, f: IO[bytes], open_chunks: bool = True) -> Iterator:
    """Records of the data section in file order, stopping cleanly where the file is cut.

    A record whose declared length runs past the end of the file is the one being written
    when the writer died (bytes on disk are always a prefix of what it meant to write).
    Every complete record before it is parsed by the mcap library; one that fails to parse
    is corruption, not a cut, and raises RecordingError. Chunks are broken up into their
    records unless ``open_chunks`` is false (then skipped unread).

    Chunk CRCs are not checked, here or by the indexed reader: every frame carries its own
    CRC-32, checked when it is decoded (isal, about 10x faster than the zlib CRC that the
    mcap library would run over every chunk).
    """
    size = _size(f)
    f.seek(_MAGIC_SIZE)
    position = _MAGIC_SIZE
    while True:
        prefix = f.read(_RECORD_PREFIX.size)
        if len(prefix) < _RECORD_PREFIX.size:
            return
        opcode, length = _RECORD_PREFIX.unpack(prefix)
        end = position + _RECORD_PREFIX.size + length
        if opcode == _ZERO_OPCODE:
            return
        if opcode not in _KNOWN_OPCODES and opcode not in _PRIVATE_OPCODES:
            raise RecordingError(f"{path}: corrupt data at byte {position} (0x{opcode:02x} is no MCAP record opcode)")
        if end > size:
            return
        if opcode in _PRIVATE_OPCODES or (opcode == Opcode.CHUNK and not open_chunks):
            f.seek(end)
            position = end
            continue
        f.seek(position)
        try:
            record = next(StreamReader(f, skip_magic=True, emit_chunks=True).records)
            inner = breakup_chunk(record) if isinstance(record, Chunk) else (record,)
        except _PARSE_ERRORS as exc:
            name = Opcode(opcode).name.lower()
            raise RecordingError(f"{path}: corrupt {name} record at byte {position} ({exc})") from None
        yield from inner
        if isinstance(record, (DataEnd, Footer)):
            return  # the summary repeats what the data section held
        f.seek(end)
        position = end


def _data_end(f: IO[bytes]) -> tuple[int, int] | None:
    """The data end record of a complete file: (its offset, the CRC it stores), or None.

    It is right before the summary (the footer's ``summary_start``; the footer itself
    when there is no summary); failing that, it is found by walking the records' prefixes.
    """
    size = _size(f)
    footer_at = size - _MAGIC_SIZE - _FOOTER.size
    f.seek(footer_at)
    opcode, length, summary_start, _, _ = _FOOTER.unpack(f.read(_FOOTER.size))
    if opcode == Opcode.FOOTER and length == _FOOTER.size - _RECORD_PREFIX.size:
        at = (summary_start or footer_at) - _DATA_END.size
        if _MAGIC_SIZE <= at <= footer_at - _DATA_END.size:
            f.seek(at)
            opcode, length, crc = _DATA_END.unpack(f.read(_DATA_END.size))
            if opcode == Opcode.DATA_END and length == _DATA_END.size - _RECORD_PREFIX.size:
                return at, crc
    at = _MAGIC_SIZE
    while at + _DATA_END.size <= footer_at:
        f.seek(at)
        opcode, length = _RECORD_PREFIX.unpack(f.read(_RECORD_PREFIX.size))
        if opcode == Opcode.DATA_END and length >= _DATA_END.size - _RECORD_PREFIX.size:
            return at, struct.unpack("<I", f.read(4))[0]
        if opcode == _ZERO_OPCODE:
            return None
        at += _RECORD_PREFIX.size + length
    return None


class DataCrc(StrEnum):
    """What :func:`inspect` finds of the data end record's CRC (``RecordingInfo.data_crc``)."""

    OK = "ok"
    NOT_STORED = "not stored"  # 0: the writer did not compute it (MCAP allows it)
    MISMATCH = "mismatch"  # bytes before the data end changed after the file was written
    NO_DATA_END = "no data end"  # no data end record found (the file does not follow MCAP)


def _check_data_crc(path) -> tuple[DataCrc, int | None, int | None]:
    """(outcome, stored CRC, CRC read) of a complete file's data section: its bytes from
    the first up to the data end record, read in large blocks."""
    with _open(path) as f:
        found = _data_end(f)
        if found is None:
            return DataCrc.NO_DATA_END, None, None
        end, stored = found
        if stored == 0:
            return DataCrc.NOT_STORED, 0, None
        f.seek(0)
        block = memoryview(bytearray(min(_CRC_BLOCK, end)))
        crc = done = 0
        while done < end:
            n = f.readinto(block[: end - done])
            if not n:
                raise RecordingError(f"{path}: ends at byte {done} while its data section was read (changed meanwhile?)")
            crc = crc32(block[:n], crc)
            done += n
    return (DataCrc.OK if crc == stored else DataCrc.MISMATCH), stored, crc


def _scanned_messages(path, f: IO[bytes], topics: set[str] | None) -> Iterator[tuple[Channel, Message]]:
    """Messages in file order from :func:`_records`, with their channels."""
    channels: dict[int, Channel] = {}
    for record in _records(path, f):
        if isinstance(record, Channel):
            channels[record.id] = record
        elif isinstance(record, Message):
            channel = channels.get(record.channel_id)
            if channel is None:
                raise RecordingError(f"{path}: message on channel {record.channel_id}, which was never declared")
            if topics is None or channel.topic in topics:
                yield channel, record


def _indexed_messages(path, reader: McapReader, topics: set[str] | None) -> Iterator[tuple[Channel, Message]]:
    # log_time_order=True (the default) reads one chunk at a time; False would decompress
    # every chunk before the first message comes out.
    messages = reader.iter_messages(topics=topics)
    while True:
        try:
            _, channel, message = next(messages)
        except StopIteration:
            return
        except _PARSE_ERRORS as exc:
            raise RecordingError(f"{path}: corrupt recording ({type(exc).__name__}: {exc})") from None
        yield channel, message


def _frames(path, topics: set[str] | None) -> Iterator[RecordedFrame]:
    with _open(path) as f:
        _read_start(path, f)
        reader = _indexed_reader(f)
        if reader is not None and reader.get_summary().chunk_indexes:
            messages = _indexed_messages(path, reader, topics)
        else:
            # Cut, or (not from FrameWriter) without chunk indexes: the library would then
            # sort the whole file in memory, so read it in file order instead.
            messages = _scanned_messages(path, f, topics)
        for channel, message in messages:
            yield RecordedFrame(channel.topic, message.log_time, message.publish_time, message.data, channel.message_encoding)


def iter_frames(path, topics: Iterable[str] | None = None) -> Iterator[RecordedFrame]:
    """The messages of a recording, one at a time.

    Parameters
    ----------
    path : an MCAP file.
    topics : only these topics (None: all, ``/viz`` included).

    Returns
    -------
    Iterator of :class:`RecordedFrame`. A complete file is read through its index, in
    log-time order, one chunk in memory at a time. A cut file (see :func:`is_cut`) is read
    in file order, which is arrival order for a recorder; it ends at the last complete
    chunk without an error.

    Raises
    ------
    RecordingError : at the call, for a missing, empty or non-MCAP file; while iterating,
        for a complete record that is corrupt (an undecodable chunk, a message on a channel
        never declared). Frame CRCs are not checked here; decoding a frame checks its own.
    """
    if isinstance(topics, str):
        topics = {topics}  # a bare topic would otherwise be searched as a set of characters
    elif topics is not None:
        topics = set(topics)
    with _open(path) as f:
        _read_start(path, f)  # fail now, not at the first next()
    return _frames(path, topics)


def is_cut(path) -> bool:
    """True if the recording lacks a valid footer and summary (writer killed, disk full).

    Raises
    ------
    RecordingError : a missing, empty or non-MCAP file.
    """
    with _open(path) as f:
        _read_start(path, f)
        return _indexed_reader(f) is None


def _session_record(path, f: IO[bytes]) -> Metadata | None:
    reader = _indexed_reader(f)
    if reader is not None:
        try:
            # Through the metadata index: a few seeks, no chunk is read.
            records = list(reader.iter_metadata())
        except _PARSE_ERRORS as exc:
            raise RecordingError(f"{path}: corrupt metadata ({exc})") from None
    else:
        records = (r for r in _records(path, f, open_chunks=False) if isinstance(r, Metadata))
    return next((r for r in records if r.name == topic_names.SESSION_METADATA), None)


def read_metadata(path) -> dict:
    """The session metadata record, or {} when the recording has none.

    Returns
    -------
    ``{"config": dict, "software_version": str}``: the config JSON parsed.

    Raises
    ------
    RecordingError : an unreadable file, or a session record whose config is not JSON.
    """
    with _open(path) as f:
        _read_start(path, f)
        record = _session_record(path, f)
    if record is None:
        return {}
    try:
        config = json.loads(record.metadata.get("config", "null"))
    except ValueError as exc:
        raise RecordingError(f"{path}: {topic_names.SESSION_METADATA} config is not JSON ({exc})") from None
    return {"config": config, "software_version": record.metadata.get("software_version")}


# -- inspection ------------------------------------------------------------------------


@dataclass
class TopicInfo:
    """What one topic of a recording holds.

    Attributes
    ----------
    kind : the frame kind of the topic's first readable header; None for non-frame topics.
    bytes : message data bytes (uncompressed).
    lost : frames missing by their ``seq`` (SPEC section 4: per key from 0, +1 per frame).
    duplicated : frames whose ``seq`` an earlier frame of the key already had.
    bad_frames : frames that :func:`recordings.frame.decode` rejects; ``bad_reasons``
        counts them by ``FrameError.reason`` ("crc", "header", ...).
    """

    topic: str
    message_encoding: str
    kind: str | None = None
    messages: int = 0
    bytes: int = 0
    first_log_ns: int | None = None
    last_log_ns: int | None = None
    lost: int = 0
    duplicated: int = 0
    bad_frames: int = 0
    bad_reasons: dict[str, int] = field(default_factory=dict)

    @property
    def span_s(self) -> float:
        if self.first_log_ns is None:
            return 0.0
        return (self.last_log_ns - self.first_log_ns) * 1e-9

    @property
    def rate_bytes_per_s(self) -> float | None:
        """Bytes over the span from first to last log time; None for fewer than two times."""
        return self.bytes / self.span_s if self.span_s > 0 else None


@dataclass
class RecordingInfo:
    """A recording's contents, as :func:`inspect` finds them.

    Attributes
    ----------
    topics : per topic, in order of first appearance.
    config : the session config, from the metadata record or else from the first
        ``config`` frame; None if neither is there. ``config_source`` says which.
    cut : the file has no summary (see :func:`is_cut`).
    data_crc : the data end record's CRC-32 of the bytes before it, checked by
        :func:`inspect` (:class:`DataCrc`); None when not checked (a cut file, or
        :func:`summarize`). ``data_crc_stored``, ``data_crc_read``: the stored and the
        computed value, where there are.
    """

    path: str
    topics: dict[str, TopicInfo]
    config: dict | None
    config_source: str | None
    software_version: str | None
    cut: bool
    start_ns: int | None
    end_ns: int | None
    checked: bool = True  # every frame read and its CRC checked (False: from the summary)
    data_crc: DataCrc | None = None
    data_crc_stored: int | None = None
    data_crc_read: int | None = None

    @property
    def duration_s(self) -> float:
        return 0.0 if self.start_ns is None else (self.end_ns - self.start_ns) * 1e-9

    @property
    def messages(self) -> int:
        return sum(t.messages for t in self.topics.values())

    @property
    def bytes(self) -> int:
        return sum(t.bytes for t in self.topics.values())

    @property
    def lost(self) -> int:
        return sum(t.lost for t in self.topics.values())

    @property
    def duplicated(self) -> int:
        return sum(t.duplicated for t in self.topics.values())

    @property
    def bad_frames(self) -> int:
        return sum(t.bad_frames for t in self.topics.values())


def _config_of(value):
    # SPEC section 4 calls the config frame's value "the config as JSON": a nested object
    # as written by acquisition, but a JSON string would mean the same.
    if isinstance(value, str):
        try:
            return json.loads(value)
        except ValueError:
            return None
    return value


def _seq_key(topic: str, header: dict) -> tuple:
    # Several nodes publish on the one event key, each counting its own seq. A frame's
    # fields can be anything that is JSON: only a string names a node.
    node = header.get("node")
    if header.get("kind") == FrameKind.EVENT and isinstance(node, str):
        return (topic, node)
    return (topic,)


class _Tally:
    """Per-topic counts of a recording, message by message: as :class:`FrameWriter`
    writes it, or as :func:`inspect` reads it back."""

    def __init__(self) -> None:
        self.topics: dict[str, TopicInfo] = {}
        self.config = None  # the first config frame's config
        self._seqs: dict[tuple, set[int]] = {}  # sets, not a running counter: reordered frames are not losses

    def add(self, topic: str, encoding: str, size: int, log_time_ns: int, header: dict | None, bad_reason: str | None = None) -> None:
        info = self.topics.get(topic)
        if info is None:
            info = self.topics[topic] = TopicInfo(topic, encoding)
        info.messages += 1
        info.bytes += size
        info.first_log_ns = log_time_ns if info.first_log_ns is None else min(info.first_log_ns, log_time_ns)
        info.last_log_ns = log_time_ns if info.last_log_ns is None else max(info.last_log_ns, log_time_ns)
        if bad_reason is not None:
            info.bad_frames += 1
            info.bad_reasons[bad_reason] = info.bad_reasons.get(bad_reason, 0) + 1
        if header is None:
            return
        if info.kind is None:
            info.kind = header["kind"]
        seen = self._seqs.setdefault(_seq_key(topic, header), set())
        if header["seq"] in seen:
            info.duplicated += 1
        seen.add(header["seq"])
        if self.config is None and header["kind"] == FrameKind.CONFIG:
            self.config = _config_of(header["config"])

    def result(self) -> dict[str, TopicInfo]:
        """The topics, their losses counted (a seq's gaps up to its highest)."""
        for info in self.topics.values():
            info.lost = 0
        for key, seen in self._seqs.items():
            self.topics[key[0]].lost += max(seen) + 1 - len(seen)
        return self.topics


def _info(path, topics: dict[str, TopicInfo], config, source, metadata: dict, cut: bool, checked: bool) -> RecordingInfo:
    firsts = [t.first_log_ns for t in topics.values() if t.first_log_ns is not None]
    lasts = [t.last_log_ns for t in topics.values() if t.last_log_ns is not None]
    return RecordingInfo(
        path=str(path),
        topics=topics,
        config=config,
        config_source=source,
        software_version=metadata.get("software_version"),
        cut=cut,
        start_ns=min(firsts, default=None),
        end_ns=max(lasts, default=None),
        checked=checked,
    )


def inspect(path) -> RecordingInfo:
    """Read a whole recording and tally it per topic (counts, times, losses, bad frames).

    Every frame is decoded with its CRC checked, so this reads and checksums all the data
    (``ulaop info --check``; :func:`summarize` answers from the summary at once); so is,
    in a file that is not cut, the data section, against the data end record's CRC.

    Raises
    ------
    RecordingError : as :func:`iter_frames`.
    """
    cut = is_cut(path)
    metadata = read_metadata(path)
    tally = _Tally()
    for message in iter_frames(path):
        header = bad = None
        if message.message_encoding == topic_names.FRAME_ENCODING:
            try:
                header = decode(message.data).header
            except FrameError as exc:
                bad = exc.reason
                if exc.reason == "crc":
                    header = peek_header(message.data)  # the header is sound, only the payload is not
        tally.add(message.topic, message.message_encoding, len(message.data), message.log_time_ns, header, bad)
    topics = tally.result()
    config, source = metadata.get("config"), "metadata" if metadata else None
    if config is None and tally.config is not None:
        config, source = tally.config, "config frame"
    info = _info(path, topics, config, source, metadata, cut, checked=True)
    if not cut:
        info.data_crc, info.data_crc_stored, info.data_crc_read = _check_data_crc(path)
    return info


def summarize(path) -> RecordingInfo | None:
    """What :func:`inspect` says, from the summary alone: the per-topic tally that
    :class:`FrameWriter` stores when it closes a file, and the session record. Reads a
    few kilobytes whatever the file's size; no frame is read or checked, so bad frames
    are not counted (``checked`` is False). None for a cut file, or one without a tally
    (written by another program): only :func:`inspect` can tell then.

    Raises
    ------
    RecordingError : as :func:`iter_frames`.
    """
    with _open(path) as f:
        _read_start(path, f)
        reader = _indexed_reader(f)
        if reader is None:
            return None
        try:
            records = {r.name: r for r in reader.iter_metadata()}
        except _PARSE_ERRORS as exc:
            raise RecordingError(f"{path}: corrupt metadata ({exc})") from None
    tally = records.get(topic_names.TOPICS_METADATA)
    topics = None if tally is None else _topics_from_json(tally.metadata.get("topics"))
    if topics is None:
        return None
    metadata = read_metadata(path)
    return _info(path, topics, metadata.get("config"), "metadata" if metadata else None, metadata, cut=False, checked=False)


def recording_info(path, check: bool = False) -> RecordingInfo:
    """``ulaop info``: :func:`summarize` where it can answer, else (or with ``check``)
    :func:`inspect`."""
    return (None if check else summarize(path)) or inspect(path)


_TOPIC_FIELDS = {f.name for f in fields(TopicInfo)}


def _topics_to_json(topics: dict[str, TopicInfo]) -> str:
    return json.dumps({name: asdict(t) for name, t in topics.items()})


def _topics_from_json(text) -> dict[str, TopicInfo] | None:
    """The stored tally, or None for anything that is not one (never trusted further)."""
    try:
        raw = json.loads(text)
    except (TypeError, ValueError):
        return None
    if not isinstance(raw, dict):
        return None
    out = {}
    for name, d in raw.items():
        if not (isinstance(d, dict) and set(d) == _TOPIC_FIELDS and d["topic"] == name):
            return None
        ints = [d[k] for k in ("messages", "bytes", "lost", "duplicated", "bad_frames")]
        times = [d["first_log_ns"], d["last_log_ns"]]
        if not (all(type(v) is int and v >= 0 for v in ints) and all(v is None or type(v) is int for v in times)):
            return None
        if not (isinstance(d["message_encoding"], str) and (d["kind"] is None or isinstance(d["kind"], str))):
            return None
        if not (isinstance(d["bad_reasons"], dict) and all(isinstance(k, str) and type(v) is int for k, v in d["bad_reasons"].items())):
            return None
        out[name] = TopicInfo(**d)
    return out


def _dig(tree, *keys):
    for key in keys:
        if not isinstance(tree, dict) or key not in tree:
            return None
        tree = tree[key]
    return tree


def _config_summary(config) -> str:
    sequence = _dig(config, "sequence") or {}
    angles = _dig(sequence, "angles_rad")
    prf = _dig(sequence, "prf_hz")
    fields = (
        ("session", _dig(config, "name")),
        ("volumes", _dig(config, "volumes")),
        ("n_tx", len(angles) if isinstance(angles, list) else None),
        ("n_samples", _dig(sequence, "n_samples")),
        ("prf", f"{prf:g} Hz" if isinstance(prf, (int, float)) else None),
    )
    return ", ".join(f"{name} {'?' if value is None else value}" for name, value in fields)


def _data_crc_text(info: RecordingInfo) -> str:
    if info.data_crc == DataCrc.OK:
        return f"ok (0x{info.data_crc_read:08x})"
    if info.data_crc == DataCrc.MISMATCH:
        return f"MISMATCH: stored 0x{info.data_crc_stored:08x}, read 0x{info.data_crc_read:08x}: bytes changed after the file was written"
    if info.data_crc == DataCrc.NOT_STORED:
        return "not stored (0 in the data end record: written by another program), not checked"
    return "no data end record found, not checked"


def format_info(info: RecordingInfo) -> str:
    """A readable multi-line report of :func:`inspect`'s result (``ulaop info``)."""
    lines = [
        f"recording: {info.path}",
        f"duration: {info.duration_s:.3f} s, {info.messages} messages, {info.bytes / 1e6:.1f} MB",
    ]
    if info.config is None:
        lines.append("config: none (no session metadata and no config frame)")
    else:
        version = f", software {info.software_version}" if info.software_version else ""
        lines.append(f"config: {_config_summary(info.config)} (from {info.config_source}{version})")
    width = max([len("topic")] + [len(t) for t in info.topics])
    lines.append(f"{'topic':<{width}}  {'kind':<7} {'messages':>8} {'lost':>6} {'bad':>5} {'MB':>10} {'MB/s':>8}")
    for t in info.topics.values():
        rate = "-" if t.rate_bytes_per_s is None else f"{t.rate_bytes_per_s / 1e6:.2f}"
        bad = t.bad_frames if info.checked else "-"
        lines.append(f"{t.topic:<{width}}  {t.kind or '-':<7} {t.messages:>8} {t.lost:>6} {bad:>5} {t.bytes / 1e6:>10.2f} {rate:>8}")
    if info.lost or info.duplicated or info.bad_frames:
        losses = [f"{t.topic}: {t.lost} lost" for t in info.topics.values() if t.lost]
        losses += [f"{t.topic}: {t.duplicated} duplicated" for t in info.topics.values() if t.duplicated]
        losses += [f"{t.topic}: {t.bad_frames} bad ({', '.join(f'{r} {n}' for r, n in sorted(t.bad_reasons.items()))})" for t in info.topics.values() if t.bad_frames]
        lines.append(f"losses: {info.lost} frames lost, {info.duplicated} duplicated, {info.bad_frames} bad; " + "; ".join(losses))
    else:
        lines.append("losses: none")
    if not info.checked:
        lines.append("frames: not read (the summary's tally); `ulaop info --check` reads every frame and checks its CRC and seq")
    if info.data_crc is not None:
        lines.append(f"data section CRC: {_data_crc_text(info)}")
    if info.cut:
        lines.append("cut: recording ends without a summary (crash or full disk); `ulaop repair` rewrites it")
    return "\n".join(lines)


# -- repair ----------------------------------------------------------------------------


def repair(src, dst, compression: str = "lz4", chunk_size: int = 4 * MiB) -> int:
    """Copy every readable record of a (cut) recording into a new, indexed one.

    Schemas, channels (with their metadata), messages (times and sequence numbers kept),
    metadata and attachments are copied in file order; the header's profile and library
    are kept. The copy is written to ``dst + ".partial"`` and renamed when complete, so a
    failed repair never leaves a file that looks whole.

    Returns
    -------
    The number of messages copied.

    Raises
    ------
    ValueError : ``dst`` is ``src``.
    RecordingError : ``src`` is unreadable, or corrupt before where it was cut.
    """
    check_writer_args(compression, chunk_size)
    src, dst = Path(src), Path(dst)
    if src.resolve() == dst.resolve() or (dst.exists() and src.exists() and os.path.samefile(src, dst)):
        raise ValueError(f"repair: destination {dst} is the source; write the repaired copy to another file")
    partial = dst.with_name(dst.name + ".partial")
    with _open(src) as f:
        header = _read_start(src, f)
        try:
            out = open_record_file(partial)
            try:
                writer = McapWriter(out, compression, chunk_size)
                writer.start(profile=header.profile, library=header.library)
                count = _copy_records(src, f, writer)
                writer.finish()
            finally:
                out.close()
        except BaseException:
            partial.unlink(missing_ok=True)
            raise
    os.replace(partial, dst)
    return count


def _copy_records(src, f: IO[bytes], writer: McapWriter) -> int:
    """Copy the readable records of ``f`` into ``writer``, renumbering ids; count messages."""
    schema_ids: dict[int, int] = {0: 0}  # schema id 0 means "no schema" in both files
    channel_ids: dict[int, int] = {}
    count = 0
    for record in _records(src, f):
        # Writers other than Python's repeat schemas and channels in every chunk.
        if isinstance(record, Schema) and record.id not in schema_ids:
            schema_ids[record.id] = writer.register_schema(record.name, record.encoding, record.data)
        elif isinstance(record, Channel) and record.id not in channel_ids:
            if record.schema_id not in schema_ids:
                raise RecordingError(f"{src}: channel {record.topic!r} has schema {record.schema_id}, never declared")
            channel_ids[record.id] = writer.register_channel(record.topic, record.message_encoding, schema_ids[record.schema_id], dict(record.metadata))
        elif isinstance(record, Message):
            if record.channel_id not in channel_ids:
                raise RecordingError(f"{src}: message on channel {record.channel_id}, never declared")
            channel_id = channel_ids[record.channel_id]
            writer.add_message(channel_id, record.log_time, record.data, record.publish_time, record.sequence)
            count += 1
        elif isinstance(record, Metadata):
            writer.add_metadata(record.name, dict(record.metadata))
        elif isinstance(record, Attachment):
            writer.add_attachment(record.create_time, record.log_time, record.name, record.media_type, record.data)
    return count
