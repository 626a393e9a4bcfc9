"""Two-unit synchronisation: pairing the units' blocks into volumes.

A volume is one event of the master's trigger seen by every unit: its blocks carry the
same volume index and the same master-clock ``trigger_ns`` of each transmit. The
assembler never joins blocks of different events. Its bounded policy: a volume waits for
its missing halves while fewer than ``max_pending`` newer volumes have started; then it
is declared incomplete and dropped (the recording keeps the half that came). Every
abnormal case is returned as a :class:`SyncProblem` for the caller to count and log.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# How many newer volumes a half waits for its partner: the two units' readouts drift
# apart by tens of volumes under back-pressure (55 seen in a paper session on 2 cores).
# The bound is memory: 64 x 3.5 MB of paper-sequence halves at most.
DEFAULT_MAX_PENDING = 64


@dataclass(frozen=True)
class SyncProblem:
    code: str  # "trigger_mismatch" | "incomplete" | "duplicate" | "late"
    volume: int
    units: tuple[str, ...]
    message: str


@dataclass
class _Pending:
    trigger_ns: dict[str, tuple[int, ...]] = field(default_factory=dict)
    payload: dict[str, np.ndarray] = field(default_factory=dict)


class VolumeAssembler:
    """Feed blocks with :meth:`add`; complete volumes and problems come back."""

    def __init__(self, units: tuple[str, ...], max_pending: int = DEFAULT_MAX_PENDING):
        if max_pending < 1:
            raise ValueError(f"max_pending: must be at least 1, got {max_pending}")
        self.units = tuple(units)
        self.max_pending = max_pending
        self._pending: dict[int, _Pending] = {}
        self._closed_below = 0  # volumes below this are finished (assembled or dropped)
        self._closed: set[int] = set()  # finished volumes at or above _closed_below

    def add(self, unit: str, volume: int, trigger_ns, payload: np.ndarray) -> tuple[list[tuple[int, dict[str, np.ndarray]]], list[SyncProblem]]:
        """One unit's block. Returns (completed volumes as (index, {unit: payload}), problems)."""
        if unit not in self.units:
            raise ValueError(f"unit: {unit!r} is not one of {self.units}")
        done: list[tuple[int, dict[str, np.ndarray]]] = []
        problems: list[SyncProblem] = []
        if volume < self._closed_below or volume in self._closed:
            problems.append(SyncProblem("late", volume, (unit,), f"unit {unit}: block of volume {volume} arrived after the volume was closed; dropped"))
            return done, problems
        p = self._pending.setdefault(volume, _Pending())
        if unit in p.payload:
            problems.append(SyncProblem("duplicate", volume, (unit,), f"unit {unit}: a second block for volume {volume}; the first is kept"))
            return done, problems
        p.trigger_ns[unit] = tuple(int(t) for t in trigger_ns)
        p.payload[unit] = payload
        if len(p.payload) == len(self.units):
            del self._pending[volume]
            self._close(volume)
            triggers = set(p.trigger_ns.values())
            if len(triggers) == 1:
                done.append((volume, p.payload))
            else:
                detail = ", ".join(f"{u} {p.trigger_ns[u][0]}" for u in self.units)
                problems.append(SyncProblem("trigger_mismatch", volume, self.units, f"volume {volume}: the units' blocks belong to different triggers (first trigger_ns {detail}); dropped"))
        problems += self._expire(max(volume, max(self._pending, default=volume)))
        return done, problems

    def flush(self) -> list[SyncProblem]:
        """End of stream: every volume still waiting is incomplete."""
        return self._expire(None)

    def _expire(self, newest: int | None) -> list[SyncProblem]:
        problems = []
        for v in sorted(self._pending):
            if newest is not None and newest - v < self.max_pending:
                break
            p = self._pending.pop(v)
            missing = tuple(u for u in self.units if u not in p.payload)
            problems.append(SyncProblem("incomplete", v, missing, f"volume {v}: no block from unit(s) {', '.join(missing)}; the volume is dropped"))
            self._close(v)
        if newest is not None and newest - self.max_pending + 1 > self._closed_below:
            # older volumes are past waiting for: a block of one now is late (bounded memory)
            self._closed_below = newest - self.max_pending + 1
            self._closed = {v for v in self._closed if v >= self._closed_below}
        return problems

    def _close(self, volume: int) -> None:
        self._closed.add(volume)
        while self._closed_below in self._closed:
            self._closed.remove(self._closed_below)
            self._closed_below += 1
