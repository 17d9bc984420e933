"""Replays of evaluation episodes lost to the scene's boxes and shelves: the way round a box on a
doorway's axis, and the way round a shelf's end to the doorway behind it."""

from __future__ import annotations

import pytest
from _replay import replay_episode


@pytest.mark.slow
def test_a_transit_identified_across_the_room_is_reached_round_the_box_on_its_axis() -> None:
    """warehouse-8 obstacles, episode 0 (storage -> yard): the storage-yard transit is identified
    from 6.6 m out, with obs-storage on the doorway's axis 6 m before it. Until 32d9182 the door
    pass pursued a point on the axis, inside the box: the robot stood facing it until RoomNet read
    archive, replanned, and was lost at 600 s (from 120 s it stood between rack-2 and the box, where
    on 2f476aa the make-room allowance shuttled its blind rear onto the box 18 times:
    tests/test_mission.py has that rule). Far out, the pass now heads for the approach point by
    way of the local plan: through the doorway at about 70 s and at the goal at about 105 s."""
    ep, result, logs = replay_episode("warehouse-8", 0, max_time_s=275.0, variant="obstacles")
    assert (ep.start_room, ep.goal_room) == ("storage", "yard")
    reached = [e["reason"] for e in logs if e["event"] == "nav_transition" and e["dest"] == "reached"]
    assert any("storage->yard reached (through opening" in r for r in reached), reached
    assert result.success and result.collisions == 0, (result.final_state, result.reason)
    assert result.replans == 0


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

