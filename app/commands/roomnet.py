"""`roomnav train`, `roomnav export`, `roomnav eval rooms`: RoomNet from recordings to the robot.

``train`` and ``export`` need the training extra (torch, onnx: ``pip install roomnav[train]``) and
import ``models`` only when run. ``eval rooms`` runs the exported ONNX files through the robot's
own runtime (app.perception, onnxruntime only) over labelled recordings, so it works on the robot.

Modules named in EVAL_ACTION_MODULES add more ``roomnav eval ...`` actions, each with
``register_action(actions)`` setting ``func``.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from app.cli import EXIT_FAIL, CliError
from app.log import setup_logging
from app.perception import (
    PRECISIONS,
    TRANSIT,
    Perception,
    PerceptionError,
    classification_metrics,
    frame_labels,
    render_confusion_png,
    scene_variant,
)
from app.recording import METADATA_RECORDING, RecordingError, RecordingReader

EVAL_ACTION_MODULES: tuple[str, ...] = ("models.ablation", "app.eval_missions")  # torch only when run


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    t = sub.add_parser(
        "train",
        help="train RoomNet on labelled recordings of a map",
        description="Two stages: the backbone end to end on single frames (small backbone, or VGG-16 "
        "with --finetune), then the heads on cached features: single-frame, LSTM only, attention only "
        "and full RoomNet, each keeping its best epoch on held-out recordings. Writes checkpoint.npz, "
        "train.json and report.md/json + confusion.png into --out (default MAP/roomnet/train).",
    )
    t.add_argument("map", type=Path, help="map directory (its map.json lists the rooms, in class order)")
    t.add_argument("recordings", type=Path, nargs="+", help="labelled recordings (.mcap)")
    t.add_argument("--out", type=Path, default=None, help="run folder (default MAP/roomnet/train)")
    t.add_argument("--val", type=Path, action="append", default=[], metavar="REC", help="held-out recording")
    t.add_argument("--val-fraction", type=float, default=None, help="share held out when no --val (0.2)")
    t.add_argument("--backbone", choices=["small", "vgg16"], default="small")
    t.add_argument(
        "--backbone-weights",
        type=Path,
        default=None,
        help="vgg16: torchvision state dict (vgg16-397923af.pth)",
    )
    t.add_argument("--finetune", action="store_true", help="vgg16: train the backbone too (paper: frozen)")
    t.add_argument(
        "--backbone-from",
        type=Path,
        default=None,
        metavar="RUN",
        help="reuse the trained backbone of this run folder (skips stage 1; heads only)",
    )
    t.add_argument("--input-size", type=_size, default=None, metavar="HxW", help="e.g. 120x160 or 224x224")
    t.add_argument("--epochs", type=int, default=None, help="backbone epochs (12)")
    t.add_argument("--head-epochs", type=int, default=None, help="head epochs (15)")
    t.add_argument("--batch-size", type=int, default=None)
    t.add_argument("--feature-copies", type=int, default=None, help="augmented feature copies per frame (2)")
    t.add_argument("--n1", type=int, default=None, help="short-term queue length (8)")
    t.add_argument("--t1", type=float, default=None, help="s between short-term samples (0.25)")
    t.add_argument("--n2", type=int, default=None, help="long-term bank length (8)")
    t.add_argument("--t2", type=float, default=None, help="s between long-term samples (2.0)")
    t.add_argument("--transit-window", type=float, default=None, help="+-s around a room change (0.5)")
    t.add_argument("--frame-interval", type=float, default=None, help="s between kept frames (0.1)")
    t.add_argument("--seed", type=int, default=None)
    t.add_argument("--threads", type=int, default=None, help="torch threads (2)")
    t.set_defaults(func=_cmd_train)

    e = sub.add_parser(
        "export",
        help="export a trained RoomNet into MAP/roomnet/ (ONNX + meta.json, int8 if it pays)",
    )
    e.add_argument("map", type=Path)
    e.add_argument("--run", type=Path, default=None, help="training run folder (default MAP/roomnet/train)")
    e.add_argument(
        "--recordings", type=Path, nargs="+", default=[], help="calibration + int8 accuracy frames"
    )
    e.add_argument("--no-quantize", action="store_true", help="fp32 only")
    e.add_argument("--calibration-frames", type=int, default=64)
    e.add_argument("--threads", type=int, default=2, help="onnxruntime threads for the speed check")
    e.set_defaults(func=_cmd_export)

    ev = sub.add_parser("eval", help="evaluate on labelled recordings")
    actions = ev.add_subparsers(dest="eval_action", required=True, metavar="ACTION")
    r = actions.add_parser(
        "rooms",
        help="RoomNet's per-frame room accuracy through the robot's runtime (onnxruntime)",
        description="Runs every frame of each recording through Perception.step (memories, head, "
        "graph constraint), from a fresh start per recording, and scores the head's class and the "
        "belief's room against the labels.",
    )
    r.add_argument("map", type=Path)
    r.add_argument("recordings", type=Path, nargs="+")
    r.add_argument("--precision", choices=list(PRECISIONS), default="fp32")
    r.add_argument("--threads", type=int, default=2)
    r.add_argument("--out", type=Path, default=None, help="write eval.json and confusion.png here")
    r.add_argument("--json", action="store_true", help="machine-readable output")
    r.add_argument(
        "--min-accuracy", type=float, default=None, metavar="PCT", help="exit 1 if the head is below this"
    )
    r.set_defaults(func=_cmd_eval_rooms)
    for name in EVAL_ACTION_MODULES:
        importlib.import_module(name).register_action(actions)


def _size(text: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected HxW, e.g. 120x160, got {text!r}") from None
    if h < 16 or w < 16:
        raise argparse.ArgumentTypeError(f"input size {text} is too small (16x16 at least)")
    return h, w


def _out(text: str) -> None:
    sys.stdout.write(text + "\n")


def _logs(args: argparse.Namespace, level: str = "info") -> None:
    setup_logging("debug" if getattr(args, "verbose", False) else level)


def _training_modules() -> tuple[Any, Any]:
    try:
        train = importlib.import_module("models.train")
        export = importlib.import_module("models.export")
    except ModuleNotFoundError as exc:
        raise CliError(f"{exc.name} is not installed: training needs `pip install roomnav[train]`") from None
    return train, export


# ------------------------------------------------------------------------------------- train


def _cmd_train(args: argparse.Namespace) -> int:
    _logs(args)
    train, _ = _training_modules()
    from app.perception import MemoryTiming
    from models.backbones import BackboneError
    from models.dataset import DatasetError

    base = train.TrainConfig()
    try:
        timing = MemoryTiming(
            n1=args.n1 if args.n1 is not None else base.timing.n1,
            t1=args.t1 if args.t1 is not None else base.timing.t1,
            n2=args.n2 if args.n2 is not None else base.timing.n2,
            t2=args.t2 if args.t2 is not None else base.timing.t2,
        )
    except ValueError as exc:
        raise CliError(f"train: {exc}") from None
    if args.backbone_weights is not None and args.backbone != "vgg16":
        raise CliError("train: --backbone-weights is for --backbone vgg16")
    cfg = train.with_overrides(
        base,
        backbone=args.backbone,
        backbone_weights=str(args.backbone_weights) if args.backbone_weights else None,
        finetune=args.finetune or None,
        backbone_from=str(args.backbone_from) if args.backbone_from else None,
        input_size=args.input_size,
        timing=timing,
        backbone_epochs=args.epochs,
        head_epochs=args.head_epochs,
        batch_size=args.batch_size,
        feature_copies=args.feature_copies,
        transit_window_s=args.transit_window,
        frame_interval_s=args.frame_interval,
        val_fraction=args.val_fraction,
        seed=args.seed,
        threads=args.threads,
    )
    try:
        result = train.train(args.map, args.recordings, cfg, out_dir=args.out, val_recordings=args.val)
    except (train.TrainError, DatasetError, BackboneError, PerceptionError) as exc:
        raise CliError(str(exc)) from exc
    _out(_models_table(result.report["models"]))
    _out(f"report: {result.out_dir / 'report.md'}")
    _out(f"next: roomnav export {args.map}" + (f" --run {result.out_dir}" if args.out else ""))
    return 0


def _models_table(models: dict[str, Any]) -> str:
    variants = sorted({v for m in models.values() for v in m.get("accuracy_by_variant", {})})
    head = f"{'model':<12} {'accuracy':>9} {'macro-F1':>9}" + "".join(f" {v[:12]:>12}" for v in variants)
    lines = [head]
    for name, m in models.items():
        per = m.get("accuracy_by_variant", {})
        cells = "".join(f" {100 * per[v]:11.1f}%" if v in per else f" {'-':>12}" for v in variants)
        lines.append(f"{name:<12} {100 * m['accuracy']:8.1f}% {m['macro_f1']:9.3f}{cells}")
    return "\n".join(lines)


# ------------------------------------------------------------------------------------ export


def _cmd_export(args: argparse.Namespace) -> int:
    _logs(args)
    train, export = _training_modules()
    from models.dataset import DatasetError

    try:
        result = export.export(
            args.map,
            args.run,
            recordings=args.recordings,
            quantize=not args.no_quantize,
            calibration_frames=args.calibration_frames,
            threads=args.threads,
        )
    except (export.ExportError, train.TrainError, DatasetError, PerceptionError) as exc:
        raise CliError(str(exc)) from exc
    q = result.meta["quantization"]
    _out(f"exported: {result.roomnet_dir} ({', '.join(sorted(result.meta['hashes']))})")
    _out(f"int8 backbone: {'kept' if q.get('kept') else 'not kept'}: {q.get('reason', '')}")
    return 0


# -------------------------------------------------------------------------------- eval rooms


def evaluate_recordings(perception: Perception, paths: Sequence[Path]) -> dict[str, Any]:
    """Every frame of each recording through ``perception.step`` (reset per recording)."""
    classes = list(perception.classes)
    transit = classes.index(TRANSIT)
    y_true: list[np.ndarray] = []
    y_head: list[np.ndarray] = []
    y_room: list[np.ndarray] = []
    groups: list[str] = []
    step_ms: list[float] = []
    per_recording = []
    for path in paths:
        try:
            reader = RecordingReader(path)
            variant = scene_variant(reader.info().metadata.get(METADATA_RECORDING, {}))
            labels = [(label.timestamp, label.room) for label in reader.labels()]
            perception.reset()
            ts, head, room = [], [], []
            for frame in reader.frames(with_depth=False):
                est = perception.step(frame)
                ts.append(frame.timestamp)
                head.append(int(np.argmax(est.probs)))
                room.append(est.room)
                step_ms.append(est.timings["total"])
        except RecordingError as exc:
            raise CliError(str(exc)) from exc
        try:
            y = frame_labels(ts, labels, classes, perception.meta.transit_window_s)
        except ValueError as exc:
            raise CliError(f"{path}: {exc}") from None
        keep = y >= 0
        y_true.append(y[keep])
        y_head.append(np.asarray(head)[keep])
        y_room.append(np.asarray(room)[keep])
        groups += [variant] * int(keep.sum())
        acc = float((y[keep] == np.asarray(head)[keep]).mean()) if keep.any() else None
        per_recording.append({"path": str(path), "variant": variant, "frames": len(ts), "accuracy": acc})
    t, h, r = (np.concatenate(a) if a else np.zeros(0, np.int64) for a in (y_true, y_head, y_room))
    rooms_only = t != transit
    out: dict[str, Any] = {
        "classes": classes,
        "precision": perception.model.precision,
        "head": classification_metrics(t, h, classes, groups),
        "belief": classification_metrics(
            t[rooms_only], r[rooms_only], classes, [g for g, k in zip(groups, rooms_only, strict=True) if k]
        ),
        "recordings": per_recording,
        "step_ms": {
            "median": float(np.median(step_ms)) if step_ms else None,
            "p95": float(np.percentile(step_ms, 95)) if step_ms else None,
        },
    }
    out["belief"]["note"] = "belief argmax after the graph constraint, room frames only"
    return out


def _cmd_eval_rooms(args: argparse.Namespace) -> int:
    _logs(args, "warning")
    t0 = time.perf_counter()
    try:
        perception = Perception.load(args.map, threads=args.threads, precision=args.precision)
    except PerceptionError as exc:
        raise CliError(str(exc)) from exc
    try:
        result = evaluate_recordings(perception, args.recordings)
    except PerceptionError as exc:  # e.g. a recording whose frame times go backwards
        raise CliError(str(exc)) from exc
    result["seconds"] = round(time.perf_counter() - t0, 2)
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "eval.json").write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")
        render_confusion_png(result["head"]["confusion"], result["classes"], args.out / "confusion.png")
    if args.json:
        _out(json.dumps(result, indent=2))
    else:
        _out(_eval_text(result))
    if args.min_accuracy is not None and 100.0 * result["head"]["accuracy"] < args.min_accuracy:
        return EXIT_FAIL
    return 0


def _eval_text(result: dict[str, Any]) -> str:
    head, belief = result["head"], result["belief"]
    lines = [
        f"RoomNet ({result['precision']}) on {len(result['recordings'])} recording(s), "
        f"{head['frames']} labelled frames",
        f"head:   accuracy {100 * head['accuracy']:.1f} %  macro-F1 {head['macro_f1']:.3f}",
        f"belief: accuracy {100 * belief['accuracy']:.1f} %  (room frames only, after the graph constraint)",
    ]
    for variant, acc in head.get("accuracy_by_variant", {}).items():
        lines.append(f"  variant {variant}: {100 * acc:.1f} %")
    for rec in result["recordings"]:
        acc = "-" if rec["accuracy"] is None else f"{100 * rec['accuracy']:.1f} %"
        lines.append(f"  {rec['path']}: {rec['frames']} frames, {acc}")
    step = result["step_ms"]
    if step["median"] is not None:
        lines.append(f"perception step: median {step['median']:.2f} ms, p95 {step['p95']:.2f} ms")
    return "\n".join(lines)
