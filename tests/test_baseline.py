"""The classical baseline (app.baseline): map, sensor model, particle filter, planner, follower,
whole missions through the real drivers, and the evaluation running both methods.

Scans here are real simulated ones: ray-cast by MuJoCo, encoded as S300 telegrams by the scanner
emulator, decoded by the real reader (``SimRig``). Everything is seeded and lock-step.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from app.baseline.follower import FollowerConfig, FollowPhase, PathFollower
from app.baseline.likelihood import LikelihoodConfig, LikelihoodField, select_beams
from app.baseline.mission import run_baseline_mission
from app.baseline.occupancy import FREE, OCCUPIED, UNKNOWN, OccupancyMap, distance_transform, shipped_map
from app.baseline.particles import Localiser, low_variance_resample
from app.baseline.planner import ObstacleLayer, PathPlanner
from app.config import Config
from app.odometry import OdomPose, wrap
from hal.sick_s300 import S300Reader
from hal.sim.geometry import Pose2D
from hal.sim.rig import SimRig
from hal.sim.world import box_rect, load_world
from hal.types import Scan, Twist

SCANNER_X = Config().safety.footprint.scanner_x_m
DOCK = Pose2D(4.5, 3.5, 0.3)  # in the loading dock, both pallets and the pillar in view


@pytest.fixture(scope="module")
def w4() -> OccupancyMap:
    return shipped_map("warehouse-4")


def _scan_at(rig: SimRig, lidar: S300Reader, pose: Pose2D) -> Scan:
    """The next real scan (telegram -> reader) from ``pose``."""
    rig.teleport(pose)
    before = lidar.latest()
    while True:
        rig.step()
        lidar.poll()
        scan = lidar.latest()
        if scan is not None and (before is None or scan.scan_number != before.scan_number):
            # the telegram emitted at this step was ray-cast after the teleport
            return scan


@pytest.fixture()
def rig_lidar(request: pytest.FixtureRequest) -> Iterator[tuple[SimRig, S300Reader]]:
    variant = getattr(request, "param", None)
    with SimRig("warehouse-4", variant=variant, start=DOCK) as rig:
        yield rig, rig.open_lidar()


# ------------------------------------------------------------------------------------ the map


def test_distance_transform_is_the_exact_euclidean_distance_up_to_its_cap() -> None:
    rng = np.random.default_rng(0)
    occupied = rng.random((50, 70)) < 0.01
    d = distance_transform(occupied, 0.05, 1.0)
    jj, ii = np.nonzero(occupied)
    j, i = np.mgrid[0:50, 0:70]
    brute = np.sqrt(((j[..., None] - jj) ** 2 + (i[..., None] - ii) ** 2).min(axis=-1)) * 0.05
    assert np.allclose(d, np.minimum(brute, 1.0))


def test_map_is_the_base_scene_seen_in_the_scan_plane(w4: OccupancyMap) -> None:
    # walls, racks, pillars and boxes occupy cells; rooms are free; outside the building is unknown
    assert w4.cells[w4.index(0.02, 3.0)] == OCCUPIED  # the dock's west wall
    assert w4.cells[w4.index(6.2, 4.8)] == OCCUPIED  # the dock pillar
    assert w4.cells[w4.index(4.5, 3.5)] == FREE
    assert w4.cells[w4.index(9.0, 3.5)] == FREE  # the dock-storage doorway
    assert (w4.cells[:, -1] == UNKNOWN).all()  # x = 16: beyond the half-open rooms
    with pytest.raises(ValueError, match="base scene"):
        OccupancyMap.of(load_world("warehouse-4").with_variant("moved"))


@pytest.mark.parametrize("rig_lidar", [None], indirect=True)
def test_a_real_scan_fits_the_map_at_the_true_pose_only(
    w4: OccupancyMap, rig_lidar: tuple[SimRig, S300Reader]
) -> None:
    rig, lidar = rig_lidar
    field = LikelihoodField(w4, LikelihoodConfig(max_beams=541), SCANNER_X)
    for pose in (DOCK, Pose2D(12.0, 10.0, 2.0), Pose2D(3.0, 9.5, -1.0)):
        beams = select_beams(_scan_at(rig, lidar, pose), field.cfg)
        assert len(beams) == 541  # a closed building: every beam has an echo within range
        assert field.fit(pose.x, pose.y, pose.yaw, beams) == 1.0  # every echo within 0.1 m of the map
        shifted = field.fit(pose.x + 0.2, pose.y + 0.2, pose.yaw, beams)
        turned = field.fit(pose.x, pose.y, pose.yaw + math.radians(5.0), beams)
        assert shifted < 0.7 and turned < 0.8  # measured 0.35-0.65 and 0.62-0.77
        xs, ys = np.array([pose.x, pose.x + 0.1]), np.array([pose.y, pose.y + 0.1])
        ll = field.log_likelihood(xs, ys, np.full(2, pose.yaw), beams)
        assert ll[0] > ll[1]


# ------------------------------------------------------------------------ the particle filter


def test_low_variance_resampling_keeps_the_proportions() -> None:
    rng = np.random.default_rng(1)
    assert (low_variance_resample(np.array([0.0, 1.0, 0.0]), rng) == 1).all()
    n = 1000
    idx = low_variance_resample(np.full(n, 1.0 / n), rng)
    assert sorted(idx.tolist()) == list(range(n))  # uniform weights: every particle exactly once
    w = np.array([0.5, 0.25, 0.25])
    counts = np.bincount(low_variance_resample(np.repeat(w / 100, 100), rng) // 100, minlength=3)
    assert counts.tolist() == [150, 75, 75]  # systematic: within one of N * w, here exact


def _localise(
    occupancy: OccupancyMap, rig: SimRig, lidar: S300Reader, guess: Pose2D, steps: list[Pose2D], seed: int
) -> list[float]:
    """Feed the localiser a real scan at each true pose, the odometry being the exact motion since
    the first one (teleports: no wheel error). Returns the position error after each pose."""
    loc = Localiser(occupancy, scanner_x_m=SCANNER_X, seed=seed)
    origin = steps[0]
    errors = []
    for k, true in enumerate(steps):
        lx, ly = OdomPose(origin.x, origin.y, origin.yaw).to_robot(true.x, true.y)
        odom = OdomPose(lx, ly, true.yaw - origin.yaw)
        if k == 0:
            loc.set_initial_pose(guess, odom)
        est = loc.update(odom, _scan_at(rig, lidar, true))
        errors.append(math.hypot(est.x - true.x, est.y - true.y))
    assert loc.updates == len(steps)  # every pose is 0.15 m or 0.2 rad on: each one an update
    return errors


def _drive_steps(start: Pose2D, n: int = 6) -> list[Pose2D]:
    """A short drive: 0.15 m forward, then a turn of 0.2 rad, alternating."""
    out, p = [start], start
    for k in range(n - 1):
        if k % 2 == 0:
            p = Pose2D(p.x + 0.15 * math.cos(p.yaw), p.y + 0.15 * math.sin(p.yaw), p.yaw)
        else:
            p = Pose2D(p.x, p.y, wrap(p.yaw + 0.2))
        out.append(p)
    return out


@pytest.mark.parametrize("rig_lidar", [None], indirect=True)
def test_particle_filter_converges_from_an_operators_guess(
    w4: OccupancyMap, rig_lidar: tuple[SimRig, S300Reader]
) -> None:
    rig, lidar = rig_lidar
    guess = Pose2D(DOCK.x + 0.35, DOCK.y - 0.25, DOCK.yaw + math.radians(10.0))  # 0.43 m, 10 deg off
    errors = _localise(w4, rig, lidar, guess, _drive_steps(DOCK), seed=3)
    assert errors[-1] < 0.1 and max(errors[2:]) < 0.2, errors


@pytest.mark.parametrize("rig_lidar", ["moved", "obstacles"], indirect=True)
def test_changed_scenes_lower_the_fit_but_the_filter_still_converges(
    w4: OccupancyMap, rig_lidar: tuple[SimRig, S300Reader]
) -> None:
    """What is true in these scenes: the scan fits the map of the unchanged site worse (moved
    pallets, new boxes), and the likelihood field's random part absorbs it; localisation holds."""
    rig, lidar = rig_lidar
    field = LikelihoodField(w4, LikelihoodConfig(max_beams=541), SCANNER_X)
    fit = field.fit(DOCK.x, DOCK.y, DOCK.yaw, select_beams(_scan_at(rig, lidar, DOCK), field.cfg))
    assert 0.7 < fit < 0.97  # base: 1.0
    guess = Pose2D(DOCK.x + 0.35, DOCK.y - 0.25, DOCK.yaw + math.radians(10.0))
    errors = _localise(w4, rig, lidar, guess, _drive_steps(DOCK), seed=3)
    assert errors[-1] < 0.1 and max(errors[2:]) < 0.2, errors


@pytest.mark.parametrize("rig_lidar", [None], indirect=True)
def test_a_guess_beyond_the_particle_cloud_is_not_recovered(
    w4: OccupancyMap, rig_lidar: tuple[SimRig, S300Reader]
) -> None:
    """No global localisation: AMCL without recovery particles stays wrong when the operator's
    pose is off by more than its particle cloud (sigma 0.5 m) spans: here 3.2 m and 29 deg (1.5-2 m
    off is recovered with some seeds, not with others)."""
    rig, lidar = rig_lidar
    guess = Pose2D(DOCK.x - 3.0, DOCK.y - 1.0, DOCK.yaw + 0.5)
    errors = _localise(w4, rig, lidar, guess, _drive_steps(DOCK), seed=3)
    assert min(errors) > 2.0, errors


# ------------------------------------------------------------------------ planning, following


def test_planner_keeps_to_doorway_middles_and_plans_round_marked_obstacles(w4: OccupancyMap) -> None:
    planner = PathPlanner(w4)
    start, goal = (4.5, 3.5), (12.0, 4.0)
    path = planner.plan(start, goal)
    assert path is not None and path[0] == start and path[-1] == goal
    crossing = [p for p in path if abs(p[0] - 9.0) < 0.051]  # the dock-storage doorway, y 2.8..4.2
    assert crossing and all(abs(y - 3.5) <= 0.15 for _, y in crossing)
    # mark a box half-blocking that doorway, as the scan would: the gap left is too narrow for the
    # protective field, so the plan goes round through the office and the packing room
    layer = ObstacleLayer(planner)
    box = box_rect(next(b for b in load_world("warehouse-4").with_variant("obstacles").boxes
                        if b.name == "obs-door-ds"))
    xs, ys = np.meshgrid(np.arange(-1.0, 1.01, 0.1), np.arange(-1.0, 1.01, 0.1))
    ex, ey = box.cx + xs.ravel() * box.hx, box.cy + ys.ravel() * box.hy
    for _ in range(layer.hits):
        layer.update((8.0, 3.5), ex, ey)
    assert layer.blocks(np.asarray(path), planner.cfg.inflation_m)
    planner.set_obstacles(layer.marks)
    detour = planner.plan(start, goal)
    assert detour is not None and max(y for _, y in detour) > 7.0  # through the rooms to the north


def test_pure_pursuit_follows_the_path_and_declares_at_the_goal_pose() -> None:
    path = [(0.1 * k, 0.0) for k in range(31)] + [(3.0, 0.1 * k) for k in range(1, 21)]
    goal = Pose2D(3.0, 2.0, math.pi)
    follower = PathFollower(path, goal, FollowerConfig())
    pose, dt = Pose2D(0.0, 0.1, 0.0), 0.1
    phases = []
    for _ in range(600):
        twist: Twist = follower.twist(pose)
        phases.append(follower.phase)
        if follower.phase is FollowPhase.DONE:
            break
        yaw, step = pose.yaw + twist.angular * dt, twist.linear * dt
        pose = Pose2D(pose.x + step * math.cos(yaw), pose.y + step * math.sin(yaw), yaw)
        assert follower.off_path < 0.25  # the corner is cut by less than the lookahead
    assert follower.phase is FollowPhase.DONE
    assert math.hypot(pose.x - goal.x, pose.y - goal.y) <= follower.cfg.xy_tolerance_m
    assert abs(wrap(pose.yaw - goal.yaw)) <= follower.cfg.yaw_tolerance_rad
    assert FollowPhase.ALIGN in phases  # turned to the goal's heading on the spot, then declared


# ------------------------------------------------------------------------------ whole missions


def test_baseline_mission_reaches_its_goal_through_the_drivers_and_the_interlock() -> None:
    """Dock -> storage through the doorway, on the real drive client, reader and interlock."""
    start, goal = Pose2D(4.5, 3.5, 2.5), Pose2D(12.0, 4.5, 0.0)
    result = run_baseline_mission(Config(), world="warehouse-4", variant=None, start=start, goal_pose=goal,
                                  max_time_s=90.0, seed=5)
    assert result.success and result.declared, (result.final_state, result.reason)
    assert result.final_state == "goal_reached" and result.distance_to_goal_m <= 0.25
    assert result.collisions == 0 and result.interlock_stops == 0
    assert result.loc_error_initial_m > 0.05  # the operator's guess was off ...
    assert result.loc_error_max_m < 0.15 and result.loc_error_median_m < 0.05  # ... and the filter fixed it
    assert len(result.localisation) == len(result.trajectory) == len(result.tick_ms)
    assert result.trajectory[-1][3] == "goal_reached"
    assert 7.0 < result.path_length_m < 10.0  # about the straight line's 7.5 m plus the doorway


def test_baseline_mission_is_deterministic() -> None:
    def run() -> list[tuple[float, float, float]]:
        result = run_baseline_mission(Config(), world="warehouse-4", variant="obstacles", start=DOCK,
                                      goal_pose=Pose2D(3.0, 9.5, 0.0), max_time_s=12.0, seed=2)
        assert result.path_length_m > 1.0  # it moved
        return [(t, x, y) for t, x, y, _ in result.trajectory] + result.localisation

    assert run() == run()


@pytest.mark.slow
def test_eval_missions_runs_both_methods_on_the_same_episode(tmp_path: Path) -> None:
    from app.cli import main

    # 60 s simulated: the baseline's episode (office -> packing) takes 28 s; roomnav's is cut short,
    # the test is about the evaluation, not about roomnav reaching its goal
    rc = main(["eval", "missions", "--world", "warehouse-4", "--variants", "base", "--episodes", "1",
               "--jobs", "1", "--methods", "roomnav,amcl", "--max-time", "60", "--out", str(tmp_path)])
    assert rc == 0
    report = json.loads((tmp_path / "missions-warehouse-4.json").read_text())
    episodes = report["episodes"]
    assert [e["episode"]["method"] for e in episodes] == ["roomnav", "amcl"]
    roomnav, amcl = (e["episode"] for e in episodes)
    assert roomnav["start"] == amcl["start"] and roomnav["goal"] == amcl["goal"]  # the same pair
    assert [(r["method"], r["variant"]) for r in report["summary"]] == [("roomnav", "base"), ("amcl", "base")]
    assert math.isnan(report["summary"][0]["loc_error_median_m"])
    assert report["summary"][1]["success"] == 1.0 and report["summary"][1]["loc_error_median_m"] < 0.1
    md = (tmp_path / "missions-warehouse-4.md").read_text()
    assert "| roomnav | base | 1 |" in md and "| amcl | base | 1 |" in md and "localisation error" in md
    assert (tmp_path / "missions-warehouse-4-base.png").is_file()
    assert (tmp_path / "missions-warehouse-4-amcl-base.png").is_file()
