"""The paper's table (Harput et al. 2018) from our own simulator, through the whole system.

    python tests/bench/paper_table.py [--out out/table]

Three sessions of the shipped paper config: no probe motion; handheld motion without
correction; handheld motion with correction. Each runs the live path (`ulaop acquire`:
two simulated units -> zenoh -> live processing node and recorder -> MCAP), then
`ulaop process --from` (every volume, the same pipeline; on 2 cores the live node keeps
only a fraction of 333 volumes/s) and `ulaop report`. Prints the table in Markdown, with
the paper's figures beside ours, and returns the rows.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

from acquisition.config import builtin_config_path, processing_grid
from acquisition.config.recorded import recorded_config
from acquisition.tools.report import error_table, motion_error_um, read_results
from drivers.sim.scenes import VESSEL_S, VESSEL_Y

RUNS = (  # name, [sim] motion, [processing] motion, the paper's mean / p75 error [um]
    ("no motion", "none", "none", (7.5, 11.0)),
    ("handheld, uncorrected", "handheld", "none", (136.0, 169.0)),
    ("handheld, corrected", "handheld", "affine", (18.0, 25.0)),
)


def ulaop(*args: str) -> None:
    t = time.perf_counter()
    subprocess.run([sys.executable, "-m", "acquisition.cli", *args], check=True)
    print(f"  ulaop {args[0]}: {time.perf_counter() - t:.0f} s", flush=True)


def config_text(sim_motion: str, processing_motion: str, name: str) -> str:
    text = builtin_config_path("paper").read_text()
    text = text.replace('name = "paper"', f'name = "{name}"').replace('motion = "handheld"', f'motion = "{sim_motion}"')
    return text.replace('motion = "affine"', f'motion = "{processing_motion}"')


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser()
    p.add_argument("--out", default="out/table")
    args = p.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for i, (label, sim_motion, proc_motion, paper) in enumerate(RUNS):
        name = f"table{i}"
        cfg_path = out / f"{name}.toml"
        cfg_path.write_text(config_text(sim_motion, proc_motion, name))
        rec, processed = out / f"{name}.mcap", out / f"{name}-processed.mcap"
        for f in (rec, processed):
            f.unlink(missing_ok=True)
        print(f"{label}:", flush=True)
        ulaop("acquire", str(cfg_path), "--out", str(rec))
        ulaop("process", "--from", str(rec), "--out", str(processed))
        ulaop("report", str(processed), "--out", str(out / f"report-{name}"))
        cfg = recorded_config(processed)
        results = read_results(processed, cfg.name)
        s_vessel = error_table(results, cfg.sequence.wavelength_m / 2, VESSEL_S).row()
        y_vessel = error_table(results, cfg.sequence.wavelength_m / 2, VESSEL_Y).row()
        motion = motion_error_um(results, processing_grid(cfg))
        rows.append({"run": label, "paper_mean_um": paper[0], "paper_p75_um": paper[1], **s_vessel, "y": y_vessel, "motion_rms_um": motion[0] if motion else None})
    print("\nS vessel:\n")
    print("| run | mean error [um] (paper) | 75th percentile [um] (paper) | max [um] | RMSE [um] | recall | precision | Jaccard | paired | motion RMS [um] |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        motion = f"{r['motion_rms_um']:.1f}" if r["motion_rms_um"] is not None else "-"
        print(
            f"| {r['run']} | {r['mean_um']:.1f} ({r['paper_mean_um']:g}) | {r['p75_um']:.1f} ({r['paper_p75_um']:g}) | {r['max_um']:.1f} | {r['rmse_um']:.1f} | {r['recall']:.2f} | {r['precision']:.2f} | {r['jaccard']:.2f} | {r['paired']} | {motion} |"
        )
    print("\nY vessel:\n")
    print("| run | mean error [um] | 75th percentile [um] | max [um] | RMSE [um] | recall | Jaccard | paired |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        y = r["y"]
        print(f"| {r['run']} | {y['mean_um']:.1f} | {y['p75_um']:.1f} | {y['max_um']:.1f} | {y['rmse_um']:.1f} | {y['recall']:.2f} | {y['jaccard']:.2f} | {y['paired']} |")
    return rows


if __name__ == "__main__":
    main()
