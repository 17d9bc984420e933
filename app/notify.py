"""systemd's notify protocol in a few lines: one datagram per message on ``$NOTIFY_SOCKET``.

``READY=1``, ``STATUS=...``, ``WATCHDOG=1``, ``STOPPING=1`` are newline-separated ``KEY=VALUE``
lines in one AF_UNIX datagram. A socket name starting with ``@`` is in the abstract namespace
(the ``@`` stands for a leading NUL byte). Without ``$NOTIFY_SOCKET`` (not started by systemd)
every call does nothing, so the service runs the same way by hand and under systemd.

The watchdog interval comes from ``$WATCHDOG_USEC`` (set by ``WatchdogSec=``), only when
``$WATCHDOG_PID`` is absent or names this process; systemd wants a ping at least every interval,
so ``Notifier.watchdog`` sends at most one every half interval.
"""

from __future__ import annotations

import os
import socket
import threading
from collections.abc import Mapping

from app.log import get_logger

log = get_logger(__name__)


def _address(name: str) -> str | bytes | None:
    if name.startswith("@"):
        return b"\0" + name[1:].encode()
    if name.startswith("/"):
        return name
    return None  # systemd also allows vsock addresses; the robot never uses them


class Notifier:
    """Sends notify messages; a no-op without ``$NOTIFY_SOCKET``. Thread-safe."""

    def __init__(self, environ: Mapping[str, str] | None = None, *, pid: int | None = None) -> None:
        env = os.environ if environ is None else environ
        self._lock = threading.Lock()
        self._address = _address(env.get("NOTIFY_SOCKET", ""))
        self._sock: socket.socket | None = None
        self.watchdog_s: float | None = None
        usec = env.get("WATCHDOG_USEC", "")
        owner = env.get("WATCHDOG_PID", "")
        mine = not owner or owner == str(os.getpid() if pid is None else pid)
        if usec.isdigit() and int(usec) > 0 and mine:
            self.watchdog_s = int(usec) / 1e6
        self._last_ping: float | None = None
        self._last_status = ""
        self.sent = 0
        self.errors = 0

    @property
    def enabled(self) -> bool:
        return self._address is not None

    def send(self, **fields: str | int) -> bool:
        """``send(READY=1, STATUS="running")``; False when not under systemd or the send failed."""
        if self._address is None:
            return False
        payload = "\n".join(f"{k}={v}" for k, v in fields.items()).encode()
        with self._lock:
            try:
                if self._sock is None:
                    self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                # Never block the control loop on a full socket: a lost message is counted instead.
                self._sock.sendto(payload, socket.MSG_DONTWAIT, self._address)
            except OSError as exc:
                # systemd gone or its queue full: the service keeps running; the watchdog will tell.
                self.errors += 1
                if self.errors == 1:
                    log.warning("notify_failed", error=str(exc))
                return False
            self.sent += 1
            return True

    def ready(self, status: str) -> None:
        self.send(READY=1, STATUS=status)
        self._last_status = status

    def status(self, status: str) -> None:
        """STATUS= only when it changed (journald and systemctl status show the latest)."""
        if status != self._last_status:
            self._last_status = status
            self.send(STATUS=status)

    def watchdog(self, now: float) -> None:
        """Called by the control loop after each healthy cycle; rate-limited to half the interval."""
        if self.watchdog_s is None:
            return
        if self._last_ping is not None and now - self._last_ping < self.watchdog_s / 2:
            return
        self._last_ping = now
        self.send(WATCHDOG=1)

    def stopping(self, status: str) -> None:
        self.send(STOPPING=1, STATUS=status)

    def close(self) -> None:
        with self._lock:
            if self._sock is not None:
                self._sock.close()
                self._sock = None


__all__ = ["Notifier"]
