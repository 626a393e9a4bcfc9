"""Transport and recording throughput, each against a baseline measured in the same run.

    python tests/bench/bench_transport.py [--blocks N] [--acquire CONFIG [--runs R] [--against DIR]]

1. zenoh: rf frames (3.54 MB, the paper's block) from one process to another, reliable
   with BLOCK congestion control, shared memory on and off; GB/s, blocks/s, losses (seq
   gaps). Baseline: a plain in-process memory copy of the same bytes.
2. With ``--acquire CONFIG``: ``ulaop acquire`` of that config as fast as possible
   (pacing "fast"), ``--runs`` times; achieved volumes/s and losses from the recording.
   With ``--against DIR`` (a checkout of other code, e.g. ``git worktree add DIR REV``)
   the same session with that code's ``ulaop`` alternates with this one's, and the ratio
   of the medians is printed.

The recorder's own throughput against the disk is ``bench_recorder.py``.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

from recordings import frame  # noqa: E402

BLOCK_SHAPE = (9, 256, 768)


def rf_frames(n: int) -> list[bytes]:
    """n distinct rf frames with realistic content (the cached paper session if present)."""
    data = _rendered_rf()
    out = []
    for k in range(n):
        block = data[k % len(data)]
        h = {
            "kind": "rf",
            "session": "bench",
            "seq": k,
            "stamp_ns": time.time_ns(),
            "unit": "A",
            "volume": k,
            "event0": 9 * k,
            "tx_index": list(range(9)),
            "trigger_ns": [0] * 9,
            "unit_clock_ns": [0] * 9,
            "fs_hz": 15.625e6,
            "t0_s": 3.456e-6,
        }
        out.append(frame.encode(h, np.ascontiguousarray(block)))
    return out


def _rendered_rf() -> np.ndarray:
    try:
        from acquisition.config import builtin_config_path, load_config
        from acquisition.session.simulation import session_physics
        from drivers.sim.cache import cache_root, open_rendered, physics_key

        phys = session_physics(load_config(builtin_config_path("paper")))
        done = open_rendered(cache_root() / physics_key(phys), ("A", "B"))
        if done is not None:
            return np.asarray(done.rf["A"][:16])
    except Exception:
        pass
    rng = np.random.default_rng(0)
    t = np.arange(BLOCK_SHAPE[2])
    echoes = (3000 * np.exp(-t / 300.0) * np.sin(2 * np.pi * 0.237 * t)).astype(np.float32)
    return (echoes + rng.normal(0, 40, (4, *BLOCK_SHAPE))).astype(np.int16)


def _zenoh_config(endpoint: str, listen: bool, shm: bool):
    import zenoh

    c = zenoh.Config()
    c.insert_json5("mode", '"peer"')
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("listen/endpoints" if listen else "connect/endpoints", json.dumps([endpoint]))
    c.insert_json5("transport/shared_memory/enabled", "true" if shm else "false")
    c.insert_json5("transport/shared_memory/transport_optimization/enabled", "false")  # as in acquisition.runtime.network
    return c


def _subscriber(endpoint: str, shm: bool, n: int) -> None:
    import zenoh

    from acquisition.runtime.network import received_bytes

    with zenoh.open(_zenoh_config(endpoint, True, shm)) as z:
        sub = z.declare_subscriber("bench/rf", zenoh.handlers.FifoChannel(16))
        print("ready", flush=True)
        seqs, nbytes, t0 = [], 0, None
        while len(seqs) < n:
            s = sub.recv()
            data = received_bytes(s.payload)  # the one copy every consumer pays
            if t0 is None:
                t0 = time.perf_counter()
            seqs.append(frame.peek_header(data)["seq"])
            nbytes += len(data)
        dt = time.perf_counter() - t0
        # rate over n - 1 intervals: the first frame starts the clock
        print(json.dumps({"seconds": dt, "bytes": nbytes * (n - 1) / n, "blocks": n - 1, "lost": (max(seqs) + 1 - len(set(seqs))), "order_ok": seqs == sorted(seqs)}), flush=True)


def _publisher(endpoint: str, shm: bool, n: int) -> None:
    import zenoh

    from acquisition.runtime.network import SharedMemory

    frames = rf_frames(n)  # encoded before the clock starts: this measures the transport
    pool = SharedMemory() if shm else None  # the nodes' own pool (the one copy in)
    with zenoh.open(_zenoh_config(endpoint, False, shm)) as z:
        pub = z.declare_publisher("bench/rf", congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE)
        time.sleep(1.0)  # let the peers connect
        for f in frames:
            pub.put(pool.payload(f) if pool else f)
        time.sleep(2.0)  # session.close() drops what is still queued


def zenoh_throughput(n: int, shm: bool) -> dict:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        endpoint = f"tcp/127.0.0.1:{s.getsockname()[1]}"
    env = dict(os.environ, PYTHONPATH=str(REPO))
    sub = subprocess.Popen([sys.executable, __file__, "--role", "sub", "--endpoint", endpoint, "--blocks", str(n), "--shm", str(int(shm))], stdout=subprocess.PIPE, text=True, env=env)
    assert sub.stdout.readline().strip() == "ready"
    pub = subprocess.Popen([sys.executable, __file__, "--role", "pub", "--endpoint", endpoint, "--blocks", str(n), "--shm", str(int(shm))], env=env)
    result = json.loads(sub.stdout.readline())
    sub.wait(timeout=120)
    pub.wait(timeout=120)
    result["gb_s"] = result["bytes"] / result["seconds"] / 1e9
    result["blocks_s"] = result["blocks"] / result["seconds"]
    return result


def memcpy_gb_s(frames: list[bytes]) -> float:
    buf = bytearray(len(frames[0]))
    times = []
    for _ in range(5):
        t = time.perf_counter()
        for f in frames:
            buf[:] = f
        times.append(time.perf_counter() - t)
    return len(frames) * len(frames[0]) / statistics.median(times) / 1e9


def acquire_fast(config: Path, tree: Path = REPO) -> dict:
    from acquisition.config import load_config
    from recordings import topics
    from recordings.mcap_io import inspect

    cfg = load_config(config)
    text = config.read_text()
    fast = Path(tempfile.mkdtemp()) / config.name
    text = text.replace("[sim]", '[sim]\npacing = "fast"') if "pacing" not in text else text.replace('pacing = "realtime"', 'pacing = "fast"')
    fast.write_text(text)
    out = fast.with_suffix(".mcap")
    t = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "acquisition.cli", "acquire", str(fast), "--out", str(out)], cwd=tree, capture_output=True, text=True, env=dict(os.environ, PYTHONPATH=str(tree)))
    wall = time.perf_counter() - t
    info = inspect(out)
    rf = [info.topics[topics.rf(cfg.name, u.name)] for u in cfg.units]
    span = max(t.last_log_ns for t in rf) - min(t.first_log_ns for t in rf)
    result = {
        "exit": r.returncode,
        "wall_s": wall,
        "volumes": min(t.messages for t in rf),
        "lost": sum(t.lost for t in rf),
        "volumes_per_s": min(t.messages for t in rf) / (span / 1e9),
        "gb_s": sum(t.bytes for t in rf) / (span / 1e9) / 1e9,
    }
    out.unlink()
    return result


def main(argv=None) -> dict:
    p = argparse.ArgumentParser()
    p.add_argument("--blocks", type=int, default=200)
    p.add_argument("--acquire")
    p.add_argument("--runs", type=int, default=1, help="acquire sessions per code tree")
    p.add_argument("--against", help="another checkout whose acquire alternates with this one's")
    p.add_argument("--role", choices=("sub", "pub"))
    p.add_argument("--endpoint")
    p.add_argument("--shm", type=int, default=1)
    args = p.parse_args(argv)
    if args.role == "sub":
        _subscriber(args.endpoint, bool(args.shm), args.blocks)
        return {}
    if args.role == "pub":
        _publisher(args.endpoint, bool(args.shm), args.blocks)
        return {}

    frames = rf_frames(32)
    copy = memcpy_gb_s(frames)
    print(f"baseline memory copy: {copy:.2f} GB/s ({len(frames[0]) / 1e6:.2f} MB frames)")
    results = {"memcpy_gb_s": copy}
    for shm in (True, False):
        r = zenoh_throughput(args.blocks, shm)
        label = "zenoh SHM on " if shm else "zenoh SHM off"
        print(
            f"{label}: {r['gb_s']:.2f} GB/s, {r['blocks_s']:.0f} blocks/s, lost {r['lost']}, in order {r['order_ok']}; {r['gb_s'] / copy:.2f} of memcpy, {r['gb_s'] / 2.36:.2f}x the paper's 2.36 GB/s"
        )
        results[f"zenoh_shm_{int(shm)}"] = r
    if args.acquire:
        trees = {"this code": REPO} | ({"against": Path(args.against).resolve()} if args.against else {})
        runs: dict[str, list[dict]] = {name: [] for name in trees}
        for _ in range(args.runs):
            for name, tree in trees.items():
                a = acquire_fast(Path(args.acquire).resolve(), tree)
                runs[name].append(a)
                print(
                    f"acquire {args.acquire} (fast), {name} ({tree}): exit {a['exit']}, {a['volumes']} volumes, lost {a['lost']}, {a['volumes_per_s']:.0f} volumes/s, {a['gb_s']:.2f} GB/s recorded, wall {a['wall_s']:.0f} s",
                    flush=True,
                )
        medians = {name: statistics.median(a["volumes_per_s"] for a in r) for name, r in runs.items()}
        for name, m in medians.items():
            print(f"acquire median, {name}: {m:.0f} volumes/s")
        if args.against:
            print(f"acquire_vs_against: {medians['this code'] / medians['against']:.2f}")
        results["acquire"] = runs
    return results


if __name__ == "__main__":
    main()
