"""A whole baseline mission in the simulator, in lock-step, through the real drivers.

``run_baseline_mission`` is ``app.mission.run_sim_mission`` for the classical stack: the same
``SimRig`` (CiA-402 client on the virtual bus, S300 reader on telegram bytes), the same
``SafetyInterlock`` in front of the drives, the same 10 Hz cycle and the same counting of
collisions and interlock stops; the result has ``MissionResult``'s fields plus the localisation
error (the estimate against the simulator's true pose, every cycle).

The robot is given the goal *pose* (where the goal picture was taken) and an initial pose the way
an operator gives one in Nav2 ("2D Pose Estimate"): the true start pose plus Gaussian noise
(``GUESS_SIGMA_XY_M``, ``GUESS_SIGMA_YAW_RAD``), drawn from the mission's seed; the particles are
spread around it with the covariance RViz sends (``FilterConfig.initial_sigma_*``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from app.baseline.control import BaselineConfig, BaselineCycle, BaselineLoop
from app.baseline.occupancy import OccupancyMap, shipped_map
from app.config import Config
from app.mission import MissionResult
from app.odometry import wrap
from app.safety import SafetyInterlock
from hal.diffdrive import DiffDrive
from hal.sim.geometry import Pose2D
from hal.sim.world import World

if TYPE_CHECKING:
    from hal.sim.rig import SimRig

__all__ = ["SETTLE_UPDATES", "BaselineResult", "initial_pose_guess", "run_baseline_mission"]


GUESS_SIGMA_XY_M = 0.25  # how far off an operator's click is (per axis)
GUESS_SIGMA_YAW_RAD = math.radians(10.0)
SETTLE_UPDATES = 3  # the error's max is taken once the filter has made this many updates


@dataclass
class BaselineResult(MissionResult):
    """``MissionResult`` plus the localisation error: |estimate - true position| every cycle."""

    loc_error_median_m: float = math.nan  # over the mission's cycles
    loc_error_max_m: float = math.nan  # over the cycles after the first SETTLE_UPDATES filter updates
    loc_yaw_error_max_rad: float = math.nan  # ditto, heading
    loc_error_initial_m: float = math.nan  # the operator's initial pose guess
    localisation: list[tuple[float, float, float]] = field(default_factory=list)  # t, xy error, yaw error
    filter_updates: int = 0


def initial_pose_guess(true_start: Pose2D, sigma_xy: float, sigma_yaw: float, seed: int) -> Pose2D:
    """The operator's initial pose: the true one plus seeded Gaussian noise."""
    rng = np.random.default_rng([seed, 0x1A5E])  # its own stream: the filter's draws do not move it
    dx, dy = rng.normal(0.0, sigma_xy, 2)
    return Pose2D(true_start.x + float(dx), true_start.y + float(dy),
                  wrap(true_start.yaw + float(rng.normal(0.0, sigma_yaw))))


def run_baseline_mission(
    cfg: Config,
    *,
    world: str,
    variant: str | None,
    start: Pose2D,
    goal_pose: Pose2D,
    max_time_s: float = 300.0,
    control_period_s: float = 0.1,
    seed: int = 0,
    baseline: BaselineConfig | None = None,
    occupancy: OccupancyMap | World | None = None,
    initial_pose: Pose2D | None = None,
    on_cycle: Callable[[BaselineCycle], None] | None = None,
    events: Sequence[tuple[float, Callable[[SimRig], None]]] = (),
    probe: Callable[[SimRig, BaselineCycle], None] | None = None,
) -> BaselineResult:
    """Run one baseline mission: localise on the map of ``world``'s unchanged scene (``occupancy``,
    default the shipped world's), drive from ``start`` in scene ``variant`` to ``goal_pose``.
    ``initial_pose`` overrides the seeded operator guess; ``events`` are (time, action) pairs
    applied to the rig on the way and ``probe(rig, cycle)`` runs after every cycle, as in
    ``run_sim_mission`` (``app.faults.FaultWatch`` reads the emulated wheels there)."""
    from hal.sim.rig import SimRig, wait_until

    bcfg = baseline or BaselineConfig()
    if occupancy is None:
        grid = shipped_map(world)
    elif isinstance(occupancy, World):
        grid = OccupancyMap.of(occupancy)
    else:
        grid = occupancy
    guess = initial_pose or initial_pose_guess(start, GUESS_SIGMA_XY_M, GUESS_SIGMA_YAW_RAD, seed)
    pending = sorted(events, key=lambda e: e[0])
    with SimRig(world, variant=variant, start=start, seed=seed) as rig:
        kin = DiffDrive.from_config(rig.drive_cfg)
        raw_drive = rig.open_drive()
        lidar = rig.open_lidar()
        interlock = SafetyInterlock(raw_drive, lidar, cfg.safety, kinematics=kin, clock=rig.now)
        interlock.enable()
        wait_until(rig, lambda: interlock.update(rig.now()).enabled, 2.0)
        loop = BaselineLoop(cfg, bcfg, grid, lidar, interlock, kin, goal_pose, seed=seed)
        loop.start(guess)
        steps = max(1, round(control_period_s / rig.sim.dt))
        result = BaselineResult(False, False, "", "", 0.0, math.inf, 0.0, 0, 0, 0)
        t_start = rig.now()
        last = (rig.pose.x, rig.pose.y)
        state = ""
        settled: list[tuple[float, float]] = []  # (xy, yaw) errors once the filter has settled
        while rig.now() - t_start < max_time_s:
            while pending and rig.now() - t_start >= pending[0][0]:
                pending.pop(0)[1](rig)
                last = (rig.pose.x, rig.pose.y)  # a kidnapping is no path driven
            # a stall asked for on the rig (app.faults' perception_stall) as in run_sim_mission: the
            # cycle's computation does not return for that long; the world and the drives run on,
            # nothing is commanded (the drives' RPDO deadline stops them)
            stall, rig.compute_stall_s = rig.compute_stall_s, 0.0
            if stall > 0.0:
                rig.advance(stall)
            report = loop.tick(rig.now())
            result.tick_ms.append(report.timings_ms.get("total", 0.0))
            p = rig.pose
            result.trajectory.append((rig.now(), p.x, p.y, report.state))
            est = report.pose
            error = (math.hypot(est.x - p.x, est.y - p.y), abs(wrap(est.yaw - p.yaw)))
            result.localisation.append((rig.now(), *error))
            if loop.localiser.updates >= SETTLE_UPDATES:
                settled.append(error)
            result.path_length_m += math.hypot(p.x - last[0], p.y - last[1])
            last = (p.x, p.y)
            if report.state != state:
                result.transitions.append((rig.now(), state or "idle", report.state, "", report.reason))
                if report.state == "fault":
                    result.faults.append((report.now, report.reason))
                state = report.state
            if on_cycle is not None:
                on_cycle(report)
            if probe is not None:
                probe(rig, report)
            if loop.declared or report.state == "failed":
                break
            for _ in range(steps):
                rig.step()
        result.declared = loop.declared
        result.final_state = loop.state
        if loop.declared or loop.state == "failed":
            result.reason = loop.reason
        else:
            result.reason = f"time out ({loop.state})"
        result.sim_time_s = rig.now() - t_start
        result.collisions = rig.sim.collisions
        result.interlock_stops = interlock.status(rig.now()).stops
        result.replans = loop.replans
        result.distance_to_goal_m = math.hypot(rig.pose.x - goal_pose.x, rig.pose.y - goal_pose.y)
        result.success = result.declared and result.distance_to_goal_m <= 0.5
        result.goal_room = rig.sim.world.room_at(goal_pose.x, goal_pose.y) or ""
        result.final_room = rig.room() or ""
        result.filter_updates = loop.localiser.updates
        result.loc_error_initial_m = math.hypot(guess.x - start.x, guess.y - start.y)
        if result.localisation:
            result.loc_error_median_m = float(np.median([e for _, e, _ in result.localisation]))
        if settled:
            result.loc_error_max_m = max(e for e, _ in settled)
            result.loc_yaw_error_max_rad = max(a for _, a in settled)
        interlock.stop()
        interlock.update(rig.now())
    return result
