"""World files on disk: TOML (or JSON) -> World and back.

``load_world(name_or_path)`` reads a shipped world by name or any file, validates it and applies
a variant; ``save_world`` writes every field so that load -> save -> load gives an equal World.
Python reads TOML (tomllib) but does not write it: ``dumps_toml`` is a small writer for the
shapes a world document has (tables, arrays of tables, scalars, arrays).
"""

from __future__ import annotations

import dataclasses
import json
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from hal.sim.world import (
    WORLDS_DIR,
    Box,
    Door,
    Light,
    Lighting,
    Marking,
    Move,
    Pillar,
    Poster,
    Room,
    Shelf,
    StartPose,
    Tour,
    Variant,
    World,
    WorldError,
)
from hal.sim.world_check import validate_world

_TABLES: dict[str, type] = {
    "rooms": Room, "doors": Door, "posters": Poster, "shelves": Shelf, "pillars": Pillar,
    "boxes": Box, "markings": Marking, "starts": StartPose, "tours": Tour,
}
_KINDS: dict[type, str] = {
    Room: "room", Door: "door", Poster: "poster", Shelf: "shelf", Pillar: "pillar", Box: "box",
    Marking: "marking", StartPose: "start", Move: "move", Tour: "tour",
}
_WORLD_KEYS = (
    "name", "description", "wall_height", "wall_thickness", "door_height", "mission_time_s", "variant"
)


class _Parser:
    """Turns the decoded TOML/JSON document into dataclasses, naming the element on any error."""

    def __init__(self, source: str) -> None:
        self.source = source

    def fail(self, where: str, msg: str) -> WorldError:
        return WorldError(f"{self.source}: {where}: {msg}")

    def value(self, where: str, key: str, raw: Any, ftype: Any) -> Any:
        t = str(ftype)
        try:
            if t in ("float", "float | None"):
                if raw is None and "None" in t:
                    return None
                if isinstance(raw, bool) or not isinstance(raw, int | float):
                    raise TypeError
                return float(raw)
            if t == "int":
                if isinstance(raw, bool) or not isinstance(raw, int):
                    raise TypeError
                return raw
            if t == "str":
                if not isinstance(raw, str):
                    raise TypeError
                return raw
            if t == "bool":
                if not isinstance(raw, bool):
                    raise TypeError
                return raw
            if t.startswith("tuple[float") or t.startswith("tuple[int"):
                n = t.count(",") + 1
                if not isinstance(raw, list | tuple) or len(raw) != n:
                    raise TypeError
                conv = float if "float" in t else int
                if any(isinstance(v, bool) or not isinstance(v, int | float) for v in raw):
                    raise TypeError
                if conv is int and any(not isinstance(v, int) for v in raw):
                    raise TypeError
                return tuple(conv(v) for v in raw)
            if t == "tuple[tuple[float, float], ...]":
                if not isinstance(raw, list | tuple) or not raw:
                    raise TypeError
                pts = [self.value(where, key, p, "tuple[float, float]") for p in raw]
                return tuple(pts)
            if t == "tuple[str, ...]":
                if not isinstance(raw, list | tuple) or not all(isinstance(v, str) for v in raw):
                    raise TypeError
                return tuple(raw)
        except TypeError:
            raise self.fail(where, f"key '{key}' has a bad value {raw!r} (expected {t})") from None
        raise AssertionError(f"unhandled field type {t}")

    def record(
        self, cls: type, raw: Any, where: str, nested: Mapping[str, Any] | None = None, kind: str = ""
    ) -> Any:
        if not isinstance(raw, dict):
            raise self.fail(where, f"expected a table, got {type(raw).__name__}")
        if kind and isinstance(raw.get("name"), str):
            where = f"{kind} '{raw['name']}'"
        fields = {f.name: f for f in dataclasses.fields(cls)}
        nested = nested or {}
        for key in raw:
            if key not in fields:
                raise self.fail(where, f"unknown key '{key}' (valid: {', '.join(fields)})")
        kwargs: dict[str, Any] = {}
        for name, f in fields.items():
            if name not in raw:
                if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                    raise self.fail(where, f"missing key '{name}'")
                continue
            if name in nested:
                kwargs[name] = nested[name](raw[name], f"{where}: {name}")
            else:
                kwargs[name] = self.value(where, name, raw[name], f.type)
        return cls(**kwargs)

    def records(self, cls: type, raw: Any, where: str) -> tuple[Any, ...]:
        if not isinstance(raw, list):
            raise self.fail(where, "expected an array of tables ([[...]])")
        kind = _KINDS.get(cls, "")
        return tuple(self.record(cls, item, f"{where}[{i}]", kind=kind) for i, item in enumerate(raw))

    def lighting(self, raw: Any, where: str) -> Lighting:
        return self.record(Lighting, raw, where, {"lights": lambda r, wh: self.records(Light, r, wh)})

    def variant(self, name: str, raw: Any) -> Variant:
        where = f"variant '{name}'"
        if not isinstance(raw, dict):
            raise self.fail(where, "expected a table")
        nested = {
            "move": lambda r, wh: self.records(Move, r, wh),
            "add_boxes": lambda r, wh: self.records(Box, r, wh),
            "add_pillars": lambda r, wh: self.records(Pillar, r, wh),
            "lighting": self.lighting,
        }
        return self.record(Variant, {"name": name, **raw}, where, nested)

    def world(self, doc: Mapping[str, Any]) -> World:
        allowed = {"world", "lighting", "variants", *_TABLES}
        for key in doc:
            if key not in allowed:
                raise self.fail("file", f"unknown table '{key}' (valid: {', '.join(sorted(allowed))})")
        head = doc.get("world")
        if not isinstance(head, dict):
            raise self.fail("file", "missing [world] table")
        for key in head:
            if key not in _WORLD_KEYS:
                raise self.fail("world", f"unknown key '{key}' (valid: {', '.join(_WORLD_KEYS)})")
        wfields = {f.name: f for f in dataclasses.fields(World)}
        kwargs: dict[str, Any] = {}
        if "name" not in head:
            raise self.fail("world", "missing key 'name'")
        for key in _WORLD_KEYS:
            if key in head:
                kwargs[key] = self.value("world", key, head[key], wfields[key].type)
        for key, cls in _TABLES.items():
            if key in doc:
                kwargs[key] = self.records(cls, doc[key], key)
        if "lighting" in doc:
            kwargs["lighting"] = self.lighting(doc["lighting"], "lighting")
        variants = doc.get("variants", {})
        if not isinstance(variants, dict):
            raise self.fail("variants", "expected [variants.<name>] tables")
        kwargs["variants"] = tuple(self.variant(n, v) for n, v in variants.items())
        if "rooms" not in kwargs:
            raise self.fail("file", "no [[rooms]]")
        return World(**kwargs)


def world_path(name_or_path: str | Path) -> Path:
    """A shipped world by name ("warehouse-4") or a path to a world file."""
    p = Path(name_or_path)
    if p.suffix in (".toml", ".json") or p.exists():
        return p
    shipped = WORLDS_DIR / f"{name_or_path}.toml"
    if shipped.exists():
        return shipped
    valid = ", ".join(shipped_worlds())
    raise WorldError(f"{name_or_path}: no such world file or shipped world (shipped: {valid})")


def shipped_worlds() -> tuple[str, ...]:
    return tuple(sorted(p.stem for p in WORLDS_DIR.glob("*.toml")))


def parse_world(doc: Mapping[str, Any], source: str = "<world>") -> World:
    """Build and validate a World from a decoded document; errors start with ``source``."""
    world = _Parser(source).world(doc)
    validate_world(world, source)
    return world


def load_world(name_or_path: str | Path, variant: str | None = None) -> World:
    """Load, validate and (optionally) apply a variant. Raises WorldError naming the element."""
    path = world_path(name_or_path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise WorldError(f"{path}: cannot read: {exc.strerror}") from exc
    try:
        doc = json.loads(text) if path.suffix == ".json" else tomllib.loads(text)
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as exc:
        raise WorldError(f"{path.name}: not valid {path.suffix[1:].upper()}: {exc}") from exc
    return parse_world(doc, path.name).with_variant(variant)


# ----------------------------------------------------------------------------------- saving


def world_to_dict(world: World) -> dict[str, Any]:
    """The document ``parse_world`` reads back to an equal World (every field written)."""

    def plain(obj: Any) -> Any:
        if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
            values = {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)}
            return {k: plain(v) for k, v in values.items() if v is not None}
        if isinstance(obj, tuple | list):
            return [plain(v) for v in obj]
        return obj

    doc: dict[str, Any] = {"world": {k: getattr(world, k) for k in _WORLD_KEYS}}
    doc["lighting"] = plain(world.lighting)
    for key in _TABLES:
        items = getattr(world, key)
        if items:
            doc[key] = plain(items)
    doc["variants"] = {v.name: {k: x for k, x in plain(v).items() if k != "name"} for v in world.variants}
    return doc


def save_world(world: World, path: str | Path) -> None:
    """Write ``world`` as TOML (or JSON when the path ends in .json)."""
    p = Path(path)
    doc = world_to_dict(world)
    text = json.dumps(doc, indent=1) if p.suffix == ".json" else dumps_toml(doc)
    p.write_text(text, encoding="utf-8")


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)  # a JSON string is a valid TOML basic string
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def _is_table_list(v: Any) -> bool:
    return isinstance(v, list) and bool(v) and all(isinstance(x, dict) for x in v)


def _toml_table(lines: list[str], path: str, table: Mapping[str, Any], array: bool) -> None:
    lines.append(f"[[{path}]]" if array else f"[{path}]")
    subs = []
    for k, v in table.items():
        if isinstance(v, dict) or _is_table_list(v):
            subs.append((k, v))
        else:
            lines.append(f"{k} = {_toml_value(v)}")
    for k, v in subs:
        if isinstance(v, dict):
            _toml_table(lines, f"{path}.{k}", v, False)
        else:
            for item in v:
                _toml_table(lines, f"{path}.{k}", item, True)


def dumps_toml(doc: Mapping[str, Any]) -> str:
    """A small TOML writer for world documents (tables, arrays of tables, scalars, arrays)."""
    lines: list[str] = []
    for key, value in doc.items():
        if key == "variants":
            for vname, vdoc in value.items():
                lines.append("")
                _toml_table(lines, f"variants.{json.dumps(vname)}", vdoc, False)
        elif isinstance(value, dict):
            lines.append("")
            _toml_table(lines, key, value, False)
        else:
            for item in value:
                lines.append("")
                _toml_table(lines, key, item, True)
    return "\n".join(lines).lstrip() + "\n"
