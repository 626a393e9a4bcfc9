"""SVD clutter filter over an ensemble of compounded IQ volumes.

The ensemble [n_t, nx, ny, nz] is read as the Casorati matrix S (voxels x time). Tissue
moves slowly and coherently, so it fills the few largest singular components; moving
microbubbles spread over many smaller ones; white noise makes the flat floor
(Demene et al., IEEE TMI 34(11), 2015). The filter keeps components [low, high).

S has ~1e5 rows and only n_t ~ 50-200 columns, so the temporal singular vectors V and
the singular values come from the small Gram matrix G = S^H S = V diag(s^2) V^H, and the
filtered ensemble is S V_k V_k^H: two matrix products over the voxels, no SVD of S.
G is accumulated in double precision: tissue is 40-60 dB above the bubbles, so its
squared spectrum spans 1e8-1e12, beyond float32's 7 digits.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from scipy.linalg.blas import zherk

if TYPE_CHECKING:
    from processing.beamform import VolumeGrid

ROBUST_K = 3.0  # samples within k sigma of the tissue value belong to it
ROBUST_ITERATIONS = 2
ROBUST_CANDIDATES = 5  # smallest-magnitude samples tried as the tissue value
MIN_TISSUE_SAMPLES = 8  # a voxel's samples left after the exclusion, below which all of them are used
# semi-axes, in wavelengths, of the samples around a found bubble kept out of the tissue
# value: its PSF down to where what is left no longer moves it (docs/results.md)
EXCLUSION_LATERAL_WAVELENGTHS, EXCLUSION_AXIAL_WAVELENGTHS = 2.5, 1.5
GRAM_BLOCK_VOXELS = 16384  # voxels converted to complex128 at a time (n_t x 16384 x 16 B = 26 MB at n_t = 100)


@dataclass(frozen=True)
class ClutterFiltered:
    """A filtered ensemble with what a node logs about it.

    ensemble : complex64 [n_t, nx, ny, nz], the kept components only.
    singular_values : float64 [n_t], of the Casorati matrix, descending.
    low, high : components [low, high) were kept; [0, low) is tissue, [high, n_t) noise.
    """

    ensemble: np.ndarray
    singular_values: np.ndarray
    low: int
    high: int


def casorati_spectrum(ensemble: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Singular values and temporal singular vectors of the ensemble's Casorati matrix.

    Parameters
    ----------
    ensemble : complex [n_t, nx, ny, nz] (any trailing voxel shape).

    Returns
    -------
    (float64 [n_t] descending, complex128 [n_t, n_t] whose column k is singular vector k).
    """
    x = np.asarray(ensemble).reshape(len(ensemble), -1)
    n_t = x.shape[0]
    gram = np.zeros((n_t, n_t), np.complex128, order="F")
    for start in range(0, x.shape[1], GRAM_BLOCK_VOXELS):
        # x.T is (voxels x time) in Fortran order, so BLAS reads it in place; trans=2 makes
        # A^H A = S^H S (upper triangle), and Hermitian rank-k halves the products of a gemm.
        block = x[:, start : start + GRAM_BLOCK_VOXELS].astype(np.complex128)
        gram = zherk(1.0, block.T, beta=1.0, c=gram, trans=2, overwrite_c=1)
    power, vectors = np.linalg.eigh(gram, UPLO="U")
    return np.sqrt(np.clip(power[::-1], 0.0, None)), vectors[:, ::-1]


def tissue_cutoff(singular_values: np.ndarray) -> int:
    """Number of tissue components: the turning point of the log spectrum's decay.

    The component farthest below the chord joining the first and last points of
    log10(s) against the component index (the "kneedle" rule, Satopaa et al., ICDCS
    workshops 2011): where the steep tissue decay meets the slow bubble-and-noise tail.
    It needs no threshold or noise model, and does not move when the whole spectrum is
    scaled. Returns an index in [1, n_t - 2].
    """
    s = np.asarray(singular_values, dtype=np.float64)
    if s.size < 3:
        raise ValueError(f"singular_values: need at least 3, got {s.size}")
    y = np.log10(np.maximum(s, s[0] * 1e-12))  # exact zeros (rank-deficient ensembles) stay finite
    chord = y[0] + (y[-1] - y[0]) * np.arange(s.size) / (s.size - 1)
    return int(np.argmax((chord - y)[1:-1])) + 1


def svd_clutter_filter(ensemble: np.ndarray, low: int | None = None, high: int | None = None) -> ClutterFiltered:
    """Keep singular components [low, high) of an IQ ensemble.

    Parameters
    ----------
    ensemble : complex64 [n_t, nx, ny, nz], compounded IQ volumes in time order.
    low : first kept component; None: :func:`tissue_cutoff` of the spectrum.
    high : one past the last kept component; None: n_t (noise kept). No automatic rule:
        moving bubbles spread down into the noise floor's components, so a cut read off
        the spectrum alone removes weak bubbles.
    """
    ensemble = np.asarray(ensemble)
    if ensemble.ndim != 4 or not np.iscomplexobj(ensemble):
        raise ValueError(f"ensemble: expected complex [n_t, nx, ny, nz], got {ensemble.dtype} {ensemble.shape}")
    n_t = ensemble.shape[0]
    s, v = casorati_spectrum(ensemble)
    low = tissue_cutoff(s) if low is None else int(low)
    high = n_t if high is None else int(high)
    if not 0 <= low < high <= n_t:
        raise ValueError(f"low, high: need 0 <= low < high <= n_t = {n_t}, got ({low}, {high})")
    kept = v[:, low:high]
    # S_f = S P with P = V_k V_k^H; with time as the first axis, X_f = P^T X.
    projector_t = (kept.conj() @ kept.T).astype(np.complex64)
    filtered = projector_t @ ensemble.reshape(n_t, -1).astype(np.complex64, copy=False)
    return ClutterFiltered(filtered.reshape(ensemble.shape), s, low, high)


def robust_clutter_filter(ensemble: np.ndarray, k: float = ROBUST_K, iterations: int = ROBUST_ITERATIONS, exclude: np.ndarray | None = None) -> np.ndarray:
    """Subtract each voxel's still-tissue value, estimated robustly: for slow flow.

    Tissue that is still across the ensemble (a fixed probe, or volumes resampled on the
    reference frame by their motion estimates) is one constant per voxel, plus noise. The
    SVD's first component estimates it by the temporal mean, which includes the bubbles
    passing: a bubble that dwells a fraction q of the ensemble in a resolution cell keeps
    (1 - q) of its amplitude and leaves a ghost of -q along its whole track (q ~ 0.3 for
    the paper's 3 mm/s vessel over 1 s, ~0.5 in its sub-wavelength S jog, where the track
    folds inside one cell). Here the tissue value is the mode of the voxel's time series,
    the tight cluster of still samples, found among a few candidates (the temporal median,
    right while q < 1/2, and the ROBUST_CANDIDATES samples of smallest magnitude, one of
    which is tissue alone where a bright bubble lingers; a bubble crossing the tissue's
    phase can make one sample smaller still) as the one with the most samples within
    ``k`` sigma, then refined ``iterations`` times as the mean of the samples within
    ``k`` sigma. sigma is the
    ensemble's residual scale about the median, read as a Rayleigh median (the
    residuals are noise and motion-compensation jitter nearly everywhere).

    ``exclude`` (bool, the ensemble's shape) marks samples that must not inform the
    tissue value: those near the bubbles a first pass found (:func:`near_points`). A
    bubble's side lobes and tails stay within ``k`` sigma of the tissue over much of its
    passage, so without it they join the cluster and leave a ghost of the bubble that
    pulls its later images off centre. A voxel left with fewer than MIN_TISSUE_SAMPLES
    samples is estimated from all of them.

    ensemble : complex [n_t, nx, ny, nz]. Returns complex64 of the same shape.
    """
    x = np.asarray(ensemble)
    if x.ndim != 4 or not np.iscomplexobj(x):
        raise ValueError(f"ensemble: expected complex [n_t, nx, ny, nz], got {x.dtype} {x.shape}")
    if exclude is not None and np.shape(exclude) != x.shape:
        raise ValueError(f"exclude: shape {np.shape(exclude)} is not the ensemble's {x.shape}")
    n_t = x.shape[0]
    flat = x.reshape(n_t, -1).astype(np.complex64, copy=False)
    if exclude is None:
        kept = None
        median = (np.median(flat.real, axis=0) + 1j * np.median(flat.imag, axis=0)).astype(np.complex64)
        reach = k * float(np.median(np.abs(flat - median))) / np.sqrt(np.log(2.0))
    else:
        kept = ~np.asarray(exclude, bool).reshape(n_t, -1)
        kept[:, kept.sum(axis=0) < min(MIN_TISSUE_SAMPLES, n_t)] = True
        median = (np.nanmedian(np.where(kept, flat.real, np.nan), axis=0) + 1j * np.nanmedian(np.where(kept, flat.imag, np.nan), axis=0)).astype(np.complex64)
        reach = k * float(np.median(np.abs(flat - median)[kept])) / np.sqrt(np.log(2.0))

    def within(value):
        near = np.abs(flat - value) < reach
        return near if kept is None else near & kept

    columns = np.arange(flat.shape[1])
    background, best = median, np.count_nonzero(within(median), axis=0)
    magnitude = np.abs(flat) if kept is None else np.where(kept, np.abs(flat), np.inf)
    for row in np.argpartition(magnitude, min(ROBUST_CANDIDATES, n_t) - 1, axis=0)[:ROBUST_CANDIDATES]:
        candidate = flat[row, columns]
        support = np.count_nonzero(within(candidate), axis=0)
        better = support > best
        background, best = np.where(better, candidate, background), np.where(better, support, best)
    for _ in range(iterations):
        near = within(background)
        count = near.sum(axis=0)
        background = np.where(count > 0, np.where(near, flat, 0).sum(axis=0) / np.maximum(count, 1), background)
    return (flat - background[None]).reshape(x.shape).astype(np.complex64)


def near_points(grid: VolumeGrid, points_m: list[np.ndarray], lateral_m: float, axial_m: float) -> np.ndarray:
    """bool [n_t, nx, ny, nz]: the voxels of volume t within the ellipsoid (semi-axes
    ``lateral_m`` in x and y, ``axial_m`` in z) around any of its points ``points_m[t]``
    [N_t, 3] (m, on ``grid``'s frame)."""
    axes = grid.axes()
    out = np.zeros((len(points_m), *grid.shape), bool)
    radii = np.array([lateral_m, lateral_m, axial_m])
    for t, points in enumerate(points_m):
        for p in np.asarray(points, np.float64).reshape(-1, 3):
            box = [np.flatnonzero(np.abs(a - c) < r) for a, c, r in zip(axes, p, radii)]
            if any(b.size == 0 for b in box):
                continue
            d2 = [((a[b] - c) / r) ** 2 for a, b, c, r in zip(axes, box, p, radii)]
            out[t][np.ix_(*box)] |= (d2[0][:, None, None] + d2[1][None, :, None] + d2[2][None, None, :]) < 1.0
    return out
