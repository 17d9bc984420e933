"""`roomnav soak`: image-goal missions back to back for hours of simulated time (``app.soak``).

Exit 0 when memory, threads and fds did not grow, no cycle missed the watchdog and (``--record``)
every message written was read back; 1 otherwise; 2 on bad arguments.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
from dataclasses import asdict
from pathlib import Path

from app.cli import EXIT_FAIL, CliError


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "soak",
        help="missions back to back in the simulator for hours: memory, threads, fds, watchdog, recording",
        description="One simulated robot, one control loop, goal pictures in other rooms one after "
        "another; RSS, heap blocks, threads and fds sampled; exit 1 on growth, a watchdog miss or "
        "a recording that does not read back complete.",
    )
    p.add_argument("--config", type=Path, default=None, help="TOML configuration (default: the map's own)")
    p.add_argument("--world", default="warehouse-4", help="a world with a shipped map")
    p.add_argument("--sim-hours", type=float, default=2.0, help="simulated hours (default 2)")
    p.add_argument("--seed", type=int, default=0, help="goal rooms and pictures, the rig (default 0)")
    p.add_argument("--out", type=Path, default=Path("out/soak"), help="folder for soak.json and soak.mcap")
    p.add_argument("--record", action="store_true", help="record the whole soak to OUT/soak.mcap, check it")
    p.add_argument("--sample-every", type=float, default=60.0, help="simulated s between samples")
    p.add_argument("--mission-limit", type=float, default=420.0, help="simulated s per mission (default 420)")
    p.add_argument("--max-missions", type=int, default=None, help="stop after this many missions")
    p.set_defaults(func=_cmd_soak)


def _cmd_soak(args: argparse.Namespace) -> int:
    from app.config import load_config
    from app.demo import demo_config, demo_map_dir
    from app.log import setup_logging
    from app.soak import run_soak, summary

    setup_logging("debug" if getattr(args, "verbose", False) else "warning")
    if args.sim_hours <= 0 or args.sample_every <= 0 or args.mission_limit <= 0:
        raise CliError("--sim-hours, --sample-every and --mission-limit must be positive")
    map_dir = demo_map_dir(args.world)
    if not (map_dir / "map.json").is_file():
        raise CliError(f"no shipped map for world {args.world!r} ({map_dir})")
    cfg = load_config(args.config) if args.config is not None else demo_config(map_dir)
    args.out.mkdir(parents=True, exist_ok=True)
    # SIGTERM ends the soak early but cleanly: recording closed and read back, verdict printed.
    halt = threading.Event()
    previous = signal.signal(signal.SIGTERM, lambda _sig, _frame: halt.set())
    try:
        result = run_soak(
            cfg, map_dir, world=args.world, sim_hours=args.sim_hours, seed=args.seed,
            record=args.out / "soak.mcap" if args.record else None, sample_every_s=args.sample_every,
            mission_limit_s=args.mission_limit, max_missions=args.max_missions, out=sys.stdout, halt=halt,
        )
    finally:
        signal.signal(signal.SIGTERM, previous)
    text = summary(result, cfg.service.stall_s)
    sys.stdout.write(text + "\n")
    doc = {
        "ok": result.ok,
        "sim_s": result.sim_s,
        "wall_s": result.wall_s,
        "cycles": result.cycles,
        "watchdog_misses": result.watchdog_misses,
        "first_cycle_ms": result.first_cycle_ms,
        "halted": halt.is_set(),
        "missions": [asdict(m) for m in result.missions],
        "samples": [asdict(s) for s in result.samples],
        "verdict": asdict(result.verdict) if result.verdict is not None else None,
        "recording": (
            {"path": str(result.recording.path), "bytes": result.recording.file_bytes,
             "written": result.recording.written, "read": result.recording.read,
             "truncated": result.recording.truncated, "ok": result.recording.ok}
            if result.recording is not None else None
        ),
        "summary": text,
    }
    (args.out / "soak.json").write_text(json.dumps(doc, indent=1, default=str) + "\n", encoding="utf-8")
    return 0 if result.ok else EXIT_FAIL
