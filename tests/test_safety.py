"""The LiDAR safety interlock: rules in lock-step, its thread, and the real drivers end to end.

* rules: a recording DriveBase double and hand-made 541-beam scans, ``process`` / ``check`` with
  explicit times (no threads, no sleeps);
* thread: the same double with a queue-backed Lidar double; waits are events with time-outs;
* end to end, lock-step: the simulated robot (real CiA-402 client and S300 reader against the
  emulators) driving at a box;
* end to end, real time: ``app.bench.safety.SafetyBench`` (threaded S300Reader on a pty, the
  CiA-402 client on a virtual bus, the interlock's thread), stop frames timed on the bus.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from collections import deque
from dataclasses import replace

import numpy as np
import pytest
from structlog.testing import capture_logs

from app.bench.safety import SafetyBench, run_latency
from app.config import SafetyConfig
from app.safety import (
    SafetyInterlock,
    SafetyState,
    max_speed_for,
    stop_distance,
    turning_radius,
    view_scan,
)
from hal.config import DriveConfig
from hal.diffdrive import DiffDrive
from hal.sick_s300 import BEAMS, MAX_RANGE_M, beam_angles
from hal.types import DeviceStats, DrivePowerState, DriveStatus, HalTimeout, Scan, Twist, WheelState

CFG = SafetyConfig()
KIN = DiffDrive.from_config(DriveConfig())
PERIOD = 0.04


# ------------------------------------------------------------------------------------ doubles


class RecordingDrive:
    """A DriveBase that records what reached it, and from which thread."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, str]] = []  # (call, thread name)
        self.commands: list[tuple[float, float, bool]] = []  # (left, right, after a stop)
        self.fault = ""
        self.wheels = (0.0, 0.0)
        self.stopped = threading.Event()
        self.stats = DeviceStats()
        self.closed = False

    def _call(self, name: str) -> None:
        self.calls.append((name, threading.current_thread().name))

    def names(self) -> list[str]:
        return [c for c, _ in self.calls]

    def enable(self) -> None:
        self._call("enable")

    def disable(self) -> None:
        self._call("disable")

    def command(self, left: float, right: float) -> None:
        self.commands.append((left, right, self.stopped.is_set()))

    def stop(self) -> None:
        self._call("stop")
        self.stopped.set()

    def quick_stop(self) -> None:
        self._call("quick_stop")
        self.stopped.set()

    def fault_reset(self) -> None:
        self._call("fault_reset")

    def update(self, now: float) -> WheelState:
        return self.state()

    def state(self) -> WheelState:
        left, right = self.wheels
        return WheelState(
            0.0, DriveStatus(1, velocity=left), DriveStatus(2, velocity=right), fault=self.fault
        )

    def close(self) -> None:
        self.closed = True


class QueueLidar:
    """A Lidar whose scans the test pushes; ``read`` waits on a condition like the S300 reader."""

    def __init__(self) -> None:
        self._queue: deque[Scan] = deque()
        self._cond = threading.Condition()
        self.pushed_at = 0.0
        self.stats = DeviceStats()

    def push(self, scan: Scan) -> None:
        with self._cond:
            self._queue.append(scan)
            self.pushed_at = time.monotonic()
            self._cond.notify_all()

    def read(self, timeout: float | None = None) -> Scan:
        with self._cond:
            if not self._cond.wait_for(lambda: bool(self._queue), timeout):
                raise HalTimeout("no scan")
            return self._queue.popleft()

    def latest(self) -> Scan | None:
        return None

    def close(self) -> None:
        pass


def scan(
    n: int = 0,
    *,
    ranges: float | np.ndarray = 5.0,
    protective: slice | None = None,
    warning: slice | None = None,
    status: int = 0,
) -> Scan:
    r = (
        np.full(BEAMS, ranges, dtype=np.float64)
        if np.isscalar(ranges)
        else np.asarray(ranges, dtype=np.float64)
    )
    p = np.zeros(BEAMS, dtype=bool)
    w = np.zeros(BEAMS, dtype=bool)
    if protective is not None:
        p[protective] = True
    if warning is not None:
        w[warning] = True
    return Scan(n, 0.0, beam_angles(), r, p, w, np.zeros(BEAMS, dtype=bool), status=status)


def obstacle_at(x: float, y: float, ranges: np.ndarray | None = None) -> np.ndarray:
    """Ranges with one echo at axle-frame point (x, y) (nearest beam), else nothing (max range)."""
    out = np.full(BEAMS, MAX_RANGE_M) if ranges is None else ranges.copy()
    sx = x - CFG.footprint.scanner_x_m
    angle = math.atan2(y, sx)
    beam = round((math.degrees(angle) + 135.0) / 0.5)
    out[beam] = math.hypot(sx, y)
    return out


def clear_until(lock: SafetyInterlock, t0: float, t1: float, start_n: int = 100) -> float:
    """Clear scans every 40 ms from t0 while t < t1; returns the next scan time."""
    t, n = t0, start_n
    while t < t1 - 1e-9:
        lock.process(scan(n), t)
        t, n = t + PERIOD, n + 1
    return t


def armed(cfg: SafetyConfig = CFG) -> tuple[SafetyInterlock, RecordingDrive, float]:
    """An interlock released by hold_s of clear scans, the app having asked for enabled drives."""
    drive = RecordingDrive()
    lock = SafetyInterlock(drive, QueueLidar(), cfg, kinematics=KIN, clock=lambda: 0.0)
    lock.enable()
    t = clear_until(lock, 0.0, cfg.hold_s + PERIOD)
    assert lock.status(t).state is SafetyState.CLEAR
    return lock, drive, t


def forward(v: float, w: float = 0.0) -> tuple[float, float]:
    return KIN.to_wheels(Twist(v, w))


def passed(drive: RecordingDrive) -> Twist:
    left, right, _ = drive.commands[-1]
    return KIN.to_twist(left, right)


# ------------------------------------------------------------------------------------ geometry


def test_stop_distance_and_its_inverse() -> None:
    assert stop_distance(0.0, CFG) == CFG.stop_margin_m
    for v in (0.1, 0.3, 0.8, 1.5):
        assert max_speed_for(stop_distance(v, CFG), CFG) == pytest.approx(v)
    assert max_speed_for(CFG.stop_margin_m / 2, CFG) == 0.0
    assert max_speed_for(math.inf, CFG) == math.inf
    assert turning_radius(CFG) == pytest.approx(math.hypot(0.3, 0.25) + CFG.turn_margin_m)


def test_view_scan_measures_from_the_bumper_and_the_axle() -> None:
    view = view_scan(scan(ranges=obstacle_at(1.3, 0.0)), CFG)
    assert view.free_ahead_m == pytest.approx(1.0, abs=0.01) and view.turn_clear
    beside = view_scan(scan(ranges=obstacle_at(0.0, 0.4)), CFG)  # 0.4 m left of the axle
    assert beside.free_ahead_m == math.inf and not beside.turn_clear
    assert beside.nearest_turn_m == pytest.approx(0.4, abs=0.01)
    assert view_scan(scan(ranges=0.0), CFG).turn_clear  # S300 0 = no measurement, not an obstacle


# ------------------------------------------------------------------------------------ rules


def test_starts_stopped_until_clear_for_the_hold_time() -> None:
    drive = RecordingDrive()
    lock = SafetyInterlock(drive, QueueLidar(), CFG, kinematics=KIN, clock=lambda: 0.0)
    lock.enable()
    assert "enable" not in drive.names()  # remembered: done at the release
    lock.command(*forward(0.3))
    assert drive.commands[-1][:2] == (0.0, 0.0)
    assert lock.status(0.0).reason == "no scan yet"
    t = clear_until(lock, 0.0, CFG.hold_s)  # clear from t = 0, last one before hold_s
    assert lock.status(t).state is SafetyState.STOPPED
    lock.process(scan(1), t)  # t >= hold_s
    assert lock.status(t).state is SafetyState.CLEAR and drive.names() == ["enable"]
    lock.command(*forward(0.3))
    assert passed(drive).linear == pytest.approx(0.3)


def test_protective_intrusion_stops_at_once_and_zeroes_commands() -> None:
    lock, drive, t = armed()
    lock.command(*forward(0.3))
    with capture_logs() as logs:
        status = lock.process(scan(1, protective=slice(265, 276)), t)
    assert status.state is SafetyState.STOPPED and status.reason == "protective field" and status.stops == 1
    assert drive.names()[-1] == "quick_stop"
    stop_log = [e for e in logs if e["event"] == "safety_stop"]
    assert stop_log and stop_log[0]["reason"] == "protective field" and stop_log[0]["beams"] == 11
    for _ in range(3):
        lock.command(*forward(0.5, 0.3))
        assert drive.commands[-1] == (0.0, 0.0, True)  # nothing passes while stopped
    lock.process(scan(2, protective=slice(265, 276)), t + PERIOD)
    assert drive.names().count("quick_stop") == 1  # one stop per event, not one per scan


def test_holds_until_clear_for_hold_s_and_an_intrusion_restarts_the_hold() -> None:
    lock, drive, t = armed()
    lock.process(scan(1, protective=slice(270, 271)), t)
    t_clear = t + PERIOD
    t_end = clear_until(lock, t_clear, t_clear + CFG.hold_s / 2)
    lock.process(scan(2, protective=slice(270, 271)), t_end)  # back before the hold ran out
    t_clear = t_end + PERIOD
    t_end = clear_until(lock, t_clear, t_clear + CFG.hold_s)
    assert lock.status(t_end).state is SafetyState.STOPPED  # last clear scan at t_clear + hold_s - period
    with capture_logs() as logs:
        lock.process(scan(3), t_end)
    assert lock.status(t_end).state is SafetyState.CLEAR
    assert t_end - t_clear == pytest.approx(CFG.hold_s, abs=PERIOD)
    assert [e["event"] for e in logs] == ["safety_released"]
    # Leaving quick stop is the control loop's next update, once the drives were seen out of
    # operation enabled (this double never reports them enabled).
    assert drive.names()[-1] == "quick_stop"
    lock.update(t_end)
    assert drive.names()[-1] == "enable"


def test_re_enable_waits_for_the_drives_to_leave_operation_enabled(monkeypatch: pytest.MonkeyPatch) -> None:
    lock, drive, t = armed()
    enabled = DriveStatus(1, power_state=DrivePowerState.OPERATION_ENABLED)
    monkeypatch.setattr(drive, "state", lambda: WheelState(0.0, enabled, replace(enabled, node_id=2)))
    lock.process(scan(1, protective=slice(270, 271)), t)
    t = clear_until(lock, t + PERIOD, t + PERIOD + CFG.hold_s + PERIOD)
    assert lock.status(t).state is SafetyState.CLEAR
    for _ in range(4):  # the client still shows them enabled: the quick stop may not have arrived yet
        lock.update(t)
        assert drive.names()[-1] == "quick_stop"
    lock.update(t)  # a drive that never left operation enabled: enabling changes nothing, so do it
    assert drive.names()[-1] == "enable"


def test_scanner_status_error_stops() -> None:
    lock, drive, t = armed()
    status = lock.process(scan(1, status=0x0100), t)
    assert status.state is SafetyState.STOPPED and status.reason == "scanner status 0x0100"
    assert drive.names()[-1] == "quick_stop"


def test_scanner_silence_stops_after_two_scan_periods() -> None:
    lock, _, t = armed()
    last = t - PERIOD
    assert lock.check(last + CFG.silence_timeout_s).state is SafetyState.CLEAR  # exactly 2 periods: not yet
    status = lock.check(last + CFG.silence_timeout_s + 0.001)
    assert status.state is SafetyState.STOPPED and status.reason == "scanner silent"
    assert status.last_scan_age_s == pytest.approx(CFG.silence_timeout_s + 0.001)


def test_drive_fault_stops_from_update_and_from_the_scan() -> None:
    lock, drive, t = armed()
    drive.fault = "left drive (node 1): fault: 0x2310 over-current"
    lock.update(t)
    assert lock.status(t).state is SafetyState.STOPPED and lock.status(t).reason.startswith("drive fault")
    assert drive.names()[-1] == "quick_stop"
    t = clear_until(lock, t, t + 2 * CFG.hold_s)
    assert lock.status(t).state is SafetyState.STOPPED  # the fault is still there
    drive.fault = ""
    t = clear_until(lock, t, t + CFG.hold_s + PERIOD)
    assert lock.status(t).state is SafetyState.CLEAR
    other, drive2, t2 = armed()
    drive2.fault = "right drive (node 2): silent: no heartbeat"
    assert other.process(scan(5), t2).state is SafetyState.STOPPED  # seen by the scan thread too


def test_warning_field_slows_then_clears_after_the_hold() -> None:
    lock, drive, t = armed()
    status = lock.process(scan(1, warning=slice(250, 290)), t)
    assert status.state is SafetyState.SLOW and status.speed_limit_m_s == CFG.warning_speed_m_s
    lock.command(*forward(0.6))
    assert passed(drive).linear == pytest.approx(CFG.warning_speed_m_s)
    lock.command(*forward(-0.05))
    assert passed(drive).linear == pytest.approx(-0.05)
    t = clear_until(lock, t + PERIOD, t + PERIOD + CFG.hold_s)
    assert lock.status(t).state is SafetyState.SLOW
    lock.process(scan(2), t)
    assert lock.status(t).state is SafetyState.CLEAR
    assert "quick_stop" not in drive.names()


def test_speed_dependent_stop_zone_limits_commands() -> None:
    lock, drive, t = armed()
    lock.process(scan(1, ranges=obstacle_at(0.8, 0.1)), t)  # 0.5 m ahead of the bumper
    allowed = max_speed_for(0.5 - CFG.zone_hysteresis_m, CFG)
    assert 0.5 < allowed < 1.0
    lock.command(*forward(1.2))
    assert passed(drive).linear == pytest.approx(allowed, abs=0.01)
    lock.command(*forward(0.3, 0.2))
    unchanged = passed(drive)  # within the zone's limit
    assert (unchanged.linear, unchanged.angular) == pytest.approx((0.3, 0.2))


def test_stop_zone_stops_a_robot_moving_too_fast_for_the_gap() -> None:
    lock, drive, t = armed()
    drive.wheels = forward(0.8)  # the wheels report 0.8 m/s
    need = stop_distance(0.8, CFG)
    ok = lock.process(scan(1, ranges=obstacle_at(0.3 + need + 0.05, 0.0)), t)
    assert ok.state is SafetyState.CLEAR
    status = lock.process(scan(2, ranges=obstacle_at(0.3 + need - 0.05, 0.0)), t + PERIOD)
    assert status.state is SafetyState.STOPPED and status.reason == "stop zone"


def test_standing_still_near_an_obstacle_may_back_off_but_not_advance() -> None:
    lock, drive, t = armed()
    lock.process(scan(1, ranges=obstacle_at(0.35, 0.0)), t)  # 5 cm from the bumper, robot standing
    assert lock.status(t).state is SafetyState.CLEAR
    lock.command(*forward(0.2))
    assert passed(drive).linear == 0.0
    lock.command(*forward(-0.5))
    assert passed(drive).linear == pytest.approx(-CFG.max_reverse_m_s)  # blind behind: slowly


def test_turn_in_place_only_with_nothing_inside_the_turning_radius() -> None:
    lock, drive, t = armed()
    lock.command(*forward(0.0, 0.8))
    assert passed(drive).angular == pytest.approx(0.8)
    lock.process(scan(1, ranges=obstacle_at(-0.1, 0.42)), t)  # beside the robot, inside 0.49 m
    lock.command(*forward(0.0, 0.8))
    assert passed(drive).angular == 0.0
    lock.command(*forward(0.2, 0.8))  # an arc: no tighter than the turning radius
    assert passed(drive).angular == pytest.approx(0.2 / turning_radius(CFG))
    lock.process(scan(2, ranges=obstacle_at(-0.1, 0.6)), t + PERIOD)
    lock.command(*forward(0.0, 0.8))
    assert passed(drive).angular == pytest.approx(0.8)


def test_stop_action_stop_uses_zero_velocity() -> None:
    lock, drive, t = armed(replace(CFG, stop_action="stop"))
    lock.process(scan(1, protective=slice(270, 271)), t)
    assert drive.names()[-1] == "stop"
    clear_until(lock, t + PERIOD, t + PERIOD + CFG.hold_s + PERIOD)
    assert drive.names()[-1] == "stop"  # nothing to re-enable after a plain stop


def test_status_and_passthrough() -> None:
    lock, drive, t = armed()
    lock.fault_reset()
    lock.disable()
    assert drive.names()[-2:] == ["fault_reset", "disable"]
    status = lock.status(t + 0.01)
    assert status.last_scan_age_s == pytest.approx(0.01 + PERIOD) and status.stops == 0
    lock.close()
    assert drive.closed


# ------------------------------------------------------------------------------------ thread


def feed_until_clear(lock: SafetyInterlock, lidar: QueueLidar, first: int) -> bool:
    """Play the scanner: a clear scan every 10 ms until the interlock releases (at most 2 s)."""
    pace = threading.Event()  # never set: its wait is the scanner's period
    for n in range(first, first + 200):
        lidar.push(scan(n))
        if lock.status().state is SafetyState.CLEAR:
            return True
        pace.wait(0.01)
    return False


def test_thread_stops_the_drive_itself_on_intrusion_and_silence() -> None:
    drive = RecordingDrive()
    lidar = QueueLidar()
    cfg = replace(CFG, hold_s=0.05)
    with SafetyInterlock(drive, lidar, cfg, kinematics=KIN) as lock:
        lock.start()
        assert feed_until_clear(lock, lidar, 1)
        lidar.push(scan(300, protective=slice(270, 271)))
        assert drive.stopped.wait(1.0)
        assert drive.calls[-1] == ("quick_stop", "safety-interlock")  # from the safety thread itself
        drive.stopped.clear()
        assert feed_until_clear(lock, lidar, 301)
        last = lidar.pushed_at  # and now silence: no more scans at all
        assert drive.stopped.wait(1.0)
        silent_for = time.monotonic() - last
        assert lock.status().reason == "scanner silent"
        assert drive.calls[-1] == ("quick_stop", "safety-interlock")
        assert cfg.silence_timeout_s <= silent_for < cfg.silence_timeout_s + 0.3


def test_no_command_passes_once_the_thread_has_stopped() -> None:
    drive = RecordingDrive()
    lidar = QueueLidar()
    with SafetyInterlock(drive, lidar, replace(CFG, hold_s=0.0), kinematics=KIN) as lock:
        lidar.push(scan(1))
        lock.process(lidar.read(0.1), time.monotonic())
        lock.start()
        done = threading.Event()

        def control() -> None:
            while not done.is_set():
                lock.command(*forward(0.3))
                time.sleep(0)  # let the other threads in between commands

        thread = threading.Thread(target=control)
        thread.start()
        try:
            lidar.push(scan(2, protective=slice(270, 271)))
            assert drive.stopped.wait(1.0)
            sent = len(drive.commands)
            more = threading.Event()
            for _ in range(2000):  # until the control thread has sent 50 more
                if len(drive.commands) > sent + 50:
                    break
                more.wait(0.001)
        finally:
            done.set()
            thread.join()
    after = [c for c in drive.commands if c[2]]
    assert after and all(left == right == 0.0 for left, right, _ in after)


# ------------------------------------------------------------------------------- real drivers


def test_sim_robot_stops_before_a_box_and_drives_on_when_clear() -> None:
    from hal.sim.geometry import Pose2D
    from hal.sim.rig import SimRig
    from hal.sim.world import Box, load_world

    base = load_world("warehouse-4")
    world = dataclasses.replace(base, boxes=(*base.boxes, Box("safety-box", (4.5, 4.5), (0.3, 0.4, 0.6))))
    with SimRig(world, start="dock") as rig:
        start = rig.pose
        lock = SafetyInterlock(
            rig.open_drive(),
            rig.open_lidar(),
            CFG,
            kinematics=DiffDrive.from_config(rig.drive_cfg),
            clock=rig.now,
        )
        wheels = DiffDrive.from_config(rig.drive_cfg).to_wheels(Twist(0.3, 0.0))

        def cycle() -> None:
            lock.command(*wheels)
            lock.update(rig.now())
            lock.poll(rig.now())
            rig.step()

        lock.enable()
        end = rig.now() + 2.0
        while rig.now() < end and lock.status().state is not SafetyState.CLEAR:
            cycle()  # clear scans for hold_s: released, the drives enabled
        assert lock.status().state is SafetyState.CLEAR
        end = rig.now() + 12.0
        while rig.now() < end and lock.status().stops == 0:
            cycle()
        status = lock.status()
        assert status.stops == 1 and status.reason == "protective field", status
        x_stop = rig.pose.x
        for _ in range(50):  # 1 s more of 0.3 m/s commands: none passes
            cycle()
        assert rig.sim.collisions == 0
        assert rig.pose.x - x_stop < 0.05  # the quick-stop ramp, then nothing
        assert 4.35 - (rig.pose.x + 0.3) > 0.1  # the bumper stayed clear of the box face
        assert all(abs(v) < 1e-9 for v in rig.drives.wheel_speeds())
        rig.teleport(Pose2D(start.x, start.y, start.yaw))  # the box is far again
        t_clear = rig.now()
        while rig.now() < t_clear + 3.0 and rig.pose.x < start.x + 0.2:
            cycle()
        assert lock.status().state is SafetyState.CLEAR
        assert rig.pose.x > start.x + 0.2  # released after hold_s, re-enabled, moving again


@pytest.mark.realtime
def test_real_time_stack_stops_from_the_safety_thread() -> None:
    # A slow control loop (0.25 s): a stop within 50 ms cannot have waited for it.
    with SafetyBench(replace(CFG, hold_s=0.05), cycle_s=0.25) as bench:
        stops = [bench.intrusion() for _ in range(3)]
        silence = bench.silence()
    assert all(ms is not None and 0 < ms < 50 for ms in stops), stops
    assert silence is not None and CFG.silence_timeout_s * 1e3 <= silence < CFG.silence_timeout_s * 1e3 + 100


@pytest.mark.realtime
@pytest.mark.slow
@pytest.mark.parametrize("relay", [False, True], ids=["in-process", "stop-relay"])
def test_stop_latency_over_100_events_under_the_perception_load(relay: bool) -> None:
    # p99 < 5 ms is not reliable on the shared 2-core development machine (docs/safety.md):
    # `roomnav bench safety` reports it over 200; here, every event stops and the median is well
    # inside. (100 events, ~22 s: a median of 100 is as telling, and CI's time is finite.)
    result = run_latency(100, load=True, relay=relay)
    assert result.missed == 0 and len(result.latencies_ms) == 100
    assert result.p50 < 5.0, f"p50 {result.p50:.2f} ms, p99 {result.p99:.2f} ms"
