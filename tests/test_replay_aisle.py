"""Replays of evaluation episodes lost searching warehouse-8's aisle (docs/navigation.md item 23)."""

from __future__ import annotations

import pytest
from _replay import replay_episode


@pytest.mark.slow
def test_a_corridor_entered_from_the_side_is_searched_along_its_middle_line() -> None:
    """warehouse-8, obstacles episode 4 (dock-a -> wash): the aisle is entered from dock-a's doorway
    in its south wall and the dock-a->aisle transit is taken as reached 1.1 m past that wall. The
    plane behind which a vantage point is the way back out was drawn there, through the aisle's
    middle line, where every vantage point is moved (the aisle is 3 m wide): each search round
    ended after its scan turn, and the robot stayed at the aisle's west end until 600 s. The plane
    is the doorway's own now, and the search walks east to the wash doorway."""
    ep, result, logs = replay_episode("warehouse-8", 4, max_time_s=160.0, variant="obstacles")
    assert (ep.start_room, ep.goal_room) == ("dock-a", "wash")
    reached = [(e["t"], e["reason"]) for e in logs
               if e["event"] == "nav_transition" and e["trigger"] == "transit_reached"]
    assert [r for _, r in reached if "aisle->wash" in r], reached
    assert result.collisions == 0
