"""How a process of the session stops (SPEC section 8.3).

SIGINT (Ctrl-C), SIGTERM (a service manager, ``timeout``, a container's stop) and SIGHUP
(the terminal gone) all interrupt: the process stops its unit, closes what it writes,
publishes an ``interrupted`` event naming the signal, prints one line and exits
128 + the signal's number. SIGUSR1 is the orchestrator's finish: ``ulaop acquire`` ends its
nodes with it when the session is over (or failed), and a node so ended exits as if its
work were done, with no event of its own (the orchestrator's say what happened).

Two ways to be told, one per kind of process:

- a node (:func:`until_signalled`): a :class:`Stop` event that its loops wait on;
- the orchestrator and the offline verbs (:func:`interrupt_on_signals`): the main thread
  is interrupted with :class:`Signalled`, a ``KeyboardInterrupt``, wherever it is.
"""

from __future__ import annotations

import signal
import socket
import threading
from collections.abc import Iterator
from contextlib import contextmanager

from acquisition.runtime.errors import Interrupted

INTERRUPTING = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
FINISH = signal.SIGUSR1
_WAKEUP_SOCKETS: list = []  # see until_signalled


class Stop(threading.Event):
    """Set when the process is to stop. ``signal``: the interrupting signal that set it;
    None for the orchestrator's finish (or a stop the process decided itself)."""

    def __init__(self) -> None:
        super().__init__()
        self.signal: signal.Signals | None = None

    def raise_if_interrupted(self, what: str) -> None:
        """End the verb with :class:`Interrupted` (``what``: how it ended) if a signal set this."""
        if self.signal is not None:
            raise Interrupted(f"{what}: interrupted by {self.signal.name}", self.signal)


class Signalled(KeyboardInterrupt):
    """The main thread interrupted by ``signal`` (SIGINT, SIGTERM or SIGHUP)."""

    def __init__(self, signum: int) -> None:
        self.signal = signal.Signals(signum)
        super().__init__(f"interrupted by {self.signal.name}")


def until_signalled() -> Stop:
    """A :class:`Stop` set by a signal: nodes stop cleanly instead of dying mid-write.

    The event is set by a thread that the signal wakes (through ``signal.set_wakeup_fd``,
    which writes the signal's number), not by the handler: a handler runs between two
    bytecodes of the main thread, and ``Event.set`` there deadlocks when the main thread
    was inside ``stop.wait`` holding the event's lock (seen: a driver that never ended
    after its orchestrator died). The first signal counts; later ones are ignored."""
    from acquisition.runtime.parent_watch import tie_to_parent

    stop = Stop()
    woken, wakeup = socket.socketpair()
    wakeup.setblocking(False)
    signal.set_wakeup_fd(wakeup.fileno(), warn_on_full_buffer=False)
    for sig in (*INTERRUPTING, FINISH):
        signal.signal(sig, lambda *_: None)  # the wakeup byte does the work (and overrides an inherited SIG_IGN)

    def on_signal() -> None:
        while byte := woken.recv(1):  # empty once the process closes the socket
            signum = byte[0]
            if not stop.is_set() and (signum == FINISH or signum in INTERRUPTING):
                stop.signal = None if signum == FINISH else signal.Signals(signum)
                stop.set()

    threading.Thread(target=on_signal, name="signals", daemon=True).start()
    _WAKEUP_SOCKETS[:] = [woken, wakeup]  # the process's wakeup fd: kept open while it runs
    tie_to_parent(stop)  # a node started by acquire ends with it
    return stop


def interrupt_on_signals() -> None:
    """Interrupt the main thread with :class:`Signalled` at the first SIGINT, SIGTERM or
    SIGHUP; later ones are ignored, so the clean-up they started (a session's nodes
    stopped in order, each with its own deadline) is not cut short."""

    def handler(signum, _frame) -> None:
        for sig in INTERRUPTING:
            signal.signal(sig, signal.SIG_IGN)
        raise Signalled(signum)

    for sig in INTERRUPTING:
        signal.signal(sig, handler)


@contextmanager
def signals_deferred() -> Iterator[None]:
    """Hold off :func:`interrupt_on_signals`'s interruption over a clean-up that must run
    whole; one that came meanwhile is raised at the end, unless an earlier one (whose
    clean-up this is) had already turned them off. Only the main thread has handlers."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    came: list[int] = []
    before = {sig: signal.signal(sig, lambda signum, _frame: came.append(signum)) for sig in INTERRUPTING}
    try:
        yield
    finally:
        for sig, handler in before.items():
            signal.signal(sig, handler)
    if came and callable(before[signal.Signals(came[0])]):
        raise Signalled(came[0])
