"""Simulation clocks: lock-step for tests and evaluation, real time for demonstrations.

Both advance the simulation by the same fixed ``dt`` per tick, so physics and rendering never
depend on which clock runs them: same seed and commands -> the same trajectory and bit-identical
frames. They differ only in ``now()`` (the timestamps stamped on samples) and in pacing: the
real-time clock sleeps until each tick's wall-clock deadline.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Protocol, runtime_checkable


@runtime_checkable
class Clock(Protocol):
    @property
    def dt(self) -> float: ...

    @property
    def steps(self) -> int: ...

    @property
    def sim_time(self) -> float: ...

    def now(self) -> float: ...

    def tick(self) -> float: ...


class LockStepClock:
    """Simulated time: ``now() == start + steps * dt``; ``tick()`` advances one step at once."""

    def __init__(self, dt: float, start: float = 0.0) -> None:
        if dt <= 0:
            raise ValueError(f"clock dt must be > 0, got {dt}")
        self._dt = dt
        self._start = start
        self._steps = 0

    @property
    def dt(self) -> float:
        return self._dt

    @property
    def steps(self) -> int:
        return self._steps

    @property
    def sim_time(self) -> float:
        # multiplied, never accumulated: no float drift between runs of different lengths
        return self._start + self._steps * self._dt

    def now(self) -> float:
        return self.sim_time

    def tick(self) -> float:
        self._steps += 1
        return self.now()


class RealTimeClock:
    """Wall time: ``now()`` is ``time_fn()`` (monotonic), ``tick()`` sleeps to the next deadline.

    A tick that is already late does not sleep; ``overruns`` counts them (the simulation then
    runs slower than real time, it never skips steps).
    """

    def __init__(
        self,
        dt: float,
        time_fn: Callable[[], float] = time.monotonic,
        sleep_fn: Callable[[float], None] = time.sleep,
    ) -> None:
        if dt <= 0:
            raise ValueError(f"clock dt must be > 0, got {dt}")
        self._dt = dt
        self._time = time_fn
        self._sleep = sleep_fn
        self._t0 = time_fn()
        self._steps = 0
        self.overruns = 0

    @property
    def dt(self) -> float:
        return self._dt

    @property
    def steps(self) -> int:
        return self._steps

    @property
    def sim_time(self) -> float:
        return self._steps * self._dt

    def now(self) -> float:
        return self._time()

    def tick(self) -> float:
        self._steps += 1
        late = -self.until_deadline()
        if late < 0:
            self._sleep(-late)
        elif late > self._dt:
            self.overruns += 1
        return self.now()

    def rebase(self) -> None:
        """Make the current step due now: time spent before pacing starts is not caught up."""
        self._t0 = self._time() - self._steps * self._dt

    def until_deadline(self) -> float:
        """Seconds until the current step's wall-clock deadline (negative when late)."""
        return self._t0 + self._steps * self._dt - self._time()
