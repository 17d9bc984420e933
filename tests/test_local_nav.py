"""Local navigation parts added around the paper's policy: odometry, doorway candidates from the
scan, the exit search, the lined-up door pass, the protective-field guard and goal homing.

Scans are ray-cast from boxes (tests/test_avoidance.py); goal homing renders the simulator.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
import pytest
from test_avoidance import ray_cast

from app.avoidance import field_guard, nudge_through, scan_points
from app.config import AvoidanceConfig, FootprintConfig, NavigatorConfig
from app.homing import GoalHoming, HomingConfig, RelativeGoal, relative_goal_pose
from app.matching import FeatureMatcher, MatchResult
from app.mission import arc_for_turn
from app.odometry import OdomPose, WheelOdometry, wrap
from app.openings import (
    Opening,
    OpeningConfig,
    OpeningMemory,
    across_centre,
    find_openings,
    in_passage,
    through,
)
from app.seek import DoorPass, ExitSearch, SeekConfig, SeekPhase, opening_for_bearing
from hal.diffdrive import DiffDrive
from hal.sim.s300_emulator import field_flags
from hal.types import DrivePowerState, DriveStatus, Scan, Twist, WheelState

FP = FootprintConfig()
# Two rooms side by side, 0..6 and 6.1..12 m, joined by a 1.2 m doorway at y 2.0..3.2.
WALLS = [
    (-0.1, -0.1, 12.1, 0.0), (-0.1, 5.0, 12.1, 5.1), (-0.1, 0.0, 0.0, 5.0), (12.0, 0.0, 12.1, 5.0),
    (6.0, 0.0, 6.1, 2.0), (6.0, 3.2, 6.1, 5.0),
]
DOOR = (6.05, 2.6)


def step(pose: OdomPose, twist: Twist, dt: float = 0.1) -> OdomPose:
    yaw = pose.yaw + twist.angular * dt
    ds = twist.linear * dt
    return OdomPose(pose.x + ds * math.cos(yaw), pose.y + ds * math.sin(yaw), yaw)


# ---------------------------------------------------------------------------------- odometry


def wheels(left: float, right: float) -> WheelState:
    on = DrivePowerState.OPERATION_ENABLED
    return WheelState(0.0, DriveStatus(1, on, position=left), DriveStatus(2, on, position=right))


def test_wheel_odometry_integrates_straight_runs_and_turns() -> None:
    kin = DiffDrive(wheel_radius=0.1, track_width=0.5, max_wheel_speed=20.0)
    odo = WheelOdometry(kin)
    odo.update(wheels(0.0, 0.0))
    left, right = kin.to_wheels(Twist(1.0, 0.0))  # rad/s for 1 m/s: 1 s of it
    pose = odo.update(wheels(left, right))
    assert pose.x == pytest.approx(1.0) and pose.y == pytest.approx(0.0) and pose.yaw == pytest.approx(0.0)
    wl, wr = kin.to_wheels(Twist(0.0, math.pi / 2))  # a quarter turn in place, in 10 steps
    for k in range(1, 11):
        pose = odo.update(wheels(left + wl * k / 10, right + wr * k / 10))
    assert pose.yaw == pytest.approx(math.pi / 2) and pose.x == pytest.approx(1.0)
    assert pose.to_odom(*pose.to_robot(3.0, -2.0)) == pytest.approx((3.0, -2.0))


# ----------------------------------------------------------------------------------- openings


def the_opening(pose: tuple[float, float, float], boxes: list[tuple[float, float, float, float]]) -> Opening:
    """The one opening a scan from ``pose`` among ``boxes`` proposes (fails if not exactly one)."""
    found = find_openings(ray_cast(pose, boxes), OdomPose(*pose), FP.scanner_x_m)
    assert len(found) == 1, found
    return found[0]


@pytest.mark.parametrize("pose", [(2.0, 2.5, 0.0), (3.0, 1.0, 0.8), (1.0, 4.0, -0.6)])
def test_the_doorway_is_found_from_anywhere_in_the_room(pose: tuple[float, float, float]) -> None:
    o = the_opening(pose, WALLS)
    assert math.hypot(o.x - DOOR[0], o.y - DOOR[1]) < 0.15
    assert o.width == pytest.approx(1.2, abs=0.15)
    assert o.nx == pytest.approx(1.0, abs=0.05)  # pointing out of the room, through the door


@pytest.mark.parametrize("pose", [(3.0, 2.6, 0.0), (4.5, 1.2, 0.5), (2.0, 3.5, -0.2)])
def test_a_pillar_seen_through_the_doorway_is_no_jamb(pose: tuple[float, float, float]) -> None:
    # A pillar 2 m past the doorway, in view through it: jamb-to-pillar is a doorway-sized gap
    # with far floor behind it on both sides (warehouse-4's storage->packing door paired its jamb
    # with packing's pillar, and the real doorway was never proposed).
    pillar = (8.0, 1.75, 8.35, 2.1)
    o = the_opening(pose, [*WALLS, pillar])
    assert math.hypot(o.x - DOOR[0], o.y - DOOR[1]) < 0.15
    assert o.width == pytest.approx(1.2, abs=0.15)


def test_a_gap_between_furniture_is_no_doorway_and_the_doorway_beyond_it_is() -> None:
    # packing-like: a table and a rack, a doorway in the west wall. From the east the table's
    # corner and the rack's bound a 2.2 m gap with far floor behind (the old rule proposed it, and
    # the robot passed it and called the transit reached); its sides are not in line with it.
    room = [(-0.1, -0.1, 10.1, 0.0), (-0.1, 6.0, 10.1, 6.1), (-0.1, 0.0, 0.0, 2.4), (-0.1, 3.6, 0.0, 6.0),
            (10.0, 0.0, 10.1, 6.0), (2.0, 1.7, 4.0, 2.7), (2.05, 4.9, 8.05, 5.8)]
    east = (6.0, 3.0, 3.0)
    assert find_openings(ray_cast(east, room), OdomPose(*east), FP.scanner_x_m) == []
    near = (4.5, 3.3, math.pi)
    found = find_openings(ray_cast(near, room), OdomPose(*near), FP.scanner_x_m)
    assert [(round(o.x, 1), round(o.y, 1), round(o.width, 1)) for o in found] == [(0.0, 3.0, 1.2)]


@pytest.mark.parametrize(
    "pose",
    [(11.86, 7.48, math.radians(-15.0)), (11.6, 7.6, math.radians(45.0)), (11.6, 7.6, math.radians(-45.0))],
)
def test_a_box_corner_is_no_jamb_and_the_doorway_it_hid_is_found(pose: tuple[float, float, float]) -> None:
    # warehouse-8 obstacles' aisle (3 m wide): a 0.6 m box 0.5 m from the south wall, a 1.4 m
    # doorway in the north wall 1 m past it. The box's corner and the north wall beyond it bound a
    # 2.2 m gap with the aisle seen through; the line fitted across the box's two faces ran
    # diagonally through the far jamb, the gap was proposed, and the doorway was not.
    aisle = [(0.0, 5.9, 24.0, 6.0), (0.0, 9.0, 15.3, 9.1), (16.7, 9.0, 24.0, 9.1), (13.7, 6.5, 14.3, 7.1),
             (0.0, 6.0, 0.1, 9.0), (24.0, 6.0, 24.1, 9.0), (0.0, 12.0, 24.0, 12.1)]
    found = find_openings(ray_cast(pose, aisle), OdomPose(*pose), FP.scanner_x_m)
    assert [(round(o.x, 1), round(o.y)) for o in found] == [(16.0, 9)]
    assert found[0].width == pytest.approx(1.4, abs=0.1)
    # (the same scan, judged without the straightness of the wall beside a jamb: the phantom)
    loose = find_openings(ray_cast(pose, aisle), OdomPose(*pose), FP.scanner_x_m,
                          OpeningConfig(wall_straight_m=1e9))
    assert [(round(o.x), round(o.y), round(o.width)) for o in loose] == [(15, 8, 2)]


@pytest.mark.parametrize("pose", [(3.0, 2.6, 0.0), (4.0, 1.2, 0.6), (2.5, 4.0, -0.5)])
def test_the_gap_beside_a_box_standing_in_a_doorway_is_an_opening(pose: tuple[float, float, float]) -> None:
    # warehouse-4 "obstacles": a 0.4 m box in the doorway, 5 cm from one jamb, leaves a 0.8 m gap
    box = (5.95, 2.75, 6.35, 3.15)
    o = the_opening(pose, [*WALLS, box])
    assert o.width == pytest.approx(0.75, abs=0.15) and 2.2 < o.y < 2.6 and abs(o.x - DOOR[0]) < 0.3, o


def test_an_excluded_opening_is_never_a_candidate_nor_hides_what_is_seen_through_it() -> None:
    mem = OpeningMemory(OpeningConfig(min_sightings=1))
    here = OdomPose(2.0, 2.5, 0.0)
    gap = Opening(4.0, 2.6, 1.0, 0.0, 1.5, range_m=2.0)  # passed once without leaving the room
    door = Opening(6.05, 2.6, 1.0, 0.0, 1.2, range_m=4.0)  # seen through it
    mem.add([gap], here)
    mem.exclude_near(4.0, 2.6, 0.6)
    mem.add([door], here)
    assert [round(o.x, 1) for o in mem.candidates(here)] == [6.0]
    chosen = opening_for_bearing(here, mem, 0.0, SeekConfig())
    assert chosen is not None and chosen.x == pytest.approx(6.05)


@pytest.mark.parametrize(
    ("pose", "inside"),
    [
        ((6.05, 2.6, 0.0), True),  # in the doorway, on its axis
        ((6.0, 2.4, 0.3), True),  # in it, off-centre and turned
        ((5.85, 2.8, -0.2), True),  # entering it
        ((3.0, 2.6, 0.0), False),  # in the room, 3 m short of it
        ((8.5, 2.6, 0.0), False),  # 2.5 m past it
    ],
)
def test_the_robot_is_in_a_passage_only_between_the_jambs(
    pose: tuple[float, float, float], inside: bool
) -> None:
    # The navigator takes this for a doorway passed: a room changes only through one.
    points = scan_points(ray_cast(pose, WALLS), FP, 2.0)
    assert in_passage(points, NavigatorConfig().doorway_max_m) is inside


@pytest.mark.parametrize(("offset", "yaw"), [(0.0, 0.0), (-0.3, 0.2), (0.3, -0.3), (-0.4, 0.0)])
def test_every_crossing_of_the_doorway_is_seen_as_a_passage(offset: float, yaw: float) -> None:
    # Straight through the doorway, 3 cm between scans (0.3 m/s at 10 Hz): seen for >= 0.3 m of it.
    xs = [4.5 + 0.03 * i for i in range(120)]
    poses = [(x, DOOR[1] + offset + (x - DOOR[0]) * math.tan(yaw), yaw) for x in xs]
    width = NavigatorConfig().doorway_max_m
    seen = [p[0] for p in poses if in_passage(scan_points(ray_cast(p, WALLS), FP, 2.0), width)]
    assert len(seen) >= 10 and min(seen) < DOOR[0] < max(seen), seen


def test_no_opening_in_a_closed_room_or_a_gap_too_narrow_for_the_robot() -> None:
    closed = [*WALLS[:4], (6.0, 0.0, 6.1, 5.0)]
    assert find_openings(ray_cast((2.0, 2.5, 0.0), closed), OdomPose(2.0, 2.5, 0.0), FP.scanner_x_m) == []
    narrow = [*WALLS[:4], (6.0, 0.0, 6.1, 2.3), (6.0, 2.8, 6.1, 5.0)]  # 0.5 m
    assert find_openings(ray_cast((2.0, 2.5, 0.0), narrow), OdomPose(2.0, 2.5, 0.0), FP.scanner_x_m) == []


def test_memory_merges_drops_openings_seenthrough_a_nearer_one_and_orders_by_distance() -> None:
    mem = OpeningMemory(OpeningConfig(min_sightings=2))
    here = OdomPose(2.0, 2.5, 0.0)
    door = Opening(6.05, 2.6, 1.0, 0.0, 1.2, range_m=4.0)
    beyond = Opening(9.0, 2.7, 1.0, 0.0, 1.5, range_m=7.0)  # a gap in the next room, seen through it
    side = Opening(3.0, 5.05, 0.0, 1.0, 1.0, range_m=2.6)
    assert through(here, beyond, door) and not through(here, door, beyond)
    mem.add([door, beyond], here)
    mem.add([Opening(6.1, 2.55, 1.0, 0.05, 1.25, range_m=3.0), side], here)
    mem.add([side], here)
    assert [round(o.x, 1) for o in mem.candidates(here)] == [3.0, 6.1]  # nearest approach point first
    assert all(o.x < 8 for o in mem.openings)  # the one beyond the doorway is gone
    mem.reject_near(3.0, 5.0, 0.5)
    assert [round(o.x, 1) for o in mem.candidates(here)] == [6.1]


def test_the_same_exit_sought_again_looks_first_where_it_has_not_looked() -> None:
    # A leg timed out after crossing off the two near openings; the retry from the same room keeps
    # them, behind the far one it never reached, and an opening passed without leaving stays out.
    mem = OpeningMemory(OpeningConfig(min_sightings=1))
    here = OdomPose(2.0, 2.5, 0.0)
    near, middle, far = (Opening(3.0, 5.05, 0.0, 1.0, 1.0), Opening(6.05, 2.6, 1.0, 0.0, 1.2),
                         Opening(12.0, 5.05, 0.0, 1.0, 1.2))
    passed = Opening(2.0, -0.05, 0.0, -1.0, 1.0)
    mem.add([near, middle, far, passed])
    mem.exclude_near(2.0, -0.05, 0.3)
    for o in mem.candidates(here)[:2]:
        mem.reject(o.id)
    assert [round(o.x, 1) for o in mem.candidates(here)] == [12.0]
    mem.carry_over()
    assert [round(o.x, 1) for o in mem.candidates(here)] == [12.0, 3.0, 6.0]
    mem.clear()
    assert mem.candidates(here) == []


# --------------------------------------------------------------------------- exit search, pass


def test_exit_search_goes_faces_looks_and_crosses_off_each_candidate() -> None:
    mem = OpeningMemory(OpeningConfig(min_sightings=1))
    mem.add([Opening(6.05, 2.6, 1.0, 0.0, 1.2), Opening(3.0, 5.05, 0.0, 1.0, 1.0)])
    search, cfg = ExitSearch(SeekConfig()), SeekConfig()
    pose, t, phases = OdomPose(1.0, 1.0, 0.0), 0.0, []
    while t < 120.0:
        cmd = search.update(t, pose, mem)
        if cmd is None:
            break
        phases.append((cmd.opening.id, cmd.phase))
        pose = step(pose, cmd.twist)
        t += 0.1
    assert cmd is None and len(search.visited) == 2  # both looked at, then nothing left
    order = list(dict.fromkeys(phases))
    first = order[0][0]
    assert order[:3] == [(first, SeekPhase.GO), (first, SeekPhase.FACE), (first, SeekPhase.LOOK)]
    # it stood at the last one's approach point, facing through it
    o = mem.get(search.visited[-1])
    assert o is not None
    ax, ay = o.approach_point(mem.cfg.approach_m)
    assert math.hypot(pose.x - ax, pose.y - ay) <= cfg.arrive_m + 0.05
    assert abs(wrap(o.facing_yaw - pose.yaw)) <= cfg.face_tol_rad + 0.05


def test_a_far_approach_point_is_kept_while_the_robot_comes_closer_and_crossed_off_when_it_stands() -> None:
    """The GO phase's time-out counts from the last progress: a 15 m drive at cruise speed (43 s)
    reaches the approach point; held standing, the opening is crossed off after go_timeout_s."""
    cfg = SeekConfig()
    far = Opening(17.5, 0.0, 1.0, 0.0, 1.2)  # approach point (16, 0)
    mem = OpeningMemory(OpeningConfig(min_sightings=1))
    mem.add([far])
    search, pose, t = ExitSearch(cfg), OdomPose(1.0, 0.0, 0.0), 0.0
    cmd = search.update(t, pose, mem)
    while cmd is not None and cmd.phase is SeekPhase.GO and t < 120.0:
        pose = step(pose, cmd.twist)
        t += 0.1
        cmd = search.update(t, pose, mem)
    assert t > cfg.go_timeout_s and cmd is not None and cmd.phase is not SeekPhase.GO, (t, cmd)
    assert search.visited == []

    mem = OpeningMemory(OpeningConfig(min_sightings=1))
    mem.add([far])
    search, pose, t = ExitSearch(cfg), OdomPose(1.0, 0.0, 0.0), 0.0
    while t < 120.0 and search.update(t, pose, mem) is not None:
        t += 0.1  # the robot does not move (an obstacle in the way)
    assert len(search.visited) == 1 and cfg.go_timeout_s < t < cfg.go_timeout_s + 1.0


def test_door_pass_lines_up_on_the_axis_before_entering_and_ends_beyond_the_door() -> None:
    o = Opening(6.05, 2.6, 1.0, 0.0, 1.2)
    door_pass = DoorPass(o, 1.5, SeekConfig())
    pose, passed, worst = OdomPose(3.0, 4.0, -1.0), False, 0.0
    for _ in range(1200):
        twist, passed = door_pass.update(pose)
        if passed:
            break
        pose = step(pose, twist)
        if 5.6 <= pose.x <= 6.5:  # in the doorway: centred on it
            worst = max(worst, abs(pose.y - 2.6))
    assert passed and pose.x >= 6.05 + SeekConfig().passed_m - 0.05
    assert worst <= 0.1


def test_door_pass_from_across_the_room_heads_for_the_approach_point_not_the_axis() -> None:
    # Far out, the axis may run through a box: the pass goes to the approach point (the caller
    # plans the way there), and lines up on the axis only from near it.
    o = Opening(6.05, 2.6, 1.0, 0.0, 1.2)
    cfg = SeekConfig()
    door_pass = DoorPass(o, 1.5, cfg)
    pose = OdomPose(0.0, 4.0, 0.0)
    door_pass.update(pose)
    assert door_pass.heading_for == o.approach_point(1.5)
    lined_up_from = None
    for _ in range(1200):
        twist, passed = door_pass.update(pose)
        if passed:
            break
        if door_pass.heading_for is None and lined_up_from is None:
            lined_up_from = pose
        pose = step(pose, twist)
    assert passed and lined_up_from is not None
    # it stopped heading for the point only within far_m of it, along the axis
    assert 6.05 - 1.5 - cfg.far_m - 0.05 <= lined_up_from.x


# ---------------------------------------------------------------------------------- field guard


def test_field_guard_will_not_turn_the_protective_field_onto_a_pillar_beside_the_robot() -> None:
    pillar = [(0.55, 0.45, 0.75, 0.65)]  # front-left, outside the field, inside its sweep
    scan = ray_cast((0.0, 0.0, 0.0), pillar)
    cfg = AvoidanceConfig()
    assert field_guard(scan, Twist(0.0, 0.6), cfg, FP) == Twist(0.0, 0.0)  # toward it: no
    assert field_guard(scan, Twist(0.0, -0.6), cfg, FP) == Twist(0.0, -0.6)  # away from it
    assert field_guard(scan, Twist(0.2, 0.0), cfg, FP) == Twist(0.2, 0.0)  # straight past it
    assert field_guard(ray_cast((0.0, 0.0, 0.0), []), Twist(0.0, 0.6), cfg, FP) == Twist(0.0, 0.6)


def test_field_guard_will_not_creep_an_echo_from_the_margin_into_the_field() -> None:
    # A box whose face lies 1 cm beyond the protective field's front edge: inside the margin the
    # guard grows the field by, not yet inside the field. Creeping on would push it in (and a
    # static echo in the field holds the drives stopped); backing away or standing stays allowed.
    cfg = AvoidanceConfig()
    face = FP.scanner_x_m + cfg.field_front_m + 0.01
    scan = ray_cast((0.0, 0.0, 0.0), [(face, -0.2, face + 0.3, 0.2)])
    assert field_guard(scan, Twist(0.05, 0.0), cfg, FP) == Twist(0.0, 0.0)
    assert field_guard(scan, Twist(-0.05, 0.0), cfg, FP) == Twist(-0.05, 0.0)


def test_field_guard_goes_by_the_scanners_flags_on_the_fields_edge() -> None:
    # A face on the protective field's front edge: its echoes, rounded to the centimetre, read
    # inside the field here, while the scanner (which measures before rounding) flags none of them.
    # Such an echo is not yet the interlock's business: creeping on would trip the field. One the
    # scanner does flag is: backing away from it stays allowed.
    cfg = AvoidanceConfig()
    face = FP.scanner_x_m + cfg.field_front_m
    edge = ray_cast((0.0, 0.0, 0.0), [(face, -0.03, face + 0.3, 0.03)])  # a post: all its echoes at 0.50 m
    assert field_guard(edge, Twist(0.02, 0.0), cfg, FP) == Twist(0.0, 0.0)
    inside = ray_cast((0.0, 0.0, 0.0), [(face - 0.05, -0.2, face + 0.3, 0.2)])
    inside = dataclasses.replace(inside, protective=field_flags(inside.angles, inside.ranges)[0])
    assert inside.protective.any()
    assert field_guard(inside, Twist(-0.05, 0.0), cfg, FP) == Twist(-0.05, 0.0)


# -------------------------------------------------------------------------------------- homing


def test_goal_homing_finds_where_the_goal_picture_was_taken_from_depth() -> None:
    from hal.sim.geometry import Pose2D
    from hal.sim.simulator import Simulator

    goal = Pose2D(12.5, 9.5, math.pi / 2)  # packing, looking at the north wall
    matcher, cfg = FeatureMatcher(), HomingConfig()
    with Simulator("warehouse-4") as sim:
        g = matcher.describe(sim.render_at(goal).color)
        for q in (Pose2D(12.2, 8.4, 1.75), Pose2D(12.9, 8.6, 1.3)):
            frame = sim.render_at(q, depth=True)
            assert frame.depth is not None
            qp, gp = matcher.ratio_pairs(matcher.describe(frame.color), g)
            intr = frame.intrinsics
            rel = relative_goal_pose(qp, gp, frame.depth, intr, intr, matcher.size, cfg)
            assert rel is not None
            x, y = OdomPose(q.x, q.y, q.yaw).to_odom(rel[0], rel[1])
            assert math.hypot(x - goal.x, y - goal.y) < 0.2
            assert abs(wrap(q.yaw + rel[2] - goal.yaw)) < math.radians(5)


def _goal_estimate(
    sim: Any, goal_image: Any, at: Any, cfg: HomingConfig
) -> tuple[float, float, float] | None:
    """Where homing puts the goal (world x, y, yaw), seen from ``at``; None for no estimate."""
    matcher = FeatureMatcher()
    frame = sim.render_at(at, depth=True)
    qp, gp = matcher.ratio_pairs(matcher.describe(frame.color), matcher.describe(goal_image))
    rel = relative_goal_pose(qp, gp, frame.depth, frame.intrinsics, frame.intrinsics, matcher.size, cfg)
    if rel is None:
        return None
    x, y = OdomPose(at.x, at.y, at.yaw).to_odom(rel[0], rel[1])
    return x, y, at.yaw + rel.dyaw


def test_a_goal_on_a_wall_is_not_placed_at_its_mirror_image() -> None:
    # warehouse-8 covered episode 6: the goal picture looks at the yard's checkered east wall from
    # 13 degrees left of square. From where the robot stopped, EPnP put the goal there (the mirror,
    # 1.7 m north, 15 degrees right of square): points on one plane fit both. IPPE gives both
    # solutions and the true one fits clearly better.
    from hal.sim.geometry import Pose2D
    from hal.sim.simulator import Simulator

    goal = Pose2D(26.27997, 7.62979, 0.23017)  # the episode's picture
    stop = Pose2D(26.16104, 9.34266, -0.33226)  # where it stopped
    flat_cfg = HomingConfig(planar_ratio=0.0)  # the disambiguation off: EPnP's answer as it was
    with Simulator("warehouse-8", variant="covered") as sim:
        image = sim.render_at(goal).color
        mirror = _goal_estimate(sim, image, stop, flat_cfg)
        est = _goal_estimate(sim, image, stop, HomingConfig())
    assert mirror is not None and math.hypot(mirror[0] - goal.x, mirror[1] - goal.y) > 1.0
    assert est is not None
    assert math.hypot(est[0] - goal.x, est[1] - goal.y) < 0.2
    assert abs(wrap(est[2] - goal.yaw)) < math.radians(5)


def test_the_view_confirms_a_held_goal_only_as_large_as_in_the_picture_and_ahead() -> None:
    # warehouse-4 base episode 0: a goal picture looking far down a room gives no fresh estimate at
    # the goal; the held one stands if the view itself agrees with where homing put the robot.
    from app.config import PolicyConfig
    from app.mission import GOAL_POS_TOL_M, view_confirms_held_goal
    from hal.sim.geometry import Pose2D
    from hal.sim.simulator import Simulator

    goal = Pose2D(12.5, 9.5, math.pi / 2)  # packing, looking at the north wall
    matcher, policy = FeatureMatcher(), PolicyConfig()

    def view_at(sim: Simulator, p: Pose2D) -> MatchResult:
        return matcher.match(matcher.describe(sim.render_at(p).color), g)

    with Simulator("warehouse-4") as sim:
        g = matcher.describe(sim.render_at(goal).color)
        near = view_at(sim, Pose2D(12.55, 9.45, goal.yaw + 0.05))
        behind = view_at(sim, Pose2D(12.5, 8.3, goal.yaw))  # 1.2 m back: the scene looks smaller
        aside = view_at(sim, Pose2D(12.5, 9.5, goal.yaw + math.radians(25)))  # the view off to the right
    assert near.m_s > 0.25 and view_confirms_held_goal(0.05, 0.05, near, policy)
    assert not view_confirms_held_goal(GOAL_POS_TOL_M + 0.05, 0.0, near, policy)  # not on the estimate
    assert not view_confirms_held_goal(0.05, math.radians(12), near, policy)  # not facing its way
    assert behind.scale_ratio < 1.0 - policy.goal_scale_tol
    assert not view_confirms_held_goal(0.0, 0.0, behind, policy)  # a wrong estimate 1.2 m short
    assert not view_confirms_held_goal(0.0, 0.0, aside, policy)


def test_fused_goal_estimate_ignores_outliers_and_needs_agreement() -> None:
    homing = GoalHoming(HomingConfig(min_agreeing=3))
    here = OdomPose()
    homing.add(0.0, here, RelativeGoal(2.0, 0.0, 0.0, 40))
    homing.add(0.1, here, RelativeGoal(-1.5, 3.0, 1.0, 40))  # a wrong solve
    assert homing.fused(0.1) is None  # nothing agrees yet
    homing.add(0.2, here, RelativeGoal(2.1, 0.1, 0.02, 40))
    homing.add(0.3, here, RelativeGoal(1.95, -0.05, -0.01, 40))
    est = homing.fused(0.3)
    assert est is not None and est.x == pytest.approx(2.0, abs=0.1) and est.y == pytest.approx(0.0, abs=0.1)
    assert homing.fused(100.0) is None  # odometry drifts: old estimates expire



def test_the_same_view_from_the_same_place_is_one_vote_and_stays_fresh() -> None:
    # warehouse-8 base episode 5: standing at the goal, one wrong solve came three times, a tick
    # apart (the same view), and outvoted the right ones before it.
    homing = GoalHoming(HomingConfig(min_agreeing=3, keep=10))
    for k in range(3):  # driving in: three right estimates from three places
        homing.add(0.1 * k, OdomPose(0.1 * k, 0.0, 0.0), RelativeGoal(2.0 - 0.1 * k, 0.0, 0.0, 40))
    standing = OdomPose(0.3, 0.0, 0.0)
    for k in range(4):  # standing: the same wrong solve, every tick
        homing.add(1.0 + 0.1 * k, standing, RelativeGoal(1.0, 0.6, 0.4, 21))
    held = homing.fused(1.3)
    assert held is not None
    assert held.x == pytest.approx(2.0, abs=0.05) and held.y == pytest.approx(0.0, abs=0.05)
    latest = homing.latest(1.3, 0.05)
    assert latest is not None and latest.t == pytest.approx(1.3) and latest.inliers == 21  # still fresh
    assert homing.latest_agreeing(1.3, 0.05) is None  # outvoted by the held goal's group: no say in the stop
    homing.add(1.4, OdomPose(0.35, 0.0, 0.0), RelativeGoal(1.62, 0.02, 0.0, 40))  # one that agrees
    agreeing = homing.latest_agreeing(1.4, 0.05)
    assert agreeing is not None and agreeing.inliers == 40


def test_the_goal_once_fused_is_held_until_refuted_and_a_refuted_place_stays_refuted() -> None:
    # A repeated texture: each view direction gives its own consistent wrong solve, and each burst
    # fills the last ten estimates (warehouse-8 base episode 12 turned between three such groups
    # for 460 s). The first group fused is held; a burst elsewhere does not move it.
    homing = GoalHoming(HomingConfig(min_agreeing=3, keep=10))
    here = OdomPose()
    t = 0.0

    def burst(dx: float, dy: float, n: int = 10) -> None:
        nonlocal t
        for k in range(n):
            t += 0.1
            homing.add(t, here, RelativeGoal(dx + 0.01 * k, dy, 0.0, 40))

    burst(2.0, 0.0, 4)
    held = homing.fused(t)
    assert held is not None and held.x == pytest.approx(2.0, abs=0.1)
    burst(-1.0, 3.0)  # another direction, another group, the whole buffer
    est = homing.fused(t)
    assert est is not None and (est.x, est.y) == pytest.approx((held.x, held.y))
    burst(2.1, 0.05)  # the held group seen again refines it
    est = homing.fused(t)
    assert est is not None and est.x == pytest.approx(2.14, abs=0.05)
    # stood there and the goal view did not confirm it: refuted; the next group is chosen, and the
    # same wrong solve again is dropped
    homing.refute(est.x, est.y)
    assert homing.fused(t) is None
    burst(2.1, 0.05)
    assert homing.fused(t) is None
    burst(-1.0, 3.0, 3)
    est = homing.fused(t)
    assert est is not None and (est.x, est.y) == pytest.approx((-0.99, 3.0), abs=0.05)
    homing.reset()  # a new goal: the refuted places go too
    burst(2.1, 0.05, 3)
    assert homing.fused(t) is not None

def test_a_crossed_off_opening_stays_crossed_off_when_seen_through_another() -> None:
    """warehouse-8's aisle: a doorway looked through and crossed off came back as a new candidate
    (visited twice in one leg, as openings 11 and 14): the seen-through filter dropped crossed-off
    openings with the rest, so the next sighting was a new, unvisited one."""
    mem = OpeningMemory(OpeningConfig(min_sightings=1))
    here = OdomPose(2.0, 2.5, 0.0)
    door = Opening(6.05, 2.6, 1.0, 0.0, 1.2, range_m=4.0)
    mem.add([door], here)
    (visited,) = mem.candidates(here)
    mem.reject(visited.id)
    mem.add([Opening(4.0, 2.6, 1.0, 0.0, 1.5, range_m=2.0)], here)  # the door is behind this one now
    mem.add([door], OdomPose(5.0, 2.5, 0.0))  # and seen again on its own, from past that one
    kept = mem.get(visited.id)
    assert kept is not None and kept.rejected and kept.sightings == 2  # the sighting merged into it
    assert [round(o.x, 1) for o in mem.candidates(here)] == [4.0]


def test_a_doorway_whose_straight_line_the_field_refuses_is_passed_turned_a_little_aside() -> None:
    # Lined up on a 1.2 m doorway's axis, a shelf's end just past the right jamb lies 0.415 m beside
    # the axis: outside the 0.4 m protective field, inside the margin the guard grows it by. Every
    # straight twist would bring it into the grown field; a slight turn to the left swings it out.
    # (warehouse-8's wash rack beside the wash-yard doorway: episodes 7 and 10 stood there.)
    cfg = AvoidanceConfig()
    jambs = [(0.6, 0.6, 0.8, 1.5), (0.6, -1.5, 0.8, -0.6)]
    shelf = (0.88, -1.2, 2.4, -0.415)
    scan = ray_cast((0.0, 0.0, 0.0), [*jambs, shelf])
    straight = Twist(0.3, 0.0)
    assert field_guard(scan, straight, cfg, FP) == Twist(0.0, 0.0)
    nudged = nudge_through(scan, straight, cfg, FP)
    assert nudged.linear > 0.0 and nudged.angular > 0.0  # on, turning away from the shelf
    assert abs(nudged.angular) <= 0.3
    assert field_guard(scan, nudged, cfg, FP) == nudged
    # let through as it is: unchanged; a wall across the way: no nudge gets past it
    assert nudge_through(ray_cast((0.0, 0.0, 0.0), jambs), straight, cfg, FP) == straight
    wall = ray_cast((0.0, 0.0, 0.0), [(0.9, -2.0, 1.1, 2.0)])
    assert nudge_through(wall, straight, cfg, FP) == Twist(0.0, 0.0)


def test_a_turn_the_interlock_holds_becomes_an_arc_forward_else_backward_else_standing() -> None:
    # A jamb 0.35 m beside the axle (inside the 0.49 m turning radius): the interlock lets no turn
    # in place through, only arcs no tighter than the radius. (warehouse-4 base episode 19 stood
    # 120 s in a doorway commanding a turn held at zero.)
    radius, back_speed = 0.49, -0.05

    def arc(scan: Scan, twist: Twist, rear_clear: bool = True) -> Twist:
        return arc_for_turn(
            scan, twist, Twist(), radius, 0.4, AvoidanceConfig(), FP, back_speed, lambda t: rear_clear
        )

    jamb = (-0.3, 0.35, 0.1, 0.6)
    turn = Twist(0.0, 0.5)
    forward = arc(ray_cast((0.0, 0.0, 0.0), [jamb]), turn)
    assert forward.linear > 0.0 and forward.angular > 0.0  # on, turning the way asked
    assert forward.angular <= forward.linear / radius + 1e-9
    # a wall across the way as well: the same turn on a slow arc backwards, if the rear is clear
    walled = ray_cast((0.0, 0.0, 0.0), [jamb, (0.55, -2.0, 0.7, 2.0)])
    assert arc(walled, turn) == Twist(back_speed, abs(back_speed) / radius)
    assert arc(walled, Twist(0.0, -0.5)).angular < 0.0
    assert arc(walled, turn, rear_clear=False) == Twist()
    # any other twist is cut to the radius, as the interlock cuts it
    assert arc(walled, Twist(0.1, 1.0)) == Twist(0.1, 0.1 / radius)
    assert arc(walled, Twist(0.1, 0.1)) == Twist(0.1, 0.1)


def _corridor(left: float, right: float, yaw: float) -> np.ndarray:
    """Echoes of two walls along x, at y = left and y = right, turned by yaw about the origin."""
    x = np.arange(0.0, 8.0, 0.05)
    pts = np.concatenate([np.column_stack((x, np.full_like(x, left))),
                          np.column_stack((x, np.full_like(x, right)))])
    c, s = math.cos(yaw), math.sin(yaw)
    return pts @ np.array([[c, s], [-s, c]])


@pytest.mark.parametrize("yaw", [0.0, 0.5, -2.0])
def test_a_vantage_point_in_a_narrow_room_moves_to_its_middle_line(yaw: float) -> None:
    # warehouse-8's aisle, 3 m wide, the robot 0.8 m from its north wall, looking 6 m along it
    c, s = math.cos(yaw), math.sin(yaw)
    x, y = across_centre(_corridor(0.8, -2.2, yaw), 6.0 * c, 6.0 * s, yaw, 0.5, 4.0)
    assert (x, y) == pytest.approx((6.0 * c + 0.7 * s, 6.0 * s - 0.7 * c), abs=1e-9)


def test_a_vantage_point_in_a_wide_room_or_beside_one_wall_stays() -> None:
    wide = _corridor(0.8, -4.2, 0.0)  # 5 m across: wider than the 4 m limit
    assert across_centre(wide, 6.0, 0.0, 0.0, 0.5, 4.0) == (6.0, 0.0)
    one_wall = _corridor(0.8, 0.8, 0.0)  # nothing seen on the right
    assert across_centre(one_wall, 6.0, 0.0, 0.0, 0.5, 4.0) == (6.0, 0.0)
    assert across_centre(np.zeros((0, 2)), 6.0, 0.0, 0.0, 0.5, 4.0) == (6.0, 0.0)
