"""`roomnav eval missions`: image-goal missions in the simulator, many at once, with a report.

Each episode: a start pose in one room and a goal *picture* taken in another (``app.sim_goals``),
both drawn from the episode's seed; the robot gets the picture only. ``--methods`` runs the same
(start, goal) pairs with each method: ``roomnav`` (the picture) and ``amcl``, the classical
baseline (``app.baseline``: LiDAR Monte Carlo localisation on a map of the unchanged site, A*,
pure pursuit), which is given the goal *pose*, where the picture was taken, and an initial pose
as an operator gives one (the true start plus noise); its localisation error is reported too.
Success is the paper's question asked strictly: a declared stop within ``success_m`` (0.5 m) of
where the picture was taken. SPL (success weighted by path length, Anderson et al. 2018) divides
the shortest collision-free path (grid Dijkstra at the robot's clearance) by the path driven.

Episodes run in worker processes (``--jobs``, one per core): each builds its own simulator and
onnxruntime session, so results do not depend on the number of workers.

``--faults SPEC`` (``app.faults``: ``name[@t][:duration],...``) injects the same faults into every
episode of every method, t in simulated seconds after the episode's start; the faults' random
draws (which CAN frames are lost) are seeded by the episode's seed, so a run repeats and the
methods meet the same draws on the same pair. ``app.faults.FaultWatch`` follows each episode and
the report counts, per row, the faults injected, reported by the robot, stopped for, and moving
again after (``fault_counts``).
"""

from __future__ import annotations

import argparse
import heapq
import json
import math
import sys
import time
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from app.faults import FaultRecord

__all__ = ["Episode", "EpisodeResult", "plan_episodes", "register_action", "run_episode", "shortest_path_m"]

SUCCESS_M = 0.5
METHODS = ("roomnav", "amcl")
ROBOT_CLEARANCE_M = 0.35  # grid cells this far from obstacles are drivable for the shortest path


@dataclass(frozen=True, slots=True)
class Episode:
    world: str
    variant: str  # "base" = unchanged scene
    index: int
    seed: int
    start_room: str
    goal_room: str
    start: tuple[float, float, float]  # x, y, yaw
    goal: tuple[float, float, float]  # where the goal picture was taken
    shortest_m: float
    method: str = "roomnav"  # "roomnav" (goal picture) | "amcl" (classical baseline, goal pose)


@dataclass
class EpisodeResult:
    episode: Episode
    success: bool
    declared: bool
    final_state: str
    reason: str
    time_s: float
    distance_to_goal_m: float
    path_m: float
    spl: float
    collisions: int
    interlock_stops: int
    replans: int
    wall_s: float
    tick_p95_ms: float
    error: str = ""
    trajectory: list[tuple[float, float, float, str]] = field(default_factory=list)
    loc_error_median_m: float = math.nan  # amcl: |estimate - true position|, median over the cycles
    loc_error_max_m: float = math.nan  # ... and the largest
    # --faults: what the robot did about each fault of the spec (FaultWatch: not injected when the
    # episode ended first), and each time the method's state machine entered "fault" (t, reason)
    faults: list[FaultRecord] = field(default_factory=list)
    fault_states: list[tuple[float, str]] = field(default_factory=list)


def shortest_path_m(world: Any, start: tuple[float, float], goal: tuple[float, float]) -> float:
    """Length of the shortest path at ``ROBOT_CLEARANCE_M`` from everything (8-connected grid)."""
    from app.coverage import ClearanceMap

    cmap = ClearanceMap.of(world)
    ok = (cmap.room >= 0) & (cmap.clearance >= ROBOT_CLEARANCE_M)
    s, g = cmap.index(*start), cmap.index(*goal)
    if s is None or g is None:
        return math.nan
    ok[s] = ok[g] = True
    rows, cols = ok.shape
    dist = {s: 0.0}
    queue = [(0.0, s)]
    steps = [(dj, di, math.hypot(dj, di) * cmap.res) for dj in (-1, 0, 1) for di in (-1, 0, 1) if dj or di]
    while queue:
        d, cell = heapq.heappop(queue)
        if cell == g:
            return d
        if d > dist.get(cell, math.inf):
            continue
        j, i = cell
        for dj, di, c in steps:
            n = (j + dj, i + di)
            if 0 <= n[0] < rows and 0 <= n[1] < cols and ok[n] and d + c < dist.get(n, math.inf):
                dist[n] = d + c
                heapq.heappush(queue, (d + c, n))
    return math.nan


def plan_episodes(
    world: str, variants: list[str], episodes: int, seed: int, methods: tuple[str, ...] = ("roomnav",)
) -> list[Episode]:
    """Start poses and goal views for every method and variant; the same (start, goal) pairs in
    each, so that the variants differ only in the scene and the methods only in the method."""
    from app.config import load_config
    from hal.sim.geometry import Pose2D
    from hal.sim.simulator import Simulator
    from hal.sim.world import load_world

    out: list[Episode] = []
    # a start pose must be free in every scene variant (boxes stand elsewhere in "obstacles")
    scenes = [load_world(world).with_variant(v) for v in variants if v != "base"]
    cfg = load_config(None)
    ahead = cfg.safety.footprint.scanner_x_m + cfg.policy.avoidance.field_front_m / 2
    field = (cfg.policy.avoidance.field_front_m, 2 * cfg.policy.avoidance.field_half_width_m)

    def field_free(px: float, py: float, yaw: float) -> bool:
        """The protective field clear at the start: a box in it holds the interlock's stop, and no
        turn is allowed (warehouse-4 obstacles, seed 1, episode 17 stood 400 s 0.74 m before one)."""
        centre = Pose2D(px + ahead * math.cos(yaw), py + ahead * math.sin(yaw), yaw)
        return all(w.footprint_free(centre, *field) for w in (sim.world, *scenes))

    with Simulator(world) as sim:
        rooms = [r.name for r in sim.world.rooms]
        rng = np.random.default_rng(seed)
        pairs = []
        for k in range(episodes):
            a, b = rng.choice(len(rooms), size=2, replace=False)
            start_room, goal_room = rooms[int(a)], rooms[int(b)]
            x, y = sim.world.probe_point(start_room, 0.7)
            jitter = rng.uniform(-1.0, 1.0, size=2)
            sx, sy = x + jitter[0], y + jitter[1]

            def free(px: float, py: float) -> bool:
                return all(w.is_free(px, py, 0.6) for w in (sim.world, *scenes))

            if not free(sx, sy) or sim.world.room_at(sx, sy) != start_room:
                sx, sy = x, y
            for _ in range(50):  # the room's probe point itself may be taken by a variant's box
                if free(sx, sy):
                    break
                sx, sy = x + rng.uniform(-2.0, 2.0), y + rng.uniform(-2.0, 2.0)
            yaw = float(rng.uniform(-math.pi, math.pi))
            # another heading where the field is not clear, from the episode's own generator: the
            # episodes after it keep the start poses and goals they had
            turn = np.random.default_rng([seed, k])
            for _ in range(50):
                if field_free(sx, sy, yaw):
                    break
                yaw = float(turn.uniform(-math.pi, math.pi))
            pairs.append((k, int(rng.integers(1 << 30)), start_room, goal_room, (sx, sy, yaw)))
    for method in methods:
        for variant in variants:
            for k, ep_seed, start_room, goal_room, start in pairs:
                unset = (0.0, 0.0, 0.0)  # the goal view is drawn in the worker, in the episode's scene
                out.append(Episode(world, variant, k, ep_seed, start_room, goal_room, start, unset, math.nan,
                                   method))
    return out


def _goal_view(ep: Episode, map_dir: Path, cfg: Any) -> tuple[Any, np.ndarray]:
    """The goal picture for ``ep``: in its scene variant, confirmed by the map in the right room."""
    from app.sim_goals import confirmed_goal_view

    variant = None if ep.variant == "base" else ep.variant
    view = confirmed_goal_view(ep.world, variant, ep.goal_room, ep.seed, map_dir, cfg)
    return view.pose, view.image


def run_episode(
    ep: Episode, map_dir: str, config: str | None, max_time_s: float, faults: str | None = None
) -> EpisodeResult:
    """One episode, in this process (a worker); ``faults`` a ``--faults`` spec (checked already)."""
    from app.baseline.mission import run_baseline_mission
    from app.config import load_config
    from app.faults import FaultWatch
    from app.log import setup_logging
    from app.mission import MissionResult, run_sim_mission
    from hal.sim.geometry import Pose2D
    from hal.sim.world import load_world

    setup_logging(level="error")
    t0 = time.perf_counter()
    md = Path(map_dir)
    site = md / "roomnav.toml"
    cfg = load_config(Path(config) if config else (site if site.is_file() else None))
    # a fresh watch per episode; its events start and end the faults, its probe reads the wheels
    watch = FaultWatch(faults) if faults else None
    events = watch.events(seed=ep.seed) if watch is not None else []
    probe = watch.probe if watch is not None else None
    try:
        goal_pose, image = _goal_view(ep, md, cfg)
        world = load_world(ep.world)
        shortest = shortest_path_m(world, ep.start[:2], (goal_pose.x, goal_pose.y))
        goal = (goal_pose.x, goal_pose.y, goal_pose.yaw)
        ep = Episode(**{**asdict(ep), "goal": goal, "shortest_m": shortest})
        variant = None if ep.variant == "base" else ep.variant
        res: MissionResult
        if ep.method == "amcl":
            # the same goal view as roomnav's, given as the pose it was taken from
            res = run_baseline_mission(
                cfg, world=ep.world, variant=variant, start=Pose2D(*ep.start), goal_pose=goal_pose,
                max_time_s=max_time_s, seed=ep.seed, events=events, probe=probe,
            )
            loc = (res.loc_error_median_m, res.loc_error_max_m)
        elif ep.method == "roomnav":
            res = run_sim_mission(
                cfg, md, world=ep.world, variant=variant,
                start=Pose2D(*ep.start), goal_image=image, goal_pose=(goal_pose.x, goal_pose.y),
                max_time_s=max_time_s, seed=ep.seed, events=events, probe=probe,
            )
            loc = (math.nan, math.nan)
        else:
            raise ValueError(f"unknown method {ep.method!r} (valid: {', '.join(METHODS)})")
    except Exception as exc:  # an episode that cannot run is a failed episode with its reason
        return EpisodeResult(ep, False, False, "error", "", 0.0, math.inf, 0.0, 0.0, 0, 0, 0,
                             time.perf_counter() - t0, math.nan, f"{type(exc).__name__}: {exc}")
    spl = 0.0
    if res.success and math.isfinite(ep.shortest_m):
        spl = ep.shortest_m / max(res.path_length_m, ep.shortest_m)
    ticks = sorted(res.tick_ms)
    p95 = ticks[int(0.95 * (len(ticks) - 1))] if ticks else math.nan
    traj = res.trajectory[::10]
    return EpisodeResult(ep, res.success, res.declared, res.final_state, res.reason, res.sim_time_s,
                         res.distance_to_goal_m, res.path_length_m, spl, res.collisions, res.interlock_stops,
                         res.replans, time.perf_counter() - t0, p95, trajectory=traj,
                         loc_error_median_m=loc[0], loc_error_max_m=loc[1],
                         faults=watch.finish(res) if watch is not None else [], fault_states=list(res.faults))


def _worker(args: tuple[Episode, str, str | None, float, str | None]) -> EpisodeResult:
    return run_episode(*args)


def fault_counts(records: list[FaultRecord]) -> dict[str, int]:
    """How many faults were injected, reported by the robot (its state machine entered fault or
    replanned), stopped for (reported as a fault and the emulated wheels stood), and moving again
    after (stopped, cleared, a wheel turning again). FaultRecord's rules: a stand or a restart only
    counts with the fault reported, else it is the policy's, not the fault's."""
    return {
        "faults_injected": sum(r.started is not None for r in records),
        "faults_reported": sum(r.reported is not None for r in records),
        "faults_stopped": sum(r.faulted and r.stopped is not None for r in records),
        "faults_moving_again": sum(r.faulted and r.moving is not None for r in records),
    }


def summarise(results: list[EpisodeResult], faults: bool = False) -> list[dict[str, Any]]:
    """One row per (method, variant); ``faults``: with the fault counts (``--faults``)."""
    rows = []
    for method, variant in dict.fromkeys((r.episode.method, r.episode.variant) for r in results):
        rs = [r for r in results if r.episode.variant == variant and r.episode.method == method]
        ok = [r for r in rs if r.success]
        loc_med = [r.loc_error_median_m for r in rs if math.isfinite(r.loc_error_median_m)]
        loc_max = [r.loc_error_max_m for r in rs if math.isfinite(r.loc_error_max_m)]
        rows.append({
            "method": method,
            "variant": variant,
            "episodes": len(rs),
            "success": len(ok) / len(rs),
            "spl": float(np.mean([r.spl for r in rs])),
            "collisions": sum(r.collisions for r in rs),
            "interlock_stops": sum(r.interlock_stops for r in rs),
            "time_to_goal_s": float(np.median([r.time_s for r in ok])) if ok else math.nan,
            "replans": sum(r.replans for r in rs),
            "final_error_m": float(np.median([r.distance_to_goal_m for r in ok])) if ok else math.nan,
            # median over the episodes of each episode's median error; the largest error of any
            "loc_error_median_m": float(np.median(loc_med)) if loc_med else math.nan,
            "loc_error_max_m": float(max(loc_max)) if loc_max else math.nan,
        })
        if faults:
            rows[-1].update(fault_counts([f for r in rs for f in r.faults]))
            rows[-1]["fault_states"] = sum(len(r.fault_states) for r in rs)
    return rows


FAULT_KEYS = ("faults_injected", "faults_reported", "faults_stopped", "faults_moving_again")


def table(rows: list[dict[str, Any]]) -> str:
    faulted = bool(rows) and FAULT_KEYS[0] in rows[0]  # the column only where --faults was given
    head = (
        "| method | variant | episodes | success | SPL | collisions | interlock stops "
        "| time to goal (median, s) | replans | stop error (median, m) "
        "| localisation error (median / max, m) |"
    )
    if faulted:
        head += " faults: injected / reported / stopped for / moving again |"
    lines = [head, "|" + "---|" * (12 if faulted else 11)]
    for r in rows:
        med, top = r.get("loc_error_median_m", math.nan), r.get("loc_error_max_m", math.nan)
        loc = f"{med:.2f} / {top:.2f}" if math.isfinite(med) else "-"  # roomnav has no metric estimate
        lines.append(
            f"| {r.get('method', 'roomnav')} | {r['variant']} | {r['episodes']} | "
            f"{100 * r['success']:.0f} % | {r['spl']:.2f} | {r['collisions']} | {r['interlock_stops']} | "
            f"{r['time_to_goal_s']:.0f} | {r['replans']} | {r['final_error_m']:.2f} | {loc} |"
            + (f" {' / '.join(str(r[k]) for k in FAULT_KEYS)} |" if faulted else "")
        )
    return "\n".join(lines)


def _fault_note(r: EpisodeResult) -> str:
    """The progress line's part about the faults: the counts of ``fault_counts``."""
    c = fault_counts(r.faults)
    return (f", faults injected {c['faults_injected']}, reported {c['faults_reported']}, "
            f"stopped for {c['faults_stopped']}, moving again {c['faults_moving_again']}")


def _plots(results: list[EpisodeResult], world: str, out: Path) -> list[Path]:
    from PIL import ImageDraw

    from app.baseline.control import BASELINE_STATE_COLOURS
    from app.demo import STATE_COLOURS
    from hal.sim.plan_view import plan_image, save_png, world_to_pixels
    from hal.sim.world import load_world

    paths = []
    colours = {**STATE_COLOURS, **BASELINE_STATE_COLOURS}
    for method, variant in dict.fromkeys((r.episode.method, r.episode.variant) for r in results):
        # roomnav's plots keep their names (reports link them); other methods' carry the method
        name = variant if method == "roomnav" else f"{method}-{variant}"
        title = f"roomnav eval missions: {world} / {variant}"
        if method != "roomnav":
            title += f" / {method}"
        # the variant's own scene: its boxes are what the trajectories go round
        w = load_world(world, None if variant == "base" else variant)
        image = plan_image(w, title=title)
        px = world_to_pixels(w)
        draw = ImageDraw.Draw(image)
        for r in [r for r in results if r.episode.variant == variant and r.episode.method == method][:6]:
            for (_, xa, ya, sa), (_, xb, yb, _) in zip(r.trajectory, r.trajectory[1:], strict=False):
                draw.line([px(xa, ya), px(xb, yb)], fill=colours.get(sa, (0, 0, 0)), width=3)
            gx, gy = px(r.episode.goal[0], r.episode.goal[1])
            colour = (0, 160, 0) if r.success else (220, 0, 0)
            draw.ellipse([gx - 7, gy - 7, gx + 7, gy + 7], outline=colour, width=3)
        p = out / f"missions-{world}-{name}.png"
        save_png(image, p)
        paths.append(p)
    return paths


def _as_finished(
    pool: ProcessPoolExecutor, jobs: list[tuple[Episode, str, str | None, float, str | None]]
) -> Iterator[EpisodeResult]:
    """Results as the episodes finish (not in order), so each reaches the journal at once."""
    futures = [pool.submit(_worker, job) for job in jobs]
    for f in as_completed(futures):
        yield f.result()


def _progress_line(r: EpisodeResult, faults: bool) -> None:
    e = r.episode
    mark = "OK  " if r.success else "FAIL"
    sys.stdout.write(
        f"{mark} {e.method:7s} {e.variant:9s} #{e.index:02d} {e.start_room}->{e.goal_room}: "
        f"{r.final_state}, "
        f"{r.time_s:.0f} s, stop {r.distance_to_goal_m:.2f} m from the goal, path {r.path_m:.1f} m "
        f"(shortest {e.shortest_m:.1f}), collisions {r.collisions}, replans {r.replans}"
        f"{f', localisation error {r.loc_error_max_m:.2f} m max' if e.method == 'amcl' else ''}"
        f"{_fault_note(r) if faults else ''}"
        f"{' - ' + (r.error or r.reason) if not r.success else ''}\n"
    )
    sys.stdout.flush()


def _cmd(args: argparse.Namespace) -> int:
    from app.demo import demo_map_dir

    injected = ""  # the spec as parsed (defaults filled in), for the report
    if args.faults is not None:
        from app.cli import CliError
        from app.faults import FaultSpecError, parse_faults

        try:  # a bad spec ends here, before any episode is planned; as `roomnav demo --faults`
            injected = ", ".join(str(f) for f in parse_faults(args.faults))
        except FaultSpecError as exc:
            raise CliError(f"--faults: {exc}") from None
    map_dir = Path(args.map) if args.map else demo_map_dir(args.world)
    if not (map_dir / "map.json").is_file():
        sys.stderr.write(f"roomnav: no map at {map_dir} (give --map, or ship one for {args.world})\n")
        return 2
    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    methods = tuple(dict.fromkeys(m.strip() for m in args.methods.split(",") if m.strip()))
    unknown = [m for m in methods if m not in METHODS]
    if unknown or not methods:
        given = ", ".join(unknown) or "(none)"
        sys.stderr.write(f"roomnav: unknown method {given} (valid: {', '.join(METHODS)})\n")
        return 2
    from app.eval_journal import EpisodeJournal, episode_key, files_digest

    if args.max_time is None:
        from hal.sim.world import load_world

        args.max_time = load_world(args.world).mission_time_s
    episodes = plan_episodes(args.world, variants, args.episodes, args.seed, methods)
    t0 = time.perf_counter()
    journal = None
    done: dict[str, EpisodeResult] = {}
    from_journal: dict[str, int] = {}
    if args.out:
        # what a reused episode must share with this run; the episode itself is in its key
        # (map and config by their bytes, so a fresh clone elsewhere resumes the same journal)
        conditions = {"map": files_digest(map_dir),
                      "config": files_digest(Path(args.config)) if args.config else None,
                      "max_time_s": args.max_time, "faults": args.faults}
        journal = EpisodeJournal(Path(args.out) / f"missions-{args.world}.journal.jsonl", conditions)
        if args.resume:
            found = journal.load()
            planned = {episode_key(ep) for ep in episodes}
            done = {k: r for k, r in found.results.items() if k in planned}
            from_journal = dict(found.commits(planned))
            sys.stdout.write(
                f"resume: {len(done)} of {len(episodes)} episodes from {journal.path}"
                f" (commits: {', '.join(f'{c} {n}' for c, n in from_journal.items()) or 'none'})"
                + (f"; {found.other_conditions} lines of other conditions skipped"
                   if found.other_conditions else "")
                + (f"; {found.unreadable} unreadable lines skipped" if found.unreadable else "") + "\n")
        journal.start(resume=args.resume)
    todo = [ep for ep in episodes if episode_key(ep) not in done]
    jobs = [(ep, str(map_dir), args.config, args.max_time, args.faults) for ep in todo]
    try:
        with ProcessPoolExecutor(max_workers=max(1, args.jobs), mp_context=get_context("spawn")) as pool:
            for r in _as_finished(pool, jobs):
                if journal is not None:
                    journal.append(r)
                done[episode_key(r.episode)] = r
                _progress_line(r, bool(injected))
    finally:
        if journal is not None:
            journal.close()
    results = [done[episode_key(ep)] for ep in episodes]  # the plan's order, however they finished
    rows = summarise(results, faults=bool(injected))
    text = table(rows)
    faults_line = (f"Faults in every episode (name@t:duration, simulated s after the episode's start; "
                   f"not injected where it ended first): {injected}" if injected else "")
    sys.stdout.write("\n" + (faults_line + "\n\n" if injected else "") + text + "\n")
    wall = time.perf_counter() - t0
    ran = len(jobs)
    sys.stdout.write(f"\n{len(results)} episodes; {ran} run in {wall:.0f} s wall ({args.jobs} workers)"
                     f"{f', {len(results) - ran} from the journal' if len(results) > ran else ''}\n")
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        plots = _plots(results, args.world, out)
        (out / f"missions-{args.world}.json").write_text(json.dumps(
            {"world": args.world, "seed": args.seed, "map": str(map_dir), "faults": injected or None,
             "summary": rows,
             "episodes": [{**asdict(r), "trajectory": None} for r in results]}, indent=1, default=str) + "\n")
        md = [f"# Missions: {args.world}", "",
              f"`roomnav eval missions --world {args.world} --variants {args.variants} "
              f"--episodes {args.episodes} --methods {','.join(methods)} "
              f"--seed {args.seed} --max-time {args.max_time:g}"
              f"{f' --faults {args.faults}' if injected else ''}`", ""]
        md += [faults_line, ""] if injected else []
        if from_journal:  # a resumed run says where its episodes come from
            sources = dict(from_journal)
            if ran and journal is not None:
                sources[journal.commit] = sources.get(journal.commit, 0) + ran
            by_commit = ", ".join(f"{c} ({n})" for c, n in sources.items())
            md += [f"Episodes by the commit that ran them: {by_commit} "
                   f"(`--resume` took {len(results) - ran} from the journal).", ""]
        md += [text, ""] + [f"![{p.stem}]({p.name})" for p in plots]
        (out / f"missions-{args.world}.md").write_text("\n".join(md) + "\n")
        sys.stdout.write(f"report: {out / f'missions-{args.world}.md'}\n")
    return 0


def register_action(actions: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = actions.add_parser("missions", help="image-goal missions in the simulator: success, SPL, collisions")
    p.add_argument("--world", default="warehouse-4")
    p.add_argument("--map", default=None, help="map directory (default: the shipped map of --world)")
    p.add_argument("--config", default=None, help="TOML configuration (default: the map's roomnav.toml)")
    p.add_argument("--variants", default="base,moved,obstacles,covered,dim")
    p.add_argument("--episodes", type=int, default=20, help="episodes per variant")
    p.add_argument("--methods", default=",".join(METHODS),
                   help="comma-separated: roomnav (goal picture), amcl (classical baseline, goal pose)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--jobs", type=int, default=2, help="worker processes (one per core)")
    p.add_argument("--max-time", type=float, default=None,
                   help="simulated seconds per episode (default: the world's mission_time_s: "
                        "400, warehouse-8 600)")
    p.add_argument("--out", default="reports", help="folder for the Markdown report, JSON and plots")
    p.add_argument("--resume", action="store_true",
                   help="reuse the episodes the journal in --out has for the same conditions; run the rest")
    p.add_argument(
        "--faults", default=None, metavar="SPEC",
        help="inject faults into every episode: name[@t][:duration],... (t, duration in simulated s "
             "after the episode's start; `roomnav demo --faults list` lists them)",
    )
    p.set_defaults(func=_cmd)
