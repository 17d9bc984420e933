"""`roomnav map build|check|show|edit`: make, validate, draw and correct room-graph maps.

Exit codes: 0 done / every check passed (warnings allowed); 1 ``map check`` found a problem;
2 the command could not run (bad arguments, unreadable recordings, an invalid map for
``show``/``edit``, a refused edit): one line on stderr naming the file and the problem.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from app.cli import EXIT_FAIL, CliError
from app.labels import LabelError
from app.log import setup_logging
from app.mapping import MappingConfig, MappingError, build_map
from app.recording import RecordingError
from app.topomap import (
    MAP_FILE,
    ROOMNET_DIR,
    ROOMNET_FILES,
    SCHEMA_VERSION,
    MapError,
    RoomGraph,
    TopoMap,
    check_image_files,
    check_roomnet,
    graph_problems,
    load_map,
    merge_rooms,
    parse_graph,
    read_map_json,
    remove_edge,
    remove_image,
    rename_room,
    save_map,
    split_room,
)

_DEFAULTS = MappingConfig()


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("map", help="room-graph maps: build from recordings, check, show, edit")
    actions = p.add_subparsers(dest="map_action", required=True, metavar="ACTION")

    b = actions.add_parser("build", help="labelled recordings -> a map directory")
    b.add_argument("recordings", nargs="+", type=Path, metavar="RECORDING")
    b.add_argument("--out", required=True, type=Path, metavar="MAP", help="map directory to write")
    b.add_argument("--force", action="store_true", help="replace an existing map at --out")
    b.add_argument(
        "--approach", type=float, default=_DEFAULTS.approach_s, help="s before a door (transit window)"
    )
    b.add_argument("--after", type=float, default=_DEFAULTS.after_s, help="s after a door (transit window)")
    b.add_argument(
        "--max-transit", type=int, default=_DEFAULTS.max_transit_images, help="images per edge at most"
    )
    b.add_argument("--exemplars", type=int, default=_DEFAULTS.exemplars_per_room, help="images per room")
    b.add_argument("--max-image-width", type=int, default=None, help="shrink stored images to this width")
    b.set_defaults(func=_cmd_build)

    c = actions.add_parser("check", help="validate a map directory (PASS/FAIL per check)")
    c.add_argument("map", type=Path, metavar="MAP")
    c.add_argument("--json", action="store_true", help="machine-readable output")
    c.set_defaults(func=_cmd_check)

    s = actions.add_parser("show", help="draw the map (rooms, edges, transit sets) as a PNG")
    s.add_argument("map", type=Path, metavar="MAP")
    s.add_argument("--out", required=True, type=Path, metavar="PNG")
    s.set_defaults(func=_cmd_show)

    e = actions.add_parser("edit", help="rename, merge or split rooms; remove images or edges")
    e.add_argument("map", type=Path, metavar="MAP")
    ops = e.add_subparsers(dest="map_edit", required=True, metavar="EDIT")
    o = ops.add_parser("rename", help="rename a room")
    o.add_argument("old")
    o.add_argument("new")
    o = ops.add_parser("merge", help="join two rooms into one")
    o.add_argument("a")
    o.add_argument("b")
    o.add_argument("--into", default=None, metavar="NAME", help="name of the joined room (default: A)")
    o = ops.add_parser("split", help="split a room at an image: later images go to a new room")
    o.add_argument("room")
    o.add_argument("--at-image", required=True, metavar="ID", help="the last image of the first part")
    o.add_argument("--name", default=None, help="name of the new room (default: ROOM-2)")
    o = ops.add_parser("remove-image", help="drop an image from its room and transit sets")
    o.add_argument("image")
    o = ops.add_parser("remove-edge", help="drop the edge A->B")
    o.add_argument("a")
    o.add_argument("b")
    e.set_defaults(func=_cmd_edit)


def _logs(args: argparse.Namespace) -> None:
    # Reports go to stdout; logs to stderr, warnings only unless -v.
    setup_logging("debug" if getattr(args, "verbose", False) else "warning")


def _out(text: str) -> None:
    sys.stdout.write(text + "\n")


def _domain_errors(run: Callable[[argparse.Namespace], int]) -> Callable[[argparse.Namespace], int]:
    def wrapped(args: argparse.Namespace) -> int:
        _logs(args)
        try:
            return run(args)
        except (MapError, MappingError, RecordingError, LabelError) as exc:
            raise CliError(str(exc)) from exc

    return wrapped


# ------------------------------------------------------------------------------------------ build


@_domain_errors
def _cmd_build(args: argparse.Namespace) -> int:
    cfg = MappingConfig(
        approach_s=args.approach,
        after_s=args.after,
        max_transit_images=args.max_transit,
        min_transit_images=min(_DEFAULTS.min_transit_images, args.max_transit),
        exemplars_per_room=args.exemplars,
        max_image_width=args.max_image_width,
    )
    if args.out.exists() and not args.force:
        raise CliError(f"{args.out}: already exists (use --force to replace it)")
    m = build_map(args.recordings, args.out, cfg, overwrite=args.force)
    g = m.graph
    lines = [f"map written to {m.root}: {len(g.rooms)} rooms, {len(g.edges)} edges, {len(g.images)} images"]
    for r in g.rooms:
        visits = f"{r.stats.visits} visit" + ("s" if r.stats.visits != 1 else "")
        lines.append(f"  room {r.name}: {len(r.exemplars)} exemplars, {r.stats.seconds:.1f} s in {visits}")
    for e in g.edges:
        cost = f"{e.cost_s:.1f} s" + (f", {e.cost_m:.1f} m" if e.cost_m is not None else "")
        crossings = f"{e.crossings} crossing" + ("s" if e.crossings != 1 else "")
        lines.append(f"  edge {e}: {len(e.transit)} transit images, {crossings}, cost {cost}")
    unreachable = m.connectivity()
    if unreachable:
        lines.append("WARNING: not strongly connected: " + "; ".join(unreachable))
    lines.append(f"look at it: roomnav map show {m.root} --out {m.root}.png")
    _out("\n".join(lines))
    return 0


# ------------------------------------------------------------------------------------------ check


@dataclass
class Check:
    name: str
    status: str  # PASS | FAIL | WARN | SKIP
    detail: str
    problems: list[str] = field(default_factory=list)

    def json(self) -> dict[str, Any]:
        return {"name": self.name, "status": self.status, "detail": self.detail, "problems": self.problems}


def check_map(root: Path) -> list[Check]:
    """Every check ``roomnav map check`` runs, in order; later ones SKIP when map.json is unusable."""
    checks: list[Check] = []
    graph: RoomGraph | None = None
    try:
        doc = read_map_json(root)
        graph = parse_graph(doc, root / MAP_FILE)
        checks.append(Check("map.json", "PASS", f"present, JSON, schema version {SCHEMA_VERSION}"))
    except MapError as exc:
        checks.append(Check("map.json", "FAIL", str(exc)))
    if graph is None:
        for name in ("structure", "images", "hashes", "connectivity", "roomnet"):
            checks.append(Check(name, "SKIP", "map.json unusable"))
        return checks
    problems = graph_problems(graph)
    checks.append(
        Check(
            "structure",
            "FAIL",
            f"{len(problems)} problems in {MAP_FILE}",
            [f"{MAP_FILE}: {p}" for p in problems],
        )
        if problems
        else Check(
            "structure",
            "PASS",
            f"{len(graph.rooms)} rooms, {len(graph.edges)} edges, {len(graph.images)} images, "
            "references consistent",
        )
    )
    images = check_image_files(root, graph)
    n = images.checked
    checks.append(
        Check("images", "FAIL", f"{len(images.unreadable)} of {n} missing or unreadable", images.unreadable)
        if images.unreadable
        else Check("images", "PASS", f"{n} present, readable PNGs of the recorded size")
    )
    checks.append(
        Check(
            "hashes",
            "FAIL",
            f"{len(images.hash_mismatch)} of {n} do not match map.json",
            images.hash_mismatch,
        )
        if images.hash_mismatch
        else Check(
            "hashes", "PASS", f"sha256 of the {n - len(images.unreadable)} readable images match map.json"
        )
    )
    checks.append(_connectivity(graph, ok=not problems))
    if not graph.camera.calibrated:
        checks.append(Check("camera", "WARN", "no intrinsics (fx = 0): the recordings had no calibration"))
    else:
        cam = graph.camera
        checks.append(Check("camera", "PASS", f"{cam.width}x{cam.height}, fx {cam.fx:.1f}, {cam.model}"))
    checks.append(_roomnet(root, graph))
    return checks


def _connectivity(graph: RoomGraph, *, ok: bool) -> Check:
    if not ok:
        return Check("connectivity", "SKIP", "structure problems first")
    m = TopoMap(graph)
    lines = m.connectivity()
    if lines:
        rooms = ", ".join(m.unreachable_rooms())
        return Check("connectivity", "FAIL", f"not strongly connected; unreachable rooms: {rooms}", lines)
    return Check("connectivity", "PASS", "strongly connected: every room can be reached from every room")


def _roomnet(root: Path, graph: RoomGraph) -> Check:
    rn = check_roomnet(root, graph.room_names)
    if not rn.present:
        return Check("roomnet", "WARN", f"{ROOMNET_DIR}/ absent: train and export RoomNet for this map")
    problems = [f"{f}: missing" for f in rn.missing_files] + rn.problems
    if problems:
        return Check("roomnet", "FAIL", f"{ROOMNET_DIR}/ present but not usable with this map", problems)
    return Check(
        "roomnet", "PASS", f"{', '.join(ROOMNET_FILES)} present; classes match the rooms: {rn.classes}"
    )


@_domain_errors
def _cmd_check(args: argparse.Namespace) -> int:
    checks = check_map(args.map)
    failed = [c for c in checks if c.status == "FAIL"]
    if args.json:
        _out(
            json.dumps(
                {"map": str(args.map), "ok": not failed, "checks": [c.json() for c in checks]}, indent=2
            )
        )
    else:
        lines = [f"map: {args.map}"]
        for c in checks:
            lines.append(f"{c.status:<4}  {c.name}: {c.detail}")
            lines += [f"        {p}" for p in c.problems]
        lines.append("result: " + (f"FAIL ({len(failed)} checks failed)" if failed else "PASS"))
        _out("\n".join(lines))
    return EXIT_FAIL if failed else 0


# ------------------------------------------------------------------------------------------- show


@_domain_errors
def _cmd_show(args: argparse.Namespace) -> int:
    from app.map_show import render_map  # Pillow only here

    m = load_map(args.map)
    path = render_map(m, args.out)
    _out(f"{path}: {len(m.rooms)} rooms, {len(m.edges)} edges drawn")
    return 0


# ------------------------------------------------------------------------------------------- edit


@_domain_errors
def _cmd_edit(args: argparse.Namespace) -> int:
    m = load_map(args.map)
    g = m.graph
    op = args.map_edit
    if op == "rename":
        new, what = rename_room(g, args.old, args.new), f"renamed room {args.old} to {args.new}"
    elif op == "merge":
        into = args.into or args.a
        new, what = merge_rooms(g, args.a, args.b, into), f"merged rooms {args.a} and {args.b} into {into}"
    elif op == "split":
        name = args.name or f"{args.room}-2"
        new = split_room(g, args.room, args.at_image, name)
        moved = sum(1 for img in new.images.values() if img.room == name)
        what = f"split room {args.room} after image {args.at_image}: {moved} images now in {name}"
    elif op == "remove-image":
        new, what = remove_image(g, args.image), f"removed image {args.image}"
    elif op == "remove-edge":
        new, what = remove_edge(g, args.a, args.b), f"removed edge {args.a}->{args.b}"
    else:  # argparse allows only the choices above
        raise CliError(f"unknown edit {op!r}")
    saved = save_map(TopoMap(new, m.root), args.map, overwrite=True)
    lines = [
        f"{args.map}: {what}; now {len(saved.rooms)} rooms, {len(saved.edges)} edges, "
        f"{len(saved.graph.images)} images"
    ]
    lines += [f"WARNING: {line}" for line in saved.connectivity()]
    if saved.roomnet_dir is not None and not check_roomnet(saved.root or args.map, saved.rooms).ok:
        lines.append("WARNING: roomnet/ no longer matches the rooms: retrain RoomNet on this map")
    _out("\n".join(lines))
    return 0
