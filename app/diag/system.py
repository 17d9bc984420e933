"""`roomnav diag all`: what the robot's computer must provide: disk space for recordings, a sane
clock (monotonic and wall time agree, the wall clock is set, NTP synchronised where timedatectl
can tell)."""

from __future__ import annotations

import shutil
import subprocess
import time
from pathlib import Path

from app.diag import Check, Verdict, judge

DEVICE = "system"
DISK_FAIL_GB = 1.0  # a mapping drive records about 0.5 GB per 10 minutes
DISK_WARN_GB = 5.0
CLOCK_WINDOW_S = 0.2
CLOCK_AGREE_S = 0.05  # wall vs monotonic drift over the window (a step or a slewing clock)
EARLIEST_YEAR = 2025  # a wall clock before this was never set (dead RTC battery)


def run(recordings: Path) -> list[Check]:
    return [disk(recordings), *clock()]


def disk(path: Path) -> Check:
    probe = path
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent  # the recordings folder may not exist yet: its file system counts
    usage = shutil.disk_usage(probe)
    free_gb = usage.free / 1e9
    verdict = Verdict.PASS if free_gb >= DISK_WARN_GB else judge(False, warn=free_gb >= DISK_FAIL_GB)
    return Check(
        DEVICE,
        "disk space",
        verdict,
        f"{free_gb:.1f} GB free",
        f">= {DISK_WARN_GB:g} GB",
        f"{probe}: {usage.free / usage.total:.0%} of {usage.total / 1e9:.0f} GB",
    )


def clock() -> list[Check]:
    w0, m0 = time.time(), time.monotonic()
    time.sleep(CLOCK_WINDOW_S)  # a measuring window, not a wait for another thread
    drift = abs((time.time() - w0) - (time.monotonic() - m0))
    checks = [
        Check(
            DEVICE,
            "clock agreement",
            judge(drift <= CLOCK_AGREE_S, warn=True),
            f"{drift * 1e3:.1f} ms",
            f"<= {CLOCK_AGREE_S * 1e3:.0f} ms over {CLOCK_WINDOW_S:g} s",
            "wall vs monotonic",
        )
    ]
    year = time.gmtime().tm_year
    checks.append(
        Check(
            DEVICE,
            "wall clock",
            judge(year >= EARLIEST_YEAR),
            time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            f"year >= {EARLIEST_YEAR}",
            "recordings and logs carry this time",
        )
    )
    checks.append(_ntp())
    return checks


def _ntp() -> Check:
    exe = shutil.which("timedatectl")
    if exe is None:
        return Check(DEVICE, "ntp", Verdict.WARN, "unknown", "synchronised", "timedatectl is not installed")
    try:
        proc = subprocess.run(
            [exe, "show", "-p", "NTPSynchronized", "--value"], capture_output=True, text=True, timeout=5
        )
    except (OSError, subprocess.TimeoutExpired) as exc:
        return Check(DEVICE, "ntp", Verdict.WARN, "unknown", "synchronised", str(exc))
    if proc.returncode != 0:
        why = (proc.stderr.strip().splitlines() or ["no answer"])[0]
        return Check(DEVICE, "ntp", Verdict.WARN, "unknown", "synchronised", f"timedatectl: {why}")
    synced = proc.stdout.strip() == "yes"
    return Check(
        DEVICE,
        "ntp",
        judge(synced, warn=True),
        "synchronised" if synced else "not synchronised",
        "synchronised",
    )
