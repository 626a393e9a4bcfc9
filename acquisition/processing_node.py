"""``ulaop process``: the live processing node.

It subscribes to both units' ``rf``, pairs the halves of each volume (same volume index,
equal ``trigger_ns``, unit clocks watched: :class:`drivers.sync.Synchronizer`), and runs the session's
:class:`acquisition.pipeline.Pipeline` on a worker thread, publishing ``volume/bmode``
(and ``volume/iq``), ``motion``, ``loc`` and its ``status``.

It never holds the acquisition back: the subscriber callback only checks, copies and
pairs (the numerical kernels release the GIL, so it runs while the worker computes: a
callback kept waiting would stall the publishing units through BLOCK congestion);
assembled volumes wait in a queue of QUEUE_VOLUMES, and when the worker falls
behind the oldest waiting volume is skipped (counted, and reported as the processed
rate). Motion is estimated for every volume the worker takes, warm-started from the
previous one, so it stays online at the processed rate; the clutter filter runs on
ensembles of processed volumes. On stop it finishes the queued volumes and the last
ensemble, and leaves once the recorders have written its frames.
"""

from __future__ import annotations

import threading
import time
from collections import Counter, deque

import zenoh

from acquisition import messages
from acquisition.config import SessionConfig
from acquisition.node import Node, query_config
from acquisition.pipeline import Pipeline
from drivers.sync import Synchronizer
from recordings import frame, topics

QUEUE_VOLUMES = 4  # assembled volumes waiting for the worker (2 x 3.5 MB each for the paper)
DRAIN_TIMEOUT_S = 120.0
NO_RECORDER_LINGER_S = 2.0
SUBSCRIBER_WAIT_S = 5.0
SUMMARY_VOLUMES = 20  # volumes listed per kind of problem in the closing summary event


def wait_for_config(z: zenoh.Session, session_name: str, timeout_s: float, stop: threading.Event) -> SessionConfig | None:
    """The live session's config, asked of its queryable until it answers."""
    deadline = time.monotonic() + timeout_s
    while not stop.is_set() and time.monotonic() < deadline:
        data = query_config(z, session_name, 1.0)
        if data is not None:
            return SessionConfig.from_dict(frame.decode(data).header["config"], source=f"{topics.config(session_name)} (config frame)")
        stop.wait(0.2)
    return None


class ProcessingNode:
    def __init__(self, z: zenoh.Session, cfg: SessionConfig, with_iq: bool = False, node_name: str = "processing"):
        self.cfg = cfg
        self.with_iq = with_iq
        self.node = Node(z, cfg.name, node_name)
        self.pipeline = Pipeline(cfg)
        self.sync = Synchronizer(cfg.units)
        self.counts: Counter[str] = Counter()
        self._problem_volumes: dict[str, list[int]] = {}  # the first SUMMARY_VOLUMES of each kind
        self._queue: deque = deque()
        self._cv = threading.Condition()
        self._stopping = False
        self._t0 = time.monotonic()
        rf_keys = {topics.rf(cfg.name, u.name) for u in cfg.units}
        self._subs = [z.declare_subscriber(k, self._on_rf) for k in sorted(rf_keys)]
        # a status sent before the recorder's subscription reaches us would show as a loss
        self.node.wait_for_recorder(SUBSCRIBER_WAIT_S)
        self.node.state = "running"
        self.node.publish_status(force=True)
        self._worker = threading.Thread(target=self._work, name="processing", daemon=True)
        self._worker.start()

    # ---------------------------------------------------------------- receive side (zenoh thread)
    def _on_rf(self, sample) -> None:
        key = str(sample.key_expr)
        try:
            f = frame.decode(sample.payload.to_bytes())
            h = f.header
            unit, volume, trigger, clock = h["unit"], int(h["volume"]), h["trigger_ns"], h["unit_clock_ns"]
        except (frame.FrameError, KeyError, TypeError, ValueError) as exc:
            self._problem("bad_frame", f"{key}: {exc}")
            return
        with self._cv:
            self.counts["blocks"] += 1
            done, problems = self.sync.add(unit, volume, trigger, clock, f.payload)
            for v, halves in done:
                self.counts["assembled"] += 1
                if len(self._queue) >= QUEUE_VOLUMES:
                    self._queue.popleft()
                    self.counts["skipped"] += 1
                self._queue.append((v, halves))
            self._cv.notify()
        for p in problems:
            self._problem(p.code, p.message, p.volume)

    def _problem(self, code: str, message: str, volume: int = -1) -> None:
        """Count it; raise an event for the 1st, 10th, 100th, ... of each kind (a unit
        that lags could otherwise flood the session with one event per volume); the
        volumes of each kind are listed in one summary event at the end."""
        with self._cv:
            self.counts[code] += 1
            n = self.counts[code]
            listed = self._problem_volumes.setdefault(code, []) if volume >= 0 else None
            if listed is not None and len(listed) < SUMMARY_VOLUMES:
                listed.append(volume)  # bounded: a unit lagging all session must not grow this
        if n in (1, 10, 100) or (n >= 1000 and n % 1000 == 0):
            self.node.event("warning", code, message if n == 1 else f"{message} ({n} so far)")

    def _summarise_problems(self) -> None:
        with self._cv:
            lost = {code: (self.counts[code], sorted(v)) for code, v in self._problem_volumes.items()}
        if lost:
            detail = "; ".join(f"{code} {n}: volumes {v}{' ...' if n > len(v) else ''}" for code, (n, v) in sorted(lost.items()))
            self.node.event("warning", "sync_summary", f"volumes not assembled or not clean: {detail}")

    # ---------------------------------------------------------------- worker
    def _work(self) -> None:
        while True:
            with self._cv:
                while not self._queue and not self._stopping:
                    self._cv.wait(0.5)
                    self._status()
                if not self._queue:
                    break
                volume, halves = self._queue.popleft()
            try:
                self._process(volume, halves)
            except Exception as exc:  # a failing volume is reported; the node carries on
                self._problem("processing_error", f"volume {volume}: {type(exc).__name__}: {exc}", volume)
            self._status()
        self._publish_locs(*self.pipeline.localize())

    def _process(self, volume: int, halves) -> None:
        p = self.pipeline
        r = p.volume(volume, halves)
        s = self.cfg.name
        for mode, data in (("bmode", r.bmode),) + ((("iq", r.iq),) if self.with_iq else ()):
            key = topics.volume(s, mode)
            self.node.put(key, messages.volume_frame(self.node.header("volume", key), volume, mode, p.grid, self.cfg.sequence.n_tx, data))
        if r.stage != "none":
            key = topics.motion(s)
            self.node.put(key, messages.motion_frame(self.node.header("motion", key), volume, r.matrix, r.stage, r.quality))
        with self._cv:
            self.counts["processed"] += 1
        if p.ready():
            self._publish_locs(*p.localize())

    def _publish_locs(self, locs, info) -> None:
        key = topics.loc(self.cfg.name)
        for volume, rows in locs:
            self.node.put(key, messages.loc_frame(self.node.header("loc", key), volume, rows))
            self.counts["localizations"] += len(rows)
        if info.get("dropped_volumes"):
            self.counts["unfiltered"] += info["dropped_volumes"]

    def _status(self) -> None:
        elapsed = max(time.monotonic() - self._t0, 1e-9)
        with self._cv:
            for k, v in self.counts.items():
                self.node.counters[k] = v
            self.node.counters["queued"] = len(self._queue)
        self.node.rates["processed_volumes_per_s"] = self.counts["processed"] / elapsed
        self.node.rates["assembled_volumes_per_s"] = self.counts["assembled"] / elapsed
        self.node.publish_status()

    def stop(self, stop: threading.Event | None = None) -> None:
        """Finish the queued volumes and the last ensemble, wait for the recorders (until
        ``stop`` is set, or a timeout), close."""
        for sub in self._subs:
            sub.undeclare()
        for p in self.sync.flush():
            self._problem(p.code, p.message, p.volume)
        self._summarise_problems()
        with self._cv:
            self._stopping = True
            self._cv.notify()
        self._worker.join()
        self._status()
        s = self.cfg.name
        keys = [topics.volume(s, "bmode"), topics.volume(s, "iq"), topics.motion(s), topics.loc(s)]
        self.node.wait_recorded(keys, stop or threading.Event(), NO_RECORDER_LINGER_S, DRAIN_TIMEOUT_S)
        self.node.close()
