"""The paper's table on physics we did not write: the bubbles' echoes by SIMUS3 (PyMUST).

    python tests/bench/independent_paper.py [--out out/independent] [--volumes 333]

1. The localizer's calibration on SIMUS3: the shipped phantom session acquired
   (`ulaop acquire phantom`), its channel data replaced by SIMUS3's
   (``tests.independent.rerender_recording``), `ulaop calibrate` on it (linear points:
   no agent delay).
2. The paper session without probe motion and with handheld motion, each acquired live by
   our simulator (`ulaop acquire`, as tests/bench/paper_table.py does), then its channel
   data re-rendered: the bubbles by SIMUS3 (linear points as bright as our bubbles), the
   tissue around them by our simulator (``HybridPhysics``: SIMUS3 would take about ten
   minutes a volume for 37 thousand tissue scatterers).
3. Each re-rendered recording processed (`ulaop process --from ... --calibration`) with
   the beamformer's transmit model of the finite aperture (the default) and with the ideal
   plane wave (``--set processing.transmit_model=plane``, the code before; its own
   calibration made the same way; and the finite aperture's with offset and scales
   fitted on SIMUS3's 27-point grid phantom of tests/bench/independent_accuracy.py), and
   the S and Y vessels' error tables printed as in docs/results.md.

About 4 s a volume to re-render on 2 cores (SIMUS3's nine transmits); the two sessions
run in parallel, each on a core.
"""

from __future__ import annotations

import argparse
import dataclasses
import multiprocessing
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

from acquisition.config import (
    load_config,  # noqa: E402
    processing_grid,  # noqa: E402
)
from acquisition.config.recorded import recorded_config  # noqa: E402
from acquisition.session.pipeline import Pipeline  # noqa: E402
from acquisition.tools.calibrate import calibration_toml  # noqa: E402
from acquisition.tools.report import error_table, motion_error_um, read_results  # noqa: E402
from drivers.sim.scenes import VESSEL_S, VESSEL_Y  # noqa: E402
from processing.calibration import fit_calibration  # noqa: E402
from tests.bench.independent_accuracy import grid_sets, raw_estimates  # noqa: E402
from tests.bench.paper_table import config_text, ulaop  # noqa: E402
from tests.independent import HybridPhysics, IndependentPhysics, rerender_recording  # noqa: E402

MODELS = ("aperture", "plane")
RUNS = (("no motion", "none", "none"), ("handheld, corrected", "handheld", "affine"))


def fresh(*paths: Path) -> None:
    for p in paths:
        p.unlink(missing_ok=True)


def rerender(src: Path, dst: Path, hybrid: bool) -> str:
    t = time.perf_counter()
    n = rerender_recording(src, dst, HybridPhysics if hybrid else IndependentPhysics)
    return f"  {dst.name}: {n} rf frames re-rendered by SIMUS3 in {time.perf_counter() - t:.0f} s"


def calibrations(out: Path) -> dict[str, Path]:
    """SIMUS3's phantom, calibrated for each transmit model."""
    rec, simus3 = out / "phantom.mcap", out / "phantom-simus3.mcap"
    fresh(rec, simus3)
    ulaop("acquire", "phantom", "--out", str(rec))
    print(rerender(rec, simus3, hybrid=False), flush=True)
    cals = {}
    for model in MODELS:
        cal = out / f"simus3-{model}.toml"
        if model == "plane":  # the phantom's recording itself says which model its config beamforms with
            plane = out / "phantom-simus3-plane.mcap"
            fresh(plane)
            ulaop("process", "--from", str(simus3), "--out", str(plane), "--set", "processing.transmit_model=plane")
            ulaop("calibrate", str(plane), "--out", str(cal))
        else:
            ulaop("calibrate", str(simus3), "--out", str(cal))
        cals[model] = cal
    cals["aperture, grid"] = grid_calibration(out / "simus3-grid.toml")
    return cals


def grid_calibration(path: Path) -> Path:
    """Offset and scales fitted on SIMUS3's 27-point grid phantom (tests/bench/independent_accuracy.py)."""
    fit = fit_calibration(*raw_estimates(Pipeline(load_config(REPO / "acquisition/configs/phantom.toml")), "simus3", grid_sets()))
    fit = dataclasses.replace(fit, calibration=dataclasses.replace(fit.calibration, source=f"SIMUS3's 27-point grid phantom, {fit.targets} targets"))
    path.write_text(calibration_toml(fit, "tests/bench/independent_paper.py grid_calibration"))
    return path


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default=str(REPO / "out" / "independent"))
    p.add_argument("--volumes", type=int, default=333)
    args = p.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cals = calibrations(out)
    sources = []
    for i, (label, sim_motion, proc_motion) in enumerate(RUNS):
        name = f"independent{i}"
        cfg_path = out / f"{name}.toml"
        text = config_text(sim_motion, proc_motion, name).replace("volumes = 333", f"volumes = {args.volumes}")
        cfg_path.write_text(text.replace("svd_ensemble = 333", f"svd_ensemble = {args.volumes}"))
        rec = out / f"{name}.mcap"
        fresh(rec)
        print(f"{label}:", flush=True)
        ulaop("acquire", str(cfg_path), "--out", str(rec))
        sources.append((label, rec, out / f"{name}-simus3.mcap"))
    with ProcessPoolExecutor(len(sources), mp_context=multiprocessing.get_context("spawn")) as pool:  # not fork: numba's OpenMP threads are running
        for line in pool.map(rerender, [s[1] for s in sources], [s[2] for s in sources], [True] * len(sources)):
            print(line, flush=True)
    rows = []
    for label, _, simus3 in sources:
        for variant, cal in cals.items():
            model = variant.split(",")[0]
            processed = simus3.with_name(f"{simus3.stem}-{variant.replace(', ', '-')}-processed.mcap")
            fresh(processed)
            ulaop("process", "--from", str(simus3), "--out", str(processed), "--calibration", str(cal), "--set", f"processing.transmit_model={model}")
            cfg = recorded_config(processed)
            results = read_results(processed, cfg.name)
            gate = cfg.sequence.wavelength_m / 2
            motion = motion_error_um(results, processing_grid(cfg))
            rows.append((label, variant, error_table(results, gate, VESSEL_S).row(), error_table(results, gate, VESSEL_Y).row(), motion[0] if motion else None))
    print("\n| run | transmit model, calibration | S mean / p75 / max [um] | S recall / precision | Y mean / p75 / max [um] | Y recall / precision | motion RMS [um] |")
    print("|---|---|---|---|---|---|---|")
    for label, model, s, y, motion in rows:
        m = f"{motion:.1f}" if motion is not None else "-"
        print(
            f"| {label} | {model} | {s['mean_um']:.1f} / {s['p75_um']:.1f} / {s['max_um']:.1f} | {s['recall']:.2f} / {s['precision']:.2f} | {y['mean_um']:.1f} / {y['p75_um']:.1f} / {y['max_um']:.1f} | {y['recall']:.2f} / {y['precision']:.2f} | {m} |"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
