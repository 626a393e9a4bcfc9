"""Session configuration: TOML in, frozen SI dataclasses out, validated once (SPEC section 7).

Every key carries its unit in its name; values are converted to SI here and nowhere else.
Any problem raises :class:`ConfigError` naming the file and the dotted key.
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import json
import math
import re
import tomllib
import types
import typing
from collections.abc import Callable
from dataclasses import dataclass
from enum import StrEnum
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from drivers.unit import safety
from drivers.unit.settings import (
    CHANNELS_PER_UNIT,
    MASTER_CLOCK_HZ,
    Backend,
    FaultSettings,
    LinkSettings,
    ProbeSettings,
    Role,
    SequenceSettings,
    SimSettings,
    UnitSettings,
    setting,
)
from processing import acoustics, probe
from processing.acoustics import TransmitModel
from processing.backends import ComputeBackend, resolve_backend
from processing.calibration import Calibration

UNIT_NAMES = ("A", "B")
N_ELEMENTS = 512
SESSION_NAME = re.compile(r"^[A-Za-z0-9_-]{1,64}$")  # it becomes a zenoh key segment


class Compression(StrEnum):  # of the recording's chunks of small messages
    LZ4 = "lz4"
    ZSTD = "zstd"
    NONE = "none"


class MotionCorrection(StrEnum):  # also the motion frame's stage (SPEC section 4)
    AFFINE = "affine"  # stage 1: rigid, 6 DOF
    TWO_STAGE = "two-stage"  # + a B-spline free-form deformation
    NONE = "none"


class Clutter(StrEnum):
    SVD = "svd"  # singular-value cut-offs
    ROBUST = "robust"  # still-tissue background, for slow flow


class Layout(StrEnum):  # of the sparse array's elements
    SPIRAL = "spiral"
    ELEMENTS = "elements"  # listed in the config


COMPRESSIONS = tuple(Compression)
MOTION_MODES = tuple(MotionCorrection)
TABLES = ("session", "probe", "sequence", "receive", "units", "sim", "processing", "calibration", "network", "recording", "link", "faults")


class ConfigError(ValueError):
    """A config problem, located by file and dotted key."""

    def __init__(self, key: str, message: str, source: str = "<config>"):
        self.key, self.source = key, source
        super().__init__(f"{source}: {key}: {message}")


# --------------------------------------------------------------------------- reading values
# What a key's value may be, by its field's type (:func:`_reader`) or its setting's ``read``.
def _number(v) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise TypeError(f"expected a number, got {type(v).__name__} {v!r}")
    if not math.isfinite(v):
        raise ValueError(f"expected a finite number, got {v!r}")
    return float(v)


def _integer(v) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise TypeError(f"expected an integer, got {type(v).__name__} {v!r}")
    return v


def _string(v) -> str:
    if not isinstance(v, str):
        raise TypeError(f"expected a string, got {type(v).__name__} {v!r}")
    return v


def _boolean(v) -> bool:
    if not isinstance(v, bool):
        raise TypeError(f"expected true or false, got {v!r}")
    return v


def _choice(*options):
    """A string among ``options``; given one StrEnum class, its members (and the member is returned)."""
    enum = options[0] if len(options) == 1 and isinstance(options[0], type) and issubclass(options[0], StrEnum) else None
    names = tuple(options[0]) if enum else options

    def parse(v):
        v = _string(v)
        if v not in names:
            raise ValueError(f"{v!r} is not one of {', '.join(names)}")
        return enum(v) if enum else v

    return parse


def _list_of(item, length: int | None = None):
    def parse(v):
        if not isinstance(v, list):
            raise TypeError(f"expected a list, got {type(v).__name__}")
        if length is not None and len(v) != length:
            raise ValueError(f"expected {length} values, got {len(v)}")
        return tuple(item(x) for x in v)

    return parse


def _svd_cutoff(v):
    if v == "auto":
        return None
    lo, hi = _list_of(_integer, 2)(v)
    if not 0 <= lo < hi:
        raise ValueError(f'expected "auto" or [first kept, first dropped] with 0 <= first < second, got {list(v)!r}')
    return (lo, hi)


def _unit_volume(v):
    v = _list_of(lambda x: x)(v)
    if len(v) != 2 or _string(v[0]) not in UNIT_NAMES:
        raise ValueError(f'expected ["A"|"B", volume], got {list(v)!r}')
    return (v[0], _integer(v[1]))


def _unit_volume_s(v):
    v = _list_of(lambda x: x)(v)
    if len(v) != 3 or _string(v[0]) not in UNIT_NAMES or not 0 < _number(v[2]) <= 60:
        raise ValueError(f'expected ["A"|"B", volume, seconds (0..60)], got {list(v)!r}')
    return (v[0], _integer(v[1]), _number(v[2]))


def _unit_volume_n(v):
    v = _list_of(lambda x: x)(v)
    if len(v) != 3 or _string(v[0]) not in UNIT_NAMES:
        raise ValueError(f'expected ["A"|"B", volume, n_volumes], got {list(v)!r}')
    return (v[0], _integer(v[1]), _integer(v[2]))


def _existing_file(v) -> str:
    path = _string(v)
    if not Path(path).is_file():
        raise ValueError(f"{path!r}: no such file")
    return path


def _table(v) -> dict:
    if not isinstance(v, dict):
        raise TypeError(f"expected a table, got {type(v).__name__}")
    return v


def _increasing(b) -> bool:
    return b[0] < b[1]


@dataclass(frozen=True)
class ReceiveSettings:
    fs_hz: float
    depth_m: tuple[float, float]
    half_width_m: float  # |x|, |y| of the imaged field, sets the receive window


@dataclass(frozen=True)
class ProcessingSettings:
    """The processing node: the beamformed box, motion estimation, clutter filter,
    localization and super-resolution (issue 5)."""

    enabled: bool = True
    backend: ComputeBackend = ComputeBackend.AUTO  # beamforming
    roi_x_m: tuple[float, float] | None = setting(None, check=_increasing)  # None: the imaged box of [receive]
    roi_y_m: tuple[float, float] | None = setting(None, check=_increasing)
    roi_z_m: tuple[float, float] | None = setting(None, check=lambda b: 0 < b[0] < b[1])
    voxel_m: tuple[float, float, float] = setting((1.5e-4, 1.5e-4, 1.0e-4), check=lambda v: all(1e-6 <= x <= 1e-2 for x in v))
    # the motion estimate's grid over the same box (None: voxel_m); finer than voxel_m, the
    # beamformed volume is spline-interpolated onto it (processing.motion.BasebandResampler)
    motion_voxel_m: tuple[float, float, float] | None = setting(None, check=lambda v: all(1e-6 <= x <= 1e-2 for x in v))
    f_number: float = setting(1.0, check=lambda v: 0 < v <= 10)
    transmit_model: TransmitModel = TransmitModel.APERTURE  # each transmit's arrival at a voxel (processing.acoustics)
    motion: MotionCorrection = MotionCorrection.AFFINE
    ffd_every: int = setting(10, check=lambda v: v >= 1)  # stage 2 on every n-th processed volume (the others reuse the last)
    clutter: Clutter = Clutter.SVD
    svd_ensemble: int = setting(64, check=lambda v: 8 <= v <= 1024)  # volumes per clutter-filter block
    svd_cutoff: tuple[int, int] | None = setting(None, read=_svd_cutoff)  # (first kept, first dropped) singular vector; None: automatic
    sr_voxel_m: float = setting(2.0e-5, check=lambda v: 1e-6 <= v <= 1e-3)


@dataclass(frozen=True)
class NetworkSettings:
    """zenoh endpoints and, for a network beyond loopback, who may join and how links are
    encrypted. Secrets are never in the config (it is recorded): only paths to files."""

    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    user: str | None = None  # this node's zenoh user name
    password_file: str | None = setting(None, read=_existing_file)  # holds this node's password (one line)
    users_file: str | None = setting(None, read=_existing_file)  # zenoh's "user:password" lines: who may connect
    tls_ca: str | None = setting(None, read=_existing_file)  # PEM: the lab's certificate authority
    tls_certificate: str | None = setting(None, read=_existing_file)  # PEM: this host's certificate (signed by tls_ca)
    tls_private_key: str | None = setting(None, read=_existing_file)  # PEM: its private key
    stale_s: float = setting(5.0, check=lambda v: 0.5 <= v <= 3600)  # a node whose last status is older than this is reported stale

    @property
    def tls(self) -> bool:
        return self.tls_ca is not None

    def endpoints(self, listen=(), connect=()) -> tuple[tuple[str, ...], tuple[str, ...]]:
        """(listen, connect): endpoints given on a command line replace these, as a pair."""
        return (tuple(listen), tuple(connect)) if (listen or connect) else (self.listen, self.connect)


@dataclass(frozen=True)
class RecordingSettings:
    compression: Compression = Compression.LZ4
    flush_interval_s: float = setting(1.0, check=lambda v: 0.05 <= v <= 3600)  # the chunk in progress is closed and synced at least this often


@dataclass(frozen=True)
class SessionConfig:
    name: str
    volumes: int
    probe: ProbeSettings
    sequence: SequenceSettings
    receive: ReceiveSettings
    units: tuple[UnitSettings, ...]
    sim: SimSettings
    processing: ProcessingSettings
    network: NetworkSettings
    recording: RecordingSettings
    faults: FaultSettings
    link: LinkSettings = LinkSettings()  # absent from recordings made before the link budget
    calibration: Calibration = dataclasses.field(default_factory=lambda: shipped_calibration())  # absent from recordings made before it

    def unit(self, name: str) -> UnitSettings:
        for u in self.units:
            if u.name == name:
                return u
        raise KeyError(f"no unit {name!r} in session {self.name!r}")

    @property
    def master(self) -> UnitSettings:
        return next(u for u in self.units if u.is_master)

    def to_dict(self) -> dict:
        """The validated config as plain JSON-safe data, SI units (the `config` frame)."""
        return _plain(dataclasses.asdict(self))

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), separators=(",", ":"))

    @classmethod
    def from_dict(cls, data: dict, source: str = "<config frame>") -> SessionConfig:
        """Rebuild from :meth:`to_dict` output (a recording's config), re-validating it."""
        try:
            cfg = _build(cls, _migrated(data))
            validate(cfg, source)
        except ConfigError:
            raise
        except (TypeError, KeyError, ValueError, AttributeError, IndexError, ArithmeticError) as exc:
            # a config frame's fields can be any JSON: whatever they break is this error
            raise ConfigError("config", f"not a valid session config ({type(exc).__name__}: {exc})", source) from None
        return cfg


def _migrated(data: dict) -> dict:
    """A config frame of an older version in today's shape: ``processing.echo_delay_s``
    became a key of the calibration (with the shipped calibration's other values)."""
    processing = data.get("processing") if isinstance(data, dict) else None
    if isinstance(processing, dict) and "echo_delay_s" in processing and "calibration" not in data:
        processing = dict(processing)
        delay = processing.pop("echo_delay_s")
        return {**data, "processing": processing, "calibration": {**dataclasses.asdict(shipped_calibration()), "echo_delay_s": delay}}
    return data


def _plain(value):
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


def _build(cls, data):
    """Inverse of dataclasses.asdict for our (nested, tuple-holding) settings classes."""
    if dataclasses.is_dataclass(cls):
        if not isinstance(data, dict):
            raise TypeError(f"{cls.__name__}: an object, not {type(data).__name__}")
        fields = {f.name: f for f in dataclasses.fields(cls)}
        extra = set(data) - set(fields)
        if extra:
            raise KeyError(f"unknown field(s) {sorted(extra)} in {cls.__name__}")
        hints = typing.get_type_hints(cls)
        kwargs = {}
        for name, value in data.items():
            _check_scalar(cls.__name__, name, fields[name].type, value)
            hint = hints[name]
            if isinstance(hint, type) and issubclass(hint, StrEnum):  # a choice: one of its members (ValueError)
                kwargs[name] = hint(value)
            else:
                kwargs[name] = _build(_TYPES.get((cls.__name__, name)), value)
        return cls(**kwargs)
    if cls == "units":
        return tuple(_build(UnitSettings, u) for u in data)
    if isinstance(data, list):
        return tuple(_build(None, v) for v in data)
    return data


_SCALARS = {"float": (int, float), "int": (int,), "str": (str,), "bool": (bool,)}


def _check_scalar(owner: str, name: str, annotation: str, value) -> None:
    """A field annotated as a plain scalar (optionally ``| None``) must hold one."""
    kinds = [k.strip() for k in str(annotation).split("|")]
    if not all(k in _SCALARS or k == "None" for k in kinds):
        return  # tuples, dicts, nested settings: checked by what builds and validates them
    if value is None and "None" in kinds:
        return
    if isinstance(value, bool) and "bool" not in kinds:
        raise TypeError(f"{owner}.{name}: {value!r} is not a {' or '.join(kinds)}")
    if not any(isinstance(value, _SCALARS[k]) for k in kinds if k != "None"):
        raise TypeError(f"{owner}.{name}: {value!r} is not a {' or '.join(kinds)}")


_TYPES: dict[tuple[str, str], Any] = {
    ("SessionConfig", "probe"): ProbeSettings,
    ("SessionConfig", "sequence"): SequenceSettings,
    ("SessionConfig", "receive"): ReceiveSettings,
    ("SessionConfig", "units"): "units",
    ("SessionConfig", "sim"): SimSettings,
    ("SessionConfig", "processing"): ProcessingSettings,
    ("SessionConfig", "network"): NetworkSettings,
    ("SessionConfig", "recording"): RecordingSettings,
    ("SessionConfig", "faults"): FaultSettings,
    ("SessionConfig", "link"): LinkSettings,
    ("SessionConfig", "calibration"): Calibration,
}


# --------------------------------------------------------------------------- parsing
class _Table:
    """One TOML table being read: typed getters that name the key on error."""

    def __init__(self, data: dict, path: str, source: str):
        if not isinstance(data, dict):
            raise ConfigError(path, "must be a table", source)
        self.data, self.path, self.source, self.used = data, path, source, set()

    def table(self, name: str) -> _Table:
        """The sub-table ``name`` (empty if absent), marked as a known key of this one."""
        self.used.add(name)
        return _Table(self.data.get(name, {}), self.key(name), self.source)

    def key(self, name: str) -> str:
        return f"{self.path}.{name}" if self.path else name

    def error(self, name: str, message: str) -> ConfigError:
        return ConfigError(self.key(name), message, self.source)

    def get(self, name: str, kind: Callable, default: Any = ..., check: Callable | None = None, why: str = ""):
        self.used.add(name)
        if name not in self.data:
            if default is ...:
                near = difflib.get_close_matches(name, sorted(self.data), n=1)
                hint = f"; did you misspell it as {near[0]!r}?" if near else ""
                raise self.error(name, f"missing (required{hint})")
            return default
        value = self.data[name]
        try:
            value = kind(value)
        except (TypeError, ValueError) as exc:
            raise self.error(name, f"{exc}") from None
        if check is not None and not check(value):
            raise self.error(name, f"{value!r} is out of range{': ' + why if why else ''}")
        return value

    def finish(self, allowed_extra: tuple[str, ...] = ()):
        """Unknown keys are errors; one that differs from a known key only in its unit
        suffix gets its own message, a near miss gets a suggestion."""
        known = self.used | set(allowed_extra)
        for name in self.data:
            if name in known:
                continue
            stem = name.rsplit("_", 1)[0]
            unit_match = [k for k in known if k.rsplit("_", 1)[0] == stem and "_" in k and "_" in name]
            if unit_match:
                raise self.error(name, f"wrong unit suffix: this key is {unit_match[0]!r} (SI units, unit in the name)")
            close = difflib.get_close_matches(name, sorted(known), n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise self.error(name, f"unknown key{hint}")


def load_config(path: str | Path) -> SessionConfig:
    """Read and validate a session config file (TOML)."""
    path = Path(path)
    source = str(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError("file", f"cannot read ({exc.strerror})", source) from None
    return parse_config(text, source)


SHIPPED_CALIBRATION = "calibration/default.toml"  # under acquisition/configs: made by `ulaop calibrate` (docs/results.md)


def _toml_file(path: str | Path) -> _Table:
    """A TOML file's root table; an unreadable file or bad TOML is a ConfigError naming it."""
    source = str(path)
    try:
        return _Table(tomllib.loads(Path(path).read_text(encoding="utf-8")), "", source)
    except OSError as exc:
        raise ConfigError("file", f"cannot read ({exc.strerror})", source) from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError("toml", f"not valid TOML ({exc})", source) from None


def load_calibration(path: str | Path) -> Calibration:
    """A calibration file (``ulaop calibrate``'s output): its ``[calibration]`` table."""
    root = _toml_file(path)
    root.finish(allowed_extra=("calibration",))
    return _settings(root.table("calibration"), Calibration)


@functools.cache
def shipped_calibration() -> Calibration:
    """The calibration a session uses unless its config or ``process --calibration`` gives one."""
    return load_calibration(resources.files("acquisition.configs").joinpath(SHIPPED_CALIBRATION))


def builtin_config_path(name: str) -> Path:
    """Path of a config shipped with the package (``paper``, ``phantom``, ``wire``, ``quick``)."""
    return Path(str(resources.files("acquisition.configs").joinpath(f"{name}.toml")))


def builtin_configs() -> list[str]:
    """The names of the configs shipped with the package."""
    return sorted(Path(str(f)).stem for f in resources.files("acquisition.configs").iterdir() if str(f).endswith(".toml"))


def resolve_config(arg: str | Path) -> Path:
    """A config argument as a path: a file, else the shipped config of that name
    (``paper``, not ``paper.toml``: a path that is missing stays an error)."""
    path = Path(arg)
    if path.exists() or path.suffix or path.name != str(arg):
        return path
    if str(arg) in builtin_configs():
        return builtin_config_path(str(arg))
    raise ConfigError("file", f"no such file, nor a shipped config (those are: {', '.join(builtin_configs())})", str(arg))


def parse_config(text: str, source: str = "<config>") -> SessionConfig:
    """A session config from TOML text: each table read by its own function below."""
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError("toml", f"not valid TOML ({exc})", source) from None
    root = _Table(raw, "", source)
    root.finish(allowed_extra=TABLES)  # before any table is read: a misspelt table must not pass for a missing one
    name, volumes = _session(root.table("session"))
    probe_settings = _probe(root.table("probe"))
    sequence, receive = _sequence(root.table("sequence"), root.table("receive"), probe_settings)
    cfg = SessionConfig(
        name=name,
        volumes=volumes,
        probe=probe_settings,
        sequence=sequence,
        receive=receive,
        units=_units(root, probe_settings.elements),
        sim=_settings(root.table("sim"), SimSettings),
        processing=_settings(root.table("processing"), ProcessingSettings),
        calibration=_settings(root.table("calibration"), Calibration, defaults=dataclasses.asdict(shipped_calibration())),
        network=_network(root.table("network")),
        recording=_settings(root.table("recording"), RecordingSettings),
        faults=_settings(root.table("faults"), FaultSettings),
        link=_settings(root.table("link"), LinkSettings),
    )
    root.finish()
    validate(cfg, source)
    return cfg


def _reader(hint) -> Callable:
    """How a key's value is read, from its field's type."""
    if hint in _READERS:
        return _READERS[hint]
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is types.UnionType and type(None) in args:  # X | None: None is its default
        (inner,) = (a for a in args if a is not type(None))
        return _reader(inner)
    if isinstance(hint, type) and issubclass(hint, StrEnum):
        return _choice(hint)
    if origin is tuple and len(args) == 2 and args[1] is Ellipsis:
        return _list_of(_reader(args[0]))
    if origin is tuple and len(set(args)) == 1:
        return _list_of(_reader(args[0]), len(args))
    raise TypeError(f"no config reader for a {hint}")


_READERS: dict[Any, Callable] = {
    float: _number,
    int: _integer,
    bool: _boolean,
    str: _string,
    tuple[tuple[str, int], ...]: _list_of(_unit_volume),
    tuple[tuple[str, int, int], ...]: _list_of(_unit_volume_n),
    tuple[tuple[str, int, float], ...]: _list_of(_unit_volume_s),
    dict[str, float]: lambda d: {_choice(*UNIT_NAMES)(k): _number(v) for k, v in _table(d).items()},
}


def _settings(t: _Table, cls, given: dict | None = None, defaults: dict | None = None):
    """The settings dataclass ``cls`` from table ``t``: a key per field, of the same name,
    read by the field's type (or its :func:`setting`'s ``read``), checked by its setting's
    rule, and defaulting to the field's default (or to ``defaults``; a field with neither
    is a required key). ``given`` fields are set by the caller, not keys."""
    given, defaults = given or {}, defaults or {}
    hints = typing.get_type_hints(cls)
    values = dict(given)
    for f in dataclasses.fields(cls):
        if f.name in given:
            continue
        if f.name in defaults:
            default = defaults[f.name]
        elif f.default is not dataclasses.MISSING:
            default = f.default
        elif f.default_factory is not dataclasses.MISSING:
            default = f.default_factory()
        else:
            default = ...
        rule = f.metadata
        values[f.name] = t.get(f.name, rule.get("read") or _reader(hints[f.name]), default, rule.get("check"), rule.get("why", ""))
    t.finish()
    try:
        return cls(**values)
    except ValueError as exc:  # a rule across fields (the class's __post_init__): "key: why"
        key, _, why = str(exc).partition(": ")
        raise t.error(key, why) from None


def _session(t: _Table) -> tuple[str, int]:
    name = t.get("name", _string, check=SESSION_NAME.fullmatch, why="letters, digits, '-' and '_' only (it is a zenoh key)")
    volumes = t.get("volumes", _integer, check=lambda v: v > 0)
    t.finish()
    return name, volumes


# [probe], [sequence] and [receive] default to the paper's probe and sequence here, not in
# their dataclasses: a recording must state every field of those (a config frame missing
# the pitch is refused, not given one), and they hold derived values (radians, the window).
def _probe(t: _Table) -> ProbeSettings:
    pitch = t.get("pitch_m", _number, 3.0e-4, lambda v: 0 < v < 0.01)
    grid = t.get("grid", _list_of(_integer, 2), (32, 32), lambda g: g[0] > 0 and g[1] > 0)
    layout = t.get("layout", _choice(Layout), Layout.ELEMENTS if "elements" in t.data else Layout.SPIRAL)
    if layout == Layout.SPIRAL and "elements" in t.data:
        raise t.error("elements", 'given together with layout = "spiral": choose one (layout = "elements" to use the list)')
    if layout == Layout.ELEMENTS:
        elements = t.get("elements", _list_of(_integer))
        problem = _element_problem(elements, N_ELEMENTS, grid)  # checked now: the split and the window need them
        if problem:
            raise t.error("elements", problem)
    else:
        elements = tuple(int(e) for e in probe.spiral_layout(N_ELEMENTS, grid))
    settings = ProbeSettings(
        pitch_m=pitch,
        grid=grid,
        center_frequency_hz=t.get("center_frequency_hz", _number, 3.7e6, lambda v: 1e5 <= v <= 1e8),
        elements=elements,
        max_voltage_v=t.get("max_voltage_v", _number, 50.0, lambda v: v > 0),
        element_width_m=t.get("element_width_m", _number, 0.9 * pitch, lambda v: 0 < v <= pitch),
        tx_sensitivity_pa_per_v=t.get("tx_sensitivity_pa_per_v", _number, 5.0e3, lambda v: v > 0),
        max_prf_hz=t.get("max_prf_hz", _number, ProbeSettings.max_prf_hz, lambda v: v > 0),
    )
    t.finish()
    return settings


def _sequence(t: _Table, r: _Table, probe_settings: ProbeSettings) -> tuple[SequenceSettings, ReceiveSettings]:
    """[sequence] and [receive]: the receive window (start, samples) follows from both."""
    angles_deg = t.get("angles_deg", _list_of(_list_of(_number, 2)), tuple((ax, ay) for ax in (-10.0, 0.0, 10.0) for ay in (-10.0, 0.0, 10.0)))
    if not angles_deg:
        raise t.error("angles_deg", "needs at least one transmit")
    prf = t.get("prf_hz", _number, 3000.0, lambda v: v > 0)
    cycles = t.get("pulse_cycles", _number, 3.0, lambda v: 0.5 <= v <= 32)
    voltage = t.get("voltage_v", _number, 30.0, lambda v: v > 0)
    c = t.get("sound_speed_m_s", _number, 1540.0, lambda v: 1000 <= v <= 2000)
    t.finish()
    receive = ReceiveSettings(
        fs_hz=r.get("fs_hz", _number, MASTER_CLOCK_HZ / 5, lambda v: v > 0),
        depth_m=r.get("depth_m", _list_of(_number, 2), (0.005, 0.035), lambda d: 0 <= d[0] < d[1] <= 0.3),
        half_width_m=r.get("half_width_m", _number, 7.2e-3, lambda v: 0 < v <= 0.05),
    )
    r.finish()
    angles_rad = tuple((math.radians(ax), math.radians(ay)) for ax, ay in angles_deg)
    f0 = probe_settings.center_frequency_hz
    t0, n_samples = _receive_window(probe_settings, angles_rad, f0, cycles, c, receive)
    sequence = SequenceSettings(
        angles_rad=angles_rad,
        prf_hz=prf,
        pulse_cycles=cycles,
        center_frequency_hz=f0,
        voltage_v=voltage,
        sound_speed_m_s=c,
        fs_hz=receive.fs_hz,
        t0_s=t0,
        n_samples=n_samples,
    )
    return sequence, receive


def _units(root: _Table, elements: tuple[int, ...]) -> tuple[UnitSettings, ...]:
    """[units.A] and [units.B]; a unit's elements default to its half of the array."""
    units_raw = root.data.get("units", {})
    root.used.add("units")
    if not isinstance(units_raw, dict) or set(units_raw) - set(UNIT_NAMES):
        raise ConfigError("units", f"expected tables [units.A] and [units.B], got {sorted(units_raw) if isinstance(units_raw, dict) else units_raw!r}", root.source)
    halves = probe.split_between_units(np.asarray(elements))
    units = []
    for half, name in zip(halves, UNIT_NAMES, strict=True):
        if name not in units_raw:
            raise ConfigError(f"units.{name}", "missing: a session has two units, A and B", root.source)
        t = _Table(units_raw[name], f"units.{name}", root.source)
        unit = _settings(t, UnitSettings, given={"name": name}, defaults={"elements": tuple(int(e) for e in half)})
        if unit.backend == Backend.USB and unit.serial is None:
            raise t.error("serial", 'required for backend = "usb" (the unit is found by its serial number)')
        if unit.virtual_device and unit.backend != Backend.USB:
            raise t.error("virtual_device", 'applies to backend = "usb" only (it stands in for the hardware at the USB boundary)')
        units.append(unit)
    return tuple(units)


def _network(t: _Table) -> NetworkSettings:
    network = _settings(t, NetworkSettings)
    if (network.user is None) != (network.password_file is None) or (network.user is not None and network.users_file is None):
        raise t.error("user", "user, password_file and users_file go together (zenoh user/password authentication)")
    tls = [network.tls_ca, network.tls_certificate, network.tls_private_key]
    if any(tls) and not all(tls):
        raise t.error("tls_ca", "tls_ca, tls_certificate and tls_private_key go together")
    return network


def load_network(path: str | Path) -> NetworkSettings:
    """The [network] table of a TOML file (a session config or a host's network file)."""
    return _network(_toml_file(path).table("network"))


def _element_problem(elements: tuple[int, ...], count: int, grid) -> str | None:
    n_sites = grid[0] * grid[1]
    if len(elements) != count:
        return f"expected {count} grid indices, got {len(elements)}"
    bad = [e for e in elements if not 0 <= e < n_sites]
    if bad:
        return f"grid index {bad[0]} is outside the {grid[0]} x {grid[1]} grid (0..{n_sites - 1})"
    if len(set(elements)) != count:
        dup = sorted({e for e in elements if elements.count(e) > 1})
        return f"grid indices must be unique, repeated: {dup[:8]}"
    return None


def _receive_window(probe_settings: ProbeSettings, angles_rad, f0: float, cycles: float, c: float, receive: ReceiveSettings) -> tuple[float, int]:
    directions = acoustics.plane_wave_directions(np.asarray(angles_rad))
    margin = acoustics.pulse_half_duration_s(f0, cycles)
    return acoustics.receive_window(directions, probe_settings.element_positions(), receive.depth_m, receive.half_width_m, c, margin, receive.fs_hz)


def validate(cfg: SessionConfig, source: str = "<config>") -> None:
    """Every rule that spans keys, in one place: run on a parsed file and on a config
    rebuilt from a recording alike."""

    def fail(key: str, message: str):
        raise ConfigError(key, message, source)

    probe_s, seq, units = cfg.probe, cfg.sequence, cfg.units
    problem = _element_problem(probe_s.elements, N_ELEMENTS, probe_s.grid)
    if problem:
        fail("probe.elements", problem)
    if [u.name for u in units] != list(UNIT_NAMES):
        fail("units", f"expected units A and B, got {[u.name for u in units]}")
    for u in units:
        problem = _element_problem(u.elements, CHANNELS_PER_UNIT, probe_s.grid)
        if problem:
            fail(f"units.{u.name}.elements", problem)
    roles = [u.role for u in units]
    if roles.count("master") != 1:
        fail("units.B.role" if roles[0] == Role.MASTER else "units.A.role", f"exactly one unit must be the master, got roles {roles}")
    for u in units:
        if u.is_master and (u.clock_offset_ns or u.clock_drift_ppm):
            fail(f"units.{u.name}.clock_offset_ns", "the master's clock is the reference: offset and drift apply to the slave")
    shared = set(units[0].elements) & set(units[1].elements)
    if shared:
        fail("units.B.elements", f"shares grid indices with units.A.elements: {sorted(shared)[:8]}")
    if set(units[0].elements) | set(units[1].elements) != set(probe_s.elements):
        fail("units.B.elements", "units.A.elements and units.B.elements together must be exactly probe.elements")

    if not seq.angles_rad:
        fail("sequence.angles_deg", "needs at least one transmit")
    sine_limit = acoustics.grating_lobe_free_sine(probe_s.pitch_m, seq.center_frequency_hz, seq.sound_speed_m_s)
    angle_limit = math.asin(min(1.0, max(0.0, sine_limit)))
    for i, (ax, ay) in enumerate(seq.angles_rad):
        if max(abs(ax), abs(ay)) > angle_limit:
            fail(
                "sequence.angles_deg",
                f"transmit {i} ({math.degrees(ax):g}, {math.degrees(ay):g}) deg steers beyond {math.degrees(angle_limit):.1f} deg, the grating-lobe limit of a {probe_s.pitch_m * 1e3:g} mm pitch at {seq.center_frequency_hz / 1e6:g} MHz",
            )

    proc, rx = cfg.processing, cfg.receive
    box = {"x": (-rx.half_width_m, rx.half_width_m), "y": (-rx.half_width_m, rx.half_width_m), "z": rx.depth_m}
    for axis, roi in zip("xyz", (proc.roi_x_m, proc.roi_y_m, proc.roi_z_m)):
        lo, hi = box[axis]
        if roi is not None and not (lo - 1e-9 <= roi[0] and roi[1] <= hi + 1e-9):
            fail(f"processing.roi_{axis}_m", f"[{roi[0]:g}, {roi[1]:g}] m leaves the imaged box [{lo:g}, {hi:g}] m of [receive]")
    if proc.motion_voxel_m is not None and any(m > v * (1 + 1e-9) for m, v in zip(proc.motion_voxel_m, proc.voxel_m)):
        fail("processing.motion_voxel_m", f"{list(proc.motion_voxel_m)} m is coarser than processing.voxel_m = {list(proc.voxel_m)} m on some axis (it interpolates the volume, finer or equal)")
    if proc.svd_cutoff is not None and proc.svd_cutoff[1] > proc.svd_ensemble:
        fail("processing.svd_cutoff", f"{list(proc.svd_cutoff)} reaches past processing.svd_ensemble = {proc.svd_ensemble}")

    fs = seq.fs_hz
    ratio = MASTER_CLOCK_HZ / fs
    if abs(ratio - round(ratio)) > 1e-9 * ratio or round(ratio) < 1:
        fail("receive.fs_hz", f"{fs:g} Hz is not 78.125 MHz divided by a whole number (78.125 MHz / {ratio:.4g})")
    if fs < 2.0 * seq.center_frequency_hz:
        fail("receive.fs_hz", f"{fs:g} Hz is below twice the centre frequency ({2 * seq.center_frequency_hz:g} Hz)")
    if fs != cfg.receive.fs_hz:
        fail("sequence.fs_hz", "differs from receive.fs_hz")
    window = _receive_window(probe_s, seq.angles_rad, seq.center_frequency_hz, seq.pulse_cycles, seq.sound_speed_m_s, cfg.receive)
    if (seq.t0_s, seq.n_samples) != window:
        fail("sequence.n_samples", f"({seq.t0_s}, {seq.n_samples}) does not match the receive window {window} of receive.depth_m")
    event = acoustics.event_duration_s(seq.directions(), probe_s.element_positions(), seq.sound_speed_m_s, seq.t0_s + seq.n_samples / fs)
    if event > 1.0 / seq.prf_hz:
        fail(
            "sequence.prf_hz",
            f"{seq.prf_hz:g} Hz is too high for receive.depth_m up to {cfg.receive.depth_m[1] * 1e3:g} mm: one event (round trip + firing delays) takes {event * 1e6:.1f} us, 1/PRF is {1e6 / seq.prf_hz:.1f} us (max {1.0 / event:.0f} Hz)",
        )
    problem = safety.sequence_problem(seq, probe_s)
    if problem:
        fail(*problem)
    try:
        acquisition_mode(cfg)
    except ValueError as exc:
        fail("link.mode", str(exc))


def compute_backend(cfg: SessionConfig, backend: str | None = None) -> str:
    """``"cpu"`` or ``"cuda"``: where this session's volumes are beamformed on this host
    (``backend``, or ``processing.backend``, with "auto" settled). Not part of
    :func:`validate`: a config stays valid on hosts without its GPU (a recording made on
    one is read anywhere); running it there is a :class:`ConfigError` naming the key."""
    try:
        return resolve_backend(backend or cfg.processing.backend)
    except ValueError as exc:
        raise ConfigError("processing.backend", str(exc).removeprefix("backend: ") + '; use backend = "auto" or "cpu" on this host', f"session {cfg.name!r}") from None


def acquisition_mode(cfg: SessionConfig) -> str:
    """``stream`` or ``burst``: how this session's channel data leave the units."""
    fig = derived_figures(cfg)
    return cfg.link.choose(fig["rate_per_unit_bytes_s"], fig["session_bytes"] / len(cfg.units))


# --------------------------------------------------------------------------- derived figures
def derived_figures(cfg: SessionConfig) -> dict[str, float]:
    """What the config implies for the hardware, the link and the host (SI units)."""
    seq = cfg.sequence
    bytes_per_volume_unit = seq.bytes_per_volume
    t_end = seq.t0_s + seq.n_samples / seq.fs_hz
    event = acoustics.event_duration_s(seq.directions(), cfg.probe.element_positions(), seq.sound_speed_m_s, t_end)
    return {
        "n_samples": seq.n_samples,
        "t0_s": seq.t0_s,
        "window_end_s": t_end,
        "event_duration_s": event,
        "pri_s": 1.0 / seq.prf_hz,
        "max_prf_hz": 1.0 / event,
        "volume_rate_hz": seq.volume_rate_hz,
        "bytes_per_volume_per_unit": bytes_per_volume_unit,
        "rate_per_unit_bytes_s": bytes_per_volume_unit * seq.volume_rate_hz,
        "rate_total_bytes_s": bytes_per_volume_unit * seq.volume_rate_hz * len(cfg.units),
        "session_bytes": bytes_per_volume_unit * len(cfg.units) * cfg.volumes,
        "session_duration_s": cfg.volumes / seq.volume_rate_hz,
    }


def processing_box(cfg: SessionConfig, voxel_m: tuple[float, float, float] | None = None) -> tuple[tuple[tuple[float, float], ...], tuple[int, int, int]]:
    """The processing node's box: ((x0, x1), (y0, y1), (z0, z1)) in m, first and last voxel
    centres, and its shape in voxels. ``[processing]``'s roi, by default the imaged box of
    ``[receive]``, at ``voxel_m`` (default: ``[processing]``'s)."""
    p, rx = cfg.processing, cfg.receive
    bounds = (p.roi_x_m or (-rx.half_width_m, rx.half_width_m), p.roi_y_m or (-rx.half_width_m, rx.half_width_m), p.roi_z_m or rx.depth_m)
    shape = tuple(int(round((hi - lo) / d)) + 1 for (lo, hi), d in zip(bounds, voxel_m or p.voxel_m))
    return bounds, shape


# What a recording holds beyond the channel data. Upper bounds, without compression (noisy
# channel data barely compress): a frame's JSON header and padding and MCAP's message
# record and index entry; truth, motion, pose, localizations, events and their /viz views
# per volume (tens of bubbles, a few hundred localizations); every node's status at 1 Hz.
RF_FRAME_OVERHEAD_BYTES = 2048  # + 64 per transmit: its trigger_ns and unit_clock_ns
SMALL_TOPICS_BYTES_PER_VOLUME = 16 * 1024
STATUS_BYTES_PER_S = 16 * 1024
RESULT_FRAME_OVERHEAD_BYTES = 4096  # the b-mode volume's and its three MIP images'


def expected_recording_bytes(cfg: SessionConfig, volumes: int | None = None) -> int:
    """The size a live recording of ``volumes`` (default: all) of this session may reach.

    The channel data (``derived_figures``' ``session_bytes``), their framing, the small
    topics (truth, motion, localizations, status, events) and, with ``[processing]``
    enabled, one float32 b-mode volume on the processing box and its three mono8 MIPs
    per volume (an upper bound: the live node skips volumes to keep up).
    """
    volumes = cfg.volumes if volumes is None else volumes
    seq = cfg.sequence
    per_volume = len(cfg.units) * (seq.bytes_per_volume + RF_FRAME_OVERHEAD_BYTES + 64 * seq.n_tx) + SMALL_TOPICS_BYTES_PER_VOLUME
    if cfg.processing.enabled:
        _, (nx, ny, nz) = processing_box(cfg)
        per_volume += 4 * nx * ny * nz + nz * nx + nz * ny + ny * nx + RESULT_FRAME_OVERHEAD_BYTES
    return int(volumes * per_volume + STATUS_BYTES_PER_S * volumes / seq.volume_rate_hz)
