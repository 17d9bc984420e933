"""An in-process serial line for lock-step simulation: bytes written come out in order.

pyserial's ``loop://`` moves one byte per queue operation and blocks the writer when its 4 KB
buffer is full; a simulated scanner must instead behave like the wire: never block, and lose what
nobody reads. This pipe keeps at most ``capacity`` unread bytes (dropping the oldest) and offers
the part of pyserial's interface the S300 reader uses (``read``, ``in_waiting``, ``timeout``).
"""

from __future__ import annotations

import threading


class SerialPipe:
    def __init__(self, capacity: int = 64 * 1024, name: str = "sim-serial") -> None:
        self.port = name
        self.timeout: float | None = 0.0  # set by the reader; a pipe read never blocks
        self.capacity = capacity
        self.dropped = 0
        self._buf = bytearray()
        self._lock = threading.Lock()
        self.is_open = True

    def write(self, data: bytes) -> int:
        with self._lock:
            self._buf += data
            excess = len(self._buf) - self.capacity
            if excess > 0:  # the reader fell behind: the oldest bytes are gone, as on a wire
                del self._buf[:excess]
                self.dropped += excess
        return len(data)

    @property
    def in_waiting(self) -> int:
        with self._lock:
            return len(self._buf)

    def read(self, size: int = 1) -> bytes:
        with self._lock:
            out = bytes(self._buf[:size])
            del self._buf[:size]
            return out

    def close(self) -> None:
        self.is_open = False
