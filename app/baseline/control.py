"""The baseline's control cycle: localise, plan, follow, guard.

One ``BaselineLoop.tick(now)``, at the same 10 Hz and through the same parts as roomnav's
``ControlLoop`` below its policy:

    drives' position feedback -> wheel odometry --+
    S300 scan ------------------------------------+--> Localiser (MCL) -> map pose estimate
    scan + estimate -> obstacle layer (what the map lacks) -> A* replan when it blocks the path
    estimate -> PathFollower (pure pursuit on the A* path) -> twist
    twist -> protective-field guard (app.avoidance.field_guard) -> SafetyInterlock -> drives

Obstacles are avoided the way Nav2 avoids them: on the plan. Echoes the map does not explain are
marked in the planner's obstacle layer, and a path the marks block is replanned (at most once a
second); the path keeps ``inflation_m`` from everything, wide enough that the scanner's protective
field (0.43 m each side with the guard's margin) stays clear beside it. app.avoidance's dynamic
window is not used: on a path that grazes a doorway its clearance cost keeps the robot standing
(app.mission skips it in doorways too), and with the pure-pursuit twist as reference it dithers
in front of a gap (measured). Stuck anyway (the follower wants to move, the guard keeps the robot
standing for 3 s): back off slowly, then replan, the recovery of Nav2's behaviour tree.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

from app.avoidance import field_guard, scan_points
from app.baseline.follower import FollowerConfig, FollowPhase, PathFollower
from app.baseline.likelihood import LikelihoodConfig
from app.baseline.occupancy import OccupancyMap
from app.baseline.particles import FilterConfig, Localiser, PoseEstimate
from app.baseline.planner import ObstacleLayer, PathPlanner, PlannerConfig
from app.config import Config
from app.log import get_logger
from app.mission import DRIVE_FAULT_RESET_S
from app.odometry import WheelOdometry
from app.safety import SafetyInterlock
from hal.diffdrive import DiffDrive
from hal.sim.geometry import Pose2D
from hal.types import Lidar, Scan, Twist

__all__ = ["BASELINE_STATE_COLOURS", "BaselineConfig", "BaselineCycle", "BaselineLoop"]

log = get_logger(__name__)

# trajectory plots (app.demo.STATE_COLOURS has roomnav's states)
BASELINE_STATE_COLOURS: dict[str, tuple[int, int, int]] = {
    "follow_path": (0, 90, 220),
    "align_goal": (0, 160, 60),
    "recovery": (240, 60, 140),
    "goal_reached": (0, 120, 0),
    "failed": (220, 0, 0),
    "fault": (220, 0, 0),
}
LOOK_AHEAD_M = 3.0  # the obstacle layer is checked against this much of the path ahead
MAX_COSTMAP_CLEARS = 5  # "no path" clears the obstacle layer at most this often, then the mission fails
REPLAN_MIN_S = 1.0  # at most one replan a second for obstacles (Nav2 replans at 1 Hz)
STUCK_SPEED = 0.02  # m/s: slower than this counts as standing (as app.mission)
STUCK_TURN = 0.05  # rad/s
STUCK_CYCLES = 30  # 3 s standing while the follower wants to move
BACK_OFF_CYCLES = 15  # then 1.5 s reversing slowly, then a new plan
ALIGN_BLOCKED_CYCLES = 20  # 2 s: the final turn to the goal's heading cannot be made


@dataclass(frozen=True, slots=True)
class BaselineConfig:
    """Everything the classical baseline is tuned by (docs/baseline.md)."""

    filter: FilterConfig = field(default_factory=FilterConfig)
    likelihood: LikelihoodConfig = field(default_factory=LikelihoodConfig)
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    follower: FollowerConfig = field(default_factory=FollowerConfig)


@dataclass(frozen=True, slots=True)
class BaselineCycle:
    """What one cycle did."""

    now: float
    state: str  # follow_path, align_goal, recovery, goal_reached, failed
    reason: str
    pose: Pose2D  # the estimated map pose
    twist: Twist
    safety: str
    timings_ms: dict[str, float]


class BaselineLoop:
    """MCL + A* + pure pursuit + the field guard, one cycle per tick; see the module docstring."""

    def __init__(
        self,
        cfg: Config,
        baseline: BaselineConfig,
        occupancy: OccupancyMap,
        lidar: Lidar,
        drive: SafetyInterlock,
        kinematics: DiffDrive,
        goal: Pose2D,
        *,
        seed: int = 0,
    ) -> None:
        self.cfg = cfg
        self.baseline = baseline
        self.lidar = lidar
        self.drive = drive
        self.kin = kinematics
        self.goal = goal
        self.odometry = WheelOdometry(kinematics)
        self.localiser = Localiser(
            occupancy, scanner_x_m=cfg.safety.footprint.scanner_x_m, filter_cfg=baseline.filter,
            likelihood_cfg=baseline.likelihood, seed=seed,
        )
        self.planner = PathPlanner(occupancy, baseline.planner)
        self.obstacles = ObstacleLayer(self.planner)
        self._last_scan = -1
        self._planned_at = -math.inf
        self.follower: PathFollower | None = None
        self.path: list[tuple[float, float]] = []
        self.state = "follow_path"
        self.reason = ""
        self.replans = 0
        self.costmap_clears = 0
        self.declared = False
        self._twist = Twist()
        self._stuck = 0
        self._align_blocked = 0
        self._fault_reset_at: float | None = None
        self._started = False

    def start(self, initial_pose: Pose2D) -> None:
        """The operator's initial pose (the odometry starts where the drives are now)."""
        self.localiser.set_initial_pose(initial_pose, self.odometry.update(self.drive.state()))
        self._started = True

    @property
    def estimate(self) -> PoseEstimate | None:
        return self.localiser.estimate

    def _plan(self, pose: Pose2D, why: str, now: float) -> bool:
        self._planned_at = now
        self.planner.set_obstacles(self.obstacles.marks)
        path = self.planner.plan((pose.x, pose.y), (self.goal.x, self.goal.y))
        while path is None and self.obstacles.marks.any() and self.costmap_clears < MAX_COSTMAP_CLEARS:
            # Nav2's recovery for a planner that finds no way: clear the obstacle layer and plan on
            # the map again (marks smeared by a few centimetres of localisation error close a gap
            # the robot fits through); what is really in the way is marked again as it comes in view
            self.costmap_clears += 1
            log.info("baseline_clear_obstacles", marks=int(self.obstacles.marks.sum()), x=round(pose.x, 2),
                     y=round(pose.y, 2))
            self.obstacles.clear()
            self.planner.set_obstacles(None)
            path = self.planner.plan((pose.x, pose.y), (self.goal.x, self.goal.y))
        if path is None:
            self.state, self.reason = "failed", f"no path from ({pose.x:.2f}, {pose.y:.2f}) to the goal"
            return False
        if self.follower is not None:
            self.replans += 1
        self.path = path
        self.follower = PathFollower(path, self.goal, self.baseline.follower)
        log.info("baseline_plan", why=why, points=len(path), x=round(pose.x, 2), y=round(pose.y, 2))
        return True

    def tick(self, now: float) -> BaselineCycle:
        if not self._started:
            raise RuntimeError("start() with the initial pose first")
        t0 = time.perf_counter()
        timings: dict[str, float] = {}
        safety = self.drive.poll(now)
        wheels = self.drive.update(now)
        odom = self.odometry.update(wheels)
        t1 = time.perf_counter()
        timings["drive_in"] = (t1 - t0) * 1e3
        scan = self.lidar.latest()
        pose = self.localiser.update(odom, scan)
        t2 = time.perf_counter()
        timings["localise"] = (t2 - t1) * 1e3
        twist = Twist()
        if self.state not in ("failed", "goal_reached"):
            twist = self._navigate(pose, now, wheels.fault or "")
        t3 = time.perf_counter()
        timings["plan+follow"] = (t3 - t2) * 1e3
        self.drive.command(*self.kin.to_wheels(twist))
        self._twist = twist
        timings["total"] = (time.perf_counter() - t0) * 1e3
        return BaselineCycle(now, self.state, self.reason, pose, twist, safety.state.value, timings)

    def _navigate(self, pose: Pose2D, now: float, fault: str) -> Twist:
        if fault:
            self.state, self.reason = "fault", f"drive fault: {fault}"
            # as app.mission's simulated missions: a CiA-402 fault reset a moment after the fault
            # appears and again while it lasts; the interlock re-enables the drives once it is clear
            if self._fault_reset_at is None:
                self._fault_reset_at = now + DRIVE_FAULT_RESET_S
            elif now >= self._fault_reset_at - 1e-6:
                self._fault_reset_at = now + DRIVE_FAULT_RESET_S
                log.info("drive_fault_reset", fault=fault, t=round(now, 2))
                self.drive.fault_reset()
            return Twist()
        self._fault_reset_at = None
        if self.state == "fault":
            self.state, self.reason = "follow_path", "drive fault cleared"
        if self.follower is None and not self._plan(pose, "start", now):
            return Twist()
        assert self.follower is not None
        self._observe(self.lidar.latest(), pose, now)
        if self.state == "failed":  # the replan for an obstacle found no way
            return Twist()
        off = self.follower.off_path
        off_path = self.follower.phase is FollowPhase.FOLLOW and off > self.baseline.follower.off_path_m
        if off_path and not self._plan(pose, f"{off:.2f} m off the path", now):
            return Twist()
        desired = self.follower.twist(pose)
        phase = self.follower.phase
        if phase is FollowPhase.DONE:
            self.state = "goal_reached"
            short = self.follower.held_short
            if short is None:
                tol = self.baseline.follower.xy_tolerance_m
                self.reason = f"estimate within {tol:.2f} m of the goal pose"
            else:
                self.reason = f"estimate {short:.2f} m from the goal pose, held short by the protective field"
            self.declared = True
            return Twist()
        self.state = phase.value
        twist = self._guard(desired, pose)
        if phase is FollowPhase.ALIGN:
            return self._align(desired, twist)
        return self._unstick(desired, twist, pose, now)

    def _align(self, desired: Twist, twist: Twist) -> Twist:
        """The turn to the goal's yaw, unless the protective-field guard holds it for ALIGN_BLOCKED_CYCLES:
        then the stop is declared at the goal position, heading as it is."""
        blocked = abs(desired.angular) >= STUCK_TURN and abs(twist.angular) < STUCK_TURN
        self._align_blocked = self._align_blocked + 1 if blocked else 0
        if self._align_blocked >= ALIGN_BLOCKED_CYCLES and self.follower is not None:
            self.follower.declare()
            self.state, self.declared = "goal_reached", True
            self.reason = "at the goal position; the turn to its heading is blocked"
            return Twist()
        return twist

    def _observe(self, scan: Scan | None, pose: Pose2D, now: float) -> None:
        """A new scan into the obstacle layer; a replan when what it marked lies on the path ahead."""
        if scan is None or scan.scan_number == self._last_scan or self.follower is None:
            return
        self._last_scan = scan.scan_number
        fp = self.cfg.safety.footprint
        pts = scan_points(scan, fp, thin=2)
        c, s = math.cos(pose.yaw), math.sin(pose.yaw)
        ex = pose.x + c * pts[:, 0] - s * pts[:, 1]
        ey = pose.y + s * pts[:, 0] + c * pts[:, 1]
        self.obstacles.update(pose.transform(fp.scanner_x_m, 0.0), ex, ey)
        ahead = self.follower.ahead(LOOK_AHEAD_M)
        path = self.follower.points
        start, goal = (float(path[0, 0]), float(path[0, 1])), (self.goal.x, self.goal.y)
        clearance = self.planner.required_clearance(ahead, start, goal)  # what the plan was made with
        if now - self._planned_at >= REPLAN_MIN_S and self.obstacles.blocks(ahead, clearance):
            self._plan(pose, "unmapped obstacle on the path", now)

    def _guard(self, desired: Twist, pose: Pose2D) -> Twist:
        scan = self.lidar.latest()
        if scan is None:
            return desired
        avoidance, footprint = self.cfg.policy.avoidance, self.cfg.safety.footprint
        guarded = field_guard(scan, desired, avoidance, footprint)
        if desired.linear > 0 and guarded.linear < STUCK_SPEED and self.follower is not None:
            # Cutting a corner into a doorway brings a jamb into the protective field: line up with
            # the path on the spot (Regulated Pure Pursuit's rotate-to-heading), then go on.
            turn = self.follower.line_up(pose)
            if turn is not None:
                return field_guard(scan, turn, avoidance, footprint)
        return guarded

    def _unstick(self, desired: Twist, twist: Twist, pose: Pose2D, now: float) -> Twist:
        wants = abs(desired.linear) >= STUCK_SPEED or abs(desired.angular) >= STUCK_TURN
        standing = abs(twist.linear) < STUCK_SPEED and abs(twist.angular) < STUCK_TURN
        if self._stuck >= STUCK_CYCLES or (wants and standing):
            self._stuck += 1
        else:
            self._stuck = 0
        if self._stuck < STUCK_CYCLES:
            return twist
        phase = self._stuck - STUCK_CYCLES
        if phase == 0:
            log.info("baseline_stuck", x=round(pose.x, 2), y=round(pose.y, 2))
            if self.follower is not None and self.follower.accept_position(pose):
                self._stuck = 0
                self.state = FollowPhase.ALIGN.value
                return Twist()
        self.state = "recovery"
        if phase < BACK_OFF_CYCLES:
            return Twist(-0.5 * self.cfg.safety.max_reverse_m_s, 0.0)
        self._stuck = 0
        self._plan(pose, "stuck recovery", now)
        return Twist()
