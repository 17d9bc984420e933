"""Simulated drives through the real drivers: routes, what is recorded, faults and collisions reported.

Short drives in warehouse-4 (lock-step, a few simulated seconds each). The coverage drives and
what the mapping makes of them are in tests/test_sim_mapping.py.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from app.recording import TOPIC_ODOM, TOPIC_SCAN, TOPIC_WHEELS, RecordingReader, RecordingWriter
from app.sim_drive import (
    DoorCrossing,
    DriveResult,
    Goto,
    Route,
    RouteError,
    TwistSegment,
    WheelOdometer,
    drive_route,
    load_route,
    parse_route,
)
from hal.config import DriveConfig
from hal.sim.rig import SimRig
from hal.sim.robot import RobotParams
from hal.types import DrivePowerState, DriveStatus, WheelState

# dock start (2.5, 4.5) facing east; the dock-office door is at (3.0, 7.0), 1.2 m wide
THROUGH_DOCK_OFFICE = Route.through([(3.0, 5.2), (3.0, 8.2)], "dock -> office")
SPIN_AND_GO = Route((TwistSegment(0.0, 0.8, 2.0), TwistSegment(0.3, 0.0, 1.5)), "spin, then forward")


def _record(
    tmp_path: Path, route: Route, name: str = "drive.mcap", **rig: object
) -> tuple[DriveResult, Path]:
    path = tmp_path / name
    with (
        SimRig("warehouse-4", start="dock", **rig) as sim,  # type: ignore[arg-type]
        RecordingWriter(path, metadata={"clock": "sim"}) as rec,
    ):
        result = drive_route(sim, route, recorder=rec)
    return result, path


# ----------------------------------------------------------------------------------- route files


def test_route_files_waypoints_segments_and_mixed_legs(tmp_path: Path) -> None:
    (tmp_path / "w.toml").write_text('name = "w"\nwaypoints = [[1, 2], [3.5, 4]]\n')
    assert load_route(tmp_path / "w.toml") == Route((Goto(1.0, 2.0), Goto(3.5, 4.0)), "w")
    (tmp_path / "s.toml").write_text(
        "[[segments]]\nlinear = 0.3\nseconds = 2\n[[segments]]\nangular = 0.5\nseconds = 1\n"
    )
    assert load_route(tmp_path / "s.toml").legs == (TwistSegment(0.3, 0.0, 2.0), TwistSegment(0.0, 0.5, 1.0))
    mixed = {"legs": [{"to": [1, 1]}, {"linear": 0.0, "angular": 1.0, "seconds": 3.0}]}
    (tmp_path / "m.json").write_text(json.dumps(mixed))
    route = load_route(tmp_path / "m.json")
    assert route.legs == (Goto(1.0, 1.0), TwistSegment(0.0, 1.0, 3.0))
    assert parse_route(route.to_dict()) == route  # what --save-route writes reads back
    assert route.points == [(1.0, 1.0)] and route.scripted_s == 3.0


@pytest.mark.parametrize(
    ("doc", "message"),
    [
        ({}, "exactly one of"),
        ({"waypoints": [[0, 0]], "segments": [{"seconds": 1}]}, "exactly one of"),
        ({"waypoints": []}, "non-empty"),
        ({"waypoints": [[0]]}, r"waypoints\[0\]: a waypoint is \[x, y\]"),
        ({"waypoints": [[0, "a"]]}, "finite number"),
        ({"segments": [{"linear": 1}]}, "a segment is"),
        ({"segments": [{"seconds": -1}]}, "seconds must be > 0"),
        ({"legs": [{"to": [0, 0], "linear": 1}]}, "only 'to'"),
        ({"waypoints": [[0, 0]], "speed": 1}, "unknown key 'speed'"),
    ],
)
def test_bad_routes_name_the_entry(doc: dict[str, object], message: str) -> None:
    with pytest.raises(RouteError, match=message):
        parse_route(doc, "r.toml")


def test_unreadable_route_files(tmp_path: Path) -> None:
    with pytest.raises(RouteError, match="cannot read"):
        load_route(tmp_path / "missing.toml")
    (tmp_path / "bad.toml").write_text("waypoints = [[")
    with pytest.raises(RouteError, match=r"bad\.toml: not valid TOML"):
        load_route(tmp_path / "bad.toml")


# ------------------------------------------------------------------------------------- odometry


def _state(t: float, left: float, right: float, vl: float = 0.0, vr: float = 0.0) -> WheelState:
    def drive(node: int, pos: float, vel: float) -> DriveStatus:
        return DriveStatus(node, DrivePowerState.OPERATION_ENABLED, position=pos, velocity=vel)

    return WheelState(t, drive(1, left, vl), drive(2, right, vr))


def test_wheel_odometry_dead_reckons_from_the_wheel_angles() -> None:
    from hal.sim.geometry import Pose2D

    odo = WheelOdometer(0.1, 0.45, Pose2D(1.0, 2.0, 0.0))
    odo.update(_state(0.0, 0.0, 0.0))
    odo.update(_state(1.0, 10.0, 10.0))  # both wheels 10 rad: 1 m straight on
    assert (odo.pose.x, odo.pose.y, odo.pose.yaw) == pytest.approx((2.0, 2.0, 0.0))
    turn = math.pi / 2 * 0.45 / 2 / 0.1  # wheel rad for a quarter turn in place
    odo.update(_state(2.0, 10.0 - turn, 10.0 + turn))
    assert (odo.pose.x, odo.pose.y, odo.pose.yaw) == pytest.approx((2.0, 2.0, math.pi / 2))
    assert odo.distance_m == pytest.approx(1.0)
    v = odo.velocity(_state(2.0, 0, 0, vl=-1.0, vr=1.0))
    assert (v.linear, v.angular) == pytest.approx((0.0, 0.2 / 0.45))


# ----------------------------------------------------------------------------------------- drives


def test_scripted_twists_through_the_real_drivers_are_recorded(tmp_path: Path) -> None:
    result, path = _record(tmp_path, SPIN_AND_GO)
    assert result.ok and result.completed and result.stopped == ""
    assert result.duration_s == pytest.approx(3.5 + 0.5, abs=0.1)  # the legs, then 0.5 s at rest
    assert result.distance_m == pytest.approx(0.45, abs=0.05)  # 0.3 m/s for 1.5 s, less the ramp
    assert result.rooms == ["dock"] and result.crossings == []
    _, _, _, yaw = result.trajectory[-1]
    assert yaw == pytest.approx(1.6, abs=0.1)  # 0.8 rad/s for 2 s
    reader = RecordingReader(path)
    info = reader.info()
    assert not info.truncated and info.metadata["roomnav.recording"]["clock"] == "sim"
    frames = list(reader.frames())
    assert len(frames) == result.frames == pytest.approx(result.duration_s / 0.1, abs=2)
    assert frames[0].size == (320, 240)
    assert np.allclose(np.diff([f.timestamp for f in frames]), 0.1)
    assert info.count(TOPIC_SCAN) == result.scans == pytest.approx(result.duration_s / 0.04, abs=3)
    assert (
        info.count(TOPIC_ODOM) == info.count(TOPIC_WHEELS) == pytest.approx(result.duration_s / 0.04, abs=2)
    )
    wheels = list(reader.wheels())
    assert all(w.enabled and not w.fault for w in wheels)
    labels = reader.labels()
    assert [(label.room, label.source) for label in labels] == [("dock", "sim")]
    assert labels[0].timestamp <= frames[0].timestamp


def test_a_door_crossing_is_labelled_where_the_robot_crossed(tmp_path: Path) -> None:
    seen: list[DoorCrossing] = []
    path = tmp_path / "door.mcap"
    with SimRig("warehouse-4", start="dock") as rig, RecordingWriter(path) as rec:
        result = drive_route(rig, THROUGH_DOCK_OFFICE, recorder=rec, on_crossing=seen.append)
    assert result.ok
    assert result.rooms == ["dock", "office"]
    assert [(c.src, c.dst, c.door) for c in result.crossings] == [("dock", "office", "dock-office")]
    assert seen == result.crossings
    t_cross = result.crossings[0].t
    poses = {round(t, 3): (x, y) for t, x, y, _ in result.trajectory}
    x, y = poses[round(t_cross, 3)]
    assert abs(x - 3.0) < 0.1 and 7.0 <= y < 7.1  # the centre has just crossed the door line
    labels = RecordingReader(path).labels()
    assert [label.room for label in labels] == ["dock", "office"]
    assert labels[1].timestamp == pytest.approx(t_cross)


def test_odometry_drifts_from_the_truth_by_the_wheel_slip(tmp_path: Path) -> None:
    slipping = RobotParams.from_drive_config(DriveConfig(), slip=0.05, seed=1)
    result, path = _record(tmp_path, THROUGH_DOCK_OFFICE, robot=slipping)
    assert result.ok
    # The wheels turn as commanded; the body covers 5 % less: the odometry over-counts.
    assert result.odometry_distance_m == pytest.approx(result.distance_m / 0.95, rel=0.02)
    assert result.odometry_error_m > 0.1
    odom = list(RecordingReader(path).odometry())
    _, x, y, _ = result.trajectory[-1]
    assert math.hypot(odom[-1].x - x, odom[-1].y - y) == pytest.approx(result.odometry_error_m, abs=0.05)
    assert (odom[0].x, odom[0].y) == pytest.approx((2.5, 4.5), abs=1e-6)  # odom frame = world at the start


def test_a_collision_stops_the_drive_and_is_reported(tmp_path: Path) -> None:
    into_the_pillar = Route.through([(9.0, 4.5)], "into the dock pillar at (6.2, 4.8)")
    result, path = _record(tmp_path, into_the_pillar)
    assert not result.ok and not result.completed
    assert result.collisions == 1
    assert "dock-pillar" in result.contacts[0] and "collision" in result.stopped
    assert result.trajectory[-1][1] < 6.2
    assert RecordingReader(path).info().truncated is False  # the recording is kept, complete


def test_a_drive_fault_mid_drive_stops_it_and_is_reported(tmp_path: Path) -> None:
    path = tmp_path / "fault.mcap"
    with SimRig("warehouse-4", start="dock") as rig, RecordingWriter(path) as rec:

        def overcurrent(_: DoorCrossing) -> None:
            rig.drives.left.inject_overcurrent()

        route = Route.through([(3.0, 5.2), (3.0, 12.0)])
        result = drive_route(rig, route, recorder=rec, on_crossing=overcurrent)
    assert not result.ok and not result.completed
    assert result.faults and "left drive" in result.faults[0] and "fault" in result.faults[0]
    assert result.stopped.startswith("drive fault")
    assert result.trajectory[-1][2] < 9.0  # it stopped soon after the door, not at y = 12
    wheels = list(RecordingReader(path).wheels())
    assert wheels[-1].fault and wheels[-1].left.power_state is DrivePowerState.FAULT


def test_drives_without_dc_link_voltage_never_enable_a_reported_fault() -> None:
    with SimRig("warehouse-4", start="dock") as rig:
        rig.drives.right.inject_undervoltage()
        result = drive_route(rig, SPIN_AND_GO, camera_size=None)
    assert not result.ok and not result.completed
    assert result.faults[0].startswith("drives did not enable") and "DC-link" in result.faults[0]
    assert result.distance_m == 0.0


def test_a_drive_that_does_not_answer_is_a_reported_fault() -> None:
    quick = DriveConfig(sdo_timeout_s=0.1)  # the client waits 4 SDO time-outs for a boot-up
    with SimRig("warehouse-4", start="dock", drive=quick) as rig:
        rig.drives.left.inject_comm_loss()
        result = drive_route(rig, SPIN_AND_GO, camera_size=None)
    assert (
        not result.ok
        and result.faults[0].startswith("drives did not open")
        and "no boot-up" in result.faults[0]
    )


def test_a_route_that_takes_too_long_is_stopped() -> None:
    with SimRig("warehouse-4", start="dock") as rig:
        result = drive_route(rig, THROUGH_DOCK_OFFICE, camera_size=None, max_time_s=2.0)
    assert not result.completed and result.stopped.startswith("time-out")
    assert result.duration_s == pytest.approx(2.5, abs=0.1)


def test_same_seed_same_drive_to_the_bit(tmp_path: Path) -> None:
    def run(name: str) -> tuple[list[tuple[float, float, float, float]], list[bytes]]:
        params = RobotParams.from_drive_config(DriveConfig(), slip=0.02, slip_std=0.01, seed=5)
        result, path = _record(tmp_path, SPIN_AND_GO, name, robot=params, seed=5)
        frames = [f.color.tobytes() for f in RecordingReader(path).frames()]
        return result.trajectory, frames

    assert run("a.mcap") == run("b.mcap")


def test_a_real_time_rig_is_refused() -> None:
    with (
        SimRig("warehouse-4", start="dock", realtime=True) as rig,
        pytest.raises(ValueError, match="lock-step"),
    ):
        drive_route(rig, SPIN_AND_GO)
