"""Microbubble detection and sub-voxel localization in one clutter-filtered volume.

1. Detection: local maxima (3 x 3 x 3) of the envelope above ``threshold`` times the
   volume's noise RMS. After clutter filtering most voxels hold noise only, so the RMS
   is read robustly from the median envelope: for circular complex Gaussian noise of RMS
   n the envelope is Rayleigh with median n sqrt(ln 2), and P(envelope > k n) = exp(-k^2)
   per voxel. That bounds the false-alarm rate: at the default k = 5, 1.4e-11 per voxel
   (local maxima are fewer than exceedances).
2. Isolation: a peak is dropped when another peak at least ``isolation_ratio`` times as
   bright lies within ``isolation_m``: overlapping point spread functions shift each
   other's maxima, and a pair of bubbles localized as one lands between them. The ratio
   lets a bright bubble keep its place next to its own side lobes. Side lobes: the sparse
   spiral's compounded PSF has a side-lobe plateau whose peaks reach -23 to -35 dB at 1 to
   5 mm from the main lobe (measured on the paper's setup), well above the noise for a
   bright bubble; a peak is taken for one, and dropped, when a peak brighter by
   1 / ``sidelobe_level`` lies within ``sidelobe_radius_m``. A real bubble that much
   dimmer next to a bright one is lost with them (indistinguishable from a side lobe).
3. Axial position by the onset method (Christensen-Jeffries et al., IEEE TUFFC 64(11),
   2017): a bubble's echo lengthens and its peak moves later with its nonlinear response,
   while its leading edge stays tied to the arrival of the pulse. The shallow-side
   crossing of ``onset_fraction`` of the axial profile's peak is found by linear
   interpolation, then moved down by the constant onset-to-centre depth of the known
   two-way pulse envelope (:func:`onset_offset_m`).
4. Lateral and elevational positions by a Gaussian fit: a least-squares parabola through
   log envelope over +-``half_window`` voxels along each axis, weighted by the squared
   envelope so that the low-SNR flanks count less (Guo, IEEE Signal Process. Mag. 28(5),
   2011). It is closed-form (no iterations per bubble), close to the Cramer-Rao bound for
   near-Gaussian main lobes (Sobolewski et al., IEEE TUFFC 2024), and takes each axis'
   width from the data, which matters here because the lateral PSF widens from 0.9 to
   1.3 mm across the field. A weighted centroid would be pulled toward the voxel centre
   by its truncated window, and radial symmetry assumes a round PSF.

Volumes are [nx, ny, nz] (SPEC section 1: z fastest) on a :class:`VolumeGrid`.
Localizations are float32 [N, 4]: x, y, z [m] in the volume's frame and the envelope
amplitude at the fitted peak (the volume's units).
"""

from __future__ import annotations

import numba as nb
import numpy as np
from scipy.ndimage import maximum_filter
from scipy.spatial import cKDTree

from processing import acoustics
from processing.beamform import VolumeGrid

DEFAULT_THRESHOLD = 5.0  # x noise RMS: 14 dB, false alarms exp(-25) = 1.4e-11 per voxel
DEFAULT_ISOLATION_M = 1.0e-3  # about one lateral PSF width (0.9-1.3 mm) and the axial one (0.9 mm)
DEFAULT_ISOLATION_RATIO = 0.2  # -14 dB: neighbours dimmer than this do not disturb the fit
DEFAULT_SIDELOBE_RADIUS_M = 5.0e-3
DEFAULT_SIDELOBE_LEVEL = 0.1  # -20 dB, above the -23 dB worst side lobe measured
DEFAULT_ONSET_FRACTION = 0.5  # the -6 dB leading edge: steep (precise) yet early in the echo
DEFAULT_HALF_WINDOW = 2  # voxels each side in the Gaussian fits
_SQRT_LN2 = np.sqrt(np.log(2.0))


def noise_rms(envelope: np.ndarray) -> float:
    """Robust RMS of complex Gaussian noise from an envelope volume: median / sqrt(ln 2)."""
    return float(np.median(envelope)) / _SQRT_LN2


def onset_offset_m(center_frequency_hz: float, pulse_cycles: float, sound_speed_m_s: float, fraction: float = DEFAULT_ONSET_FRACTION) -> float:
    """Depth [m] from the onset (``fraction`` of the peak on the leading edge) to the centre.

    Read off ``acoustics.two_way_pulse_envelope`` (the two-way pulse a(t) of SPEC section
    3, peak at t = 0) and mapped to depth by c / 2, the beamformer's two-way scale.
    """
    if not 0.0 < fraction < 1.0:
        raise ValueError(f"fraction: must lie in (0, 1), got {fraction}")
    t = np.linspace(-acoustics.pulse_half_duration_s(center_frequency_hz, pulse_cycles), 0.0, 8193)
    env = acoustics.two_way_pulse_envelope(t, center_frequency_hz, pulse_cycles)  # rising on t <= 0
    return float(-np.interp(fraction, env, t) * sound_speed_m_s / 2.0)


@nb.njit(cache=True, fastmath=True)
def _gaussian_vertex(profile):
    """Weighted least-squares parabola through log(profile) at u = -h..h.

    Returns (opens downward, vertex u, log value at the vertex, log value of the fit at
    u = 0). A flag, not NaN: fastmath assumes finite values.
    """
    h = (profile.size - 1) // 2
    s0 = s1 = s2 = s3 = s4 = t0 = t1 = t2 = 0.0
    for i in range(profile.size):
        u = float(i - h)
        y = max(profile[i], 1e-30)
        w = y * y
        ly = np.log(y)
        s0 += w
        s1 += w * u
        s2 += w * u * u
        s3 += w * u * u * u
        s4 += w * u * u * u * u
        t0 += w * ly
        t1 += w * u * ly
        t2 += w * u * u * ly
    # normal equations [[s4 s3 s2] [s3 s2 s1] [s2 s1 s0]] (a, b, c) = (t2, t1, t0), Cramer's rule
    det = s4 * (s2 * s0 - s1 * s1) - s3 * (s3 * s0 - s1 * s2) + s2 * (s3 * s1 - s2 * s2)
    a = (t2 * (s2 * s0 - s1 * s1) - s3 * (t1 * s0 - s1 * t0) + s2 * (t1 * s1 - s2 * t0)) / det
    b = (s4 * (t1 * s0 - s1 * t0) - t2 * (s3 * s0 - s1 * s2) + s2 * (s3 * t0 - t1 * s2)) / det
    c = (s4 * (s2 * t0 - t1 * s1) - s3 * (s3 * t0 - t1 * s2) + t2 * (s3 * s1 - s2 * s2)) / det
    if a >= 0.0:
        return False, 0.0, 0.0, 0.0
    return True, -b / (2.0 * a), c - b * b / (4.0 * a), c


@nb.njit(cache=True, fastmath=True)
def _axis_fit(env, ix, iy, iz, axis, profile):
    """:func:`_gaussian_vertex` of the profile through voxel (ix, iy, iz) along ``axis``."""
    h = (profile.size - 1) // 2
    for i in range(profile.size):
        d = i - h
        profile[i] = env[ix + d, iy, iz] if axis == 0 else (env[ix, iy + d, iz] if axis == 1 else env[ix, iy, iz + d])
    return _gaussian_vertex(profile)


@nb.njit(cache=True, fastmath=True)
def _log_parabola_crossing(e0, e1, e2, level):
    """Where, in [0, 1] samples after e0, the edge through e0 < level <= e1 crosses level.

    The log envelope of a Gaussian-like echo is a parabola: through (0, 1, 2) it gives the
    crossing without the bias a straight line has on the convex foot of the edge (about
    -6 um on the paper's 100 um axial voxels). Falls back to the straight line when the
    three samples are not log-concave or a sample is not positive.
    """
    lin = (level - e0) / (e1 - e0)
    if e0 <= 0.0 or e1 <= 0.0 or e2 <= 0.0:
        return lin
    y0, y1, y2, t = np.log(e0), np.log(e1), np.log(e2), np.log(level)
    a = 0.5 * (y2 - 2.0 * y1 + y0)
    b = y1 - y0 - a
    if a >= 0.0:
        return lin
    disc = b * b - 4.0 * a * (y0 - t)
    if disc < 0.0:
        return lin
    u = (-b + np.sqrt(disc)) / (2.0 * a)  # the rising branch's root (a < 0: the smaller root)
    if u < 0.0 or u > 1.0:
        u = (-b - np.sqrt(disc)) / (2.0 * a)
    return u if 0.0 <= u <= 1.0 else lin


@nb.njit(cache=True, fastmath=True, nogil=True)
def _refine_peaks(env, peaks, half_window, fraction):
    """Sub-voxel (x, y, z-onset) voxel coordinates and peak amplitude of each peak.

    Returns (float64 [n, 4], bool [n]): false where the peak's window or its onset leaves
    the volume, or a fit's vertex lies beyond the neighbouring voxels (not a clean peak).
    """
    nx, ny, nz = env.shape
    h = half_window
    out = np.zeros((peaks.shape[0], 4))
    ok = np.zeros(peaks.shape[0], np.bool_)
    profile = np.empty(2 * h + 1)
    for p in range(peaks.shape[0]):
        ix, iy, iz = peaks[p, 0], peaks[p, 1], peaks[p, 2]
        if ix < h or iy < h or iz < h or ix + h >= nx or iy + h >= ny or iz + h >= nz:
            continue
        ok_x, ux, log_x, fit0_x = _axis_fit(env, ix, iy, iz, 0, profile)
        ok_y, uy, log_y, fit0_y = _axis_fit(env, ix, iy, iz, 1, profile)
        ok_z, uz, log_z, _ = _axis_fit(env, ix, iy, iz, 2, profile)
        if not (ok_x and ok_y and ok_z and abs(ux) <= 1.0 and abs(uy) <= 1.0 and abs(uz) <= 1.0):
            continue
        level = fraction * np.exp(log_z)
        k = iz - 1
        while k >= 0 and env[ix, iy, k] >= level:
            k -= 1
        if k < 0:
            continue  # leading edge outside the volume
        out[p, 0] = ix + ux
        out[p, 1] = iy + uy
        out[p, 2] = k + _log_parabola_crossing(env[ix, iy, k], env[ix, iy, k + 1], env[ix, iy, k + 2], level)
        out[p, 3] = np.exp(log_z + (log_x - fit0_x) + (log_y - fit0_y))
        ok[p] = True
    return out, ok


def isolated_peaks(positions_m: np.ndarray, amplitudes: np.ndarray, rules: tuple[tuple[float, float], ...]) -> np.ndarray:
    """Mask of the peaks that pass every (radius_m, ratio) rule: a peak is dropped when
    another lies within radius_m with at least ``ratio`` times its amplitude.

    positions_m : float [n, 3]; amplitudes : float [n].
    """
    keep = np.ones(len(positions_m), bool)
    if len(positions_m) < 2:
        return keep
    tree = cKDTree(positions_m)
    for radius_m, ratio in rules:
        if radius_m <= 0:
            continue
        i, j = tree.query_pairs(radius_m, output_type="ndarray").T
        keep[i[amplitudes[j] >= ratio * amplitudes[i]]] = False
        keep[j[amplitudes[i] >= ratio * amplitudes[j]]] = False
    return keep


def localize_bubbles(
    volume: np.ndarray,
    grid: VolumeGrid,
    center_frequency_hz: float,
    pulse_cycles: float,
    sound_speed_m_s: float,
    threshold: float = DEFAULT_THRESHOLD,
    noise_level: float | None = None,
    isolation_m: float = DEFAULT_ISOLATION_M,
    isolation_ratio: float = DEFAULT_ISOLATION_RATIO,
    sidelobe_radius_m: float = DEFAULT_SIDELOBE_RADIUS_M,
    sidelobe_level: float = DEFAULT_SIDELOBE_LEVEL,
    onset_fraction: float = DEFAULT_ONSET_FRACTION,
    half_window: int = DEFAULT_HALF_WINDOW,
    *,
    echo_delay_s: float = 0.0,
    directions: np.ndarray | None = None,
    element_pos_m: np.ndarray | None = None,
    f_number: float = 1.0,
) -> np.ndarray:
    """Isolated microbubbles of one volume, float32 [N, 4]: x, y, z [m], amplitude.

    Parameters
    ----------
    volume : clutter-filtered IQ, complex [nx, ny, nz], or its envelope (real, >= 0).
    grid : the volume's grid.
    center_frequency_hz, pulse_cycles, sound_speed_m_s : the transmit, for the onset offset.
    threshold : detection level in units of the noise RMS.
    noise_level : noise RMS of the volume (e.g. measured once per ensemble); None: robust
        estimate :func:`noise_rms` from this volume.
    isolation_m, isolation_ratio, sidelobe_radius_m, sidelobe_level : see the module
        notes; a radius of 0 turns its test off.
    onset_fraction : the fraction of the axial peak that marks the onset.
    half_window : voxels each side of the peak in the lateral Gaussian fits.
    echo_delay_s : how much later the agent's echo sets in than a linear scatterer's
        (its ring-up), a property of the agent and the pulse measured on a calibration
        target (``processing.echo_delay_s`` in the config).
    directions, element_pos_m, f_number : the beamforming geometry; when given, the
        onset-to-centre depth is divided by :func:`acoustics.axial_scale` at each
        localization (the compounded PSF is stretched by steering and receive obliquity).

    Peaks whose fit window or leading edge is cut by the volume's faces are dropped.
    Rows are in the peaks' voxel order (C order).
    """
    env = np.abs(np.asarray(volume)).astype(np.float32, copy=False)
    if env.shape != tuple(grid.shape):
        raise ValueError(f"volume: shape {env.shape} does not match the grid's {tuple(grid.shape)}")
    if half_window < 1:
        raise ValueError(f"half_window: must be at least 1, got {half_window}")
    level = threshold * (noise_rms(env) if noise_level is None else noise_level)
    peaks = np.argwhere((env == maximum_filter(env, size=3, mode="nearest")) & (env > level))
    rules = ((isolation_m, isolation_ratio), (sidelobe_radius_m, 1.0 / sidelobe_level))
    peaks = peaks[isolated_peaks(peaks * np.asarray(grid.spacing_m), env[tuple(peaks.T)], rules)]
    fit, ok = _refine_peaks(env, peaks.astype(np.int64), int(half_window), float(onset_fraction))
    fit = fit[ok]
    out = np.empty((len(fit), 4), np.float32)
    out[:, :3] = np.asarray(grid.origin_m) + fit[:, :3] * np.asarray(grid.spacing_m)
    # the echo's onset lies (t_onset + delay) after the scatterer's echo time, i.e.
    # (offset - delay c / 2) above it on the pulse's c / 2 scale, stretched by 1 / scale
    offset = onset_offset_m(center_frequency_hz, pulse_cycles, sound_speed_m_s, onset_fraction) - echo_delay_s * sound_speed_m_s / 2.0
    scale = 1.0 if directions is None or element_pos_m is None else acoustics.axial_scale(out[:, :3], directions, element_pos_m, f_number)
    out[:, 2] += offset / scale
    out[:, 3] = fit[:, 3]
    return out
