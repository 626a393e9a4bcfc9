"""The sync link between the master and the slave unit.

The master emits one trigger per transmit event at the PRF; each carries the master's
clock reading (a timecode), which is how ``trigger_ns`` in a slave's block is the
master's time. The slave acquires only on a trigger it received: one it misses is an
event it never acquires, and its own event counter falls behind the master's.

In simulation the link is state both units' device models share: in one process an
array, across processes (two driver processes on one host, like two scanners on one
cable) a small memory-mapped file. Trigger k is fired at ``epoch + k * PRI`` on the
master's clock: in real-time pacing the master's clock is the host's, so triggers happen
as time passes; in fast pacing they happen as soon as they are asked for, with the same
nominal timecodes. Each field has a single writer (epoch and limit: the master; armed:
the slave), so no lock is needed across processes.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

_EPOCH, _LIMIT, _ARMED = 0, 1, 2  # int64 fields of the shared state; epoch 0 = not started
_STATE_BYTES = 3 * 8


def reset_shared(path: str | Path) -> None:
    """A fresh shared trigger line (not started, slave not armed), before a session's
    driver processes start: a killed run may have left its slave marked as armed."""
    Path(path).write_bytes(bytes(_STATE_BYTES))


class TriggerLine:
    def __init__(self, prf_hz: float, pacing: str = "realtime", missed_by_slave: tuple[int, ...] = (), shared_path: str | Path | None = None):
        """``shared_path``: the file both units' processes map (created if missing)."""
        if pacing not in ("realtime", "fast"):
            raise ValueError(f"pacing: {pacing!r} is not 'realtime' or 'fast'")
        self.pri_ns = 1e9 / prf_hz
        self.pacing = pacing
        self.missed = frozenset(missed_by_slave)
        if shared_path is None:
            self._state = np.zeros(3, np.int64)
        else:
            path = Path(shared_path)
            if not path.exists() or path.stat().st_size != _STATE_BYTES:
                reset_shared(path)
            self._state = np.memmap(path, dtype=np.int64, mode="r+", shape=(3,))

    # -- slave side
    def slave_armed(self, armed: bool) -> None:
        """The slave arms: a start from an earlier run is forgotten, so it waits for this one."""
        if armed:
            self._state[_EPOCH] = 0
        self._state[_ARMED] = int(armed)

    @property
    def is_slave_armed(self) -> bool:
        return bool(self._state[_ARMED])

    # -- master side
    def start(self, n_events: int, epoch_ns: int | None = None) -> int:
        """The master starts firing ``n_events`` triggers; returns the epoch (ns)."""
        self._state[_LIMIT] = n_events
        self._state[_EPOCH] = time.time_ns() if epoch_ns is None else epoch_ns  # last: it publishes the start
        return int(self._state[_EPOCH])

    def stop(self) -> None:
        """No triggers after the ones already fired."""
        if self._state[_EPOCH]:
            self._state[_LIMIT] = min(int(self._state[_LIMIT]), self.fired())

    @property
    def epoch_ns(self) -> int | None:
        return int(self._state[_EPOCH]) or None

    @property
    def _limit(self) -> int | None:
        return int(self._state[_LIMIT]) if self._state[_EPOCH] else None

    def will_fire(self, n: int) -> bool:
        """Whether ``n`` triggers will have fired at some point (False once the master
        stopped short of them)."""
        limit = self._limit
        return limit is None or limit >= n

    def trigger_ns(self, event: int) -> int:
        """Master-clock time of trigger ``event``."""
        return int(self._state[_EPOCH]) + round(event * self.pri_ns)

    def fired(self) -> int:
        """How many triggers the master has fired so far."""
        epoch = int(self._state[_EPOCH])
        if not epoch:
            return 0
        limit = int(self._state[_LIMIT])
        if self.pacing == "fast":
            return limit
        elapsed = time.time_ns() - epoch
        return max(0, min(limit, int(elapsed // self.pri_ns) + 1))

    def wait_fired(self, n: int, timeout_s: float) -> bool:
        """Wait until ``n`` triggers have fired; False on timeout or if they never will."""
        deadline = time.monotonic() + timeout_s
        while True:
            if self.fired() >= n:
                return True
            if not self.will_fire(n):
                return False
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return False
            epoch = self.epoch_ns
            if epoch is None:
                time.sleep(min(remaining, 1e-3))
            else:
                due = (epoch + (n - 1) * self.pri_ns - time.time_ns()) / 1e9
                time.sleep(max(0.0, min(remaining, due)))

    def wait_finished(self, timeout_s: float) -> bool:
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
                time.sleep(min(remaining, 1e-3))
            else:
                self.wait_fired(limit, remaining)  # returns early if a stop lowers the limit

    def slave_event(self, received: int) -> int:
        """The master event index of the slave's ``received``-th trigger (0-based)."""
        event = received
        for m in sorted(self.missed):
            if m <= event:
                event += 1
        return event
