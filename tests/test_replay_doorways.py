"""Replays of evaluation episodes lost in a doorway: a half-blocked one, threaded by the door plan."""

from __future__ import annotations

import pytest
from _replay import replay_episode


@pytest.mark.slow
def test_through_a_half_blocked_doorway_by_the_door_plan() -> None:
    """warehouse-4 obstacles, episode 2 (dock -> packing): both doorways on the way are half
    blocked by a box (dock-storage leaves 0.95 m, 0.15 m more than the protective field), with
    the cone before the first and the storage box beyond it. Lined up on the axis, the pass stood
    before the cone until the time-out on every commit measured; the door plan threads both."""
    ep, result, logs = replay_episode("warehouse-4", 2, max_time_s=160.0, variant="obstacles")
    assert (ep.start_room, ep.goal_room) == ("dock", "packing")
    assert any(e["event"] == "door_plan" and e["poses"] > 0 for e in logs)
    reached = [e["reason"] for e in logs if e["event"] == "nav_transition" and e["dest"] == "reached"]
    assert any("dock->storage" in r for r in reached), reached
    assert result.success and result.collisions == 0, (result.final_state, result.reason)
