"""The one configuration file: TOML, typed, with defaults for every key.

``load_config(path)`` parses the file and builds frozen dataclasses; an unknown key, a wrong type
or a bad value raises ``ConfigError`` naming the file and the dotted key, so a misspelt key can
never silently fall back to a default on the robot. ``ROOMNAV__SECTION__KEY=value`` environment
variables override file values (parsed as TOML values, e.g. ``ROOMNAV__DRIVE__CHANNEL='"can1"'``
or bare words as strings).
"""

from __future__ import annotations

import dataclasses
import os
import tomllib
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

from hal.config import CameraConfig, DriveConfig, LidarConfig, ScannerFieldConfig

ENV_PREFIX = "ROOMNAV__"


class ConfigError(ValueError):
    """A configuration problem; the message names the file and the key."""


@dataclass(frozen=True, slots=True)
class LogConfig:
    level: str = "info"  # debug | info | warning | error
    format: str = "auto"  # auto (console on a terminal, JSON lines otherwise) | json | console


@dataclass(frozen=True, slots=True)
class Config:
    log: LogConfig = field(default_factory=LogConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    lidar: LidarConfig = field(default_factory=LidarConfig)
    drive: DriveConfig = field(default_factory=DriveConfig)


# Values outside these sets are rejected by name; backends are checked by the HAL registry too.
CHOICES: dict[str, tuple[str, ...]] = {
    "log.level": ("debug", "info", "warning", "error"),
    "log.format": ("auto", "json", "console"),
    "camera.backend": ("realsense", "playback", "sim"),
    "lidar.backend": ("s300", "sim"),
    "drive.backend": ("cia402", "sim"),
    "drive.interface": ("socketcan", "virtual", "pcan", "kvaser", "slcan", "socketcand"),
}


def _positive(v: Any) -> bool:
    return isinstance(v, int | float) and v > 0


# Keys whose value must be > 0 (a zero time-out or wheel radius is always a mistake).
POSITIVE: frozenset[str] = frozenset(
    {
        "camera.width",
        "camera.height",
        "camera.fps",
        "camera.timeout_s",
        "lidar.baudrate",
        "lidar.timeout_s",
        "drive.wheel_radius_m",
        "drive.track_width_m",
        "drive.max_wheel_speed",
        "drive.profile_acceleration",
        "drive.heartbeat_period_s",
        "drive.heartbeat_timeout_s",
        "drive.feedback_timeout_s",
        "drive.sdo_timeout_s",
        "lidar.fields.protective_range_m",
        "lidar.fields.protective_half_width_m",
        "lidar.fields.warning_range_m",
        "lidar.fields.warning_half_width_m",
    }
)
NODE_IDS: frozenset[str] = frozenset({"drive.left_node", "drive.right_node"})

T = TypeVar("T")


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", str(tp))


def _coerce(value: Any, tp: Any, where: str) -> Any:
    """Check ``value`` against the annotation ``tp``; ints are accepted where floats are asked."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        errors = []
        for arm in typing.get_args(tp):
            try:
                return _coerce(value, arm, where)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(f"{where}: {value!r} matches none of {tp}")
    if tp is type(None):
        if value is not None:
            raise ConfigError(f"{where}: expected nothing, got {value!r}")
        return None
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], f"{where}[{i}]") for i, v in enumerate(value))
        if len(args) != len(value):
            raise ConfigError(f"{where}: expected {len(args)} values, got {len(value)}")
        return tuple(_coerce(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(args, value, strict=True)))
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, Mapping):
            raise ConfigError(f"{where}: expected a table [{where}], got {value!r}")
        return _build(tp, value, where)  # type: ignore[arg-type]
    raise ConfigError(f"{where}: unsupported type {_type_name(tp)}")  # a bug in our dataclasses


def _build(cls: type[T], table: Mapping[str, Any], prefix: str) -> T:
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(table) - set(fields))
    if unknown:
        key = f"{prefix}.{unknown[0]}" if prefix else unknown[0]
        valid = ", ".join(sorted(fields))
        raise ConfigError(f"unknown key '{key}' (valid keys here: {valid})")
    kwargs: dict[str, Any] = {}
    for name, value in table.items():
        key = f"{prefix}.{name}" if prefix else name
        v = _coerce(value, hints[name], key)
        if key in CHOICES and v not in CHOICES[key]:
            raise ConfigError(f"{key} = {v!r} is not one of {', '.join(CHOICES[key])}")
        if key in POSITIVE and not _positive(v):
            raise ConfigError(f"{key} = {v!r} must be greater than 0")
        if key in NODE_IDS and not 1 <= v <= 127:
            raise ConfigError(f"{key} = {v!r} is not a CANopen node id (1..127)")
        kwargs[name] = v
    return cls(**kwargs)


def _env_overrides(environ: Mapping[str, str]) -> dict[str, Any]:
    """``ROOMNAV__DRIVE__CHANNEL=can1`` -> {"drive": {"channel": "can1"}}."""
    out: dict[str, Any] = {}
    for name, raw in environ.items():
        if not name.startswith(ENV_PREFIX):
            continue
        path = [p.lower() for p in name[len(ENV_PREFIX) :].split("__") if p]
        if not path:
            continue
        try:
            value = tomllib.loads(f"v = {raw}")["v"]
        except tomllib.TOMLDecodeError:
            value = raw  # a bare word is a string
        node = out
        for part in path[:-1]:
            node = node.setdefault(part, {})
        node[path[-1]] = value
    return out


def _merge(base: dict[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    merged = dict(base)
    for k, v in over.items():
        if isinstance(v, Mapping) and isinstance(merged.get(k), Mapping):
            merged[k] = _merge(dict(merged[k]), v)
        else:
            merged[k] = v
    return merged


def config_from_dict(table: Mapping[str, Any], source: str = "<config>") -> Config:
    try:
        cfg = _build(Config, table, "")
        _check_cross_keys(cfg)
        return cfg
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}") from None


def _check_cross_keys(cfg: Config) -> None:
    if cfg.drive.left_node == cfg.drive.right_node:
        raise ConfigError(f"drive.right_node = {cfg.drive.right_node} is the same node id as drive.left_node")
    if cfg.camera.backend == "playback" and not cfg.camera.playback_file:
        raise ConfigError("camera.playback_file must be set when camera.backend = 'playback'")
    f = cfg.lidar.fields
    if f.warning_range_m < f.protective_range_m:
        raise ConfigError("lidar.fields.warning_range_m must not be smaller than protective_range_m")


def load_config(path: str | Path | None = None, environ: Mapping[str, str] | None = None) -> Config:
    """Load ``path`` (or only defaults when None) with environment overrides applied."""
    table: dict[str, Any] = {}
    source = "<defaults>"
    if path is not None:
        p = Path(path)
        source = str(p)
        try:
            text = p.read_text(encoding="utf-8")
        except FileNotFoundError:
            raise ConfigError(f"{p}: no such configuration file") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise ConfigError(f"{p}: cannot read: {exc}") from None
        try:
            table = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{p}: not valid TOML: {exc}") from None
    overrides = _env_overrides(os.environ if environ is None else environ)
    if overrides:
        table = _merge(table, overrides)
        source += " (+ROOMNAV__ environment)"
    return config_from_dict(table, source)


def _default(f: dataclasses.Field[Any]) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    return f.default_factory()  # type: ignore[operator]


def iter_keys(cls: type = Config, prefix: str = "") -> list[tuple[str, str, Any]]:
    """(dotted key, type name, default) for every key: the source of docs/config.md."""
    rows: list[tuple[str, str, Any]] = []
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        key = f"{prefix}.{f.name}" if prefix else f.name
        tp = hints[f.name]
        if dataclasses.is_dataclass(tp):
            rows.extend(iter_keys(tp, key))  # type: ignore[arg-type]
        else:
            rows.append((key, _type_name(tp), _default(f)))
    return rows


__all__ = [
    "CameraConfig",
    "Config",
    "ConfigError",
    "DriveConfig",
    "LidarConfig",
    "LogConfig",
    "ScannerFieldConfig",
    "config_from_dict",
    "iter_keys",
    "load_config",
]


def _field_comments(cls: type) -> dict[str, str]:
    """The ``# why`` comment after each field in the dataclass source: the key's documentation."""
    import inspect
    import re

    comments: dict[str, str] = {}
    for line in inspect.getsource(cls).splitlines():
        m = re.match(r"\s+(\w+):[^#]*#\s*(.+)$", line)
        if m:
            comments[m.group(1)] = m.group(2).strip()
    return comments


def markdown_reference() -> str:
    """The key table of docs/config.md, generated from the dataclasses (`roomnav config docs`)."""
    lines = ["| key | type | default | meaning |", "|---|---|---|---|"]

    def walk(cls: type, prefix: str) -> None:
        hints = typing.get_type_hints(cls)
        notes = _field_comments(cls)
        for f in dataclasses.fields(cls):
            key = f"{prefix}.{f.name}" if prefix else f.name
            tp = hints[f.name]
            if dataclasses.is_dataclass(tp):
                walk(tp, key)  # type: ignore[arg-type]
                continue
            default = _default(f)
            extra = []
            if key in CHOICES:
                extra.append("one of " + ", ".join(f"`{c}`" for c in CHOICES[key]))
            if key in POSITIVE:
                extra.append("> 0")
            if key in NODE_IDS:
                extra.append("1..127")
            note = "; ".join([notes.get(f.name, ""), *extra]).strip("; ").replace("|", "\\|")
            value = str(default).lower() if isinstance(default, bool) else repr(default).replace("'", '"')
            lines.append(f"| `{key}` | {_type_name(tp)} | `{value}` | {note} |")

    walk(Config, "")
    return "\n".join(lines)
