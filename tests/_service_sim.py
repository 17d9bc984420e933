"""Helpers of the service tests: a simulator configuration and the systemd side of the notify
protocol (a datagram socket read on its own thread)."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any, BinaryIO

REPO = Path(__file__).resolve().parent.parent

WATCHDOG_USEC = 400_000  # pings every 0.2 s
STALL_S = 1.0
START_TIMEOUT_S = 90.0  # map, RoomNet, MuJoCo world and the first render, on a busy 2-core machine


def sim_table(sock: Path) -> dict[str, Any]:
    return {
        "log": {"format": "json"},
        "service": {
            "map_dir": "demo:warehouse-4",
            "control_socket": str(sock),
            "stall_s": STALL_S,
            "ready_timeout_s": 20.0,
            "retry_backoff_s": 0.2,
        },
        "sim": {"world": "warehouse-4", "start": "dock"},
        "camera": {"backend": "sim", "width": 320, "height": 240},
        "lidar": {"backend": "sim"},
        "drive": {"backend": "sim"},
        "policy": {"m_s0": 0.02, "reach_min_peak": 0.15},  # the demo map's site tuning
    }


def toml_text(table: dict[str, dict[str, Any]]) -> str:
    lines = []
    for section, keys in table.items():
        lines.append(f"[{section}]")
        lines += [f"{k} = {json.dumps(v)}" for k, v in keys.items()]
    return "\n".join(lines) + "\n"


def sim_toml(sock: Path) -> str:
    return toml_text(sim_table(sock))


def start_service(
    config: Path, notify: Path, log: BinaryIO
) -> tuple[subprocess.Popen[bytes], dict[str, str]]:
    """`roomnav run --config CONFIG` in a subprocess notifying ``notify``, output to ``log`` (a
    file, not a pipe nobody reads while it runs); returns the process and its environment."""
    env = {**os.environ, "NOTIFY_SOCKET": str(notify), "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    proc = subprocess.Popen(
        [sys.executable, "-m", "app.cli", "run", "--config", str(config)],
        cwd=REPO,
        env=env,
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    return proc, env


class NotifyListener:
    """The systemd side of the notify protocol: a datagram socket in a temporary directory, read
    on a thread of its own so that no message is lost while a test looks elsewhere."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(path))
        self.sock.settimeout(0.1)  # how soon the reader notices close()
        self.messages: list[dict[str, str]] = []
        self._cond = threading.Condition()
        self._closed = False
        self._thread = threading.Thread(target=self._read, name="notify-listener")
        self._thread.start()

    def _read(self) -> None:
        while not self._closed:
            try:
                data = self.sock.recv(4096)
            except TimeoutError:
                continue
            except OSError:
                return
            msg = dict(line.split("=", 1) for line in data.decode().splitlines() if "=" in line)
            with self._cond:
                self.messages.append(msg)
                self._cond.notify_all()

    def mark(self) -> int:
        """Where the messages received from now on begin (for ``wait_for(since=...)``)."""
        with self._cond:
            return len(self.messages)

    def wait_for(
        self, pred: Callable[[dict[str, str]], bool], timeout_s: float, since: int | None = None
    ) -> dict[str, str] | None:
        """The first message from ``since`` (default: from now) matching ``pred``, within ``timeout_s``."""
        start = self.mark() if since is None else since
        found: list[dict[str, str]] = []

        def seen() -> bool:
            found[:] = [m for m in self.messages[start:] if pred(m)][:1]
            return bool(found)

        with self._cond:
            self._cond.wait_for(seen, timeout_s)
        return found[0] if found else None

    def close(self) -> None:
        self._closed = True
        self._thread.join(timeout=5)
        self.sock.close()
