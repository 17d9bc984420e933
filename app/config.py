"""The one configuration file: TOML, typed, with defaults for every key.

``load_config(path)`` parses the file and builds frozen dataclasses; an unknown key, a wrong type
or a bad value raises ``ConfigError`` naming the file and the dotted key, so a misspelt key can
never silently fall back to a default on the robot. ``ROOMNAV__SECTION__KEY=value`` environment
variables override file values (parsed as TOML values, e.g. ``ROOMNAV__DRIVE__CHANNEL='"can1"'``
or bare words as strings).
"""

from __future__ import annotations

import dataclasses
import math
import os
import tomllib
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

from hal.config import CameraConfig, DriveConfig, LidarConfig, ScannerFieldConfig

ENV_PREFIX = "ROOMNAV__"


class ConfigError(ValueError):
    """A configuration problem; the message names the file and the key."""


@dataclass(frozen=True, slots=True)
class LogConfig:
    level: str = "info"  # debug | info | warning | error
    format: str = "auto"  # auto (console on a terminal, JSON lines otherwise) | json | console


@dataclass(frozen=True, slots=True)
class MatchingConfig:
    """Feature matcher (app.matching): map and query images are described at one working size."""

    detector: str = "orb"  # orb (default, a few ms per pair) | sift (several times slower)
    features: int = 500  # keypoints detected per image (the denominator of m_s)
    width: int = 320  # working image width: every image is resized to width x height first
    height: int = 240  # working image height
    ratio: float = 0.75  # Lowe ratio test: best distance < ratio * second best
    ransac_px: float = 3.0  # RANSAC homography reprojection threshold, pixels at the working size
    min_matches: int = 8  # fewer ratio-test matches than this -> no verification, m_s = 0


@dataclass(frozen=True, slots=True)
class AvoidanceConfig:
    """Obstacle avoidance from the scan (app.avoidance): a dynamic window over (v, w)."""

    horizon_s: float = 2.0  # each candidate (v, w) is rolled out this long
    step_s: float = 0.1  # rollout step and the control period the window is computed for
    max_turn_rad_s: float = 0.8  # candidate turn rates stay within +- this
    heading_lookahead_s: float = 0.8  # the visual twist points at theta_d = w_d * this
    open_m: float = 1.5  # a heading is open when its corridor is free this far beyond the bumper
    max_heading_deg: float = 90.0  # open headings are looked for within +- this
    heading_step_deg: float = 3.0  # spacing of the headings looked at
    side_hysteresis_deg: float = 20.0  # the other side must be this much nearer theta_d to switch to it
    max_accel_m_s2: float = 0.5  # the window: v may change this much per second
    max_angular_accel_rad_s2: float = 2.0  # the window: w may change this much per second
    v_samples: int = 5  # candidate forward speeds across the window
    w_samples: int = 11  # candidate turn rates across the window
    clearance_m: float = 0.05  # the footprint grown by this may not touch a scan point
    clearance_good_m: float = 0.5  # clearance beyond this earns no more reward
    clearance_credit_per_m: float = 0.3  # a point counts this much clearer per metre from the robot; >= 0
    heading_weight: float = 1.0  # cost of |w - w_visual| / max turn rate
    speed_weight: float = 0.5  # cost of speed short of v_visual, as far as the window reaches / max speed
    clearance_weight: float = 1.0  # cost of clearance short of clearance_good_m
    range_m: float = 4.0  # scan points farther than this are ignored
    # The scanner's protective field (configured in the S300 itself): commands whose next
    # guard_horizon_s would bring an echo into it, grown by field_margin_m, are cut short, because
    # an intrusion stops the drives and a static obstacle inside it would hold them stopped.
    field_front_m: float = 0.5  # protective field: this far ahead of the scanner ...
    field_half_width_m: float = 0.4  # ... and this wide to each side
    field_margin_m: float = 0.03  # doorways leave a protective field only ~0.2 m each side
    guard_horizon_s: float = 1.0


@dataclass(frozen=True, slots=True)
class PolicyConfig:
    """Local navigation policy (app.policy): the paper's rules and constants, steering, search, goal."""

    m_s0: float = 0.05  # identified when the matching score m_s > m_s0
    eta: float = 1.0  # v = eta * d(m_s)/dt (gain of the score gradient, s)
    l: int = 10  # C_t window: C_t = sum_{i=0..l} exp(-|r - r_{t-i}|), so C_t <= l + 1  # noqa: E741
    c_o: float = 1.1  # C_o: reached when v < 0 and m_s * C_t < C_o (m_s < C_o/(l+1) in one room)
    gradient_window_s: float = 1.5  # v is the least-squares slope of m_s over this much history
    reached_confirm: int = 2  # consecutive predictions the reached rule must hold for
    reach_min_peak: float = 0.0  # reached only once m_s has peaked at least this high (0: the paper's rule)
    lost_timeout_s: float = 5.0  # identified, then m_s <= m_s0 this long without reached -> lost
    camera_hfov_deg: float = 55.0  # horizontal FOV of the query camera (D435i colour in its 4:3 modes)
    heading_gain: float = 1.2  # w = -heading_gain * bearing of the target view (1/s)
    max_turn_rad_s: float = 0.6  # turn rate limit of the visual steering
    max_speed_m_s: float = 0.4  # forward speed at m_s >= m_s_full, target straight ahead
    min_speed_m_s: float = 0.1  # forward speed at m_s = m_s0
    m_s_full: float = 0.3  # the score at which the speed law reaches max_speed_m_s
    fall_speed_floor: float = 0.5  # while m_s falls the speed is scaled by max(floor, 1 + v)
    identify_timeout_s: float = 15.0  # not identified this long -> search (turn to scan)
    search_turn_rad_s: float = 0.4  # turn rate of the search scan
    search_turns: float = 1.0  # full turns scanned before asking for init_rotate again
    goal_m_s: float = 0.3  # final goal: m_s at least this ...
    goal_scale_tol: float = 0.1  # ... and keypoint scale ratio query/goal >= 1 - this ...
    goal_bearing_deg: float = 10.0  # ... and the goal view within this bearing ...
    goal_confirm: int = 3  # ... on this many consecutive frames -> stop at the goal
    avoidance: AvoidanceConfig = field(default_factory=AvoidanceConfig)


@dataclass(frozen=True, slots=True)
class FootprintConfig:
    """Robot outline in the axle frame (x ahead, y left, origin mid-axle) and the scanner's place."""

    front_m: float = 0.3  # axle to the front edge
    rear_m: float = 0.3  # axle to the rear edge
    half_width_m: float = 0.25  # half the robot's width
    scanner_x_m: float = 0.25  # the scanner sits this far ahead of the axle, on the centre line


@dataclass(frozen=True, slots=True)
class SafetyConfig:
    """The LiDAR interlock (app.safety): the last software gate before the drives."""

    stop_action: str = "quick_stop"  # quick_stop (CiA-402 quick-stop ramp, latched) | stop (zero velocity)
    silence_timeout_s: float = 0.08  # no scan for this long (2 scan periods) -> stop
    hold_s: float = 0.5  # every stop cause must be clear this long before commands pass again
    warning_speed_m_s: float = 0.2  # forward/backward speed limit while the warning field is intruded
    deceleration_m_s2: float = 1.0  # braking the stop zone assumes (below the drives' ramps)
    reaction_s: float = 0.06  # scan period + processing + drive response, travelled before braking
    stop_margin_m: float = 0.1  # the stop zone reaches this far beyond the braking distance
    side_margin_m: float = 0.05  # the stop zone is this much wider than the robot on each side
    zone_hysteresis_m: float = 0.05  # commands are limited this much short of the stop zone
    turn_margin_m: float = 0.1  # turning radius = footprint circumscribed radius + this
    max_reverse_m_s: float = 0.1  # the scanner cannot see behind: reversing is limited to this
    # the stop path in a process of its own (app/stop_relay.py: scanner port -> quick-stop RPDOs on
    # its own CAN socket, out of this process's GIL); real s300 + cia402 backends only
    stop_relay: bool = False
    footprint: FootprintConfig = field(default_factory=FootprintConfig)


@dataclass(frozen=True, slots=True)
class NavigatorConfig:
    """Mission state machine (app.navigator) and goal resolution (app.goal); docs/state-machine.md."""

    init_rotate_deg: float = 360.0  # init_rotate ends after this much in-place turn (odometry) ...
    init_rotate_s: float = 16.0  # ... or this long, whichever first (n2 * t2: RoomNet's long memory is full)
    rotate_rad_s: float = 0.4  # in-place turn rate while init_rotate and classify fill RoomNet's memories
    belief_min: float = 0.6  # an estimate is evidence of its room when the belief's maximum is at least this
    transit_max: float = 0.5  # ... and RoomNet's transit probability is below this (not in a doorway)
    classify_cycles: int = 5  # classify -> plan after this many consecutive estimates of one room
    classify_timeout_s: float = 20.0  # no room known this long in classify -> lost (init_rotate again)
    replan_cycles: int = 10  # a room off the plan this many consecutive estimates -> replan from it ...
    # A room changes only through a doorway: a run with none passed is a carried robot or a misread.
    room_change_cycles: int = 150  # ... this many with no doorway scanned from doorway_grace_s before the run
    doorway_grace_s: float = 10.0  # RoomNet's belief may turn this long after the doorway is passed
    doorway_max_m: float = 1.9  # a doorway: echoes left and right of the robot at most this far apart
    left_room_grace_s: float = 15.0  # the room just left is on the plan this long into the next leg ...
    left_room_cycles: int = 30  # ... then this many consecutive estimates of it -> replan (a false "reached")
    entry_confirm_cycles: int = 50  # ... unless the room entered was seen this many first: room_change_cycles
    leg_timeout_s: float = 180.0  # one target not reached in this long (interlock stops excluded) -> lost
    lost_retries: int = 3  # lost this many times with no target reached in between -> stopped
    fault_hold_s: float = 2.0  # every fault must stay clear this long before init_rotate again
    fault_timeout_s: float = 30.0  # a fault not cleared (for the hold time) this long -> stopped, giving up
    blocked_start_s: float = 10.0  # init_rotate held by the interlock's stop this long: fault (field blocked)
    history: int = 256  # transitions kept for the service status and plots
    goal_m_s_min: float = 0.1  # a goal image is confirmed in a room when its best m_s there reaches this
    # Matching's word against RoomNet's: the goal room's own view in sight is strong evidence.
    goal_sight_s: float = 10.0  # goal view at goal_m_s_min this recently: other rooms need room_change_cycles


@dataclass(frozen=True, slots=True)
class ServiceConfig:
    """The robot service (app.service, `roomnav run`; docs/service.md): map, control socket, retries."""

    map_dir: str = "/var/lib/roomnav/map"  # the map the service navigates on (map.json, images/, roomnet/)
    control_socket: str = "/run/roomnav/control.sock"  # UNIX stream socket of roomnav goal/cancel/status
    socket_mode: str = "0660"  # octal file mode of the control socket (owner and group only)
    control_period_s: float = 0.1  # one control cycle: perception, matching, policy, navigator
    ready_timeout_s: float = 10.0  # frame, scan and feedback of both drives within this, else retry
    stall_s: float = 1.0  # no control cycle finished for this long: the loop is stalled (no WATCHDOG=1)
    retries: int = 3  # activation attempts after a failure before giving up (exit 1; systemd restarts)
    retry_backoff_s: float = 1.0  # wait before the first retry; doubled on each further retry ...
    retry_backoff_max_s: float = 10.0  # ... up to this
    max_request_bytes: int = 4194304  # a control request line longer than this is refused
    request_timeout_s: float = 5.0  # a client that sends no complete request within this is dropped
    # Python's default 5 ms is paid again at every GIL hand-back: a scan crossing reader, parser
    # and interlock waited tens of ms behind the busy control loop (docs/service.md, "Threads").
    gil_switch_interval_s: float = 0.001  # how long a thread may hold the GIL while another waits (<= 0.01)


@dataclass(frozen=True, slots=True)
class SimConfig:
    """The simulated robot behind the "sim" backends (camera, lidar and drive backend = "sim")."""

    world: str = "warehouse-4"  # a shipped world name or a world file
    variant: str = ""  # scene variant (moved, obstacles, covered, dim); empty: the unchanged scene
    start: str = "dock"  # named start pose of the world
    seed: int = 0  # wheel slip and encoder noise


@dataclass(frozen=True, slots=True)
class Config:
    log: LogConfig = field(default_factory=LogConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    lidar: LidarConfig = field(default_factory=LidarConfig)
    drive: DriveConfig = field(default_factory=DriveConfig)
    matching: MatchingConfig = field(default_factory=MatchingConfig)
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    navigator: NavigatorConfig = field(default_factory=NavigatorConfig)
    service: ServiceConfig = field(default_factory=ServiceConfig)
    sim: SimConfig = field(default_factory=SimConfig)


# Values outside these sets are rejected by name; backends are checked by the HAL registry too.
CHOICES: dict[str, tuple[str, ...]] = {
    "log.level": ("debug", "info", "warning", "error"),
    "log.format": ("auto", "json", "console"),
    "camera.backend": ("realsense", "playback", "sim"),
    "lidar.backend": ("s300", "sim"),
    "drive.backend": ("cia402", "sim"),
    "drive.interface": ("socketcan", "virtual", "pcan", "kvaser", "slcan", "socketcand", "roomnav_unix"),
    "matching.detector": ("orb", "sift"),
    "safety.stop_action": ("quick_stop", "stop"),
}


def _positive(v: Any) -> bool:
    return isinstance(v, int | float) and v > 0


# Keys whose value must be > 0 (a zero time-out or wheel radius is always a mistake).
POSITIVE: frozenset[str] = frozenset(
    {
        "camera.width",
        "camera.height",
        "camera.fps",
        "camera.timeout_s",
        "lidar.baudrate",
        "lidar.timeout_s",
        "drive.wheel_radius_m",
        "drive.track_width_m",
        "drive.max_wheel_speed",
        "drive.profile_acceleration",
        "drive.heartbeat_period_s",
        "drive.heartbeat_timeout_s",
        "drive.feedback_timeout_s",
        "drive.sdo_timeout_s",
        "lidar.fields.protective_range_m",
        "lidar.fields.protective_half_width_m",
        "lidar.fields.warning_range_m",
        "lidar.fields.warning_half_width_m",
        "matching.features",
        "matching.width",
        "matching.height",
        "matching.ratio",
        "matching.ransac_px",
        "matching.min_matches",
        "policy.m_s0",
        "policy.eta",
        "policy.l",
        "policy.c_o",
        "policy.gradient_window_s",
        "policy.reached_confirm",
        "policy.lost_timeout_s",
        "policy.camera_hfov_deg",
        "policy.heading_gain",
        "policy.max_turn_rad_s",
        "policy.max_speed_m_s",
        "policy.min_speed_m_s",
        "policy.m_s_full",
        "policy.fall_speed_floor",
        "policy.identify_timeout_s",
        "policy.search_turn_rad_s",
        "policy.search_turns",
        "policy.goal_m_s",
        "policy.goal_scale_tol",
        "policy.goal_bearing_deg",
        "policy.goal_confirm",
        "policy.avoidance.horizon_s",
        "policy.avoidance.step_s",
        "policy.avoidance.max_accel_m_s2",
        "policy.avoidance.max_turn_rad_s",
        "policy.avoidance.heading_lookahead_s",
        "policy.avoidance.open_m",
        "policy.avoidance.max_heading_deg",
        "policy.avoidance.heading_step_deg",
        "policy.avoidance.max_angular_accel_rad_s2",
        "policy.avoidance.v_samples",
        "policy.avoidance.w_samples",
        "policy.avoidance.clearance_good_m",
        "policy.avoidance.range_m",
        "safety.silence_timeout_s",
        "safety.hold_s",
        "safety.warning_speed_m_s",
        "safety.deceleration_m_s2",
        "safety.reaction_s",
        "safety.stop_margin_m",
        "safety.turn_margin_m",
        "safety.footprint.front_m",
        "safety.footprint.rear_m",
        "safety.footprint.half_width_m",
        "navigator.init_rotate_deg",
        "navigator.init_rotate_s",
        "navigator.rotate_rad_s",
        "navigator.belief_min",
        "navigator.transit_max",
        "navigator.classify_cycles",
        "navigator.classify_timeout_s",
        "navigator.replan_cycles",
        "navigator.room_change_cycles",
        "navigator.doorway_grace_s",
        "navigator.doorway_max_m",
        "navigator.left_room_grace_s",
        "navigator.left_room_cycles",
        "navigator.entry_confirm_cycles",
        "navigator.leg_timeout_s",
        "navigator.lost_retries",
        "navigator.fault_hold_s",
        "navigator.fault_timeout_s",
        "navigator.blocked_start_s",
        "navigator.history",
        "navigator.goal_m_s_min",
        "navigator.goal_sight_s",
        "service.control_period_s",
        "service.ready_timeout_s",
        "service.stall_s",
        "service.retry_backoff_s",
        "service.retry_backoff_max_s",
        "service.max_request_bytes",
        "service.request_timeout_s",
        "service.gil_switch_interval_s",
    }
)
NODE_IDS: frozenset[str] = frozenset({"drive.left_node", "drive.right_node"})

T = TypeVar("T")


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", str(tp))


def _coerce(value: Any, tp: Any, where: str) -> Any:
    """Check ``value`` against the annotation ``tp``; ints are accepted where floats are asked."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        errors = []
        for arm in typing.get_args(tp):
            try:
                return _coerce(value, arm, where)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(f"{where}: {value!r} matches none of {tp}")
    if tp is type(None):
        if value is not None:
            raise ConfigError(f"{where}: expected nothing, got {value!r}")
        return None
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        # TOML has nan and inf: nan passes every range check below (each comparison is false) and
        # inf is no distance or time-out a robot can use. An int past a float's range is neither.
        try:
            number = float(value)
        except OverflowError:  # only an int overflows here
            raise ConfigError(f"{where}: expected a finite number, got an integer too large") from None
        if not math.isfinite(number):
            raise ConfigError(f"{where}: expected a finite number, got {value!r}")
        return number
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], f"{where}[{i}]") for i, v in enumerate(value))
        if len(args) != len(value):
            raise ConfigError(f"{where}: expected {len(args)} values, got {len(value)}")
        return tuple(_coerce(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(args, value, strict=True)))
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, Mapping):
            raise ConfigError(f"{where}: expected a table [{where}], got {value!r}")
        return _build(tp, value, where)  # type: ignore[arg-type]
    raise ConfigError(f"{where}: unsupported type {_type_name(tp)}")  # a bug in our dataclasses


def _build(cls: type[T], table: Mapping[str, Any], prefix: str) -> T:
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(table) - set(fields))
    if unknown:
        key = f"{prefix}.{unknown[0]}" if prefix else unknown[0]
        valid = ", ".join(sorted(fields))
        raise ConfigError(f"unknown key '{key}' (valid keys here: {valid})")
    kwargs: dict[str, Any] = {}
    for name, value in table.items():
        key = f"{prefix}.{name}" if prefix else name
        v = _coerce(value, hints[name], key)
        if key in CHOICES and v not in CHOICES[key]:
            raise ConfigError(f"{key} = {v!r} is not one of {', '.join(CHOICES[key])}")
        if key in POSITIVE and not _positive(v):
            raise ConfigError(f"{key} = {v!r} must be greater than 0")
        if key in NODE_IDS and not 1 <= v <= 127:
            raise ConfigError(f"{key} = {v!r} is not a CANopen node id (1..127)")
        kwargs[name] = v
    return cls(**kwargs)


def _env_overrides(environ: Mapping[str, str]) -> dict[str, Any]:
    """``ROOMNAV__DRIVE__CHANNEL=can1`` -> {"drive": {"channel": "can1"}}."""
    out: dict[str, Any] = {}
    for name, raw in environ.items():
        if not name.startswith(ENV_PREFIX):
            continue
        path = [p.lower() for p in name[len(ENV_PREFIX) :].split("__") if p]
        if not path:
            continue
        try:
            value = tomllib.loads(f"v = {raw}")["v"]
        except (ValueError, RecursionError):  # TOMLDecodeError, and what tomllib lets through (load_config)
            value = raw  # a bare word is a string
        node = out
        for i, part in enumerate(path):
            # ROOMNAV__DRIVE=x beside ROOMNAV__DRIVE__CHANNEL=y: a value and a table at one key.
            last = i == len(path) - 1
            there = node.get(part)
            if there is not None and isinstance(there, dict) == last:
                where = ENV_PREFIX + "__".join(path[: i + 1]).upper()
                raise ConfigError(f"environment: {name} and another variable both set {where}")
            if last:
                node[part] = value
            else:
                node = node.setdefault(part, {})
    return out


def _merge(base: dict[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    merged = dict(base)
    for k, v in over.items():
        if isinstance(v, Mapping) and isinstance(merged.get(k), Mapping):
            merged[k] = _merge(dict(merged[k]), v)
        else:
            merged[k] = v
    return merged


def config_from_dict(table: Mapping[str, Any], source: str = "<config>") -> Config:
    try:
        cfg = _build(Config, table, "")
        _check_cross_keys(cfg)
        return cfg
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}") from None
    except RecursionError:  # a table nested thousands deep (dotted keys), shown in an error message
        raise ConfigError(f"{source}: tables nested too deeply") from None


def _check_cross_keys(cfg: Config) -> None:
    if cfg.drive.left_node == cfg.drive.right_node:
        raise ConfigError(f"drive.right_node = {cfg.drive.right_node} is the same node id as drive.left_node")
    if cfg.camera.backend == "playback" and not cfg.camera.playback_file:
        raise ConfigError("camera.playback_file must be set when camera.backend = 'playback'")
    f = cfg.lidar.fields
    if f.warning_range_m < f.protective_range_m:
        raise ConfigError("lidar.fields.warning_range_m must not be smaller than protective_range_m")
    _check_navigation_keys(cfg)
    _check_service_keys(cfg)


def _check_service_keys(cfg: Config) -> None:
    s = cfg.service
    try:
        mode = int(s.socket_mode, 8)
    except ValueError:
        raise ConfigError(f"service.socket_mode = {s.socket_mode!r} is not an octal file mode") from None
    if not 0 <= mode <= 0o777 or mode & 0o007:
        raise ConfigError(f"service.socket_mode = {s.socket_mode!r}: others may not use the socket (0..0770)")
    if s.retries < 0:
        raise ConfigError("service.retries must not be negative")
    if s.gil_switch_interval_s > 0.01:
        raise ConfigError(
            f"service.gil_switch_interval_s = {s.gil_switch_interval_s:g} s: at most 0.01 s (Python's "
            "default is 0.005 s; a longer one delays the safety thread behind the control loop)"
        )
    if not s.control_socket:
        raise ConfigError("service.control_socket must be set (a path; the service opens no TCP port)")
    sim = [k for k in ("camera", "lidar", "drive") if getattr(cfg, k).backend == "sim"]
    if sim and len(sim) != 3:
        raise ConfigError(
            f"{', '.join(k + '.backend' for k in sim)} = 'sim' needs all three of camera, lidar and drive "
            "on 'sim' (one simulated robot stands behind them)"
        )


def _check_navigation_keys(cfg: Config) -> None:
    """Matching, policy and safety values that only make sense together."""
    p = cfg.policy
    if not 0 < p.m_s0 < 1:
        raise ConfigError(f"policy.m_s0 = {p.m_s0!r} must lie between 0 and 1 (m_s is a fraction)")
    if p.min_speed_m_s > p.max_speed_m_s:
        raise ConfigError("policy.min_speed_m_s must not be larger than policy.max_speed_m_s")
    if p.m_s_full <= p.m_s0:
        raise ConfigError("policy.m_s_full must be larger than policy.m_s0")
    if not 0 < p.fall_speed_floor <= 1:
        raise ConfigError(f"policy.fall_speed_floor = {p.fall_speed_floor!r} must lie in (0, 1]")
    if not 0 < cfg.matching.ratio < 1:
        raise ConfigError(f"matching.ratio = {cfg.matching.ratio!r} must lie between 0 and 1")
    if cfg.matching.min_matches < 4:
        raise ConfigError("matching.min_matches must be at least 4 (a homography needs 4 points)")
    f = cfg.safety.footprint
    if not 0 <= f.scanner_x_m <= f.front_m:
        raise ConfigError("safety.footprint.scanner_x_m must lie between the axle and the front edge")
    for key in ("stop_margin_m", "side_margin_m", "zone_hysteresis_m", "max_reverse_m_s"):
        if getattr(cfg.safety, key) < 0:
            raise ConfigError(f"safety.{key} must not be negative")
    if p.avoidance.clearance_credit_per_m < 0:
        raise ConfigError("policy.avoidance.clearance_credit_per_m must not be negative")
    n = cfg.navigator
    for key in ("belief_min", "transit_max", "goal_m_s_min"):
        if not 0 < getattr(n, key) <= 1:
            raise ConfigError(f"navigator.{key} = {getattr(n, key)!r} must lie in (0, 1]")


def load_config(path: str | Path | None = None, environ: Mapping[str, str] | None = None) -> Config:
    """Load ``path`` (or only defaults when None) with environment overrides applied."""
    table: dict[str, Any] = {}
    source = "<defaults>"
    if path is not None:
        p = Path(path)
        source = str(p)
        try:
            text = p.read_text(encoding="utf-8")
        except FileNotFoundError:
            raise ConfigError(f"{p}: no such configuration file") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise ConfigError(f"{p}: cannot read: {exc}") from None
        try:
            table = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{p}: not valid TOML: {exc}") from None
        except ValueError as exc:  # tomllib lets int()'s own error through: more than 4300 digits
            raise ConfigError(f"{p}: not valid TOML: {str(exc).split(';')[0]}") from None
        except RecursionError:  # ... and Python's, for arrays or inline tables nested past its limit
            raise ConfigError(f"{p}: not valid TOML: arrays or inline tables nested too deeply") from None
    overrides = _env_overrides(os.environ if environ is None else environ)
    if overrides:
        source += " (+ROOMNAV__ environment)"
        try:
            table = _merge(table, overrides)
        except RecursionError:  # a file table and a variable's path both thousands deep
            raise ConfigError(f"{source}: tables nested too deeply") from None
    return config_from_dict(table, source)


def _default(f: dataclasses.Field[Any]) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    return f.default_factory()  # type: ignore[operator]


def iter_keys(cls: type = Config, prefix: str = "") -> list[tuple[str, str, Any]]:
    """(dotted key, type name, default) for every key: the source of docs/config.md."""
    rows: list[tuple[str, str, Any]] = []
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        key = f"{prefix}.{f.name}" if prefix else f.name
        tp = hints[f.name]
        if dataclasses.is_dataclass(tp):
            rows.extend(iter_keys(tp, key))  # type: ignore[arg-type]
        else:
            rows.append((key, _type_name(tp), _default(f)))
    return rows


__all__ = [
    "AvoidanceConfig",
    "CameraConfig",
    "Config",
    "ConfigError",
    "DriveConfig",
    "FootprintConfig",
    "LidarConfig",
    "LogConfig",
    "MatchingConfig",
    "NavigatorConfig",
    "PolicyConfig",
    "SafetyConfig",
    "ScannerFieldConfig",
    "ServiceConfig",
    "SimConfig",
    "config_from_dict",
    "iter_keys",
    "load_config",
]


def _field_comments(cls: type) -> dict[str, str]:
    """The ``# why`` comment after each field in the dataclass source: the key's documentation."""
    import inspect
    import re

    comments: dict[str, str] = {}
    for line in inspect.getsource(cls).splitlines():
        m = re.match(r"\s+(\w+):[^#]*#\s*(.+)$", line)
        if m:
            comments[m.group(1)] = m.group(2).split("# noqa")[0].strip()  # lint markers are not docs
    return comments


def markdown_reference() -> str:
    """The key table of docs/config.md, generated from the dataclasses (`roomnav config docs`)."""
    lines = ["| key | type | default | meaning |", "|---|---|---|---|"]

    def walk(cls: type, prefix: str) -> None:
        hints = typing.get_type_hints(cls)
        notes = _field_comments(cls)
        for f in dataclasses.fields(cls):
            key = f"{prefix}.{f.name}" if prefix else f.name
            tp = hints[f.name]
            if dataclasses.is_dataclass(tp):
                walk(tp, key)  # type: ignore[arg-type]
                continue
            default = _default(f)
            extra = []
            if key in CHOICES:
                extra.append("one of " + ", ".join(f"`{c}`" for c in CHOICES[key]))
            if key in POSITIVE:
                extra.append("> 0")
            if key in NODE_IDS:
                extra.append("1..127")
            note = "; ".join([notes.get(f.name, ""), *extra]).strip("; ").replace("|", "\\|")
            value = str(default).lower() if isinstance(default, bool) else repr(default).replace("'", '"')
            lines.append(f"| `{key}` | {_type_name(tp)} | `{value}` | {note} |")

    walk(Config, "")
    return "\n".join(lines)
