"""Free space where a recording lands: checked before a session, watched during it.

A session's recording is written at the units' data rate (GB/s for the paper's setup), so
a disk that fills mid-session is an ordinary event, not an accident. Before a session
:func:`check_fits` refuses one whose expected size does not fit; during it a
:class:`DiskWatch` fed by the recorder says when less than ``low_s`` of data still fits
(warn the operator) and when only the reserve needed to close the file validly is left
(end the recording cleanly, summary and index written, rather than cut by ENOSPC).
"""

from __future__ import annotations

import shutil
from collections import deque
from collections.abc import Callable
from enum import StrEnum
from pathlib import Path

MiB = 2**20

LOW_S = 30.0  # warn when less than this much of the session's data still fits
REARM_FACTOR = 1.2  # the warning re-arms once 20% more than the low mark is free again
RESERVE_MIN_BYTES = 64 * MiB  # the MCAP summary and index of a long session, with room
RESERVE_CHUNKS = 2  # the chunk in progress, and the one being compressed behind it
RESERVE_S = 2.0  # data still queued in the recorder and the page cache when it stops
CHUNK_BYTES = 4 * MiB  # FrameWriter's default chunk size
POLL_S = 0.25  # statvfs at most this often; in between, free space is what was read less what was written
RATE_WINDOW_S = 5.0  # the write rate is measured over this much of the recent past


class DiskSpaceError(ValueError):
    """A recording that cannot fit where it is to be written (exit 2: choose another place)."""


def free_bytes(path: str | Path) -> int:
    """Bytes available to this user on the file system that holds ``path``.

    ``path`` may be an output file (or directory) that does not exist yet: the nearest
    existing parent directory is asked.
    """
    p = Path(path).absolute()
    while not p.exists() and p != p.parent:
        p = p.parent
    return shutil.disk_usage(p).free


def format_bytes(n: float) -> str:
    """``n`` bytes in decimal units, 3 significant figures: ``'1.18 GB'``."""
    for factor, unit in ((1e12, "TB"), (1e9, "GB"), (1e6, "MB"), (1e3, "kB")):
        if abs(n) >= factor:
            return f"{n / factor:.3g} {unit}"
    return f"{n:.0f} B"


def check_fits(path: str | Path, expected_bytes: float, *, reserve_bytes: int = RESERVE_MIN_BYTES, free_space: Callable[[Path], int] = free_bytes) -> int:
    """Refuse a recording of ``expected_bytes`` at ``path`` that does not fit.

    Parameters
    ----------
    path : the recording file (or its directory); it need not exist yet.
    expected_bytes : the session's expected recording size, bytes
        (``acquisition.config.expected_recording_bytes``).
    reserve_bytes : held back on top of it: a :class:`DiskWatch` ends the recording when
        only its reserve is left, so a session needing more would be cut short.
    free_space : reads the free bytes at a path (default :func:`free_bytes`; tests pass a fake).

    Returns
    -------
    int : the free bytes at ``path``.

    Raises
    ------
    DiskSpaceError : naming ``path``, the expected size and the free space.
    """
    free = free_space(Path(path))
    if expected_bytes + reserve_bytes > free:
        raise DiskSpaceError(
            f"{path}: the session needs {format_bytes(expected_bytes)} (+ {format_bytes(reserve_bytes)} to close the file) "
            f"but only {format_bytes(free)} are free there; choose another --out, free space, or record fewer volumes"
        )
    return free


class DiskSignal(StrEnum):
    LOW = "low"  # less than low_s of data fits: warn (``disk_low``)
    STOP = "stop"  # only the reserve is left: end the recording now, it still closes validly


class DiskWatch:
    """Watches the free space under a recording as it grows.

    The recorder calls :meth:`update` after each write with the bytes it has written so
    far and a monotonic time; the watch measures the write rate over the last
    ``rate_window_s`` and estimates the free space as the last reading less what was
    written since (it reads the file system at most every ``poll_s``).

    ``update`` returns

    - :attr:`DiskSignal.LOW` once, when the free space falls below ``low_s`` seconds of
      data at the current rate; it re-arms when ``REARM_FACTOR`` times that is free again
      (space freed elsewhere, or the rate dropped). Publish a ``disk_low`` warning.
    - :attr:`DiskSignal.STOP` at every call once the free space is below
      :attr:`reserve_bytes`: stop taking frames and close the file (the reserve holds the
      chunk in progress, the summary and the index).
    - ``None`` otherwise.

    Parameters
    ----------
    path : the recording file (it need not exist yet).
    low_s : seconds of data below which :attr:`DiskSignal.LOW` is given (default 30).
    chunk_bytes : the writer's chunk size (default 4 MiB, FrameWriter's).
    reserve_min_bytes, reserve_chunks, reserve_s : the reserve is
        ``max(reserve_min_bytes, reserve_chunks * chunk_bytes, reserve_s * rate)``
        (defaults 64 MiB, 2 chunks, 2 s of data).
    expected_rate_bytes_s : the rate to assume until one is measured (e.g. the session's
        data rate from its config); 0 assumes none.
    poll_s : the file system is read at most this often, seconds (default 0.25).
    rate_window_s : the rate is measured over this much of the recent past, seconds.
    free_space : reads the free bytes at a path (default :func:`free_bytes`).

    Examples
    --------
    >>> watch = DiskWatch(out, expected_rate_bytes_s=2.4e9)  # doctest: +SKIP
    >>> signal = watch.update(writer.bytes_written, time.monotonic())  # doctest: +SKIP
    >>> if signal is DiskSignal.LOW: node.event(EventCode.DISK_LOW, watch.describe())  # doctest: +SKIP
    >>> if signal is DiskSignal.STOP: ...  # end the recording, close the file  # doctest: +SKIP
    """

    def __init__(
        self,
        path: str | Path,
        *,
        low_s: float = LOW_S,
        chunk_bytes: int = CHUNK_BYTES,
        reserve_min_bytes: int = RESERVE_MIN_BYTES,
        reserve_chunks: int = RESERVE_CHUNKS,
        reserve_s: float = RESERVE_S,
        expected_rate_bytes_s: float = 0.0,
        poll_s: float = POLL_S,
        rate_window_s: float = RATE_WINDOW_S,
        free_space: Callable[[Path], int] = free_bytes,
    ):
        if low_s <= 0 or poll_s < 0 or rate_window_s <= 0 or reserve_s < 0:
            raise ValueError(f"low_s, rate_window_s must be > 0 and poll_s, reserve_s >= 0; got {low_s}, {rate_window_s}, {poll_s}, {reserve_s}")
        self.path = Path(path)
        self.low_s = low_s
        self.poll_s = poll_s
        self.rate_window_s = rate_window_s
        self._reserve_fixed = max(reserve_min_bytes, reserve_chunks * chunk_bytes)
        self._reserve_s = reserve_s
        self._expected_rate = expected_rate_bytes_s
        self._free_space = free_space
        self._samples: deque[tuple[float, int]] = deque()  # (time, bytes written)
        self._read_at: float | None = None  # when the file system was last read
        self._free_at_read = 0
        self._written_at_read = 0
        self._written = 0
        self._low_given = False

    @property
    def rate_bytes_s(self) -> float:
        """The measured write rate (the expected one until a rate can be measured)."""
        if len(self._samples) >= 2:
            (t0, b0), (t1, b1) = self._samples[0], self._samples[-1]
            if t1 - t0 >= min(0.5, self.rate_window_s):
                return max(0.0, (b1 - b0) / (t1 - t0))
        return self._expected_rate

    @property
    def free_bytes(self) -> int:
        """Free bytes now, estimated: the last reading less what was written since."""
        return self._free_at_read - (self._written - self._written_at_read)

    @property
    def reserve_bytes(self) -> int:
        """What must stay free to close the recording validly."""
        return int(max(self._reserve_fixed, self._reserve_s * self.rate_bytes_s))

    @property
    def seconds_left(self) -> float:
        """Seconds of data that still fit above the reserve, at the current rate (inf at rate 0)."""
        rate = self.rate_bytes_s
        room = max(0, self.free_bytes - self.reserve_bytes)
        return room / rate if rate > 0 else float("inf")

    def update(self, bytes_written: int, now: float) -> DiskSignal | None:
        """Account for the recording at ``bytes_written`` bytes at monotonic time ``now``."""
        self._written = bytes_written
        self._samples.append((now, bytes_written))
        while len(self._samples) > 2 and now - self._samples[1][0] >= self.rate_window_s:
            self._samples.popleft()
        if self._read_at is None or now - self._read_at >= self.poll_s:
            self._free_at_read = self._free_space(self.path)
            self._written_at_read = bytes_written
            self._read_at = now
        if self.free_bytes < self.reserve_bytes:
            return DiskSignal.STOP
        left = self.seconds_left
        if left < self.low_s and not self._low_given:
            self._low_given = True
            return DiskSignal.LOW
        if left >= REARM_FACTOR * self.low_s:
            self._low_given = False
        return None

    def describe(self) -> str:
        """One line for an event: the path, free space, rate and time left."""
        left = self.seconds_left
        when = f"about {left:.0f} s of data at {format_bytes(self.rate_bytes_s)}/s" if left != float("inf") else "no data being written"
        return f"{self.path}: {format_bytes(self.free_bytes)} free ({format_bytes(self.reserve_bytes)} held back to close the file), {when}"
