"""Two-unit synchronisation: pairing the units' blocks into volumes.

A volume is one event of the master's trigger seen by every unit: its blocks carry the
same volume index and the same master-clock ``trigger_ns`` of each transmit. The
assembler never joins blocks of different events. Its bounded policy: a volume waits for
its missing halves while fewer than ``max_pending`` newer volumes have started; then it
is declared incomplete and dropped (the recording keeps the half that came). Every
abnormal case is returned as a :class:`SyncProblem` for the caller to count and log.

:class:`ClockMonitor` watches each unit's own clock against the master's trigger times
(the sync link's health): a fitted offset or drift that leaves the unit's calibration by
more than a tolerance is a problem too.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from acquisition.runtime.vocabulary import EventCode
from drivers.unit.settings import UnitSettings

# How many newer volumes a half waits for its partner: the two units' readouts drift
# apart by tens of volumes under back-pressure (55 seen in a paper session on 2 cores).
# The bound is memory: 64 x 3.5 MB of paper-sequence halves at most.
DEFAULT_MAX_PENDING = 64
# A unit's clock against the master's, beyond its calibrated offset and drift: 50 ppm is
# a crystal oscillator's worst case, so more means a wrong calibration or a failing clock.
DRIFT_TOLERANCE_PPM = 50.0
OFFSET_TOLERANCE_NS = 1000.0
MIN_FIT_SPAN_NS = 1e6  # below 1 ms of triggers, 1 ns ticks cannot resolve 50 ppm well


@dataclass(frozen=True)
class SyncProblem:
    code: EventCode  # one of acquisition.runtime.vocabulary.SYNC_PROBLEMS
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
            problems.append(SyncProblem(EventCode.LATE, volume, (unit,), f"unit {unit}: block of volume {volume} arrived after the volume was closed; dropped"))
            return done, problems
        p = self._pending.setdefault(volume, _Pending())
        if unit in p.payload:
            problems.append(SyncProblem(EventCode.DUPLICATE, volume, (unit,), f"unit {unit}: a second block for volume {volume}; the first is kept"))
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
                problems.append(_mismatch(volume, p.trigger_ns))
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
            problems.append(SyncProblem(EventCode.INCOMPLETE, v, missing, f"volume {v}: no block from unit(s) {', '.join(missing)}; the volume is dropped"))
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


def _mismatch(volume: int, trigger_ns: dict[str, tuple[int, ...]]) -> SyncProblem:
    """Halves of different events. A unit whose every transmit fired at or after the
    others' (a unit counts its own events, so one that missed a trigger fires late from
    then on) is named as the one that missed a trigger."""
    units = tuple(trigger_ns)
    earliest = tuple(min(ts) for ts in zip(*trigger_ns.values()))
    late = [u for u in units if trigger_ns[u] != earliest]
    if len(late) == 1 and all(a >= b for a, b in zip(trigger_ns[late[0]], earliest)):
        u = late[0]
        i = next(k for k, (a, b) in enumerate(zip(trigger_ns[u], earliest)) if a != b)
        return SyncProblem(
            EventCode.MISSED_TRIGGER,
            volume,
            (u,),
            f"volume {volume}: unit {u} missed a trigger (its transmit {i} fired {(trigger_ns[u][i] - earliest[i]) / 1e3:.1f} us after the other unit's); the halves are not joined",
        )
    detail = ", ".join(f"{u} {trigger_ns[u][0]}" for u in units)
    return SyncProblem(EventCode.TRIGGER_MISMATCH, volume, units, f"volume {volume}: the units' blocks belong to different triggers (first trigger_ns {detail}); dropped")


class ClockMonitor:
    """Least-squares fit, per unit, of its clock minus the master's trigger time against
    the time since the first trigger: offset (ns) and drift (ppm) beyond the unit's
    calibration (``expected``: unit -> (offset_ns, drift_ppm)). Each is reported once per
    unit when it leaves its tolerance."""

    def __init__(self, expected: dict[str, tuple[float, float]], drift_tolerance_ppm: float = DRIFT_TOLERANCE_PPM, offset_tolerance_ns: float = OFFSET_TOLERANCE_NS):
        self.expected = expected
        self.drift_tolerance_ppm = drift_tolerance_ppm
        self.offset_tolerance_ns = offset_tolerance_ns
        self._t0: int | None = None
        self._sums: dict[str, np.ndarray] = {}  # n, sx, sy, sxx, sxy (x: ns since t0, y: residual ns)
        self._span: dict[str, tuple[int, int]] = {}
        self._reported: set[tuple[str, EventCode]] = set()

    def add(self, unit: str, trigger_ns, unit_clock_ns) -> list[SyncProblem]:
        trig = np.asarray(trigger_ns, np.int64)
        if self._t0 is None:
            self._t0 = int(trig[0])
        offset_ns, drift_ppm = self.expected.get(unit, (0.0, 0.0))
        x = (trig - self._t0).astype(np.float64)  # differences in int64 first: epoch ns overflow float64's precision
        y = (np.asarray(unit_clock_ns, np.int64) - trig).astype(np.float64) - offset_ns - drift_ppm * 1e-6 * x
        sums = self._sums.setdefault(unit, np.zeros(5))
        sums += (x.size, x.sum(), y.sum(), (x * x).sum(), (x * y).sum())
        lo, hi = self._span.get(unit, (int(trig.min()), int(trig.max())))
        self._span[unit] = (min(lo, int(trig.min())), max(hi, int(trig.max())))
        return self._check(unit)

    def fit(self, unit: str) -> tuple[float, float] | None:
        """(offset ns, drift ppm) beyond the calibration, once the triggers span 1 ms."""
        lo, hi = self._span.get(unit, (0, 0))
        if hi - lo < MIN_FIT_SPAN_NS:
            return None
        n, sx, sy, sxx, sxy = self._sums[unit]
        slope = (n * sxy - sx * sy) / (n * sxx - sx * sx)
        return (sy - slope * sx) / n, slope * 1e6

    def _check(self, unit: str) -> list[SyncProblem]:
        fit = self.fit(unit)
        if fit is None:
            return []
        offset, drift = fit
        problems = []
        if abs(drift) > self.drift_tolerance_ppm and (unit, EventCode.CLOCK_DRIFT) not in self._reported:
            self._reported.add((unit, EventCode.CLOCK_DRIFT))
            problems.append(
                SyncProblem(EventCode.CLOCK_DRIFT, -1, (unit,), f"unit {unit}: clock drifts {drift:+.1f} ppm against the master beyond its calibration (tolerance {self.drift_tolerance_ppm:g} ppm)")
            )
        if abs(offset) > self.offset_tolerance_ns and (unit, EventCode.CLOCK_OFFSET) not in self._reported:
            self._reported.add((unit, EventCode.CLOCK_OFFSET))
            problems.append(
                SyncProblem(
                    EventCode.CLOCK_OFFSET, -1, (unit,), f"unit {unit}: clock is {offset / 1e3:+.2f} us off the master beyond its calibration (tolerance {self.offset_tolerance_ns / 1e3:g} us)"
                )
            )
        return problems


class Synchronizer:
    """What every consumer of both units' blocks runs: the assembler and the clock monitor."""

    def __init__(self, units: tuple[UnitSettings, ...], max_pending: int = DEFAULT_MAX_PENDING):
        self.assembler = VolumeAssembler(tuple(u.name for u in units), max_pending)
        self.clocks = ClockMonitor({u.name: (u.clock_offset_ns, u.clock_drift_ppm) for u in units})

    def add(self, unit: str, volume: int, trigger_ns, unit_clock_ns, payload: np.ndarray) -> tuple[list[tuple[int, dict[str, np.ndarray]]], list[SyncProblem]]:
        """One block (SPEC section 4 header fields): as :meth:`VolumeAssembler.add`."""
        done, problems = self.assembler.add(unit, volume, trigger_ns, payload)
        return done, problems + self.clocks.add(unit, trigger_ns, unit_clock_ns)

    def flush(self) -> list[SyncProblem]:
        return self.assembler.flush()


class TriggerCount:
    """A slave's own check that it counts the master's triggers: no partner needed.

    Each transmit's ``trigger_ns`` (the master's timecode of the trigger it fired on) is
    compared with the first one seen since the unit was (re)armed: triggers come one PRI
    apart, so event e's timecode lies ``(e - e_ref) * PRI`` after the reference event's.
    More means triggers the unit never saw: it counts every later event that many too few
    and fires each transmit that much late. The reference is fixed (not the previous
    block) so that a block delivered late is judged like any other. A trigger missed
    before the reference (the first of a run) is invisible here; the processing node's
    pairing still names it (:class:`VolumeAssembler`).
    """

    def __init__(self, pri_ns: float):
        self.pri_ns = pri_ns
        self.reset()

    def reset(self) -> None:
        """The unit was (re)armed: its count starts afresh with the next trigger."""
        self._reference: tuple[int, int] | None = None  # (event, trigger_ns)
        self.missed = 0  # the most triggers found missed so far
        self.misaligned_since: int | None = None  # the first volume found misaligned

    def add(self, volume: int, event0: int, trigger_ns) -> tuple[int, int]:
        """One block; returns (triggers it shows missed, of them newly found). A block is
        misaligned when the first is > 0; a new miss when the second is."""
        if self._reference is None:
            self._reference = (event0, int(trigger_ns[0]))
        ref_event, ref_ns = self._reference
        behind = max(round((int(t) - ref_ns) / self.pri_ns) - (event0 + i - ref_event) for i, t in enumerate(trigger_ns))
        new = max(0, behind - self.missed)
        if behind > 0 and self.misaligned_since is None:
            self.misaligned_since = volume
        self.missed = max(self.missed, behind)
        return behind, new
