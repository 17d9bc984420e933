"""`roomnav bench control`: one control tick, frame in -> wheel command out, stage by stage.

The demo mission (shipped warehouse-4 map, dock -> a picture of the packing room) runs in
lock-step through the real drivers for ``sim_s`` simulated seconds; every tick's stages are timed
with ``time.perf_counter`` in this process: the camera read (in the simulator: the render),
RoomNet (backbone + head + graph constraint, onnxruntime with one thread), ORB on the frame, the
drive feedback in (interlock poll, CiA-402 client update, odometry), doorway candidates from the
scan, matching against the target + the policy's rules and goal homing, the navigator, the
twist (avoidance's dynamic window, the field guard, and on the ticks that renew it the local
plan, also shown on its own) and the command out through the interlock.
The baseline is the control period: the ratio says how much of the 100 ms budget a tick uses.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from app.bench import BenchRow, render
from app.config import Config

if TYPE_CHECKING:
    from hal.sim.world import World

FloatArray = npt.NDArray[np.float64]

STAGES = (
    "camera", "perception", "features", "drive_in", "openings", "matching", "navigator",
    "policy+avoidance", "drive_out", "total",
)


def main(cfg: Config, quick: bool = False) -> str:
    from app.demo import DEMO_START, DEMO_WORLD, demo_config, demo_goal, demo_map_dir
    from app.mission import CycleReport, run_sim_mission

    map_dir = demo_map_dir()
    site = demo_config(map_dir)
    goal_pose, image = demo_goal(map_dir, site, None)
    samples: dict[str, list[float]] = {s: [] for s in STAGES}
    states: dict[str, int] = {}
    plan_ms: list[float] = []  # the local plan, on the ticks that renewed it (inside policy+avoidance)

    def cycle(r: CycleReport) -> None:
        for s in STAGES:
            samples[s].append(r.timings_ms.get(s, 0.0))
        plan_ms.append(r.timings_ms.get("local_plan", 0.0))
        states[r.state] = states.get(r.state, 0) + 1

    sim_s = 30.0 if quick else 150.0
    run_sim_mission(site, map_dir, world=DEMO_WORLD, variant=None, start=DEMO_START, goal_image=image,
                    goal_pose=(goal_pose.x, goal_pose.y), max_time_s=sim_s, on_cycle=cycle)
    rows = []
    budget = 100.0
    plans = [t for t in plan_ms if t > 0.0]
    for s in STAGES:
        a = np.asarray(samples[s][5:])  # the first ticks load the sessions' caches
        if a.size == 0:
            continue
        med, p95 = float(np.median(a)), float(np.percentile(a, 95))
        note = f"{100 * med / budget:.1f} % of the 100 ms control period" if s == "total" else ""
        rows.append(BenchRow(s, med, p95, "ms", note))
    if plans:
        a = np.asarray(plans)
        rows.append(BenchRow("local_plan", float(np.median(a)), float(np.percentile(a, 95)), "ms",
                             f"inside policy+avoidance, on the {a.size} ticks that renewed it"))
    detour = _detour_plan_ms(20 if quick else 50)
    rows.append(BenchRow("local_plan (detour)", float(np.median(detour)), float(np.percentile(detour, 95)),
                         "ms", "a way round rack-3's end (warehouse-8 storage), planned from scratch"))
    door = _door_plan_ms(3 if quick else 10)
    rows.append(BenchRow("door_plan", float(np.median(door)), float(np.percentile(door, 95)), "ms",
                         "through warehouse-4 obstacles' dock-storage doorway from beside its storage box, "
                         "from scratch (a door being passed: every 2 s)"))
    ticks = sum(states.values())
    title = (
        f"roomnav bench control: {ticks} ticks of the demo mission ({sim_s:.0f} s simulated, lock-step; "
        f"states: {', '.join(f'{k} {v}' for k, v in states.items())})"
    )
    return render(title, rows)


RACK3 = (9.0, 12.15, 14.0, 13.05)  # warehouse-8 storage's rack-3: x0, y0, x1, y1
NORTH_WALL_Y = 14.9  # storage's north wall
ARCHIVE_APPROACH = (11.73, 13.9)  # the archive doorway's approach point
EPISODE2_STAND = (14.57, 13.32, 2.81)  # where base episode 2 stood before the local plan


def rack3_echoes(step: float = 0.03) -> FloatArray:
    """Echoes (world frame, every ``step``) of rack-3's outline and storage's north wall: the
    scene of warehouse-8 base episode 2 (also tests/test_local_plan.py)."""
    x0, y0, x1, y1 = RACK3
    xs, ys = np.arange(x0, x1 + 1e-9, step), np.arange(y0, y1 + 1e-9, step)
    wall = np.arange(8.0, 24.0, step)
    return np.concatenate([
        np.column_stack((xs, np.full_like(xs, y0))), np.column_stack((xs, np.full_like(xs, y1))),
        np.column_stack((np.full_like(ys, x0), ys)), np.column_stack((np.full_like(ys, x1), ys)),
        np.column_stack((wall, np.full_like(wall, NORTH_WALL_Y))),
    ])


def _detour_plan_ms(runs: int) -> list[float]:
    """The local plan's worst case: the straight line is not clear and the wavefront runs, from
    where episode 2 stood (rack-3's end 0.3 m to the left) to the archive doorway's approach point
    3 m beyond the rack's corner; echoes within 4 m, as the scanner gives them."""
    import math
    import time

    from app.local_plan import carrot

    rx, ry, yaw = EPISODE2_STAND
    world = rack3_echoes()
    c, s = math.cos(yaw), math.sin(yaw)
    dx, dy = world[:, 0] - rx, world[:, 1] - ry
    pts = np.column_stack((c * dx + s * dy, -s * dx + c * dy))
    pts = pts[np.hypot(pts[:, 0], pts[:, 1]) < 4.0]
    gx, gy = ARCHIVE_APPROACH[0] - rx, ARCHIVE_APPROACH[1] - ry
    goal = (c * gx + s * gy, -s * gx + c * gy)
    out = []
    for _ in range(runs):
        t0 = time.perf_counter()
        carrot(pts, goal)
        out.append((time.perf_counter() - t0) * 1e3)
    return out


STORAGE_BOX_STAND = (11.9, 2.75, 3.14159)  # warehouse-4 obstacles episode 11, beside obs-storage-1


def scene_echoes(
    world: World, near: tuple[float, float], radius: float = 5.0, step: float = 0.03
) -> FloatArray:
    """The outlines of everything in ``world`` within ``radius`` of ``near``, every ``step``: a
    scanner's echoes with nothing hidden (also tests/test_door_plan.py)."""
    import math

    from hal.sim.geometry import Circle

    out = []
    for o in world.obstacles:
        shape = o.shape
        if isinstance(shape, Circle):
            a = np.linspace(0.0, 2 * math.pi, max(8, int(2 * math.pi * shape.r / step)), endpoint=False)
            out.append(np.column_stack((shape.cx + shape.r * np.cos(a), shape.cy + shape.r * np.sin(a))))
            continue
        cs = shape.corners()
        for (x0, y0), (x1, y1) in zip(cs, cs[1:] + cs[:1], strict=True):
            t = np.linspace(0.0, 1.0, max(2, int(math.hypot(x1 - x0, y1 - y0) / step)))
            out.append(np.column_stack((x0 + (x1 - x0) * t, y0 + (y1 - y0) * t)))
    pts = np.concatenate(out)
    keep: FloatArray = pts[np.hypot(pts[:, 0] - near[0], pts[:, 1] - near[1]) < radius]
    return keep


def _door_plan_ms(runs: int) -> list[float]:
    """A door plan from scratch: from where warehouse-4 obstacles episode 11 stood beside the
    storage box, west through the 0.95 m left of the dock-storage doorway."""
    import time

    from app.config import AvoidanceConfig, FootprintConfig, SafetyConfig
    from app.door_plan import Passage, plan_through
    from app.safety import turning_radius
    from hal.sim.world import load_world

    world = load_world("warehouse-4").with_variant("obstacles")
    pts = scene_echoes(world, STORAGE_BOX_STAND[:2])
    door = Passage(9.0, 3.275, -1.0, 0.0, 0.95, 1.0)
    out = []
    for _ in range(runs):
        t0 = time.perf_counter()
        plan_through(pts, STORAGE_BOX_STAND, door, FootprintConfig(), AvoidanceConfig(),
                     turning_radius(SafetyConfig()))
        out.append((time.perf_counter() - t0) * 1e3)
    return out
