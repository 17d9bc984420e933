"""Coverage routes: every room, every door in both directions, straight through, collision-free.

Route-level checks run on the world's geometry alone (fast). Driven checks go through the real
drivers: warehouse-4's coverage drive runs by default in tests/test_sim_mapping.py (its recording
is the mapping test's input); the ones here drive without rendering and are slow (warehouse-8,
other seeds and starts, the scene variants).
"""

from __future__ import annotations

import itertools
import math

import pytest

from app.coverage import (
    DRIVE_CLEARANCE_M,
    TURN_CLEARANCE_M,
    ClearanceMap,
    CoverageError,
    check_route,
    coverage_route,
    door_order,
    look_point,
    plan_door_pass,
    plan_in_room,
)
from app.sim_drive import Goto, Route, TwistSegment, drive_route
from hal.sim.geometry import Pose2D
from hal.sim.rig import SimRig
from hal.sim.world import Box, World, load_world

WORLDS = ("warehouse-4", "warehouse-8")


def _directions(world: World) -> set[tuple[str, str, str]]:
    return {(d.name, a, b) for d in world.doorways for a, b in (d.rooms, d.rooms[::-1])}


@pytest.mark.parametrize("name", WORLDS)
@pytest.mark.parametrize("variant", [None, "moved", "obstacles"])
def test_route_crosses_every_door_both_ways_without_touching_anything(name: str, variant: str | None) -> None:
    world = load_world(name, variant=variant)
    route = coverage_route(world)
    check = check_route(world, route)
    assert check.problems == ()
    assert check.missing_directions(world) == []
    assert check.directions() == _directions(world)
    assert len(check.crossings) == len(_directions(world))  # an Euler circuit: each direction once
    assert {r.name for r in world.rooms} == set(check.rooms)
    start = world.start()
    assert check.rooms[0] == check.rooms[-1] == world.room_at(start.x, start.y)
    assert check.min_clearance_m >= DRIVE_CLEARANCE_M - 1e-9


@pytest.mark.parametrize("name", WORLDS)
def test_every_room_gets_one_slow_full_turn(name: str) -> None:
    world = load_world(name)
    route = coverage_route(world)
    turns = [leg for leg in route.legs if isinstance(leg, TwistSegment)]
    assert len(turns) == len(world.rooms)
    for t in turns:
        assert t.linear == 0.0 and 0.0 < t.angular <= 0.6
        assert t.angular * t.seconds == pytest.approx(2 * math.pi)


def test_door_passes_are_straight_along_the_normal() -> None:
    world = load_world("warehouse-8")
    cmap = ClearanceMap.of(world)
    for door in world.doorways:
        for src in door.rooms:
            p = plan_door_pass(cmap, door, src)
            # far, door centre line and exit on one line along the normal
            (fx, fy), (ex, ey) = p.far, p.exit
            nx, ny = door.normal
            cross = (ex - fx) * ny - (ey - fy) * nx
            assert abs(cross) < 1e-6
            assert world.room_at(fx, fy) == src and world.room_at(ex, ey) == p.dst
            assert cmap.at(fx, fy) >= TURN_CLEARANCE_M and cmap.at(ex, ey) >= TURN_CLEARANCE_M
            assert p.clearance >= DRIVE_CLEARANCE_M
            assert math.dist(p.far, door.center) >= 0.6


def test_a_box_half_blocking_a_door_shifts_the_line_and_shortens_the_approach() -> None:
    world = load_world("warehouse-4", variant="obstacles")  # a box in dock-storage, a cone before it
    cmap = ClearanceMap.of(world)
    door = world.doorway("dock-storage")
    p = plan_door_pass(cmap, door, "dock")
    assert p.far[1] < door.center[1] - 0.1  # pushed away from the box at y = 3.95
    assert p.clearance >= DRIVE_CLEARANCE_M


def test_paths_in_a_room_stay_in_it_and_keep_clear() -> None:
    world = load_world("warehouse-8")
    cmap = ClearanceMap.of(world)
    path = plan_in_room(cmap, "storage", (9.0, 14.0), (23.0, 10.0))
    assert path[0] == (9.0, 14.0) and path[-1] == (23.0, 10.0)
    for a, b in itertools.pairwise(path):
        assert cmap.segment_clearance(a, b, exact=True) >= TURN_CLEARANCE_M - 0.03
        assert all(world.room_at(*p) == "storage" for p in (a, b))
    assert len(path) < 12  # shortened to a few straight segments, not a staircase of cells


def test_no_path_is_an_error_naming_the_room() -> None:
    world = load_world("warehouse-4")
    cmap = ClearanceMap.of(world)
    with pytest.raises(CoverageError, match="room 'dock': no path"):
        plan_in_room(cmap, "dock", (2.5, 4.5), (20.0, 4.5))


def test_the_door_order_is_an_euler_circuit_and_the_seed_changes_it() -> None:
    world = load_world("warehouse-8")
    orders = {tuple((d.name, a, b) for d, a, b in door_order(world, "dock-a", seed)) for seed in range(6)}
    assert len(orders) > 1
    for order in orders:
        assert order[0][1] == "dock-a" and order[-1][2] == "dock-a"
        assert all(order[k][2] == order[k + 1][1] for k in range(len(order) - 1))
        assert set(order) == _directions(world) and len(order) == len(set(order))


def test_seeds_and_starts_give_different_routes_and_the_same_seed_the_same() -> None:
    world = load_world("warehouse-4")
    base = coverage_route(world, seed=0)
    assert coverage_route(world, seed=0) == base
    assert coverage_route(world, seed=1).points != base.points
    other_start = coverage_route(world, start="packing")
    assert other_start.points != base.points
    check = check_route(world, other_start, start="packing")
    assert check.problems == () and check.missing_directions(world) == []
    assert check.rooms[0] == "packing"


def test_look_points_are_open_the_middle_for_seed_0_and_move_with_the_seed() -> None:
    world = load_world("warehouse-8")
    cmap = ClearanceMap.of(world)
    spots = {look_point(cmap, "aisle", seed) for seed in range(4)}
    assert len(spots) > 1
    x, y = look_point(cmap, "aisle", 0)
    cx, cy = world.room("aisle").center
    assert math.hypot(x - cx, y - cy) < 0.5
    assert all(cmap.at(*p) >= 0.7 - 1e-9 for p in spots)


def test_a_route_through_a_wall_is_flagged() -> None:
    world = load_world("warehouse-4")
    bad = Route.through([(2.5, 6.5), (2.5, 8.0)])  # straight north through the dock/office wall
    check = check_route(world, bad)
    assert check.problems


def test_an_unreachable_room_is_an_error() -> None:
    world = load_world("warehouse-4")
    # no door into the office any more
    blocked = World(
        world.name,
        world.rooms,
        doors=tuple(d for d in world.doors if d.name not in ("dock-office", "office-packing")),
        starts=world.starts,
    )
    with pytest.raises(CoverageError, match="office"):
        coverage_route(blocked)


# --------------------------------------------------------------------------------- driven, slow


def _drive(world: World, route: Route, start: str | None = None) -> None:
    with SimRig(world, start=start) as rig:
        result = drive_route(rig, route, camera_size=None)
    assert result.ok, (result.stopped, result.contacts, result.faults)
    assert result.collisions == 0 and result.faults == []
    assert result.doors_crossed() == _directions(world)
    assert set(result.rooms) == {r.name for r in world.rooms}


@pytest.mark.slow
@pytest.mark.parametrize(
    ("name", "variant", "seed", "start"),
    [
        ("warehouse-8", None, 0, None),
        ("warehouse-8", "obstacles", 0, None),
        ("warehouse-8", "moved", 2, "yard"),
        ("warehouse-4", "obstacles", 0, None),
        ("warehouse-4", None, 3, "office"),
    ],
)
def test_driving_the_coverage_route_through_the_real_drivers(
    name: str, variant: str | None, seed: int, start: str | None
) -> None:
    world = load_world(name, variant=variant)
    _drive(world, coverage_route(world, seed=seed, start=start), start)


def test_route_legs_are_waypoints_and_turns() -> None:
    route = coverage_route(load_world("warehouse-4"))
    assert all(isinstance(leg, Goto | TwistSegment) for leg in route.legs)
    assert route.points == [(leg.x, leg.y) for leg in route.legs if isinstance(leg, Goto)]
    assert route.name.startswith("coverage warehouse-4")


def test_start_pose_given_as_a_pose() -> None:
    world = load_world("warehouse-4")
    pose = Pose2D(4.0, 2.5, 0.0)
    route = coverage_route(world, start=pose)
    assert check_route(world, route, start=pose).problems == ()
    with pytest.raises(CoverageError, match="outside every room"):
        coverage_route(world, start=Pose2D(-5.0, 0.0, 0.0))


def test_a_box_on_a_door_line_still_leaves_a_route() -> None:
    world = load_world("warehouse-4")
    boxed = World(
        world.name,
        world.rooms,
        doors=world.doors,
        boxes=(Box("door-box", (12.0, 7.0), (0.4, 0.4, 0.5)),),  # storage-packing, 1.6 m wide
        starts=world.starts,
    )
    check = check_route(boxed, coverage_route(boxed))
    assert check.problems == () and check.missing_directions(boxed) == []
