"""An S300 that writes real continuous-data telegrams, for the simulator, the diagnostics and tests.

Two ways to drive it:

* lock-step: ``emit(ranges)`` encodes one telegram now, writes it to the output and returns the
  bytes written; the simulator calls it every 40 ms of simulated time;
* real time: ``start(ranges_source)`` runs a thread that calls ``ranges_source()`` and emits at
  25 Hz until ``stop()``.

The output is a pty master fd (``open_pty()`` gives the pair; the reader opens the slave path), any
object with ``write(bytes)`` (a pyserial port, ``loop://``), or nothing (``emit`` only returns
bytes). Field bits are computed from ``ScannerFieldConfig`` rectangles unless given explicitly, as
the real scanner computes them from the fields configured with CDS. Faults to test the reader with
are injected through ``corruption`` (seeded, so a test sees the same bytes every run) and
``silence()``; a bad status word is set with ``status``.
"""

from __future__ import annotations

import errno
import fcntl
import os
import threading
import time
import tty
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
import numpy.typing as npt

from hal.config import ScannerFieldConfig
from hal.sick_s300 import (
    BEAMS,
    DEFAULT_ADDRESS,
    MAX_RANGE_M,
    PROTOCOL_1_03,
    SCAN_PERIOD_S,
    SizeRule,
    beam_angles,
    encode_telegram,
)
from hal.types import FloatArray

__all__ = [
    "Corruption",
    "EmulatorStats",
    "S300Emulator",
    "box_scene_ranges",
    "field_flags",
    "open_pty",
    "room_walls",
]

BoolArray = npt.NDArray[np.bool_]
Box = tuple[float, float, float, float]  # xmin, ymin, xmax, ymax in the scanner frame, metres
DEFAULT_FIELDS = ScannerFieldConfig()


class ByteSink(Protocol):
    def write(self, data: bytes, /) -> int | None: ...


def open_pty() -> tuple[int, str]:
    """A pty pair in raw mode: (master fd for the emulator, slave path for the reader).

    The slave is left closed: the reader opens it by path (pyserial discards what was written
    before it opened). The master is non-blocking so a reader that stops reading makes the
    emulator drop telegrams, as a real scanner on a wire would, instead of blocking its thread.
    """
    master, slave = os.openpty()
    try:
        tty.setraw(slave)  # no echo, no CR/LF translation, no ^C: every byte value passes as is
        path = os.ttyname(slave)
    finally:
        os.close(slave)
    flags = fcntl.fcntl(master, fcntl.F_GETFL)
    fcntl.fcntl(master, fcntl.F_SETFL, flags | os.O_NONBLOCK)
    return master, path


# ------------------------------------------------------------------------------- scene and fields


def box_scene_ranges(
    angles: FloatArray, boxes: Sequence[Box], max_range_m: float = MAX_RANGE_M
) -> FloatArray:
    """Ranges from the scanner at the origin to the nearest of axis-aligned ``boxes`` (slab test).

    A beam that hits nothing reads ``max_range_m``; a scanner inside a box reads 0 on every beam.
    """
    dx = np.cos(angles)
    dy = np.sin(angles)
    # Beams parallel to an axis would divide by zero; a tiny direction gives the same slab answer.
    dx = np.where(np.abs(dx) < 1e-12, 1e-12, dx)
    dy = np.where(np.abs(dy) < 1e-12, 1e-12, dy)
    best = np.full(angles.shape, max_range_m, dtype=np.float64)
    for xmin, ymin, xmax, ymax in boxes:
        tx1, tx2 = xmin / dx, xmax / dx
        ty1, ty2 = ymin / dy, ymax / dy
        t_near = np.maximum(np.minimum(tx1, tx2), np.minimum(ty1, ty2))
        t_far = np.minimum(np.maximum(tx1, tx2), np.maximum(ty1, ty2))
        hit = (t_near <= t_far) & (t_far >= 0.0)
        dist = np.where(t_near >= 0.0, t_near, 0.0)
        best = np.where(hit & (dist < best), dist, best)
    return best


def room_walls(half_length_m: float, half_width_m: float, thickness_m: float = 0.1) -> list[Box]:
    """Four walls of a rectangular room centred on the scanner."""
    x, y, t = half_length_m, half_width_m, thickness_m
    return [(x, -y - t, x + t, y + t), (-x - t, -y - t, -x, y + t), (-x, y, x, y + t), (-x, -y - t, x, -y)]


def field_flags(
    angles: FloatArray, ranges_m: FloatArray, fields: ScannerFieldConfig = DEFAULT_FIELDS
) -> tuple[BoolArray, BoolArray]:
    """(protective, warning): beams whose hit point lies inside the field rectangle ahead.

    Each field is ``0 <= x <= range`` and ``|y| <= half width`` in the scanner frame (x ahead, y
    left). A beam with no echo (range <= 0, not finite, or at the maximum) is in no field.
    """
    r = np.asarray(ranges_m, dtype=np.float64)
    echo = np.isfinite(r) & (r > 0.0) & (r < MAX_RANGE_M)
    x = r * np.cos(angles)
    y = r * np.sin(angles)

    def inside(length: float, half_width: float) -> BoolArray:
        out: BoolArray = echo & (x >= 0.0) & (x <= length) & (np.abs(y) <= half_width)
        return out

    protective = inside(fields.protective_range_m, fields.protective_half_width_m)
    warning = inside(fields.warning_range_m, fields.warning_half_width_m)
    return protective, warning


# ------------------------------------------------------------------------------------ corruption


@dataclass(slots=True)
class Corruption:
    """Faults applied to each telegram, in this order: silence, truncation, bit flips, garbage."""

    bit_error_rate: float = 0.0  # probability that each bit is flipped
    truncate_rate: float = 0.0  # probability that a telegram is cut short (at a random byte)
    garbage_rate: float = 0.0  # probability that random bytes are written before a telegram
    garbage_max_bytes: int = 64  # garbage length is uniform in 1..this

    @property
    def active(self) -> bool:
        return self.bit_error_rate > 0 or self.truncate_rate > 0 or self.garbage_rate > 0


@dataclass(slots=True)
class EmulatorStats:
    telegrams: int = 0  # telegrams produced (silenced ones included: the scanner kept scanning)
    telegrams_written: int = 0
    silenced: int = 0
    truncated: int = 0
    bits_flipped: int = 0
    garbage_bytes: int = 0
    bytes_written: int = 0
    bytes_dropped: int = 0  # the output was full (nobody reading the pty)
    emit_times: dict[int, float] = field(default_factory=dict)  # scan number -> time written (last 256)


# -------------------------------------------------------------------------------------- emulator


class S300Emulator:
    """Encodes ranges into S300 telegrams and writes them; see the module docstring."""

    def __init__(
        self,
        output: int | ByteSink | None = None,
        *,
        address: int = DEFAULT_ADDRESS,
        protocol_version: int = PROTOCOL_1_03,
        size_rule: SizeRule | None = None,
        fields: ScannerFieldConfig | None = DEFAULT_FIELDS,
        seed: int = 0,
        first_scan_number: int = 1,
        period_s: float = SCAN_PERIOD_S,
        noise_std_m: float = 0.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.output = output
        self.address = address
        self.protocol_version = protocol_version
        self.size_rule = size_rule
        self.fields = fields  # None: no field bits unless given to emit()
        self.period_s = period_s
        self.noise_std_m = noise_std_m
        self.status = 0  # the status word sent; set non-zero to emulate a scanner fault
        self.corruption = Corruption()
        self.stats = EmulatorStats()
        self.error: BaseException | None = None  # why the real-time thread stopped, if it failed
        self._rng = np.random.default_rng(seed)
        self._clock = clock
        self._scan_number = first_scan_number
        self._telegram_number = 1
        self._silent_for: int | None = 0  # telegrams still to swallow; None = until clear_silence()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # -- faults

    def silence(self, telegrams: int | None = None) -> None:
        """Send nothing for the next ``telegrams`` scans, or until ``clear_silence()`` when None."""
        with self._lock:
            self._silent_for = telegrams

    def clear_silence(self) -> None:
        with self._lock:
            self._silent_for = 0

    @property
    def scan_number(self) -> int:
        """The scan number the next telegram will carry."""
        return self._scan_number

    # -- lock-step

    def emit(
        self,
        ranges_m: npt.ArrayLike,
        protective: npt.ArrayLike | None = None,
        warning: npt.ArrayLike | None = None,
        reflector: npt.ArrayLike | None = None,
    ) -> bytes:
        """Encode one scan, apply the faults, write it; returns the bytes written (b"" when silent)."""
        with self._lock:
            data = self._next_telegram(ranges_m, protective, warning, reflector)
            if data:
                self._write(data)
            return data

    def _next_telegram(
        self,
        ranges_m: npt.ArrayLike,
        protective: npt.ArrayLike | None,
        warning: npt.ArrayLike | None,
        reflector: npt.ArrayLike | None,
    ) -> bytes:
        ranges = np.asarray(ranges_m, dtype=np.float64).reshape(-1)
        if self.noise_std_m > 0:
            ranges = ranges + self._rng.normal(0.0, self.noise_std_m, ranges.shape)
        # A ray that hits nothing (mj_multiRay's -1, inf, NaN) is "no echo": the maximum range.
        ranges = np.where(np.isfinite(ranges) & (ranges >= 0.0), ranges, MAX_RANGE_M)
        if (protective is None or warning is None) and self.fields is not None:
            prot, warn = field_flags(beam_angles(ranges.shape[0]), ranges, self.fields)
            protective = prot if protective is None else protective
            warning = warn if warning is None else warning
        scan_number = self._scan_number
        telegram = encode_telegram(
            ranges,
            protective,
            warning,
            reflector,
            scan_number=scan_number,
            telegram_number=self._telegram_number,
            status=self.status,
            address=self.address,
            protocol_version=self.protocol_version,
            rule=self.size_rule,
        )
        self._scan_number = (self._scan_number + 1) & 0xFFFFFFFF
        self._telegram_number = (self._telegram_number + 1) & 0xFFFF
        self.stats.telegrams += 1
        if self._swallow():
            self.stats.silenced += 1
            return b""
        times = self.stats.emit_times
        times[scan_number] = self._clock()
        if len(times) > 256:
            del times[next(iter(times))]
        return self._corrupt(telegram)

    def _swallow(self) -> bool:
        if self._silent_for is None:
            return True
        if self._silent_for > 0:
            self._silent_for -= 1
            return True
        return False

    def _corrupt(self, telegram: bytes) -> bytes:
        c = self.corruption
        if not c.active:
            return telegram
        rng = self._rng
        data = bytearray(telegram)
        if c.truncate_rate > 0 and rng.random() < c.truncate_rate:
            del data[int(rng.integers(1, len(data))) :]
            self.stats.truncated += 1
        if c.bit_error_rate > 0:
            flips = int(rng.binomial(8 * len(data), min(c.bit_error_rate, 1.0)))
            for bit in rng.integers(0, 8 * len(data), flips):
                data[bit >> 3] ^= 1 << (bit & 7)
            self.stats.bits_flipped += flips
        if c.garbage_rate > 0 and rng.random() < c.garbage_rate:
            garbage = rng.integers(0, 256, int(rng.integers(1, c.garbage_max_bytes + 1)), dtype=np.uint8)
            data[0:0] = garbage.tobytes()
            self.stats.garbage_bytes += len(garbage)
        return bytes(data)

    def _write(self, data: bytes) -> None:
        out = self.output
        if out is None:
            written = len(data)
        elif isinstance(out, int):
            try:
                written = os.write(out, data)
            except BlockingIOError:
                written = 0  # nobody is reading: the bytes are lost, as on a wire
            except OSError as exc:
                if exc.errno != errno.EIO:  # EIO: no slave open (the reader not there yet)
                    raise
                written = 0
        else:
            n = out.write(data)
            written = len(data) if n is None else n
        self.stats.telegrams_written += 1
        self.stats.bytes_written += written
        self.stats.bytes_dropped += len(data) - written

    # -- real time

    def start(self, ranges_source: Callable[[], npt.ArrayLike] | None = None) -> None:
        """Emit ``ranges_source()`` every ``period_s`` on a thread (default: an empty 8 m scene)."""
        if self._thread is not None:
            raise RuntimeError("S300Emulator is already running")
        source = ranges_source or (lambda: np.full(BEAMS, 8.0))
        self._stop.clear()
        self.error = None
        self._thread = threading.Thread(target=self._run, args=(source,), name="s300-emulator", daemon=True)
        self._thread.start()

    def _run(self, source: Callable[[], npt.ArrayLike]) -> None:
        next_at = time.monotonic()
        while not self._stop.is_set():
            try:
                self.emit(source())
            except Exception as exc:  # kept for the owner to see, never swallowed: stop() re-raises it
                self.error = exc
                return
            next_at += self.period_s
            delay = next_at - time.monotonic()
            if delay < -self.period_s:
                next_at = time.monotonic()  # fell far behind (a stalled machine): no burst to catch up
            elif delay > 0 and self._stop.wait(delay):
                return

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def stop(self) -> None:
        """Stop the real-time thread (no-op when not running); re-raises an error the thread hit."""
        thread, self._thread = self._thread, None
        if thread is None:
            return
        self._stop.set()
        thread.join(timeout=2.0)
        if self.error is not None:
            raise self.error

    def close(self) -> None:
        """Stop the thread and close a pty master fd we were given; idempotent."""
        try:
            self.stop()
        finally:
            if isinstance(self.output, int):
                os.close(self.output)
                self.output = None

    def __enter__(self) -> S300Emulator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
