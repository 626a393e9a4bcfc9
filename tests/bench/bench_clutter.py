"""The robust clutter filter's cost: one pass against the pipeline's two, in one run.

    python tests/bench/bench_clutter.py [--runs 3] [--out out/floor]

On the no-motion paper session's 333 beamformed volumes, as
``tests/bench/localization_floor.py`` makes and keeps them in ``--out``: one
``robust_clutter_filter`` pass, then ``Pipeline.filter_block`` (a pass, the first pass's
localization of every volume, the exclusion mask and the second pass). Prints the
medians and their ratio.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

from processing import clutter  # noqa: E402
from tests.bench.localization_floor import beamformed_stack, ensemble, session  # noqa: E402


def main(argv=None) -> float:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--runs", type=int, default=3)
    p.add_argument("--out", default=str(REPO / "out" / "floor"))
    args = p.parse_args(argv)
    pipeline, rendered = session()
    volumes = np.asarray(beamformed_stack(pipeline, rendered, Path(args.out)))
    block = ensemble(volumes)
    one, two = [], []
    for _ in range(args.runs):
        t = time.perf_counter()
        clutter.robust_clutter_filter(volumes)
        one.append(time.perf_counter() - t)
        t = time.perf_counter()
        pipeline.filter_block(block)
        two.append(time.perf_counter() - t)
    one_s, two_s = statistics.median(one), statistics.median(two)
    print(f"robust filter, {len(volumes)} volumes of {volumes.shape[1:]} voxels, medians of {args.runs}: one pass {one_s:.1f} s, two with the localization between {two_s:.1f} s")
    print(f"two_passes_vs_one: {two_s / one_s:.2f}")
    return two_s / one_s


if __name__ == "__main__":
    main()
