"""Obstacle avoidance: a dynamic window on synthetic S300 scans ray-cast from boxes.

The closed-loop tests drive a kinematic robot with the visual heading "straight along +x" past
boxes, ray-casting a fresh 541-beam scan every step, and check the footprint never touches a box.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from app.avoidance import avoid, field_guard, rect_distance, rollout_poses, scan_points
from app.config import AvoidanceConfig, FootprintConfig
from hal.sick_s300 import BEAMS, MAX_RANGE_M, beam_angles
from hal.types import Scan, Twist

FP = FootprintConfig()
CFG = AvoidanceConfig()
Box = tuple[float, float, float, float]  # x0, y0, x1, y1 in the world


def ray_cast(pose: tuple[float, float, float], boxes: list[Box]) -> Scan:
    """A 541-beam scan from the scanner of a robot at ``pose`` (axle x, y, yaw) against boxes."""
    x, y, yaw = pose
    sx, sy = x + FP.scanner_x_m * math.cos(yaw), y + FP.scanner_x_m * math.sin(yaw)
    angles = beam_angles()
    dx, dy = np.cos(angles + yaw), np.sin(angles + yaw)
    ranges = np.full(BEAMS, MAX_RANGE_M)
    with np.errstate(divide="ignore", invalid="ignore"):
        for x0, y0, x1, y1 in boxes:
            # slab method per beam
            tx0, tx1 = (x0 - sx) / dx, (x1 - sx) / dx
            ty0, ty1 = (y0 - sy) / dy, (y1 - sy) / dy
            tmin = np.maximum(np.minimum(tx0, tx1), np.minimum(ty0, ty1))
            tmax = np.minimum(np.maximum(tx0, tx1), np.maximum(ty0, ty1))
            hit = (tmax >= tmin) & (tmax > 0) & np.isfinite(tmin)
            t = np.where(tmin > 0, tmin, 0.0)
            ranges = np.where(hit, np.minimum(ranges, t), ranges)
    ranges = np.round(ranges, 2)  # the S300 reports centimetres
    z = np.zeros(BEAMS, dtype=bool)
    return Scan(0, 0.0, angles, ranges, z, z, z)


def footprint_gap(pose: tuple[float, float, float], boxes: list[Box]) -> float:
    """Smallest distance from the footprint to any box corner/edge point (sampled every 1 cm)."""
    x, y, yaw = pose
    gaps = []
    for x0, y0, x1, y1 in boxes:
        xs = np.arange(x0, x1 + 1e-9, 0.01)
        ys = np.arange(y0, y1 + 1e-9, 0.01)
        edges = [(xs, np.full_like(xs, y0)), (xs, np.full_like(xs, y1))]
        edges += [(np.full_like(ys, x0), ys), (np.full_like(ys, x1), ys)]
        pts = np.concatenate([np.column_stack(e) for e in edges])
        c, s = math.cos(yaw), math.sin(yaw)
        lx = c * (pts[:, 0] - x) + s * (pts[:, 1] - y)
        ly = -s * (pts[:, 0] - x) + c * (pts[:, 1] - y)
        gaps.append(float(rect_distance(lx, ly, FP).min()))
    return min(gaps)


def drive(
    boxes: list[Box], seconds: float, goal_y: float = 0.0
) -> tuple[list[tuple[float, float, float]], int]:
    """Closed loop at 10 Hz: visual heading = back to the line y = goal_y along +x at 0.4 m/s."""
    pose = (0.0, 0.0, 0.0)
    current = Twist()
    path = [pose]
    deviated = 0
    for _ in range(round(seconds / CFG.step_s)):
        x, y, yaw = pose
        heading_error = math.atan2(-(y - goal_y), 1.5) - yaw  # aim 1.5 m ahead on the line
        desired = Twist(0.4, float(np.clip(1.2 * heading_error, -0.6, 0.6)))
        result = avoid(ray_cast(pose, boxes), desired, current, CFG, FP)
        deviated += result.deviated
        current = result.twist
        v, w = current.linear, current.angular
        px, py, pyaw = (a[0, -1] for a in rollout_poses(np.array([v]), np.array([w]), np.array([CFG.step_s])))
        c, s = math.cos(yaw), math.sin(yaw)
        pose = (x + c * px - s * py, y + s * px + c * py, yaw + pyaw)
        path.append(pose)
    return path, deviated


def test_scan_points_are_in_the_axle_frame() -> None:
    scan = ray_cast((0.0, 0.0, 0.0), [(2.0, -5.0, 2.5, 5.0)])
    pts = scan_points(scan, FP)
    ahead = pts[np.argmin(np.abs(pts[:, 1]))]
    assert ahead[0] == pytest.approx(2.0, abs=0.01)  # wall 2 m from the axle, scanner 0.25 m ahead
    assert len(scan_points(ray_cast((0.0, 0.0, 0.0), []), FP)) == 0  # no echo: no points


def test_free_space_keeps_the_visual_twist() -> None:
    scan = ray_cast((0.0, 0.0, 0.0), [])
    desired = Twist(0.4, 0.2)
    result = avoid(scan, desired, desired, CFG, FP)
    assert result.twist == desired and not result.deviated and not result.blocked
    assert result.clearance_m == math.inf


def test_the_window_limits_acceleration() -> None:
    scan = ray_cast((0.0, 0.0, 0.0), [])
    result = avoid(scan, Twist(0.4, 0.0), Twist(0.0, 0.0), CFG, FP)
    assert result.twist.linear == pytest.approx(CFG.max_accel_m_s2 * CFG.step_s)


def test_corridor_is_driven_straight() -> None:
    # 0.96 m wide for a 0.5 m robot: wider than the scanner's protective field (0.8 m, and the
    # guard's margin), which no narrower corridor leaves clear
    walls = [(-1.0, 0.48, 6.0, 0.58), (-1.0, -0.58, 6.0, -0.48)]
    path, _ = drive(walls, 8.0)
    assert path[-1][0] > 2.5
    assert max(abs(p[1]) for p in path) < 0.05
    assert min(footprint_gap(p, walls) for p in path) > 0.0


def test_a_wall_across_blocks_forward_motion() -> None:
    wall = [(0.45, -3.0, 0.6, 3.0)]  # 15 cm in front of the bumper
    result = avoid(ray_cast((0.0, 0.0, 0.0), wall), Twist(0.4, 0.0), Twist(0.0, 0.0), CFG, FP)
    assert result.twist.linear == 0.0


@pytest.mark.parametrize("offset", [0.0, 0.15, -0.15])
def test_goes_around_a_box_and_back_to_the_visual_line(offset: float) -> None:
    box = [(2.0, offset - 0.3, 2.5, offset + 0.3)]  # 0.6 m wide box on the path
    path, deviated = drive(box, 14.0)
    gaps = [footprint_gap(p, box) for p in path]
    assert min(gaps) > 0.0, "the footprint touched the box"
    assert path[-1][0] > 3.5, "did not get past the box"
    assert abs(path[-1][1]) < 0.15, "did not return to the visual line"
    assert deviated > 0


def test_a_box_beside_the_path_is_ignored() -> None:
    box = [(1.5, 0.7, 2.0, 1.2)]
    path, _ = drive(box, 6.0)
    assert max(abs(p[1]) for p in path) < 0.05  # a nudge away for clearance, no detour


@pytest.mark.parametrize("x0", [1.6, 2.0])
def test_a_doorway_ahead_is_driven_into_not_stood_before(x0: float) -> None:
    # A 1 m doorway for the 0.5 m robot, its jambs x0 ahead: every curve into it passes a jamb
    # closer than clearance_good_m at the far end of its path. Rated as if that were beside the
    # robot, standing looked cheaper than creeping on and the robot stood (or veered off).
    jambs = [(x0, 0.5, x0 + 0.3, 1.5), (x0, -1.5, x0 + 0.3, -0.5)]
    path, _ = drive(jambs, 8.0)
    assert path[-1][0] > x0 + 0.3, "did not pass the doorway"
    assert max(abs(p[1]) for p in path) < 0.05
    assert min(footprint_gap(p, jambs) for p in path) > 0.2


def test_picks_a_twist_the_field_guard_lets_through() -> None:
    # A pillar front-left, outside the protective field but inside its sweep, and the visual
    # heading turns left: from standing, the cheapest twist was a turn onto the pillar that the
    # field guard then cut to nothing; the window now picks among those the guard lets through.
    pillar = [(0.55, 0.45, 0.75, 0.65)]
    scan = ray_cast((0.0, 0.0, 0.0), pillar)
    result = avoid(scan, Twist(0.3, 0.6), Twist(0.0, 0.0), CFG, FP)
    assert result.twist != Twist(0.0, 0.0)
    assert field_guard(scan, result.twist, CFG, FP) == result.twist


def test_never_drives_into_a_box_it_is_already_close_to() -> None:
    box = [(0.33, -0.2, 0.6, 0.2)]  # 3 cm from the bumper: inside the clearance
    path, _ = drive(box, 3.0)
    assert min(footprint_gap(p, box) for p in path) >= 0.025


def test_turns_in_place_only_when_the_corners_clear() -> None:
    desired = Twist(0.0, 0.5)
    ahead = [(0.45, -0.2, 0.8, 0.2)]  # 15 cm ahead: no room to drive on, but the corners swing clear
    free = avoid(ray_cast((0.0, 0.0, 0.0), ahead), desired, Twist(0.0, 0.3), CFG, FP)
    assert not free.blocked and free.twist.angular > 0 and free.twist.linear == 0.0
    close = [(0.33, -0.2, 0.6, 0.2)]  # 3 cm ahead: a turn either way swings a front corner into it
    assert avoid(ray_cast((0.0, 0.0, 0.0), close), desired, Twist(0.0, 0.3), CFG, FP).blocked
    corner = [(0.1, 0.3, 0.4, 0.6)]  # 5 cm beside the front-left corner: a left turn would hit it
    hemmed = avoid(ray_cast((0.0, 0.0, 0.0), corner), desired, Twist(0.0, 0.3), CFG, FP)
    assert hemmed.twist.angular <= 0 or hemmed.blocked



@pytest.mark.parametrize("seed", range(4))
def test_the_field_guard_lets_through_again_what_it_let_through(seed: int) -> None:
    """The control loop does not judge a twist twice in a cycle (app/mission.py::_twist_for): that
    holds only if the guard is idempotent, halved twists and refusals included."""
    rng = np.random.default_rng(seed)
    boxes = [(float(x), float(y), float(x) + 0.3, float(y) + 0.3)
             for x, y in rng.uniform([0.8, -0.9], [1.6, 0.9], size=(6, 2))]
    scan = ray_cast((0.0, 0.0, 0.0), boxes)
    outcomes = set()
    for v, w in rng.uniform([-0.1, -0.8], [0.6, 0.8], size=(60, 2)):
        once = field_guard(scan, Twist(float(v), float(w)), CFG, FP)
        assert field_guard(scan, once, CFG, FP) == once
        outcomes.add("stop" if once == Twist() else "full" if once == Twist(float(v), float(w)) else "cut")
    assert "full" in outcomes and len(outcomes) >= 2  # the scene lets some through and refuses some

