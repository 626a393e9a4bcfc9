"""``ulaop replay``: a recording back onto its zenoh keys, so no consumer can tell it from live.

Frames are republished byte for byte on their recorded keys (``--session NEW`` moves them
to another session's keys, rewriting only the header's session name; ``--raw`` leaves out
all but what the acquisition made, for reprocessing). The recorded config
is served by a queryable from the start, as the master's driver does live, so a
processing node that needs the config before it subscribes to the channel data has it
before the first block is sent. At the end the replay, like a driver, stays until every
recorder and processing node holds the last frame it sent (frames travel in this
process's shared memory, which dies with it), or a bounded time.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

from acquisition.config import UNIT_NAMES
from acquisition.runtime.errors import RunFailure
from acquisition.runtime.network import open_session
from acquisition.runtime.node import Node, live_nodes
from acquisition.runtime.signals import Stop
from acquisition.runtime.status import ReplayCounters
from acquisition.runtime.vocabulary import NodeState
from recordings import frame, topics
from recordings.mcap_io import iter_frames
from recordings.replay import acquired, frame_messages, paced, renamed

NO_CONSUMER_LINGER_S = 2.0  # with no recorder or processing node alive, how long the last frames stay offered
DELIVERY_TIMEOUT_S = 120.0
SUBSCRIBER_WAIT_S = 30.0  # for a consumer to come up and its subscription to reach the new publisher (a node starting on a loaded host takes seconds)


def run_replay(path: Path, rate: float | None, new_session: str | None = None, listen=(), connect=(), stop: Stop | None = None, security=None, raw: bool = False) -> int:
    """Replay ``path``; ``raw``: only what the acquisition made (``recordings.replay.acquired``)."""
    stop = stop or Stop()
    recorded, config, run = _session_config_and_run(path)
    session = new_session or recorded
    if config is not None and new_session:
        config = renamed(config, new_session)
    with open_session(listen, connect, security) as z:
        node = Node(z, session, "replay", run, ReplayCounters())  # the recorded run: its frames carry it
        asked = threading.Event()

        def answer(query) -> None:
            asked.set()
            if config is not None:
                query.reply(query.key_expr, config)

        queryable = z.declare_queryable(topics.config(session), answer)
        _wait_for_consumers(node, session, asked)
        node.state = NodeState.REPLAYING
        sent = 0
        last: dict[str, int] = {}  # the last seq sent of each data key, to wait for
        messages = frame_messages(iter_frames(path))
        try:
            for m in paced(acquired(messages) if raw else messages, rate):
                if stop.is_set():
                    break
                key, data = m.topic, m.data
                if new_session:
                    key, data = topics.with_session(key, new_session), renamed(data, new_session)
                node.put(key, data)
                sent += 1
                if _waited_for(key, session):
                    try:
                        last[key] = frame.peek_header(data)["seq"]
                    except frame.FrameError:
                        pass  # replayed as recorded; its consumers reject it
                node.counters.frames = sent
                node.publish_status()
            # Large frames live in this process's shared memory until the consumers take them.
            failed = node.wait_delivered(last, stop, NO_CONSUMER_LINGER_S, DELIVERY_TIMEOUT_S)
            node.state = NodeState.STOPPED if not stop.is_set() else NodeState.INTERRUPTED
            if stop.signal is not None:
                node.interrupted(stop.signal, f"{sent} frames of {path} replayed")
        finally:
            queryable.undeclare()
            node.close()
    print(f"{path}: {sent} frames replayed on session {session!r}")
    if failed:
        raise RunFailure(f"{path}: replayed, but {', '.join(failed)} failed taking it (its error event says why)")
    return 0


def _waited_for(key: str, session: str) -> bool:
    """Data keys whose delivery the replay waits for; status and events are per node
    (their seq is not one stream per key)."""
    return not (key.startswith(topics.status(session, "")) or key == topics.event(session))


def _wait_for_consumers(node: Node, session: str, asked: threading.Event) -> None:
    """Until a consumer's subscription has reached us, what is sent reaches nobody: wait
    (bounded) for a subscriber of any of the session's keys, or for a config query. A
    processing node subscribes to the channel data only once it has the config (it holds
    its liveliness token while it asks for it): with one about, wait for that too, whoever
    else (a viewer, a recorder) came first. Its status "running" says so; with no recorder
    about (which waits for one first), a subscription to the rf keys does too, since a
    recorder's is the only other one."""
    keys = [topics.config(session), *(topics.rf(session, u) for u in UNIT_NAMES), topics.volume(session, "bmode"), topics.motion(session), topics.loc(session), topics.event(session)]
    running = threading.Event()

    def on_status(sample) -> None:
        try:
            h = frame.decode(sample.payload.to_bytes()).header
        except frame.FrameError:
            return
        if str(h.get("node")).startswith("processing") and h.get("state") == NodeState.RUNNING and node.accepts(h):
            running.set()

    sub = node.z.declare_subscriber(topics.status(session, "*"), on_status)
    try:
        deadline = time.monotonic() + SUBSCRIBER_WAIT_S
        while time.monotonic() < deadline and not asked.is_set():
            if any(node.wait_for_subscribers(k, 0.0) for k in keys):
                break
            time.sleep(0.01)
        about = _nodes_about(node, session)
        if any(n.startswith("processing") for n in about):
            rf_is_processing = not any(n.startswith("recorder") for n in about)
            rf_keys = [topics.rf(session, u) for u in UNIT_NAMES]
            end = deadline + SUBSCRIBER_WAIT_S
            while time.monotonic() < end and not running.wait(0.01):
                if rf_is_processing and all(node.wait_for_subscribers(k, 0.0) for k in rf_keys):
                    break
    finally:
        sub.undeclare()


def _nodes_about(node: Node, session: str) -> set[str]:
    """The nodes of this run (or not bound to one yet: a processing node waiting for its
    config) whose liveliness token is on the session."""
    return {name for name, run in live_nodes(node.z, session) if run in (None, node.run)}


def _session_config_and_run(path: Path) -> tuple[str, bytes | None, str | None]:
    """The recorded session name (from the first frame topic), its config frame if it was
    recorded (it comes before the channel data), and the run its frames carry."""
    session = run = None
    for m in frame_messages(iter_frames(path)):
        session = session or topics.session_of(m.topic)
        if session is None:
            continue
        if run is None:
            try:
                run = frame.peek_header(m.data).get("run")
            except frame.FrameError:
                pass  # a bad frame is replayed as it was recorded; the run comes from another
        if m.topic == topics.config(session):
            return session, m.data, run if isinstance(run, str) else None
        if m.topic.startswith(topics.rf(session, "")):
            break
    if session is None:
        raise frame.FrameError(f"{path}: holds no ulaop frames", "header")
    return session, None, run if isinstance(run, str) else None
