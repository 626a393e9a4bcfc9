"""Realignment: a slave that missed a trigger costs the session a few volumes, not the rest.

A slave counts the master's triggers to know which transmit of which volume it fires; one
it missed shifts every later transmit by one event, so from there on none of its halves
pairs with the master's. Its driver sees this in its own trigger timecodes and raises
``missed_trigger`` (:mod:`acquisition.nodes.control`). The orchestrator then, in stream mode:

1. has the master **hold**: it fires the rest of the volume V it is firing, then nothing;
2. **re-arms** the slave aligned at volume V + 1 (its count restarts at that volume's
   first trigger: the line is quiet, so the next trigger it sees is that one);
3. has the master **resume**.

The volumes from the slave's first misaligned one to V are lost (one ``trigger_realigned``
event names them); every volume after pairs again. The commands go to the drivers' control
queryables from a thread of this process, woken by the slave's event: the zenoh callback
only queues it, since a query sent from a callback could wait on the callback's own thread.
A burst is not realigned (its triggers have all fired before any block is read): its
download marks the misaligned volumes instead.
"""

from __future__ import annotations

import dataclasses
import queue
import threading

from acquisition.config import SessionConfig, acquisition_mode
from acquisition.nodes.control import CommandError, encode_command, parse_reply
from acquisition.runtime.node import Node
from acquisition.runtime.vocabulary import EventCode
from drivers.unit.settings import LinkMode
from recordings import frame, topics

CONTROL_TIMEOUT_S = 5.0  # a driver answers between two reads: well within this


class Realigner:
    """Watches the session's events for a slave's ``missed_trigger`` and realigns it
    (a context manager; nothing at all in burst mode or with a single unit)."""

    def __init__(self, node: Node, cfg: SessionConfig, volumes: int):
        self.node, self.volumes = node, volumes
        self.master = f"driver-{cfg.master.name}"
        self.slaves = {f"driver-{u.name}" for u in cfg.units if not u.is_master}
        self.realigned: list[list[int]] = []  # the volumes each realignment cost
        self._pending: queue.Queue[str | None] = queue.Queue()
        self._sub = self._thread = None
        if self.slaves and acquisition_mode(dataclasses.replace(cfg, volumes=volumes)) == LinkMode.STREAM:
            self._sub = node.z.declare_subscriber(topics.event(node.session_name), self._on_event)
            self._thread = threading.Thread(target=self._work, name="realign", daemon=True)
            self._thread.start()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self) -> None:
        if self._sub is not None:
            self._sub.undeclare()
            self._sub = None
            self._pending.put(None)
            self._thread.join(timeout=3 * CONTROL_TIMEOUT_S)

    def _on_event(self, sample) -> None:
        try:
            h = frame.decode(sample.payload.to_bytes()).header
        except frame.FrameError:
            return
        if h.get("code") == EventCode.MISSED_TRIGGER and h.get("node") in self.slaves and self.node.accepts(h):
            self._pending.put(h["node"])

    def _work(self) -> None:
        while (slave := self._pending.get()) is not None:
            try:
                self.realign(slave)
            except CommandError as exc:
                self.node.event(EventCode.REALIGN_FAILED, f"{slave} missed a trigger and could not be realigned: {exc}; its volumes stay unpaired")

    def realign(self, slave: str) -> list[int]:
        """Hold the master, re-arm ``slave`` at the next volume, resume; the volumes lost."""
        held_after = self._ask(self.master, "hold").get("volume")
        if isinstance(held_after, bool) or not isinstance(held_after, int) or held_after >= self.volumes:
            raise CommandError(f"{self.master}: hold: an answer without a volume of the session ({held_after!r})")
        try:
            since = self._ask(slave, "rearm", held_after + 1).get("misaligned_since")
        finally:
            self._ask(self.master, "resume")
        first = since if isinstance(since, int) and since <= held_after else held_after
        lost = list(range(first, held_after + 1))
        self.realigned.append(lost)
        after = f"re-armed at volume {held_after + 1}" if held_after + 1 < self.volumes else "left idle: the session ended there"
        self.node.event(
            EventCode.TRIGGER_REALIGNED,
            f"{slave} missed a trigger (misaligned from volume {first}): the master held after volume {held_after}, the slave was {after}, the master resumed; the gap cost {len(lost)} volume(s): {lost}",
        )
        return lost

    def _ask(self, target: str, command: str, volume: int | None = None) -> dict:
        key = topics.control(self.node.session_name, target)
        data = encode_command(command, volume, self.node.run)
        for reply in self.node.z.get(key, payload=data, timeout=CONTROL_TIMEOUT_S):
            if reply.ok is None:
                raise CommandError(f"{target}: {command}: {reply.err.payload.to_bytes().decode(errors='replace')}")
            answer = parse_reply(reply.ok.payload.to_bytes())
            if not answer["ok"]:
                raise CommandError(f"{target}: {command}: {answer.get('error')}")
            return answer
        raise CommandError(f"{target}: {command}: no answer within {CONTROL_TIMEOUT_S:g} s")
