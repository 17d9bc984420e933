"""A CAN bus shared by processes on one machine: python-can interface ``roomnav_unix``.

python-can's ``virtual`` bus lives inside one process. The safety stop relay (app/stop_relay.py)
is a process of its own that must put its quick-stop frames on the same bus as the drive client,
as it does on the robot with its own SocketCAN socket on ``can0``. This machine's kernel has no
vcan, so tests and benchmarks use this double instead: every bus on a channel binds a UNIX
stream socket in the channel's folder and sends each frame to all the others, stamped at send
(as the virtual bus stamps them). Frames keep their order per sender; nothing leaves the machine.

    can.Bus(interface="roomnav_unix", channel="bench-1")  # folder $TMPDIR/roomnav-can/bench-1

A peer that went away is forgotten; a name left by a killed process is removed.
"""

from __future__ import annotations

import itertools
import os
import select
import socket
import struct
import tempfile
import time
from pathlib import Path
from typing import Any

import can

__all__ = ["UnixSocketBus", "channel_dir"]

# timestamp, arbitration id, flags, dlc, data
_FRAME = struct.Struct("<dIBB8s")
_EXTENDED, _REMOTE, _ERROR = 1, 2, 4
_RESCAN_S = 0.05  # peers joining are seen within this long (they join before traffic in practice)
_ids = itertools.count()


def channel_dir(channel: str) -> Path:
    """The folder of ``channel``: itself when it is a path, else under the temp dir."""
    if os.sep in channel:
        return Path(channel)
    return Path(tempfile.gettempdir()) / "roomnav-can" / channel


class UnixSocketBus(can.BusABC):
    """See the module docstring."""

    def __init__(
        self,
        channel: Any = "default",
        receive_own_messages: bool = False,
        receive: bool = True,
        **kwargs: Any,
    ) -> None:
        super().__init__(channel=channel, **kwargs)
        self.channel_info = f"roomnav_unix {channel}"
        self._dir = channel_dir(str(channel))
        self._dir.mkdir(parents=True, exist_ok=True)
        self._path = self._dir / f"{os.getpid()}-{next(_ids)}.sock"
        # Stream sockets, one per sender -> receiver pair: a datagram socket's queue holds only
        # net.unix.max_dgram_qlen (10) frames, and a receiver held up by its process's GIL for
        # 30 ms would lose frames a real CAN controller's FIFO keeps.
        # ``receive=False``: a sender only (the stop relay), with no name in the folder, so nobody's
        # frames pile up in a socket no one reads and block its senders.
        self._receive = receive
        self._listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        if receive:
            self._listener.bind(str(self._path))
            self._listener.listen(64)
        self._listener.setblocking(False)
        self._inbound: dict[socket.socket, bytearray] = {}
        self._outbound: dict[str, socket.socket] = {}
        self._pending: list[can.Message] = []
        self._own = receive_own_messages
        self._scanned = -1.0
        self.dropped = 0
        self._closed = False

    def _peers(self) -> dict[str, socket.socket]:
        now = time.monotonic()
        if now - self._scanned > _RESCAN_S:
            self._scanned = now
            me = self._path.name
            for path in self._dir.glob("*.sock"):
                name = str(path)
                if path.name == me or name in self._outbound:
                    continue
                conn = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
                try:
                    conn.connect(name)
                except (ConnectionRefusedError, FileNotFoundError):
                    conn.close()
                    path.unlink(missing_ok=True)  # nobody listens there: a killed process's name
                    continue
                except OSError:
                    conn.close()
                    continue
                self._outbound[name] = conn
        return self._outbound

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self._closed:
            raise can.CanOperationError("roomnav_unix bus is shut down")
        flags = (
            (_EXTENDED if msg.is_extended_id else 0)
            | (_REMOTE if msg.is_remote_frame else 0)
            | (_ERROR if msg.is_error_frame else 0)
        )
        data = bytes(msg.data)
        if len(data) > 8:
            raise can.CanOperationError(f"classic CAN carries at most 8 data bytes, got {len(data)}")
        # stamped when it goes on the "wire", as python-can's virtual bus stamps frames
        packet = _FRAME.pack(time.time(), msg.arbitration_id, flags, msg.dlc, data)
        for name, conn in list(self._peers().items()):
            try:
                conn.sendall(packet)
            except OSError:  # the peer went away (BrokenPipe, reset): forget it
                conn.close()
                del self._outbound[name]
        if self._own:
            self._pending.append(self._decode(packet))

    def _decode(self, packet: bytes) -> can.Message:
        stamp, arbitration_id, flags, dlc, data = _FRAME.unpack(packet)
        return can.Message(
            timestamp=stamp,
            arbitration_id=arbitration_id,
            is_extended_id=bool(flags & _EXTENDED),
            is_remote_frame=bool(flags & _REMOTE),
            is_error_frame=bool(flags & _ERROR),
            dlc=dlc,
            data=data[: min(dlc, 8)],
            channel=self.channel_info,
            is_rx=True,
        )

    def _drain(self, conn: socket.socket) -> None:
        try:
            chunk = conn.recv(65536)
        except BlockingIOError:
            return
        except OSError:
            chunk = b""
        if not chunk:  # the sender closed its end
            del self._inbound[conn]
            conn.close()
            return
        buf = self._inbound[conn]
        buf += chunk
        whole = len(buf) - len(buf) % _FRAME.size
        for i in range(0, whole, _FRAME.size):
            self._pending.append(self._decode(bytes(buf[i : i + _FRAME.size])))
        del buf[:whole]

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self._closed:
            raise can.CanOperationError("roomnav_unix bus is shut down")
        if not self._receive:
            raise can.CanOperationError("this roomnav_unix bus was opened to send only (receive=False)")
        deadline = None if timeout is None else time.monotonic() + timeout
        while not self._pending:
            wait = None if deadline is None else max(0.0, deadline - time.monotonic())
            ready, _, _ = select.select([self._listener, *self._inbound], [], [], wait)
            for sock in ready:
                if sock is self._listener:
                    try:
                        conn, _ = self._listener.accept()
                    except BlockingIOError:
                        continue
                    conn.setblocking(False)
                    self._inbound[conn] = bytearray()
                else:
                    self._drain(sock)
            if not ready and wait is not None and wait <= 0.0:
                return None, False
        return self._pending.pop(0), False

    def fileno(self) -> int:
        return self._listener.fileno()

    def shutdown(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            for conn in [*self._inbound, *self._outbound.values()]:
                conn.close()
            self._listener.close()
        finally:
            if self._receive:
                self._path.unlink(missing_ok=True)
            super().shutdown()
