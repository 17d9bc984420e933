"""Fuzzing the inputs that come from outside the process (issue #8, "Bad input"); docs/reliability.md.

Four targets, each a parser or loader with a documented way of refusing bad input:

* ``s300``: ``hal.sick_s300.S300Parser.feed`` on scanner bytes in any chunking. It must never raise:
  a bad telegram is counted (CRC, truncation, format) and its bytes skipped;
* ``control``: ``app.control.parse_request`` (and ``decode_image`` for a goal picture) on one
  request line, and, for one input in ``SERVER_EVERY``, ``ControlServer`` on raw bytes over its UNIX
  socket. Refusals are ``ProtocolError`` with a known code and a message;
* ``map``: ``app.topomap.load_map`` on a map directory whose ``map.json`` (or one small image) is
  mutated; refusals are ``MapError`` naming the map directory;
* ``config``: ``app.config.load_config`` on a mutated TOML file and ``ROOMNAV__`` environment;
  refusals are ``ConfigError`` naming the file.

Every input is derived from (seed, target, index) alone: a corpus entry of valid inputs, a stack of
random mutations (bit flips, byte insert/delete, truncation, splicing, huge numbers, wrong types,
deep nesting, random unicode, and, for JSON and TOML, mutations of the parsed tree: field swaps,
renames, deletions, duplicate keys). So a run is deterministic for a seed whatever ``jobs`` is,
and any input is reproduced from its index. Outcomes: ``accepted``, ``rejected`` (the documented
refusal with a message), ``crash`` (any other exception, or a property of the result broken:
a scan of the wrong length, a config holding NaN, an error that does not name the file) and
``hang`` (more than ``HANG_CPU_S`` of CPU, or ``ABORT_S`` of wall time, for one input). Each crash
signature (exception type and where it was raised) keeps a few reproducers in the output folder:
``<name>.bin`` (the input), ``<name>.json`` (the rest of it and the traceback) and ``<name>.py``.

Only the standard library and numpy drive the fuzzing; the code under test brings its own imports.
"""

from __future__ import annotations

import base64
import contextlib
import dataclasses
import datetime as dt
import json
import math
import mmap
import multiprocessing
import os
import random
import re
import shutil
import signal
import socket
import tempfile
import threading
import time
import tomllib
import traceback
import zlib
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import numpy as np

TARGETS: Final = ("s300", "control", "map", "config")
# How `--target all --inputs N` splits N: by the measured rates (docs/reliability.md), so that the
# slow loaders still get a meaningful share (10^6 inputs: 46 minutes on the shared 2-core machine).
SHARES: Final[Mapping[str, float]] = {"s300": 0.4, "control": 0.3, "config": 0.2, "map": 0.1}
HANG_CPU_S: Final = 1.0  # an input that costs more CPU than this is a hang (CPU: robust to a loaded machine)
ABORT_S: Final = 10.0  # an input still running after this much wall time is stopped and counted as a hang
SERVER_EVERY: Final = 25  # one control input in this many goes through the real socket server
CHUNK: Final = 500  # inputs per work item: the unit of --jobs scheduling and of progress reports
KEEP_PER_SIGNATURE: Final = 3  # reproducers saved per distinct crash
REPO: Final = Path(__file__).resolve().parent.parent
DEMO_MAP: Final = Path(__file__).resolve().parent / "demo_maps" / "warehouse-4"

ACCEPTED, REJECTED, CRASH, HANG = "accepted", "rejected", "crash", "hang"


class CorpusError(RuntimeError):
    """A valid input of the corpus was not accepted: the corpus (or the code) is broken."""


class PropertyViolation(Exception):
    """The target returned, but what it returned (or the error it raised) breaks its contract."""


class _Abort(BaseException):
    """Raised by SIGALRM into an input that runs past ABORT_S (a BaseException: no handler eats it)."""


@dataclass(frozen=True, slots=True)
class FuzzInput:
    """One input: its bytes, target-specific knobs (JSON-serialisable) and how it was made."""

    data: bytes
    meta: Mapping[str, Any] = field(default_factory=dict)
    how: str = ""


# ------------------------------------------------------------------------------- byte mutators

_INTERESTING_BYTES = (0x00, 0x01, 0x7F, 0x80, 0xFE, 0xFF, 0x0A, 0x0D, 0x22, 0x5C, 0x7B, 0x5B)
_HUGE_NUMBERS = (
    "9" * 5000,  # past int()'s 4300-digit limit: ValueError, not a parse error
    "1" * 400,  # fits an int, overflows a float
    "1e99999",
    "-1e99999",
    "1e-99999",
    "18446744073709551616",
    "-9223372036854775809",
    "4294967296",
    "65536",
    "-0",
    "0x7fffffff",
    "1_000",
    "00012",
    ".5",
    "nan",
    "inf",
    "-inf",
    "NaN",
    "Infinity",
)
_UNICODE = (
    "\u0000",
    "\u001f",
    "\u007f",
    "\u00e9",
    "\u0434\u043e\u043a",
    "\u202e",  # right-to-left override
    "\ufeff",  # byte order mark
    "\uffff",
    "\U0001f916",
    "\u0663\u0660",  # Arabic-Indic digits: int() reads them
    "e\u0301",  # combining accent
)
_INVALID_UTF8 = (b"\xff", b"\xc3", b"\xed\xa0\x80", b"\xf4\x90\x80\x80", b"\xc0\xaf", b"\x80")


def _rand_bytes(rng: random.Random, n: int) -> bytes:
    return rng.getrandbits(8 * n).to_bytes(n, "little") if n > 0 else b""


def _random_unicode(rng: random.Random) -> str:
    if rng.random() < 0.5:
        return rng.choice(_UNICODE)
    # Any code point but the surrogates (a str with those cannot be encoded to UTF-8 at all).
    out = []
    for _ in range(rng.randint(1, 8)):
        cp = rng.randrange(0x20, 0x110000)
        out.append(chr(cp if not 0xD800 <= cp < 0xE000 else 0xFFFD))
    return "".join(out)


def _flip_bits(rng: random.Random, b: bytearray) -> str:
    for _ in range(rng.randint(1, 8)):
        i = rng.randrange(len(b))
        b[i] ^= 1 << rng.randrange(8)
    return "bitflip"


def _set_bytes(rng: random.Random, b: bytearray) -> str:
    for _ in range(rng.randint(1, 4)):
        b[rng.randrange(len(b))] = (
            rng.choice(_INTERESTING_BYTES) if rng.random() < 0.6 else rng.randrange(256)
        )
    return "setbyte"


def _insert_bytes(rng: random.Random, b: bytearray) -> str:
    i = rng.randrange(len(b) + 1)
    b[i:i] = _rand_bytes(rng, rng.choice((1, 2, 4, rng.randint(1, 64))))
    return "insert"


def _delete_bytes(rng: random.Random, b: bytearray) -> str:
    i = rng.randrange(len(b))
    del b[i : i + rng.choice((1, 2, 4, rng.randint(1, 64)))]
    return "delete"


def _truncate(rng: random.Random, b: bytearray) -> str:
    del b[rng.randrange(len(b)) :]
    return "truncate"


def _duplicate(rng: random.Random, b: bytearray) -> str:
    i = rng.randrange(len(b))
    j = min(len(b), i + rng.randint(1, 256))
    b[j:j] = b[i:j]
    return "duplicate"


def _insert_text(rng: random.Random, b: bytearray, tokens: Sequence[bytes]) -> str:
    i = rng.randrange(len(b) + 1)
    b[i:i] = rng.choice(tokens)
    return "token"


def _insert_unicode(rng: random.Random, b: bytearray) -> str:
    i = rng.randrange(len(b) + 1)
    b[i:i] = _random_unicode(rng).encode("utf-8") if rng.random() < 0.7 else rng.choice(_INVALID_UTF8)
    return "unicode"


def mutate_bytes(
    rng: random.Random,
    data: bytes,
    *,
    tokens: Sequence[bytes] = (),
    donors: Sequence[bytes] = (),
    max_len: int = 1 << 16,
) -> tuple[bytes, str]:
    """A stack of 1..~6 byte-level mutations of ``data``; returns the bytes and what was done."""
    b = bytearray(data)
    done = []
    for _ in range(1 + min(5, int(rng.expovariate(0.8)))):
        if not b:
            b += _rand_bytes(rng, rng.randint(1, 16))
            done.append("fill")
            continue
        r = rng.random()
        if r < 0.18:
            done.append(_flip_bits(rng, b))
        elif r < 0.32:
            done.append(_set_bytes(rng, b))
        elif r < 0.44:
            done.append(_insert_bytes(rng, b))
        elif r < 0.56:
            done.append(_delete_bytes(rng, b))
        elif r < 0.62:
            done.append(_truncate(rng, b))
        elif r < 0.70:
            done.append(_duplicate(rng, b))
        elif r < 0.80 and donors:  # splice: our head, another input's tail
            other = rng.choice(donors)
            i, j = rng.randrange(len(b) + 1), rng.randrange(len(other) + 1)
            b = b[:i] + other[j:]
            done.append("splice")
        elif r < 0.92 and tokens:
            done.append(_insert_text(rng, b, tokens))
        else:
            done.append(_insert_unicode(rng, b))
    return bytes(b[:max_len]), "+".join(done)


# ------------------------------------------------------------------- JSON and TOML trees, mutated


class Raw:
    """Text written as it is into a serialised document: huge numbers, deep nesting, bad tokens.

    Not a str subclass, so that ``json.dumps`` hands it to ``default`` instead of quoting it."""

    __slots__ = ("text",)

    def __init__(self, text: str) -> None:
        self.text = text

    def __str__(self) -> str:
        return self.text


class Pairs:
    """An object whose keys may repeat (a dict cannot hold a duplicate key)."""

    __slots__ = ("items",)

    def __init__(self, items: Sequence[tuple[str, Any]]) -> None:
        self.items = list(items)


def _deep(rng: random.Random, kind: str) -> Raw:
    depth = rng.choice((50, 500, 1000, 3000, 20000))
    if kind == "toml-table":
        return Raw("{a = " * depth + "1" + "}" * depth)
    if kind == "json-object":
        return Raw('{"a": ' * depth + "1" + "}" * depth)
    return Raw("[" * depth + "]" * depth)


def _interesting_value(rng: random.Random, toml: bool) -> Any:
    """A value of some other type or an extreme of its own: what a hand-edited file may hold."""
    r = rng.random()
    if r < 0.08:
        return _deep(
            rng, rng.choice(("toml-table", "array")) if toml else rng.choice(("json-object", "array"))
        )
    if r < 0.22:
        return Raw(rng.choice(_HUGE_NUMBERS))
    choices: list[Any] = [
        True,
        False,
        0,
        -1,
        1,
        2**31,
        2**63,
        -(2**63),
        10**400,
        1e308,
        -1e308,
        5e-324,
        -0.0,
        math.nan,
        math.inf,
        -math.inf,
        "",
        " ",
        "x" * rng.choice((64, 65, 128, 300, 5000)),
        _random_unicode(rng),
        "../../etc/passwd",
        "images/../map.json",
        [],
        {},
        [1, "a", None if not toml else 2.5],
        {"a": 1},
    ]
    if not toml:
        choices.append(None)
    else:
        choices += [dt.datetime(1979, 5, 27, 7, 32, tzinfo=dt.UTC), dt.date(1, 1, 1), dt.time(23, 59, 59)]
    return rng.choice(choices)


def _tweak(rng: random.Random, value: Any, toml: bool) -> Any:
    """A value near ``value``: its number moved, its string changed, its list resized."""
    if isinstance(value, bool):
        return not value
    if isinstance(value, int):
        near = [value + 1, value - 1, -value, value * 2**32, 0, str(value)]
        if abs(value) < 2**1000:  # a float() of a larger int overflows
            near.append(float(value))
        return rng.choice(near)
    if isinstance(value, float):
        return rng.choice(
            (value * 1e300, -value, value + 1e-9, int(value) if math.isfinite(value) else 0, 0.0)
        )
    if isinstance(value, str):
        if not value:
            return _random_unicode(rng)
        raw = value.encode("utf-8", "surrogatepass")
        mutated, _ = mutate_bytes(rng, raw, max_len=4096)
        return mutated.decode("utf-8", "replace")
    if isinstance(value, list):
        if not value:
            return [_interesting_value(rng, toml)]
        r = rng.random()
        if r < 0.3:
            return []
        if r < 0.6:
            return value + value[: rng.randint(1, len(value))]
        if r < 0.8:
            return list(reversed(value))
        return value[: rng.randrange(len(value))]
    return _interesting_value(rng, toml)


def _children(node: Any) -> list[Any]:
    if isinstance(node, dict):
        return list(node)
    if isinstance(node, list):
        return list(range(len(node)))
    return []


def _descend(rng: random.Random, root: Any) -> list[Any]:
    """A random path from the root: stop early with some probability, always at a leaf."""
    path: list[Any] = []
    node = root
    while True:
        keys = _children(node)
        if not keys or (path and rng.random() < 0.25):
            return path
        key = rng.choice(keys)
        path.append(key)
        node = node[key]


def _get(root: Any, path: Sequence[Any]) -> Any:
    for key in path:
        root = root[key]
    return root


def _replace(root: Any, path: Sequence[Any], make: Callable[[Any], Any]) -> Any:
    """A copy of ``root`` with the node at ``path`` replaced by ``make(node)``; only the containers on
    the path are copied, the rest is shared (the corpus trees are never changed in place)."""
    if not path:
        return make(root)
    key = path[0]
    if isinstance(root, dict):
        out_d = dict(root)
        out_d[key] = _replace(root[key], path[1:], make)
        return out_d
    out_l = list(root)
    out_l[key] = _replace(root[key], path[1:], make)
    return out_l


def _const(value: Any) -> Callable[[Any], Any]:
    return lambda _old: value


def _delete_child(node: Any, rng: random.Random) -> Any:
    if isinstance(node, dict) and node:
        out = dict(node)
        del out[rng.choice(list(out))]
        return out
    if isinstance(node, list) and node:
        out_l = list(node)
        del out_l[rng.randrange(len(out_l))]
        return out_l
    return node


def _all_keys(root: Any, limit: int = 400) -> list[str]:
    keys: list[str] = []
    stack = [root]
    while stack and len(keys) < limit:
        node = stack.pop()
        if isinstance(node, dict):
            keys += node
            stack += node.values()
        elif isinstance(node, list):
            stack += node
    return keys or ["a"]


def mutate_tree(rng: random.Random, root: Any, *, toml: bool, donors: Sequence[Any] = ()) -> tuple[Any, str]:
    """A stack of structure-aware mutations of a parsed JSON or TOML document."""
    done = []
    for _ in range(1 + min(4, int(rng.expovariate(1.0)))):
        path = _descend(rng, root)
        r = rng.random()
        if r < 0.25:
            root = _replace(root, path, lambda _v: _interesting_value(rng, toml))
            done.append("value")
        elif r < 0.45:
            root = _replace(root, path, lambda v: _tweak(rng, v, toml))
            done.append("tweak")
        elif r < 0.55 and path:
            root = _replace(root, path[:-1], lambda parent: _delete_child(parent, rng))
            done.append("delete")
        elif r < 0.62 and path and isinstance(_get(root, path[:-1]), dict):
            # A key renamed: to another key of the document (a field in the wrong place) or to junk.
            keys = _all_keys(root)

            def rename(parent: dict[str, Any], old: Any = path[-1], keys: list[str] = keys) -> dict[str, Any]:
                new = rng.choice(keys) if rng.random() < 0.6 else _random_unicode(rng)
                return {(new if k == old else k): v for k, v in parent.items()}

            root = _replace(root, path[:-1], rename)
            done.append("rename")
        elif r < 0.70 and path and isinstance(_get(root, path[:-1]), dict):

            def duplicate(parent: dict[str, Any], key: Any = path[-1]) -> Pairs:
                return Pairs([*parent.items(), (key, _interesting_value(rng, toml))])

            root = _replace(root, path[:-1], duplicate)
            done.append("dupkey")
        elif r < 0.80:
            # Field swap: the values of two nodes exchanged (a room's name where an image id goes).
            other = _descend(rng, root)
            a, b = _get(root, path), _get(root, other)
            if path != other and path[: len(other)] != other and other[: len(path)] != path:
                root = _replace(_replace(root, path, _const(b)), other, _const(a))
            done.append("swap")
        elif r < 0.88 and donors:
            donor = rng.choice(donors)
            sub = _get(donor, _descend(rng, donor))
            root = _replace(root, path, _const(sub))
            done.append("graft")
        elif r < 0.94 and isinstance(_get(root, path), list):
            root = _replace(root, path, lambda v: _tweak(rng, v, toml))
            done.append("list")
        else:
            root = _replace(root, path, lambda _v: {_random_unicode(rng): _interesting_value(rng, toml)})
            done.append("table")
    return root, "+".join(done)


_MARK = "\x00\x01"  # around placeholders; json.dumps writes it as \u0000\u0001
_PLACEHOLDER = re.compile(r'"\\u0000\\u0001R(\d+)\\u0001\\u0000"|\\u0000\\u0001K\d+\\u0001\\u0000')


def dump_json(node: Any, indent: int | None = None) -> str:
    """JSON text of a tree that may hold ``Raw``, ``Pairs`` and non-finite floats (as NaN, Infinity).

    ``json.dumps`` does the work (its C encoder is ~10x a Python walk); ``Raw`` and ``Pairs`` go
    through ``default`` as placeholders (a raw text's index; keys made unique by a prefix), which
    are put back or stripped in the text afterwards."""
    raws: list[str] = []

    def default(v: Any) -> Any:
        if isinstance(v, Raw):
            raws.append(v.text)
            return f"{_MARK}R{len(raws) - 1}{_MARK[::-1]}"
        if isinstance(v, Pairs):
            return {f"{_MARK}K{i}{_MARK[::-1]}{k}": x for i, (k, x) in enumerate(v.items)}
        if isinstance(v, dt.date | dt.time):
            return v.isoformat()
        raise TypeError(f"cannot serialise {type(v).__name__}")

    text = json.dumps(node, default=default, indent=indent)

    def put_back(m: re.Match[str]) -> str:
        return raws[int(m.group(1))] if m.group(1) is not None else ""

    return _PLACEHOLDER.sub(put_back, text) if "\\u0000\\u0001" in text else text


_BARE_KEY = frozenset("ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789_-")


def _toml_key(key: Any) -> str:
    k = str(key)
    return k if k and set(k) <= _BARE_KEY else json.dumps(k)


def _toml_value(v: Any) -> str:
    if isinstance(v, Raw):
        return v.text
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        return repr(v) if math.isfinite(v) else ("inf" if v > 0 else "-inf")
    if isinstance(v, int | str):
        return json.dumps(v)  # JSON string escapes are TOML basic-string escapes
    if isinstance(v, dt.date | dt.time):
        return v.isoformat()
    if v is None:
        return '""'  # TOML has no null; the nearest thing a person would write
    if isinstance(v, Pairs | dict):
        items = v.items if isinstance(v, Pairs) else list(v.items())
        return "{" + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in items) + "}"
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return json.dumps(str(v))


def dump_toml(doc: Any) -> str:
    """TOML text of a tree (tables as ``[a.b]`` sections, tables in arrays inline); ``Raw`` as is."""
    if not isinstance(doc, dict | Pairs):
        return f"value = {_toml_value(doc)}\n"  # the root of a TOML file is always a table
    lines: list[str] = []

    def table(prefix: list[str], node: Any) -> None:
        items = node.items if isinstance(node, Pairs) else list(node.items())
        scalars = [(k, v) for k, v in items if not isinstance(v, dict | Pairs)]
        subtables = [(k, v) for k, v in items if isinstance(v, dict | Pairs)]
        if prefix and (scalars or not subtables):
            lines.append("[" + ".".join(_toml_key(p) for p in prefix) + "]")
        lines.extend(f"{_toml_key(k)} = {_toml_value(v)}" for k, v in scalars)
        for k, v in subtables:
            table([*prefix, str(k)], v)

    table([], doc)
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------------- the targets


def _input_rng(seed: int, target: str, index: int) -> random.Random:
    """The generator of input ``index``: a function of (seed, target, index) only."""
    return random.Random((seed * 0x9E3779B1 + zlib.crc32(target.encode())) * 2**40 + index)


class Target:
    """A parser or loader under fuzz: ``generate`` makes input ``i``, ``execute`` runs it."""

    name = ""

    def __init__(self, workdir: Path) -> None:
        self.workdir = workdir
        workdir.mkdir(parents=True, exist_ok=True)

    def corpus(self) -> list[FuzzInput]:
        raise NotImplementedError

    def generate(self, rng: random.Random) -> FuzzInput:
        raise NotImplementedError

    def execute(self, inp: FuzzInput) -> str:
        """ACCEPTED or REJECTED; any exception (or PropertyViolation) is a crash."""
        raise NotImplementedError

    def close(self) -> None:
        """Release what the target holds (sockets, threads); the work folder is removed by the caller."""


# -- S300 telegrams


def _s300_telegrams() -> list[tuple[str, bytes]]:
    """Real telegrams from the scanner emulator: rooms and boxes in view, each protocol and size rule."""
    from hal.sick_s300 import BEAMS, PROTOCOL_1_02, PROTOCOL_1_03, SizeRule, beam_angles
    from hal.sim.s300_emulator import S300Emulator, box_scene_ranges, room_walls

    angles = beam_angles()
    scenes = [
        room_walls(3.0, 2.0),
        [*room_walls(6.0, 1.5), (0.3, -0.2, 0.6, 0.2)],  # a box inside the protective field
        [*room_walls(40.0, 40.0), (1.0, 0.5, 1.4, 0.9)],  # far walls: many beams at the maximum
    ]
    out: list[tuple[str, bytes]] = []
    variants: list[tuple[str, dict[str, Any]]] = [
        ("1.03", {}),
        ("1.02", {"protocol_version": PROTOCOL_1_02}),
        ("1.03-nofields", {"protocol_version": PROTOCOL_1_03, "size_rule": SizeRule.PROTOCOL_1_03_NO_FIELDS}),
        ("noise", {"noise_std_m": 0.02, "seed": 3}),
        ("wrap", {"first_scan_number": 0xFFFFFFFF}),
    ]
    for name, kwargs in variants:
        emu = S300Emulator(None, **kwargs)
        for i, boxes in enumerate(scenes):
            out.append((f"{name}-scene{i}", emu.emit(box_scene_ranges(angles, boxes))))
    lockout = S300Emulator(None)
    lockout.status = 0x0100
    out.append(("lockout", lockout.emit(np.full(BEAMS, 2.0))))
    short = S300Emulator(None)
    out.append(("271-beams", short.emit(np.linspace(0.1, 30.0, 271))))  # for the any-length parser
    return out


class S300Target(Target):
    """``S300Parser.feed`` over a byte stream cut into chunks (one feed, byte by byte, random cuts)."""

    name = "s300"
    PARSERS = ("default", "default", "default", "any", "rule")  # the robot's parser most often

    def __init__(self, workdir: Path) -> None:
        super().__init__(workdir)
        self.telegrams = _s300_telegrams()
        self.streams = [t for _, t in self.telegrams]
        self._corpus = [
            FuzzInput(t, {"parser": "default", "chunking": "one"}, n) for n, t in self.telegrams[:-1]
        ]
        stream = b"".join(self.streams[:3])
        self._corpus.append(
            FuzzInput(stream, {"parser": "default", "chunking": "random", "cut_seed": 1}, "three")
        )
        self._corpus.append(FuzzInput(self.streams[-1], {"parser": "any", "chunking": "bytes"}, "271-beams"))
        self.tokens = (
            b"\x00\x00\x00\x00",
            b"\xff\x07",
            b"\xff\x08",
            b"\xbb\xbb",
            b"\xaa\xaa",
            b"\x03\x01",
            b"\x02\x01",
            b"\x00\x00\x00\x00\x00\x00\x02\x2a\xff\x07\x03\x01",
        )

    def corpus(self) -> list[FuzzInput]:
        return self._corpus

    def generate(self, rng: random.Random) -> FuzzInput:
        parts = [rng.choice(self.streams) for _ in range(rng.choice((1, 1, 2, 3)))]
        if rng.random() < 0.3:  # a noisy line: garbage between telegrams
            parts.insert(rng.randrange(len(parts) + 1), _rand_bytes(rng, rng.randint(1, 200)))
        data = b"".join(parts)
        how = []
        r = rng.random()
        if r < 0.35:
            data, h = self._field_mutation(rng, data)
            how.append(h)
        if r > 0.2:
            data, h = mutate_bytes(rng, data, tokens=self.tokens, donors=self.streams, max_len=8192)
            how.append(h)
        if rng.random() < 0.03:
            data = bytes([rng.choice((0x00, 0xFF))]) * rng.randint(1, 6000)  # a line stuck at 0 or 1
            how = ["stuck"]
        meta = {
            "parser": rng.choice(self.PARSERS),
            # Byte by byte is the slowest way through (the header is re-read on every byte): 1 in 20.
            "chunking": "bytes"
            if rng.random() < 0.05 and len(data) < 2500
            else rng.choice(("one", "random")),
            "cut_seed": rng.randrange(2**32),
        }
        return FuzzInput(data, meta, "+".join(how))

    def _field_mutation(self, rng: random.Random, data: bytes) -> tuple[bytes, str]:
        """A header field or measurement word of one telegram set to an edge value, its CRC often
        recomputed so that the parser looks past the CRC at the field itself."""
        from hal.sick_s300 import crc16_ccitt_false

        b = bytearray(data)
        starts = []
        i = b.find(b"\0\0\0\0")
        while 0 <= i < len(b) - 23:
            if b[i + 8] == 0xFF:
                starts.append(i)
            i = b.find(b"\0\0\0\0", i + 1)
        if not starts:
            return data, "field-none"
        at = rng.choice(starts)
        offset, width, name = rng.choice(
            (
                (6, 2, "size"),
                (9, 1, "address"),
                (10, 2, "version"),
                (12, 2, "status"),
                (14, 4, "scan"),
                (18, 2, "telegram"),
                (20, 2, "block"),
                (22, 2, "field"),
                (4, 2, "blockno"),
                (24 + 2 * rng.randrange(541), 2, "word"),
            )
        )
        edge = rng.choice(
            (
                0,
                1,
                2 ** (8 * width) - 1,
                2 ** (8 * width - 1),
                rng.getrandbits(8 * width),
                0x0201,
                0x0301,
                0xAAAA,
                0xCCCC,
                0x022A,
                0x0225,
                0x0227,
                541,
                0xFFFF,
            )
        )
        value = edge & (2 ** (8 * width) - 1)
        order = "little" if name == "word" else "big"
        if at + offset + width <= len(b):
            b[at + offset : at + offset + width] = value.to_bytes(width, order)
        if rng.random() < 0.75:  # recompute the CRC where the (possibly new) size word puts it
            size = int.from_bytes(b[at + 6 : at + 8], "big")
            total = 2 * size + rng.choice((4, 14, 8))  # the three size rules' overheads
            end = at + total
            if total > 24 and end <= len(b):
                b[end - 2 : end] = crc16_ccitt_false(b, at + 4, end - 2).to_bytes(2, "little")
                name += "+crc"
        return bytes(b), f"field-{name}"

    def execute(self, inp: FuzzInput) -> str:
        from hal.sick_s300 import BEAMS, MAX_RANGE_M, MAX_TELEGRAM_BYTES, S300Parser, SizeRule, beam_angles

        kind = inp.meta.get("parser", "default")
        if kind == "any":
            parser = S300Parser(address=None, expected_beams=None)
        elif kind == "rule":
            parser = S300Parser(size_rule=SizeRule.PROTOCOL_1_03)
        else:
            parser = S300Parser()
        data = inp.data
        scans = []
        for i, chunk in enumerate(
            _chunks(data, str(inp.meta.get("chunking", "one")), inp.meta.get("cut_seed", 0))
        ):
            scans += parser.feed(chunk, float(i))
            if parser.buffered > MAX_TELEGRAM_BYTES:
                raise PropertyViolation(f"parser holds {parser.buffered} bytes (> {MAX_TELEGRAM_BYTES})")
        st = parser.stats
        if st.bytes_in != len(data) or st.bytes_in != st.bytes_parsed + st.bytes_skipped + parser.buffered:
            raise PropertyViolation(
                f"bytes unaccounted: in {st.bytes_in} of {len(data)}, parsed {st.bytes_parsed}, "
                f"skipped {st.bytes_skipped}, buffered {parser.buffered}"
            )
        for s in scans:
            n = s.ranges.shape[0]
            if kind != "any" and n != BEAMS:
                raise PropertyViolation(f"scan {s.scan_number} has {n} beams")
            if not (s.angles.shape == s.protective.shape == s.warning.shape == s.reflector.shape == (n,)):
                raise PropertyViolation(f"scan {s.scan_number}: arrays of different lengths")
            if not np.array_equal(s.angles, beam_angles(n)) or n == 0:
                raise PropertyViolation(f"scan {s.scan_number}: wrong beam angles")
            if not (np.all(np.isfinite(s.ranges)) and s.ranges.min() >= 0 and s.ranges.max() <= MAX_RANGE_M):
                raise PropertyViolation(f"scan {s.scan_number}: ranges outside 0..{MAX_RANGE_M} m")
        if kind != "any" and inp.meta.get("chunking") != "one":
            # With a fixed beam count one size word fits one rule, so how the bytes were cut must
            # not change which scans come out.
            whole = S300Parser(size_rule=parser.size_rule).feed(data, 0.0)
            if [_scan_key(s) for s in whole] != [_scan_key(s) for s in scans]:
                raise PropertyViolation(f"chunking changed the scans: {len(whole)} whole, {len(scans)} cut")
        if scans and st.rejected == 0 and st.bytes_skipped == 0 and parser.buffered == 0:
            return ACCEPTED
        return REJECTED  # bad telegrams counted and skipped: the parser's documented refusal


def _scan_key(s: Any) -> tuple[Any, ...]:
    return (
        s.scan_number,
        s.telegram_number,
        s.status,
        s.protocol_version,
        s.ranges.tobytes(),
        s.protective.tobytes(),
        s.warning.tobytes(),
        s.reflector.tobytes(),
    )


def _chunks(data: bytes, how: str, cut_seed: int) -> Iterator[bytes]:
    if how == "bytes":
        for i in range(len(data)):
            yield data[i : i + 1]
        return
    if how == "random":
        rng = random.Random(cut_seed)
        pos = 0
        while pos < len(data):
            step = rng.choice((1, 2, 3, 7, 24, 100, 1091, 1108, rng.randint(1, 4096)))
            yield data[pos : pos + step]
            pos += step
        return
    yield data


# -- the control protocol


PROTOCOL_CODES: Final = frozenset(
    {
        "bad_json",
        "bad_request",
        "unsupported_version",
        "unknown_op",
        "unknown_field",
        "bad_image",
        "too_large",
    }
)
SERVER_MAX_BYTES: Final = 65536  # small limits, so that "too large" is reached by small inputs


def _small_pictures() -> list[bytes]:
    """A PNG and a JPEG of a demo map image, shrunk to 32x24 (decode_image's minimum is 16x16)."""
    import cv2

    from app.topomap import encode_png

    bgr = cv2.imread(str(DEMO_MAP / "images" / "img-0001.png"), cv2.IMREAD_COLOR)
    assert bgr is not None, "the demo map's first image is missing"
    small = np.ascontiguousarray(bgr[::10, ::10])
    ok, jpeg = cv2.imencode(".jpg", small, [cv2.IMWRITE_JPEG_QUALITY, 80])
    return [encode_png(np.ascontiguousarray(small[:, :, ::-1])), bytes(jpeg.tobytes()) if ok else b""]


class ControlTarget(Target):
    """``parse_request`` (+ ``decode_image``) on one line; every ``SERVER_EVERY``-th input the
    socket server on raw bytes (several lines, a missing newline, an over-long line)."""

    name = "control"

    def __init__(self, workdir: Path) -> None:
        super().__init__(workdir)
        png, jpeg = _small_pictures()
        self.docs: list[Any] = [
            {"v": 1, "op": "status"},
            {"v": 1, "op": "status", "id": 1},
            {"v": 1, "op": "cancel", "id": "c-7"},
            {"v": 1, "op": "goal", "image_id": "img-0042", "id": 42},
            {"v": 1, "op": "goal", "image_b64": base64.b64encode(png).decode()},
            {"v": 1, "op": "goal", "image_b64": base64.b64encode(jpeg).decode(), "id": "j"},
        ]
        self.lines = [json.dumps(d).encode() for d in self.docs]
        self.tokens = (
            b'"v"',
            b'"op"',
            b'"id"',
            b'"image_b64"',
            b'"image_id"',
            b"NaN",
            b"Infinity",
            b"-",
            b"\\ud800",
            b"\\u0000",
            b'"',
            b"{",
            b"}",
            b"[",
            b"]",
            b",",
            b":",
            b"\n",
            b"\r",
            *(n.encode() for n in _HUGE_NUMBERS),
        )
        self._server: Any = None

    def corpus(self) -> list[FuzzInput]:
        out = [FuzzInput(line, {}, f"valid-{i}") for i, line in enumerate(self.lines)]
        out.append(FuzzInput(self.lines[0] + b"\r\n", {}, "crlf"))
        out.append(FuzzInput(b"\n".join(self.lines) + b"\n", {"server": True}, "server-all"))
        return out

    def _line(self, rng: random.Random) -> tuple[bytes, str]:
        r = rng.random()
        if r < 0.55:
            doc = rng.choice(self.docs)
            if rng.random() < 0.3 and "image_b64" in doc:  # a valid base64 of a corrupt picture
                pic, h = mutate_bytes(rng, base64.b64decode(doc["image_b64"]))
                tree: Any = {**doc, "image_b64": base64.b64encode(pic).decode()}
                how = "picture:" + h
            else:
                tree, how = mutate_tree(rng, doc, toml=False, donors=self.docs)
            text = dump_json(tree, indent=rng.choice((None, None, 1)))
            line = text.encode("utf-8", "surrogatepass" if rng.random() < 0.1 else "replace")
            if rng.random() < 0.3:
                line, h = mutate_bytes(rng, line, tokens=self.tokens, max_len=SERVER_MAX_BYTES + 64)
                how += "+" + h
            return line, "tree:" + how
        if r < 0.95:
            line, how = mutate_bytes(rng, rng.choice(self.lines), tokens=self.tokens, donors=self.lines)
            return line, "bytes:" + how
        return _rand_bytes(rng, rng.randint(0, 300)), "random"

    def generate(self, rng: random.Random) -> FuzzInput:
        if rng.randrange(SERVER_EVERY) == 0:
            lines = [self._line(rng) for _ in range(rng.randint(1, 3))]
            payload = b"\n".join(line for line, _ in lines)
            if rng.random() < 0.7:
                payload += b"\n"
            if rng.random() < 0.05:
                payload += b"x" * (SERVER_MAX_BYTES + 10)  # a line that never ends
            return FuzzInput(payload, {"server": True}, "server:" + ",".join(h for _, h in lines))
        line, how = self._line(rng)
        meta = {"max_bytes": SERVER_MAX_BYTES} if rng.random() < 0.5 else {}
        return FuzzInput(line, meta, how)

    def execute(self, inp: FuzzInput) -> str:
        if inp.meta.get("server"):
            return self._via_server(inp.data)
        from app.control import DEFAULT_MAX_BYTES, ProtocolError, decode_image, parse_request

        try:
            request = parse_request(inp.data, max_bytes=int(inp.meta.get("max_bytes", DEFAULT_MAX_BYTES)))
            if request.image is not None:
                decode_image(request.image)  # what the service does first with a goal picture
        except ProtocolError as exc:
            if exc.code not in PROTOCOL_CODES or not str(exc).strip():
                raise PropertyViolation(
                    f"refusal without a known code and message: {exc.code!r} {exc}"
                ) from exc
            return REJECTED
        if request.op not in ("status", "goal", "cancel"):
            raise PropertyViolation(f"accepted op {request.op!r}")
        return ACCEPTED

    def _start_server(self) -> Any:
        from app.control import ControlServer, Request, decode_image

        def handler(request: Request) -> dict[str, Any]:
            if request.image is not None:
                return {"op": request.op, "shape": list(decode_image(request.image).shape)}
            return {"op": request.op, "id": request.request_id}

        return ControlServer(
            self.workdir / "control.sock", handler, max_bytes=SERVER_MAX_BYTES, timeout_s=ABORT_S
        )

    def _via_server(self, payload: bytes) -> str:
        if self._server is None:
            self._server = self._start_server()
        data = b""
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
            s.settimeout(ABORT_S)
            s.connect(str(self._server.path))
            # The server may close early (a line over the limit): what it said is still to be read.
            with contextlib.suppress(BrokenPipeError, ConnectionResetError):
                s.sendall(payload)
                s.shutdown(socket.SHUT_WR)
            try:
                while chunk := s.recv(65536):
                    data += chunk
            except TimeoutError:
                raise PropertyViolation(f"no end of the reply within {ABORT_S:g} s") from None
            except ConnectionResetError:
                pass
        replies = data.split(b"\n")
        if replies[-1]:
            raise PropertyViolation(f"reply without its newline: {replies[-1][:80]!r}")
        codes = []
        for line in replies[:-1]:
            reply = json.loads(line)
            if reply.get("v") != 1 or not isinstance(reply.get("ok"), bool):
                raise PropertyViolation(f"malformed reply {line[:120]!r}")
            if not reply["ok"]:
                err = reply.get("error") or {}
                if err.get("code") not in PROTOCOL_CODES | {"busy"} or not err.get("message"):
                    raise PropertyViolation(f"refusal without a known code and message: {line[:200]!r}")
                codes.append(err["code"])
        pieces = payload.split(b"\n")
        expected = len(pieces) - 1 + (1 if pieces[-1].strip() else 0)
        if "too_large" not in codes and "busy" not in codes and len(replies) - 1 != expected:
            raise PropertyViolation(f"{len(replies) - 1} replies to {expected} request lines")
        return REJECTED if codes else ACCEPTED

    def close(self) -> None:
        if self._server is not None:
            self._server.close()
            self._server = None


# -- the map loader


def mini_map(root: Path) -> Path:
    """The demo map with every image shrunk to 8x6 (hashes and sizes rewritten): map.json is the
    shipped one in all else, and loading it decodes 77 tiny PNGs instead of 77 of 320x240."""
    from app.topomap import MAP_FILE, encode_png, load_map, sha256_hex

    src = load_map(DEMO_MAP, decode_images=False)
    out = root / "mini"
    (out / "images").mkdir(parents=True, exist_ok=True)
    doc = json.loads((DEMO_MAP / MAP_FILE).read_text(encoding="utf-8"))
    for img in doc["images"]:
        rgb = src.image(img["id"])
        small = np.ascontiguousarray(rgb[:: max(1, rgb.shape[0] // 6), :: max(1, rgb.shape[1] // 8)][:6, :8])
        png = encode_png(small)
        (out / img["file"]).write_bytes(png)
        img.update(width=int(small.shape[1]), height=int(small.shape[0]), sha256=sha256_hex(png))
    (out / MAP_FILE).write_text(json.dumps(doc, indent=2), encoding="utf-8")
    return out


class MapTarget(Target):
    """``load_map`` on a copy of the demo map (in tmpfs) with ``map.json`` mutated, sometimes one
    image file mutated or removed. Most inputs use the mini copy (8x6 images); a few the full one."""

    name = "map"
    FULL_EVERY = 50  # the full-size copy costs 15-170 ms a load: one input in this many

    def __init__(self, workdir: Path) -> None:
        super().__init__(workdir)
        from app.topomap import MAP_FILE

        self.dirs = {"mini": mini_map(workdir), "full": workdir / "full"}
        shutil.copytree(DEMO_MAP, self.dirs["full"], ignore=shutil.ignore_patterns("roomnet"))
        self.texts = {k: (d / MAP_FILE).read_bytes() for k, d in self.dirs.items()}
        self.docs = {k: json.loads(t) for k, t in self.texts.items()}
        self.image_ids = [img["id"] for img in self.docs["mini"]["images"]]
        self.tokens = (
            b"NaN",
            b"Infinity",
            b"-Infinity",
            b"null",
            b"true",
            b'""',
            b"[]",
            b"{}",
            b'"img-0001"',
            b'"dock"',
            b'"images/img-0001.png"',
            b"\\ud800",
            *(n.encode() for n in _HUGE_NUMBERS),
        )

    def corpus(self) -> list[FuzzInput]:
        return [
            FuzzInput(self.texts["mini"], {"base": "mini", "decode": True}, "mini"),
            FuzzInput(self.texts["full"], {"base": "full", "decode": False}, "full"),
            FuzzInput(self.texts["full"], {"base": "full", "decode": True}, "full-decode"),
        ]

    def generate(self, rng: random.Random) -> FuzzInput:
        base = "full" if rng.randrange(self.FULL_EVERY) == 0 else "mini"
        meta: dict[str, Any] = {"base": base, "decode": base == "mini" or rng.random() < 0.2}
        r = rng.random()
        if r < 0.6:
            tree, how = mutate_tree(rng, self.docs[base], toml=False, donors=[self.docs[base]])
            text = dump_json(tree, indent=2 if rng.random() < 0.1 else None).encode("utf-8", "surrogatepass")
            if rng.random() < 0.15:
                text, h = mutate_bytes(rng, text, tokens=self.tokens, max_len=1 << 17)
                how += "+" + h
            how = "tree:" + how
        elif r < 0.72:
            # An id renamed everywhere it appears (still consistent): long, odd or clashing ids.
            old = rng.choice(self.image_ids + [r["name"] for r in self.docs[base]["rooms"]])
            new = str(_interesting_value(rng, False)) if rng.random() < 0.5 else rng.choice(self.image_ids)
            text = self.texts[base].replace(old.encode(), json.dumps(new)[1:-1].encode())
            how = f"rename:{old}"
        else:
            text, how = mutate_bytes(rng, self.texts[base], tokens=self.tokens, max_len=1 << 17)
            how = "bytes:" + how
        if base == "mini" and rng.random() < 0.08:
            image_id = rng.choice(self.image_ids)
            if rng.random() < 0.25:
                meta["delete_image"] = image_id
            else:
                png = (self.dirs["mini"] / "images" / f"{image_id}.png").read_bytes()
                meta["image"] = {"id": image_id, "b64": base64.b64encode(mutate_bytes(rng, png)[0]).decode()}
            how += "+image"
        return FuzzInput(text, meta, how)

    def execute(self, inp: FuzzInput) -> str:
        from app.topomap import MAP_FILE, MapError, NoPath, load_map

        root = self.dirs[str(inp.meta.get("base", "mini"))]
        map_file = root / MAP_FILE
        restore: dict[Path, bytes] = {map_file: self.texts[str(inp.meta.get("base", "mini"))]}
        try:
            map_file.write_bytes(inp.data)
            image = inp.meta.get("image")
            if image:
                path = root / "images" / f"{image['id']}.png"
                restore[path] = path.read_bytes()
                path.write_bytes(base64.b64decode(image["b64"]))
            gone = inp.meta.get("delete_image")
            if gone:
                path = root / "images" / f"{gone}.png"
                restore[path] = path.read_bytes()
                path.unlink()
            try:
                m = load_map(root, decode_images=bool(inp.meta.get("decode", True)))
            except MapError as exc:
                if str(root) not in str(exc):
                    raise PropertyViolation(f"MapError does not name the map: {exc}") from exc
                return REJECTED
            # What the service asks of a map it loaded: rooms, a plan, neighbours.
            rooms = m.rooms
            if rooms:
                with contextlib.suppress(NoPath):
                    m.plan(rooms[0], rooms[-1])
                m.neighbours(rooms[0])
            m.unreachable_rooms()
            return ACCEPTED
        finally:
            for path, data in restore.items():
                path.write_bytes(data)


# -- the configuration loader


_ENV_VALID: Final = {
    "ROOMNAV__DRIVE__CHANNEL": '"can1"',
    "ROOMNAV__LIDAR__FIELDS__PROTECTIVE_RANGE_M": "0.6",
    "ROOMNAV__LOG__LEVEL": "debug",
    "ROOMNAV__SERVICE__RETRIES": "5",
    "ROOMNAV__POLICY__AVOIDANCE__W_SAMPLES": "9",
}


def _config_files() -> list[tuple[str, bytes]]:
    files = [
        DEMO_MAP / "roomnav.toml",
        DEMO_MAP.parent / "warehouse-8" / "roomnav.toml",
        REPO / "docs" / "examples" / "roomnav-sim.toml",
        REPO / "systemd" / "roomnav.toml",
    ]
    out = [(str(p.relative_to(REPO)), p.read_bytes()) for p in files if p.is_file()]
    from app.config import iter_keys

    # Every key at its default: a valid file that holds each key, so that mutations reach each one.
    full: dict[str, Any] = {}
    for key, _type, default in iter_keys():
        node = full
        *parents, leaf = key.split(".")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = list(default) if isinstance(default, tuple) else default
    out.append(("all-defaults", dump_toml(full).encode()))
    return out


class ConfigTarget(Target):
    """``load_config`` on a mutated TOML file, with a mutated ``ROOMNAV__`` environment at times."""

    name = "config"

    def __init__(self, workdir: Path) -> None:
        super().__init__(workdir)
        self.files = _config_files()
        self.texts = [t for _, t in self.files]
        self.docs = [tomllib.loads(t.decode()) for t in self.texts]
        self.path = workdir / "roomnav.toml"
        self.tokens = (
            b"[",
            b"]",
            b"[[",
            b"]]",
            b"=",
            b'"""',
            b"'''",
            b"nan",
            b"inf",
            b"-inf",
            b"true",
            b".",
            b"\n[a]\n",
            b"1979-05-27T07:32:00Z",
            b"{",
            b"}",
            b"#",
            b"\\u0000",
            b"\\ud800",
            *(n.encode() for n in _HUGE_NUMBERS),
        )

    def corpus(self) -> list[FuzzInput]:
        out = [FuzzInput(t, {}, name) for name, t in self.files]
        out.append(FuzzInput(self.texts[0], {"env": dict(_ENV_VALID)}, "env"))
        return out

    def generate(self, rng: random.Random) -> FuzzInput:
        i = rng.randrange(len(self.texts))
        r = rng.random()
        if r < 0.6:
            tree, how = mutate_tree(rng, self.docs[i], toml=True, donors=self.docs)
            text = dump_toml(tree).encode("utf-8", "surrogatepass")
            if rng.random() < 0.15:
                text, h = mutate_bytes(rng, text, tokens=self.tokens, max_len=1 << 16)
                how += "+" + h
            how = "tree:" + how
        elif r < 0.7:
            text, how = self._insert_line(rng, self.texts[i])
        else:
            text, how = mutate_bytes(
                rng, self.texts[i], tokens=self.tokens, donors=self.texts, max_len=1 << 16
            )
            how = "bytes:" + how
        meta: dict[str, Any] = {}
        if rng.random() < 0.2:
            meta["env"] = self._environment(rng)
            how += "+env"
        return FuzzInput(text, meta, how)

    def _insert_line(self, rng: random.Random, text: bytes) -> tuple[bytes, str]:
        """A whole line put between two lines: a table header, a dotted key thousands deep (a table
        nested that deep, which tomllib builds without recursion), a known key with an odd value.

        Keys stop at 2000 levels: tomllib's time is quadratic in a key's depth (2000: 80 ms, 8000:
        1 s, 32000: 17 s), a known cost of the standard library, measured apart (docs/reliability.md)."""
        keys = [k for k in _all_keys(rng.choice(self.docs)) if k.isidentifier()] or ["level"]
        key = rng.choice(keys)
        deep = ".".join(["a"] * rng.choice((10, 500, 2000)))
        line = rng.choice(
            (
                f"{key}.{deep} = 1",
                f"{deep} = 1",
                f"[{key}.{deep}]",
                f"[{rng.choice(keys)}]",
                f"[[{rng.choice(keys)}]]",
                f"{key} = {_toml_value(_interesting_value(rng, True))}",
            )
        )
        lines = text.split(b"\n")
        lines.insert(rng.randrange(len(lines) + 1), line.encode("utf-8", "surrogatepass"))
        return b"\n".join(lines), f"line:{line[:20]}"

    def _environment(self, rng: random.Random) -> dict[str, str]:
        env: dict[str, str] = {}
        keys = list(_ENV_VALID)
        for _ in range(rng.randint(1, 4)):
            name = rng.choice(keys)
            value = _ENV_VALID[name]
            r = rng.random()
            if r < 0.25:  # a prefix of another variable's path: a value where a table is
                parts = name.split("__")
                name = "__".join(parts[: rng.randint(1, len(parts) - 1)])
            elif r < 0.4:
                name = name + "__" + rng.choice(("X", "", "__", "A__B"))
            elif r < 0.5:
                name = name.lower() if rng.random() < 0.5 else name.replace("__", "_", 1)
            r = rng.random()
            if r < 0.4:
                value = mutate_bytes(rng, value.encode(), tokens=self.tokens)[0].decode("utf-8", "replace")
            elif r < 0.6:
                value = _toml_value(_interesting_value(rng, True))
            env[name] = value.replace("\0", "")  # an environment cannot hold NUL
        return env

    def execute(self, inp: FuzzInput) -> str:
        from app.config import ConfigError, load_config

        self.path.write_bytes(inp.data)
        env = inp.meta.get("env") or {}
        try:
            cfg = load_config(self.path, environ=env)
        except ConfigError as exc:
            if str(self.path) not in str(exc) and not env:
                raise PropertyViolation(f"ConfigError does not name the file: {exc}") from exc
            if not str(exc).strip():
                raise PropertyViolation("ConfigError without a message") from exc
            return REJECTED
        bad = _non_finite(cfg)
        if bad:
            raise PropertyViolation(f"accepted a non-finite number: {bad}")
        return ACCEPTED


def _non_finite(obj: Any, prefix: str = "") -> str | None:
    """The dotted key of the first NaN or infinite float in a config, None when there is none."""
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        key = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(value):
            found = _non_finite(value, key + ".")
            if found:
                return found
        for v in value if isinstance(value, tuple) else (value,):
            if isinstance(v, float) and not math.isfinite(v):
                return f"{key} = {value!r}"
    return None


TARGET_TYPES: Final[Mapping[str, type[Target]]] = {
    "s300": S300Target,
    "control": ControlTarget,
    "map": MapTarget,
    "config": ConfigTarget,
}


# --------------------------------------------------------------------------------- the runner


@dataclass(slots=True)
class CrashRecord:
    signature: str
    index: int
    error: str
    traceback: str
    saved: str = ""  # the reproducer's path, when one was written


@dataclass(slots=True)
class TargetResult:
    """Counts for one target; ``seconds`` is the time spent running inputs (and making them)."""

    target: str
    inputs: int = 0
    accepted: int = 0
    rejected: int = 0
    crashes: int = 0
    hangs: int = 0
    seconds: float = 0.0
    max_wall_s: float = 0.0
    max_cpu_s: float = 0.0
    slowest_index: int = -1
    hows: dict[str, int] = field(default_factory=dict)  # first mutation of each crash (a hint)
    signatures: dict[str, int] = field(default_factory=dict)  # crash or hang signature -> count
    records: list[CrashRecord] = field(default_factory=list)

    @property
    def rate(self) -> float:
        return self.inputs / self.seconds if self.seconds > 0 else 0.0

    def merge(self, other: TargetResult) -> None:
        self.inputs += other.inputs
        self.accepted += other.accepted
        self.rejected += other.rejected
        self.crashes += other.crashes
        self.hangs += other.hangs
        self.seconds += other.seconds
        if other.max_cpu_s > self.max_cpu_s:
            self.max_cpu_s, self.slowest_index = other.max_cpu_s, other.slowest_index
        self.max_wall_s = max(self.max_wall_s, other.max_wall_s)
        for k, v in other.signatures.items():
            self.signatures[k] = self.signatures.get(k, 0) + v
        for k, v in other.hows.items():
            self.hows[k] = self.hows.get(k, 0) + v
        self.records += other.records

    def summary(self) -> dict[str, Any]:
        d = {k: getattr(self, k) for k in ("target", "inputs", "accepted", "rejected", "crashes", "hangs")}
        d.update(
            inputs_per_s=round(self.rate, 1),
            seconds=round(self.seconds, 1),
            max_wall_ms=round(self.max_wall_s * 1e3, 2),
            max_cpu_ms=round(self.max_cpu_s * 1e3, 2),
            slowest_index=self.slowest_index,
            signatures=dict(self.signatures),
        )
        return d


def _signature(exc: BaseException) -> str:
    """Exception type and the innermost frame of roomnav code it came through: one per bug.

    Frames are walked, not extracted: extracting reads source lines, seconds for the thousand frames
    of a RecursionError."""
    where = "?"
    for frame, lineno in traceback.walk_tb(exc.__traceback__):
        name = frame.f_code.co_filename
        if "/app/" in name or "/hal/" in name or where == "?":
            where = f"{Path(name).name}:{lineno}"
    return f"{type(exc).__name__}@{where}"


class _Alarm:
    """SIGALRM after ABORT_S of wall time raises _Abort in the input; only in the main thread."""

    def __init__(self) -> None:
        self.armed = threading.current_thread() is threading.main_thread()
        self._old: Any = None

    def __enter__(self) -> _Alarm:
        if self.armed:
            self._old = signal.signal(signal.SIGALRM, self._fire)
        return self

    @staticmethod
    def _fire(_sig: int, _frame: Any) -> None:
        raise _Abort(f"still running after {ABORT_S:g} s")

    def start(self) -> None:
        if self.armed:
            signal.setitimer(signal.ITIMER_REAL, ABORT_S)

    def stop(self) -> None:
        if self.armed:
            signal.setitimer(signal.ITIMER_REAL, 0)

    def __exit__(self, *exc: object) -> None:
        if self.armed:
            signal.setitimer(signal.ITIMER_REAL, 0)
            signal.signal(signal.SIGALRM, self._old)


def run_one(
    target: Target, inp: FuzzInput, alarm: _Alarm | None = None
) -> tuple[str, float, float, BaseException | None]:
    """(outcome, wall s, CPU s, the exception of a crash or hang) for one input."""
    wall0, cpu0 = time.perf_counter(), time.process_time()
    error: BaseException | None = None
    try:
        if alarm is not None:
            alarm.start()
        try:
            outcome = target.execute(inp)
        finally:
            if alarm is not None:
                alarm.stop()
    except _Abort as exc:
        outcome, error = HANG, exc
    except Exception as exc:  # the point of fuzzing: anything but the documented refusal is a crash
        outcome, error = CRASH, exc
    wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    if outcome in (ACCEPTED, REJECTED) and cpu > HANG_CPU_S:
        outcome, error = HANG, TimeoutError(f"{cpu:.2f} s of CPU for one input (limit {HANG_CPU_S:g} s)")
    return outcome, wall, cpu, error


def check_corpus(target: Target) -> None:
    """Every corpus entry must be accepted: a fuzz run from a broken corpus tests nothing."""
    for inp in target.corpus():
        outcome, _, _, error = run_one(target, inp)
        if outcome != ACCEPTED:
            raise CorpusError(f"fuzz corpus of {target.name}: {inp.how!r} is {outcome}: {error!r}")


def _save(out_dir: Path, target: str, seed: int, index: int, inp: FuzzInput, error: BaseException) -> str:
    sig = _signature(error)
    stem = f"{target}-{zlib.crc32(sig.encode()):08x}-{index}"
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / f"{stem}.bin").write_bytes(inp.data)
    record = {
        "target": target,
        "seed": seed,
        "index": index,
        "meta": dict(inp.meta),
        "how": inp.how,
        "signature": sig,
        "error": f"{type(error).__name__}: {error}"[:2000],
        "traceback": "".join(traceback.format_exception(error))[-8000:],
    }
    (out_dir / f"{stem}.json").write_text(json.dumps(record, indent=2) + "\n", encoding="utf-8")
    (out_dir / f"{stem}.py").write_text(
        f'"""Reproduces {sig} ({target}, seed {seed}, input {index}): python {stem}.py"""\n'
        "from pathlib import Path\n\nfrom app.fuzz import replay\n\n"
        'replay(Path(__file__).with_suffix(".json"))\n',
        encoding="utf-8",
    )
    return str(out_dir / f"{stem}.json")


class _InFlight:
    """The input running now, in a small memory-mapped file of the output folder: if a native crash
    kills the process, the file stays, naming the input (``roomnav fuzz --start INDEX --inputs 1``)."""

    SIZE = 256

    def __init__(self, out_dir: Path | None) -> None:
        self.path: Path | None = None
        self._map: mmap.mmap | None = None
        if out_dir is None:
            return
        out_dir.mkdir(parents=True, exist_ok=True)
        self.path = out_dir / f"inflight-{os.getpid()}.txt"
        with open(self.path, "wb+") as f:
            f.write(b" " * self.SIZE)
            f.flush()
            self._map = mmap.mmap(f.fileno(), self.SIZE)

    def set(self, target: str, seed: int, index: int) -> None:
        if self._map is not None:  # a memory write, no system call: cheap enough for every input
            line = f"{target} {seed} {index}\n".encode()
            self._map[: len(line)] = line
            self._map[len(line) : len(line) + 20] = b" " * 20

    def close(self) -> None:
        if self._map is not None:
            self._map.close()
            self._map = None
        if self.path is not None:
            self.path.unlink(missing_ok=True)


def left_in_flight(out_dir: Path) -> list[tuple[str, int, int]]:
    """(target, seed, index) of inputs that a process died in (its in-flight file is still there)."""
    found = []
    for path in sorted(out_dir.glob("inflight-*.txt")):
        parts = path.read_text(encoding="ascii", errors="replace").split()
        if len(parts) == 3 and parts[1].lstrip("-").isdigit() and parts[2].isdigit():
            found.append((parts[0], int(parts[1]), int(parts[2])))
    return found


def run_range(
    target: Target,
    seed: int,
    start: int,
    stop: int,
    out_dir: Path | None,
    saved: dict[str, int] | None = None,
) -> TargetResult:
    """Inputs ``start``..``stop - 1`` of (target, seed); crashes saved under ``out_dir``."""
    res = TargetResult(target.name)
    saved = {} if saved is None else saved
    inflight = _InFlight(out_dir)
    t0 = time.perf_counter()
    try:
        with _Alarm() as alarm:
            for index in range(start, stop):
                inflight.set(target.name, seed, index)
                inp = target.generate(_input_rng(seed, target.name, index))
                outcome, wall, cpu, error = run_one(target, inp, alarm)
                res.inputs += 1
                if cpu > res.max_cpu_s:
                    res.max_cpu_s, res.slowest_index = cpu, index
                res.max_wall_s = max(res.max_wall_s, wall)
                if outcome == ACCEPTED:
                    res.accepted += 1
                elif outcome == REJECTED:
                    res.rejected += 1
                else:
                    assert error is not None
                    _count_failure(res, target, seed, index, inp, outcome, error, out_dir, saved)
    finally:
        inflight.close()
    res.seconds = time.perf_counter() - t0
    return res


def _count_failure(
    res: TargetResult,
    target: Target,
    seed: int,
    index: int,
    inp: FuzzInput,
    outcome: str,
    error: BaseException,
    out_dir: Path | None,
    saved: dict[str, int],
) -> None:
    if outcome == CRASH:
        res.crashes += 1
    else:
        res.hangs += 1
    sig = _signature(error) if outcome == CRASH else f"hang:{inp.how.split('+')[0]}"
    res.signatures[sig] = res.signatures.get(sig, 0) + 1
    first = inp.how.split("+")[0]
    res.hows[first] = res.hows.get(first, 0) + 1
    record = CrashRecord(sig, index, f"{type(error).__name__}: {error}"[:300], "")
    if out_dir is not None and saved.get(sig, 0) < KEEP_PER_SIGNATURE:
        saved[sig] = saved.get(sig, 0) + 1
        record.saved = _save(out_dir, target.name, seed, index, inp, error)
        record.traceback = "".join(traceback.format_exception(error))[-4000:]
    if len(res.records) < 50:
        res.records.append(record)
    if outcome == HANG:
        target.close()  # the target may be stuck in that input (a server thread): start afresh


# Each worker process keeps its targets between work items (building a map copy takes a second).
_WORKER: dict[str, Any] = {}


def _worker_run(args: tuple[str, int, int, int, str | None, str]) -> TargetResult:
    name, seed, start, stop, out, workroot = args
    targets: dict[str, Target] = _WORKER.setdefault("targets", {})
    if not targets:
        from app.log import setup_logging

        # A spawned worker starts with structlog's default (print to stdout): the control server's
        # line per refused request would flood the terminal.
        setup_logging("error", "json")
    if name not in targets:
        workdir = Path(tempfile.mkdtemp(prefix=f"{name}-", dir=workroot))
        targets[name] = TARGET_TYPES[name](workdir)
    saved: dict[str, int] = _WORKER.setdefault("saved", {})
    return run_range(targets[name], seed, start, stop, Path(out) if out else None, saved)


def _workroot() -> str:
    """tmpfs when there is one: the map loader writes map.json for every input."""
    shm = Path("/dev/shm")
    return tempfile.mkdtemp(
        prefix="roomnav-fuzz-", dir=str(shm) if shm.is_dir() and os.access(shm, os.W_OK) else None
    )


def split_inputs(total: int, targets: Sequence[str]) -> dict[str, int]:
    """``total`` inputs over ``targets`` by SHARES (all of them to a single target)."""
    if len(targets) == 1:
        return {targets[0]: total}
    weights = {t: SHARES[t] for t in targets}
    norm = sum(weights.values())
    counts = {t: int(total * w / norm) for t, w in weights.items()}
    counts[targets[0]] += total - sum(counts.values())
    return counts


def run_fuzz(
    counts: Mapping[str, int],
    *,
    seed: int = 0,
    start: int = 0,
    out_dir: Path | None = None,
    jobs: int = 1,
    progress: Callable[[str], None] | None = None,
) -> dict[str, TargetResult]:
    """Inputs ``start`` .. ``start + count - 1`` of each target; ``jobs`` worker processes (1: here)."""
    workroot = _workroot()
    results = {name: TargetResult(name) for name in counts}
    try:
        if jobs <= 1:
            # Every target is built (its corpus read) and checked before the first input runs: a
            # broken corpus fails in seconds, and files edited during a long run change nothing.
            targets: dict[str, Target] = {}
            try:
                for name in counts:
                    targets[name] = TARGET_TYPES[name](
                        Path(tempfile.mkdtemp(prefix=f"{name}-", dir=workroot))
                    )
                    check_corpus(targets[name])
                saved: dict[str, int] = {}
                for name, n in counts.items():
                    for lo in range(start, start + n, CHUNK * 20):
                        hi = min(start + n, lo + CHUNK * 20)
                        results[name].merge(run_range(targets[name], seed, lo, hi, out_dir, saved))
                        if progress:
                            progress(_progress_line(results[name], n))
            finally:
                for target in targets.values():
                    target.close()
            return results
        for name in counts:  # the corpus is checked once, here, before the workers start
            target = TARGET_TYPES[name](Path(tempfile.mkdtemp(prefix=f"check-{name}-", dir=workroot)))
            try:
                check_corpus(target)
            finally:
                target.close()
        items = [
            (name, seed, lo, min(start + n, lo + CHUNK), str(out_dir) if out_dir else None, workroot)
            for name, n in counts.items()
            for lo in range(start, start + n, CHUNK)
        ]
        # spawn, not fork: a forked copy of a process with threads (a control server) may deadlock.
        # An executor, not a Pool: a worker killed by a native crash breaks it, where a Pool waits forever.
        with ProcessPoolExecutor(jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
            futures = [pool.submit(_worker_run, item) for item in items]
            for fut in as_completed(futures):
                res = fut.result()  # BrokenProcessPool when a worker died: left_in_flight() says where
                results[res.target].merge(res)
                if progress and results[res.target].inputs % (CHUNK * 20) == 0:
                    progress(_progress_line(results[res.target], counts[res.target]))
        for res in results.values():
            res.seconds /= jobs  # the workers ran side by side: the rate per job, times jobs
        return results
    finally:
        shutil.rmtree(workroot, ignore_errors=True)


def _progress_line(res: TargetResult, n: int) -> str:
    return (
        f"{res.target}: {res.inputs}/{n} inputs, {res.crashes} crashes, {res.hangs} hangs, "
        f"{res.rate:.0f}/s, max {res.max_cpu_s * 1e3:.1f} ms CPU"
    )


def replay(record_path: str | os.PathLike[str]) -> str:
    """Run a saved crash input again, in this process, letting its exception through."""
    path = Path(record_path)
    record = json.loads(path.read_text(encoding="utf-8"))
    inp = FuzzInput(path.with_suffix(".bin").read_bytes(), record["meta"], record.get("how", ""))
    workroot = Path(_workroot())
    target: Target | None = None
    try:  # building the target may raise too (a loader bug hit by the corpus): the folder still goes
        target = TARGET_TYPES[record["target"]](workroot / record["target"])
        return target.execute(inp)
    finally:
        if target is not None:
            target.close()
        shutil.rmtree(workroot, ignore_errors=True)


def format_table(results: Mapping[str, TargetResult]) -> str:
    head = (
        "target",
        "inputs",
        "accepted",
        "rejected",
        "crashes",
        "hangs",
        "inputs/s",
        "max ms/input",
        "max CPU ms",
    )
    rows: list[tuple[str, ...]] = [head]
    for r in results.values():
        rows.append(
            (
                r.target,
                str(r.inputs),
                str(r.accepted),
                str(r.rejected),
                str(r.crashes),
                str(r.hangs),
                f"{r.rate:.0f}",
                f"{r.max_wall_s * 1e3:.1f}",
                f"{r.max_cpu_s * 1e3:.1f}",
            )
        )
    total = sum(r.inputs for r in results.values())
    rows.append(
        (
            "total",
            str(total),
            *[
                str(sum(getattr(r, k) for r in results.values()))
                for k in ("accepted", "rejected", "crashes", "hangs")
            ],
            "",
            "",
            "",
        )
    )
    widths = [max(len(row[i]) for row in rows) for i in range(len(head))]
    lines = [
        "  ".join(
            c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(row, widths, strict=True))
        )
        for row in rows
    ]
    return "\n".join(lines)


__all__ = [
    "ABORT_S",
    "HANG_CPU_S",
    "SHARES",
    "TARGETS",
    "CorpusError",
    "FuzzInput",
    "PropertyViolation",
    "Raw",
    "Target",
    "TargetResult",
    "check_corpus",
    "dump_json",
    "dump_toml",
    "format_table",
    "left_in_flight",
    "mini_map",
    "mutate_bytes",
    "mutate_tree",
    "replay",
    "run_fuzz",
    "run_one",
    "run_range",
    "split_inputs",
]
