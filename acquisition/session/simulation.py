"""Simulated sessions: the config's physics, rendered once, played by two simulated units."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from acquisition.config import SessionConfig
from acquisition.runtime import messages
from drivers.sim.backend import SimulatedUnit, simulated_units
from drivers.sim.cache import RenderedSession, render_session
from drivers.sim.simulator import SessionPhysics
from drivers.unit.interface import Block, BlockCorrupt
from recordings.vocabulary import FrameKind


def session_physics(cfg: SessionConfig) -> SessionPhysics:
    return SessionPhysics(
        probe=cfg.probe,
        sequence=cfg.sequence,
        units=cfg.units,
        sim=cfg.sim,
        volumes=min(cfg.volumes, cfg.sim.loop_volumes) if cfg.sim.loop_volumes else cfg.volumes,
        depth_m=cfg.receive.depth_m,
        half_width_m=cfg.receive.half_width_m,
    )


def render(cfg: SessionConfig, progress: Callable[[int, int], None] | None = None) -> RenderedSession:
    """The session's channel data and truth, from the cache or rendered now."""
    return render_session(session_physics(cfg), progress=progress)


def start_units(cfg: SessionConfig, rendered: RenderedSession, pacing: str | None = None) -> dict[str, SimulatedUnit]:
    """Both simulated units configured, armed in the required order (slave first), started."""
    units = simulated_units(cfg.units, rendered, cfg.sequence.prf_hz, pacing or cfg.sim.pacing, cfg.faults)
    for u in cfg.units:
        units[u.name].configure(u, cfg.sequence, cfg.probe, cfg.volumes)
    slave, master = [u.name for u in cfg.units if not u.is_master], cfg.master.name
    for name in slave + [master]:
        units[name].arm()
    for name in slave + [master]:
        units[name].start()
    return units


@dataclass
class SimulateSummary:
    volumes: int
    frames: int
    corrupt: list
    render_s: float
    playback_s: float


def simulate_to_dir(cfg: SessionConfig, out: Path, progress: Callable[[int, int], None] | None = None) -> SimulateSummary:
    """``ulaop simulate``: render the session and write SPEC section 8's frame files."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(cfg.to_json())
    t = time.perf_counter()
    rendered = render(cfg, progress)
    render_s = time.perf_counter() - t
    t = time.perf_counter()
    units = start_units(cfg, rendered, pacing="fast")
    seq = messages.Sequencer()
    frames, corrupt = 0, []
    for name, unit in units.items():
        while True:
            try:
                block: Block | None = unit.read_block(timeout_s=1.0)
            except BlockCorrupt as exc:
                corrupt.append((exc.unit, exc.volume))
                continue
            if block is None:
                break
            common = messages.common_header(FrameKind.RF, cfg.name, seq(f"rf/{name}"), block.trigger_ns[0])
            _write(out / f"rf-{name}-{block.volume}.ulaf", messages.rf_frame(common, block))
            frames += 1
    for k in range(cfg.volumes):
        pose, rows = rendered.truth(k)
        _write(out / f"truth-{k}.ulaf", messages.truth_frame(messages.common_header(FrameKind.TRUTH, cfg.name, seq("truth")), k, pose, rows))
        frames += 1
    for unit in units.values():
        unit.close()
    return SimulateSummary(cfg.volumes, frames, corrupt, render_s, time.perf_counter() - t)


def _write(path: Path, data: bytes) -> None:
    tmp = path.with_suffix(".part")
    tmp.write_bytes(data)
    tmp.replace(path)
