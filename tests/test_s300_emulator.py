"""The S300 emulator: scene ranges, field bits, real telegrams, injected faults, pty and loop:// output."""

from __future__ import annotations

import os
import threading

import numpy as np
import pytest
import serial

from hal.config import ScannerFieldConfig
from hal.sick_s300 import BEAMS, MAX_RANGE_M, S300Parser, S300Reader, SizeRule, beam_angles
from hal.sim.s300_emulator import (
    Corruption,
    S300Emulator,
    box_scene_ranges,
    field_flags,
    open_pty,
    room_walls,
)

ANGLES = beam_angles()
FIELDS = ScannerFieldConfig(
    protective_range_m=0.5, protective_half_width_m=0.4, warning_range_m=1.2, warning_half_width_m=0.6
)
AHEAD = 270  # the beam at 0 deg


def scene(*boxes: tuple[float, float, float, float]) -> np.ndarray:
    return box_scene_ranges(ANGLES, [*room_walls(3.0, 2.0), *boxes])


def parse(data: bytes) -> tuple[list, S300Parser]:
    parser = S300Parser()
    return parser.feed(data, 0.0), parser


# ------------------------------------------------------------------------------ scene and fields


def test_box_scene_ranges() -> None:
    r = scene((1.0, -0.2, 1.2, 0.2))
    assert r[AHEAD] == pytest.approx(1.0)
    assert r[AHEAD + 180] == pytest.approx(2.0)  # +90 deg: the left wall
    assert r[AHEAD - 180] == pytest.approx(2.0)  # -90 deg: the right wall
    assert r[0] == pytest.approx(2.0 * np.sqrt(2.0))  # -135 deg: the right wall, 2 m to the side
    empty = box_scene_ranges(ANGLES, [])
    assert np.all(empty == MAX_RANGE_M)


def test_box_in_front_raises_the_protective_bits() -> None:
    r = scene((0.3, -0.1, 0.5, 0.1))
    protective, warning = field_flags(ANGLES, r, FIELDS)
    assert protective[AHEAD] and warning[AHEAD]
    hit = np.flatnonzero(protective)
    # The box spans +-atan(0.1/0.3) = +-18.4 deg, i.e. about 37 beams either side of ahead.
    assert hit.min() > AHEAD - 40 and hit.max() < AHEAD + 40
    assert not protective[:100].any() and not protective[-100:].any()  # the walls are outside


def test_box_in_the_warning_field_only() -> None:
    protective, warning = field_flags(ANGLES, scene((0.9, -0.1, 1.1, 0.1)), FIELDS)
    assert not protective.any()
    assert warning[AHEAD] and warning.sum() > 5


def test_nothing_behind_or_without_echo_is_in_a_field() -> None:
    r = np.full(BEAMS, 0.3)
    r[AHEAD] = MAX_RANGE_M  # no echo ahead
    r[AHEAD + 1] = 0.0
    protective, _ = field_flags(ANGLES, r, FIELDS)
    assert not protective[AHEAD] and not protective[AHEAD + 1]
    behind = np.abs(ANGLES) > np.pi / 2 + 1e-9
    assert not protective[behind].any()


# ------------------------------------------------------------------------------------ telegrams


def test_emit_writes_real_telegrams_with_computed_fields() -> None:
    emulator = S300Emulator(fields=FIELDS)
    r = scene((0.3, -0.1, 0.5, 0.1))
    data = emulator.emit(r) + emulator.emit(r)
    scans, parser = parse(data)
    assert [s.scan_number for s in scans] == [1, 2] and parser.stats.rejected == 0
    assert np.allclose(scans[0].ranges, r, atol=0.006)
    assert scans[0].protective_field and scans[0].protective[AHEAD]
    assert emulator.stats.telegrams == 2 and emulator.stats.bytes_written == len(data)


def test_explicit_flags_win_and_fields_none_means_clear() -> None:
    r = scene((0.3, -0.1, 0.5, 0.1))
    (scan,), _ = parse(S300Emulator(fields=None).emit(r))
    assert not scan.protective_field and not scan.warning_field
    flags = np.zeros(BEAMS, bool)
    flags[7] = True
    (scan,), _ = parse(S300Emulator().emit(r, protective=flags, warning=flags, reflector=flags))
    assert np.flatnonzero(scan.protective).tolist() == [7] and scan.reflector[7]


def test_no_echo_values_become_max_range() -> None:
    r = np.full(BEAMS, 2.0)
    r[:3] = [-1.0, np.inf, np.nan]  # mj_multiRay reports -1 for no hit
    (scan,), _ = parse(S300Emulator().emit(r))
    assert scan.ranges[:3].tolist() == [MAX_RANGE_M] * 3


@pytest.mark.parametrize("rule", list(SizeRule))
def test_protocol_versions_and_rules(rule: SizeRule) -> None:
    version = 0x0201 if rule is SizeRule.PROTOCOL_1_02 else 0x0301
    emulator = S300Emulator(protocol_version=version, size_rule=rule)
    (scan,), parser = parse(emulator.emit(np.full(BEAMS, 1.0)))
    assert scan.protocol_version == version and parser.stats.last_size_rule is rule


def test_bad_status() -> None:
    emulator = S300Emulator()
    emulator.status = 0x0100
    (scan,), _ = parse(emulator.emit(np.full(BEAMS, 1.0)))
    assert scan.status == 0x0100 and not scan.status_ok


# ----------------------------------------------------------------------------------- corruption


def corrupted(seed: int, faults: Corruption) -> bytes:
    emulator = S300Emulator(seed=seed)
    emulator.corruption = faults
    return b"".join(emulator.emit(np.full(BEAMS, 1.0 + i / 100)) for i in range(40))


def test_corruption_is_deterministic() -> None:
    faults = Corruption(bit_error_rate=1e-4, truncate_rate=0.1, garbage_rate=0.1)
    assert corrupted(3, faults) == corrupted(3, faults)
    assert corrupted(3, faults) != corrupted(4, faults)


def test_bit_flips_become_crc_errors() -> None:
    scans, parser = parse(corrupted(0, Corruption(bit_error_rate=1e-3)))
    assert parser.stats.crc_errors >= 30 and len(scans) <= 5


def test_truncation_is_counted() -> None:
    emulator = S300Emulator(seed=1)
    emulator.corruption = Corruption(truncate_rate=0.5)
    scans, parser = parse(b"".join(emulator.emit(np.full(BEAMS, 1.0)) for _ in range(40)))
    cut = emulator.stats.truncated
    assert 10 < cut < 30
    assert len(scans) == 40 - cut  # a cut telegram never takes the good one after it down with it
    # Cuts inside the 24-byte header can look like plain garbage; the rest are counted as truncated.
    assert cut // 2 <= parser.stats.truncated <= cut


def test_garbage_is_skipped() -> None:
    emulator = S300Emulator(seed=2)
    emulator.corruption = Corruption(garbage_rate=0.5, garbage_max_bytes=200)
    data = b"".join(emulator.emit(np.full(BEAMS, 1.0)) for _ in range(40))
    scans, parser = parse(data)
    assert len(scans) == 40 and emulator.stats.garbage_bytes > 0
    assert parser.stats.bytes_skipped + parser.buffered == emulator.stats.garbage_bytes


def test_silence_for_n_telegrams_and_until_cleared() -> None:
    emulator = S300Emulator()
    r = np.full(BEAMS, 1.0)
    emulator.silence(3)
    assert [emulator.emit(r) for _ in range(3)] == [b""] * 3
    first = emulator.emit(r)
    emulator.silence()
    assert all(emulator.emit(r) == b"" for _ in range(10))
    emulator.clear_silence()
    scans, parser = parse(first + emulator.emit(r))
    assert [s.scan_number for s in scans] == [4, 15]  # the scanner kept counting while silent
    assert parser.stats.scan_gaps == 10 and emulator.stats.silenced == 13


# ---------------------------------------------------------------------------------------- outputs


def test_pty_is_raw() -> None:
    master, slave_path = open_pty()
    try:
        port = serial.serial_for_url(slave_path, timeout=1.0)
        payload = bytes(range(256)) * 4  # CR, LF, ^C, ^Q, ^S and 0xFF must all pass unchanged
        os.write(master, payload)
        assert port.read(len(payload)) == payload
        port.close()
    finally:
        os.close(master)


def test_lock_step_onto_loop_url() -> None:
    port = serial.serial_for_url("loop://", timeout=0.01)
    emulator = S300Emulator(port)
    with S300Reader(port) as reader:
        for i in range(3):
            emulator.emit(np.full(BEAMS, 1.0 + i))
            assert reader.read(timeout=2.0).ranges[0] == pytest.approx(1.0 + i)
    port.close()


def test_real_time_thread_over_a_pty() -> None:
    master, slave_path = open_pty()
    with S300Reader(slave_path) as reader, S300Emulator(master) as emulator:
        emulator.start(lambda: np.full(BEAMS, 2.0))
        assert emulator.running
        scans = [reader.read(timeout=1.0) for _ in range(3)]
        emulator.stop()
        assert not emulator.running
        assert [s.scan_number for s in scans] == [1, 2, 3]
        assert all(s.scan_number in emulator.stats.emit_times for s in scans)
        emulator.stop()  # idempotent


def test_a_failing_output_stops_the_thread_and_is_reraised() -> None:
    wrote = threading.Event()

    class Broken:
        def write(self, data: bytes) -> int:
            wrote.set()
            raise OSError("wire cut")

    emulator = S300Emulator(Broken())
    emulator.start()
    assert wrote.wait(2.0)
    with pytest.raises(OSError, match="wire cut"):
        emulator.stop()
    emulator.close()  # the error was reported once; closing after it is quiet


def test_start_twice_is_an_error() -> None:
    with S300Emulator() as emulator:
        emulator.start()
        with pytest.raises(RuntimeError, match="already running"):
            emulator.start()


def test_nobody_reading_drops_instead_of_blocking() -> None:
    master, _ = open_pty()
    with S300Emulator(master) as emulator:
        for _ in range(40):  # more than the pty buffer holds
            emulator.emit(np.full(BEAMS, 1.0))
        assert emulator.stats.bytes_dropped > 0
