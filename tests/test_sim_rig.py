"""The simulated robot behind the real drivers: CAN frames, S300 telegram bytes, MuJoCo frames."""

from __future__ import annotations

import dataclasses
import os
import time
from pathlib import Path

import numpy as np
import pytest

import hal
from hal.config import CameraConfig, DriveConfig, LidarConfig
from hal.diffdrive import DiffDrive
from hal.sim.geometry import Pose2D
from hal.sim.rig import SimRig, wait_until
from hal.sim.scanner_process import START_TIMEOUT_S, PoseBoard
from hal.sim.world import Box, load_world
from hal.types import HalOpenError, HalTimeout, Twist


def enable(rig: SimRig, drive: hal.DriveBase) -> None:
    drive.enable()
    assert wait_until(rig, lambda: drive.update(rig.now()).enabled, 2.0), "drives did not enable"


def drive_for(rig: SimRig, drive: hal.DriveBase, twist: Twist, seconds: float) -> None:
    left, right = DiffDrive.from_config(rig.drive_cfg).to_wheels(twist)
    end = rig.now() + seconds
    while rig.now() < end - 1e-9:
        drive.command(left, right)
        drive.update(rig.now())
        rig.step()


def test_sim_backends_need_a_rig() -> None:
    with pytest.raises(HalOpenError, match="needs a running simulator"):
        hal.open_drive(DriveConfig(backend="sim"))


def test_real_drive_client_moves_the_simulated_robot() -> None:
    with SimRig("warehouse-4", start="dock") as rig:
        drive = hal.open_drive(DriveConfig(backend="sim"), rig=rig)
        enable(rig, drive)
        x0 = rig.pose.x
        drive_for(rig, drive, Twist(0.3, 0.0), 2.0)
        state = drive.update(rig.now())
        # 0.3 m/s for 2 s, less the ramp up at the profile acceleration: well over 0.5 m
        assert 0.5 < rig.pose.x - x0 < 0.61
        assert abs(rig.pose.y - 4.5) < 1e-6 and rig.sim.collisions == 0
        # wheel feedback came back from the emulated drives' TPDOs, in wheel rad/s
        assert state.left.velocity == pytest.approx(3.0, abs=0.05)
        assert state.right.velocity == pytest.approx(3.0, abs=0.05)


def test_scanner_telegrams_arrive_at_25_hz_of_simulated_time() -> None:
    with SimRig("warehouse-4", start="dock") as rig:
        lidar = hal.open_lidar(LidarConfig(backend="sim"), rig=rig)
        scans = []
        for _ in range(50):  # 1 s at dt = 20 ms
            rig.step()
            try:
                scans.append(lidar.read())
            except HalTimeout:
                continue
        assert len(scans) == 25
        assert [s.scan_number for s in scans] == list(range(scans[0].scan_number, scans[0].scan_number + 25))
        assert np.allclose(np.diff([s.timestamp for s in scans]), 0.04)
        assert lidar.stats.extra["crc_errors"] == 0


def test_box_in_front_raises_the_protective_bit_in_parsed_telegrams() -> None:
    base = load_world("warehouse-4")
    with_box = dataclasses.replace(base, boxes=(*base.boxes, Box("test-box", (3.2, 4.5), (0.3, 0.4, 0.6))))
    seen = {}
    for name, world in (("clear", base), ("box", with_box)):
        with SimRig(world, start="dock") as rig:
            lidar = rig.open_lidar()
            rig.advance(0.1)
            scan = lidar.read()
            seen[name] = (scan.protective_field, scan.warning_field, float(scan.ranges[270]))
    assert seen["clear"][0] is False
    assert seen["box"][0] is True and seen["box"][1] is True
    assert seen["box"][2] == pytest.approx(3.05 - 2.75, abs=0.01)  # box face - scanner position


def test_lock_step_is_deterministic_to_the_bit() -> None:
    def run() -> tuple[list[tuple[float, float, float]], bytes, bytes]:
        with SimRig("warehouse-4", start="dock", seed=3) as rig:
            drive = rig.open_drive()
            lidar = rig.open_lidar()
            camera = rig.open_camera(CameraConfig(backend="sim", width=320, height=240))
            enable(rig, drive)
            poses = []
            for k in range(5):
                drive_for(rig, drive, Twist(0.3, 0.4 * (-1) ** k), 0.4)
                poses.append((rig.pose.x, rig.pose.y, rig.pose.yaw))
            scan = lidar.read()
            return poses, scan.ranges.tobytes(), camera.read().color.tobytes()

    assert run() == run()


@pytest.mark.realtime
def test_real_time_rig_runs_the_threaded_reader_on_a_pty() -> None:
    with SimRig("warehouse-4", start="dock", realtime=True) as rig:
        lidar = rig.open_lidar()
        assert rig.scanner_path.startswith("/dev/pts/")
        rig.start()
        first = lidar.read(timeout=START_TIMEOUT_S)  # the scanner process starting
        scans = [first, *(lidar.read(timeout=1.0) for _ in range(3))]
        rig.check()
        assert [s.scan_number for s in scans] == sorted(s.scan_number for s in scans)
        assert all(len(s.ranges) == 541 for s in scans)


@pytest.mark.realtime
def test_the_real_time_scanner_is_a_process_of_its_own_that_follows_the_robot() -> None:
    with SimRig("warehouse-4", start="dock", realtime=True) as rig:
        lidar = rig.open_lidar()
        with pytest.raises(RuntimeError, match="process of its own"):
            rig.scanner.silence(None)  # no emulator here to inject into: said, not ignored
        rig.start()
        proc = rig._scanner_proc
        assert proc is not None and proc._proc.pid != os.getpid()
        lidar.read(timeout=START_TIMEOUT_S)
        lock_step = SimRig("warehouse-4", start="dock")
        with lock_step:
            here = lock_step.sim.scan()
        ahead = lidar.read(timeout=1.0).ranges
        assert np.abs(ahead - here).max() < 0.05  # the same pose, the same world: the same ranges
        # Moved 2 m: the scanner process casts from the published pose.
        rig.teleport(Pose2D(rig.pose.x + 2.0, rig.pose.y, rig.pose.yaw))
        moved_at = time.monotonic()
        scan = lidar.read(timeout=1.0)
        while scan.timestamp < moved_at + 0.1:  # the scans queued before the move
            scan = lidar.read(timeout=1.0)
        moved = scan.ranges
        assert np.abs(moved - here).max() > 0.5
        # The scanner process gone: check() says so, and the reader hears nothing more.
        proc._proc.kill()
        proc._proc.wait(timeout=5.0)
        with pytest.raises(HalOpenError, match="simulated S300 process exited"):
            rig.check()
        with pytest.raises(HalTimeout):
            for _ in range(5):
                lidar.read(timeout=0.2)
    assert proc._proc.poll() is not None


def test_the_pose_board_hands_whole_poses_across(tmp_path: Path) -> None:
    board = PoseBoard(tmp_path / "pose", create=True)
    other = PoseBoard(tmp_path / "pose")
    assert other.read() is None  # nothing published yet
    board.publish(Pose2D(1.5, -2.0, 0.25))
    assert other.read() == Pose2D(1.5, -2.0, 0.25)
    board.publish(Pose2D(0.0, 0.0, 0.0))
    assert other.read() == Pose2D(0.0, 0.0, 0.0)
    other.close()
    board.close()
