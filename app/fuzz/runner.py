"""Running fuzz inputs: outcomes, crash signatures, reproducers, worker processes and the table.

Outcomes: ``accepted``, ``rejected`` (the documented refusal with a message), ``crash`` (any other
exception, or a property of the result broken: a scan of the wrong length, a config holding NaN,
an error that does not name the file) and ``hang`` (more than ``HANG_CPU_S`` of CPU, or ``ABORT_S``
of wall time, for one input). Each crash signature (exception type and where it was raised) keeps a
few reproducers in the output folder: ``<name>.bin`` (the input), ``<name>.json`` (the rest of it
and the traceback) and ``<name>.py``.

Inputs are a function of (seed, target, index) alone, so a run is deterministic for a seed whatever
``jobs`` is, and any input is reproduced from its index.
"""

from __future__ import annotations

import json
import mmap
import multiprocessing
import os
import shutil
import signal
import tempfile
import threading
import time
import traceback
import zlib
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

from app.fuzz.base import ABORT_S, ACCEPTED, CRASH, HANG, REJECTED, CorpusError, FuzzInput, _Abort
from app.fuzz.targets import SHARES, TARGET_TYPES, Target, _input_rng

HANG_CPU_S: Final = 1.0  # an input that costs more CPU than this is a hang (CPU: robust to a loaded machine)
CHUNK: Final = 500  # inputs per work item: the unit of --jobs scheduling and of progress reports
KEEP_PER_SIGNATURE: Final = 3  # reproducers saved per distinct crash


# --------------------------------------------------------------------------------- the runner


@dataclass(slots=True)
class CrashRecord:
    signature: str
    index: int
    error: str
    traceback: str
    saved: str = ""  # the reproducer's path, when one was written


@dataclass(slots=True)
class TargetResult:
    """Counts for one target; ``seconds`` is the time spent running inputs (and making them)."""

    target: str
    inputs: int = 0
    accepted: int = 0
    rejected: int = 0
    crashes: int = 0
    hangs: int = 0
    seconds: float = 0.0
    max_wall_s: float = 0.0
    max_cpu_s: float = 0.0
    slowest_index: int = -1
    hows: dict[str, int] = field(default_factory=dict)  # first mutation of each crash (a hint)
    signatures: dict[str, int] = field(default_factory=dict)  # crash or hang signature -> count
    records: list[CrashRecord] = field(default_factory=list)

    @property
    def rate(self) -> float:
        return self.inputs / self.seconds if self.seconds > 0 else 0.0

    def merge(self, other: TargetResult) -> None:
        self.inputs += other.inputs
        self.accepted += other.accepted
        self.rejected += other.rejected
        self.crashes += other.crashes
        self.hangs += other.hangs
        self.seconds += other.seconds
        if other.max_cpu_s > self.max_cpu_s:
            self.max_cpu_s, self.slowest_index = other.max_cpu_s, other.slowest_index
        self.max_wall_s = max(self.max_wall_s, other.max_wall_s)
        for k, v in other.signatures.items():
            self.signatures[k] = self.signatures.get(k, 0) + v
        for k, v in other.hows.items():
            self.hows[k] = self.hows.get(k, 0) + v
        self.records += other.records

    def summary(self) -> dict[str, Any]:
        d = {k: getattr(self, k) for k in ("target", "inputs", "accepted", "rejected", "crashes", "hangs")}
        d.update(
            inputs_per_s=round(self.rate, 1),
            seconds=round(self.seconds, 1),
            max_wall_ms=round(self.max_wall_s * 1e3, 2),
            max_cpu_ms=round(self.max_cpu_s * 1e3, 2),
            slowest_index=self.slowest_index,
            signatures=dict(self.signatures),
        )
        return d


def _signature(exc: BaseException) -> str:
    """Exception type and the innermost frame of roomnav code it came through: one per bug.

    Frames are walked, not extracted: extracting reads source lines, seconds for the thousand frames
    of a RecursionError."""
    where = "?"
    for frame, lineno in traceback.walk_tb(exc.__traceback__):
        name = frame.f_code.co_filename
        if "/app/" in name or "/hal/" in name or where == "?":
            where = f"{Path(name).name}:{lineno}"
    return f"{type(exc).__name__}@{where}"


class _Alarm:
    """SIGALRM after ABORT_S of wall time raises _Abort in the input; only in the main thread."""

    def __init__(self) -> None:
        self.armed = threading.current_thread() is threading.main_thread()
        self._old: Any = None

    def __enter__(self) -> _Alarm:
        if self.armed:
            self._old = signal.signal(signal.SIGALRM, self._fire)
        return self

    @staticmethod
    def _fire(_sig: int, _frame: Any) -> None:
        raise _Abort(f"still running after {ABORT_S:g} s")

    def start(self) -> None:
        if self.armed:
            signal.setitimer(signal.ITIMER_REAL, ABORT_S)

    def stop(self) -> None:
        if self.armed:
            signal.setitimer(signal.ITIMER_REAL, 0)

    def __exit__(self, *exc: object) -> None:
        if self.armed:
            signal.setitimer(signal.ITIMER_REAL, 0)
            signal.signal(signal.SIGALRM, self._old)


def run_one(
    target: Target, inp: FuzzInput, alarm: _Alarm | None = None
) -> tuple[str, float, float, BaseException | None]:
    """(outcome, wall s, CPU s, the exception of a crash or hang) for one input."""
    wall0, cpu0 = time.perf_counter(), time.process_time()
    error: BaseException | None = None
    try:
        if alarm is not None:
            alarm.start()
        try:
            outcome = target.execute(inp)
        finally:
            if alarm is not None:
                alarm.stop()
    except _Abort as exc:
        outcome, error = HANG, exc
    except Exception as exc:  # the point of fuzzing: anything but the documented refusal is a crash
        outcome, error = CRASH, exc
    wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    if outcome in (ACCEPTED, REJECTED) and cpu > HANG_CPU_S:
        outcome, error = HANG, TimeoutError(f"{cpu:.2f} s of CPU for one input (limit {HANG_CPU_S:g} s)")
    return outcome, wall, cpu, error


def check_corpus(target: Target) -> None:
    """Every corpus entry must be accepted: a fuzz run from a broken corpus tests nothing."""
    for inp in target.corpus():
        outcome, _, _, error = run_one(target, inp)
        if outcome != ACCEPTED:
            raise CorpusError(f"fuzz corpus of {target.name}: {inp.how!r} is {outcome}: {error!r}")


def _save(out_dir: Path, target: str, seed: int, index: int, inp: FuzzInput, error: BaseException) -> str:
    sig = _signature(error)
    stem = f"{target}-{zlib.crc32(sig.encode()):08x}-{index}"
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / f"{stem}.bin").write_bytes(inp.data)
    record = {
        "target": target,
        "seed": seed,
        "index": index,
        "meta": dict(inp.meta),
        "how": inp.how,
        "signature": sig,
        "error": f"{type(error).__name__}: {error}"[:2000],
        "traceback": "".join(traceback.format_exception(error))[-8000:],
    }
    (out_dir / f"{stem}.json").write_text(json.dumps(record, indent=2) + "\n", encoding="utf-8")
    (out_dir / f"{stem}.py").write_text(
        f'"""Reproduces {sig} ({target}, seed {seed}, input {index}): python {stem}.py"""\n'
        "from pathlib import Path\n\nfrom app.fuzz import replay\n\n"
        'replay(Path(__file__).with_suffix(".json"))\n',
        encoding="utf-8",
    )
    return str(out_dir / f"{stem}.json")


class _InFlight:
    """The input running now, in a small memory-mapped file of the output folder: if a native crash
    kills the process, the file stays, naming the input (``roomnav fuzz --start INDEX --inputs 1``)."""

    SIZE = 256

    def __init__(self, out_dir: Path | None) -> None:
        self.path: Path | None = None
        self._map: mmap.mmap | None = None
        if out_dir is None:
            return
        out_dir.mkdir(parents=True, exist_ok=True)
        self.path = out_dir / f"inflight-{os.getpid()}.txt"
        with open(self.path, "wb+") as f:
            f.write(b" " * self.SIZE)
            f.flush()
            self._map = mmap.mmap(f.fileno(), self.SIZE)

    def set(self, target: str, seed: int, index: int) -> None:
        if self._map is not None:  # a memory write, no system call: cheap enough for every input
            line = f"{target} {seed} {index}\n".encode()
            self._map[: len(line)] = line
            self._map[len(line) : len(line) + 20] = b" " * 20

    def close(self) -> None:
        if self._map is not None:
            self._map.close()
            self._map = None
        if self.path is not None:
            self.path.unlink(missing_ok=True)


def left_in_flight(out_dir: Path) -> list[tuple[str, int, int]]:
    """(target, seed, index) of inputs that a process died in (its in-flight file is still there)."""
    found = []
    for path in sorted(out_dir.glob("inflight-*.txt")):
        parts = path.read_text(encoding="ascii", errors="replace").split()
        if len(parts) == 3 and parts[1].lstrip("-").isdigit() and parts[2].isdigit():
            found.append((parts[0], int(parts[1]), int(parts[2])))
    return found


def run_range(
    target: Target,
    seed: int,
    start: int,
    stop: int,
    out_dir: Path | None,
    saved: dict[str, int] | None = None,
) -> TargetResult:
    """Inputs ``start``..``stop - 1`` of (target, seed); crashes saved under ``out_dir``."""
    res = TargetResult(target.name)
    saved = {} if saved is None else saved
    inflight = _InFlight(out_dir)
    t0 = time.perf_counter()
    try:
        with _Alarm() as alarm:
            for index in range(start, stop):
                inflight.set(target.name, seed, index)
                inp = target.generate(_input_rng(seed, target.name, index))
                outcome, wall, cpu, error = run_one(target, inp, alarm)
                res.inputs += 1
                if cpu > res.max_cpu_s:
                    res.max_cpu_s, res.slowest_index = cpu, index
                res.max_wall_s = max(res.max_wall_s, wall)
                if outcome == ACCEPTED:
                    res.accepted += 1
                elif outcome == REJECTED:
                    res.rejected += 1
                else:
                    assert error is not None
                    _count_failure(res, target, seed, index, inp, outcome, error, out_dir, saved)
    finally:
        inflight.close()
    res.seconds = time.perf_counter() - t0
    return res


def _count_failure(
    res: TargetResult,
    target: Target,
    seed: int,
    index: int,
    inp: FuzzInput,
    outcome: str,
    error: BaseException,
    out_dir: Path | None,
    saved: dict[str, int],
) -> None:
    if outcome == CRASH:
        res.crashes += 1
    else:
        res.hangs += 1
    sig = _signature(error) if outcome == CRASH else f"hang:{inp.how.split('+')[0]}"
    res.signatures[sig] = res.signatures.get(sig, 0) + 1
    first = inp.how.split("+")[0]
    res.hows[first] = res.hows.get(first, 0) + 1
    record = CrashRecord(sig, index, f"{type(error).__name__}: {error}"[:300], "")
    if out_dir is not None and saved.get(sig, 0) < KEEP_PER_SIGNATURE:
        saved[sig] = saved.get(sig, 0) + 1
        record.saved = _save(out_dir, target.name, seed, index, inp, error)
        record.traceback = "".join(traceback.format_exception(error))[-4000:]
    if len(res.records) < 50:
        res.records.append(record)
    if outcome == HANG:
        target.close()  # the target may be stuck in that input (a server thread): start afresh


# Each worker process keeps its targets between work items (building a map copy takes a second).
_WORKER: dict[str, Any] = {}


def _worker_run(args: tuple[str, int, int, int, str | None, str]) -> TargetResult:
    name, seed, start, stop, out, workroot = args
    targets: dict[str, Target] = _WORKER.setdefault("targets", {})
    if not targets:
        from app.log import setup_logging

        # A spawned worker starts with structlog's default (print to stdout): the control server's
        # line per refused request would flood the terminal.
        setup_logging("error", "json")
    if name not in targets:
        workdir = Path(tempfile.mkdtemp(prefix=f"{name}-", dir=workroot))
        targets[name] = TARGET_TYPES[name](workdir)
    saved: dict[str, int] = _WORKER.setdefault("saved", {})
    return run_range(targets[name], seed, start, stop, Path(out) if out else None, saved)


def _workroot() -> str:
    """tmpfs when there is one: the map loader writes map.json for every input."""
    shm = Path("/dev/shm")
    return tempfile.mkdtemp(
        prefix="roomnav-fuzz-", dir=str(shm) if shm.is_dir() and os.access(shm, os.W_OK) else None
    )


def split_inputs(total: int, targets: Sequence[str]) -> dict[str, int]:
    """``total`` inputs over ``targets`` by SHARES (all of them to a single target)."""
    if len(targets) == 1:
        return {targets[0]: total}
    weights = {t: SHARES[t] for t in targets}
    norm = sum(weights.values())
    counts = {t: int(total * w / norm) for t, w in weights.items()}
    counts[targets[0]] += total - sum(counts.values())
    return counts


def run_fuzz(
    counts: Mapping[str, int],
    *,
    seed: int = 0,
    start: int = 0,
    out_dir: Path | None = None,
    jobs: int = 1,
    progress: Callable[[str], None] | None = None,
) -> dict[str, TargetResult]:
    """Inputs ``start`` .. ``start + count - 1`` of each target; ``jobs`` worker processes (1: here)."""
    workroot = _workroot()
    results = {name: TargetResult(name) for name in counts}
    try:
        if jobs <= 1:
            # Every target is built (its corpus read) and checked before the first input runs: a
            # broken corpus fails in seconds, and files edited during a long run change nothing.
            targets: dict[str, Target] = {}
            try:
                for name in counts:
                    targets[name] = TARGET_TYPES[name](
                        Path(tempfile.mkdtemp(prefix=f"{name}-", dir=workroot))
                    )
                    check_corpus(targets[name])
                saved: dict[str, int] = {}
                for name, n in counts.items():
                    for lo in range(start, start + n, CHUNK * 20):
                        hi = min(start + n, lo + CHUNK * 20)
                        results[name].merge(run_range(targets[name], seed, lo, hi, out_dir, saved))
                        if progress:
                            progress(_progress_line(results[name], n))
            finally:
                for target in targets.values():
                    target.close()
            return results
        for name in counts:  # the corpus is checked once, here, before the workers start
            target = TARGET_TYPES[name](Path(tempfile.mkdtemp(prefix=f"check-{name}-", dir=workroot)))
            try:
                check_corpus(target)
            finally:
                target.close()
        items = [
            (name, seed, lo, min(start + n, lo + CHUNK), str(out_dir) if out_dir else None, workroot)
            for name, n in counts.items()
            for lo in range(start, start + n, CHUNK)
        ]
        # spawn, not fork: a forked copy of a process with threads (a control server) may deadlock.
        # An executor, not a Pool: a worker killed by a native crash breaks it, where a Pool waits forever.
        with ProcessPoolExecutor(jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
            futures = [pool.submit(_worker_run, item) for item in items]
            for fut in as_completed(futures):
                res = fut.result()  # BrokenProcessPool when a worker died: left_in_flight() says where
                results[res.target].merge(res)
                if progress and results[res.target].inputs % (CHUNK * 20) == 0:
                    progress(_progress_line(results[res.target], counts[res.target]))
        for res in results.values():
            res.seconds /= jobs  # the workers ran side by side: the rate per job, times jobs
        return results
    finally:
        shutil.rmtree(workroot, ignore_errors=True)


def _progress_line(res: TargetResult, n: int) -> str:
    return (
        f"{res.target}: {res.inputs}/{n} inputs, {res.crashes} crashes, {res.hangs} hangs, "
        f"{res.rate:.0f}/s, max {res.max_cpu_s * 1e3:.1f} ms CPU"
    )


def replay(record_path: str | os.PathLike[str]) -> str:
    """Run a saved crash input again, in this process, letting its exception through."""
    path = Path(record_path)
    record = json.loads(path.read_text(encoding="utf-8"))
    inp = FuzzInput(path.with_suffix(".bin").read_bytes(), record["meta"], record.get("how", ""))
    workroot = Path(_workroot())
    target: Target | None = None
    try:  # building the target may raise too (a loader bug hit by the corpus): the folder still goes
        target = TARGET_TYPES[record["target"]](workroot / record["target"])
        return target.execute(inp)
    finally:
        if target is not None:
            target.close()
        shutil.rmtree(workroot, ignore_errors=True)


def format_table(results: Mapping[str, TargetResult]) -> str:
    head = (
        "target",
        "inputs",
        "accepted",
        "rejected",
        "crashes",
        "hangs",
        "inputs/s",
        "max ms/input",
        "max CPU ms",
    )
    rows: list[tuple[str, ...]] = [head]
    for r in results.values():
        rows.append(
            (
                r.target,
                str(r.inputs),
                str(r.accepted),
                str(r.rejected),
                str(r.crashes),
                str(r.hangs),
                f"{r.rate:.0f}",
                f"{r.max_wall_s * 1e3:.1f}",
                f"{r.max_cpu_s * 1e3:.1f}",
            )
        )
    total = sum(r.inputs for r in results.values())
    rows.append(
        (
            "total",
            str(total),
            *[
                str(sum(getattr(r, k) for r in results.values()))
                for k in ("accepted", "rejected", "crashes", "hangs")
            ],
            "",
            "",
            "",
        )
    )
    widths = [max(len(row[i]) for row in rows) for i in range(len(head))]
    lines = [
        "  ".join(
            c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(row, widths, strict=True))
        )
        for row in rows
    ]
    return "\n".join(lines)
