"""`roomnav diag all`: the CAN interface itself (the drives' NMT / CiA-402 / fault checks are in
``app.diag.drives``).

On the robot (``drive.interface = "socketcan"``) the kernel's view of the link is read with
``ip -details -statistics -json link show CHANNEL``: link up, controller state (error-active,
warning, passive, bus-off), the error counters, bus-off restarts, the bitrate systemd-networkd set.
``can_link_checks`` is a pure function of that JSON. The python-can ``virtual`` bus of
``--simulate`` has no controller: the check says so and passes.
"""

from __future__ import annotations

import json
import shutil
import subprocess
from typing import Any

from app.config import Config
from app.diag import Check, Verdict, judge

DEVICE = "can"
EXPECTED_BITRATE = 500_000  # systemd/80-can0.network
STATES = {"ERROR-ACTIVE": Verdict.PASS, "ERROR-WARNING": Verdict.WARN}  # passive, bus-off, stopped: FAIL


def run(cfg: Config, *, simulate: bool) -> list[Check]:
    drive = cfg.drive
    if simulate or drive.interface == "virtual":
        return [
            Check(
                DEVICE, "bus state", Verdict.PASS, "virtual", detail="python-can virtual bus: no controller"
            )
        ]
    if drive.interface != "socketcan":
        return [
            Check(DEVICE, "bus state", Verdict.WARN, "n/a", detail=f"{drive.interface}: no link statistics")
        ]
    ip = shutil.which("ip")
    if ip is None:
        return [Check(DEVICE, "bus state", Verdict.WARN, "n/a", detail="'ip' (iproute2) is not installed")]
    proc = subprocess.run(
        [ip, "-details", "-statistics", "-json", "link", "show", drive.channel],
        capture_output=True,
        text=True,
        timeout=5,
    )
    if proc.returncode != 0:
        why = (proc.stderr.strip().splitlines() or ["no such interface"])[-1]
        return [Check(DEVICE, "link", Verdict.FAIL, "missing", detail=f"{drive.channel}: {why}")]
    try:
        doc = json.loads(proc.stdout)[0]
    except (ValueError, IndexError):
        return [Check(DEVICE, "link", Verdict.FAIL, "unreadable", detail="ip printed no JSON")]
    return can_link_checks(doc, drive.channel)


def can_link_checks(link: dict[str, Any], channel: str) -> list[Check]:
    """Checks from one entry of `ip -details -statistics -json link show` (pure)."""
    checks = []
    up = "UP" in link.get("flags", [])
    checks.append(
        Check(
            DEVICE,
            "link",
            judge(up),
            "up" if up else "down",
            "up",
            f"{channel} ({link.get('operstate', '?')})",
        )
    )
    info = link.get("linkinfo", {})
    data = info.get("info_data", {}) if info.get("info_kind") == "can" else {}
    if not data:
        checks.append(
            Check(DEVICE, "bus state", Verdict.FAIL, "not a CAN link", detail=str(info.get("info_kind")))
        )
        return checks
    state = str(data.get("state", "?"))
    checks.append(Check(DEVICE, "bus state", STATES.get(state, Verdict.FAIL), state, "ERROR-ACTIVE"))
    berr = data.get("berr_counter", {})
    tx, rx = int(berr.get("tx", 0)), int(berr.get("rx", 0))
    worst = max(tx, rx)
    verdict = (
        Verdict.PASS if worst < 96 else Verdict.WARN if worst < 128 else Verdict.FAIL
    )  # ISO 11898 levels
    checks.append(Check(DEVICE, "error counters", verdict, f"tx {tx} rx {rx}", "< 96 (warning level)"))
    bitrate = int(data.get("bittiming", {}).get("bitrate", 0))
    checks.append(
        Check(
            DEVICE,
            "bitrate",
            judge(bitrate == EXPECTED_BITRATE),
            f"{bitrate}",
            f"{EXPECTED_BITRATE} (80-can0.network)",
        )
    )
    stats = info.get("info_xstats", {})
    restarts, bus_off = int(stats.get("restarts", 0)), int(stats.get("bus_off", 0))
    checks.append(
        Check(
            DEVICE,
            "bus-off",
            judge(bus_off == 0, warn=True),
            f"{bus_off} (restarts {restarts})",
            "0",
            "since the link came up",
        )
    )
    rx_err = int(link.get("stats64", {}).get("rx", {}).get("errors", 0))
    checks.append(Check(DEVICE, "rx errors", judge(rx_err == 0, warn=True), str(rx_err), "0"))
    return checks
