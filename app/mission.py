"""The control loop, and a whole mission in the simulator.

One control cycle, the same on the robot and in the simulator (DESIGN.md, "Data flow"):

    camera frame -> perception (RoomNet: belief, C_t) --------------------------+
    frame features -> matching against the target (m_s) -> policy (identified,  |
        reached, search, goal rule) -> TargetReport -----------------------> navigator
    navigator command (rotate / seek / stop) -> visual twist -> avoidance (scan) -> interlock -> drives

``ControlLoop.tick(now)`` runs one cycle and returns what it did (``CycleReport``). The interlock
wraps the drives, so every command passes it. ``run_sim_mission`` drives a ``SimRig`` in
lock-step with the loop at ``control_period_s`` and reports the result.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np
import numpy.typing as npt

from app.avoidance import avoid, corridor_free, field_guard, field_sweep_radius, nudge_through, scan_points
from app.config import AvoidanceConfig, Config, FootprintConfig, PolicyConfig
from app.door_plan import DoorPath, DoorPlanConfig, Echoes, Passage, plan_through
from app.goal import Goal
from app.homing import GoalEstimate, GoalHoming, HomingConfig, relative_goal_pose
from app.local_plan import RADIUS_M as PLAN_RADIUS_M
from app.local_plan import carrot
from app.log import get_logger
from app.matching import FeatureMatcher, ImageFeatures, MatchResult
from app.navigator import Mode, NavCommand, Navigator, Observation, Target, TargetReport
from app.odometry import OdomPose, WheelOdometry, wrap
from app.openings import (
    Opening,
    OpeningMemory,
    across_centre,
    find_openings,
    in_passage,
    span_across,
    through,
)
from app.perception import Perception, RoomEstimate
from app.policy import GoalRule, ScoreTracker, SearchAction, SearchBehaviour, bearing, steer, visual_twist
from app.rear_memory import RearMemory, motion_clear
from app.safety import SafetyInterlock, SafetyState, turning_radius
from app.seek import (
    DoorPass,
    ExitCommand,
    ExitSearch,
    SeekConfig,
    drive_to,
    free_approach_m,
    opening_for_bearing,
    turn_to,
)
from app.topomap import TopoMap
from hal.diffdrive import DiffDrive
from hal.types import Camera, FloatArray, Frame, HalTimeout, Lidar, Scan, Twist

if TYPE_CHECKING:
    from hal.sim.geometry import Pose2D
    from hal.sim.rig import SimRig

log = get_logger(__name__)
# Stuck detection while seeking (cycles at the 10 Hz control rate).
STUCK_SPEED = 0.02  # m/s: slower than this counts as standing
STUCK_TURN = 0.05  # rad/s
CYCLE_S = 0.1  # the control period the cycle counts below are written for
STUCK_CYCLES = 30  # 3 s standing while the policy wants to move
STALL_M = 0.04  # moved less than this over STUCK_CYCLES (STUCK_SPEED for 3 s is 0.06 m) ...
STALL_RAD = 0.1  # ... and turned less than this (STUCK_TURN for 3 s is 0.15 rad): standing,
#                  however the commands dither
BACK_OFF_CYCLES = 15  # then 1.5 s of slow reversing ...
TURN_CYCLES = 20  # ... and 2 s turning toward the open heading, repeated while still stuck
VANTAGE_STUCK_CYCLES = STUCK_CYCLES + 2 * (BACK_OFF_CYCLES + TURN_CYCLES)  # a search vantage point is
#                      given up after two rounds of that recovery (10 s)
MAKE_ROOM_M = 0.3  # a turn in place the field refuses: back off at most this far to make room for it
DOORWAY_CLEAR_M = 1.0  # just through a doorway, a turn in place waits until the robot is this far in ...
DOORWAY_CLEAR_M_S = 0.15  # ... or clear of the jambs, driving on at this speed (_clear_of_doorway)
APPROACH_NEAR_M = 0.9  # an exit's approach point comes no nearer than this (transit sets start ~1.3 m out)
APPROACH_EVERY_S = 1.0  # ... and is looked at again this often while driven to
PLAN_EVERY_S = 0.5  # the local plan is renewed this often (9 ms on this machine's core) ...
PLAN_NEAR_M = 0.5  # ... and not used for the last this of the way (the point is in plain view)
GOAL_PLAN_M = 1.5  # homing uses the local plan only while its goal estimate is farther than this
RECOVERY_HORIZON_S = 1.0  # each cycle of a recovery move must keep clear for this long ahead
ENTRY_REJECT_M = 1.8  # openings this close to where the robot entered a room are the way it came
ENTRY_BEHIND_M = 0.5  # search vantage points must lie this far ahead of the entry doorway's plane
LOOK_BACK_M = 4.0  # facing the entry doorway from this close, the camera sees the room behind it ...
LOOK_BACK_RAD = math.radians(50.0)  # ... within half the D435's 69 deg colour field of view and 15 deg
FALSE_EXIT_M = 0.6  # openings this close to one passed without leaving the room are not exits
VANTAGES = 3  # search: full scans from this many more places before the search is exhausted
VANTAGE_STEP_M = 6.0  # ... each at most this far from the last (openings seen on the way are visited
#                       first; 3 m vantages never reached the far end of warehouse-8's 24 m aisle)
VANTAGE_FAR_M = 12.0  # ... or, where the way is free beyond that (a corridor), up to this far: the
#                     scanner finds a doorway in a 3 m corridor's side wall only from 5-7 m, and 6 m
#                     steps from the way already driven never left warehouse-8's aisle's east half
#                     (base seed 1 episode 0: the office doorway 8 m west of the start, never seen)
VANTAGE_NEW_M = 4.0  # ... used only where the 6 m ones all lie nearer than this to where it looked
VANTAGE_SLACK_S = 15.0  # ... and given up (look from where the robot stands) when not reached in this
#                        long plus the way at half the seek speed (30 s gave up a 6 m one under way)
VANTAGE_NARROW_M = 4.0  # ... and, where the room is narrower than this across the way there, on its
#                         middle line (warehouse-8's 3 m aisle: see _new_vantage)
BEEN_STEP_M = 0.5  # the way driven in a room is kept as points this far apart (vantage points keep
#                    away from it: the scanner looked from there too)
BEEN_MAX = 2000  # ... the latest this many of them
ARRIVED_CYCLES = 30  # 3 s of RoomNet in the plan's next room: the transit is reached
DOOR_REPLAN_S = 2.0  # a door plan in use is looked at this often (the far side comes into view) ...
DOOR_RETRY_S = 2.0  # ... and a failed one tried again after this
DOOR_MOVED_M = 0.05  # a turn or reverse of a door plan is under way: the robot moved this far since ...
DOOR_TURNED_RAD = 0.1  # ... the last look, or turned this far
PASS_TIMEOUT_S = 45.0  # a doorway not passed in this long is crossed off (it led nowhere)
BLOCKED_PASSES = 3  # this many passes abandoned on one edge in a mission: its doorway is blocked (route
#                    around it); counted over the mission, not the leg: in warehouse-4's obstacle
#                    episodes the leg's time-out (and the retry that plans the same edge again) came first
GOAL_ARRIVE_M = 0.1  # homing: drive to the fused goal estimate until this close, then turn to its yaw
GOAL_TURN_DRIFT_M = 0.15  # turning to the goal's heading, the robot may drift this much further off
GOAL_SETTLE_M = GOAL_ARRIVE_M + GOAL_TURN_DRIFT_M  # once there, homing stays within this (0.25 m)
# goal reached: a fresh estimate from the goal view puts it this close, where the robot settles
# (0.2 until 2026-12-24: on the warehouse-4 goal views rendered 0.2 m and +-8 deg off their poses
# it took 124 of 240 and 0.25 takes 200, at 0.4 m 3 of 238, at 0.6-1.3 m none of 620) ...
GOAL_POS_TOL_M = GOAL_SETTLE_M
GOAL_YAW_TOL_RAD = math.radians(8.0)  # ... and the heading this close
GOAL_YAW_AIM_RAD = math.radians(3.0)  # the turn to the goal's heading goes on, proportional, to this
GOAL_TURN_STALL_S = 3.0  # a turn to the goal's heading that gains under 0.1 rad in this long ...
#                          is made the other way round instead
GOAL_FRESH_S = 1.0  # ... made within this long
GOAL_M_S_AT = 0.25  # ... and the view scores at least this against the goal picture (~0.5 at it)
GOAL_APPROACH_M_S = 0.2  # goal in sight, no pose estimate yet: close in at this speed
# ... or, seen larger than in the goal picture, back off at most this far (1.5 m until 2026-12-24:
# warehouse-4 base episode 19 backed 1.1 m of the 2 m it stood ahead of its goal, then closed in on
# the view again into the doorway behind it; at 3 m it backed on until homing had an estimate)
GOAL_BACK_M = 3.0
# ... but seen this much larger, the goal lies metres behind: rather than reversing blind at 0.05 m/s,
# turn round and drive there forward, the scanner seeing the way, on a heading the scan sees now
# (warehouse-8 base seed 1 episode 7 saw storage's view 1.5 times too large 7.7 m from its goal,
# and 3 m blind back at 0.05 m/s touched a rack; floor seen free stops that, 0.2 m short)
GOAL_RETREAT_SCALE = 1.3
GOAL_RETREAT_M = 3.0  # ... at most this far
GOAL_RETREAT_MIN_M = 1.0  # ... and only where the way gains this much, straight back from the view
GOAL_RETREATS = 2  # ... at most this many times for a goal target
GOAL_STALE_S = 4.0  # at the estimate with no new estimate for this long: the estimate is refuted
GOAL_REFUTE_S = 8.0  # ... or there, facing its way, this long without the stop rule taking it
GOAL_REFUTE_AWAY_M = 0.3  # ... "there": within this of the estimate since arriving
DRIVE_FAULT_RESET_S = 1.0  # simulated missions: a drive fault is reset this long after it appears, and again
LOOP_GAP_S = 0.5  # no cycle for this long: past the drives' RPDO deadline (0.35 s), they stopped on their own


class DoorLook(NamedTuple):
    """The door plan in use: the opening planned for, its path (None where none was found), and
    when, where (x, y, yaw) and at which path index (step) it was planned or last kept (_door_kept)."""

    opening: int
    path: DoorPath | None
    at: float
    pose: tuple[float, float, float]
    step: int  # the path index then


@dataclass(frozen=True, slots=True)
class CycleReport:
    """What one control cycle saw and did (for the demo's progress lines and the trajectory plot)."""

    now: float
    state: str
    reason: str
    room: str
    m_s: float
    twist: Twist
    safety: str
    timings_ms: dict[str, float]
    activity: str = ""  # what the local policy is doing: tracking, exit search, homing, search turn
    target: str = ""  # what it looks for: "transit dock->storage" or "goal img-0015 in packing"


class ControlLoop:
    """Perception, matching, policy, navigator, avoidance and the interlock, one cycle per tick."""

    def __init__(
        self,
        cfg: Config,
        topomap: TopoMap,
        perception: Perception,
        camera: Camera,
        lidar: Lidar,
        drive: SafetyInterlock,
        kinematics: DiffDrive,
        *,
        lockstep: bool,
        yaw: Callable[[], float] | None = None,
        drive_fault_reset_s: float | None = None,
        perception_hook: Callable[[float], float] | None = None,
    ) -> None:
        self.cfg = cfg
        self.topomap = topomap
        self.perception = perception
        self.camera = camera
        self.lidar = lidar
        self.drive = drive
        self.kin = kinematics
        self.lockstep = lockstep
        self.odometry = WheelOdometry(kinematics)
        # init_rotate counts the turn on this heading (unwrapped): wheel odometry unless the caller
        # has a better source (an IMU)
        self._yaw = yaw
        self.openings = OpeningMemory()
        self.rear = RearMemory(cfg.safety.footprint)  # past echoes: the blind floor behind the robot
        self.exit_search = ExitSearch()
        self.homing = GoalHoming(HomingConfig())
        self._scanner_x = cfg.safety.footprint.scanner_x_m
        self._last_scan = -1
        self._exit: ExitCommand | None = None
        self._approach: dict[int, tuple[float, float]] = {}  # opening id -> (when, approach distance)
        self._passing: DoorPass | None = None  # the doorway the identified transit lies in
        self._passing_since = 0.0
        self._door: DoorLook | None = None  # the door plan in use, and its last look
        self.door_cfg = DoorPlanConfig()
        self._vantage: tuple[float, float] | None = None  # where to look from next (odometry frame)
        self._vantage_deadline = 0.0
        self._looked: list[tuple[float, float]] = []  # where full scans found nothing
        # where it drove in this room, every BEEN_STEP_M (the latest BEEN_MAX: 1 km)
        self._been: deque[tuple[float, float]] = deque(maxlen=BEEN_MAX)
        self._in_passage: bool | None = None  # the last scan shows a doorway-wide passage around the robot
        self._near: tuple[int, FloatArray] | None = None  # (scan number, its echoes within 2 m)
        self._in_next = 0  # consecutive estimates putting the robot in the edge's next room
        self._passed = False
        self._abandoned: dict[tuple[str, str], int] = {}  # doorway passes given up, per edge, this goal
        self._frame: Frame | None = None
        self._target_kind = ""
        self._target_src = ""
        self._target_edge: tuple[str, str] = ("", "")  # the edge the last target crossed
        self.matcher = FeatureMatcher(cfg.matching)
        self.navigator = Navigator(topomap, cfg.navigator)
        self.tracker = ScoreTracker(cfg.policy)
        self.search = SearchBehaviour(cfg.policy)
        self.goal_rule = GoalRule(cfg.policy)
        # Keypoints of map images are computed once, at load (the robot's CPU is the budget).
        self._features: dict[str, ImageFeatures] = {}
        self._target_id: int | None = None
        self._command: NavCommand | None = None
        self._twist = Twist()
        self._goal_features: ImageFeatures | None = None
        self._pending_features: ImageFeatures | None = None
        self._last_bearing: float | None = None
        self._pending: dict[str, Any] = {}
        self._stuck = 0  # consecutive seek cycles in which avoidance kept the robot standing
        self._stalled = False  # some of those cycles were standing by the wheels only (stalled())
        self._recent: deque[OdomPose] = deque(maxlen=STUCK_CYCLES)  # the odometry of the last cycles
        self._turn_refused = False  # the last cycle's turn in place would swing into a remembered echo
        self._room_backed = 0.0  # m backed off for turns the field refused, since one was let through
        self._turn_in_place = True  # the interlock's last word: nothing inside the turning radius
        self._goal_backed = 0.0  # m backed off toward the goal view (seen too large) for this target
        self._retreats = 0  # ... and retreats made from it (a vantage point behind)
        self._retreat = False  # the vantage point is a retreat from the goal view
        self._at_goal_est: float | None = None  # when the robot arrived at homing's goal estimate
        self._goal_turn: tuple[float, float, float] | None = None  # (since, yaw then, direction)
        self._settle_off = False  # the last turn to the goal's heading was cut: homing drives on again
        self._drive_cut = False  # the drive to the goal estimate, within the settle radius, was cut
        self._entry: tuple[float, float] | None = None
        self._entry_plane = (0.0, 0.0, 0.0)  # a point of the entry doorway's plane and the way in
        self._transit_reached = False  # the current transit target was reached (by any rule)
        # The opening the last reached transit was passed through, and the room it led out of; when
        # the navigator sends the robot out of that room again, it was no exit (a gap between
        # furniture called passed) and is kept out of the search and the door pass.
        self._last_pass: tuple[float, float, str] | None = None
        self._false_exits: list[tuple[float, float]] = []
        self._false_exits_room = ""
        self._goal_streak = 0
        self._now = 0.0
        self._open_heading = 0.0  # avoidance's last open heading (rad, left positive)
        # the local plan's last carrot: (when, the point it led to, the carrot), odometry frame
        self._plan: tuple[float, tuple[float, float], tuple[float, float]] | None = None
        self._plan_ms = 0.0  # what renewing it took this tick
        self._axis_seen: tuple[int, float] | None = None  # (opening, when) its axis was last found clear
        self._goal_est: GoalEstimate | None = None  # homing's fused estimate, this tick
        # While a drive reports a fault, a CiA-402 fault reset every this many seconds (None: the
        # service's re-activation recovers instead); the interlock re-enables once it is clear.
        self._fault_reset_s = drive_fault_reset_s
        self._fault_reset_at: float | None = None
        # Lock-step fault injection: runs inside the perception step, returns the time it returned.
        self._perception_hook = perception_hook
        self._last_frame: tuple[float, int] | None = None  # (timestamp, frame number) of the last frame
        self._last_cycle: float | None = None  # when the last cycle read the drives
        self._rejects_ok = (0.0, 0.0)  # the scanner reader's (CRC, cut short) counts at the last good scan

    # ------------------------------------------------------------------------- requests

    def request_goal(self, goal: Goal) -> None:
        """Taken at the next tick; the goal picture's features replace the current goal's only
        once the navigator has adopted the goal (a refused goal changes nothing)."""
        self._pending["goal"] = goal
        self._pending_features = self.matcher.describe(goal.image) if goal.image is not None else None

    def request(self, what: str) -> None:
        """``stop``, ``resume`` or ``cancel``, taken at the next tick."""
        self._pending[what] = True

    # ---------------------------------------------------------------------------- cycle

    def _map_features(self, image_id: str) -> ImageFeatures:
        feats = self._features.get(image_id)
        if feats is None:
            feats = self.matcher.describe(self.topomap.image(image_id))
            self._features[image_id] = feats
        return feats

    def _reset_policy(self, target: Target, now: float) -> None:
        # through a doorway by any of the reached rules (door passed, the paper's, RoomNet's)
        came_through = self._target_kind == "transit" and self._transit_reached
        o = self._passing.opening if self._passing is not None else None
        if came_through:  # each crossing replaces the last: only the latest can be a false one
            self._last_pass = (o.x, o.y, self._target_src) if o is not None and self._target_src else None
        self._remember_false_exit(target)
        # the same exit again from the same room (lost, init_rotate, the same plan): the search goes
        # on from where it left off
        again = not came_through and target.kind == "transit" and _edge_key(target) == self._target_edge
        first = not self._target_kind
        self._target_edge = _edge_key(target)
        self._target_id = target.id
        self._target_kind = target.kind
        self._target_src = _source_room(target)
        self.tracker.reset()
        self.search.reset(now)
        self.goal_rule.reset()
        self.exit_search.reset()
        self._approach.clear()
        self.homing.reset()
        self._last_bearing = None
        # A new room (a transit reached) or a replan: the openings seen so far may belong elsewhere.
        # A mission's first target keeps them: they were seen from where the robot stands, in
        # init_rotate's whole turn (warehouse-4 obstacles seed 1 episode 9: storage's doorway to the
        # dock, half blocked by a box, was seen 57 times in that turn and forgotten; from the
        # north it never showed again, and the search went round storage for 400 s).
        if again:
            self.openings.carry_over()
        elif not first:
            self.openings.clear()
        self._passing = None
        self._passed = False
        self._in_next = 0
        self._vantage = None
        self._looked = []
        if not again:
            self._been.clear()
        self._transit_reached = False
        self._goal_backed = 0.0
        self._retreats, self._retreat = 0, False
        self._clear_settling()
        self._room_backed = 0.0
        pose = self.odometry.pose
        self._entry = (pose.x, pose.y) if came_through else None
        # The room lies ahead of the doorway it was entered by: its own plane, where the pass knew
        # the opening. A reached rule fires up to a metre past it, and a plane drawn there cut a
        # corridor entered from the side along its middle line (warehouse-8 obstacles episode 4: the
        # aisle entered from dock-a, reached 1.1 m past the doorway; every vantage point, moved to
        # the aisle's middle line, lay "behind" the entry, and each search round ended after one
        # scan turn, 600 s at the aisle's west end).
        self._entry_plane = (o.x, o.y, o.facing_yaw) if came_through and o is not None else (
            pose.x, pose.y, pose.yaw)

    def _remember_false_exit(self, target: Target) -> None:
        """Sent out of the room the last pass led out of (the navigator replanned from it): that
        opening was no exit. Forgotten once a transit from another room is the target. (A robot
        pushed back into the room it just left would lose the real doorway this way, to its other
        exits; the false "reached" is the common case.)"""
        src = _source_room(target)
        if target.kind == "transit" and src != self._false_exits_room:
            self._false_exits, self._false_exits_room = [], src
        if self._last_pass is not None and target.kind == "transit" and self._last_pass[2] == src:
            x, y, _ = self._last_pass
            self._false_exits.append((x, y))
            self._last_pass = None
            log.info("false_exit", room=src, x=round(x, 2), y=round(y, 2))

    def _new_vantage(self, now: float) -> bool:
        """A full scan in place found nothing: look from elsewhere in the room (up to
        ``VANTAGES`` places: the open direction farthest from where it already looked) before
        the navigator is told the search is exhausted."""
        scan = self.lidar.latest()
        if scan is None or len(self._looked) > VANTAGES:
            return False
        pose = self.odometry.pose
        self._looked.append((pose.x, pose.y))
        pts = scan_points(scan, self.cfg.safety.footprint, VANTAGE_FAR_M + 1.0)
        headings = np.radians(np.arange(-135.0, 136.0, 10.0))
        free = corridor_free(pts, headings, self.cfg.safety.footprint.half_width_m + 0.1,
                             self.cfg.safety.footprint.front_m)
        # Far from where it looked. Doorways are the scanner's to find, and it looked all round on
        # the way too: scans in place alone let warehouse-8 obstacles episode 9 walk the yard's
        # north half for 600 s (the way down its middle never counted, so the north-east corner
        # beat the south-east one, from where the wash doorway, hidden behind a box from the north,
        # shows). A goal view is the camera's, which sees all round in the scans in place only:
        # counting the way there took warehouse-8 obstacles 11's vantage points from dock-b's
        # middle, where its goal is, to the corners (535 s; 241 s without).
        looked = [*self._looked, *self._been] if self._target_kind == "transit" else self._looked
        cands: list[tuple[float, float, tuple[float, float]]] = []  # (score, way, place)
        for h, d in vantage_reaches(pts, headings, free):
            # In a narrow room, look from its middle line: a goal picture taken from there facing a
            # long wall is seen from the wall's side at more than twice its scale and matches
            # nothing (warehouse-8 base episode 15, the aisle 3 m wide, its goal 2.2 m from the north
            # wall facing it: the search walked the aisle 0.8 m from that wall, passed 1.3 m from
            # the goal twice and never saw its view).
            ax, ay = across_centre(pts, d * math.cos(h), d * math.sin(h), float(h), 0.5, VANTAGE_NARROW_M)
            x, y = pose.to_odom(ax, ay)
            probe = Opening(x, y, 0.0, 0.0, 0.0)
            if self._entry is not None and self._behind_entry(x, y):
                continue  # back out through the doorway it came by (seen or not as an opening)
            if any(through(pose, probe, o) for o in self.openings.openings):
                continue  # out through a doorway (the one it came by, too): not this room
            score = min(math.hypot(x - lx, y - ly) for lx, ly in looked)
            if score > 0.0:
                cands.append((score, d, (x, y)))
        best = pick_vantage(cands)
        if best is None:
            return False
        self._vantage, self._retreat = best, False
        way_m = math.hypot(best[0] - pose.x, best[1] - pose.y)
        self._vantage_deadline = now + VANTAGE_SLACK_S + way_m / (0.5 * self.exit_search.cfg.speed_m_s)
        self.search.reset(now)
        log.info("search_vantage", x=round(best[0], 2), y=round(best[1], 2), looked=len(self._looked))
        return True

    def _note_way(self, pose: OdomPose) -> None:
        """Keep the way driven in this room, a point every BEEN_STEP_M (for _new_vantage)."""
        last = self._been[-1] if self._been else None
        if last is None or math.hypot(pose.x - last[0], pose.y - last[1]) >= BEEN_STEP_M:
            self._been.append((pose.x, pose.y))

    def _looking_back(self, pose: OdomPose) -> bool:
        """The camera faces the doorway the robot entered this room by, from near it: RoomNet sees
        the room behind that doorway (a search turn in session 6's episode 15 looked back into the
        dock for 3 s and was taken for a false "reached")."""
        if self._entry is None:
            return False
        ex, ey = self._entry
        d = math.hypot(ex - pose.x, ey - pose.y)
        if d > LOOK_BACK_M:
            return False
        if d < 0.5:
            return True  # still in the doorway
        return abs(wrap(math.atan2(ey - pose.y, ex - pose.x) - pose.yaw)) < LOOK_BACK_RAD

    def _behind_entry(self, x: float, y: float) -> bool:
        """(x, y) lies behind the doorway the robot entered this room by (within ENTRY_BEHIND_M of
        its plane, or past it): the way back out, even when the scan never saw that doorway as an
        opening (the robot stood in it when the room began)."""
        assert self._entry is not None
        ex, ey, yaw = self._entry_plane
        ahead = (x - ex) * math.cos(yaw) + (y - ey) * math.sin(yaw)
        return ahead < ENTRY_BEHIND_M

    def _arrived(self, target: Target, estimate: RoomEstimate | None) -> bool:
        """The plan's next room, seen steadily by RoomNet (not in a doorway): the transit is behind
        the robot whichever way it came (a doorway the scan missed, a push through the door)."""
        nav = self.cfg.navigator
        dst = target.edge.dst if target.kind == "transit" and target.edge is not None else None
        # Only while passing a doorway it committed to: standing before a doorway, the camera sees
        # the next room through it and RoomNet says so (not a transit view: it was not trained there).
        # And only with the axle past the doorway's plane: a door plan that found no way on left
        # the robot diagonal in warehouse-4's half-blocked dock doorway, 0.86 m short of it, and
        # RoomNet's "dock" there began the next leg; its search turn and then the belief, back in
        # storage, went round for 150 s (obstacles seed 1 episode 8).
        steady = (
            self._passing is not None
            and self._passing.along > 0.0
            and estimate is not None
            and estimate.room_name == dst
            and float(estimate.belief.max()) >= nav.belief_min
            and estimate.transit_p < nav.transit_max
        )
        self._in_next = self._in_next + 1 if steady else 0
        return self._in_next >= ARRIVED_CYCLES

    def _drop_goal_estimate(self) -> None:
        self.homing.drop()
        self._goal_est = None
        self._clear_settling()
        self._goal_turn = None

    def _clear_settling(self) -> None:
        """Forget the arrival at a goal estimate: when, and whether its drive or fine turn was cut."""
        self._at_goal_est = None
        self._settle_off = False
        self._drive_cut = False

    def _observe_openings(self, pose: OdomPose) -> None:
        scan = self.lidar.latest()
        if scan is None:
            self._in_passage = None
            return
        if scan.scan_number == self._last_scan:
            return
        self._last_scan = scan.scan_number
        # (the worlds' doors are 1.2-1.6 m wide; warehouse-4's packing table and rack stand 2.15 m apart)
        self._in_passage = in_passage(self._near_echoes(scan), self.cfg.navigator.doorway_max_m)
        self.rear.add(scan, pose)
        self.openings.add(find_openings(scan, pose, self._scanner_x, self.openings.cfg), pose)
        if self._entry is not None:
            self.openings.reject_near(*self._entry, ENTRY_REJECT_M)
        for x, y in self._false_exits:
            self.openings.exclude_near(x, y, FALSE_EXIT_M)

    def _home(self, now: float, query: ImageFeatures) -> None:
        """A goal-pose estimate from this frame's depth, when the goal view is matched well enough."""
        frame = self._frame
        if frame is None or frame.depth is None or self._goal_features is None:
            return
        q, r = self.matcher.ratio_pairs(query, self._goal_features)
        rel = relative_goal_pose(q, r, frame.depth, frame.intrinsics, frame.intrinsics, self.matcher.size,
                                 self.homing.cfg)
        if rel is not None:
            self.homing.add(now, self.odometry.pose, rel)

    def _at_goal(self, now: float, match: MatchResult) -> bool:
        """Homing's stop rule: a fresh estimate from the goal view puts the goal under the robot, and
        the view itself looks like the goal picture (m_s: a repeated texture can fool a pose solve,
        not both)."""
        if match.m_s < GOAL_M_S_AT:
            return False
        fresh = self.homing.latest_agreeing(now, GOAL_FRESH_S)  # (an outlier: the view decides)
        pose = self.odometry.pose
        if fresh is not None:
            return fresh.range_m <= GOAL_POS_TOL_M and abs(wrap(fresh.yaw - pose.yaw)) <= GOAL_YAW_TOL_RAD
        held = self._goal_est
        if held is None:
            return False
        away = math.hypot(held.x - pose.x, held.y - pose.y)
        return view_confirms_held_goal(away, wrap(held.yaw - pose.yaw), match, self.cfg.policy)

    def _judge_target(
        self, target: Target, query: ImageFeatures, estimate: RoomEstimate | None, now: float
    ) -> tuple[TargetReport, MatchResult, Any]:
        if target.id != self._target_id:
            self._reset_policy(target, now)
        if target.kind == "goal" and self._goal_features is not None:
            match = self.matcher.match(query, self._goal_features)
        elif target.kind == "goal":
            match = self.matcher.match(query, self._map_features(target.images[0]))
        else:
            transit = [self._map_features(i) for i in target.images]
            match = self.matcher.match_set(query, transit).best
        room = estimate.room if estimate is not None else 0
        decision = self.tracker.update(now, match.m_s, room=room)
        b = bearing(match, self.cfg.policy)
        if math.isfinite(b):
            self._last_bearing = b
        pose = self.odometry.pose
        self._exit = None
        self._goal_est = None
        if target.kind == "goal":
            self._home(now, query)
            self._goal_est = self.homing.fused(now)  # once per tick: the twist and status use it
        elif decision.identified or self._passing is not None:
            self.exit_search.reset()
            if self._passing is None and math.isfinite(b):
                o = opening_for_bearing(pose, self.openings, -b, self.exit_search.cfg)
                if o is not None:
                    self._passing = DoorPass(o, self.openings.cfg.approach_m, self.exit_search.cfg)
                    self._passing_since = now
        else:
            self._exit = self.exit_search.update(now, pose, self.openings, self._approach_m)
        homing = self._goal_est is not None
        if self._vantage is not None:
            vx, vy = self._vantage
            # (a retreat turns away from the goal view it has in sight: only arriving ends it)
            sighted = decision.identified and not self._retreat
            if math.hypot(vx - pose.x, vy - pose.y) < 0.3 or sighted or homing:
                self._vantage = None
            elif self._stuck >= VANTAGE_STUCK_CYCLES or now > self._vantage_deadline:
                # A vantage point is only a place to look from: stuck on the way after two rounds of
                # the stuck recovery (warehouse-8 base episode 1 stood 0.45 m from one for 140 s, a
                # turn in place toward it refused beside the aisle's wall; giving up at once, before
                # the recovery, left warehouse-4 base episode 6 standing in the packing doorway), or
                # too long under way: look from here instead.
                log.info("search_vantage_given_up", x=round(vx, 2), y=round(vy, 2),
                         left_m=round(math.hypot(vx - pose.x, vy - pose.y), 2),
                         stuck=self._stuck >= VANTAGE_STUCK_CYCLES)
                self._vantage = None
        if self._exit is not None or homing or self._passing is not None or self._vantage is not None:
            self.search.reset(now)  # moving with a purpose: not yet a reason to scan in place
        # A goal view is in sight while it scores above m_s0 (the transit tracker's "reached" has no
        # meaning for the goal: the goal rule decides the stop).
        in_sight = match.m_s > self.cfg.policy.m_s0 if target.kind == "goal" else decision.identified
        search = self.search.update(now, in_sight or homing, self._last_bearing)
        # The paper's reached rule; but through a doorway committed to, the robot is past the transit
        # when it is through the doorway (a score dipping at the door frame is not "passed it").
        paper_reached = decision.state.name == "REACHED"
        arrived = self._arrived(target, estimate)
        if self._passing is not None and now - self._passing_since > PASS_TIMEOUT_S:
            # committed to an opening that leads nowhere (a gap between boxes seen through a door)
            edge = _edge_key(target)
            self._abandoned[edge] = self._abandoned.get(edge, 0) + 1
            log.info("door_pass_abandoned", opening=self._passing.opening.id, edge="->".join(edge),
                     passes_abandoned=self._abandoned[edge])
            self.openings.reject(self._passing.opening.id)
            self._passing = None
            self.tracker.reset()  # its "reached" came from the score dips at this doorway
            paper_reached = False
        reached_by = ""
        if self._door_planned() and not self._passed:
            # Threading a half-blocked doorway by its door plan, the robot stands a while a metre
            # short of it facing the next room, and RoomNet reads that room long before the robot is
            # in it (warehouse-4 obstacles episode 11 went on to its goal leg 0.7 m short of the
            # dock-storage doorway); just past it, the paper's rule fires with the jambs still inside
            # the turning radius, and the next leg's look round was refused for a minute (episode
            # 4). The plan ends past the doorway where the robot may turn: through is when it is there.
            arrived = paper_reached = False
        if arrived:
            reached_by = "RoomNet in the next room"  # steadily, while passing a doorway
        elif self._passing is not None:
            # ... or the paper's rule once RoomNet has the robot in the room the edge leads to
            dst = target.edge.dst if target.edge is not None else None
            in_next = estimate is not None and estimate.room_name == dst
            # (past the doorway's plane: RoomNet sees the next room from inside the doorway already)
            if self._passed:
                reached_by = f"through opening {self._passing.opening.id}"
            elif paper_reached and in_next and self._passing.along > 0.3:
                reached_by = "paper's rule past the doorway"
        elif paper_reached:
            reached_by = "paper's rule"
        reached = bool(reached_by)
        if target.kind == "transit" and reached:
            self._transit_reached = True
        if target.kind == "goal":
            # The image-only rule (score, scale ratio, bearing) holds on its own: a view that close to
            # the picture is taken from close to where it was. Homing gets the robot there, and
            # stops it where the view is poorer (depth at hand).
            image_rule = self.goal_rule.update(now, match).at_goal
            homed = self._frame is not None and self._frame.depth is not None and self._at_goal(now, match)
            reached = self._streak(homed) or image_rule
            reached_by = "goal homing" if self._goal_streak >= self.cfg.policy.goal_confirm else "goal view"
        report = TargetReport(
            target.id,
            match.m_s,
            identified=decision.identified,
            reached=reached,
            searching=search.action is SearchAction.TURN,
            exhausted=search.action is SearchAction.INIT_ROTATE and not self._new_vantage(now),
            reached_by=reached_by if reached else "",
            blocked=self._blocked_text(target),
            passing=self._passing is not None,
            retreating=self._retreat and self._vantage is not None,
        )
        return report, match, (decision, search)

    def _blocked_text(self, target: Target) -> str:
        n = self._abandoned.get(_edge_key(target), 0) if target.kind == "transit" else 0
        return f"{n} passes abandoned" if n >= BLOCKED_PASSES else ""

    def _streak(self, ok: bool) -> bool:
        self._goal_streak = self._goal_streak + 1 if ok else 0
        return self._goal_streak >= self.cfg.policy.goal_confirm

    def tick(self, now: float) -> CycleReport:
        t0 = time.perf_counter()
        self._now = now
        timings: dict[str, float] = {}
        stale: list[str] = []
        estimate: RoomEstimate | None = None
        query: ImageFeatures | None = None
        try:
            frame = self.camera.read(timeout=0.5)
        except HalTimeout:
            frame = None
            stale.append("camera (no frame)")
        if frame is not None:
            seen = (frame.timestamp, frame.frame_number)
            if seen == self._last_frame:
                # A frozen camera hands out its last frame again: no new view (and RoomNet's
                # memories must not fill with one image), the same fault as no frame at all.
                stale.append(f"camera (frozen: frame {frame.frame_number} again)")
                frame = None
            self._last_frame = seen
        self._frame = frame
        t1 = time.perf_counter()
        timings["camera"] = (t1 - t0) * 1e3  # waiting for (or, simulated, rendering) the frame
        if frame is not None:
            estimate = self.perception.step(frame)
            t1b = time.perf_counter()
            timings["perception"] = (t1b - t1) * 1e3
            query = self.matcher.describe(frame.color)
            timings["features"] = (time.perf_counter() - t1b) * 1e3
        if self._perception_hook is not None:
            now = self._perception_hook(now)  # a stalled step returns later: the drives are read then
            self._now = now
        if self._last_cycle is not None and now - self._last_cycle > LOOP_GAP_S:
            stale.append(f"control loop (no cycle for {now - self._last_cycle:.1f} s)")
        self._last_cycle = now
        t_drive = time.perf_counter()
        safety = self.drive.poll(now) if self.lockstep else self.drive.status(now)
        self._turn_in_place = safety.turn_in_place
        wheels = self.drive.update(now)
        self._reset_faults(now, wheels.fault)
        pose = self.odometry.update(wheels)
        timings["drive_in"] = (time.perf_counter() - t_drive) * 1e3
        self._note_way(pose)
        t_open = time.perf_counter()
        self._observe_openings(pose)
        timings["openings"] = (time.perf_counter() - t_open) * 1e3
        target = self._command.target if self._command is not None else None
        report: TargetReport | None = None
        match: MatchResult | None = None
        extras: Any = None
        t2 = time.perf_counter()
        if target is not None and query is not None:
            report, match, extras = self._judge_target(target, query, estimate, now)
        timings["matching"] = (time.perf_counter() - t2) * 1e3
        obs = Observation(
            estimate=estimate,
            target=report,
            yaw=self._yaw() if self._yaw is not None else pose.yaw,
            drive_fault=wheels.fault or None,
            stale=tuple(stale),
            safety_fault=self._scanner_fault(safety.reason),
            safety_stop=safety.state is SafetyState.STOPPED,
            looking_back=self._looking_back(pose),
            doorway=self._in_passage,
            goal=self._pending.pop("goal", None),
            stop=bool(self._pending.pop("stop", False)),
            resume=bool(self._pending.pop("resume", False)),
            cancel=bool(self._pending.pop("cancel", False)),
        )
        t3 = time.perf_counter()
        cmd = self.navigator.tick(obs, now)
        if obs.goal is not None and self.navigator.goal is obs.goal:
            self._goal_features = self._pending_features
            self._abandoned = {}  # a new mission tries every doorway again (as the navigator does)
            self._target_kind = ""  # ... and its first target keeps what its init_rotate saw
        self._command = cmd
        t4 = time.perf_counter()
        timings["navigator"] = (t4 - t3) * 1e3
        self._plan_ms = 0.0
        twist = self._twist_for(cmd, match, extras)
        t5 = time.perf_counter()
        timings["policy+avoidance"] = (t5 - t4) * 1e3
        if self._plan_ms:
            timings["local_plan"] = self._plan_ms  # part of policy+avoidance, on the ticks it ran
        self.drive.command(*self.kin.to_wheels(twist))
        self._twist = twist
        t6 = time.perf_counter()
        timings["drive_out"] = (t6 - t5) * 1e3  # through the interlock onto the bus
        timings["total"] = (t6 - t0) * 1e3
        st = cmd.status
        return CycleReport(
            now,
            st.state,
            st.reason,
            estimate.room_name if estimate is not None else "",
            report.m_s if report is not None else math.nan,
            twist,
            safety.state.value,
            timings,
            self._activity(),
            _describe(cmd.target),
        )

    def _reset_faults(self, now: float, fault: str) -> None:
        """A drive fault: fault reset after ``drive_fault_reset_s`` and again while it lasts (a
        drive still in fault gets the reset edge from the client every other cycle anyway)."""
        if not fault or self._fault_reset_s is None:
            self._fault_reset_at = None
            return
        if self._fault_reset_at is None:
            self._fault_reset_at = now + self._fault_reset_s  # a moment first: no reset storm on a trip
        elif now >= self._fault_reset_at - 1e-6:
            self._fault_reset_at = now + self._fault_reset_s
            log.info("drive_fault_reset", fault=fault, t=round(now, 2))
            self.drive.fault_reset()

    def _scanner_fault(self, reason: str) -> str | None:
        """The interlock's scanner fault (silent, status error, reader failure), with what the reader
        rejected since the last good scan: a CRC storm or cut-off telegrams look silent otherwise."""
        extra = self.lidar.stats.extra
        rejects = (extra.get("crc_errors", 0.0), extra.get("truncated", 0.0))
        if not reason.startswith("scanner"):
            self._rejects_ok = rejects
            return None
        crc, cut = (int(a - b) for a, b in zip(rejects, self._rejects_ok, strict=True))
        why = [f"{crc} telegrams failed CRC"] if crc else []
        why += [f"{cut} cut short"] if cut else []
        return f"{reason} ({', '.join(why)})" if why else reason

    def _activity(self) -> str:
        pose = self.odometry.pose
        if self._target_kind == "goal":
            goal = self._goal_est
            if goal is not None:
                return f"homing: goal estimate {math.hypot(goal.x - pose.x, goal.y - pose.y):.2f} m away"
        if self._vantage is not None:
            return f"search: to a new vantage point ({self._vantage[0]:.1f}, {self._vantage[1]:.1f})"
        if self._passing is not None:
            o = self._passing.opening
            return f"passing opening {o.id} at ({o.x:.1f}, {o.y:.1f})"
        if self._exit is not None:
            o = self._exit.opening
            return f"exit search: {self._exit.phase.value} opening {o.id} at ({o.x:.1f}, {o.y:.1f})"
        return "tracking" if self.tracker.state.name == "IDENTIFIED" else self.tracker.state.name.lower()

    def _twist_for(self, cmd: NavCommand, match: MatchResult | None, extras: Any) -> Twist:
        if cmd.mode is Mode.STOP:
            self._stuck, self._stalled = 0, False
            self._recent.clear()  # standing on purpose is no stall
            return cmd.twist if cmd.twist is not None else Twist()
        desired = self._policy_twist(cmd, match, extras)
        scan = self.lidar.latest()
        if scan is None:
            return desired
        desired = self._clear_of_doorway(scan, desired)
        twist = desired
        # Entering a doorway lined up on its axis, the dynamic window would rather stand (every
        # rollout passes the jambs closer than clearance_good_m); the field guard and the interlock
        # still stand between the command and the wheels.
        # A door plan's path keeps clear of every echo by itself: the window would only pull it off.
        door_planned = self._door_planned()
        in_doorway = self._passing is not None and self._passing.entering
        if desired.linear > 0 and not in_doorway and not door_planned:
            result = avoid(scan, desired, self._twist, self.cfg.policy.avoidance, self.cfg.safety.footprint)
            twist, self._open_heading = result.twist, result.heading_rad
        # On a doorway's axis an echo on the field's edge just past a jamb can refuse every straight
        # twist: there the guard turns it a little aside instead (nudge_through).
        guard = nudge_through if in_doorway and not door_planned else field_guard
        guarded = guard(scan, twist, self.cfg.policy.avoidance, self.cfg.safety.footprint)
        twist = self._make_room(twist, guarded)
        if not self._turn_in_place:
            twist = self._arc_for_turn(scan, twist)
        # A turn in place swings the rear corners through floor the front-mounted scanner cannot
        # see now (warehouse-8 base episode 17: a search turn beside the aisle's wall touched it
        # twice). The echoes remembered on the way here must stay clear of it too; else stand, and
        # the stuck recovery (its own moves checked the same way) takes over.
        turning = twist.linear == 0.0 and twist.angular != 0.0
        refused = turning and not self._recovery_clear(twist)
        if refused and not self._turn_refused:
            log.info("turn_refused_rear", angular=round(twist.angular, 2))
        self._turn_refused = refused
        # Every move, backwards too, keeps the field off what is beside the robot: reversing or
        # turning on a backward arc brings an echo beside the front corners into the field, and an
        # echo left inside it holds the drives stopped for as long as it stays there. (The guard is
        # idempotent: a twist it already let through this cycle is not judged twice.)
        twist = Twist() if refused else twist
        if twist != guarded:
            twist = field_guard(scan, twist, self.cfg.policy.avoidance, self.cfg.safety.footprint)
        # The stuck count judges the twist that goes out: a turn made an arc that the guard then
        # refused stood the robot still while the count saw it creep (warehouse-4 obstacles seed 1
        # episode 8: wedged diagonally in the dock doorway beside its box, 350 s, no recovery).
        out = self._unstick(desired, twist)
        if out == twist:
            return out
        return field_guard(scan, out, self.cfg.policy.avoidance, self.cfg.safety.footprint)

    def _clear_of_doorway(self, scan: Scan, desired: Twist) -> Twist:
        """See clear_of_doorway: only just through a doorway (the room began there), not passing one."""
        if self._entry is None or self._passing is not None:
            return desired
        pose = self.odometry.pose
        return clear_of_doorway(
            desired,
            math.hypot(pose.x - self._entry[0], pose.y - self._entry[1]),
            lambda: np.concatenate((self.rear.points(pose), self._near_echoes(scan))),
            field_sweep_radius(self.cfg.policy.avoidance, self.cfg.safety.footprint),
            lambda t: field_guard(scan, t, self.cfg.policy.avoidance, self.cfg.safety.footprint) == t,
        )

    def _arc_for_turn(self, scan: Scan, twist: Twist) -> Twist:
        """The interlock lets no turn in place through: the turn as an arc (see arc_for_turn)."""
        back = self._slow_back()
        return arc_for_turn(
            scan, twist, self._twist, turning_radius(self.cfg.safety), self.cfg.policy.max_speed_m_s,
            self.cfg.policy.avoidance, self.cfg.safety.footprint, back.linear, self._recovery_clear,
        )

    def _may_turn_in_place(self, turn: Twist) -> bool:
        """``turn`` (in place) goes through as it is: the field guard, the interlock's turning
        radius and the remembered rear all let it."""
        scan = self.lidar.latest()
        if scan is None or not self._turn_in_place or not self._recovery_clear(turn):
            return False
        return field_guard(scan, turn, self.cfg.policy.avoidance, self.cfg.safety.footprint) == turn

    def _slow_back(self) -> Twist:
        """The one slow reverse every backing move uses (stuck back-off, make-room, the backward
        turn arc, the goal back-off): half the interlock's blind-reversing limit."""
        return Twist(-0.5 * self.cfg.safety.max_reverse_m_s, 0.0)

    def _make_room(self, turn: Twist, guarded: Twist) -> Twist:
        """A turn in place the field guard refuses: back off to make room for it (see make_room)."""
        back = self._slow_back()
        twist, self._room_backed = make_room(
            turn, guarded, self._room_backed, abs(back.linear) * CYCLE_S, back,
            lambda: self._recovery_clear(back), turn_in_place=self._turn_in_place,
        )
        return twist

    def _policy_twist(self, cmd: NavCommand, match: MatchResult | None, extras: Any) -> Twist:
        if cmd.twist is not None:
            return cmd.twist  # init_rotate / classify turn in place
        if match is None or extras is None:
            return Twist()
        decision, search = extras
        if cmd.mode is Mode.SEARCH or search.action is SearchAction.TURN:
            return search.twist
        return self._desired(match, decision)

    def _desired(self, match: MatchResult, decision: Any) -> Twist:
        """The twist the policy wants before avoidance: homing, exit search or the visual twist."""
        pose = self.odometry.pose
        goal = self._goal_est if self._target_kind == "goal" else None
        if goal is not None:
            away = math.hypot(goal.x - pose.x, goal.y - pose.y)
            if self._at_goal_est is not None and away > GOAL_REFUTE_AWAY_M:
                self._at_goal_est = None  # (refinements of the held estimate move it 0.1-0.2 m)
            # (once turning there, or turned, a few centimetres of drift in the turn, or a
            # refinement of the estimate, are no reason to drive back: 0.1 m from a goal behind it,
            # that drive is a turn too, and the two took turns; beside a wall, the robot turned
            # away from the goal view to drive the last 0.1 m, could not, and turned back, until
            # its time-out 0.2 m from the goal: warehouse-4 obstacles episode 9)
            there = (self._goal_turn is not None or self._at_goal_est is not None) and not self._settle_off
            if homing_drives_on(away, there, self._drive_cut):
                self._goal_turn = None
                # By way of the local plan from afar: the straight line can run into a gap too
                # narrow to pass (warehouse-8 moved 0 stood 500 s in the 0.4 m between the moved
                # pallet and a pillar, 3.8 m from its goal). Not for the last GOAL_PLAN_M: a goal
                # beside a wall is never on a clear line, and the carrot drew the robot aside and
                # back 0.5 m from its goal until the time-out (warehouse-4 base episode 9).
                to = self._planned(pose, goal.x, goal.y) if away > GOAL_PLAN_M else (goal.x, goal.y)
                drive = drive_to(pose, *to, self.exit_search.cfg, speed=0.25)
                if (away <= GOAL_SETTLE_M and drive.linear == 0.0 and drive.angular != 0.0
                        and not self._may_turn_in_place(drive)):
                    self._drive_cut = True  # the last few centimetres begin with a turn that is cut
                return drive
            yaw = final_goal_yaw(goal, self.homing.latest(self._now, GOAL_FRESH_S), self.homing.cfg.agree_m)
            if abs(wrap(yaw - pose.yaw)) > GOAL_YAW_TOL_RAD:
                return self._turn_to_goal_yaw(pose, yaw)
            self._goal_turn = None
            if self._at_goal_est is None:
                self._at_goal_est = self._now
            last = self.homing.latest(self._now, math.inf)
            verdict = goal_estimate_verdict(self._now, self._at_goal_est, None if last is None else last.t)
            if verdict is not None:
                # At the estimate, facing its way, and the goal view does not confirm it (no new
                # estimate at all, or none the stop rule takes): the estimate was wrong. Forget it,
                # and the place with it (a repeated texture gives the same wrong solve again).
                log.info("goal_estimate_refuted", x=round(goal.x, 2), y=round(goal.y, 2), why=verdict)
                self.homing.refute(goal.x, goal.y)
                self._drop_goal_estimate()
                return Twist()
            # facing its way within the stop rule's tolerance: on to the heading itself, slowly
            # (6 degrees off, a goal view 1.5 m away scored m_s 0.20, under GOAL_M_S_AT; at its
            # heading 0.42: warehouse-4 obstacles episode 9)
            if abs(wrap(yaw - pose.yaw)) > GOAL_YAW_AIM_RAD:
                fine = turn_to(pose, yaw, self.exit_search.cfg)
                if self._may_turn_in_place(fine):
                    return fine
                # Cut (a wall beside the goal): no backing off the goal to make room, and no
                # standing on the spot either; homing drives on to the estimate as it did before
                # (warehouse-4 base episode 9 crept 2 m back along the wall making room for it).
                self._settle_off = True
            return Twist()
        if self._exit is not None:
            if self._exit.goal is not None:  # going to the approach point: by way of the local plan
                return drive_to(pose, *self._planned(pose, *self._exit.goal), self.exit_search.cfg)
            return self._exit.twist
        if self._vantage is not None:
            return drive_to(pose, *self._planned(pose, *self._vantage), self.exit_search.cfg)
        if self._passing is not None:
            twist, passed = self._passing.update(pose, self.openings.get(self._passing.opening.id))
            planned = self._door_twist(pose) if not passed or self._door_planned() else None
            path = self._door.path if self._door is not None and self._door_planned() else None
            if path is not None:
                # through at the door plan's end: past the doorway, where the robot may turn
                self._passed = path.done()
                return Twist() if self._passed or planned is None else planned
            self._passed = passed
            far = self._passing.heading_for
            if planned is None and far is not None:  # to the approach point round what is between
                return drive_to(pose, *self._planned(pose, *far), self.exit_search.cfg)
            return twist if planned is None else planned
        if self._target_kind == "goal":
            # in sight, no pose estimate yet (too few matches with depth): close in on the view slowly
            if match.m_s <= self.cfg.policy.m_s0 or not match.matched:
                return Twist()
            if match.scale_ratio > GOAL_RETREAT_SCALE and self._retreat_from_goal_view():
                return Twist()  # the vantage point behind is driven to from the next cycle on
            if match.scale_ratio > 1.0 + self.cfg.policy.goal_scale_tol:
                back = self._back_to_goal_view()
                if back is not None:
                    return back
            b = bearing(match, self.cfg.policy)
            v = GOAL_APPROACH_M_S * max(0.0, math.cos(b))
            return Twist(v, steer(match, self.cfg.policy))
        return visual_twist(match, decision, self.cfg.policy)

    def _door_planned(self) -> bool:
        """The doorway being passed is passed by its door plan (``app.door_plan``)."""
        return (self._passing is not None and self._door is not None
                and self._door.opening == self._passing.opening.id and self._door.path is not None)

    def _door_twist(self, pose: OdomPose) -> Twist | None:
        """Through the doorway by way of a door plan, where the straight pass along its axis is
        blocked (a box or a cone on the axis, the approach point beside a box); None: DoorPass's
        own twist. Once a doorway is planned for, its plan is followed, and renewed, to the end."""
        assert self._passing is not None
        o = self._passing.opening
        if self._door is None or self._door.opening != o.id:
            if self._passing.entering:
                return None
            seen = self._axis_seen
            if seen is not None and seen[0] == o.id and self._now - seen[1] < PLAN_EVERY_S:
                return None
            if self._axis_clear(pose, o):
                self._axis_seen = (o.id, self._now)
                return None
            self._door = DoorLook(o.id, None, -math.inf, (math.nan, math.nan, math.nan), 0)
        path, at = self._door.path, self._door.at
        if path is not None:
            twist = path.twist(pose.x, pose.y, pose.yaw)
            if twist is not None and (self._now - at < DOOR_REPLAN_S or self._door_kept(o.id, pose, path)):
                return twist
            if self._now - at < DOOR_RETRY_S / 4:
                return Twist()  # off a path just planned: stand a moment, not plan every tick
        elif self._now - at < DOOR_RETRY_S:
            return None
        path = self._plan_door(pose, o)
        self._door = DoorLook(o.id, path, self._now, (pose.x, pose.y, pose.yaw), 0)
        twist = path.twist(pose.x, pose.y, pose.yaw) if path is not None else None
        return twist if twist is not None else Twist()

    def _door_kept(self, opening: int, pose: OdomPose, path: DoorPath) -> bool:
        """Every DOOR_REPLAN_S: the door plan in use is kept while the robot has gained along it
        since the last look and the rest of it is clear of the echoes seen now (the doorway's far
        side comes into view as the robot goes); else it is planned again from where the robot
        stands. (Renewed at every look, each plan from a pose a little further on began another
        manoeuvre: warehouse-4 obstacles seed 1 episode 0 stood 40 s a metre before the
        half-blocked dock-storage doorway, forward, back and turning both ways, on 20 plans.)
        Gained: the path's index went on, or the robot moved during a turn or reverse of the plan
        (which hold the index until done). Any motion was not enough: in seed 1 episode 3 the stuck
        recovery's own moves kept a plan the field guard refused, and the doorway was passed 45 s
        later than on a fresh plan."""
        assert self._door is not None
        x, y, yaw = self._door.pose
        turned = abs(wrap(pose.yaw - yaw))
        moved = math.hypot(pose.x - x, pose.y - y) > DOOR_MOVED_M or turned > DOOR_TURNED_RAD
        kind = path.kinds[path.i] if path.i < len(path.kinds) else "fwd"
        if not (path.i > self._door.step or (kind != "fwd" and moved)):
            return False  # (stopped on it: the interlock or the guard refuses its next motion)
        echoes = Echoes(self._door_points(pose), self.cfg.safety.footprint, self.cfg.policy.avoidance,
                        self.door_cfg, turning_radius(self.cfg.safety))
        if not echoes.free_many(np.array(path.poses[path.i:]), echoes.pts).all():
            return False
        self._door = DoorLook(opening, path, self._now, (pose.x, pose.y, pose.yaw), path.i)
        return True

    def _door_points(self, pose: OdomPose) -> FloatArray:
        """The scan's echoes within 4 m and the remembered rear, odometry frame."""
        pts = self.rear.points(pose)
        scan = self.lidar.latest()
        if scan is not None:
            pts = np.concatenate((pts, scan_points(scan, self.cfg.safety.footprint, 4.0, thin=2)))
        c, s = math.cos(pose.yaw), math.sin(pose.yaw)
        x, y = pts[:, 0], pts[:, 1]
        return np.column_stack((pose.x + c * x - s * y, pose.y + s * x + c * y))

    def _exact_echoes(self, pose: OdomPose) -> Echoes:
        """The scanned and remembered echoes for footprint-and-field tests without the door plan's
        margin (the axis check and the exit search's approach point)."""
        return Echoes(self._door_points(pose), self.cfg.safety.footprint, self.cfg.policy.avoidance,
                      replace(self.door_cfg, margin_m=0.0), turning_radius(self.cfg.safety))

    def _axis_clear(self, pose: OdomPose, o: Opening) -> bool:
        """DoorPass's way is free: footprint and field clear at its approach point and at every
        0.1 m on from there along the axis to the doorway, facing through. (Without the guard's
        margin: an echo on the field's edge is nudge_through's to pass, as beside warehouse-8's
        wash rack, 0.41 m from the wash-yard doorway's axis; planning a way there instead made
        base episode 7 slower than its time-out.)"""
        echoes = self._exact_echoes(pose)
        yaw = math.atan2(o.ny, o.nx)
        a = self.openings.cfg.approach_m
        return all(echoes.free(o.x - d * o.nx, o.y - d * o.ny, yaw) for d in np.arange(a, 0.0, -0.1))

    def _approach_m(self, o: Opening) -> float:
        """How far in front of opening ``o`` the exit search stands to look through it: its
        approach distance, or nearer (down to APPROACH_NEAR_M) where the footprint would touch an
        echo there; looked at again every APPROACH_EVERY_S while it is driven to."""
        held = self._approach.get(o.id)
        if held is not None and self._now - held[0] < APPROACH_EVERY_S:
            return held[1]
        echoes = self._exact_echoes(self.odometry.pose)
        d = free_approach_m(o, echoes.free, self.openings.cfg.approach_m, APPROACH_NEAR_M)
        if held is None or abs(held[1] - d) > 1e-6:
            log.info("exit_approach", opening=o.id, approach_m=round(d, 2))
        self._approach[o.id] = (self._now, d)
        return d

    def _plan_door(self, pose: OdomPose, o: Opening) -> DoorPath | None:
        door = Passage(o.x, o.y, o.nx, o.ny, o.width, self.exit_search.cfg.passed_m)
        t0 = time.perf_counter()
        fp, av = self.cfg.safety.footprint, self.cfg.policy.avoidance
        poses = plan_through(self._door_points(pose), (pose.x, pose.y, pose.yaw), door, fp, av,
                             turning_radius(self.cfg.safety), self.door_cfg)
        ms = (time.perf_counter() - t0) * 1e3
        log.info("door_plan", opening=o.id, poses=len(poses) if poses else 0, ms=round(ms, 1))
        return DoorPath(poses, self.door_cfg) if poses else None

    def _turn_to_goal_yaw(self, pose: OdomPose, yaw: float) -> Twist:
        """Turn in place to the goal's heading (see goal_turn)."""
        twist, turn = goal_turn(self._now, pose, yaw, self._goal_turn, self.exit_search.cfg)
        if self._goal_turn is not None and turn[2] != self._goal_turn[2]:
            log.info("goal_turn_reversed", left_rad=round(wrap(yaw - pose.yaw), 2))
        self._goal_turn = turn
        return twist

    def _planned(self, pose: OdomPose, x: float, y: float) -> tuple[float, float]:
        """Where to head for on the way to (x, y), odometry frame: the local plan's carrot round
        what the scanner sees and the remembered rear (app.local_plan), renewed every PLAN_EVERY_S
        or for a new point; (x, y) itself once within PLAN_NEAR_M."""
        if math.hypot(x - pose.x, y - pose.y) <= PLAN_NEAR_M:
            return x, y
        plan = self._plan
        if plan is not None and self._now - plan[0] < PLAN_EVERY_S and math.dist(plan[1], (x, y)) < 0.2:
            return plan[2]
        scan = self.lidar.latest()
        fp = self.cfg.safety.footprint
        pts = self.rear.points(pose)
        if scan is not None:
            pts = np.concatenate((pts, scan_points(scan, fp, PLAN_RADIUS_M + 1.0, thin=2)))
        gx, gy = pose.to_robot(x, y)
        t0 = time.perf_counter()
        cx, cy = carrot(pts, (gx, gy))
        self._plan_ms = (time.perf_counter() - t0) * 1e3
        point = pose.to_odom(cx, cy)
        if math.dist(point, (x, y)) > 1e-6 and (plan is None or math.dist(plan[2], point) > 0.3):
            via = (round(point[0], 2), round(point[1], 2))
            log.debug("local_plan_detour", x=round(x, 2), y=round(y, 2), via=via)
        self._plan = (self._now, (x, y), point)
        return point

    def _retreat_from_goal_view(self) -> bool:
        """The goal view seen far larger than in the goal picture: a vantage point behind, on the
        heading within the scan's view (100-135 degrees either side) whose free corridor gains
        most straight back from the view, at most GOAL_RETREAT_M away (see GOAL_RETREAT_SCALE).
        False where none gains GOAL_RETREAT_MIN_M, or GOAL_RETREATS were made: back off instead."""
        scan = self.lidar.latest()
        if scan is None or self._retreats >= GOAL_RETREATS:
            return False
        fp = self.cfg.safety.footprint
        headings = np.radians(np.concatenate((np.arange(100.0, 136.0, 5.0), -np.arange(100.0, 136.0, 5.0))))
        free = corridor_free(scan_points(scan, fp, 8.0), headings, fp.half_width_m + 0.1, fp.front_m)
        d = np.minimum(free - 0.6, GOAL_RETREAT_M)
        gain = -d * np.cos(headings)
        k = int(np.argmax(gain))
        if gain[k] < GOAL_RETREAT_MIN_M:
            return False
        pose, way = self.odometry.pose, float(d[k])
        self._vantage = pose.to_odom(way * math.cos(headings[k]), way * math.sin(headings[k]))
        self._vantage_deadline = self._now + VANTAGE_SLACK_S + way / (0.5 * self.exit_search.cfg.speed_m_s)
        self._retreat = True
        self._retreats += 1
        log.info("goal_view_retreat", x=round(self._vantage[0], 2), y=round(self._vantage[1], 2),
                 gain_m=round(float(gain[k]), 2), retreats=self._retreats)
        return True

    def _back_to_goal_view(self) -> Twist | None:
        """The goal view seen larger than in the goal picture: back away from it (see goal_back_off)."""
        back = self._slow_back()
        twist, self._goal_backed = goal_back_off(
            self._goal_backed, abs(back.linear) * CYCLE_S, back, lambda: self._recovery_clear(back)
        )
        return twist

    def _near_echoes(self, scan: Scan) -> FloatArray:
        """The scan's echoes within 2 m, in the axle frame, computed once per scan: the passage
        test and every recovery move and turn check of the cycle read them."""
        if self._near is None or self._near[0] != scan.scan_number:
            self._near = (scan.scan_number, scan_points(scan, self.cfg.safety.footprint, 2.0))
        return self._near[1]

    def _recovery_clear(self, twist: Twist) -> bool:
        """A stuck recovery's move (reversing, turning in place) keeps the footprint off what the
        scanner sees now and what it saw on the way here (the rear it cannot see now); a reverse
        goes only onto floor that the scanner saw free (``RearMemory.reverse_ok``)."""
        pose = self.odometry.pose
        fp = self.cfg.safety.footprint
        pts = self.rear.points(pose)
        scan = self.lidar.latest()
        if scan is not None:
            pts = np.concatenate((pts, self._near_echoes(scan)))
        if not motion_clear(pts, twist.linear, twist.angular, RECOVERY_HORIZON_S, fp):
            return False
        return self.rear.reverse_ok(pose, twist.linear, twist.angular, RECOVERY_HORIZON_S, scan)

    def _unstick(self, desired: Twist, twist: Twist) -> Twist:
        """Stuck: the policy wants to move, avoidance or the field guard keep the robot standing (an
        obstacle between it and the target view, a pillar beside it while it must turn). Back off
        slowly, then turn toward avoidance's open heading, so the next cycles see a way round
        instead of standing until the leg time-out."""
        wants = abs(desired.linear) >= STUCK_SPEED or abs(desired.angular) >= STUCK_TURN
        self._recent.append(self.odometry.pose)
        commanded = abs(twist.linear) < STUCK_SPEED and abs(twist.angular) < STUCK_TURN
        # Standing is what the command says, or what the wheels did: creeping and twitching from
        # side to side on the spot is standing too (seed 1's warehouse-8 obstacles 10 faced dock-a's
        # pillar for 100 s at 0.01 m/s, the turn rate's sign changing every few cycles, so the count
        # never reached STUCK_CYCLES; so did moved 0 before a too-narrow gap, on 49654bb).
        # Only for a policy that wants to get somewhere: a turn in place that the field cuts to
        # slivers has its own ways out (make_room, goal_turn's long way round), and the recovery's
        # back-off every 10 s took them away (warehouse-4 obstacles episode 9, turning beside a box
        # in the dock, lost its goal).
        wheels = not commanded and abs(desired.linear) >= STUCK_SPEED and stalled(self._recent, STUCK_CYCLES)
        self._stuck = next_stuck_count(self._stuck, wants=wants, standing=commanded or wheels)
        self._stalled = self._stuck > 0 and (wheels or self._stalled)
        if (self._stuck == STUCK_CYCLES and not self._stalled and self._target_kind == "goal"
                and self._goal_est is not None):
            # Held standing by avoidance: the estimate is behind an obstacle or outside the room, a
            # wrong estimate. Not where the wheels alone say so: dithering in a tight spot on the
            # way to the right estimate dropped it, round after round (warehouse-8 moved 0 again).
            log.info("goal_estimate_unreachable")
            self._drop_goal_estimate()
        if self._stuck >= STUCK_CYCLES:
            phase = (self._stuck - STUCK_CYCLES) % (BACK_OFF_CYCLES + TURN_CYCLES)
            if phase < BACK_OFF_CYCLES:
                back = self._slow_back()
                if self._recovery_clear(back):
                    return back
                # Something the scanner saw on the way in is behind the robot now (a jamb it
                # just passed): no blind reversing into it; turn at once instead.
                log.info("back_off_blocked", cycles_left=BACK_OFF_CYCLES - phase)
                self._stuck += BACK_OFF_CYCLES - phase
            side = 1.0 if self._open_heading >= 0 else -1.0
            scan = self.lidar.latest()
            turns = [Twist(0.0, w * self.cfg.navigator.rotate_rad_s) for w in (side, -side)]
            free = [t for t in turns if self._recovery_clear(t)]
            for turn in free:  # toward the open heading, else the other way round
                if scan is None or field_guard(scan, turn, self.cfg.policy.avoidance,
                                               self.cfg.safety.footprint) == turn:
                    return turn
            if turns[1] in free:
                return turns[1]  # both turns swing the field onto something: the other way, as before
            return Twist()  # a turn either way would touch: stand (the leg's time-out takes over)
        return twist


def pick_vantage(cands: Sequence[tuple[float, float, tuple[float, float]]]) -> tuple[float, float] | None:
    """The search's next vantage point from (score: metres from where it looked, way there,
    place): the best-scoring one within VANTAGE_STEP_M; only where that is nearer than
    VANTAGE_NEW_M to where it looked, one farther down a corridor (``vantage_reaches``): the nearest
    at least VANTAGE_NEW_M from it, else the best-scoring. (So the corridor's far points change
    nothing where a 6 m step already leads somewhere new: warehouse-8 obstacles episode 4, entering
    the aisle from dock-a, found the wash doorway later on a 12 m vantage point, round the boxes.)"""
    near = [c for c in cands if c[1] <= VANTAGE_STEP_M]
    best = max(near, key=lambda c: c[0]) if near else None
    far = [c for c in cands if c[1] > VANTAGE_STEP_M]
    if far and (best is None or best[0] < VANTAGE_NEW_M):
        new = [c for c in far if c[0] >= VANTAGE_NEW_M]
        pick = min(new, key=lambda c: c[1]) if new else max(far, key=lambda c: c[0])
        if best is None or pick[0] > best[0]:
            best = pick
    return None if best is None else best[2]


def vantage_reaches(points: FloatArray, headings: FloatArray, free: FloatArray) -> list[tuple[float, float]]:
    """(heading, distance) of the places weighed as search vantage points (axle frame; ``free``:
    each heading's free corridor, ``points`` the echoes): on each heading with room,
    min(free - 0.6, VANTAGE_STEP_M); and where the way runs on as a corridor (the free span
    across it there narrower than VANTAGE_NARROW_M), every metre farther up to VANTAGE_FAR_M."""
    out: list[tuple[float, float]] = []
    for heading, f in zip(headings, free, strict=True):
        h, reach = float(heading), float(f) - 0.6
        if reach < 1.0:
            continue
        out.append((h, min(reach, VANTAGE_STEP_M)))
        if reach < VANTAGE_STEP_M + 1.0:
            continue
        span = span_across(points, VANTAGE_STEP_M * math.cos(h), VANTAGE_STEP_M * math.sin(h), h, 0.5)
        if span is not None and span[1] - span[0] <= VANTAGE_NARROW_M:
            farther = np.arange(VANTAGE_STEP_M + 1.0, min(reach, VANTAGE_FAR_M) + 1e-9, 1.0)
            out += [(h, float(d)) for d in farther]
    return out


def clear_of_doorway(
    desired: Twist, from_entry_m: float, echoes: Callable[[], npt.NDArray[np.float64]], sweep_m: float,
    ahead_clear: Callable[[Twist], bool],
) -> Twist:
    """The twist for a cycle just through a doorway (``from_entry_m`` from where the room began):
    a turn in place ``desired`` while an echo (``echoes()``, axle frame: the scan's and the
    remembered rear's, gathered only for such a turn, not on every tick) lies within the
    protective field's sweep ``sweep_m`` drives on into the room first, straight ahead, where
    ``ahead_clear`` lets it, until DOORWAY_CLEAR_M from the entry or clear.

    A reached rule fires as the axle passes the doorway's plane, and the search turn that followed
    swung the field onto the wall the robot had just come through: cut there, its back-off blocked
    by the box beside the jamb, the robot stood in warehouse-8 obstacles' storage doorway, 0.37 m
    past the wall, from 72 s to its time-out (episode 5)."""
    turn = desired.linear == 0.0 and desired.angular != 0.0
    if not turn or from_entry_m >= DOORWAY_CLEAR_M:
        return desired
    points = echoes()
    if points.shape[0] == 0 or not (np.hypot(points[:, 0], points[:, 1]) < sweep_m).any():
        return desired  # room for the whole turn
    ahead = Twist(DOORWAY_CLEAR_M_S, 0.0)
    if not ahead_clear(ahead):
        return desired  # no way on either: the turn, cut or not, and the stuck recovery as before
    return ahead


def make_room(
    turn: Twist, guarded: Twist, backed_m: float, step_m: float, back: Twist, back_clear: Callable[[], bool],
    *, turn_in_place: bool = True,
) -> tuple[Twist, float]:
    """The twist for a cycle whose command ``turn`` the field guard made ``guarded``, and the
    distance backed off so far for refused turns.

    A turn in place the field guard refuses (the protective field would sweep onto a corner beside
    the robot) is made room for: back off slowly (``back``, ``step_m`` a cycle, if ``back_clear``)
    until the turn is let through, MAKE_ROOM_M in all until a turn in place is let through again.
    The field's corners sweep a circle of about 0.9 m around the axle, so a few centimetres free it
    (warehouse-4 base episode 19 stood 15 s in front of a jamb, its turn toward the doorway
    refused, until the stuck recovery's back-off); beyond that the stuck recovery takes over. The
    allowance is for the distance backed, not for the way from where it began: turning to a goal's
    heading beside a wall, backing off and driving back to the goal went round for 100 s.

    The room is made only when the turn goes out as a turn in place: where the interlock allows none
    (``turn_in_place`` False: an echo inside the turning radius) the field's let-through turn becomes
    an arc, and renewing the allowance then shuttled the robot for 140 s between a shelf and a box,
    3 cm forward on the arc and 3.5 cm back each second, its blind rear touching the box 18 times
    (warehouse-8 obstacles episode 0)."""
    if guarded.linear == 0.0 and guarded.angular != 0.0:
        # a turn in place let through: the room was made, if the interlock lets it turn in place
        return guarded, 0.0 if turn_in_place else backed_m
    refused = turn.linear == 0.0 and turn.angular != 0.0 and guarded == Twist()
    if not refused or backed_m >= MAKE_ROOM_M or not back_clear():
        return guarded, backed_m
    return back, backed_m + step_m


def arc_for_turn(
    scan: Scan,
    twist: Twist,
    current: Twist,
    radius: float,
    max_speed: float,
    ac: AvoidanceConfig,
    fp: FootprintConfig,
    back_speed: float,
    back_clear: Callable[[Twist], bool],
) -> Twist:
    """``twist`` as the interlock will let it through while an echo is inside the turning radius
    ``radius`` (a jamb beside the robot in a doorway): no turn in place, only arcs no tighter than
    that radius.

    A turn in place becomes the tightest such arc forward (``max_speed`` at most, from ``current``
    through avoidance and the field guard); where there is no way forward, the same turn on a slow
    arc backwards (``back_speed``, negative) if ``back_clear`` passes it, since the scanner cannot
    see behind; else standing. Every other twist is cut to the radius as the interlock would cut it,
    so that what the stuck detector sees is what reaches the wheels (warehouse-4 base episode 19
    stood 120 s in a doorway, commanding a turn the interlock held at zero)."""
    if twist.linear == 0.0 and twist.angular != 0.0:
        w = twist.angular
        arc = Twist(min(abs(w) * radius, max_speed), w)
        twist = field_guard(scan, avoid(scan, arc, current, ac, fp).twist, ac, fp)
        if twist.linear == 0.0:
            # backwards, the heading turns the same way as the turn asked for
            back = Twist(back_speed, math.copysign(abs(back_speed) / radius, w))
            twist = back if back_clear(back) else Twist()
    w_max = abs(twist.linear) / radius
    if abs(twist.angular) > w_max:
        twist = Twist(twist.linear, math.copysign(w_max, twist.angular))
    return twist


def goal_turn(
    now: float, pose: OdomPose, yaw: float, turn: tuple[float, float, float] | None, cfg: SeekConfig
) -> tuple[Twist, tuple[float, float, float]]:
    """The twist turning in place to heading ``yaw``, and the turn's state (since, yaw then,
    direction): the short way, and the long way round where the short one stalls (under 0.1 rad
    gained in GOAL_TURN_STALL_S: a box within the protective field's sweep on that side, the field
    guard letting only slivers of the turn through). (What held warehouse-4 obstacles episode 13
    0.13 m from its goal for 120 s was the drive back to the estimate taking turns with this turn:
    GOAL_TURN_DRIFT_M; the long way round is the fallback, not seen firing in its replay.)"""
    err = wrap(yaw - pose.yaw)
    if turn is None:
        turn = (now, pose.yaw, 1.0 if err >= 0.0 else -1.0)
    elif now - turn[0] >= GOAL_TURN_STALL_S:
        # gained in the turn's own direction: the stuck recovery's turn the other way is no gain
        # (warehouse-8 dim episode 5 stood 0.14 m from its goal, its clockwise turn cut by a wall,
        # the recovery's 14 degrees anticlockwise kept it from going the long way, until time-out)
        stalled = turn[2] * wrap(pose.yaw - turn[1]) < 0.1
        turn = (now, pose.yaw, -turn[2] if stalled else turn[2])
    if turn[2] * err >= 0.0:  # the short way (again, once the long way is past half round)
        return turn_to(pose, yaw, cfg), turn
    return Twist(0.0, turn[2] * cfg.turn_rad_s), turn


def view_confirms_held_goal(
    away_m: float, yaw_error: float, match: MatchResult, policy: PolicyConfig
) -> bool:
    """With no fresh estimate, the robot stands on the held goal estimate (``away_m`` from it by
    odometry, facing its heading to ``yaw_error``) and the view agrees: it scores GOAL_M_S_AT (the
    caller checks), the goal view is as large as in the picture (keypoint scale ratio within
    goal_scale_tol of 1, either way) and ahead (goal_bearing_deg).

    A goal picture looking far down a room gives its estimates from afar only: at the goal, few of
    its matches have depth in range, no fresh estimate comes, and the held one was refuted as stale
    where it was right (warehouse-4 base episode 0 stood 0.24 m and then 0.46 m from its goal). On
    the w4 goal views rendered near and off their poses (+-8 deg), the view alone at m_s >= 0.25
    takes 196 of 240 poses within 0.3 m and 5 of 240 at 0.6-1.5 m; here only where homing put the
    goal, and the image-only rule (m_s >= policy.goal_m_s) takes 140 and 1."""
    if away_m > GOAL_POS_TOL_M or abs(yaw_error) > GOAL_YAW_TOL_RAD:
        return False
    if not abs(match.scale_ratio - 1.0) <= policy.goal_scale_tol:  # NaN fails too
        return False
    return abs(bearing(match, policy)) <= math.radians(policy.goal_bearing_deg)  # NaN fails too


def homing_drives_on(away_m: float, there: bool, cut: bool = False) -> bool:
    """Homing drives on to the goal estimate ``away_m`` off: until GOAL_ARRIVE_M from it, and, once
    ``there`` (turning to its heading or turned), only when it has moved past GOAL_SETTLE_M, not
    for the drift of the turn or a refinement of the estimate. An estimate that close counts as
    reached too where the drive there was ``cut``: it began with a turn in place that a wall cut
    again and again while the robot stood 0.14 m from its goal (warehouse-8 dim episode 5).
    (Taking every estimate that close and aside as reached stopped warehouse-8 base episode 5
    0.22 m off, where the goal view, its depth out of range, gave no estimate to confirm it, and
    the held one was refuted as stale.)"""
    return away_m > (GOAL_SETTLE_M if there or cut else GOAL_ARRIVE_M)


def final_goal_yaw(held: GoalEstimate, fresh: GoalEstimate | None, agree_m: float) -> float:
    """The heading to turn to at the goal estimate ``held``: the ``fresh`` estimate's (this frame's)
    where it agrees with the held one within ``agree_m``, since the stop rule judges the heading by
    the fresh one; else the held one's.

    The held heading is a median over estimates from up to a few metres off. At the goal the fresh
    one differed from it by 8 degrees, the turn ended within GOAL_YAW_TOL_RAD of the held heading,
    and the stop rule, 8.1 degrees off by the fresh one, never took it (warehouse-4 obstacles
    episode 9: m_s 0.16 at 157 degrees, 0.42 at the goal's 165)."""
    if fresh is not None and math.hypot(fresh.x - held.x, fresh.y - held.y) <= agree_m:
        return fresh.yaw
    return held.yaw


def goal_estimate_verdict(now: float, arrived: float, last_estimate_t: float | None) -> str | None:
    """At homing's goal estimate, facing its way since ``arrived``: "stale" when no estimate has
    come for GOAL_STALE_S, counted from the later of arriving and the last estimate; "unconfirmed"
    after GOAL_REFUTE_S there without the stop rule taking it; else None (wait).

    The staleness counts from the arrival too because the turn to the goal's heading looks away
    from the goal view: the last estimate is from before the turn. Counted from that estimate
    alone, a 120-degree turn at 0.6 rad/s ended stale, and the right estimate, 0.2 m from the
    goal, was refuted and its place with it (warehouse-4 base episode 0 then wandered the packing
    room to its time-out, 1.5 m from the goal)."""
    since = arrived if last_estimate_t is None else max(arrived, last_estimate_t)
    if now - since >= GOAL_STALE_S:
        return "stale"
    if now - arrived >= GOAL_REFUTE_S:
        return "unconfirmed"
    return None


def goal_back_off(
    backed_m: float, step_m: float, back: Twist, back_clear: Callable[[], bool]
) -> tuple[Twist | None, float]:
    """The twist for a cycle that sees the goal view in sight but larger than in the goal picture
    (keypoint scale ratio above 1 + goal_scale_tol), and the distance backed off so far for this
    goal target.

    The robot stands between the goal and the scene it looks at, and closing in would take it
    farther (warehouse-4 base episode 19 drove 1 m from its goal back into the office doorway, its
    scale ratio rising from 1.18 to 1.32): back off slowly (``back``, ``step_m`` a cycle) where
    ``back_clear``, GOAL_BACK_M in all. None once that is spent or the rear is not clear: the
    caller closes in as before, since standing there instead would want nothing and no stuck
    recovery would run. (Session 10 took such standing for the cause of warehouse-8 base episode
    12; the replay showed homing's goal jumping between wrong solves: see GoalHoming.fused.)"""
    if backed_m >= GOAL_BACK_M or not back_clear():
        return None, backed_m
    return back, backed_m + step_m


def stalled(recent: Sequence[OdomPose], cycles: int) -> bool:
    """Over the last ``cycles`` odometry poses the robot moved less than STALL_M and turned less
    than STALL_RAD, net."""
    if len(recent) < cycles:
        return False
    a, b = recent[-cycles], recent[-1]
    return math.hypot(b.x - a.x, b.y - a.y) < STALL_M and abs(wrap(b.yaw - a.yaw)) < STALL_RAD


def next_stuck_count(count: int, *, wants: bool, standing: bool) -> int:
    """Cycles the robot has been stuck: standing while the policy wants it to move. From
    ``STUCK_CYCLES`` on, ``_unstick`` runs recovery rounds (back off, then turn); a round once begun
    is finished even if avoidance offers a move meanwhile, and only a move at a round's last cycle
    ends the recovery. (Avoidance offering a creep for one cycle after the first turn step is the
    same corner again: warehouse-4 obstacles episode 6 stood 40 s beside the packing table's corner,
    every recovery cut short after 0.1 s of its turn.)"""
    if not wants:
        return 0
    if count >= STUCK_CYCLES:
        round_len = BACK_OFF_CYCLES + TURN_CYCLES
        if (count - STUCK_CYCLES) % round_len != round_len - 1:
            return count + 1
    return count + 1 if standing else 0


def _edge_key(target: Target) -> tuple[str, str]:
    """The edge a transit target crosses (src, dst); ("", "") for the goal."""
    e = target.edge
    return (e.src, e.dst) if target.kind == "transit" and e is not None else ("", "")


def _source_room(target: Target) -> str:
    """The room a transit target leads out of ("" for the goal)."""
    return _edge_key(target)[0]


def _describe(target: Target | None) -> str:
    if target is None:
        return ""
    if target.kind == "goal":
        return f"goal {target.images[0] if target.images else ''} in {target.room}"
    return f"transit {target.edge}" if target.edge is not None else f"transit from {target.room}"


# ------------------------------------------------------------------------------ sim mission


@dataclass
class MissionResult:
    success: bool  # a declared stop at the goal within 0.5 m of the goal pose
    declared: bool
    final_state: str
    reason: str
    sim_time_s: float
    distance_to_goal_m: float
    path_length_m: float
    collisions: int
    interlock_stops: int
    replans: int
    trajectory: list[tuple[float, float, float, str]] = field(default_factory=list)  # t, x, y, state
    transitions: list[tuple[float, str, str, str, str]] = field(default_factory=list)
    tick_ms: list[float] = field(default_factory=list)
    goal_room: str = ""
    final_room: str = ""
    faults: list[tuple[float, str]] = field(default_factory=list)  # t, reason: each time it entered fault


def run_sim_mission(
    cfg: Config,
    map_dir: Path,
    *,
    world: str,
    variant: str | None,
    start: str | Pose2D | None,
    goal_image: npt.NDArray[np.uint8] | None = None,
    goal_image_id: str | None = None,
    goal_pose: tuple[float, float] | None = None,
    max_time_s: float = 300.0,
    control_period_s: float = 0.1,
    on_cycle: Callable[[CycleReport], None] | None = None,
    seed: int = 0,
    events: Sequence[tuple[float, Callable[[SimRig], None]]] = (),
    probe: Callable[[SimRig, CycleReport], None] | None = None,
) -> MissionResult:
    """Run one mission in lock-step: the robot starts at ``start`` and must reach the place in
    ``goal_image`` (a picture, resolved to a room by RoomNet and matching) or, for tests, the map
    image ``goal_image_id``. ``events`` are (time, action) pairs applied to the rig on the way
    (kidnapping the robot, injecting faults: ``app.faults.fault_events``). ``probe(rig, report)``
    runs after every cycle (tests and the fault demo look at the emulated drives there)."""
    from app.goal import goal_from_map_image, resolve_goal
    from app.topomap import load_map
    from hal.config import CameraConfig
    from hal.sim.rig import SimRig, wait_until

    topomap = load_map(map_dir)
    # One onnxruntime thread: two threads may sum in another order from run to run, and a lock-step
    # mission must be repeatable.
    perception = Perception.load(map_dir, threads=1)
    if goal_image is not None:
        goal = resolve_goal(
            goal_image, topomap, perception, FeatureMatcher(cfg.matching), m_s_min=cfg.navigator.goal_m_s_min
        )
        perception.reset()
    elif goal_image_id is not None:
        goal = goal_from_map_image(topomap, goal_image_id)
    else:
        raise ValueError("give goal_image or goal_image_id")
    pending = sorted(events, key=lambda e: e[0])
    with SimRig(world, variant=variant, start=start, seed=seed) as rig:
        kin = DiffDrive.from_config(rig.drive_cfg)
        raw_drive = rig.open_drive()
        lidar = rig.open_lidar()
        camera = rig.open_camera(CameraConfig(backend="sim", width=320, height=240, depth=True))
        interlock = SafetyInterlock(raw_drive, lidar, cfg.safety, kinematics=kin, clock=rig.now)
        interlock.enable()
        wait_until(rig, lambda: interlock.update(rig.now()).enabled, 2.0)
        loop = ControlLoop(
            cfg, topomap, perception, camera, lidar, interlock, kin, lockstep=True,
            drive_fault_reset_s=DRIVE_FAULT_RESET_S,
            perception_hook=lambda now: _perception_returns(rig, now),
        )
        loop.request_goal(goal)
        steps = max(1, round(control_period_s / rig.sim.dt))
        result = MissionResult(False, False, "", "", 0.0, math.inf, 0.0, 0, 0, 0)
        t_start = rig.now()
        last = (rig.pose.x, rig.pose.y)
        while rig.now() - t_start < max_time_s:
            while pending and rig.now() - t_start >= pending[0][0]:
                pending.pop(0)[1](rig)
                last = (rig.pose.x, rig.pose.y)  # a kidnapping is no path driven
            report = loop.tick(rig.now())
            result.tick_ms.append(report.timings_ms.get("total", 0.0))
            p = rig.pose
            result.trajectory.append((rig.now(), p.x, p.y, report.state))
            result.path_length_m += math.hypot(p.x - last[0], p.y - last[1])
            last = (p.x, p.y)
            entered = len(result.trajectory) < 2 or result.trajectory[-2][3] != "fault"
            if report.state == "fault" and entered:
                result.faults.append((report.now, report.reason))
            if on_cycle is not None:
                on_cycle(report)
            if probe is not None:
                probe(rig, report)
            status = loop.navigator.status
            if status.declared_stop or report.state in ("stopped",):
                break
            for _ in range(steps):
                rig.step()
        status = loop.navigator.status
        result.declared = status.declared_stop
        result.final_state = status.state
        result.reason = status.reason
        result.sim_time_s = rig.now() - t_start
        result.collisions = rig.sim.collisions
        result.interlock_stops = interlock.status(rig.now()).stops
        result.transitions = [(r.time, r.source, r.dest, r.trigger, r.reason) for r in loop.navigator.history]
        result.replans = sum(1 for r in loop.navigator.history if r.dest == "replan")
        if goal_pose is not None:
            result.distance_to_goal_m = math.hypot(rig.pose.x - goal_pose[0], rig.pose.y - goal_pose[1])
            result.success = result.declared and result.distance_to_goal_m <= 0.5
        else:  # no goal pose known (map images carry none): a declared stop in the goal's room
            result.success = result.declared and rig.room() == goal.room
        result.goal_room = goal.room
        result.final_room = rig.room() or ""
        interlock.stop()
        interlock.update(rig.now())
    return result


def _perception_returns(rig: SimRig, now: float) -> float:
    """Lock-step: a stall asked for on the rig (``compute_stall_s``) happens here, inside the
    perception step: the world and the drives go on for that long while the loop commands nothing."""
    stall, rig.compute_stall_s = rig.compute_stall_s, 0.0
    if stall <= 0.0:
        return now
    log.warning("perception_stalled", seconds=stall, t=round(now, 2))
    return rig.advance(stall)


__all__ = ["ControlLoop", "CycleReport", "MissionResult", "next_stuck_count", "run_sim_mission"]
