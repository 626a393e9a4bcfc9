"""A driver node's command path, and its slave's check of its own trigger count.

Each driver node answers queries on ``ulaop/<s>/control/driver-<unit>``
(:func:`recordings.topics.control`): a small JSON object in, a JSON object out, never
anything evaluated or unpickled. Every field is checked; a malformed or refused command
gets ``{"ok": false, "error": "..."}`` and the driver streams on.

| command | to | reply |
|---|---|---|
| ``{"command": "hold"}`` | the master | ``{"ok": true, "volume": V}``: it fires the rest of volume V, then nothing until ``resume`` |
| ``{"command": "rearm", "volume": W}`` | a slave | ``{"ok": true, "volume": W, "misaligned_since": D}``: its count restarts aligned at volume W; D is the first volume it had found misaligned (or null) |
| ``{"command": "resume"}`` | the master | ``{"ok": true}`` |

A command carries the ``"run"`` it is for: a driver of a run refuses one for any other
(or for none).

The queries wait in a FIFO and are answered by the driver's own streaming thread between
two reads (:meth:`DriverControl.serve`), so a unit is only ever commanded from one thread:
a USB handle is not shared with zenoh's callback threads.

A slave also checks each block's trigger timecodes against its own count
(:class:`acquisition.session.sync.TriggerCount`): a trigger it missed raises ``missed_trigger`` with
the volume, without the processing node (which may be disabled). In stream mode it then
reads nothing for up to REARM_WAIT_S, waiting to be re-armed (``acquisition.nodes.realign``):
its blocks are misaligned until then, and in fast pacing its reads are what fire the
triggers, so not reading keeps the gap short. In burst mode it marks every misaligned
volume of the download and sums them up at its end (``burst_volumes_lost``).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass

from acquisition.runtime.node import Node
from acquisition.runtime.vocabulary import EventCode
from acquisition.session.sync import TriggerCount
from drivers.unit.interface import Block, UnitDriver, UnitError
from drivers.unit.settings import LinkMode, SequenceSettings, UnitSettings
from recordings import topics

MAX_COMMAND_BYTES = 1024
COMMANDS = {"hold": (), "rearm": ("volume",), "resume": ()}  # command -> its required fields
REARM_WAIT_S = 1.0  # how long a slave that found itself misaligned waits to be re-armed
HOLD_LIMIT_S = 10.0  # a master held longer (nobody resumed it) resumes by itself
HELD_READ_TIMEOUT_S = 0.01  # a holding master reads briefly, so that a resume is served at once
POLL_S = 0.002
LISTED_VOLUMES = 20  # volumes named in one event


class CommandError(ValueError):
    """A control command that is not one (the reply says why)."""


@dataclass(frozen=True)
class Command:
    name: str
    volume: int | None = None
    run: str | None = None


def encode_command(name: str, volume: int | None = None, run: str | None = None) -> bytes:
    body = {"command": name}
    if volume is not None:
        body["volume"] = volume
    if run is not None:
        body["run"] = run
    return json.dumps(body).encode()


def parse_command(data: bytes, volumes: int) -> Command:
    """The command in ``data``, every field checked (``volumes``: the session's)."""
    if len(data) > MAX_COMMAND_BYTES:
        raise CommandError(f"a command of {len(data)} bytes (at most {MAX_COMMAND_BYTES})")
    try:
        body = json.loads(bytes(data).decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as exc:
        raise CommandError(f"not a JSON command: {exc}") from None
    if not isinstance(body, dict):
        raise CommandError(f"a command is a JSON object, not {type(body).__name__}")
    name = body.get("command")
    if name not in COMMANDS:
        raise CommandError(f"command: {name!r} is not one of {sorted(COMMANDS)}")
    unknown = set(body) - {"command", "run", *COMMANDS[name]}
    if unknown:
        raise CommandError(f"{name}: unknown field(s) {sorted(unknown)}")
    run = body.get("run")
    if run is not None and not isinstance(run, str):
        raise CommandError(f"{name}: run: a string, not {type(run).__name__}")
    volume = None
    if "volume" in COMMANDS[name]:
        volume = body.get("volume")
        if isinstance(volume, bool) or not isinstance(volume, int) or not 0 <= volume <= volumes:
            raise CommandError(f"{name}: volume: an integer from 0 to {volumes}, not {volume!r}")
    return Command(name, volume, run)


def parse_reply(data: bytes) -> dict:
    """A reply as a dict with ``ok``; CommandError if it is not one."""
    try:
        reply = json.loads(bytes(data).decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as exc:
        raise CommandError(f"not a JSON reply: {exc}") from None
    if not isinstance(reply, dict) or not isinstance(reply.get("ok"), bool):
        raise CommandError(f"not a reply: {reply!r:.80}")
    return reply


def _listed(volumes: list[int]) -> str:
    shown = ", ".join(map(str, volumes[:LISTED_VOLUMES]))
    return f"[{shown}{', ...' if len(volumes) > LISTED_VOLUMES else ''}]"


class DriverControl:
    """The driver node's side: the control queryable, a slave's trigger-count check, and
    what realignment changes in the node's bookkeeping (``on_rearm(volume)``: the volumes
    before it that were not acquired are given up, not missing)."""

    def __init__(self, node: Node, driver: UnitDriver, unit: UnitSettings, sequence: SequenceSettings, volumes: int, mode: LinkMode, on_rearm=None):
        self.node, self.driver, self.unit = node, driver, unit
        self.volumes, self.mode = volumes, mode
        self.on_rearm = on_rearm
        self.count = None if unit.is_master else TriggerCount(sequence.pri_ns)
        self.misaligned: list[int] = []  # volumes published misaligned (at most one per volume of the session)
        self._held_since: float | None = None
        self._await_rearm_until = 0.0
        self._queryable = node.z.declare_queryable(topics.control(node.session_name, node.name))

    # ---------------------------------------------------------------- blocks (slave)
    def saw(self, block: Block) -> None:
        """A block the driver published: a slave checks its trigger count."""
        if self.count is None:
            return
        behind, new = self.count.add(block.volume, block.event0, block.trigger_ns)
        c = self.node.counters
        if behind > 0:
            self.misaligned.append(block.volume)
            c.misaligned_blocks += 1
        if new:
            c.missed_triggers += new
            then = "waiting to be re-armed" if self.mode == LinkMode.STREAM else "every later volume of the burst is misaligned"
            self.node.event(EventCode.MISSED_TRIGGER, f"unit {self.unit.name}: volume {block.volume}: its transmits fired {behind} event(s) after the master's (it missed {new} trigger(s)); {then}")
            if self.mode == LinkMode.STREAM:
                self._await_rearm_until = time.monotonic() + REARM_WAIT_S

    # ---------------------------------------------------------------- commands
    def read_timeout(self, normal_s: float) -> float:
        return HELD_READ_TIMEOUT_S if self._held_since is not None else normal_s

    def serve(self) -> None:
        """Answer the commands waiting; a slave that found itself misaligned first waits
        (up to REARM_WAIT_S) for its re-arm. A master held past HOLD_LIMIT_S resumes."""
        while True:
            query = self._queryable.try_recv()
            if query is not None:
                self._answer(query)
                continue
            if time.monotonic() >= self._await_rearm_until:
                break
            time.sleep(POLL_S)
        if self._held_since is not None and time.monotonic() - self._held_since > HOLD_LIMIT_S:
            self.node.event(EventCode.HOLD_EXPIRED, f"unit {self.unit.name}: held for {HOLD_LIMIT_S:g} s and nobody resumed it; firing on")
            self._run(Command("resume"))

    def _answer(self, query) -> None:
        try:
            payload = query.payload.to_bytes() if query.payload is not None else b""
            command = parse_command(payload, self.volumes)
            run = self.node.run
            if run is not None and command.run != run:  # only this run's orchestrator commands it
                raise CommandError(f"{command.name}: for run {command.run!r}, this driver is of run {run!r}")
            reply = {"ok": True, **self._run(command)}
        except (CommandError, UnitError) as exc:
            reply = {"ok": False, "error": str(exc)}
            self.node.counters.refused_commands += 1
        query.reply(query.key_expr, json.dumps(reply).encode())

    def _run(self, command: Command) -> dict:
        if command.name == "hold":
            volume = self.driver.hold()
            self._held_since = self._held_since or time.monotonic()
            return {"volume": volume}
        if command.name == "resume":
            self.driver.resume()
            self._held_since = None
            return {}
        self.driver.rearm(command.volume)  # a master refuses: only a slave gets here
        since = self.count.misaligned_since
        self.count.reset()
        self._await_rearm_until = 0.0
        self.node.counters.rearms += 1
        if self.on_rearm is not None:
            self.on_rearm(command.volume)
        return {"volume": command.volume, "misaligned_since": since}

    # ---------------------------------------------------------------- end
    def finish(self, never_arrived: set[int]) -> None:
        """End of the run: a burst download with misaligned volumes says what it lost."""
        if self.mode != LinkMode.BURST or not self.misaligned:
            return
        missed, first = self.count.missed, self.misaligned[0]
        lost = sorted(set(self.misaligned) | set(never_arrived))
        message = f"unit {self.unit.name}: {len(lost)} of {self.volumes} volumes lost to {missed} missed trigger(s): {len(self.misaligned)} downloaded misaligned {_listed(self.misaligned)} (from volume {first} on each transmit fired after the master's)"
        if never_arrived:
            message += f", {len(never_arrived)} never acquired {_listed(sorted(never_arrived))} (its count needed triggers past the master's last)"
        self.node.counters.burst_volumes_lost = len(lost)
        self.node.event(EventCode.BURST_VOLUMES_LOST, message)

    def close(self) -> None:
        self._queryable.undeclare()
