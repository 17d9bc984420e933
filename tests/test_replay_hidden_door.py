"""Replay of an evaluation episode whose exit is hidden from most of the room: the search must
look from where it has not been, not only from where it has not scanned in place."""

from __future__ import annotations

import math

import pytest
from _replay import replay_episode


@pytest.mark.slow
def test_the_search_looks_from_the_part_of_the_room_it_never_drove_through() -> None:
    """warehouse-8, obstacles episode 9 (yard -> wash), planned with base and obstacles as the
    evaluation plans it: a box at (25.6, 5.2) and a pillar at (27, 4.5) hide the wash doorway
    (24, 3) from the yard's north half, and every scan there sees the box's edge as one jamb of a
    gap too wide for a door. Vantage points chosen far from the places scanned in place alone
    kept to the north half (the way down its middle did not count) and the robot searched it to
    600 s, 10.9 m off. Now the way driven counts as looked from: a vantage point in the south half
    shows the doorway."""
    # (360 s: with the openings seen in init_rotate kept for the first target, item 29, it stops at
    # its goal at 333 s, not before 320 s)
    ep, result, logs = replay_episode("warehouse-8", 9, max_time_s=360.0, variant="obstacles",
                                      planned_with=("base", "obstacles"))
    assert (ep.start_room, ep.goal_room) == ("yard", "wash")
    sx, sy, syaw = ep.start

    def world(x: float, y: float) -> tuple[float, float]:  # odometry (start at its origin) -> world
        return (sx + x * math.cos(syaw) - y * math.sin(syaw), sy + x * math.sin(syaw) + y * math.cos(syaw))

    vantages = [world(e["x"], e["y"]) for e in logs if e["event"] == "search_vantage"]
    assert any(y < 4.5 for _, y in vantages), vantages  # south of the box and the pillar
    reached = [e["reason"] for e in logs if e["event"] == "nav_transition" and e["dest"] == "reached"]
    assert any("yard->wash reached" in r for r in reached), reached
    assert result.success and result.collisions == 0, (result.final_state, result.reason)
