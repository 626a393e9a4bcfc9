"""The recording's file: append-only, ending on a whole MCAP record, synced on request.

Two ways to the disk, one interface (``write``, ``writev``, ``tell``, ``flush``,
``sync``, ``close``; the :class:`recordings.mcap_writer.McapWriter` output):

- :class:`DirectRecordFile`, where the file system takes ``O_DIRECT`` (ext4, xfs):
  the records are copied into page-aligned staging buffers and each full buffer goes to
  the disk straight from there, by a writer thread, with no page-cache copy. A buffered
  write of freshly received pages cost 0.9-1.6 CPU s/GB on the 2-core machine, the
  staging copy plus a direct write 0.36-0.48, at about the same disk rate
  (docs/benchmarks.md, "Why direct writes: the page-cache copy"): the recorder's CPU is
  what the publishers share.
- :class:`BufferedRecordFile` elsewhere (tmpfs, some network file systems): ``writev``
  through the page cache.

:func:`open_record_file` picks the first that the path's file system takes.
"""

from __future__ import annotations

import errno
import mmap
import os
import queue
import stat
import threading
from collections import deque
from pathlib import Path

_IOV_MAX = os.sysconf("SC_IOV_MAX")  # buffers per writev (1024 on Linux)
STAGING_BUFFER = 16 * 1024 * 1024  # bytes per direct write: large enough that the kernel splits it into parallel requests
STAGING_BUFFERS = 4  # 64 MiB staged at most: the backlog a disk stall holds before writes block
_DIRECT, _TAIL, _TAIL_SYNCED = "direct", "tail", "tail synced"  # the writer thread's jobs


def open_record_file(path: Path) -> DirectRecordFile | BufferedRecordFile:
    """The recording's file at ``path``, created or truncated: direct where the file
    system allows it, buffered otherwise."""
    try:
        return DirectRecordFile(path)
    except OSError as exc:
        if exc.errno != errno.EINVAL:  # EINVAL: no O_DIRECT here; anything else is the path's own fault
            raise
    return BufferedRecordFile(path)


def _datasync(fd: int) -> None:
    os.fdatasync(fd) if hasattr(os, "fdatasync") else os.fsync(fd)


class BufferedRecordFile:
    """The recording's file through the page cache, always ending on a whole MCAP record.

    The writer hands over whole records (a chunk and its message indexes, the summary)
    in one ``write`` or ``writev``; one that fails part-way (disk full, file-size limit,
    I/O error) is cut back to where it began before the error goes on, so the bytes on
    disk stay a sequence of complete records. Unbuffered: the writer's records are large
    already, and ``writev`` hands a chunk's buffers to the kernel without joining them.
    """

    def __init__(self, path: Path):
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | getattr(os, "O_CLOEXEC", 0), 0o644)
        self._position = 0
        self._syncer: threading.Thread | None = None  # started by the first background sync
        self._sync_wanted = threading.Event()
        self._sync_error: OSError | None = None
        self._closing = False
        self._sync_requested = self._synced = 0

    def write(self, data) -> int:
        return self.writev([data])

    def writev(self, buffers) -> int:
        self._raise_sync_error()
        views = [v for v in (memoryview(b).cast("B") for b in buffers) if len(v)]
        done, i = 0, 0
        try:
            while i < len(views):
                n = os.writev(self._fd, views[i : i + _IOV_MAX])
                done += n
                while i < len(views) and n >= len(views[i]):  # the buffers written whole
                    n -= len(views[i])
                    i += 1
                if n:
                    views[i] = views[i][n:]
        except OSError:
            try:
                os.ftruncate(self._fd, self._position)
                os.lseek(self._fd, self._position, os.SEEK_SET)
            except OSError:
                pass  # the original error is the one to report
            raise
        self._position += done
        return done

    def tell(self) -> int:
        return self._position

    def flush(self) -> None:
        pass  # unbuffered: every write is with the operating system already

    def sync(self, wait: bool = True) -> int:
        """Everything written so far to the disk; with ``wait=False`` by the background
        thread (one sync at a time: requests made during a sync are served by the next).
        Returns the request's number: it is done once :attr:`synced` reaches it."""
        self._raise_sync_error()
        self._sync_requested += 1
        ticket = self._sync_requested
        if wait:
            _datasync(self._fd)
            self._synced = max(self._synced, ticket)
            return ticket
        if self._syncer is None:
            self._syncer = threading.Thread(target=self._sync_loop, name="recording-sync", daemon=True)
            self._syncer.start()
        self._sync_wanted.set()
        return ticket

    @property
    def synced(self) -> int:
        """The number of the last sync request done."""
        return self._synced

    def _sync_loop(self) -> None:
        while True:
            self._sync_wanted.wait()
            if self._closing:
                return
            self._sync_wanted.clear()
            ticket = self._sync_requested  # every request made so far wrote its bytes before it
            try:
                _datasync(self._fd)
            except OSError as exc:  # raised by the writer's next call
                self._sync_error = exc
                return
            self._synced = max(self._synced, ticket)

    def check(self) -> None:
        """Raise the error a background sync met, if any (once)."""
        self._raise_sync_error()

    def _raise_sync_error(self) -> None:
        exc, self._sync_error = self._sync_error, None
        if exc is not None:
            raise exc

    def close(self) -> None:
        if self._syncer is not None:
            self._closing = True
            self._sync_wanted.set()
            self._syncer.join()
        os.close(self._fd)


class DirectRecordFile:
    """The recording's file written with ``O_DIRECT`` from aligned staging buffers.

    ``writev`` copies the records into the current staging buffer (a page-aligned
    mmap); a full buffer is queued for the writer thread, which writes it at its aligned
    offset. ``sync`` queues the partial buffer's bytes behind the full ones, written
    through a second, buffered descriptor (a direct write must be whole blocks) and then
    synced; when that buffer fills, its direct write covers the same bytes again, equal
    to them. The thread takes jobs in order, so a synced tail never runs ahead of a
    buffer before it.

    A failed write (disk full, file-size limit, I/O error) is raised by the next call,
    and the file is cut back to the last whole record that reached the disk: what was
    staged after it (at most the staging buffers and a flush interval) is lost, as a
    killed recorder's chunk in progress is. Every call after that raises the same error.
    """

    def __init__(self, path: Path):
        if not hasattr(os, "O_DIRECT"):  # not Linux
            raise OSError(errno.EINVAL, "no O_DIRECT on this system")
        flags = os.O_WRONLY | os.O_CREAT | os.O_TRUNC | getattr(os, "O_CLOEXEC", 0)
        self._fd = os.open(path, flags | os.O_DIRECT, 0o644)
        try:
            if not stat.S_ISREG(os.fstat(self._fd).st_mode):  # a FIFO or device: no offsets to write at
                raise OSError(errno.EINVAL, "not a regular file")
            self._tail_fd = os.open(path, os.O_WRONLY | getattr(os, "O_CLOEXEC", 0))
        except OSError:
            os.close(self._fd)
            raise
        self._free: queue.SimpleQueue = queue.SimpleQueue()
        for _ in range(STAGING_BUFFERS):
            self._free.put(mmap.mmap(-1, STAGING_BUFFER))
        self._jobs: queue.SimpleQueue = queue.SimpleQueue()
        self._buffer = self._free.get()
        self._view = memoryview(self._buffer)
        self._fill = 0  # bytes in the current buffer
        self._base = 0  # file offset of the current buffer
        self._ends: deque[int] = deque()  # ends of the records the thread has not yet written
        self._safe_end = 0  # the last record end on the disk
        self._good = 0  # the file is whole up to here (set by the thread on a failure)
        self._error: OSError | None = None  # set by the thread; raised by the next call
        self._failed: OSError | None = None  # raised by every call once the file is cut
        self._sync_requested = self._synced = 0
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="recording-writer", daemon=True)
        self._thread.start()

    # ---------------------------------------------------------------- the caller's side
    def write(self, data) -> int:
        return self.writev([data])

    def writev(self, buffers) -> int:
        self._check()
        done = 0
        for b in buffers:
            v = memoryview(b).cast("B")
            while len(v):
                n = min(len(v), STAGING_BUFFER - self._fill)
                self._view[self._fill : self._fill + n] = v[:n]
                self._fill += n
                v = v[n:]
                done += n
                if self._fill == STAGING_BUFFER:
                    self._jobs.put((_DIRECT, self._buffer, self._base, STAGING_BUFFER, None, 0))
                    self._base += STAGING_BUFFER
                    self._buffer, self._fill = self._free.get(), 0  # blocks while the disk is behind
                    self._view = memoryview(self._buffer)
                    self._check()
        self._ends.append(self.tell())
        return done

    def tell(self) -> int:
        return self._base + self._fill

    def flush(self) -> None:
        """Everything written so far to the operating system (readable from the file)."""
        self._tail(_TAIL, wait=True)

    def sync(self, wait: bool = True) -> int:
        """Everything written so far to the disk; with ``wait=False`` in the writer thread
        while the caller goes on. Returns the request's number: it is done once
        :attr:`synced` reaches it."""
        self._sync_requested += 1
        self._tail(_TAIL_SYNCED, wait, self._sync_requested)
        return self._sync_requested

    @property
    def synced(self) -> int:
        """The number of the last sync request done."""
        return self._synced

    def _tail(self, kind: str, wait: bool, ticket: int = 0) -> None:
        self._check()
        done = threading.Event()
        self._jobs.put((kind, self._buffer, self._base, self._fill, done, ticket))
        if wait:
            done.wait()
            self._check()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            if self._failed is None:
                self.sync()
        finally:
            self._jobs.put(None)
            self._thread.join()
            os.close(self._tail_fd)
            os.close(self._fd)

    def check(self) -> None:
        """Raise the error the writer thread met, if any (the file is cut then)."""
        self._check()

    def _check(self) -> None:
        if self._failed is None and self._error is not None:
            self._cut()
        if self._failed is not None:
            raise self._failed

    def _cut(self) -> None:
        """End the file on the last record on the disk (the thread writes nothing once
        its error is set)."""
        self._failed = self._error
        ends = [e for e in self._ends if e <= self._good]
        try:
            os.ftruncate(self._tail_fd, max([self._safe_end, *ends]))
        except OSError:
            pass  # the original error is the one to report

    # ---------------------------------------------------------------- the writer thread
    def _run(self) -> None:
        while (job := self._jobs.get()) is not None:
            kind, buffer, offset, length, done, ticket = job
            if self._error is None and self._failed is None:
                try:
                    if kind == _DIRECT:
                        self._write_direct(buffer, offset, length)
                    else:
                        self._write_tail(buffer, offset, length, synced=kind == _TAIL_SYNCED)
                    while self._ends and self._ends[0] <= offset + length:
                        self._safe_end = self._ends.popleft()
                except OSError as exc:
                    self._error = exc
                else:
                    if kind == _TAIL_SYNCED:
                        self._synced = ticket
            if kind == _DIRECT:
                self._free.put(buffer)
            else:
                done.set()

    def _write_direct(self, buffer, offset: int, length: int) -> None:
        view = memoryview(buffer)[:length]
        self._good = offset
        written = os.pwrite(self._fd, view, offset)
        self._good = offset + written
        if written < length:  # cut short (file-size limit, full disk): the rest, unaligned, says why
            self._write_tail(buffer, offset + written, length - written, start=written)

    def _write_tail(self, buffer, offset: int, length: int, start: int = 0, synced: bool = False) -> None:
        """``length`` bytes of ``buffer`` from ``start`` at ``offset``, buffered (and
        synced to the disk: the direct writes' sizes with them)."""
        view = memoryview(buffer)[start : start + length]
        self._good = offset
        while len(view):
            n = os.pwrite(self._tail_fd, view, offset)
            if n == 0:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            offset += n
            self._good = offset
            view = view[n:]
        if synced:
            _datasync(self._tail_fd)
