"""A soak run: image-goal missions back to back on one simulated robot, for hours of simulated time.

    roomnav soak [--world warehouse-4] [--sim-hours 2] [--seed 0] [--out DIR] [--record]

What a long-running service keeps for its whole life is built once and kept: one ``SimRig`` (the
MuJoCo world, drive and scanner emulators, the drivers), one ``SafetyInterlock``, one
``Perception`` and topomap, and one ``ControlLoop`` (the service makes one per activation and
feeds it goal after goal; a soak is one long activation). Each mission is a seeded goal picture
in another room than the robot stands in, requested on the running loop; the mission ends at a
declared stop, a stop, or ``mission_limit_s`` (then the goal is cancelled), and the next goal is
given from wherever the robot stands. The process and the rig are never restarted.

Every ``sample_every_s`` of simulated time: RSS (VmRSS), Python heap blocks
(``sys.getallocatedblocks``), threads (``threading.active_count`` and the kernel's ``Threads``),
open fds (``/proc/self/fd``). Every cycle: the wall time of ``loop.tick`` (what the service times
for its watchdog) and the service's health rule (``Service._healthy``): a cycle longer than
``service.stall_s``, or an interlock reporting a dead safety thread, is a watchdog miss. (In
lock-step the interlock runs no thread, so that half of the rule can only catch a reader that
claims one died.)

The growth verdict compares the median of the last quarter of samples with the median of the
second quarter (the first quarter is warm-up: caches of map-image features, the allocator's
arenas): RSS may grow by less than ``min(5 %, 20 MB)``; threads and fds may not grow at all.

With ``--record`` the whole soak goes into one MCAP file through ``app.recording.RecordingWriter``,
as ``roomnav record sim`` writes it (5 s chunks), at reduced rates to keep hours of it small and
quick: colour frames at ``frame_period_s`` (2 Hz, not the camera's 10), the scans the loop saw
(one per 0.1 s cycle of the 25 Hz scanner), wheels and odometry each cycle, ground-truth room
labels on change. After closing it, the file is read back in full and every channel's count must
equal what the writer wrote.
"""

from __future__ import annotations

import array
import gc
import math
import os
import statistics
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, TextIO

import numpy as np

from app.config import Config
from app.log import get_logger
from hal.types import DeviceStats, Frame, Intrinsics

if TYPE_CHECKING:
    from app.goal import Goal
    from app.perception import Perception
    from app.recording import RecordingWriter
    from app.sim_goals import GoalView
    from app.topomap import TopoMap
    from hal.sim.rig import SimCamera
    from hal.sim.simulator import Simulator

log = get_logger(__name__)

RSS_GROWTH_FRAC = 0.05
RSS_GROWTH_MB = 20.0
FRAME_PERIOD_S = 0.5  # recorded colour frames: 2 Hz keeps two hours near 15k frames
CHUNK_S = 5.0  # as `roomnav record sim`: a crashed simulation is simply run again
GOAL_TRIES = 4  # seeds tried for a goal view in a room before another room is drawn


# ------------------------------------------------------------------------------------ sampling


@dataclass(frozen=True, slots=True)
class Sample:
    sim_s: float
    wall_s: float
    missions: int
    rss_mb: float
    heap_blocks: int
    threads_py: int
    threads_os: int
    fds: int


def _proc_status() -> dict[str, str]:
    out: dict[str, str] = {}
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                key, _, value = line.partition(":")
                out[key] = value.strip()
    except OSError:
        pass
    return out


def take_sample(sim_s: float, wall_s: float, missions: int) -> Sample:
    status = _proc_status()
    rss_kb = float(status.get("VmRSS", "0 kB").split()[0])
    try:
        fds = len(os.listdir("/proc/self/fd")) - 1  # minus the fd listdir itself holds open
    except OSError:
        fds = -1
    return Sample(
        sim_s, wall_s, missions, rss_kb / 1024.0, sys.getallocatedblocks(), threading.active_count(),
        int(status.get("Threads", "-1")), fds,
    )


@dataclass(frozen=True, slots=True)
class Verdict:
    ok: bool
    reasons: tuple[str, ...]  # why it failed ("" parts left out); empty when ok
    rss_base_mb: float
    rss_end_mb: float
    rss_growth_mb: float
    rss_bound_mb: float
    heap_growth: float  # fraction, reported (not judged: caches fill as rooms are first seen)
    threads: tuple[int, int]  # (max in the second quarter, max in the last)
    fds: tuple[int, int]


def growth_verdict(
    samples: Sequence[Sample], *, frac: float = RSS_GROWTH_FRAC, mb: float = RSS_GROWTH_MB
) -> Verdict:
    """Last quarter against second quarter (the first is warm-up). Fewer than 8 samples: FAIL,
    there is nothing to compare."""
    n = len(samples)
    if n < 8:
        return Verdict(False, (f"only {n} samples (8 needed)",), math.nan, math.nan, math.nan, math.nan,
                       math.nan, (0, 0), (0, 0))
    q = n // 4
    base, end = samples[q : 2 * q], samples[n - q :]
    rss0 = statistics.median(s.rss_mb for s in base)
    rss1 = statistics.median(s.rss_mb for s in end)
    bound = min(frac * rss0, mb)
    heap0 = statistics.median(s.heap_blocks for s in base)
    heap1 = statistics.median(s.heap_blocks for s in end)
    # a thread or fd more at the end than ever in the second quarter is a leak, however small
    threads = (max(s.threads_os for s in base), max(s.threads_os for s in end))
    fds = (max(s.fds for s in base), max(s.fds for s in end))
    reasons = []
    if rss1 - rss0 >= bound:
        reasons.append(f"RSS grew {rss1 - rss0:.1f} MB (bound {bound:.1f} MB)")
    if threads[1] > threads[0]:
        reasons.append(f"threads {threads[0]} -> {threads[1]}")
    if fds[1] > fds[0]:
        reasons.append(f"fds {fds[0]} -> {fds[1]}")
    heap = (heap1 - heap0) / heap0 if heap0 else math.nan
    return Verdict(not reasons, tuple(reasons), rss0, rss1, rss1 - rss0, bound, heap, threads, fds)


# ----------------------------------------------------------------------------------- recording


class RecordingCamera:
    """The loop's camera, passing every ``period_s`` of frame time's frame on to the recorder (the
    loop reads the camera itself; this sees exactly the frames it gets)."""

    def __init__(self, camera: SimCamera, recorder: RecordingWriter, period_s: float) -> None:
        self._camera = camera
        self._recorder = recorder
        self._period = period_s
        self._next = -math.inf
        self.written = 0

    @property
    def intrinsics(self) -> Intrinsics:
        return self._camera.intrinsics

    @property
    def stats(self) -> DeviceStats:
        return self._camera.stats

    def read(self, timeout: float | None = None) -> Frame:
        frame = self._camera.read(timeout)
        if frame.timestamp >= self._next - 1e-6:
            self._recorder.write_frame(frame)
            self.written += 1
            self._next = frame.timestamp + self._period
        return frame

    def close(self) -> None:
        self._camera.close()


@dataclass
class RecordingCheck:
    path: Path
    file_bytes: int
    written: dict[str, int]  # the writer's per-channel counts (closed chunks: everything, once closed)
    read: dict[str, int]
    truncated: bool

    @property
    def ok(self) -> bool:
        return not self.truncated and self.written == self.read and sum(self.written.values()) > 0

    def lines(self) -> list[str]:
        out = [f"recording {self.path}: {self.file_bytes / 1e6:.1f} MB, "
               f"{'cut short' if self.truncated else 'complete'}"]
        for topic in sorted(set(self.written) | set(self.read)):
            w, r = self.written.get(topic, 0), self.read.get(topic, 0)
            out.append(f"  {topic:<28} written {w:>8}  read {r:>8}  {'ok' if w == r else 'LOST'}")
        out.append(f"  total written {sum(self.written.values())}, read back {sum(self.read.values())}: "
                   + ("no lost recording" if self.ok else "LOST RECORDING"))
        return out


def check_recording(path: Path, written: dict[str, int]) -> RecordingCheck:
    """Read every message of ``path`` (chunk CRCs checked) and count them per channel."""
    from app.recording import RecordingReader

    read: Counter[str] = Counter()
    with RecordingReader(path) as reader:
        truncated = reader.info().truncated
        for msg in reader.iter_raw():
            read[msg.spec.topic] += 1
    return RecordingCheck(path, path.stat().st_size, dict(written), dict(read), truncated)


# ------------------------------------------------------------------------------------ missions


@dataclass(frozen=True, slots=True)
class MissionOutcome:
    index: int
    start_room: str
    goal_room: str
    end: str  # goal_reached, stopped, time limit, refused
    success: bool  # a declared stop within 0.5 m of where the picture was taken
    distance_m: float
    sim_s: float
    wall_s: float
    goal_wall_s: float  # picking and resolving the goal picture


@dataclass
class SoakResult:
    missions: list[MissionOutcome] = field(default_factory=list)
    samples: list[Sample] = field(default_factory=list)
    sim_s: float = 0.0
    wall_s: float = 0.0
    cycles: int = 0
    watchdog_misses: int = 0
    slow_cycles: int = 0  # over half of stall_s: how close it came
    # loop.tick wall time per cycle: an array of doubles, not a list of float objects, so the soak's
    # own bookkeeping adds no heap blocks (and 8 bytes a cycle) to what it measures
    cycle_ms: array.array[float] = field(default_factory=lambda: array.array("d"))
    miss_cpu_ms: list[float] = field(default_factory=list)  # the tick's own CPU time, per miss
    first_cycle_ms: float = math.nan  # the warm-up cycle before the soak's clock starts (not judged)
    collisions: int = 0
    interlock_stops: int = 0
    recording: RecordingCheck | None = None
    verdict: Verdict | None = None

    @property
    def ok(self) -> bool:
        rec_ok = self.recording is None or self.recording.ok
        return bool(self.verdict and self.verdict.ok) and self.watchdog_misses == 0 and rec_ok


class GoalSource:
    """Seeded goal pictures, confirmed by the map as ``app.sim_goals.confirmed_goal_view`` does, but
    with one Simulator and one Perception kept for the whole soak (loading them per mission costs
    seconds each and is no part of what a robot does per goal)."""

    def __init__(self, world: str, map_dir: Path, cfg: Config, topomap: TopoMap, seed: int) -> None:
        from app.matching import FeatureMatcher
        from app.perception import Perception
        from hal.sim.simulator import Simulator

        self.cfg = cfg
        self.topomap = topomap
        # its own RoomNet: resolving a picture must not touch the running loop's memories
        self.perception: Perception = Perception.load(map_dir, threads=1)
        self.matcher = FeatureMatcher(cfg.matching)
        self.sim: Simulator = Simulator(world)
        self.rng = np.random.default_rng(seed)
        self.seed = seed

    def next(self, index: int, here: str | None, last: str | None) -> tuple[GoalView, Goal]:
        from app.goal import GoalError, resolve_goal
        from app.sim_goals import pick_goal_view

        rooms = [r for r in self.topomap.rooms if r not in (here, last)] or list(self.topomap.rooms)
        err: Exception | None = None
        for attempt in range(GOAL_TRIES):
            room = str(self.rng.choice(rooms))
            resolved: list[Goal] = []

            def confirmed(image: np.ndarray, room: str = room, resolved: list[Goal] = resolved) -> bool:
                try:
                    goal = resolve_goal(image, self.topomap, self.perception, self.matcher,
                                        m_s_min=self.cfg.navigator.goal_m_s_min)
                except GoalError:
                    return False
                finally:
                    self.perception.reset()
                resolved[:] = [goal]
                return goal.room == room

            try:
                seed = self.seed * 100_000 + index * 10 + attempt
                view = pick_goal_view(self.sim, room, np.random.default_rng(seed), accept=confirmed)
            except RuntimeError as exc:
                err = exc
                continue
            return view, resolved[0]
        raise RuntimeError(f"mission {index}: no goal picture found: {err}")

    def close(self) -> None:
        self.sim.close()


def run_soak(
    cfg: Config,
    map_dir: Path,
    *,
    world: str = "warehouse-4",
    sim_hours: float = 2.0,
    seed: int = 0,
    record: Path | None = None,
    sample_every_s: float = 60.0,
    mission_limit_s: float = 420.0,
    frame_period_s: float = FRAME_PERIOD_S,
    max_missions: int | None = None,
    out: TextIO | None = None,
    on_mission: Callable[[MissionOutcome], None] | None = None,
    halt: threading.Event | None = None,
) -> SoakResult:
    """The soak (module docstring). ``halt`` set (SIGTERM in the command) ends it early as if its time
    were up: the recording is closed and read back, the verdict judged on the samples so far."""
    from app.mission import ControlLoop, _perception_returns
    from app.perception import Perception
    from app.recording import RecordingWriter
    from app.safety import SafetyInterlock
    from app.topomap import load_map
    from hal.config import CameraConfig
    from hal.diffdrive import DiffDrive
    from hal.sim.rig import SimRig, wait_until

    def say(text: str) -> None:
        if out is not None:
            out.write(text + "\n")
            out.flush()

    result = SoakResult()
    total_s = sim_hours * 3600.0
    wall0 = time.monotonic()
    topomap = load_map(map_dir)
    perception = Perception.load(map_dir, threads=1)
    goals = GoalSource(world, map_dir, cfg, topomap, seed)
    recorder: RecordingWriter | None = None
    if record is not None:
        record.parent.mkdir(parents=True, exist_ok=True)
        record.unlink(missing_ok=True)
        meta = {"clock": "sim", "world": world, "seed": seed, "soak_sim_hours": sim_hours,
                "frame_period_s": frame_period_s}
        recorder = RecordingWriter(record, metadata=meta, chunk_duration_s=CHUNK_S)
    stall_s = cfg.service.stall_s
    try:
        with SimRig(world, seed=seed) as rig:
            kin = DiffDrive.from_config(rig.drive_cfg)
            lidar = rig.open_lidar()
            sim_camera = rig.open_camera(CameraConfig(backend="sim", width=320, height=240, depth=True))
            cam = RecordingCamera(sim_camera, recorder, frame_period_s) if recorder is not None else None
            interlock = SafetyInterlock(rig.open_drive(), lidar, cfg.safety, kinematics=kin, clock=rig.now)
            interlock.enable()
            wait_until(rig, lambda: interlock.update(rig.now()).enabled, 2.0)
            from app.mission import DRIVE_FAULT_RESET_S

            loop = ControlLoop(
                cfg, topomap, perception, cam if cam is not None else sim_camera, lidar, interlock, kin,
                lockstep=True, drive_fault_reset_s=DRIVE_FAULT_RESET_S,
                perception_hook=lambda now: _perception_returns(rig, now),
            )
            steps = max(1, round(cfg.service.control_period_s / rig.sim.dt))
            last_scan = -1
            label: str | None = None
            last_goal: str | None = None
            say(f"soak: {world}, {sim_hours:g} simulated h, seed {seed}, sample every {sample_every_s:g} s, "
                f"mission limit {mission_limit_s:g} s, watchdog: tick > {stall_s:g} s or safety thread dead"
                + (f", recording to {record}" if record else ""))
            say(f"{'sample':>6} {'sim s':>7} {'wall s':>7} {'miss':>4} {'RSS MB':>7} {'heap blk':>9} "
                f"{'thr py':>6} {'thr os':>6} {'fds':>4}")
            index = 0
            halted = halt.is_set if halt is not None else (lambda: False)
            # One idle cycle before the clock starts: the first tick pays for lazy set-up (the ONNX
            # session's first run, the first render), as the service's does before its first goal.
            c0 = time.monotonic()
            loop.tick(rig.now())
            result.first_cycle_ms = (time.monotonic() - c0) * 1e3
            for _ in range(steps):
                rig.step()
            t0 = rig.now()
            next_sample = 0.0  # simulated s since t0
            while (rig.now() - t0 < total_s and (max_missions is None or index < max_missions)
                   and not halted()):
                gw0 = time.monotonic()
                here = rig.room()
                view, goal = goals.next(index, here, last_goal)
                gwall = time.monotonic() - gw0
                last_goal = view.room
                loop.request_goal(goal)
                m_t0, m_w0 = rig.now(), time.monotonic()
                end = "time limit"  # or the soak's end
                cancelled = False
                while True:
                    now = rig.now()
                    if now - t0 >= next_sample:
                        gc.collect()  # a leak is what survives a collection, not garbage awaiting one
                        s = take_sample(now - t0, time.monotonic() - wall0, len(result.missions))
                        result.samples.append(s)
                        say(f"{len(result.samples):>6} {s.sim_s:>7.0f} {s.wall_s:>7.0f} "
                            f"{result.watchdog_misses:>4} {s.rss_mb:>7.1f} {s.heap_blocks:>9} "
                            f"{s.threads_py:>6} {s.threads_os:>6} {s.fds:>4}")
                        next_sample += sample_every_s
                    c0, cpu0 = time.monotonic(), time.thread_time()
                    report = loop.tick(now)
                    cycle = time.monotonic() - c0
                    cpu = time.thread_time() - cpu0
                    result.cycles += 1
                    result.cycle_ms.append(cycle * 1e3)
                    # Service._healthy: in time, and the safety thread (none in lock-step) not dead
                    dead = interlock.status(rig.now()).reason.startswith("safety thread")
                    if cycle > stall_s or dead:
                        result.watchdog_misses += 1
                        # the CPU the tick itself used tells its own work from a starved process
                        result.miss_cpu_ms.append(cpu * 1e3)
                        say(f"  watchdog miss at {now - t0:.1f} s: cycle {cycle * 1e3:.0f} ms wall, "
                            f"{cpu * 1e3:.0f} ms CPU" + (", safety thread dead" if dead else ""))
                    elif cycle > stall_s / 2:
                        result.slow_cycles += 1
                    if recorder is not None:
                        scan = lidar.latest()
                        if scan is not None and scan.scan_number != last_scan:
                            last_scan = scan.scan_number
                            recorder.write_scan(scan)
                        recorder.write_wheels(interlock.state())
                        p, tw = loop.odometry.pose, report.twist
                        recorder.write_odometry(now, p.x, p.y, p.yaw, tw.linear, tw.angular)
                        room = rig.room()
                        if room != label:
                            recorder.write_label(now, room or "", "sim")
                            label = room
                    # Step before any end of the mission: the next goal's first tick must see time
                    # advance (the policy's trackers refuse a repeated timestamp).
                    for _ in range(steps):
                        rig.step()
                    status = loop.navigator.status
                    if status.declared_stop:
                        end = "goal_reached"
                        break
                    if report.state == "stopped":
                        end = "stopped"
                        break
                    if now - m_t0 >= mission_limit_s or now - t0 >= total_s or halted():
                        if cancelled:
                            break
                        # One more cycle to take the cancel: a cancel and a goal in the same cycle is a
                        # cancel (the navigator drops the goal), and the next goal starts from idle.
                        loop.request("cancel")
                        cancelled = True
                dist = math.hypot(rig.pose.x - view.pose.x, rig.pose.y - view.pose.y)
                outcome = MissionOutcome(
                    index, here or "?", view.room, end, end == "goal_reached" and dist <= 0.5, dist,
                    rig.now() - m_t0, time.monotonic() - m_w0, gwall,
                )
                result.missions.append(outcome)
                index += 1
                ok = sum(m.success for m in result.missions)
                say(f"mission {index:>3}: {outcome.start_room} -> {outcome.goal_room}: {end}, "
                    f"{'SUCCESS' if outcome.success else 'fail'} {dist:.2f} m from the picture, "
                    f"{outcome.sim_s:.0f} s sim in {outcome.wall_s:.0f} s wall (goal {gwall:.1f} s); "
                    f"{ok}/{index} so far, {rig.now() - t0:.0f}/{total_s:.0f} s sim")
                if on_mission is not None:
                    on_mission(outcome)
            if halted():
                say(f"halted (SIGTERM) at {rig.now() - t0:.0f} s simulated: judging what was sampled")
            # the closing sample, at the same post-collection state as the others
            gc.collect()
            result.samples.append(take_sample(rig.now() - t0, time.monotonic() - wall0, len(result.missions)))
            result.sim_s = rig.now() - t0
            result.collisions = rig.sim.collisions
            result.interlock_stops = interlock.status(rig.now()).stops
            interlock.stop()
            interlock.update(rig.now())
    finally:
        goals.close()
        if recorder is not None:
            recorder.close()
    result.wall_s = time.monotonic() - wall0
    if recorder is not None and record is not None:
        say("reading the recording back ...")
        result.recording = check_recording(record, dict(recorder.durable.counts))
    result.verdict = growth_verdict(result.samples)
    return result


def _pct(values: Sequence[float], q: float) -> float:
    return float(np.percentile(np.asarray(values, dtype=np.float64), q)) if values else math.nan


def summary(result: SoakResult, stall_s: float) -> str:
    ms = result.missions
    ok = sum(m.success for m in ms)
    ends = Counter(m.end for m in ms)
    lines = [
        f"missions: {len(ms)}, successes {ok} ({', '.join(f'{k} {v}' for k, v in sorted(ends.items()))})",
        f"time: {result.sim_s:.0f} s simulated ({result.sim_s / 3600:.2f} h) in {result.wall_s:.0f} s wall",
        f"cycles: {result.cycles}, loop.tick wall ms p50 {_pct(result.cycle_ms, 50):.1f} "
        f"p95 {_pct(result.cycle_ms, 95):.1f} p99.9 {_pct(result.cycle_ms, 99.9):.1f} "
        f"max {max(result.cycle_ms, default=math.nan):.1f}",
        f"watchdog misses: {result.watchdog_misses} (tick > {stall_s:g} s or safety thread dead); "
        f"cycles over {stall_s / 2:g} s: {result.slow_cycles}; warm-up cycle before the start "
        f"{result.first_cycle_ms:.0f} ms (not judged)",
        f"  misses whose tick used more than {stall_s:g} s of CPU itself (not a starved process): "
        f"{sum(c > stall_s * 1e3 for c in result.miss_cpu_ms)}; CPU ms per miss max "
        f"{max(result.miss_cpu_ms, default=0.0):.0f}",
        f"collisions {result.collisions}, interlock stops {result.interlock_stops}",
    ]
    if result.samples:
        a, b = result.samples[0], result.samples[-1]
        lines.append(f"RSS {a.rss_mb:.1f} -> {b.rss_mb:.1f} MB, "
                     f"heap blocks {a.heap_blocks} -> {b.heap_blocks}, "
                     f"threads {a.threads_os} -> {b.threads_os} (python {a.threads_py} -> {b.threads_py}), "
                     f"fds {a.fds} -> {b.fds}")
    v = result.verdict
    if v is not None:
        if math.isfinite(v.rss_base_mb):
            lines.append(
                f"growth (median of the last quarter vs the second, {len(result.samples)} samples): RSS "
                f"{v.rss_base_mb:.1f} -> {v.rss_end_mb:.1f} MB ({v.rss_growth_mb:+.1f} MB, bound "
                f"{v.rss_bound_mb:.1f}), heap blocks {v.heap_growth * 100:+.2f} %, "
                f"threads max {v.threads[0]} -> {v.threads[1]}, fds max {v.fds[0]} -> {v.fds[1]}")
        lines.append("memory/threads/fds: " + ("PASS" if v.ok else "FAIL: " + "; ".join(v.reasons)))
    if result.recording is not None:
        lines += result.recording.lines()
    lines.append("SOAK " + ("PASS" if result.ok else "FAIL"))
    return "\n".join(lines)


__all__ = ["GoalSource", "MissionOutcome", "RecordingCheck", "Sample", "SoakResult", "Verdict",
           "check_recording", "growth_verdict", "run_soak", "summary", "take_sample"]
