"""`roomnav record ...` and `roomnav label ...`: check recordings, set and propose room labels.

``record`` is a parser with actions (``check`` here); modules named in RECORD_ACTION_MODULES add
more (``record drive ...``), each with ``register_action(actions)`` setting ``func``.

Exit codes of ``record check``: 0 complete, 1 cut short (readable up to its last chunk; the
report says so), 2 not a readable recording at all (one line on stderr).
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
from pathlib import Path
from typing import Any

from app.cli import EXIT_FAIL, CliError
from app.labels import (
    Boundary,
    LabelError,
    LabelSpan,
    ProposalConfig,
    format_span,
    format_time,
    parse_span,
    propose_boundaries_scored,
    read_spans,
    spans_from_boundaries,
    write_labels,
)
from app.log import setup_logging
from app.recording import RecordingError, RecordingInfo, RecordingReader

# Modules that add actions to `roomnav record`: each has ``register_action(actions)``.
RECORD_ACTION_MODULES: tuple[str, ...] = ("app.commands.record_sim",)

_DEFAULTS = ProposalConfig()


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    record = sub.add_parser("record", help="mapping-drive recordings (MCAP): check, ...")
    actions = record.add_subparsers(dest="record_action", required=True, metavar="ACTION")
    check = actions.add_parser("check", help="what a recording holds and whether it was cut short")
    check.add_argument("file", type=Path)
    check.add_argument("--json", action="store_true", help="machine-readable output")
    check.add_argument("--quick", action="store_true", help="trust the summary; skip reading every chunk")
    check.set_defaults(func=_cmd_check)
    for name in RECORD_ACTION_MODULES:
        importlib.import_module(name).register_action(actions)

    label = sub.add_parser(
        "label",
        help="show, set or propose the room labels of a recording",
        description="Without options: print the labels. --span sets them (replacing all); --propose "
        "suggests room boundaries from the frames, --write-proposed writes them as spans to rename.",
    )
    label.add_argument("file", type=Path)
    label.add_argument(
        "--span",
        action="append",
        default=[],
        metavar="START-END=ROOM",
        help="a room span, e.g. 00:00-00:41=dock or 12.5-30=aisle (seconds from the start); repeat",
    )
    label.add_argument("--source", default="manual", help="who made the labels (default: manual)")
    label.add_argument("--propose", action="store_true", help="propose room boundaries from the frames")
    label.add_argument(
        "--write-proposed",
        nargs="*",
        default=None,
        metavar="NAME",
        help="with --propose: write the proposed spans, named NAME... or room-1, room-2...",
    )
    label.add_argument("--min-segment", type=float, default=_DEFAULTS.min_segment_s, help="s (propose)")
    label.add_argument("--window", type=float, default=_DEFAULTS.window_s, help="s (propose)")
    label.add_argument("--json", action="store_true", help="machine-readable output")
    label.set_defaults(func=_cmd_label)


# ------------------------------------------------------------------------------------ record check


def _quiet_logs(args: argparse.Namespace) -> None:
    # The commands print their own report on stdout; logs go to stderr, warnings only by default.
    setup_logging("debug" if getattr(args, "verbose", False) else "warning")


def _cmd_check(args: argparse.Namespace) -> int:
    _quiet_logs(args)
    try:
        reader = RecordingReader(args.file)
        info = reader.info()
        verified = None if args.quick else reader.verify()
        spans = read_spans(reader)
    except (RecordingError, LabelError) as exc:
        raise CliError(str(exc)) from exc
    if args.json:
        _out(json.dumps(_check_json(info, spans, verified), indent=2))
    else:
        _out(_check_text(info, spans, verified))
    return EXIT_FAIL if info.truncated else 0


def _status_line(info: RecordingInfo) -> str:
    if not info.truncated:
        return "complete"
    lost = (
        f"the last {info.unreadable_bytes} bytes are unreadable" if info.unreadable_bytes else "no bytes lost"
    )
    return (
        "CUT SHORT: the file ends without its summary (the writer was stopped before closing it); "
        f"everything up to its last complete chunk is readable, {lost}"
    )


def _check_text(info: RecordingInfo, spans: list[LabelSpan], verified: int | None) -> str:
    lines = [
        f"recording: {info.path} ({info.file_bytes / 1e6:.1f} MB, {info.chunks} chunks, {info.library})",
        f"status: {_status_line(info)}",
        f"duration: {info.duration_s:.1f} s"
        + (f" (from {info.start_s:.3f} s to {info.end_s:.3f} s)" if info.start_s is not None else ""),
    ]
    rec = info.metadata.get("roomnav.recording", {})
    if rec:
        lines.append(f"started: {rec.get('wall_clock_start', '?')} (clock: {rec.get('clock', '?')})")
    lines.append(f"{'channel':<28} {'schema':<28} {'messages':>8} {'rate':>9}")
    for ch in info.channels.values():
        rate = f"{ch.count / info.duration_s:.1f} Hz" if info.duration_s > 0 else "-"
        lines.append(f"{ch.topic:<28} {ch.schema_name:<28} {ch.count:>8} {rate:>9}")
    rooms = sorted({s.room for s in spans})
    if spans:
        lines.append(
            f"labels: {len(spans)} spans, {len(rooms)} rooms: " + ", ".join(format_span(s) for s in spans)
        )
    else:
        lines.append("labels: none")
    if verified is not None:
        lines.append(f"read back: {verified} messages, chunk CRCs OK")
    return "\n".join(lines)


def _plural(n: int, word: str) -> str:
    return f"{n} {word}" if n == 1 else f"{n} {word}s"


def _check_json(info: RecordingInfo, spans: list[LabelSpan], verified: int | None) -> dict[str, Any]:
    return {
        "path": str(info.path),
        "file_bytes": info.file_bytes,
        "complete": not info.truncated,
        "truncated": info.truncated,
        "unreadable_bytes": info.unreadable_bytes,
        "chunks": info.chunks,
        "start_s": info.start_s,
        "end_s": info.end_s,
        "duration_s": info.duration_s,
        "channels": {
            ch.topic: {
                "schema": ch.schema_name,
                "encoding": ch.message_encoding,
                "messages": ch.count,
                "rate_hz": ch.count / info.duration_s if info.duration_s > 0 else None,
            }
            for ch in info.channels.values()
        },
        "labels": [{"start_s": s.start_s, "end_s": s.end_s, "room": s.room} for s in spans],
        "metadata": {k: dict(v) for k, v in info.metadata.items()},
        "verified_messages": verified,
    }


# ------------------------------------------------------------------------------------------ label


def _cmd_label(args: argparse.Namespace) -> int:
    _quiet_logs(args)
    if args.span and (args.propose or args.write_proposed is not None):
        raise CliError("label: give --span (set spans) or --propose (suggest them), not both")
    if args.write_proposed is not None and not args.propose:
        raise CliError("label: --write-proposed needs --propose")
    try:
        if args.span:
            return _set_spans(args)
        if args.propose:
            return _propose(args)
        return _show(args)
    except (RecordingError, LabelError) as exc:
        raise CliError(str(exc)) from exc


def _set_spans(args: argparse.Namespace) -> int:
    spans = [parse_span(text) for text in args.span]
    written = write_labels(args.file, spans, source=args.source)
    _out(_spans_text(args.file, written, "written", args.json))
    return 0


def _show(args: argparse.Namespace) -> int:
    _out(_spans_text(args.file, read_spans(args.file), "labels", args.json))
    return 0


def _propose(args: argparse.Namespace) -> int:
    cfg = ProposalConfig(window_s=args.window, min_segment_s=args.min_segment)
    reader = RecordingReader(args.file)
    boundaries = propose_boundaries_scored(reader, cfg)
    duration = reader.info().duration_s
    spans = spans_from_boundaries([b.t_s for b in boundaries], duration, args.write_proposed or ())
    if args.write_proposed is not None:
        spans = write_labels(args.file, spans, source="proposed")
    if args.json:
        _out(
            json.dumps(
                {"boundaries": [_boundary_json(b) for b in boundaries], **_spans_json(spans)}, indent=2
            )
        )
        return 0
    lines = [f"{args.file}: {len(boundaries)} proposed boundaries in {format_time(duration)}"]
    for i, b in enumerate(boundaries, 1):
        lines.append(
            f"  {i:>2}  {format_time(b.t_s):>8}  ({b.t_s:.1f} s)  confidence {b.confidence:.2f} ({_level(b)})"
        )
    verb = "written" if args.write_proposed is not None else "would write"
    lines.append(f"spans ({verb}): " + (" ".join(format_span(s) for s in spans) or "none"))
    if args.write_proposed is None:
        lines.append("write them with --write-proposed [NAME ...], or set corrected ones with --span")
    else:
        lines.append("rename or move them with: roomnav label FILE --span START-END=ROOM ...")
    _out("\n".join(lines))
    return 0


def _level(b: Boundary) -> str:
    return "high" if b.confidence >= 0.4 else "medium" if b.confidence >= 0.2 else "low"


def _boundary_json(b: Boundary) -> dict[str, Any]:
    return {"t_s": b.t_s, "time": format_time(b.t_s), "score": b.score, "confidence": b.confidence}


def _spans_json(spans: list[LabelSpan]) -> dict[str, Any]:
    return {
        "spans": [
            {"start_s": s.start_s, "end_s": s.end_s, "room": s.room, "text": format_span(s)} for s in spans
        ]
    }


def _spans_text(path: Path, spans: list[LabelSpan], what: str, as_json: bool) -> str:
    if as_json:
        return json.dumps(_spans_json(spans), indent=2)
    if not spans:
        return f"{path}: no labels"
    return f"{path}: {what}: " + " ".join(format_span(s) for s in spans)


def _out(text: str) -> None:
    sys.stdout.write(text + "\n")
