"""S300 telegrams: CRC, encoder/parser round trips, both size-field rules, bad data, and the reader."""

from __future__ import annotations

import os
import threading

import numpy as np
import pytest
import serial
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hal.config import LidarConfig
from hal.sick_s300 import (
    BEAMS,
    MAX_TELEGRAM_BYTES,
    PROTOCOL_1_02,
    PROTOCOL_1_03,
    TELEGRAM_BYTES,
    S300Parser,
    S300Reader,
    SizeRule,
    beam_angles,
    crc16_ccitt_false,
    crc16_ccitt_false_reference,
    encode_telegram,
    open_s300,
)
from hal.sim.s300_emulator import S300Emulator, open_pty
from hal.types import HalIOError, HalOpenError, HalTimeout, Lidar

FAST = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def ranges_of(seed: int = 0, n: int = BEAMS) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 8192, n) / 100.0


def version_for(rule: SizeRule) -> int:
    return PROTOCOL_1_02 if rule is SizeRule.PROTOCOL_1_02 else PROTOCOL_1_03


def recrc(telegram: bytes | bytearray) -> bytes:
    """The telegram with its CRC recomputed (after a test edits a header field on purpose)."""
    body = bytes(telegram[:-2])
    return body + crc16_ccitt_false(body, 4).to_bytes(2, "little")


# ------------------------------------------------------------------------------------------ CRC


def test_crc_check_value() -> None:
    assert crc16_ccitt_false(b"123456789") == 0x29B1
    assert crc16_ccitt_false_reference(b"123456789") == 0x29B1


@FAST
@given(st.binary(max_size=2000))
def test_fast_crc_equals_the_table_reference(data: bytes) -> None:
    assert crc16_ccitt_false(data) == crc16_ccitt_false_reference(data)


def test_crc_is_sent_lsb_first_over_byte_4_to_the_byte_before_it() -> None:
    t = encode_telegram(ranges_of())
    assert int.from_bytes(t[-2:], "little") == crc16_ccitt_false_reference(t[4:-2])


# ------------------------------------------------------------------------------- layout, encoder


def test_telegram_layout_is_byte_exact() -> None:
    r = np.zeros(BEAMS)
    r[0], r[270], r[540] = 1.0, 2.5, 81.91
    prot = np.zeros(BEAMS, bool)
    prot[270] = True
    t = encode_telegram(r, prot, prot, scan_number=0x01020304, telegram_number=0x0506, status=0x0100)
    assert len(t) == TELEGRAM_BYTES == 1108
    assert t[:6] == b"\x00" * 6  # reply header, block number
    assert t[6:8] == (547).to_bytes(2, "big")  # protocol 1.03 rule, 541 beams
    assert t[8:12] == b"\xff\x07\x03\x01"
    assert t[12:14] == b"\x01\x00"
    assert t[14:20] == b"\x01\x02\x03\x04\x05\x06"
    assert t[20:24] == b"\xbb\xbb\x11\x11"
    assert t[24:26] == (100).to_bytes(2, "little")
    assert int.from_bytes(t[24 + 2 * 270 : 26 + 2 * 270], "little") == 250 | 0x4000 | 0x8000
    assert int.from_bytes(t[24 + 2 * 540 : 26 + 2 * 540], "little") == 8191


def test_encoder_clamps_to_13_bits() -> None:
    r = np.full(BEAMS, 1.0)
    r[:4] = [-1.0, 100.0, np.nan, np.inf]
    (scan,) = S300Parser().feed(encode_telegram(r), 0.0)
    assert scan.ranges[:4].tolist() == [0.0, 81.91, 81.91, 81.91]


def test_beam_order() -> None:
    a = np.rad2deg(beam_angles())
    assert a.shape == (541,)
    assert a[0] == pytest.approx(-135.0) and a[270] == pytest.approx(0.0) and a[540] == pytest.approx(135.0)
    assert np.all(np.diff(a) > 0)  # counter-clockwise


# ---------------------------------------------------------------------------------- round trips


@FAST
@given(
    cm=st.lists(st.integers(0, 8191), min_size=BEAMS, max_size=BEAMS),
    flags=st.integers(0, 2**32 - 1),
    scan_number=st.integers(0, 2**32 - 1),
    telegram_number=st.integers(0, 2**16 - 1),
    status=st.integers(0, 2**16 - 1),
    address=st.integers(0, 255),
    rule=st.sampled_from(list(SizeRule)),
)
def test_round_trip(
    cm: list[int],
    flags: int,
    scan_number: int,
    telegram_number: int,
    status: int,
    address: int,
    rule: SizeRule,
) -> None:
    bits = np.random.default_rng(flags).random((3, BEAMS)) < 0.3
    ranges = np.asarray(cm) / 100.0
    t = encode_telegram(
        ranges, bits[0], bits[1], bits[2], scan_number=scan_number, telegram_number=telegram_number,
        status=status, address=address, protocol_version=version_for(rule), rule=rule,
    )  # fmt: skip
    parser = S300Parser(address=address)
    (scan,) = parser.feed(t, 12.5)
    assert np.array_equal(np.rint(scan.ranges * 100).astype(int), cm)
    assert np.array_equal(scan.protective, bits[0])
    assert np.array_equal(scan.warning, bits[1])
    assert np.array_equal(scan.reflector, bits[2])
    assert (scan.scan_number, scan.telegram_number, scan.status) == (scan_number, telegram_number, status)
    assert scan.timestamp == 12.5 and scan.protocol_version == version_for(rule)
    assert parser.stats.last_size_rule is rule and parser.buffered == 0


@pytest.mark.parametrize(("rule", "size"), [(SizeRule.PROTOCOL_1_02, 552), (SizeRule.PROTOCOL_1_03, 547),
                                            (SizeRule.PROTOCOL_1_03_NO_FIELDS, 550)])  # fmt: skip
def test_size_rules_are_told_apart(rule: SizeRule, size: int) -> None:
    t = encode_telegram(ranges_of(), protocol_version=version_for(rule), rule=rule)
    assert int.from_bytes(t[6:8], "big") == size and len(t) == 1108
    auto = S300Parser()
    assert len(auto.feed(t, 0.0)) == 1 and auto.stats.last_size_rule is rule
    for other in SizeRule:
        explicit = S300Parser(size_rule=other)
        assert len(explicit.feed(t, 0.0)) == (1 if other is rule else 0)
        if other is not rule:
            assert explicit.stats.format_errors >= 1 and explicit.stats.telegrams_ok == 0


@pytest.mark.parametrize("rule", list(SizeRule))
def test_size_rules_without_a_fixed_beam_count(rule: SizeRule) -> None:
    """Told apart by the CRC alone when the beam count is not known in advance."""
    parser = S300Parser(expected_beams=None)
    for n in (1, 17, 541, 600):
        t = encode_telegram(ranges_of(n, n), protocol_version=version_for(rule), rule=rule)
        (scan,) = parser.feed(t, 0.0)
        assert scan.ranges.shape == (n,) and parser.stats.last_size_rule is rule
    assert parser.stats.rejected == 0


def test_auto_detection_follows_the_version_word() -> None:
    """A 1.02 telegram sized by a 1.03 rule is not a 1.02 telegram."""
    t = encode_telegram(ranges_of(), protocol_version=PROTOCOL_1_02, rule=SizeRule.PROTOCOL_1_03)
    parser = S300Parser()
    assert parser.feed(t, 0.0) == [] and parser.stats.format_errors == 1
    # An unknown version word is tried against every rule.
    t = encode_telegram(ranges_of(), protocol_version=0x0401, rule=SizeRule.PROTOCOL_1_02)
    assert len(S300Parser().feed(t, 0.0)) == 1


# ------------------------------------------------------------------------------------- bad data


def telegram_stream(n: int, first: int = 1) -> list[bytes]:
    return [encode_telegram(ranges_of(i), scan_number=first + i) for i in range(n)]


@FAST
@given(
    garbage=st.lists(st.binary(max_size=300), min_size=4, max_size=4),
    cuts=st.lists(st.integers(1, 3000), max_size=12),
)
def test_resync_after_garbage_and_random_splits(garbage: list[bytes], cuts: list[int]) -> None:
    telegrams = telegram_stream(3)
    stream = garbage[0] + telegrams[0] + garbage[1] + telegrams[1] + garbage[2] + telegrams[2] + garbage[3]
    parser = S300Parser()
    scans = []
    pos = 0
    for cut in sorted(cuts):
        scans += parser.feed(stream[pos:cut], 0.0)
        pos = max(pos, cut)
    scans += parser.feed(stream[pos:], 0.0)
    assert [s.scan_number for s in scans] == [1, 2, 3]
    stats = parser.stats
    assert stats.bytes_in == len(stream) == stats.bytes_parsed + stats.bytes_skipped + parser.buffered
    assert stats.bytes_skipped + parser.buffered == sum(map(len, garbage))


def test_one_byte_at_a_time() -> None:
    stream = b"".join(telegram_stream(3))
    parser = S300Parser()
    scans = [s for i in range(len(stream)) for s in parser.feed(stream[i : i + 1], float(i))]
    assert [s.scan_number for s in scans] == [1, 2, 3]
    assert [s.timestamp for s in scans] == [1107.0, 2215.0, 3323.0]  # stamped when the last byte came


@FAST
@given(st.binary(max_size=5000), st.integers(1, 700))
def test_never_raises_and_stays_bounded(data: bytes, chunk: int) -> None:
    parser = S300Parser(expected_beams=None, address=None)
    for i in range(0, len(data), chunk):
        parser.feed(data[i : i + chunk], 0.0)
        assert parser.buffered <= MAX_TELEGRAM_BYTES


GOOD = telegram_stream(2)
PIECE = st.builds(lambda t, a, b: t[min(a, b) : max(a, b)], st.sampled_from(GOOD), st.integers(0, 1108),
                  st.integers(0, 1108))  # fmt: skip


@FAST
@given(st.lists(st.one_of(st.binary(max_size=64), st.sampled_from(GOOD), PIECE), max_size=8), st.data())
def test_never_raises_on_telegram_fragments(parts: list[bytes], data: st.DataObject) -> None:
    """Good telegrams, garbage and cut-up headers mixed: still no exception."""
    stream = b"".join(parts)
    cut = data.draw(st.integers(0, len(stream)))
    parser = S300Parser()
    parser.feed(stream[:cut], 0.0)
    parser.feed(stream[cut:], 1.0)
    assert parser.stats.bytes_in == len(stream)


def test_garbage_of_zeros_is_bounded() -> None:
    """A line stuck at 0x00 looks like an endless run of sync patterns."""
    parser = S300Parser()
    for _ in range(16):
        assert parser.feed(bytes(4096), 0.0) == []
    assert parser.buffered < 24 and parser.stats.bytes_skipped == 16 * 4096 - parser.buffered
    (scan,) = parser.feed(encode_telegram(ranges_of(), scan_number=9), 0.0)
    assert scan.scan_number == 9


def test_truncated_telegram_then_a_good_one() -> None:
    first, second = telegram_stream(2)
    parser = S300Parser()
    scans = parser.feed(first[:700] + second, 0.0)
    assert [s.scan_number for s in scans] == [2]
    assert parser.stats.truncated == 1 and parser.stats.crc_errors == 0
    assert parser.stats.bytes_skipped == 700


def test_crc_storm_is_counted() -> None:
    parser = S300Parser()
    rng = np.random.default_rng(1)
    for t in telegram_stream(50):
        bad = bytearray(t)
        bad[int(rng.integers(24, len(t)))] ^= 1 << int(rng.integers(8))  # one bit in the data or CRC
        assert parser.feed(bytes(bad), 0.0) == []
    assert parser.stats.crc_errors == 50 and parser.stats.telegrams_ok == 0
    assert len(parser.feed(encode_telegram(ranges_of(), scan_number=51), 0.0)) == 1


def test_wrong_address_is_not_a_header() -> None:
    t = encode_telegram(ranges_of(), address=0x08)
    assert S300Parser().feed(t, 0.0) == []
    assert len(S300Parser(address=0x08).feed(t, 0.0)) == 1
    assert len(S300Parser(address=None).feed(t, 0.0)) == 1


def test_io_block_is_counted_not_returned() -> None:
    t = bytearray(encode_telegram(ranges_of()))
    t[20:22] = b"\xaa\xaa"
    parser = S300Parser()
    assert parser.feed(recrc(t), 0.0) == []
    assert parser.stats.other_blocks == 1 and parser.stats.rejected == 0


def test_scan_number_gaps_wrap_and_resets() -> None:
    parser = S300Parser()
    for n in (1, 2, 5, 6):  # 3 and 4 lost
        parser.feed(encode_telegram(ranges_of(), scan_number=n), 0.0)
    assert parser.stats.scan_gaps == 2
    for n in (0xFFFFFFFF, 0, 1):  # a wrap is no gap; the jump from 6 up to 2**32 - 1 is a backwards step
        parser.feed(encode_telegram(ranges_of(), scan_number=n), 0.0)
    assert parser.stats.scan_gaps == 2 and parser.stats.scan_number_resets == 1
    assert parser.stats.last_scan_number == 1


# --------------------------------------------------------------------------------------- reader


class FakePort:
    """A serial port that returns ``chunks`` one read at a time, then reports ``drained``."""

    def __init__(self, chunks: list[bytes], fail_with: Exception | None = None) -> None:
        self.chunks = list(chunks)
        self.fail_with = fail_with
        self.timeout: float | None = None
        self.drained = threading.Event()
        self.closed = False
        self._never = threading.Event()
        self.fail_now = threading.Event()  # the test says when the port breaks

    @property
    def in_waiting(self) -> int:
        return 0

    def read(self, size: int = 1) -> bytes:
        if self.chunks:
            return self.chunks.pop(0)
        self.drained.set()
        gate = self.fail_now if self.fail_with is not None else self._never
        if gate.wait(self.timeout or 0.01) and self.fail_with is not None:  # a time-out: nothing, later
            raise self.fail_with
        return b""

    def close(self) -> None:
        self.closed = True


def test_reader_over_loop_url_delivers_then_times_out() -> None:
    port = serial.serial_for_url("loop://", timeout=0.01)
    ticks = iter(range(100, 10**6))
    with S300Reader(port, clock=lambda: float(next(ticks)), timeout_s=0.5) as reader:
        assert isinstance(reader, Lidar)
        for t in telegram_stream(3):
            port.write(t)
        scans = [reader.read(timeout=2.0) for _ in range(3)]
        assert [s.scan_number for s in scans] == [1, 2, 3]
        assert all(s.timestamp >= 100.0 for s in scans)
        assert reader.latest() is scans[-1]
        with pytest.raises(HalTimeout, match="no scan within 50 ms"):
            reader.read(timeout=0.05)
        stats = reader.stats
        assert stats.samples == 3 and stats.timeouts == 1 and stats.errors == 0
    port.close()


def test_reader_over_a_pty() -> None:
    master, slave_path = open_pty()
    with S300Reader(slave_path) as reader, S300Emulator(master) as emulator:
        ranges = ranges_of()
        sent = emulator.emit(ranges)
        scan = reader.read(timeout=2.0)
        assert sent and scan.scan_number == 1
        assert np.allclose(scan.ranges, ranges, atol=0.006)
        with pytest.raises(HalTimeout):
            reader.read(timeout=0.05)


def test_reader_surfaces_a_serial_error() -> None:
    port = FakePort(telegram_stream(1), fail_with=serial.SerialException("device disconnected"))
    reader = S300Reader(port)
    try:
        assert reader.read(timeout=2.0).scan_number == 1
        port.fail_now.set()
        with pytest.raises(HalIOError, match="device disconnected") as err:
            reader.read(timeout=2.0)
        assert not isinstance(err.value, HalTimeout)
        with pytest.raises(HalIOError):  # and it stays failed
            reader.read(timeout=0.01)
        assert reader.stats.extra["io_errors"] == 1
    finally:
        reader.close()
    assert not port.closed  # the reader closes only ports it opened


def test_reader_fails_when_the_pty_goes_away() -> None:
    master, slave_path = open_pty()
    reader = S300Reader(slave_path)
    try:
        os.close(master)
        with pytest.raises(HalIOError) as err:
            reader.read(timeout=2.0)
        assert not isinstance(err.value, HalTimeout) and slave_path in str(err.value)
    finally:
        reader.close()


def test_reader_drops_the_oldest_when_nobody_reads() -> None:
    port = FakePort(telegram_stream(5))
    with S300Reader(port, queue_size=2) as reader:
        assert port.drained.wait(2.0)
        assert [reader.read(0.0).scan_number for _ in range(2)] == [4, 5]
        assert reader.stats.extra["dropped"] == 3


def test_close_is_idempotent_and_read_after_close_fails() -> None:
    port = FakePort([])
    reader = S300Reader(port, close_port=True)
    reader.close()
    reader.close()
    assert port.closed and not reader.running
    with pytest.raises(HalIOError, match="closed"):
        reader.read(timeout=0.01)


def test_missing_port_is_one_clear_line() -> None:
    with pytest.raises(HalOpenError) as err:
        S300Reader("/dev/ttyUSB-roomnav-missing")
    assert "/dev/ttyUSB-roomnav-missing" in str(err.value) and "\n" not in str(err.value)
    with pytest.raises(HalOpenError, match="ttyUSB-roomnav-missing"):
        open_s300(LidarConfig(port="/dev/ttyUSB-roomnav-missing"))


def test_open_s300_uses_the_config() -> None:
    port = serial.serial_for_url("loop://", timeout=0.01)
    cfg = LidarConfig(port="loop://", address=8, timeout_s=0.05)
    with open_s300(cfg, port=port) as reader:
        port.write(encode_telegram(ranges_of(), address=7, scan_number=1))
        port.write(encode_telegram(ranges_of(), address=8, scan_number=2))
        assert reader.read(timeout=2.0).scan_number == 2  # address 7 is another scanner
        assert reader.timeout_s == 0.05
    port.close()


def test_unthreaded_reader_polls_in_lock_step() -> None:
    """Lock-step simulation: scans appear exactly when their bytes were written, no thread."""
    port = serial.serial_for_url("loop://", timeout=0)
    t = {"now": 0.0}
    with S300Reader(port, threaded=False, clock=lambda: t["now"]) as reader:
        assert not reader.running
        with pytest.raises(HalTimeout):
            reader.read()  # nothing written yet: at once, not after a wait
        port.write(encode_telegram(np.full(541, 2.0), scan_number=7))
        t["now"] = 0.04
        scan = reader.read()
        assert scan.scan_number == 7 and scan.timestamp == 0.04
        port.write(encode_telegram(np.full(541, 1.0), scan_number=8)[:500])
        with pytest.raises(HalTimeout):
            reader.read()  # half a telegram is no scan
    port.close()
