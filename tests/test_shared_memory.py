"""Large payloads through the publisher's own shared-memory pool (SPEC section 9.4): a
consumer stopped while it holds samples reads them as they were sent, afterwards."""

from __future__ import annotations

import os
import signal
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import zenoh

from acquisition.runtime import network
from acquisition.runtime.network import SharedMemory, open_session
from recordings import topics
from tests.nodes import free_endpoint

REPO = Path(__file__).resolve().parents[1]
FRAME = 200_000
FRAMES = 250

# A slow consumer: samples wait in a zenoh FIFO (held in shared memory) while it sleeps.
CONSUMER = """
import struct, sys, time, zenoh
from acquisition.runtime.network import open_session
with open_session(connect=[sys.argv[1]]) as z:
    sub = z.declare_subscriber("t/large", zenoh.handlers.FifoChannel(64))
    print("ready", flush=True)
    got = []
    while len(got) < int(sys.argv[2]):
        b = sub.recv().payload.to_bytes()
        v = struct.unpack_from("<q", b)[0]
        got.append(v if b == struct.pack("<q", v) * (len(b) // 8) else -1)  # -1: torn
        time.sleep(0.03)
    print(" ".join(map(str, got)), flush=True)
"""


def test_small_payloads_stay_bytes_and_large_ones_go_through_the_pool_unchanged():
    pool = SharedMemory()
    small, large = b"x" * 100, bytes(range(256)) * 1000
    assert pool.payload(small) is small
    z = pool.payload(large)
    assert isinstance(z, zenoh.ZBytes) and z.as_shm() is not None and z.to_bytes() == large


def test_no_pool_where_shared_memory_is_short_or_cannot_be_made_and_the_node_is_told(monkeypatch):
    class Tiny:
        f_bavail, f_frsize = 100, 4096  # 400 KB free: a quarter is under 4 frames

    large, told = bytes(200_000), []
    with monkeypatch.context() as m:
        m.setattr(network.os, "statvfs", lambda path: Tiny)
        pool = SharedMemory(on_unavailable=told.append)
        assert pool.payload(large) is large and pool.payload(large) is large
    assert len(told) == 1 and "room for less than 4 frames" in told[0]

    def refused(size):  # e.g. a file-size limit (RLIMIT_FSIZE) below the segment's size
        raise zenoh.ZError("Unable to create POSIX shm segment: OS error 27")

    monkeypatch.setattr(network.zenoh.shm.ShmProvider, "default_backend", refused)
    told.clear()
    pool = SharedMemory(on_unavailable=told.append)
    assert pool.payload(large) is large and pool.payload(large) is large
    assert len(told) == 1 and "OS error 27" in told[0]


def test_a_stopped_consumer_reads_every_frame_as_it_was_sent():
    ep = free_endpoint()
    with open_session([ep]) as z:
        pub = z.declare_publisher("t/large", congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE)
        consumer = subprocess.Popen([sys.executable, "-c", CONSUMER, ep, str(FRAMES)], stdout=subprocess.PIPE, text=True, env={**os.environ, "PYTHONPATH": str(REPO)})
        try:
            assert consumer.stdout.readline().strip() == "ready"
            deadline = time.monotonic() + 30
            while not pub.matching_status.matching:
                assert time.monotonic() < deadline, "the consumer's subscription never arrived"
                time.sleep(0.01)
            pool = SharedMemory()
            for i in range(FRAMES):
                pub.put(pool.payload(struct.pack("<q", i) * (FRAME // 8)))
                if i == 80:  # its FIFO holds a backlog now: hang it (over zenoh's 100 ms watchdog) while we go on
                    consumer.send_signal(signal.SIGSTOP)
                    threading.Timer(2.5, consumer.send_signal, (signal.SIGCONT,)).start()
                time.sleep(0.02)
            out, _ = consumer.communicate(timeout=60)
        finally:
            consumer.kill()
    assert [int(v) for v in out.split()] == list(range(FRAMES))


def test_a_stopped_publisher_still_waits_for_its_consumers_to_hold_what_it_sent(monkeypatch, session):
    """A driver stopped by acquire (or whose unit faulted) must not leave while its last
    frames sit unread in its pool; but it leaves STOPPED_GRACE_S after the stop at most."""
    from acquisition.runtime import node as node_module
    from acquisition.runtime.node import Node

    monkeypatch.setattr(node_module, "STOPPED_GRACE_S", 2.0)
    ep = free_endpoint()
    key = topics.rf(session, "A")
    with open_session([ep]) as zp, open_session(connect=[ep]) as zc:
        publisher, recorder = Node(zp, session, "driver-A", "run-1"), Node(zc, session, "recorder", "run-1")
        stop = threading.Event()
        stop.set()  # the stop came before the wait

        def hold_later() -> None:
            time.sleep(0.8)
            recorder.counters.held_seq[key] = 0
            recorder.publish_status(force=True)

        holder = threading.Thread(target=hold_later)
        holder.start()
        t0 = time.monotonic()
        publisher.wait_delivered({key: 0}, stop, linger_s=0.5, timeout_s=60.0)
        assert 0.8 <= time.monotonic() - t0 < 2.0  # until the recorder held it
        holder.join()
        t0 = time.monotonic()
        publisher.wait_delivered({key: 1}, stop, linger_s=0.5, timeout_s=60.0)  # never held
        assert 2.0 <= time.monotonic() - t0 < 5.0  # the grace, not the 60 s timeout
        publisher.close()
        recorder.close()
