"""What a unit (and its simulator) is told to do: frozen, validated, SI units.

These are built once from the session config (``acquisition.config``) and are all the
driver layer ever sees; nothing here parses files. A field made with :func:`setting` also
says which values its config key takes (``acquisition.config`` reads every key of a table
by its field's type, default and rule).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import MISSING, dataclass, field
from enum import StrEnum

import numpy as np

from processing import acoustics, probe

MASTER_CLOCK_HZ = 78.125e6  # ULA-OP 256 sampling clock; receive rates are this / integer
CHANNELS_PER_UNIT = 256


def setting(default=MISSING, *, check: Callable | None = None, why: str = "", factory=MISSING, read: Callable | None = None):
    """A settings field with its config key's rule: ``check`` (value -> bool) is the range
    it must fall in (``why`` says why, in the error), ``read`` replaces the reader its type
    implies."""
    return field(default=default, default_factory=factory, metadata={"check": check, "why": why, "read": read})


# The choices of the unit and simulator settings. StrEnum members are their strings (in
# comparisons, JSON and the config), so a typo in a name fails at import, not silently.
class Role(StrEnum):
    MASTER = "master"  # generates the trigger
    SLAVE = "slave"  # fires on the master's trigger


class Backend(StrEnum):
    SIM = "sim"  # the simulated device, in-process
    USB = "usb"  # a unit over USB (or a virtual device behind pyusb)


class LinkMode(StrEnum):
    AUTO = "auto"
    STREAM = "stream"  # live over the link
    BURST = "burst"  # into the unit's memory, downloaded after


class Pacing(StrEnum):
    REALTIME = "realtime"  # triggers at the PRF
    FAST = "fast"  # as fast as the host takes the data


class Scene(StrEnum):
    POINTS = "points"
    WIRE = "wire"
    SPECKLE = "speckle"
    PAPER = "paper"


class ProbeMotion(StrEnum):
    NONE = "none"
    HANDHELD = "handheld"


class BubbleModel(StrEnum):
    MARMOTTANT = "marmottant"
    LINEAR = "linear"


@dataclass(frozen=True)
class ProbeSettings:
    pitch_m: float
    grid: tuple[int, int]
    center_frequency_hz: float
    elements: tuple[int, ...]  # 512 grid indices, the order is the array's element order
    max_voltage_v: float
    element_width_m: float
    tx_sensitivity_pa_per_v: float  # peak pressure in the field per volt of drive
    max_prf_hz: float = 50000.0  # the probe's firing-rate limit (element heating); set from its datasheet

    def element_positions(self, elements=None) -> np.ndarray:
        """[n, 3] float64 positions (m) of ``elements`` (default: all of the array's)."""
        idx = self.elements if elements is None else elements
        return probe.element_positions(np.asarray(idx), self.pitch_m, self.grid)

    def array_indices(self, elements) -> list[int]:
        """Position in the array's element order of each given grid index: where unit
        channel c lands when both units' channels are merged into 512 elements."""
        index = {g: k for k, g in enumerate(self.elements)}
        return [index[g] for g in elements]

    @property
    def aperture_radius_m(self) -> float:
        return probe.aperture_radius(np.asarray(self.elements), self.pitch_m, self.grid)


@dataclass(frozen=True)
class SequenceSettings:
    """Transmit sequence and receive window shared by both units."""

    angles_rad: tuple[tuple[float, float], ...]
    prf_hz: float
    pulse_cycles: float
    center_frequency_hz: float
    voltage_v: float
    sound_speed_m_s: float
    fs_hz: float
    t0_s: float
    n_samples: int

    @property
    def n_tx(self) -> int:
        return len(self.angles_rad)

    @property
    def bytes_per_volume(self) -> int:
        """One unit's channel data of one volume: n_tx x 256 channels x n_samples int16."""
        return self.n_tx * CHANNELS_PER_UNIT * self.n_samples * 2

    @property
    def volume_rate_hz(self) -> float:
        return self.prf_hz / self.n_tx

    @property
    def pri_ns(self) -> float:
        return 1e9 / self.prf_hz

    def directions(self) -> np.ndarray:
        return acoustics.plane_wave_directions(np.asarray(self.angles_rad))

    @property
    def wavelength_m(self) -> float:
        return acoustics.wavelength_m(self.center_frequency_hz, self.sound_speed_m_s)


@dataclass(frozen=True, kw_only=True)
class UnitSettings:
    name: str  # "A" or "B"
    role: Role
    backend: Backend = Backend.SIM
    elements: tuple[int, ...]  # 256 grid indices: channel c drives elements[c]
    serial: str | None = None
    clock_offset_ns: float = 0.0  # this unit's clock minus the master's at the session start
    clock_drift_ppm: float = setting(0.0, check=lambda v: abs(v) < 1e4)  # rate error of this unit's clock against the master's
    virtual_device: bool = False  # backend "usb" only: a virtual device stands in for the unit

    @property
    def is_master(self) -> bool:
        return self.role == Role.MASTER

    @property
    def simulated(self) -> bool:
        """Its channel data come from the simulator (backend "sim", or a virtual USB device)."""
        return self.backend == Backend.SIM or self.virtual_device

    def clock_ns(self, master_ns: int, epoch_ns: int) -> int:
        """This unit's clock reading when the master's reads ``master_ns``."""
        elapsed = master_ns - epoch_ns
        return int(master_ns + round(self.clock_offset_ns + self.clock_drift_ppm * 1e-6 * elapsed))


@dataclass(frozen=True)
class SimSettings:
    scene: Scene = Scene.POINTS
    points_m: tuple[tuple[float, float, float], ...] = ((0.0, 0.0, 0.02),)
    motion: ProbeMotion = ProbeMotion.NONE
    motion_peak_m: float = setting(384e-6, check=lambda v: 0 <= v < 0.01)  # peak displacement of the field centre over 1 s
    snr_db: float = setting(40.0, check=lambda v: -20 <= v <= 90, why="int16 holds about 90 dB")  # peak channel amplitude of volume 0 over the noise RMS
    seed: int = 1
    bubble_model: BubbleModel = BubbleModel.MARMOTTANT
    bubble_gain_db: float = setting(20.0, check=lambda v: -40 <= v <= 60)  # bubble echo peak over a unit tissue scatterer's
    speckle_density_per_mm3: float = setting(6.0, check=lambda v: 0 <= v <= 100)
    pacing: Pacing = Pacing.REALTIME
    loop_volumes: int = setting(0, check=lambda v: v >= 0)  # > 0: render only this many volumes and play them in a loop (long soak sessions)
    cache_dir: str | None = None  # default: $ULAOP_CACHE or ~/.cache/ulaop-stream


@dataclass(frozen=True)
class FaultSettings:
    """Faults injected into the unit backends, for rehearsal and tests.

    Each list entry names a unit and the volume at which the fault happens.
    """

    drop: tuple[tuple[str, int], ...] = ()  # the block of (unit, volume) never arrives
    corrupt: tuple[tuple[str, int], ...] = ()  # its payload is damaged after the CRC
    slave_missed_triggers: tuple[int, ...] = ()  # transmit events the slave does not see
    late: tuple[tuple[str, int, int], ...] = ()  # (unit, volume, n): delivered n volumes late
    stall: tuple[tuple[str, int], ...] = ()  # the data endpoint stalls once at that volume
    disconnect: tuple[tuple[str, int], ...] = ()  # the unit vanishes at that volume, for good
    replug: tuple[tuple[str, int, float], ...] = ()  # (unit, volume, s): link down that long, then back
    overheat: tuple[tuple[str, int], ...] = ()  # the unit overheats at that volume and stops
    drift_ppm: dict[str, float] = field(default_factory=dict)  # extra clock drift per unit


MODES = (LinkMode.STREAM, LinkMode.BURST)  # what a unit runs in (auto chooses one)


@dataclass(frozen=True)
class LinkSettings:
    """How channel data leave a unit: ``stream`` (live over the link, which must carry the
    unit's data rate) or ``burst`` (the session into on-board memory, downloaded after)."""

    mode: LinkMode = LinkMode.AUTO
    bandwidth_bytes_s: float = setting(4.0e8, check=lambda v: v > 0)  # sustained bulk-IN rate per unit (USB 3.0 in practice)
    memory_bytes: float = setting(8.0e10, check=lambda v: v > 0)  # a ULA-OP 256's on-board acquisition memory

    def choose(self, rate_bytes_s: float, session_bytes: float) -> LinkMode:
        """The mode for a unit producing ``rate_bytes_s`` and ``session_bytes`` in all
        (``auto``: stream if the link carries it, else burst). ValueError, with the
        numbers, if the requested mode (or, for auto, neither) fits."""
        stream_fits = rate_bytes_s <= self.bandwidth_bytes_s
        burst_fits = session_bytes <= self.memory_bytes
        stream_why = f"stream needs {rate_bytes_s / 1e9:.3g} GB/s per unit, the link carries {self.bandwidth_bytes_s / 1e9:.3g} GB/s"
        burst_why = f"burst needs {session_bytes / 1e9:.3g} GB per unit, the unit holds {self.memory_bytes / 1e9:.3g} GB"
        if self.mode == LinkMode.STREAM and not stream_fits:
            raise ValueError(stream_why)
        if self.mode == LinkMode.BURST and not burst_fits:
            raise ValueError(burst_why)
        if self.mode == LinkMode.AUTO:
            if not (stream_fits or burst_fits):
                raise ValueError(f"fits neither mode: {stream_why}; {burst_why}")
            return LinkMode.STREAM if stream_fits else LinkMode.BURST
        return self.mode
