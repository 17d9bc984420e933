"""Replays of evaluation episodes lost to the scene's boxes and shelves: the robot beside a box it
must not back onto, and the way round a shelf's end to the doorway behind it."""

from __future__ import annotations

import pytest
from _replay import replay_episode


@pytest.mark.slow
def test_beside_a_box_the_robot_does_not_shuttle_its_blind_rear_onto_it() -> None:
    """warehouse-8 obstacles, episode 0 (storage -> yard): from 120 s the robot stands between
    rack-2 and the variant's box, wanting a turn in place the interlock holds. On 2f476aa the
    make-room allowance, renewed each time the field let the turn through as an arc, shuttled it
    3 cm forward and 3.5 cm back every second, its blind rear touching the box 18 times from 260 s
    on. The allowance is renewed only by a turn in place now."""
    ep, result, _ = replay_episode("warehouse-8", 0, max_time_s=275.0, variant="obstacles")
    assert (ep.start_room, ep.goal_room) == ("storage", "yard")
    assert result.collisions == 0


@pytest.mark.slow
def test_round_the_shelf_end_to_the_doorway_behind_it() -> None:
    """warehouse-8 base, episode 2 (dock-b -> archive): the archive doorway's approach point lies
    beyond rack-3's east end; with the dynamic window alone the robot stood at the rack's corner
    until the time-out on every commit measured. With the local plan it goes round and through."""
    ep, result, logs = replay_episode("warehouse-8", 2, max_time_s=175.0)
    assert (ep.start_room, ep.goal_room) == ("dock-b", "archive")
    reached = [e["reason"] for e in logs if e["event"] == "nav_transition" and e["dest"] == "reached"]
    assert any("storage->archive" in r for r in reached) or result.success, reached
    assert result.success and result.collisions == 0, (result.final_state, result.reason)

