"""Microbubble localization on point scatterers rendered by the project's simulator and
beamformed as in test_beamform, on noise, and the super-resolution accumulation."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from acquisition.config import builtin_config_path, load_config, shipped_calibration
from drivers.sim.simulator import SessionPhysics
from drivers.unit.settings import SimSettings
from processing import acoustics
from processing.beamform import BeamformGeometry, TransmitTiming, VolumeGrid, das_beamform, rf_to_iq
from processing.calibration import Calibration
from processing.localization import (
    DEFAULT_THRESHOLD,
    localize_bubbles,
    noise_rms,
    onset_offset_m,
)
from processing.motion import map_to_reference
from processing.superres import accumulate, fine_grid, max_intensity_projections

C, F0, CYCLES = 1540.0, 3.7e6, 3
WAVELENGTH = C / F0
HALF_BOX_M = 1.5e-3
FINE_SHAPE = (25, 25, 49)  # 125 um laterally, 62.5 um axially over the 3 mm box

# Isolated targets across the field, each with its grid centre shifted off the target so
# that it falls between voxel centres, and the error allowed on every axis at 20 dB channel
# SNR: the deep corner lies outside the transmit aperture's footprint, weak and
# noise-limited (its largest axis error over eight noise draws: 1.2-12.7 um; the others'
# at most 11.9, mostly under 7).
TARGETS = [
    ((0.0, 0.0, 0.020), (37e-6, -51e-6, 23e-6), 10e-6),
    ((0.003, -0.002, 0.015), (-20e-6, 44e-6, -11e-6), 10e-6),
    ((-0.004, 0.0035, 0.026), (5e-6, 5e-6, 30e-6), 15e-6),
    # outside the cone all nine transmits reach: the sparse aperture's steered waves are weak
    # and uneven there and pull the lateral peak by ~10 um (on SIMUS3's field as on ours)
    ((0.0015, 0.004, 0.012), (60e-6, -60e-6, -30e-6), 15e-6),
    ((-0.0035, -0.003, 0.019), (0.0, 0.0, 0.0), 10e-6),
    ((0.005, 0.0025, 0.023), (-41e-6, 17e-6, 13e-6), 10e-6),
]
# A pair 7/4 wavelength apart in depth: their echoes meet in antiphase, so the pair shows
# two maxima (resolved) while their PSFs overlap.
PAIR = ((0.0005, -0.0005, 0.018), (0.0005, -0.0005, 0.018 + 1.75 * WAVELENGTH))


@pytest.fixture(scope="module")
def paper():
    return load_config(builtin_config_path("paper"))


def channel_iq(cfg, points, snr_db=20.0):
    """The simulator's int16 channel data (noise snr_db under the peak channel), put back
    in the array's element order and demodulated."""
    seq = cfg.sequence
    phys = SessionPhysics(cfg.probe, seq, cfg.units, SimSettings(scene="points", points_m=tuple(points), snr_db=snr_db), 1, cfg.receive.depth_m, cfg.receive.half_width_m)
    blocks = phys.render(0)
    rf = np.empty((seq.n_tx, len(cfg.probe.elements), seq.n_samples), np.float32)
    for unit in cfg.units:
        rf[:, cfg.probe.array_indices(unit.elements)] = blocks[unit.name]
    return rf_to_iq(rf, seq.fs_hz, seq.center_frequency_hz, seq.t0_s)


def box_grid(centre) -> VolumeGrid:
    return VolumeGrid.spanning(*((c - HALF_BOX_M, c + HALF_BOX_M) for c in centre), FINE_SHAPE)


def beamform(cfg, iq, fs_iq, grid):
    """With the finite aperture's transmit timing, as the pipeline's (and the simulator's) own."""
    seq, el = cfg.sequence, cfg.probe.element_positions()
    transmit = TransmitTiming.finite_aperture(grid, seq.directions(), el, seq.sound_speed_m_s, seq.center_frequency_hz, seq.pulse_cycles, cfg.probe.element_width_m)
    geometry = BeamformGeometry(el, seq.directions(), grid, seq.fs_hz, seq.t0_s, seq.center_frequency_hz, seq.sound_speed_m_s, transmit=transmit)
    assert geometry.fs_iq_hz == fs_iq
    return das_beamform(iq, geometry)


# the shipped calibration (measured on the simulated point phantom) for these linear
# scatterers: no agent, so no echo delay
LINEAR = dataclasses.replace(shipped_calibration(), echo_delay_s=0.0)


def localize(cfg, volume, grid, **kwargs):
    seq = cfg.sequence
    return localize_bubbles(volume, grid, seq.center_frequency_hz, seq.sound_speed_m_s, LINEAR, **kwargs)


@pytest.fixture(scope="module")
def targets_iq(paper):
    return channel_iq(paper, [t for t, _, _ in TARGETS])


@pytest.mark.parametrize("target, shift, allowed_m", TARGETS, ids=["on-axis", "off-axis", "deep-corner", "shallow-edge", "mid", "edge-x"])
def test_isolated_points_are_localized_within_10_um_off_the_grid(paper, targets_iq, target, shift, allowed_m):
    """The Gaussian / onset fit on these 125 x 125 x 62.5 um voxels left up to 22 um (with
    the pulse model's onset offset); the peak and onset on the interpolated baseband,
    with the shipped calibration, stay within 10 um at 20 dB channel SNR (15 um for the
    weak deep corner and the shallow edge outside the nine transmits' cone)."""
    grid = box_grid(np.add(target, shift))
    loc = localize(paper, beamform(paper, *targets_iq, grid), grid)
    assert loc.dtype == np.float32 and loc.shape == (1, 4)
    err = loc[0, :3] - np.asarray(target)
    assert np.all(np.abs(err) < allowed_m), f"error {err * 1e6} um"
    assert loc[0, 3] > 0


def test_two_bubbles_closer_than_the_isolation_distance_are_both_rejected(paper):
    iq, fs_iq = channel_iq(paper, PAIR)
    centre = np.mean(PAIR, axis=0)
    grid = box_grid(centre + (23e-6, -17e-6, 0.0))
    volume = beamform(paper, iq, fs_iq, grid)
    assert np.linalg.norm(np.subtract(*PAIR)) < 1e-3  # inside the default isolation distance
    assert len(localize(paper, volume, grid)) == 0
    # both are seen as separate peaks: the isolation test, not a merged blob, rejected them
    assert len(localize(paper, volume, grid, isolation_m=0.0)) == 2


def test_pure_noise_gives_no_detection_at_the_default_threshold(paper):
    seq = paper.sequence
    rng = np.random.default_rng(5)
    rf = rng.standard_normal((seq.n_tx, len(paper.probe.elements), seq.n_samples)).astype(np.float32)
    iq, fs_iq = rf_to_iq(rf, seq.fs_hz, seq.center_frequency_hz, seq.t0_s)
    grid = box_grid((0.001, 0.0, 0.02))
    assert len(localize(paper, beamform(paper, iq, fs_iq, grid), grid)) == 0


def test_false_alarms_stay_under_the_documented_rate_in_white_noise():
    """P(envelope > k rms) = exp(-k^2) per voxel for complex Gaussian noise; local maxima
    are fewer than exceedances. At k = 3: 1.2e-4 per voxel."""
    rng = np.random.default_rng(6)
    shape = (100, 100, 100)
    noise = (rng.standard_normal(shape) + 1j * rng.standard_normal(shape)).astype(np.complex64) / np.sqrt(2)
    assert noise_rms(np.abs(noise)) == pytest.approx(1.0, rel=0.01)
    grid = VolumeGrid((0.0, 0.0, 0.01), (1e-4, 1e-4, 5e-5), shape)
    k = 3.0
    detections = localize_bubbles(noise, grid, F0, C, LINEAR, threshold=k, isolation_m=0.0, sidelobe_radius_m=0.0)
    assert 0 < len(detections) < 1.2 * np.exp(-(k**2)) * noise.size
    assert np.exp(-(DEFAULT_THRESHOLD**2)) * noise.size < 1e-4  # the default's expected count here
    assert len(localize_bubbles(noise, grid, F0, C, LINEAR)) == 0


def test_a_peak_next_to_voxels_without_data_is_dropped():
    """Motion compensation fills zeros where a volume's field does not reach: the clutter
    filter's residual at that border is no bubble, so peaks near it are not taken."""
    grid = VolumeGrid((-1e-3, -1e-3, 0.018), (1e-4, 1e-4, 5e-5), (21, 21, 81))
    x, y, z = np.meshgrid(*grid.axes(), indexing="ij")
    volume = np.exp(-0.5 * (x**2 + y**2) / 0.3e-3**2 - 0.5 * ((z - 0.02) / 0.2e-3) ** 2) + 1e-4
    cal = Calibration(onset_offset_m=onset_offset_m(F0, CYCLES, C, 0.5))
    assert len(localize_bubbles(volume, grid, F0, C, cal)) == 1
    valid = np.ones(grid.shape, bool)
    valid[13:] = False  # 3 voxels beyond the peak at x index 10
    assert len(localize_bubbles(volume, grid, F0, C, cal, valid=valid)) == 1
    valid[12:] = False  # 2 voxels beyond: within EDGE_VOXELS
    assert len(localize_bubbles(volume, grid, F0, C, cal, valid=valid)) == 0


def test_onset_of_the_known_pulse_envelope_gives_the_centre():
    """A volume whose axial profile is the two-way envelope mapped to depth by c / 2 (and
    Gaussian laterally) is localized at its centre: the onset offset is that envelope's."""
    grid = VolumeGrid((-1e-3, -1e-3, 0.018), (1e-4, 1e-4, 5e-5), (21, 21, 81))
    centre = np.array([0.11e-3, -0.23e-3, 0.02017])
    x, y, z = np.meshgrid(*grid.axes(), indexing="ij")
    axial = acoustics.two_way_pulse_envelope(2 * (z - centre[2]) / C, F0, CYCLES)
    volume = axial * np.exp(-0.5 * ((x - centre[0]) ** 2 + (y - centre[1]) ** 2) / 0.4e-3**2) + 1e-4
    loc = localize_bubbles(volume, grid, F0, C, Calibration(onset_offset_m=onset_offset_m(F0, CYCLES, C, 0.5)))
    assert loc.shape == (1, 4)
    np.testing.assert_allclose(loc[0, :3], centre, atol=2e-6)
    assert loc[0, 3] == pytest.approx(1.0, rel=1e-3)
    # Gaussian envelope: the half-amplitude point lies sigma sqrt(2 ln 2) before the peak
    sigma_z = acoustics.two_way_sigma_s(F0, CYCLES) * C / 2
    assert onset_offset_m(F0, CYCLES, C, 0.5) == pytest.approx(sigma_z * np.sqrt(2 * np.log(2)), rel=1e-5)


def test_localizations_map_to_the_reference_frame_through_the_motion_matrix():
    pts = np.array([[0.001, -0.002, 0.02], [0.0, 0.0, 0.015]])
    m = np.eye(4)
    m[:3, :3] = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]  # 90 degrees about z
    m[:3, 3] = [1e-3, 0.0, -2e-4]
    ref = map_to_reference(pts, m)  # SPEC section 1: p_ref = M @ [x, y, z, 1]
    expected = np.stack([-pts[:, 1] + 1e-3, pts[:, 0], pts[:, 2] - 2e-4], axis=1)
    np.testing.assert_allclose(ref, expected, atol=1e-12)


# --- super-resolution accumulation -------------------------------------------------------


def sr_grid() -> VolumeGrid:
    """lambda / 20 voxels over a beamforming grid of 125 x 125 x 62.5 um voxels."""
    coarse = VolumeGrid.spanning((-1e-3, 1e-3), (-0.5e-3, 0.5e-3), (0.019, 0.021), (17, 9, 33))
    return fine_grid(coarse, WAVELENGTH / 20)


def test_fine_grid_has_cubic_voxels_covering_the_beamforming_grid():
    grid = sr_grid()
    assert grid.spacing_m == (WAVELENGTH / 20,) * 3 and grid.origin_m == (-1e-3, -0.5e-3, 0.019)
    assert grid.shape == (97, 49, 97)
    assert all(ax[-1] <= hi + 1e-12 and ax[-1] + WAVELENGTH / 20 > hi for ax, hi in zip(grid.axes(), (1e-3, 0.5e-3, 0.021)))


def test_known_points_land_in_their_fine_voxels():
    grid = sr_grid()
    d = WAVELENGTH / 20
    voxels = np.array([[3, 4, 5], [50, 20, 60], [3, 4, 5], [96, 48, 96]])
    # positions off the voxel centres by up to 0.4 voxel still round to them
    points = np.asarray(grid.origin_m) + (voxels + [[0.4, -0.4, 0.2], [-0.3, 0.1, 0.0], [0.0, 0.0, -0.45], [0.2, 0.2, 0.2]]) * d
    outside = np.asarray(grid.origin_m) - 2 * d
    counts = accumulate(np.vstack([points, outside]), grid)
    assert counts.dtype == np.float32 and counts.shape == grid.shape
    assert counts.sum() == 4 and counts[3, 4, 5] == 2 and counts[50, 20, 60] == 1 and counts[96, 48, 96] == 1
    loc = np.column_stack([points, [1.0, 2.0, 3.0, 4.0]])
    intensity = accumulate(loc, grid, weights=loc[:, 3])
    assert intensity[3, 4, 5] == 4.0 and intensity[50, 20, 60] == 2.0


def test_accumulate_adds_into_a_given_volume_in_place_only():
    grid = sr_grid()
    point = np.asarray(grid.origin_m)[None] + 10 * WAVELENGTH / 20
    total = accumulate(point, grid)
    again = accumulate(point, grid, out=total)
    assert again is total and total[10, 10, 10] == 2
    assert accumulate(point, grid)[10, 10, 10] == 1  # without out: a fresh volume
    with pytest.raises(ValueError, match="out"):
        accumulate(point, grid, out=np.zeros(grid.shape, np.float64))


def test_projections_have_the_right_shapes_and_maxima():
    grid = sr_grid()
    volume = np.zeros(grid.shape, np.float32)
    volume[7, 30, 80] = 5.0
    volume[60, 2, 80] = 3.0
    mip_x, mip_y, mip_z = max_intensity_projections(volume)
    assert (mip_x.shape, mip_y.shape, mip_z.shape) == ((49, 97), (97, 97), (97, 49))
    assert mip_x[30, 80] == 5.0 and mip_x[2, 80] == 3.0
    assert mip_y[7, 80] == 5.0 and mip_y[60, 80] == 3.0
    assert mip_z[7, 30] == 5.0 and mip_z[60, 2] == 3.0
    assert mip_x.sum() == mip_y.sum() == mip_z.sum() == 8.0
