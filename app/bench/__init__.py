"""Benchmarks: ``roomnav bench ...`` prints medians and p95 measured in this process.

Timings are wall-clock on this machine; each benchmark that has a baseline runs it in the same
process and prints the ratio, so numbers from different machines are never compared directly.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, slots=True)
class BenchRow:
    name: str
    median: float
    p95: float
    unit: str
    note: str = ""


def time_calls(fn: Callable[[], object], repeats: int, warmup: int = 3) -> list[float]:
    """Seconds per call of ``fn``, ``repeats`` times after ``warmup`` untimed calls."""
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def row_ms(name: str, seconds: list[float], note: str = "") -> BenchRow:
    a = np.asarray(seconds) * 1e3
    return BenchRow(name, float(np.median(a)), float(np.percentile(a, 95)), "ms", note)


def row_rate(name: str, seconds_per_item: list[float], unit: str, note: str = "") -> BenchRow:
    """A throughput row: items per second from per-item (or per-batch normalised) seconds."""
    a = 1.0 / np.asarray(seconds_per_item)
    # p95 of a rate is its 5th percentile: the slow tail.
    return BenchRow(name, float(np.median(a)), float(np.percentile(a, 5)), unit, note)


def render(title: str, rows: list[BenchRow]) -> str:
    w = max(len(r.name) for r in rows)
    out = [title, f"{'benchmark'.ljust(w)}  {'median':>12}  {'p95/slow':>12}  unit"]
    for r in rows:
        out.append(f"{r.name.ljust(w)}  {r.median:12.3f}  {r.p95:12.3f}  {r.unit}  {r.note}".rstrip())
    return "\n".join(out)
