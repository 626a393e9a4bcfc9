"""What a ULA-OP 256 unit does, independent of how commands and bytes reach it.

:class:`UnitStateMachine` is the command discipline of a real unit; :class:`SimulatedHardware`
is a whole simulated unit (state, trigger, clock, on-board memory, faults) serving data
from a rendered session. The simulated backend calls it in-process; the virtual USB device
of the USB backend serves the same object over the USB protocol, so both backends are
exercised against identical behaviour.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from drivers.unit import safety
from drivers.unit.interface import Block, DeviceLost, UnitFault, UnitState, UnitStateError, UnitStatus, crc32
from drivers.unit.settings import MODES, FaultSettings, LinkMode, LinkSettings, ProbeSettings, SequenceSettings, UnitSettings
from drivers.unit.trigger import TriggerLine

S = UnitState
# The commands a unit accepts, by state (anything else is refused, naming both).
ALLOWED = {
    "configure": (S.IDLE, S.CONFIGURED, S.STOPPED),
    "arm": (S.CONFIGURED, S.STOPPED),
    "start": (S.ARMED,),
    "read": (S.RUNNING, S.STOPPED),
    "stop": (S.ARMED, S.RUNNING, S.STOPPED, S.FAULT),
    # realignment after a slave missed a trigger (master: hold, resume; slave: rearm)
    "hold": (S.RUNNING,),
    "rearm": (S.RUNNING,),
    "resume": (S.RUNNING, S.STOPPED),
}
NEXT = {"configure": S.CONFIGURED, "arm": S.ARMED, "start": S.RUNNING, "stop": S.STOPPED}
UNIT_TEMPERATURE_C = 38.0  # a healthy unit's front-end temperature
OVERHEAT_TEMPERATURE_C = 61.5  # what an ``overheat`` fault drives it to


class EndpointStall(Exception):
    """The data endpoint stalled (a USB device halts it; the host must clear the halt)."""


class LinkDown(Exception):
    """The host link (the USB cable) is out until ``until`` (monotonic s); the unit keeps
    acquiring into its memory meanwhile."""

    def __init__(self, message: str, until: float):
        super().__init__(message)
        self.until = until


class UnitStateMachine:
    def __init__(self, name: str):
        self.name = name
        self.state = S.IDLE
        self.faults: tuple[str, ...] = ()

    def trip(self, fault: str) -> None:
        """The unit stops transmitting and latches the fault until it is closed."""
        self.state = S.FAULT
        self.faults += (fault,)

    def check(self, command: str) -> None:
        if self.state is S.DISCONNECTED:
            raise DeviceLost(f"unit {self.name}: disconnected")
        if self.state is S.FAULT and command != "stop":
            raise UnitFault(f"unit {self.name}: in fault ({', '.join(self.faults)}), stopped")
        if self.state not in ALLOWED[command]:
            order = {"arm": "configure it first", "start": "arm it first", "read": "start it first"}.get(command, "")
            raise UnitStateError(f"unit {self.name}: cannot {command} in state {self.state.value}" + (f" ({order})" if order else ""))

    def advance(self, command: str) -> None:
        self.check(command)
        if self.state is not S.FAULT:  # a stop leaves a tripped unit in fault
            self.state = NEXT.get(command, self.state)


@dataclass
class _Pending:
    block: Block
    release_after: int  # deliver once this many later blocks were acquired


class ChannelData(Protocol):
    """What a simulated unit plays back (``drivers.sim.cache.RenderedSession`` is one)."""

    rf: Mapping[str, np.ndarray]  # unit -> int16 [volumes, n_tx, 256, n_samples]

    @property
    def volumes(self) -> int: ...


class SimulatedHardware:
    """One simulated unit: the device side that a driver (in-process or over USB) talks to."""

    def __init__(self, name: str, rendered: ChannelData, trigger: TriggerLine, faults: FaultSettings = FaultSettings(), memory_bytes: float = LinkSettings.memory_bytes):
        self.name = name
        self.memory_bytes = memory_bytes
        self.machine = UnitStateMachine(name)
        self.rendered = rendered
        self.trigger = trigger
        self.faults = faults
        self.unit: UnitSettings | None = None
        self.sequence: SequenceSettings | None = None
        self.volumes = 0
        self.mode = LinkMode.STREAM
        self.temperature_c = UNIT_TEMPERATURE_C
        self._link_down_until = 0.0  # monotonic time the cable is back
        self._replugged: set[int] = set()
        self._next_volume = 0  # next block the unit will acquire
        self._aligned_at = 0  # a slave: the master event its own count was (re)armed at
        self._delivered = 0
        self._ready: deque[Block] = deque()
        self._late: list[_Pending] = []
        self._stalled: set[int] = set()

    # ------------------------------------------------------------------ commands
    @property
    def state(self) -> UnitState:
        return self.machine.state

    def configure(self, unit: UnitSettings, sequence: SequenceSettings, probe: ProbeSettings, volumes: int, mode: LinkMode = LinkMode.STREAM) -> None:
        self.machine.check("configure")
        if unit.name != self.name:
            raise UnitStateError(f"unit {self.name}: was given the settings of unit {unit.name}")
        safety.check_sequence(self.name, sequence, probe)  # the firmware's own check
        if mode not in MODES:
            raise UnitStateError(f"unit {self.name}: unknown acquisition mode {mode!r}")
        session_bytes = volumes * sequence.bytes_per_volume
        if mode == LinkMode.BURST and session_bytes > self.memory_bytes:
            raise UnitStateError(f"unit {self.name}: burst of {session_bytes / 1e9:.3g} GB does not fit its {self.memory_bytes / 1e9:.3g} GB memory")
        shape = self.rendered.rf[self.name].shape
        if shape[1:] != (sequence.n_tx, 256, sequence.n_samples):
            raise UnitStateError(f"unit {self.name}: sequence does not match the simulated session (volumes of {shape[1:]})")
        self.unit, self.sequence, self.volumes, self.mode = unit, sequence, volumes, mode
        self.machine.advance("configure")

    def arm(self) -> None:
        self.machine.check("arm")
        self._next_volume = self._delivered = self._aligned_at = 0
        self._ready.clear()
        self._late.clear()
        self._stalled.clear()  # a stall or replug fault happens once per run
        self._replugged.clear()
        if not self.unit.is_master:
            self.trigger.slave_armed(True)
        self.machine.advance("arm")

    def start(self) -> None:
        self.machine.check("start")
        if self.unit.is_master:
            if not self.trigger.is_slave_armed:
                raise UnitStateError(f"unit {self.name}: the slave is not armed; arm it before the master starts, or its first triggers are lost")
            self.trigger.start(self.volumes * self.sequence.n_tx)
        self.machine.advance("start")

    def stop(self) -> None:
        self.machine.check("stop")
        if self.unit.is_master:
            self.trigger.stop()
        else:
            self.trigger.slave_armed(False)
        self.machine.advance("stop")

    def hold(self) -> int:
        """Master: stop firing after the last transmit of the volume being fired; returns
        that volume (-1 if none had started). Idempotent while holding."""
        self._check_role("hold", master=True)
        try:
            at = self.trigger.hold(self.sequence.n_tx)
        except ValueError as exc:
            raise UnitStateError(f"unit {self.name}: cannot hold: {exc}") from None
        return at // self.sequence.n_tx - 1

    @property
    def held_after(self) -> int | None:
        """Master: the volume after which it holds, or None when it is not holding."""
        at = self.trigger.holding_at
        return None if at is None or not self.unit.is_master else at // self.sequence.n_tx - 1

    def rearm(self, volume: int) -> None:
        """Slave: restart its own event count aligned with the master's at ``volume``'s
        first trigger, and acquire on from that volume (volumes between are never
        acquired). A real unit is re-armed while the line is quiet, so the master must be
        holding at exactly that trigger: re-armed while triggers flow, it could not know
        which one is the first of ``volume``. ``volume == volumes`` ends the run."""
        self._check_role("rearm", master=False)
        n_tx = self.sequence.n_tx
        if not self._next_volume <= volume <= self.volumes:
            raise UnitStateError(f"unit {self.name}: cannot re-arm at volume {volume}: it is at volume {self._next_volume} of {self.volumes}")
        if self.trigger.holding_at != volume * n_tx:
            held = self.trigger.holding_at
            where = "is not holding" if held is None else f"holds at event {held}"
            raise UnitStateError(f"unit {self.name}: cannot re-arm at volume {volume}: the master {where}, not at that volume's first trigger (event {volume * n_tx}); hold it first")
        self._next_volume = volume
        self._aligned_at = volume * n_tx

    def resume(self) -> None:
        """Master: fire on after a hold (no-op when not holding)."""
        self._check_role("resume", master=True)
        self.trigger.resume()

    def _check_role(self, command: str, master: bool) -> None:
        self.machine.check(command)
        if self.unit.is_master != master:
            who = "the master" if master else "a slave"
            raise UnitStateError(f"unit {self.name}: cannot {command}: only {who} does (this unit is the {self.unit.role})")

    def disconnect(self) -> None:
        self.machine.state = S.DISCONNECTED

    def link_up(self) -> bool:
        """False while a ``replug`` fault has the cable out."""
        return time.monotonic() >= self._link_down_until

    # ------------------------------------------------------------------ data
    def next_block(self, timeout_s: float) -> Block | None:
        """The next block from the unit's memory, waiting up to ``timeout_s`` for it.

        Raises EndpointStall (once per ``stall`` fault), LinkDown (while a ``replug``
        fault has the cable out), DeviceLost, UnitFault."""
        self.machine.check("read")
        deadline = time.monotonic() + timeout_s
        if not self.link_up():
            raise LinkDown(f"unit {self.name}: link down", self._link_down_until)
        if self.mode == LinkMode.BURST and not self.trigger.wait_finished(timeout_s, self.unit.is_master):
            return None  # a burst is downloaded once the whole session is in memory
        while not self._ready:
            if self._next_volume >= self.volumes:
                self._flush_late()
                break
            volume = self._next_volume
            if (self.name, volume) in self.faults.disconnect:
                self.disconnect()
                raise DeviceLost(f"unit {self.name}: disconnected at volume {volume}")
            if (self.name, volume) in self.faults.overheat:
                self._overheat(volume)
            replug = [s for (u, v, s) in self.faults.replug if (u, v) == (self.name, volume)]
            if replug and volume not in self._replugged:
                self._replugged.add(volume)
                self._link_down_until = time.monotonic() + replug[0]
                raise LinkDown(f"unit {self.name}: link down at volume {volume}", self._link_down_until)
            if (self.name, volume) in self.faults.stall and volume not in self._stalled:
                self._stalled.add(volume)  # the data endpoint stalls once
                raise EndpointStall(f"unit {self.name}: data endpoint stalled at volume {volume}")
            block = self._acquire(volume, max(0.0, deadline - time.monotonic()))
            if block is None:
                return None
            self._next_volume += 1
            late = [n for (u, v, n) in self.faults.late if (u, v) == (self.name, volume)]
            if (self.name, volume) in self.faults.drop:
                pass
            elif late:
                self._late.append(_Pending(block, volume + late[0]))
            else:
                self._ready.append(block)
            # After this volume's own block, so a block n late follows n later blocks.
            self._release_late()
        if not self._ready:
            return None
        self._delivered += 1
        return self._ready.popleft()

    def exhausted(self) -> bool:
        """Every block this run will produce has been delivered."""
        if self._ready or self._late:
            return False
        return self._next_volume >= self.volumes or not self.trigger.will_fire(self._events(self._next_volume)[-1] + 1)

    def _overheat(self, volume: int) -> None:
        self.temperature_c = OVERHEAT_TEMPERATURE_C
        self.machine.trip("over_temperature")
        if self.unit.is_master:
            self.trigger.stop()  # no more triggers: the slave's acquisition ends too
        raise UnitFault(f"unit {self.name}: over-temperature ({self.temperature_c:.1f} C, limit {safety.MAX_TEMPERATURE_C:g} C) at volume {volume}; stopped transmitting")

    def _events(self, volume: int) -> list[int]:
        """The master events at which this unit fires the transmits of its ``volume``:
        a unit counts its own events, so a slave that missed a trigger fires late (until
        it is re-armed)."""
        first = volume * self.sequence.n_tx
        return [first + i if self.unit.is_master else self.trigger.slave_event(first + i, self._aligned_at) for i in range(self.sequence.n_tx)]

    def _acquire(self, volume: int, timeout_s: float) -> Block | None:
        n_tx = self.sequence.n_tx
        first = volume * n_tx
        events = self._events(volume)
        if not self.trigger.wait_fired(events[-1] + 1, timeout_s, self.unit.is_master):
            return None
        # A unit fires its own sequence by its own event count; a slave that missed a
        # trigger thus fires angle i during the master's event i + 1. Past the rendered
        # volumes the scene loops (a soak session renders a few and plays them on).
        sources = [(event // n_tx) % self.rendered.volumes for event in events]
        corrupt = (self.name, volume) in self.faults.corrupt
        rendered = self.rendered.rf[self.name]
        if len(set(sources)) == 1 and not corrupt:
            data = rendered[sources[0]]  # one rendered volume in order: the block as it is, read-only, no copy
        else:
            data = np.empty((n_tx, 256, self.sequence.n_samples), np.int16)
            for i, src_volume in enumerate(sources):
                data[i] = rendered[src_volume, i]
        crc = crc32(data)
        if corrupt:
            data.reshape(-1).view(np.uint8)[data.nbytes // 2] ^= 0xFF  # damaged after the CRC
        trigger_ns = tuple(self.trigger.trigger_ns(e) for e in events)
        epoch = self.trigger.epoch_ns
        drift = self.faults.drift_ppm.get(self.name, 0.0)
        clock = tuple(self.unit.clock_ns(t, epoch) + round(drift * 1e-6 * (t - epoch)) for t in trigger_ns)
        return Block(
            unit=self.name,
            volume=volume,
            event0=first,
            tx_index=tuple(range(n_tx)),
            trigger_ns=trigger_ns,
            unit_clock_ns=clock,
            fs_hz=self.sequence.fs_hz,
            t0_s=self.sequence.t0_s,
            data=data,
            crc32=crc,
        )

    def _release_late(self) -> None:
        for p in list(self._late):
            if self._next_volume > p.release_after:
                self._ready.append(p.block)
                self._late.remove(p)

    def _flush_late(self) -> None:
        self._ready.extend(p.block for p in self._late)
        self._late.clear()

    def status(self) -> UnitStatus:
        """Counters; the backlog counts volumes whose triggers have fired but that are
        still in the unit's memory (a reader that falls behind shows here first)."""
        fired_volumes = 0
        if self.sequence is not None and self.state in (S.RUNNING, S.STOPPED):
            fired_volumes = min(self.volumes, self.trigger.fired() // self.sequence.n_tx)
        waiting = max(0, fired_volumes - self._next_volume)
        return UnitStatus(
            unit=self.name,
            state=self.state,
            volumes_acquired=max(self._next_volume, fired_volumes),
            blocks_delivered=self._delivered,
            backlog=waiting + len(self._ready) + len(self._late),
            temperature_c=self.temperature_c,
            faults=self.machine.faults,
            run_complete=self.state in (S.RUNNING, S.STOPPED) and self.exhausted(),
        )
