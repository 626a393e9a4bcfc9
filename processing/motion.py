"""Probe motion from B-mode volumes, in two stages (Harput et al. 2018, extended to 3-D).

Stage 1, online: a rigid 6-DOF pose of each volume against the reference volume (volume
0), SPEC section 1 matrices ``p_ref = M_k @ [x, y, z, 1]``, by inverse-compositional
Gauss-Newton on intensity (Baker & Matthews, IJCV 2004). The reference is fixed for the
whole session, so its samples, their gradients, the Jacobian and the Gauss-Newton matrix
are computed once (:func:`rigid_template`); each iteration then costs one trilinear
interpolation of the moving volume and six multiply-adds per sample.

Stage 2, offline or at a lower rate: a cubic B-spline free-form deformation ``u`` on top
of the rigid pose, ``p_ref = M_k @ (p + u(p))`` with ``u`` in volume k's probe frame,
regularised by its bending energy.

Intensity: the B-mode in dB (SPEC section 4 ``bmode`` volumes), clipped 1 dB above its
mean and floored at ``mean + floor_db``. The clipping is for the microbubbles: they move through
the tissue and, in the simulated paper scene, their echoes stand ~17 dB above the
speckle with side lobes over millimetres; unclipped they dragged the estimate to 58 um
RMS on the paper's handheld motion, clipped at mean + 10 / 3 / 1 / 0 dB to 31 / 13 /
10.3 / 9.8 um (64 volumes, error at the box's corners); on bubble-free speckle 1 dB costs
nothing measurable. In dB a change of gain is an additive offset, which the estimators
take out exactly; the floor removes the speckle nulls, whose depth and position are the
least stable part of speckle under decorrelation and whose steep log gradients would
otherwise dominate the least squares. On 12 of the tests' speckle volumes (10-30 %
decorrelation) the floored dB gave 7.1 um RMS against 7.3 (linear envelope), 7.2 (its
square root) and 7.3 (unfloored dB): little to choose, and dB is what arrives.

Volumes are [nx, ny, nz] (z fastest) on a :class:`~processing.beamform.VolumeGrid`;
positions in metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba as nb
import numpy as np
import scipy.fft
import scipy.linalg
import scipy.sparse
from scipy.ndimage import map_coordinates, spline_filter

from processing.beamform import VolumeGrid
from processing.transforms import apply_pose, invert_pose, pose_matrix

DEFAULT_FLOOR_DB = -2.0  # ~ the median of fully developed speckle minus 3 dB
CEILING_DB = 1.0  # bright speckle, microbubbles and their side lobes clipped 1 dB above the mean (see module notes)
MIN_OVERLAP = 0.25  # fewer samples inside the moving volume than this share: no estimate


@dataclass(frozen=True)
class RigidResult:
    """``matrix``: M_k [4, 4] float64 (SPEC section 1); ``quality``: normalised
    cross-correlation of the aligned samples (0 where the volumes no longer overlap);
    ``iterations``: Gauss-Newton iterations run."""

    matrix: np.ndarray
    quality: float
    iterations: int


@dataclass(frozen=True, eq=False)
class RigidTemplate:
    """The reference's samples, prepared once for :func:`register_rigid`.

    ``points_m`` are relative to ``centre_m``, the samples' centroid, about which the
    updates rotate: the translation and rotation columns of the Jacobian are then nearly
    orthogonal and ``step_metric`` turns an update into the RMS displacement it causes.
    """

    grid: VolumeGrid
    floor_db: float
    centre_m: np.ndarray  # [3]
    points_m: np.ndarray  # float32 [n, 3]
    values: np.ndarray  # float32 [n], floored dB
    jacobian: np.ndarray  # float32 [6, n]: d value / d (translation, rotation vector), rows contiguous
    hessian: np.ndarray  # [6, 6] = J^T J
    jt_values: np.ndarray  # [6] = J^T values
    jt_ones: np.ndarray  # [6] = J^T 1
    sum_values: float
    sum_values2: float
    step_metric: np.ndarray  # [3, 3]: mean |w x p|^2 = w^T K w


@dataclass(frozen=True, eq=False)
class FfdResult:
    """A cubic B-spline displacement field in the moving volume's probe frame.

    ``coefficients_m``: float64 [cx, cy, cz, 3], node (i, j, k) at
    ``origin_m + (i, j, k) * spacing_m``; ``quality``: normalised cross-correlation after
    alignment; ``iterations``: Gauss-Newton iterations run.
    """

    coefficients_m: np.ndarray
    origin_m: tuple[float, float, float]
    spacing_m: tuple[float, float, float]
    quality: float
    iterations: int


def rigid_template(reference: np.ndarray, grid: VolumeGrid, floor_db: float = DEFAULT_FLOOR_DB, lateral_step: int = 2) -> RigidTemplate:
    """Samples of the reference B-mode (float dB [nx, ny, nz]) for :func:`register_rigid`.

    The samples are a lattice of one voxel in ``lateral_step**2``: a ``lateral_step``-strided
    lateral grid whose offset cycles with depth, so that every lateral position is sampled
    within a few axial voxels (one axial speckle length at the default grid). Voxels are
    not merged: averaging speckle below its correlation length would blur the very
    texture that carries the motion. On 12 of the tests' volumes the default (a quarter
    of the voxels) was as accurate as all of them (7.1 um RMS), a plain 2 x 2 x 1 stride
    was not (7.5), nor one voxel in nine (``lateral_step=3``, +20 %).
    """
    ref = _floored(reference, grid, floor_db, "reference")
    idx = _sample_lattice(grid.shape, lateral_step)
    idx = idx[np.all((idx >= 1) & (idx < np.array(grid.shape) - 1), axis=1)]  # central differences only
    gradient = np.stack([g[tuple(idx.T)] for g in _gradient(ref, grid)], axis=1)
    points = np.asarray(grid.origin_m) + idx * np.asarray(grid.spacing_m)
    centre = points.mean(axis=0)
    points -= centre
    # d R(c + p + t + w x p) / d(t, w) = (grad R, p x grad R); the totals are of the
    # float32 values the passes use, so that subtracting the samples outside is exact
    jac32 = np.ascontiguousarray(np.concatenate([gradient, np.cross(points, gradient)], axis=1).T, dtype=np.float32)
    values32 = ref[tuple(idx.T)]
    jac, values = jac32.T.astype(np.float64), values32.astype(np.float64)
    second = points.T @ points / len(points)
    return RigidTemplate(
        grid=grid,
        floor_db=float(floor_db),
        centre_m=centre,
        points_m=points.astype(np.float32),
        values=values32,
        jacobian=jac32,
        hessian=jac.T @ jac,
        jt_values=jac.T @ values,
        jt_ones=jac.sum(axis=0),
        sum_values=float(values.sum()),
        sum_values2=float(values @ values),
        step_metric=np.trace(second) * np.eye(3) - second,
    )


def register_rigid(
    reference: np.ndarray | RigidTemplate,
    moving: np.ndarray,
    grid: VolumeGrid,
    init: np.ndarray | None = None,
    max_iterations: int = 8,
    tolerance_m: float = 1e-6,
) -> RigidResult:
    """Rigid pose M (p_ref = M p) of ``moving`` (float dB [nx, ny, nz], in its own probe
    frame) against ``reference`` (a volume on the same grid, or its :func:`rigid_template`).

    ``init``: the starting M, typically the previous volume's estimate (3-4 iterations
    from there; on the tests' speckle the iterations also converged from 300 um or 3 deg
    away). Without it a whole-voxel translation from FFT cross-correlation (~5 ms) seeds
    the search. Iterations stop when an update moves the samples by less than
    ``tolerance_m`` RMS; ``quality`` is that of the last iteration's pose.

    Each iteration solves for the update D of the reference frame that best explains the
    residual, ``I(M^-1 x) - (gain R(D x) + offset)``, and composes ``M <- D M``; the gain
    and offset are refitted each time by linear regression of the moving samples on the
    reference's. Dividing the step by the gain (the samples' decorrelation shrinks it)
    keeps the convergence rate of Gauss-Newton on decorrelated speckle.
    """
    template = reference if isinstance(reference, RigidTemplate) else rigid_template(reference, grid)
    if template.grid != grid:
        raise ValueError("reference: its template was prepared on another grid")
    mov = _floored(moving, grid, template.floor_db, "moving")
    if init is None:
        matrix = _coarse_translation(template, mov)
    else:
        matrix = _checked_pose(init, "init")
    if max_iterations < 1:
        raise ValueError(f"max_iterations: must be >= 1, got {max_iterations}")
    to_centre = np.eye(4)
    to_centre[:3, 3] = template.centre_m
    from_centre = invert_pose(to_centre)
    to_index = np.diag(np.append(1.0 / np.asarray(grid.spacing_m), 1.0))
    to_index[:3, 3] = -np.asarray(grid.origin_m) / np.asarray(grid.spacing_m)
    acc = np.zeros(_ACC_SIZE)
    sampled = np.empty_like(template.values)
    n_all = len(template.values)
    quality = 0.0
    for iteration in range(1, max_iterations + 1):
        affine = (to_index @ invert_pose(matrix) @ to_centre)[:3].ravel()  # centred sample -> moving voxel index
        _rigid_pass(mov, affine, template.points_m, template.values, template.jacobian, acc, sampled)
        n = n_all - acc[_OUT_N]
        if n < MIN_OVERLAP * n_all:
            return RigidResult(matrix, 0.0, iteration)
        sr, srr = template.sum_values - acc[_OUT_SR], template.sum_values2 - acc[_OUT_SRR]
        si, sii, sir = acc[_IN_SI], acc[_IN_SII], acc[_IN_SIR]
        cov, var_r, var_i = sir - si * sr / n, srr - sr * sr / n, sii - si * si / n
        quality = float(cov / np.sqrt(var_r * var_i)) if var_r > 0 and var_i > 0 else 0.0
        if cov <= 0:  # no overlap of texture left to follow
            return RigidResult(matrix, 0.0, iteration)
        gain = cov / var_r
        offset = (si - gain * sr) / n
        hessian = template.hessian - acc[_OUT_H].reshape(6, 6)
        jt_r = template.jt_values - acc[_OUT_JR]
        jt_1 = template.jt_ones - acc[_OUT_J1]
        step = np.linalg.solve(hessian, acc[_IN_JI] - gain * jt_r - offset * jt_1) / gain
        translation, rotation = step[:3], step[3:]
        matrix = to_centre @ pose_matrix(rotation, translation) @ from_centre @ matrix
        if translation @ translation + rotation @ template.step_metric @ rotation < tolerance_m**2:
            break
    return RigidResult(matrix, quality, iteration)


def register_ffd(
    reference: np.ndarray,
    moving: np.ndarray,
    grid: VolumeGrid,
    rigid_matrix: np.ndarray,
    control_shape: tuple[int, int, int] = (4, 3, 4),
    bending_weight: float = 10.0,
    max_iterations: int = 20,
    tolerance_m: float = 0.5e-6,
    floor_db: float = DEFAULT_FLOOR_DB,
    lateral_step: int = 2,
) -> FfdResult:
    """A B-spline displacement u (moving probe frame) on top of the rigid pose, so that
    ``p_ref = rigid_matrix @ (p + u(p))`` maps ``moving`` onto ``reference`` (float dB
    [nx, ny, nz] on ``grid``).

    ``control_shape`` nodes span the volume from its first to its last voxel centre (at
    least 2 per axis); beyond the end nodes the coefficients repeat, so a constant field
    is exactly representable. The samples are the voxels of ``moving`` on the lattice of
    :func:`rigid_template`; ``reference`` and its gradient are interpolated at their
    warped positions (forward additive Gauss-Newton: stage 2 is too slow for per-volume
    use anyway, and the reference Jacobian would change with u). The penalty is the
    discrete bending energy of each displacement component; ``bending_weight`` is
    relative to the data term's mean curvature, so it does not depend on the units or
    the texture's contrast. Its null space is the affine fields: a smooth deformation
    costs little and the rigid part is left to the data.
    """
    ref = _floored(reference, grid, floor_db, "reference")
    mov = _floored(moving, grid, floor_db, "moving")
    matrix = _checked_pose(rigid_matrix, "rigid_matrix")
    if max_iterations < 1:
        raise ValueError(f"max_iterations: must be >= 1, got {max_iterations}")
    shape = tuple(int(c) for c in control_shape)
    if len(shape) != 3 or min(shape) < 2:
        raise ValueError(f"control_shape: need at least 2 nodes on each of 3 axes, got {control_shape}")
    extent = (np.array(grid.shape) - 1) * np.asarray(grid.spacing_m)
    if np.any(extent <= 0):
        raise ValueError("grid: needs more than one voxel on each axis")
    node_origin = tuple(float(o) for o in grid.origin_m)
    node_spacing = tuple(float(e) for e in extent / (np.array(shape) - 1))
    spacing = np.asarray(grid.spacing_m, np.float64)
    idx = _sample_lattice(grid.shape, lateral_step)
    points = np.asarray(grid.origin_m) + idx * spacing
    values = mov[tuple(idx.T)].astype(np.float64)
    basis = _bspline_basis(points, node_origin, node_spacing, shape)
    ref_stack = np.stack([ref] + [g.astype(np.float32) for g in _gradient(ref, grid)])
    n_nodes = basis.shape[1]
    bending = scipy.linalg.block_diag(*[_bending_energy(shape, node_spacing)] * 3)
    coeffs = np.zeros(3 * n_nodes)  # component-major: [u_x of every node, u_y ..., u_z ...]
    factor = weight = None
    rot = matrix[:3, :3]
    quality = 0.0
    for iteration in range(1, max_iterations + 1):  # noqa: B007 - the count is returned
        warped = apply_pose(matrix, points + basis @ coeffs.reshape(3, n_nodes).T)
        sampled, inside = _sample_trilinear(ref_stack, (warped - np.asarray(grid.origin_m)) / spacing)
        if inside.mean() < MIN_OVERLAP:
            break
        r, grad = sampled[:, 0].astype(np.float64), sampled[:, 1:].astype(np.float64) @ rot  # d R / d p
        gain, offset, quality = _regression(values[inside], r[inside])
        resid = np.where(inside, values - gain * r - offset, 0.0)
        grad *= gain * inside[:, None]
        if factor is None:
            # The warp moves the samples by a fraction of a speckle, so the first
            # Gauss-Newton matrix serves every iteration: only J^T e is recomputed.
            dense = basis.toarray()
            jac = np.concatenate([dense * grad[:, d : d + 1] for d in range(3)], axis=1)
            hessian = jac.T @ jac
            weight = bending_weight * np.trace(hessian) / np.trace(bending)
            lhs = hessian + weight * bending
            factor = scipy.linalg.cho_factor(lhs + 1e-9 * np.trace(lhs) / len(lhs) * np.eye(len(lhs)))
        jt_e = np.concatenate([basis.T @ (grad[:, d] * resid) for d in range(3)])
        step = scipy.linalg.cho_solve(factor, jt_e - weight * bending @ coeffs)
        coeffs += step
        if np.max(np.abs(step)) < tolerance_m:
            break
    return FfdResult(coeffs.reshape(3, *shape).transpose(1, 2, 3, 0).copy(), node_origin, node_spacing, float(quality), iteration)


def map_to_reference(points_m: np.ndarray, matrix: np.ndarray, ffd: FfdResult | None = None) -> np.ndarray:
    """Points [n, 3] of a volume's probe frame into the reference frame:
    ``M @ (p + u(p))`` (``u`` = 0 without ``ffd``). Returns float64 [n, 3]."""
    pts = np.asarray(points_m, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points_m: expected shape [n, 3], got {pts.shape}")
    if not np.all(np.isfinite(pts)):
        raise ValueError("points_m: non-finite values")
    m = _checked_pose(matrix, "matrix")
    if ffd is not None:
        c = ffd.coefficients_m
        pts = pts + _bspline_basis(pts, ffd.origin_m, ffd.spacing_m, c.shape[:3]) @ c.reshape(-1, 3)
    return apply_pose(m, pts)


@dataclass(frozen=True)
class MotionEstimate:
    """One volume's motion from :class:`MotionTracker`: ``matrix`` M_k against volume 0,
    ``quality`` and ``iterations`` of its rigid stage, ``ffd`` its stage 2 when asked for
    (map points with ``map_to_reference(p, matrix, ffd)``)."""

    matrix: np.ndarray
    quality: float
    iterations: int
    ffd: FfdResult | None = None


class MotionTracker:
    """Volume-by-volume motion against volume 0, each rigid stage warm-started from the
    last estimate.

    ``rereference_below``: when a volume's quality falls below it, that volume becomes the
    reference for the next ones (its pose composed in). This trades speckle
    decorrelation (tissue, bubbles, out-of-plane motion) for a random-walk drift of one
    registration error per switch; None keeps volume 0, as in the paper.
    ``options`` go to :func:`register_rigid`, ``ffd_options`` to :func:`register_ffd`.
    """

    def __init__(self, reference: np.ndarray, grid: VolumeGrid, rereference_below: float | None = None, ffd_options: dict | None = None, **options):
        self.grid = grid
        self.rereference_below = rereference_below
        self.options = options
        self.ffd_options = ffd_options or {}
        self._set_reference(reference, np.eye(4))

    def _set_reference(self, volume: np.ndarray, pose: np.ndarray) -> None:
        self._template = rigid_template(volume, self.grid)
        self._reference, self._reference_pose, self._relative = volume, pose, np.eye(4)

    def update(self, volume: np.ndarray, refine: bool = False) -> MotionEstimate:
        """Stage 1 for the next volume, and stage 2 on top when ``refine``."""
        r = register_rigid(self._template, volume, self.grid, init=self._relative, **self.options)
        # stage 2 against the reference stage 1 used; M = M_ref M_rel, so p_ref = M (p + u(p))
        ffd = register_ffd(self._reference, volume, self.grid, r.matrix, **self.ffd_options) if refine else None
        pose = self._reference_pose @ r.matrix
        if r.quality > 0:
            self._relative = r.matrix
        if self.rereference_below is not None and r.quality < self.rereference_below:
            self._set_reference(volume, pose)
        return MotionEstimate(pose, r.quality, r.iterations, ffd)


def _floored(volume: np.ndarray, grid: VolumeGrid, floor_db: float, name: str) -> np.ndarray:
    """float32 dB clipped at ``mean + CEILING_DB``, then floored at the clipped volume's
    ``mean + floor_db``; a non-finite mean flags any NaN or inf."""
    v = np.asarray(volume)
    if v.shape != tuple(grid.shape):
        raise ValueError(f"{name}: shape {v.shape} does not match the grid {tuple(grid.shape)}")
    v = np.ascontiguousarray(v, dtype=np.float32)
    mean = float(np.mean(v, dtype=np.float64))
    if not np.isfinite(mean):
        raise ValueError(f"{name}: non-finite values")
    v = np.minimum(v, np.float32(mean + CEILING_DB))
    return np.maximum(v, np.float32(float(np.mean(v, dtype=np.float64)) + floor_db))


def _sample_lattice(shape, lateral_step: int) -> np.ndarray:
    """Voxel indices [n, 3] of the sampling lattice of :func:`rigid_template`."""
    s = int(lateral_step)
    if s < 1:
        raise ValueError(f"lateral_step: must be >= 1, got {lateral_step}")
    idx = np.stack(np.meshgrid(*(np.arange(n) for n in shape), indexing="ij"), axis=-1).reshape(-1, 3)
    return idx[(idx[:, 0] % s == idx[:, 2] % s) & (idx[:, 1] % s == (idx[:, 2] // s) % s)]


def _gradient(volume: np.ndarray, grid: VolumeGrid) -> list[np.ndarray]:
    """Central-difference gradient [dB/m] along x, y, z."""
    return np.gradient(volume.astype(np.float64), *grid.spacing_m)


def _checked_pose(matrix: np.ndarray, name: str) -> np.ndarray:
    m = np.asarray(matrix, dtype=np.float64)
    if m.shape != (4, 4) or not np.all(np.isfinite(m)):
        raise ValueError(f"{name}: expected a finite [4, 4] pose, got shape {m.shape}")
    if np.abs(m[:3, :3] @ m[:3, :3].T - np.eye(3)).max() > 1e-6 or np.any(m[3] != (0.0, 0.0, 0.0, 1.0)):
        raise ValueError(f"{name}: not a rigid pose (rotation not orthonormal or last row not 0 0 0 1)")
    return m


def _coarse_translation(template: RigidTemplate, moving: np.ndarray) -> np.ndarray:
    """Whole-voxel translation at the peak of the circular cross-correlation of the
    template's samples (scattered back onto the grid) with the moving volume: enough to
    bring an unknown pose within the Gauss-Newton's reach."""
    grid = template.grid
    spacing = np.asarray(grid.spacing_m)
    ref = np.zeros(grid.shape, np.float32)
    idx = np.rint((template.points_m + template.centre_m - np.asarray(grid.origin_m)) / spacing).astype(np.int64)
    ref[tuple(idx.T)] = template.values - template.values.mean()
    xcorr = scipy.fft.irfftn(scipy.fft.rfftn(moving - moving.mean()) * np.conj(scipy.fft.rfftn(ref)), grid.shape)
    peak = np.array(np.unravel_index(np.argmax(xcorr), grid.shape))
    peak = np.where(peak > np.array(grid.shape) // 2, peak - np.array(grid.shape), peak)
    # moving(p) = reference(p + t) under a translation t, so the peak lies at -t
    matrix = np.eye(4)
    matrix[:3, 3] = -peak * spacing
    return matrix


# _rigid_pass accumulator layout: sums over the samples inside the moving volume (I) and
# the reference's sums over those outside it (subtracted from the template's totals)
_IN_JI = slice(0, 6)
_IN_SI, _IN_SII, _IN_SIR = 6, 7, 8
_OUT_N, _OUT_SR, _OUT_SRR = 9, 10, 11
_OUT_JR = slice(12, 18)
_OUT_J1 = slice(18, 24)
_OUT_H = slice(24, 60)
_ACC_SIZE = 60


@nb.njit(inline="always", fastmath=True)
def _trilinear(volume, u, v, w):
    """(value, True) at fractional voxel index (u, v, w), or (0, False) outside the grid."""
    nx, ny, nz = volume.shape
    i, j, k = int(np.floor(u)), int(np.floor(v)), int(np.floor(w))
    if i < 0 or j < 0 or k < 0 or i >= nx - 1 or j >= ny - 1 or k >= nz - 1:
        return np.float32(0.0), False
    fu, fv, fw = np.float32(u - i), np.float32(v - j), np.float32(w - k)
    c00 = volume[i, j, k] + fw * (volume[i, j, k + 1] - volume[i, j, k])
    c01 = volume[i, j + 1, k] + fw * (volume[i, j + 1, k + 1] - volume[i, j + 1, k])
    c10 = volume[i + 1, j, k] + fw * (volume[i + 1, j, k + 1] - volume[i + 1, j, k])
    c11 = volume[i + 1, j + 1, k] + fw * (volume[i + 1, j + 1, k + 1] - volume[i + 1, j + 1, k])
    c0 = c00 + fv * (c01 - c00)
    c1 = c10 + fv * (c11 - c10)
    return c0 + fu * (c1 - c0), True


@nb.njit(cache=True, fastmath=True, nogil=True)
def _rigid_pass(moving, a, points, values, jac, acc, sampled):
    """One Gauss-Newton pass: moving sampled at ``a @ [p, 1]`` (voxel index), sums into acc.

    Two loops: the interpolation (gathers, scalar) writes ``sampled`` (0 outside the
    volume, which drops those samples from every sum), then the sums run as SIMD dot
    products over contiguous rows: a third faster than one fused loop.
    """
    acc[:] = 0.0
    n = points.shape[0]
    for s in range(n):
        x, y, z = points[s, 0], points[s, 1], points[s, 2]
        val, inside = _trilinear(
            moving,
            a[0] * x + a[1] * y + a[2] * z + a[3],
            a[4] * x + a[5] * y + a[6] * z + a[7],
            a[8] * x + a[9] * y + a[10] * z + a[11],
        )
        sampled[s] = val
        if not inside:  # rare: the edges that the motion has carried out of the moving volume
            r = values[s]
            acc[9] += 1.0
            acc[10] += r
            acc[11] += r * r
            for p in range(6):
                acc[12 + p] += jac[p, s] * r
                acc[18 + p] += jac[p, s]
                for q in range(6):
                    acc[24 + 6 * p + q] += jac[p, s] * jac[q, s]
    for p in range(6):
        total = 0.0
        for s in range(n):
            total += jac[p, s] * sampled[s]
        acc[p] = total
    si = sii = sir = 0.0
    for s in range(n):
        v = sampled[s]
        si += v
        sii += v * v
        sir += v * values[s]
    acc[6], acc[7], acc[8] = si, sii, sir


@nb.njit(cache=True, fastmath=True, nogil=True)
def _sample_volumes(stack, coords, out, inside):
    for s in range(coords.shape[0]):
        for c in range(stack.shape[0]):
            out[s, c], inside[s] = _trilinear(stack[c], coords[s, 0], coords[s, 1], coords[s, 2])


def _sample_trilinear(stack: np.ndarray, coords: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Volumes float32 [c, nx, ny, nz] at fractional voxel indices [n, 3]: ([n, c], inside [n])."""
    out = np.zeros((len(coords), stack.shape[0]), np.float32)
    inside = np.zeros(len(coords), np.bool_)
    _sample_volumes(stack, np.ascontiguousarray(coords, np.float64), out, inside)
    return out, inside


def _regression(values: np.ndarray, ref: np.ndarray) -> tuple[float, float, float]:
    """values ~ gain * ref + offset by least squares: (gain, offset, correlation)."""
    v, r = values - values.mean(), ref - ref.mean()
    vr, vv, rr = np.sum(v * r), np.sum(v * v), np.sum(r * r)  # not BLAS: its threads stall on a busy host
    gain = vr / rr if rr > 0 else 1.0
    return gain, values.mean() - gain * ref.mean(), vr / np.sqrt(vv * rr) if vv * rr > 0 else 0.0


def _bspline_basis(points_m: np.ndarray, origin_m, spacing_m, shape) -> scipy.sparse.csr_matrix:
    """Cubic B-spline weights [n, prod(shape)] of the nodes ``origin + index * spacing``;
    node indices beyond the lattice are clamped to its ends (the end coefficients repeat),
    which keeps the weights' partition of unity up to the volume's edges."""
    n = len(points_m)
    rows = np.repeat(np.arange(n), 64)
    flat = np.zeros((n, 4, 4, 4), np.int64)
    weights = np.ones((n, 4, 4, 4))
    for d in range(3):
        s = (points_m[:, d] - origin_m[d]) / spacing_m[d]
        base = np.floor(s)
        t = (s - base)[:, None]
        w = np.concatenate([(1 - t) ** 3, 3 * t**3 - 6 * t**2 + 4, -3 * t**3 + 3 * t**2 + 3 * t + 1, t**3], axis=1) / 6.0
        node = np.clip(base.astype(np.int64)[:, None] + np.arange(-1, 3), 0, shape[d] - 1)
        view = [slice(None), None, None, None]
        view[1 + d] = slice(None)
        flat = flat * shape[d] + node[tuple(view)]
        weights = weights * w[tuple(view)]
    return scipy.sparse.csr_matrix((weights.ravel(), (rows, flat.ravel())), shape=(n, int(np.prod(shape))))


def _bending_energy(shape, spacing_m) -> np.ndarray:
    """Quadratic form [n, n] of the discrete bending energy of one component on the node
    lattice: sum of squared second derivatives (pure and, twice, mixed) by finite differences."""
    eye = [np.eye(n) for n in shape]
    first = [np.diff(np.eye(n), axis=0) / h for n, h in zip(shape, spacing_m)]
    second = [np.diff(np.eye(n), 2, axis=0) / h**2 for n, h in zip(shape, spacing_m)]

    def along(ops):
        return np.kron(np.kron(ops[0], ops[1]), ops[2])

    terms = [along([second[d] if e == d else eye[e] for e in range(3)]) for d in range(3)]
    terms += [np.sqrt(2.0) * along([first[e] if e in (d0, d1) else eye[e] for e in range(3)]) for d0 in range(3) for d1 in range(d0 + 1, 3)]
    return sum(t.T @ t for t in terms)


def carrier_removal(grid: VolumeGrid, wavenumber_rad_m: float) -> np.ndarray:
    """``exp(-j wavenumber z)`` at the grid's depths, complex [nz]: times a compounded IQ
    volume, its baseband (the carrier's phase varies by ~pi per axial voxel, the baseband
    slowly)."""
    return np.exp(-1j * wavenumber_rad_m * grid.axes()[2])


class BasebandResampler:
    """A compounded IQ volume's baseband on a finer grid over the same box, for the motion
    estimate.

    Rigid registration reads the B-mode's gradients, and on a grid near the speckle's
    axial Nyquist spacing (lambda / 2) they are coarse: on the paper session at 200 um
    voxels the motion error grew from 9.6 to 12.0 um RMS, and the clutter filter's tissue
    residual with it (docs/results.md). The baseband (the IQ with the carrier exp(j
    wavenumber z) taken out, as :func:`warp_to_reference` does) is sampled well above its
    band on such a grid, so the cubic B-spline through it gives the field on the fine grid
    as beamforming there would: separable, one small dense matrix per axis, a few
    milliseconds a volume against the seconds of beamforming the fine grid. The result's
    envelope is the IQ's (the carrier is a phase).

    ``to_grid`` must lie inside ``grid``'s box (its voxel centres within the first and
    last of ``grid``'s).
    """

    def __init__(self, grid: VolumeGrid, to_grid: VolumeGrid, wavenumber_rad_m: float):
        self.grid, self.to_grid = grid, to_grid
        self._matrices = []
        for d, (to_axis, n) in enumerate(zip(to_grid.axes(), grid.shape)):
            u = (to_axis - grid.origin_m[d]) / grid.spacing_m[d]
            if u.min() < -1e-6 or u.max() > n - 1 + 1e-6:
                raise ValueError(f"to_grid: axis {'xyz'[d]} reaches beyond the grid's box")
            # column j: the spline through the j-th unit sample, read at u (the operator is linear)
            m = np.stack([map_coordinates(np.eye(n)[j], np.clip(u, 0, n - 1)[None], order=3, mode="mirror") for j in range(n)], axis=1)
            self._matrices.append(m.astype(np.complex64))
        self._demodulate = carrier_removal(grid, wavenumber_rad_m).astype(np.complex64)

    def __call__(self, iq: np.ndarray) -> np.ndarray:
        """complex64 [to_grid.shape], the baseband of ``iq`` (complex [grid.shape]) there."""
        v = np.asarray(iq)
        if v.shape != tuple(self.grid.shape):
            raise ValueError(f"iq: shape {v.shape} does not match the grid's {tuple(self.grid.shape)}")
        mx, my, mz = self._matrices
        v = (v * self._demodulate[None, None, :]).astype(np.complex64)
        v = np.tensordot(v, mz, axes=([2], [1]))  # [nx, ny, fz]
        v = np.tensordot(v, my, axes=([1], [1]))  # [nx, fz, fy]
        v = np.tensordot(v, mx, axes=([0], [1]))  # [fz, fy, fx]
        return np.ascontiguousarray(v.transpose(2, 1, 0))


def warp_to_reference(iq: np.ndarray, grid: VolumeGrid, matrix: np.ndarray, wavenumber_rad_m: float) -> np.ndarray:
    """A compounded IQ volume resampled on the reference frame's voxels: out(r) = iq(M^-1 r).

    Motion compensation before the clutter filter: in the reference frame tissue stays put,
    so it keeps to the SVD's first components while the probe moves. The beamformed IQ
    carries the carrier's phase, about exp(j wavenumber z) with wavenumber = 2 k (pulse
    and echo), which varies by ~pi per axial voxel; it is taken out before the
    interpolation and put back at the sampled depth, so only the slowly varying baseband
    is interpolated, by a cubic B-spline: trilinear weights blur and skew the point
    spread function between voxels, which the localizer then reads (the corrected
    paper session's mean error was 1.8x the still probe's with them; docs/results.md).
    Voxels whose source lies outside the volume are 0.

    iq : complex64 [nx, ny, nz] on ``grid`` (volume k's probe frame); matrix : M_k [4, 4].
    """
    v = np.asarray(iq)
    if v.shape != tuple(grid.shape) or not np.iscomplexobj(v):
        raise ValueError(f"iq: expected complex {tuple(grid.shape)}, got {v.dtype} {v.shape}")
    inv = invert_pose(_checked_pose(matrix, "matrix"))
    base = v * carrier_removal(grid, wavenumber_rad_m)[None, None, :]
    coef = spline_filter(base.real.astype(np.float64), order=3, mode="mirror") + 1j * spline_filter(base.imag.astype(np.float64), order=3, mode="mirror")
    out = np.empty(grid.shape, np.complex64)
    _warp(coef.astype(np.complex64), np.asarray(grid.origin_m, np.float64), np.asarray(grid.spacing_m, np.float64), inv, float(wavenumber_rad_m), out)
    return out


@nb.njit(inline="always")
def _mirror(i, n):
    """Index i reflected into 0..n-1 about the edge samples (scipy's "mirror")."""
    if i < 0:
        return -i
    if i > n - 1:
        return 2 * (n - 1) - i
    return i


@nb.njit(inline="always")
def _bspline3(f, w):
    """Cubic B-spline weights of the taps at -1, 0, 1, 2 for a fraction f in [0, 1)."""
    g = 1.0 - f
    w[0] = g * g * g / 6.0
    w[1] = (3.0 * f * f * f - 6.0 * f * f + 4.0) / 6.0
    w[2] = (-3.0 * f * f * f + 3.0 * f * f + 3.0 * f + 1.0) / 6.0
    w[3] = f * f * f / 6.0


@nb.njit(parallel=True, fastmath=True, cache=True, nogil=True)
def _warp(coef, origin, spacing, inv, wavenumber, out):
    nx, ny, nz = coef.shape
    for ix in nb.prange(nx):
        wu, ww, wt = np.empty(4), np.empty(4), np.empty(4)
        x = origin[0] + ix * spacing[0]
        for iy in range(ny):
            y = origin[1] + iy * spacing[1]
            for iz in range(nz):
                z = origin[2] + iz * spacing[2]
                px = inv[0, 0] * x + inv[0, 1] * y + inv[0, 2] * z + inv[0, 3]
                py = inv[1, 0] * x + inv[1, 1] * y + inv[1, 2] * z + inv[1, 3]
                pz = inv[2, 0] * x + inv[2, 1] * y + inv[2, 2] * z + inv[2, 3]
                u = (px - origin[0]) / spacing[0]
                w = (py - origin[1]) / spacing[1]
                t = (pz - origin[2]) / spacing[2]
                i, j, k = int(np.floor(u)), int(np.floor(w)), int(np.floor(t))
                if i < 0 or j < 0 or k < 0 or i >= nx - 1 or j >= ny - 1 or k >= nz - 1:
                    out[ix, iy, iz] = 0
                    continue
                _bspline3(u - i, wu)
                _bspline3(w - j, ww)
                _bspline3(t - k, wt)
                acc = 0j
                for di in range(4):
                    ii = _mirror(i + di - 1, nx)
                    for dj in range(4):
                        jj = _mirror(j + dj - 1, ny)
                        b = wu[di] * ww[dj]
                        for dk in range(4):
                            acc += b * wt[dk] * coef[ii, jj, _mirror(k + dk - 1, nz)]
                phase = wavenumber * pz
                out[ix, iy, iz] = acc * complex(np.cos(phase), np.sin(phase))
