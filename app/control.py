"""The service's control protocol: newline-delimited JSON over a local UNIX stream socket.

Request (one line, at most ``service.max_request_bytes``)::

    {"v": 1, "op": "status"}
    {"v": 1, "op": "goal", "image_id": "img-0042"}          # a stored map image
    {"v": 1, "op": "goal", "image_b64": "<PNG or JPEG>"}    # a picture of the goal place
    {"v": 1, "op": "cancel", "id": 7}                       # "id" (optional) is echoed back

Reply (one line): ``{"v": 1, "ok": true, "result": {...}}`` or
``{"v": 1, "ok": false, "error": {"code": "...", "message": "..."}}``.

``parse_request`` is a pure function of the bytes (no I/O, no clock): every malformed input is a
``ProtocolError`` with a code and one line, never another exception, so it can be fuzzed. The
picture itself is decoded later (``decode_image``), by the service. ``ControlServer`` is the
socket side: an accept thread and one thread per connection (a few at most); it knows nothing of
the robot and hands each parsed request to a handler function.
"""

from __future__ import annotations

import base64
import binascii
import contextlib
import json
import os
import re
import selectors
import socket
import stat
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from app.log import get_logger
from hal.types import UInt8Image

log = get_logger(__name__)

PROTOCOL_VERSION = 1
Op = Literal["status", "goal", "cancel"]
# Fields each op takes besides "v", "op" and "id".
OP_FIELDS: dict[str, frozenset[str]] = {
    "status": frozenset(),
    "goal": frozenset({"image_id", "image_b64"}),
    "cancel": frozenset(),
}
COMMON_FIELDS = frozenset({"v", "op", "id"})
IMAGE_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,127}")
MAX_ID_LEN = 64
MAX_CONNECTIONS = 4  # the robot's own tools; more at once is a misbehaving client
DEFAULT_MAX_BYTES = 4 * 1024 * 1024


class ProtocolError(ValueError):
    """A request refused before anything happened: ``code`` for machines, the message for people."""

    def __init__(self, code: str, message: str, request_id: str | int | None = None) -> None:
        super().__init__(message)
        self.code = code
        self.request_id = request_id


@dataclass(frozen=True, slots=True)
class Request:
    op: Op
    request_id: str | int | None = None
    image_id: str | None = None
    image: bytes | None = None  # encoded picture (PNG/JPEG), not yet decoded


def _no_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in pairs:
        if key in out:
            raise ProtocolError("bad_json", f"field {key!r} appears twice")
        out[key] = value
    return out


def _no_constants(name: str) -> Any:
    raise ProtocolError("bad_json", f"{name} is not a JSON number")


def parse_request(line: bytes, *, max_bytes: int = DEFAULT_MAX_BYTES) -> Request:
    """One request line (the trailing newline optional) -> ``Request``, or ``ProtocolError``."""
    if len(line) > max_bytes:
        raise ProtocolError("too_large", f"request of {len(line)} bytes is over the limit of {max_bytes}")
    line = line.rstrip(b"\r\n")
    if not line.strip():
        raise ProtocolError("bad_json", "empty request")
    try:
        text = line.decode("utf-8")
        doc = json.loads(text, object_pairs_hook=_no_duplicates, parse_constant=_no_constants)
    except ProtocolError:
        raise
    except UnicodeDecodeError:
        raise ProtocolError("bad_json", "request is not UTF-8") from None
    except (ValueError, RecursionError) as exc:
        raise ProtocolError("bad_json", f"request is not JSON: {exc}") from None
    if not isinstance(doc, dict):
        raise ProtocolError("bad_request", f"request must be a JSON object, got {type(doc).__name__}")
    request_id = doc.get("id")
    if request_id is not None and not _valid_id(request_id):
        raise ProtocolError("bad_request", f"'id' must be a string (<= {MAX_ID_LEN} chars) or an integer")
    rid: str | int | None = request_id

    def fail(code: str, message: str) -> ProtocolError:
        return ProtocolError(code, message, rid)

    version = doc.get("v")
    if version is None:
        raise fail("bad_request", f"missing 'v' (protocol version, {PROTOCOL_VERSION})")
    if isinstance(version, bool) or not isinstance(version, int):
        raise fail("bad_request", "'v' must be an integer")
    if version != PROTOCOL_VERSION:
        raise fail(
            "unsupported_version", f"protocol version {version} (this service speaks {PROTOCOL_VERSION})"
        )
    op = doc.get("op")
    if not isinstance(op, str):
        raise fail("bad_request", "missing 'op' (a string: " + ", ".join(OP_FIELDS) + ")")
    if op not in OP_FIELDS:
        raise fail("unknown_op", f"unknown op {op[:40]!r} (valid: {', '.join(OP_FIELDS)})")
    unknown = sorted(set(doc) - COMMON_FIELDS - OP_FIELDS[op])
    if unknown:
        raise fail("unknown_field", f"unknown field {unknown[0][:40]!r} for op {op!r}")
    if op != "goal":
        return Request(op, rid)  # type: ignore[arg-type]  # op is one of OP_FIELDS' keys
    return _goal(doc, rid, max_bytes)


def _valid_id(value: Any) -> bool:
    if isinstance(value, bool):
        return False
    if isinstance(value, int):
        return abs(value) < 2**53
    return isinstance(value, str) and len(value) <= MAX_ID_LEN


def _goal(doc: dict[str, Any], rid: str | int | None, max_bytes: int) -> Request:
    has_id, has_image = "image_id" in doc, "image_b64" in doc
    if has_id == has_image:
        raise ProtocolError("bad_request", "goal needs exactly one of 'image_id' and 'image_b64'", rid)
    if has_id:
        image_id = doc["image_id"]
        if not isinstance(image_id, str) or not IMAGE_ID.fullmatch(image_id):
            raise ProtocolError("bad_request", "'image_id' must be a map image id like 'img-0042'", rid)
        return Request("goal", rid, image_id=image_id)
    b64 = doc["image_b64"]
    if not isinstance(b64, str) or not b64:
        raise ProtocolError("bad_image", "'image_b64' must be a non-empty base64 string", rid)
    try:
        data = base64.b64decode(b64.encode("ascii"), validate=True)
    except (UnicodeEncodeError, binascii.Error, ValueError):
        raise ProtocolError("bad_image", "'image_b64' is not valid base64", rid) from None
    if len(data) > max_bytes:
        raise ProtocolError("too_large", "the goal picture is over the request limit", rid)
    return Request("goal", rid, image=data)


def decode_image(data: bytes) -> UInt8Image:
    """PNG/JPEG bytes -> HxWx3 RGB uint8; ``ProtocolError("bad_image")`` when it is not a picture."""
    import cv2

    buf = np.frombuffer(data, dtype=np.uint8)
    try:
        bgr = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    except cv2.error:
        bgr = None
    if bgr is None or bgr.ndim != 3 or min(bgr.shape[:2]) < 16:
        raise ProtocolError(
            "bad_image", "the goal picture is not a PNG or JPEG image of at least 16x16 pixels"
        )
    rgb: UInt8Image = np.ascontiguousarray(bgr[:, :, ::-1])
    return rgb


def encode_reply(request_id: str | int | None, result: dict[str, Any]) -> bytes:
    doc: dict[str, Any] = {"v": PROTOCOL_VERSION, "ok": True, "result": result}
    if request_id is not None:
        doc["id"] = request_id
    return json.dumps(doc, allow_nan=False, default=str).encode() + b"\n"


def encode_error(code: str, message: str, request_id: str | int | None = None) -> bytes:
    doc: dict[str, Any] = {"v": PROTOCOL_VERSION, "ok": False, "error": {"code": code, "message": message}}
    if request_id is not None:
        doc["id"] = request_id
    return json.dumps(doc).encode() + b"\n"


# ------------------------------------------------------------------------------------- server

Handler = Callable[[Request], dict[str, Any]]


class ControlServer:
    """The UNIX socket of the service (one accept thread, a thread per connection).

    ``handler(request) -> result`` runs on the connection's thread; it raises ``ProtocolError`` to
    refuse. The socket file gets ``mode`` (group access only); a stale socket left by a killed
    service is replaced, a live one (another service answers) or a non-socket file is an error.
    """

    def __init__(
        self,
        path: str | Path,
        handler: Handler,
        *,
        mode: int = 0o660,
        max_bytes: int = DEFAULT_MAX_BYTES,
        timeout_s: float = 5.0,
    ) -> None:
        self.path = Path(path)
        self._handler = handler
        self._max_bytes = max_bytes
        self._timeout_s = timeout_s
        self._sock = _listen(self.path, mode)
        self._wake_r, self._wake_w = os.pipe()
        self._conns: set[threading.Thread] = set()
        self._conn_socks: set[socket.socket] = set()
        self._lock = threading.Lock()
        self._closed = False
        self._n = 0
        self.refused = 0  # requests answered with an error (for status)
        self._thread = threading.Thread(target=self._accept_loop, name="control-server", daemon=True)
        self._thread.start()

    def _accept_loop(self) -> None:
        with selectors.DefaultSelector() as sel:
            sel.register(self._sock, selectors.EVENT_READ)
            sel.register(self._wake_r, selectors.EVENT_READ)
            while not self._closed:
                for key, _ in sel.select():
                    if key.fileobj == self._wake_r:
                        return
                    try:
                        conn, _addr = self._sock.accept()
                    except OSError:
                        continue
                    self._start_connection(conn)

    def _start_connection(self, conn: socket.socket) -> None:
        with self._lock:
            self._conns = {t for t in self._conns if t.is_alive()}
            if self._closed or len(self._conns) >= MAX_CONNECTIONS:
                with contextlib.suppress(OSError):
                    conn.sendall(encode_error("busy", f"{MAX_CONNECTIONS} connections are open; try again"))
                conn.close()
                return
            self._n += 1
            t = threading.Thread(
                target=self._serve, args=(conn,), name=f"control-conn-{self._n}", daemon=True
            )
            self._conns.add(t)
            self._conn_socks.add(conn)
        t.start()

    def _serve(self, conn: socket.socket) -> None:
        try:
            conn.settimeout(self._timeout_s)
            buf = b""
            while not self._closed:
                try:
                    chunk = conn.recv(65536)
                except (TimeoutError, OSError):
                    return  # idle or gone: the client's loss, nothing was half done
                if not chunk:
                    if buf.strip():
                        self._answer(conn, buf)  # a last request without its newline
                    return
                buf += chunk
                while b"\n" in buf:
                    line, buf = buf.split(b"\n", 1)
                    if not self._answer(conn, line):
                        return
                if len(buf) > self._max_bytes:
                    self.refused += 1
                    msg = f"request line over the limit of {self._max_bytes} bytes"
                    with contextlib.suppress(OSError):
                        conn.sendall(encode_error("too_large", msg))
                    return  # the rest of the line cannot be told from the next request
        finally:
            with self._lock:
                self._conn_socks.discard(conn)
            conn.close()

    def _answer(self, conn: socket.socket, line: bytes) -> bool:
        try:
            request = parse_request(line, max_bytes=self._max_bytes)
            reply = encode_reply(request.request_id, self._handler(request))
        except ProtocolError as exc:
            self.refused += 1
            log.info("control_refused", code=exc.code, reason=str(exc))
            reply = encode_error(exc.code, str(exc), exc.request_id)
        except Exception as exc:  # a bug in a handler must not kill the server; say so and log it
            self.refused += 1
            log.exception("control_handler_failed")
            reply = encode_error("internal", f"{type(exc).__name__}: {exc}")
        try:
            conn.sendall(reply)
        except OSError:
            return False
        return True

    def close(self) -> None:
        """Stop accepting, end the connections, remove the socket file. Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            socks = list(self._conn_socks)
        os.write(self._wake_w, b"x")
        self._thread.join(timeout=2.0)
        for s in socks:
            with contextlib.suppress(OSError):
                s.shutdown(socket.SHUT_RDWR)  # wakes a recv() waiting for a slow client
        for t in list(self._conns):
            t.join(timeout=self._timeout_s + 1.0)
        self._sock.close()
        os.close(self._wake_r)
        os.close(self._wake_w)
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()

    def __enter__(self) -> ControlServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class ControlError(Exception):
    """The client could not talk to the service (no socket, no permission, no reply)."""


def _listen(path: Path, mode: int) -> socket.socket:
    if path.exists() or path.is_symlink():
        if not stat.S_ISSOCK(path.lstat().st_mode):
            raise ControlError(f"{path} exists and is not a socket; not replacing it")
        probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            probe.connect(str(path))
        except OSError:
            path.unlink()  # a socket nobody listens on: left by a killed service
        else:
            raise ControlError(f"{path}: another roomnav service is already listening there")
        finally:
            probe.close()
    path.parent.mkdir(parents=True, exist_ok=True)
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
    old = os.umask(0o777 & ~mode)  # the file is born with the mode: no window with wider access
    try:
        sock.bind(str(path))
    except OSError as exc:
        sock.close()
        raise ControlError(f"cannot create the control socket {path}: {exc.strerror}") from None
    finally:
        os.umask(old)
    os.chmod(path, mode)
    sock.listen(8)
    return sock


# ------------------------------------------------------------------------------------- client


def call(path: str | Path, request: dict[str, Any], *, timeout_s: float = 30.0) -> dict[str, Any]:
    """Send one request, return the reply document; ``ControlError`` when the service is not there."""
    path = Path(path)
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
    sock.settimeout(timeout_s)
    try:
        try:
            sock.connect(str(path))
        except FileNotFoundError:
            raise ControlError(
                f"no roomnav service at {path} (is it running? systemctl status roomnav)"
            ) from None
        except PermissionError:
            raise ControlError(f"{path}: permission denied (is this user in the roomnav group?)") from None
        except ConnectionRefusedError:
            raise ControlError(f"{path}: nothing listens there (the service stopped?)") from None
        except OSError as exc:
            raise ControlError(f"{path}: {exc.strerror or exc}") from None
        payload = json.dumps({"v": PROTOCOL_VERSION, **request}).encode() + b"\n"
        buf = b""
        try:
            sock.sendall(payload)
            while b"\n" not in buf:
                chunk = sock.recv(65536)
                if not chunk:
                    break
                buf += chunk
        except TimeoutError:
            raise ControlError(f"{path}: no reply within {timeout_s:g} s") from None
        except OSError as exc:
            raise ControlError(f"{path}: {exc.strerror or exc}") from None
    finally:
        sock.close()
    try:
        reply = json.loads(buf.split(b"\n", 1)[0])
    except ValueError:
        raise ControlError(f"{path}: the service sent no valid reply") from None
    if not isinstance(reply, dict):
        raise ControlError(f"{path}: the service sent no valid reply")
    return reply


__all__ = [
    "OP_FIELDS",
    "PROTOCOL_VERSION",
    "ControlError",
    "ControlServer",
    "ProtocolError",
    "Request",
    "call",
    "decode_image",
    "encode_error",
    "encode_reply",
    "parse_request",
]
