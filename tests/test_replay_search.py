"""Replays of evaluation episodes lost in the exit search: the long aisle walked to its far
doorway, and search turns beside a wall the front scanner cannot see."""

from __future__ import annotations

import pytest
from _replay import replay_episode


@pytest.mark.slow
def test_the_search_walks_the_long_aisle_to_its_far_doorway() -> None:
    """warehouse-8, base episode 1 (office -> yard): the aisle->yard doorway is 20 m down the 24 m
    aisle from where the robot enters it. With 3 m vantage points, a vantage it could not turn
    toward beside the wall (stood 140 s) and one doorway visited again and again, the robot
    never got past the aisle's west half in 600 s. Now vantage steps go up to 6 m, a vantage point
    is given up when stuck, and a crossed-off doorway stays crossed off: the robot reaches the yard
    and the goal."""
    ep, result, logs = replay_episode("warehouse-8", 1, max_time_s=450.0)
    assert (ep.start_room, ep.goal_room) == ("office", "yard")
    reached = [e["reason"] for e in logs if e["event"] == "nav_transition" and e["dest"] == "reached"]
    assert any("aisle->yard reached" in r for r in reached), reached
    assert result.success and result.collisions == 0, (result.final_state, result.reason)


@pytest.mark.slow
def test_a_search_turn_does_not_swing_the_rear_into_the_wall_it_cannot_see() -> None:
    """warehouse-8, base episode 17 (dock-b -> storage), with the 2026-12-22 search: at 204.7 s
    and 218 s a search turn in place beside the aisle's south wall touched it with a rear corner,
    which the front-mounted scanner cannot see. A turn in place now keeps the footprint clear of
    the echoes remembered on the way, as the stuck recovery's moves do.

    Since the recovery rounds and the doorway rule (2026-12-22, 80bed73 and afa6c1c) the episode
    no longer comes to that wall at 204 s, and no turn is refused in its first 230 s: this is now
    a whole-episode check of no contact beside the aisle's walls. The check itself is
    tests/test_rear_memory.py::test_a_wall_close_alongside_forbids_turning_onto_it_not_moving_along_or_away."""
    _, result, logs = replay_episode("warehouse-8", 17, max_time_s=230.0)
    assert result.collisions == 0
    reached = [e for e in logs if e["event"] == "nav_transition" and e.get("dest") == "reached"]
    assert reached, "no doorway passed in 230 s"
