"""A child node's tie to the orchestrator that started it.

``ulaop acquire`` starts every node with ``ULAOP_PARENT_PID`` in its environment. Such a
node ends when the orchestrator is gone, however it went (SIGKILL included): on Linux the
kernel sends it SIGTERM at once (``PR_SET_PDEATHSIG``), elsewhere a watchdog sees its
parent change; either way its stop is set, so it closes what it holds, and if it has not
ended ``GRACE_S`` later (stuck in a send to a peer that is gone too) it exits.
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys
import threading
import time

PARENT_ENV = "ULAOP_PARENT_PID"
GRACE_S = 30.0
POLL_S = 0.2
_PR_SET_PDEATHSIG = 1


def child_env(env: dict | None = None) -> dict:
    """The environment for a child node of this process."""
    return {**(os.environ if env is None else env), PARENT_ENV: str(os.getpid())}


def tie_to_parent(stop: threading.Event) -> None:
    """If this process is a child node (``ULAOP_PARENT_PID`` set), end it with its parent."""
    value = os.environ.get(PARENT_ENV)
    if not value or not value.isdigit():
        return
    parent = int(value)
    if sys.platform.startswith("linux"):
        try:
            ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
        except (OSError, AttributeError):
            pass  # the watchdog below still ends the node
    threading.Thread(target=_watch, args=(parent, stop), name="parent-watch", daemon=True).start()


def _watch(parent: int, stop: threading.Event) -> None:
    while os.getppid() == parent:  # re-parented once the parent has died
        time.sleep(POLL_S)
    print(f"warning: the orchestrator (pid {parent}) is gone; stopping", file=sys.stderr, flush=True)
    stop.set()
    time.sleep(GRACE_S)
    os._exit(1)
