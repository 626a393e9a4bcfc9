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
3. Off the grid: detection needs only the voxels, but each bubble's position is read
   from the volume at full precision. The IQ with its carrier taken out (the baseband)
   is sampled well above its band by the voxels (laterally the aperture's, axially the
   pulse's), so a cubic spline through it gives the complex field between them; the
   envelope's maximum is found on that interpolant by parabolic steps down to
   4/1000 of a voxel. On linear point targets at 90 dB channel SNR the peak lies within
   2 um of the target laterally (docs/results.md).
4. Axial position by the onset method (Christensen-Jeffries et al., IEEE TUFFC 64(11),
   2017): a bubble's echo lengthens and its peak moves later with its nonlinear response,
   while its leading edge stays tied to the arrival of the pulse. The shallow-side
   crossing of ``onset_fraction`` of the peak, on the interpolated axial line through
   the peak, is the raw depth.
5. Calibration (:mod:`processing.calibration`): the raw estimates (peak x, y; onset
   depth) become positions by the onset-to-centre offset and the scales measured on a
   point phantom (``ulaop calibrate``), and the agent's echo delay is taken out along
   the direction in which a later echo moves the compounded image
   (:func:`processing.acoustics.delay_shift`; off the axis that has a lateral part).

Volumes are [nx, ny, nz] (SPEC section 1: z fastest) on a :class:`VolumeGrid`.
Localizations are float32 [N, 4]: x, y, z [m] in the volume's frame and the envelope
amplitude at the fitted peak (the volume's units).
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import binary_erosion, map_coordinates, maximum_filter, spline_filter
from scipy.spatial import cKDTree

from processing import acoustics
from processing.beamform import VolumeGrid
from processing.calibration import Calibration
from processing.motion import carrier_removal

DEFAULT_THRESHOLD = 5.0  # x noise RMS: 14 dB, false alarms exp(-25) = 1.4e-11 per voxel
DEFAULT_ISOLATION_M = 1.0e-3  # about one lateral PSF width (0.9-1.3 mm) and the axial one (0.9 mm)
DEFAULT_ISOLATION_RATIO = 0.2  # -14 dB: neighbours dimmer than this do not disturb the fit
DEFAULT_SIDELOBE_RADIUS_M = 5.0e-3
DEFAULT_SIDELOBE_LEVEL = 0.1  # -20 dB, above the -23 dB worst side lobe measured
DEFAULT_ONSET_FRACTION = 0.5  # the -6 dB leading edge: steep (precise) yet early in the echo
EDGE_VOXELS = 2  # peaks closer to a face or an invalid voxel are dropped: the spline needs voxels beyond them
FINE_STEPS = (0.5, 0.25, 0.12, 0.06, 0.03, 0.015, 0.008, 0.004)  # voxels, the peak search's
ONSET_STEP = 0.05  # voxels between samples of the leading edge
ONSET_SPAN = 12.0  # voxels searched above the peak for the onset (the pulse's is ~4 deep)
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


def _spline_coefficients(volume: np.ndarray, grid: VolumeGrid, wavenumber_rad_m: float) -> list[np.ndarray]:
    """Cubic B-spline coefficients of the volume's baseband (real and imaginary parts):
    the IQ with its carrier exp(j wavenumber z) taken out varies slowly (its axial band
    is the pulse's, a fraction of the carrier's; laterally the aperture's), so a cubic
    spline through the voxels follows it far below the voxel size. An envelope (real)
    volume is taken as its own baseband."""
    if np.iscomplexobj(volume):
        base = np.asarray(volume) * carrier_removal(grid, wavenumber_rad_m)[None, None, :]
        parts = [base.real, base.imag]
    else:
        parts = [np.asarray(volume)]
    return [spline_filter(np.asarray(p, np.float64), order=3, mode="mirror") for p in parts]


def _envelope_at(coefficients: list[np.ndarray], u: np.ndarray) -> np.ndarray:
    """Envelope at voxel coordinates u [..., 3] (fractional), from the spline coefficients."""
    flat = u.reshape(-1, 3).T
    parts = [map_coordinates(c, flat, order=3, mode="mirror", prefilter=False) for c in coefficients]
    env = np.sqrt(sum(p * p for p in parts))
    return env.reshape(u.shape[:-1])


def _fine_peaks(coefficients: list[np.ndarray], start: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The envelope's maximum near each start [n, 3] (voxel coordinates): coordinate-wise
    parabolic steps through the interpolated envelope, halved until a few thousandths of
    a voxel. Returns (coordinates [n, 3], envelope there [n])."""
    u = start.astype(np.float64).copy()
    for h in FINE_STEPS:
        for axis in range(3):
            probe = np.repeat(u[:, None, :], 3, axis=1)
            probe[:, 0, axis] -= h
            probe[:, 2, axis] += h
            e_lo, e_mid, e_hi = _envelope_at(coefficients, probe).T
            curvature = e_lo - 2.0 * e_mid + e_hi
            step = np.where(curvature < 0.0, 0.5 * h * (e_lo - e_hi) / np.where(curvature < 0.0, curvature, -1.0), np.sign(e_hi - e_lo) * h)
            u[:, axis] += np.clip(step, -h, h)
    return u, _envelope_at(coefficients, u)


def _fine_onsets(coefficients: list[np.ndarray], peak: np.ndarray, level: np.ndarray) -> np.ndarray:
    """Axial voxel coordinate where the envelope, going up from each peak [n, 3] along z,
    first falls below ``level`` [n]: sampled every ONSET_STEP voxel, the crossing linearly
    interpolated between samples (exact to well under a micrometre at that step). NaN
    where the leading edge leaves the volume."""
    steps = np.arange(0.0, ONSET_SPAN + ONSET_STEP / 2, ONSET_STEP)
    line = np.repeat(peak[:, None, :], len(steps), axis=1)
    line[:, :, 2] -= steps[None, :]
    env = _envelope_at(coefficients, np.maximum(line, 0.0))
    below = (env < level[:, None]) & (line[:, :, 2] >= 0.0)
    first = np.argmax(below, axis=1)  # index of the first sample under the level (0: none)
    out = np.full(len(peak), np.nan)
    ok = below[np.arange(len(peak)), first] & (first > 0)
    i = np.nonzero(ok)[0]
    k = first[i]
    e_above, e_below = env[i, k - 1], env[i, k]
    frac = (e_above - level[i]) / (e_above - e_below)
    out[i] = peak[i, 2] - (steps[k - 1] + frac * ONSET_STEP)
    return out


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
    sound_speed_m_s: float,
    calibration: Calibration,
    threshold: float = DEFAULT_THRESHOLD,
    noise_level: float | None = None,
    isolation_m: float = DEFAULT_ISOLATION_M,
    isolation_ratio: float = DEFAULT_ISOLATION_RATIO,
    sidelobe_radius_m: float = DEFAULT_SIDELOBE_RADIUS_M,
    sidelobe_level: float = DEFAULT_SIDELOBE_LEVEL,
    onset_fraction: float = DEFAULT_ONSET_FRACTION,
    *,
    directions: np.ndarray | None = None,
    element_pos_m: np.ndarray | None = None,
    f_number: float = 1.0,
    valid: np.ndarray | None = None,
) -> np.ndarray:
    """Isolated microbubbles of one volume, float32 [N, 4]: x, y, z [m], amplitude.

    Parameters
    ----------
    volume : clutter-filtered IQ, complex [nx, ny, nz] with the carrier's phase (as
        beamformed), or its envelope (real, >= 0).
    grid : the volume's grid.
    center_frequency_hz, sound_speed_m_s : the transmit, for the carrier.
    calibration : from raw estimates (peak x, y; onset depth) to positions, measured on
        a phantom at ``onset_fraction`` (:mod:`processing.calibration`); ``RAW`` gives
        the raw estimates themselves.
    threshold : detection level in units of the noise RMS.
    noise_level : noise RMS of the volume (e.g. measured once per ensemble); None: robust
        estimate :func:`noise_rms` from this volume.
    isolation_m, isolation_ratio, sidelobe_radius_m, sidelobe_level : see the module
        notes; a radius of 0 turns its test off.
    onset_fraction : the fraction of the axial peak that marks the onset.
    directions, element_pos_m, f_number : the beamforming geometry, along which the
        agent's echo delay moves its image (:func:`acoustics.delay_shift`); without
        them the delay is taken out along z at c / 2.
    valid : bool [nx, ny, nz], the voxels whose data is whole (a motion-compensated
        ensemble: those inside the probe's field in every volume; outside, the resampling
        filled zeros, and the filter's residual at that border makes false peaks);
        None: all of them.

    Peaks within EDGE_VOXELS of the volume's faces or of an invalid voxel (or whose
    leading edge leaves the volume) are dropped.
    Rows are in the peaks' voxel order (C order).
    """
    vol = np.asarray(volume)
    if vol.shape != tuple(grid.shape):
        raise ValueError(f"volume: shape {vol.shape} does not match the grid's {tuple(grid.shape)}")
    env = np.abs(vol).astype(np.float32, copy=False)
    level = threshold * (noise_rms(env) if noise_level is None else noise_level)
    peaks = np.argwhere((env == maximum_filter(env, size=3, mode="nearest")) & (env > level))
    rules = ((isolation_m, isolation_ratio), (sidelobe_radius_m, 1.0 / sidelobe_level))
    peaks = peaks[isolated_peaks(peaks * np.asarray(grid.spacing_m), env[tuple(peaks.T)], rules)]
    whole = np.ones(env.shape, bool) if valid is None else np.asarray(valid, bool)
    inside = binary_erosion(whole, structure=np.ones((2 * EDGE_VOXELS + 1,) * 3, bool), border_value=0)
    peaks = peaks[inside[tuple(peaks.T)]]
    out = np.empty((0, 4), np.float32)
    if len(peaks) == 0:
        return out
    coefficients = _spline_coefficients(vol, grid, 4.0 * np.pi * center_frequency_hz / sound_speed_m_s)
    fine, amplitude = _fine_peaks(coefficients, peaks)
    onset = _fine_onsets(coefficients, fine, onset_fraction * amplitude)
    ok = np.all(np.abs(fine - peaks) <= 1.0, axis=1) & np.isfinite(onset)
    fine[:, 2] = onset
    fine, amplitude = fine[ok], amplitude[ok]
    pos = calibration.apply(np.asarray(grid.origin_m) + fine * np.asarray(grid.spacing_m))
    if calibration.echo_delay_s:
        if directions is None or element_pos_m is None:
            pos[:, 2] -= calibration.echo_delay_s * sound_speed_m_s / 2.0
        else:
            pos -= calibration.echo_delay_s * acoustics.delay_shift(pos, directions, element_pos_m, f_number, sound_speed_m_s)
    out = np.empty((len(pos), 4), np.float32)
    out[:, :3], out[:, 3] = pos, amplitude
    return out
