"""The control loop on the shipped demo map, in the simulator (the first phase of a mission).

The whole mission does not reach its goal reliably yet (README, "Work in progress"); this checks
what works end to end through the real drivers: init_rotate turns the robot, RoomNet classifies
the start room, Dijkstra plans from it, and the loop starts seeking the first transit.
"""

from __future__ import annotations

import math
import re

from app.demo import DEMO_START, demo_config, demo_map_dir, goal_image_for
from app.mission import run_sim_mission


def test_mission_rotates_classifies_the_start_room_and_plans() -> None:
    map_dir = demo_map_dir()
    cfg = demo_config(map_dir)
    result = run_sim_mission(
        cfg,
        map_dir,
        world="warehouse-4",
        variant=None,
        start=DEMO_START,
        goal_image_id=goal_image_for(map_dir, "packing"),
        max_time_s=22.0,
    )
    path = [(src, dst) for _, src, dst, _, _ in result.transitions]
    assert path[:3] == [("idle", "init_rotate"), ("init_rotate", "classify"), ("classify", "seek_transit")]
    classified = next(reason for _, src, dst, _, reason in result.transitions if src == "classify")
    assert "belief: dock" in classified and "plan dock->" in classified and "->packing" in classified
    assert result.collisions == 0
    # init_rotate turned the robot in place (measured on its pose) through the interlock and the
    # real drive client: a full turn, without moving off the spot
    rotated = next(reason for _, src, dst, _, reason in result.transitions if src == "init_rotate")
    assert re.match(r"turned (\d+) deg", rotated) and int(re.match(r"turned (\d+)", rotated).group(1)) >= 350
    x0, y0 = result.trajectory[0][1:3]
    assert all(math.hypot(x - x0, y - y0) < 0.05 for _, x, y, s in result.trajectory if s == "init_rotate")
