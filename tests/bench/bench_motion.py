"""Stage-1 motion estimation on a simulated handheld sequence, against two peers in the same run.

    python -m tests.bench.bench_motion [--volumes 50] [--stride 6] [--seed 1]   (from the repository root)

Workload: speckle B-mode volumes (51 x 31 x 71 voxels of 150 x 150 x 100 um, x in
+-3.75 mm, y in +-2.25 mm, z 10.5-17.5 mm; the synthesis of tests/test_motion.py) seen
by a probe following ``drivers.sim.motion.handheld_poses`` (384 um peak over 1 s). Volume k
is the k * stride-th of the 333 volumes/s sequence, so the default 50 volumes span 0.9 s
of motion (frame-to-frame steps six times those at the full rate); each decorrelates
from the reference (volume 0) by a uniform 10-30 % (1 - normalised correlation of the
envelope). Solvers, all on one core and all warm-started from the previous volume's
estimate where they take one:

- ours: ``processing.motion.MotionTracker`` (rigid Gauss-Newton, numba, not parallel);
- skimage ``phase_cross_correlation`` (translation only, upsample_factor 20, no phase
  normalisation: whitening the spectrum of speckle made it 3x worse);
- SimpleITK rigid: Euler3DTransform about the volume centre, correlation metric on a
  regular quarter of the voxels (as many as ours samples), linear interpolation,
  RegularStepGradientDescent, one thread.

Reports per solver the median time per volume and the displacement error (RMS over the
voxels of |M_est p - M_true p|; median, RMS and max over the sequence), and each peer's
ratios to ours, as a Markdown table.
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # one core for every solver (effective when run as a script)

import argparse
import statistics
import time

import numba
import numpy as np

from drivers.sim.motion import handheld_poses
from processing.motion import MotionTracker
from tests.test_motion import GRID, SpeckleScene, displacement_error

VOLUME_RATE_HZ = 333.0


def main(argv=None) -> dict:
    p = argparse.ArgumentParser()
    p.add_argument("--volumes", type=int, default=50)
    p.add_argument("--stride", type=int, default=6, help="use every stride-th volume of the 333 volumes/s sequence")
    p.add_argument("--seed", type=int, default=1)
    args = p.parse_args(argv)
    numba.set_num_threads(1)  # ours runs no parallel loop anyway
    centre = np.array([np.mean(a) for a in GRID.axes()])
    poses = handheld_poses(np.arange(args.volumes + 1) * args.stride / VOLUME_RATE_HZ, centre, seed=args.seed)
    scene = SpeckleScene(GRID, seed=args.seed)
    rng = np.random.default_rng(args.seed)
    reference = scene.bmode(poses[0])
    volumes = [scene.bmode(m, decorrelation=rng.uniform(0.1, 0.3)) for m in poses[1:]]
    truths = poses[1:]
    moved = [m[:3, :3] @ centre + m[:3, 3] - centre for m in poses]
    steps = np.linalg.norm(np.diff(moved, axis=0), axis=1)
    print(
        f"{args.volumes} volumes, one in {args.stride} of the {VOLUME_RATE_HZ:.0f}/s sequence: field centre moved up to {max(np.linalg.norm(moved, axis=1)) * 1e6:.0f} um, "
        f"steps median {np.median(steps) * 1e6:.0f} um, max {steps.max() * 1e6:.0f} um"
    )
    MotionTracker(reference, GRID).update(volumes[0])  # numba compilation (or cache load)

    results = {}
    for name, solver in (("ours", _ours), ("skimage phase_cross_correlation", _phase_correlation), ("SimpleITK Euler3D", _simpleitk)):
        matrices, seconds = solver(reference, volumes)
        errors = np.array([displacement_error(m, t) for m, t in zip(matrices, truths)])
        results[name] = {
            "ms": 1e3 * statistics.median(seconds),
            "err_median_um": 1e6 * float(np.median(errors)),
            "err_rms_um": 1e6 * float(np.sqrt(np.mean(errors**2))),
            "err_max_um": 1e6 * float(errors.max()),
        }
    ours = results["ours"]
    print("\n| solver | ms/volume (median) | error median [um] | error RMS [um] | error max [um] | time / ours | RMS error / ours |")
    print("|---|---|---|---|---|---|---|")
    for name, r in results.items():
        r["time_ratio"] = r["ms"] / ours["ms"]
        r["error_ratio"] = r["err_rms_um"] / ours["err_rms_um"]
        print(f"| {name} | {r['ms']:.2f} | {r['err_median_um']:.1f} | {r['err_rms_um']:.1f} | {r['err_max_um']:.1f} | {r['time_ratio']:.1f} | {r['error_ratio']:.2f} |")
    return results


def _ours(reference, volumes):
    tracker = MotionTracker(reference, GRID)
    results, seconds = [], []
    for v in volumes:
        t = time.perf_counter()
        results.append(tracker.update(v))
        seconds.append(time.perf_counter() - t)
    print(f"ours: {np.mean([r.iterations for r in results]):.1f} iterations per volume, quality {np.mean([r.quality for r in results]):.2f} on average")
    return [r.matrix for r in results], seconds


def _phase_correlation(reference, volumes):
    from skimage.registration import phase_cross_correlation

    spacing = np.asarray(GRID.spacing_m)
    matrices, seconds = [], []
    for v in volumes:
        t = time.perf_counter()
        shift, _, _ = phase_cross_correlation(reference, v, upsample_factor=20, normalization=None)
        seconds.append(time.perf_counter() - t)
        # the shift that registers v onto the reference: v(p) = reference(p + t), t = shift
        m = np.eye(4)
        m[:3, 3] = shift * spacing
        matrices.append(m)
    return matrices, seconds


def _simpleitk(reference, volumes):
    import SimpleITK as sitk

    sitk.ProcessObject.SetGlobalDefaultNumberOfThreads(1)
    mm = 1e3  # ITK's optimiser scales and steps behave in millimetres

    def image(volume):
        img = sitk.GetImageFromArray(np.ascontiguousarray(np.transpose(volume, (2, 1, 0)), np.float32))  # ITK index order is x fastest
        img.SetOrigin(tuple(mm * o for o in GRID.origin_m))
        img.SetSpacing(tuple(mm * s for s in GRID.spacing_m))
        return img

    fixed = image(reference)
    centre = tuple(mm * np.mean(a) for a in GRID.axes())
    reg = sitk.ImageRegistrationMethod()
    reg.SetMetricAsCorrelation()
    reg.SetMetricSamplingStrategy(reg.REGULAR)
    reg.SetMetricSamplingPercentage(0.25, seed=1)
    reg.SetInterpolator(sitk.sitkLinear)
    reg.SetOptimizerAsRegularStepGradientDescent(learningRate=0.05, minStep=1e-4, numberOfIterations=200, relaxationFactor=0.5)
    reg.SetOptimizerScalesFromPhysicalShift()
    previous = np.eye(4)
    matrices, seconds = [], []
    for v in volumes:
        # ITK's transform maps the fixed (reference) frame into the moving one: inv(M)
        inv = np.linalg.inv(previous)
        init = sitk.Euler3DTransform()
        init.SetCenter(centre)
        init.SetMatrix(tuple(inv[:3, :3].ravel()))
        init.SetTranslation(tuple(mm * (inv[:3, :3] @ (np.array(centre) / mm) + inv[:3, 3] - np.array(centre) / mm)))
        reg.SetInitialTransform(init, inPlace=False)
        moving = image(v)
        t = time.perf_counter()
        out = reg.Execute(fixed, moving)
        seconds.append(time.perf_counter() - t)
        euler = sitk.Euler3DTransform(sitk.CompositeTransform(out).GetBackTransform())  # Execute wraps it in a composite
        rot = np.array(euler.GetMatrix()).reshape(3, 3)
        c, tr = np.array(euler.GetCenter()) / mm, np.array(euler.GetTranslation()) / mm
        inv = np.eye(4)
        inv[:3, :3] = rot
        inv[:3, 3] = c + tr - rot @ c
        previous = np.linalg.inv(inv)
        matrices.append(previous)
    return matrices, seconds


if __name__ == "__main__":
    main()
