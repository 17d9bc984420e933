"""The local navigation policy: the paper's identified / reached rules, steering, speed, search, goal.

Pure logic: every object takes the time as an argument and keeps only a short history, so a test
replays a sequence with no clock and no threads. The policy does not run RoomNet or the matcher:
it is given m_s (``app.matching``) and either RoomNet's room prediction r or its C_t.

The rules (docs/navigation.md has them with the paper's symbols):

* identified: m_s > m_s0;
* v = eta * d(m_s)/dt, the least-squares slope of m_s over the last ``gradient_window_s``
  (at least the last two predictions);
* C_t = sum_{i=0..l} exp(-|r - r_{t-i}|) over the last l + 1 room predictions;
* reached: after identified, v < 0 and m_s * C_t < C_o on ``reached_confirm`` consecutive
  predictions;
* lost: identified, then m_s <= m_s0 for ``lost_timeout_s`` without being reached.
"""

from __future__ import annotations

import enum
import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from app.config import PolicyConfig
from app.matching import MatchResult
from hal.types import Twist

__all__ = [
    "GoalDecision",
    "GoalRule",
    "ScoreDecision",
    "ScoreTracker",
    "SearchAction",
    "SearchBehaviour",
    "SearchCommand",
    "TargetState",
    "bearing",
    "consistency",
    "forward_speed",
    "steer",
    "visual_twist",
]


# ----------------------------------------------------------------------------- identified / reached


class TargetState(enum.Enum):
    """Where the robot stands with the current target (a transit image set)."""

    UNSEEN = "unseen"  # not identified yet
    IDENTIFIED = "identified"  # m_s > m_s0 was seen: steering toward it
    REACHED = "reached"  # the paper's reached rule fired: the navigator takes the next target
    LOST = "lost"  # identified, then below m_s0 for lost_timeout_s: search


@dataclass(frozen=True, slots=True)
class ScoreDecision:
    """The tracker's view after one prediction. ``event`` names a state change at this update."""

    t: float
    m_s: float
    v: float  # eta * d(m_s)/dt, NaN until two predictions exist
    c_t: float
    product: float  # m_s * C_t, compared with C_o
    state: TargetState
    event: str  # "" | "identified" | "reached" | "lost"

    @property
    def identified(self) -> bool:
        """True while the target is in view (identified and not yet reached or lost)."""
        return self.state is TargetState.IDENTIFIED


def consistency(rooms_newest_first: list[int]) -> float:
    """C_t = sum_{i=0..l} exp(-|r - r_{t-i}|) for predictions r_t, r_{t-1}, ... (r = r_t)."""
    if not rooms_newest_first:
        return 0.0
    r = rooms_newest_first[0]
    return float(sum(math.exp(-abs(r - ri)) for ri in rooms_newest_first))


class ScoreTracker:
    """m_s history for one target and the identified / reached / lost decisions."""

    def __init__(self, cfg: PolicyConfig | None = None) -> None:
        self.cfg = cfg or PolicyConfig()
        self._times: deque[float] = deque()
        self._scores: deque[float] = deque()
        self._rooms: deque[int] = deque(maxlen=self.cfg.l + 1)  # r_t .. r_{t-l}
        self.state = TargetState.UNSEEN
        self._confirm = 0
        self._last_above: float | None = None
        self._peak = 0.0
        self.identified_at: float | None = None
        self.reached_at: float | None = None

    def reset(self) -> None:
        """A new target: forget the score history (room predictions stay: the robot did not move)."""
        self._times.clear()
        self._scores.clear()
        self.state = TargetState.UNSEEN
        self._confirm = 0
        self._last_above = None
        self._peak = 0.0
        self.identified_at = None
        self.reached_at = None

    def update(
        self, now: float, m_s: float, *, room: int | None = None, c_t: float | None = None
    ) -> ScoreDecision:
        """Add one prediction at time ``now``: its m_s and RoomNet's room ``room`` (C_t is computed
        here over the last l + 1) or RoomNet's own ``c_t``; exactly one of the two."""
        if (room is None) == (c_t is None):
            raise ValueError("give exactly one of room (RoomNet's prediction r) or c_t")
        if not (math.isfinite(now) and math.isfinite(m_s)):
            raise ValueError(f"now = {now!r} and m_s = {m_s!r} must be finite")
        if self._times and now <= self._times[-1]:
            raise ValueError(f"time went backwards or stood still: {now!r} after {self._times[-1]!r}")
        if room is not None:
            self._rooms.appendleft(int(room))
            # Fewer than l + 1 predictions yet: scale to l + 1 terms, so that a short history
            # does not read as an inconsistent one (which would make "reached" fire at once).
            c_t = consistency(list(self._rooms)) * (self.cfg.l + 1) / len(self._rooms)
        assert c_t is not None
        self._push(now, m_s)
        v = self.cfg.eta * self._slope()  # paper: v = eta * grad(m_s)
        product = m_s * c_t  # paper: m_s times RoomNet's C_t, compared with C_o
        event = self._decide(now, m_s, v, product)
        return ScoreDecision(now, m_s, v, c_t, product, self.state, event)

    def _push(self, now: float, m_s: float) -> None:
        self._times.append(now)
        self._scores.append(m_s)
        # Keep the gradient window, and always the last two predictions (a sparse stream has a slope).
        while len(self._times) > 2 and now - self._times[0] > self.cfg.gradient_window_s:
            self._times.popleft()
            self._scores.popleft()

    def _slope(self) -> float:
        """d(m_s)/dt: least-squares slope over the window, NaN with one prediction."""
        if len(self._times) < 2:
            return math.nan
        t = np.fromiter(self._times, dtype=np.float64)
        s = np.fromiter(self._scores, dtype=np.float64)
        dt = t - t.mean()
        return float(np.dot(dt, s - s.mean()) / np.dot(dt, dt))

    def _decide(self, now: float, m_s: float, v: float, product: float) -> str:
        cfg = self.cfg
        above = m_s > cfg.m_s0  # paper: identified when m_s > m_s0
        if above:
            self._last_above = now
        if self.state in (TargetState.UNSEEN, TargetState.LOST):
            if above:
                self.state = TargetState.IDENTIFIED
                self.identified_at = now
                self._confirm = 0
                return "identified"
            return ""
        if self.state is not TargetState.IDENTIFIED:
            return ""  # reached stays reached until the navigator resets for the next target
        self._peak = max(self._peak, m_s)
        # paper: reached when v turns negative and m_s * C_t drops below C_o. A transit first
        # identified from across a room scores low all along; reach_min_peak asks that the robot
        # came close to it (the score peaked) before a falling score can mean "passed it".
        if v < 0 and product < cfg.c_o and self._peak >= cfg.reach_min_peak:
            self._confirm += 1
        else:
            self._confirm = 0
        if self._confirm >= cfg.reached_confirm:
            self.state = TargetState.REACHED
            self.reached_at = now
            return "reached"
        if self._last_above is not None and now - self._last_above >= cfg.lost_timeout_s:
            self.state = TargetState.LOST
            return "lost"
        return ""


# ---------------------------------------------------------------------------------- steering, speed


def bearing(match: MatchResult, cfg: PolicyConfig) -> float:
    """Angle (rad) from the camera axis to the reference view's centre, right positive; NaN if unknown."""
    if not math.isfinite(match.target_x):
        return math.nan
    half_fov = math.radians(cfg.camera_hfov_deg) / 2
    return math.atan(match.target_x * math.tan(half_fov))  # pinhole: x_norm * tan(hfov/2) = tan(angle)


def steer(match: MatchResult, cfg: PolicyConfig) -> float:
    """Turn rate (rad/s, counter-clockwise positive) that brings the reference view ahead; 0 if unknown."""
    b = bearing(match, cfg)
    if not math.isfinite(b):
        return 0.0
    w = -cfg.heading_gain * b  # target to the right (b > 0) -> turn clockwise (w < 0)
    return float(np.clip(w, -cfg.max_turn_rad_s, cfg.max_turn_rad_s))


def forward_speed(m_s: float, v: float, bearing_rad: float, cfg: PolicyConfig) -> float:
    """Forward m/s: min_speed at m_s0 rising to max_speed at m_s_full, slower while m_s falls
    (scaled by max(fall_speed_floor, 1 + v)) and while the target is off to the side (cos bearing)."""
    frac = float(np.clip((m_s - cfg.m_s0) / (cfg.m_s_full - cfg.m_s0), 0.0, 1.0))
    speed = cfg.min_speed_m_s + (cfg.max_speed_m_s - cfg.min_speed_m_s) * frac
    if math.isfinite(v) and v < 0:
        speed *= max(cfg.fall_speed_floor, 1.0 + v)
    if math.isfinite(bearing_rad):
        speed *= max(0.0, math.cos(bearing_rad))
    return speed


def visual_twist(match: MatchResult, decision: ScoreDecision, cfg: PolicyConfig) -> Twist:
    """The twist toward the target view while it is identified; zero otherwise."""
    if not decision.identified or not match.matched:
        return Twist(0.0, 0.0)
    b = bearing(match, cfg)
    return Twist(forward_speed(match.m_s, decision.v, b, cfg), steer(match, cfg))


# ------------------------------------------------------------------------------------------ search


class SearchAction(enum.Enum):
    TRACK = "track"  # the target is identified: follow the visual twist
    WAIT = "wait"  # not identified yet, within identify_timeout_s: hold still and keep matching
    TURN = "turn"  # turn in place to scan for the target
    INIT_ROTATE = "init_rotate"  # a full scan found nothing: re-run init_rotate (RoomNet, replan)


@dataclass(frozen=True, slots=True)
class SearchCommand:
    action: SearchAction
    twist: Twist
    turned_rad: float = 0.0  # how far the current scan has turned


class SearchBehaviour:
    """Turn to scan when the target is not identified in time, then ask for init_rotate.

    The turn goes toward the side the target was last seen on (``last_bearing``), else left.
    """

    def __init__(self, cfg: PolicyConfig | None = None) -> None:
        self.cfg = cfg or PolicyConfig()
        self._since: float | None = None  # not identified since
        self._turn_start: float | None = None
        self._direction = 1.0

    def reset(self, now: float) -> None:
        """A new target (or init_rotate done): the identify timer starts now."""
        self._since = now
        self._turn_start = None

    def update(self, now: float, identified: bool, last_bearing: float | None = None) -> SearchCommand:
        cfg = self.cfg
        if self._since is None:
            self._since = now
        if identified:
            self._since = now
            self._turn_start = None
            return SearchCommand(SearchAction.TRACK, Twist(0.0, 0.0))
        if self._turn_start is None:
            if now - self._since < cfg.identify_timeout_s:
                return SearchCommand(SearchAction.WAIT, Twist(0.0, 0.0))
            self._turn_start = now
            right = last_bearing is not None and math.isfinite(last_bearing) and last_bearing > 0
            self._direction = -1.0 if right else 1.0
        turned = (now - self._turn_start) * cfg.search_turn_rad_s
        if turned >= 2 * math.pi * cfg.search_turns:
            return SearchCommand(SearchAction.INIT_ROTATE, Twist(0.0, 0.0), turned)
        return SearchCommand(SearchAction.TURN, Twist(0.0, self._direction * cfg.search_turn_rad_s), turned)


# -------------------------------------------------------------------------------------------- goal


@dataclass(frozen=True, slots=True)
class GoalDecision:
    at_goal: bool
    streak: int  # consecutive frames meeting every condition
    why_not: str  # the first condition not met, "" when met


class GoalRule:
    """Stop at the final goal view: m_s >= goal_m_s, keypoint scale ratio query/goal >= 1 - tol
    (the camera is as close to the scene as the goal picture's was), the goal view within
    goal_bearing_deg, all on goal_confirm consecutive frames."""

    def __init__(self, cfg: PolicyConfig | None = None) -> None:
        self.cfg = cfg or PolicyConfig()
        self._streak = 0
        self._last_t: float | None = None

    def reset(self) -> None:
        self._streak = 0
        self._last_t = None

    def update(self, now: float, match: MatchResult) -> GoalDecision:
        if self._last_t is not None and now <= self._last_t:
            raise ValueError(f"time went backwards or stood still: {now!r} after {self._last_t!r}")
        self._last_t = now
        why = self._unmet(match)
        self._streak = 0 if why else self._streak + 1
        return GoalDecision(self._streak >= self.cfg.goal_confirm, self._streak, why)

    def _unmet(self, match: MatchResult) -> str:
        cfg = self.cfg
        if match.m_s < cfg.goal_m_s:
            return f"m_s {match.m_s:.3f} < {cfg.goal_m_s}"
        if not match.scale_ratio >= 1.0 - cfg.goal_scale_tol:  # NaN fails too
            return f"scale ratio {match.scale_ratio:.2f} < {1.0 - cfg.goal_scale_tol:.2f}: still farther away"
        b = bearing(match, cfg)
        if not abs(b) <= math.radians(cfg.goal_bearing_deg):
            return f"bearing {math.degrees(b):.1f} deg > {cfg.goal_bearing_deg} deg"
        return ""
