"""``ulaop record``: every frame of a session into MCAP (SPEC section 6).

Receiving and writing are decoupled by a queue bounded by bytes: when the disk cannot
keep up the queue fills, zenoh's callback blocks on it, and the publishers' BLOCK
congestion control slows the sources. Nothing is dropped and memory stays bounded; the
backlog shows in ``status`` and a warning ``event`` says when the recorder falls behind.

Each sample is copied out of zenoh in its callback, never held in a zenoh FIFO: a large
frame arrives in its publisher's shared-memory pool (``acquisition.runtime.network.SharedMemory``),
and a buffer held here is one the publisher cannot reuse, so the copy frees it at once.

What reaches the file, and what does not:

- A frame the codec rejects is counted and reported (``bad_frame``, throttled), not written.
- A frame that passes the codec is written verbatim, whatever its fields say: it is a
  frame of the session. What the recorder derives from it (the session metadata of a
  config frame, the ``/viz`` views) is skipped when the frame is wrong for that use,
  counted per reason and reported (``bad_frame`` / ``view_error``, throttled).
- A frame of another run (SPEC section 4, ``run``) is counted and ignored.
- The chunk in progress is closed every ``flush_interval_s`` (and synced to the disk), so
  a killed recorder or a power cut loses at most about that much. A frame counts as held
  (``held_seq``, SPEC section 9.4) once that sync is done: its publisher leaves only when
  the frame is on the disk, and a write error found by the sync still reaches it.
- A write error (disk full, file-size limit, I/O error, read-only file system), or free
  space down to what closing the file needs, ends the recording: the file is closed (a
  valid indexed file where the space allows, else a cut file ending on its last complete
  record), ``recording_failed`` is published, and the node exits 1.
"""

from __future__ import annotations

import errno
import json
import logging
import queue
import signal
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from acquisition.config import ConfigError, SessionConfig
from acquisition.runtime.network import received_bytes
from acquisition.runtime.node import Node, query_config
from acquisition.runtime.status import RecorderCounters
from acquisition.runtime.version import software_version
from acquisition.runtime.vocabulary import EventCode, NodeState
from recordings import frame, topics
from recordings.mcap_io import FrameWriter
from recordings.storage import DiskSignal, DiskWatch
from recordings.viz import write_views
from recordings.vocabulary import FrameKind

log = logging.getLogger(__name__)

QUEUE_BYTES = 512 * 2**20  # the writer's queue holds at most this much
BEHIND_WARNING = 0.75  # an event when the queue is this full
FLUSH_INTERVAL_S = 1.0


@dataclass
class RecorderStats:
    frames: Counter = field(default_factory=Counter)  # per topic
    bytes: int = 0
    max_backlog_bytes: int = 0
    last_seq: dict[str, int] = field(default_factory=dict)  # per topic, the highest written


class _ByteBoundedQueue:
    """A FIFO bounded by the bytes it holds; put blocks when full (back-pressure). Once
    closed, put discards at once: a recorder that stopped writing must never hold the
    publishers back."""

    def __init__(self, max_bytes: int):
        self.max_bytes = max_bytes
        self.bytes = 0
        self.closed = False
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._cv = threading.Condition()

    def put(self, item, size: int) -> None:
        with self._cv:
            while self.bytes + size > self.max_bytes and self.bytes > 0 and not self.closed:
                self._cv.wait()
            if self.closed:
                return
            self.bytes += size
        self._q.put((item, size))

    def get(self, timeout: float):
        item, size = self._q.get(timeout=timeout)
        with self._cv:
            self.bytes -= size
            self._cv.notify_all()
        return item

    def close(self) -> None:
        with self._cv:
            self.closed = True
            self._cv.notify_all()

    def qsize(self) -> int:
        return self._q.qsize()


def _checked(data: bytes) -> frame.Frame | frame.FrameError:
    """The frame the codec makes of ``data``, or why it rejects it."""
    try:
        return frame.decode(data)
    except frame.FrameError as exc:
        return exc


def _describe_os_error(exc: OSError) -> str:
    name = errno.errorcode.get(exc.errno, "") if exc.errno else ""
    return f"{exc.strerror or exc}" + (f" ({name})" if name else "")


class Recorder:
    """Subscribes to ``ulaop/<s>/**`` and writes MCAP until :meth:`stop` or a failure
    (:attr:`node`'s ``failed``, with the reason in its ``failure``)."""

    def __init__(
        self,
        z: zenoh.Session,
        session_name: str,
        out: Path,
        compression: str = "lz4",
        node_name: str = "recorder",
        run: str | None = None,
        flush_interval_s: float = FLUSH_INTERVAL_S,
        disk: DiskWatch | None = None,
    ):
        self._own: deque[bytes] = deque()  # this node's own events, recorded by the writer
        self.node = Node(z, session_name, node_name, run, RecorderCounters())
        self.node.on_own_event = self._own.append
        self.session_name = session_name
        self.out = out
        self.flush_interval_s = flush_interval_s
        self.stats = RecorderStats()
        self.writer = FrameWriter(out, compression=compression, software_version=software_version())
        self._disk = disk or DiskWatch(out)
        self._queue = _ByteBoundedQueue(QUEUE_BYTES)
        self._write_lock = threading.Lock()
        self._stop = threading.Event()
        self._warned = False
        self._config_written = False
        self._config_seqs: set[int] = set()
        self._next_seq: dict[tuple, int] = {}
        self._unflushed = 0  # messages since the last flush
        self._syncing: deque[tuple[int, dict[str, int]]] = deque()  # (sync number, last seq per key it makes durable)
        self._flushed_at = time.monotonic()
        # Remote origin only: with a local subscriber on its own keys, the recorder's own
        # status put would wait in its own callback on its own full queue (deadlock).
        self._rx_lock = threading.Lock()  # held by the callback: stop() waits for one in flight
        self._subscribed = True
        self._sub = z.declare_subscriber(topics.everything(session_name), self._receive, allowed_origin=zenoh.Locality.REMOTE)
        self._wx = self.node.thread(self._write, "recorder-writer")
        self._fetch_config(z)
        self.node.state = NodeState.RECORDING
        log.info("%s: recording session %s to %s (%s)", node_name, session_name, out, compression)

    @property
    def failed(self) -> threading.Event:
        return self.node.failed

    # -- receive: zenoh -> queue, in zenoh's thread (see the module docstring for why)
    def _receive(self, sample: zenoh.Sample) -> None:
        with self._rx_lock:
            if not self._subscribed:
                return
            try:
                data = received_bytes(sample.payload)  # out of shared memory at once; the one copy
                # checked here, while the bytes are in the cache and this thread would only
                # wait on the queue, not later by the writer (the CRC releases the GIL)
                self._queue.put((str(sample.key_expr), time.time_ns(), data, _checked(data)), len(data))
            except BaseException as exc:  # noqa: BLE001 - zenoh would only log it
                self.node.fail(EventCode.NODE_ERROR, f"{self.node.name}: receiving failed: {type(exc).__name__}: {exc}")

    # -- write: queue -> MCAP
    def _write(self) -> None:
        while True:
            try:
                item = self._queue.get(timeout=0.05)
            except queue.Empty:
                item = None
                if self._stop.is_set() and self._queue.qsize() == 0 and not self._own:
                    return
            if self.writer.closed:  # failed: what is still queued is dropped, the publishers go on
                self._own.clear()
                if self._stop.is_set() and self._queue.qsize() == 0:
                    return
                continue
            if item is not None:
                self.take(*item)
            else:
                with self._write_lock:
                    self._housekeeping()

    def take(self, key: str, log_time: int, data: bytes, checked: frame.Frame | frame.FrameError | None = None) -> None:
        """Record one frame (and this node's own events raised meanwhile); a storage
        fault ends the recording. The writer thread's path, safe from any thread.
        ``checked``: what :func:`_checked` made of ``data``, if that was done already."""
        with self._write_lock:
            self._guarded(self._take, key, log_time, data, checked)
            self._housekeeping()

    def _housekeeping(self) -> None:
        """This node's own events into the file, the periodic work (which may raise more)."""
        self._record_own()
        self._guarded(self._tick)
        self._record_own()

    def _record_own(self) -> None:
        while self._own and not self.writer.closed:
            self._guarded(self._take, topics.event(self.session_name), time.time_ns(), self._own.popleft())

    def _guarded(self, step, *args) -> None:
        if self.writer.closed:
            return
        try:
            step(*args)
        except OSError as exc:
            self._end(_describe_os_error(exc))

    def _take(self, key: str, log_time: int, data: bytes, checked: frame.Frame | frame.FrameError | None = None) -> None:
        """One frame: checked by the codec, written verbatim, then what derives from it."""
        f = _checked(data) if checked is None else checked
        if isinstance(f, frame.FrameError):
            self.node.counters.bad_frames[f.reason] += 1
            self.node.report(EventCode.BAD_FRAME, f.reason, f"{key}: {f}")
            return
        if not self.node.accepts(f.header):
            return
        if f.kind == FrameKind.CONFIG:
            # the same frame may come twice: published, and answered to our query
            if f.seq in self._config_seqs:
                return
            self._config_seqs.add(f.seq)
        self.writer.write_frame(key, data, log_time, f.header["stamp_ns"], f.header, f.crc32)
        self._unflushed += 1
        self._account(key, f, len(data))
        if f.kind == FrameKind.CONFIG and not self._config_written:
            self._session_metadata(key, f)
        try:
            write_views(self.writer, f, log_time)
        except OSError:
            raise
        except Exception as exc:  # a frame whose fields do not make a view: recorded, not shown
            self.node.counters.view_errors[f.kind] += 1
            self.node.report(EventCode.VIEW_ERROR, f.kind, f"{key} seq {f.seq}: no /viz view ({type(exc).__name__}: {exc})")

    def _account(self, key: str, f: frame.Frame, size: int) -> None:
        seq = f.seq
        node = f.header.get("node")
        stream = (key, node if isinstance(node, str) else None) if f.kind == FrameKind.EVENT else (key, None)  # events: one seq per node
        expected = self._next_seq.get(stream, 0)
        if seq > expected:
            self.node.counters.lost += seq - expected  # a gap in seq is a loss (SPEC section 4)
            self.node.report(EventCode.FRAMES_LOST, key, f"{key}: {seq - expected} frame(s) missing before seq {seq}")
        elif seq < expected:  # a publisher's seq only grows: this frame is repeated or out of place
            self.node.counters.out_of_order += 1
            self.node.report(EventCode.FRAMES_OUT_OF_ORDER, key, f"{key}: seq {seq} after seq {expected - 1}")
        self._next_seq[stream] = max(expected, seq + 1)
        self.stats.last_seq[key] = self._next_seq[stream] - 1
        self.stats.frames[key] += 1
        self.stats.bytes += size

    def _session_metadata(self, key: str, f: frame.Frame) -> None:
        """The first valid config frame becomes the file's session record (and, for a
        recorder started without a run, its run). One that is not a session config is
        recorded as a frame but describes nothing."""
        try:
            SessionConfig.from_dict(f.header["config"], source=f"{key} seq {f.seq}")
        except ConfigError as exc:
            self.node.counters.bad_frames[FrameKind.CONFIG] += 1
            self.node.report(EventCode.BAD_FRAME, FrameKind.CONFIG, f"{key} seq {f.seq}: not a session config, no session metadata from it ({exc})")
            return
        self.writer.set_session(json.dumps(f.header["config"]))
        self._config_written = True
        run = f.header.get("run")
        if isinstance(run, str):
            self.node.bind_run(run)

    def _tick(self) -> None:
        """After every frame and when idle: close the chunk when it is due, watch the disk,
        publish the status."""
        now = time.monotonic()
        self.writer.check()  # a failed background write or sync ends the recording even when no frame comes
        if self._unflushed and now - self._flushed_at >= self.flush_interval_s:
            ticket = self.writer.flush(sync=True, background=True)  # the writer goes on meanwhile
            self._syncing.append((ticket, dict(self.stats.last_seq)))
            log.debug("%s: chunk of %d messages flushed, queue %.1f MiB", self.node.name, self._unflushed, self._queue.bytes / 2**20)
            self._unflushed = 0
            self._flushed_at = now
        elif not self._unflushed:
            self._flushed_at = now
        while self._syncing and self._syncing[0][0] <= self.writer.synced:
            self._hold(self._syncing.popleft()[1])
        disk = self._disk.update(self.writer.bytes_written, now)
        if disk is DiskSignal.LOW:
            self.node.event(EventCode.DISK_LOW, self._disk.describe())
        elif disk is DiskSignal.STOP:
            self._end(f"the disk is nearly full ({self._disk.describe()})")
            return
        self._report()

    def _hold(self, last_seq: dict[str, int]) -> None:
        """These frames are on the disk: their publishers may leave (SPEC section 9.4)."""
        held = self.node.counters.held_seq
        for key, seq in last_seq.items():
            held[key] = seq  # set, not Counter.update's sum

    def _end(self, reason: str) -> None:
        """Storage fault: stop taking frames, close what was written, fail loudly."""
        self._queue.close()
        self._unsubscribe()
        cut = "is cut at its last complete chunk (ulaop info and ulaop repair read it)"
        if self.writer.closed:  # closing it was what failed
            kept = f"the file could not be finished and {cut}"
        else:
            try:
                self.writer.close()
                kept = "the file is closed and indexed"
            except OSError as exc:
                kept = f"the file could not be finished ({_describe_os_error(exc)}) and {cut}"
        n = sum(self.stats.frames.values())
        self.node.fail(
            EventCode.RECORDING_FAILED,
            f"{self.out}: recording stopped: {reason}; {n} frames written, {kept}",
            file=str(self.out),
            reason=reason,
            frames=n,
            last_seq=dict(self.stats.last_seq),
        )

    def _report(self) -> None:
        backlog = self._queue.bytes
        self.stats.max_backlog_bytes = max(self.stats.max_backlog_bytes, backlog)
        n = self.node.counters
        n.frames = sum(self.stats.frames.values())
        n.bytes = self.stats.bytes
        n.backlog_frames = self._queue.qsize()
        n.backlog_bytes = backlog
        n.max_backlog_bytes = self.stats.max_backlog_bytes
        if backlog > BEHIND_WARNING * QUEUE_BYTES and not self._warned:
            self._warned = True
            self.node.event(EventCode.RECORDER_BEHIND, f"{self.out}: the disk is not keeping up, {backlog / 2**20:.0f} MiB queued; the sources are being slowed")
        elif backlog < 0.25 * QUEUE_BYTES:
            self._warned = False
        self.node.publish_status()

    def _fetch_config(self, z: zenoh.Session) -> None:
        """A late joiner asks the master's driver for the config it missed."""
        data = query_config(z, self.session_name, 1.0)
        if data is not None:
            self._queue.put((topics.config(self.session_name), time.time_ns(), data, None), len(data))

    def _unsubscribe(self) -> None:
        if self._subscribed:
            self._subscribed = False
            self._sub.undeclare()

    def counts(self) -> dict[str, int]:
        return dict(self.stats.frames)

    def stop(self, interrupted_by: signal.Signals | None = None) -> None:
        """Drain what was received, close the file (a valid, indexed MCAP); with
        ``interrupted_by``, the signal that ended the recording, in an event in the file."""
        if interrupted_by is not None:
            self.node.interrupted(interrupted_by, f"the recording {self.out} is closed")
        self._unsubscribe()
        with self._rx_lock:  # a callback still in flight has queued its frame
            pass
        self._stop.set()
        self._wx.join()
        self.node.flush_reports(everything=True)  # the counts held back, into the file too
        with self._write_lock:
            self._record_own()
            self._guarded(self.writer.close)
        if not self.failed.is_set():
            self._hold(self.stats.last_seq)
            self.node.state = NodeState.CLOSED
        self.node.on_own_event = None
        self.node.close()
