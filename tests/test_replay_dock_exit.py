"""Replay of an evaluation episode whose exit, half blocked and with a box on its axis, was seen
only in init_rotate's turn (docs/navigation.md item 29)."""

from __future__ import annotations

import pytest
from _replay import replay_episode


@pytest.mark.slow
def test_the_exit_seen_while_turning_at_the_start_is_sought_and_passed_beside_the_box() -> None:
    """warehouse-4 obstacles seed 1 episode 9 (storage -> office, by the dock): the dock doorway,
    a box in its north half and obs-storage-1 on its axis 1.5-2.4 m in front, shows to the scanner
    from the start pose, 57 times in the turn, and from the north never. The openings seen in that
    turn were forgotten when the first target was set, and the search went round storage for 400 s
    (b5f7f9c: 8.5 m off). Kept, and looked at from where the box leaves room, the doorway is the
    first exit visited and the robot stops at its goal in about 130 s."""
    ep, result, logs = replay_episode("warehouse-4", 9, max_time_s=220.0, variant="obstacles",
                                      planned_with=("base", "obstacles"), seed=1)
    assert (ep.start_room, ep.goal_room) == ("storage", "office")
    first = next(e for e in logs if e["event"] == "exit_approach")
    assert first["opening"] <= 2  # one of init_rotate's openings, not one found later ...
    passed = next(e for e in logs if e["event"] == "door_plan")
    assert passed["opening"] == first["opening"]  # ... and the one the robot went through
    assert result.collisions == 0 and result.success, (result.final_state, result.reason)
