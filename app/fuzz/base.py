"""What the fuzz modules share: the outcome names, ``ABORT_S``, an input (``FuzzInput``), the errors.

An input is a hang after more than ``HANG_CPU_S`` of CPU (``app.fuzz.runner``) or ``ABORT_S`` of
wall time; ``ABORT_S`` is here because the control target's socket waits as long.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Final

ABORT_S: Final = 10.0  # an input still running after this much wall time is stopped and counted as a hang

ACCEPTED, REJECTED, CRASH, HANG = "accepted", "rejected", "crash", "hang"


class CorpusError(RuntimeError):
    """A valid input of the corpus was not accepted: the corpus (or the code) is broken."""


class PropertyViolation(Exception):
    """The target returned, but what it returned (or the error it raised) breaks its contract."""


class _Abort(BaseException):
    """Raised by SIGALRM into an input that runs past ABORT_S (a BaseException: no handler eats it)."""


@dataclass(frozen=True, slots=True)
class FuzzInput:
    """One input: its bytes, target-specific knobs (JSON-serialisable) and how it was made."""

    data: bytes
    meta: Mapping[str, Any] = field(default_factory=dict)
    how: str = ""
