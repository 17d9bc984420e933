"""`roomnav diag lidar`: is the S300 link healthy? Every check reports the number it measured.

Without ``--simulate`` the configured port (``lidar.port``) is read for ``--duration`` seconds.
With ``--simulate`` an S300 emulator writes telegrams of a small scene (a room, and a box inside
the warning field but outside the protective field) onto a pty, and the same ``S300Reader`` reads
the pty's slave path: the real code path from bytes to scans.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np

from app.config import Config
from app.diag import Check, Verdict, judge
from hal.config import ScannerFieldConfig
from hal.sick_s300 import BEAMS, SCAN_PERIOD_S, TELEGRAM_BYTES, ParserStats, S300Reader, beam_angles
from hal.sim.s300_emulator import Corruption, S300Emulator, box_scene_ranges, open_pty, room_walls
from hal.types import FloatArray, HalTimeout, Scan

DEVICE = "lidar"
EXPECTED_HZ = 1.0 / SCAN_PERIOD_S
RATE_PASS = 0.9  # of 25 Hz
RATE_WARN = 0.6
CRC_PASS = 0.005  # fraction of telegrams
CRC_WARN = 0.05
SKIP_WARN = 0.01  # fraction of bytes, beyond the first partial telegram
SKIP_FAIL = 0.05
GAP_WARN = 0.02  # lost scans per received scan
LATENCY_PASS_S = 0.010  # emulator write -> scan, on a pty (no wire time)
# `roomnav diag lidar --simulate --inject NAME`: faults a technician can provoke to see checks fail.
INJECTIONS: dict[str, Corruption] = {
    "bitflips": Corruption(bit_error_rate=2e-4),
    "truncate": Corruption(truncate_rate=0.5),
    "garbage": Corruption(garbage_rate=0.5, garbage_max_bytes=256),
}


@dataclass(slots=True)
class Measurement:
    """What one measuring window saw."""

    scans: list[Scan] = field(default_factory=list)
    read_timeouts: int = 0
    window_s: float = 0.0
    end_time: float = 0.0  # the reader clock at the end of the window
    latencies_s: list[float] = field(default_factory=list)


def demo_scene_ranges(fields: ScannerFieldConfig) -> FloatArray:
    """A 6 m x 4 m room with a 0.2 m box straight ahead, inside the warning field only."""
    x0 = (fields.protective_range_m + fields.warning_range_m) / 2.0
    half = min(0.2, fields.warning_half_width_m / 2.0)
    box = (x0, -half, x0 + 0.2, half)
    return box_scene_ranges(beam_angles(), [*room_walls(3.0, 2.0), box])


def run(
    cfg: Config,
    *,
    simulate: bool,
    playback: str | None,
    duration_s: float,
    corruption: Corruption | None = None,
    inject: str | None = None,
) -> list[Check]:
    """Measure the scanner link for ``duration_s``; ``playback`` is for the camera and ignored here.

    ``corruption`` (simulate only) injects faults into the emulator, to see the checks fail.
    A port that cannot be opened raises ``HalOpenError`` (the CLI prints it as one line).
    """
    del playback
    if inject is not None:
        if not simulate or inject not in INJECTIONS:
            raise ValueError(f"inject={inject!r}: needs simulate=True and one of {', '.join(INJECTIONS)}")
        corruption = INJECTIONS[inject]
    lidar = cfg.lidar
    if simulate:
        with _simulated_scanner(cfg, corruption) as (port, emulator), _open_reader(port, cfg) as reader:
            emulator.start(_constant(demo_scene_ranges(lidar.fields)))
            m = _measure(reader, duration_s, emulator)
            emulator.stop()
            stats = reader.parser_stats
    else:
        port = lidar.port
        with _open_reader(port, cfg) as reader:
            m = _measure(reader, duration_s, None)
            stats = reader.parser_stats
    return _checks(port, m, stats, cfg)


def _open_reader(port: str, cfg: Config) -> S300Reader:
    lidar = cfg.lidar
    return S300Reader(port, baudrate=lidar.baudrate, address=lidar.address, timeout_s=lidar.timeout_s)


def _constant(ranges: FloatArray) -> Callable[[], FloatArray]:
    return lambda: ranges


@contextmanager
def _simulated_scanner(cfg: Config, corruption: Corruption | None) -> Iterator[tuple[str, S300Emulator]]:
    master, slave_path = open_pty()
    emulator = S300Emulator(master, address=cfg.lidar.address, fields=cfg.lidar.fields, seed=0)
    if corruption is not None:
        emulator.corruption = corruption
    try:
        yield slave_path, emulator
    finally:
        emulator.close()


def _measure(reader: S300Reader, duration_s: float, emulator: S300Emulator | None) -> Measurement:
    m = Measurement()
    t0 = time.monotonic()
    deadline = t0 + duration_s
    while (now := time.monotonic()) < deadline:
        try:
            scan = reader.read(timeout=min(reader.timeout_s, max(deadline - now, 0.001)))
        except HalTimeout:
            m.read_timeouts += 1
            continue
        m.scans.append(scan)
        if emulator is not None:
            sent = emulator.stats.emit_times.get(scan.scan_number)
            if sent is not None:
                m.latencies_s.append(scan.timestamp - sent)
    m.window_s = time.monotonic() - t0
    m.end_time = time.monotonic()
    return m


# ------------------------------------------------------------------------------------- the checks


def _check(name: str, verdict: Verdict, value: str, limit: str = "", detail: str = "") -> Check:
    return Check(DEVICE, name, verdict, value, limit, detail)


def _checks(port: str, m: Measurement, st: ParserStats, cfg: Config) -> list[Check]:
    checks = [_check("port opens", Verdict.PASS, port, detail=f"{cfg.lidar.baudrate} Bd")]
    checks.append(_rate_check(m))
    checks.append(_crc_check(st))
    checks.append(_framing_check(st))
    checks.append(_skip_check(st))
    if not m.scans:
        checks.append(_check("scans", Verdict.FAIL, "0", f">= 1 in {m.window_s:.1f} s", "no valid telegram"))
        return checks
    last = m.scans[-1]
    checks.append(_status_check(m.scans))
    checks.append(_beams_check(m.scans))
    checks.append(_gap_check(st, len(m.scans)))
    checks.append(_field_check("protective field", [s.protective for s in m.scans], last))
    checks.append(_field_check("warning field", [s.warning for s in m.scans], last))
    checks.append(_age_check(m, cfg.lidar.timeout_s))
    checks.append(_interval_check(m, cfg.lidar.timeout_s))
    if m.latencies_s:
        p95 = float(np.percentile(m.latencies_s, 95))
        checks.append(
            _check(
                "latency",
                judge(p95 <= LATENCY_PASS_S, warn=True),
                f"p95 {p95 * 1e3:.2f} ms",
                f"<= {LATENCY_PASS_S * 1e3:.0f} ms",
                "emulator write -> scan",
            )
        )
    return checks


def _rate_check(m: Measurement) -> Check:
    n = len(m.scans)
    if n >= 3 and m.scans[-1].timestamp > m.scans[0].timestamp:
        hz = (n - 1) / (m.scans[-1].timestamp - m.scans[0].timestamp)
    else:
        hz = n / m.window_s if m.window_s > 0 else 0.0
    ratio = hz / EXPECTED_HZ
    if RATE_PASS <= ratio <= 2 - RATE_PASS:
        verdict = Verdict.PASS
    elif ratio >= RATE_WARN:
        verdict = Verdict.WARN
    else:
        verdict = Verdict.FAIL
    limit = f"{EXPECTED_HZ * RATE_PASS:.1f}..{EXPECTED_HZ * (2 - RATE_PASS):.1f} Hz"
    return _check("telegram rate", verdict, f"{hz:.1f} Hz", limit, f"{n} scans in {m.window_s:.2f} s")


def _crc_check(st: ParserStats) -> Check:
    total = st.telegrams_ok + st.other_blocks + st.crc_errors
    if total == 0:
        return _check("crc errors", Verdict.FAIL, "no telegrams", f"<= {CRC_PASS:.1%}", "nothing to check")
    rate = st.crc_errors / total
    verdict = Verdict.PASS if rate <= CRC_PASS else judge(False, warn=rate <= CRC_WARN)
    detail = f"{st.crc_errors} of {total} telegrams"
    return _check("crc errors", verdict, f"{rate:.1%}", f"<= {CRC_PASS:.1%}", detail)


def _framing_check(st: ParserStats) -> Check:
    bad = st.truncated + st.format_errors
    total = st.telegrams_ok + st.other_blocks + st.crc_errors + bad
    rate = bad / total if total else 0.0
    verdict = Verdict.PASS if rate <= CRC_PASS else judge(False, warn=rate <= CRC_WARN)
    detail = f"{st.truncated} truncated, {st.format_errors} bad size/format"
    return _check("framing errors", verdict, f"{rate:.1%}", f"<= {CRC_PASS:.1%}", detail)


def _skip_check(st: ParserStats) -> Check:
    # Opening the port mid-telegram skips up to one telegram; that alone is no fault.
    excess = max(0, st.bytes_skipped - 2 * TELEGRAM_BYTES)
    rate = excess / st.bytes_in if st.bytes_in else 0.0
    verdict = judge(rate <= SKIP_WARN, warn=rate <= SKIP_FAIL)
    return _check(
        "bytes skipped",
        verdict,
        f"{st.bytes_skipped} B",
        f"<= {SKIP_WARN:.0%} beyond 2 telegrams",
        f"of {st.bytes_in} B received",
    )


def _status_check(scans: list[Scan]) -> Check:
    bad = [s.status for s in scans if s.status != 0]
    if not bad:
        return _check("scanner status", Verdict.PASS, "0x0000", "0x0000")
    detail = f"{len(bad)} of {len(scans)} scans; 0x0100 is lockout"
    return _check("scanner status", Verdict.FAIL, f"0x{bad[-1]:04X}", "0x0000", detail)


def _beams_check(scans: list[Scan]) -> Check:
    counts = sorted({s.ranges.shape[0] for s in scans})
    ok = counts == [BEAMS]
    return _check("beams per scan", judge(ok), ",".join(map(str, counts)), str(BEAMS))


def _gap_check(st: ParserStats, received: int) -> Check:
    rate = st.scan_gaps / max(received, 1)
    verdict = judge(st.scan_gaps == 0, warn=rate <= GAP_WARN)
    detail = f"{st.scan_number_resets} scan-number resets" if st.scan_number_resets else ""
    return _check("lost scans", verdict, str(st.scan_gaps), "0 (scan-number gaps)", detail)


def _field_check(name: str, flags: list[np.ndarray], last: Scan) -> Check:
    hits = sum(bool(f.any()) for f in flags)
    if not hits:
        return _check(name, Verdict.PASS, "clear", "clear")
    mask = last.protective if name.startswith("protective") else last.warning
    nearest = f", nearest {float(last.ranges[mask].min()):.2f} m" if mask.any() else ""
    detail = f"in {hits} of {len(flags)} scans; last scan {int(mask.sum())} beams{nearest}"
    return _check(name, Verdict.WARN, "intrusion", "clear", detail)


def _age_check(m: Measurement, limit_s: float) -> Check:
    age = m.end_time - m.scans[-1].timestamp
    return _check(
        "scan age",
        judge(age <= limit_s),
        f"{age * 1e3:.1f} ms",
        f"<= {limit_s * 1e3:.0f} ms",
        "newest scan at the end of the window",
    )


def _interval_check(m: Measurement, limit_s: float) -> Check:
    limit = f"<= {limit_s * 1e3:.0f} ms"
    if len(m.scans) < 2:
        return _check("scan interval", Verdict.WARN, "n/a", limit, "fewer than 2 scans")
    gaps = np.diff([s.timestamp for s in m.scans])
    worst = float(gaps.max())
    detail = f"median {float(np.median(gaps)) * 1e3:.1f} ms"
    return _check(
        "scan interval", judge(worst <= limit_s, warn=True), f"max {worst * 1e3:.1f} ms", limit, detail
    )
