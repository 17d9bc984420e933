"""S300 telegram throughput on one core: parsing (whole stream, and in random chunks) and encoding.

The robot needs 25 telegrams/s; these rows say how much of one core that costs. ``app.bench.hal``
includes ``rows()`` in ``roomnav bench hal``.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from app.bench import BenchRow, render, row_rate, time_calls
from app.config import Config
from hal.sick_s300 import BEAMS, S300Parser, encode_telegram

SEED = 0


def _scan_inputs(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    ranges = rng.uniform(0.05, 30.0, BEAMS)
    return ranges, rng.random(BEAMS) < 0.1, rng.random(BEAMS) < 0.2


def _stream(n: int, rng: np.random.Generator) -> bytes:
    ranges, protective, warning = _scan_inputs(rng)
    return b"".join(encode_telegram(ranges, protective, warning, scan_number=i) for i in range(n))


def _chunks(stream: bytes, rng: np.random.Generator) -> list[bytes]:
    """The stream cut where a serial port might cut it: 1 byte to 2 telegrams at a time."""
    out = []
    pos = 0
    while pos < len(stream):
        step = int(rng.integers(1, 2217))
        out.append(stream[pos : pos + step])
        pos += step
    return out


def _expect(got: int, want: int) -> None:
    if got != want:  # a benchmark of a parser that drops telegrams would measure nothing
        raise RuntimeError(f"parser returned {got} scans of {want}")


def rows(quick: bool) -> list[BenchRow]:
    """Parse (one buffer; random chunks) and encode throughput, in telegrams/s."""
    rng = np.random.default_rng(SEED)
    n = 100 if quick else 1000
    repeats = 3 if quick else 15
    stream = _stream(n, rng)
    chunks = _chunks(stream, rng)

    def parse_whole() -> None:
        _expect(len(S300Parser().feed(stream, 0.0)), n)

    def parse_chunks() -> None:
        parser = S300Parser()
        _expect(sum(len(parser.feed(c, 0.0)) for c in chunks), n)

    ranges, protective, warning = _scan_inputs(rng)

    def encode() -> None:
        for i in range(n):
            encode_telegram(ranges, protective, warning, scan_number=i)

    def per_telegram(fn: Callable[[], object]) -> list[float]:
        return [s / n for s in time_calls(fn, repeats, warmup=1)]

    note = f"{n} x {len(stream) // n} B telegrams"
    return [
        row_rate("s300 parse, one buffer", per_telegram(parse_whole), "telegrams/s", note),
        row_rate(
            "s300 parse, random chunks", per_telegram(parse_chunks), "telegrams/s", f"{len(chunks)} reads"
        ),
        row_rate("s300 encode", per_telegram(encode), "telegrams/s", note),
    ]


def main(cfg: Config, quick: bool = False) -> str:
    """``roomnav bench`` entry point for this module alone."""
    del cfg
    return render("SICK S300 telegrams (one core)", rows(quick))
