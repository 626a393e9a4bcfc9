"""A session across four "hosts": network namespaces made by the test (issue 7).

Each unit's driver, the processing node and the recorder run in their own namespace,
joined by veth links on a bridge, on addresses the test owns (10.77.0.0/24); each node
is given its endpoints on the command line, as on separate machines. (The two simulated
units share their trigger line through a file: namespaces separate networks, not disks,
as the sync cable joins two real units.) Skipped where namespaces cannot be made.
"""

from __future__ import annotations

import subprocess
import sys
import uuid

import pytest

from acquisition.config import load_config
from acquisition.runtime.signals import FINISH
from recordings import frame, topics
from recordings.mcap_io import inspect, iter_frames
from tests.nodes import SessionWatch, session_config, ulaop

HOSTS = {"recorder": 11, "processing": 12, "driver-A": 13, "driver-B": 14}
PORT = 17447  # on each namespace's own address: the hosts are the test's, not the loopback hub's


def _ip(*args: str, ns: str | None = None) -> None:
    cmd = ["ip", *args] if ns is None else ["ip", "netns", "exec", ns, "ip", *args]
    subprocess.run(cmd, check=True, capture_output=True, text=True)


@pytest.fixture
def lab():
    """{host: (namespace, address)} on a fresh bridge; torn down after."""
    tag = uuid.uuid4().hex[:6]
    bridge = f"ulb{tag}"
    made: list[str] = []
    try:
        _ip("link", "add", bridge, "type", "bridge")
    except (OSError, subprocess.CalledProcessError) as exc:
        pytest.skip(f"cannot make network namespaces here ({getattr(exc, 'stderr', exc)!s:.80})")
    try:
        _ip("link", "set", bridge, "up")
        _ip("addr", "add", "10.77.0.1/24", "dev", bridge)  # the test's own seat on the lab network
        hosts = {}
        for k, (name, octet) in enumerate(HOSTS.items()):
            ns, veth = f"ulaop-{tag}-{k}", f"ul{tag}{k}"
            _ip("netns", "add", ns)
            made.append(ns)
            _ip("link", "add", veth, "type", "veth", "peer", "name", f"{veth}p")
            _ip("link", "set", veth, "master", bridge)
            _ip("link", "set", veth, "up")
            _ip("link", "set", f"{veth}p", "netns", ns)
            _ip("addr", "add", f"10.77.0.{octet}/24", "dev", f"{veth}p", ns=ns)
            _ip("link", "set", f"{veth}p", "up", ns=ns)
            _ip("link", "set", "lo", "up", ns=ns)
            hosts[name] = (ns, f"10.77.0.{octet}")
        yield hosts
    finally:
        for ns in made:
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)
        subprocess.run(["ip", "link", "del", bridge], capture_output=True)


def test_drivers_processing_and_recorder_on_four_hosts(tmp_path, lab, env, session):
    cfg_path = session_config(tmp_path, session)
    cfg = load_config(cfg_path)
    out = tmp_path / "multihost.mcap"
    ep = {name: f"tcp/{addr}:{PORT}" for name, (_, addr) in lab.items()}
    sync = tmp_path / "trigger.sync"

    def node(host: str, *args: str):
        connect = [] if host == "recorder" else ["--connect", ep["recorder"]]
        return ulaop(*args, "--listen", ep[host], *connect, env=env, prefix=("ip", "netns", "exec", lab[host][0]))

    subprocess.run([sys.executable, "-m", "acquisition.cli", "simulate", str(cfg_path), "--out", str(tmp_path / "warm")], env=env, check=True, capture_output=True)  # render once, outside
    recorder = node("recorder", "record", "--session", cfg.name, "--out", str(out))
    processing = node("processing", "process", "--config", str(cfg_path))
    # as acquire does: the drivers start once the consumers are up (their liveliness tokens)
    with SessionWatch(ep["recorder"], cfg.name, listen="tcp/10.77.0.1:0") as watch:
        watch.wait_alive({"recorder", "processing"})
    drivers = [node(f"driver-{u}", "driver", str(cfg_path), "--unit", u, "--sync", str(sync)) for u in ("B", "A")]  # the slave first
    try:
        for d in drivers:
            _, err = d.communicate(timeout=180)
            assert d.returncode == 0, err
        processing.send_signal(FINISH)
        p_out, p_err = processing.communicate(timeout=180)
        assert processing.returncode == 0, p_err
        recorder.send_signal(FINISH)
        _, r_err = recorder.communicate(timeout=120)
        assert recorder.returncode == 0, r_err
    finally:
        for p in (recorder, processing, *drivers):
            if p.poll() is None:
                p.kill()
    info = inspect(out)
    assert not info.cut and info.lost == 0
    for u in ("A", "B"):
        assert info.topics[topics.rf(cfg.name, u)].messages == cfg.volumes
    status = [frame.decode(m.data).header for m in iter_frames(out) if m.topic == topics.status(cfg.name, "processing")]
    assert status[-1]["counters"].get("assembled") == cfg.volumes, (status[-1], p_out, p_err)  # the halves met on the processing host
    assert f"of {cfg.volumes} volumes processed" in p_out
