"""The errors the ``ulaop`` command turns into exit codes (SPEC section 8).

:class:`UsageError` is bad input (exit 2); :class:`RunFailure` a failure at run time
(exit 1); :class:`Interrupted` a stop by a signal (exit 128 + its number: 130 for Ctrl-C,
143 for SIGTERM). Either way the command prints one ``error:`` line with the message.
"""

from __future__ import annotations

import signal


class UsageError(ValueError):
    """Bad command-line input that argparse cannot see (e.g. an existing output)."""


class RunFailure(RuntimeError):
    """A session or node that failed while running: a unit lost, a recording stopped."""


class Interrupted(RunFailure):
    """A signal stopped the verb (Ctrl-C, SIGTERM, SIGHUP): exit 128 + ``signal``, what
    was recorded is kept."""

    def __init__(self, message: str, signal_: signal.Signals = signal.SIGINT) -> None:
        super().__init__(message)
        self.signal = signal_
