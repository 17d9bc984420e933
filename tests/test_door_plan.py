"""The door plan (app.door_plan) on warehouse-4's half-blocked dock-storage doorway, its echoes
sampled from the scene's own geometry: a way through that keeps footprint and field clear, no way
where there is none, and a follower that stays on the path to its end."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from app.bench.control import scene_echoes
from app.config import AvoidanceConfig, FootprintConfig, SafetyConfig
from app.door_plan import DoorPath, DoorPlanConfig, Echoes, Passage, plan_through
from app.openings import Opening
from app.safety import turning_radius
from app.seek import free_approach_m
from hal.sim.world import World, apply_variant, load_world

FP, AV = FootprintConfig(), AvoidanceConfig()
TURN = turning_radius(SafetyConfig())
# dock-storage: x = 9.0, the wall's jamb at y = 2.8, obs-door-ds from y = 3.75: a 0.95 m passage
WEST = Passage(9.0, 3.275, -1.0, 0.0, 0.95, 1.0)  # from storage into the dock
EAST = Passage(9.0, 3.275, 1.0, 0.0, 0.95, 1.0)


@pytest.fixture(scope="module")
def obstacles() -> World:
    return load_world("warehouse-4").with_variant("obstacles")


def test_from_storage_beside_the_box_a_way_through_with_footprint_and_field_clear(obstacles: World) -> None:
    start = (11.9, 2.75, math.pi)  # where episode 11 stood (DoorPass's approach point: by obs-storage-1)
    pts = scene_echoes(obstacles, start[:2])
    path = plan_through(pts, start, WEST, FP, AV, TURN)
    assert path is not None
    strict = Echoes(pts, FP, AV, dataclasses.replace(DoorPlanConfig(), margin_m=0.03), TURN)
    assert all(strict.free(*p) for p in path[1:])
    # it ends a metre or more into the dock, where nothing is within the field's sweep: the next
    # leg's look round is not refused
    x, y, _ = path[-1]
    assert x <= 9.0 - 1.0
    assert float(np.hypot(pts[:, 0] - x, pts[:, 1] - y).min()) > strict.reach
    # never more than a walking pace's worth of reversing, and only straight back
    kinds = DoorPath(path).kinds
    assert kinds.count("back") <= 5


def test_no_way_through_a_doorway_a_box_fills(obstacles: World) -> None:
    base = load_world("warehouse-4")
    v = next(v for v in base.variants if v.name == "obstacles")
    box = dataclasses.replace(v.add_boxes[1], at=(9.0, 3.3), size=(0.4, 1.0, 0.6))  # obs-door-ds, grown
    assert v.add_boxes[1].name == "obs-door-ds"
    boxes = (*v.add_boxes[:1], box, *v.add_boxes[2:])
    filled = apply_variant(base, dataclasses.replace(v, add_boxes=boxes), "t")
    assert "dock-storage" in filled.blocked_doors()  # no way even for the footprint: None is right
    start = (11.0, 2.5, math.pi)
    small = dataclasses.replace(DoorPlanConfig(), max_expansions=1500)
    assert plan_through(scene_echoes(filled, start[:2]), start, WEST, FP, AV, TURN, small) is None


def test_where_every_turn_sweeps_the_field_onto_the_cone_the_way_begins_backwards(obstacles: World) -> None:
    """Standing square in front of the cone, 0.8 m from it: driving on brings it into the field,
    and so does turning either way by 30 degrees; the way through begins backwards."""
    start = (6.85, 2.8, 0.0)
    pts = scene_echoes(obstacles, start[:2])
    e = Echoes(pts, FP, AV, DoorPlanConfig(), TURN)
    assert not e.free(6.85, 2.8, math.radians(30)) and not e.free(6.85, 2.8, math.radians(-30))
    path = plan_through(pts, start, EAST, FP, AV, TURN)
    assert path is not None
    assert DoorPath(path).kinds[0] == "back", DoorPath(path).kinds


def test_the_follower_drives_a_path_to_its_end_turns_and_reverses_included(obstacles: World) -> None:
    start = (11.9, 2.75, math.pi)
    path = plan_through(scene_echoes(obstacles, start[:2]), start, WEST, FP, AV, TURN)
    assert path is not None
    # a path with a turn in place and a reverse spliced in, to follow them too
    x, y, yaw = path[0]
    lead = [(x, y, yaw), (x, y, yaw + 0.17), (x, y, yaw + 0.35), (x, y, yaw + 0.17), (x, y, yaw),
            (x - 0.1 * math.cos(yaw), y - 0.1 * math.sin(yaw), yaw)]
    back = lead[-1]
    follow = DoorPath([*lead, *[(back[0] + p[0] - x, back[1] + p[1] - y, p[2]) for p in path[1:]]])
    px, py, pyaw = lead[0]
    dt, worst = 0.1, 0.0
    for _ in range(2000):
        tw = follow.twist(px, py, pyaw)
        assert tw is not None, f"off the path at ({px:.2f}, {py:.2f})"
        if follow.done():
            break
        px += tw.linear * math.cos(pyaw) * dt
        py += tw.linear * math.sin(pyaw) * dt
        pyaw += tw.angular * dt
        worst = max(worst, min(math.hypot(p[0] - px, p[1] - py) for p in follow.poses))
    assert follow.done()
    assert worst < 0.06


def test_the_exit_searchs_approach_point_comes_nearer_where_a_box_takes_its_place(obstacles: World) -> None:
    """obs-storage-1 stands 1.5-2.4 m in front of the dock doorway, on its axis, as seen from storage
    (the opening as the scanner found it in obstacles seed 1 episode 9): 1.5 m out the footprint,
    facing through, overlaps the box; the approach point comes in to where it is free. In the
    unchanged scene it stays 1.5 m out."""
    o = Opening(8.99, 3.31, -0.98, -0.22, 0.99)
    here = (11.5, 5.0)
    exact = dataclasses.replace(DoorPlanConfig(), margin_m=0.0)
    boxed = Echoes(scene_echoes(obstacles, here), FP, AV, exact, TURN)
    assert not boxed.free(*o.approach_point(1.5), o.facing_yaw)
    d = free_approach_m(o, boxed.free, 1.5, 0.9)
    assert 0.9 <= d < 1.5 and boxed.free(*o.approach_point(d), o.facing_yaw)
    base = Echoes(scene_echoes(load_world("warehouse-4"), here), FP, AV, exact, TURN)
    assert free_approach_m(o, base.free, 1.5, 0.9) == 1.5
    # nowhere free (the whole axis taken): the configured distance, for the time-out to cross off
    assert free_approach_m(o, lambda x, y, yaw: False, 1.5, 0.9) == 1.5
