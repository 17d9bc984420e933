"""Simulated mapping drives through the real drivers, recorded to MCAP (docs/recording-format.md).

``drive_route(rig, route, recorder=...)`` drives the simulated robot as the robot's own software
would: the drives are enabled through the real CiA-402 client (on the rig's virtual CAN bus),
each control cycle turns a twist into wheel speeds with ``hal.diffdrive.DiffDrive`` and sends
them with ``drive.command`` / ``drive.update``, scans come from the real S300 reader parsing the
scanner emulator's telegrams, frames are rendered from the robot's camera. What is recorded:

- frames (JPEG) every ``frame_period_s`` (10 Hz) with the ground-truth room label on change,
  source ``sim`` (``rig.room()``: the room holding the robot's true centre);
- every scan the reader parsed;
- wheel odometry dead-reckoned from the drives' feedback (what the client reports, in wheel
  rad), so it drifts from the truth by the simulated slip, as a real robot's does; the odometry
  frame is the world frame at the drive's first pose, so plots of both line up;
- every wheel state (power state, velocities, faults) the client returned.

A route is waypoints (followed on the true pose by ``hal.sim.robot.WaypointFollower``: this is
a scripted mapping drive, not navigation) and/or timed twist segments, in order. A drive fault
or a collision ends the drive (``stop_on_collision``) and is in the result, never hidden.
Lock-step only: same rig seed and route -> the same trajectory and bit-identical recordings
(apart from the wall-clock start in the metadata).
"""

from __future__ import annotations

import json
import math
import time
import tomllib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

from app.log import get_logger
from hal.config import CameraConfig
from hal.diffdrive import DiffDrive
from hal.sim.geometry import Pose2D, wrap_angle
from hal.sim.robot import WaypointFollower
from hal.types import HalError, HalTimeout, Twist, WheelState

if TYPE_CHECKING:  # the simulator itself is the caller's import: route files need no MuJoCo
    from app.recording import RecordingWriter
    from hal.cia402 import Cia402DriveBase
    from hal.sick_s300 import S300Reader
    from hal.sim.rig import SimCamera, SimRig

log = get_logger(__name__)

# 320x240: what the robot's navigation stack works at (ORB matching 6 ms per pair on the Celeron
# budget, RoomNet's inputs are 160x120 or 224x224) and half the render time of 640x480.
DEFAULT_CAMERA_SIZE: Final = (320, 240)
DEFAULT_FRAME_PERIOD_S: Final = 0.1  # 10 Hz: a frame every 5 cm at 0.5 m/s
DEFAULT_CONTROL_PERIOD_S: Final = 0.04  # 25 Hz, two physics steps: one scan per cycle
DEFAULT_SPEED_M_S: Final = 0.5
DEFAULT_TURN_RAD_S: Final = 1.0
ENABLE_TIMEOUT_S: Final = 2.0
SETTLE_S: Final = 0.5  # recorded after the route, wheels at zero: the drive ends at rest


class RouteError(ValueError):
    """A route file is malformed; the message names the file and the entry."""


# -------------------------------------------------------------------------------------- routes


@dataclass(frozen=True, slots=True)
class Goto:
    """Drive to (x, y), world metres: turn to face it, then drive at it."""

    x: float
    y: float


@dataclass(frozen=True, slots=True)
class TwistSegment:
    """Hold a body twist (m/s forward, rad/s counter-clockwise) for ``seconds``: scripted, open loop."""

    linear: float
    angular: float
    seconds: float


Leg = Goto | TwistSegment


@dataclass(frozen=True)
class Route:
    """Legs in order: consecutive Gotos are followed as one waypoint list."""

    legs: tuple[Leg, ...]
    name: str = ""

    @staticmethod
    def through(points: Sequence[tuple[float, float]], name: str = "") -> Route:
        return Route(tuple(Goto(float(x), float(y)) for x, y in points), name)

    @property
    def points(self) -> list[tuple[float, float]]:
        """The waypoints, in order (twist segments left out)."""
        return [(leg.x, leg.y) for leg in self.legs if isinstance(leg, Goto)]

    @property
    def scripted_s(self) -> float:
        return sum(leg.seconds for leg in self.legs if isinstance(leg, TwistSegment))

    def to_dict(self) -> dict[str, Any]:
        """The route file's content (``[[legs]]``: ``to = [x, y]`` or linear/angular/seconds)."""
        legs: list[dict[str, Any]] = [
            {"to": [leg.x, leg.y]}
            if isinstance(leg, Goto)
            else {"linear": leg.linear, "angular": leg.angular, "seconds": leg.seconds}
            for leg in self.legs
        ]
        return {"name": self.name, "legs": legs}


def load_route(path: str | Path) -> Route:
    """A route file, TOML or JSON by suffix, with one of:

    - ``waypoints = [[x, y], ...]``
    - ``[[segments]]`` tables of ``linear`` (m/s), ``angular`` (rad/s), ``seconds``
    - ``[[legs]]`` tables, each ``to = [x, y]`` or a segment (waypoints and turns mixed)
    and optionally ``name``.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
        doc = json.loads(text) if path.suffix == ".json" else tomllib.loads(text)
    except OSError as exc:
        raise RouteError(f"{path}: cannot read: {exc.strerror}") from exc
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as exc:
        raise RouteError(f"{path}: not valid {'JSON' if path.suffix == '.json' else 'TOML'}: {exc}") from exc
    if not isinstance(doc, dict):
        raise RouteError(f"{path}: expected a table/object with waypoints, segments or legs")
    return parse_route(doc, str(path))


def parse_route(doc: dict[str, Any], where: str = "route") -> Route:
    kinds = [k for k in ("waypoints", "segments", "legs") if k in doc]
    unknown = sorted(set(doc) - {"waypoints", "segments", "legs", "name"})
    if unknown:
        raise RouteError(f"{where}: unknown key {unknown[0]!r} (valid: waypoints, segments, legs, name)")
    if len(kinds) != 1:
        raise RouteError(f"{where}: give exactly one of waypoints, segments, legs (found {kinds or 'none'})")
    entries = doc[kinds[0]]
    if not isinstance(entries, list) or not entries:
        raise RouteError(f"{where}: {kinds[0]} must be a non-empty list")
    legs: list[Leg] = []
    for n, entry in enumerate(entries):
        at = f"{where}: {kinds[0]}[{n}]"
        if kinds[0] == "waypoints":
            legs.append(_goto(entry, at))
        elif kinds[0] == "segments":
            legs.append(_segment(entry, at))
        elif isinstance(entry, dict) and "to" in entry:
            if set(entry) != {"to"}:
                raise RouteError(f"{at}: a waypoint leg has only 'to'")
            legs.append(_goto(entry["to"], at))
        else:
            legs.append(_segment(entry, at))
    return Route(tuple(legs), str(doc.get("name", "")))


def _number(value: Any, at: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise RouteError(f"{at}: expected a finite number, got {value!r}")
    return float(value)


def _goto(entry: Any, at: str) -> Goto:
    if not isinstance(entry, list | tuple) or len(entry) != 2:
        raise RouteError(f"{at}: a waypoint is [x, y], got {entry!r}")
    return Goto(_number(entry[0], at), _number(entry[1], at))


def _segment(entry: Any, at: str) -> TwistSegment:
    if not isinstance(entry, dict) or set(entry) - {"linear", "angular", "seconds"} or "seconds" not in entry:
        raise RouteError(f"{at}: a segment is {{linear = m/s, angular = rad/s, seconds = s}}, got {entry!r}")
    seconds = _number(entry["seconds"], at)
    if seconds <= 0:
        raise RouteError(f"{at}: seconds must be > 0")
    return TwistSegment(
        _number(entry.get("linear", 0.0), at), _number(entry.get("angular", 0.0), at), seconds
    )


# ---------------------------------------------------------------------------------- odometry


class WheelOdometer:
    """Dead reckoning from the drives' wheel positions (rad) as the drive client reports them."""

    def __init__(self, wheel_radius: float, track_width: float, pose: Pose2D) -> None:
        self.radius = wheel_radius
        self.track = track_width
        self.pose = pose
        self._last: tuple[float, float] | None = None
        self.distance_m = 0.0

    def update(self, state: WheelState) -> Pose2D:
        wheels = (state.left.position, state.right.position)
        if self._last is not None:
            dl = (wheels[0] - self._last[0]) * self.radius
            dr = (wheels[1] - self._last[1]) * self.radius
            ds, dth = (dl + dr) / 2, (dr - dl) / self.track
            p = self.pose
            mid = p.yaw + dth / 2  # midpoint heading: second-order exact for one cycle's arc
            self.pose = Pose2D(p.x + ds * math.cos(mid), p.y + ds * math.sin(mid), wrap_angle(p.yaw + dth))
            self.distance_m += abs(ds)
        self._last = wheels
        return self.pose

    def velocity(self, state: WheelState) -> Twist:
        r = self.radius
        vl, vr = state.left.velocity * r, state.right.velocity * r
        return Twist((vl + vr) / 2, (vr - vl) / self.track)


# ------------------------------------------------------------------------------------ the drive


@dataclass(frozen=True, slots=True)
class DoorCrossing:
    """The true pose left ``src`` for ``dst`` at ``t`` (sim clock), through ``door``."""

    t: float
    src: str
    dst: str
    door: str  # "" when no door joins the two rooms (a teleport, or a route through a wall)


@dataclass
class DriveResult:
    """What a drive did. Times are simulated seconds unless named wall."""

    duration_s: float = 0.0  # from the drives being enabled to the end
    distance_m: float = 0.0  # true path length
    odometry_distance_m: float = 0.0
    collisions: int = 0
    contacts: list[str] = field(default_factory=list)  # what was hit, one line each
    rooms: list[str] = field(default_factory=list)  # visiting order, consecutive repeats merged
    crossings: list[DoorCrossing] = field(default_factory=list)
    trajectory: list[tuple[float, float, float, float]] = field(default_factory=list)  # (t, x, y, yaw)
    frames: int = 0
    scans: int = 0
    faults: list[str] = field(default_factory=list)  # drive faults, one line each
    completed: bool = False  # every leg driven
    stopped: str = ""  # why it ended early: collision, drive fault, time-out; "" when completed
    wall_s: float = 0.0
    odometry_error_m: float = 0.0  # |dead-reckoned - true| position at the end

    @property
    def ok(self) -> bool:
        return self.completed and not self.faults and self.collisions == 0

    def doors_crossed(self) -> set[tuple[str, str, str]]:
        """(door, from, to) of every crossing."""
        return {(c.door, c.src, c.dst) for c in self.crossings}


class _Legs:
    """The route as a sequence of controllers: a waypoint follower or a timed twist."""

    def __init__(self, route: Route, speed: float, turn: float) -> None:
        self._groups: list[list[tuple[float, float]] | TwistSegment] = []
        for leg in route.legs:
            if isinstance(leg, Goto):
                last = self._groups[-1] if self._groups else None
                if isinstance(last, list):
                    last.append((leg.x, leg.y))
                else:
                    self._groups.append([(leg.x, leg.y)])
            else:
                self._groups.append(leg)
        self._speed, self._turn = speed, turn
        self._index = -1
        self._follower: WaypointFollower | None = None
        self._segment_end = 0.0
        self.done = False

    def twist(self, pose: Pose2D, now: float) -> Twist:
        while not self.done:
            if self._follower is not None and not self._follower.done:
                v, w = self._follower.twist(pose)
                if not self._follower.done:
                    return Twist(v, w)
            current = self._groups[self._index] if self._index >= 0 else None
            if isinstance(current, TwistSegment) and now < self._segment_end - 1e-9:
                return Twist(current.linear, current.angular)
            self._next(now)
        return Twist()

    def _next(self, now: float) -> None:
        self._index += 1
        self._follower = None
        if self._index >= len(self._groups):
            self.done = True
            return
        group = self._groups[self._index]
        if isinstance(group, TwistSegment):
            self._segment_end = now + group.seconds
        else:
            self._follower = WaypointFollower(group, speed_m_s=self._speed, turn_rad_s=self._turn)


def drive_route(
    rig: SimRig,
    route: Route,
    *,
    recorder: RecordingWriter | None = None,
    camera_size: tuple[int, int] | None = DEFAULT_CAMERA_SIZE,
    frame_period_s: float = DEFAULT_FRAME_PERIOD_S,
    control_period_s: float = DEFAULT_CONTROL_PERIOD_S,
    label_source: str = "sim",
    max_time_s: float | None = None,
    speed_m_s: float = DEFAULT_SPEED_M_S,
    turn_rad_s: float = DEFAULT_TURN_RAD_S,
    stop_on_collision: bool = True,
    on_crossing: Callable[[DoorCrossing], None] | None = None,
) -> DriveResult:
    """Drive ``route`` on a lock-step ``rig`` through the real drivers; record to ``recorder``.

    ``camera_size=None`` drives without rendering (route checks: about half the wall time).
    ``max_time_s`` (simulated) defaults to a generous bound from the route (its path at a
    quarter of ``speed_m_s``, plus its twist segments, plus a minute). See the module doc.
    """
    if rig.realtime:
        raise ValueError("drive_route needs a lock-step rig (SimRig(realtime=False))")
    wall0 = time.perf_counter()
    result = DriveResult()
    try:
        drive = rig.open_drive()
    except HalError as exc:  # e.g. a drive that does not answer at start-up
        result.faults.append(f"drives did not open: {exc}")
        result.stopped = f"drive fault: {result.faults[0]}"
        log.error("sim_drive_fault", fault=result.faults[0])
        return result
    lidar = rig.open_lidar()
    camera = (
        None
        if camera_size is None
        else rig.open_camera(CameraConfig(backend="sim", width=camera_size[0], height=camera_size[1]))
    )
    try:
        loop = _DriveLoop(rig, drive, lidar, camera, recorder, result, label_source, on_crossing)
        loop.steps_per_cycle = max(1, round(control_period_s / rig.sim.dt))
        loop.steps_per_frame = max(1, round(frame_period_s / rig.sim.dt))
        if loop.enable():
            limit = max_time_s if max_time_s is not None else _time_bound(rig.pose, route, speed_m_s)
            loop.run(_Legs(route, speed_m_s, turn_rad_s), limit, stop_on_collision)
            loop.settle()
        loop.finish()
    finally:
        for device in (camera, lidar, drive):
            if device is not None:
                device.close()
        if recorder is not None:
            recorder.flush()
    result.wall_s = time.perf_counter() - wall0
    log.info(
        "sim_drive_done",
        route=route.name,
        completed=result.completed,
        stopped=result.stopped,
        sim_s=round(result.duration_s, 1),
        wall_s=round(result.wall_s, 1),
        distance_m=round(result.distance_m, 1),
        frames=result.frames,
        collisions=result.collisions,
        faults=len(result.faults),
    )
    return result


def _time_bound(pose: Pose2D, route: Route, speed: float) -> float:
    length, here = 0.0, (pose.x, pose.y)
    for p in route.points:
        length += math.dist(here, p)
        here = p
    return length / (0.25 * speed) + route.scripted_s + 60.0


class _DriveLoop:
    """One drive's state: devices, recorder, odometry, and what happened so far."""

    def __init__(
        self,
        rig: SimRig,
        drive: Cia402DriveBase,
        lidar: S300Reader,
        camera: SimCamera | None,
        recorder: RecordingWriter | None,
        result: DriveResult,
        label_source: str,
        on_crossing: Callable[[DoorCrossing], None] | None,
    ) -> None:
        self.rig, self.drive, self.lidar, self.camera = rig, drive, lidar, camera
        self.recorder = recorder
        self.result = result
        self.label_source = label_source
        self.on_crossing = on_crossing
        self.kinematics = DiffDrive.from_config(rig.drive_cfg)
        self.odometer = WheelOdometer(rig.drive_cfg.wheel_radius_m, rig.drive_cfg.track_width_m, rig.pose)
        self.room: str | None = None
        self.t0 = rig.now()
        self.distance0 = rig.sim.robot.distance_m
        self.collisions0 = rig.sim.collisions
        self.step = 0
        self.steps_per_cycle = 1
        self.steps_per_frame = 1

    def enable(self) -> bool:
        """Enable both drives through the client (one controlword per cycle); False on failure."""
        self.drive.enable()
        end = self.rig.now() + ENABLE_TIMEOUT_S
        while self.rig.now() < end:
            state = self.drive.update(self.rig.now())
            if state.enabled:
                self.t0 = self.rig.now()
                return True
            if state.fault:
                break
            self.rig.step()
        state = self.drive.update(self.rig.now())
        why = state.fault or f"not enabled within {ENABLE_TIMEOUT_S:.0f} s ({state.left.power_state.value})"
        self._fault(f"drives did not enable: {why}")
        return False

    def run(self, legs: _Legs, limit_s: float, stop_on_collision: bool) -> None:
        """Drive the legs, one control cycle every ``steps_per_cycle`` physics steps."""
        end = self.t0 + limit_s
        while True:
            if self.step % self.steps_per_cycle == 0:
                twist = legs.twist(self.rig.pose, self.rig.now())
                if legs.done:
                    self.result.completed = True
                    return
                if not self._cycle(self.rig.now(), twist):
                    return
            self._step()
            if self._collided() and stop_on_collision:
                self._stop(f"collision with {self.result.contacts[-1]}")
                return
            if self.rig.now() >= end:
                self._stop(f"time-out: route not finished after {limit_s:.0f} s")
                return

    def settle(self) -> None:
        """Zero wheel speeds for ``SETTLE_S`` (recorded): the drive ends standing still."""
        stopped_by_contact = self.result.collisions > 0
        for _ in range(round(SETTLE_S / self.rig.sim.dt)):
            if self.step % self.steps_per_cycle == 0 and not self._cycle(self.rig.now(), Twist()):
                break
            self._step()
            if not stopped_by_contact:  # coming to rest against what stopped it is the same contact
                self._collided()

    def _step(self) -> None:
        """A frame when one is due, then one physics step."""
        if self.step % self.steps_per_frame == 0:
            self._frame()
        self.rig.step()
        self.step += 1

    def _cycle(self, now: float, twist: Twist) -> bool:
        """One control cycle: command, update (RPDOs out, TPDOs in), record; False on a fault."""
        left, right = self.kinematics.to_wheels(twist)
        self.drive.command(left, right)
        try:
            state = self.drive.update(now)
        except HalError as exc:
            self._fault(f"drive update failed: {exc}")
            return False
        self._record_wheels(state)
        self._read_scans()
        pose = self.rig.pose
        self.result.trajectory.append((now, pose.x, pose.y, pose.yaw))
        self._label(now)
        if state.fault:
            self._fault(state.fault)
            return False
        return True

    def _record_wheels(self, state: WheelState) -> None:
        pose = self.odometer.update(state)
        if self.recorder is None:
            return
        velocity = self.odometer.velocity(state)
        self.recorder.write_wheels(state)
        self.recorder.write_odometry(
            state.timestamp, pose.x, pose.y, pose.yaw, velocity.linear, velocity.angular
        )

    def _read_scans(self) -> None:
        for _ in range(self.lidar.poll()):
            try:
                scan = self.lidar.read()
            except HalTimeout:
                break
            self.result.scans += 1
            if self.recorder is not None:
                self.recorder.write_scan(scan)

    def _frame(self) -> None:
        if self.camera is None:
            return
        frame = self.camera.read()
        self._label(frame.timestamp)
        self.result.frames += 1
        if self.recorder is not None:
            self.recorder.write_frame(frame)

    def _label(self, now: float) -> None:
        room = self.rig.room()
        if room == self.room:
            return
        if self.room is not None and room is not None:
            crossing = DoorCrossing(now, self.room, room, self._door(self.room, room))
            self.result.crossings.append(crossing)
            if self.on_crossing is not None:
                self.on_crossing(crossing)
        if room is not None and (not self.result.rooms or self.result.rooms[-1] != room):
            self.result.rooms.append(room)
        self.room = room
        if self.recorder is not None:
            self.recorder.write_label(now, room or "", self.label_source)

    def _door(self, a: str, b: str) -> str:
        pose = self.rig.pose
        doors = [d for d in self.rig.sim.world.doorways if set(d.rooms) == {a, b}]
        if not doors:
            return ""
        return min(doors, key=lambda d: math.hypot(pose.x - d.center[0], pose.y - d.center[1])).name

    def _collided(self) -> bool:
        robot = self.rig.sim.robot
        count = robot.collisions - self.collisions0
        if count > self.result.collisions:
            self.result.collisions = count
            hit = robot.last_contact.name if robot.last_contact is not None else "something"
            pose = robot.pose
            line = f"{hit} at ({pose.x:.2f}, {pose.y:.2f}), t = {self.rig.now() - self.t0:.1f} s"
            self.result.contacts.append(line)
            log.error("sim_drive_collision", contact=line)
            return True
        return False

    def _fault(self, line: str) -> None:
        if line not in self.result.faults:  # the same fault seen again while coming to rest
            self.result.faults.append(line)
            log.error("sim_drive_fault", fault=line)
        self._stop(f"drive fault: {line}")

    def _stop(self, why: str) -> None:
        if not self.result.stopped:
            self.result.stopped = why
        self.drive.stop()

    def finish(self) -> None:
        """The totals of the drive, however it ended."""
        r = self.result
        r.duration_s = self.rig.now() - self.t0
        r.distance_m = self.rig.sim.robot.distance_m - self.distance0
        r.odometry_distance_m = self.odometer.distance_m
        truth, odom = self.rig.pose, self.odometer.pose
        r.odometry_error_m = math.hypot(truth.x - odom.x, truth.y - odom.y)


__all__ = [
    "DEFAULT_CAMERA_SIZE",
    "DEFAULT_FRAME_PERIOD_S",
    "DoorCrossing",
    "DriveResult",
    "Goto",
    "Leg",
    "Route",
    "RouteError",
    "TwistSegment",
    "WheelOdometer",
    "drive_route",
    "load_route",
    "parse_route",
]
