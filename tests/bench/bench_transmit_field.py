"""What the finite aperture's transmit field costs: the model, the beamformer's timing per
shipped grid, the simulator's table.

    python tests/bench/bench_transmit_field.py [--points 20000] [--runs 3]

Prints medians over ``--runs`` (after one warm-up that compiles the kernels).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402

from acquisition.config import (
    load_config,  # noqa: E402
    processing_grid,  # noqa: E402
)
from acquisition.session.simulation import session_physics  # noqa: E402
from processing import acoustics  # noqa: E402
from processing.beamform import TransmitTiming  # noqa: E402


def median_s(fn, runs: int) -> float:
    fn()
    times = []
    for _ in range(runs):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--points", type=int, default=20000)
    p.add_argument("--runs", type=int, default=3)
    args = p.parse_args(argv)
    cfg = load_config(REPO / "acquisition/configs/paper.toml")
    physics = session_physics(cfg)
    g = physics.geometry
    model = (g.directions, g.element_pos_m, g.sound_speed_m_s, g.carrier_hz, cfg.sequence.pulse_cycles, g.element_width_m)
    rng = np.random.default_rng(0)
    pts = np.column_stack([rng.uniform(-5e-3, 5e-3, args.points), rng.uniform(-5e-3, 5e-3, args.points), rng.uniform(8e-3, 25e-3, args.points)])
    s = median_s(lambda: acoustics.finite_aperture_transmit(pts, *model), args.runs)
    print(f"finite_aperture_transmit: {args.points} points x {len(g.directions)} transmits in {s:.2f} s ({s / args.points / len(g.directions) * 1e6:.2f} us a point and transmit)")
    for name in ("quick", "paper", "phantom", "wire"):
        c = load_config(REPO / f"acquisition/configs/{name}.toml")
        grid = processing_grid(c)
        seq = c.sequence
        timing = lambda c=c, grid=grid, seq=seq: TransmitTiming.finite_aperture(
            grid, seq.directions(), c.probe.element_positions(), seq.sound_speed_m_s, seq.center_frequency_hz, seq.pulse_cycles, c.probe.element_width_m
        )  # noqa: E731
        print(f"TransmitTiming, {name} grid {grid.shape}: {median_s(timing, 1 if name == 'wire' else args.runs):.2f} s")
    table = lambda: session_physics(cfg).transmit_table  # noqa: E731  a new physics: its cached table is made anew
    print(f"the simulator's table over the paper's receive box {session_physics(cfg).transmit_table.delay_s.shape[1:]}: {median_s(table, 1):.1f} s")
    print(f"a paper volume's render_float: {median_s(lambda: physics.render_float(1), args.runs):.2f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
