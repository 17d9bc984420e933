"""The collector's pauses: start-up objects frozen out of its walk, long collections logged."""

from __future__ import annotations

import gc
from collections.abc import Iterator

import pytest
import structlog

from app.gc_pauses import GcPauseLog, freeze_start_up_objects

pytestmark = pytest.mark.realtime  # wall-clock timing: CI runs it alone (pyproject.toml)


@pytest.fixture
def unfrozen() -> Iterator[None]:
    yield
    gc.unfreeze()  # the rest of the test session collects as before


def test_freezing_takes_the_start_up_objects_out_of_a_full_collection(unfrozen: None) -> None:
    cycles = []
    for _ in range(20000):  # objects a full collection has to walk (cyclic, never garbage)
        a: list[object] = []
        a.append(a)
        cycles.append(a)
    gc.collect()
    tracked = len(gc.get_objects(generation=2))
    frozen = freeze_start_up_objects()
    assert frozen >= 20000
    assert len(gc.get_objects(generation=2)) < tracked - 20000  # no longer walked by gen 2
    assert freeze_start_up_objects(collect=False) >= frozen  # later freezes walk nothing


def test_a_collection_longer_than_the_limit_is_logged_with_its_generation() -> None:
    watch = GcPauseLog(warn_ms=0.0).install()  # every collection counts as long
    try:
        with structlog.testing.capture_logs() as logs:
            gc.collect()
    finally:
        watch.remove()
    assert watch not in gc.callbacks
    pauses = [e for e in logs if e["event"] == "gc_pause"]
    assert watch.pauses >= 1 and pauses and pauses[-1]["generation"] == 2
    assert watch.longest_ms > 0.0


def test_short_collections_are_not_logged() -> None:
    watch = GcPauseLog(warn_ms=10_000.0).install()
    try:
        with structlog.testing.capture_logs() as logs:
            gc.collect(0)
    finally:
        watch.remove()
    assert watch.pauses == 0 and not [e for e in logs if e["event"] == "gc_pause"]
