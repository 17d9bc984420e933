"""The blind rear: scans remembered along the way show what the S300 cannot see behind the robot.

The scene is warehouse-8's dock-b -> aisle doorway where, in session 5's evaluation, the stuck
recovery reversed the robot's rear corner into the jamb it had just driven past (episode 2 of
``eval missions --world warehouse-8 --variants base,obstacles --episodes 5``).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_avoidance import footprint_gap, ray_cast

from app.avoidance import scan_points
from app.config import FootprintConfig
from app.odometry import OdomPose
from app.rear_memory import BLIND_BACK_M, Floor, RearMemory, motion_clear, reverse_floor

FP = FootprintConfig()
# the aisle's south wall ends at x = 11.3 (the doorway's west jamb); the east jamb starts at 12.5
WALLS = [(4.7, 6.0, 11.3, 6.1), (12.5, 6.0, 16.0, 6.1)]
STUCK = (11.65, 6.37, math.radians(7.0))  # where the robot stood stuck, 8 cm ahead of the jamb's corner
BACK = (-0.05, 0.0)  # the recovery's back-off: 0.05 m/s reversing


def drive_in(memory: RearMemory) -> None:
    """North through the doorway, then a turn east: the scans the robot took on the way in."""
    poses = [(11.9, y, math.pi / 2) for y in np.arange(4.8, 6.45, 0.1)]
    poses += [(11.9, 6.45, yaw) for yaw in np.linspace(math.pi / 2, math.radians(7.0), 8)]
    poses += [(x, 6.4, math.radians(7.0)) for x in np.arange(11.9, 11.64, -0.05)]  # slid back west
    for p in [*poses, STUCK]:
        memory.add(ray_cast(p, WALLS), OdomPose(*p))


def test_the_jamb_behind_is_unseen_now_and_remembered_from_the_way_in() -> None:
    # the ground truth: the back-off (1.5 s at 0.05 m/s and the drives' ramp down: 8-9 cm) puts
    # the rear corner on the jamb's corner
    x, y, yaw = STUCK
    after = (x - 0.09 * math.cos(yaw), y - 0.09 * math.sin(yaw), yaw)
    assert footprint_gap(STUCK, WALLS) == pytest.approx(0.08, abs=0.005)
    assert footprint_gap(after, WALLS) == 0.0
    memory = RearMemory(FP)
    drive_in(memory)
    live_ok, remembered_ok = [], []
    for d in np.arange(0.0, 0.081, 0.01):  # reversing from where it stood, a centimetre at a time
        p = (x - d * math.cos(yaw), y - d * math.sin(yaw), yaw)
        live_ok.append(motion_clear(scan_points(ray_cast(p, WALLS), FP, 2.0), *BACK, 1.0, FP))
        remembered_ok.append(motion_clear(memory.points(OdomPose(*p)), *BACK, 1.0, FP))
    assert all(live_ok)  # the scanner alone would let it reverse onto the jamb
    stop = remembered_ok.index(False)  # the memory stops the back-off with centimetres to spare
    assert stop <= 1 and not any(remembered_ok[stop:])
    # 30 cm further on, the same memory lets it reverse again
    ahead = OdomPose(x + 0.3 * math.cos(yaw), y + 0.3 * math.sin(yaw), yaw)
    assert motion_clear(memory.points(ahead), *BACK, 1.0, FP)


def test_a_wall_close_alongside_forbids_turning_onto_it_not_moving_along_or_away() -> None:
    wall = np.column_stack((np.arange(-1.0, 1.0, 0.02), np.full(100, -0.28)))  # 3 cm right of the side
    assert motion_clear(wall, -0.05, 0.0, 1.0, FP)  # reversing along it
    assert motion_clear(wall, 0.05, 0.0, 1.0, FP)  # driving along it
    assert not motion_clear(wall, 0.0, -0.4, 1.0, FP)  # turning right swings the front corner onto it
    assert not motion_clear(wall, 0.0, 0.4, 1.0, FP)  # and turning left the rear corner
    # and one already inside the margin does not forbid moving away from it
    near = np.array([[0.0, -0.26]])
    assert motion_clear(near, 0.05, 0.0, 1.0, FP)
    assert not motion_clear(np.array([[-0.34, 0.0]]), -0.05, 0.0, 1.0, FP)  # 4 cm behind the rear


def test_scans_are_kept_by_place_not_by_time() -> None:
    memory = RearMemory(FP, keep=5)
    scan = ray_cast(STUCK, WALLS)
    for _ in range(100):  # standing still for 10 s: one scan
        memory.add(scan, OdomPose(*STUCK))
    assert len(memory.points(OdomPose(*STUCK))) == len(scan_points(scan, FP, 2.0, thin=2))
    for k in range(1, 10):
        memory.add(scan, OdomPose(STUCK[0] + 0.1 * k, STUCK[1], STUCK[2]))
    assert len(memory.points(OdomPose(*STUCK))) == 5 * len(scan_points(scan, FP, 2.0, thin=2))
    memory.clear()
    assert memory.points(OdomPose(*STUCK)).shape == (0, 2)


@pytest.mark.parametrize("yaw_deg", [0.0, 90.0, -150.0])
def test_remembered_points_are_where_the_walls_are_whatever_the_heading(yaw_deg: float) -> None:
    memory = RearMemory(FP)
    pose = (11.9, 5.5, math.radians(yaw_deg))
    memory.add(ray_cast(pose, WALLS), OdomPose(*pose))
    # seen from a pose 1 m away: transform back to world and check they lie on the wall boxes
    other = OdomPose(12.4, 5.0, 0.3)
    p = memory.points(other)
    c, s = math.cos(other.yaw), math.sin(other.yaw)
    wx, wy = other.x + c * p[:, 0] - s * p[:, 1], other.y + s * p[:, 0] + c * p[:, 1]
    assert p.shape[0] > 0
    on_wall = np.zeros(p.shape[0], dtype=bool)
    for x0, y0, x1, y1 in WALLS:
        on_wall |= (wx > x0 - 0.02) & (wx < x1 + 0.02) & (wy > y0 - 0.02) & (wy < y1 + 0.02)
    assert on_wall.all()


# warehouse-8 storage: rack-3's base (x 9.0-14.0, y 12.15-13.05) and the room's south and north walls
STORAGE = [(9.0, 12.15, 14.0, 13.05), (8.0, 9.0, 24.0, 9.1), (8.0, 14.9, 24.0, 15.0)]


def back_off_from_the_turn(
    memory: RearMemory, floors: list[Floor] | None = None
) -> list[tuple[float, bool, bool]]:
    """Seed 1 base episode 7's goal search in storage: west along y 11.4 to (17.13, 11.4), a turn
    in place to -14 degrees, then straight back, a centimetre at a time, the scans kept as the
    control loop keeps them. Each step: (footprint gap to the scene, motion_clear on the
    remembered and live echoes, reverse_ok); ``floors`` gets each step's reverse_floor."""
    floors = [] if floors is None else floors
    west = math.radians(-174.0)
    for x in np.arange(19.0, 17.13, -0.05):
        memory.add(ray_cast((x, 11.4, west), STORAGE), OdomPose(x, 11.4, west))
    for yaw in np.radians(np.arange(-174.0, -13.9, 4.0)):
        memory.add(ray_cast((17.13, 11.4, yaw), STORAGE), OdomPose(17.13, 11.4, yaw))
    yaw = math.radians(-14.0)
    steps = []
    for d in np.arange(0.0, 3.2, 0.01):
        p = (17.13 - d * math.cos(yaw), 11.4 - d * math.sin(yaw), yaw)
        live = ray_cast(p, STORAGE)
        memory.add(live, OdomPose(*p))
        pts = np.concatenate((memory.points(OdomPose(*p)), scan_points(live, FP, 2.0)))
        floors.append(reverse_floor(memory, OdomPose(*p), *BACK, 1.0, live))
        steps.append((footprint_gap(p, STORAGE), motion_clear(pts, *BACK, 1.0, FP),
                      memory.reverse_ok(OdomPose(*p), *BACK, 1.0, live)))
    return steps


def test_a_long_reverse_stops_where_the_floor_behind_was_not_seen_free() -> None:
    steps = back_off_from_the_turn(RearMemory(FP))
    # the echoes alone let it back onto the rack: its end was seen only from 3 m, beyond REACH_M
    hit = next(i for i, (gap, _, _) in enumerate(steps) if gap == 0.0)
    assert all(clear for _, clear, _ in steps[:hit + 1])
    # the floor seen free stops it short of the rack, after most of the way
    stop = next(i for i, (_, clear, seen) in enumerate(steps) if not (clear and seen))
    assert 0.05 <= steps[stop][0] <= 0.2
    assert stop >= hit - 20 and stop * 0.01 > 2.0


def test_the_floor_behind_a_rack_face_seen_from_afar_is_hidden_not_unseen() -> None:
    floors: list[Floor] = []
    steps = back_off_from_the_turn(RearMemory(FP), floors)
    stop = next(i for i, (_, clear, seen) in enumerate(steps) if not (clear and seen))
    assert steps[stop][1] and floors[stop] is Floor.HIDDEN  # the floor stops it, no blind allowance
    assert all(f is Floor.SEEN for f in floors[:stop])


def test_a_robot_set_down_backs_blind_only_a_little_and_the_way_in_freely() -> None:
    memory = RearMemory(FP)
    here = (16.0, 11.4, 0.0)
    memory.add(ray_cast(here, STORAGE), OdomPose(*here))  # set down facing east: the rear unseen
    assert reverse_floor(memory, OdomPose(*here), *BACK, 1.0) is Floor.UNSEEN
    assert memory.reverse_ok(OdomPose(16.0, 11.4, 0.0), 0.05, 0.0, 1.0)  # ahead is the live scan's
    backed = [d for d in np.arange(0.0, 1.0, 0.01)
              if memory.reverse_ok(OdomPose(16.0 - d, 11.4, 0.0), *BACK, 1.0)]
    assert backed and max(backed) < BLIND_BACK_M <= max(backed) + 0.011  # then no further
    assert backed == [pytest.approx(d) for d in np.arange(0.0, max(backed) + 1e-9, 0.01)]
    # driven in from the west: the way back was seen, and no allowance is spent on it
    memory.clear()
    for x in np.arange(15.0, 16.01, 0.1):
        memory.add(ray_cast((x, 11.4, 0.0), STORAGE), OdomPose(x, 11.4, 0.0))
    assert reverse_floor(memory, OdomPose(*here), *BACK, 1.0, ray_cast(here, STORAGE)) is Floor.SEEN
