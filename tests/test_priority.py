"""The best-effort nodes' CPU priority (acquisition/runtime/priority.py), read back from the kernel."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="per-thread nice is Linux's")

REPO = Path(__file__).resolve().parents[1]

# A compute thread lowers itself, then runs a parallel numba kernel: the workers numba
# starts from it must inherit its nice, the main (receiving) thread must keep its own.
PROBE = """
import os, threading
import numba as nb, numpy as np
from acquisition.runtime.priority import COMPUTE_THREAD_NICE, lower_this_thread

@nb.njit(parallel=True)
def work(a):
    s = 0.0
    for i in nb.prange(a.size):
        s += a[i]
    return s

def nice_of(tid):
    stat = open(f"/proc/self/task/{tid}/stat").read()
    return int(stat.rsplit(")", 1)[1].split()[16])  # field 19 of stat

def compute():
    lower_this_thread()
    work(np.ones(1_000_000))
    print("compute", nice_of(threading.get_native_id()))

base = nice_of(threading.get_native_id())
t = threading.Thread(target=compute)
t.start(); t.join()
def nice_if_alive(tid):
    try:
        return nice_of(tid)
    except FileNotFoundError:  # a thread that ended after the listing (the joined compute thread)
        return None

others = sorted(n for tid in os.listdir("/proc/self/task") if int(tid) != threading.get_native_id() and (n := nice_if_alive(int(tid))) is not None)
print("main", nice_of(threading.get_native_id()), "base", base, "step", COMPUTE_THREAD_NICE, "threads", nb.get_num_threads())
print("others", *others)
"""


def test_a_lowered_compute_thread_and_numbas_workers_run_below_the_receiving_thread():
    p = subprocess.run([sys.executable, "-c", PROBE], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    lines = dict(line.split(" ", 1) for line in p.stdout.splitlines())
    main = lines["main"].split()
    base, step, threads = int(main[2]), int(main[4]), int(main[6])
    assert int(main[0]) == base  # the receiving thread is untouched
    lowered = min(19, base + step)
    assert int(lines["compute"]) == lowered
    others = [int(v) for v in lines["others"].split()]
    # numba's workers (threads - 1 of them beside the caller) carry the compute thread's nice
    assert sum(v == lowered for v in others) >= threads - 1, others
