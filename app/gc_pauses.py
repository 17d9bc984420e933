"""Python's cyclic garbage collector in a process with a safety thread: freeze what start-up built,
log every collection that held the process for long.

A full (generation 2) collection walks every tracked object with the GIL held: no other thread
runs meanwhile. The map's keypoints, RoomNet's session, the world and the drivers are tens of
thousands of objects that live as long as the process; walking them all is a pause long enough
for the interlock's 80 ms scanner-silence limit. ``gc.freeze()`` after start-up moves them out of
the collector's reach (they are never garbage), so a collection walks only what the control loop
made since. ``GcPauseLog`` names any pause left, so the next one is found in the log, not guessed.
"""

from __future__ import annotations

import gc
import time
from typing import Any

from app.log import get_logger

log = get_logger(__name__)

WARN_MS = 20.0  # a collection longer than this is logged (a quarter of the scanner-silence limit)


def freeze_start_up_objects(*, collect: bool = True) -> int:
    """Move every object to the permanent generation, after a collection (``collect``) so that no
    garbage is frozen; returns how many are frozen. The collection is itself a pause: collect
    before any safety thread runs, and later freeze without it (``gc.freeze`` walks nothing)."""
    if collect:
        gc.collect()
    gc.freeze()
    return gc.get_freeze_count()


class GcPauseLog:
    """A ``gc.callbacks`` entry logging collections longer than ``warn_ms`` (``gc_pause``)."""

    def __init__(self, warn_ms: float = WARN_MS) -> None:
        self.warn_ms = warn_ms
        self.longest_ms = 0.0
        self.pauses = 0  # collections over warn_ms
        self._t0 = 0.0

    def __call__(self, phase: str, info: dict[str, Any]) -> None:
        if phase == "start":
            self._t0 = time.perf_counter()
            return
        ms = (time.perf_counter() - self._t0) * 1e3
        self.longest_ms = max(self.longest_ms, ms)
        if ms > self.warn_ms:
            self.pauses += 1
            gen, collected = info.get("generation"), info.get("collected")
            log.warning("gc_pause", ms=round(ms, 1), generation=gen, collected=collected)

    def install(self) -> GcPauseLog:
        if self not in gc.callbacks:
            gc.callbacks.append(self)
        return self

    def remove(self) -> None:
        if self in gc.callbacks:
            gc.callbacks.remove(self)
