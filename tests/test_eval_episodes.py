"""Start poses of `roomnav eval missions` (app.eval_missions.plan_episodes): where the robot may begin."""

from __future__ import annotations

import math

from app.config import load_config
from app.eval_missions import plan_episodes
from hal.sim.geometry import Pose2D
from hal.sim.world import load_world


def test_every_start_has_its_protective_field_clear_in_every_variant_planned_together() -> None:
    """warehouse-4, seed 1, base and obstacles: episode 17 began in the dock 0.74 m before the box
    obs-dock-1, inside the protective field. The interlock held its stop and refused every turn, and
    the robot stood 400 s in init_rotate. Its heading is drawn again now; its start position, and
    every other episode, are as they were."""
    cfg = load_config(None)
    fp, av = cfg.safety.footprint, cfg.policy.avoidance
    scenes = [load_world("warehouse-4"), load_world("warehouse-4").with_variant("obstacles")]
    episodes = plan_episodes("warehouse-4", ["base", "obstacles"], 20, 1)
    ahead = fp.scanner_x_m + av.field_front_m / 2
    for ep in episodes:
        x, y, yaw = ep.start
        field = Pose2D(x + ahead * math.cos(yaw), y + ahead * math.sin(yaw), yaw)
        width = 2 * av.field_half_width_m
        for world in scenes:
            assert world.footprint_free(field, av.field_front_m, width), (ep.index, ep.start)
    seventeen = next(e for e in episodes if e.index == 17)
    assert (seventeen.start_room, seventeen.goal_room) == ("dock", "packing")
    assert seventeen.start[:2] == (3.829014532948203, 3.2502939929932837)  # where it was: only the heading
