"""``ulaop process --from IN.mcap --out OUT.mcap [--iq]``: beamform every volume of a recording.

The input's frames are copied verbatim (same keys, times and bytes) and each volume whose
two halves are present gains a ``volume/bmode`` frame (and ``volume/iq`` with ``--iq``) on
the grid of the imaged box; the ``/viz`` topics are derived anew, as the recorder does.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from acquisition.config import SessionConfig
from acquisition.export import recorded_config
from acquisition.messages import Sequencer, common_header
from acquisition.progress import Progress
from acquisition.recorder_node import software_version
from processing.beamform import VolumeGrid, beamform_rf, bmode_db
from recordings import frame, topics
from recordings.mcap_io import FrameWriter, iter_frames
from recordings.replay import frame_messages
from recordings.viz import write_views

GRID_SHAPE = (48, 48, 128)  # the beamforming workload's grid (issue 4)


def imaging_grid(cfg: SessionConfig) -> VolumeGrid:
    """The imaged box of the config (receive.half_width_m, receive.depth_m) on GRID_SHAPE."""
    hw, depth = cfg.receive.half_width_m, cfg.receive.depth_m
    return VolumeGrid.spanning((-hw, hw), (-hw, hw), depth, GRID_SHAPE)


def beamform_halves(cfg: SessionConfig, halves: dict[str, np.ndarray], grid: VolumeGrid) -> np.ndarray:
    """The compounded IQ volume from each unit's block (int16 [n_tx, 256, n_samples])."""
    seq = cfg.sequence
    rf = np.empty((seq.n_tx, len(cfg.probe.elements), seq.n_samples), np.int16)
    for u in cfg.units:
        rf[:, cfg.probe.array_indices(u.elements)] = halves[u.name]
    return beamform_rf(rf, seq.fs_hz, seq.t0_s, seq.center_frequency_hz, seq.sound_speed_m_s, cfg.probe.element_positions(), seq.directions(), grid)


def process_recording(src: Path, dst: Path, with_iq: bool = False) -> int:
    """Returns the number of volumes beamformed."""
    cfg = recorded_config(src)
    grid = imaging_grid(cfg)
    rf_keys = {topics.rf(cfg.name, u.name): u.name for u in cfg.units}
    halves: dict[int, dict[str, np.ndarray]] = {}
    sequencer = Sequencer()
    done = 0
    with FrameWriter(dst, compression=cfg.recording.compression, software_version=software_version()) as out, Progress("beamforming", cfg.volumes) as bar:
        out.set_session(json.dumps(cfg.to_dict()))
        for m in frame_messages(iter_frames(src)):
            f = frame.decode(m.data)
            _write(out, m.topic, m.data, f, m.log_time_ns, m.publish_time_ns)
            unit = rf_keys.get(m.topic)
            if unit is None:
                continue
            volume = f.header["volume"]
            halves.setdefault(volume, {})[unit] = f.payload
            if len(halves[volume]) < len(cfg.units):
                continue
            vol = beamform_halves(cfg, halves.pop(volume), grid)
            stamp = time.time_ns()
            for mode, data in (("bmode", bmode_db(vol)),) + ((("iq", vol),) if with_iq else ()):
                key = topics.volume(cfg.name, mode)
                header = {**common_header("volume", cfg.name, sequencer(key), stamp), "volume": volume, "mode": mode, "origin_m": list(grid.origin_m), "spacing_m": list(grid.spacing_m), "n_tx": cfg.sequence.n_tx}
                data_bytes = frame.encode(header, data)
                _write(out, key, data_bytes, frame.decode(data_bytes, verify_crc=False), m.log_time_ns, stamp)
            done += 1
            bar.update(done)
    return done


def _write(out: FrameWriter, topic: str, data: bytes, decoded: frame.Frame, log_time_ns: int, publish_time_ns: int) -> None:
    out.write_frame(topic, data, log_time_ns, publish_time_ns)
    write_views(out, decoded, log_time_ns)
