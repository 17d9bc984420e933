"""The control protocol: the pure parser refuses every malformed request with a code and one line;
the socket server answers each line, refuses over-long lines and garbage, keeps serving, and
leaves the socket file with group-only access."""

from __future__ import annotations

import base64
import json
import os
import socket
import stat
import threading
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from app.control import (
    ControlError,
    ControlServer,
    ProtocolError,
    Request,
    call,
    decode_image,
    parse_request,
)


def refused(line: bytes, code: str, **kw: Any) -> ProtocolError:
    with pytest.raises(ProtocolError) as info:
        parse_request(line, **kw)
    assert info.value.code == code, (line[:80], info.value.code, str(info.value))
    assert "\n" not in str(info.value)
    return info.value


def test_valid_requests_parse() -> None:
    assert parse_request(b'{"v": 1, "op": "status"}\n') == Request("status")
    assert parse_request(b'{"v":1,"op":"cancel","id":"a-7"}') == Request("cancel", "a-7")
    assert parse_request(b'{"v":1,"op":"goal","image_id":"img-0042","id":3}') == Request(
        "goal", 3, image_id="img-0042"
    )
    png = base64.b64encode(b"\x89PNG....").decode()
    line = json.dumps({"v": 1, "op": "goal", "image_b64": png}).encode()
    assert parse_request(line).image == b"\x89PNG...."


@pytest.mark.parametrize(
    ("line", "code"),
    [
        (b"", "bad_json"),
        (b"   \n", "bad_json"),
        (b"{", "bad_json"),
        (b"\xff\xfe{}", "bad_json"),
        (b'{"v": 1, "op": "status", "v": 1}', "bad_json"),  # duplicate key
        (b'{"v": NaN, "op": "status"}', "bad_json"),
        (b"[1, 2]", "bad_request"),
        (b'"status"', "bad_request"),
        (b'{"op": "status"}', "bad_request"),  # no version
        (b'{"v": "1", "op": "status"}', "bad_request"),
        (b'{"v": true, "op": "status"}', "bad_request"),
        (b'{"v": 2, "op": "status"}', "unsupported_version"),
        (b'{"v": 1}', "bad_request"),
        (b'{"v": 1, "op": 5}', "bad_request"),
        (b'{"v": 1, "op": "reboot"}', "unknown_op"),
        (b'{"v": 1, "op": "status", "verbose": true}', "unknown_field"),
        (b'{"v": 1, "op": "cancel", "image_id": "img-0001"}', "unknown_field"),
        (b'{"v": 1, "op": "status", "id": [1]}', "bad_request"),
        (b'{"v": 1, "op": "status", "id": true}', "bad_request"),
        (b'{"v": 1, "op": "goal"}', "bad_request"),
        (b'{"v": 1, "op": "goal", "image_id": "a", "image_b64": "AAAA"}', "bad_request"),
        (b'{"v": 1, "op": "goal", "image_id": "../../etc/passwd"}', "bad_request"),
        (b'{"v": 1, "op": "goal", "image_id": 42}', "bad_request"),
        (b'{"v": 1, "op": "goal", "image_b64": ""}', "bad_image"),
        (b'{"v": 1, "op": "goal", "image_b64": "not base64!"}', "bad_image"),
        (b'{"v": 1, "op": "goal", "image_b64": 7}', "bad_image"),
        (b"[" * 100000 + b"]" * 100000, "bad_json"),  # deep nesting: refused, no RecursionError
    ],
)
def test_malformed_requests_are_refused_with_a_code(line: bytes, code: str) -> None:
    refused(line, code)


def test_the_request_id_is_kept_on_refusals_after_it_was_read() -> None:
    assert refused(b'{"v": 1, "op": "dance", "id": 9}', "unknown_op").request_id == 9


def test_size_limit() -> None:
    line = json.dumps({"v": 1, "op": "goal", "image_b64": base64.b64encode(bytes(3000)).decode()}).encode()
    refused(line, "too_large", max_bytes=1000)
    assert parse_request(line, max_bytes=len(line)).image == bytes(3000)


def test_decode_image() -> None:
    rgb = np.zeros((32, 48, 3), np.uint8)
    rgb[:, :, 0] = 200  # red in RGB
    ok, png = cv2.imencode(".png", rgb[:, :, ::-1])
    assert ok
    out = decode_image(png.tobytes())
    assert out.shape == (32, 48, 3) and out[0, 0, 0] == 200 and out[0, 0, 2] == 0
    with pytest.raises(ProtocolError) as info:
        decode_image(b"\x89PNG garbage")
    assert info.value.code == "bad_image"
    _, tiny = cv2.imencode(".png", np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(ProtocolError):
        decode_image(tiny.tobytes())


# ------------------------------------------------------------------------------- the server


class Recorder:
    """A handler that records what reached it (nothing malformed may)."""

    def __init__(self) -> None:
        self.seen: list[Request] = []
        self.lock = threading.Lock()

    def __call__(self, request: Request) -> dict[str, Any]:
        with self.lock:
            self.seen.append(request)
        if request.op == "cancel":
            raise ProtocolError("unavailable", "nothing to cancel", request.request_id)
        return {"op": request.op, "n": len(self.seen)}


def exchange(path: Path, payload: bytes) -> list[dict[str, Any]]:
    """Send raw bytes, half-close, read every reply line."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(10)
        s.connect(str(path))
        s.sendall(payload)
        s.shutdown(socket.SHUT_WR)
        data = b""
        while chunk := s.recv(65536):
            data += chunk
    return [json.loads(line) for line in data.splitlines()]


def test_server_answers_each_line_and_refuses_garbage(tmp_path: Path) -> None:
    path = tmp_path / "run" / "control.sock"
    handler = Recorder()
    with ControlServer(path, handler, mode=0o660, max_bytes=4096, timeout_s=2.0) as server:
        mode = stat.S_IMODE(os.stat(path).st_mode)
        assert stat.S_ISSOCK(os.stat(path).st_mode) and mode == 0o660
        replies = exchange(
            path,
            b'{"v":1,"op":"status","id":1}\n'
            b"garbage\n"
            b'{"v":1,"op":"status","x":1}\n'
            b'{"v":1,"op":"cancel","id":"c"}\n'
            b'{"v":1,"op":"status"}',  # the last line without its newline
        )
        assert [r["ok"] for r in replies] == [True, False, False, False, True]
        assert replies[0] == {"v": 1, "ok": True, "result": {"op": "status", "n": 1}, "id": 1}
        assert replies[1]["error"]["code"] == "bad_json"
        assert replies[2]["error"]["code"] == "unknown_field"
        assert replies[3] == {
            "v": 1,
            "ok": False,
            "error": {"code": "unavailable", "message": "nothing to cancel"},
            "id": "c",
        }
        assert [r.op for r in handler.seen] == ["status", "cancel", "status"]  # malformed never reached it
        # An over-long line is refused and the connection closed; the server goes on serving.
        big = exchange(path, b'{"v":1,"op":"status","id":"' + b"x" * 10000)
        assert len(big) == 1 and big[0]["error"]["code"] == "too_large"
        assert call(path, {"op": "status"})["ok"] is True
        assert server.refused == 4
    assert not path.exists()


def test_a_stale_socket_is_replaced_a_live_one_or_a_file_is_not(tmp_path: Path) -> None:
    path = tmp_path / "control.sock"
    stale = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    stale.bind(str(path))
    stale.close()  # left behind as by a killed service
    with ControlServer(path, Recorder(), timeout_s=1.0), pytest.raises(ControlError, match="listening"):
        ControlServer(path, Recorder())
    plain = tmp_path / "not-a-socket"
    plain.write_text("keep me")
    with pytest.raises(ControlError, match="not a socket"):
        ControlServer(plain, Recorder())
    assert plain.read_text() == "keep me"


def test_client_errors_are_one_line(tmp_path: Path) -> None:
    with pytest.raises(ControlError, match="no roomnav service at"):
        call(tmp_path / "absent.sock", {"op": "status"})


def test_a_slow_client_does_not_block_others(tmp_path: Path) -> None:
    path = tmp_path / "control.sock"
    with ControlServer(path, Recorder(), timeout_s=5.0), socket.socket(socket.AF_UNIX) as slow:
        slow.connect(str(path))
        slow.sendall(b'{"v":1,')  # and then nothing
        assert call(path, {"op": "status"}, timeout_s=5.0)["ok"] is True
