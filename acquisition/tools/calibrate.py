"""``ulaop calibrate IN.mcap [IN2.mcap ...] --out CAL.toml [--degree N]``: the localizer's
calibration, measured on recordings of a point phantom (:mod:`processing.calibration`).

Every volume of the recording is beamformed on its session's processing box and its
points localized raw (no clutter filter: a phantom stands still, and there is no tissue
to take out); each estimate is paired one-to-one with a known target within 2 mm (the raw depth
is the onset's, ~0.46 mm above the point),
the estimates of a target averaged over the volumes, and the calibration fitted to the
targets of every recording given (``--degree``: with a position-dependent correction,
which needs a phantom of many points: docs/calibration.md). The targets are the phantom's known positions in the probe frame: the recorded
config's ``sim.points_m`` for the simulator's ``points`` scene, or a file's ``points_m``
(a lab's phantom). The agent's echo delay is not seen on a phantom of linear scatterers:
it is given (``--echo-delay-s``, measured once per agent and pulse) and written with the
rest.
"""

from __future__ import annotations

import dataclasses
import json
import tomllib
from pathlib import Path

import numpy as np

from acquisition.config import ConfigError
from acquisition.config.recorded import recorded_config
from acquisition.session.pipeline import Pipeline
from acquisition.session.sync import Synchronizer
from acquisition.tools.report import pair
from drivers.unit.settings import Scene
from processing.calibration import RAW, CalibrationRefused, Fit, fit_calibration
from recordings import frame, topics
from recordings.mcap_io import iter_frames
from recordings.replay import frame_messages

MIN_TARGETS = 3  # fewer cannot tell an offset from a scale on both axes
PAIRING_GATE_M = 2e-3  # raw depths lie ~0.46 mm above the targets (the onset); targets are 5 mm apart


def phantom_targets(path: Path) -> np.ndarray:
    """A phantom file's ``points_m = [[x, y, z], ...]`` (m, probe frame), float64 [n, 3]."""
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8"))
        points = np.asarray(raw["points_m"], dtype=np.float64)
    except OSError as exc:
        raise ConfigError("file", f"cannot read ({exc.strerror})", str(path)) from None
    except (tomllib.TOMLDecodeError, KeyError, TypeError, ValueError) as exc:
        raise ConfigError("points_m", f"expected points_m = [[x, y, z], ...] in m ({type(exc).__name__}: {exc})", str(path)) from None
    if points.ndim != 2 or points.shape[1] != 3 or not np.all(np.isfinite(points)):
        raise ConfigError("points_m", f"expected [[x, y, z], ...] in m, got an array of shape {list(points.shape)}", str(path))
    return points


def phantom_estimates(src: Path, targets_m: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, str]:
    """(raw estimates, their targets) [n, 3] m of one phantom recording, each target's
    estimates averaged over the volumes, and what was found (for the file's source line)."""
    cfg = recorded_config(src)
    if targets_m is None:
        if cfg.sim.scene != Scene.POINTS:
            raise ConfigError("sim.scene", f"the recording is of the {cfg.sim.scene!r} scene; give the phantom's targets (--targets FILE)", str(src))
        targets_m = np.asarray(cfg.sim.points_m, dtype=np.float64)
    pipeline = Pipeline(cfg)
    sync = Synchronizer(cfg.units, cfg.volumes)
    rf_keys = {topics.rf(cfg.name, u.name) for u in cfg.units}
    found: list[list[np.ndarray]] = [[] for _ in targets_m]
    volumes = 0
    for m in frame_messages(iter_frames(src, topics=rf_keys)):
        h = (f := frame.decode(m.data)).header
        done, _ = sync.add(h["unit"], int(h["volume"]), h["trigger_ns"], h["unit_clock_ns"], f.payload)
        for _, halves in done:
            volumes += 1
            loc = pipeline.find_bubbles(pipeline.beamform(halves), RAW)
            ei, ti, _ = pair(loc[:, :3].astype(np.float64), targets_m, PAIRING_GATE_M)
            for e, t in zip(ei, ti):
                found[t].append(loc[e, :3].astype(np.float64))
    seen = [i for i, f in enumerate(found) if f]
    if volumes == 0:
        raise ConfigError("rf", "no volume with both units' blocks in the recording", str(src))
    raw = np.array([np.mean(found[i], axis=0) for i in seen]).reshape(-1, 3)
    return raw, targets_m[seen], f"{src.name}: {len(seen)} of {len(targets_m)} targets in {volumes} volumes"


def calibrate_recordings(sources: list[Path], targets: list[np.ndarray | None] | None = None, echo_delay_s: float = 0.0, degree: int = 0) -> Fit:
    """The calibration fitted on the targets of one or more phantom recordings (e.g. one
    target moved by a stage between recordings), pooled."""
    found = [phantom_estimates(src, t) for src, t in zip(sources, targets or [None] * len(sources))]
    raw, targets_m = np.concatenate([f[0] for f in found]), np.concatenate([f[1] for f in found])
    where = ", ".join(str(s) for s in sources)
    if len(raw) < MIN_TARGETS:
        raise ConfigError("targets", f"{len(raw)} targets localized (need {MIN_TARGETS}); are they inside the processing box, and 5 mm apart? ({'; '.join(f[2] for f in found)})", where)
    try:
        fit = fit_calibration(raw, targets_m, echo_delay_s, degree=degree)
    except CalibrationRefused as exc:
        raise ConfigError("--degree", f"{exc} ({'; '.join(f[2] for f in found)})", where) from None
    rms = np.sqrt(np.mean(fit.residual_m**2, axis=0)) * 1e6
    source = "; ".join(f[2] for f in found) + f", residual RMS x {rms[0]:.1f} y {rms[1]:.1f} z {rms[2]:.1f} um"
    if fit.loo_residual_m is not None:
        loo = np.sqrt(np.mean(fit.loo_residual_m**2, axis=0)) * 1e6
        source += f", leave-one-out RMS x {loo[0]:.1f} y {loo[1]:.1f} z {loo[2]:.1f} um"
    return dataclasses.replace(fit, calibration=dataclasses.replace(fit.calibration, source=source))


def calibration_toml(fit: Fit, command: str) -> str:
    c = fit.calibration
    return "\n".join(
        [
            f"# made by: {command}",
            "# the localizer's raw estimates (peak x, y; onset depth) to positions (processing/calibration.py)",
            "[calibration]",
            f"onset_offset_m = {c.onset_offset_m:.6e}",
            f"axial_scale = {c.axial_scale:.6f}",
            f"lateral_scale = {c.lateral_scale:.6f}",
            f"echo_delay_s = {c.echo_delay_s:.4e}  # the agent's, given: a phantom of linear scatterers does not show it",
            *(
                [
                    f"correction_degree = {c.correction_degree}  # a polynomial per axis over the phantom's box, added after offset and scales",
                    f"correction_box_m = {_floats(c.correction_box_m)}",
                    f"correction_x_m = {_floats(c.correction_x_m)}",
                    f"correction_y_m = {_floats(c.correction_y_m)}",
                    f"correction_z_m = {_floats(c.correction_z_m)}",
                ]
                if c.correction_degree
                else []
            ),
            f"source = {json.dumps(c.source)}",  # a JSON string is a TOML basic string
            "",
        ]
    )


def _floats(values: tuple[float, ...]) -> str:
    return "[" + ", ".join(f"{v:.9e}" for v in values) + "]"
