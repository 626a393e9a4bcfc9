"""Beamforming throughput on the fixed workload, against a plain DAS and public peers in the same run.

    python tests/bench/bench_beamform.py [--runs 5] [--backend cpu|cuda] [--no-peers] [--grid NX NY NZ] [--elements N]

Workload (issue 4): 512 elements, 9 plane waves, 768 RF samples, grid 48 x 48 x 128
(x, y in +-7.2 mm, z 10-30 mm), channel data of point targets from the simulator. Reports
the median of ``--runs`` runs after a warm-up: volumes/s and voxel x element x transmit
per second, for ours and for the baseline (the textbook loop: per voxel, element and
transmit, the delay, a linear interpolation of the IQ and exp(j 2 pi f0 tau), in
numba, parallel over voxels), their ratio, and whether both put the targets in the same
voxel. "ours from RF" adds the demodulation of an int16 block, through one
``BlockBeamformer`` as the processing node does (the processing node's cost).
``--grid`` changes the voxel counts over the same box and ``--elements`` keeps the first N
elements (tiny ones for the cuda kernels emulated by numba's simulator,
``tests/bench/gpu_check.sh``).

Peers, each skipped with the reason when its import fails (``pip install -e ".[bench]"``),
each reported with whether every target it images peaks within one voxel of ours:

- vbeam (JAX on the CPU), fed through this project's own UFF export and vbeam's pyuff
  importer, so it reads the channel data the way a USTB user's tools would.
- ultraspy (numba on the CPU, DelayAndSum, full receive aperture) on our IQ.
- PyMUST (``dasmtx3``: one sparse DAS matrix per transmit, float64, single thread, full
  receive aperture) on our IQ. At minutes a volume it runs once, on an 8-row depth slab
  around one target (1/16 of the grid), and its time is extrapolated linearly by voxel
  count. Its matrices are rebuilt for every volume, as those of the full grid would not
  fit in memory (2.7e9 complex entries for the nine transmits, over 50 GB).

ultraspy and PyMUST get their plane-wave delays from their own helpers, steered as SPEC
section 3 steers; those delays start at zero, so their time zero is their first firing,
not the wavefront at the probe origin: their t0 and the IQ's phase reference are moved by
the difference (checked to be one constant per transmit, which also checks the steering).
The last line is ``ours_vs_fastest_peer: R`` over every peer that ran (PyMUST by its
extrapolated time).
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numba as nb
import numpy as np
from scipy.signal import resample_poly

from acquisition.config import builtin_config_path, load_config
from drivers.sim.simulator import SessionPhysics
from drivers.unit.settings import SimSettings
from processing.acoustics import firing_delays
from processing.backends import backend_description, resolve_backend
from processing.beamform import DEFAULT_DECIMATION, BeamformGeometry, BlockBeamformer, VolumeGrid, das_beamform, demodulation_mixer, rf_to_iq
from recordings.vocabulary import FrameKind

TARGETS = ((0.0, 0.0, 0.02), (0.003, -0.002, 0.015), (-0.004, 0.003, 0.026))
PYMUST_TARGET, PYMUST_ROWS = 1, 8  # off axis, so a steering error would move its peak


@nb.njit(parallel=True, fastmath=True)
def plain_das(iq, el, dirs, xs, ys, zs, t0, fs_iq, f0, c, out):
    n_tx, n_el, n_iq = iq.shape
    for ix in nb.prange(xs.size):
        for iy in range(ys.size):
            for iz in range(zs.size):
                acc = 0j
                for e in range(n_el):
                    dx, dy, dz = xs[ix] - el[e, 0], ys[iy] - el[e, 1], zs[iz] - el[e, 2]
                    r = np.sqrt(dx * dx + dy * dy + dz * dz)
                    for i in range(n_tx):
                        tau = (dirs[i, 0] * xs[ix] + dirs[i, 1] * ys[iy] + dirs[i, 2] * zs[iz] + r) / c
                        u = (tau - t0) * fs_iq
                        k = int(u)
                        if 0 <= k < n_iq - 1:
                            f = u - k
                            acc += ((1 - f) * iq[i, e, k] + f * iq[i, e, k + 1]) * np.exp(2j * np.pi * f0 * tau)
                out[ix, iy, iz] = acc


def main(argv=None) -> dict:
    p = argparse.ArgumentParser()
    p.add_argument("--runs", type=int, default=5)
    p.add_argument("--backend", choices=("cpu", "cuda"), default="cpu", help="ours on the CPU (numba) or the GPU (numba-cuda)")
    p.add_argument("--no-peers", action="store_true", help="ours and the plain DAS only (the GPU check)")
    p.add_argument("--grid", type=int, nargs=3, default=(48, 48, 128), metavar=("NX", "NY", "NZ"), help="voxels over the workload's box (default 48 48 128)")
    p.add_argument("--elements", type=int, default=512, metavar="N", help="the first N of the array's elements (default all 512)")
    args = p.parse_args(argv)
    cfg = load_config(builtin_config_path("paper"))
    seq = cfg.sequence
    phys = SessionPhysics(cfg.probe, seq, cfg.units, SimSettings(scene="points", points_m=TARGETS, snr_db=60.0), 1, cfg.receive.depth_m, cfg.receive.half_width_m)
    rf = np.ascontiguousarray(phys.render_float(0)[:, : args.elements])
    iq, fs_iq = rf_to_iq(rf, seq.fs_hz, seq.center_frequency_hz, seq.t0_s)
    # the demodulation against scipy's mix + resample_poly (what it replaced), both on the CPU
    block = np.round(rf / np.abs(rf).max() * 8000).astype(np.int16)  # as a unit sends it (the render is in arbitrary units)
    demod_s, _ = _median_time(lambda: rf_to_iq(block, seq.fs_hz, seq.center_frequency_hz, seq.t0_s), args.runs)
    mixer = demodulation_mixer(rf.shape[-1], seq.fs_hz, seq.center_frequency_hz, seq.t0_s)
    scipy_s, _ = _median_time(lambda: resample_poly(block.astype(np.float32) * mixer, 1, DEFAULT_DECIMATION, axis=-1), min(args.runs, 5))
    el, dirs = cfg.probe.element_positions()[: args.elements], seq.directions()
    grid = VolumeGrid.spanning((-7.2e-3, 7.2e-3), (-7.2e-3, 7.2e-3), (10e-3, 30e-3), tuple(args.grid))
    xs, ys, zs = grid.axes()
    work = grid.shape[0] * grid.shape[1] * grid.shape[2] * len(el) * len(dirs)
    geometry = BeamformGeometry(el, dirs, grid, seq.fs_hz, seq.t0_s, seq.center_frequency_hz, seq.sound_speed_m_s)

    def ours():
        return das_beamform(iq, geometry, backend=args.backend)

    # demodulation included, through one BlockBeamformer (on a GPU its device buffers and
    # pinned staging made once): what the processing node pays per volume
    per_block = BlockBeamformer(block.shape, geometry, backend=args.backend)

    def ours_from_rf():
        return per_block(block)

    def baseline():
        out = np.empty(grid.shape, np.complex128)
        plain_das(iq, el, dirs, xs, ys, zs, seq.t0_s, fs_iq, seq.center_frequency_hz, seq.sound_speed_m_s, out)
        return out

    results = {}
    peaks = {}
    print(f"ours on {backend_description(resolve_backend(args.backend))}, grid {' x '.join(map(str, grid.shape))}")
    for name, fn, runs in (("ours", ours, args.runs), ("ours from RF", ours_from_rf, args.runs), ("plain numba DAS", baseline, min(args.runs, 3))):
        med, vol = _median_time(fn, runs)
        results[name], peaks[name] = med, _peaks(vol, zs)
        print(f"{name:16s}: median {med * 1e3:.2f} ms/volume over {runs} ({1 / med:.2f} volumes/s, {work / med / 1e9:.2f} G voxel*element*transmit/s)")
    same = peaks["ours"] == peaks["plain numba DAS"]
    ratio = results["plain numba DAS"] / results["ours"]
    print(f"IQ demodulation of the block on the CPU: {demod_s * 1e3:.0f} ms, scipy's mix + resample_poly {scipy_s * 1e3:.0f} ms ({scipy_s / demod_s:.1f}x); targets in the same voxels: {same}")
    print(f"ours_vs_plain_numba: {ratio:.2f}")
    out = {
        "ours_s": results["ours"],
        "ours_from_rf_s": results["ours from RF"],
        "plain_s": results["plain numba DAS"],
        "ratio": ratio,
        "same_peaks": same and peaks["ours from RF"] == peaks["ours"],
        "peers": {},
    }
    for name, run in (
        ()
        if args.no_peers
        else (
            ("vbeam", lambda: _vbeam(cfg, phys, grid, args.runs)),
            ("ultraspy", lambda: _ultraspy(cfg, iq, fs_iq, grid, args.runs)),
            ("PyMUST", lambda: _pymust(cfg, iq, fs_iq, grid)),
        )
    ):
        try:
            peer_s, peer_peaks, how = run()
        except ImportError as e:
            print(f"{name:16s}: skipped, import failed ({e}); pip install -e '.[bench]'")
            continue
        offset = max(max(abs(a - b) for a, b in zip(v, peaks["ours"][j])) for j, v in peer_peaks.items())
        out["peers"][name] = {"s": peer_s, "peak_offset_voxels": offset}
        print(
            f"{name:16s}: {how} {peer_s:.2f} s/volume ({work / peer_s / 1e9:.2g} G voxel*element*transmit/s), {peer_s / results['ours']:.2f}x ours; "
            f"targets {sorted(peer_peaks)} peak within 1 voxel of ours: {offset <= 1} (largest offset {offset})"
        )
    if out["peers"]:
        out["ours_vs_fastest_peer"] = min(v["s"] for v in out["peers"].values()) / results["ours"]
        print(f"ours_vs_fastest_peer: {out['ours_vs_fastest_peer']:.2f}")
    return out


def _median_time(fn, runs: int):
    """(median seconds of ``runs`` calls after a warm-up call (compilation), last result)."""
    result = fn()
    times = []
    for _ in range(runs):
        t = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times), result


def _vbeam(cfg, phys, grid: VolumeGrid, runs: int):
    """vbeam's DAS on the same channel data, read from this project's UFF export."""
    import jax
    import pyuff_ustb
    from vbeam.beamformers import get_das_beamformer
    from vbeam.data_importers import import_pyuff
    from vbeam.scan import linear_scan

    from acquisition.runtime import messages  # here, not above: the GPU check runs without zenoh and mcap
    from acquisition.tools.export import array_geometry
    from drivers.unit.interface import Block, crc32
    from recordings.export import export_uff

    seq = cfg.sequence
    data = phys.render(0)
    frames = []
    for u in cfg.units:
        block = Block(u.name, 0, 0, tuple(range(seq.n_tx)), (0,) * seq.n_tx, (0,) * seq.n_tx, seq.fs_hz, seq.t0_s, data[u.name], crc32(data[u.name]))  # as a unit sends it: the export checks it
        frames.append((f"ulaop/{cfg.name}/rf/{u.name}", messages.rf_frame(messages.common_header(FrameKind.RF, cfg.name, 0, 0), block)))
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.uff"
        export_uff(frames, array_geometry(cfg), path)
        # pyuff-ustb reads lazily: import while the file exists
        setup = import_pyuff(pyuff_ustb.Uff(str(path)).read("channel_data"), linear_scan(*grid.axes()))
    # vbeam's apodization-overlap compensation assumes a 2-D scan; off for this 3-D one
    beamformer = jax.jit(get_das_beamformer(setup, log_compress=False, scan_convert=False, compensate_for_apodization_overlap=False))
    med, vol = _median_time(lambda: np.asarray(beamformer(**setup.data)), runs)
    return med, _peaks(vol.reshape(grid.shape), grid.axes()[2]), f"median of {runs}:"


def _ultraspy(cfg, iq: np.ndarray, fs_iq: float, grid: VolumeGrid, runs: int):
    """ultraspy's DelayAndSum (numba) on our IQ, its probe and sequence set up by hand."""
    from ultraspy.beamformers.das import DelayAndSum
    from ultraspy.helpers.transmit_delays_helpers import compute_pw_delays
    from ultraspy.probes.factory import build_probe_from_geometry
    from ultraspy.scan import GridScan

    seq, el = cfg.sequence, cfg.probe.element_positions()
    f0, c = seq.center_frequency_hz, seq.sound_speed_m_s
    probe = build_probe_from_geometry(el[:, 0], el[:, 1], el[:, 2], f0)
    # ultraspy steers along (sin lateral, sin elevational, .), as SPEC does. smallest=False:
    # one time zero for all transmits, as its CPU kernel takes a single t0.
    delays = compute_pw_delays(np.asarray(seq.angles_rad).T, probe, c, smallest=False)
    shift = _time_zero_shift(delays, firing_delays(seq.directions(), el, c))[0]
    everyone = np.tile(np.arange(len(el)), (seq.n_tx, 1))
    info = {"sampling_freq": fs_iq, "sound_speed": c, "t0": seq.t0_s - shift, "signal_duration": None, "prf": None, "sequence_elements": {"emitted": everyone, "received": everyone}, "delays": delays}
    bf = DelayAndSum(is_iq=True, on_gpu=False)
    bf.automatic_setup(info, probe)
    bf.update_setup("f_number", 0.0)
    bf.update_option("fix_t0", False)  # SPEC's pulse peaks at t = 0: no half-pulse shift of t0
    scan = GridScan(*grid.axes(), on_gpu=False)  # float64 axes
    data = (iq * np.exp(2j * np.pi * f0 * shift)).astype(np.complex64)
    med, vol = _median_time(lambda: bf.beamform(data, scan), runs)
    return med, _peaks(vol, grid.axes()[2]), f"median of {runs}:"


def _pymust(cfg, iq: np.ndarray, fs_iq: float, grid: VolumeGrid):
    """PyMUST's dasmtx3 on our IQ, once, on a depth slab around one target."""
    import pymust
    from pymust.utils import Param

    seq, el = cfg.sequence, cfg.probe.element_positions()
    f0, c = seq.center_frequency_hz, seq.sound_speed_m_s
    xs, ys, zs = grid.axes()
    k0 = int(np.argmin(np.abs(zs - TARGETS[PYMUST_TARGET][2]))) - PYMUST_ROWS // 2
    x, y, z = (a.ravel() for a in np.meshgrid(xs, ys, zs[k0 : k0 + PYMUST_ROWS], indexing="ij"))
    # txdelay3 rebuilds a linear array from Nelements, pitch and radius (unused for a
    # plane wave); dasmtx3 requires width and height (only for its automatic f-number)
    param = Param(
        fs=fs_iq, fc=f0, c=c, elements=el[:, :2].T.copy(), Nelements=len(el), pitch=cfg.probe.pitch_m, radius=np.inf, width=cfg.probe.element_width_m, height=cfg.probe.element_width_m, fnumber=0
    )
    # PyMUST's plane wave fires at (x sin TILTy - y sin TILTx) / c: TILTy = ax, TILTx = -ay
    delays = np.concatenate([pymust.txdelay3Plane(param, -ay, ax) for ax, ay in seq.angles_rad])
    shift = _time_zero_shift(delays, firing_delays(seq.directions(), el, c))
    data = iq * np.exp(2j * np.pi * f0 * shift)[:, None, None]
    vol = np.zeros(x.size, np.complex128)
    t = time.perf_counter()
    for i in range(seq.n_tx):
        param.TXdelay, param.t0 = delays[i : i + 1], np.array([seq.t0_s - shift[i]])
        # the size (samples, elements) of one transmit's IQ, made complex to ask for an IQ matrix
        vol += pymust.dasmtx3(1j * np.array([iq.shape[2], iq.shape[1]]), x, y, z, param) @ data[i].ravel()
    scale = np.prod(grid.shape) / x.size
    how = f"1 run on rows {k0}-{k0 + PYMUST_ROWS - 1} (z {zs[k0] * 1e3:.1f}-{zs[k0 + PYMUST_ROWS - 1] * 1e3:.1f} mm, target {PYMUST_TARGET}), x{scale:.0f} by voxel count:"
    return (time.perf_counter() - t) * scale, _peaks(vol.reshape(len(xs), len(ys), PYMUST_ROWS), zs, k0), how


def _time_zero_shift(their_delays: np.ndarray, firing: np.ndarray) -> np.ndarray:
    """SPEC's firing times minus a peer's delays, [n_tx] s: where the peer's time zero lies on
    SPEC's clock. Raises unless it is one constant per transmit (the same steering)."""
    shift = firing - their_delays
    if np.ptp(shift, axis=1).max() > 1e-12:
        raise RuntimeError("peer delays: not SPEC's plane waves (steering convention mismatch)")
    return shift[:, 0]


def _peaks(vol: np.ndarray, zs: np.ndarray, z_first: int = 0) -> dict[int, tuple[int, int, int]]:
    """Grid voxel of |vol|'s maximum in each target's depth slab (so each target's own peak
    is compared), for the targets whose slab ``vol`` covers; ``vol`` starts at grid row ``z_first``."""
    out = {}
    for j, (_, _, z) in enumerate(TARGETS):
        k = int(np.argmin(np.abs(zs - z)))
        lo, hi = max(k - 8 - z_first, 0), min(k + 8 - z_first, vol.shape[2])
        if lo < hi:
            a = np.abs(vol[:, :, lo:hi])
            ix, iy, iz = np.unravel_index(np.argmax(a), a.shape)
            out[j] = (int(ix), int(iy), int(iz) + lo + z_first)
    return out


if __name__ == "__main__":
    main()
