"""The SVD clutter filter on a synthetic ensemble: static speckle with slow drift, a weak
moving point and noise, each synthesised independently so the truth is known."""

from __future__ import annotations

import numpy as np
import pytest

from processing.clutter import casorati_spectrum, svd_clutter_filter, tissue_cutoff

N_T = 32
SHAPE = (24, 24, 80)
TISSUE_RMS, BUBBLE_PEAK, NOISE_RMS = 1000.0, 30.0, 1.0  # tissue 30 dB over the point, 60 dB over noise
TISSUE_RANK = 2  # a drifting amplitude and a slowly fading-in second pattern


def complex_normal(rng, shape, rms):
    return ((rng.standard_normal(shape) + 1j * rng.standard_normal(shape)) * (rms / np.sqrt(2))).astype(np.complex64)


def bubble_track() -> np.ndarray:
    """Voxel position [N_T, 3] of the point: 2 voxels per frame in depth, drifting in x."""
    t = np.arange(N_T)
    return np.stack([10.3 + 0.25 * t, 11.6 + 0 * t, 9.4 + 2.0 * t], axis=1)


def point_volume(centre) -> np.ndarray:
    """Analytic PSF: a Gaussian envelope (sigma 1.5, 1.5, 3 voxels) on an axial carrier
    whose phase follows the point's depth (wavelength 8 voxels, two-way), as a moving
    scatterer's IQ does."""
    x, y, z = np.meshgrid(*(np.arange(n) for n in SHAPE), indexing="ij")
    env = np.exp(-0.5 * (((x - centre[0]) / 1.5) ** 2 + ((y - centre[1]) / 1.5) ** 2 + ((z - centre[2]) / 3.0) ** 2))
    return (BUBBLE_PEAK * env * np.exp(2j * np.pi * 2 * (z - centre[2]) / 8.0)).astype(np.complex64)


@pytest.fixture(scope="module")
def ensemble():
    rng = np.random.default_rng(11)
    t = np.arange(N_T)[:, None, None, None]
    tissue = complex_normal(rng, SHAPE, TISSUE_RMS) * (1 + 0.03 * np.sin(2 * np.pi * t / N_T)) + complex_normal(rng, SHAPE, TISSUE_RMS) * (0.05 * t / N_T)
    bubble = np.stack([point_volume(c) for c in bubble_track()])
    noise = complex_normal(rng, (N_T,) + SHAPE, NOISE_RMS)
    return (tissue + bubble + noise).astype(np.complex64), tissue.astype(np.complex64)


FAR_FROM_TRACK = (slice(None), slice(0, 3), slice(None), slice(None))  # x < 3: the point's PSF stays beyond x = 10 - 4.5 sigma


def test_auto_cutoff_finds_the_tissue_rank(ensemble):
    data, _ = ensemble
    result = svd_clutter_filter(data)
    assert (result.low, result.high) == (TISSUE_RANK, N_T)
    assert result.singular_values.shape == (N_T,) and np.all(np.diff(result.singular_values) <= 0)


def test_filter_removes_the_tissue_down_to_the_noise(ensemble):
    data, tissue = ensemble
    filtered = svd_clutter_filter(data).ensemble
    assert filtered.dtype == np.complex64 and filtered.shape == data.shape
    residual = np.mean(np.abs(filtered[FAR_FROM_TRACK]) ** 2)
    tissue_power = np.mean(np.abs(tissue[FAR_FROM_TRACK]) ** 2)
    # what is left is the noise (1e-6 of the tissue's power), not tissue
    assert residual / tissue_power < 2e-6
    assert residual == pytest.approx(NOISE_RMS**2 * (N_T - TISSUE_RANK) / N_T, rel=0.1)


def test_filter_keeps_the_moving_point_at_its_true_positions(ensemble):
    data, _ = ensemble
    filtered = np.abs(svd_clutter_filter(data).ensemble)
    for frame, centre in zip(filtered, bubble_track()):
        peak = np.unravel_index(np.argmax(frame), SHAPE)
        assert np.all(np.abs(np.array(peak) - centre) <= 0.75), (peak, centre)
        # the tissue cut takes the point's temporal mean (it sits ~2 of 32 frames on a voxel)
        assert frame.max() > 0.8 * BUBBLE_PEAK


def test_explicit_noise_cut_drops_the_smallest_components(ensemble):
    data, _ = ensemble
    result = svd_clutter_filter(data, low=TISSUE_RANK, high=20)
    assert (result.low, result.high) == (TISSUE_RANK, 20)
    residual = np.mean(np.abs(result.ensemble[FAR_FROM_TRACK]) ** 2)
    assert residual == pytest.approx(NOISE_RMS**2 * (20 - TISSUE_RANK) / N_T, rel=0.15)


def test_gram_spectrum_matches_a_direct_svd_over_the_full_dynamic_range(ensemble):
    data, _ = ensemble
    small = np.ascontiguousarray(data[:, :8, :8, :20])
    s, v = casorati_spectrum(small)
    casorati = small.reshape(N_T, -1).T.astype(np.complex128)
    _, s_ref, vh_ref = np.linalg.svd(casorati, full_matrices=False)
    # relative to each value: the noise components are 60 dB under the tissue's
    np.testing.assert_allclose(s, s_ref, rtol=1e-4)
    # the singular vectors agree up to a phase each
    np.testing.assert_allclose(np.abs(np.sum(v * vh_ref.T, axis=0)), 1.0, atol=1e-4)


def test_tissue_cutoff_is_the_turning_point_and_scale_free():
    spectrum = np.concatenate([[3e4, 8e3, 2e3], np.geomspace(40.0, 20.0, 40), np.full(30, 10.0)])
    assert tissue_cutoff(spectrum) == 3
    assert tissue_cutoff(spectrum * 1e-5) == 3
    assert tissue_cutoff(np.array([1.0, 0.0, 0.0, 0.0])) == 1  # rank-1 ensemble, no noise


@pytest.mark.parametrize("low, high", [(0, 0), (5, 3), (-1, 10), (0, N_T + 1)])
def test_bad_cutoffs_are_refused(ensemble, low, high):
    with pytest.raises(ValueError, match="low, high"):
        svd_clutter_filter(ensemble[0][:, :4, :4, :4], low=low, high=high)


def test_a_real_ensemble_is_refused():
    with pytest.raises(ValueError, match="ensemble"):
        svd_clutter_filter(np.zeros((8, 2, 2, 2), np.float32))


def test_robust_filter_keeps_a_lingering_bubble_that_the_svd_ghosts():
    """Still speckle, and a bright point creeping laterally (no phase change) by 0.3 voxel
    a frame: the voxels in the middle of its track hold more than 1 % of it in about half
    of the 64 frames (as the paper's S-vessel bubbles in the jog), so the SVD's first
    component (the temporal mean) absorbs a fifth of it and leaves a ghost along the
    track, while the robust still-tissue estimate does not."""
    from processing.clutter import robust_clutter_filter

    rng = np.random.default_rng(5)
    n_t = 64
    tissue = complex_normal(rng, SHAPE, 100.0)
    track = np.stack([2.0 + 0.3 * np.arange(n_t), np.full(n_t, 12.3), np.full(n_t, 40.4)], axis=1)
    bubble = np.stack([point_volume(c) * (1000.0 / BUBBLE_PEAK) for c in track])  # 20 dB over the speckle
    x = tissue[None] + bubble + complex_normal(rng, (n_t, *SHAPE), NOISE_RMS)
    robust = robust_clutter_filter(x)
    svd = svd_clutter_filter(x, 1, None).ensemble
    err_robust = np.abs(robust - bubble).max() / 1000.0
    err_svd = np.abs(svd - bubble).max() / 1000.0
    assert err_robust < 0.03  # the bubble kept to 3 % of its peak, tissue gone
    assert err_svd > 0.15  # the mean took a sixth of it or more (and left the ghost)
    k = n_t // 2
    peak = np.array(np.unravel_index(np.argmax(np.abs(robust[k])), SHAPE))
    assert np.abs(peak - track[k]).max() <= 1.0
    with pytest.raises(ValueError, match="ensemble:"):
        robust_clutter_filter(np.zeros(SHAPE, np.complex64))


def test_samples_near_found_bubbles_do_not_inform_the_tissue_value():
    """A bright point that sits still for 40 of 64 frames, then moves off a voxel a frame:
    where it sat, tissue plus point is the tighter and larger cluster, so the still-tissue
    estimate takes the point for tissue and removes it from those frames. With the samples
    within 4 sigma of its (known) positions excluded, the tissue value comes from the
    frames without it, and the point is kept whole in every frame."""
    from processing.beamform import VolumeGrid
    from processing.clutter import near_points, robust_clutter_filter

    rng = np.random.default_rng(7)
    n_t = 64
    tissue = complex_normal(rng, SHAPE, 100.0)
    track = np.array([[8.2 + 1.0 * max(t - 40, 0), 12.3, 40.4] for t in range(n_t)])
    bubble = np.stack([point_volume(c) * (1000.0 / BUBBLE_PEAK) for c in track])
    x = tissue[None] + bubble + complex_normal(rng, (n_t, *SHAPE), NOISE_RMS)
    grid = VolumeGrid((0.0, 0.0, 0.01), (1e-4, 1e-4, 1e-4), SHAPE)  # voxel i at i * 0.1 mm (+ 10 mm in z)
    positions = [(c * 1e-4 + [0.0, 0.0, 0.01])[None] for c in track]
    exclude = near_points(grid, positions, 4 * 1.5e-4, 4 * 3.0e-4)  # 4 sigma of the PSF

    one_pass = np.abs(robust_clutter_filter(x) - bubble).max() / 1000.0
    masked = np.abs(robust_clutter_filter(x, exclude=exclude) - bubble).max() / 1000.0
    assert one_pass > 0.9  # the point gone where it sat
    assert masked < 0.03
    # a voxel with too few samples left is estimated from all of them
    everything = np.ones(x.shape, bool)
    np.testing.assert_array_equal(robust_clutter_filter(x, exclude=everything), robust_clutter_filter(x))
    with pytest.raises(ValueError, match="exclude: shape"):
        robust_clutter_filter(x, exclude=exclude[:, :4])


def test_near_points_marks_the_voxels_inside_each_volumes_ellipsoids():
    from processing.beamform import VolumeGrid
    from processing.clutter import near_points

    grid = VolumeGrid((-1e-3, -0.5e-3, 0.01), (1.5e-4, 1.5e-4, 1e-4), (14, 8, 30))
    points = [np.array([[0.0, 0.0, 0.0112], [-0.9e-3, 0.3e-3, 0.0128]]), np.zeros((0, 3)), np.array([[5e-3, 0.0, 0.012]])]
    got = near_points(grid, points, 4e-4, 2.5e-4)
    x, y, z = np.meshgrid(*grid.axes(), indexing="ij")
    for t, pts in enumerate(points):
        want = np.zeros(grid.shape, bool)
        for p in pts:
            want |= ((x - p[0]) ** 2 + (y - p[1]) ** 2) / 4e-4**2 + (z - p[2]) ** 2 / 2.5e-4**2 < 1.0
        np.testing.assert_array_equal(got[t], want)
    assert got[0].sum() > 50 and not got[1].any() and not got[2].any()  # the last point lies outside the grid
