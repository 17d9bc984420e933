"""`roomnav sim drive|view|teleop`: drive a scripted route, look at the world, drive it by hand.

`roomnav sim drive` drives a route file (waypoints or twist segments) through the real drivers
and writes the MCAP recording of what the camera and scanner saw, a plan with the trajectory and
a contact sheet of frames.
`roomnav sim view` writes the top-down plan (rooms, doors, props, start poses, a trajectory when
given) and a contact sheet of camera views from each room. `roomnav sim teleop` drives the
simulated robot from the keyboard, in real time, through the real drivers (CiA-402 client on a
virtual CAN bus, S300 reader on a pty), printing what the robot's sensors say.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import select
import sys
import termios
import time
import tty
from collections.abc import Iterator
from pathlib import Path

import numpy as np

SPEED_STEP = 0.1  # m/s per key press
TURN_STEP = 0.3  # rad/s per key press
MAX_SPEED = 0.8
MAX_TURN = 1.2
CYCLE_S = 0.05  # teleop control cycle


def _world_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--world", default="warehouse-4", help="a shipped world name or a world file")
    p.add_argument("--variant", default=None, help="scene variant (moved, obstacles, covered, dim)")


def _load_trajectory(path: Path) -> list[tuple[float, float]]:
    from app.cli import CliError

    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise CliError(f"{path}: cannot read the trajectory: {exc}") from None
    points = data.get("trajectory", data) if isinstance(data, dict) else data
    try:
        return [(float(p[0]), float(p[1])) for p in points]
    except (TypeError, ValueError, IndexError, KeyError):
        raise CliError(f"{path}: a trajectory is a list of [x, y] (or {{'trajectory': [...]}})") from None


def _cmd_drive(args: argparse.Namespace) -> int:
    """Drive a scripted route through the real drivers; write the recording, a plan and frames."""
    from app.cli import CliError
    from app.recording import RecordingReader, RecordingWriter
    from app.sim_drive import RouteError, drive_route, load_route
    from hal.sim.plan_view import contact_sheet, plan_image, save_png
    from hal.sim.rig import SimRig

    try:
        route = load_route(args.route)
    except (RouteError, OSError) as exc:
        raise CliError(str(exc)) from None
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    width, height = (int(v) for v in args.size.lower().split("x"))
    recording = out / "drive.mcap"
    meta = {"world": args.world, "variant": args.variant or "", "route": str(args.route)}
    meta["seed"] = str(args.seed)
    with (
        SimRig(args.world, variant=args.variant, start=args.start, seed=args.seed) as rig,
        RecordingWriter(recording, metadata=meta) as recorder,
    ):
        result = drive_route(rig, route, recorder=recorder, camera_size=(width, height))
        world = rig.sim.world
    trajectory = [(x, y) for _, x, y, _ in result.trajectory]
    (out / "trajectory.json").write_text(json.dumps({"trajectory": trajectory}) + "\n")
    stem = world.name + (f"-{args.variant}" if args.variant else "")
    save_png(plan_image(world, route=trajectory, title=f"{stem}: {args.route.name}"), out / "plan.png")
    frames = list(RecordingReader(recording).frames())
    pick = frames[:: max(1, len(frames) // 12)][:12]
    views = [(f"t={f.timestamp:.1f} s", f.color) for f in pick]
    rows = [(f"frames {4 * i + 1}-{4 * i + len(views[4 * i : 4 * i + 4])}", views[4 * i : 4 * i + 4])
            for i in range((len(views) + 3) // 4)]
    if rows:
        save_png(contact_sheet(rows), out / "frames.png", colours=192)
    sys.stdout.write(
        f"drove {result.distance_m:.1f} m in {result.duration_s:.1f} s simulated "
        f"({result.wall_s:.1f} s wall), "
        f"rooms {' -> '.join(result.rooms)}, collisions {result.collisions}, frames {result.frames}\n"
        f"wrote {recording}, {out / 'plan.png'}, {out / 'frames.png'}, {out / 'trajectory.json'}\n"
    )
    if not result.ok:
        sys.stdout.write(f"NOT OK: {result.stopped or 'faults: ' + '; '.join(result.faults)}\n")
        return 1
    return 0


def _cmd_view(args: argparse.Namespace) -> int:
    from hal.sim.plan_view import contact_sheet, plan_image, room_views, save_png
    from hal.sim.world import load_world

    world = load_world(args.world, variant=args.variant) if args.variant else load_world(args.world)
    route = _load_trajectory(args.trajectory) if args.trajectory else None
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    stem = world.name + (f"-{args.variant}" if args.variant else "")
    title = f"{stem}: trajectory {args.trajectory.name}" if args.trajectory else stem
    plan = out / f"{stem}-plan.png"
    save_png(plan_image(world, route=route, title=title), plan)
    sys.stdout.write(f"plan:  {plan}\n")
    if not args.no_views:
        thumb = (240, 180) if len(world.rooms) <= 4 else (200, 150)
        views = out / f"{stem}-views.png"
        save_png(contact_sheet(room_views(world), thumb), views, colours=192)
        sys.stdout.write(f"views: {views}\n")
    return 0


@contextlib.contextmanager
def _raw_keys() -> Iterator[bool]:
    """cbreak mode on a terminal (keys without Enter); yields whether stdin is a terminal."""
    fd = sys.stdin.fileno()
    if not os.isatty(fd):
        yield False
        return
    old = termios.tcgetattr(fd)
    try:
        tty.setcbreak(fd)
        yield True
    finally:
        termios.tcsetattr(fd, termios.TCSADRAIN, old)


def _keys_now() -> str:
    ready, _, _ = select.select([sys.stdin], [], [], 0)
    return os.read(sys.stdin.fileno(), 64).decode(errors="ignore") if ready else ""


def _cmd_teleop(args: argparse.Namespace) -> int:
    from app.config import Config
    from app.safety import SafetyInterlock
    from hal.diffdrive import DiffDrive
    from hal.sim.rig import SimRig
    from hal.types import Twist

    out = sys.stdout
    out.write(
        "roomnav sim teleop: w/s faster/slower, a/d turn left/right, space stop, q quit\n"
        "(the LiDAR interlock stops the robot when something enters the protective field)\n"
    )
    v = w = 0.0
    with SimRig(args.world, variant=args.variant, start=args.start, realtime=True) as rig:
        kin = DiffDrive.from_config(rig.drive_cfg)
        lidar = rig.open_lidar()
        # The same interlock as the robot's, on its own thread: every key press passes it.
        drive = SafetyInterlock(rig.open_drive(), lidar, Config().safety, kinematics=kin)
        rig.start()
        drive.start()
        drive.enable()
        t_end = time.monotonic() + args.max_time if args.max_time else float("inf")
        last_status = 0.0
        with _raw_keys():
            while time.monotonic() < t_end:
                rig.check()
                keys = _keys_now()
                if "q" in keys:
                    break
                for k in keys:
                    v = min(MAX_SPEED, v + SPEED_STEP) if k == "w" else v
                    v = max(-MAX_SPEED / 2, v - SPEED_STEP) if k == "s" else v
                    w = min(MAX_TURN, w + TURN_STEP) if k == "a" else w
                    w = max(-MAX_TURN, w - TURN_STEP) if k == "d" else w
                    v, w = (0.0, 0.0) if k == " " else (v, w)
                scan = lidar.latest()
                drive.command(*kin.to_wheels(Twist(v, w)))
                state = drive.update(time.monotonic())
                now = time.monotonic()
                if now - last_status >= 0.25:
                    last_status = now
                    nearest = float(np.min(scan.ranges)) if scan is not None else float("nan")
                    fields = (
                        "PROTECTIVE" if scan is not None and scan.protective_field
                        else "warning" if scan is not None and scan.warning_field else "clear"
                    )
                    p = rig.pose
                    out.write(
                        f"\rroom {rig.room() or '-':10s} x {p.x:6.2f} y {p.y:6.2f} "
                        f"yaw {np.degrees(p.yaw):6.1f}  v {v:+.2f} w {w:+.2f}  nearest {nearest:5.2f} m "
                        f"{fields:10s} interlock {drive.status().state.value:8s} "
                        f"collisions {rig.sim.collisions} {state.fault[:40]}\n"
                    )
                    out.flush()
                time.sleep(CYCLE_S)  # teleop's own control period
        drive.stop()
        drive.close()
    out.write("teleop ended\n")
    return 0


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    sim = sub.add_parser("sim", help="the simulated warehouse: drive, view, teleop")
    actions = sim.add_subparsers(dest="sim_action", required=True, metavar="ACTION")

    drive = actions.add_parser("drive", help="drive a scripted route and write what the camera saw")
    _world_arg(drive)
    drive.add_argument("--route", type=Path, required=True, help="TOML/JSON: waypoints or twist segments")
    drive.add_argument("--start", default=None, help="named start pose")
    drive.add_argument("--seed", type=int, default=0, help="seeds wheel slip and encoder noise")
    drive.add_argument("--size", default="320x240", help="camera size WxH")
    drive.add_argument("--out", default="out/sim-drive", help="output folder")
    drive.set_defaults(func=_cmd_drive, quiet_logs=True)

    view = actions.add_parser("view", help="top-down plan PNG and a contact sheet of camera views")
    _world_arg(view)
    view.add_argument("--trajectory", type=Path, default=None, help="JSON list of [x, y] to draw")
    view.add_argument("--out", default="out/sim", help="output folder")
    view.add_argument("--no-views", action="store_true", help="only the plan (no rendering)")
    view.set_defaults(func=_cmd_view)

    teleop = actions.add_parser("teleop", help="drive the simulated robot from the keyboard")
    _world_arg(teleop)
    teleop.add_argument("--start", default=None, help="named start pose")
    teleop.add_argument("--max-time", type=float, default=0.0, help="stop after this many seconds")
    teleop.set_defaults(func=_cmd_teleop, quiet_logs=True)
