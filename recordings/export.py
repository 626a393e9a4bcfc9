"""Export a session's frames to a USTB UFF file (HDF5), the ``ulaop export`` format.

The channel data is a USTB ``uff.channel_data`` written with pyuff-ustb, so USTB
(MATLAB) and pyuff-ustb (Python) read it as they read their own files. Everything of
ours that UFF has no object for lives under ``/ulaop`` in the same file, as plain HDF5
datasets with their unit in ``attrs["unit"]``. pyuff-ustb and USTB only look at groups
that carry a ``class`` attribute, and ``/ulaop`` carries none.

File layout (C-order shapes as h5py shows them; ``F`` volumes exported, ``T`` transmits,
``E`` elements, ``S`` samples per channel)::

    /channel_data                  uff.channel_data, written by pyuff-ustb
        data                       int16 [F, T, E, S]; pyuff-ustb and MATLAB read it
                                   as time x channel x wave x frame. Channel e is
                                   element e of ArrayGeometry.element_positions_m:
                                   the two units' channels merged, not per unit.
        probe                      uff.probe, geometry [7, E]: x y z theta phi width height
        sequence                   T x uff.wave, plane waves (see ustb_plane_wave_angles)
        sampling_frequency, initial_time, sound_speed, modulation_frequency (0: RF),
        PRF, pulse (center_frequency, phase), N_active_elements
    /b_data_<mode>                 uff.beamformed_data per volume mode (bmode: dB,
                                   real; iq: complex), written by pyuff-ustb
        scan                       uff.scan: x, y, z [P] of every pixel in m (probe
                                   frame); pixel p = (ix * ny + iy) * nz + iz
        data                       [P, 1, 1, n] as pyuff-ustb reads it (pixel, channel,
                                   wave, frame): one compounded volume per frame
        probe, pulse, modulation_frequency (iq: the centre frequency), frame_rate
    /ulaop                         attrs: session, format
        config                     the session config JSON of a ``config`` frame (str)
        geometry/                  element_positions_m [E, 3], angles_rad [T, 2],
                                   unit_elements/<unit> [channels]; scalars as attrs
        rf/volume                  int64 [F]: the volume number of each exported frame
        rf/trigger_ns              int64 [F, U, T]: master-clock trigger time of each
        rf/unit_clock_ns           transmit, per unit (attrs["units"]), in wave order
        volume/<mode>/volume       int64 [n]: the volume number of each frame of
                                   /b_data_<mode>; attrs origin_m, spacing_m, n_tx
        motion/matrix              float64 [n, 4, 4]; motion/volume, stage, quality [n]
        loc/points                 float32 [N, 7]; loc/row_volume int64 [N]
        truth/matrix               float64 [n, 4, 4]; truth/volume [n]
        truth/points               float32 [N, 5]; truth/row_volume int64 [N]

Memory: pyuff-ustb writes an object's arrays in one ``create_dataset`` call, so it
would need every volume of a session in memory at once (333 volumes of 9 x 512 x 700
int16 are 2 GB), and it cannot write a ChannelData without its data. So pyuff-ustb
writes the channel data with an empty placeholder array, which is then replaced by a
resizable dataset with the attributes pyuff-ustb gave the placeholder, grown by one
volume each time both units' rf frames of a volume are in. An rf frame is held until
its partner arrives: a time-ordered recording holds one or two volumes, a file with all
of unit A before all of unit B holds all of A. Reading is another matter: pyuff-ustb's
``ChannelData.data`` loads the whole array; read one volume with h5py as
``f["channel_data/data"][k]`` (int16 [T, E, S]) instead.

Complex volumes are stored as UFF does, a real and an imaginary float32 dataset (h5py
reads of complex64 were erratic on these machines, FACTS.md).
"""

from __future__ import annotations

import json
import math
import os
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np
import pyuff_ustb as uff

from recordings import frame as codec
from recordings import tables
from recordings.frame import FrameError
from recordings.vocabulary import FrameKind

CHANNEL_DATA = "channel_data"  # USTB's customary location of the channel data object
ULAOP = "ulaop"
FORMAT = "ulaop-uff/1"

_MODE_NAME = re.compile(r"^[A-Za-z0-9_]+$")  # a volume mode becomes a group name
_POSE_CONVENTION = "p_ref = M @ [x, y, z, 1], M row-major, translation in m (SPEC section 1)"


@dataclass(frozen=True, eq=False)
class ArrayGeometry:
    """What the export needs to know of the probe and the sequence, in SI units.

    The caller builds it from the session config; recordings/ knows no config or probe
    model. ``eq=False``: it holds arrays, so fields cannot be compared with ``==``.

    Attributes
    ----------
    element_positions_m : float [E, 3], element centres in the probe frame (SPEC section
        1), in the element order of the exported channel data (channel e = row e).
    element_width_m : element side; elements are square, so it is also the height.
    pitch_m : grid pitch (recorded under /ulaop/geometry; the generic UFF probe has none).
    center_frequency_hz, sound_speed_m_s, fs_hz, t0_s, prf_hz, pulse_cycles : as in the
        session config. ``t0_s`` is the time of sample 0 (SPEC section 3).
    angles_rad : float [T, 2], steering angles (ax, ay) of transmit i (SPEC section 3).
    unit_elements : for each unit ("A", "B"), the element (row of
        ``element_positions_m``) of each of its channels: channel c of unit u is element
        ``unit_elements[u][c]``. Every element belongs to exactly one channel of one unit.
        Stored as tuples.
    """

    element_positions_m: np.ndarray
    element_width_m: float
    pitch_m: float
    center_frequency_hz: float
    sound_speed_m_s: float
    fs_hz: float
    t0_s: float
    angles_rad: np.ndarray
    prf_hz: float
    pulse_cycles: int
    unit_elements: Mapping[str, Sequence[int]]

    def __post_init__(self):
        positions = np.array(self.element_positions_m, dtype=np.float64)
        if positions.ndim != 2 or positions.shape[1] != 3 or positions.shape[0] == 0:
            raise ValueError(f"element_positions_m must be [n_elements, 3], got shape {positions.shape}")
        if not np.all(np.isfinite(positions)):
            raise ValueError("element_positions_m holds non-finite values")
        angles = np.array(self.angles_rad, dtype=np.float64)
        if angles.ndim != 2 or angles.shape[1] != 2 or angles.shape[0] == 0:
            raise ValueError(f"angles_rad must be [n_tx, 2] (ax, ay), got shape {angles.shape}")
        if not np.all(np.isfinite(angles)) or np.any(np.sin(angles[:, 0]) ** 2 + np.sin(angles[:, 1]) ** 2 > 1):
            raise ValueError("angles_rad: every (ax, ay) must have sin^2 ax + sin^2 ay <= 1")
        for name in ("element_width_m", "pitch_m", "center_frequency_hz", "sound_speed_m_s", "fs_hz", "prf_hz"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float, np.floating, np.integer)) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive number, got {value!r}")
        if not math.isfinite(self.t0_s):
            raise ValueError(f"t0_s must be finite, got {self.t0_s!r}")
        if not (isinstance(self.pulse_cycles, (int, float)) and self.pulse_cycles > 0):
            raise ValueError(f"pulse_cycles must be positive, got {self.pulse_cycles!r}")

        n_elements = positions.shape[0]
        if not self.unit_elements:
            raise ValueError("unit_elements is empty")
        maps = {}
        for unit, elements in self.unit_elements.items():
            idx = np.asarray(elements)
            if idx.ndim != 1 or idx.size == 0 or not np.issubdtype(idx.dtype, np.integer):
                raise ValueError(f"unit_elements[{unit!r}] must be a non-empty list of integers")
            if idx.min() < 0 or idx.max() >= n_elements:
                raise ValueError(f"unit_elements[{unit!r}] holds an element outside 0..{n_elements - 1}")
            maps[str(unit)] = tuple(int(e) for e in idx)
        counts = np.bincount(np.concatenate([np.asarray(m) for m in maps.values()]), minlength=n_elements)
        if np.any(counts != 1):
            twice, never = np.flatnonzero(counts > 1), np.flatnonzero(counts == 0)
            raise ValueError(
                f"unit_elements must give each of the {n_elements} elements to exactly one channel: "
                f"{twice.size} elements are mapped more than once (first {twice[:3].tolist()}), "
                f"{never.size} never (first {never[:3].tolist()})"
            )
        positions.flags.writeable = False
        angles.flags.writeable = False
        object.__setattr__(self, "element_positions_m", positions)
        object.__setattr__(self, "angles_rad", angles)
        object.__setattr__(self, "unit_elements", maps)

    @property
    def n_elements(self) -> int:
        return self.element_positions_m.shape[0]

    @property
    def n_tx(self) -> int:
        return self.angles_rad.shape[0]


@dataclass(frozen=True)
class ExportSummary:
    """What :func:`export_uff` wrote.

    Attributes
    ----------
    path : the file written.
    volumes_exported : volumes in ``/channel_data/data`` (both units present).
    incomplete_volumes : volume numbers seen from some units but not all, not exported.
    extra_frames : count of exported ``extra`` frames by kind.
    extra_ignored : ``extra`` frames of kinds with no place in the file (status, event).
    """

    path: Path
    volumes_exported: int
    incomplete_volumes: tuple[int, ...]
    extra_frames: dict[str, int] = field(default_factory=dict)
    extra_ignored: int = 0

    @property
    def volumes_skipped(self) -> int:
        return len(self.incomplete_volumes)


def ustb_plane_wave_angles(ax: float, ay: float) -> tuple[float, float]:
    """USTB (azimuth, elevation) [rad] of the plane wave SPEC steers by (ax, ay) [rad].

    SPEC section 3 steers along ``n = (sin ax, sin ay, sqrt(1 - sin^2 ax - sin^2 ay))``.
    USTB places a plane wave's source at infinity in direction (azimuth, elevation),
    ``uff.point``'s spherical convention, and its beamformer (``midprocess.das``)
    delays by the projection on ``u = (sin az cos el, sin el, cos az cos el)``.
    ``u = n`` gives::

        elevation = asin(n_y)       = ay
        azimuth   = atan2(n_x, n_z) = asin(sin ax / cos ay)

    so azimuth equals ax only when ay = 0. (USTB's ``wave.delay_values`` uses
    ``x sin az + y sin el``, which disagrees with its own beamformer when el != 0; the
    beamformer is what reads the file.)
    """
    sx, sy = math.sin(ax), math.sin(ay)
    nz2 = 1.0 - sx * sx - sy * sy
    if nz2 < 0:
        raise ValueError(f"steering ({ax!r}, {ay!r}) rad has sin^2 ax + sin^2 ay > 1: no such direction")
    return math.atan2(sx, math.sqrt(nz2)), math.asin(sy)


def export_uff(
    frames: Iterable[tuple[str, bytes]],
    geometry: ArrayGeometry,
    out_path: str | os.PathLike,
    extra: Iterable[tuple[str, bytes]] = (),
) -> ExportSummary:
    """Write rf frames of all units as one USTB channel data file, plus ``extra`` frames.

    Parameters
    ----------
    frames : (topic, frame bytes) of ``rf`` frames, any units and order. The halves of a
        volume are paired by the header's ``volume``; only volumes that every unit of
        ``geometry.unit_elements`` sent are exported, in ascending volume order. A frame
        is kept in memory only until its volume is complete.
    geometry : probe, sequence and channel maps (see :class:`ArrayGeometry`).
    out_path : the file to write (replaced if it exists). It is written under
        ``<name>.partial`` and renamed when complete, so a failed export leaves no file.
    extra : (topic, frame bytes) of ``volume``, ``motion``, ``loc``, ``truth`` and
        ``config`` frames, written under ``/ulaop`` in arrival order; ``status`` and
        ``event`` frames are counted and skipped. Read after ``frames``.

    Returns
    -------
    ExportSummary.

    Raises
    ------
    FrameError : a frame that does not decode (the message names its topic).
    ValueError : no rf frames at all; an rf frame that does not fit ``geometry`` (unknown
        unit, shape, fs_hz or t0_s other than the geometry's, tx_index not a permutation
        of the transmits, a second frame of the same unit and volume, another session);
        a non-rf frame in ``frames``; an extra frame of a known kind with a bad payload.
    """
    out_path = Path(out_path)
    partial = out_path.with_name(out_path.name + ".partial")
    try:
        with h5py.File(partial, "w") as hf:
            rf = _ChannelDataWriter(hf, geometry)
            for topic, buf in frames:
                rf.add(topic, buf)
            exported, incomplete = rf.finish()
            counts, ignored = _write_extras(hf, extra, geometry)
        os.replace(partial, out_path)
    except BaseException:
        partial.unlink(missing_ok=True)
        raise
    return ExportSummary(out_path, exported, incomplete, counts, ignored)


def _decode(topic: str, buf) -> codec.Frame:
    try:
        return codec.decode(buf)
    except FrameError as exc:
        raise FrameError(f"{topic}: {exc}", exc.reason) from None


def _count_key(header: dict, key: str, topic: str) -> int:
    value = header[key]
    if not (isinstance(value, int) and not isinstance(value, bool) and value >= 0):
        raise ValueError(f"{topic}: header {key!r} must be a non-negative integer, got {value!r}")
    return value


def _units_attr(values: Sequence[str]) -> np.ndarray:
    return np.array(values, dtype=h5py.string_dtype())


class _ChannelDataWriter:
    """Pairs rf frames by volume and appends each complete volume to /channel_data/data."""

    def __init__(self, hf: h5py.File, geometry: ArrayGeometry):
        self._hf = hf
        self._geo = geometry
        self._units = tuple(geometry.unit_elements)
        self._elements = {u: np.asarray(e, dtype=np.intp) for u, e in geometry.unit_elements.items()}
        self._pending: dict[int, dict[str, codec.Frame]] = {}
        self._exported: list[int] = []  # volume number of each slot of the data dataset
        self._done: set[int] = set()
        self._trigger_ns: list[np.ndarray] = []
        self._unit_clock_ns: list[np.ndarray] = []
        self._data: h5py.Dataset | None = None
        self._volume_buf: np.ndarray | None = None
        self._session: str | None = None
        self._seen_rf = False
        self._data_attrs = _write_ustb_channel_data(hf, geometry)
        root = hf.require_group(ULAOP)
        root.attrs["format"] = FORMAT
        _write_geometry(root.require_group("geometry"), geometry)

    def add(self, topic: str, buf) -> None:
        fr = _decode(topic, buf)
        header = fr.header
        if fr.kind != FrameKind.RF:
            raise ValueError(f"{topic}: a {fr.kind!r} frame among the rf frames (pass it in extra)")
        unit, volume = header["unit"], _count_key(header, "volume", topic)
        where = f"{topic} (unit {unit!r}, volume {volume})"
        if not isinstance(unit, str) or unit not in self._elements:
            raise ValueError(f"{where}: unit not in the geometry's channel maps {list(self._units)}")
        if self._session is None:
            self._session = header["session"]
            self._hf[ULAOP].attrs["session"] = self._session
        elif header["session"] != self._session:
            raise ValueError(f"{where}: session {header['session']!r}, other rf frames are {self._session!r}")
        for key, expected in (("fs_hz", self._geo.fs_hz), ("t0_s", self._geo.t0_s)):
            value = header[key]
            if not isinstance(value, (int, float)) or not math.isclose(value, expected, rel_tol=1e-9, abs_tol=1e-15):
                raise ValueError(f"{where}: header {key} = {header[key]!r}, the geometry says {expected!r}")
        n_tx, n_ch = self._geo.n_tx, len(self._elements[unit])
        data = fr.payload
        if data is None or data.dtype != np.int16 or data.ndim != 3 or data.shape[:2] != (n_tx, n_ch):
            got = "none" if data is None else f"{data.dtype} {list(data.shape)}"
            raise ValueError(f"{where}: payload must be int16 [{n_tx}, {n_ch}, n_samples], got {got}")
        tx_index = header["tx_index"]
        is_permutation = isinstance(tx_index, list) and all(type(i) is int for i in tx_index)
        if not (is_permutation and sorted(tx_index) == list(range(n_tx))):
            raise ValueError(f"{where}: tx_index {header['tx_index']} is not a permutation of 0..{n_tx - 1}")
        for key in ("trigger_ns", "unit_clock_ns"):
            if not isinstance(header[key], list) or len(header[key]) != n_tx:
                raise ValueError(f"{where}: header {key} must list {n_tx} times")
        if self._data is None:
            self._create_dataset(data.shape[2])
        elif data.shape[2] != self._data.shape[3]:
            raise ValueError(f"{where}: {data.shape[2]} samples per channel, earlier frames have {self._data.shape[3]}")
        self._seen_rf = True

        if volume in self._done or unit in self._pending.get(volume, {}):
            raise ValueError(f"{where}: a second rf frame of this unit and volume")
        halves = self._pending.setdefault(volume, {})
        halves[unit] = fr
        if len(halves) == len(self._units):
            self._append(volume, self._pending.pop(volume))

    def _create_dataset(self, n_samples: int) -> None:
        geo = self._geo
        shape = (0, geo.n_tx, geo.n_elements, n_samples)
        # One chunk = one transmit of every channel (512 x 700 int16 = 0.7 MB at the
        # paper's depth): a volume is written as whole chunks, and a reader of one
        # transmit or one volume touches only its own chunks.
        self._data = self._hf[CHANNEL_DATA].create_dataset("data", shape=shape, maxshape=(None, *shape[1:]), dtype="<i2", chunks=(1, 1, *shape[2:]))
        for key, value in self._data_attrs.items():
            self._data.attrs[key] = value
        self._volume_buf = np.empty(shape[1:], dtype=np.int16)

    def _append(self, volume: int, halves: dict[str, codec.Frame]) -> None:
        n_tx = self._geo.n_tx
        buf = self._volume_buf
        trig = np.empty((len(self._units), n_tx), dtype=np.int64)
        clock = np.empty_like(trig)
        for k, unit in enumerate(self._units):
            fr = halves[unit]
            waves = np.asarray(fr.header["tx_index"], dtype=np.intp)
            # Row i of the frame is transmit tx_index[i] (wave tx_index[i] of the
            # sequence); channel c is element unit_elements[unit][c].
            buf[np.ix_(waves, self._elements[unit])] = fr.payload
            trig[k, waves] = fr.header["trigger_ns"]
            clock[k, waves] = fr.header["unit_clock_ns"]
        slot = len(self._exported)
        self._data.resize(slot + 1, axis=0)
        self._data[slot] = buf
        self._exported.append(volume)
        self._done.add(volume)
        self._trigger_ns.append(trig)
        self._unit_clock_ns.append(clock)

    def finish(self) -> tuple[int, tuple[int, ...]]:
        if not self._seen_rf:
            raise ValueError("export: no rf frames in the input, nothing to write as channel data")
        order = np.argsort(np.asarray(self._exported, dtype=np.int64), kind="stable")
        _permute_rows(self._data, order)
        volumes = np.asarray(self._exported, dtype=np.int64)[order]
        n_units, n_tx = len(self._units), self._geo.n_tx
        empty = np.empty((0, n_units, n_tx), dtype=np.int64)
        trig = np.stack(self._trigger_ns)[order] if self._trigger_ns else empty
        clock = np.stack(self._unit_clock_ns)[order] if self._unit_clock_ns else empty
        rf = self._hf[ULAOP].require_group("rf")
        _dataset(rf, "volume", volumes, "1", description="volume number of each frame of /channel_data/data")
        for name, values, what in (("trigger_ns", trig, "master-clock"), ("unit_clock_ns", clock, "unit-clock")):
            ds = _dataset(rf, name, values, "ns", description=f"{what} time of each trigger [frame, unit, wave]")
            ds.attrs["units"] = _units_attr(self._units)
        return len(volumes), tuple(sorted(self._pending))


def _permute_rows(ds: h5py.Dataset, order: np.ndarray) -> None:
    """In place, ``ds[i] = old ds[order[i]]``, holding two rows in memory at most."""
    done = np.zeros(len(order), dtype=bool)
    for start in range(len(order)):
        if done[start] or order[start] == start:
            done[start] = True
            continue
        saved = ds[start]
        i = start
        while True:
            done[i] = True
            src = int(order[i])
            if src == start:
                ds[i] = saved
                break
            ds[i] = ds[src]
            i = src


def _origin() -> uff.Point:
    return uff.Point(distance=0.0, azimuth=0.0, elevation=0.0)


def _ustb_probe(geo: ArrayGeometry) -> uff.Probe:
    n = geo.n_elements
    pos = geo.element_positions_m
    # Generic uff.probe, not uff.matrix_array: USTB's matrix_array recomputes its
    # geometry as the full N_x x N_y grid whenever a field is set (matrix_array.m,
    # update()), so a sparse 512-of-1024 array would come back as 1024 elements.
    # Elements face +z (theta = phi = 0) and are square.
    width = np.full(n, float(geo.element_width_m))
    geometry = np.stack([pos[:, 0], pos[:, 1], pos[:, 2], np.zeros(n), np.zeros(n), width, width])
    return uff.Probe(geometry=geometry, origin=_origin())


def _write_ustb_channel_data(hf: h5py.File, geo: ArrayGeometry) -> dict:
    """Everything of /channel_data but ``data``, by pyuff-ustb's own writer.

    Returns the attributes pyuff-ustb gives the ``data`` dataset.
    """
    n = geo.n_elements
    probe = _ustb_probe(geo)
    waves = []
    for ax, ay in geo.angles_rad:
        azimuth, elevation = ustb_plane_wave_angles(float(ax), float(ay))
        waves.append(
            uff.Wave(
                wavefront=uff.Wavefront.plane,
                source=uff.Point(distance=math.inf, azimuth=azimuth, elevation=elevation),
                origin=_origin(),
                # Every element transmits; no transmit apodization window.
                apodization=uff.Apodization(window=uff.Window.none),
                sound_speed=float(geo.sound_speed_m_s),
                # SPEC's time zero is USTB's: the wavefront passes the origin.
                delay=0.0,
            )
        )
    channel_data = uff.ChannelData(
        sampling_frequency=float(geo.fs_hz),
        initial_time=float(geo.t0_s),
        sound_speed=float(geo.sound_speed_m_s),
        modulation_frequency=0.0,  # RF, not demodulated
        # pyuff-ustb reads a one-item list back as the list's group, not its wave (it
        # takes size [1, 1] for a single object), so one transmit is written unlisted.
        sequence=waves if len(waves) > 1 else waves[0],
        probe=probe,
        # Fractional bandwidth and waveform are compulsory in UFF but belong to the
        # pulse model in processing/; they are left out rather than guessed.
        pulse=uff.Pulse(center_frequency=float(geo.center_frequency_hz), phase=0.0),
        PRF=float(geo.prf_hz),
        N_active_elements=n,
        name="ulaop-stream channel data",
        # A placeholder: pyuff-ustb cannot write a ChannelData without data (it
        # transposes None), and would write all volumes in one call. Its empty dataset
        # is replaced by a growing one with the same attributes (_create_dataset).
        data=np.zeros((0, 0, 0, 0), dtype=np.int16),
    )
    # ignore_missing_compulsory_fields: the pulse's bandwidth and waveform are unknown
    # here; everything else is set above.
    uff.write_object(hf, channel_data, CHANNEL_DATA, ignore_missing_compulsory_fields=True)
    placeholder = hf[CHANNEL_DATA]["data"]
    attrs = dict(placeholder.attrs)
    del hf[CHANNEL_DATA]["data"]
    return attrs


def _dataset(group: h5py.Group, name: str, data, unit, **attrs) -> h5py.Dataset:
    ds = group.create_dataset(name, data=data)
    ds.attrs["unit"] = unit if isinstance(unit, str) else _units_attr(unit)
    for key, value in attrs.items():
        ds.attrs[key] = value
    return ds


def _write_geometry(group: h5py.Group, geo: ArrayGeometry) -> None:
    _dataset(group, "element_positions_m", geo.element_positions_m, "m", frame="probe frame, SPEC section 1")
    _dataset(group, "angles_rad", geo.angles_rad, "rad", columns=_units_attr(("ax", "ay")))
    maps = group.require_group("unit_elements")
    for unit, elements in geo.unit_elements.items():
        _dataset(maps, unit, np.asarray(elements, dtype=np.int64), "1", description="element of each channel")
    for key in ("element_width_m", "pitch_m", "center_frequency_hz", "sound_speed_m_s", "fs_hz", "t0_s", "prf_hz"):
        group.attrs[key] = float(getattr(geo, key))
    group.attrs["pulse_cycles"] = geo.pulse_cycles


class _Rows:
    """An HDF5 dataset that grows along axis 0, created on the first append."""

    def __init__(self, group: h5py.Group, name: str, dtype, unit, **attrs):
        self._group, self._name, self._dtype, self._unit, self._attrs = group, name, np.dtype(dtype), unit, attrs
        self.ds: h5py.Dataset | None = None

    def append(self, rows: np.ndarray, what: str) -> None:
        rows = np.asarray(rows, dtype=self._dtype)
        if self.ds is None:
            row_bytes = max(1, int(np.prod(rows.shape[1:], dtype=np.int64)) * self._dtype.itemsize)
            chunk_rows = max(1, min(65536, (1 << 20) // row_bytes))
            self.ds = self._group.create_dataset(
                self._name,
                shape=(0, *rows.shape[1:]),
                maxshape=(None, *rows.shape[1:]),
                dtype=self._dtype,
                chunks=(chunk_rows, *rows.shape[1:]),
            )
            if self._unit is not None:
                self.ds.attrs["unit"] = self._unit if isinstance(self._unit, str) else _units_attr(self._unit)
            for key, value in self._attrs.items():
                self.ds.attrs[key] = value
        elif rows.shape[1:] != self.ds.shape[1:]:
            raise ValueError(f"{what}: rows of shape {list(rows.shape[1:])}, earlier ones {list(self.ds.shape[1:])}")
        n = self.ds.shape[0]
        self.ds.resize(n + rows.shape[0], axis=0)
        self.ds[n:] = rows


def _matrix(header: dict, topic: str) -> np.ndarray:
    try:
        m = np.array(header["matrix"], dtype=np.float64)
    except (TypeError, ValueError):
        m = None
    if m is None or m.shape != (4, 4) or not np.all(np.isfinite(m)):
        raise ValueError(f"{topic}: header 'matrix' must be a finite 4x4 list")
    return m


def _table(fr: codec.Frame, n_cols: int, topic: str) -> np.ndarray:
    # An empty table may come without dtype/shape (SPEC: "dtype, shape when P > 0").
    if fr.payload is None:
        return np.empty((0, n_cols), dtype=np.float32)
    if fr.payload.dtype != np.float32 or fr.payload.ndim != 2 or fr.payload.shape[1] != n_cols:
        got = f"{fr.payload.dtype} {list(fr.payload.shape)}"
        raise ValueError(f"{topic}: payload must be float32 [N, {n_cols}], got {got}")
    return fr.payload


def _write_extras(hf: h5py.File, extra: Iterable[tuple[str, bytes]], geometry: ArrayGeometry | None = None) -> tuple[dict[str, int], int]:
    root = hf.require_group(ULAOP)
    counts: dict[str, int] = {}
    ignored = 0
    rows: dict[tuple, _Rows] = {}
    grids: dict[str, tuple] = {}
    beamformed: dict[str, _BeamformedWriter] = {}

    def sink(path: str, name: str, dtype, unit, **attrs) -> _Rows:
        key = (path, name)
        if key not in rows:
            rows[key] = _Rows(root.require_group(path), name, dtype, unit, **attrs)
        return rows[key]

    for topic, buf in extra:
        fr = _decode(topic, buf)
        kind, h = fr.kind, fr.header
        if kind == FrameKind.VOLUME:
            _append_volume(fr, topic, sink, grids, beamformed, hf, geometry)
        elif kind == FrameKind.MOTION:
            volume = _count_key(h, "volume", topic)
            quality = h["quality"]
            if not isinstance(h["stage"], str) or not isinstance(quality, (int, float)) or isinstance(quality, bool):
                raise ValueError(f"{topic}: motion 'stage' must be a string and 'quality' a number")
            matrix = _matrix(h, topic)[None]
            sink("motion", "matrix", np.float64, "m", convention=_POSE_CONVENTION).append(matrix, topic)
            sink("motion", "volume", np.int64, "1").append([volume], topic)
            sink("motion", "stage", h5py.string_dtype(), None).append(np.array([h["stage"]], dtype=object), topic)
            sink("motion", "quality", np.float64, "1").append([quality], topic)
        elif kind == FrameKind.LOC:
            volume = _count_key(h, "volume", topic)
            table = _table(fr, len(tables.LOC_COLUMNS), topic)
            sink("loc", "points", np.float32, tables.LOC_UNITS, columns=_units_attr(tables.LOC_COLUMNS)).append(table, topic)
            sink("loc", "row_volume", np.int64, "1").append(np.full(len(table), volume), topic)
        elif kind == FrameKind.TRUTH:
            volume = _count_key(h, "volume", topic)
            table = _table(fr, len(tables.TRUTH_COLUMNS), topic)
            matrix = _matrix(h, topic)[None]
            sink("truth", "matrix", np.float64, "m", convention=_POSE_CONVENTION).append(matrix, topic)
            sink("truth", "volume", np.int64, "1").append([volume], topic)
            sink("truth", "points", np.float32, tables.TRUTH_UNITS, columns=_units_attr(tables.TRUTH_COLUMNS)).append(table, topic)
            sink("truth", "row_volume", np.int64, "1").append(np.full(len(table), volume), topic)
        elif kind == FrameKind.CONFIG:
            if "config" not in root:  # a replayed session may repeat it; the first is kept
                root.create_dataset("config", data=json.dumps(h["config"]), dtype=h5py.string_dtype())
        else:
            ignored += 1
            continue
        counts[kind] = counts.get(kind, 0) + 1
    return counts, ignored


def _append_volume(fr: codec.Frame, topic: str, sink, grids: dict, beamformed: dict, hf: h5py.File, geometry: ArrayGeometry | None) -> None:
    h = fr.header
    mode, volume = h["mode"], _count_key(h, "volume", topic)
    if not isinstance(mode, str) or not _MODE_NAME.match(mode):
        raise ValueError(f"{topic}: volume mode {mode!r} is not a plain name")
    data = fr.payload
    if data is None or data.ndim != 3 or data.dtype not in (np.complex64, np.float32):
        got = "none" if data is None else f"{data.dtype} {list(data.shape)}"
        raise ValueError(f"{topic}: volume payload must be complex64 or float32 [nx, ny, nz], got {got}")
    try:
        origin = np.array(h["origin_m"], dtype=np.float64)
        spacing = np.array(h["spacing_m"], dtype=np.float64)
    except (TypeError, ValueError):
        origin = spacing = np.empty(0)
    if origin.shape != (3,) or spacing.shape != (3,):
        raise ValueError(f"{topic}: origin_m and spacing_m must be 3 numbers each")
    grid = (data.shape, data.dtype, tuple(origin), tuple(spacing), h["n_tx"])
    if grids.setdefault(mode, grid) != grid:
        raise ValueError(f"{topic}: volume {volume} of mode {mode!r} is on another grid than the first (one per mode)")
    if mode not in beamformed:
        beamformed[mode] = _BeamformedWriter(hf, mode, data.shape, data.dtype, origin, spacing, geometry)
    beamformed[mode].append(data)
    attrs = {"origin_m": origin, "spacing_m": spacing, "n_tx": h["n_tx"], "description": f"volume number of each frame of /{beamformed_data_name(mode)}/data"}
    sink(f"volume/{mode}", "volume", np.int64, "1", **attrs).append([volume], topic)


def beamformed_data_name(mode: str) -> str:
    """Where the volumes of ``mode`` lie in an export (a top-level uff.beamformed_data)."""
    return f"b_data_{mode}"


class _BeamformedWriter:
    """The volumes of one mode as a USTB ``uff.beamformed_data`` with its ``uff.scan``,
    by pyuff-ustb's writer, then grown by one frame per volume (as the channel data)."""

    def __init__(self, hf: h5py.File, mode: str, shape: tuple[int, int, int], dtype, origin: np.ndarray, spacing: np.ndarray, geo: ArrayGeometry | None):
        axes = [o + d * np.arange(n) for o, d, n in zip(origin, spacing, shape)]
        x, y, z = (a.reshape(-1) for a in np.meshgrid(*axes, indexing="ij"))  # pixel (ix * ny + iy) * nz + iz
        complex_ = np.dtype(dtype) == np.complex64
        fields = {}
        if geo is not None:
            fields = {
                "probe": _ustb_probe(geo),
                "pulse": uff.Pulse(center_frequency=float(geo.center_frequency_hz), phase=0.0),
                # IQ is demodulated at the centre frequency; B-mode is an envelope in dB.
                "modulation_frequency": float(geo.center_frequency_hz) if complex_ else 0.0,
                "frame_rate": float(geo.prf_hz) / geo.n_tx,
            }
        n_pixels = x.size
        placeholder = np.zeros((n_pixels, 1, 1, 0), np.complex64 if complex_ else np.float32)
        name = beamformed_data_name(mode)
        b_data = uff.BeamformedData(scan=uff.Scan(x=x, y=y, z=z), data=placeholder, name=f"ulaop-stream {mode} volumes", **fields)
        uff.write_object(hf, b_data, name, ignore_missing_compulsory_fields=True)  # the pulse's bandwidth, as for the channel data
        # pyuff-ustb keeps numpy's order: data [pixel, channel, wave, frame], a volume per frame
        group = hf[name]
        parts = [group["data"]["real"], group["data"]["imag"]] if complex_ else [group["data"]]
        self._parts = []
        for ds in parts:
            where, attrs = ds.name, dict(ds.attrs)
            del hf[where]
            grown = hf.create_dataset(where, shape=(n_pixels, 1, 1, 0), maxshape=(n_pixels, 1, 1, None), dtype=np.float32, chunks=(n_pixels, 1, 1, 1))
            for key, value in attrs.items():
                grown.attrs[key] = value
            self._parts.append(grown)
        self._complex, self._frames = complex_, 0

    def append(self, volume: np.ndarray) -> None:
        flat = volume.reshape(-1)
        values = (flat.real, flat.imag) if self._complex else (flat,)
        for ds, v in zip(self._parts, values):
            ds.resize(self._frames + 1, axis=3)
            ds[:, 0, 0, self._frames] = v
        self._frames += 1
