"""``ulaop export``: a recording as HDF5 in USTB's UFF channel-data layout.

The recording's own config gives the array geometry (elements in array order, each
unit's channel map), so the export needs nothing but the file.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from acquisition.config import SessionConfig
from acquisition.config.recorded import recorded_config
from recordings import topics
from recordings.export import ArrayGeometry, ExportSummary, export_uff
from recordings.mcap_io import iter_frames
from recordings.replay import frame_messages


def array_geometry(cfg: SessionConfig) -> ArrayGeometry:
    seq = cfg.sequence
    return ArrayGeometry(
        element_positions_m=cfg.probe.element_positions(),
        element_width_m=cfg.probe.element_width_m,
        pitch_m=cfg.probe.pitch_m,
        center_frequency_hz=seq.center_frequency_hz,
        sound_speed_m_s=seq.sound_speed_m_s,
        fs_hz=seq.fs_hz,
        t0_s=seq.t0_s,
        angles_rad=np.asarray(seq.angles_rad),
        prf_hz=seq.prf_hz,
        pulse_cycles=seq.pulse_cycles,
        unit_elements={u.name: cfg.probe.array_indices(u.elements) for u in cfg.units},
    )


def export_recording(path: Path, out: Path) -> ExportSummary:
    cfg = recorded_config(path)
    rf_topics = {topics.rf(cfg.name, u.name) for u in cfg.units}
    # Two lazy passes over the file rather than one that holds every non-rf frame
    # (B-mode volumes can be most of a processed recording) until the rf is written.
    rf = ((m.topic, m.data) for m in frame_messages(iter_frames(path)) if m.topic in rf_topics)
    extra = ((m.topic, m.data) for m in frame_messages(iter_frames(path)) if m.topic not in rf_topics)
    return export_uff(rf, array_geometry(cfg), out, extra)
