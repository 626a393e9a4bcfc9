"""The USB path's throughput against the simulated backend's, in the same run.

    python tests/bench/bench_usb.py [--blocks N] [--runs R]

One unit of the paper's sequence (blocks of 9 x 256 x 768 int16, 3.54 MB) read as fast
as the host takes them, fast pacing: through the real USB driver, pyusb and the virtual
device (`usb-virtual`), and through the in-process simulated backend (`sim`, the
baseline: the same unit model and CRC check, no USB). Blocks/s and MB/s, median of R runs
after a warm-up run; the ratio says what the USB code path costs on this host.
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

from acquisition.config import builtin_config_path, load_config  # noqa: E402
from drivers.sim.backend import SimulatedUnit, simulated_hardware  # noqa: E402
from drivers.sim.cache import RenderedSession  # noqa: E402
from drivers.usb_link.backend import UsbUnit  # noqa: E402
from drivers.usb_link.virtual import VirtualBus  # noqa: E402

LINK_BYTES_S = 4.0e8  # what one unit's USB 3.0 link carries: the figure to compare with


def synthetic_session(cfg, volumes: int) -> RenderedSession:
    """Paper-shaped channel data without rendering them: one noise block per unit, seen
    as every volume (a read-only broadcast, so memory stays at one block)."""
    rng = np.random.default_rng(0)
    seq = cfg.sequence
    shape = (seq.n_tx, 256, seq.n_samples)
    rf = {u.name: np.broadcast_to(rng.integers(-2000, 2000, shape, dtype=np.int16), (volumes, *shape)) for u in cfg.units}
    return RenderedSession(Path("synthetic"), rf, np.broadcast_to(np.eye(4), (volumes, 4, 4)), np.zeros((0, 5), np.float32), np.zeros(volumes + 1, np.int64))


def one_run(cfg, rendered, backend: str, blocks: int) -> float:
    """Seconds to read ``blocks`` blocks of the master unit."""
    hardware = simulated_hardware(cfg.units, rendered, cfg.sequence.prf_hz, "fast")
    if backend == "sim":
        units = {name: SimulatedUnit(hw) for name, hw in hardware.items()}
    else:
        bus = VirtualBus()
        for name, hw in hardware.items():
            bus.plug(hw, f"bench-{name}")
        units = {name: UsbUnit(name, f"bench-{name}", backend=bus) for name in hardware}
    try:
        for u in cfg.units:
            units[u.name].configure(u, cfg.sequence, cfg.probe, blocks, "stream")
        order = sorted(cfg.units, key=lambda u: u.is_master)  # the slave first
        for u in order:
            units[u.name].arm()
        for u in order:
            units[u.name].start()
        master = units[cfg.master.name]
        t0 = time.perf_counter()
        for _ in range(blocks):
            if master.read_block(5.0) is None:
                raise RuntimeError(f"{backend}: a block did not arrive")
        return time.perf_counter() - t0
    finally:
        for unit in units.values():
            unit.close()


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--blocks", type=int, default=200)
    ap.add_argument("--runs", type=int, default=5)
    args = ap.parse_args(argv)
    cfg = load_config(builtin_config_path("paper"))
    rendered = synthetic_session(cfg, args.blocks)
    block_bytes = cfg.sequence.bytes_per_volume
    print(f"USB path vs simulated backend: {args.blocks} blocks of {block_bytes / 1e6:.2f} MB per run, median of {args.runs} after a warm-up")
    medians = {}
    for backend in ("sim", "usb-virtual"):
        one_run(cfg, rendered, backend, min(20, args.blocks))  # warm-up
        times = [one_run(cfg, rendered, backend, args.blocks) for _ in range(args.runs)]
        medians[backend] = statistics.median(times)
        rate = args.blocks / medians[backend]
        print(f"  {backend:<12} {rate:8.1f} blocks/s  {rate * block_bytes / 1e6:8.1f} MB/s  (runs {', '.join(f'{t:.2f}' for t in times)} s)")
    usb_rate = args.blocks * block_bytes / medians["usb-virtual"]
    print(f"  one unit's USB 3.0 link carries about {LINK_BYTES_S / 1e6:.0f} MB/s; the virtual USB path here moves {usb_rate / LINK_BYTES_S:.2f}x that")
    ratio = medians["usb-virtual"] / medians["sim"]
    print(f"usb_vs_sim_time: {ratio:.2f}")
    return {"blocks_per_s": {b: args.blocks / t for b, t in medians.items()}, "usb_bytes_per_s": usb_rate, "usb_vs_sim_time": ratio}


if __name__ == "__main__":
    main()
