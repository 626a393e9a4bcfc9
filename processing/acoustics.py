"""Plane-wave transmit geometry, echo timing and the pulse: SPEC section 3, in one place.

The simulator (``drivers``) and the beamformer use these functions, so the two agree on
time by construction; the tests check them against hand-derived values.

Conventions: positions in metres in the probe frame (x lateral, y elevational, z axial),
times in seconds, time zero of a transmit is the instant the wavefront passes the probe
origin.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum

import numba as nb
import numpy as np

from processing.fastmath import cis_turns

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


@nb.njit(inline="always", fastmath=True)
def element_directivity(cos_t, kw2):
    """A soft-baffled piston element's gain cos(theta) sinc(w sin(theta) / lambda), from
    cos(theta) and kw2 = (pi w / lambda)^2, by the sinc's series in x^2 = kw2 sin^2(theta)
    (x <= 2.1 for w <= pitch: error < 1e-4; branch-free, so loops over it vectorise)."""
    x2 = kw2 * (1.0 - cos_t * cos_t)
    return cos_t * (1.0 + x2 * (-1.0 / 6 + x2 * (1.0 / 120 + x2 * (-1.0 / 5040 + x2 * (1.0 / 362880)))))


def directivity_kw2(element_width_m: float, wavelength_m: float) -> float:
    """(pi w / lambda)^2, the argument :func:`element_directivity` takes."""
    return (np.pi * element_width_m / wavelength_m) ** 2


class TransmitModel(StrEnum):
    """How the beamformer takes a transmit's arrival at a voxel (``processing.transmit_model``)."""

    APERTURE = "aperture"  # the finite, sparse aperture's field (finite_aperture_transmit)
    PLANE = "plane"  # the ideal plane wave, n_i . r / c


ARRIVAL_WINDOW_S = 8e-7  # |E|^2 is weighed over n . r / c +- this (paper probe: its peak lies within 0.25 us)
ARRIVAL_POINTS = 17  # 100 ns apart: |E|^2 of one arrival is sigma_tx / sqrt 2 = 240 ns wide
ARRIVAL_BIN_S = 2e-8  # the elements' arrivals are binned this finely (linearly: the envelope errs by (bin / sigma)^2 / 8 = 4e-4)
ARRIVAL_REACH_SIGMAS = 3.5  # an arrival counts where its Gaussian is above exp(-3.5^2 / 2) = 2e-3


def finite_aperture_transmit(
    points_m: np.ndarray,
    directions: np.ndarray,
    element_pos_m: np.ndarray,
    sound_speed_m_s: float,
    center_frequency_hz: float,
    cycles: float,
    element_width_m: float,
) -> tuple[np.ndarray, np.ndarray]:
    """How the plane wave of a finite, sparse aperture reaches each point, against the ideal one.

    Each element e fires the burst (SPEC 3.4's envelope, sigma_tx) at n_i . p_e / c and
    radiates a spherical wave of gain cos(theta) sinc(w sin(theta) / lambda) / |r - p_e|
    (a baffled piston of width w, as on receive); the field at r is their sum, with
    complex envelope E(t) = sum_e g_e env(t - t_e) exp(-j 2 pi f0 t_e), t_e = n_i . p_e / c
    + |r - p_e| / c. A dense aperture without a rim gives -j lambda rho env(t - n_i . r / c)
    exp(-j 2 pi f0 n_i . r / c) (Huygens' integral by stationary phase, rho the element
    density). A sparse spiral of 512 elements and its 9.6 mm rim move the envelope's peak
    by tens to hundreds of nanoseconds and the carrier's phase by up to half a period, in
    a pattern of its own for each transmit (docs/results.md: what a beamformer that assumes
    the ideal wave loses). Returned, per point and transmit:

    - ``delay_s`` float64 [n, n_tx]: the centroid of |E(t)|^2 over n_i . r / c +-
      ARRIVAL_WINDOW_S, less n_i . r / c: the delay of the one pulse that best stands for
      the field, continuous in r even where two arrivals of the wave compete (its peak
      would jump between them);
    - ``ratio`` complex128 [n, n_tx]: E there over the dense aperture's -j lambda rho
      exp(-j 2 pi f0 n_i . r / c), with rho = n_el / (pi a^2) the spiral's mean density
      (a its radius): 1 for the ideal wave; its phase is the carrier's lag, its modulus
      the field's strength (about 1 inside the insonified prism, falling off outside).
    """
    pts = np.ascontiguousarray(points_m, dtype=np.float64).reshape(-1, 3)
    n = np.ascontiguousarray(directions, dtype=np.float64)
    el = np.ascontiguousarray(element_pos_m, dtype=np.float64)
    radius = float(np.max(np.hypot(el[:, 0], el[:, 1])))
    wavelength = sound_speed_m_s / center_frequency_hz
    delay, ratio = np.empty((len(pts), len(n))), np.empty((len(pts), len(n)), np.complex128)
    kw2 = directivity_kw2(element_width_m, wavelength)
    sigma = pulse_sigma_s(center_frequency_hz, cycles)
    reach = int(np.ceil(ARRIVAL_REACH_SIGMAS * sigma / ARRIVAL_BIN_S))
    gaussian = np.exp(-0.5 * (np.arange(-reach, reach + 1) * ARRIVAL_BIN_S / sigma) ** 2)
    step = int(round(2 * ARRIVAL_WINDOW_S / (ARRIVAL_POINTS - 1) / ARRIVAL_BIN_S))
    _arrival(pts, n, el, 1.0 / sound_speed_m_s, center_frequency_hz, kw2, ARRIVAL_BIN_S, step, ARRIVAL_POINTS, gaussian, delay, ratio)
    return delay, ratio / (-1j * wavelength * len(el) / (np.pi * radius**2))


@nb.njit(parallel=True, fastmath=True, cache=True)
def _arrival(pts, n, el, inv_c, f0, kw2, bin_s, step, n_points, gaussian, delay, ratio):
    """Each element's arrival is an impulse g_e exp(-j 2 pi f0 t_e), spread linearly onto
    the two nearest of a fine lattice of bins (``bin_s``) around the ideal arrival; E(t) is
    that histogram convolved with the envelope (``gaussian``, on the same lattice), read
    at ``n_points`` lattice points ``step`` bins apart for the centroid and at the
    centroid's two neighbours, linearly, for the amplitude."""
    n_el, n_tx = el.shape[0], n.shape[0]
    reach = (gaussian.shape[0] - 1) // 2
    half = (n_points - 1) // 2 * step  # the evaluation window, in bins from the ideal arrival
    n_bins = 2 * (half + reach) + 2
    origin = half + reach  # the bin of the ideal arrival
    for p in nb.prange(pts.shape[0]):
        path = np.empty(n_el)  # |r - p_e| / c, and the element's gain towards r: the same for every transmit
        gain = np.empty(n_el)
        for e in range(n_el):
            dx, dy, dz = pts[p, 0] - el[e, 0], pts[p, 1] - el[e, 1], pts[p, 2] - el[e, 2]
            r = math.sqrt(dx * dx + dy * dy + dz * dz)
            path[e] = r * inv_c
            gain[e] = element_directivity(max(dz / r, 0.0), kw2) / r
        h_re = np.empty(n_bins)
        h_im = np.empty(n_bins)
        for i in range(n_tx):
            t_pw = (n[i, 0] * pts[p, 0] + n[i, 1] * pts[p, 1] + n[i, 2] * pts[p, 2]) * inv_c
            h_re[:] = 0.0
            h_im[:] = 0.0
            for e in range(n_el):
                te = (n[i, 0] * el[e, 0] + n[i, 1] * el[e, 1] + n[i, 2] * el[e, 2]) * inv_c + path[e] - t_pw  # behind the ideal arrival
                u = te / bin_s + origin
                k = int(math.floor(u))
                if k < 0 or k >= n_bins - 1:
                    continue  # beyond the window's reach
                cos_p, sin_p = cis_turns(f0 * te)
                a_re, a_im = gain[e] * cos_p, -gain[e] * sin_p  # g exp(-j 2 pi f0 t_e), less the ideal wave's phase
                f = u - k
                h_re[k] += (1.0 - f) * a_re
                h_im[k] += (1.0 - f) * a_im
                h_re[k + 1] += f * a_re
                h_im[k + 1] += f * a_im
            energy = moment = 0.0
            for j in range(n_points):
                c = origin - half + j * step
                er = ei = 0.0
                for d in range(-reach, reach + 1):
                    er += h_re[c + d] * gaussian[reach - d]
                    ei += h_im[c + d] * gaussian[reach - d]
                m = er * er + ei * ei
                energy += m
                moment += m * (c - origin)
            t_bins = moment / energy if energy > 0.0 else 0.0
            c0 = int(math.floor(t_bins)) + origin
            f = t_bins + origin - c0
            er = ei = 0.0
            for d in range(-reach, reach + 1):  # E at the centroid, between its two lattice neighbours
                wd = (1.0 - f) * gaussian[reach - d] + f * gaussian[reach - d + 1] if d > -reach else (1.0 - f) * gaussian[reach - d]
                er += h_re[c0 + d] * wd
                ei += h_im[c0 + d] * wd
            delay[p, i] = t_bins * bin_s
            ratio[p, i] = complex(er, ei)


FIELD_TABLE_SPACING_M = (2.5e-4, 2.5e-4, 5.0e-4)  # a table's spacing: its phase within ~0.05 turns where the wave is strong


@dataclass(frozen=True)
class TransmitField:
    """:func:`finite_aperture_transmit` tabulated on a grid of the probe frame, for points
    that are many and move (a simulated session's scatterers): ``delay_s`` and ``ratio``
    [n_tx, nx, ny, nz], ``origin_m`` the centre of table point [0, 0, 0]. Read back by
    trilinear interpolation (:meth:`at`), clamped at the table's faces."""

    origin_m: tuple[float, float, float]
    spacing_m: tuple[float, float, float]
    delay_s: np.ndarray
    ratio: np.ndarray

    @classmethod
    def over(cls, box_m, spacing_m, directions, element_pos_m, sound_speed_m_s, center_frequency_hz, cycles, element_width_m) -> TransmitField:
        """The table over ``box_m`` ((x0, x1), (y0, y1), (z0, z1)) at ``spacing_m`` or finer."""
        axes = [np.linspace(lo, hi, max(2, int(np.ceil((hi - lo) / d)) + 1)) for (lo, hi), d in zip(box_m, spacing_m)]
        points = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        delay, ratio = finite_aperture_transmit(points, directions, element_pos_m, sound_speed_m_s, center_frequency_hz, cycles, element_width_m)
        shape = (len(directions), *(len(a) for a in axes))
        table = lambda a, dtype: np.ascontiguousarray(a.T.reshape(shape), dtype)  # noqa: E731
        return cls(tuple(float(a[0]) for a in axes), tuple(float(a[1] - a[0]) for a in axes), table(delay, np.float32), table(ratio, np.complex64))

    def at(self, points_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(delay_s float64 [n, n_tx], ratio complex128 [n, n_tx]) at the points [n, 3]."""
        pts = np.ascontiguousarray(points_m, dtype=np.float64).reshape(-1, 3)
        delay = np.empty((len(pts), self.delay_s.shape[0]))
        ratio = np.empty((len(pts), self.delay_s.shape[0]), np.complex128)
        _trilinear(pts, np.asarray(self.origin_m), np.asarray(self.spacing_m), self.delay_s, self.ratio, delay, ratio)
        return delay, ratio


@nb.njit(parallel=True, cache=True)
def _trilinear(pts, origin, spacing, delay_table, ratio_table, delay, ratio):
    n_tx, nx, ny, nz = delay_table.shape
    for p in nb.prange(pts.shape[0]):
        fx = min(max((pts[p, 0] - origin[0]) / spacing[0], 0.0), nx - 1.0)
        fy = min(max((pts[p, 1] - origin[1]) / spacing[1], 0.0), ny - 1.0)
        fz = min(max((pts[p, 2] - origin[2]) / spacing[2], 0.0), nz - 1.0)
        ix, iy, iz = min(int(fx), nx - 2), min(int(fy), ny - 2), min(int(fz), nz - 2)
        ux, uy, uz = fx - ix, fy - iy, fz - iz
        for i in range(n_tx):
            d = 0.0
            r = 0j
            for a in range(2):
                wa = ux if a else 1.0 - ux
                for b in range(2):
                    wb = wa * (uy if b else 1.0 - uy)
                    for c in range(2):
                        w = wb * (uz if c else 1.0 - uz)
                        d += w * delay_table[i, ix + a, iy + b, iz + c]
                        r += w * ratio_table[i, ix + a, iy + b, iz + c]
            delay[p, i] = d
            ratio[p, i] = r
