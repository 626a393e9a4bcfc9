"""The driver interface every ULA-OP 256 backend implements (simulated, USB).

One unit's life: ``configure`` -> ``arm`` -> ``start`` -> ``read_block`` ... -> ``stop``.
Out-of-order commands are refused with :class:`UnitStateError`; the slave must be armed
before the master starts, since the master's first trigger would otherwise be lost.
"""

from __future__ import annotations

import abc
import enum
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType

import numpy as np
from isal.isal_zlib import crc32 as _isal_crc32

from drivers.unit import safety
from drivers.unit.settings import LinkMode, ProbeSettings, SequenceSettings, UnitSettings


class UnitState(enum.Enum):
    DISCONNECTED = "disconnected"
    IDLE = "idle"
    CONFIGURED = "configured"
    ARMED = "armed"
    RUNNING = "running"
    STOPPED = "stopped"
    FAULT = "fault"


class UnitError(RuntimeError):
    """A unit-level failure; the message names the unit."""


class UnitStateError(UnitError):
    """A command given in a state where the unit cannot accept it."""


class DeviceLost(UnitError):
    """The unit disappeared (unplugged, powered off, link down)."""


class UnitFault(UnitError):
    """The unit reported a fault (over-temperature, transmit fault) and stopped."""


class BlockCorrupt(UnitError):
    """A block arrived whose payload does not match the unit's CRC; it is not delivered."""

    def __init__(self, unit: str, volume: int, expected: int, actual: int):
        self.unit, self.volume = unit, volume
        super().__init__(f"unit {unit}: block of volume {volume} is corrupt (CRC 0x{actual:08x}, unit sent 0x{expected:08x})")


@dataclass(frozen=True)
class Block:
    """One volume's channel data from one unit, with the header fields of SPEC section 4."""

    unit: str
    volume: int
    event0: int  # first transmit event of the block, counted by the unit
    tx_index: tuple[int, ...]
    trigger_ns: tuple[int, ...]  # master-clock time of each event's trigger
    unit_clock_ns: tuple[int, ...]  # this unit's clock at each trigger
    fs_hz: float
    t0_s: float
    data: np.ndarray  # int16 [n_tx, 256, n_samples], hardware delays already removed
    crc32: int  # computed by the unit over ``data`` as it left its memory


def crc32(data: np.ndarray) -> int:
    """The unit's block CRC: CRC-32 (IEEE 802.3, zlib's value) of the data's bytes in C
    order (isal: ~10x zlib's speed on 3.5 MB blocks)."""
    return _isal_crc32(np.ascontiguousarray(data).reshape(-1).view(np.uint8)) & 0xFFFFFFFF


def verified(block: Block | None) -> Block | None:
    """The block if its payload matches the unit's CRC (checked on the host, for every backend)."""
    if block is not None:
        actual = crc32(block.data)
        if actual != block.crc32:
            raise BlockCorrupt(block.unit, block.volume, block.crc32, actual)
    return block


@dataclass(frozen=True)
class UnitStatus:
    unit: str
    state: UnitState
    volumes_acquired: int
    blocks_delivered: int
    backlog: int  # blocks acquired and waiting in the unit's memory
    temperature_c: float
    faults: tuple[str, ...] = ()
    run_complete: bool = False  # every block this run will produce has been delivered


class UnitDriver(abc.ABC):
    """A ULA-OP 256 unit, as the acquisition layer sees it.

    The checks every backend shares run here, once: ``configure``, ``read_block`` and
    ``rearm`` check, then call the backend's hook (``_configure``, ``_read_block``,
    ``_rearm``); a backend implements those hooks and the other abstract methods.
    """

    name: str
    link_counters: Mapping[str, int] = MappingProxyType({})  # the link's recoveries, by kind (USB)

    def configure(self, unit: UnitSettings, sequence: SequenceSettings, probe: ProbeSettings, volumes: int, mode: LinkMode = LinkMode.STREAM) -> None:
        """Check the sequence against the probe's limits (:mod:`drivers.unit.safety`), then load
        it and the receive settings (idle or stopped -> configured). ``mode``: ``STREAM``
        (blocks as they are acquired) or ``BURST`` (the whole session into the unit's
        memory first). Nothing that was not checked here can be armed."""
        safety.check_sequence(self.name, sequence, probe)
        self._configure(unit, sequence, probe, volumes, mode)

    @abc.abstractmethod
    def _configure(self, unit: UnitSettings, sequence: SequenceSettings, probe: ProbeSettings, volumes: int, mode: LinkMode) -> None:
        """The backend's load of the settings, the sequence already checked."""

    @abc.abstractmethod
    def arm(self) -> None:
        """Prepare to acquire on the next trigger (configured -> armed)."""

    @abc.abstractmethod
    def start(self) -> None:
        """Master: begin emitting triggers at the PRF. Slave: follow the trigger input.

        (armed -> running). A master refuses to start before its slave is armed.
        """

    def read_block(self, timeout_s: float) -> Block | None:
        """The next block, in order; None if none arrived within ``timeout_s``.

        Raises DeviceLost, UnitFault, BlockCorrupt (the block is skipped, the unit keeps
        running).
        """
        return verified(self._read_block(timeout_s))

    @abc.abstractmethod
    def _read_block(self, timeout_s: float) -> Block | None:
        """The backend's next block (or None), as received: ``read_block`` checks its CRC."""

    @abc.abstractmethod
    def stop(self) -> None:
        """Stop acquiring (running or armed -> stopped); blocks already read stay valid."""

    # A slave that missed a trigger fires every later transmit one event late. It is put
    # right at a volume boundary: the master holds, the slave is re-armed aligned at the
    # next volume, the master resumes (``acquisition.nodes.realign``).
    @abc.abstractmethod
    def hold(self) -> int:
        """Master, running: fire the rest of the volume being fired, then no trigger until
        :meth:`resume`. Returns that volume, the last one fired (-1 if none had started);
        the same while already holding. A slave refuses (UnitStateError)."""

    def rearm(self, volume: int) -> None:
        """Slave, running, with the master holding at ``volume``'s first trigger: restart
        its event count aligned with the master's there and acquire on from ``volume``
        (the volumes before it that it had not acquired never arrive). A master refuses."""
        if isinstance(volume, bool) or not isinstance(volume, int) or volume < 0:
            raise UnitStateError(f"unit {self.name}: rearm: volume must be a non-negative integer, got {volume!r}")
        self._rearm(volume)

    @abc.abstractmethod
    def _rearm(self, volume: int) -> None:
        """The backend's re-arm, ``volume`` checked."""

    @abc.abstractmethod
    def resume(self) -> None:
        """Master: fire on after :meth:`hold` (nothing happens when it is not holding)."""

    @abc.abstractmethod
    def status(self) -> UnitStatus:
        """State, counters and health."""

    @abc.abstractmethod
    def close(self) -> None:
        """Release the unit (any state -> disconnected); safe to call twice."""

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
