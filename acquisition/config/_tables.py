"""Reading TOML tables: typed values, unknown and misspelt keys, ConfigError naming the
file and the dotted key; the configs and the calibration shipped with the package."""

from __future__ import annotations

import dataclasses
import difflib
import functools
import math
import re
import tomllib
import types
import typing
from collections.abc import Callable
from enum import StrEnum
from importlib import resources
from pathlib import Path
from typing import Any

from processing.calibration import Calibration

UNIT_NAMES = ("A", "B")
N_ELEMENTS = 512
SESSION_NAME = re.compile(r"^[A-Za-z0-9_-]{1,64}$")  # it becomes a zenoh key segment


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
