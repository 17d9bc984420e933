"""SICK S300 continuous data output: telegram encoder, incremental parser and serial reader.

The telegram (distances only, one block; layout, sources and the size-field rules in
``docs/protocols/s300.md``)::

    byte  0-3   00 00 00 00      reply header (the sync pattern)
          4-5   block number     00 00 in continuous output
          6-7   size             u16 BE, in 16-bit words; what it counts depends on the protocol
          8     0xFF             coordination flag
          9     address          0x07 by default (0x08 for a slave-configured scanner)
          10-11 protocol version wire bytes 02 01 (protocol 1.02) or 03 01 (protocol 1.03)
          12-13 status           u16 BE, 0 = normal (01 00 = lockout)
          14-17 scan number      u32 BE
          18-19 telegram number  u16 BE
          20-21 block type       BB BB = distances (AA AA I/O, CC CC reflectors)
          22-23 field id         11 11 (measurement range field 1..5: 1111..5555)
          24-   541 x u16 LE     bits 0-12 distance cm, 13 reflector/distorted, 14 protective, 15 warning
          last 2 CRC-16/CCITT-FALSE over byte 4 .. the byte before the CRC, sent LSB first

Beam order: beam ``i`` is at ``-135 deg + 0.5 deg * i`` (0 = straight ahead, counter-clockwise
positive): beam 0 points right-backwards, beam 270 straight ahead, beam 540 left-backwards. This is
SICK's own order (-45 deg .. 225 deg with 90 deg ahead) shifted so that 0 is forward.

``S300Parser`` is pure logic (bytes and a timestamp in, scans out); ``S300Reader`` runs it on a
thread over any pyserial URL and implements ``hal.types.Lidar``.
"""

from __future__ import annotations

import binascii
import contextlib
import enum
import struct
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, replace
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from hal.config import LidarConfig
from hal.types import DeviceStats, FloatArray, HalIOError, HalOpenError, HalTimeout, Scan

__all__ = [
    "BEAMS",
    "BLOCK_DISTANCE",
    "DEFAULT_ADDRESS",
    "MAX_RANGE_CM",
    "MAX_RANGE_M",
    "PROTOCOL_1_02",
    "PROTOCOL_1_03",
    "SCAN_PERIOD_S",
    "TELEGRAM_BYTES",
    "ParserStats",
    "S300Parser",
    "S300Reader",
    "SerialPort",
    "SizeRule",
    "beam_angles",
    "crc16_ccitt_false",
    "crc16_ccitt_false_reference",
    "decode_words",
    "encode_telegram",
    "encode_words",
    "open_s300",
    "telegram_length",
]

BEAMS = 541  # 270 deg at 0.5 deg
SCAN_PERIOD_S = 0.040
FIRST_BEAM_DEG = -135.0
BEAM_STEP_DEG = 0.5
MAX_RANGE_CM = 0x1FFF  # 13 bits
MAX_RANGE_M = MAX_RANGE_CM / 100.0
DEFAULT_ADDRESS = 0x07

SYNC = b"\x00\x00\x00\x00"
COORDINATION_FLAG = 0xFF
BLOCK_DISTANCE = 0xBBBB
BLOCK_IO = 0xAAAA
BLOCK_REFLECTOR = 0xCCCC
FIELD_IDS = frozenset({0x1111, 0x2222, 0x3333, 0x4444, 0x5555})
PREFIX_LEN = 24  # reply header .. field id: everything before the measurement words
CRC_LEN = 2
# A telegram with every block the S300 can send (I/O, 541 distances, reflectors) stays well under
# this; anything longer is a corrupt size field, and waiting for it would stall the stream.
MAX_TELEGRAM_BYTES = 4096
TELEGRAM_BYTES = PREFIX_LEN + 2 * BEAMS + CRC_LEN  # 1108: one 541-beam distance telegram

# The protocol version word as it appears on the wire, read big-endian like every other header
# word. Drivers that read it little-endian call these "1.02" and "1.03" (see docs/protocols/s300.md).
PROTOCOL_1_02 = 0x0201  # S300 Professional (CMS), firmware 1.x: "compatibility mode"
PROTOCOL_1_03 = 0x0301  # S300 Expert, firmware 2.x and later

_HEADER = struct.Struct(">IHHBBHHIHHH")  # bytes 0..23
_FLAG_REFLECTOR = 0x2000
_FLAG_PROTECTIVE = 0x4000
_FLAG_WARNING = 0x8000

FloatLike = npt.ArrayLike
BoolArray = npt.NDArray[np.bool_]


class SizeRule(enum.Enum):
    """What the size word counts, in 16-bit words. ``value`` is (first counted byte, CRC counted).

    The telegram's total length in bytes is ``2 * size + first_byte + (0 if CRC counted else 2)``.
    """

    # Protocol 1.02: "starting with the 5th byte up to and including the CRC".
    PROTOCOL_1_02 = (4, True)
    # Protocol 1.03 with a measurement range field or I/O configured (the distance output):
    # "starting with the 13th byte up to and including the last byte before the CRC".
    PROTOCOL_1_03 = (12, False)
    # Protocol 1.03 with no I/O and no measurement range field configured:
    # "starting with the 9th byte up to and including the CRC".
    PROTOCOL_1_03_NO_FIELDS = (8, True)

    @property
    def first_byte(self) -> int:
        return int(self.value[0])

    @property
    def counts_crc(self) -> bool:
        return bool(self.value[1])

    @property
    def overhead(self) -> int:
        """Bytes of the telegram the size word does not count."""
        return self.first_byte + (0 if self.counts_crc else CRC_LEN)


def telegram_length(size_words: int, rule: SizeRule) -> int:
    """Total telegram bytes (reply header to CRC) for a size word read under ``rule``."""
    return 2 * size_words + rule.overhead


def size_words_for(total_bytes: int, rule: SizeRule) -> int:
    return (total_bytes - rule.overhead) // 2


def default_rule(protocol_version: int) -> SizeRule:
    """The rule an encoder uses for a version: the one the distance output configuration gives."""
    return SizeRule.PROTOCOL_1_02 if protocol_version == PROTOCOL_1_02 else SizeRule.PROTOCOL_1_03


def candidate_rules(protocol_version: int) -> tuple[SizeRule, ...]:
    """Rules a telegram of this version may use, most likely first; an unknown version tries all."""
    if protocol_version == PROTOCOL_1_02:
        return (SizeRule.PROTOCOL_1_02,)
    if protocol_version == PROTOCOL_1_03:
        return (SizeRule.PROTOCOL_1_03, SizeRule.PROTOCOL_1_03_NO_FIELDS)
    return (SizeRule.PROTOCOL_1_03, SizeRule.PROTOCOL_1_03_NO_FIELDS, SizeRule.PROTOCOL_1_02)


# ------------------------------------------------------------------------------------------ CRC


def _crc_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else (crc << 1)
        table.append(crc & 0xFFFF)
    return tuple(table)


_CRC_TABLE = _crc_table()


def crc16_ccitt_false_reference(data: bytes | bytearray | memoryview) -> int:
    """Table-driven CRC-16/CCITT-FALSE in pure Python: the reference the fast path is tested against."""
    crc = 0xFFFF
    table = _CRC_TABLE
    for b in bytes(data):
        crc = ((crc << 8) & 0xFFFF) ^ table[(crc >> 8) ^ b]
    return crc


def crc16_ccitt_false(data: bytes | bytearray | memoryview, start: int = 0, end: int | None = None) -> int:
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, no xorout) of ``data[start:end]``.

    ``binascii.crc_hqx`` is exactly this polynomial, unreflected, with the initial value passed in:
    a C loop, about 100x the pure-Python table.
    """
    view = memoryview(data)[start:end]
    return binascii.crc_hqx(view, 0xFFFF)


# ------------------------------------------------------------------------------------ beam words

_ANGLES: dict[int, FloatArray] = {}


def beam_angles(n: int = BEAMS) -> FloatArray:
    """Beam angles in radians, beam 0 at -135 deg, counter-clockwise; shared and read-only."""
    angles = _ANGLES.get(n)
    if angles is None:
        if n == BEAMS:
            deg = FIRST_BEAM_DEG + BEAM_STEP_DEG * np.arange(n, dtype=np.float64)
        else:  # a reduced telegram: assume it still spans the whole 270 deg
            deg = np.linspace(FIRST_BEAM_DEG, -FIRST_BEAM_DEG, n) if n > 1 else np.zeros(n)
        angles = np.deg2rad(deg)
        angles.flags.writeable = False
        _ANGLES[n] = angles
    return angles


def _flags(values: FloatLike | None, n: int, name: str) -> BoolArray:
    if values is None:
        return np.zeros(n, dtype=np.bool_)
    out = np.asarray(values, dtype=np.bool_).reshape(-1)
    if out.shape[0] != n:
        raise ValueError(f"{name} has {out.shape[0]} beams, ranges have {n}")
    return out


def encode_words(
    ranges_m: FloatLike,
    protective: FloatLike | None = None,
    warning: FloatLike | None = None,
    reflector: FloatLike | None = None,
) -> npt.NDArray[np.uint16]:
    """Measurement words: distance clamped to 0..8191 cm (NaN = no echo = 8191) plus field bits."""
    r = np.asarray(ranges_m, dtype=np.float64).reshape(-1)
    n = r.shape[0]
    cm = np.rint(np.nan_to_num(r * 100.0, nan=MAX_RANGE_CM, posinf=MAX_RANGE_CM, neginf=0.0))
    words = np.clip(cm, 0, MAX_RANGE_CM).astype(np.uint16)
    words |= _flags(reflector, n, "reflector").astype(np.uint16) << 13
    words |= _flags(protective, n, "protective").astype(np.uint16) << 14
    words |= _flags(warning, n, "warning").astype(np.uint16) << 15
    return words


def decode_words(words: npt.NDArray[np.uint16]) -> tuple[FloatArray, BoolArray, BoolArray, BoolArray]:
    """(ranges m, protective, warning, reflector) from measurement words."""
    ranges = (words & MAX_RANGE_CM).astype(np.float64) * 0.01
    protective = (words & _FLAG_PROTECTIVE) != 0
    return ranges, protective, (words & _FLAG_WARNING) != 0, (words & _FLAG_REFLECTOR) != 0


def encode_telegram(
    ranges_m: FloatLike,
    protective: FloatLike | None = None,
    warning: FloatLike | None = None,
    reflector: FloatLike | None = None,
    *,
    scan_number: int = 0,
    telegram_number: int = 0,
    status: int = 0,
    address: int = DEFAULT_ADDRESS,
    protocol_version: int = PROTOCOL_1_03,
    rule: SizeRule | None = None,
    block_number: int = 0,
    field_id: int = 0x1111,
) -> bytes:
    """One byte-exact continuous-data telegram with a distance block.

    ``rule`` None uses the rule of ``protocol_version`` (``default_rule``). Integer fields are
    truncated to their wire width (the scan number wraps at 2**32 like the scanner's).
    """
    payload = encode_words(ranges_m, protective, warning, reflector).astype("<u2").tobytes()
    total = PREFIX_LEN + len(payload) + CRC_LEN
    size_rule = default_rule(protocol_version) if rule is None else rule
    header = _HEADER.pack(
        0,
        block_number & 0xFFFF,
        size_words_for(total, size_rule) & 0xFFFF,
        COORDINATION_FLAG,
        address & 0xFF,
        protocol_version & 0xFFFF,
        status & 0xFFFF,
        scan_number & 0xFFFFFFFF,
        telegram_number & 0xFFFF,
        BLOCK_DISTANCE,
        field_id & 0xFFFF,
    )
    body = header + payload
    return body + crc16_ccitt_false(body, 4).to_bytes(2, "little")


# ---------------------------------------------------------------------------------------- parser


@dataclass(slots=True)
class ParserStats:
    """What the parser saw. Every byte fed ends up parsed, skipped, or still buffered."""

    telegrams_ok: int = 0  # distance telegrams that passed the CRC and became scans
    other_blocks: int = 0  # telegrams with a good CRC that carry I/O or reflector data (ignored)
    crc_errors: int = 0  # a complete telegram whose CRC failed
    truncated: int = 0  # a telegram whose CRC failed because the next header starts inside it
    format_errors: int = 0  # a header with an impossible size, or a distance block of the wrong length
    bytes_in: int = 0
    bytes_parsed: int = 0
    bytes_skipped: int = 0  # garbage, and the bytes of rejected telegrams
    scan_gaps: int = 0  # scans lost, from jumps in the scan number
    scan_number_resets: int = 0  # the scan number went backwards or repeated (scanner restart)
    last_scan_number: int | None = None
    last_status: int | None = None
    last_protocol_version: int | None = None
    last_size_rule: SizeRule | None = None
    last_beams: int | None = None

    @property
    def rejected(self) -> int:
        return self.crc_errors + self.truncated + self.format_errors

    def counters(self) -> dict[str, float]:
        """Numeric counters (the None fields as -1) for ``DeviceStats.extra``."""
        out: dict[str, float] = {}
        for key, value in asdict(self).items():
            if isinstance(value, SizeRule):
                continue
            out[key] = -1.0 if value is None else float(value)
        return out


class S300Parser:
    """Incremental telegram parser: ``feed(bytes, now) -> scans``; keeps partial data across calls.

    ``size_rule`` None detects the rule from the protocol version word (1.03 has two, told apart by
    the CRC); a rule given explicitly is the only one tried. ``address`` None accepts any device
    address. ``expected_beams`` None accepts any distance block length; the default, 541, makes the
    size word itself tell the rules apart, so a corrupt size is rejected at once instead of waited
    for (with None, a corrupt but plausible size stalls the stream for up to ``MAX_TELEGRAM_BYTES``).
    The parser never raises on input: bad data is counted and skipped, and resynchronisation
    searches for the next ``00 00 00 00 .. .. .. .. FF address`` header.
    """

    def __init__(
        self,
        *,
        address: int | None = DEFAULT_ADDRESS,
        size_rule: SizeRule | None = None,
        expected_beams: int | None = BEAMS,
        scan_number_step: int = 1,
    ) -> None:
        self.address = address
        self.size_rule = size_rule
        self.expected_beams = expected_beams
        self.scan_number_step = scan_number_step
        self.stats = ParserStats()
        self._buf = bytearray()
        self._preferred: SizeRule | None = None  # the rule that last worked is tried first

    @property
    def buffered(self) -> int:
        """Bytes kept for the next feed (a partial telegram, or up to 3 bytes of a partial header)."""
        return len(self._buf)

    def reset(self) -> None:
        """Forget buffered bytes and scan-number history (after reopening the port); keep counters."""
        self._buf.clear()
        self.stats.last_scan_number = None

    def feed(self, data: bytes | bytearray | memoryview, now: float) -> list[Scan]:
        """Parse what ``data`` completes; scans are stamped ``now`` (the time the bytes arrived)."""
        self._buf += data
        self.stats.bytes_in += len(data)
        scans: list[Scan] = []
        pos = self._consume(now, scans)
        del self._buf[:pos]
        return scans

    # -- the state machine: find a header, wait for the telegram, check it, emit or skip one byte

    def _consume(self, now: float, scans: list[Scan]) -> int:
        buf = self._buf
        n = len(buf)
        pos = 0
        while True:
            start = buf.find(SYNC, pos)
            if start < 0:
                # Keep the last 3 bytes: they may be the start of the next header.
                keep = max(pos, n - (len(SYNC) - 1))
                self.stats.bytes_skipped += keep - pos
                return keep
            self.stats.bytes_skipped += start - pos
            pos = start
            if n - pos < PREFIX_LEN:
                return pos
            if not self._plausible_header(pos):
                pos = self._skip(pos, 1)
                continue
            outcome = self._try_telegram(pos, n, now, scans)
            if outcome is None:
                return pos  # wait for more bytes
            pos = outcome

    def _plausible_header(self, pos: int) -> bool:
        buf = self._buf
        if buf[pos + 8] != COORDINATION_FLAG:
            return False
        return self.address is None or buf[pos + 9] == self.address

    def _skip(self, pos: int, count: int) -> int:
        self.stats.bytes_skipped += count
        return pos + count

    def _rules(self, version: int, size_words: int) -> list[tuple[SizeRule, int]]:
        rules: Iterable[SizeRule]
        if self.size_rule is not None:
            rules = (self.size_rule,)
        else:
            rules = candidate_rules(version)
            if self._preferred in rules:  # sorted() is stable: the others keep their order
                rules = sorted(rules, key=lambda r: r is not self._preferred)
        out = []
        for rule in rules:
            total = telegram_length(size_words, rule)
            beams2 = total - PREFIX_LEN - CRC_LEN
            if total > MAX_TELEGRAM_BYTES or beams2 < 0 or beams2 % 2:
                continue
            if self.expected_beams is not None and beams2 // 2 != self.expected_beams:
                continue
            out.append((rule, total))
        return out

    def _try_telegram(self, pos: int, n: int, now: float, scans: list[Scan]) -> int | None:
        """New read position after the telegram at ``pos``, or None when it is still incomplete."""
        buf = self._buf
        size_words = (buf[pos + 6] << 8) | buf[pos + 7]
        version = (buf[pos + 10] << 8) | buf[pos + 11]
        rules = self._rules(version, size_words)
        if not rules:
            self.stats.format_errors += 1
            return self._skip(pos, 1)
        incomplete = False
        for rule, total in rules:
            if n - pos < total:
                incomplete = True  # another rule may still match what has arrived
                continue
            crc = buf[pos + total - 2] | (buf[pos + total - 1] << 8)
            if crc16_ccitt_false(buf, pos + 4, pos + total - 2) == crc:
                self._accept(pos, total, rule, now, scans)
                return pos + total
        if incomplete:
            return None
        if self._header_inside(pos, max(total for _, total in rules)):
            self.stats.truncated += 1
        else:
            self.stats.crc_errors += 1
        return self._skip(pos, 1)

    def _header_inside(self, pos: int, total: int) -> bool:
        """True when another plausible header starts inside ``[pos+1, pos+total)``: a cut telegram."""
        buf = self._buf
        i = buf.find(SYNC, pos + 1, pos + total)
        while i >= 0:
            if i + 10 > len(buf) or self._plausible_header(i):
                return True
            i = buf.find(SYNC, i + 1, pos + total)
        return False

    def _accept(self, pos: int, total: int, rule: SizeRule, now: float, scans: list[Scan]) -> None:
        (_, _, _, _, _, version, status, scan_number, telegram_number, block, _field) = _HEADER.unpack_from(
            self._buf, pos
        )
        st = self.stats
        st.bytes_parsed += total
        st.last_size_rule = rule
        st.last_protocol_version = version
        self._preferred = rule
        if block != BLOCK_DISTANCE:
            st.other_blocks += 1
            return
        count = (total - PREFIX_LEN - CRC_LEN) // 2
        words = np.frombuffer(self._buf, dtype="<u2", count=count, offset=pos + PREFIX_LEN)
        ranges, protective, warning, reflector = decode_words(words)
        self._track_scan_number(scan_number)
        st.telegrams_ok += 1
        st.last_status = status
        st.last_beams = count
        scans.append(
            Scan(
                scan_number=scan_number,
                timestamp=now,
                angles=beam_angles(count),
                ranges=ranges,
                protective=protective,
                warning=warning,
                reflector=reflector,
                status=status,
                telegram_number=telegram_number,
                protocol_version=version,
            )
        )

    def _track_scan_number(self, scan_number: int) -> None:
        st = self.stats
        last = st.last_scan_number
        st.last_scan_number = scan_number
        if last is None:
            return
        delta = (scan_number - last) & 0xFFFFFFFF  # the counter wraps at 2**32
        step = self.scan_number_step
        if delta == 0 or delta >= 0x80000000:
            st.scan_number_resets += 1
        elif delta > step:
            st.scan_gaps += delta // step - 1


# ---------------------------------------------------------------------------------------- reader


class SerialPort(Protocol):
    """The part of ``serial.SerialBase`` the reader uses (a real port, a pty, ``loop://``, a fake)."""

    timeout: float | None

    @property
    def in_waiting(self) -> int: ...

    def read(self, size: int = 1) -> bytes: ...

    def close(self) -> None: ...


POLL_S = 0.02  # serial read time-out: how quickly the reader thread notices close()


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


def _open_port(url: str, baudrate: int) -> SerialPort:
    try:
        import serial
    except ImportError as exc:  # pyserial is a dependency; this is a broken install
        raise HalOpenError(f"lidar port {url}: pyserial is not installed ({exc})") from exc
    try:
        port: SerialPort = serial.serial_for_url(url, baudrate=baudrate, timeout=POLL_S)
    except (serial.SerialException, OSError, ValueError) as exc:
        raise HalOpenError(f"lidar port {url} cannot be opened: {_one_line(exc)}") from exc
    return port


class S300Reader:
    """Reads S300 telegrams on its own thread; ``hal.types.Lidar``.

    ``port`` is a pyserial URL (``/dev/ttyUSB0``, a pty slave path, ``loop://``) or an open serial
    object (``loop://`` has both ends in one object, so tests write into the object they pass).
    Scans are stamped with ``clock()`` when their last byte is read. ``read`` hands out every scan
    once, oldest first; at most ``queue_size`` unread scans are kept (older ones are dropped and
    counted). A serial failure stops the thread and every later ``read`` raises ``HalIOError``.
    """

    def __init__(
        self,
        port: str | SerialPort,
        *,
        baudrate: int = 500_000,
        address: int | None = DEFAULT_ADDRESS,
        size_rule: SizeRule | None = None,
        expected_beams: int | None = BEAMS,
        timeout_s: float = 2 * SCAN_PERIOD_S,
        clock: Callable[[], float] = time.monotonic,
        queue_size: int = 32,
        close_port: bool | None = None,
        threaded: bool = True,
    ) -> None:
        if isinstance(port, str):
            self.port_name = port
            self._port = _open_port(port, baudrate)
            self._close_port = True if close_port is None else close_port
        else:
            self.port_name = str(getattr(port, "port", None) or type(port).__name__)
            self._port = port
            self._close_port = False if close_port is None else close_port
            # A blocking read would keep close() from ever joining; unthreaded, never block at all.
            self._port.timeout = POLL_S if threaded else 0
        self.timeout_s = timeout_s
        self._clock = clock
        self._parser = S300Parser(address=address, size_rule=size_rule, expected_beams=expected_beams)
        self._queue: deque[Scan] = deque()
        self._queue_size = queue_size
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._latest: Scan | None = None
        self._error: HalIOError | None = None
        self._closed = False
        self._dropped = 0
        self._timeouts = 0
        self._last_delivery: float | None = None
        self._max_gap_s = 0.0
        self._late = 0
        self._io_errors = 0
        self._thread: threading.Thread | None = None
        if threaded:
            name = f"s300-reader {self.port_name}"
            self._thread = threading.Thread(target=self._run, name=name, daemon=True)
            self._thread.start()

    # -- the thread, or polling in lock-step simulation

    def poll(self) -> int:
        """Unthreaded mode: parse what the port holds now; returns the number of scans it gave.

        Lock-step simulation reads the scanner this way, so which scans a control cycle sees
        depends only on simulated time, never on thread scheduling.
        """
        if self._thread is not None:
            raise RuntimeError("poll() is for an unthreaded reader (threaded=False)")
        before = self._parser.stats.telegrams_ok
        try:
            waiting = self._port.in_waiting
            data = self._port.read(waiting) if waiting else b""
        except Exception as exc:  # pyserial raises SerialException, OSError
            self._fail(exc)
            return 0
        if data:
            self._deliver(data, self._clock())
        return self._parser.stats.telegrams_ok - before

    def _run(self) -> None:
        port = self._port
        while not self._stop.is_set():
            try:
                data = port.read(max(1, port.in_waiting))
                if data:
                    more = port.in_waiting  # the rest of a burst, so one feed sees it
                    if more:
                        data += port.read(more)
            except Exception as exc:  # pyserial raises SerialException, OSError, TypeError on close
                if not self._stop.is_set():
                    self._fail(exc)
                return
            if data:
                self._deliver(data, self._clock())

    def _deliver(self, data: bytes, now: float) -> None:
        with self._cond:
            scans = self._parser.feed(data, now)
            if not scans:
                return
            for scan in scans:
                if len(self._queue) >= self._queue_size:
                    self._queue.popleft()
                    self._dropped += 1
                self._queue.append(scan)
            self._latest = scans[-1]
            # The longest wait between two deliveries, and how many came later than 1.5 scan
            # periods: a technician's first look at a scanner link that stutters (diag, status).
            if self._last_delivery is not None:
                gap = now - self._last_delivery
                self._max_gap_s = max(self._max_gap_s, gap)
                if gap > 1.5 * SCAN_PERIOD_S:
                    self._late += 1
            self._last_delivery = now
            self._cond.notify_all()

    def _fail(self, exc: BaseException) -> None:
        with self._cond:
            self._io_errors += 1
            self._error = HalIOError(f"lidar port {self.port_name}: read failed: {_one_line(exc)}")
            self._error.__cause__ = exc
            self._cond.notify_all()

    # -- the Lidar protocol

    def read(self, timeout: float | None = None) -> Scan:
        """The next scan not yet returned; HalTimeout after ``timeout`` s (None: ``timeout_s``)."""
        wait_s = self.timeout_s if timeout is None else timeout
        if self._thread is None:
            self.poll()
            wait_s = 0.0  # simulated time does not pass while we wait: what is there is all there is
        deadline = time.monotonic() + wait_s
        with self._cond:
            while True:
                if self._error is not None:
                    raise self._error
                if self._queue:
                    return self._queue.popleft()
                if self._closed:
                    raise HalIOError(f"lidar port {self.port_name}: reader is closed")
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    self._timeouts += 1
                    raise HalTimeout(f"lidar port {self.port_name}: no scan within {wait_s * 1e3:.0f} ms")
                self._cond.wait(remaining)

    def latest(self) -> Scan | None:
        with self._cond:
            return self._latest

    @property
    def parser_stats(self) -> ParserStats:
        """A copy of the parser's counters, consistent at one instant."""
        with self._cond:
            return replace(self._parser.stats)

    @property
    def stats(self) -> DeviceStats:
        with self._cond:
            p = self._parser.stats
            extra = p.counters()
            extra.update(
                dropped=float(self._dropped),
                io_errors=float(self._io_errors),
                max_gap_ms=round(self._max_gap_s * 1e3, 1),
                late_scans=float(self._late),
            )
            return DeviceStats(
                samples=p.telegrams_ok,
                errors=p.rejected + self._io_errors,
                timeouts=self._timeouts,
                reconnects=0,
                extra=extra,
            )

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def close(self) -> None:
        """Stop the thread and close the port if the reader opened it; safe to call twice."""
        with self._cond:
            if self._closed:
                return
            self._closed = True
            self._cond.notify_all()
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0 + 10 * POLL_S)
        if self._close_port:
            # Closing a port that already failed may fail again; there is nothing left to do then.
            with contextlib.suppress(Exception):
                self._port.close()

    def __enter__(self) -> S300Reader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def open_s300(cfg: LidarConfig, **context: Any) -> S300Reader:
    """The ``s300`` lidar backend: ``cfg.port`` opened at ``cfg.baudrate``.

    ``context`` may carry ``clock`` (a time source for the scan stamps) and ``port`` (an open
    serial object used instead of ``cfg.port``); other keys are for other backends and ignored.
    """
    port: str | SerialPort = context.get("port") or cfg.port
    clock: Callable[[], float] = context.get("clock") or time.monotonic
    return S300Reader(
        port,
        baudrate=cfg.baudrate,
        address=cfg.address,
        timeout_s=cfg.timeout_s,
        clock=clock,
    )
