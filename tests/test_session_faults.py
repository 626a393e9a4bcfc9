"""Whole sessions that lose a node, a disk or their orchestrator (issue 11, items 2-7, 9).

Real processes throughout: ``ulaop acquire`` with its drivers, recorder and processing
node, each on the test's own endpoints and session name. Each case checks the exit code,
the events, that the recording reads back (``ulaop info``; a cut one through ``ulaop
repair``) and that no process of the session is left behind.
"""

from __future__ import annotations

import os
import re
import signal
import time
from pathlib import Path

import pytest

from acquisition.config import load_config
from acquisition.runtime.status import DriverCounters, RecorderCounters
from acquisition.runtime.vocabulary import EventCode
from acquisition.session.simulation import render
from recordings import frame, topics
from recordings.mcap_io import inspect, is_cut, iter_frames
from recordings.vocabulary import FrameKind
from tests.nodes import SessionWatch, free_endpoint, slow_config, ulaop, wait_until

VOLUME_RATE = 4.0  # slow_config: 5 transmits at 20 Hz


def processes_of(marker: str) -> list[int]:
    """Pids of the processes whose command line holds ``marker`` (e.g. the session's config)."""
    pids = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if marker in cmdline and "acquisition.cli" in cmdline:
            pids.append(int(entry.name))
    return pids


def node_pid(config: Path, verb: str) -> int | None:
    """The pid of the session's ``verb`` node (``record``, ``process``, ``driver ... --unit B``)."""
    for pid in processes_of(""):
        try:
            cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            continue
        if f"acquisition.cli {verb}" in cmdline and (str(config) in cmdline or f"--session {load_config(config).name} " in cmdline):
            return pid
    return None


def events_of(out: Path, session: str) -> list[dict]:
    return [frame.decode(m.data).header for m in iter_frames(out) if m.topic == topics.event(session)]


def error_lines(stderr: str) -> list[str]:
    return [line for line in stderr.splitlines() if line.startswith("error:")]


def rendered(config: Path, env: dict, monkeypatch) -> None:
    """Render the session's physics into the test's cache now, so that the nodes only read it."""
    monkeypatch.setenv("ULAOP_CACHE", env["ULAOP_CACHE"])
    render(load_config(config))


def no_process_left(config: Path) -> None:
    wait_until(lambda: not processes_of(str(config)), 45, f"every node of {config.name} to end")


def recording_reads(out: Path, env: dict) -> None:
    assert ulaop("info", str(out), env=env).wait(60) == 0
    if is_cut(out):
        repaired = out.with_name("repaired.mcap")
        assert ulaop("repair", str(out), "--out", str(repaired), env=env).wait(120) == 0
        assert not inspect(repaired).cut


def test_record_keeps_every_good_frame_around_a_poison_config_frame(tmp_path, env, session):
    from acquisition.runtime.network import open_session
    from acquisition.runtime.node import Node

    out, ep = tmp_path / "r.mcap", free_endpoint()
    rec = ulaop("record", "--session", session, "--out", str(out), "--listen", ep, env=env)
    with open_session((), [ep]) as z, SessionWatch(ep, session) as watch:
        watch.wait_alive({"recorder"})
        tester = Node(z, session, "tester")
        assert tester.wait_for_subscribers(topics.event(session), 30)
        for k in range(21):
            if k == 10:
                h = {**tester.header(FrameKind.CONFIG, topics.config(session)), "config": ["not", "a", "config"]}
                tester.put(topics.config(session), frame.encode(h))
            tester.event(EventCode.NODE_RECOVERED, f"good {k}")  # any code: the frames are what counts
        wait_until(
            lambda: watch.counters("recorder", RecorderCounters).held_seq[topics.event(session)] >= 20 and watch.counters("recorder", RecorderCounters).held_seq[topics.config(session)] == 0,
            30,
            "the recorder to hold every frame",
        )
        tester.close()
    assert rec.stop() == 0, rec.stderr
    events = events_of(out, session)
    assert [e["message"] for e in events if e["node"] == "tester"] == [f"good {k}" for k in range(21)]
    reports = [e for e in events if e["code"] == EventCode.BAD_FRAME]
    assert len(reports) == 1 and reports[0]["reason"] == "config"
    assert inspect(out).topics[topics.config(session)].messages == 1  # recorded verbatim


def test_a_file_size_limit_mid_session_ends_acquire_with_one_error_line_and_a_readable_file(tmp_path, env, session, monkeypatch):
    config = slow_config(tmp_path, session, processing=False, volumes=40)  # 10 s, 1.6 MB a volume
    rendered(config, env, monkeypatch)
    out = tmp_path / "full.mcap"
    limit = 6_000_000
    p = ulaop("acquire", str(config), "--out", str(out), "--listen", free_endpoint(), env=env, prefix=("prlimit", f"--fsize={limit}"))
    p.wait_for_line(EventCode.RECORDING_FAILED, 120, stream="stderr")  # the recorder's event, as acquire reports it
    failed_at = time.monotonic()
    assert p.wait(180) == 1, p.stderr
    assert time.monotonic() - failed_at < 10, "acquire did not end within 10 s of the failed write"
    errors = error_lines(p.stderr)
    assert len(errors) == 1 and str(out) in errors[0] and "File too large" in errors[0], p.stderr
    assert "losses: none" not in p.stdout.splitlines()
    # the units' own clock: they stopped within seconds of the first block that did not fit
    missing = re.findall(r"unit [AB]: (\d+) of (\d+) blocks sent are not in the recording", p.stdout)
    for not_written, sent in (map(int, m) for m in missing):  # (the drivers' last counts may not have come)
        assert sent < 40 and not_written / VOLUME_RATE < 10, (not_written, sent)
    no_process_left(config)
    recording_reads(out, env)
    assert any(m.topic == topics.rf(session, "A") for m in iter_frames(out))  # what was written before stays


def test_a_recorder_killed_mid_session_ends_acquire_and_loses_at_most_the_flush_interval(tmp_path, env, session, monkeypatch):
    config = slow_config(tmp_path, session, processing=False, volumes=60)
    rendered(config, env, monkeypatch)
    out, ep = tmp_path / "killed.mcap", free_endpoint()
    p = ulaop("acquire", str(config), "--out", str(out), "--listen", ep, env=env)
    with SessionWatch(ep, session) as watch:
        wait_until(lambda: watch.counters("recorder", RecorderCounters).held_seq[topics.rf(session, "A")] >= 12, 120, "the recorder to hold 12 blocks of unit A")
        held = watch.counters("recorder", RecorderCounters).held_seq[topics.rf(session, "A")]
        pid = node_pid(config, "record")
        t_kill = time.monotonic()
        os.kill(pid, signal.SIGKILL)
    assert p.wait(60) == 1, p.stderr
    assert time.monotonic() - t_kill < 10
    errors = error_lines(p.stderr)
    assert len(errors) == 1 and "recorder" in errors[0], p.stderr
    assert "losses: none" not in p.stdout.splitlines() and "not recorded: unit A" in p.stdout
    no_process_left(config)
    recorded = sum(1 for m in iter_frames(out) if m.topic == topics.rf(session, "A"))
    # the chunk closed every flush_interval_s (1 s, 4 volumes here) bounds the loss
    assert recorded >= held + 1 - 2 * VOLUME_RATE, (recorded, held)
    recording_reads(out, env)


def test_nodes_stopped_and_continued_are_reported_stale_and_the_session_completes(tmp_path, env, session, monkeypatch):
    # one session, three hangs in turn: unit B's driver, the recorder, the processing node
    volumes = 80
    config = slow_config(tmp_path, session, volumes=volumes)
    config.write_text(config.read_text() + "\n[network]\nstale_s = 1.0\n")
    rendered(config, env, monkeypatch)
    out, ep = tmp_path / "stopped.mcap", free_endpoint()
    p = ulaop("acquire", str(config), "--out", str(out), "--listen", ep, env=env)
    hung = {"driver-B": f"driver {config} --unit B", "recorder": "record", "processing": "process"}
    with SessionWatch(ep, session) as watch:
        wait_until(lambda: watch.counters("driver-B", DriverCounters).blocks >= 4, 120, "unit B to stream")
        for node, verb in hung.items():
            pid = node_pid(config, verb)
            os.kill(pid, signal.SIGSTOP)
            time.sleep(2.5)  # the hang itself: longer than stale_s, well inside zenoh's 10 s lease
            os.kill(pid, signal.SIGCONT)
            p.wait_for_line(f"{node}: speaking again", 30, stream="stderr")  # node_recovered
    assert p.wait(180) == 0, p.stderr
    info = inspect(out)
    for u in "AB":
        t = info.topics[topics.rf(session, u)]
        assert (t.messages, t.lost, t.duplicated) == (volumes, 0, 0)  # none overwritten in shared memory while the recorder was stopped
    stale = [e["message"] for e in events_of(out, session) if e["code"] == EventCode.NODE_STALE]
    for node in hung:
        assert any(m.startswith(f"{node}: no status for") for m in stale), (node, stale)
    a = [frame.decode(m.data).header["trigger_ns"] for m in iter_frames(out) if m.topic == topics.rf(session, "A")]
    b = [frame.decode(m.data).header["trigger_ns"] for m in iter_frames(out) if m.topic == topics.rf(session, "B")]
    assert a == b  # every volume's halves belong together
    no_process_left(config)


def test_killing_acquire_leaves_no_node_running_and_the_recording_closed(tmp_path, env, session, monkeypatch):
    config = slow_config(tmp_path, session, volumes=80)
    rendered(config, env, monkeypatch)
    out, ep = tmp_path / "orphan.mcap", free_endpoint()
    p = ulaop("acquire", str(config), "--out", str(out), "--listen", ep, env=env)
    with SessionWatch(ep, session) as watch:
        wait_until(lambda: watch.counters("recorder", RecorderCounters).held_seq[topics.rf(session, "A")] >= 4, 120, "the recorder to hold blocks")
    assert len(processes_of(str(config))) >= 4  # acquire, recorder, processing, two drivers
    p.proc.send_signal(signal.SIGKILL)
    p.wait(30)
    no_process_left(config)
    recording_reads(out, env)
    assert not is_cut(out)  # the recorder was told (SIGTERM) and closed its file


def test_a_second_acquire_of_a_running_session_is_refused_and_the_first_goes_on(tmp_path, env, session, monkeypatch):
    # 6 s of streaming: the second acquire must find the first still running even when it
    # takes seconds to start on a loaded machine (at 20 Hz the first had ended, seen once)
    config = slow_config(tmp_path, session, prf_hz=4.0, processing=False, volumes=24)
    rendered(config, env, monkeypatch)
    ep = free_endpoint()
    first = ulaop("acquire", str(config), "--out", str(tmp_path / "first.mcap"), "--listen", ep, env=env)
    with SessionWatch(ep, session) as watch:
        wait_until(lambda: watch.counters("driver-A", DriverCounters).blocks >= 2, 120, "the first session to stream")
    second = ulaop("acquire", str(config), "--out", str(tmp_path / "second.mcap"), "--listen", free_endpoint(), "--connect", ep, env=env)
    assert second.wait(60) == 2, second.stderr
    errors = error_lines(second.stderr)
    assert len(errors) == 1 and session in errors[0] and "recorder" in errors[0] and "driver-A" in errors[0]
    assert not (tmp_path / "second.mcap").exists()
    assert first.wait(120) == 0, first.stderr
    info = inspect(tmp_path / "first.mcap")
    assert info.topics[topics.rf(session, "A")].messages == 24 and info.topics[topics.rf(session, "A")].lost == 0


def test_nodes_of_the_same_session_name_with_another_run_are_not_recorded(tmp_path, env, session):
    from acquisition.runtime.network import open_session
    from acquisition.runtime.node import Node

    out, ep = tmp_path / "r.mcap", free_endpoint()
    rec = ulaop("record", "--session", session, "--out", str(out), "--listen", ep, "--run", "run-mine", env=env)
    with open_session((), [ep]) as z, SessionWatch(ep, session) as watch:
        watch.wait_alive({"recorder"})
        mine, theirs = Node(z, session, "mine", "run-mine"), Node(z, session, "theirs", "run-other")
        assert mine.wait_for_subscribers(topics.event(session), 30)
        mine.event(EventCode.NODE_RECOVERED, "from this run")  # one zenoh session: delivered in this order
        theirs.event(EventCode.NODE_RECOVERED, "from another run")
        wait_until(lambda: watch.counters("recorder", RecorderCounters).other_run >= 1, 30, "the recorder to take both")
        mine.close()
        theirs.close()
    assert rec.stop() == 0, rec.stderr
    messages = [e["message"] for e in events_of(out, session)]
    assert "from this run" in messages and "from another run" not in messages


@pytest.fixture
def small_disk(tmp_path):
    """A 200 MB tmpfs of the test's own, where one can be mounted (root, a mount namespace)."""
    import subprocess

    mount = tmp_path / "disk"
    mount.mkdir()
    made = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=200m", "tmpfs", str(mount)], capture_output=True, text=True)
    if made.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({made.stderr.strip()[:80]})")
    try:
        yield mount
    finally:
        subprocess.run(["umount", "-l", str(mount)], capture_output=True)


def test_a_disk_filling_mid_session_warns_then_ends_the_recording_closed_and_indexed(tmp_path, env, session, monkeypatch, small_disk):
    config = slow_config(tmp_path, session, processing=False, volumes=24)  # 39 MB: fits, with the 64 MiB reserve
    rendered(config, env, monkeypatch)
    out, ep = small_disk / "session.mcap", free_endpoint()
    p = ulaop("acquire", str(config), "--out", str(out), "--listen", ep, env=env)
    with SessionWatch(ep, session) as watch:
        wait_until(lambda: watch.counters("recorder", RecorderCounters).held_seq[topics.rf(session, "A")] >= 2, 120, "the recorder to hold blocks")
        # another program takes the disk: the reserve to close the file and 20 MB are left,
        # seconds of this session's data
        free = os.statvfs(small_disk).f_bavail * os.statvfs(small_disk).f_frsize
        (small_disk / "filler").write_bytes(bytes(free - 64 * 2**20 - 20_000_000))
        p.wait_for_line(EventCode.DISK_LOW, 60, stream="stderr")
    assert p.wait(120) == 1, p.stderr
    errors = error_lines(p.stderr)
    assert len(errors) == 1 and str(out) in errors[0] and "nearly full" in errors[0], p.stderr
    assert not is_cut(out)  # ended while it could still be closed: indexed
    assert inspect(out).topics[topics.rf(session, "A")].messages >= 2
    no_process_left(config)


def test_a_replay_into_a_recorder_whose_disk_fills_ends_both_with_exit_1(tmp_path, env, session):
    from tests.nodes import session_config

    first, ep = tmp_path / "first.mcap", free_endpoint()
    assert ulaop("acquire", str(session_config(tmp_path, session)), "--out", str(first), "--listen", ep, env=env).wait(180) == 0
    out, ep2 = tmp_path / "second.mcap", free_endpoint()
    rec = ulaop("record", "--session", session, "--out", str(out), "--listen", ep2, env=env, prefix=("prlimit", "--fsize=3000000"))
    with SessionWatch(ep2, session) as watch:
        watch.wait_alive({"recorder"})
    rep = ulaop("replay", str(first), "--max", "--connect", ep2, env=env)
    assert rec.wait(60) == 1
    errors = error_lines(rec.stderr)
    assert len(errors) == 1 and str(out) in errors[0] and "File too large" in errors[0], rec.stderr
    assert rep.wait(120) == 1, rep.stderr  # it did not wait on a recorder that had failed, and says so
    assert "recorder failed" in error_lines(rep.stderr)[0]
    recording_reads(out, env)
