"""The hardware-layer demo: the real drivers against their wire-level emulators, in real time.

Two CiA-402 drives are emulated on a python-can ``virtual`` channel and driven by the real
client; an S300 emulator writes telegrams on a pty that the real reader parses; the real D435
recording in ``../shared/data`` plays through the RealSense backend. A short scenario shows what
a technician should see: enable, follow a twist, stop when a box enters the protective field,
report an injected over-current fault, recover with a fault reset.
"""

from __future__ import annotations

import itertools
import json
import os
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from app.config import Config
from app.log import get_logger
from hal.diffdrive import DiffDrive
from hal.sick_s300 import BEAMS, S300Reader, beam_angles
from hal.sim.drive_emulator import DriveEmulatorPair
from hal.sim.s300_emulator import S300Emulator, box_scene_ranges, open_pty, room_walls
from hal.types import HalError, Twist, WheelState

log = get_logger(__name__)
CYCLE_S = 0.02  # the demo's control cycle (50 Hz)
BOX = (0.35, -0.15, 0.65, 0.15)  # a box that appears 0.35 m ahead: inside the protective field
_channels = itertools.count()


def _say(text: str) -> None:
    sys.stdout.write(text + "\n")
    sys.stdout.flush()


def _default_recording() -> Path | None:
    here = Path(__file__).resolve().parent.parent
    env = os.environ.get("ROOMNAV_SHARED_DATA")
    for base in [here.parent / "shared" / "data", *([Path(env)] if env else [])]:
        bag = base / "realsense" / "single_depth_color_640x480.bag"
        if bag.is_file():
            return bag
    return None


def _wait_enabled(drive: Any, deadline_s: float) -> WheelState:
    t_end = time.monotonic() + deadline_s
    state: WheelState = drive.update(time.monotonic())
    while not state.enabled and time.monotonic() < t_end:
        time.sleep(CYCLE_S)  # the control cycle's own pacing, not a wait on a thread
        state = drive.update(time.monotonic())
    return state


def _run_drives_and_scanner(cfg: Config, duration_s: float, summary: dict[str, Any]) -> bool:
    channel = f"roomnav-demo-{os.getpid()}-{next(_channels)}"
    drive_cfg = replace(cfg.drive, backend="cia402", interface="virtual", channel=channel)
    kin = DiffDrive.from_config(drive_cfg)
    angles = beam_angles(BEAMS)
    walls = room_walls(4.0, 2.5)
    box_present = {"on": False}

    def scene() -> np.ndarray:
        boxes = [*walls, BOX] if box_present["on"] else walls
        return box_scene_ranges(angles, boxes)

    ok = True
    master, slave = open_pty()
    with (
        DriveEmulatorPair.from_config(drive_cfg) as emulators,
        S300Emulator(master, fields=cfg.lidar.fields, seed=1) as scanner,
    ):
        emulators.start_realtime()
        drive = emulators.open_client(drive_cfg, poll=False)
        with drive, S300Reader(slave, timeout_s=cfg.lidar.timeout_s) as reader:
            scanner.start(scene)
            _say(f"[drives]  two CiA-402 drives emulated on virtual CAN channel {channel!r}")
            t0 = time.monotonic()
            drive.enable()
            state = _wait_enabled(drive, 2.0)
            enable_ms = (time.monotonic() - t0) * 1e3
            _say(f"[drives]  operation enabled: {state.enabled} after {enable_ms:.0f} ms")
            summary["drives_enabled_ms"] = round(enable_ms, 1)
            ok &= state.enabled

            twist = Twist(0.4, 0.2)
            left, right = kin.to_wheels(twist)
            t_end = time.monotonic() + duration_s / 2
            stopped_at: float | None = None
            box_at: float | None = None
            scans = 0
            while time.monotonic() < t_end:
                scan = reader.read(timeout=0.2)
                scans += 1
                now = time.monotonic()
                if box_at is None and now - t0 > duration_s / 4:
                    box_present["on"] = True
                    box_at = now
                if scan.protective_field and stopped_at is None:
                    drive.stop()  # the demo's stand-in for the interlock: stop on protective intrusion
                    stopped_at = now
                if stopped_at is None:
                    drive.command(left, right)
                state = drive.update(now)
            feedback = (state.left.velocity, state.right.velocity)
            _say(
                f"[drives]  twist {twist.linear:.2f} m/s, {twist.angular:.2f} rad/s -> wheels "
                f"{left:.2f} / {right:.2f} rad/s commanded"
            )
            _say(
                f"[scanner] S300 telegrams on {slave}: {scans} scans parsed, "
                f"{reader.parser_stats.crc_errors} CRC errors, "
                f"{reader.parser_stats.bytes_skipped} bytes skipped"
            )
            if box_at is not None and stopped_at is not None:
                stop_ms = 1e3 * (stopped_at - box_at)
                _say(f"[scanner] box in the protective field -> stopped {stop_ms:.0f} ms after it appeared")
                summary["stop_after_box_ms"] = round(1e3 * (stopped_at - box_at), 1)
            else:
                _say("[scanner] the box never showed in the protective field")
                ok = False
            _say(f"[drives]  wheel feedback at the end: {feedback[0]:.2f} / {feedback[1]:.2f} rad/s")

            emulators.left.inject_overcurrent()
            t_fault = time.monotonic()
            while not state.fault and time.monotonic() - t_fault < 1.0:
                time.sleep(CYCLE_S)
                state = drive.update(time.monotonic())
            _say(f"[drives]  over-current injected on the left drive -> fault: {state.fault or 'NONE'}")
            summary["fault_reported"] = state.fault
            ok &= bool(state.fault)
            drive.fault_reset()
            for _ in range(10):
                time.sleep(CYCLE_S)
                drive.update(time.monotonic())
            drive.enable()
            state = _wait_enabled(drive, 2.0)
            _say(f"[drives]  reset + enable -> enabled: {state.enabled}, fault: {state.fault or 'none'}")
            summary["recovered"] = state.enabled and not state.fault
            ok &= state.enabled and not state.fault
            scanner.stop()
    return ok


def _run_camera(summary: dict[str, Any]) -> bool:
    from hal.config import CameraConfig
    from hal.realsense import EndOfRecording, open_playback

    bag = _default_recording()
    if bag is None:
        _say("[camera]  no D435 recording found beside the repository (../shared/data); skipped")
        return True
    frames = 0
    with open_playback(CameraConfig(backend="playback", playback_file=str(bag), depth=True)) as cam:
        intr = cam.intrinsics
        while True:
            try:
                frame = cam.read(timeout=2.0)
            except EndOfRecording:
                break
            frames += 1
            size = frame.size
    _say(
        f"[camera]  real D435 recording {bag.name}: {frames} frame(s) {size[0]}x{size[1]}, "
        f"fx={intr.fx:.1f} fy={intr.fy:.1f} ppx={intr.ppx:.1f} ppy={intr.ppy:.1f}, "
        f"FOV {intr.hfov_deg:.1f} x {intr.vfov_deg:.1f} deg"
    )
    summary["camera_frames"] = frames
    return frames > 0


def main(cfg: Config, duration_s: float, out_dir: Path) -> int:
    _say("roomnav demo: the hardware layer against its emulators (the navigation demo comes later)")
    summary: dict[str, Any] = {}
    try:
        ok = _run_drives_and_scanner(cfg, duration_s, summary)
        ok &= _run_camera(summary)
    except HalError as exc:
        log.error("demo_failed", error=str(exc))
        raise
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "hal-demo.json").write_text(json.dumps({"ok": ok, **summary}, indent=2) + "\n")
    _say(f"{'OK' if ok else 'FAILED'}: summary in {out_dir / 'hal-demo.json'}")
    return 0 if ok else 1
