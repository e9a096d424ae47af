"""The one config system: typed dataclasses, strict YAML loading and ``key=value`` overrides.

Every area declares its own ``@dataclass`` subclass of :class:`Config`; nested configs compose.
Loading is strict: an unknown key or a value of the wrong type raises :class:`ConfigError` naming
the file, the dotted key and what was expected. Every config checks its values when it is made,
however it is made: no float may be NaN or infinite, and each class declares the intervals of its
numeric fields in ``BOUNDS``. The same config is saved (``save_yaml``) beside every dataset and
checkpoint.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import re
import types
import typing
from pathlib import Path
from typing import Any, ClassVar, Literal, TypeVar, Union, get_args, get_origin

import yaml

from di2_trl.io import atomic_write_text

C = TypeVar("C", bound="Config")


class ConfigError(ValueError):
    """A config file, key or value is invalid; the message names which."""


@dataclasses.dataclass
class Config:
    """Base class of every config dataclass. A subclass that defines ``__post_init__`` calls
    ``super().__post_init__()``."""

    # field -> interval its value must lie in: "[1, inf)", "(0, 1)", "[0, 1]"; None values are not checked
    BOUNDS: ClassVar[dict[str, str]] = {}

    def __post_init__(self) -> None:
        name = type(self).__name__
        for f in dataclasses.fields(self):
            _check_finite(getattr(self, f.name), f"{name}.{f.name}")
        for field_name, interval in self.BOUNDS.items():
            value = getattr(self, field_name)
            if value is not None and not _in_interval(value, interval):
                raise ConfigError(f"{name}.{field_name} = {value!r} is outside {interval}: out of range")

    def to_dict(self) -> dict[str, Any]:
        return {f.name: _to_plain(getattr(self, f.name)) for f in dataclasses.fields(self)}

    @classmethod
    def from_dict(cls: type[C], data: dict[str, Any] | None, *, source: str = "<dict>", prefix: str = "") -> C:
        data = {} if data is None else data
        if not isinstance(data, dict):
            raise ConfigError(f"{source}: '{prefix or '<root>'}' must be a mapping, got {type(data).__name__}")
        hints = typing.get_type_hints(cls)
        fields = {f.name: f for f in dataclasses.fields(cls)}
        unknown = [k for k in data if k not in fields]
        if unknown:
            k = unknown[0]
            close = difflib.get_close_matches(str(k), fields, n=1)
            hint = f" (did you mean '{_join(prefix, close[0])}'?)" if close else ""
            raise ConfigError(
                f"{source}: unknown key '{_join(prefix, k)}'{hint}; valid keys: {', '.join(sorted(fields))}"
            )
        kwargs = {
            name: _coerce(hints[name], data[name], source, _join(prefix, name)) for name in fields if name in data
        }
        try:
            obj = cls(**kwargs)
        except (TypeError, ValueError) as err:
            raise ConfigError(f"{source}: invalid config '{prefix or cls.__name__}': {err}") from err
        return obj

    def replace(self: C, **changes: Any) -> C:
        merged = self.to_dict()
        merged.update({k: _to_plain(v) for k, v in changes.items()})
        return type(self).from_dict(merged, source="replace()")

    def with_overrides(self: C, overrides: list[str] | tuple[str, ...], *, source: str = "command line") -> C:
        """Apply ``a.b.c=value`` overrides; values are parsed as YAML scalars/lists."""
        data = self.to_dict()
        for item in overrides:
            if "=" not in item:
                raise ConfigError(f"{source}: override '{item}' is not of the form key=value")
            key, raw = item.split("=", 1)
            try:
                value = yaml.safe_load(raw) if raw != "" else ""
            except yaml.YAMLError as err:
                raise ConfigError(f"{source}: cannot parse value of '{key}': {err}") from err
            node = data
            parts = key.strip().split(".")
            for depth, part in enumerate(parts[:-1]):
                if not isinstance(node.get(part), dict):
                    raise ConfigError(f"{source}: unknown key '{'.'.join(parts[: depth + 1])}' in override '{item}'")
                node = node[part]
            if parts[-1] not in node:
                close = difflib.get_close_matches(parts[-1], node, n=1)
                hint = f" (did you mean '{close[0]}'?)" if close else ""
                raise ConfigError(f"{source}: unknown key '{key}' in override '{item}'{hint}")
            node[parts[-1]] = value
        return type(self).from_dict(data, source=source)

    def diff(self, other: Config) -> list[str]:
        """Dotted keys whose values differ, as ``key: mine != theirs`` lines."""
        return _diff(self.to_dict(), other.to_dict(), "")


def load_yaml(cls: type[C], path: str | Path, overrides: list[str] | tuple[str, ...] = ()) -> C:
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file not found: {path}")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as err:
        raise ConfigError(f"{path}: not valid YAML: {err}") from err
    cfg = cls.from_dict(data, source=str(path))
    return cfg.with_overrides(overrides) if overrides else cfg


def save_yaml(cfg: Config, path: str | Path) -> None:
    atomic_write_text(Path(path), yaml.safe_dump(cfg.to_dict(), sort_keys=False))


_INTERVAL = re.compile(r"^([\[(])\s*([^,\s]+)\s*,\s*([^\])\s]+)\s*([\])])$")


_DECIMAL = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?")  # a finite decimal number, nothing else


def _in_interval(value: float, interval: str) -> bool:
    m = _INTERVAL.match(interval)
    if m is None:
        raise ValueError(f"bad interval {interval!r} (want e.g. '[1, inf)')")
    lo, hi = float(m.group(2)), float(m.group(3))
    above = value >= lo if m.group(1) == "[" else value > lo
    below = value <= hi if m.group(4) == "]" else value < hi
    return above and below


def _check_finite(value: Any, where: str) -> None:
    if isinstance(value, float) and not math.isfinite(value):
        raise ConfigError(f"{where} = {value!r}: NaN and infinite values are not allowed")
    if isinstance(value, list | tuple):
        for i, v in enumerate(value):
            _check_finite(v, f"{where}[{i}]")
    elif isinstance(value, dict):
        for k, v in value.items():
            _check_finite(v, f"{where}.{k}")


def _join(prefix: str, key: str) -> str:
    return f"{prefix}.{key}" if prefix else str(key)


def _to_plain(value: Any) -> Any:
    if isinstance(value, Config):
        return value.to_dict()
    if isinstance(value, tuple | list):
        return [_to_plain(v) for v in value]
    if isinstance(value, dict):
        return {k: _to_plain(v) for k, v in value.items()}
    return value


def _diff(a: Any, b: Any, prefix: str) -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        out: list[str] = []
        for k in sorted(set(a) | set(b)):
            out += _diff(a.get(k, "<missing>"), b.get(k, "<missing>"), _join(prefix, k))
        return out
    return [] if a == b else [f"{prefix}: {a!r} != {b!r}"]


def _coerce(tp: Any, value: Any, source: str, key: str) -> Any:
    origin = get_origin(tp)
    if tp is Any:
        return value
    if origin in (Union, types.UnionType):
        args = get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(arg, value, source, key)
            except ConfigError as err:
                errors.append(str(err))
        raise ConfigError(errors[0] if errors else f"{source}: '{key}' cannot be None")
    if origin is Literal:
        choices = get_args(tp)
        if value not in choices:
            raise ConfigError(f"{source}: '{key}' = {value!r} is not one of {list(choices)}")
        return value
    if isinstance(tp, type) and issubclass(tp, Config):
        return tp.from_dict(value, source=source, prefix=key)
    if origin in (tuple, list):
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{source}: '{key}' must be a list, got {value!r}")
        args = get_args(tp)
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(args) != len(value):
                raise ConfigError(f"{source}: '{key}' must have {len(args)} items, got {len(value)}")
            items = [_coerce(a, v, source, f"{key}[{i}]") for i, (a, v) in enumerate(zip(args, value, strict=True))]
        else:
            item_tp = args[0] if args else Any
            items = [_coerce(item_tp, v, source, f"{key}[{i}]") for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{source}: '{key}' must be a mapping, got {value!r}")
        kt, vt = get_args(tp) or (Any, Any)
        return {_coerce(kt, k, source, key): _coerce(vt, v, source, f"{key}.{k}") for k, v in value.items()}
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{source}: '{key}' must be true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{source}: '{key}' must be an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, str) and _DECIMAL.fullmatch(value.strip()):
            value = float(value)  # YAML 1.1 reads 1e30 (no dot) as a string; it is a number to the user
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{source}: '{key}' must be a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{source}: '{key}' must be a string, got {value!r}")
        return value
    return value
