"""The four fuzz targets, each a parser or loader with a documented way of refusing bad input:

* ``s300``: ``hal.sick_s300.S300Parser.feed`` on scanner bytes in any chunking. It must never raise:
  a bad telegram is counted (CRC, truncation, format) and its bytes skipped;
* ``control``: ``app.control.parse_request`` (and ``decode_image`` for a goal picture) on one
  request line, and, for one input in ``SERVER_EVERY``, ``ControlServer`` on raw bytes over its UNIX
  socket. Refusals are ``ProtocolError`` with a known code and a message;
* ``map``: ``app.topomap.load_map`` on a map directory whose ``map.json`` (or one small image) is
  mutated; refusals are ``MapError`` naming the map directory;
* ``config``: ``app.config.load_config`` on a mutated TOML file and ``ROOMNAV__`` environment;
  refusals are ``ConfigError`` naming the file.

A target makes input ``i`` from ``_input_rng(seed, target, i)`` alone (``generate``) and judges it
(``execute``): ``ACCEPTED``, ``REJECTED`` (the documented refusal with a message), or an exception,
``PropertyViolation`` where the result breaks the target's contract.
"""

from __future__ import annotations

import base64
import contextlib
import dataclasses
import json
import math
import random
import shutil
import socket
import tomllib
import zlib
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any, Final

import numpy as np

from app.fuzz.base import ABORT_S, ACCEPTED, REJECTED, FuzzInput, PropertyViolation
from app.fuzz.mutators import (
    _HUGE_NUMBERS,
    _all_keys,
    _interesting_value,
    _rand_bytes,
    _toml_value,
    dump_json,
    dump_toml,
    mutate_bytes,
    mutate_tree,
)

TARGETS: Final = ("s300", "control", "map", "config")
# How `--target all --inputs N` splits N: by the measured rates (docs/reliability.md), so that the
# slow loaders still get a meaningful share (10^6 inputs: 46 minutes on the shared 2-core machine).
SHARES: Final[Mapping[str, float]] = {"s300": 0.4, "control": 0.3, "config": 0.2, "map": 0.1}
SERVER_EVERY: Final = 25  # one control input in this many goes through the real socket server
REPO: Final = Path(__file__).resolve().parents[2]
DEMO_MAP: Final = Path(__file__).resolve().parents[1] / "demo_maps" / "warehouse-4"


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
