"""Input mutators: byte-level ones and, for JSON and TOML, structure-aware ones on the parsed tree.

A generated input is a corpus entry of valid inputs under a stack of random mutations (bit flips,
byte insert/delete, truncation, splicing, huge numbers, wrong types, deep nesting, random unicode,
and, for JSON and TOML, mutations of the parsed tree: field swaps, renames, deletions, duplicate
keys); ``dump_json`` and ``dump_toml`` write a mutated tree back as text. Every mutator draws from
the ``random.Random`` it is given and from nothing else.
"""

from __future__ import annotations

import datetime as dt
import json
import math
import random
import re
from collections.abc import Callable, Sequence
from typing import Any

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
