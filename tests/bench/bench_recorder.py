"""The recorder against the disk: GB/s and CPU per GB, each run against baselines of the
same bytes measured in the same run (issue 12).

    python tests/bench/bench_recorder.py [--frames N] [--runs R] [--dir DIR]

Each run writes the same 2 x N paper rf frames (3.54 MB each: 9 transmits x 256 channels x
768 samples of int16), with the small topics in their real proportions (a status per
unit per 333 frames, an event per unit), in five ways:

1. raw write: the frame bytes in order to a file (the baseline);
2. the ``mcap`` library's writer alone (no compression, 4 MiB chunks, CRCs on);
3. foxglove-sdk's Rust MCAP writer alone (no compression, 4 MiB chunks);
4. ``recordings.mcap_io.FrameWriter`` alone (the recorder's writer, default settings);
5. the recorder itself: ``ulaop record`` in its own process, fed through zenoh (shared
   memory on, BLOCK congestion control) by two publisher processes, one per unit; its
   file's size is polled every 5 ms and its CPU read from /proc.

Ways 1-4 run in this process, from memory. Every way is timed over the same window: from
the moment the file held 10 % of the bytes until all of them were synced to the disk,
the file synced about every second meanwhile as the recorder does (``flush_interval_s``).
The last line
is ``recorder_vs_raw_write: R``, the median over runs of the recorder's rate over the raw
write's in the same run.
"""

from __future__ import annotations

import argparse
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

from acquisition.runtime.vocabulary import NodeState  # noqa: E402
from recordings import frame, topics  # noqa: E402

SESSION = "benchrec"
BLOCK_SHAPE = (9, 256, 768)  # the paper's block of one unit: 3.54 MB
STATUS_EVERY = 333  # rf frames per status frame: one a second at the paper's 333 volumes/s
DISTINCT = 8  # distinct payloads per unit (noise: as incompressible as channel data)


def unit_frames(unit: str, n: int) -> list[tuple[str, bytes]]:
    """(key, frame) of one unit's session: n rf frames, a status every STATUS_EVERY and
    at the end, one event."""
    rng = np.random.default_rng(ord(unit))
    payloads = [rng.normal(0, 300, BLOCK_SHAPE).astype(np.int16) for _ in range(DISTINCT)]
    node = f"driver-{unit}"
    out = [
        (
            topics.event(SESSION),
            frame.encode({"kind": "event", "session": SESSION, "seq": 0, "stamp_ns": time.time_ns(), "node": node, "level": "info", "code": "started", "message": f"unit {unit} streams"}),
        )
    ]
    status_seq = 0
    for k in range(n):
        h = {
            "kind": "rf",
            "session": SESSION,
            "seq": k,
            "stamp_ns": time.time_ns(),
            "unit": unit,
            "volume": k,
            "event0": 9 * k,
            "tx_index": list(range(9)),
            "trigger_ns": [k * 3_000_000 + t * 333_333 for t in range(9)],
            "unit_clock_ns": [0] * 9,
            "fs_hz": 15.625e6,
            "t0_s": 3.456e-6,
        }
        out.append((topics.rf(SESSION, unit), frame.encode(h, payloads[k % DISTINCT])))
        if k % STATUS_EVERY == STATUS_EVERY - 1 or k == n - 1:
            s = {"kind": "status", "session": SESSION, "seq": status_seq, "stamp_ns": time.time_ns(), "node": node, "state": "streaming", "counters": {"blocks": k + 1}, "rates": {"blocks_s": 333.0}}
            out.append((topics.status(SESSION, node), frame.encode(s)))
            status_seq += 1
    return out


def interleaved(n: int) -> list[tuple[str, bytes]]:
    """Both units' frames in the order a recorder would get them."""
    a, b = unit_frames("A", n), unit_frames("B", n)
    return [item for pair in zip(a, b) for item in pair] + a[len(b) :] + b[len(a) :]


class Window:
    """How fast a file took its bytes from the moment it held 10 % of ``total`` until all
    of it was on the disk, synced (``fdatasync``) about every second meanwhile as the
    recorder does (``flush_interval_s``): every way is timed on the same terms."""

    def __init__(self, path: Path, total: int):
        self.path, self.total = path, total
        self.start: tuple[float, int] | None = None
        self._fd: int | None = None
        self._synced = time.perf_counter()

    def __call__(self, done: int) -> None:
        now = time.perf_counter()
        if self._fd is None:
            self._fd = os.open(self.path, os.O_RDONLY)
        if now - self._synced >= 1.0:
            os.fdatasync(self._fd)
            self._synced = now
        if self.start is None and done >= 0.1 * self.total:
            self.start = (now, done)

    def gb_s(self) -> float:
        """After the writer closed the file: sync it, and the rate over the window."""
        os.fdatasync(self._fd)
        os.close(self._fd)
        t0, b0 = self.start
        return (self.total - b0) / (time.perf_counter() - t0) / 1e9


def raw_write(items, path: Path, tick: Window) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    done = 0
    try:
        for _, data in items:
            view = memoryview(data)
            while view:
                view = view[os.write(fd, view) :]
            done += len(data)
            tick(done)
    finally:
        os.close(fd)


def mcap_library(items, path: Path, tick: Window) -> None:
    from mcap.writer import CompressionType, Writer

    with open(path, "wb") as f:
        w = Writer(f, chunk_size=4 * 2**20, compression=CompressionType.NONE)
        w.start(profile="", library="bench")
        channels: dict[str, int] = {}
        done = 0
        for k, (key, data) in enumerate(items):
            if key not in channels:
                channels[key] = w.register_channel(key, topics.FRAME_ENCODING, 0)
            w.add_message(channels[key], log_time=k, data=data, publish_time=k)
            done += len(data)
            tick(done)
        w.finish()


def foxglove_sdk(items, path: Path, tick: Window) -> None:
    import foxglove
    from foxglove.mcap import MCAPWriteOptions

    context = foxglove.Context()
    writer = foxglove.open_mcap(path, allow_overwrite=True, context=context, writer_options=MCAPWriteOptions(compression=None, chunk_size=4 * 2**20))
    channels: dict[str, foxglove.Channel] = {}
    done = 0
    for k, (key, data) in enumerate(items):
        if key not in channels:
            # the SDK's channels carry a schema; a stand-in of no size (the recordings have none)
            channels[key] = foxglove.Channel(key, message_encoding=topics.FRAME_ENCODING, schema=foxglove.Schema(name="frame", encoding="none", data=b""), context=context)
        channels[key].log(data, log_time=k)
        done += len(data)
        tick(done)
    writer.close()


def frame_writer(items, path: Path, tick: Window) -> None:
    from recordings.mcap_io import FrameWriter

    with FrameWriter(path) as w:
        done = 0
        for k, (key, data) in enumerate(items):
            w.write_frame(key, data, k, k)
            done += len(data)
            tick(done)


# -- the recorder, fed through zenoh --------------------------------------------------


def _publisher(unit: str, endpoint: str, n: int) -> None:
    """One unit's frames into zenoh as fast as the recorder takes them (BLOCK)."""
    import zenoh

    from acquisition.runtime.network import SharedMemory, open_session

    items = unit_frames(unit, n)  # encoded before the clock: the publisher stands for a driver
    with open_session(connect=[endpoint]) as z:
        pubs = {key: z.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE) for key in dict(items)}
        while not all(p.matching_status.matching for p in pubs.values()):
            time.sleep(0.01)
        pool = SharedMemory()  # as a driver's node puts its frames
        print("ready", flush=True)
        sys.stdin.readline()  # "go"
        for key, data in items:
            pubs[key].put(pool.payload(data))
        print("sent", flush=True)
        sys.stdin.readline()  # "bye": the recorder holds everything


def _cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime + stime


def recorder(n: int, total_bytes: int, directory: Path, tree: Path = REPO) -> dict:
    """``ulaop record`` fed by two publisher processes: its rate from the moment its file
    held 10 % of the frames' bytes (size polled every 5 ms) to its final status, sent once
    the file is closed and synced, and its CPU per GB (/proc) over that window."""
    from acquisition.runtime.network import open_session
    from tests.nodes import free_endpoint

    endpoint, out = free_endpoint(), directory / "recorder.mcap"
    env = dict(os.environ, PYTHONPATH=str(REPO))
    # cwd: `python -m` puts the working directory ahead of PYTHONPATH on sys.path
    rec = subprocess.Popen(
        [sys.executable, "-m", "acquisition.cli", "record", "--session", SESSION, "--out", str(out), "--listen", endpoint],
        cwd=tree,
        env=dict(env, PYTHONPATH=str(tree)),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    closed: list[int] = []

    def on_status(sample) -> None:
        h = frame.decode(sample.payload.to_bytes()).header
        if h["state"] == NodeState.CLOSED:
            closed.append(h["stamp_ns"])

    pubs = [
        subprocess.Popen([sys.executable, __file__, "--role", "pub", "--unit", u, "--endpoint", endpoint, "--frames", str(n)], env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        for u in "AB"
    ]
    try:
        with open_session(connect=[endpoint]) as z:
            sub = z.declare_subscriber(topics.status(SESSION, "recorder"), on_status)
            for p in pubs:
                if p.stdout.readline().strip() != "ready":
                    raise RuntimeError("a publisher did not start")
            for p in pubs:
                p.stdin.write("go\n")
                p.stdin.flush()
            start = None
            deadline = time.monotonic() + 300
            # all but the last chunk in the file (that one waits for the flush interval)
            while (size := out.stat().st_size if out.exists() else 0) < total_bytes - 8 * 2**20:
                if start is None and size >= 0.1 * total_bytes:
                    start = (time.time_ns(), size, _cpu_s(rec.pid))
                if time.monotonic() > deadline:
                    raise RuntimeError(f"the recorder wrote {size} of {total_bytes} bytes in 300 s")
                time.sleep(0.005)
            cpu_end = _cpu_s(rec.pid)
            rec.send_signal(signal.SIGINT)
            if rec.wait(60) != 0:
                raise RuntimeError(f"ulaop record failed: {rec.stderr.read()}")
            for _ in range(200):
                if closed:
                    break
                time.sleep(0.01)
            sub.undeclare()
        for p in pubs:
            p.stdin.write("bye\n")
            p.stdin.flush()
            p.wait(60)
        if not closed:
            raise RuntimeError("the recorder's closing status did not come")
    finally:
        for proc in (*pubs, rec):
            if proc.poll() is None:
                proc.kill()
        out.unlink(missing_ok=True)
    t0, b0, c0 = start
    seconds = (closed[-1] - t0) / 1e9
    return {"gb_s": (total_bytes - b0) / seconds / 1e9, "cpu_s_per_gb": (cpu_end - c0) / ((total_bytes - b0) / 1e9), "window_s": seconds}


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--frames", type=int, default=300, help="rf frames per unit and run (3.54 MB each)")
    p.add_argument("--runs", type=int, default=5)
    p.add_argument("--dir", default=None, help="where the files go (default: a temporary directory in the repository, on its disk)")
    p.add_argument("--against", help="also run the recorder of another checkout (e.g. git worktree add DIR REV) in each run, the two in turn first")
    p.add_argument("--role", choices=("pub",), help=argparse.SUPPRESS)
    p.add_argument("--unit", help=argparse.SUPPRESS)
    p.add_argument("--endpoint", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.role == "pub":
        _publisher(args.unit, args.endpoint, args.frames)
        return {}

    items = interleaved(args.frames)
    gb = sum(len(d) for _, d in items) / 1e9
    print(f"{len(items)} frames, {gb:.2f} GB per run; {args.runs} runs")
    writers = {"raw write": raw_write, "mcap library": mcap_library, "foxglove-sdk": foxglove_sdk, "FrameWriter": frame_writer}
    recorders = {"recorder": REPO} | ({"recorder (against)": Path(args.against).resolve()} if args.against else {})
    rates: dict[str, list[float]] = {k: [] for k in [*writers, *recorders]}
    cpu: dict[str, list[float]] = {}
    with tempfile.TemporaryDirectory(dir=args.dir or str(REPO)) as tmp:
        directory = Path(tmp)
        for run in range(args.runs):
            for name, write in writers.items():
                path = directory / "out.bin"
                window = Window(path, int(gb * 1e9))
                write(items, path, window)
                rates[name].append(window.gb_s())
                path.unlink()
            # alternated: the first recorder after the writers above ran slower in every run
            for name, tree in list(recorders.items())[:: 1 if run % 2 == 0 else -1]:
                r = recorder(args.frames, int(gb * 1e9), directory, tree)
                rates[name].append(r["gb_s"])
                cpu.setdefault(name, []).append(r["cpu_s_per_gb"])
            print(f"run {run + 1}: " + ", ".join(f"{k} {v[-1]:.2f}" for k, v in rates.items()) + " GB/s; CPU s/GB " + ", ".join(f"{k} {v[-1]:.2f}" for k, v in cpu.items()), flush=True)
    ratios = {k: statistics.median(a / b for a, b in zip(v, rates["raw write"])) for k, v in rates.items()}
    print(f"\n{'what':<19} {'GB/s (median)':>14} {'vs raw write':>13}")
    for k, v in rates.items():
        print(f"{k:<19} {statistics.median(v):>14.2f} {ratios[k]:>13.2f}")
    for k, v in cpu.items():
        print(f"{k} CPU: {statistics.median(v):.2f} s per GB (median)")
    print(f"recorder_vs_raw_write: {ratios['recorder']:.2f}")
    return {"rates_gb_s": rates, "ratios": ratios, "recorder_cpu_s_per_gb": cpu}


if __name__ == "__main__":
    main()
