"""Soak: a long live session at 333 volumes/s with processing and recording.

    python tests/bench/soak.py [--minutes 10] [--out out/soak]

A simulated two-unit session (one point target, 64 rendered volumes played in a loop)
through ``ulaop acquire``: both drivers, the recorder and the live processing node, in
real time. The sequence is sized to what this machine's disk takes for ten minutes: one
plane wave per volume at 333 Hz, 128 samples (43.7 MB/s, 26 GB in 10 min); the paper's
9-angle sequence (2.36 GB/s) needs a lab PC (README). Reported: every process's resident
memory over the run (bounded: the end within 10% of the level after the first minute),
losses (rf blocks per unit, seq gaps), and latency percentiles from the last trigger of a
volume to its block in the recorder, and to its processed volume. Memory is sampled while
the drivers run; the orchestrator's summary of the recording afterwards is reported apart.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

from acquisition.runtime.status import ProcessingCounters  # noqa: E402
from acquisition.runtime.vocabulary import EventCode  # noqa: E402
from recordings import frame, topics  # noqa: E402
from recordings.mcap_io import inspect, iter_frames  # noqa: E402

VOLUME_RATE_HZ = 1000.0 / 3.0
CONFIG = """\
[session]
name = "soak"
volumes = {volumes}

[sequence]
angles_deg = [[0, 0]]
prf_hz = {prf}

[receive]
depth_m = [0.015, 0.017]
half_width_m = 2.0e-3

[units.A]
role = "master"

[units.B]
role = "slave"

[sim]
scene = "points"
points_m = [[0.0, 0.0, 0.016]]
motion = "none"
snr_db = 50.0
pacing = "realtime"
loop_volumes = 64

[processing]
voxel_m = [3.0e-4, 3.0e-4, 2.0e-4]
svd_ensemble = 32
"""
SAMPLE_S = 5.0


def rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def node_pids() -> dict[str, int]:
    """The session's node processes by role (from their command lines)."""
    out = subprocess.run(["pgrep", "-af", "acquisition.cli"], capture_output=True, text=True).stdout
    pids = {}
    for line in out.splitlines():
        pid, *cmd = line.split()
        verb = cmd[cmd.index("acquisition.cli") + 1] if "acquisition.cli" in cmd else "?"
        name = f"driver-{cmd[cmd.index('--unit') + 1]}" if verb == "driver" else verb
        pids[name] = int(pid)
    return pids


def percentiles(values_ms: list[float]) -> dict[str, float]:
    v = np.asarray(values_ms)
    return {"p50": float(np.percentile(v, 50)), "p95": float(np.percentile(v, 95)), "p99": float(np.percentile(v, 99)), "max": float(v.max()), "n": int(v.size)}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--out", default="out/soak")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    volumes = int(round(args.minutes * 60 * VOLUME_RATE_HZ))
    cfg_path = out / "soak.toml"
    cfg_path.write_text(CONFIG.format(volumes=volumes, prf=VOLUME_RATE_HZ))
    rec = out / "soak.mcap"
    rec.unlink(missing_ok=True)
    print(f"soak: {volumes} volumes at {VOLUME_RATE_HZ:.1f} volumes/s ({args.minutes:g} min), recording to {rec}", flush=True)
    t0 = time.monotonic()
    acq = subprocess.Popen([sys.executable, "-m", "acquisition.cli", "acquire", str(cfg_path), "--out", str(rec)], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    memory: dict[str, list[tuple[float, float]]] = {}  # while the drivers run: the session proper
    summary_mb = 0.0  # the orchestrator afterwards, reading the recording back for its summary
    while acq.poll() is None:
        time.sleep(SAMPLE_S)
        now = time.monotonic() - t0
        pids = node_pids()
        acquiring = any(name.startswith("driver") for name in pids)
        for name, pid in {"acquire": acq.pid, **pids}.items():
            mb = rss_mb(pid)
            if mb is not None and acquiring:
                memory.setdefault(name, []).append((now, mb))
            elif mb is not None and name == "acquire":
                summary_mb = max(summary_mb, mb)
    log = acq.stdout.read()
    wall = time.monotonic() - t0
    info = inspect(rec)
    triggers: dict[int, int] = {}
    to_recorder, to_volume, final = [], [], ProcessingCounters()
    for m in iter_frames(rec):
        if m.message_encoding != topics.FRAME_ENCODING:
            continue
        h = frame.decode(m.data).header
        if h["kind"] == "rf":
            triggers[h["volume"]] = h["trigger_ns"][-1]
            to_recorder.append((m.log_time_ns - h["trigger_ns"][-1]) / 1e6)
        elif h["kind"] == "volume" and h["volume"] in triggers:
            to_volume.append((h["stamp_ns"] - triggers[h["volume"]]) / 1e6)
        elif h["kind"] == "status" and h.get("node") == "processing":
            final = ProcessingCounters.parse(h["counters"])
    result = {
        "exit": acq.returncode,
        "wall_s": wall,
        "volumes": volumes,
        "rf_blocks": {u: info.topics.get(topics.rf("soak", u)).messages if topics.rf("soak", u) in info.topics else 0 for u in ("A", "B")},
        "lost": info.lost,
        "bad_frames": info.bad_frames,
        "gb_recorded": info.bytes / 1e9,
        "latency_to_recorder_ms": percentiles(to_recorder) if to_recorder else None,
        "latency_to_processed_volume_ms": percentiles(to_volume) if to_volume else None,
        "processing": {**{k: getattr(final, k) for k in ("assembled", "processed", "skipped", "localizations")}, "incomplete": final.problems[EventCode.INCOMPLETE]},
        "memory_mb": {},
        "acquire_summary_mb": summary_mb,
    }
    for name, series in sorted(memory.items()):
        after_1min = [mb for t, mb in series if t >= 60.0] or [series[-1][1]]
        result["memory_mb"][name] = {"after_1_min": after_1min[0], "end": series[-1][1], "max": max(mb for _, mb in series)}
    print(log[-2000:])
    print(f"exit {result['exit']}, {wall:.0f} s wall, {result['gb_recorded']:.1f} GB recorded")
    print(f"rf blocks A {result['rf_blocks']['A']} / B {result['rf_blocks']['B']} of {volumes}; lost {result['lost']}, bad {result['bad_frames']}")
    for key in ("latency_to_recorder_ms", "latency_to_processed_volume_ms"):
        p = result[key]
        if p:
            print(f"{key}: p50 {p['p50']:.1f}, p95 {p['p95']:.1f}, p99 {p['p99']:.1f}, max {p['max']:.1f} ms (n {p['n']})")
    print(f"processing: {result['processing']}")
    for name, m in result["memory_mb"].items():
        print(f"memory {name:<12} after 1 min {m['after_1_min']:7.0f} MB, end {m['end']:7.0f} MB, max {m['max']:7.0f} MB (while acquiring)")
    print(f"memory acquire afterwards, summarising the recording: {summary_mb:.0f} MB")
    return result


if __name__ == "__main__":
    main()
