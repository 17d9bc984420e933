"""The simulated robot: kinematics, slip and encoder noise, collisions, teleport, clocks, a tour."""

from __future__ import annotations

import math
from typing import Any

import pytest

from hal.config import DriveConfig
from hal.sim.clock import LockStepClock, RealTimeClock
from hal.sim.geometry import Pose2D, footprint, overlaps
from hal.sim.robot import RobotParams, SimRobot, WaypointFollower
from hal.sim.simulator import Simulator
from hal.sim.world import World, WorldError, load_world, parse_world

DT = 0.02


def _room(**extra: Any) -> World:
    doc: dict[str, Any] = {
        "world": {"name": "robot-room"},
        "rooms": [{"name": "room", "rect": [0.0, 0.0, 10.0, 6.0], "style": "tiles", "seed": 9}],
        "starts": [{"name": "home", "at": [3.0, 3.0]}],
    }
    doc.update(extra)
    return parse_world(doc, "robot-room.toml")


def _run(robot: SimRobot, seconds: float, left: float, right: float, dt: float = DT) -> None:
    for _ in range(round(seconds / dt)):
        robot.step(dt, left, right)


# --------------------------------------------------------------------------------- kinematics


def test_params_come_from_the_drive_config() -> None:
    p = RobotParams.from_drive_config(DriveConfig(wheel_radius_m=0.08, track_width_m=0.5), slip=0.1)
    assert (p.wheel_radius_m, p.track_width_m, p.slip) == (0.08, 0.5, 0.1)
    assert RobotParams().wheel_radius_m == DriveConfig().wheel_radius_m
    assert RobotParams().track_width_m == DriveConfig().track_width_m


def test_straight_and_turning_motion_without_errors() -> None:
    robot = SimRobot(_room(), Pose2D(3.0, 3.0, 0.0))
    _run(robot, 2.0, 5.0, 5.0)  # 5 rad/s * 0.1 m = 0.5 m/s for 2 s
    assert robot.pose.x == pytest.approx(4.0) and robot.pose.y == pytest.approx(3.0)
    _run(robot, 1.0, -2.0, 2.0)  # in place: yaw rate = 2 * 0.2 m/s / 0.45 m
    assert robot.pose.yaw == pytest.approx(0.4 / 0.45)
    assert robot.pose.x == pytest.approx(4.0) and robot.pose.y == pytest.approx(3.0)
    assert robot.odometry.pose.x == pytest.approx(robot.pose.x)  # perfect robot: odometry = truth


def test_an_arc_follows_the_exact_circle() -> None:
    robot = SimRobot(_room(), Pose2D(3.0, 1.0, 0.0))
    left, right = 3.0, 5.0  # v = 0.4 m/s, w = 0.2 / 0.45 rad/s, radius 0.9 m
    half_circle_s = math.pi / (0.2 / 0.45)
    _run(robot, half_circle_s, left, right, dt=half_circle_s / 400)
    assert robot.pose.x == pytest.approx(3.0, abs=1e-6) and robot.pose.y == pytest.approx(1.0 + 1.8, abs=1e-6)
    assert abs(robot.pose.yaw) == pytest.approx(math.pi, abs=1e-6)


def test_slip_makes_odometry_overestimate_and_is_seeded() -> None:
    params = RobotParams(slip=0.05, slip_std=0.02, encoder_noise_rad=0.001, seed=4)
    a = SimRobot(_room(), Pose2D(1.0, 3.0, 0.0), params)
    _run(a, 4.0, 5.0, 5.0)
    travelled = a.pose.x - 1.0
    assert travelled == pytest.approx(2.0 * 0.95, rel=0.02)  # 5 % of the wheel motion slips away
    assert a.odometry.pose.x - 1.0 == pytest.approx(2.0, rel=0.01)  # the encoders do not know
    assert a.odometry.left_rad == pytest.approx(20.0, abs=0.05)
    b = SimRobot(_room(), Pose2D(1.0, 3.0, 0.0), params)
    _run(b, 4.0, 5.0, 5.0)
    assert b.pose == a.pose and b.odometry == a.odometry  # same seed, same commands
    c = SimRobot(_room(), Pose2D(1.0, 3.0, 0.0), RobotParams(slip=0.05, slip_std=0.02, seed=5))
    _run(c, 4.0, 5.0, 5.0)
    assert c.pose != a.pose


# --------------------------------------------------------------------------------- collisions


@pytest.mark.parametrize("speed", [5.0, 15.0])
@pytest.mark.parametrize("dt", [0.02, 0.1])
def test_driving_into_a_wall_is_a_collision_and_never_passes_through(speed: float, dt: float) -> None:
    world = _room()
    robot = SimRobot(world, Pose2D(8.5, 3.0, 0.0))
    _run(robot, 3.0, speed, speed, dt)
    assert robot.collisions == 1  # one contact, however long the push
    assert robot.blocked_steps > 1 and robot.in_contact
    assert robot.last_contact is not None and robot.last_contact.name == "wall room/east"
    assert 9.9 - 0.3 - 0.03 < robot.pose.x <= 9.9 - 0.3 + 1e-9  # stopped within a sub-step of the face
    assert world.collision(footprint(robot.pose)) is None  # at the last free pose
    assert robot.odometry.pose.x > robot.pose.x + 0.3  # the wheels kept turning
    _run(robot, 1.0, -speed, -speed, dt)
    assert not robot.in_contact and robot.pose.x < 9.2
    _run(robot, 3.0, speed, speed, dt)
    assert robot.collisions == 2


def test_collisions_with_props_and_turning_against_a_wall() -> None:
    world = _room(
        boxes=[{"name": "crate", "at": [6.0, 3.0], "size": [1.0, 1.0, 0.5], "yaw_deg": 30.0}],
        pillars=[{"name": "pole", "at": [3.0, 5.0], "radius": 0.3}],
    )
    robot = SimRobot(world, Pose2D(3.5, 3.0, 0.0))
    _run(robot, 6.0, 5.0, 5.0)
    assert robot.collisions == 1 and robot.last_contact is not None
    assert robot.last_contact.name == "box 'crate'"
    robot.teleport(Pose2D(3.0, 3.0, math.pi / 2))
    _run(robot, 5.0, 5.0, 5.0)
    assert robot.last_contact is not None and robot.last_contact.name == "pillar 'pole'"
    robot.teleport(Pose2D(0.45, 3.0, 0.0))  # long side 0.3 m from the west wall face at x = 0.1
    _run(robot, 2.0, -3.0, 3.0)  # turning in place swings a corner into the wall
    assert robot.in_contact and robot.last_contact is not None and robot.last_contact.kind == "wall"
    for obstacle in world.obstacles:
        assert not overlaps(footprint(robot.pose), obstacle.shape)


def test_teleport_and_start_poses_must_be_free() -> None:
    world = _room(boxes=[{"name": "crate", "at": [6.0, 3.0], "size": [1.0, 1.0, 0.5]}])
    with pytest.raises(WorldError, match="box 'crate'"):
        SimRobot(world, Pose2D(6.0, 3.2, 0.0))
    robot = SimRobot(world, Pose2D(2.0, 2.0, 0.0))
    _run(robot, 1.0, 5.0, 5.0)
    odo = robot.odometry
    robot.teleport(Pose2D(8.0, 1.0, 1.0))  # kidnapped: the odometry does not notice
    assert robot.pose == Pose2D(8.0, 1.0, 1.0) and robot.odometry == odo
    with pytest.raises(WorldError, match="wall room/west"):
        robot.teleport(Pose2D(0.2, 3.0, 0.0))
    with pytest.raises(WorldError, match="outside every room"):
        robot.teleport(Pose2D(-5.0, 3.0, 0.0))


# -------------------------------------------------------------------------------------- clocks


def test_lock_step_clock() -> None:
    clock = LockStepClock(0.1, start=5.0)
    assert clock.now() == 5.0
    for _ in range(1000):
        clock.tick()
    assert clock.steps == 1000 and clock.now() == 5.0 + 1000 * 0.1  # multiplied, no drift
    with pytest.raises(ValueError):
        LockStepClock(0.0)


def test_real_time_clock_sleeps_to_deadlines_and_counts_overruns() -> None:
    t = [100.0]
    sleeps: list[float] = []

    def sleep(s: float) -> None:
        sleeps.append(s)
        t[0] += s

    clock = RealTimeClock(0.05, time_fn=lambda: t[0], sleep_fn=sleep)
    t[0] += 0.01  # 10 ms of work
    assert clock.tick() == pytest.approx(100.05)
    assert sleeps == [pytest.approx(0.04)]
    t[0] += 0.2  # a slow step
    clock.tick()
    assert clock.overruns == 1 and len(sleeps) == 1
    assert clock.sim_time == pytest.approx(0.1)


# ----------------------------------------------------------------------------- a scripted tour


def _drive_tour(sim: Simulator, tour_name: str, max_s: float = 600.0) -> list[str]:
    world = sim.world
    follower = WaypointFollower(world.tour(tour_name).points, sim.robot.params, speed_m_s=0.6)
    rooms: list[str] = []
    for _ in range(round(max_s / sim.dt)):
        if follower.done:
            break
        sim.step(*follower.wheels(sim.pose))
        room = sim.room()
        assert room is not None
        if not rooms or rooms[-1] != room:
            rooms.append(room)
    assert follower.done, f"tour stalled at waypoint {follower.index} near {sim.pose}"
    return rooms


def test_tour_through_all_rooms_of_warehouse_8() -> None:
    params = RobotParams(slip=0.02, slip_std=0.01, encoder_noise_rad=0.001, seed=1)
    with Simulator("warehouse-8", start="dock-a", robot=params, dt=0.05) as sim:
        rooms = _drive_tour(sim, "all-rooms")
        assert sim.collisions == 0
        assert sim.robot.distance_m > 80.0
    assert rooms == [
        "dock-a", "dock-b", "aisle", "wash", "yard", "storage", "archive", "storage", "aisle", "office",
    ]
    assert set(rooms) == {r.name for r in load_world("warehouse-8").rooms}


@pytest.mark.parametrize("variant", [None, "moved", "covered", "dim"])
def test_tour_of_warehouse_4_in_its_scenes(variant: str | None) -> None:
    with Simulator("warehouse-4", variant=variant, start="dock", dt=0.05) as sim:
        rooms = _drive_tour(sim, "loop")
        assert sim.collisions == 0
    assert rooms == ["dock", "storage", "packing", "office", "dock"]
