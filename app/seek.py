"""Seeking the next transit when it is not in view: drive to each doorway candidate and look.

The paper's robot identifies the transit image and then moves toward it; from where a robot
usually stands (across the room, off the line of approach the mapping drive took) the transit
set scores too little to be identified. ``ExitSearch`` closes that gap: the scanner proposes the
room's openings (app.openings), the robot drives to the nearest one's approach point, faces it
and looks for ``look_s``; matching decides. Identified anywhere on the way -> the visual policy
takes over; not identified at an opening -> it is crossed off and the next is tried; none left
-> the caller's search (turn to scan, then init_rotate).

Pure logic: ``update(now, pose, memory)`` returns where to go, the control loop turns that into a
twist (``drive_to`` / ``turn_to``) and sends it through obstacle avoidance and the interlock.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable
from dataclasses import dataclass

from app.odometry import OdomPose, wrap
from app.openings import Opening, OpeningMemory
from hal.types import Twist

__all__ = [
    "DoorPass",
    "ExitCommand",
    "ExitSearch",
    "SeekConfig",
    "SeekPhase",
    "drive_to",
    "free_approach_m",
    "opening_for_bearing",
    "turn_to",
]


@dataclass(frozen=True, slots=True)
class SeekConfig:
    speed_m_s: float = 0.35  # cruise speed toward an approach point
    turn_rad_s: float = 0.6  # turn rate limit while facing or heading
    heading_gain: float = 1.5  # w = gain * heading error (1/s)
    turn_in_place_rad: float = 0.7  # heading errors beyond this turn in place first
    arrive_m: float = 0.3  # at the approach point within this
    face_tol_rad: float = 0.12  # facing the opening within this
    look_s: float = 1.5  # hold still and match this long at each opening
    go_timeout_s: float = 30.0  # an approach point not come closer to in this long is crossed off
    go_progress_m: float = 0.25  # ... "closer": by this much more than its nearest yet
    pass_speed_m_s: float = 0.3  # speed along the doorway's axis while passing through it
    carrot_m: float = 1.2  # passing: steer for the point this far ahead on the doorway's axis
    line_up_m: float = 0.1  # enter a doorway only this close to its axis ...
    line_up_rad: float = 0.06  # ... and heading along it within this
    passed_m: float = 1.0  # passed when this far beyond the doorway (the next room)
    far_m: float = 0.5  # passing: farther than this before the approach point, go to that point first
    bearing_tol_deg: float = 12.0  # an opening is the identified transit's when the view's bearing
    #                                falls within the opening's angular width plus this


class SeekPhase(enum.Enum):
    GO = "go"  # driving to the opening's approach point
    FACE = "face"  # turning to look through it
    LOOK = "look"  # standing, matching


@dataclass(frozen=True, slots=True)
class ExitCommand:
    phase: SeekPhase
    opening: Opening
    twist: Twist  # before obstacle avoidance
    goal: tuple[float, float] | None = None  # GO: the approach point driven to (odometry frame)


def turn_to(pose: OdomPose, yaw: float, cfg: SeekConfig) -> Twist:
    err = wrap(yaw - pose.yaw)
    return Twist(0.0, max(-cfg.turn_rad_s, min(cfg.turn_rad_s, cfg.heading_gain * err)))


def drive_to(pose: OdomPose, x: float, y: float, cfg: SeekConfig, *, speed: float | None = None) -> Twist:
    """Head for (x, y): turn in place while far off heading, then drive and steer; slow on arrival."""
    dx, dy = x - pose.x, y - pose.y
    dist = math.hypot(dx, dy)
    err = wrap(math.atan2(dy, dx) - pose.yaw)
    w = max(-cfg.turn_rad_s, min(cfg.turn_rad_s, cfg.heading_gain * err))
    if abs(err) > cfg.turn_in_place_rad:
        return Twist(0.0, w)
    top = cfg.speed_m_s if speed is None else speed
    v = min(top, 0.8 * dist + 0.05) * max(0.0, math.cos(err))
    return Twist(v, w)


class ExitSearch:
    """Visit doorway candidates one after another until the target transit is identified."""

    def __init__(self, cfg: SeekConfig | None = None) -> None:
        self.cfg = cfg or SeekConfig()
        self._current: int | None = None
        self._phase = SeekPhase.GO
        self._since = 0.0
        self._nearest = math.inf  # GO: the nearest the robot has come to the approach point
        self.visited: list[int] = []

    def reset(self) -> None:
        """Identified (or a new target): the next search starts from the nearest candidate."""
        self._current = None

    def update(
        self, now: float, pose: OdomPose, memory: OpeningMemory,
        approach: Callable[[Opening], float] | None = None,
    ) -> ExitCommand | None:
        """``approach(opening)``: how far in front of it to stand and look (default the memory's
        ``approach_m``; the caller's choice where that place is taken, see ``free_approach_m``)."""
        cfg = self.cfg
        opening = memory.get(self._current) if self._current is not None else None
        if opening is None or opening.rejected:
            candidates = memory.candidates(pose)
            if not candidates:
                self._current = None
                return None
            opening = candidates[0]
            self._current = opening.id
            self._phase = SeekPhase.GO
            self._since, self._nearest = now, math.inf
        ax, ay = opening.approach_point(memory.cfg.approach_m if approach is None else approach(opening))
        if self._phase is SeekPhase.GO:
            away = math.hypot(ax - pose.x, ay - pose.y)
            if away < self._nearest - cfg.go_progress_m:
                # Timed from the last progress, not from the start: a fixed 30 s crossed off
                # warehouse-8's archive doorway 1.8 m short of its approach point, after a 10 m
                # drive round storage's racks (obstacles episode 2, lost at 600 s).
                self._since, self._nearest = now, away
            if away <= cfg.arrive_m:
                self._phase, self._since = SeekPhase.FACE, now
            elif now - self._since > cfg.go_timeout_s:
                return self._cross_off(now, pose, memory, opening, approach)
            else:
                return ExitCommand(SeekPhase.GO, opening, drive_to(pose, ax, ay, cfg), (ax, ay))
        if self._phase is SeekPhase.FACE:
            if abs(wrap(opening.facing_yaw - pose.yaw)) <= cfg.face_tol_rad or now - self._since > 10.0:
                self._phase, self._since = SeekPhase.LOOK, now
            else:
                return ExitCommand(SeekPhase.FACE, opening, turn_to(pose, opening.facing_yaw, cfg))
        if now - self._since >= cfg.look_s:
            return self._cross_off(now, pose, memory, opening, approach)
        return ExitCommand(SeekPhase.LOOK, opening, Twist(0.0, 0.0))

    def _cross_off(
        self, now: float, pose: OdomPose, memory: OpeningMemory, opening: Opening,
        approach: Callable[[Opening], float] | None,
    ) -> ExitCommand | None:
        memory.reject(opening.id)
        self.visited.append(opening.id)
        self._current = None
        return self.update(now, pose, memory, approach)


def free_approach_m(o: Opening, free: Callable[[float, float, float], bool], far_m: float, near_m: float,
                    step_m: float = 0.1) -> float:
    """The farthest distance in front of opening ``o``, from ``far_m`` down to ``near_m``, where
    the robot may stand facing through it (``free(x, y, yaw)``: footprint and field clear); ``far_m``
    where none is. (Warehouse-4's box in storage stands 1.5-2.4 m in front of the dock doorway, on
    its axis: the approach point 1.5 m out lay against it, and in obstacles seed 1 episode 9 the
    robot pushed at it for 40 s and crossed the real exit off unseen.)"""
    yaw = o.facing_yaw
    d = far_m
    while d >= near_m - 1e-9:
        x, y = o.approach_point(d)
        if free(x, y, yaw):
            return d
        d -= step_m
    return far_m


def opening_for_bearing(
    pose: OdomPose, memory: OpeningMemory, view_bearing_left: float, cfg: SeekConfig
) -> Opening | None:
    """The opening the identified transit view lies in (bearing left-positive, robot frame)."""
    best: tuple[float, Opening] | None = None
    for o in memory.openings:
        if o.sightings < memory.cfg.min_sightings or o.excluded:
            continue
        rx, ry = pose.to_robot(o.x, o.y)
        dist = math.hypot(rx, ry)
        if dist < 0.3 or rx <= 0:
            continue
        off = abs(wrap(math.atan2(ry, rx) - view_bearing_left))
        if off <= math.atan2(0.5 * o.width, dist) + math.radians(cfg.bearing_tol_deg) and (
            best is None or off < best[0]
        ):
            best = (off, o)
    return best[1] if best else None


class DoorPass:
    """Drive through one opening along its axis: line up on the axis, face through, go.

    The scanner's protective field is ~0.8 m wide and doorways 1.2-1.6 m: the robot enters only
    lined up (within ``line_up_m`` of the axis, heading within ``line_up_rad``), or a jamb would
    enter the field and stop the drives in the doorway.
    """

    def __init__(self, opening: Opening, approach_m: float, cfg: SeekConfig) -> None:
        self.opening = opening
        self.approach_m = approach_m
        self.cfg = cfg
        self.entering = False
        self.along = -math.inf  # the robot's signed distance past the doorway (m), last update
        # far from the doorway: its approach point, for the caller to reach by way of its local
        # plan round what lies between (None: near, the twist lines up on the axis itself)
        self.heading_for: tuple[float, float] | None = None

    def update(self, pose: OdomPose, opening: Opening | None = None) -> tuple[Twist, bool]:
        """(twist, passed) for this cycle; ``opening`` is the same one, refined by later scans."""
        if opening is not None and not self.entering:
            self.opening = opening  # the geometry is frozen once the robot is in the doorway
        o, cfg = self.opening, self.cfg
        rx, ry = pose.x - o.x, pose.y - o.y
        along = rx * o.nx + ry * o.ny  # < 0 on the room side
        lateral = -rx * o.ny + ry * o.nx
        self.along = along
        if along >= cfg.passed_m:
            return Twist(0.0, 0.0), True
        heading_err = wrap(o.facing_yaw - pose.yaw)
        self.heading_for = None
        if not self.entering and along < -(self.approach_m + cfg.far_m):
            # Identified from across the room: the axis far out may run through a box (warehouse-8
            # obstacles episode 6 identified the storage-yard transit 6.6 m out, and the point on
            # the axis it pursued lay in obs-storage; it stood facing the box until RoomNet read
            # archive). Far out, go to the approach point; the caller plans the way round.
            ax, ay = o.approach_point(self.approach_m)
            self.heading_for = (ax, ay)
            return drive_to(pose, ax, ay, cfg), False
        if not self.entering:
            if abs(lateral) > cfg.line_up_m:
                # pursue a point on the axis a little ahead (the offset closes as the robot goes);
                # too close to the doorway for that: back to the approach point first
                depth = along + 0.6 if along + 0.6 <= -1.0 else -self.approach_m
                return drive_to(pose, o.x + depth * o.nx, o.y + depth * o.ny, cfg, speed=0.2), False
            if abs(heading_err) > cfg.line_up_rad:
                return turn_to(pose, o.facing_yaw, cfg), False
            self.entering = True
        if abs(lateral) > 2.5 * cfg.line_up_m and along < -0.8 * self.approach_m:
            # pushed off the axis (avoidance, a person) well before the doorway: line up again;
            # in the doorway there is no room to, and avoidance keeps the frame clear
            self.entering = False
        s = along + cfg.carrot_m
        return drive_to(pose, o.x + s * o.nx, o.y + s * o.ny, cfg, speed=cfg.pass_speed_m_s), False
