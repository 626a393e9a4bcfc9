"""What the verbs share: argument groups, checks of a path, number formatting."""

from __future__ import annotations

import argparse
from pathlib import Path

from acquisition.config import load_network
from acquisition.runtime.errors import UsageError

CONFIG_HELP = "a session config (TOML file), or the name of a shipped one (ulaop configs lists them)"
RECORDING_HELP = "an MCAP recording of a session"


def si(value: float, unit: str) -> str:
    for factor, prefix in ((1e9, "G"), (1e6, "M"), (1e3, "k"), (1.0, ""), (1e-3, "m"), (1e-6, "u")):
        if abs(value) >= factor or factor == 1e-6:
            return f"{value / factor:.3g} {prefix}{unit}"
    return f"{value:g} {unit}"


def readable(path: str) -> None:
    p = Path(path)
    if not p.is_file():
        raise UsageError(f"{path}: no such file")


def endpoint_options(p: argparse.ArgumentParser, run: bool = True) -> None:
    if run:
        p.add_argument("--run", dest="run_id", metavar="ID", help="the acquisition run to belong to (acquire gives its nodes one; default: adopt the session's)")
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT", help="zenoh endpoint to listen on (repeatable)")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", help="zenoh endpoint to connect to (repeatable)")
    p.add_argument("--network", metavar="FILE", help="a TOML file whose [network] table gives authentication and TLS (a session config will do)")


def recorder_wait_option(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--recorder-wait", type=float, default=5.0, metavar="S", help="wait this long for a recorder before the first status, so that it is recorded (default 5 s; acquire, which starts one, gives 60)"
    )


def niceness_option(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--nice",
        type=int,
        default=0,
        metavar="N",
        help="lower this node's CPU priority by N (acquire gives 10: where the cores are few, the drivers and the recorder get them first and this node skips volumes)",
    )


def security(args, cfg=None):
    """The network security of a node: ``--network FILE``, else its session config's."""
    if args.network:
        return load_network(args.network)
    return cfg.network if cfg is not None else None


def diagnostic_flags(args: argparse.Namespace) -> list[str]:
    """The flags that acquire hands on to the nodes it starts (none by default: the nodes'
    command lines stay what an operator would type)."""
    return (["--debug"] if args.debug else []) + (["--log-level", args.log_level] if args.log_level != "warning" else [])
