"""The installed package's version: what recordings and ``ulaop --version`` name."""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version


def software_version() -> str:
    try:
        return version("ulaop-stream")
    except PackageNotFoundError:  # running from a source tree that is not installed
        return "0+unknown"
