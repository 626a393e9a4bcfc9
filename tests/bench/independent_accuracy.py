"""The localizer on two physics: our simulator and SIMUS3 (PyMUST), which we did not write.

    python tests/bench/independent_accuracy.py [--f-number F] [--voxel-m DX DY DZ]

Linear point targets in water (the phantom config's probe, sequence, grid and box, SNR
40 dB), rendered by each physics, beamformed and localized raw by the pipeline
(``Pipeline.find_bubbles`` with the raw calibration). Three target sets:

- the shipped phantom's five points (what ``ulaop calibrate`` fits offset and scales on);
- a calibration grid of 27 points over the phantom's box, rendered a few at a time
  (5 mm apart, as a lab moves one target on a stage): what a position-dependent
  correction is fitted on;
- 12 check points over the paper's processing box, three at a time, 5 mm apart, none
  of them a calibration point.

For each transmit model of the beamformer (the finite aperture's, and the ideal plane
wave's: the code before), physics and calibration it prints the check points' mean
absolute error per axis and their largest 3-D error [um], and the fits' leave-one-out
residuals: the table of docs/results.md ("The localizer on independent physics").
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

from acquisition.config import load_config, shipped_calibration  # noqa: E402
from acquisition.session.pipeline import Pipeline  # noqa: E402
from acquisition.session.simulation import session_physics  # noqa: E402
from acquisition.tools.report import pair  # noqa: E402
from drivers.sim.simulator import SessionPhysics  # noqa: E402
from processing.acoustics import TransmitModel  # noqa: E402
from processing.calibration import RAW, Calibration, fit_calibration  # noqa: E402
from tests.independent import IndependentPhysics  # noqa: E402

GATE_M = 2e-3  # raw depths lie ~0.2-0.5 mm above the targets (the onset)
CHECK_SETS = [  # [x, y, z] mm, 3 at a time, >= 5 mm apart, inside the paper's box (x +-3.75, y -1.95..2.55, z 10.5..17.5) less its edge voxels
    [(-3.0, -1.3, 11.0), (3.0, 1.9, 11.5), (0.0, 0.0, 16.5)],
    [(3.0, -1.3, 11.2), (-3.0, 1.9, 11.8), (0.5, 0.3, 16.8)],
    [(-2.5, 0.5, 13.0), (2.5, -0.5, 13.5), (0.0, 1.5, 17.2)],
    [(-1.5, -1.0, 17.0), (1.5, 1.0, 17.0), (0.0, 0.0, 11.2)],
]


def grid_sets() -> list[list[tuple[float, float, float]]]:
    """27 calibration points (3 x 3 x 3 over the phantom's box), dealt into sets whose
    points lie >= 5 mm apart."""
    lattice = list(itertools.product((-3.5, 0.0, 3.5), (-2.5, 0.0, 2.5), (10.8, 15.0, 19.5)))
    sets: list[list[tuple[float, float, float]]] = []
    for p in lattice:
        for s in sets:
            if all(np.linalg.norm(np.subtract(p, q)) >= 5.0 for q in s):
                s.append(p)
                break
        else:
            sets.append([p])
    return sets


def physics_of(cfg, kind: str, points_mm) -> SessionPhysics:
    sim = dataclasses.replace(cfg.sim, points_m=tuple(tuple(v * 1e-3 for v in p) for p in points_mm))
    base = session_physics(dataclasses.replace(cfg, sim=sim))
    if kind == "own":
        return base
    return IndependentPhysics(**{f.name: getattr(base, f.name) for f in dataclasses.fields(base)})


def raw_estimates(pipeline: Pipeline, kind: str, sets) -> tuple[np.ndarray, np.ndarray]:
    """(raw estimates, targets) [n, 3] m of every set's targets found within the gate."""
    raw, targets = [], []
    for points in sets:
        physics = physics_of(pipeline.cfg, kind, points)
        loc = pipeline.find_bubbles(pipeline.beamform(physics.render(0)), RAW)
        t = np.asarray(points) * 1e-3
        ei, ti, _ = pair(loc[:, :3].astype(np.float64), t, GATE_M)
        if len(ti) < len(t):
            print(f"  {kind}: {len(t) - len(ti)} of {len(t)} targets not found in set {points}", flush=True)
        raw.append(loc[ei, :3].astype(np.float64))
        targets.append(t[ti])
    return np.concatenate(raw), np.concatenate(targets)


def errors_um(calibration: Calibration, raw: np.ndarray, targets: np.ndarray) -> tuple[np.ndarray, float]:
    err = (calibration.apply(raw) - targets) * 1e6
    return np.abs(err).mean(axis=0), float(np.linalg.norm(err, axis=1).max())


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--f-number", type=float, default=None, help="the beamformer's receive f-number (default: the config's)")
    parser.add_argument("--voxel-m", type=float, nargs=3, default=None, help="the beamformer's voxel [m] (default: the config's)")
    args = parser.parse_args()
    cfg = load_config(REPO / "acquisition/configs/phantom.toml")
    changes = {"f_number": args.f_number, "voxel_m": None if args.voxel_m is None else tuple(args.voxel_m)}
    cfg = dataclasses.replace(cfg, processing=dataclasses.replace(cfg.processing, **{k: v for k, v in changes.items() if v is not None}))
    phantom = [[tuple(v * 1e3 for v in p) for p in cfg.sim.points_m]]
    shipped = dataclasses.replace(shipped_calibration(), echo_delay_s=0.0)  # linear points: no agent delay
    rows = []
    for model, kind in itertools.product(TransmitModel, ("own", "simus3")):
        pipeline = Pipeline(dataclasses.replace(cfg, processing=dataclasses.replace(cfg.processing, transmit_model=model)))
        t = time.perf_counter()
        check = raw_estimates(pipeline, kind, CHECK_SETS)
        ph = raw_estimates(pipeline, kind, phantom)
        grid = raw_estimates(pipeline, kind, grid_sets())
        print(f"{model}, {kind}: rendered and localized {len(check[0]) + len(ph[0]) + len(grid[0])} targets in {time.perf_counter() - t:.0f} s", flush=True)
        bias = (check[0] - check[1]).mean(axis=0) * 1e6
        print(f"  raw check-point bias x / y / z: {bias[0]:.1f} / {bias[1]:.1f} / {bias[2]:.1f} um (z: the onset)")
        if model == TransmitModel.APERTURE:
            rows.append((model, kind, "shipped (own phantom)", *errors_um(shipped, *check)))
        rows.append((model, kind, "its own phantom, offset and scales", *errors_um(fit_calibration(*ph).calibration, *check)))
        rows.append((model, kind, "its own 27-point grid, offset and scales", *errors_um(fit_calibration(*grid).calibration, *check)))
        for degree in (1, 2):
            fit = fit_calibration(*grid, degree=degree)
            loo = np.sqrt(np.mean(fit.loo_residual_m**2, axis=0)) * 1e6
            rows.append((model, kind, f"its own 27-point grid, degree-{degree} correction (leave-one-out RMS {loo[0]:.1f} / {loo[1]:.1f} / {loo[2]:.1f})", *errors_um(fit.calibration, *check)))
    print("\n| transmit model | physics | calibration | mean abs error x / y / z [um] | max 3-D [um] |\n|---|---|---|---|---|")
    for model, kind, name, mean, worst in rows:
        print(f"| {model} | {kind} | {name} | {mean[0]:.1f} / {mean[1]:.1f} / {mean[2]:.1f} | {worst:.1f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
