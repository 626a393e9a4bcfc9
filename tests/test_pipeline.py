"""The processing chain's glue against independent computations: the agent's echo delay
in the shipped config, the compounded image's axial scale, and the motion-compensating
resampling of IQ volumes (known rigid motions of an analytic point spread function)."""

from __future__ import annotations

import numpy as np
import pytest

from acquisition.config import builtin_config_path, load_config
from acquisition.simulation import session_physics
from processing import acoustics
from processing.beamform import VolumeGrid
from processing.motion import warp_to_reference
from processing.transforms import pose_matrix

C, F0 = 1540.0, 3.7e6


def leading_edge_s(t: np.ndarray, envelope: np.ndarray, fraction: float) -> float:
    e = envelope / envelope.max()
    i = int(np.argmax(e >= fraction))
    return float(t[i - 1] + (fraction - e[i - 1]) / (e[i] - e[i - 1]) * (t[i] - t[i - 1]))


def test_paper_configs_echo_delay_is_the_simulated_agents_onset_delay():
    cfg = load_config(builtin_config_path("paper"))
    w = session_physics(cfg).bubble_waveform
    t = w.t0_s + np.arange(w.env.size) / w.rate_hz
    # the linear scatterer's two-way pulse, straight from SPEC section 3: a Gaussian
    # envelope of sigma = sqrt(2) x the burst's (3 cycles FWHM), peak at t = 0
    sigma = np.sqrt(2) * cfg.sequence.pulse_cycles / F0 / np.sqrt(8 * np.log(2))
    linear = np.exp(-0.5 * (t / sigma) ** 2)
    delay = leading_edge_s(t, np.abs(w.env), 0.5) - leading_edge_s(t, linear, 0.5)
    assert cfg.processing.echo_delay_s == pytest.approx(delay, abs=2e-9)


def test_axial_scale_is_the_mean_depth_rate_of_the_echo_time():
    el = np.array([[0.0, 0.0, 0.0], [0.004, 0.0, 0.0]])
    point = np.array([[0.0, 0.0, 0.01]])
    straight = np.array([[0.0, 0.0, 1.0]])
    # one element under the point, f-number large enough to exclude the other
    assert acoustics.axial_scale(point, straight, el, f_number=3.0)[0] == pytest.approx(1.0)
    # a steered transmit and both elements, weighted by the apodization
    steered = acoustics.plane_wave_directions(np.radians([[10.0, 0.0]]))
    w = acoustics.receive_apodization(point, el, 0.5)[0]
    cos_rx = 0.01 / np.hypot(np.array([0.0, 0.004]), 0.01)
    expected = 0.5 * (np.cos(np.radians(10.0)) + np.sum(w * cos_rx) / np.sum(w))
    assert acoustics.axial_scale(point, steered, el, f_number=0.5)[0] == pytest.approx(expected)
    # the numbers of the check: the depth rate of tau, by finite differences
    dz = 1e-7
    tau = lambda z: steered[0, 2] * z / C + np.linalg.norm(np.array([0.0, 0.0, z]) - el[1]) / C  # noqa: E731
    assert (tau(0.01 + dz) - tau(0.01 - dz)) / (2 * dz) == pytest.approx((np.cos(np.radians(10.0)) + cos_rx[1]) / C)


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
        # trilinear interpolation of the envelope errs by about sum (h / sigma)^2 / 8 = 6 %
        assert np.abs(warped - expected).max() < 0.08
    x, y, z = np.meshgrid(*grid.axes(), indexing="ij")
    w = np.abs(warped) ** 4
    centroid = np.array([np.sum(w * a) / w.sum() for a in (x, y, z)])
    assert np.linalg.norm(centroid - ref_point) < 5e-6
    # the carrier's phase at the peak is the point's own (it was demodulated, interpolated, remodulated)
    peak = np.unravel_index(np.argmax(np.abs(warped)), grid.shape)
    assert abs(np.angle(warped[peak] * np.conj(expected[peak]))) < 0.15
    # bad input names the argument
    with pytest.raises(ValueError, match="iq:"):
        warp_to_reference(np.zeros((3, 3, 3), np.complex64), grid, pose, k2)
