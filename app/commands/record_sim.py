"""`roomnav record sim`: a mapping drive in the simulator, recorded like a real one.

    roomnav record sim --world warehouse-8 [--variant V] [--start S] [--seed N] [--route FILE]
                       --out FILE.mcap [--size 320x240] [--trajectory FILE.json] [--save-route FILE.toml]
                       [--json]

The robot is driven through the real drivers (``app.sim_drive.drive_route``) along a coverage
route (``app.coverage.coverage_route``: every room, every door both ways, a look-around per
room) or the route in ``--route``. Progress (rooms visited, door directions crossed) goes to
stdout as it happens, then a summary. Exit 0 when the route was driven to its end without a
collision or a drive fault, 1 otherwise (the recording is kept either way: it shows what
happened), 2 when the drive could not start (bad world, route or output).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from app.cli import EXIT_FAIL, CliError

if TYPE_CHECKING:  # the simulator is imported only when `record sim` runs
    from app.sim_drive import DriveResult

DEFAULT_SLIP = 0.01  # 1 % of each wheel's rotation lost on average: odometry drifts, as on a robot
DEFAULT_SLIP_STD = 0.005
# Chunks of 5 s of simulated time: a fifth of the fsyncs of the robot's 1 s, and a crashed
# simulation is simply run again.
SIM_CHUNK_S = 5.0


def register_action(actions: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = actions.add_parser(
        "sim",
        help="record a mapping drive in the simulator (coverage route by default)",
        description="Drive the simulated robot through the real drivers along a coverage route (every "
        "room, every door in both directions, a look-around per room) or --route, recording frames, "
        "scans, wheel odometry and ground-truth room labels to MCAP.",
    )
    p.add_argument("--world", default="warehouse-4", help="a shipped world name or a world file")
    p.add_argument("--variant", default=None, help="scene variant (e.g. moved, obstacles, covered, dim)")
    p.add_argument("--start", default=None, help="start pose name (default: the world's first)")
    p.add_argument("--seed", type=int, default=0, help="route order, look points, slip noise (default 0)")
    p.add_argument("--route", type=Path, default=None, help="route file (TOML/JSON) instead of coverage")
    p.add_argument("--out", required=True, type=Path, metavar="FILE.mcap", help="recording to write")
    p.add_argument("--force", action="store_true", help="replace an existing --out")
    p.add_argument("--size", default="320x240", help="camera size WxH (default 320x240)")
    p.add_argument("--frame-period", type=float, default=0.1, help="s between frames (default 0.1)")
    p.add_argument("--slip", type=float, default=DEFAULT_SLIP, help="mean wheel slip fraction (default 0.01)")
    p.add_argument("--max-time", type=float, default=None, help="simulated s before giving up")
    p.add_argument("--trajectory", type=Path, default=None, help="write the true poses as JSON here")
    p.add_argument("--save-route", type=Path, default=None, help="write the route driven as TOML here")
    p.add_argument("--quiet", action="store_true", help="no progress lines, only the summary")
    p.add_argument("--json", action="store_true", help="no progress; the summary as one JSON object")
    p.set_defaults(func=_cmd_sim)


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise CliError(f"--size {text!r}: expected WxH, e.g. 320x240") from None
    if not (16 <= w <= 4096 and 16 <= h <= 4096):
        raise CliError(f"--size {text!r}: width and height must be 16..4096")
    return w, h


def _cmd_sim(args: argparse.Namespace) -> int:
    from app.log import setup_logging

    setup_logging("debug" if getattr(args, "verbose", False) else "warning")
    from app.coverage import CoverageError, coverage_route
    from app.recording import RecordingError, RecordingWriter
    from app.sim_drive import DoorCrossing, RouteError, drive_route, load_route
    from hal.config import DriveConfig
    from hal.sim.rig import SimRig
    from hal.sim.robot import RobotParams
    from hal.sim.world import WorldError, load_world

    size = _size(args.size)
    if args.out.exists() and not args.force:
        raise CliError(f"{args.out}: already exists (use --force to replace it)")
    try:
        world = load_world(args.world, variant=args.variant)
        start = world.start(args.start)
        route = (
            load_route(args.route) if args.route else coverage_route(world, start=args.start, seed=args.seed)
        )
    except (WorldError, RouteError, CoverageError) as exc:
        raise CliError(str(exc)) from exc
    if args.save_route:
        _save_route(args.save_route, route.to_dict())
    doors = {(d.name, a, b) for d in world.doorways for a, b in (d.rooms, d.rooms[::-1])}
    seen: set[tuple[str, str, str]] = set()
    rooms = {world.room_at(start.x, start.y) or ""}
    out = sys.stdout

    def progress(c: DoorCrossing) -> None:
        seen.add((c.door, c.src, c.dst))
        rooms.update((c.src, c.dst))
        if not (args.quiet or args.json):
            out.write(
                f"  {c.t:7.1f} s  {c.src} -> {c.dst} ({c.door or 'no door!'})   rooms {len(rooms)}/"
                f"{len(world.rooms)}, door directions {len(seen & doors)}/{len(doors)}\n"
            )
            out.flush()

    metadata = {
        "clock": "sim",
        "world": world.name,
        "variant": world.variant,
        "start": args.start or world.starts[0].name,
        "seed": args.seed,
        "route": route.name or str(args.route),
        "camera": f"{size[0]}x{size[1]}",
        "slip": args.slip,
    }
    slip_std = DEFAULT_SLIP_STD if args.slip > 0 else 0.0
    params = RobotParams.from_drive_config(DriveConfig(), slip=args.slip, slip_std=slip_std, seed=args.seed)
    if not args.json:
        out.write(f"recording {route.name or args.route} -> {args.out}\n")
    try:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        if args.force:
            args.out.unlink(missing_ok=True)
        with (
            SimRig(world, start=args.start, robot=params, seed=args.seed) as rig,
            RecordingWriter(args.out, metadata=metadata, chunk_duration_s=SIM_CHUNK_S) as recorder,
        ):
            result = drive_route(
                rig,
                route,
                recorder=recorder,
                camera_size=size,
                frame_period_s=args.frame_period,
                max_time_s=args.max_time,
                on_crossing=progress,
            )
    except (RecordingError, WorldError, OSError) as exc:
        raise CliError(f"record sim: {exc}") from exc
    if args.trajectory:
        # "trajectory" is what `roomnav sim view --trajectory` draws; "poses" adds time and yaw
        poses = result.trajectory
        _save_json(
            args.trajectory,
            {
                "world": world.name,
                "trajectory": [[x, y] for _, x, y, _ in poses],
                "poses": [list(p) for p in poses],
            },
        )
    missing = sorted(f"{d}: {a} -> {b}" for d, a, b in doors - result.doors_crossed())
    if args.json:
        out.write(json.dumps(_summary_json(args.out, result, missing)) + "\n")
    else:
        out.write(_summary(args.out, result, len(world.rooms), len(doors), missing) + "\n")
    return 0 if result.ok else EXIT_FAIL


def _summary(path: Path, r: DriveResult, n_rooms: int, n_doors: int, missing: list[str]) -> str:
    status = "OK" if r.ok else "FAILED"
    lines = [
        f"{status}: {path}",
        f"  driven: {r.duration_s:.1f} s simulated in {r.wall_s:.1f} s wall, {r.distance_m:.1f} m "
        f"(odometry {r.odometry_distance_m:.1f} m, {r.odometry_error_m:.2f} m off at the end)",
        f"  rooms: {len(set(r.rooms))}/{n_rooms} visited, in order: {' '.join(r.rooms)}",
        f"  doors: {n_doors - len(missing)}/{n_doors} door directions crossed, {len(r.crossings)} crossings",
        f"  recorded: {r.frames} frames, {r.scans} scans",
        f"  collisions: {r.collisions}" + (f" ({'; '.join(r.contacts)})" if r.contacts else ""),
        f"  drive faults: {len(r.faults)}" + (f" ({'; '.join(r.faults)})" if r.faults else ""),
    ]
    if missing:
        lines.append(f"  not crossed: {', '.join(missing)}")
    if r.stopped:
        lines.append(f"  stopped early: {r.stopped}")
    return "\n".join(lines)


def _summary_json(path: Path, r: DriveResult, missing: list[str]) -> dict[str, Any]:
    return {
        "ok": r.ok,
        "recording": str(path),
        "completed": r.completed,
        "stopped": r.stopped,
        "duration_s": r.duration_s,
        "wall_s": r.wall_s,
        "distance_m": r.distance_m,
        "odometry_distance_m": r.odometry_distance_m,
        "odometry_error_m": r.odometry_error_m,
        "rooms": r.rooms,
        "crossings": [{"t": c.t, "src": c.src, "dst": c.dst, "door": c.door} for c in r.crossings],
        "not_crossed": missing,
        "frames": r.frames,
        "scans": r.scans,
        "collisions": r.collisions,
        "contacts": r.contacts,
        "faults": r.faults,
    }


def _save_json(path: Path, data: dict[str, Any]) -> None:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(data) + "\n", encoding="utf-8")
    except OSError as exc:
        raise CliError(f"{path}: cannot write: {exc.strerror}") from exc


def _save_route(path: Path, route: dict[str, Any]) -> None:
    lines = [f"name = {json.dumps(route['name'])}", ""]
    for leg in route["legs"]:
        lines.append("[[legs]]")
        if "to" in leg:
            lines.append(f"to = [{leg['to'][0]!r}, {leg['to'][1]!r}]")
        else:
            lines += [f"{key} = {leg[key]!r}" for key in ("linear", "angular", "seconds")]
        lines.append("")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text("\n".join(lines), encoding="utf-8")
    except OSError as exc:
        raise CliError(f"{path}: cannot write: {exc.strerror}") from exc
