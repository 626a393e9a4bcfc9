"""Replaying a recording: its frames in order, with the recorded timing scaled by a rate.

Transport-free: the caller publishes what this yields (``acquisition/nodes/replay_node.py`` puts
it on zenoh), so replay timing is testable without a network.
"""

from __future__ import annotations

import time
from collections.abc import Iterable, Iterator

from recordings import frame, topics
from recordings.mcap_io import RecordedFrame


def frame_messages(messages: Iterable[RecordedFrame]) -> Iterator[RecordedFrame]:
    """Only the session's frames: the ``/viz`` topics are derived data, made anew downstream."""
    return (m for m in messages if m.message_encoding == topics.FRAME_ENCODING)


def acquired(messages: Iterable[RecordedFrame]) -> Iterator[RecordedFrame]:
    """Only the config, channel data and simulator truth: for reprocessing, where the
    recorded volumes, motion, localizations, status and events would mix with the new
    processing node's own on the same keys."""
    return (m for m in messages if topics.is_acquired(m.topic))


def paced(messages: Iterable[RecordedFrame], rate: float | None, clock=time.monotonic, sleep=time.sleep) -> Iterator[RecordedFrame]:
    """Yield each message when it is due: at its log time's offset from the first, divided
    by ``rate`` (2.0 = twice as fast). ``rate=None`` yields as fast as the consumer takes
    them (a BLOCK publisher then paces the replay by its slowest subscriber)."""
    start_log = start_wall = None
    for m in messages:
        if rate is not None:
            if start_log is None:
                start_log, start_wall = m.log_time_ns, clock()
            due = start_wall + (m.log_time_ns - start_log) / 1e9 / rate
            delay = due - clock()
            if delay > 0:
                sleep(delay)
        yield m


def renamed(data: bytes, new_session: str) -> bytes:
    """The frame under another session name (header rewritten, payload bytes unchanged)."""
    f = frame.decode(data)
    header = {k: v for k, v in f.header.items() if k not in ("dtype", "shape")}
    header["session"] = new_session
    return frame.encode(header, f.payload)
