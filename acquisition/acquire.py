"""``ulaop acquire``: a whole session, orchestrated.

Both units' drivers run as separate processes (like two scanner hosts), and so do the
recorder, the processing node and the live view; this process renders the simulated
physics once beforehand, watches status, events and liveliness, shows progress, and
stops everything cleanly: at the end of the session, on Ctrl-C, or when something fails.
In every case the recording is closed and readable, no node is left running (each ends
with this process, SIGKILL included: :mod:`acquisition.runtime.parent_watch`), and the exit code
says how the session went:

- a unit lost or faulted, or the recorder dead, failed (disk full, I/O error) or stale for
  RECORDER_STALE_END_S: the units are stopped, exit 1 with one ``error:`` line;
- a processing node or view that dies: an ``error`` event and a line in the summary; the
  recording goes on (the raw data can be reprocessed);
- a node silent for longer than ``network.stale_s``: a ``node_stale`` warning.

Each run has its own id (SPEC section 4, ``run``), given to every node, and the session
refuses to start while nodes of the same session name are alive on the network.
"""

from __future__ import annotations

import logging
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TypeVar

import zenoh

from acquisition.config import SessionConfig, compute_backend, expected_recording_bytes
from acquisition.nodes.realign import Realigner
from acquisition.runtime.errors import Interrupted, RunFailure, UsageError
from acquisition.runtime.messages import new_run_id
from acquisition.runtime.network import open_session, reachable
from acquisition.runtime.node import Node, live_nodes
from acquisition.runtime.parent_watch import child_env
from acquisition.runtime.progress import Progress
from acquisition.runtime.status import AcquireCounters, Counters, DriverCounters, ProcessingCounters, RecorderCounters
from recordings import frame, topics
from recordings.storage import check_fits

log = logging.getLogger(__name__)
C = TypeVar("C", bound=Counters)

STARTUP_TIMEOUT_S = 60.0
# The processing node and the view are best effort: they skip volumes, the recording must
# not wait for them. On a host with few cores they run this much nicer than the rest.
CONSUMER_NICE = 10
STARTUP_MARGIN_S = 20.0  # a consumer may wait STARTUP_TIMEOUT_S for the recorder's link, then starts: wait that much longer for it
DRAIN_TIMEOUT_S = 60.0  # after the drivers finish, how long the recorder may take to catch up
PROCESSING_FINISH_S = 600.0  # for the processing node's queued volumes and last ensemble
FAILED_FINISH_S = 5.0  # after a failure, what a node still finishing gets before it is stopped
GONE_SETTLE_S = 0.5  # well inside the 2 s in which a lost unit must be reported
RECORDER_STALE_END_S = 30.0  # a recorder silent this long ends the session
RECORDER_QUIET_S = 3.0  # at the end, a recorder taking nothing new this long is done
PEER_WAIT_S = 0.5  # for a first link to another peer, before asking who is alive (loopback hub)
PEER_SETTLE_S = 0.5  # then for gossip to link the peers it knows
PEER_WAIT_MAX_S = 5.0  # ... and with --connect peers given, which must answer: a loaded host links slowly
LIVE_QUERY_S = 1.0
OPTIONAL_NODES = ("processing", "view")  # their loss is reported, the session goes on
FINAL_STATES = ("stopped", "interrupted", "failed", "fault")  # a node's state in its last status
FINAL_STATUS_WAIT_S = 2.0  # for the drivers' last status, before the summary counts their blocks


@dataclass
class SessionWatch:
    """What the orchestrator learns from the session's status, events and liveliness
    (frames of other runs are ignored)."""

    run: str
    status: dict[str, dict] = field(default_factory=dict)  # node -> last status header
    heard: dict[str, float] = field(default_factory=dict)  # node -> when it last spoke (status or token)
    events: list[dict] = field(default_factory=list)
    alive: set[str] = field(default_factory=set)
    gone: dict[str, float] = field(default_factory=dict)  # node -> when its token vanished
    exited: dict[str, float] = field(default_factory=dict)  # node -> when its process was seen ended
    stale: set[str] = field(default_factory=set)
    reported: set[str] = field(default_factory=set)  # optional nodes whose loss was reported

    def counters(self, node: str, kind: type[C]) -> C:
        """A node's counters by its last status (its kind's defaults before the first)."""
        return kind.parse(self.status.get(node, {}).get("counters"))

    def state(self, node: str):
        return self.status.get(node, {}).get("state")

    def event_of(self, node: str, codes: tuple[str, ...]) -> dict | None:
        return next((e for e in self.events if e.get("node") == node and e.get("code") in codes), None)

    def lost(self, procs: dict) -> str | None:
        """A driver whose token vanished although it had not finished.

        Its last status and the token's withdrawal travel separately, so a token gone
        for GONE_SETTLE_S with no "stopped" status and no clean exit is a lost unit."""
        now = time.monotonic()
        for name, since in list(self.gone.items()):
            finished = self.state(name) in ("stopped", "interrupted") or (name in procs and procs[name].poll() == 0)
            if name.startswith("driver") and not finished and now - since > GONE_SETTLE_S:
                return name
        return None


class _Children:
    """The session's node processes, each in its own process group (a Ctrl-C at the
    terminal reaches only this orchestrator, which then stops them in order), each ending
    with this process, their stderr relayed with the node's name in front (so the one
    ``error:`` line at the start of a line is the session's own)."""

    def __init__(self):
        self.procs: dict[str, subprocess.Popen] = {}
        self._relays: list[threading.Thread] = []

    def spawn(self, name: str, args: list[str]) -> subprocess.Popen:
        p = subprocess.Popen([sys.executable, "-m", "acquisition.cli", *args], start_new_session=True, env=child_env(), stderr=subprocess.PIPE, text=True, errors="replace")
        relay = threading.Thread(target=_relay, args=(name, p.stderr), name=f"relay-{name}", daemon=True)
        relay.start()
        self._relays.append(relay)
        self.procs[name] = p
        log.info("started %s (pid %d)", name, p.pid)
        log.debug("%s: %s", name, " ".join(args))
        return p

    def kill_all(self) -> None:
        for p in self.procs.values():
            if p.poll() is None:
                p.kill()
        for p in self.procs.values():
            p.wait()
        for r in self._relays:
            r.join(timeout=2)


def _relay(name: str, stream) -> None:
    for line in stream:
        sys.stderr.write(f"  [{name}] {line}")
        sys.stderr.flush()


def _endpoint_args(listen, connect) -> list[str]:
    return [a for e in listen for a in ("--listen", e)] + [a for e in connect for a in ("--connect", e)]


def run_acquire(
    config_path: Path, cfg: SessionConfig, out: Path, volumes: int | None, listen=(), connect=(), node_flags: list[str] | tuple[str, ...] = (), view_port: int | None = None, run: str | None = None
) -> int:
    """Run the session; returns 0, or raises RunFailure (exit 1) naming what failed.
    ``node_flags`` go to every node it starts (``--debug``, ``--log-level``)."""
    volumes = volumes or cfg.volumes
    if volumes > cfg.volumes:
        raise UsageError(f"--volumes {volumes}: the session {config_path} has only {cfg.volumes}")
    check_fits(out, expected_recording_bytes(cfg, volumes))  # refused before minutes of rendering, not when the disk fills
    if cfg.processing.enabled:
        compute_backend(cfg)  # a "cuda" session on a host without a GPU: refused now, not by the processing node later
    out.parent.mkdir(parents=True, exist_ok=True)
    if any(u.simulated for u in cfg.units):
        from acquisition.session.simulation import render

        with Progress("rendering physics", cfg.volumes) as bar:
            render(cfg, progress=lambda k, n: bar.update(k))

    run = run or new_run_id()
    watch = SessionWatch(run)
    listen, connect = cfg.network.endpoints(listen, connect)
    with open_session(listen, connect, cfg.network) as z:
        live = _live_nodes(z, cfg.name, expect_peer=bool(connect))
        if live:
            raise UsageError(f"session {cfg.name!r} is running already on this network (nodes alive: {', '.join(live)}); stop it, or give this session another [session] name")
        node = Node(z, cfg.name, "acquire", run, AcquireCounters())
        subs = _watch(z, cfg.name, watch)
        # The children join through this process's endpoints (or the loopback hub).
        endpoints = _endpoint_args((), [*reachable(listen), *connect])
        common = list(node_flags)
        endpoints += ["--network", str(config_path), "--run", run]  # the session's credentials and TLS, and its run, for every node
        children = _Children()
        procs = children.procs
        failure: tuple[str, str] | None = None  # (event code, message)
        complete = False  # every volume acquired: the processing node may take them all in
        from acquisition.nodes.driver_node import default_sync_path
        from drivers.unit.trigger import reset_shared

        sync = default_sync_path(cfg, run)
        try:
            rec_args = ["record", "--session", cfg.name, "--out", str(out), "--compression", cfg.recording.compression, "--flush-interval", str(cfg.recording.flush_interval_s)]
            # The consumers start together (each waits for the recorder, up to STARTUP_TIMEOUT_S, before its first
            # status); the drivers once they are all up, the processing node subscribed.
            children.spawn("recorder", common + rec_args + endpoints)
            if view_port is not None:
                children.spawn("view", common + ["view", "--session", cfg.name, "--port", str(view_port), "--recorder-wait", str(STARTUP_TIMEOUT_S), "--nice", str(CONSUMER_NICE)] + endpoints)
            if cfg.processing.enabled:
                children.spawn("processing", common + ["process", "--config", str(config_path), "--recorder-wait", str(STARTUP_TIMEOUT_S), "--nice", str(CONSUMER_NICE)] + endpoints)
            failure = _wait_for(lambda: "recorder" in watch.alive, STARTUP_TIMEOUT_S, procs, "the recorder")
            if failure is None and view_port is not None:
                failure = _wait_for(lambda: "view" in watch.alive, STARTUP_TIMEOUT_S + STARTUP_MARGIN_S, procs, "the live view")
            if failure is None and cfg.processing.enabled:
                failure = _wait_for(lambda: "processing" in watch.alive and watch.state("processing") is not None, STARTUP_TIMEOUT_S + STARTUP_MARGIN_S, procs, "the processing node")
            if failure is None:
                reset_shared(sync)
                for u in sorted(cfg.units, key=lambda u: u.is_master):  # the slave first
                    children.spawn(f"driver-{u.name}", common + ["driver", str(config_path), "--unit", u.name, "--volumes", str(volumes), "--sync", str(sync)] + endpoints)
                failure = _monitor(node, cfg, volumes, watch, procs, out)
                complete = failure is None
            if failure is not None:
                node.event("error", *failure)
        except KeyboardInterrupt:
            node.event("warning", "interrupted", "acquisition interrupted by the operator")
            failure = ("interrupted", "interrupted by the operator; the recording is closed")
        finally:
            _stop_drivers(procs)
            _finish_processing(node, procs.get("processing"), watch, complete)
            _finish_view(procs.get("view"))  # before the recorder's finish, which waits for the session to fall quiet
            _finish_recorder(procs.get("recorder"), watch, node)
            children.kill_all()
            for s in subs:
                s.undeclare()
            node.close()
            sync.unlink(missing_ok=True)
            _summary(out, watch, cfg.name)
    if failure is not None:
        raise (Interrupted if failure[0] == "interrupted" else RunFailure)(failure[1])
    return 0


def _live_nodes(z: zenoh.Session, session: str, expect_peer: bool) -> list[str]:
    """The nodes of ``session`` alive on the network this session has joined.

    Peers do not route for each other: a token is seen from the peer that holds it. So,
    once a first peer is linked, wait for zenoh's gossip to link the others it knows
    (until their number holds still for PEER_SETTLE_S); a peer linked whose tokens have not
    reached this session yet is asked again, up to PEER_WAIT_MAX_S. The first link is waited for
    PEER_WAIT_S on the loopback hub (which this process may be, alone), and up to
    PEER_WAIT_MAX_S when ``expect_peer`` (endpoints to connect to were given: a peer
    there that links late must not let a second session of the same name start)."""
    t0 = time.monotonic()
    first_wait = PEER_WAIT_MAX_S if expect_peer else PEER_WAIT_S
    while not list(z.info.peers_zid()) and time.monotonic() - t0 < first_wait:
        time.sleep(0.02)
    count, since = len(list(z.info.peers_zid())), time.monotonic()
    while count and time.monotonic() - since < PEER_SETTLE_S and time.monotonic() - t0 < PEER_WAIT_MAX_S:
        time.sleep(0.05)
        now_count = len(list(z.info.peers_zid()))
        if now_count != count:
            count, since = now_count, time.monotonic()

    def alive() -> set[str]:
        return {name for name, _ in live_nodes(z, session, LIVE_QUERY_S)}

    names = alive()
    while not names and count and time.monotonic() - t0 < PEER_WAIT_MAX_S:  # linked, but their tokens' declarations may still be on the way
        time.sleep(0.1)
        names = alive()
    while names and time.monotonic() - t0 < PEER_WAIT_MAX_S:  # more peers may still be linking
        time.sleep(PEER_SETTLE_S)
        more = alive() | names
        if more == names:
            break
        names = more
    return sorted(names)


def _watch(z: zenoh.Session, session: str, watch: SessionWatch) -> list:
    """Subscriptions feeding ``watch``. Each callback survives any frame: one it cannot
    use is skipped (the recorder has it, and counts it)."""

    def header(sample) -> dict | None:
        try:
            h = frame.decode(sample.payload.to_bytes()).header
        except frame.FrameError:
            return None
        return h if h.get("run") == watch.run and isinstance(h.get("node"), str) else None

    def on_status(sample) -> None:
        h = header(sample)
        if h is not None and isinstance(h.get("counters"), dict):
            watch.status[h["node"]] = h
            watch.heard[h["node"]] = time.monotonic()

    def on_event(sample) -> None:
        h = header(sample)
        if h is None:
            return
        watch.events.append(h)
        if h["node"] == "acquire" and h.get("level") == "error":
            return  # the session's own error line says it
        print(f"{h['node']}: {h.get('level')}: {h.get('code')}: {h.get('message')}", file=sys.stderr)

    def on_alive(sample) -> None:
        name, run = topics.alive_parts(sample.key_expr)
        if run != watch.run:
            return
        if sample.kind == zenoh.SampleKind.PUT:
            watch.alive.add(name)
            watch.heard.setdefault(name, time.monotonic())
            watch.gone.pop(name, None)
        else:
            watch.alive.discard(name)
            watch.gone[name] = time.monotonic()

    return [
        z.declare_subscriber(topics.status(session, "*"), on_status),
        z.declare_subscriber(topics.event(session), on_event),
        z.liveliness().declare_subscriber(topics.alive(session, "*", "*"), on_alive, history=True),
    ]


def _wait_for(cond, timeout_s: float, procs: dict, what: str) -> tuple[str, str] | None:
    """None once ``cond`` holds; else why not (a node exited, or the timeout)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return None
        for name, p in procs.items():
            if p.poll() is not None:
                return "startup", f"{name} exited with code {p.returncode} while the session waited for {what} to start"
        time.sleep(0.02)
    return "startup", f"{what} did not start within {timeout_s:g} s"


def _monitor(node: Node, cfg: SessionConfig, volumes: int, watch: SessionWatch, procs: dict, out: Path) -> tuple[str, str] | None:
    """Watch the session until the drivers are done (None) or something fails (its
    event code and message)."""
    drivers = [f"driver-{u.name}" for u in cfg.units]
    with Progress("acquiring", volumes) as bar, Realigner(node, cfg, volumes):  # a slave that misses a trigger is re-armed
        while True:
            time.sleep(0.1)
            now = time.monotonic()
            for name, p in procs.items():
                if p.poll() is not None:
                    watch.exited.setdefault(name, now)
            failure = _driver_failure(watch, procs, drivers) or _recorder_failure(watch, procs, out, now)
            if failure:
                return failure
            _optional_nodes(node, watch, procs)
            _staleness(node, watch, procs, cfg.network.stale_s, now)
            blocks = min(watch.counters(n, DriverCounters).blocks for n in drivers)
            rate = sum(watch.status.get(n, {}).get("rates", {}).get("bytes_per_s", 0.0) for n in drivers)
            rec = watch.counters("recorder", RecorderCounters)
            bar.update(blocks, f"{rate / 1e9:.2f} GB/s, lost {rec.lost}, recorder backlog {rec.backlog_bytes / 2**20:.0f} MiB")
            node.counters.volumes = blocks
            node.publish_status()
            if all(procs[n].poll() == 0 for n in drivers):
                return None


def _driver_failure(watch: SessionWatch, procs: dict, drivers: list[str]) -> tuple[str, str] | None:
    lost = watch.lost(procs)
    if lost:
        return "unit_lost", f"unit_lost: {lost} disappeared (liveliness token gone) before the session ended"
    for name in drivers:
        code = procs[name].poll()
        if code not in (None, 0):  # a crash that zenoh's lease has not reported yet
            e = watch.event_of(name, ("unit_lost", "unit_fault", "unit_error", "node_error"))
            if e is not None:
                return e["code"], f"{e['code']}: {name}: {e.get('message')}"
            return "unit_lost", f"unit_lost: {name} exited with code {code} before the session ended"
    return None


def _recorder_failure(watch: SessionWatch, procs: dict, out: Path, now: float) -> tuple[str, str] | None:
    """Why the recorder cannot go on, or None. A process that ended is given
    GONE_SETTLE_S for its last event (the reason) to arrive."""
    e = watch.event_of("recorder", ("recording_failed", "node_error"))
    if e is not None:
        return "recorder_failed", f"the recording failed: {e.get('message')}"
    if "recorder" in watch.exited and now - watch.exited["recorder"] > GONE_SETTLE_S:
        return "recorder_lost", f"the recorder exited with code {procs['recorder'].returncode} during the session; {out} holds what it had written"
    if "recorder" in watch.gone and now - watch.gone["recorder"] > 10 * GONE_SETTLE_S:
        return "recorder_lost", f"the recorder disappeared from the network (liveliness token gone); {out} holds what it had written"
    silent = now - watch.heard.get("recorder", now)
    if silent > RECORDER_STALE_END_S:
        return "recorder_stale", f"the recorder has sent no status for {silent:.0f} s (hung?); the session is ended, {out} holds what it had written"
    return None


def _optional_nodes(node: Node, watch: SessionWatch, procs: dict) -> None:
    """A processing node or view that died is reported once; the session goes on."""
    for name in OPTIONAL_NODES:
        p = procs.get(name)
        if p is None or name in watch.reported or p.poll() is None:
            continue
        watch.reported.add(name)
        node.event("error", f"{name}_lost", f"the {name} node exited with code {p.returncode}; the recording goes on (reprocess with ulaop process --from)")


def _staleness(node: Node, watch: SessionWatch, procs: dict, stale_s: float, now: float) -> None:
    """``node_stale`` when a running node's last status is older than ``stale_s``, and
    ``node_recovered`` when it speaks again."""
    for name, p in procs.items():
        if p.poll() is not None or name not in watch.heard:
            continue
        silent = now - watch.heard[name]
        if silent > stale_s and name not in watch.stale:
            watch.stale.add(name)
            node.event("warning", "node_stale", f"{name}: no status for {silent:.1f} s (network.stale_s = {stale_s:g}); a hung node holds back what it receives")
        elif silent <= stale_s and name in watch.stale:
            watch.stale.discard(name)
            node.event("info", "node_recovered", f"{name}: speaking again")


def _stop_drivers(procs: dict) -> None:
    for name, p in procs.items():
        if name.startswith("driver") and p.poll() is None:
            p.send_signal(signal.SIGINT)
    for name, p in procs.items():
        if name.startswith("driver"):
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                log.warning("%s did not stop within 10 s of its SIGINT: killed", name)
                p.kill()


def _finish_processing(node: Node, proc: subprocess.Popen | None, watch: SessionWatch, complete: bool) -> None:
    """Let the processing node take in every block the drivers sent, then stop it: it
    finishes what it queued (a volume still missing a half is then incomplete) and its
    last ensemble, and leaves once the recorder has its results. After a failure it gets
    FAILED_FINISH_S."""
    if proc is None:
        return
    if proc.poll() is None:
        sent = _blocks_sent(watch) if complete else 0
        deadline = time.monotonic() + DRAIN_TIMEOUT_S
        while time.monotonic() < deadline and proc.poll() is None:
            taken = watch.counters("processing", ProcessingCounters)
            if taken.blocks + taken.bad_frame >= sent:
                break
            time.sleep(0.1)
        proc.send_signal(signal.SIGINT)
        limit = PROCESSING_FINISH_S if complete else FAILED_FINISH_S
        try:
            proc.wait(timeout=limit)
        except subprocess.TimeoutExpired:
            node.event("warning", "processing_stuck", f"the processing node did not finish within {limit:g} s; stopped")
            proc.kill()
            proc.wait()
    if proc.returncode not in (0, -signal.SIGKILL) and "processing" not in watch.reported:
        watch.reported.add("processing")
        node.event("error", "processing_lost", f"the processing node exited with code {proc.returncode}; raw data are recorded, reprocess with ulaop process --from")
    c = watch.counters("processing", ProcessingCounters)
    lost = " (the processing node failed)" if "processing" in watch.reported else ""
    print(f"processing: {c.processed} of {c.assembled} volumes processed live ({c.skipped} skipped to keep up), {c.localizations} localizations{lost}")


def _finish_view(proc: subprocess.Popen | None) -> None:
    if proc is not None and proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            pass  # killed with the rest


def _finish_recorder(proc: subprocess.Popen | None, watch: SessionWatch, node: Node) -> None:
    """Let the recorder take in what the drivers sent, then close its file.

    The drivers and the processing node left only once the recorder held their data
    (section 9.4); what may still be on its way is their last status, and this node's.
    So the file is complete when the recorder's ``held_seq`` of every node's status key
    has reached the last ``seq`` seen (or sent) there."""
    if proc is None or proc.poll() is not None:
        return
    sent = _blocks_sent(watch)
    last = {topics.status(node.session_name, n): h["seq"] for n, h in list(watch.status.items()) if n != "recorder" and isinstance(h.get("seq"), int)}
    last.update(node.last_sent([topics.status(node.session_name, node.name)]))
    deadline = time.monotonic() + DRAIN_TIMEOUT_S
    frames, steady_since = -1, time.monotonic()
    while time.monotonic() < deadline and proc.poll() is None:
        rec = watch.counters("recorder", RecorderCounters)
        if rec.frames != frames:
            frames, steady_since = rec.frames, time.monotonic()
        held = all(rec.held_seq.get(k, -1) >= seq for k, seq in last.items())
        caught_up = rec.backlog_frames == 0 and frames >= sent
        # a status the recorder never got (sent before its subscription reached the node) must not hold us
        if caught_up and (held or time.monotonic() - steady_since > RECORDER_QUIET_S):
            break
        if time.monotonic() - watch.heard.get("recorder", 0.0) > RECORDER_STALE_END_S:
            break  # hung: it gets the signal, then is killed
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    try:
        proc.wait(timeout=60)
    except subprocess.TimeoutExpired:
        proc.kill()


def _blocks_sent(watch: SessionWatch) -> int:
    """The rf blocks the drivers published, by their last status."""
    return sum(watch.counters(n, DriverCounters).blocks for n in list(watch.status) if n.startswith("driver"))


def _summary(out: Path, watch: SessionWatch, session: str) -> None:
    """The recording's own account (``ulaop info``), and the blocks the drivers sent that
    it does not hold (a recorder that died or failed): its "losses" count only the gaps
    among the frames it has."""
    if not out.exists():
        print(f"recording: {out} was not created")
        return
    from recordings.mcap_io import format_info, recording_info

    try:
        info = recording_info(out)
    except Exception as exc:  # the summary must never hide the session's own outcome
        print(f"warning: could not summarise {out}: {exc}", file=sys.stderr)
        return
    text = format_info(info)
    drivers = sorted(n for n in watch.status if n.startswith("driver-"))
    deadline = time.monotonic() + FINAL_STATUS_WAIT_S  # their last counts may still be on the way
    while any(watch.state(n) not in FINAL_STATES for n in drivers) and time.monotonic() < deadline:
        time.sleep(0.05)
    missing = []
    for name in drivers:
        topic = topics.rf(session, name.removeprefix("driver-"))
        sent, kept = watch.counters(name, DriverCounters).blocks, info.topics[topic].messages if topic in info.topics else 0
        if kept < sent:
            missing.append(f"unit {name.removeprefix('driver-')}: {sent - kept} of {sent} blocks sent are not in the recording")
    # a recording that ended early holds none of what came after, counted or not
    if missing or watch.event_of("recorder", ("recording_failed",)) is not None or watch.state("recorder") == "failed":
        text = text.replace("losses: none", "losses: none among the recorded frames")
    if missing:
        text += "\nnot recorded: " + "; ".join(missing)
    print(text)
