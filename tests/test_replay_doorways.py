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


@pytest.mark.slow
def test_a_door_plan_in_use_is_kept_while_the_robot_goes_along_it() -> None:
    """warehouse-4 obstacles, seed 1, episode 0 (storage -> office), as the evaluation plans it
    (base and obstacles): from the storage side of the same doorway, the plan was renewed every
    2 s from wherever the robot stood, each plan began another manoeuvre (forward, back, turns
    both ways), and the robot stood a metre before the doorway for 40 s on 20 plans until the
    leg's time-out. A plan is now kept while the robot moves along it and the rest of it stays
    clear of the echoes."""
    ep, result, logs = replay_episode("warehouse-4", 0, max_time_s=215.0, variant="obstacles",
                                      planned_with=("base", "obstacles"), seed=1)
    assert (ep.start_room, ep.goal_room) == ("storage", "office")
    plans = [e for e in logs if e["event"] == "door_plan"]
    assert 0 < len(plans) <= 5, [(e["opening"], e["poses"]) for e in plans]
    reached = [e["reason"] for e in logs if e["event"] == "nav_transition" and e["dest"] == "reached"]
    assert any("storage->dock" in r for r in reached), reached
    assert result.collisions == 0
