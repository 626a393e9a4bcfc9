"""``ulaop process --from IN.mcap --out OUT.mcap [--iq] [--set processing.KEY=VALUE]``:
every volume of a recording through the processing pipeline, as fast as possible.

The input's frames are copied verbatim (same keys, times and bytes) except earlier
processing results (``volume``, ``motion``, ``loc``), which are replaced; each volume whose
two halves pair up (:class:`acquisition.session.sync.Synchronizer`) gains a ``volume/bmode`` frame
(and ``volume/iq`` with ``--iq``) and a ``motion`` frame, and every volume of a filtered
ensemble its ``loc`` frame: the same :class:`acquisition.session.pipeline.Pipeline` as the live
node, without skipping. The ``/viz`` topics are derived anew, as the recorder does.
"""

from __future__ import annotations

import dataclasses
import json
import time
import tomllib
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

from acquisition.config import ConfigError, SessionConfig
from acquisition.config.recorded import recorded_config
from acquisition.runtime import messages
from acquisition.runtime.messages import Sequencer, common_header
from acquisition.runtime.progress import Progress
from acquisition.runtime.version import software_version
from acquisition.session.pipeline import Pipeline
from acquisition.session.sync import Synchronizer
from processing.backends import ComputeBackend
from processing.calibration import Calibration
from recordings import frame, topics
from recordings.mcap_io import FrameWriter, iter_frames
from recordings.replay import frame_messages
from recordings.viz import write_views
from recordings.vocabulary import FrameKind

# In a recording the units' blocks can lie further apart than live (the recorder takes them
# in as the units' readouts deliver, up to ~70 volumes apart on 2 cores); memory allows more.
OFFLINE_MAX_PENDING = 256


REPROCESSING_TABLES = ("processing", "calibration")  # what ``--set`` may change: the acquisition is what it was


def reprocessing_config(cfg: SessionConfig, settings: dict[str, str], source: str = "--set") -> SessionConfig:
    """``cfg`` with ``{"processing.KEY": "VALUE", ...}`` set (VALUE a TOML value, or a bare
    word for a string) and validated as any config: a wrong key or value is a ConfigError
    that names it."""
    data = cfg.to_dict()
    for key, text in settings.items():
        table, _, name = key.partition(".")
        if table not in REPROCESSING_TABLES or not name:
            raise ConfigError(key, f"only {' and '.join(t + '.KEY' for t in REPROCESSING_TABLES)} can be set when reprocessing", source)
        try:
            value = tomllib.loads(f"v = {text}")["v"]
        except tomllib.TOMLDecodeError:
            value = text
        data.setdefault(table, {})[name] = value
    return SessionConfig.from_dict(data, source)


def process_recording(src: Path, dst: Path, with_iq: bool = False, backend: str | None = None, calibration: Calibration | None = None, settings: dict[str, str] | None = None) -> dict[str, int]:
    """Returns counts: volumes processed, localizations, sync problems by code.
    ``calibration`` replaces the recorded config's, ``settings`` its processing keys
    (:func:`reprocessing_config`); the results record the config used."""
    cfg = recorded_config(src)
    if calibration is not None:
        cfg = dataclasses.replace(cfg, calibration=calibration)
    if settings:
        cfg = reprocessing_config(cfg, settings)
    s = cfg.name
    pipeline = Pipeline(cfg, backend)
    sync = Synchronizer(cfg.units, OFFLINE_MAX_PENDING)
    rf_keys = {topics.rf(s, u.name) for u in cfg.units}
    results = {topics.volume(s, "bmode"), topics.volume(s, "iq"), topics.motion(s), topics.loc(s)}
    sequencer = Sequencer()
    counts = {"volumes": 0, "localizations": 0}
    log_time: dict[int, int] = {}

    # The next volume is beamformed (numba, without the GIL) while this one's motion, results
    # and the input's copy are done: on 2 cores that fills the core the serial work leaves
    # idle. A GPU's beamformer stays in this thread (its context and staging buffer are).
    beamformed: deque[tuple[int, Future]] = deque()
    with (
        FrameWriter(dst, compression=cfg.recording.compression, software_version=software_version()) as out,
        Progress("processing", cfg.volumes) as bar,
        ThreadPoolExecutor(1) if pipeline.backend == ComputeBackend.CPU else _InThisThread() as prefetch,
    ):

        def put(key: str, kind: FrameKind, make, volume: int) -> None:
            data = make(common_header(kind, s, sequencer(key), time.time_ns()))
            _write(out, key, data, frame.decode(data, verify_crc=False), log_time.get(volume, time.time_ns()), time.time_ns())

        def publish_locs(locs) -> None:
            for volume, found, key, kind, encode in messages.loc_result_frames(s, locs):
                put(key, kind, encode, volume)
                counts["localizations"] += found

        def finish(volume: int, iq: Future) -> None:
            r = pipeline.add(volume, iq.result())
            for key, kind, encode in messages.volume_result_frames(s, volume, r, pipeline.grid, cfg.sequence.n_tx, with_iq):
                put(key, kind, encode, volume)
            counts["volumes"] += 1
            bar.update(counts["volumes"])
            if pipeline.ready():
                publish_locs(pipeline.localize()[0])

        out.set_session(json.dumps(cfg.to_dict()))
        for m in frame_messages(iter_frames(src)):
            if m.topic in results:
                continue
            f = frame.decode(m.data)
            _write(out, m.topic, m.data, f, m.log_time_ns, m.publish_time_ns)
            if m.topic not in rf_keys:
                continue
            h = f.header
            done, problems = sync.add(h["unit"], int(h["volume"]), h["trigger_ns"], h["unit_clock_ns"], f.payload)
            for p in problems:
                counts[p.code] = counts.get(p.code, 0) + 1
            for volume, halves in done:
                log_time[volume] = m.log_time_ns
                beamformed.append((volume, prefetch.submit(pipeline.beamform, halves)))
                while len(beamformed) > 1:
                    finish(*beamformed.popleft())
        while beamformed:
            finish(*beamformed.popleft())
        for p in sync.flush():
            counts[p.code] = counts.get(p.code, 0) + 1
        publish_locs(pipeline.localize()[0])
    return counts


class _InThisThread:
    """An executor that runs each call at once, in the caller's thread."""

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    def submit(self, fn, *args) -> Future:
        f: Future = Future()
        try:
            f.set_result(fn(*args))
        except Exception as exc:  # raised again by result(), where the thread's would be
            f.set_exception(exc)
        return f


def _write(out: FrameWriter, topic: str, data: bytes, decoded: frame.Frame, log_time_ns: int, publish_time_ns: int) -> None:
    out.write_frame(topic, data, log_time_ns, publish_time_ns)
    write_views(out, decoded, log_time_ns)
