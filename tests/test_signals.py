"""Stopping like a service (SPEC section 8.3): SIGINT, SIGTERM and SIGHUP end every
long-running verb the same way: its unit stopped, its recording closed, an ``interrupted``
event naming the signal, one ``error:`` line, exit 128 + the signal's number, and, for
acquire, no process of the session left running once it has returned."""

from __future__ import annotations

import re
import signal
from pathlib import Path

from acquisition.runtime.status import RecorderCounters
from acquisition.runtime.vocabulary import EventCode
from recordings import frame, topics
from recordings.mcap_io import inspect, iter_frames
from tests.nodes import SessionWatch, free_endpoint, slow_config, ulaop, wait_until


def interruptions(path: Path, session: str) -> dict[str, str]:
    """node -> the signal its ``interrupted`` event names, as recorded in ``path``."""
    events = (frame.decode(m.data).header for m in iter_frames(path) if m.topic == topics.event(session))
    return {h["node"]: h["signal"] for h in events if h["code"] == EventCode.INTERRUPTED}


def error_lines(stderr: str) -> list[str]:
    return [line for line in stderr.splitlines() if line.startswith("error:")]


def processes_naming(text: str) -> list[str]:
    """The command lines of this machine's processes that contain ``text``."""
    found = []
    for cmdline in Path("/proc").glob("[0-9]*/cmdline"):
        try:
            args = cmdline.read_bytes().split(b"\0")
        except OSError:  # gone meanwhile
            continue
        if any(text.encode() in a for a in args):
            found.append(" ".join(a.decode(errors="replace") for a in args))
    return found


def test_sigterm_ends_acquire_with_its_event_recorded_and_no_node_left(tmp_path, env, session):
    """What a service manager, ``timeout`` or a container's stop sends (SIGHUP and SIGINT
    take the same path: SIGINT in tests/test_streaming.py, SIGHUP on the nodes below)."""
    sig = signal.SIGTERM
    cfg_path = slow_config(tmp_path, session, prf_hz=10.0, processing=True, volumes=40)  # 4 s: the signal lands mid-session
    out = tmp_path / "stopped.mcap"
    p = ulaop("acquire", str(cfg_path), "--out", str(out), "--listen", free_endpoint(), env=env)
    wait_until(lambda: out.exists() and out.stat().st_size > 1_000_000, 120, f"{out} to grow past 1 MB", interval_s=0.1)
    assert p.poll() is None, f"acquire ended (exit {p.poll()}) before {out} grew: no signal to send"
    assert processes_naming(str(cfg_path)), "the session's nodes are not found by their config path"
    p.send_signal(sig)
    _, stderr = p.communicate(timeout=120)

    assert p.returncode == 128 + sig, stderr
    (line,) = error_lines(stderr)
    assert f"interrupted by {sig.name}" in line
    assert processes_naming(str(cfg_path)) == []  # every node of the session ended with acquire
    assert interruptions(out, session) == {"acquire": sig.name}  # its nodes were finished, not interrupted
    info = ulaop("info", str(out), "--check", env=env)
    assert info.wait(60) == 0, info.stderr
    recorded = inspect(out)
    assert not recorded.cut and recorded.lost == 0
    assert 0 < recorded.topics[topics.rf(session, "A")].messages < 40


def test_every_node_verb_ends_on_its_signal_with_its_event_and_exit_code(tmp_path, env, session):
    """A session of standalone nodes, each stopped by another signal: the drivers (their
    units stop), the processing node and the view; then the recorder, whose file holds
    everyone's event; then a replay of that file into a second recorder."""
    cfg_path = slow_config(tmp_path, session, prf_hz=10.0, processing=True, volumes=40)
    out, ep = tmp_path / "nodes.mcap", free_endpoint()
    recorder = ulaop("record", "--session", session, "--out", str(out), "--listen", ep, env=env)
    with SessionWatch(ep, session) as watch:
        watch.wait_alive({"recorder"})
        processing = ulaop("process", "--session", session, "--connect", ep, env=env)
        view = ulaop("view", "--session", session, "--port", "0", "--connect", ep, env=env)
        sync = str(tmp_path / "trigger.sync")
        drivers = {u: ulaop("driver", str(cfg_path), "--unit", u, "--sync", sync, "--connect", ep, env=env) for u in ("B", "A")}  # the slave first
        watch.wait_alive({"processing", "view"})
        wait_until(lambda: watch.counters("recorder", RecorderCounters).held_seq[topics.rf(session, "A")] >= 2, 120, "3 blocks of unit A recorded")

        # all at once: a slave whose master has stopped ends by itself (its unit sees no
        # triggers), a session runs out of volumes: a signal sent late would find it gone
        stops = {"driver-B": (drivers["B"], signal.SIGHUP), "driver-A": (drivers["A"], signal.SIGTERM), "processing": (processing, signal.SIGTERM), "view": (view, signal.SIGHUP)}
        for node, sig in stops.values():
            node.send_signal(sig)
        for name, (node, sig) in stops.items():
            _, stderr = node.communicate(timeout=60)
            assert node.returncode == 128 + sig, f"{name}: {stderr}"
            (line,) = error_lines(stderr)
            assert line.endswith(f"interrupted by {sig.name}"), f"{name}: {line}"
    recorder.send_signal(signal.SIGINT)
    _, stderr = recorder.communicate(timeout=60)
    assert recorder.returncode == 128 + signal.SIGINT, stderr
    assert re.search(r"^error: record: .* is closed: interrupted by SIGINT$", stderr, re.M), stderr
    expected = {name: sig.name for name, (_, sig) in stops.items()} | {"recorder": "SIGINT"}
    assert interruptions(out, session) == expected
    assert ulaop("info", str(out), "--check", env=env).wait(60) == 0

    # a replay, stopped mid-way, into a recorder of another session
    replayed, ep2 = tmp_path / "replayed.mcap", free_endpoint()
    again = f"{session}-again"
    recorder2 = ulaop("record", "--session", again, "--out", str(replayed), "--listen", ep2, env=env)
    with SessionWatch(ep2, again) as watch:
        watch.wait_alive({"recorder"})
        replay = ulaop("replay", str(out), "--session", again, "--rate", "0.05", "--connect", ep2, env=env)  # 20x slower than recorded
        wait_until(lambda: watch.counters("recorder", RecorderCounters).frames > 0, 60, "the replay's first frames recorded")
        replay.send_signal(signal.SIGTERM)
        _, stderr = replay.communicate(timeout=60)
        assert replay.returncode == 128 + signal.SIGTERM, stderr
    assert recorder2.stop() == 0, recorder2.stderr  # the orchestrator's finish: no event, exit 0
    assert interruptions(replayed, again) == {"replay": "SIGTERM"}
