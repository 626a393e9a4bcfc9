"""``ulaop replay``: a recording back onto its zenoh keys, so no consumer can tell it from live.

Frames are republished byte for byte on their recorded keys (``--session NEW`` moves them
to another session's keys, rewriting only the header's session name). The recorded config
is served by a queryable from the start, as the master's driver does live, so a
processing node that needs the config before it subscribes to the channel data has it
before the first block is sent.
"""

from __future__ import annotations

import threading
from pathlib import Path

from acquisition.network import open_session
from acquisition.node import Node
from acquisition.config import UNIT_NAMES
from recordings import frame, topics
from recordings.mcap_io import iter_frames
from recordings.replay import frame_messages, paced, renamed

SUBSCRIBER_WAIT_S = 10.0  # for a consumer's subscription to reach the new publisher


def run_replay(path: Path, rate: float | None, new_session: str | None = None, listen=(), connect=(), stop: threading.Event | None = None) -> int:
    stop = stop or threading.Event()
    recorded = next(_session_of(path))
    session = new_session or recorded
    with open_session(listen, connect) as z:
        node = Node(z, session, "replay")
        config_frames = [renamed(c, new_session) if new_session else c for c in _recorded_config(path, recorded)]
        queryable = z.declare_queryable(topics.config(session), lambda q: [q.reply(q.key_expr, c) for c in config_frames[:1]])
        # Consumers of the session (a recorder, a processing node) take the channel data:
        # until one subscribes to it, what is sent reaches nobody.
        for unit in UNIT_NAMES:
            node.wait_for_subscribers(topics.rf(session, unit), SUBSCRIBER_WAIT_S)
        node.state = "replaying"
        sent = 0
        try:
            for m in paced(frame_messages(iter_frames(path)), rate):
                if stop.is_set():
                    break
                key, data = m.topic, m.data
                if new_session:
                    key, data = topics.with_session(key, new_session), renamed(data, new_session)
                node.put(key, data)
                sent += 1
                node.counters["frames"] = sent
                node.publish_status()
            node.state = "stopped" if not stop.is_set() else "interrupted"
        finally:
            queryable.undeclare()
            node.close()
    print(f"{path}: {sent} frames replayed on session {session!r}")
    return 0


def _recorded_config(path: Path, session: str) -> list[bytes]:
    """The session's config frame, if it was recorded (it comes before the channel data)."""
    data_prefix = topics.rf(session, "")
    for m in frame_messages(iter_frames(path)):
        if m.topic == topics.config(session):
            return [m.data]
        if m.topic.startswith(data_prefix):
            return []
    return []


def _session_of(path: Path):
    """The recorded session name (from the first frame topic)."""
    for m in frame_messages(iter_frames(path)):
        s = topics.session_of(m.topic)
        if s:
            yield s
            return
    raise frame.FrameError(f"{path}: holds no ulaop frames", "header")
