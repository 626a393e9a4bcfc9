"""The errors the ``ulaop`` command turns into exit codes (SPEC section 8).

:class:`UsageError` is bad input (exit 2); :class:`RunFailure` a failure at run time
(exit 1); :class:`Interrupted` the operator's Ctrl-C (exit 130). Either way the command
prints one ``error:`` line with the message.
"""

from __future__ import annotations


class UsageError(ValueError):
    """Bad command-line input that argparse cannot see (e.g. an existing output)."""


class RunFailure(RuntimeError):
    """A session or node that failed while running: a unit lost, a recording stopped."""


class Interrupted(RunFailure):
    """The operator stopped a session (Ctrl-C): exit 130, what was recorded is kept."""
