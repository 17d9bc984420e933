"""`roomnav fuzz`: random and mutated inputs against the parsers and loaders (app.fuzz).

Prints per target: inputs, accepted, rejected (the documented refusal), crashes, hangs, inputs/s
and the longest time one input took; exit 1 on any crash or hang. Reproducers of crashes go to
``--out``; docs/reliability.md has the targets, the mutators and the measured numbers.
"""

from __future__ import annotations

import argparse
import contextlib
import faulthandler
import json
import os
import sys
import time
from collections.abc import Iterator
from datetime import UTC, datetime
from pathlib import Path

EXIT_FAIL = 1


@contextlib.contextmanager
def _native_stderr_to(log: Path) -> Iterator[int]:
    """File descriptor 2 into ``log`` (libpng and libjpeg print a line per corrupt picture, and a
    fatal signal's traceback lands there too); yields a descriptor of the terminal's stderr."""
    sys.stderr.flush()
    terminal = os.dup(2)
    with open(log, "ab") as f:
        os.dup2(f.fileno(), 2)
        ours = not faulthandler.is_enabled()  # one already set up (pytest, PYTHONFAULTHANDLER) stays
        if ours:
            faulthandler.enable(file=f)
        try:
            yield terminal
        finally:
            sys.stderr.flush()
            if ours:
                faulthandler.disable()
            os.dup2(terminal, 2)
            os.close(terminal)


def _cmd_fuzz(args: argparse.Namespace) -> int:
    from app.cli import CliError
    from app.fuzz import TARGETS, CorpusError, format_table, left_in_flight, run_fuzz, split_inputs
    from app.log import setup_logging

    # The control server logs every refused request at info: millions of lines would drown the table.
    setup_logging("error", "auto")
    targets = list(TARGETS) if args.target == "all" else [args.target]
    counts = split_inputs(args.inputs, targets)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for name, seed, index in left_in_flight(out):
        sys.stderr.write(
            f"roomnav fuzz: an earlier run died in {name} input {index} (seed {seed}): "
            f"roomnav fuzz --target {name} --seed {seed} --start {index} --inputs 1\n"
        )
    sys.stderr.write(
        f"roomnav fuzz: seed {args.seed}, jobs {args.jobs}, inputs from {args.start}: "
        + ", ".join(f"{t} {n}" for t, n in counts.items())
        + f"; crashes to {out}, native library messages to {out / 'native-stderr.log'}\n"
    )
    t0 = time.perf_counter()
    with _native_stderr_to(out / "native-stderr.log") as terminal:

        def progress(line: str) -> None:
            os.write(terminal, f"  {line}\n".encode())

        try:
            results = run_fuzz(
                counts, seed=args.seed, start=args.start, out_dir=out, jobs=args.jobs, progress=progress
            )
        except CorpusError as exc:
            raise CliError(str(exc)) from None
    wall = time.perf_counter() - t0
    sys.stdout.write(format_table(results) + "\n")
    sys.stdout.write(f"wall time {wall:.1f} s\n")
    failed = False
    for res in results.values():
        for sig, n in sorted(res.signatures.items(), key=lambda kv: -kv[1]):
            failed = True
            sys.stdout.write(f"  {res.target}: {n} x {sig}\n")
        for rec in res.records[:3]:
            sys.stdout.write(
                f"    input {rec.index}: {rec.error}" + (f" -> {rec.saved}" if rec.saved else "") + "\n"
            )
    out.mkdir(parents=True, exist_ok=True)
    summary = {
        "date": datetime.now(UTC).isoformat(timespec="seconds"),
        "seed": args.seed,
        "start": args.start,
        "jobs": args.jobs,
        "wall_s": round(wall, 1),
        "targets": [r.summary() for r in results.values()],
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
    return EXIT_FAIL if failed else 0


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("fuzz", help="fuzz the S300 parser, control protocol, map and config loaders")
    p.add_argument("--target", choices=["s300", "control", "map", "config", "all"], default="all")
    p.add_argument(
        "--inputs",
        type=int,
        default=10000,
        help="inputs in all (with --target all: split by app.fuzz.SHARES)",
    )
    p.add_argument("--seed", type=int, default=0, help="the run is a function of the seed (and nothing else)")
    p.add_argument("--start", type=int, default=0, help="index of the first input (to rerun one input)")
    p.add_argument("--out", default="out/fuzz", help="folder for crash reproducers and summary.json")
    p.add_argument("--jobs", type=int, default=1, help="worker processes (1: all in this process)")
    p.set_defaults(func=_cmd_fuzz)
