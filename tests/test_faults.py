"""Fault injection (app.faults): each named fault in the demo mission, through the real drivers.

Fast tests inject the fault 3 s into the mission, while init_rotate turns the robot in place at
0.4 rad/s (wheels at +-0.9 rad/s), and run a few seconds past its end: the stop is read from the
drive emulators (ground truth: the wheel speeds, and the target velocity of a drive in operation
enabled), the report from the navigator's state and reason, the recovery from the wheels turning
again in init_rotate. Lock-step and seeded: the same run every time. The slow tests run whole
missions with faults that clear and assert the goal is still reached.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import pytest

from app.config import Config
from app.demo import DEMO_START, demo_config, demo_goal, demo_map_dir, goal_image_for
from app.faults import FAULTS, Fault, FaultRecord, FaultSpecError, FaultWatch, fault_events, parse_faults
from app.mission import CycleReport, MissionResult, run_sim_mission
from hal.sim.rig import SimRig
from hal.types import DrivePowerState

AT = 3.0  # mission seconds: init_rotate has the robot turning in place
STOPPED = 0.01  # rad/s: a wheel slower than this stands
TURNING = 0.5  # rad/s: init_rotate's wheels turn at 0.9


@dataclass(frozen=True, slots=True)
class Tick:
    t: float
    state: str
    reason: str
    safety: str
    wheels: tuple[float, float]  # emulated wheel speeds, rad/s
    commands: tuple[float, float]  # target velocity each drive obeys (0 unless operation enabled)
    yaw: float  # ground truth heading


@dataclass
class Run:
    result: MissionResult
    record: FaultRecord
    ticks: list[Tick] = field(default_factory=list)

    @property
    def start(self) -> float:
        assert self.record.started is not None
        return self.record.started

    @property
    def end(self) -> float:
        assert self.record.ended is not None
        return self.record.ended

    def first(self, since: float, what: str) -> Tick:
        """The first tick at or after ``since`` where ``what`` holds (standing, turning, fault, ...)."""
        tests = {
            "standing": lambda k: max(map(abs, k.wheels)) < STOPPED,
            "turning": lambda k: k.state == "init_rotate" and min(map(abs, k.wheels)) > TURNING,
            "fault": lambda k: k.state == "fault",
            "not fault": lambda k: k.state != "fault",
        }
        for k in self.ticks:
            if k.t >= since - 1e-6 and tests[what](k):
                return k
        raise AssertionError(f"never {what} after {since:.1f} s: {[(k.t, k.state) for k in self.ticks][-5:]}")

    def assert_stopped_while_faulted(self, within_s: float) -> Tick:
        """The wheels stand within ``within_s`` of the fault's start, and no drive obeys a non-zero
        target until the navigator leaves ``fault``."""
        stop = self.first(self.start, "standing")
        assert stop.t - self.start <= within_s + 1e-6, (stop.t - self.start, within_s)
        leave = self.first(stop.t, "not fault").t
        held = [k for k in self.ticks if stop.t <= k.t < leave]
        assert held and all(max(map(abs, k.wheels)) < STOPPED for k in held)
        assert all(k.commands == (0.0, 0.0) for k in held if k.t >= stop.t)
        return stop

    def assert_recovers(self, within_s: float) -> Tick:
        """After the fault ended: init_rotate again, the wheels turning, within ``within_s``."""
        again = self.first(self.end, "turning")
        assert again.t - self.end <= within_s, (again.t - self.end, within_s)
        back = ("fault", "init_rotate")
        recovered = [r for _, src, dst, _, r in self.result.transitions if (src, dst) == back]
        assert recovered and recovered[-1].startswith("faults clear for 2.0 s")
        return again


def run_with(spec: str, max_time_s: float, cfg: Config | None = None) -> Run:
    map_dir = demo_map_dir()
    watch = FaultWatch(spec)
    ticks: list[Tick] = []

    def probe(rig: SimRig, report: CycleReport) -> None:
        enabled = DrivePowerState.OPERATION_ENABLED
        drives = rig.drives.drives.values()
        commands = [d.target_velocity_rad_s if d.power_state is enabled else 0.0 for d in drives]
        ticks.append(
            Tick(report.now, report.state, report.reason, report.safety, rig.drives.wheel_speeds(),
                 (commands[0], commands[1]), rig.pose.yaw)
        )
        watch.probe(rig, report)

    result = run_sim_mission(
        cfg or demo_config(map_dir), map_dir, world="warehouse-4", variant=None, start=DEMO_START,
        goal_image_id=goal_image_for(map_dir, "packing"), max_time_s=max_time_s, events=watch.events(seed=0),
        probe=probe,
    )
    (record,) = watch.finish(result)
    assert result.collisions == 0
    return Run(result, record, ticks)


def fault_reason(run: Run) -> str:
    assert run.result.faults, "the navigator never entered fault"
    t, reason = run.result.faults[0]
    assert t >= run.start - 1e-6
    return reason


# ------------------------------------------------------------------------------------ the spec


def test_a_spec_names_faults_with_time_and_duration() -> None:
    assert parse_faults("drive_fault@30:5, camera_dropout@60,kidnap") == [
        Fault("drive_fault", 30.0, 5.0),
        Fault("camera_dropout", 60.0, FAULTS["camera_dropout"].duration_s),
        Fault("kidnap", FAULTS["kidnap"].at_s, 0.0),
    ]
    assert parse_faults("scanner_silent:inf") == [Fault("scanner_silent", 30.0, math.inf)]
    events = fault_events("scanner_silent@10:2,drive_silent@5:1", seed=1)
    assert [t for t, _ in events] == [5.0, 6.0, 10.0, 12.0]  # start and end of each, in time order
    assert [t for t, _ in fault_events("perception_stall@4,drive_fault@8:inf")] == [4.0, 8.0]  # no undoing


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ("drive_fualt@30", "unknown fault 'drive_fualt' (valid: drive_fault, drive_silent, "),
        ("drive_fault@soon", "fault 'drive_fault@soon': time 'soon' is not a number of seconds"),
        ("drive_fault@30:-1", "fault 'drive_fault@30:-1': duration '-1' must be a number >= 0 or inf"),
        ("drive_fault@inf", "fault 'drive_fault@inf': time 'inf' must be a finite number >= 0"),
        ("drive_fault@1@2", "fault 'drive_fault@1@2': expected name[@t][:duration], e.g. drive_fault@30:5"),
        (" , ", "no fault named"),
    ],
)
def test_a_bad_spec_says_what_is_wrong(spec: str, message: str) -> None:
    with pytest.raises(FaultSpecError, match="^" + message.replace("(", r"\(").replace("[", r"\[")):
        parse_faults(spec)


def test_every_fault_has_a_test_here() -> None:
    names = {name for name in globals() if name.startswith("test_")}
    for fault in FAULTS:
        assert any(fault in name for name in names), f"no test for the fault {fault}"


# ------------------------------------------------------------------------------------ drives


def test_drive_fault_stops_reports_the_emcy_and_recovers_after_the_cause_is_gone() -> None:
    run = run_with(f"drive_fault@{AT}:2", max_time_s=9.5)
    run.assert_stopped_while_faulted(within_s=0.3)
    assert fault_reason(run) == (
        "drive fault: left drive (node 1): fault: 0x2310 over-current (continuous, output side)"
    )
    # the resets sent while the cause was there were refused: still in fault when it went
    assert run.first(run.first(run.start, "fault").t, "not fault").t >= run.end
    run.assert_recovers(within_s=4.0)


def test_drive_fault_trip_is_cleared_by_the_first_fault_reset() -> None:
    run = run_with(f"drive_fault@{AT}:0", max_time_s=8.0)
    run.assert_stopped_while_faulted(within_s=0.3)
    assert "0x2310 over-current" in fault_reason(run)
    run.assert_recovers(within_s=5.0)  # a reset after 1 s, the hold of 2 s, enabling


def test_drive_fault_that_never_clears_fails_the_mission_naming_it() -> None:
    base = demo_config(demo_map_dir())
    cfg = replace(base, navigator=replace(base.navigator, fault_timeout_s=5.0))
    run = run_with(f"drive_fault@{AT}:inf", max_time_s=20.0, cfg=cfg)
    run.assert_stopped_while_faulted(within_s=0.3)
    assert run.result.final_state == "stopped"
    assert run.result.reason == (
        "fault not cleared in 5 s (drive fault: left drive (node 1): fault: 0x2310 over-current "
        "(continuous, output side)): giving up"
    )
    assert all(max(map(abs, k.wheels)) < STOPPED for k in run.ticks if k.t >= run.start + 0.3)


def test_drive_silent_mid_mission_stops_both_wheels_and_recovers() -> None:
    run = run_with(f"drive_silent@{AT}:2", max_time_s=9.5)
    # the silent drive stops itself at its RPDO deadline (0.35 s), the other by the client and interlock
    run.assert_stopped_while_faulted(within_s=0.6)
    reason = fault_reason(run)
    assert reason.startswith("drive fault: left drive (node 1): silent: no ")
    run.assert_recovers(within_s=4.0)


# ------------------------------------------------------------------------------------ CAN bus


def test_can_drop_half_the_frames_is_a_silent_drive_stop_and_recovery() -> None:
    run = run_with(f"can_drop@{AT}:2", max_time_s=9.5)
    t, reason = run.result.faults[0]
    assert run.start <= t <= run.end and "silent: no " in reason
    stop = run.first(t, "standing")
    assert stop.t - t <= 0.3
    leave = run.first(stop.t, "not fault").t
    assert all(k.commands == (0.0, 0.0) for k in run.ticks if stop.t <= k.t < leave)
    run.assert_recovers(within_s=4.0)


def test_can_delay_past_the_deadlines_stops_then_drives_on_late_frames() -> None:
    run = run_with(f"can_delay@{AT}:3", max_time_s=10.0)
    run.assert_stopped_while_faulted(within_s=0.6)
    assert "silent: no " in fault_reason(run)
    # once the late frames flow steadily the drives are healthy again, still inside the delay
    assert run.first(run.first(run.start, "fault").t, "not fault").t < run.end
    run.assert_recovers(within_s=2.0)


def test_can_lag_within_the_time_outs_is_ridden_through() -> None:
    run = run_with(f"can_lag@{AT}:5", max_time_s=9.0)
    assert run.result.faults == [] and run.record.reported is None
    during = [k for k in run.ticks if run.start + 0.2 <= k.t <= run.end]
    assert during and all(k.state == "init_rotate" and min(map(abs, k.wheels)) > TURNING for k in during)


# ------------------------------------------------------------------------------------ scanner


def test_scanner_crc_storm_stops_at_the_silence_time_out_naming_the_crc_errors() -> None:
    run = run_with(f"scanner_crc@{AT}:2", max_time_s=9.5)
    run.assert_stopped_while_faulted(within_s=0.3)
    reason = fault_reason(run)
    assert reason.startswith("interlock fault: scanner silent (") and "telegrams failed CRC" in reason
    assert all(k.safety == "stopped" for k in run.ticks if run.start + 0.1 <= k.t <= run.end)
    run.assert_recovers(within_s=4.0)


def test_scanner_truncated_telegrams_stop_the_robot_until_they_pass_again() -> None:
    run = run_with(f"scanner_truncated@{AT}:2", max_time_s=9.5)
    t, reason = run.result.faults[0]
    assert t - run.start <= 1.0
    assert reason.startswith("interlock fault: scanner silent") and "cut short" in reason
    stop = run.first(t, "standing")
    assert stop.t - t <= 0.2
    assert run.first(stop.t, "not fault").t > run.end  # intermittent scans never held clear for long
    run.assert_recovers(within_s=4.0)


def test_scanner_garbage_between_telegrams_is_ridden_through() -> None:
    run = run_with(f"scanner_garbage@{AT}:3", max_time_s=7.0)
    assert run.result.faults == [] and run.result.interlock_stops == 0
    during = [k for k in run.ticks if run.start <= k.t <= run.end]
    assert during and all(k.safety == "clear" and min(map(abs, k.wheels)) > TURNING for k in during)


def test_scanner_silent_stops_at_once_and_recovers() -> None:
    run = run_with(f"scanner_silent@{AT}:2", max_time_s=9.5)
    run.assert_stopped_while_faulted(within_s=0.3)
    assert fault_reason(run) == "interlock fault: scanner silent"
    run.assert_recovers(within_s=4.0)


# ------------------------------------------------------------------------------------ camera


def test_camera_dropout_stops_reports_no_frame_and_recovers() -> None:
    run = run_with(f"camera_dropout@{AT}:2", max_time_s=9.0)
    run.assert_stopped_while_faulted(within_s=0.3)
    assert fault_reason(run) == "stale: camera (no frame)"
    run.assert_recovers(within_s=3.0)


def test_camera_frozen_is_told_from_a_live_camera_and_stops_the_robot() -> None:
    run = run_with(f"camera_frozen@{AT}:2", max_time_s=9.0)
    run.assert_stopped_while_faulted(within_s=0.4)
    reason = fault_reason(run)
    assert reason.startswith("stale: camera (frozen: frame ") and reason.endswith(" again)")
    run.assert_recovers(within_s=3.0)


# ------------------------------------------------------------------------------------ compute


def test_perception_stall_of_2_s_the_drives_stop_on_their_rpdo_deadline() -> None:
    run = run_with(f"perception_stall@{AT}", max_time_s=9.5)
    before = [k for k in run.ticks if k.t < run.start]
    after = run.first(run.start + 1.0, "fault")  # the first cycle after the stall, 2 s later
    assert after.t - before[-1].t == pytest.approx(2.1, abs=0.01)  # no cycle in between
    # commanded: 0.4 rad/s in place; the last command held for 2 s would have turned 0.84 rad. The
    # drives' RPDO deadline (0.35 s) quick-stopped them: about 0.15 rad.
    turned = abs(math.remainder(after.yaw - before[-1].yaw, math.tau))
    assert turned < 0.25, turned
    assert max(map(abs, after.wheels)) < STOPPED and after.commands == (0.0, 0.0)
    reason = fault_reason(run)
    assert "control loop (no cycle for 2.1 s)" in reason and "after EMCY 0x8250 RPDO timeout" in reason
    run.assert_recovers(within_s=4.0)


# ------------------------------------------------------------------------------------ kidnapping


def test_kidnap_into_the_office_is_noticed_by_roomnet_and_replanned() -> None:
    run = run_with("kidnap@20", max_time_s=26.0)  # seeking dock->storage since 16.4 s
    assert run.result.faults == []  # nothing is broken: no stop needed
    assert run.record.reported is not None and run.record.reported - run.start < 10.0
    assert run.record.report.startswith("belief: office (p=") and "off dock->storage" in run.record.report
    planned = [r for _, src, _, _, r in run.result.transitions if src == "replan"]
    assert planned == ["plan office->packing"]


# ------------------------------------------------------------------------------------ whole missions


@pytest.mark.slow
def test_demo_mission_through_a_drive_fault_and_a_camera_dropout_reaches_the_goal() -> None:
    map_dir = demo_map_dir()
    cfg = demo_config(map_dir)
    goal_pose, image = demo_goal(map_dir, cfg, None)
    watch = FaultWatch("drive_fault@40:3,camera_dropout@100:2")
    result = run_sim_mission(
        cfg, map_dir, world="warehouse-4", variant=None, start=DEMO_START, goal_image=image,
        goal_pose=(goal_pose.x, goal_pose.y), max_time_s=500.0, events=watch.events(seed=0),
        probe=watch.probe,
    )
    records = watch.finish(result)
    assert result.success, (result.final_state, result.reason, result.distance_to_goal_m, result.faults)
    assert result.collisions == 0
    assert [r.split(":")[0] for _, r in result.faults] == ["drive fault", "stale"]
    for rec in records:
        assert rec.reported is not None and rec.stopped is not None and rec.moving is not None, rec.line()
        assert rec.stopped - rec.reported <= 0.3


# ------------------------------------------------------------------------------------ the demo


def test_demo_with_faults_says_what_happened(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from app import demo

    code = demo.main(None, variant=None, out_dir=tmp_path, max_time_s=7.0, faults=f"camera_dropout@{AT}:1")
    out = capsys.readouterr().out
    assert code == 1  # the goal is not reached in 7 s
    assert "[   5.0 s] FAULT camera_dropout for 1 s: the camera delivers no frame" in out
    assert "[   5.0 s] fault         stale: camera (no frame)" in out
    assert "[   6.0 s] FAULT camera_dropout cleared" in out
    assert "faults: 1 reported by the robot" in out
    assert "  camera_dropout at 5.0 s, reported 5.0 s (+0.0): stale: camera (no frame), wheels stopped" in out


def test_demo_refuses_an_unknown_fault_naming_the_valid_ones(capsys: pytest.CaptureFixture[str]) -> None:
    from app.cli import main

    assert main(["demo", "--faults", "drive_fault@30,gremlins"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("roomnav: --faults: unknown fault 'gremlins' (valid: drive_fault, ")
    assert main(["demo", "--faults", "list"]) == 0
    assert "perception_stall   at 30 s for 2 s: " in capsys.readouterr().out
