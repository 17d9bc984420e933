"""`roomnav diag all`: every check a technician needs before and after a shift, in one table.

camera, CAN link, drives (NMT, CiA-402 state, fault code, feedback rate, latencies), scanner
(telegram rate, CRC errors, status, fields), model and map, disk space, clock. Each device module
runs on its own; one that cannot open its device gives a FAIL row naming the device and the
reason, and the others still run. ``--inject NAME`` goes to the emulator that knows NAME.
"""

from __future__ import annotations

import importlib
from pathlib import Path

from app.config import Config
from app.diag import Check, Verdict
from hal.types import HalError

HARDWARE = ("camera", "lidar", "drives")  # the modules with emulators (and INJECTIONS)


def injections() -> dict[str, str]:
    """Fault name -> the device module whose emulator provokes it."""
    out: dict[str, str] = {}
    for device in HARDWARE:
        for name in getattr(importlib.import_module(f"app.diag.{device}"), "INJECTIONS", ()):
            out[str(name)] = device
    return out


def run_all(
    cfg: Config,
    *,
    simulate: bool,
    duration_s: float,
    inject: str | None = None,
    playback: str | None = None,
    recordings: Path | None = None,
) -> list[Check]:
    from app.diag import can, model, system

    target = None
    if inject is not None:
        table = injections()
        if not simulate or inject not in table:
            raise ValueError(f"--inject needs --simulate and one of: {', '.join(table)}")
        target = table[inject]
    checks: list[Check] = []
    for device in HARDWARE:
        module = importlib.import_module(f"app.diag.{device}")
        extra = {"inject": inject} if device == target else {}
        try:
            checks += module.run(cfg, simulate=simulate, playback=playback, duration_s=duration_s, **extra)
        except HalError as exc:  # the device is missing: say so, check the rest
            why = f"{type(exc).__name__}: {exc}"
            checks.append(Check(device, "opens", Verdict.FAIL, "failed", detail=why))
        if device == "camera":
            checks += can.run(cfg, simulate=simulate)
    checks += model.run(cfg, simulate=simulate)
    map_dir, _ = model.map_dir_for(cfg, simulate)
    checks += system.run(recordings or map_dir.parent)
    return checks
