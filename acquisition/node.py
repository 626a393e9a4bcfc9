"""What every ulaop zenoh node shares: publishers, counters, status, events, liveliness.

A node publishes frames (SPEC section 4) with reliable delivery and
``CongestionControl.BLOCK`` (raw data is never dropped silently: a slow consumer slows
the publisher), its ``status`` about once a second, and an ``event`` for anything
abnormal; it holds a liveliness token while it runs.
"""

from __future__ import annotations

import threading
import time
from collections import Counter

import zenoh

from acquisition.messages import Sequencer, common_header
from recordings import frame, topics

STATUS_PERIOD_S = 1.0


def _matching(pub: zenoh.Publisher) -> bool:
    status = pub.matching_status
    return bool(getattr(status, "matching", status))  # a MatchingStatus, or a bool in some releases


def query_config(z: zenoh.Session, session_name: str, timeout_s: float) -> bytes | None:
    """The session's config frame from its queryable (the master's driver, or a replay),
    or None if nobody answers within ``timeout_s``."""
    for reply in z.get(topics.config(session_name), timeout=timeout_s):
        if reply.ok is not None:
            return reply.ok.payload.to_bytes()
    return None


class Node:
    def __init__(self, session: zenoh.Session, session_name: str, node_name: str):
        self.z = session
        self.session_name = session_name
        self.name = node_name
        self.seq = Sequencer()
        self.counters: Counter[str] = Counter()
        self.rates: dict[str, float] = {}
        self.state = "starting"
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._lock = threading.Lock()
        self._event_lock = threading.Lock()
        self._last_status = 0.0
        self._token = session.liveliness().declare_token(topics.alive(session_name, node_name))

    def publisher(self, key: str) -> zenoh.Publisher:
        pub = self._publishers.get(key)
        if pub is None:
            pub = self.z.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE)
            self._publishers[key] = pub
        return pub

    def wait_for_subscribers(self, key: str, timeout_s: float) -> bool:
        """Wait until someone subscribes to ``key`` (a new publisher learns of existing
        subscribers only after the peers exchange their interests: what it sends before
        would reach nobody). False after ``timeout_s``."""
        pub = self.publisher(key)
        deadline = time.monotonic() + timeout_s
        while not _matching(pub):
            if time.monotonic() > deadline:
                return False
            time.sleep(0.01)
        return True

    def wait_for_recorder(self, timeout_s: float) -> bool:
        """Wait until a recorder's subscription has reached this node, so that its first
        status is recorded. Only a whole-session subscriber (a recorder) covers the config
        key: other consumers query the config, and the orchestrator's subscription to
        every status would otherwise satisfy the wait before the recorder's link is up."""
        return self.wait_for_subscribers(topics.config(self.session_name), timeout_s)

    def put(self, key: str, data: bytes) -> None:
        self.publisher(key).put(data)

    def header(self, kind: str, key: str) -> dict:
        """The common header keys, taking the next ``seq`` of ``key``."""
        with self._lock:
            seq = self.seq(key)
        return common_header(kind, self.session_name, seq)

    def event(self, level: str, code: str, message: str) -> bytes:
        """Publish an event; returns its frame (a recorder also writes its own). Safe from
        several threads: a seq is taken and sent under one lock, so they go out in order."""
        key = topics.event(self.session_name)
        with self._event_lock:
            h = {**self.header("event", f"{key}#{self.name}"), "node": self.name, "level": level, "code": code, "message": message}
            data = frame.encode(h)
            self.put(key, data)
        return data

    def publish_status(self, force: bool = False) -> None:
        """Publish ``status`` if a period has passed since the last one (or ``force``)."""
        now = time.monotonic()
        if not force and now - self._last_status < STATUS_PERIOD_S:
            return
        self._last_status = now
        key = topics.status(self.session_name, self.name)
        h = {**self.header("status", key), "node": self.name, "state": self.state, "counters": dict(self.counters), "rates": dict(self.rates)}
        self.put(key, frame.encode(h))

    def wait_recorded(self, keys: list[str], stop: threading.Event, linger_s: float, timeout_s: float) -> None:
        """Stay until every recorder has written this node's last frame of each key.

        Large frames travel through zenoh's shared memory, which dies with this process: a
        sample still queued at a subscriber when the node exits is lost. So the node waits
        for the recorders' status to show its last ``seq`` of each key written (or for a
        stop signal, ``timeout_s``, or, with no recorder in the session, ``linger_s``).
        """
        last = {k: self.seq.last(k) for k in keys if self.seq.last(k) is not None}
        if not last:
            return
        written: dict[tuple[str, str], int] = {}
        recorders: set[str] = set()

        def on_status(sample):
            try:
                h = frame.decode(sample.payload.to_bytes()).header
            except frame.FrameError:
                return
            for k in last:
                if "written_seq:" + k in h.get("counters", {}):
                    written[(h["node"], k)] = h["counters"]["written_seq:" + k]

        def on_alive(sample):
            name = str(sample.key_expr).rsplit("/", 1)[-1]
            (recorders.add if sample.kind == zenoh.SampleKind.PUT else recorders.discard)(name)

        self.state = "draining"
        self.publish_status(force=True)
        s = self.session_name
        subs = [self.z.declare_subscriber(topics.status(s, "recorder$*"), on_status), self.z.liveliness().declare_subscriber(topics.alive(s, "recorder$*"), on_alive, history=True)]
        t0 = time.monotonic()
        try:
            while not stop.wait(0.05):
                elapsed = time.monotonic() - t0
                if recorders and all(written.get((r, k), -1) >= seq for r in recorders for k, seq in last.items()):
                    break
                if (not recorders and elapsed > linger_s) or elapsed > timeout_s:
                    break
        finally:
            for sub in subs:
                sub.undeclare()
            self.state = "stopped"
            self.publish_status(force=True)

    def close(self) -> None:
        """Say goodbye (final status), withdraw the liveliness token."""
        try:
            self.publish_status(force=True)
        finally:
            self._token.undeclare()
            for pub in self._publishers.values():
                pub.undeclare()
            self._publishers.clear()
