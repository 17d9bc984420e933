"""The service in the real-time simulator, observed only from outside: notify datagrams on a fake
``NOTIFY_SOCKET`` we bind, the control socket, and (for SIGTERM) a `roomnav run` subprocess.

One service is started for the module (starting one takes seconds): READY, WATCHDOG while
healthy, malformed requests refused with nothing changed, goals by id and by picture, cancel,
a stalled loop (its camera blocked on the simulator's lock, as by a hung driver) that stops the
WATCHDOG pings until it runs again, and a shutdown that sends STOPPING and stops the drives.
"""

from __future__ import annotations

import base64
import json
import os
import signal
import socket
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from _service_sim import (
    STALL_S,
    START_TIMEOUT_S,
    WATCHDOG_USEC,
    NotifyListener,
    sim_table,
    sim_toml,
    start_service,
)

from app.cli import main
from app.config import config_from_dict
from app.control import call
from app.demo import demo_map_dir, goal_image_for
from app.log import setup_logging
from app.notify import Notifier
from app.service import Service

pytestmark = pytest.mark.realtime  # wall-clock timing: CI runs it alone (pyproject.toml)

MAP = demo_map_dir()


def watchdog(m: dict[str, str]) -> bool:
    return m.get("WATCHDOG") == "1"


@dataclass
class Running:
    service: Service
    thread: threading.Thread
    notify: NotifyListener
    sock: Path
    result: list[int]


@pytest.fixture(scope="module")
def running(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Running]:
    setup_logging("info", "json", stream=sys.stderr)  # the service's lines apart from the CLI's stdout
    tmp = tmp_path_factory.mktemp("svc")
    listener = NotifyListener(tmp / "notify.sock")
    sock = tmp / "control.sock"
    notifier = Notifier({"NOTIFY_SOCKET": str(listener.path), "WATCHDOG_USEC": str(WATCHDOG_USEC)})
    service = Service(config_from_dict(sim_table(sock)), notifier=notifier)
    result: list[int] = []
    thread = threading.Thread(target=lambda: result.append(service.run()), name="test-service")
    thread.start()
    try:
        # Up before the first test, so that the service's threads are not taken for leaked ones.
        listener.wait_for(lambda m: m.get("READY") == "1", START_TIMEOUT_S, since=0)
        yield Running(service, thread, listener, sock, result)
    finally:
        service.shutdown("test teardown")
        thread.join(timeout=10)
        listener.close()


def request(r: Running, **req: Any) -> dict[str, Any]:
    return call(r.sock, req, timeout_s=30.0)


def test_ready_then_watchdog_while_healthy(running: Running) -> None:
    ready = running.notify.wait_for(lambda m: m.get("READY") == "1", START_TIMEOUT_S, since=0)
    assert ready is not None, running.notify.messages
    assert ready["STATUS"].startswith("running")
    assert running.service.ready.is_set()
    for _ in range(3):
        assert running.notify.wait_for(watchdog, 5.0) is not None, "no WATCHDOG=1 while healthy"
    st = request(running, op="status")["result"]
    assert st["phase"] == "running" and st["state"] == "idle" and st["goal"] is None
    assert abs(sum(st["room_belief"].values()) - 1.0) < 1e-3 and "packing" in st["room_belief"]
    assert st["interlock"]["state"] in ("clear", "slow", "stopped") and not st["stalled"]
    assert st["interlock"]["scan_max_gap_ms"] > 0 and st["interlock"]["late_scans"] >= 0  # the reader
    assert st["drives"]["left"]["fault_code"] == "0x0000"


def test_malformed_requests_are_refused_and_change_nothing(running: Running) -> None:
    assert running.service.ready.wait(START_TIMEOUT_S)
    before = request(running, op="status")["result"]
    bad_png = base64.b64encode(b"\x89PNG\r\n\x1a\n not really").decode()
    rng = np.random.default_rng(0)
    _, noise = cv2.imencode(".png", rng.integers(0, 255, (240, 320, 3), dtype=np.uint8))
    noise_b64 = base64.b64encode(noise.tobytes()).decode()
    cases: list[tuple[dict[str, Any], str]] = [
        ({"op": "goal", "image_id": "img-9999"}, "bad_goal"),  # not in the map
        ({"op": "goal", "image_b64": bad_png}, "bad_image"),
        ({"op": "goal", "image_b64": noise_b64}, "bad_goal"),  # a picture of no mapped place
        ({"op": "goal"}, "bad_request"),
        ({"op": "launch"}, "unknown_op"),
        ({"op": "status", "debug": 1}, "unknown_field"),
        ({"op": "status", "v": 3}, "unsupported_version"),
    ]
    for req, code in cases:
        reply = request(running, **req)
        assert reply["ok"] is False and reply["error"]["code"] == code, (req.get("op"), reply)
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(10)
        s.connect(str(running.sock))
        s.sendall(b"\x00\x01 not json at all\n")
        assert json.loads(s.recv(4096))["error"]["code"] == "bad_json"
    after = request(running, op="status")["result"]
    assert after["goal"] is None and after["state"] == before["state"] == "idle"
    assert after["plan"] == before["plan"] == []


def test_goal_by_id_and_by_picture_then_cancel(running: Running, capsys: pytest.CaptureFixture[str]) -> None:
    assert running.service.ready.wait(START_TIMEOUT_S)
    sock = ["--socket", str(running.sock)]
    assert main(["goal", "--id", "img-0001", *sock]) == 0
    assert "goal accepted: room dock" in capsys.readouterr().out
    st = request(running, op="status")["result"]
    assert st["goal"]["view"] == "img-0001" and st["state"] != "idle"
    packing = MAP / "images" / f"{goal_image_for(MAP, 'packing')}.png"
    assert main(["goal", str(packing), "--json", *sock]) == 0
    reply = json.loads(capsys.readouterr().out)
    assert reply["accepted"] is True and reply["goal"]["room"] == "packing"
    assert main(["cancel", *sock]) == 0
    assert "cancelled" in capsys.readouterr().out
    st = request(running, op="status")["result"]
    assert st["goal"] is None
    assert main(["status", *sock]) == 0
    assert "goal      none" in capsys.readouterr().out
    assert main(["goal", str(packing.with_suffix(".missing")), *sock]) == 2
    assert "cannot read the goal picture" in capsys.readouterr().err


def test_watchdog_stops_while_the_loop_stalls(running: Running) -> None:
    assert running.service.ready.wait(START_TIMEOUT_S)
    notify = running.notify
    assert notify.wait_for(watchdog, 5.0) is not None
    rig = running.service.rig
    with rig.lock:  # the camera's next render waits for this: the control loop hangs in a device call
        stalled = notify.wait_for(lambda m: m.get("STATUS", "").startswith("stalled"), 10.0)
        assert stalled is not None, notify.messages[-5:]
        # From here on the loop cannot finish a cycle: no ping for well over a watchdog interval.
        assert notify.wait_for(watchdog, 1.5 * STALL_S) is None
        st = request(running, op="status")["result"]
        assert st["stalled"] is True and st["last_cycle_age_s"] > STALL_S
    assert notify.wait_for(watchdog, 15.0) is not None, "no WATCHDOG=1 after the loop ran again"


def test_shutdown_sends_stopping_and_stops_the_drives(running: Running) -> None:
    assert running.service.ready.wait(START_TIMEOUT_S)
    drives = running.service.rig.drives
    running.service.shutdown("test")
    running.thread.join(timeout=10)
    assert running.result == [0]
    assert running.notify.wait_for(lambda m: m.get("STOPPING") == "1", 2.0, since=0) is not None
    assert drives.left.power_state.name != "OPERATION_ENABLED"
    assert drives.left.velocity_rad_s == 0.0 and drives.right.velocity_rad_s == 0.0
    assert not running.sock.exists()


def test_notify_abstract_namespace_and_watchdog_owner() -> None:
    name = f"roomnav-test-{os.getpid()}"
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as server:
        server.bind(b"\0" + name.encode())
        server.settimeout(5)
        n = Notifier({"NOTIFY_SOCKET": "@" + name, "WATCHDOG_USEC": "1000000"})
        n.ready("up")
        assert server.recv(100) == b"READY=1\nSTATUS=up"
        n.watchdog(10.0)
        n.watchdog(10.2)  # within half the interval: not sent again
        n.watchdog(10.6)
        assert [server.recv(100), server.recv(100)] == [b"WATCHDOG=1", b"WATCHDOG=1"]
        n.close()
    assert Notifier({"NOTIFY_SOCKET": "@x", "WATCHDOG_USEC": "5", "WATCHDOG_PID": "1"}).watchdog_s is None
    assert not Notifier({}).enabled and Notifier({}).send(READY=1) is False


def test_bad_map_is_one_line_and_exit_2(tmp_path: Path) -> None:
    service = {"map_dir": str(tmp_path / "nomap"), "control_socket": str(tmp_path / "s")}
    svc = Service(config_from_dict({"service": service}), notifier=Notifier({}))
    assert svc.run() == 2
    assert "nomap" in svc.last_error and "\n" not in svc.last_error and not (tmp_path / "s").exists()


def test_sigterm_stops_the_drives_and_exits_0_within_2_s(tmp_path: Path) -> None:
    listener = NotifyListener(tmp_path / "notify.sock")
    config = tmp_path / "sim.toml"
    config.write_text(sim_toml(tmp_path / "control.sock"))
    log = (tmp_path / "service.log").open("wb")
    proc, _ = start_service(config, listener.path, log)
    try:
        ready = listener.wait_for(lambda m: m.get("READY") == "1", START_TIMEOUT_S, since=0)
        assert ready is not None, proc.poll()
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=10)
        elapsed = time.monotonic() - t0
        listener.wait_for(lambda m: m.get("STOPPING") == "1", 2.0, since=0)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
        log.close()
        listener.close()
    err = (tmp_path / "service.log").read_bytes()
    assert rc == 0, err.decode()[-2000:]
    assert elapsed < 2.0, f"exit took {elapsed:.2f} s"
    assert any(m.get("STOPPING") == "1" for m in listener.messages)
    events = [json.loads(line) for line in err.decode().splitlines() if line.startswith("{")]
    stopped = [e for e in events if e.get("event") == "sim_drives_stopped"]
    assert stopped, [e.get("event") for e in events][-20:]
    assert stopped[-1]["left"] != "OPERATION_ENABLED" and stopped[-1]["right"] != "OPERATION_ENABLED"
    assert stopped[-1]["left_rad_s"] == 0.0 and stopped[-1]["right_rad_s"] == 0.0
    assert any(e.get("event") == "service_shutdown" and e.get("why") == "SIGTERM" for e in events)


def test_a_latched_drive_fault_is_reported_then_cleared_by_reactivation(tmp_path: Path) -> None:
    listener = NotifyListener(tmp_path / "notify.sock")
    sock = tmp_path / "control.sock"
    service = Service(
        config_from_dict(sim_table(sock)), notifier=Notifier({"NOTIFY_SOCKET": str(listener.path)})
    )
    result: list[int] = []
    thread = threading.Thread(target=lambda: result.append(service.run()), name="test-service-fault")
    thread.start()
    try:
        assert listener.wait_for(lambda m: m.get("READY") == "1", START_TIMEOUT_S, since=0) is not None
        assert call(sock, {"op": "goal", "image_id": "img-0001"})["result"]["accepted"] is True
        service.rig.drives.left.inject_overcurrent()  # latched in the drive until a fault reset
        fault = listener.wait_for(lambda m: m.get("STATUS", "").startswith("fault"), 20.0)
        assert fault is not None and "0x2310" in fault["STATUS"]
        retry = listener.wait_for(lambda m: m.get("STATUS", "").startswith("retrying"), 20.0)
        assert retry is not None and "fault for" in retry["STATUS"]
        back = listener.wait_for(lambda m: m.get("STATUS", "").startswith("init_rotate"), START_TIMEOUT_S)
        assert back is not None  # the restored goal, first cycle of the new run
        st = call(sock, {"op": "status"})["result"]
        assert st["activations"] == 2 and st["failures"] == 1 and "0x2310" in st["last_error"]
        assert st["goal"] is not None and st["goal"]["view"] == "img-0001"  # the mission goes on
        assert st["drives"]["left"]["fault_code"] == "0x0000"
    finally:
        service.shutdown("test")
        thread.join(timeout=10)
        listener.close()
    assert result == [0]
