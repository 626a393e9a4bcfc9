"""A one-line terminal progress display (stderr), quiet when stderr is not a terminal."""

from __future__ import annotations

import sys
import time


class Progress:
    def __init__(self, label: str, total: int, stream=None):
        self.label, self.total = label, total
        self.stream = stream or sys.stderr
        self.live = self.stream.isatty()
        self.t0 = time.perf_counter()
        self._last = 0.0

    def update(self, done: int, extra: str = "") -> None:
        now = time.perf_counter()
        if not self.live or (now - self._last < 0.2 and done < self.total):
            return
        self._last = now
        rate = done / max(now - self.t0, 1e-9)
        eta = (self.total - done) / rate if rate > 0 else float("inf")
        self.stream.write(f"\r{self.label}: {done}/{self.total} ({rate:.2f}/s, {eta:.0f} s left) {extra}\x1b[K")
        self.stream.flush()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        if self.live:
            self.stream.write("\n")
            self.stream.flush()
