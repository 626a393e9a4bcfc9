"""Simulator throughput on the paper scene, against a baseline measured in the same run.

    python tests/bench/bench_simulator.py [--volumes N] [--full]

Prints the median seconds per volume of the full render (tissue speckle by impulse
spreading + convolution, Marmottant bubbles, noise, int16), the projected time for the
paper's 333 volumes, and the ratio against the baseline: the same tissue echoes summed
sample by sample from the pulse table (the exact per-contribution path the bubbles use).
``--full`` renders all 333 volumes into a fresh cache folder and reports the wall time.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from acquisition.config import builtin_config_path, load_config
from acquisition.session.simulation import session_physics
from drivers.sim import echoes
from drivers.sim.cache import render_session
from processing import acoustics
from processing.transforms import apply_pose, invert_pose


def seconds(fn, repeats: int) -> list[float]:
    out = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return out


def main(argv=None) -> dict:
    p = argparse.ArgumentParser()
    p.add_argument("--volumes", type=int, default=7)
    p.add_argument("--full", action="store_true")
    args = p.parse_args(argv)
    cfg = load_config(builtin_config_path("paper"))
    phys = session_physics(cfg)
    n_scat = len(phys.static_scatterers.amplitudes)
    print(f"paper scene: {n_scat} tissue scatterers, ~{len(phys.bubbles(0)[0])} bubbles, 512 elements, {cfg.sequence.n_tx} transmits, {cfg.sequence.n_samples} samples")

    phys.render(0)  # compile and fix the session's scale
    ours = seconds(lambda: phys.render(1), args.volumes)

    g = phys.geometry
    pos = apply_pose(invert_pose(phys.poses[1]), phys.static_scatterers.positions_m)
    w = phys.transmit_at(pos)
    amp = phys.static_scatterers.amplitudes
    f0, cycles, fs = cfg.sequence.center_frequency_hz, cfg.sequence.pulse_cycles, cfg.sequence.fs_hz
    half = acoustics.pulse_half_duration_s(f0, cycles)
    tt = np.arange(-half, half, 1.0 / (fs * echoes.TABLE_OVERSAMPLING))
    table = echoes.EchoWaveform(acoustics.two_way_pulse_envelope(tt, f0, cycles).astype(np.complex64), float(tt[0]), fs * echoes.TABLE_OVERSAMPLING)

    def tissue(path):
        env = np.zeros((cfg.sequence.n_tx, 512, g.n_samples), np.complex64)
        if path == "splat":
            echoes.add_pulse_echoes(env, g, pos, amp, w, cycles)
        else:
            echoes.add_waveform_echoes(env, g, pos, amp, w, table)
        return env

    a, b = tissue("splat"), tissue("taps")  # warm-up, and the two paths must agree
    agree = float(np.abs(a - b).max() / np.abs(b).max())
    fast = seconds(lambda: tissue("splat"), 3)
    base = seconds(lambda: tissue("taps"), 3)
    med = statistics.median(ours)
    result = {
        "render_s_per_volume": med,
        "volumes_per_s": 1.0 / med,
        "projected_333_s": 333 * med,
        "tissue_splat_s": statistics.median(fast),
        "tissue_taps_s": statistics.median(base),
        "speedup_vs_taps": statistics.median(base) / statistics.median(fast),
        "paths_max_rel_diff": agree,
    }
    print(f"full render: median {med:.3f} s/volume over {args.volumes} ({1 / med:.2f} volumes/s); 333 volumes -> {333 * med / 60:.1f} min")
    print(
        f"tissue echoes: spread+convolve {result['tissue_splat_s']:.3f} s, per-sample table baseline {result['tissue_taps_s']:.3f} s -> ratio {result['speedup_vs_taps']:.1f}x (max difference {agree:.1e} of peak)"
    )
    if args.full:
        with tempfile.TemporaryDirectory() as tmp:
            t = time.perf_counter()
            render_session(phys, root=Path(tmp))
            result["full_333_s"] = time.perf_counter() - t
        print(f"full session: 333 volumes rendered and cached in {result['full_333_s']:.0f} s")
    return result


if __name__ == "__main__":
    main()
