"""``ulaop replay``: a recording back onto its zenoh keys, so no consumer can tell it from live.

Frames are republished byte for byte on their recorded keys (``--session NEW`` moves them
to another session's keys, rewriting only the header's session name). The recorded config
is served by a queryable from the start, as the master's driver does live, so a
processing node that needs the config before it subscribes to the channel data has it
before the first block is sent.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

from acquisition.network import open_session
from acquisition.node import Node
from acquisition.config import UNIT_NAMES
from recordings import frame, topics
from recordings.mcap_io import iter_frames
from recordings.replay import frame_messages, paced, renamed

SUBSCRIBER_WAIT_S = 30.0  # for a consumer to come up and its subscription to reach the new publisher (a node starting on a loaded host takes seconds)


def run_replay(path: Path, rate: float | None, new_session: str | None = None, listen=(), connect=(), stop: threading.Event | None = None, security=None) -> int:
    stop = stop or threading.Event()
    recorded, config = _session_and_config(path)
    session = new_session or recorded
    if config is not None and new_session:
        config = renamed(config, new_session)
    with open_session(listen, connect, security) as z:
        node = Node(z, session, "replay")
        asked = threading.Event()

        def answer(query) -> None:
            asked.set()
            if config is not None:
                query.reply(query.key_expr, config)

        queryable = z.declare_queryable(topics.config(session), answer)
        _wait_for_consumers(node, session, asked)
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


def _wait_for_consumers(node: Node, session: str, asked: threading.Event) -> None:
    """Until a consumer's subscription has reached us, what is sent reaches nobody: wait
    (bounded) for a subscriber of any of the session's keys, or for a config query. One
    that asked for the config first (a processing node) subscribes to the channel data
    next: then wait for that too."""
    keys = [topics.config(session), *(topics.rf(session, u) for u in UNIT_NAMES), topics.volume(session, "bmode"), topics.motion(session), topics.loc(session), topics.event(session)]
    deadline = time.monotonic() + SUBSCRIBER_WAIT_S
    while time.monotonic() < deadline and not asked.is_set():
        if any(node.wait_for_subscribers(k, 0.0) for k in keys):
            return
        time.sleep(0.01)
    if asked.is_set():
        for unit in UNIT_NAMES:
            node.wait_for_subscribers(topics.rf(session, unit), max(0.0, deadline + SUBSCRIBER_WAIT_S - time.monotonic()))


def _session_and_config(path: Path) -> tuple[str, bytes | None]:
    """The recorded session name (from the first frame topic) and its config frame, if it
    was recorded (it comes before the channel data)."""
    session = None
    for m in frame_messages(iter_frames(path)):
        session = session or topics.session_of(m.topic)
        if session is None:
            continue
        if m.topic == topics.config(session):
            return session, m.data
        if m.topic.startswith(topics.rf(session, "")):
            return session, None
    if session is None:
        raise frame.FrameError(f"{path}: holds no ulaop frames", "header")
    return session, None
