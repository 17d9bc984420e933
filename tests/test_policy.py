"""The local navigation policy: the paper's rules on real TUM frames and on synthetic score series.

The TUM sequences (17 frames ~1 s apart, one room, so C_t = l + 1 throughout) are played as
approaches. A robot never stands exactly where a map picture was taken, so the target frame is
left out of the query sequence it is the target of:

* through target 8, frames 0..16 (and the reverse, 16..0): identified before the target,
  reached after passing it, within 3 frames;
* away from target 0 (frames 1..16): identified at once, reached when the score has fallen;
* toward a target at the end (0..15 -> 16, and 16..1 -> 0): identified late, never reached.
"""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from _images import read_rgb

from app.config import PolicyConfig
from app.matching import FeatureMatcher, MatchResult
from app.policy import (
    GoalRule,
    ScoreTracker,
    SearchAction,
    SearchBehaviour,
    TargetState,
    bearing,
    consistency,
    forward_speed,
    steer,
    visual_twist,
)
from hal.types import UInt8Image

CFG = PolicyConfig()


def load_tum(shared_data: Path) -> tuple[list[float], list[UInt8Image]]:
    """The 17 frames (RGB) and their capture times (the file names)."""
    files = sorted((shared_data / "tum-fr3-long-office").glob("*.png"))
    assert len(files) == 17
    return [float(f.stem) for f in files], [read_rgb(f) for f in files]


@pytest.fixture(scope="module")
def tum_scores(shared_data: Path) -> tuple[list[float], list[list[MatchResult]]]:
    """times, and results[query][target] for every pair of the 17 frames."""
    times, images = load_tum(shared_data)
    matcher = FeatureMatcher()
    feats = [matcher.describe(i) for i in images]
    return times, [[matcher.match(q, t) for t in feats] for q in feats]


def play(
    tum_scores: tuple[list[float], list[list[MatchResult]]],
    order: list[int],
    target: int,
    cfg: PolicyConfig = CFG,
) -> list[tuple[int, str]]:
    """(frame, event) for each event while ``order`` is played against ``target`` at real time gaps."""
    times, results = tum_scores
    tracker = ScoreTracker(cfg)
    events = []
    t0 = times[order[0]]
    for frame in order:
        decision = tracker.update(abs(times[frame] - t0), results[frame][target].m_s, room=0)
        if decision.event:
            events.append((frame, decision.event))
    return events


def without(frames: range, target: int) -> list[int]:
    return [f for f in frames if f != target]


def test_tum_through_the_target_identified_then_reached(
    tum_scores: tuple[list[float], list[list[MatchResult]]],
) -> None:
    events = play(tum_scores, without(range(17), 8), 8)
    assert [e for _, e in events] == ["identified", "reached"]
    (identified, _), (reached, _) = events
    assert identified < 8 < reached <= 8 + 3
    assert events == [(7, "identified"), (10, "reached")]  # as measured (m_s 0.149 at 7, 0.086 at 9)


def test_tum_through_the_target_reversed(tum_scores: tuple[list[float], list[list[MatchResult]]]) -> None:
    events = play(tum_scores, without(range(16, -1, -1), 8), 8)
    assert [e for _, e in events] == ["identified", "reached"]
    (identified, _), (reached, _) = events
    assert identified > 8 > reached >= 8 - 3


def test_tum_moving_away_is_identified_at_once_then_reached(
    tum_scores: tuple[list[float], list[list[MatchResult]]],
) -> None:
    events = play(tum_scores, list(range(1, 17)), 0)
    assert events[0] == (1, "identified")
    assert [e for _, e in events] == ["identified", "reached"]
    assert events[1][0] <= 6  # once m_s has fallen below C_o / (l + 1) = 0.1 (frames 4, 5)


def test_tum_moving_away_without_reaching_is_lost(
    tum_scores: tuple[list[float], list[list[MatchResult]]],
) -> None:
    never_reached = replace(CFG, c_o=1e-6)
    events = play(tum_scores, list(range(1, 17)), 0, never_reached)
    assert [e for _, e in events] == ["identified", "lost"]
    # last above m_s0 at frame 3 (m_s 0.126): lost at the first frame lost_timeout_s (5 s) later
    assert events[1] == (8, "lost")


@pytest.mark.parametrize(("order", "target"), [(list(range(16)), 16), (list(range(16, 0, -1)), 0)])
def test_tum_approaching_is_identified_and_not_reached(
    tum_scores: tuple[list[float], list[list[MatchResult]]], order: list[int], target: int
) -> None:
    events = play(tum_scores, order, target)
    assert [e for _, e in events] == ["identified"]
    assert abs(events[0][0] - target) <= 3


def test_tum_goal_rule_stops_at_the_goal_view(
    tum_scores: tuple[list[float], list[list[MatchResult]]],
) -> None:
    times, results = tum_scores
    rule = GoalRule(CFG)
    stops = [f for f in range(16, -1, -1) if rule.update(times[16] - times[f], results[f][0]).at_goal]
    assert stops == [0]  # frames 2, 1, 0 meet every condition; the third in a row is the goal view
    rule.reset()
    assert not any(rule.update(times[f], results[f][16]).at_goal for f in range(16))


# ---------------------------------------------------------------------------------- synthetic series


def run(
    scores: list[float], rooms: list[int] | None = None, cfg: PolicyConfig = CFG, dt: float = 0.1
) -> list[str]:
    tracker = ScoreTracker(cfg)
    rooms = rooms or [0] * len(scores)
    return [
        tracker.update(k * dt, m, room=r).event for k, (m, r) in enumerate(zip(scores, rooms, strict=True))
    ]


def test_identified_only_strictly_above_m_s0() -> None:
    assert run([CFG.m_s0] * 5) == [""] * 5
    assert run([0.0, CFG.m_s0 + 1e-6])[-1] == "identified"


def test_gradient_is_the_least_squares_slope_times_eta() -> None:
    cfg = replace(CFG, eta=2.0, gradient_window_s=1.0)
    tracker = ScoreTracker(cfg)
    first = tracker.update(0.0, 0.5, room=0)
    assert math.isnan(first.v)
    for k in range(1, 30):
        d = tracker.update(k * 0.1, 0.5 + 0.02 * k + (0.01 if k % 2 else -0.01), room=0)
    assert d.v == pytest.approx(2.0 * 0.2, rel=0.1)  # slope 0.2 /s, noise averaged out


def test_reached_needs_a_falling_score_and_the_product_below_c_o() -> None:
    crisp = replace(CFG, gradient_window_s=0.15)  # v from the last two predictions only
    rise_fall = [0.02, 0.1, 0.2, 0.3, 0.3, 0.2, 0.12, 0.08, 0.05, 0.03]
    events = run(rise_fall, cfg=crisp)
    assert events.index("identified") == 1
    # falling from index 5; m_s * C_t < 1.1 needs m_s < 0.1 (C_t = 11 in one room): index 7, confirmed at 8
    assert events.index("reached") == 8
    low_and_flat = [0.2, 0.08, 0.08, 0.08, 0.08, 0.08]  # below C_o / (l+1) but no longer falling
    assert "reached" not in run(low_and_flat, cfg=crisp)
    # the default 1.5 s window smooths v: the same fall is confirmed one prediction later
    assert run(rise_fall).index("reached") == 9


def test_a_room_change_makes_reached_fire_earlier() -> None:
    crisp = replace(CFG, gradient_window_s=0.15)
    scores = [0.1, 0.2, 0.3, 0.4, 0.4, 0.35, 0.3, 0.25, 0.2, 0.15, 0.1, 0.07, 0.05, 0.03]
    rooms = [0] * 6 + [1] * 8  # RoomNet sees the next room while m_s falls: C_t drops
    same_room = run(scores, [0] * 14, crisp)
    crossing = run(scores, rooms, crisp)
    assert crossing.index("reached") < same_room.index("reached")
    # C_t from the caller (RoomNet's own) gives the same decisions as rooms do
    tracker = ScoreTracker(crisp)
    history: list[int] = []
    given = []
    for k, (m, r) in enumerate(zip(scores, rooms, strict=True)):
        history.insert(0, r)
        window = history[: CFG.l + 1]
        given.append(tracker.update(k * 0.1, m, c_t=consistency(window) * (CFG.l + 1) / len(window)).event)
    assert given == crossing


def test_consistency_is_the_papers_formula() -> None:
    assert consistency([2, 2, 2]) == 3.0
    assert consistency([1, 0, 2]) == pytest.approx(1 + 2 * math.exp(-1))
    assert consistency([]) == 0.0


def test_reached_stays_until_reset_and_errors() -> None:
    tracker = ScoreTracker(CFG)
    for k, m in enumerate([0.3, 0.2, 0.05, 0.02, 0.01, 0.4]):
        d = tracker.update(k * 0.1, m, room=0)
    assert d.state is TargetState.REACHED and tracker.reached_at is not None
    tracker.reset()
    assert tracker.update(1.0, 0.01, room=0).state is TargetState.UNSEEN
    with pytest.raises(ValueError, match="backwards"):
        tracker.update(1.0, 0.2, room=0)
    with pytest.raises(ValueError, match="exactly one"):
        tracker.update(2.0, 0.2)
    with pytest.raises(ValueError, match="exactly one"):
        tracker.update(2.0, 0.2, room=0, c_t=3.0)
    with pytest.raises(ValueError, match="finite"):
        tracker.update(2.0, math.nan, room=0)


def test_lost_then_identified_again() -> None:
    cfg = replace(CFG, lost_timeout_s=0.5, c_o=1e-6)
    events = run([0.2, 0.2, 0.01, 0.01, 0.01, 0.01, 0.01, 0.01, 0.2], cfg=cfg)
    # last above m_s0 at t = 0.1 s: lost at t = 0.6 s, then found again
    assert events == ["identified", "", "", "", "", "", "lost", "", "identified"]


# ---------------------------------------------------------------------------------- steering, speed


def match(m_s: float = 0.3, target_x: float = 0.0, scale: float = 1.0) -> MatchResult:
    return MatchResult(m_s, int(m_s * 500), 500, np.zeros(0), target_x, scale, np.eye(3))


def test_steer_turns_toward_the_target_view() -> None:
    assert steer(match(target_x=0.3), CFG) < 0  # target right of the axis: clockwise
    assert steer(match(target_x=-0.3), CFG) > 0
    assert steer(match(target_x=0.0), CFG) == 0.0
    # at the image edge a high gain saturates at the turn limit
    assert steer(match(target_x=1.0), replace(CFG, heading_gain=3.0)) == -CFG.max_turn_rad_s
    assert steer(match(target_x=math.nan), CFG) == 0.0
    # at the image edge the bearing is half the field of view
    assert bearing(match(target_x=1.0), CFG) == pytest.approx(math.radians(CFG.camera_hfov_deg / 2))


def test_speed_slows_as_the_score_falls() -> None:
    speeds = [forward_speed(m, 0.0, 0.0, CFG) for m in (0.05, 0.1, 0.2, 0.3, 0.6)]
    assert speeds[0] == CFG.min_speed_m_s and speeds[-1] == CFG.max_speed_m_s
    assert speeds == sorted(speeds)
    assert forward_speed(0.3, -0.2, 0.0, CFG) == pytest.approx(0.8 * CFG.max_speed_m_s)  # falling: 1 + v
    assert forward_speed(0.3, -5.0, 0.0, CFG) == CFG.fall_speed_floor * CFG.max_speed_m_s
    assert forward_speed(0.3, 0.0, math.radians(60), CFG) == pytest.approx(0.5 * CFG.max_speed_m_s)


def test_visual_twist_only_while_identified() -> None:
    tracker = ScoreTracker(CFG)
    unseen = tracker.update(0.0, 0.01, room=0)
    assert visual_twist(match(0.01), unseen, CFG).linear == 0.0
    seen = tracker.update(0.1, 0.3, room=0)
    twist = visual_twist(match(0.3, target_x=-0.1), seen, CFG)
    assert twist.linear > 0 and twist.angular > 0


# ---------------------------------------------------------------------------------- search, goal


def test_search_waits_then_turns_then_asks_for_init_rotate() -> None:
    search = SearchBehaviour(CFG)
    search.reset(0.0)
    assert search.update(1.0, identified=False).action is SearchAction.WAIT
    turning = search.update(CFG.identify_timeout_s, identified=False, last_bearing=0.3)
    assert turning.action is SearchAction.TURN and turning.twist.angular < 0  # last seen right: turn right
    full_turn = 2 * math.pi * CFG.search_turns / CFG.search_turn_rad_s
    assert (
        search.update(CFG.identify_timeout_s + full_turn - 0.1, identified=False).action is SearchAction.TURN
    )
    done = search.update(CFG.identify_timeout_s + full_turn, identified=False)
    assert done.action is SearchAction.INIT_ROTATE and done.turned_rad >= 2 * math.pi
    search.reset(100.0)
    assert search.update(100.5, identified=False).action is SearchAction.WAIT


def test_search_stops_turning_when_identified() -> None:
    search = SearchBehaviour(CFG)
    search.reset(0.0)
    assert search.update(CFG.identify_timeout_s + 1, identified=False).twist.angular > 0  # unknown side: left
    assert search.update(CFG.identify_timeout_s + 2, identified=True).action is SearchAction.TRACK
    assert search.update(CFG.identify_timeout_s + 3, identified=False).action is SearchAction.WAIT


def test_goal_rule_conditions() -> None:
    rule = GoalRule(CFG)
    assert rule.update(0.0, match(0.1)).why_not.startswith("m_s")
    assert "farther" in rule.update(0.1, match(0.5, scale=0.8)).why_not
    assert "bearing" in rule.update(0.2, match(0.5, target_x=0.5)).why_not
    decisions = [rule.update(0.3 + 0.1 * k, match(0.5, scale=1.02)) for k in range(3)]
    assert [d.at_goal for d in decisions] == [False, False, True]
    assert not rule.update(1.0, match(0.5, scale=math.nan)).at_goal  # unknown scale never stops


def test_reach_min_peak_keeps_a_far_off_transit_from_being_reached_early() -> None:
    """Identified from across a room (low m_s all along): a falling score is not 'passed it'."""
    from app.config import PolicyConfig
    from app.policy import ScoreTracker, TargetState

    far = [0.03, 0.04, 0.035, 0.03, 0.025, 0.02, 0.022, 0.021]
    for peak, expect in ((0.0, TargetState.REACHED), (0.15, TargetState.IDENTIFIED)):
        tracker = ScoreTracker(PolicyConfig(m_s0=0.02, reach_min_peak=peak))
        for i, m_s in enumerate(far):
            tracker.update(0.5 * i, m_s, room=0)
        assert tracker.state is expect
