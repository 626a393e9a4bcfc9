"""``ulaop record``: every frame of a session into MCAP (SPEC section 6).

Receiving and writing are decoupled by a bounded queue (by count and by bytes): when the
disk cannot keep up the queue fills, the zenoh subscriber's FIFO fills behind it, and the
publishers' BLOCK congestion control slows the sources. Nothing is dropped and memory
stays bounded; the backlog shows in ``status`` and a warning ``event`` says when the
recorder falls behind. Frames that fail validation are counted, reported and not written.
"""

from __future__ import annotations

import json
import queue
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

import zenoh

from acquisition.node import Node, query_config
from recordings import frame, topics
from recordings.mcap_io import FrameWriter
from recordings.viz import write_views

ZENOH_FIFO = 64  # samples queued inside zenoh before it pushes back on the publishers
QUEUE_BYTES = 512 * 2**20  # the writer's queue holds at most this much
BEHIND_WARNING = 0.75  # an event when the queue is this full


def software_version() -> str:
    try:
        return version("ulaop-stream")
    except PackageNotFoundError:  # running from a source tree
        return "0+unknown"


@dataclass
class RecorderStats:
    frames: Counter = field(default_factory=Counter)  # per topic
    bad_frames: Counter = field(default_factory=Counter)  # per reason
    bytes: int = 0
    max_backlog_bytes: int = 0


class _ByteBoundedQueue:
    """A FIFO bounded by the bytes it holds; put blocks when full (back-pressure)."""

    def __init__(self, max_bytes: int):
        self.max_bytes = max_bytes
        self.bytes = 0
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._cv = threading.Condition()

    def put(self, item, size: int) -> None:
        with self._cv:
            while self.bytes + size > self.max_bytes and self.bytes > 0:
                self._cv.wait()
            self.bytes += size
        self._q.put((item, size))

    def get(self, timeout: float):
        item, size = self._q.get(timeout=timeout)
        with self._cv:
            self.bytes -= size
            self._cv.notify_all()
        return item

    def qsize(self) -> int:
        return self._q.qsize()


class Recorder:
    """Subscribes to ``ulaop/<s>/**`` and writes MCAP until :meth:`stop`."""

    def __init__(self, z: zenoh.Session, session_name: str, out: Path, compression: str = "lz4", node_name: str = "recorder"):
        self.node = Node(z, session_name, node_name)
        self.session_name = session_name
        self.out = out
        self.stats = RecorderStats()
        self.writer = FrameWriter(out, compression=compression, software_version=software_version())
        self._queue = _ByteBoundedQueue(QUEUE_BYTES)
        self._stop = threading.Event()
        self._warned = False
        self._config_written = False
        self._config_seqs: set[int] = set()
        self._next_seq: dict[tuple, int] = {}
        # Remote origin only: with a local subscriber on its own keys, the recorder's own
        # status put would wait on its own full FIFO, which it cannot drain (deadlock).
        self._sub = z.declare_subscriber(topics.everything(session_name), zenoh.handlers.FifoChannel(ZENOH_FIFO), allowed_origin=zenoh.Locality.REMOTE)
        self._samples = self._sub.handler  # received on apart from the subscriber, which stop() undeclares
        self._rx = threading.Thread(target=self._receive, name="recorder-rx", daemon=True)
        self._wx = threading.Thread(target=self._write, name="recorder-writer", daemon=True)
        self._rx.start()
        self._wx.start()
        self._fetch_config(z)
        self.node.state = "recording"

    # -- receive: zenoh -> queue
    def _receive(self) -> None:
        while True:
            try:
                sample = self._samples.recv()  # blocks; raises once the subscriber is undeclared
            except zenoh.ZError:
                return
            data = sample.payload.to_bytes()  # the one copy: zenoh offers no zero-copy receive
            self._queue.put((str(sample.key_expr), time.time_ns(), data), len(data))

    # -- write: queue -> MCAP
    def _write(self) -> None:
        while True:
            try:
                key, log_time, data = self._queue.get(timeout=0.05)
            except queue.Empty:
                if self._stop.is_set() and self._queue.qsize() == 0:
                    return
                self._report()
                continue
            self._record(key, log_time, data)
            self._report()

    def _record(self, key: str, log_time: int, data: bytes) -> None:
        try:
            f = frame.decode(data)
        except frame.FrameError as exc:
            self.stats.bad_frames[exc.reason] += 1
            self.node.counters[f"bad_frames_{exc.reason}"] += 1
            self._event("warning", "bad_frame", f"{key}: {exc}")
            return
        if f.kind == "config":
            # the same frame may come twice: published, and answered to our query
            if f.seq in self._config_seqs:
                return
            self._config_seqs.add(f.seq)
        self.writer.write_frame(key, data, log_time, int(f.header["stamp_ns"]))
        seq = int(f.header["seq"])
        stream = (key, f.header.get("node")) if f.kind == "event" else (key, None)  # events: one seq per node
        expected = self._next_seq.get(stream, 0)
        if seq > expected:
            self.node.counters["lost"] += seq - expected  # a gap in seq is a loss (SPEC section 4)
            self._event("warning", "frames_lost", f"{key}: {seq - expected} frame(s) missing before seq {seq}")
        self._next_seq[stream] = max(expected, seq + 1)
        self.node.counters[f"written_seq:{key}"] = seq  # publishers wait on it before they leave
        self.stats.frames[key] += 1
        self.stats.bytes += len(data)
        if f.kind == "config" and not self._config_written:
            self.writer.set_session(json.dumps(f.header["config"]))
            self._config_written = True
        write_views(self.writer, f, log_time)

    def _event(self, level: str, code: str, message: str) -> None:
        """Publish an event and record it: the subscription hears only remote nodes."""
        self._record(topics.event(self.session_name), time.time_ns(), self.node.event(level, code, message))

    def _report(self) -> None:
        backlog = self._queue.bytes
        self.stats.max_backlog_bytes = max(self.stats.max_backlog_bytes, backlog)
        n = self.node.counters
        n["frames"] = sum(self.stats.frames.values())
        n["bytes"] = self.stats.bytes
        n["backlog_frames"] = self._queue.qsize()
        n["backlog_bytes"] = backlog
        n["max_backlog_bytes"] = self.stats.max_backlog_bytes
        if backlog > BEHIND_WARNING * QUEUE_BYTES and not self._warned:
            self._warned = True
            self._event("warning", "recorder_behind", f"{self.out}: the disk is not keeping up, {backlog / 2**20:.0f} MiB queued; the sources are being slowed")
        elif backlog < 0.25 * QUEUE_BYTES:
            self._warned = False
        self.node.publish_status()

    def _fetch_config(self, z: zenoh.Session) -> None:
        """A late joiner asks the master's driver for the config it missed."""
        data = query_config(z, self.session_name, 1.0)
        if data is not None:
            self._queue.put((topics.config(self.session_name), time.time_ns(), data), len(data))

    def counts(self) -> dict[str, int]:
        return dict(self.stats.frames)

    def stop(self) -> None:
        """Drain what was received, close the file (a valid, indexed MCAP)."""
        self._sub.undeclare()
        self._rx.join()
        self._stop.set()
        self._wx.join()
        self.writer.close()
        self.node.state = "closed"
        self.node.close()
