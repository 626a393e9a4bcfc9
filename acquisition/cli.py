"""The ``ulaop`` command (SPEC section 8).

Exit codes: 0 success, 2 bad input (usage, config, unreadable or corrupt file), 1 failure
at run time. Errors are one line on stderr starting ``error:``; ``--debug`` adds the
traceback. ``--log-level`` shows the nodes' diagnostics (Python ``logging`` on stderr,
below the user-facing lines, which do not change); ``RUST_LOG`` turns on zenoh's own log,
which zenoh writes to stdout.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import socket
import sys
import threading
import time
import traceback
from pathlib import Path

from acquisition.config import (
    COMPRESSIONS,
    UNIT_NAMES,
    ConfigError,
    acquisition_mode,
    builtin_config_path,
    builtin_configs,
    derived_figures,
    expected_recording_bytes,
    load_calibration,
    load_config,
    load_network,
    resolve_config,
)
from acquisition.runtime.errors import Interrupted, RunFailure, UsageError
from acquisition.runtime.network import NetworkError
from acquisition.runtime.priority import lower_node
from acquisition.runtime.version import software_version
from drivers.unit.interface import UnitError
from drivers.unit.settings import Backend
from recordings.frame import FrameError
from recordings.mcap_io import RecordingError
from recordings.storage import DiskSpaceError, check_fits, free_bytes

BAD_INPUT, RUNTIME_FAILURE, INTERRUPTED = 2, 1, 130  # 130: 128 + SIGINT, as a shell reports Ctrl-C
BROKEN_PIPE = 141  # 128 + SIGPIPE


CONFIG_WAIT_S = 30.0  # a live processing node waits this long for the session's config
_SIGNAL_SOCKETS: list = []  # see _until_signalled


def _si(value: float, unit: str) -> str:
    for factor, prefix in ((1e9, "G"), (1e6, "M"), (1e3, "k"), (1.0, ""), (1e-3, "m"), (1e-6, "u")):
        if abs(value) >= factor or factor == 1e-6:
            return f"{value / factor:.3g} {prefix}{unit}"
    return f"{value:g} {unit}"


def cmd_validate(args) -> int:
    cfg = load_config(args.config)
    fig = derived_figures(cfg)
    seq = cfg.sequence
    print(f"{args.config}: valid session {cfg.name!r}")
    print(f"  transmits per volume      {seq.n_tx} at PRF {seq.prf_hz:g} Hz -> {fig['volume_rate_hz']:.1f} volumes/s, {cfg.volumes} volumes ({fig['session_duration_s']:.2f} s)")
    print(f"  receive window            {seq.t0_s * 1e6:.2f} .. {fig['window_end_s'] * 1e6:.2f} us at {seq.fs_hz / 1e6:g} MHz -> {fig['n_samples']} samples per channel")
    print(f"  round trip vs PRI         one event takes {fig['event_duration_s'] * 1e6:.1f} us of the {fig['pri_s'] * 1e6:.1f} us PRI (max PRF {fig['max_prf_hz']:.0f} Hz)")
    print(f"  bytes per volume per unit {_si(fig['bytes_per_volume_per_unit'], 'B')} ({seq.n_tx} x 256 x {fig['n_samples']} int16)")
    print(f"  data rate                 {_si(fig['rate_per_unit_bytes_s'], 'B/s')} per unit, {_si(fig['rate_total_bytes_s'], 'B/s')} in total")
    print(f"  memory for the session    {_si(fig['session_bytes'], 'B')} of channel data")
    link, mode = cfg.link, acquisition_mode(cfg)
    per_unit = fig["session_bytes"] / len(cfg.units)
    print(
        f"  link mode                 {mode} ({'requested' if link.mode == mode else 'auto'}): stream needs {_si(fig['rate_per_unit_bytes_s'], 'B/s')} per unit of the link's {_si(link.bandwidth_bytes_s, 'B/s')}; burst needs {_si(per_unit, 'B')} per unit of its {_si(link.memory_bytes, 'B')} memory"
    )
    for u in cfg.units:
        where = f", serial {u.serial}" + (" (virtual device)" if u.virtual_device else "") if u.backend == Backend.USB else ""
        print(f"  unit {u.name}                    {u.role}, backend {u.backend}{where}, {len(u.elements)} channels")
    expected = expected_recording_bytes(cfg)
    print(
        f"  expected recording        {_si(expected, 'B')} ({_si(fig['session_bytes'], 'B')} channel data, the rest framing, small topics{' and processing results' if cfg.processing.enabled else ''}; uncompressed)"
    )
    print(f"  free space                {_si(free_bytes(args.out), 'B')} at {args.out}")
    check_fits(args.out, expected)
    return 0


def cmd_simulate(args) -> int:
    from acquisition.runtime.progress import Progress
    from acquisition.session.simulation import simulate_to_dir

    cfg = load_config(args.config)
    with Progress("rendering", cfg.volumes) as bar:
        summary = simulate_to_dir(cfg, Path(args.out), progress=lambda k, n: bar.update(k))
    print(f"{args.out}: {summary.frames} frames for {summary.volumes} volumes (render {summary.render_s:.1f} s, write {summary.playback_s:.1f} s)")
    for unit, volume in summary.corrupt:
        print(f"warning: unit {unit} volume {volume}: corrupt block not written (injected fault)", file=sys.stderr)
    return 0


def cmd_demo(args) -> int:
    from acquisition.demo import run_demo

    config = Path(args.config) if args.config else builtin_config_path("paper")
    return run_demo(load_config(config), config, Path(args.out))


def _until_signalled() -> threading.Event:
    """An event set by SIGINT or SIGTERM: nodes stop cleanly instead of dying mid-write.

    The event is set by a thread that the signal wakes (through ``signal.set_wakeup_fd``),
    not by the handler: a handler runs between two bytecodes of the main thread, and
    ``Event.set`` there deadlocks when the main thread was inside ``stop.wait`` holding
    the event's lock (seen: a driver that never ended after its orchestrator died)."""
    from acquisition.runtime.parent_watch import tie_to_parent

    stop = threading.Event()
    woken, wakeup = socket.socketpair()
    wakeup.setblocking(False)
    signal.set_wakeup_fd(wakeup.fileno(), warn_on_full_buffer=False)
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: None)  # the wakeup byte does the work

    def on_signal() -> None:
        woken.recv(1)
        stop.set()

    threading.Thread(target=on_signal, name="signals", daemon=True).start()
    _SIGNAL_SOCKETS[:] = [woken, wakeup]  # the process's wakeup fd: kept open while it runs
    tie_to_parent(stop)  # a node started by acquire ends with it
    return stop


def cmd_driver(args) -> int:
    from acquisition.nodes.driver_node import run_driver

    cfg = load_config(args.config)
    stop = _until_signalled()
    return run_driver(cfg, args.unit, args.listen, args.connect, Path(args.sync) if args.sync else None, args.volumes, stop, _security(args, cfg), args.run_id)


def cmd_record(args) -> int:
    from acquisition.nodes.recorder_node import Recorder
    from acquisition.runtime.network import open_session

    out = Path(args.out)
    if out.exists() and not args.force:
        raise UsageError(f"{out}: exists (use --force to overwrite)")
    stop = _until_signalled()
    with open_session(args.listen, args.connect, _security(args)) as z:
        rec = Recorder(z, args.session, out, args.compression, run=args.run_id, flush_interval_s=args.flush_interval)
        try:
            while not stop.wait(0.2) and not rec.failed.is_set():
                pass
        finally:
            rec.stop()
    if rec.node.failure is not None:
        raise rec.node.failure
    print(f"{out}: {sum(rec.counts().values())} frames recorded")
    return 0


def cmd_acquire(args) -> int:
    from acquisition.acquire import run_acquire

    cfg = load_config(args.config)
    out = Path(args.out) if args.out else Path("out") / f"{cfg.name}-{time.strftime('%Y%m%d-%H%M%S')}.mcap"
    if out.exists():
        raise UsageError(f"{out}: exists; choose another --out")
    if args.network:
        raise UsageError("acquire: the session config's [network] table is its network (its nodes get --network CONFIG)")
    return run_acquire(Path(args.config), cfg, out, args.volumes, args.listen, args.connect, _diagnostic_flags(args), args.view, args.run_id)


def cmd_view(args) -> int:
    from acquisition.nodes.view_node import run_view

    lower_node(args.nice)
    return run_view(args.session, args.host, args.port, args.listen, args.connect, _until_signalled(), _security(args), args.run_id, args.recorder_wait)


def cmd_replay(args) -> int:
    from acquisition.nodes.replay_node import run_replay

    _readable(args.file)
    rate = None if args.max else args.rate
    if rate is not None and rate <= 0:
        raise UsageError(f"--rate {rate}: must be positive")
    return run_replay(Path(args.file), rate, args.session, args.listen, args.connect, _until_signalled(), _security(args), args.raw)


def cmd_info(args) -> int:
    from recordings.mcap_io import format_info, recording_info

    _readable(args.file)
    print(format_info(recording_info(Path(args.file), args.check)))
    return 0


def cmd_repair(args) -> int:
    from recordings.mcap_io import is_cut, repair

    _readable(args.file)
    src = Path(args.file)
    out = Path(args.out) if args.out else src.with_name(src.stem + ".repaired.mcap")
    if out.exists():
        raise UsageError(f"{out}: exists; choose another --out")
    if not is_cut(src):
        print(f"{src}: complete already; nothing to repair")
        return 0
    n = repair(src, out)
    print(f"{out}: {n} messages recovered from {src}")
    return 0


def cmd_export(args) -> int:
    from acquisition.tools.export import export_recording

    _readable(args.file)
    out = Path(args.out)
    if out.exists():
        raise UsageError(f"{out}: exists; choose another output")
    summary = export_recording(Path(args.file), out)
    print(summary)
    return 0


def cmd_process(args) -> int:
    if args.from_file:
        from acquisition.tools.offline import process_recording

        if not args.out:
            raise UsageError("process --from: --out OUT.mcap is required")
        _readable(args.from_file)
        out = Path(args.out)
        if out.exists():
            raise UsageError(f"{out}: exists; choose another --out")
        calibration = load_calibration(args.calibration) if args.calibration else None
        settings = dict(_setting(s) for s in args.set or [])
        counts = process_recording(Path(args.from_file), out, args.iq, calibration=calibration, settings=settings)
        problems = ", ".join(f"{k} {v}" for k, v in counts.items() if k not in ("volumes", "localizations"))
        print(f"{out}: {counts['volumes']} volumes processed, {counts['localizations']} localizations from {args.from_file}{'; ' + problems if problems else ''}")
        return 0
    from acquisition.nodes.processing_node import ProcessingNode, wait_for_config
    from acquisition.runtime.network import open_session

    if not (args.session or args.config):
        raise UsageError("process: give --session S or --config CONFIG (live), or --from IN.mcap --out OUT.mcap (offline)")
    if args.calibration or args.set:
        raise UsageError(f"process {'--calibration' if args.calibration else '--set'}: offline only (with --from); a live session's settings are its config's")
    cfg = load_config(args.config) if args.config else None
    run = args.run_id
    lower_node(args.nice)
    stop = _until_signalled()
    with open_session(args.listen, args.connect, _security(args, cfg)) as z:
        if cfg is None:
            found = wait_for_config(z, args.session, CONFIG_WAIT_S, stop)
            if found is None and stop.is_set():
                print(f"process --session {args.session}: stopped before the session's config arrived", file=sys.stderr)
                return 0
            if found is None:
                raise UsageError(f"process --session {args.session}: no config from the session within {CONFIG_WAIT_S:g} s (is its master driver or a replay running?)")
            cfg, run = found[0], run or found[1]
        node = ProcessingNode(z, cfg, args.iq, run=run, recorder_wait_s=args.recorder_wait)
        try:
            while not stop.wait(0.2) and not node.node.failed.is_set():
                pass
        finally:
            node.stop()
    if node.node.failure is not None:
        raise node.node.failure
    c = node.counters
    print(f"processing {cfg.name}: {c.processed} of {c.assembled} volumes processed, {c.skipped} skipped, {c.localizations} localizations")
    return 0


def _setting(text: str) -> tuple[str, str]:
    key, sep, value = text.partition("=")
    if not sep or not key.strip():
        raise UsageError(f"--set {text}: expected TABLE.KEY=VALUE, e.g. processing.transmit_model=plane")
    return key.strip(), value.strip()


def cmd_calibrate(args) -> int:
    from acquisition.tools.calibrate import calibrate_recordings, calibration_toml, phantom_targets

    for f in args.file:
        _readable(f)
    if args.targets and len(args.targets) != len(args.file):
        raise UsageError(f"calibrate: {len(args.targets)} --targets for {len(args.file)} recordings (give one per recording, in order, or none)")
    out = Path(args.out)
    targets = [phantom_targets(Path(t)) for t in args.targets] if args.targets else None
    fit = calibrate_recordings([Path(f) for f in args.file], targets, args.echo_delay_s, args.degree)
    command = (
        f"ulaop calibrate {' '.join(Path(f).name for f in args.file)} --out {out.name}"
        + "".join(f" --targets {Path(t).name}" for t in args.targets or [])
        + f" --echo-delay-s {args.echo_delay_s:g}"
        + (f" --degree {args.degree}" if args.degree else "")
        + f" (ulaop {software_version()})"
    )
    out.write_text(calibration_toml(fit, command), encoding="utf-8")
    c = fit.calibration
    correction = f", degree-{c.correction_degree} correction" if c.correction_degree else ""
    print(
        f"{out}: onset offset {c.onset_offset_m * 1e6:.1f} um, axial scale {c.axial_scale:.5f}, lateral scale {c.lateral_scale:.5f}{correction}, echo delay {c.echo_delay_s * 1e9:.1f} ns ({c.source})"
    )
    return 0


def cmd_report(args) -> int:
    from acquisition.tools.report import write_report

    _readable(args.file)
    rows = write_report(Path(args.file), Path(args.out))
    for name, r in rows.items():
        print(f"{name}: mean {r['mean_um']:.1f} um, p75 {r['p75_um']:.1f} um, max {r['max_um']:.1f} um, recall {r['recall']:.2f}, precision {r['precision']:.2f} ({r['paired']} paired)")
    print(f"report: {Path(args.out) / 'index.md'}")
    return 0


def _readable(path: str) -> None:
    p = Path(path)
    if not p.is_file():
        raise UsageError(f"{path}: no such file")


def _endpoints(p: argparse.ArgumentParser, run: bool = True) -> None:
    if run:
        p.add_argument("--run", dest="run_id", metavar="ID", help="the acquisition run to belong to (acquire gives its nodes one; default: adopt the session's)")
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT", help="zenoh endpoint to listen on (repeatable)")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", help="zenoh endpoint to connect to (repeatable)")
    p.add_argument("--network", metavar="FILE", help="a TOML file whose [network] table gives authentication and TLS (a session config will do)")


def _recorder_wait(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--recorder-wait", type=float, default=5.0, metavar="S", help="wait this long for a recorder before the first status, so that it is recorded (default 5 s; acquire, which starts one, gives 60)"
    )


def _niceness(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--nice",
        type=int,
        default=0,
        metavar="N",
        help="lower this node's CPU priority by N (acquire gives 10: where the cores are few, the drivers and the recorder get them first and this node skips volumes)",
    )


def _security(args, cfg=None):
    """The network security of a node: ``--network FILE``, else its session config's."""
    if args.network:
        return load_network(args.network)
    return cfg.network if cfg is not None else None


def cmd_configs(args) -> int:
    for name in builtin_configs():
        path = builtin_config_path(name)
        cfg = load_config(path)
        fig = derived_figures(cfg)
        print(f"{name:8s} {cfg.volumes} volumes of {cfg.sequence.n_tx} transmits at {fig['volume_rate_hz']:.0f} volumes/s, {_si(fig['session_bytes'], 'B')} of channel data  {path}")
    return 0


LOG_LEVELS = ("debug", "info", "warning", "error")


def _set_up_logging(level: str) -> None:
    logging.basicConfig(level=level.upper(), stream=sys.stderr, format="%(asctime)s %(name)s %(levelname)s: %(message)s")
    if os.environ.get("RUST_LOG"):
        import zenoh

        zenoh.try_init_log_from_env()


def _diagnostic_flags(args: argparse.Namespace) -> list[str]:
    """The flags that acquire hands on to the nodes it starts (none by default: the nodes'
    command lines stay what an operator would type)."""
    return (["--debug"] if args.debug else []) + (["--log-level", args.log_level] if args.log_level != "warning" else [])


CONFIG_HELP = "a session config (TOML file), or the name of a shipped one (ulaop configs lists them)"
RECORDING_HELP = "an MCAP recording of a session"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="ulaop", description="Acquisition and streaming for two synchronized ULA-OP 256 units.")
    p.add_argument("--version", action="version", version=f"ulaop {software_version()}")
    p.add_argument("--debug", action="store_true", help="show tracebacks (also accepted after the verb)")
    p.add_argument("--log-level", choices=LOG_LEVELS, default="warning", help="the nodes' diagnostics on stderr from this level on (default warning; also accepted after the verb)")
    debug = argparse.ArgumentParser(add_help=False)
    debug.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help="show tracebacks")
    debug.add_argument("--log-level", choices=LOG_LEVELS, default=argparse.SUPPRESS, help="the nodes' diagnostics from this level on")
    sub = p.add_subparsers(dest="verb", required=True, metavar="VERB")

    def verb(name: str, summary: str, description: str | None = None) -> argparse.ArgumentParser:
        return sub.add_parser(name, help=summary, description=description or summary, parents=[debug])

    s = verb("configs", "list the shipped session configs")
    s.set_defaults(run=cmd_configs)

    s = verb("validate", "check a config and print the derived figures")
    s.add_argument("config", help=CONFIG_HELP)
    s.add_argument("--out", default="out", help="where the session would be recorded: its expected size must fit there (default out/, acquire's)")
    s.set_defaults(run=cmd_validate)

    s = verb("simulate", "render a simulated session to frame files (no zenoh)")
    s.add_argument("config", help=CONFIG_HELP)
    s.add_argument("--out", required=True, help="the directory for the frame files")
    s.set_defaults(run=cmd_simulate)

    s = verb("driver", "one unit's driver node", "One unit's driver node: configures the unit, streams its blocks on the session's rf key (acquire starts two).")
    s.add_argument("config", help=CONFIG_HELP)
    s.add_argument("--unit", required=True, choices=UNIT_NAMES, help="which unit of the config")
    s.add_argument("--volumes", type=int, help="acquire only the first N volumes")
    s.add_argument("--sync", help="file carrying the simulated trigger line between the two driver processes")
    _endpoints(s)
    s.set_defaults(run=cmd_driver)

    s = verb("record", "recorder node: a session's frames into MCAP")
    s.add_argument("--session", required=True, help="the session name whose keys are recorded")
    s.add_argument("--out", required=True, help="the MCAP file to write")
    s.add_argument("--compression", choices=COMPRESSIONS, default="lz4", help="chunk compression of the small topics (default lz4; channel data is stored as is)")
    s.add_argument("--flush-interval", type=float, default=1.0, metavar="S", help="close the chunk in progress and sync it to disk at least this often (default 1 s: what a crash may lose)")
    s.add_argument("--force", action="store_true", help="overwrite an existing file")
    _endpoints(s)
    s.set_defaults(run=cmd_record)

    s = verb(
        "acquire",
        "run an acquisition session: drivers, recorder, progress",
        "Run an acquisition session: the recorder, the processing node, the live view and both drivers as child processes, with progress and a summary. Ctrl-C stops it and closes the recording (exit 130).",
    )
    s.add_argument("config", help=CONFIG_HELP)
    s.add_argument("--out", help="the MCAP recording (default out/<session>-<time>.mcap)")
    s.add_argument("--volumes", type=int, help="acquire only the first N volumes")
    s.add_argument("--view", type=int, nargs="?", const=8765, metavar="PORT", help="also serve the live view to Foxglove on ws://127.0.0.1:PORT (default 8765)")
    _endpoints(s)
    s.set_defaults(run=cmd_acquire)

    s = verb("view", "live view of a session for Foxglove (WebSocket server): MIPs, motion, localizations, events")
    s.add_argument("--session", required=True, help="the session to show")
    s.add_argument("--host", default="127.0.0.1", help="address to serve on (default loopback only)")
    s.add_argument("--port", type=int, default=8765, help="0 picks a free port")
    _endpoints(s)
    _recorder_wait(s)
    _niceness(s)
    s.set_defaults(run=cmd_view)

    s = verb("replay", "republish a recording on its zenoh keys")
    s.add_argument("file", help=RECORDING_HELP)
    pace = s.add_mutually_exclusive_group()
    pace.add_argument("--rate", type=float, default=1.0, help="speed factor on the recorded timing (default 1)")
    pace.add_argument("--max", action="store_true", help="as fast as the consumers take it")
    s.add_argument("--session", help="publish under another session name")
    s.add_argument("--raw", action="store_true", help="only the config, channel data and simulator truth, for reprocessing by a new processing node")
    _endpoints(s, run=False)  # a replay is of the recorded run
    s.set_defaults(run=cmd_replay)

    s = verb("process", "processing node on a live session (--session S | --config CONFIG), or --from IN.mcap --out OUT.mcap offline")
    s.add_argument("--from", dest="from_file", metavar="IN.mcap", help="offline: the recording to reprocess")
    s.add_argument("--out", help="offline: the MCAP file of the results (with the raw data)")
    s.add_argument("--iq", action="store_true", help="also publish/write the IQ volumes")
    s.add_argument("--calibration", metavar="CAL.toml", help="offline: the localizer's calibration (ulaop calibrate), instead of the recorded config's")
    s.add_argument(
        "--set",
        action="append",
        metavar="TABLE.KEY=VALUE",
        help="offline: a processing.* or calibration.* key other than the recorded config's (a TOML value), repeatable, e.g. processing.transmit_model=plane",
    )
    s.add_argument("--session", help="live: the session to process (its config is asked of the session)")
    s.add_argument("--config", help="live: " + CONFIG_HELP)
    _endpoints(s)
    _recorder_wait(s)
    _niceness(s)
    s.set_defaults(run=cmd_process)

    s = verb("calibrate", "the localizer's calibration from a recording of a point phantom")
    s.add_argument("file", nargs="+", help="recordings of a point phantom (the simulator's points scene, or a lab's), pooled")
    s.add_argument("--out", required=True, metavar="CAL.toml", help="the calibration file to write")
    s.add_argument(
        "--targets", action="append", metavar="FILE.toml", help="a recording's phantom points_m = [[x, y, z], ...] in m, probe frame, one per recording in order (default: the simulated scene's)"
    )
    s.add_argument("--degree", type=int, default=0, help="a position-dependent correction: a polynomial of this degree per axis (1-3; needs 2 points per coefficient, 20 for degree 2)")
    s.add_argument("--echo-delay-s", type=float, default=0.0, help="the contrast agent's echo delay behind a linear scatterer's, measured apart (docs/calibration.md)")
    s.set_defaults(run=cmd_calibrate)

    s = verb("report", "figures and the localization-error table of a processed recording")
    s.add_argument("file", help="a processed recording (acquire's with processing, or process --from's)")
    s.add_argument("--out", required=True, help="the directory for index.md and the figures")
    s.set_defaults(run=cmd_report)

    s = verb("info", "topics, counts, duration, config, losses of a recording")
    s.add_argument("file", help=RECORDING_HELP)
    s.add_argument("--check", action="store_true", help="read every frame and check its CRC and seq (default: the summary's tally, at once; a cut file is always read)")
    s.set_defaults(run=cmd_info)

    s = verb("repair", "rewrite a cut recording (crash, full disk) as a valid indexed file")
    s.add_argument("file", help="the cut recording")
    s.add_argument("--out", help="default: FILE.repaired.mcap")
    s.set_defaults(run=cmd_repair)

    s = verb("export", "export a recording (HDF5, USTB UFF channel data layout)")
    s.add_argument("file", help=RECORDING_HELP)
    s.add_argument("--format", choices=("h5",), default="h5", help="h5: HDF5 in USTB's UFF layout (default)")
    s.add_argument("--out", required=True, help="the file to write")
    s.set_defaults(run=cmd_export)

    s = verb("demo", "the main job: a simulated two-unit session of the paper's scene")
    s.add_argument("--out", default="out/demo", help="the directory for the recording and the report (default out/demo)")
    s.add_argument("--config", help=argparse.SUPPRESS)  # a smaller session, for tests
    s.set_defaults(run=cmd_demo)
    return p


def _outcome(exc: BaseException, verb: str) -> tuple[int, str]:
    """The exit code and the one error line of a verb that raised ``exc``."""
    if isinstance(exc, (Interrupted, KeyboardInterrupt)):
        return INTERRUPTED, str(exc) or "interrupted"
    if isinstance(exc, (ConfigError, DiskSpaceError, FrameError, NetworkError, RecordingError, UsageError)):
        return BAD_INPUT, str(exc)
    if isinstance(exc, (RunFailure, UnitError)):
        return RUNTIME_FAILURE, str(exc)
    if isinstance(exc, OSError):
        return RUNTIME_FAILURE, f"{exc.filename or ''}: {exc.strerror or exc}".lstrip(": ")
    first = str(exc).splitlines()[0] if str(exc) else ""  # a bug or an unexpected library error: still one line
    return RUNTIME_FAILURE, f"{verb}: unexpected {type(exc).__name__}: {first} (run with --debug for the traceback)"


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse prints its own usage line
        return BAD_INPUT if exc.code else 0
    _set_up_logging(args.log_level)
    try:
        if getattr(args, "config", None):
            args.config = str(resolve_config(args.config))
        return args.run(args)
    except BaseException as exc:  # noqa: BLE001 - every failure becomes one line and an exit code
        if isinstance(exc, SystemExit):
            raise
        if isinstance(exc, BrokenPipeError):  # `ulaop configs | head`: the reader left, as a shell tool goes quietly
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # Python's own flush at exit must not raise again
            return BROKEN_PIPE
        code, message = _outcome(exc, args.verb)
        if args.debug:
            traceback.print_exception(exc)
    print(f"error: {message}", file=sys.stderr)
    return code


if __name__ == "__main__":
    sys.exit(main())
