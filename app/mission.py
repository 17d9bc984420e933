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
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from app.avoidance import avoid
from app.config import Config
from app.goal import Goal
from app.log import get_logger
from app.matching import FeatureMatcher, ImageFeatures, MatchResult
from app.navigator import Mode, NavCommand, Navigator, Observation, Target, TargetReport
from app.perception import Perception, RoomEstimate
from app.policy import GoalRule, ScoreTracker, SearchAction, SearchBehaviour, bearing, visual_twist
from app.safety import SafetyInterlock, SafetyState
from app.topomap import TopoMap
from hal.diffdrive import DiffDrive
from hal.types import Camera, HalTimeout, Lidar, Scan, Twist

log = get_logger(__name__)
# Stuck detection while seeking (cycles at the 10 Hz control rate).
STUCK_SPEED = 0.02  # m/s: slower than this counts as standing
STUCK_TURN = 0.05  # rad/s
STUCK_CYCLES = 30  # 3 s standing while the policy wants to move
BACK_OFF_CYCLES = 15  # then 1.5 s of slow reversing ...
TURN_CYCLES = 20  # ... and 2 s turning toward the open heading, repeated while still stuck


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
        yaw: Callable[[], float],
    ) -> None:
        self.cfg = cfg
        self.topomap = topomap
        self.perception = perception
        self.camera = camera
        self.lidar = lidar
        self.drive = drive
        self.kin = kinematics
        self.lockstep = lockstep
        self._yaw = yaw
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
        self._last_bearing: float | None = None
        self._pending: dict[str, Any] = {}
        self._stuck = 0  # consecutive seek cycles in which avoidance kept the robot standing

    # ------------------------------------------------------------------------- requests

    def request_goal(self, goal: Goal) -> None:
        self._pending["goal"] = goal
        self._goal_features = self.matcher.describe(goal.image) if goal.image is not None else None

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
        self._target_id = target.id
        self.tracker.reset()
        self.search.reset(now)
        self.goal_rule.reset()
        self._last_bearing = None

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
        search = self.search.update(now, decision.identified, self._last_bearing)
        reached = decision.state.name == "REACHED"
        if target.kind == "goal":
            reached = self.goal_rule.update(now, match).at_goal
        report = TargetReport(
            target.id,
            match.m_s,
            identified=decision.identified,
            reached=reached,
            searching=search.action is SearchAction.TURN,
            exhausted=search.action is SearchAction.INIT_ROTATE,
        )
        return report, match, (decision, search)

    def tick(self, now: float) -> CycleReport:
        t0 = time.perf_counter()
        timings: dict[str, float] = {}
        stale: list[str] = []
        estimate: RoomEstimate | None = None
        query: ImageFeatures | None = None
        try:
            frame = self.camera.read(timeout=0.5)
        except HalTimeout:
            frame = None
            stale.append("camera")
        if frame is not None:
            estimate = self.perception.step(frame)
            t1 = time.perf_counter()
            timings["perception"] = (t1 - t0) * 1e3
            query = self.matcher.describe(frame.color)
            timings["features"] = (time.perf_counter() - t1) * 1e3
        safety = self.drive.poll(now) if self.lockstep else self.drive.status(now)
        wheels = self.drive.update(now)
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
            yaw=self._yaw(),
            drive_fault=wheels.fault or None,
            stale=tuple(stale),
            safety_fault=safety.reason if safety.reason.startswith("scanner") else None,
            safety_stop=safety.state is SafetyState.STOPPED,
            goal=self._pending.pop("goal", None),
            stop=bool(self._pending.pop("stop", False)),
            resume=bool(self._pending.pop("resume", False)),
            cancel=bool(self._pending.pop("cancel", False)),
        )
        cmd = self.navigator.tick(obs, now)
        self._command = cmd
        twist = self._twist_for(cmd, match, extras)
        self.drive.command(*self.kin.to_wheels(twist))
        self._twist = twist
        timings["total"] = (time.perf_counter() - t0) * 1e3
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
        )

    def _twist_for(self, cmd: NavCommand, match: MatchResult | None, extras: Any) -> Twist:
        if cmd.twist is not None:
            return cmd.twist
        if match is None or extras is None:
            return Twist()
        decision, search = extras
        if cmd.mode is Mode.SEARCH or search.action is SearchAction.TURN:
            return search.twist
        desired = visual_twist(match, decision, self.cfg.policy)
        scan = self.lidar.latest()
        if scan is None or desired.linear <= 0:
            return desired
        return self._avoid(scan, desired)

    def _avoid(self, scan: Scan, desired: Twist) -> Twist:
        result = avoid(scan, desired, self._twist, self.cfg.policy.avoidance, self.cfg.safety.footprint)
        twist = result.twist
        # Stuck: the policy wants to go, avoidance keeps the robot standing (an obstacle between it
        # and the target view). Back off slowly, then turn toward avoidance's open heading, so the
        # next cycles see a way round instead of standing still until the leg time-out.
        if desired.linear > 0 and abs(twist.linear) < STUCK_SPEED and abs(twist.angular) < STUCK_TURN:
            self._stuck += 1
        else:
            self._stuck = 0
        if self._stuck >= STUCK_CYCLES:
            phase = (self._stuck - STUCK_CYCLES) % (BACK_OFF_CYCLES + TURN_CYCLES)
            if phase < BACK_OFF_CYCLES:
                return Twist(-0.5 * self.cfg.safety.max_reverse_m_s, 0.0)
            side = 1.0 if result.heading_rad >= 0 else -1.0
            return Twist(0.0, side * self.cfg.navigator.rotate_rad_s)
        return twist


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


def run_sim_mission(
    cfg: Config,
    map_dir: Path,
    *,
    world: str,
    variant: str | None,
    start: str | None,
    goal_image_id: str,
    goal_pose: tuple[float, float] | None = None,
    max_time_s: float = 300.0,
    control_period_s: float = 0.1,
    on_cycle: Callable[[CycleReport], None] | None = None,
    seed: int = 0,
) -> MissionResult:
    """Run one mission in lock-step: the robot starts at ``start`` and must find ``goal_image_id``."""
    from app.goal import goal_from_map_image
    from app.topomap import load_map
    from hal.config import CameraConfig
    from hal.sim.rig import SimRig, wait_until

    topomap = load_map(map_dir)
    # One onnxruntime thread: two threads may sum in another order from run to run, and a lock-step
    # mission must be repeatable.
    perception = Perception.load(map_dir, threads=1)
    goal = goal_from_map_image(topomap, goal_image_id)
    with SimRig(world, variant=variant, start=start, seed=seed) as rig:
        kin = DiffDrive.from_config(rig.drive_cfg)
        raw_drive = rig.open_drive()
        lidar = rig.open_lidar()
        camera = rig.open_camera(CameraConfig(backend="sim", width=320, height=240))
        interlock = SafetyInterlock(raw_drive, lidar, cfg.safety, kinematics=kin, clock=rig.now)
        interlock.enable()
        wait_until(rig, lambda: interlock.update(rig.now()).enabled, 2.0)
        yaw0 = {"yaw": 0.0, "last": rig.pose.yaw}

        def odometry_yaw() -> float:  # unwrapped heading: init_rotate counts full turns
            cur = rig.pose.yaw
            d = (cur - yaw0["last"] + math.pi) % (2 * math.pi) - math.pi
            yaw0["yaw"] += d
            yaw0["last"] = cur
            return yaw0["yaw"]

        loop = ControlLoop(
            cfg, topomap, perception, camera, lidar, interlock, kin, lockstep=True, yaw=odometry_yaw
        )
        loop.request_goal(goal)
        steps = max(1, round(control_period_s / rig.sim.dt))
        result = MissionResult(False, False, "", "", 0.0, math.inf, 0.0, 0, 0, 0)
        t_start = rig.now()
        last = (rig.pose.x, rig.pose.y)
        while rig.now() - t_start < max_time_s:
            report = loop.tick(rig.now())
            result.tick_ms.append(report.timings_ms.get("total", 0.0))
            p = rig.pose
            result.trajectory.append((rig.now(), p.x, p.y, report.state))
            result.path_length_m += math.hypot(p.x - last[0], p.y - last[1])
            last = (p.x, p.y)
            if on_cycle is not None:
                on_cycle(report)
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


__all__ = ["ControlLoop", "CycleReport", "MissionResult", "run_sim_mission"]
