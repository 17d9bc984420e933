"""Replay of an evaluation episode lost before a gap too narrow to pass, on the way to its goal
(docs/navigation.md item 25)."""

from __future__ import annotations

import pytest
from _replay import replay_episode


@pytest.mark.slow
def test_a_goal_beyond_a_gap_too_narrow_to_pass_is_reached_round_it() -> None:
    """warehouse-8, moved episode 0 (storage -> yard): the straight line to homing's goal estimate,
    3.8 m off, runs into the 0.4 m between the yard's moved pallet and a pillar. Driving it
    straight, the robot stood there twitching from 64 s to 600 s (49654bb); by way of the local
    plan it goes round and declares its stop at the goal."""
    ep, result, _ = replay_episode("warehouse-8", 0, max_time_s=150.0, variant="moved")
    assert (ep.start_room, ep.goal_room) == ("storage", "yard")
    assert result.success and result.collisions == 0, (result.final_state, result.reason)
    assert result.distance_to_goal_m <= 0.25
