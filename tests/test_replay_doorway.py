"""Replays of evaluation episodes lost just past a doorway (docs/navigation.md item 23)."""

from __future__ import annotations

import pytest
from _replay import replay_episode


@pytest.mark.slow
def test_the_search_turn_after_a_doorway_waits_until_the_robot_is_clear_of_its_jambs() -> None:
    """warehouse-8, obstacles episode 5 (aisle -> storage, a box beside the storage doorway's east
    jamb): the paper's rule takes the transit as reached at 72 s, the axle 0.4 m past the wall, and
    the goal search begins with a turn in place. Begun there, the turn swung the field onto the wall
    just passed and was cut, the back-off was blocked by the box, and the robot stood in the
    doorway until 580 s. Now it drives on 0.6 m first and makes its whole scan turn there."""
    ep, result, logs = replay_episode("warehouse-8", 5, max_time_s=92.0, variant="obstacles")
    assert (ep.start_room, ep.goal_room) == ("aisle", "storage")
    reached = [e for e in logs if e["event"] == "nav_transition" and e["trigger"] == "transit_reached"]
    assert reached and reached[0]["t"] < 80.0, reached
    at = {round(t): (x, y) for t, x, y, _ in result.trajectory}
    # (timed from the reached rule: since the openings seen in init_rotate are kept, it fires at
    # 68 s, not 72 s; the storage wall's face is y 9.1)
    t = round(reached[0]["t"])
    assert at[t][1] < 9.6 and at[t + 13][1] > 9.9, (at[t], at[t + 13])
    assert not [e for e in logs if e["event"] == "turn_refused_rear"]
    assert result.collisions == 0
