"""What a valid config implies: the host's compute backend, the link mode, rates and sizes."""

from __future__ import annotations

from typing import TYPE_CHECKING

from acquisition.config._tables import ConfigError
from drivers.unit.settings import LinkMode
from processing import acoustics
from processing.backends import resolve_backend
from processing.beamform import VolumeGrid

if TYPE_CHECKING:
    from acquisition.config._schema import SessionConfig


def compute_backend(cfg: SessionConfig, backend: str | None = None) -> str:
    """``"cpu"`` or ``"cuda"``: where this session's volumes are beamformed on this host
    (``backend``, or ``processing.backend``, with "auto" settled). Not part of
    :func:`validate`: a config stays valid on hosts without its GPU (a recording made on
    one is read anywhere); running it there is a :class:`ConfigError` naming the key."""
    try:
        return resolve_backend(backend or cfg.processing.backend)
    except ValueError as exc:
        raise ConfigError("processing.backend", str(exc).removeprefix("backend: ") + '; use backend = "auto" or "cpu" on this host', f"session {cfg.name!r}") from None


def acquisition_mode(cfg: SessionConfig) -> LinkMode:
    """``stream`` or ``burst``: how this session's channel data leave the units."""
    fig = derived_figures(cfg)
    return cfg.link.choose(fig["rate_per_unit_bytes_s"], fig["session_bytes"] / len(cfg.units))


# --------------------------------------------------------------------------- derived figures
def derived_figures(cfg: SessionConfig) -> dict[str, float]:
    """What the config implies for the hardware, the link and the host (SI units)."""
    seq = cfg.sequence
    bytes_per_volume_unit = seq.bytes_per_volume
    t_end = seq.t0_s + seq.n_samples / seq.fs_hz
    event = acoustics.event_duration_s(seq.directions(), cfg.probe.element_positions(), seq.sound_speed_m_s, t_end)
    return {
        "n_samples": seq.n_samples,
        "t0_s": seq.t0_s,
        "window_end_s": t_end,
        "event_duration_s": event,
        "pri_s": 1.0 / seq.prf_hz,
        "max_prf_hz": 1.0 / event,
        "volume_rate_hz": seq.volume_rate_hz,
        "bytes_per_volume_per_unit": bytes_per_volume_unit,
        "rate_per_unit_bytes_s": bytes_per_volume_unit * seq.volume_rate_hz,
        "rate_total_bytes_s": bytes_per_volume_unit * seq.volume_rate_hz * len(cfg.units),
        "session_bytes": bytes_per_volume_unit * len(cfg.units) * cfg.volumes,
        "session_duration_s": cfg.volumes / seq.volume_rate_hz,
    }


def processing_grid(cfg: SessionConfig) -> VolumeGrid:
    """The processing node's grid: ``[processing]``'s roi (default: the imaged box of
    ``[receive]``), first and last voxel centres on its bounds, at ``voxel_m``."""
    return _box_grid(cfg, cfg.processing.voxel_m)


def motion_grid(cfg: SessionConfig) -> VolumeGrid:
    """The same box at ``motion_voxel_m`` (default: the processing grid itself)."""
    return _box_grid(cfg, cfg.processing.motion_voxel_m or cfg.processing.voxel_m)


def _box_grid(cfg: SessionConfig, voxel_m: tuple[float, float, float]) -> VolumeGrid:
    p, rx = cfg.processing, cfg.receive
    bounds = (p.roi_x_m or (-rx.half_width_m, rx.half_width_m), p.roi_y_m or (-rx.half_width_m, rx.half_width_m), p.roi_z_m or rx.depth_m)
    shape = tuple(int(round((hi - lo) / d)) + 1 for (lo, hi), d in zip(bounds, voxel_m))
    return VolumeGrid.spanning(*bounds, shape)


# What a recording holds beyond the channel data. Upper bounds, without compression (noisy
# channel data barely compress): a frame's JSON header and padding and MCAP's message
# record and index entry; truth, motion, pose, localizations, events and their /viz views
# per volume (tens of bubbles, a few hundred localizations); every node's status at 1 Hz.
RF_FRAME_OVERHEAD_BYTES = 2048  # + 64 per transmit: its trigger_ns and unit_clock_ns
SMALL_TOPICS_BYTES_PER_VOLUME = 16 * 1024
STATUS_BYTES_PER_S = 16 * 1024
RESULT_FRAME_OVERHEAD_BYTES = 4096  # the b-mode volume's and its three MIP images'


def expected_recording_bytes(cfg: SessionConfig, volumes: int | None = None) -> int:
    """The size a live recording of ``volumes`` (default: all) of this session may reach.

    The channel data (``derived_figures``' ``session_bytes``), their framing, the small
    topics (truth, motion, localizations, status, events) and, with ``[processing]``
    enabled, one float32 b-mode volume on the processing box and its three mono8 MIPs
    per volume (an upper bound: the live node skips volumes to keep up).
    """
    volumes = cfg.volumes if volumes is None else volumes
    seq = cfg.sequence
    per_volume = len(cfg.units) * (seq.bytes_per_volume + RF_FRAME_OVERHEAD_BYTES + 64 * seq.n_tx) + SMALL_TOPICS_BYTES_PER_VOLUME
    if cfg.processing.enabled:
        nx, ny, nz = processing_grid(cfg).shape
        per_volume += 4 * nx * ny * nz + nz * nx + nz * ny + ny * nx + RESULT_FRAME_OVERHEAD_BYTES
    return int(volumes * per_volume + STATUS_BYTES_PER_S * volumes / seq.volume_rate_hz)
