"""Whole sessions through the USB code path with faults injected (issue 6).

Each case runs ``ulaop acquire`` on two ``usb`` units with virtual devices: the drivers,
pyusb, zenoh, the processing node's assembler and the recorder are all real; only the
hardware behind the USB boundary is simulated. The expected outcome of every fault is
worked out here from the quick session's numbers (6 volumes of 5 transmits), and the
recording is checked independently: every processed volume must be one whose two recorded
halves carry the same trigger times.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from acquisition.config import builtin_config_path
from acquisition.runtime.vocabulary import EventCode
from recordings import frame, topics
from recordings.mcap_io import inspect, iter_frames
from recordings.vocabulary import Level

REPO = Path(__file__).resolve().parents[1]
VOLUMES, N_TX = 6, 5  # quick.toml
ALL = set(range(VOLUMES))


def usb_session(tmp_path: Path, faults: str, backend: str = "usb", volumes: int = VOLUMES, extra: str = "", realtime_prf_hz: float | None = None) -> Path:
    """quick.toml with both units on the USB backend (virtual devices; ``backend="sim"``:
    the simulated backend), ``volumes``, a unique session name, ``faults`` and ``extra``
    TOML tables; with ``realtime_prf_hz``, paced in real time at that PRF."""
    text = builtin_config_path("quick").read_text()
    text = text.replace('name = "quick"', f'name = "faults-{tmp_path.name[-24:].replace(".", "-")}"').replace(f"volumes = {VOLUMES}\n", f"volumes = {volumes}\n")
    if realtime_prf_hz is not None:
        text = text.replace("prf_hz = 3000.0", f"prf_hz = {realtime_prf_hz}").replace('pacing = "fast"', 'pacing = "realtime"')
    for unit, serial in (("A", "UO256-0001"), ("B", "UO256-0002")):
        role = "master" if unit == "A" else "slave"
        if backend == "usb":
            text = text.replace(f'[units.{unit}]\nrole = "{role}"', f'[units.{unit}]\nrole = "{role}"\nbackend = "usb"\nserial = "{serial}"\nvirtual_device = true')
    path = tmp_path / f"{backend}.toml"
    path.write_text(text + "\n[faults]\n" + faults + "\n" + extra)
    return path


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    e = dict(os.environ)
    e["ULAOP_CACHE"] = str(tmp_path_factory.mktemp("cache"))  # one rendering for every case
    e["PYTHONPATH"] = str(REPO)
    return e


def acquire(tmp_path: Path, env: dict, faults: str, **session) -> tuple[int, str, Path]:
    """``ulaop acquire`` of :func:`usb_session` (``session``: its options)."""
    out = tmp_path / "session.mcap"
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        endpoint = f"tcp/127.0.0.1:{s.getsockname()[1]}"
    p = subprocess.run(
        [sys.executable, "-m", "acquisition.cli", "acquire", str(usb_session(tmp_path, faults, **session)), "--out", str(out), "--listen", endpoint],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=240,
    )
    return p.returncode, p.stderr, out


class Outcome:
    """What a recording says happened, read with the frame codec only."""

    def __init__(self, path: Path):
        info = inspect(path)
        assert not info.cut and info.bad_frames == 0  # closed and readable, whatever happened
        self.rf: dict[str, dict[int, tuple]] = {"A": {}, "B": {}}
        self.events: list[dict] = []
        self.status: dict[str, dict] = {}
        self.processed: list[int] = []
        for m in iter_frames(path):
            if m.message_encoding != topics.FRAME_ENCODING:
                continue
            h = frame.decode(m.data).header
            if h["kind"] == "rf":
                self.rf[h["unit"]][h["volume"]] = tuple(h["trigger_ns"])
            elif h["kind"] == "event":
                self.events.append(h)
            elif h["kind"] == "status":
                self.status[h["node"]] = h["counters"]
            elif h["kind"] == "volume":
                self.processed.append(h["volume"])

    @property
    def clean(self) -> set[int]:
        """Volumes whose two recorded halves belong to the same triggers."""
        a, b = self.rf["A"], self.rf["B"]
        return {v for v in a if v in b and a[v] == b[v]}

    def codes(self, node: str | None = None) -> list[str]:
        return [e["code"] for e in self.events if node is None or e["node"] == node]

    def summary(self) -> str:
        return next((e["message"] for e in self.events if e["code"] == EventCode.SYNC_SUMMARY), "")


def check_common(o: Outcome) -> None:
    assert set(o.processed) <= o.clean, "a volume was assembled from halves of different events"
    counters = o.status.get("processing", {})
    assert counters.get("assembled", 0) == len(o.clean)


def test_a_clean_usb_session_assembles_every_volume(tmp_path, env):
    code, err, out = acquire(tmp_path, env, "")
    assert code == 0, err
    o = Outcome(out)
    check_common(o)
    assert o.clean == ALL and set(o.rf["A"]) == set(o.rf["B"]) == ALL
    assert all(c not in o.codes() for c in (EventCode.BLOCK_MISSING, EventCode.INCOMPLETE, EventCode.MISSED_TRIGGER))
    link = o.status["driver-A"]
    assert link["link_short_transfers"] >= VOLUMES  # the USB path really ran: a short transfer per block at least


def test_dropped_blocks_are_counted_per_unit_and_their_volumes_dropped(tmp_path, env):
    code, err, out = acquire(tmp_path, env, 'drop = [["A", 2], ["B", 4]]')
    assert code == 0, err
    o = Outcome(out)
    check_common(o)
    assert set(o.rf["A"]) == ALL - {2} and set(o.rf["B"]) == ALL - {4}
    assert o.clean == ALL - {2, 4}
    assert o.status["driver-A"]["missing_blocks"] == 1 and o.status["driver-B"]["missing_blocks"] == 1
    assert o.status["processing"][EventCode.INCOMPLETE] == 2
    assert "incomplete 2: volumes [2, 4]" in o.summary()


def test_a_corrupt_payload_is_caught_by_the_crc_and_never_recorded(tmp_path, env):
    code, err, out = acquire(tmp_path, env, 'corrupt = [["B", 3]]')
    assert code == 0, err
    o = Outcome(out)
    check_common(o)
    assert set(o.rf["B"]) == ALL - {3} and o.clean == ALL - {3}
    assert o.status["driver-B"]["corrupt_blocks"] == 1
    assert EventCode.BLOCK_CORRUPT in o.codes("driver-B")


def test_a_slave_missing_a_trigger_in_a_burst_marks_every_volume_it_cost(tmp_path, env):
    missed = 7  # volume 1, transmit 2: from there on the slave fires one event late
    code, err, out = acquire(tmp_path, env, f"slave_missed_triggers = [{missed}]")  # quick.toml's 0.49 GB/s per unit: a burst
    assert code == 0, err
    o = Outcome(out)
    check_common(o)
    first_bad = missed // N_TX
    assert o.clean == set(range(first_bad))
    # a burst is not realigned: the slave's volumes 1..4 come from later events; volume 5 would need a 31st trigger
    assert set(o.rf["B"]) == ALL - {VOLUMES - 1}
    assert EventCode.TRIGGER_REALIGNED not in o.codes()
    # the slave's own download says so, without the processing node
    assert o.codes("driver-B").count(EventCode.MISSED_TRIGGER) == 1
    b = o.status["driver-B"]
    assert b["misaligned_blocks"] == VOLUMES - 1 - first_bad and b["burst_volumes_lost"] == VOLUMES - first_bad
    summary = next(e for e in o.events if e["code"] == EventCode.BURST_VOLUMES_LOST)
    assert summary["node"] == "driver-B" and summary["level"] == Level.WARNING
    assert f"{VOLUMES - first_bad} of {VOLUMES} volumes lost to 1 missed trigger" in summary["message"]
    assert f"misaligned {list(range(first_bad, VOLUMES - 1))}" in summary["message"] and "never acquired [5]" in summary["message"]
    assert o.status["processing"][EventCode.MISSED_TRIGGER] == VOLUMES - 1 - first_bad
    assert f"missed_trigger {VOLUMES - 1 - first_bad}: volumes {list(range(first_bad, VOLUMES - 1))}" in o.summary()


# quick.toml's 0.49 GB/s per unit, streamed over a 1 GB/s link
STREAM = '\n[link]\nmode = "stream"\nbandwidth_bytes_s = 1.0e9\n'


@pytest.mark.parametrize("backend", ["usb", "sim"])
def test_a_slave_missing_a_trigger_in_a_stream_is_realigned_and_costs_at_most_3_volumes(tmp_path, env, backend):
    # In real time, 4 volumes/s: the hold lands within the volume after the slave's report.
    # (In fast pacing the master races ahead by as many volumes as the round trip lasts.)
    volumes = 12
    code, err, out = acquire(tmp_path, env, "slave_missed_triggers = [7]", backend=backend, volumes=volumes, extra=STREAM, realtime_prf_hz=20.0)
    assert code == 0, err
    o = Outcome(out)
    check_common(o)
    every = set(range(volumes))
    assert set(o.rf["A"]) == every
    lost = every - o.clean
    assert 1 in lost and len(lost) <= 3, sorted(lost)
    # lost from the missed trigger's volume up to where the master held; clean from there to the end
    assert lost == set(range(1, max(lost) + 1))
    assert o.status["processing"]["assembled"] == volumes - len(lost)
    realigned = [e for e in o.events if e["code"] == EventCode.TRIGGER_REALIGNED]
    assert len(realigned) == 1 and realigned[0]["node"] == "acquire" and realigned[0]["level"] == Level.WARNING
    assert f"the gap cost {len(lost)} volume(s): {sorted(lost)}" in realigned[0]["message"]
    assert o.status["driver-B"]["rearms"] == 1 and o.status["driver-B"]["missed_triggers"] == 1
    assert EventCode.BLOCKS_LOST not in o.codes("driver-B")  # the volumes the re-arm skipped are named by the realignment


def test_a_block_late_by_several_volumes_still_pairs(tmp_path, env):
    code, err, out = acquire(tmp_path, env, 'late = [["B", 1, 3]]')
    assert code == 0, err
    o = Outcome(out)
    check_common(o)
    assert o.clean == ALL
    assert o.status["driver-B"]["late_blocks"] == 1 and o.status["driver-B"]["missing_blocks"] == 0
    assert {EventCode.BLOCK_MISSING, EventCode.BLOCK_LATE} <= set(o.codes("driver-B"))


def test_a_stalled_endpoint_is_cleared_and_nothing_is_lost(tmp_path, env):
    code, err, out = acquire(tmp_path, env, 'stall = [["A", 3]]')
    assert code == 0, err
    o = Outcome(out)
    check_common(o)
    assert o.clean == ALL
    assert o.status["driver-A"]["link_stalls"] == 1


def test_an_unplugged_unit_replugged_in_time_loses_nothing(tmp_path, env):
    code, err, out = acquire(tmp_path, env, 'replug = [["B", 2, 1.0]]')
    assert code == 0, err
    o = Outcome(out)
    check_common(o)
    assert o.clean == ALL
    assert o.status["driver-B"]["link_reconnects"] == 1


def test_a_unit_unplugged_for_good_ends_the_session_with_exit_1(tmp_path, env):
    code, err, out = acquire(tmp_path, env, 'disconnect = [["B", 3]]')
    assert code == 1
    assert EventCode.UNIT_LOST in err and "not back within" in err
    o = Outcome(out)
    check_common(o)
    assert set(o.rf["B"]) == {0, 1, 2}
    assert EventCode.UNIT_LOST in o.codes("driver-B")


def test_an_overheating_unit_is_stopped_and_the_session_ends_with_exit_1(tmp_path, env):
    code, err, out = acquire(tmp_path, env, 'overheat = [["A", 2]]')
    assert code == 1
    assert "over-temperature" in err
    o = Outcome(out)
    check_common(o)
    assert set(o.rf["A"]) == {0, 1}
    assert EventCode.UNIT_FAULT in o.codes("driver-A")


def test_clock_drift_beyond_tolerance_is_reported_and_volumes_still_pair(tmp_path, env):
    code, err, out = acquire(tmp_path, env, "drift_ppm = {B = 80.0}")
    assert code == 0, err
    o = Outcome(out)
    check_common(o)
    assert o.clean == ALL
    assert o.status["processing"][EventCode.CLOCK_DRIFT] == 1
    drift = next(e for e in o.events if e["code"] == EventCode.CLOCK_DRIFT)
    assert "unit B" in drift["message"]
