"""``ulaop demo``: the paper's simulated two-unit session, processed, recorded, reported.

The physics (rendered once and cached), a live session (``acquire``: two driver
processes publishing over zenoh, the live processing node, the recorder writing MCAP), a
synchronization check of every recorded volume, every volume reprocessed from the
recording (this machine's two cores cannot beamform 333 volumes/s live, so the live node
skips and the reprocessing fills in, through the same pipeline), and ``ulaop report``.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from acquisition.acquire import run_acquire
from acquisition.config import SessionConfig, derived_figures
from acquisition.runtime.progress import Progress
from acquisition.session.simulation import render
from acquisition.tools.offline import process_recording
from acquisition.tools.report import write_report
from recordings import frame, tables, topics
from recordings.mcap_io import inspect, iter_frames


def run_demo(cfg: SessionConfig, config_path: Path, out: Path) -> int:
    out.mkdir(parents=True, exist_ok=True)
    fig = derived_figures(cfg)
    print(f"session {cfg.name!r}: {cfg.volumes} volumes, {fig['n_samples']} samples, {fig['rate_total_bytes_s'] / 1e9:.2f} GB/s from the two units")
    (out / "config.json").write_text(cfg.to_json())

    t = time.perf_counter()
    with Progress("rendering physics", cfg.volumes) as bar:
        rendered = render(cfg, progress=lambda k, n: bar.update(k))
    render_s = time.perf_counter() - t
    print(f"physics ready in {render_s:.1f} s (cache {rendered.path})")

    recording = out / "session.mcap"
    recording.unlink(missing_ok=True)
    t = time.perf_counter()
    run_acquire(config_path, cfg, recording, None)  # a failed session raises (exit 1, its error line)
    acquire_s = time.perf_counter() - t
    info = inspect(recording)
    pairs, mismatched = _check_pairs(cfg, recording)
    rf = [info.topics[topics.rf(cfg.name, u.name)] for u in cfg.units]
    span_s = (max(t.last_log_ns for t in rf) - min(t.first_log_ns for t in rf)) / 1e9
    rate = min(t.messages for t in rf) / max(span_s, 1e-9)
    print(f"recorded {pairs}/{cfg.volumes} synchronized volumes at {rate:.0f} volumes/s ({sum(t.bytes for t in rf) / max(span_s, 1e-9) / 1e9:.2f} GB/s) into {recording}")

    processed = out / "processed.mcap"
    processed.unlink(missing_ok=True)
    t = time.perf_counter()
    counts = process_recording(recording, processed)
    process_s = time.perf_counter() - t
    print(f"processed {counts['volumes']} volumes ({counts['localizations']} localizations) in {process_s:.0f} s into {processed}")

    report = out / "report"
    report.mkdir(exist_ok=True)
    _plots(cfg, rendered, report)
    rows = write_report(processed, report)
    lines = [
        f"# ulaop demo: session `{cfg.name}`",
        "",
        f"- {cfg.volumes} volumes, {cfg.sequence.n_tx} plane waves at {cfg.sequence.prf_hz:g} Hz, {fig['n_samples']} samples per channel",
        f"- data rate {fig['rate_total_bytes_s'] / 1e9:.2f} GB/s (two units); session {fig['session_bytes'] / 1e9:.2f} GB",
        f"- physics rendered in {render_s:.1f} s ({'cached' if render_s < 5 else 'fresh'})",
        f"- recording `{recording}`: {pairs} volumes paired by volume index and equal trigger_ns, {mismatched} mismatched, {sum(t.lost for t in info.topics.values())} frames lost; {rate:.0f} volumes/s recorded ({acquire_s:.0f} s for the session; this machine's recorder, not the units, sets the pace)",
        f"- reprocessed `{processed}`: {counts['volumes']} volumes in {process_s:.0f} s ({counts['volumes'] / max(process_s, 1e-9):.1f} volumes/s), motion correction `{cfg.processing.motion}`, clutter filter `{cfg.processing.clutter}`",
        "",
        "![true probe motion](motion_truth.png)",
        "![scene](scene.png)",
        "![channel data](channels.png)",
        "",
        "Replay it with `ulaop replay`, inspect it with `ulaop info`, export it with `ulaop export`, report any processed recording with `ulaop report`.",
        "",
        "",
    ]
    index = report / "index.md"
    index.write_text("\n".join(lines) + index.read_text())
    for name, r in rows.items():
        print(f"{name}: mean {r['mean_um']:.1f} um, p75 {r['p75_um']:.1f} um, max {r['max_um']:.1f} um, recall {r['recall']:.2f}, precision {r['precision']:.2f}")
    print(f"report: {index}")
    return 0 if pairs == cfg.volumes else 1


def _check_pairs(cfg: SessionConfig, recording: Path) -> tuple[int, int]:
    """Volumes whose two halves agree on volume and trigger_ns, and the others."""
    triggers: dict[str, dict[int, list]] = {u.name: {} for u in cfg.units}
    wanted = {topics.rf(cfg.name, u.name): u.name for u in cfg.units}
    for m in iter_frames(recording, topics=set(wanted)):
        unit = wanted[m.topic]
        h = frame.peek_header(m.data)
        triggers[unit][h["volume"]] = h["trigger_ns"]
    a, b = (triggers[u.name] for u in cfg.units)
    pairs = sum(1 for v in a if v in b and a[v] == b[v])
    return pairs, len(set(a) | set(b)) - pairs


def _plots(cfg: SessionConfig, rendered, report: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    seq = cfg.sequence
    t = (np.arange(cfg.volumes) * seq.n_tx + (seq.n_tx - 1) / 2) / seq.prf_hz
    centre = np.array([0.0, 0.0, 0.5 * sum(cfg.receive.depth_m), 1.0])
    moved = np.einsum("kij,j->ki", rendered.poses, centre)[:, :3] - centre[:3]
    fig, ax = plt.subplots(figsize=(7, 3.5))
    for i, name in enumerate(("lateral x", "elevational y", "axial z")):
        ax.plot(t, moved[:, i] * 1e6, label=name)
    ax.plot(t, np.linalg.norm(moved, axis=1) * 1e6, "k--", label="|displacement|")
    ax.set(xlabel="time [s]", ylabel="displacement of field centre [um]", title="True probe motion")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(report / "motion_truth.png", dpi=110)
    plt.close(fig)

    fig, axes = plt.subplots(1, 2, figsize=(8, 3.5))
    rows = np.asarray(rendered.truth_rows)
    for vid, colour in ((1, "tab:red"), (2, "tab:blue")):
        sel = rows[:, tables.TRUTH_VESSEL] == vid
        axes[0].scatter(rows[sel, 0] * 1e3, rows[sel, 2] * 1e3, s=1, c=colour)
        axes[1].scatter(rows[sel, 0] * 1e3, rows[sel, 1] * 1e3, s=1, c=colour)
    axes[0].set(xlabel="x [mm]", ylabel="z [mm]", title="bubble truth (x-z)")
    axes[0].invert_yaxis()
    axes[1].set(xlabel="x [mm]", ylabel="y [mm]", title="bubble truth (x-y)")
    fig.tight_layout()
    fig.savefig(report / "scene.png", dpi=110)
    plt.close(fig)

    from scipy.signal import hilbert

    rf = np.asarray(rendered.rf[cfg.units[0].name][0, seq.n_tx // 2], np.float64)
    env_db = 20 * np.log10(np.abs(hilbert(rf, axis=-1)) + 1.0)
    fig, ax = plt.subplots(figsize=(7, 3.5))
    depth = (seq.t0_s + np.arange(seq.n_samples) / seq.fs_hz) * seq.sound_speed_m_s / 2 * 1e3
    im = ax.imshow(env_db.T, aspect="auto", cmap="gray", vmin=env_db.max() - 50, vmax=env_db.max(), extent=(0, rf.shape[0], depth[-1], depth[0]))
    fig.colorbar(im, ax=ax, label="dB re 1 count")
    ax.set(xlabel=f"channel of unit {cfg.units[0].name}", ylabel="c t / 2 [mm]", title="volume 0, centre transmit: channel envelope")
    fig.tight_layout()
    fig.savefig(report / "channels.png", dpi=110)
    plt.close(fig)
