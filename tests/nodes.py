"""Starting ``ulaop`` nodes from tests so that they cannot interfere or hang.

Every test that starts nodes gives each its own loopback endpoint (:func:`free_endpoint`;
never the default hub ``tcp/127.0.0.1:7447``, which every node on the host would join)
and its own session name (the ``session`` fixture of ``tests/conftest.py``, from the
test's node id), so that two tests, or a test and a session left over by another, never
see each other's frames. It waits on what it can observe (a node's liveliness token or
status, a line it prints, a file's growth: :func:`wait_until`), never for a fixed time.
And it reads a child's output while the child runs (:class:`Node`): a pipe that nobody
reads fills at 64 KiB and blocks the child, and with it a test that only ``wait()``s.
"""

from __future__ import annotations

import hashlib
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

from acquisition.config import builtin_config_path
from acquisition.runtime.network import open_session
from acquisition.runtime.node import live_nodes
from acquisition.runtime.signals import FINISH
from acquisition.runtime.status import Counters
from recordings import frame, topics

REPO = Path(__file__).resolve().parents[1]
C = TypeVar("C", bound=Counters)
STOP_TIMEOUT_S = 60.0  # a stopped node closes its file and leaves within this


def free_endpoint() -> str:
    """A loopback TCP endpoint on a port nobody listens on now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def session_name(node_id: str) -> str:
    """A zenoh-legal session name (letters, digits, ``_``, ``-``; at most 64) for a test:
    its function's name, and a hash of its whole node id and of this run, so that
    parametrized cases, and a repeated run beside a leftover one, differ."""
    slug = re.sub(r"[^A-Za-z0-9_-]+", "-", node_id.rsplit("::", 1)[-1]).strip("-")[:40] or "test"
    tag = hashlib.sha1(f"{node_id} {os.getpid()} {time.time_ns()}".encode()).hexdigest()[:8]
    return f"{slug}-{tag}"


def session_config(directory: Path, session: str, base: str = "quick", *, edits: dict[str, str] | None = None, extra: str = "", filename: str | None = None) -> Path:
    """A copy of the shipped config ``base`` (``acquisition/configs/<base>.toml``) named
    ``session``, with each ``old -> new`` of ``edits`` applied (each must occur) and
    ``extra`` appended (e.g. a ``[network]`` table); written into ``directory``."""
    text = builtin_config_path(base).read_text()
    text, n = re.subn(r'(?m)^name = ".*"$', f'name = "{session}"', text, count=1)
    assert n == 1, f"{base}.toml: no session name to replace"
    for old, new in (edits or {}).items():
        assert old in text, f"{base}.toml: {old!r} not found to edit"
        text = text.replace(old, new)
    path = directory / (filename or f"{base}-{session}.toml")
    path.write_text(text + extra)
    return path


def slow_config(directory: Path, session: str, prf_hz: float = 20.0, volumes: int = 12, processing: bool = True) -> Path:
    """quick.toml at a low PRF in real time: a session that lasts seconds, to act in
    (without a processing node where ``processing`` is false: one that is not under test
    only takes CPU from the nodes that are)."""
    edits = {"prf_hz = 3000.0": f"prf_hz = {prf_hz}", 'pacing = "fast"': 'pacing = "realtime"', "volumes = 6": f"volumes = {volumes}"}
    if not processing:
        edits["[processing]\n"] = "[processing]\nenabled = false\n"
    return session_config(directory, session, edits=edits, filename="slow.toml")


def wait_until(condition: Callable[[], object], timeout_s: float, what: str, interval_s: float = 0.05):
    """Poll ``condition`` until it is true; return its value. Fails naming ``what``."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() >= deadline:
            raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}")
        time.sleep(interval_s)


class Node:
    """A child process whose stdout and stderr are read by threads as it runs.

    ``wait`` is therefore safe however much it prints; :attr:`stdout` and :attr:`stderr`
    hold the text so far (all of it once the process and its children have exited).
    """

    def __init__(self, argv: list[str], env: dict | None = None, cwd: Path = REPO):
        self.argv = argv
        self.proc = subprocess.Popen(argv, cwd=cwd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, bufsize=1)
        self._text = {"stdout": [], "stderr": []}
        self._cv = threading.Condition()
        self._readers = [threading.Thread(target=self._drain, args=(name,), daemon=True) for name in self._text]
        for r in self._readers:
            r.start()

    def _drain(self, name: str) -> None:
        for line in getattr(self.proc, name):
            with self._cv:
                self._text[name].append(line)
                self._cv.notify_all()
        with self._cv:
            self._cv.notify_all()

    @property
    def stdout(self) -> str:
        with self._cv:
            return "".join(self._text["stdout"])

    @property
    def stderr(self) -> str:
        with self._cv:
            return "".join(self._text["stderr"])

    @property
    def pid(self) -> int:
        return self.proc.pid

    @property
    def returncode(self) -> int | None:
        return self.proc.returncode

    def poll(self) -> int | None:
        return self.proc.poll()

    def send_signal(self, sig: int) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()

    def wait(self, timeout: float | None = None) -> int:
        """The exit code; its output is then read to the end (children that outlive it
        and hold its pipes are given a few seconds)."""
        code = self.proc.wait(timeout)
        for r in self._readers:
            r.join(timeout=5.0)
        return code

    def communicate(self, timeout: float | None = None) -> tuple[str, str]:
        self.wait(timeout)
        return self.stdout, self.stderr

    def stop(self, timeout: float = STOP_TIMEOUT_S) -> int:
        """The orchestrator's finish (a node closes its file and leaves, exit 0), then wait."""
        self.send_signal(FINISH)
        return self.wait(timeout)

    def interrupt(self, sig: int = signal.SIGINT, timeout: float = STOP_TIMEOUT_S) -> int:
        """A stopping signal, as an operator or a service manager sends it, then wait."""
        self.send_signal(sig)
        return self.wait(timeout)

    def wait_for_line(self, pattern: str, timeout_s: float, stream: str = "stdout") -> re.Match:
        """The first match of ``pattern`` in a line the node printed, waiting for it.
        Fails when the node exits without printing one."""
        regex = re.compile(pattern)
        deadline = time.monotonic() + timeout_s
        seen = 0
        with self._cv:
            while True:
                lines = self._text[stream]
                for line in lines[seen:]:
                    m = regex.search(line)
                    if m:
                        return m
                seen = len(lines)
                finished = self.proc.poll() is not None and not any(r.is_alive() for r in self._readers)
                left = deadline - time.monotonic()
                if finished or left <= 0:
                    why = f"exited with code {self.proc.returncode}" if finished else f"timed out after {timeout_s:g} s"
                    raise AssertionError(f"{' '.join(self.argv[-8:])}: {why} waiting for a line matching {pattern!r}; stderr: {''.join(self._text['stderr'])[-2000:]}")
                self._cv.wait(min(left, 0.2))

    def __repr__(self) -> str:
        return f"Node(pid={self.proc.pid}, {' '.join(self.argv[2:6])}...)"


_started: list[Node] = []


def ulaop(*args: str, env: dict | None = None, prefix: tuple[str, ...] = ()) -> Node:
    """``python -m acquisition.cli ARGS`` (after ``prefix``, e.g. ``ip netns exec NS``) as
    a :class:`Node`; one still running when its test ends is stopped by ``conftest.py``."""
    node = Node([*prefix, sys.executable, "-m", "acquisition.cli", *args], env)
    _started.append(node)
    return node


def reap_nodes() -> None:
    """Stop what a test left running: SIGINT first (a recorder then closes its file and an
    acquire stops its own children), SIGKILL if that does not end it."""
    while _started:
        node = _started.pop()
        if node.poll() is None:
            try:
                node.interrupt(signal.SIGINT, timeout=30.0)
            except subprocess.TimeoutExpired:
                node.kill()
                node.wait(timeout=10.0)


class SessionWatch:
    """A peer connected to ``endpoint`` (listening on ``listen``, default an ephemeral
    loopback port) that follows a session's status frames and the liveliness tokens of
    its nodes, for tests to wait on: ``with SessionWatch(ep, s) as w: ...``."""

    def __init__(self, endpoint: str, session: str, listen: str | None = None):
        self.session = session
        self.status: dict[str, dict] = {}  # node -> last status header
        self.z = open_session([listen] if listen else (), [endpoint])
        self._subs = [self.z.declare_subscriber(topics.status(session, "*"), self._on_status)]

    def _on_status(self, sample) -> None:
        try:
            h = frame.decode(sample.payload.to_bytes()).header
        except frame.FrameError:
            return
        self.status[h["node"]] = h

    def counters(self, node: str, kind: type[C]) -> C:
        """``node``'s counters by its last status (``kind``'s defaults before the first)."""
        return kind.parse(self.status.get(node, {}).get("counters"))

    def alive(self) -> set[str]:
        """The nodes of the session whose liveliness token is up now."""
        return {name for name, _ in live_nodes(self.z, self.session)}

    def wait_alive(self, nodes: set[str], timeout_s: float = 60.0) -> None:
        wait_until(lambda: nodes <= self.alive(), timeout_s, f"{sorted(nodes)} of session {self.session!r} to be up")

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        self.z.close()

    def __enter__(self) -> SessionWatch:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
