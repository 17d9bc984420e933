"""Replaying one episode of `roomnav eval missions` alone, for the slow tests that pin a case an
evaluation found (tests/test_replay_*.py: each file a worker's share under pytest-xdist's
loadfile, so the long replays run side by side in CI)."""

from __future__ import annotations

from collections.abc import MutableMapping, Sequence
from typing import Any

import structlog

from app.config import load_config
from app.demo import demo_map_dir
from app.eval_missions import Episode, _goal_view, plan_episodes
from app.mission import MissionResult, run_sim_mission
from hal.sim.geometry import Pose2D


def replay_episode(
    world: str, index: int, *, max_time_s: float, variant: str = "base",
    planned_with: Sequence[str] | None = None, seed: int = 0,
) -> tuple[Episode, MissionResult, list[MutableMapping[str, Any]]]:
    """An episode of `roomnav eval missions` (``seed`` is its ``--seed``; a base one as planned
    with variants base and obstacles, another variant's as planned with that variant alone, unless
    ``planned_with`` names the variants evaluated together: the start poses depend on them), run
    alone: (episode, result, captured log events)."""
    default = ["base", "obstacles"] if variant == "base" else [variant]
    variants = list(planned_with) if planned_with is not None else default
    ep = next(e for e in plan_episodes(world, variants, index + 1, seed)
              if e.index == index and e.variant == variant)
    map_dir = demo_map_dir(world)
    cfg = load_config(map_dir / "roomnav.toml" if (map_dir / "roomnav.toml").is_file() else None)
    goal_pose, image = _goal_view(ep, map_dir, cfg)
    with structlog.testing.capture_logs() as logs:
        result = run_sim_mission(
            cfg, map_dir, world=world, variant=None if variant == "base" else variant,
            start=Pose2D(*ep.start), goal_image=image,
            goal_pose=(goal_pose.x, goal_pose.y), max_time_s=max_time_s, seed=ep.seed,
        )
    return ep, result, logs
