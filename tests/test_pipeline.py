"""The processing chain's glue against independent computations: the agent's echo delay
in the shipped calibration, where a later echo is imaged, and the motion-compensating
resampling of IQ volumes (known rigid motions of an analytic point spread function)."""

from __future__ import annotations

import numpy as np
import pytest

from acquisition.config import builtin_config_path, load_config, shipped_calibration
from acquisition.session.simulation import session_physics
from processing import acoustics
from processing.beamform import VolumeGrid
from processing.motion import warp_to_reference
from processing.transforms import pose_matrix

C, F0 = 1540.0, 3.7e6


def leading_edge_s(t: np.ndarray, envelope: np.ndarray, fraction: float) -> float:
    e = envelope / envelope.max()
    i = int(np.argmax(e >= fraction))
    return float(t[i - 1] + (fraction - e[i - 1]) / (e[i] - e[i - 1]) * (t[i] - t[i - 1]))


def test_shipped_calibrations_echo_delay_is_the_simulated_agents_onset_delay():
    cfg = load_config(builtin_config_path("paper"))
    w = session_physics(cfg).bubble_waveform
    t = w.t0_s + np.arange(w.env.size) / w.rate_hz
    # the linear scatterer's two-way pulse, straight from SPEC section 3: a Gaussian
    # envelope of sigma = sqrt(2) x the burst's (3 cycles FWHM), peak at t = 0
    sigma = np.sqrt(2) * cfg.sequence.pulse_cycles / F0 / np.sqrt(8 * np.log(2))
    linear = np.exp(-0.5 * (t / sigma) ** 2)
    delay = leading_edge_s(t, np.abs(w.env), 0.5) - leading_edge_s(t, linear, 0.5)
    assert cfg.calibration == shipped_calibration()
    assert cfg.calibration.echo_delay_s == pytest.approx(delay, abs=2e-9)


def test_a_later_echo_is_imaged_along_the_weighted_least_squares_delay_shift():
    el = np.array([[0.0, 0.0, 0.0], [0.004, 0.0, 0.0], [-0.004, 0.0, 0.0]])
    point = np.array([[0.0, 0.0, 0.01]])
    straight = np.array([[0.0, 0.0, 1.0]])
    # one element under the point (f-number large enough to exclude the others), one
    # straight transmit: the two-way path grows by 2 dz, so a delay moves it c / 2 deep
    np.testing.assert_allclose(acoustics.delay_shift(point, straight, el, 3.0, C)[0], [0.0, 0.0, C / 2], atol=1e-9)
    # steered transmits and all three elements: tau_ie(r + shift d) = tau_ie(r) + d in the
    # least-squares sense, weighted by the apodization: the normal equations, solved here
    # by lstsq on the explicitly stacked rows (n_i + u_e) sqrt(w_e)
    steered = acoustics.plane_wave_directions(np.radians([[10.0, 0.0], [-5.0, 3.0], [0.0, 0.0]]))
    w = acoustics.receive_apodization(point, el, 0.4)[0]
    u = (point[0] - el) / np.linalg.norm(point[0] - el, axis=1)[:, None]
    rows = np.array([(n + u[e]) * np.sqrt(w[e]) for n in steered for e in range(len(el))])
    rhs = np.array([C * np.sqrt(w[e]) for _ in steered for e in range(len(el))])
    expected = np.linalg.lstsq(rows, rhs, rcond=None)[0]
    np.testing.assert_allclose(acoustics.delay_shift(point, steered, el, 0.4, C)[0], expected, rtol=1e-9)
    # and what the rows mean: tau of the shifted point, by finite differences
    d = 1e-9
    tau = lambda r, n, e: n @ r / C + np.linalg.norm(r - el[e]) / C  # noqa: E731
    for n in steered:
        for e in range(len(el)):
            assert (tau(point[0] + d * expected, n, e) - tau(point[0], n, e)) / d == pytest.approx((n + u[e]) @ expected / C, rel=1e-5)


def psf_volume(grid: VolumeGrid, centre: np.ndarray, wavenumber: float) -> np.ndarray:
    """An analytic compounded-IQ point spread function: Gaussian envelope, carrier along z."""
    x, y, z = np.meshgrid(*grid.axes(), indexing="ij")
    env = np.exp(-0.5 * (((x - centre[0]) / 0.3e-3) ** 2 + ((y - centre[1]) / 0.3e-3) ** 2 + ((z - centre[2]) / 0.2e-3) ** 2))
    return (env * np.exp(1j * wavenumber * (z - centre[2]))).astype(np.complex64)


@pytest.mark.parametrize(
    "pose",
    [pose_matrix((0.0, 0.0, 0.0), (40e-6, -25e-6, 60e-6)), pose_matrix(np.radians((1.0, -0.5, 1.5)), (-120e-6, 80e-6, -30e-6))],
    ids=["translation", "translation+rotation"],
)
def test_warp_moves_a_point_to_where_the_motion_puts_it(pose):
    grid = VolumeGrid.spanning((-2e-3, 2e-3), (-1.5e-3, 1.5e-3), (12e-3, 16e-3), (27, 21, 41))
    k2 = 4 * np.pi * F0 / C
    probe_point = np.array([0.3e-3, -0.2e-3, 14.1e-3])
    ref_point = (pose @ np.append(probe_point, 1.0))[:3]
    warped = warp_to_reference(psf_volume(grid, probe_point, k2), grid, pose, k2)
    expected = psf_volume(grid, ref_point, k2)
    if np.allclose(pose[:3, :3], np.eye(3)):
        # the cubic B-spline through the baseband: 0.1 % (trilinear weights erred by about
        # sum (h / sigma)^2 / 8 = 6 % here)
        assert np.abs(warped - expected).max() < 0.005
    x, y, z = np.meshgrid(*grid.axes(), indexing="ij")
    w = np.abs(warped) ** 4
    centroid = np.array([np.sum(w * a) / w.sum() for a in (x, y, z)])
    assert np.linalg.norm(centroid - ref_point) < 1e-6  # trilinear: up to 5 um
    # the carrier's phase at the peak is the point's own (it was demodulated, interpolated, remodulated)
    peak = np.unravel_index(np.argmax(np.abs(warped)), grid.shape)
    assert abs(np.angle(warped[peak] * np.conj(expected[peak]))) < 0.15
    # bad input names the argument
    with pytest.raises(ValueError, match="iq:"):
        warp_to_reference(np.zeros((3, 3, 3), np.complex64), grid, pose, k2)
