"""The sync link between the master and the slave unit.

The master emits one trigger per transmit event at the PRF; each carries the master's
clock reading (a timecode), which is how ``trigger_ns`` in a slave's block is the
master's time. The slave acquires only on a trigger it received: one it misses is an
event it never acquires, and its own event counter falls behind the master's until it is
re-armed (:meth:`slave_event`'s ``since``).

In simulation the link is state both units' device models share: in one process an
array, across processes (two driver processes on one host, like two scanners on one
cable) a small memory-mapped file. Trigger k is fired at ``epoch + k * PRI`` on the
master's clock: in real-time pacing the master's clock is the host's, so triggers happen
as time passes; in fast pacing trigger k fires as soon as either unit asks for it (its
reader wants the block that needs it), with the same nominal timecodes. Each field has a
single writer (epoch, limit, hold and the pause table: the master; armed: the slave; each
side's ask: that side), so no lock is needed across processes.

A master can *hold* at a volume boundary (no trigger from event ``at`` on) and resume;
that is how a slave that missed a trigger is re-armed aligned again. In real-time pacing
the triggers after a resume fire that much later than their nominal times: each resume
adds the pause to the timecodes of the triggers from its boundary on (the pause table), so
``trigger_ns`` stays the master's clock of the trigger actually fired. In fast pacing a
hold takes no time and adds no pause.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

from drivers.unit.settings import Pacing

# int64 fields of the shared state; epoch 0 = not started; hold 0 = not holding, else the
# event count it holds at + 1; then up to MAX_HOLDS (boundary event, cumulative pause ns)
_EPOCH, _LIMIT, _ARMED, _HOLD, _ASKED_MASTER, _ASKED_SLAVE, _N_PAUSES = range(7)
_PAUSES = 7
MAX_HOLDS = 16  # resumes per run the pause table holds; a further hold is refused
_FIELDS = _PAUSES + 2 * MAX_HOLDS
_STATE_BYTES = _FIELDS * 8
_POLL_S = 1e-3


def reset_shared(path: str | Path) -> None:
    """A fresh shared trigger line (not started, slave not armed), before a session's
    driver processes start: a killed run may have left its slave marked as armed."""
    Path(path).write_bytes(bytes(_STATE_BYTES))


class TriggerLine:
    def __init__(self, prf_hz: float, pacing: Pacing = Pacing.REALTIME, missed_by_slave: tuple[int, ...] = (), shared_path: str | Path | None = None):
        """``shared_path``: the file both units' processes map (created if missing)."""
        if pacing not in (Pacing.REALTIME, Pacing.FAST):
            raise ValueError(f"pacing: {pacing!r} is not 'realtime' or 'fast'")
        self.pri_ns = 1e9 / prf_hz
        self.pacing = pacing
        self.missed = frozenset(missed_by_slave)
        if shared_path is None:
            self._state = np.zeros(_FIELDS, np.int64)
        else:
            path = Path(shared_path)
            if not path.exists() or path.stat().st_size != _STATE_BYTES:
                reset_shared(path)
            self._state = np.memmap(path, dtype=np.int64, mode="r+", shape=(_FIELDS,))

    # -- slave side
    def slave_armed(self, armed: bool) -> None:
        """The slave arms: a start from an earlier run is forgotten, so it waits for this one."""
        if armed:
            self._state[_ASKED_SLAVE] = 0
            self._state[_EPOCH] = 0
        self._state[_ARMED] = int(armed)

    @property
    def is_slave_armed(self) -> bool:
        return bool(self._state[_ARMED])

    # -- master side
    def start(self, n_events: int, epoch_ns: int | None = None) -> int:
        """The master starts firing ``n_events`` triggers; returns the epoch (ns)."""
        self._state[_LIMIT] = n_events
        self._state[[_HOLD, _ASKED_MASTER, _N_PAUSES]] = 0
        self._state[_EPOCH] = time.time_ns() if epoch_ns is None else epoch_ns  # last: it publishes the start
        return int(self._state[_EPOCH])

    def stop(self) -> None:
        """No triggers after the ones already fired."""
        if self._state[_EPOCH]:
            self._state[_LIMIT] = min(int(self._state[_LIMIT]), self.fired())

    def hold(self, every: int) -> int:
        """Hold at the next boundary of ``every`` events (a volume's transmits): the
        triggers of the volume being fired still fire, none after. Returns the event count
        the line holds at (idempotent while holding). ValueError once MAX_HOLDS resumes
        filled the pause table."""
        if self._state[_HOLD]:
            return int(self._state[_HOLD]) - 1
        if int(self._state[_N_PAUSES]) >= MAX_HOLDS:
            raise ValueError(f"the trigger line was held {MAX_HOLDS} times this run, the most it records")
        limit = int(self._state[_LIMIT])
        at = min(limit, self._boundary(self._due(), every))
        self._state[_HOLD] = at + 1
        # A trigger may have fired (or been asked for) between reading the count and
        # publishing the hold: then hold at the boundary after it instead.
        while self._due() > at and at < limit:
            at = min(limit, self._boundary(self._due(), every))
            self._state[_HOLD] = at + 1
        return at

    def resume(self) -> None:
        """Fire on from the hold's boundary (no-op when not holding). In real-time pacing
        the boundary's trigger fires now, if it is overdue: the pause it waited is added to
        the timecodes from there on."""
        if not self._state[_HOLD]:
            return
        at = int(self._state[_HOLD]) - 1
        n = int(self._state[_N_PAUSES])
        pause = self._pause_for(at)
        if self.pacing == Pacing.REALTIME:
            pause += max(0, time.time_ns() - self._nominal_ns(at) - pause)
        self._state[_PAUSES + 2 * n : _PAUSES + 2 * n + 2] = (at, pause)
        self._state[_N_PAUSES] = n + 1  # publishes the entry
        self._state[_HOLD] = 0

    @property
    def holding_at(self) -> int | None:
        """The event count the master holds at, or None when it is not holding."""
        hold = int(self._state[_HOLD])
        return hold - 1 if hold else None

    @property
    def epoch_ns(self) -> int | None:
        return int(self._state[_EPOCH]) or None

    @property
    def _limit(self) -> int | None:
        return int(self._state[_LIMIT]) if self._state[_EPOCH] else None

    def will_fire(self, n: int) -> bool:
        """Whether ``n`` triggers will have fired at some point (False once the master
        stopped short of them; a hold is expected to be resumed)."""
        limit = self._limit
        return limit is None or limit >= n

    def _nominal_ns(self, event: int) -> int:
        return int(self._state[_EPOCH]) + round(event * self.pri_ns)

    def _pause_for(self, event: int) -> int:
        """The cumulative pause (ns) of the holds resumed at or before ``event``."""
        pause = 0
        for k in range(int(self._state[_N_PAUSES])):
            at, cumulative = self._state[_PAUSES + 2 * k : _PAUSES + 2 * k + 2]
            if at <= event:
                pause = int(cumulative)
        return pause

    def trigger_ns(self, event: int) -> int:
        """Master-clock time of trigger ``event``."""
        return self._nominal_ns(event) + self._pause_for(event)

    @staticmethod
    def _boundary(count: int, every: int) -> int:
        return math.ceil(count / every) * every

    def _due(self) -> int:
        """How many triggers are due, ignoring the hold and the limit: by the clock in
        real-time pacing, by what the units asked for in fast pacing."""
        if self.pacing == Pacing.FAST:
            return int(max(self._state[_ASKED_MASTER], self._state[_ASKED_SLAVE]))
        n = int(self._state[_N_PAUSES])
        pause = int(self._state[_PAUSES + 2 * n - 1]) if n else 0
        return max(0, int((time.time_ns() - int(self._state[_EPOCH]) - pause) // self.pri_ns) + 1)

    def fired(self) -> int:
        """How many triggers the master has fired so far."""
        if not self._state[_EPOCH]:
            return 0
        hold = self.holding_at
        n = min(int(self._state[_LIMIT]), self._due())
        return max(0, n if hold is None else min(n, hold))

    def _ask(self, n: int, by_master: bool) -> None:
        field = _ASKED_MASTER if by_master else _ASKED_SLAVE
        if self._state[field] < n:
            self._state[field] = n

    def wait_fired(self, n: int, timeout_s: float, by_master: bool = True) -> bool:
        """Wait until ``n`` triggers have fired; False on timeout or if they never will.
        In fast pacing, asking is what fires them (``by_master``: which unit asks)."""
        deadline = time.monotonic() + timeout_s
        while True:
            if self.pacing == Pacing.FAST and self._state[_EPOCH]:
                self._ask(min(n, int(self._state[_LIMIT])), by_master)
            if self.fired() >= n:
                return True
            if not self.will_fire(n):
                return False
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return False
            hold = self.holding_at
            if self.epoch_ns is None or self.pacing == Pacing.FAST or (hold is not None and hold < n):
                time.sleep(min(remaining, _POLL_S))
            else:
                due = (self.trigger_ns(n - 1) - time.time_ns()) / 1e9
                time.sleep(max(0.0, min(remaining, due)))

    def wait_finished(self, timeout_s: float, by_master: bool = True) -> bool:
        """Wait until the master has fired its last trigger (of the run, or up to a stop)."""
        deadline = time.monotonic() + timeout_s
        while True:
            limit = self._limit
            if limit is not None and self.fired() >= limit:
                return True
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return False
            if limit is None:
                time.sleep(min(remaining, _POLL_S))
            else:
                self.wait_fired(limit, remaining, by_master)  # returns early if a stop lowers the limit

    def slave_event(self, received: int, since: int = 0) -> int:
        """The master event index of the slave's ``received``-th trigger (0-based, its own
        count), for a slave armed aligned at event ``since``: each trigger it missed from
        there on shifts it one event later."""
        event = received
        for m in sorted(self.missed):
            if since <= m <= event:
                event += 1
        return event
