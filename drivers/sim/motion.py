"""Seeded handheld probe motion: rigid, 6 degrees of freedom, slow drift plus tremor.

A hand holding a probe "as steadily as possible" (Harput et al. 2018) drifts slowly
(well below 2 Hz: posture, breathing) and shakes with physiological tremor, a narrow band
around 8-12 Hz (e.g. Elble & Koller, Tremor, 1990). The trajectory is scaled so that the
peak displacement of the imaged field's centre over the first second equals the paper's
measured 384 um.
"""

from __future__ import annotations

import numpy as np

from processing.transforms import pose_matrix

TREMOR_BAND_HZ = (8.0, 12.0)
DRIFT_BAND_HZ = (0.1, 1.5)
TREMOR_SHARE = 0.3  # tremor RMS / drift RMS, per degree of freedom
ROTATION_LEVER_M = 0.03  # rotations sized as if the hand pivots 3 cm above the field


def handheld_poses(
    times_s: np.ndarray,
    field_centre_m: np.ndarray,
    peak_displacement_m: float = 384e-6,
    seed: int = 1,
) -> np.ndarray:
    """Probe poses (SPEC section 1 matrices) at the given times, identity at times_s[0].

    Parameters
    ----------
    times_s : float [n], increasing, seconds from the session start.
    field_centre_m : [3], the point whose displacement is scaled (probe frame).
    peak_displacement_m : peak |M_k c - c| over the first second (or the session if shorter
        times are asked for: the trajectory is always drawn and scaled over >= 1 s).
    seed : the trajectory is a pure function of the seed.

    Returns
    -------
    float64 [n, 4, 4].
    """
    times_s = np.asarray(times_s, dtype=np.float64)
    rng = np.random.default_rng(seed)
    span = max(1.0, float(times_s[-1] - times_s[0]) + 1e-3)
    dt = 1e-3
    t = np.arange(0.0, span + dt, dt)
    # Draw 16 s more than needed: the FFT's frequency resolution is 1 / length, and the
    # drift band starts at 0.1 Hz.
    n_draw = t.size + int(16.0 / dt)
    dof = np.zeros((t.size, 6))
    for d in range(6):
        drift = _band_limited(rng, n_draw, dt, DRIFT_BAND_HZ)[: t.size]
        tremor = _band_limited(rng, n_draw, dt, TREMOR_BAND_HZ)[: t.size]
        dof[:, d] = drift + TREMOR_SHARE * tremor
    dof[:, 3:] /= ROTATION_LEVER_M  # metres of lever -> radians
    dof -= dof[0]
    centre = np.asarray(field_centre_m, dtype=np.float64)
    first_second = t <= 1.0
    scale = 1.0
    for _ in range(4):  # rotations make the displacement slightly non-linear in the scale
        poses = pose_matrix(scale * dof[first_second, 3:], scale * dof[first_second, :3])
        moved = np.einsum("nij,j->ni", poses[:, :3, :3], centre) + poses[:, :3, 3]
        peak = np.max(np.linalg.norm(moved - centre, axis=1))
        if peak == 0.0:
            break
        scale *= peak_displacement_m / peak
    rel = times_s - times_s[0]
    sampled = np.stack([np.interp(rel, t, scale * dof[:, d]) for d in range(6)], axis=1)
    return pose_matrix(sampled[:, 3:], sampled[:, :3])


def static_poses(n: int) -> np.ndarray:
    """Zero motion: identity poses [n, 4, 4]."""
    return np.broadcast_to(np.eye(4), (n, 4, 4)).copy()


def _band_limited(rng: np.random.Generator, n: int, dt: float, band_hz: tuple[float, float]) -> np.ndarray:
    """Unit-RMS Gaussian noise with a flat spectrum inside ``band_hz`` and none outside."""
    spectrum = np.fft.rfft(rng.standard_normal(n))
    f = np.fft.rfftfreq(n, dt)
    spectrum[(f < band_hz[0]) | (f > band_hz[1])] = 0.0
    x = np.fft.irfft(spectrum, n)
    return x / np.sqrt(np.mean(x**2))
