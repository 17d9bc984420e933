"""Replays of evaluation episodes lost at their goal: the last few centimetres to a goal estimate
beside a wall (docs/navigation.md item 22)."""

from __future__ import annotations

import pytest
from _replay import replay_episode


@pytest.mark.slow
def test_a_goal_estimate_near_but_unconfirmed_is_driven_on_to_not_taken_as_reached() -> None:
    """warehouse-8, base episode 5 (aisle -> storage): homing's estimate lies 0.22 m off, more than 40
    degrees aside, and its goal view's features are mostly beyond the depth range, so few fresh
    estimates come. Taken as reached there (64a0a17), the held estimate was refuted as stale and the
    robot stood 1 m from the goal until 600 s. The drive there is not cut, so homing drives on to
    within GOAL_ARRIVE_M and stops at the goal."""
    ep, result, logs = replay_episode("warehouse-8", 5, max_time_s=200.0)
    assert (ep.start_room, ep.goal_room) == ("aisle", "storage")
    refuted = [e for e in logs if e["event"] == "goal_estimate_refuted"]
    assert result.success and result.collisions == 0, (result.final_state, result.reason, refuted)
    assert "goal homing" in result.reason and result.distance_to_goal_m <= 0.25
