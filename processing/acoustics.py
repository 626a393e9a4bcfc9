"""Plane-wave transmit geometry, echo timing and the pulse: SPEC section 3, in one place.

The simulator (``drivers``) and the beamformer use these functions, so the two agree on
time by construction; the tests check them against hand-derived values.

Conventions: positions in metres in the probe frame (x lateral, y elevational, z axial),
times in seconds, time zero of a transmit is the instant the wavefront passes the probe
origin.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

SQRT_8_LN2 = np.sqrt(8.0 * np.log(2.0))  # FWHM = SQRT_8_LN2 * sigma for a Gaussian


def plane_wave_directions(angles_rad: np.ndarray) -> np.ndarray:
    """Unit propagation vectors n_i = (sin ax, sin ay, sqrt(1 - sin^2 ax - sin^2 ay)).

    Parameters
    ----------
    angles_rad : float [n_tx, 2], steering angles (ax, ay) [rad].

    Returns
    -------
    float64 [n_tx, 3].
    """
    angles_rad = np.atleast_2d(np.asarray(angles_rad, dtype=np.float64))
    sx, sy = np.sin(angles_rad[:, 0]), np.sin(angles_rad[:, 1])
    nz2 = 1.0 - sx**2 - sy**2
    if np.any(nz2 <= 0.0):
        raise ValueError("angles_rad: sin^2(ax) + sin^2(ay) must stay below 1")
    return np.stack([sx, sy, np.sqrt(nz2)], axis=1)


def firing_delays(directions: np.ndarray, element_pos_m: np.ndarray, sound_speed_m_s: float) -> np.ndarray:
    """Firing time [s] of each element for each transmit: ``n_i . p_e / c``.

    Negative values fire before time zero. Returns float64 [n_tx, n_el].
    """
    return np.asarray(directions) @ np.asarray(element_pos_m).T / sound_speed_m_s


def transmit_delays(directions: np.ndarray, points_m: np.ndarray, sound_speed_m_s: float) -> np.ndarray:
    """Time [s] at which transmit i's wavefront reaches each point: ``n_i . r / c``.

    Returns float64 [n_points, n_tx].
    """
    return np.asarray(points_m) @ np.asarray(directions).T / sound_speed_m_s


def receive_delays(points_m: np.ndarray, element_pos_m: np.ndarray, sound_speed_m_s: float) -> np.ndarray:
    """One-way time [s] from each point to each element: ``|r - p_e| / c``. [n_points, n_el]."""
    diff = np.asarray(points_m)[:, None, :] - np.asarray(element_pos_m)[None, :, :]
    return np.sqrt(np.sum(diff * diff, axis=-1)) / sound_speed_m_s


def echo_times(directions, points_m, element_pos_m, sound_speed_m_s) -> np.ndarray:
    """Two-way arrival time [s] of a point scatterer's echo: ``n_i.r/c + |r - p_e|/c``.

    Returns float64 [n_tx, n_points, n_el].
    """
    tx = transmit_delays(directions, points_m, sound_speed_m_s)  # [n_points, n_tx]
    rx = receive_delays(points_m, element_pos_m, sound_speed_m_s)  # [n_points, n_el]
    return tx.T[:, :, None] + rx[None, :, :]


def pulse_sigma_s(center_frequency_hz: float, cycles: float) -> float:
    """Standard deviation [s] of the transmitted tone burst's Gaussian envelope.

    A "3-cycle Gaussian pulse" is read as: the envelope's full width at half maximum spans
    ``cycles`` periods of the centre frequency.
    """
    return cycles / (center_frequency_hz * SQRT_8_LN2)


def two_way_sigma_s(center_frequency_hz: float, cycles: float) -> float:
    """Envelope sigma [s] of the two-way pulse ``a(t)``.

    The transducer's receive response is modelled as the same Gaussian band-pass as the
    transmitted burst, so a(t) is the burst convolved with it: Gaussian spectra multiply,
    so the envelope variance doubles (sigma * sqrt 2) and the centre frequency is kept.
    """
    return np.sqrt(2.0) * pulse_sigma_s(center_frequency_hz, cycles)


def two_way_pulse_envelope(t_s: np.ndarray, center_frequency_hz: float, cycles: float) -> np.ndarray:
    """Envelope of ``a(t)``: a unit-peak Gaussian that peaks at t = 0."""
    sigma = two_way_sigma_s(center_frequency_hz, cycles)
    t = np.asarray(t_s, dtype=np.float64)
    return np.exp(-0.5 * (t / sigma) ** 2)


def two_way_pulse(t_s: np.ndarray, center_frequency_hz: float, cycles: float) -> np.ndarray:
    """The two-way pulse ``a(t) = env(t) cos(2 pi f0 t)`` of SPEC section 3.

    Its analytic signal is ``env(t) exp(j 2 pi f0 t)`` to within exp(-(f0/sigma_f)^2/2)
    (about 1e-27 for a 3-cycle pulse), so ``env`` is its exact complex envelope.
    """
    t = np.asarray(t_s, dtype=np.float64)
    return two_way_pulse_envelope(t, center_frequency_hz, cycles) * np.cos(2.0 * np.pi * center_frequency_hz * t)


def pulse_half_duration_s(center_frequency_hz: float, cycles: float, level: float = 1e-4) -> float:
    """Half-length [s] of ``a(t)``'s support, where its envelope falls to ``level``."""
    return two_way_sigma_s(center_frequency_hz, cycles) * np.sqrt(-2.0 * np.log(level))


def wavelength_m(center_frequency_hz: float, sound_speed_m_s: float) -> float:
    return sound_speed_m_s / center_frequency_hz


def grating_lobe_free_sine(pitch_m: float, center_frequency_hz: float, sound_speed_m_s: float) -> float:
    """Largest sin(steering angle) along a grid axis without a grating lobe in the field.

    For a lattice of pitch p the first grating lobe enters visible space when
    p (1 + sin theta) >= lambda (e.g. Szabo, Diagnostic Ultrasound Imaging, ch. 7).
    """
    return wavelength_m(center_frequency_hz, sound_speed_m_s) / pitch_m - 1.0


def receive_window(
    directions: np.ndarray,
    element_pos_m: np.ndarray,
    depth_m: tuple[float, float],
    half_width_m: float,
    sound_speed_m_s: float,
    margin_s: float,
    fs_hz: float,
    block_samples: int = 64,
) -> tuple[float, int]:
    """First sample time and sample count that hold every echo from the imaged box.

    The box is |x|, |y| <= half_width, depth_m[0] <= z <= depth_m[1]. The echo time
    n.r/c + |r - p|/c grows with z (dt/dz = n_z + (z - 0)/|r - p| > 0), so the latest
    echo comes from the deep face and, the time being convex in r, from one of its
    corners; the earliest lies on the shallow face, found on a fine grid. ``margin_s``
    (the pulse's half-length) is added on both sides. t0 lands on the sample grid and the
    count is rounded up to whole blocks of ``block_samples`` (the transfer unit).

    Returns
    -------
    (t0_s, n_samples)
    """
    z0, z1 = depth_m
    corners = np.array([[sx * half_width_m, sy * half_width_m, z1] for sx in (-1, 1) for sy in (-1, 1)])
    t_late = echo_times(directions, corners, element_pos_m, sound_speed_m_s).max()
    u = np.linspace(-half_width_m, half_width_m, 41)
    xx, yy = np.meshgrid(u, u, indexing="ij")
    face = np.stack([xx.ravel(), yy.ravel(), np.full(xx.size, z0)], axis=1)
    t_early = echo_times(directions, face, element_pos_m, sound_speed_m_s).min()
    first = int(np.floor(max(t_early - margin_s, 0.0) * fs_hz))
    last = int(np.ceil((t_late + margin_s) * fs_hz))
    n_samples = -(-(last - first + 1) // block_samples) * block_samples
    return first / fs_hz, n_samples


def event_duration_s(directions: np.ndarray, element_pos_m: np.ndarray, sound_speed_m_s: float, t_end_s: float) -> float:
    """Time one transmit event occupies: from the earliest firing element to the window's end."""
    earliest_fire = min(0.0, float(firing_delays(directions, element_pos_m, sound_speed_m_s).min()))
    return t_end_s - earliest_fire


def transmit_field_factor(
    points_m: np.ndarray,
    directions: np.ndarray,
    aperture_radius_m: float,
    wavelength: float,
) -> np.ndarray:
    """Smooth amplitude factor of a finite plane-wave transmit at each point.

    A plane wave launched from a finite aperture only insonifies the prism swept by the
    aperture along n; a point r is traced back along n to the array plane at
    q = r - (z / n_z) n. Inside the aperture footprint (|q| < a) the factor is 1; across
    the edge it falls off as the edge diffraction zone of the Fresnel approximation, whose
    width grows as sqrt(lambda * z): factor = erfc((|q| - a) / (sqrt 2 s)) / 2 with
    s = sqrt(lambda * z) / 2, i.e. one half at the geometric shadow line. The timing of
    SPEC section 3 is unchanged; only the amplitude is weighted.

    Returns float64 [n_points, n_tx].
    """
    pts = np.ascontiguousarray(points_m, dtype=np.float64).reshape(-1, 3)
    n = np.ascontiguousarray(directions, dtype=np.float64)
    out = np.empty((len(pts), len(n)))
    _field_factor(pts, n, float(aperture_radius_m), float(wavelength), out)
    return out


@nb.njit(parallel=True, cache=True)
def _field_factor(pts, n, aperture_radius_m, wavelength, out):
    for p in nb.prange(pts.shape[0]):
        z = max(pts[p, 2], 0.0)
        edge = 0.5 * math.sqrt(wavelength * max(z, 1e-6))
        for i in range(n.shape[0]):
            qx = pts[p, 0] - z * (n[i, 0] / n[i, 2])
            qy = pts[p, 1] - z * (n[i, 1] / n[i, 2])
            out[p, i] = 0.5 * math.erfc((math.hypot(qx, qy) - aperture_radius_m) / (math.sqrt(2.0) * edge))


def receive_apodization(points_m: np.ndarray, element_pos_m: np.ndarray, f_number: float) -> np.ndarray:
    """The beamformer's receive weights [n, n_el]: a disc of diameter z / F around each
    point, tapered by (1 - rho^2)^2 and times the obliquity cos(theta) (the numba and CUDA
    kernels of ``processing.beamform`` inline the same formula)."""
    p = np.asarray(points_m, dtype=np.float64)[:, None, :]
    d = p - np.asarray(element_pos_m, dtype=np.float64)[None, :, :]
    half = p[..., 2] / (2.0 * f_number)
    rho2 = (d[..., 0] ** 2 + d[..., 1] ** 2) / half**2
    return np.where(rho2 < 1.0, (1.0 - rho2) ** 2, 0.0) * d[..., 2] / np.linalg.norm(d, axis=-1)


def delay_shift(points_m: np.ndarray, directions: np.ndarray, element_pos_m: np.ndarray, f_number: float, sound_speed_m_s: float) -> np.ndarray:
    """Where an echo that comes ``delta`` later than a point's own is imaged: at r + delta
    * shift [n, 3], in m per s of delay.

    The compounded image of the delayed echo peaks where every transmit i and element e
    sees it in step: (n_i + u_e) . shift = c, with u_e the unit vector from element e to
    the point. The equations disagree (the paths' obliquities differ), and the coherent
    sum settles on their least-squares solution weighted by the receive apodization. On
    the axis the shift is about c / 2 along z, 3.5 % more for the paper's steered
    transmits and oblique receive paths; off the axis it tilts toward
    the mean receive path, so an agent's ring-up moves a bubble laterally too (4 um at
    2.7 mm off the axis and 15 mm deep for the paper's 115 ns; the simulated bubble's
    image moves about 7 um there: docs/results.md).
    """
    p = np.asarray(points_m, dtype=np.float64).reshape(-1, 3)
    n = np.asarray(directions, dtype=np.float64)
    w = receive_apodization(p, element_pos_m, f_number)  # [points, elements]
    d = p[:, None, :] - np.asarray(element_pos_m, dtype=np.float64)[None, :, :]
    u = d / np.linalg.norm(d, axis=-1, keepdims=True)
    n_sum, nn = n.sum(axis=0), n.T @ n
    wu = np.einsum("pe,pei->pi", w, u)
    a = len(n) * np.einsum("pe,pei,pej->pij", w, u, u) + n_sum[None, :, None] * wu[:, None, :] + wu[:, :, None] * n_sum[None, None, :]
    a += w.sum(axis=1)[:, None, None] * nn[None]
    b = w.sum(axis=1)[:, None] * n_sum[None, :] + len(n) * wu
    return sound_speed_m_s * (np.linalg.pinv(a) @ b[..., None])[..., 0]  # minimum norm where the paths leave an axis free
