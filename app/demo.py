"""`roomnav demo`: a whole mission in the simulated warehouse-4, given only a picture of the goal.

The robot starts in the loading dock; the goal is a picture of a place in the packing room (a
view rendered at a seeded pose that the robot is never told; success is a declared stop within
0.5 m of it). It runs init_rotate, classify, plan, seek transit, reached ... goal reached through the real
drivers (CiA-402 client on a virtual CAN bus, S300 reader on telegram bytes, the interlock in
front of the drives), printing every state change, then writes a top-down trajectory PNG with
the states coloured and a JSON-lines log of the mission. ``--faults`` (app.faults) injects faults
on the way and says for each when it was reported, when the wheels stood, when they moved again.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image, ImageDraw

from app.config import Config
from app.mission import CycleReport, MissionResult, run_sim_mission

DEMO_MAPS = Path(__file__).resolve().parent / "demo_maps"
DEMO_WORLD = "warehouse-4"
DEMO_START = "dock"
DEMO_GOAL_ROOM = "packing"
DEMO_GOAL_SEED = 0  # which view of the packing room is the goal picture

STATE_COLOURS: dict[str, tuple[int, int, int]] = {
    "init_rotate": (128, 0, 160),
    "classify": (200, 120, 0),
    "seek_transit": (0, 90, 220),
    "approach_goal": (0, 160, 60),
    "goal_reached": (0, 120, 0),
    "fault": (220, 0, 0),
    "lost": (240, 60, 140),
    "stopped": (80, 80, 80),
    "idle": (150, 150, 150),
}


def demo_map_dir(world: str = DEMO_WORLD) -> Path:
    return DEMO_MAPS / world


def goal_image_for(map_dir: Path, room: str) -> str:
    """The goal picture: the first exemplar of ``room`` in the shipped map."""
    doc = json.loads((map_dir / "map.json").read_text())
    for r in doc["rooms"]:
        if r["name"] == room and r["exemplars"]:
            return str(r["exemplars"][0])
    raise ValueError(f"{map_dir}: room {room!r} has no exemplar image")


def _say(text: str) -> None:
    sys.stdout.write(text + "\n")
    sys.stdout.flush()


def draw_trajectory(
    result: MissionResult,
    world_name: str,
    variant: str | None,
    out_png: Path,
    goal: tuple[float, float] | None = None,
) -> None:
    from hal.sim.plan_view import plan_image, save_png, world_to_pixels
    from hal.sim.world import load_world

    world = load_world(world_name, variant=variant) if variant else load_world(world_name)
    title = f"roomnav demo: {world_name}{' / ' + variant if variant else ''}, goal room {result.goal_room}"
    image = plan_image(world, title=title)
    px = world_to_pixels(world)
    draw = ImageDraw.Draw(image)
    for (_, xa, ya, state), (_, xb, yb, _) in zip(result.trajectory, result.trajectory[1:], strict=False):
        draw.line([px(xa, ya), px(xb, yb)], fill=STATE_COLOURS.get(state, (0, 0, 0)), width=5)
    if goal is not None:
        gx, gy = px(*goal)
        draw.ellipse([gx - 9, gy - 9, gx + 9, gy + 9], outline=(0, 120, 0), width=3)
        draw.text((gx + 11, gy - 6), "goal picture", fill=(0, 90, 0))
    x, y = 10, image.height - 24
    for state in dict.fromkeys(s for *_, s in result.trajectory):
        draw.rectangle([x, y, x + 18, y + 12], fill=STATE_COLOURS.get(state, (0, 0, 0)))
        draw.text((x + 22, y), state, fill=(0, 0, 0))
        x += 30 + 7 * len(state)
    save_png(image, out_png)


def demo_config(map_dir: Path) -> Config:
    """The demo map's own site tuning (``roomnav.toml`` beside its map.json)."""
    from app.config import load_config

    site = map_dir / "roomnav.toml"
    return load_config(site if site.is_file() else None)


def demo_goal(map_dir: Path, cfg: Config, variant: str | None) -> tuple[Any, np.ndarray]:
    """The demo's goal picture: a view of the packing room, confirmed by the map (seeded: the same
    picture every run). Returns (the pose it was taken at, the RGB image)."""
    from app.sim_goals import confirmed_goal_view

    view = confirmed_goal_view(DEMO_WORLD, variant, DEMO_GOAL_ROOM, DEMO_GOAL_SEED, map_dir, cfg)
    return view.pose, view.image


def main(
    cfg: Config | None,
    *,
    variant: str | None,
    out_dir: Path,
    max_time_s: float = 600.0,
    faults: str | None = None,
) -> int:
    """The mission; ``faults`` a ``--faults`` spec (``app.faults.parse_faults``; FaultSpecError)."""
    from app.faults import FaultWatch

    watch = FaultWatch(faults, say=_say) if faults else None  # a bad spec fails before any work
    map_dir = demo_map_dir()
    if not (map_dir / "map.json").is_file():
        _say(f"roomnav demo: the shipped demo map is missing ({map_dir}); rebuild: app/demo_maps/rebuild.sh")
        return 2
    if cfg is None:
        cfg = demo_config(map_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    goal_pose, goal_image = demo_goal(map_dir, cfg, variant)
    goal_png = out_dir / "goal.png"
    Image.fromarray(goal_image).save(goal_png)
    _say(
        f"roomnav demo: {DEMO_WORLD}{' (' + variant + ')' if variant else ''}: the robot starts in the "
        f"{DEMO_START}; its goal is the picture {goal_png} (taken in the {DEMO_GOAL_ROOM} room at "
        f"x {goal_pose.x:.2f} y {goal_pose.y:.2f}; the robot is given only the picture)"
    )
    last = {"state": "", "activity": "", "reason": ""}

    def progress(r: CycleReport) -> None:
        activity = r.activity.split(" at (")[0]
        if r.state != last["state"] or r.reason != last["reason"]:  # a replan keeps the state
            _say(f"[{r.now:6.1f} s] {r.state:13s} {r.reason}")
        elif activity != last["activity"] and not activity.startswith("homing:"):
            _say(f"[{r.now:6.1f} s]   {activity}  (room {r.room or '-'}, m_s {r.m_s:.2f})")
        elif activity.startswith("homing:") and not last["activity"].startswith("homing:"):
            _say(f"[{r.now:6.1f} s]   {r.activity}")
        last["state"], last["activity"], last["reason"] = r.state, activity, r.reason

    result = run_sim_mission(
        cfg,
        map_dir,
        world=DEMO_WORLD,
        variant=variant,
        start=DEMO_START,
        goal_image=goal_image,
        goal_pose=(goal_pose.x, goal_pose.y),
        max_time_s=max_time_s,
        on_cycle=progress,
        events=watch.events(seed=0) if watch is not None else (),
        probe=watch.probe if watch is not None else None,
    )
    png = out_dir / "trajectory.png"
    draw_trajectory(result, DEMO_WORLD, variant, png, goal=(goal_pose.x, goal_pose.y))
    log_path = out_dir / "mission.jsonl"
    with log_path.open("w") as f:
        for t, src, dst, trigger, reason in result.transitions:
            f.write(json.dumps({"t": t, "from": src, "to": dst, "trigger": trigger, "reason": reason}) + "\n")
    ticks = sorted(result.tick_ms)
    p95 = ticks[int(0.95 * (len(ticks) - 1))] if ticks else float("nan")
    _say(
        f"{'GOAL REACHED' if result.success else 'FAILED'}: {result.final_state} in room "
        f"{result.final_room or '-'} after {result.sim_time_s:.1f} s simulated, stopped "
        f"{result.distance_to_goal_m:.2f} m from where the goal picture was taken, "
        f"path {result.path_length_m:.1f} m, collisions {result.collisions}, "
        f"interlock stops {result.interlock_stops}, replans {result.replans}, "
        f"control tick p95 {p95:.1f} ms"
    )
    if watch is not None:
        _say(f"faults: {len(result.faults)} reported by the robot")
        for rec in watch.finish(result):
            _say(f"  {rec.line()}")
    _say(f"wrote {png}, {goal_png} and {log_path}")
    return 0 if result.success else 1
