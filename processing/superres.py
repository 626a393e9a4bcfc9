"""Super-resolved volumes: reference-frame localizations accumulated on a fine grid.

Each localization adds to the fine voxel holding it (nearest voxel centre): a count, or
its amplitude for an intensity-weighted image. The fine grid is a :class:`VolumeGrid`
of cubic voxels, typically lambda / 20 (21 um at 3.7 MHz), well below the localization
precision, so the image's blur is the localizations' own scatter. Volumes are
[nx, ny, nz] float32 (SPEC section 1: z fastest).
"""

from __future__ import annotations

import numpy as np

from processing.beamform import VolumeGrid


def fine_grid(grid: VolumeGrid, voxel_m: float) -> VolumeGrid:
    """Grid of cubic ``voxel_m`` voxels over the box of ``grid``'s voxel centres, from its
    first voxel centre (the last fine voxel centre may stop short by less than a voxel)."""
    if voxel_m <= 0:
        raise ValueError(f"voxel_m: must be positive, got {voxel_m}")
    extent = (np.asarray(grid.shape) - 1) * np.asarray(grid.spacing_m)
    shape = tuple(int(n) for n in np.floor(extent / voxel_m + 1e-9).astype(np.int64) + 1)
    return VolumeGrid(tuple(float(o) for o in grid.origin_m), (float(voxel_m),) * 3, shape)


def accumulate(points_m: np.ndarray, grid: VolumeGrid, weights: np.ndarray | None = None, out: np.ndarray | None = None) -> np.ndarray:
    """Add localizations to the fine voxels that hold them.

    Parameters
    ----------
    points_m : float [N, >= 3], reference-frame x, y, z [m] in the first three columns
        (localizations [N, 4] as they are).
    grid : the fine grid.
    weights : float [N] added per point (e.g. ``points_m[:, 3]``, the amplitudes); None: 1.
    out : float32 grid.shape to add into, in place; None: a new zero volume.

    Returns
    -------
    float32 [nx, ny, nz]: ``out`` itself when given. Points outside the grid are skipped.
    """
    if out is None:
        out = np.zeros(grid.shape, np.float32)
    elif out.shape != tuple(grid.shape) or out.dtype != np.float32 or not out.flags.c_contiguous:
        raise ValueError(f"out: expected C-contiguous float32 {tuple(grid.shape)}, got {out.dtype} {out.shape}")
    pts = np.atleast_2d(np.asarray(points_m, dtype=np.float64))
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise ValueError(f"points_m: expected [N, >= 3], got shape {pts.shape}")
    idx = np.rint((pts[:, :3] - np.asarray(grid.origin_m)) / np.asarray(grid.spacing_m)).astype(np.int64)
    inside = np.all((idx >= 0) & (idx < np.asarray(grid.shape)), axis=1)
    w = np.ones(len(pts), np.float32) if weights is None else np.asarray(weights, np.float32)
    if w.shape != (len(pts),):
        raise ValueError(f"weights: expected shape ({len(pts)},), got {w.shape}")
    np.add.at(out.reshape(-1), np.ravel_multi_index(idx[inside].T, grid.shape), w[inside])
    return out


def max_intensity_projections(volume: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Maximum-intensity projections of a volume [nx, ny, nz] along x, y and z:
    ([ny, nz], [nx, nz], [nx, ny])."""
    volume = np.asarray(volume)
    if volume.ndim != 3:
        raise ValueError(f"volume: expected [nx, ny, nz], got shape {volume.shape}")
    return volume.max(axis=0), volume.max(axis=1), volume.max(axis=2)
