"""Ending a helper process we started (the stop relay, the simulated S300's process)."""

from __future__ import annotations

import subprocess
from typing import Any


def end_child(proc: subprocess.Popen[Any], timeout_s: float = 2.0) -> None:
    """SIGTERM, then SIGKILL after ``timeout_s``: a child that ignores the polite signal must not
    keep its port or pty when its owner closes."""
    if proc.poll() is not None:
        return
    proc.terminate()
    try:
        proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=timeout_s)
