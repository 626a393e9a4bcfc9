"""The delay-and-sum beamformer against known scatterer positions, an independent numpy
reference and the aperture's diffraction pattern (issue 4)."""

from __future__ import annotations

import numpy as np
import pytest

from acquisition.config import builtin_config_path, load_config
from drivers.sim.simulator import SessionPhysics
from drivers.unit.settings import SimSettings
from processing.backends import cuda_available, cuda_emulated, resolve_backend
from processing.beamform import BeamformGeometry, BlockBeamformer, TransmitTiming, VolumeGrid, das_beamform, rf_to_iq

C, F0 = 1540.0, 3.7e6
WAVELENGTH = C / F0


# every backend that can run here: the cuda kernels on a GPU, or emulated by numba's CUDA
# simulator where none is (tests/conftest.py sets NUMBA_ENABLE_CUDASIM=1 then)
CUDA_RUNS = cuda_available() or cuda_emulated()
BACKENDS = ["cpu", pytest.param("cuda", marks=(pytest.mark.gpu, pytest.mark.skipif(not CUDA_RUNS, reason="no CUDA device (numba-cuda) and no emulation")))]


@pytest.fixture(scope="module")
def paper():
    return load_config(builtin_config_path("paper"))


def channel_data(cfg, points, angles_rad=None):
    seq = cfg.sequence
    if angles_rad is not None:
        from dataclasses import replace

        seq = replace(seq, angles_rad=tuple(angles_rad))
    phys = SessionPhysics(cfg.probe, seq, cfg.units, SimSettings(scene="points", points_m=tuple(points), snr_db=60.0), 1, cfg.receive.depth_m, cfg.receive.half_width_m)
    rf = phys.render_float(0)  # [n_tx, 512, n] in the array's element order
    iq, fs_iq = rf_to_iq(rf, seq.fs_hz, seq.center_frequency_hz, seq.t0_s)
    return iq, fs_iq, seq


def beamform(cfg, iq, fs_iq, seq, grid, f_number=1.0, backend="cpu"):
    """With the simulator's transmit: the finite aperture's (the beamformer's default model)."""
    el = cfg.probe.element_positions()
    transmit = TransmitTiming.finite_aperture(grid, seq.directions(), el, seq.sound_speed_m_s, seq.center_frequency_hz, seq.pulse_cycles, cfg.probe.element_width_m)
    geometry = BeamformGeometry(el, seq.directions(), grid, seq.fs_hz, seq.t0_s, seq.center_frequency_hz, seq.sound_speed_m_s, f_number, transmit)
    assert geometry.fs_iq_hz == fs_iq
    return das_beamform(iq, geometry, backend)


def random_timing(n_tx: int, grid: VolumeGrid, seed: int) -> TransmitTiming:
    """A transmit timing of the size of a sparse aperture's: +-100 ns, any carrier lag."""
    rng = np.random.default_rng(seed)
    shape = (n_tx, *grid.shape)
    return TransmitTiming(rng.uniform(-1e-7, 1e-7, shape).astype(np.float32), rng.uniform(-0.5, 0.5, shape).astype(np.float32))


def refined_peak(volume: np.ndarray, grid: VolumeGrid) -> np.ndarray:
    """Peak position: the brightest voxel, refined by a parabola through its neighbours on
    each axis (the main lobe is many voxels wide here, so the fit is unbiased enough)."""
    a = np.abs(volume)
    idx = np.array(np.unravel_index(np.argmax(a), a.shape))
    pos = np.array([grid.origin_m[d] + grid.spacing_m[d] * idx[d] for d in range(3)])
    for d in range(3):
        if 0 < idx[d] < a.shape[d] - 1:
            lo, hi = idx.copy(), idx.copy()
            lo[d] -= 1
            hi[d] += 1
            y0, y1, y2 = a[tuple(lo)], a[tuple(idx)], a[tuple(hi)]
            pos[d] += 0.5 * (y0 - y2) / (y0 - 2 * y1 + y2) * grid.spacing_m[d]
    return pos


@pytest.mark.parametrize(
    "point",
    [(0.0, 0.0, 0.020), (0.003, -0.002, 0.015), (-0.004, 0.0035, 0.026), (0.0005, 0.001, 0.011), (0.006, 0.0, 0.018), (0.0, -0.006, 0.028)],
    ids=["on-axis", "off-axis", "deep-corner", "shallow", "edge-x", "edge-y-deep"],
)
@pytest.mark.parametrize("backend", BACKENDS)
def test_point_scatterers_come_out_within_a_tenth_of_a_wavelength(paper, point, backend):
    iq, fs_iq, seq = channel_data(paper, [point])
    if backend == "cuda" and cuda_emulated():  # about 0.1 s per voxel emulated: 3 x 3 x 3 voxels, off-centre
        centre, h, shape = np.asarray(point) + (4e-5, -3e-5, 3e-5), 0.1e-3, (3, 3, 3)
    else:
        centre, h, shape = np.asarray(point), 0.4e-3, (21, 21, 41)
    grid = VolumeGrid.spanning(*((c - h, c + h) for c in centre), shape)
    err = refined_peak(beamform(paper, iq, fs_iq, seq, grid, backend=backend), grid) - np.asarray(point)
    assert np.all(np.abs(err) < WAVELENGTH / 10), f"error {err * 1e6} um"


def reference_das(iq, fs_iq, t0, f0, c, el, dirs, points, f_number, delay=None, phase=None):
    """Plain numpy, straight from the formula: no tricks, no numba. ``delay`` [s] and
    ``phase`` [turns], [n_tx, n_points]: the transmit's envelope delay and carrier lag."""
    delay = np.zeros((len(dirs), len(points))) if delay is None else delay
    phase = np.zeros((len(dirs), len(points))) if phase is None else phase
    out = np.zeros(len(points), complex)
    for p_i, r in enumerate(points):
        total, weights = 0j, 0.0
        for e, pe in enumerate(el):
            rho = np.hypot(*(r[:2] - pe[:2])) / (r[2] / (2 * f_number))
            weight = (1 - rho**2) ** 2 * (r[2] - pe[2]) / np.linalg.norm(r - pe) if rho < 1 else 0.0
            weights += weight
            for i, n in enumerate(dirs):
                tau = n @ r / c + np.linalg.norm(r - pe) / c
                u = (tau + delay[i, p_i] - t0) * fs_iq
                k = int(np.floor(u))
                if k < 0 or k + 1 >= iq.shape[-1]:
                    continue
                sample = (1 - (u - k)) * iq[i, e, k] + (u - k) * iq[i, e, k + 1]
                total += weight * sample * np.exp(2j * np.pi * (f0 * tau + phase[i, p_i]))
        out[p_i] = total / weights  # normalised by the voxel's apodization weight
    return out


@pytest.mark.parametrize("backend", BACKENDS)
def test_fast_beamformer_matches_the_numpy_reference(paper, backend):
    rng = np.random.default_rng(4)
    iq_full, fs_iq, seq = channel_data(paper, [(0.001, 0.0, 0.016), (-0.002, 0.001, 0.02)])
    sel = rng.choice(512, 48, replace=False)
    iq = np.ascontiguousarray(iq_full[:, sel])
    el = paper.probe.element_positions()[sel]
    grid = VolumeGrid.spanning((-0.0025, 0.0015), (-0.0005, 0.0015), (0.015, 0.021), (3, 2, 5))
    xs, ys, zs = grid.axes()
    pts = np.array([(x, y, z) for x in xs for y in ys for z in zs])
    for transmit in (None, random_timing(seq.n_tx, grid, 6)):
        fast = das_beamform(iq, BeamformGeometry(el, seq.directions(), grid, seq.fs_hz, seq.t0_s, seq.center_frequency_hz, C, 1.0, transmit), backend)
        timing = {} if transmit is None else {"delay": transmit.delay_s.reshape(seq.n_tx, -1).astype(np.float64), "phase": transmit.phase_turns.reshape(seq.n_tx, -1).astype(np.float64)}
        ref = reference_das(iq, fs_iq, seq.t0_s, seq.center_frequency_hz, C, el, seq.directions(), pts, 1.0, **timing).reshape(grid.shape)
        assert np.max(np.abs(fast - ref)) / np.max(np.abs(ref)) < 1e-3


def minus_6db_width(profile: np.ndarray, step: float) -> float:
    a = np.abs(profile) / np.abs(profile).max()
    above = np.flatnonzero(a >= 0.5)
    lo, hi = above[0], above[-1]
    # linear interpolation of the two half-amplitude crossings
    left = lo - (a[lo] - 0.5) / (a[lo] - a[lo - 1])
    right = hi + (a[hi] - 0.5) / (a[hi] - a[hi + 1])
    return (right - left) * step


def test_psf_widths_match_the_apertures_diffraction_estimate(paper):
    """One unsteered plane wave, every element weighted alike (a vanishing f-number
    leaves the taper flat): the lateral PSF is then the receive aperture's own focused
    diffraction pattern, which the test computes directly from the element positions
    (continuous wave at f0, exact path lengths), and the axial PSF is the pulse envelope
    mapped by c / 2."""
    z0 = 0.02
    point = (0.0, 0.0, z0)
    iq, fs_iq, seq = channel_data(paper, [point], angles_rad=[(0.0, 0.0)])
    n, step = 81, 40e-6
    half = (n - 1) / 2 * step
    grid = VolumeGrid.spanning((-half, half), (0.0, 0.0), (z0, z0), (n, 1, 1))
    lateral = beamform(paper, iq, fs_iq, seq, grid, f_number=0.01)[:, 0, 0]

    el = paper.probe.element_positions()
    xs = grid.axes()[0]
    k = 2 * np.pi / WAVELENGTH
    focus = np.array(point)
    d_focus = np.linalg.norm(focus - el, axis=1)
    obliquity = z0 / d_focus
    pattern = np.array([np.sum(obliquity * np.exp(1j * k * (np.linalg.norm(np.array([x, 0, z0]) - el, axis=1) - d_focus))) for x in xs])
    expected = minus_6db_width(pattern, step)
    assert minus_6db_width(lateral, step) == pytest.approx(expected, rel=0.2)

    dz = 20e-6
    zgrid = VolumeGrid.spanning((0.0, 0.0), (0.0, 0.0), (z0 - 1.5e-3, z0 + 1.5e-3), (1, 1, 151))
    axial = beamform(paper, iq, fs_iq, seq, zgrid, f_number=0.01)[0, 0, :]
    sigma_t = np.sqrt(2) * seq.pulse_cycles / (F0 * np.sqrt(8 * np.log(2)))  # two-way envelope
    expected_axial = np.sqrt(8 * np.log(2)) * sigma_t * C / 2
    assert minus_6db_width(axial, dz) == pytest.approx(expected_axial, rel=0.2)


def test_nine_angle_compounding_lowers_side_lobes_against_one_angle(paper):
    point = (0.0, 0.0, 0.018)
    h = 2.5e-3
    grid = VolumeGrid.spanning((-h, h), (-h, h), (0.018, 0.018), (51, 51, 1))
    x, y = np.meshgrid(*grid.axes()[:2], indexing="ij")
    outside = np.hypot(x, y) > 1.2e-3  # beyond the main lobe

    def sidelobe_energy(angles):
        iq, fs_iq, seq = channel_data(paper, [point], angles_rad=angles)
        a = np.abs(beamform(paper, iq, fs_iq, seq, grid)[:, :, 0]) ** 2
        return a[outside].sum() / a.sum()

    single = sidelobe_energy([(0.0, 0.0)])
    compounded = sidelobe_energy(paper.sequence.angles_rad)
    assert compounded < 0.8 * single, (single, compounded)


def test_backend_selection_names_what_is_wrong():
    with pytest.raises(ValueError, match="backend: 'opencl' is not one of"):
        resolve_backend("opencl")
    assert resolve_backend("cpu") == "cpu"
    assert resolve_backend("auto") == ("cuda" if cuda_available() else "cpu")
    if not (cuda_available() or cuda_emulated()):
        with pytest.raises(ValueError, match="needs numba-cuda"):
            resolve_backend("cuda")
    if cuda_emulated():
        assert resolve_backend("auto") == "cpu"  # the simulator only when asked for by name


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("n_samples", [768, 101, 7])
def test_demodulation_equals_scipys_mix_and_resample_poly(backend, n_samples):
    """An independent computation: 2 exp(-j 2 pi f0 t) times the RF, through scipy's own
    resample_poly (the filter design the kernels copy), at every length's edge case."""
    from scipy.signal import resample_poly

    rng = np.random.default_rng(n_samples)
    rf = rng.integers(-3000, 3000, (2, 3, n_samples)).astype(np.int16)
    fs, t0 = 15.625e6, 1.3e-5
    iq, fs_iq = rf_to_iq(rf, fs, F0, t0, decimation=4, backend=backend)
    iq = iq.copy_to_host() if hasattr(iq, "copy_to_host") else iq
    t = t0 + np.arange(n_samples) / fs
    ref = resample_poly(rf * 2.0 * np.exp(-2j * np.pi * F0 * t), 1, 4, axis=-1)
    assert fs_iq == fs / 4 and iq.shape == ref.shape == (2, 3, -(-n_samples // 4))
    assert np.max(np.abs(iq - ref)) / np.max(np.abs(ref)) < 1e-5


@pytest.mark.gpu
@pytest.mark.skipif(not CUDA_RUNS, reason="no CUDA device (numba-cuda) and no emulation")
def test_blocks_beamformed_on_the_device_equal_the_cpus(paper):
    """RF in, volume out, the IQ never leaving the device, two blocks through one set of
    device buffers (the second assembled in the pinned staging buffer): as on the CPU."""
    from dataclasses import replace

    seq = replace(paper.sequence, angles_rad=paper.sequence.angles_rad[:2])
    phys = SessionPhysics(paper.probe, seq, paper.units, SimSettings(scene="points", points_m=((0.001, 0.0, 0.016),), snr_db=40.0), 1, paper.receive.depth_m, paper.receive.half_width_m)
    sel = np.random.default_rng(5).choice(512, 8, replace=False)
    rf = phys.render_float(0)[:, sel, :320]  # the echo at 16 mm lies near sample 220: a shorter block emulates faster
    first = np.round(rf / np.abs(rf).max() * 3000).astype(np.int16)
    second = np.roll(first, 7, axis=-1)  # another block: each echo 7 samples later
    el = paper.probe.element_positions()[sel]
    grid = VolumeGrid.spanning((0.0008, 0.0012), (-0.0002, 0.0002), (0.0155, 0.0165), (2, 2, 3))
    geometry = BeamformGeometry(el, seq.directions(), grid, seq.fs_hz, seq.t0_s, seq.center_frequency_hz, seq.sound_speed_m_s, transmit=random_timing(seq.n_tx, grid, 7))
    device, cpu = BlockBeamformer(first.shape, geometry, backend="cuda"), BlockBeamformer(first.shape, geometry, backend="cpu")
    assert device.staging is not None and cpu.staging is None
    on_device = [device(first)]
    device.staging[...] = second
    on_device.append(device(device.staging))
    for got, block in zip(on_device, (first, second), strict=True):
        want = cpu(block)
        assert np.max(np.abs(got - want)) / np.max(np.abs(want)) < 1e-4
    assert np.max(np.abs(on_device[1] - on_device[0])) > 0.1 * np.max(np.abs(on_device[0]))  # not the first block's volume again
