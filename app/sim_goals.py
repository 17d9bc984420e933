"""Goal pictures in the simulator: where a person would stand to photograph "this place".

A mission's goal is a picture and nothing else. In the simulator we also know where it was taken
(the goal pose), which is what success is measured against (a declared stop within 0.5 m of it);
the robot never sees the pose. A goal view is a free pose in the goal room, at least
``clearance_m`` from anything, looking at a wall or shelf ``view_min_m`` .. ``view_max_m`` away
with enough texture to be recognised (``min_keypoints`` ORB keypoints).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from app.config import Config
from app.matching import FeatureMatcher
from hal.sim.geometry import Pose2D
from hal.sim.simulator import Simulator

__all__ = ["GoalView", "confirmed_goal_view", "pick_goal_view", "render_goal"]


@dataclass(frozen=True, slots=True)
class GoalView:
    room: str
    pose: Pose2D
    image: np.ndarray  # HxWx3 RGB, the camera's view at ``pose``
    keypoints: int


def render_goal(sim: Simulator, pose: Pose2D, size: tuple[int, int] = (320, 240)) -> np.ndarray:
    return sim.render_at(pose, size).color


def pick_goal_view(
    sim: Simulator,
    room: str,
    rng: np.random.Generator,
    *,
    clearance_m: float = 0.7,
    view_min_m: float = 1.5,
    view_max_m: float = 3.5,
    min_keypoints: int = 250,
    tries: int = 400,
    accept: Callable[[np.ndarray], bool] | None = None,
) -> GoalView:
    """A random recognisable goal view in ``room`` (seeded by ``rng``); ``accept`` may refuse a
    picture (the evaluation asks that the map confirms it in the right room: a picture taken in a
    place the map has a view of)."""
    world = sim.world
    x0, y0, x1, y1 = world.room(room).rect
    matcher = FeatureMatcher()
    ahead = len(sim.scan_angles) // 2  # the scanner's beam straight ahead
    for _ in range(tries):
        x = rng.uniform(x0 + clearance_m, x1 - clearance_m)
        y = rng.uniform(y0 + clearance_m, y1 - clearance_m)
        yaw = float(rng.uniform(-math.pi, math.pi))
        pose = Pose2D(float(x), float(y), yaw)
        if not world.is_free(pose.x, pose.y, clearance_m) or world.room_at(pose.x, pose.y) != room:
            continue
        saved = sim.pose
        sim.teleport(pose)
        ranges = sim.scan()
        sim.teleport(saved)
        # the view: a wall at a sensible distance across the middle of the image, not open space
        window = ranges[ahead - 20 : ahead + 21]
        if not (view_min_m <= float(np.median(window)) <= view_max_m):
            continue
        image = render_goal(sim, pose)
        n = matcher.describe(image).count
        if n >= min_keypoints and (accept is None or accept(image)):
            return GoalView(room, pose, image, n)
    raise RuntimeError(f"no recognisable goal view found in {room} after {tries} tries")


def confirmed_goal_view(
    world: str, variant: str | None, room: str, seed: int, map_dir: Path, cfg: Config
) -> GoalView:
    """A goal view of ``room`` (seeded) that the map in ``map_dir`` resolves to ``room``: RoomNet
    and matching, as a goal picture given to the robot is resolved (``app.goal.resolve_goal``)."""
    from app.goal import GoalError, resolve_goal
    from app.perception import Perception
    from app.topomap import load_map

    topomap = load_map(map_dir)
    perception = Perception.load(map_dir, threads=1)
    matcher = FeatureMatcher(cfg.matching)

    def confirmed(image: np.ndarray) -> bool:
        try:
            goal = resolve_goal(image, topomap, perception, matcher, m_s_min=cfg.navigator.goal_m_s_min)
        except GoalError:
            return False
        return goal.room == room

    with Simulator(world, variant=variant) as sim:
        return pick_goal_view(sim, room, np.random.default_rng(seed), accept=confirmed)
