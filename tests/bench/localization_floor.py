"""The localizer's floor on the paper session without probe motion, decomposed (issue 13).

    python tests/bench/localization_floor.py [--snr-db DB] [--volumes N] [--out out/floor]

Renders (cached) the shipped paper session with the probe still, runs the pipeline's
beamforming (the volumes are kept in ``--out`` for the next run) and clutter filter over
it, localizes every filtered volume and pairs each localization one-to-one with a true
bubble of its volume within lambda/2 (as ``ulaop report`` does). Prints, per vessel
and for the S vessel's straight runs and its jog (true |x| < 0.5 mm), against depth and
against the bubble's SNR (its amplitude over the volume's noise RMS): the error's bias
(mean) and spread (standard deviation) per axis, and mean / p75 / max of its length.
``--snr-db 90`` renders the same session with the channel noise at the int16 floor:
what is left there is the estimator's own error on noise-free data.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

from acquisition.config import MotionCorrection, parse_config  # noqa: E402
from acquisition.session.pipeline import EnsembleMember, Pipeline  # noqa: E402
from acquisition.session.simulation import render  # noqa: E402
from acquisition.tools.report import pair  # noqa: E402
from drivers.sim.scenes import VESSEL_S, VESSEL_Y  # noqa: E402
from processing.localization import noise_rms  # noqa: E402
from recordings import tables  # noqa: E402
from tests.bench.paper_table import config_text  # noqa: E402

JOG_HALF_WIDTH_M = 0.5e-3  # the S vessel's jog: true |x| below this


def session(volumes: int = 333, snr_db: float | None = None) -> tuple[Pipeline, object]:
    """The no-motion paper session's pipeline and its rendering (cached)."""
    text = config_text("none", "none", "floor").replace("volumes = 333", f"volumes = {volumes}")
    if snr_db is not None:
        text = text.replace("snr_db = 40.0", f"snr_db = {snr_db}")
    cfg = parse_config(text)
    return Pipeline(cfg), render(cfg)


def beamformed_stack(pipeline: Pipeline, rendered, out: Path) -> np.ndarray:
    """The compounded IQ of every volume, complex64 [volumes, nx, ny, nz], kept in ``out``
    so that a change to the filter or the localizer costs seconds, not the beamforming."""
    volumes = pipeline.cfg.volumes
    cache = out / f"beamformed-{rendered.path.name}-{volumes}.npy"
    if cache.exists():
        return np.load(cache, mmap_mode="r")
    t = time.perf_counter()
    beamformed = np.stack([pipeline.beamform({u: np.asarray(rf[k]) for u, rf in rendered.rf.items()}) for k in range(volumes)])
    print(f"beamformed {volumes} volumes in {time.perf_counter() - t:.0f} s", flush=True)
    out.mkdir(parents=True, exist_ok=True)
    np.save(cache, beamformed)
    return beamformed


def ensemble(beamformed: np.ndarray) -> list[EnsembleMember]:
    """The volumes as the pipeline's ensemble of a still probe."""
    return [EnsembleMember(k, np.asarray(iq), np.eye(4), MotionCorrection.NONE, None) for k, iq in enumerate(beamformed)]


def paired_errors(pipeline: Pipeline, stack: np.ndarray, rendered, gate_m: float) -> dict[str, np.ndarray]:
    """Per pair: error (estimate - truth) [m, 3], truth position, vessel, SNR; and counts."""
    err, true_pos, vessel, snr = [], [], [], []
    n_loc = n_true = hit = 0
    for k in range(len(stack)):
        found = pipeline.find_bubbles(stack[k])
        truth = rendered.truth(k)[1]
        ei, ti, _ = pair(found[:, :3].astype(np.float64), truth[:, tables.TRUTH_REF].astype(np.float64), gate_m)
        noise = noise_rms(np.abs(stack[k]))
        err.append(found[ei, :3] - truth[ti, tables.TRUTH_REF])
        true_pos.append(truth[ti, tables.TRUTH_REF])
        vessel.append(truth[ti, tables.TRUTH_VESSEL])
        snr.append(found[ei, 3] / noise)
        n_loc, n_true, hit = n_loc + len(found), n_true + len(truth), hit + len(ei)
    out = {"err": np.concatenate(err), "true": np.concatenate(true_pos), "vessel": np.concatenate(vessel), "snr": np.concatenate(snr)}
    out["recall"], out["precision"] = hit / max(n_true, 1), hit / max(n_loc, 1)
    return out


def describe(label: str, e_m: np.ndarray) -> str:
    if len(e_m) == 0:
        return f"{label:<28} {0:>5}"
    e = e_m * 1e6
    d = np.linalg.norm(e, axis=1)
    bias, spread = e.mean(axis=0), e.std(axis=0)
    axes = "  ".join(f"{b:+6.1f} {s:5.1f}" for b, s in zip(bias, spread))
    return f"{label:<28} {len(e):>5}  {axes}  {d.mean():6.1f} {np.percentile(d, 75):6.1f} {d.max():6.1f} {np.sqrt((d**2).mean()):6.1f}"


def report(r: dict) -> None:
    e, x, z, v, snr = r["err"], r["true"][:, 0], r["true"][:, 2], r["vessel"], r["snr"]
    s = v == VESSEL_S
    print(f"recall {r['recall']:.3f}, precision {r['precision']:.3f} (every vessel)")
    print(f"{'':<28} {'n':>5}  {'x bias/std':>12}  {'y bias/std':>12}  {'z bias/std':>12}  {'mean':>6} {'p75':>6} {'max':>6} {'rmse':>6}   [um]")
    rows = [("Y vessel", v == VESSEL_Y), ("S vessel", s), ("S straight runs", s & (np.abs(x) >= JOG_HALF_WIDTH_M)), ("S jog", s & (np.abs(x) < JOG_HALF_WIDTH_M))]
    for lo, hi in ((0, 20), (20, 40), (40, 80), (80, np.inf)):
        rows.append((f"S, SNR {lo}-{hi}", s & (snr >= lo) & (snr < hi)))
    for lo in (11.5e-3, 13e-3, 14.5e-3):
        rows.append((f"Y, depth {lo * 1e3:.1f}-{lo * 1e3 + 1.5:.1f} mm", (v == VESSEL_Y) & (z >= lo) & (z < lo + 1.5e-3)))
    for label, sel in rows:
        print(describe(label, e[sel]))


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--snr-db", type=float, default=None, help="the channel SNR (default: the paper config's)")
    p.add_argument("--volumes", type=int, default=333)
    p.add_argument("--out", default=str(REPO / "out" / "floor"))
    args = p.parse_args(argv)
    pipeline, rendered = session(args.volumes, args.snr_db)
    beamformed = beamformed_stack(pipeline, rendered, Path(args.out))
    t = time.perf_counter()  # the filter alone: the beamforming prints its own time
    _, stack, info = pipeline.filter_block(ensemble(beamformed))
    print(f"filtered in {time.perf_counter() - t:.0f} s ({info})", flush=True)
    r = paired_errors(pipeline, stack, rendered, pipeline.cfg.sequence.wavelength_m / 2)
    report(r)
    return r


if __name__ == "__main__":
    main()
