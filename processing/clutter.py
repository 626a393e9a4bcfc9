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

import numpy as np
from scipy.linalg.blas import zherk

ROBUST_K = 3.0  # samples within k sigma of the tissue value belong to it
ROBUST_ITERATIONS = 2
ROBUST_CANDIDATES = 5  # smallest-magnitude samples tried as the tissue value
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


def robust_clutter_filter(ensemble: np.ndarray, k: float = ROBUST_K, iterations: int = ROBUST_ITERATIONS) -> np.ndarray:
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

    ensemble : complex [n_t, nx, ny, nz]. Returns complex64 of the same shape.
    """
    x = np.asarray(ensemble)
    if x.ndim != 4 or not np.iscomplexobj(x):
        raise ValueError(f"ensemble: expected complex [n_t, nx, ny, nz], got {x.dtype} {x.shape}")
    n_t = x.shape[0]
    flat = x.reshape(n_t, -1).astype(np.complex64, copy=False)
    median = (np.median(flat.real, axis=0) + 1j * np.median(flat.imag, axis=0)).astype(np.complex64)
    reach = k * float(np.median(np.abs(flat - median))) / np.sqrt(np.log(2.0))
    columns = np.arange(flat.shape[1])
    background, best = median, np.count_nonzero(np.abs(flat - median) < reach, axis=0)
    for row in np.argpartition(np.abs(flat), min(ROBUST_CANDIDATES, n_t) - 1, axis=0)[:ROBUST_CANDIDATES]:
        candidate = flat[row, columns]
        support = np.count_nonzero(np.abs(flat - candidate) < reach, axis=0)
        better = support > best
        background, best = np.where(better, candidate, background), np.where(better, support, best)
    for _ in range(iterations):
        near = np.abs(flat - background) < reach
        count = near.sum(axis=0)
        background = np.where(count > 0, np.where(near, flat, 0).sum(axis=0) / np.maximum(count, 1), background)
    return (flat - background[None]).reshape(x.shape).astype(np.complex64)
