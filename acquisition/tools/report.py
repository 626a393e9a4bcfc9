"""``ulaop report FILE.mcap --out DIR``: what a processed recording shows.

From the ``loc`` frames (and, for a simulated session, the ``truth`` frames): the
super-resolved MIPs, the motion trace (estimated against true), the localization-error
box plot and the table of the paper (Harput et al. 2018, table I) for the bubbles of the
S-shaped vessel. Each localization (its motion-corrected, reference-frame position) is
paired one-to-one with a true bubble of the same volume within a gate of lambda/2
(Hungarian assignment on the distances): a paired localization is a true positive, an
unpaired one a false positive, an unpaired bubble of a processed volume a miss.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.optimize import linear_sum_assignment

from acquisition.config import processing_grid
from acquisition.config.recorded import recorded_config
from drivers.sim.scenes import VESSEL_S, VESSEL_Y
from processing import superres
from recordings import frame, tables, topics
from recordings.mcap_io import iter_frames

VESSEL_NAMES = {VESSEL_Y: "Y vessel", VESSEL_S: "S vessel"}


@dataclass
class Recorded:
    """The processing results (and truth) of a recording, by volume."""

    loc: dict[int, np.ndarray]  # float32 [N, 7] (SPEC loc frame)
    motion: dict[int, np.ndarray]  # estimated M_k [4, 4]
    truth_pose: dict[int, np.ndarray]  # true M_k [4, 4]
    truth: dict[int, np.ndarray]  # float32 [N, 5]
    processed: int = 0  # volume/bmode frames: volumes the pipeline took


@dataclass(frozen=True)
class ErrorTable:
    """Localization errors [m] of paired bubbles, and the detection figures."""

    errors_m: np.ndarray
    recall: float
    precision: float
    n_true: int
    n_loc: int
    false: int = 0  # localizations paired with no bubble at all (of any vessel)

    @property
    def jaccard(self) -> float:
        """PALA's Jaccard index (Heiles et al., Nat. Biomed. Eng. 2022): TP / (TP + FN + FP),
        with this row's bubbles for TP and FN and every unpaired localization for FP."""
        tp = self.errors_m.size
        return tp / max(self.n_true + self.false, 1)

    def row(self) -> dict[str, float]:
        e = self.errors_m * 1e6
        stat = (lambda f: float(f(e))) if e.size else (lambda f: float("nan"))
        return {
            "mean_um": stat(np.mean), "p75_um": stat(lambda a: np.percentile(a, 75)), "max_um": stat(np.max), "rmse_um": stat(lambda a: np.sqrt(np.mean(a**2))),
            "recall": self.recall, "precision": self.precision, "jaccard": self.jaccard, "paired": int(e.size),
        }  # fmt: skip


def read_results(path: Path, session: str) -> Recorded:
    keys = {topics.loc(session), topics.motion(session), topics.truth(session), topics.volume(session, "bmode")}
    out = Recorded({}, {}, {}, {})
    for m in iter_frames(path, topics=keys):
        if m.topic == topics.volume(session, "bmode"):
            out.processed += 1
            continue
        f = frame.decode(m.data)
        v = int(f.header["volume"])
        if m.topic == topics.loc(session):
            out.loc[v] = np.asarray(f.payload, np.float32).reshape(-1, len(tables.LOC_COLUMNS))
        elif m.topic == topics.motion(session):
            out.motion[v] = np.asarray(f.header["matrix"], np.float64)
        else:
            out.truth_pose[v] = np.asarray(f.header["matrix"], np.float64)
            out.truth[v] = np.asarray(f.payload, np.float32).reshape(-1, len(tables.TRUTH_COLUMNS))
    return out


def pair(estimates_m: np.ndarray, truth_m: np.ndarray, gate_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One-to-one pairs within ``gate_m``: (estimate index, truth index, distance [m])."""
    if len(estimates_m) == 0 or len(truth_m) == 0:
        return np.zeros(0, int), np.zeros(0, int), np.zeros(0)
    d = np.linalg.norm(estimates_m[:, None, :] - truth_m[None, :, :], axis=-1)
    cost = np.where(d <= gate_m, d, 1e3 * gate_m + d)  # pairs beyond the gate only when forced, then discarded
    ei, ti = linear_sum_assignment(cost)
    keep = d[ei, ti] <= gate_m
    return ei[keep], ti[keep], d[ei[keep], ti[keep]]


def error_table(rec: Recorded, gate_m: float, vessel: int | None) -> ErrorTable:
    """Errors for bubbles of ``vessel`` (None: every vessel) over the processed volumes.

    Recall counts that vessel's true bubbles; precision counts every localization, each
    paired against all true bubbles of its volume (a localization is only false when it
    matches no bubble at all)."""
    errors, n_true, hit_true, n_loc, hit_loc = [], 0, 0, 0, 0
    for v, loc in rec.loc.items():
        truth = rec.truth.get(v)
        if truth is None:
            continue
        ei, ti, d = pair(loc[:, tables.LOC_REF].astype(np.float64), truth[:, tables.TRUTH_REF].astype(np.float64), gate_m)
        n_loc += len(loc)
        hit_loc += len(ei)
        in_vessel = np.ones(len(truth), bool) if vessel is None else truth[:, tables.TRUTH_VESSEL] == vessel
        n_true += int(in_vessel.sum())
        sel = in_vessel[ti]
        hit_true += int(sel.sum())
        errors.append(d[sel])
    errs = np.concatenate(errors) if errors else np.zeros(0)
    return ErrorTable(errs, hit_true / max(n_true, 1), hit_loc / max(n_loc, 1), n_true, n_loc, n_loc - hit_loc)


def write_report(path: Path, out: Path) -> dict[str, dict[str, float]]:
    """Figures and the table into ``out``; returns the table rows by vessel."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cfg = recorded_config(path)
    rec = read_results(path, cfg.name)
    if not rec.processed:
        raise frame.FrameError(f"{path}: not processed (no volume/bmode frames): run ulaop process --from {path} --out OUT.mcap first", "header")
    out.mkdir(parents=True, exist_ok=True)
    gate = cfg.sequence.wavelength_m / 2
    grid = processing_grid(cfg)
    points = np.concatenate([loc[:, tables.LOC_REF] for loc in rec.loc.values()] + [np.zeros((0, 3))]).astype(np.float64)
    _sr_figure(plt, points, superres.fine_grid(grid, cfg.processing.sr_voxel_m), cfg.processing.sr_voxel_m, out / "sr_mips.png")
    _motion_figure(plt, rec, grid, cfg.sequence.n_tx / cfg.sequence.prf_hz, out / "motion.png")
    per_vessel = {name: error_table(rec, gate, vid) for vid, name in (*VESSEL_NAMES.items(), (None, "all bubbles"))} if rec.truth and rec.loc else {}
    rows = {name: table.row() for name, table in per_vessel.items()}
    if per_vessel:
        _errors_figure(plt, per_vessel, gate, out / "errors.png")
    (out / "index.md").write_text(_index(path, cfg, rec, len(points), rows, gate, motion_error_um(rec, grid)))
    return rows


def _sr_figure(plt, points: np.ndarray, sr_grid, sr_voxel_m: float, to: Path) -> None:
    """The super-resolved volume of the corrected localizations, three MIPs."""
    mips = superres.max_intensity_projections(superres.accumulate(points, sr_grid))
    fig, axes = plt.subplots(1, 3, figsize=(12, 4))
    ext = [(a[0] * 1e3, a[-1] * 1e3) for a in sr_grid.axes()]
    for ax, (img, (h, v), title) in zip(axes, ((mips[1].T, (0, 2), "x-z (MIP over y)"), (mips[0].T, (1, 2), "y-z (MIP over x)"), (mips[2].T, (0, 1), "x-y (MIP over z)"))):
        ax.imshow(np.sqrt(img), cmap="hot", origin="upper", extent=(*ext[h], ext[v][1], ext[v][0]), aspect="auto")
        ax.set(xlabel="xyz"[h] + " [mm]", ylabel="xyz"[v] + " [mm]", title=title)
    fig.suptitle(f"super-resolved: {len(points)} localizations, {sr_voxel_m * 1e6:.0f} um voxels")
    fig.tight_layout()
    fig.savefig(to, dpi=120)
    plt.close(fig)


def _motion_figure(plt, rec: Recorded, grid, volume_period_s: float, to: Path) -> None:
    """The displacement of the box's centre over time, estimated and true."""
    centre = np.array([*(0.5 * (a[0] + a[-1]) for a in grid.axes()), 1.0])
    fig, ax = plt.subplots(figsize=(8, 4))
    for mats, style, label in ((rec.truth_pose, "-", "true"), (rec.motion, "--", "estimated")):
        if not mats:
            continue
        vols = np.array(sorted(mats))
        moved = np.array([mats[v] @ centre for v in vols])[:, :3] - centre[:3]
        for i, colour in enumerate(("tab:blue", "tab:orange", "tab:green")):
            ax.plot(vols * volume_period_s, moved[:, i] * 1e6, style, color=colour, label=f"{'xyz'[i]} {label}")
    ax.set(xlabel="time [s]", ylabel="displacement of the box centre [um]", title="probe motion")
    ax.legend(fontsize=8, ncol=2)
    fig.tight_layout()
    fig.savefig(to, dpi=120)
    plt.close(fig)


def _errors_figure(plt, per_vessel: dict, gate: float, to: Path) -> None:
    """The paired localizations' errors, a box per vessel."""
    fig, ax = plt.subplots(figsize=(6, 4))
    named = [(n, t.errors_m * 1e6) for n, t in per_vessel.items() if t.errors_m.size]
    ax.boxplot([e for _, e in named], tick_labels=[n for n, _ in named], showfliers=True)
    ax.set(ylabel="localization error [um]", title=f"paired within lambda/2 = {gate * 1e6:.0f} um")
    fig.tight_layout()
    fig.savefig(to, dpi=120)
    plt.close(fig)


def _index(path: Path, cfg, rec: Recorded, n_points: int, rows: dict, gate: float, motion_error: tuple[float, float] | None) -> str:
    """index.md: what was processed, the motion estimate's error, the table, the figures."""
    lines = [
        f"# ulaop report: `{path.name}` (session `{cfg.name}`)",
        "",
        f"- {rec.processed} processed volumes, {len(rec.loc)} of them clutter-filtered and searched, {n_points} localizations; motion correction: {cfg.processing.motion}",
    ]
    if motion_error is not None:
        lines.append(f"- motion estimate vs truth (displacement over the box): RMS {motion_error[0]:.1f} um, max {motion_error[1]:.1f} um")
    if rows:
        lines += ["", "| bubbles | mean error [um] | 75th percentile [um] | max [um] | RMSE [um] | recall | precision | Jaccard | paired |", "|---|---|---|---|---|---|---|---|---|"]
        lines += [
            f"| {n} | {r['mean_um']:.1f} | {r['p75_um']:.1f} | {r['max_um']:.1f} | {r['rmse_um']:.1f} | {r['recall']:.2f} | {r['precision']:.2f} | {r['jaccard']:.2f} | {r['paired']} |"
            for n, r in rows.items()
        ]
        lines += [
            "",
            f"Pairing: one-to-one within lambda/2 = {gate * 1e6:.0f} um (Hungarian assignment on the distances); precision over all localizations, recall over the true bubbles of the row's vessel in processed volumes; Jaccard TP / (TP + FN + FP), FP every unpaired localization.",
        ]
    lines += ["", "![super-resolved MIPs](sr_mips.png)", "![motion](motion.png)"] + (["![errors](errors.png)"] if rows else [])
    return "\n".join(lines) + "\n"


def motion_error_um(rec: Recorded, grid) -> tuple[float, float] | None:
    """RMS and max over volumes of the RMS displacement error over the box's corners and centre."""
    common = sorted(set(rec.motion) & set(rec.truth_pose))
    if not common:
        return None
    axes = grid.axes()
    pts = np.array([[x, y, z, 1.0] for x in (axes[0][0], axes[0][-1]) for y in (axes[1][0], axes[1][-1]) for z in (axes[2][0], axes[2][-1])] + [[*(0.5 * (a[0] + a[-1]) for a in axes), 1.0]])
    per_volume = np.array([np.sqrt(np.mean(np.sum(((rec.motion[v] - rec.truth_pose[v]) @ pts.T)[:3] ** 2, axis=0))) for v in common]) * 1e6
    return float(np.sqrt(np.mean(per_volume**2))), float(per_volume.max())
