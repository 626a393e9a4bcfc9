"""The simulated backend: the driver interface over in-process simulated hardware.

Only the IO differs from the USB backend: here a command is a method call on the
:class:`~drivers.unit.device_model.SimulatedHardware`; there it is a USB transfer served by the
same model. The driver-side checks (CRC of every block, state errors) are the same.
"""

from __future__ import annotations

import time

from drivers.sim.cache import RenderedSession
from drivers.unit.device_model import EndpointStall, LinkDown, SimulatedHardware
from drivers.unit.interface import Block, UnitDriver, UnitState, UnitStatus
from drivers.unit.settings import FaultSettings, LinkMode, LinkSettings, Pacing, ProbeSettings, SequenceSettings, UnitSettings
from drivers.unit.trigger import TriggerLine


class SimulatedUnit(UnitDriver):
    def __init__(self, hardware: SimulatedHardware):
        self.hardware = hardware
        self.name = hardware.name

    def _configure(self, unit: UnitSettings, sequence: SequenceSettings, probe: ProbeSettings, volumes: int, mode: LinkMode) -> None:
        self.hardware.configure(unit, sequence, probe, volumes, mode)

    def arm(self) -> None:
        self.hardware.arm()

    def start(self) -> None:
        self.hardware.start()

    def _read_block(self, timeout_s: float) -> Block | None:
        try:
            return self.hardware.next_block(timeout_s)
        except EndpointStall:
            return None  # in process there is no endpoint to halt: the data just wait
        except LinkDown as down:
            time.sleep(max(0.0, min(timeout_s, down.until - time.monotonic())))  # nor a cable
            return None

    def stop(self) -> None:
        self.hardware.stop()

    def hold(self) -> int:
        return self.hardware.hold()

    def _rearm(self, volume: int) -> None:
        self.hardware.rearm(volume)

    def resume(self) -> None:
        self.hardware.resume()

    def status(self) -> UnitStatus:
        return self.hardware.status()

    def close(self) -> None:
        if self.hardware.state is not UnitState.DISCONNECTED:
            if self.hardware.state in (UnitState.ARMED, UnitState.RUNNING, UnitState.FAULT):
                self.hardware.stop()
            self.hardware.disconnect()


def simulated_hardware(
    units: tuple[UnitSettings, ...], rendered: RenderedSession, prf_hz: float, pacing: Pacing, faults: FaultSettings = FaultSettings(), sync_path=None, memory_bytes: float = LinkSettings.memory_bytes
) -> dict[str, SimulatedHardware]:
    """Simulated units joined by one trigger line (the sync cable), as the hardware that
    either backend drives.

    ``sync_path``: the file that carries the trigger line between processes, when each
    unit runs in its own driver process (pass that process's unit alone).
    """
    line = TriggerLine(prf_hz, pacing, faults.slave_missed_triggers, shared_path=sync_path)
    return {u.name: SimulatedHardware(u.name, rendered, line, faults, memory_bytes) for u in units}


def simulated_units(*args, **kwargs) -> dict[str, SimulatedUnit]:
    """The simulated backend's drivers for :func:`simulated_hardware`'s units."""
    return {name: SimulatedUnit(hw) for name, hw in simulated_hardware(*args, **kwargs).items()}
