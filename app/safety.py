"""The LiDAR safety interlock: the last software gate between the control loop and the wheels.

The S300's protective field switches its OSSDs, wired to the drives' safe torque off: that
hardware path is the safety function. This interlock is an additional layer (docs/safety.md):

* it wraps the ``DriveBase``: the control loop talks to the interlock, never to the drives, so
  every ``command()`` passes the gate (zero while stopped; limited otherwise);
* its own thread reads the scanner (``lidar.read(timeout=silence_timeout_s)``) and stops the
  drives *from that thread*, at once, on: a protective-field intrusion, a scanner status error,
  no scan for ``silence_timeout_s`` (2 scan periods), a drive fault, or an obstacle inside its
  own speed-dependent stop zone while moving;
* a warning-field intrusion limits the speed to ``warning_speed_m_s``;
* commands are limited to the speed whose stop zone is clear of the last scan, reversing to
  ``max_reverse_m_s`` (the scanner cannot see behind), and turning in place is allowed only when
  nothing is inside the turning radius (else arcs no tighter than that radius);
* after a stop every cause must be clear for ``hold_s`` before commands pass again.

Lock-step use (tests, simulator): no thread; call ``poll(now)`` each cycle (reads every scan the
reader has, then checks silence and drive faults), or ``process(scan, now)`` / ``check(now)``.
"""

from __future__ import annotations

import enum
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import structlog

from app.config import SafetyConfig
from hal.diffdrive import DiffDrive
from hal.types import (
    DeviceStats,
    DriveBase,
    FloatArray,
    HalIOError,
    HalTimeout,
    Lidar,
    Scan,
    Twist,
    WheelState,
)

__all__ = [
    "SafetyInterlock",
    "SafetyState",
    "SafetyStatus",
    "ScanView",
    "max_speed_for",
    "stop_distance",
    "turning_radius",
    "view_scan",
]

log = structlog.get_logger(__name__)

NO_ECHO_M = 0.01  # S300: 0 = no measurement
MAX_ECHO_M = 81.0  # S300: 8191 cm = no echo
# A drive that never left operation enabled after a quick stop is enabled again after this many
# updates anyway (its quick stop was lost, or it ignores 0x02: then enabling changes nothing).
_REENABLE_AFTER_UPDATES = 5
MOVING_M_S = 0.02  # below this the robot is standing: the stop zone shrinks to nothing to stop from


class SafetyState(enum.Enum):
    STOPPED = "stopped"  # commands are zeroed; the drives were stopped by the interlock
    SLOW = "slow"  # warning field: speed limited
    CLEAR = "clear"


@dataclass(frozen=True, slots=True)
class SafetyStatus:
    """What the service shows: state, why, scan age, how many stops so far."""

    state: SafetyState
    reason: str  # why stopped or slow; "" when clear
    last_scan_age_s: float | None  # None before the first scan
    stops: int  # stops the interlock made since it started
    since: float  # when the state was entered (interlock clock)
    speed_limit_m_s: float  # forward limit from the last scan (warning field, stop zone); inf when none
    turn_in_place: bool  # nothing inside the turning radius in the last scan


@dataclass(frozen=True, slots=True)
class ScanView:
    """What one scan means for the gate (pure function of the scan: ``view_scan``)."""

    free_ahead_m: float  # free length of the forward corridor beyond the bumper
    nearest_turn_m: float  # nearest echo to the axle (turning-radius check)
    turn_clear: bool


def stop_distance(v: float, cfg: SafetyConfig) -> float:
    """Length beyond the bumper the robot needs to stop from ``v`` m/s, margin included."""
    v = abs(v)
    return v * cfg.reaction_s + v * v / (2.0 * cfg.deceleration_m_s2) + cfg.stop_margin_m


def max_speed_for(free_m: float, cfg: SafetyConfig) -> float:
    """The largest speed whose stop distance fits in ``free_m`` (0 when not even the margin fits)."""
    room = free_m - cfg.stop_margin_m
    if room <= 0:
        return 0.0
    if math.isinf(room):
        return math.inf
    a, t = cfg.deceleration_m_s2, cfg.reaction_s
    # v t + v^2 / 2a = room  ->  v = a (-t + sqrt(t^2 + 2 room / a))
    return a * (-t + math.sqrt(t * t + 2.0 * room / a))


def turning_radius(cfg: SafetyConfig) -> float:
    """Circumscribed radius of the footprint about the axle centre, plus the turn margin."""
    f = cfg.footprint
    return math.hypot(max(f.front_m, f.rear_m), f.half_width_m) + cfg.turn_margin_m


_TRIG: dict[int, tuple[FloatArray, FloatArray]] = {}


def _trig(angles: FloatArray) -> tuple[FloatArray, FloatArray]:
    """cos and sin of the beam angles; scans share one read-only angle array, so cache by identity."""
    key = id(angles)
    hit = _TRIG.get(key)
    if hit is None or hit[0].shape != angles.shape:
        hit = (np.cos(angles), np.sin(angles))
        if not angles.flags.writeable:  # a shared array lives as long as the module: safe to keep
            _TRIG[key] = hit
    return hit


def view_scan(scan: Scan, cfg: SafetyConfig) -> ScanView:
    """Forward corridor and turning-radius checks on the scan's echoes, in the axle frame."""
    f = cfg.footprint
    r = scan.ranges
    ok = np.isfinite(r) & (r > NO_ECHO_M) & (r < MAX_ECHO_M)
    cos, sin = _trig(scan.angles)
    x = f.scanner_x_m + r[ok] * cos[ok]
    y = r[ok] * sin[ok]
    if x.size == 0:
        return ScanView(math.inf, math.inf, True)
    in_corridor = (x >= f.scanner_x_m) & (np.abs(y) <= f.half_width_m + cfg.side_margin_m)
    free = float(np.min(x[in_corridor], initial=math.inf)) - f.front_m
    nearest = float(np.min(np.hypot(x, y)))
    return ScanView(max(free, 0.0), nearest, nearest > turning_radius(cfg))


class SafetyInterlock:
    """A ``DriveBase`` that gates the wrapped one with the scanner; see the module docstring.

    ``kinematics`` converts wheel speeds to the body twist the rules are about. ``clock`` is the
    time base of the thread (``time.monotonic`` on the robot). Closing the interlock closes the
    drive and the lidar it wraps (it is their only user).
    """

    def __init__(
        self,
        drive: DriveBase,
        lidar: Lidar,
        cfg: SafetyConfig,
        *,
        kinematics: DiffDrive,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._drive = drive
        self._lidar = lidar
        self.cfg = cfg
        self._kin = kinematics
        self._clock = clock
        self._lock = threading.RLock()
        now = clock()
        self._state = SafetyState.STOPPED
        self._reason = "no scan yet"
        self._since = now
        self._started = now
        self._stops = 0
        self._last_scan: float | None = None
        self._view: ScanView | None = None
        self._warning = False
        self._clear_since: float | None = None  # every stop cause clear since
        self._warning_clear_since: float | None = None
        self._want_enabled = False  # the control loop asked for enabled drives
        self._drive_enabled = False  # we passed enable() on, and no quick stop or disable since
        self._reenable = False  # a release after quick stop waits for update() to re-enable
        self._seen_down = False  # the drive client has reported the drives out of operation enabled
        self._updates_since_stop = 0
        self._command_twist = Twist()
        self._limit_kind = ""
        self._limited = 0
        self._thread: threading.Thread | None = None
        self._stop_thread = threading.Event()
        self._closed = False
        self._thread_error: str = ""

    # ---------------------------------------------------------------------- the thread

    def start(self) -> None:
        """Read the scanner on the interlock's own thread (the robot; not in lock-step runs)."""
        if self._thread is not None:
            raise RuntimeError("the safety thread is already running")
        self._thread = threading.Thread(target=self._run, name="safety-interlock", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        timeout = self.cfg.silence_timeout_s
        try:
            while not self._stop_thread.is_set():
                try:
                    scan = self._lidar.read(timeout=timeout)
                except HalTimeout:
                    self.check(self._clock())
                    continue
                except HalIOError as exc:
                    self._trip(f"scanner failed: {exc}", self._clock())
                    self._stop_thread.wait(timeout)  # a failed reader fails at once: do not spin
                    continue
                self.process(scan, self._clock())
        except Exception as exc:  # a bug here must stop the robot, not vanish with the thread
            self._thread_error = f"safety thread stopped: {type(exc).__name__}: {exc}"
            log.exception("safety_thread_failed")
            self._trip(self._thread_error, self._clock())

    # ---------------------------------------------------------------------- the rules

    def process(self, scan: Scan, now: float) -> SafetyStatus:
        """One scan: stop, slow or release as its fields, status and ranges say."""
        with self._lock:
            self._last_scan = now
            # The cheapest tests first: a protective intrusion stops the drives before any geometry.
            if not scan.status_ok:
                self._trip(f"scanner status 0x{scan.status:04X}", now, scan=scan.scan_number)
            elif scan.protective_field:
                self._trip("protective field", now, scan=scan.scan_number, beams=int(scan.protective.sum()))
            stopped_by_scan = not scan.status_ok or scan.protective_field
            view = view_scan(scan, self.cfg)
            self._view = view
            self._warning = scan.warning_field
            if not stopped_by_scan and not self._zone_stop(view, now) and not self._drive_stop(now):
                self._clear(now)
            return self._status(now)

    def check(self, now: float) -> SafetyStatus:
        """No scan needed: scanner silence and drive faults (the thread calls it on each time-out)."""
        with self._lock:
            since = self._last_scan if self._last_scan is not None else self._started
            age = now - since
            if age > self.cfg.silence_timeout_s:
                limit_ms = round(self.cfg.silence_timeout_s * 1e3)
                self._trip("scanner silent", now, silent_ms=round(age * 1e3, 1), limit_ms=limit_ms)
            self._drive_stop(now)
            return self._status(now)

    def poll(self, now: float) -> SafetyStatus:
        """Lock-step: process every scan the (unthreaded) reader holds now, then ``check(now)``."""
        while True:
            try:
                scan = self._lidar.read(timeout=0.0)
            except HalTimeout:
                break
            except HalIOError as exc:
                self._trip(f"scanner failed: {exc}", now)
                break
            self.process(scan, now)
        return self.check(now)

    def _zone_stop(self, view: ScanView, now: float) -> bool:
        """Our own stop zone: moving forward with something inside the distance needed to stop."""
        v = self._speed()
        if v < MOVING_M_S:
            return False
        need = stop_distance(v, self.cfg)
        if view.free_ahead_m >= need:
            return False
        self._trip(
            "stop zone", now, free_m=round(view.free_ahead_m, 3), need_m=round(need, 3), speed_m_s=round(v, 3)
        )
        return True

    def _drive_stop(self, now: float) -> bool:
        fault = self._drive.state().fault
        if fault:
            self._trip(f"drive fault: {fault}", now)
        return bool(fault)

    def _speed(self) -> float:
        """Forward speed to stop from: the larger of what was commanded and what the wheels report."""
        wheels = self._drive.state()
        measured = self._kin.to_twist(wheels.left.velocity, wheels.right.velocity).linear
        return max(self._command_twist.linear, measured, 0.0)

    def _trip(self, reason: str, now: float, **detail: object) -> None:
        """Stop (once per stop) and restart the hold time; ``reason`` is what holds the stop now."""
        with self._lock:
            self._clear_since = None
            if self._state is SafetyState.STOPPED:
                if reason != self._reason:
                    log.warning("safety_hold", reason=reason, was=self._reason, **detail)
                    self._reason = reason
                return
            self._state = SafetyState.STOPPED
            self._reason = reason
            self._since = now
            self._stops += 1
            self._reenable = False
            self._seen_down = False
            self._updates_since_stop = 0
            # From this thread, now: quick stop brakes on the drive's steepest ramp and is a drive
            # state, so a command racing in from the control loop cannot restart the wheels.
            if self.cfg.stop_action == "quick_stop":
                self._drive.quick_stop()
                self._drive_enabled = False
            else:
                self._drive.stop()
            self._command_twist = Twist()
            log.error("safety_stop", reason=reason, action=self.cfg.stop_action, stops=self._stops, **detail)

    def _clear(self, now: float) -> None:
        """A clean scan: count toward the hold time, release a stop, end a slow-down."""
        if self._clear_since is None:
            self._clear_since = now
        if self._warning:
            self._warning_clear_since = None
        elif self._warning_clear_since is None:
            self._warning_clear_since = now
        if self._state is SafetyState.STOPPED:
            if now - self._clear_since < self.cfg.hold_s:
                return
            held = now - self._since
            log.info("safety_released", after=self._reason, stopped_s=round(held, 3))
            self._state = SafetyState.CLEAR
            self._reason = ""
            self._since = now
            if self._want_enabled and not self._drive_enabled:
                if self._stops and self.cfg.stop_action == "quick_stop":
                    # Leave quick stop, as the control loop had asked: from update(), once the drive
                    # client has seen the drives leave operation enabled (else it would take our
                    # quick stop for a drive dropping out on its own, and latch a fault).
                    self._reenable = True
                else:
                    self._enable_drive()
        if self._warning and self._state is SafetyState.CLEAR:
            self._enter(SafetyState.SLOW, "warning field", now)
            log.warning("safety_slow", reason=self._reason, limit_m_s=self.cfg.warning_speed_m_s)
        elif (
            self._state is SafetyState.SLOW
            and self._warning_clear_since is not None
            and now - self._warning_clear_since >= self.cfg.hold_s
        ):
            self._enter(SafetyState.CLEAR, "", now)
            log.info("safety_clear")

    def _enter(self, state: SafetyState, reason: str, now: float) -> None:
        self._state, self._reason, self._since = state, reason, now

    # ---------------------------------------------------------------------- the gate

    def _gate(self, left: float, right: float) -> tuple[float, float]:
        """The wheel speeds allowed now for a request of ``left``, ``right``."""
        if self._state is SafetyState.STOPPED or self._view is None:
            self._command_twist = Twist()
            return 0.0, 0.0
        asked = self._kin.to_twist(left, right)
        v, w = asked.linear, asked.angular
        kinds = []
        if self._state is SafetyState.SLOW and abs(v) > self.cfg.warning_speed_m_s:
            v = math.copysign(self.cfg.warning_speed_m_s, v)
            kinds.append("warning field")
        zone_limit = max_speed_for(self._view.free_ahead_m - self.cfg.zone_hysteresis_m, self.cfg)
        if v > zone_limit:
            v = zone_limit
            kinds.append("stop zone")
        if v < -self.cfg.max_reverse_m_s:
            v = -self.cfg.max_reverse_m_s
            kinds.append("reversing blind")
        if not self._view.turn_clear:
            # Something inside the turning radius: no turn in place, arcs no tighter than the radius.
            w_max = abs(v) / turning_radius(self.cfg)
            if abs(w) > w_max:
                w = math.copysign(w_max, w)
                kinds.append("no turn in place")
        self._note_limit(", ".join(kinds))
        self._command_twist = Twist(v, w)
        if not kinds:
            return left, right
        return self._kin.to_wheels(Twist(v, w))

    def _note_limit(self, kind: str) -> None:
        """Count limited commands; log when the kind of limit changes (not every command)."""
        if kind:
            self._limited += 1
        if kind != self._limit_kind:
            if kind:
                view = self._view
                free = None if view is None or math.isinf(view.free_ahead_m) else round(view.free_ahead_m, 2)
                log.info("safety_limit", limit=kind, free_ahead_m=free)
            else:
                log.info("safety_limit_lifted", was=self._limit_kind)
            self._limit_kind = kind

    def _status(self, now: float) -> SafetyStatus:
        view = self._view
        limit = (
            math.inf
            if view is None
            else max_speed_for(view.free_ahead_m - self.cfg.zone_hysteresis_m, self.cfg)
        )
        if self._state is SafetyState.STOPPED:
            limit = 0.0
        elif self._state is SafetyState.SLOW:
            limit = min(limit, self.cfg.warning_speed_m_s)
        return SafetyStatus(
            state=self._state,
            reason=self._reason,
            last_scan_age_s=None if self._last_scan is None else now - self._last_scan,
            stops=self._stops,
            since=self._since,
            speed_limit_m_s=limit,
            turn_in_place=view is not None and view.turn_clear,
        )

    def status(self, now: float | None = None) -> SafetyStatus:
        with self._lock:
            return self._status(self._clock() if now is None else now)

    @property
    def limited_commands(self) -> int:
        """Commands the gate changed (for diagnostics)."""
        return self._limited

    # ---------------------------------------------------------------------- DriveBase

    @property
    def stats(self) -> DeviceStats:
        return self._drive.stats

    def enable(self) -> None:
        """Enable the drives; while stopped (or leaving a quick stop) it is done after the release."""
        with self._lock:
            self._want_enabled = True
            if self._state is not SafetyState.STOPPED and not self._reenable:
                self._enable_drive()

    def _enable_drive(self) -> None:
        self._drive.enable()
        self._drive_enabled = True

    def disable(self) -> None:
        with self._lock:
            self._want_enabled = False
            self._drive_enabled = False
            self._reenable = False
            self._drive.disable()

    def command(self, left: float, right: float) -> None:
        """Wheel rad/s through the gate. Under the lock so a stop cannot interleave with it."""
        if not (math.isfinite(left) and math.isfinite(right)):
            left = right = 0.0  # the drive client logs and counts it; the gate passes a zero
        with self._lock:
            allowed = self._gate(left, right)
            self._drive.command(*allowed)

    def stop(self) -> None:
        self._drive.stop()

    def quick_stop(self) -> None:
        self._drive.quick_stop()

    def fault_reset(self) -> None:
        """Passed on: the drive clears its fault, motion stays gated until the interlock releases."""
        self._drive.fault_reset()

    def update(self, now: float) -> WheelState:
        """The drive's cycle; a fault it reports stops at once, as does a dead safety thread."""
        wheels = self._drive.update(now)
        if wheels.fault:
            self._trip(f"drive fault: {wheels.fault}", self._clock())  # at once, not at the next scan
        with self._lock:
            self._updates_since_stop += 1
            self._seen_down |= not wheels.enabled
            if self._reenable and (self._seen_down or self._updates_since_stop >= _REENABLE_AFTER_UPDATES):
                self._reenable = False
                if self._want_enabled and self._state is not SafetyState.STOPPED:
                    self._enable_drive()
        thread = self._thread
        if thread is not None and not thread.is_alive() and not self._closed:
            self._trip(self._thread_error or "safety thread not running", self._clock())
        return wheels

    def state(self) -> WheelState:
        return self._drive.state()

    def close(self) -> None:
        """Stop the thread, then close the drive (quick stop inside) and the lidar. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._stop_thread.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0 + 2 * self.cfg.silence_timeout_s)
        self._drive.close()
        self._lidar.close()

    def __enter__(self) -> SafetyInterlock:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
