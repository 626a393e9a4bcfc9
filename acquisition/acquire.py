"""``ulaop acquire``: a whole session, orchestrated.

Both units' drivers run as separate processes (like two scanner hosts), and so does the
recorder; this process renders the simulated physics once beforehand, watches status,
events and liveliness, shows progress, and stops everything cleanly: at the end of the
session, on Ctrl-C, or when a unit disappears (an ``event`` within 2 s, exit 1). In every
case the recording is closed and readable.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from acquisition.config import SessionConfig
from acquisition.network import open_session, reachable
from acquisition.node import Node
from acquisition.progress import Progress
from recordings import frame, topics

STARTUP_TIMEOUT_S = 60.0
DRAIN_TIMEOUT_S = 60.0  # after the drivers finish, how long the recorder may take to catch up
PROCESSING_FINISH_S = 600.0  # for the processing node's queued volumes and last ensemble
GONE_SETTLE_S = 0.5  # well inside the 2 s in which a lost unit must be reported


@dataclass
class SessionWatch:
    """What the orchestrator learns from the session's status, events and liveliness."""

    status: dict[str, dict] = field(default_factory=dict)  # node -> last status header
    events: list[dict] = field(default_factory=list)
    alive: set[str] = field(default_factory=set)
    gone: dict[str, float] = field(default_factory=dict)  # node -> when its token vanished

    def lost(self, procs: dict) -> str | None:
        """A driver whose token vanished although it had not finished.

        Its last status and the token's withdrawal travel separately, so a token gone
        for GONE_SETTLE_S with no "stopped" status and no clean exit is a lost unit."""
        now = time.monotonic()
        for name, since in self.gone.items():
            finished = self.status.get(name, {}).get("state") in ("stopped", "interrupted") or (name in procs and procs[name].poll() == 0)
            if name.startswith("driver") and not finished and now - since > GONE_SETTLE_S:
                return name
        return None


def _spawn(args: list[str]) -> subprocess.Popen:
    """A child node in its own process group: a Ctrl-C at the terminal reaches only this
    orchestrator, which then stops the drivers before it closes the recording."""
    return subprocess.Popen([sys.executable, "-m", "acquisition.cli", *args], start_new_session=True)


def _endpoint_args(listen, connect) -> list[str]:
    return [a for e in listen for a in ("--listen", e)] + [a for e in connect for a in ("--connect", e)]


def run_acquire(config_path: Path, cfg: SessionConfig, out: Path, volumes: int | None, listen=(), connect=(), debug: bool = False, view_port: int | None = None) -> int:
    volumes = volumes or cfg.volumes
    if volumes > cfg.volumes:
        from acquisition.cli import UsageError

        raise UsageError(f"--volumes {volumes}: the session {config_path} has only {cfg.volumes}")
    out.parent.mkdir(parents=True, exist_ok=True)
    if any(u.simulated for u in cfg.units):
        from acquisition.simulation import render

        with Progress("rendering physics", cfg.volumes) as bar:
            render(cfg, progress=lambda k, n: bar.update(k))

    watch = SessionWatch()
    listen, connect = cfg.network.endpoints(listen, connect)
    with open_session(listen, connect, cfg.network) as z:
        node = Node(z, cfg.name, "acquire")
        subs = _watch(z, cfg.name, watch)
        # The children join through this process's endpoints (or the loopback hub).
        endpoints = _endpoint_args((), [*reachable(listen), *connect])
        common = ["--debug"] if debug else []
        endpoints += ["--network", str(config_path)]  # the session's credentials and TLS for every node
        procs: dict[str, subprocess.Popen] = {}
        complete = False  # every volume acquired: the processing node may take them all in
        try:
            procs["recorder"] = _spawn(common + ["record", "--session", cfg.name, "--out", str(out), "--compression", cfg.recording.compression] + endpoints)
            if not _wait_for(lambda: "recorder" in watch.alive, STARTUP_TIMEOUT_S, procs):
                return _fail(node, procs, "startup", "the recorder did not start")
            if view_port is not None:
                procs["view"] = _spawn(common + ["view", "--session", cfg.name, "--port", str(view_port)] + endpoints)
                if not _wait_for(lambda: "view" in watch.alive, STARTUP_TIMEOUT_S, procs):
                    return _fail(node, procs, "startup", "the live view did not start")
            if cfg.processing.enabled:
                procs["processing"] = _spawn(common + ["process", "--config", str(config_path)] + endpoints)
                if not _wait_for(lambda: "processing" in watch.alive, STARTUP_TIMEOUT_S, procs):
                    return _fail(node, procs, "startup", "the processing node did not start")
            from acquisition.driver_node import default_sync_path
            from drivers.trigger import reset_shared

            sync = default_sync_path(cfg)
            reset_shared(sync)
            for u in sorted(cfg.units, key=lambda u: u.is_master):  # the slave first
                procs[f"driver-{u.name}"] = _spawn(common + ["driver", str(config_path), "--unit", u.name, "--volumes", str(volumes), "--sync", str(sync)] + endpoints)
            code = _monitor(node, cfg, volumes, watch, procs)
            complete = code == 0
            return code
        except KeyboardInterrupt:
            node.event("warning", "interrupted", "acquisition interrupted by the operator")
            _stop_drivers(procs)
            return 1
        finally:
            _finish_processing(node, procs.get("processing"), watch, complete)
            if "view" in procs and procs["view"].poll() is None:
                # before the recorder's finish, which waits for the session to fall quiet
                procs["view"].send_signal(signal.SIGINT)
                try:
                    procs["view"].wait(timeout=10)
                except subprocess.TimeoutExpired:
                    pass  # killed below
            _finish_recorder(procs.get("recorder"), watch)
            for p in procs.values():
                if p.poll() is None:
                    p.kill()
            for s in subs:
                s.undeclare()
            node.close()
            _summary(out, watch)


def _watch(z: zenoh.Session, session: str, watch: SessionWatch) -> list:
    def on_status(sample):
        try:
            h = frame.decode(sample.payload.to_bytes()).header
        except frame.FrameError:
            return
        watch.status[h["node"]] = h

    def on_event(sample):
        try:
            h = frame.decode(sample.payload.to_bytes()).header
        except frame.FrameError:
            return
        watch.events.append(h)
        print(f"\n{h['level']}: {h.get('node', '?')}: {h['code']}: {h['message']}", file=sys.stderr)

    def on_alive(sample):
        name = str(sample.key_expr).rsplit("/", 1)[-1]
        if sample.kind == zenoh.SampleKind.PUT:
            watch.alive.add(name)
            watch.gone.pop(name, None)
        else:
            watch.alive.discard(name)
            watch.gone[name] = time.monotonic()

    return [
        z.declare_subscriber(topics.status(session, "*"), on_status),
        z.declare_subscriber(topics.event(session), on_event),
        z.liveliness().declare_subscriber(topics.alive(session, "*"), on_alive, history=True),
    ]


def _wait_for(cond, timeout_s: float, procs: dict) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        if any(p.poll() not in (None, 0) for p in procs.values()):
            return False
        time.sleep(0.02)
    return False


def _monitor(node: Node, cfg: SessionConfig, volumes: int, watch: SessionWatch, procs: dict) -> int:
    drivers = [f"driver-{u.name}" for u in cfg.units]
    t0 = time.monotonic()
    with Progress("acquiring", volumes) as bar:
        while True:
            time.sleep(0.1)
            lost = watch.lost(procs)
            if lost:
                node.event("error", "unit_lost", f"{lost} disappeared (liveliness token gone) before the session ended")
                _stop_drivers(procs)
                return 1
            for name in drivers:
                code = procs[name].poll()
                if code not in (None, 0):
                    # a crash that zenoh's lease has not reported yet
                    node.event("error", "unit_lost", f"{name} exited with code {code} before the session ended")
                    _stop_drivers(procs)
                    return 1
            done = [procs[n].poll() == 0 for n in drivers]
            st = {n: watch.status.get(n, {}) for n in drivers}
            blocks = min(s.get("counters", {}).get("blocks", 0) for s in st.values())
            rate = sum(s.get("rates", {}).get("bytes_per_s", 0.0) for s in st.values())
            rec = watch.status.get("recorder", {}).get("counters", {})
            bar.update(blocks, f"{rate / 1e9:.2f} GB/s, lost {rec.get('lost', 0)}, recorder backlog {rec.get('backlog_bytes', 0) / 2**20:.0f} MiB")
            node.counters["volumes"] = blocks
            node.publish_status()
            if all(done):
                return 0
            if time.monotonic() - t0 > 3600 * 24:
                return 1


def _stop_drivers(procs: dict) -> None:
    for name, p in procs.items():
        if name.startswith("driver") and p.poll() is None:
            p.send_signal(signal.SIGINT)
    for name, p in procs.items():
        if name.startswith("driver"):
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()


def _finish_processing(node: Node, proc: subprocess.Popen | None, watch: SessionWatch, complete: bool) -> None:
    """Let the processing node take in every block the drivers sent, then stop it: it
    finishes what it queued (a volume still missing a half is then incomplete) and its
    last ensemble, and leaves once the recorder has its results."""
    if proc is None or proc.poll() is not None:
        if proc is not None and proc.returncode != 0:
            node.event("warning", "processing_lost", f"the processing node exited with code {proc.returncode}; raw data are recorded, reprocess with ulaop process --from")
        return
    sent = _blocks_sent(watch) if complete else 0
    deadline = time.monotonic() + DRAIN_TIMEOUT_S
    while time.monotonic() < deadline:
        c = watch.status.get("processing", {}).get("counters", {})
        if c.get("blocks", 0) + c.get("bad_frame", 0) >= sent:
            break
        time.sleep(0.1)
    proc.send_signal(signal.SIGINT)
    try:
        proc.wait(timeout=PROCESSING_FINISH_S)
    except subprocess.TimeoutExpired:
        node.event("warning", "processing_stuck", f"the processing node did not finish within {PROCESSING_FINISH_S:g} s; stopped")
        proc.kill()
    c = watch.status.get("processing", {}).get("counters", {})
    print(f"processing: {c.get('processed', 0)} of {c.get('assembled', 0)} volumes processed live ({c.get('skipped', 0)} skipped to keep up), {c.get('localizations', 0)} localizations")


def _finish_recorder(proc: subprocess.Popen | None, watch: SessionWatch) -> None:
    """Let the recorder take in what the drivers sent, then close its file."""
    if proc is None or proc.poll() is not None:
        return
    sent = _blocks_sent(watch)
    deadline = time.monotonic() + DRAIN_TIMEOUT_S
    last, steady_since = -1, time.monotonic()
    while time.monotonic() < deadline:
        c = watch.status.get("recorder", {}).get("counters", {})
        frames = c.get("frames", 0)
        if frames != last:
            last, steady_since = frames, time.monotonic()
        # caught up: every rf block in, nothing queued, and quiet for a status period
        if c.get("backlog_frames", 1) == 0 and frames >= sent and time.monotonic() - steady_since > 1.5:
            break
        time.sleep(0.1)
    proc.send_signal(signal.SIGINT)
    try:
        proc.wait(timeout=60)
    except subprocess.TimeoutExpired:
        proc.kill()


def _blocks_sent(watch: SessionWatch) -> int:
    """The rf blocks the drivers published, by their last status."""
    return sum(watch.status.get(n, {}).get("counters", {}).get("blocks", 0) for n in list(watch.status) if n.startswith("driver"))


def _fail(node: Node, procs: dict, code: str, message: str) -> int:
    node.event("error", code, message)
    _stop_drivers(procs)
    return 1


def _summary(out: Path, watch: SessionWatch) -> None:
    if not out.exists():
        return
    from recordings.mcap_io import format_info, inspect

    try:
        print(format_info(inspect(out)))
    except Exception as exc:  # the summary must never hide the session's own outcome
        print(f"warning: could not summarise {out}: {exc}", file=sys.stderr)
