"""The local plan: a way round a shelf's end that the dynamic window alone stands before.

The scene is warehouse-8's storage, where base episode 2 (dock-b -> archive) drove west along
rack-3's top edge toward the archive doorway's approach point and stood at the rack's east end,
0.07 m from its edge, until the time-out.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from app.bench.control import ARCHIVE_APPROACH as APPROACH
from app.bench.control import EPISODE2_STAND, rack3_echoes
from app.bench.control import RACK3 as RACK
from app.local_plan import carrot, clearance_grid, cost_to_go


def storage() -> np.ndarray:
    return rack3_echoes()


def to_axle(world: np.ndarray, pose: tuple[float, float, float]) -> np.ndarray:
    x, y, yaw = pose
    c, s = math.cos(yaw), math.sin(yaw)
    dx, dy = world[:, 0] - x, world[:, 1] - y
    return np.column_stack((c * dx + s * dy, -s * dx + c * dy))


def to_world(p: tuple[float, float], pose: tuple[float, float, float]) -> tuple[float, float]:
    x, y, yaw = pose
    c, s = math.cos(yaw), math.sin(yaw)
    return x + c * p[0] - s * p[1], y + s * p[0] + c * p[1]


def rack_gap(x: float, y: float) -> float:
    x0, y0, x1, y1 = RACK
    return math.hypot(max(x0 - x, 0.0, x - x1), max(y0 - y, 0.0, y - y1))


def seen(world: np.ndarray, pose: tuple[float, float, float], reach: float = 4.0) -> np.ndarray:
    pts = to_axle(world, pose)
    return pts[np.hypot(pts[:, 0], pts[:, 1]) < reach]


def test_nothing_in_the_way_the_goal_itself() -> None:
    wall = np.column_stack((np.arange(-2.0, 4.0, 0.03), np.full(200, 1.5)))  # 1.5 m left of the line
    assert carrot(wall, (3.0, 0.0)) == (3.0, 0.0)
    assert carrot(np.empty((0, 2)), (10.0, -4.0)) == (10.0, -4.0)


def test_round_the_shelf_end_to_the_doorway_never_grazing_it() -> None:
    """From where episode 2 stood, following the carrots (a step of 0.2 m toward each, as the robot
    would drive) reaches the approach point, round the rack's corner, at least 0.4 m from it."""
    world = storage()
    pose = EPISODE2_STAND
    straight = carrot(seen(world, pose), tuple(to_axle(np.array([APPROACH]), pose)[0]))
    assert straight != tuple(to_axle(np.array([APPROACH]), pose)[0])  # the straight line grazes it
    closest = math.inf
    for _ in range(60):
        goal = tuple(to_axle(np.array([APPROACH]), pose)[0])
        cx, cy = to_world(carrot(seen(world, pose), goal), pose)
        yaw = math.atan2(cy - pose[1], cx - pose[0])
        step = min(0.2, math.hypot(cx - pose[0], cy - pose[1]))
        pose = (pose[0] + step * math.cos(yaw), pose[1] + step * math.sin(yaw), yaw)
        closest = min(closest, rack_gap(pose[0], pose[1]))
        if math.hypot(APPROACH[0] - pose[0], APPROACH[1] - pose[1]) < 0.2:
            break
    assert math.hypot(APPROACH[0] - pose[0], APPROACH[1] - pose[1]) < 0.2
    assert closest >= 0.4


def test_a_far_goal_behind_a_wall_is_reached_through_its_gap() -> None:
    """A goal 10 m off, beyond the grid, behind a wall across the way with a 1.6 m gap to the left:
    the carrot leads to the gap, not into the wall toward the goal's direction."""
    ys = np.concatenate((np.arange(-4.0, 1.0, 0.03), np.arange(2.6, 4.0, 0.03)))  # gap y 1.0-2.6
    wall = np.column_stack((np.full_like(ys, 1.5), ys))
    cx, cy = carrot(wall, (10.0, 0.0))
    assert 1.0 + 0.3 < cy < 2.6 - 0.3 or (cx < 1.5 and cy > 0.5)
    assert math.atan2(cy, cx) > math.radians(20.0)  # turned well toward the gap


def test_standing_close_to_a_wall_still_gives_a_way_on() -> None:
    wall = np.column_stack((np.arange(-2.0, 3.0, 0.03), np.full(167, 0.3)))  # 0.3 m left: within lethal
    # the goal is on the wall's far side, 0.5 m short of its end: a 4 m grid sees round that end
    cx, cy = carrot(wall, (2.5, 0.8), radius_m=4.0)
    assert cx > 0.0 and cy < 0.3  # ahead, on this side, away from the wall
    assert np.isfinite([cx, cy]).all()


@pytest.mark.parametrize("seed", [0, 1])
def test_the_clearance_grid_is_the_distance_to_the_nearest_echo(seed: int) -> None:
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-2.0, 2.0, size=(40, 2))
    n, cell, radius, reach = 40, 0.1, 2.0, 0.9
    d = clearance_grid(pts, n, cell, radius, reach)
    centres = (np.arange(n) + 0.5) * cell - radius
    cx, cy = np.meshgrid(centres, centres)
    # the grid snaps each echo to its cell: within a cell's diagonal of the exact distance
    exact = np.min(np.hypot(cx[..., None] - pts[:, 0], cy[..., None] - pts[:, 1]), axis=-1)
    close = exact < reach - cell
    assert np.all(np.abs(d[close] - exact[close]) <= cell * math.sqrt(2) + 1e-9)
    assert np.all(d[exact > reach + cell] == reach)


def test_cost_to_go_is_the_path_length_on_free_ground() -> None:
    n, cell = 30, 0.1
    seeds = np.full((n, n), np.inf)
    seeds[0, 0] = 0.0
    cost = cost_to_go(np.ones((n, n)), seeds, cell)
    assert cost[0, n - 1] == pytest.approx((n - 1) * cell)  # straight along the edge
    assert cost[n - 1, n - 1] == pytest.approx((n - 1) * cell * math.sqrt(2))  # the diagonal
