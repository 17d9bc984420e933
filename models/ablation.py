"""`roomnav eval ablations MAP RECORDINGS...`: every trained head of a run on other recordings.

`roomnav train`'s report scores the ablations (single-frame, LSTM only, attention only, full
RoomNet, RoomNet + graph) on its held-out recordings, which also chose each model's best epoch.
This scores the same checkpoint on recordings that took no part in training or selection, the
same way (clean features from the trained backbone in torch, one window per labelled frame with
the run's timing, each recording from a fresh start; the graph row runs the runtime's belief over
room frames). `roomnav eval rooms` scores the exported full model through onnxruntime instead.

Needs the training extra (torch); imported only when the command runs.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from app.cli import CliError

MODEL_NAMES = {
    "single": "single-frame (backbone + linear)",
    "lstm": "LSTM only (short queue)",
    "attention": "attention only (long bank)",
    "full": "RoomNet (LSTM + attention)",
    "full+graph": "RoomNet + graph constraint (room frames)",
}


def evaluate_run(
    map_dir: str | Path,
    recordings: Sequence[str | Path],
    run_dir: str | Path | None = None,
    threads: int = 2,
) -> dict[str, Any]:
    """Metrics of every head of the run (default MAP/roomnet/train) on ``recordings``, overall and
    per scene variant, plus the per-recording accuracy of each model."""
    import numpy as np
    import torch

    from app.perception import PerceptionError, classification_metrics, read_map_graph
    from models.dataset import load_classes, load_drives, sample_windows
    from models.train import backbone_features, belief_predictions, head_probs, load_checkpoint

    t0 = time.perf_counter()
    map_dir = Path(map_dir)
    run = Path(run_dir) if run_dir is not None else map_dir / "roomnet" / "train"
    torch.set_num_threads(threads)
    ckpt = load_checkpoint(run)
    classes = load_classes(map_dir)
    if tuple(classes) != ckpt.classes:
        raise CliError(f"{map_dir}: rooms {classes} differ from the classes of {run}: {list(ckpt.classes)}")
    cfg = ckpt.config
    drives = load_drives(list(recordings), classes, cfg.data())
    feats = backbone_features(ckpt.backbone, drives, 0, np.random.default_rng(0), cfg.augment)
    windows = sample_windows(drives, cfg.timing)
    variants = [drives[k].variant for k in windows.drive]
    try:
        graph = read_map_graph(map_dir)
    except PerceptionError:
        graph = None
    models: dict[str, Any] = {}
    per_recording: dict[str, dict[str, float]] = {d.name: {} for d in drives}

    def score(name: str, truth: Any, pred: Any, rows: Any) -> None:
        groups = [variants[i] for i in np.flatnonzero(rows)]
        models[name] = classification_metrics(truth, pred, classes, groups)
        drive = windows.drive[rows]
        for k, d in enumerate(drives):
            sel = drive == k
            if sel.any():
                per_recording[d.name][name] = float((truth[sel] == pred[sel]).mean())

    everything = np.ones(len(windows), dtype=bool)
    for mode, head in ckpt.heads.items():
        probs = head_probs(head, feats, windows)
        score(mode, windows.labels, probs.argmax(1), everything)
        if mode == "full" and graph is not None and graph.has_edges:
            rooms = windows.labels < len(classes) - 1
            pred = belief_predictions(probs, windows, graph.adjacency)
            score("full+graph", windows.labels[rooms], pred[rooms], rooms)
    return {
        "map": str(map_dir),
        "run": str(run),
        "classes": classes,
        "recordings": [{"path": str(d.path), "name": d.name, "variant": d.variant} for d in drives],
        "models": models,
        "per_recording": per_recording,
        "seconds": round(time.perf_counter() - t0, 1),
    }


def ablation_text(result: dict[str, Any]) -> str:
    models = result["models"]
    variants = sorted({v for m in models.values() for v in m.get("accuracy_by_variant", {})})
    if "base" in variants:
        variants = ["base", *(v for v in variants if v != "base")]
    head = f"{'model':<42} {'all':>7} {'F1':>6}" + "".join(f" {v:>10}" for v in variants)
    lines = [f"ablations of {result['run']} on {len(result['recordings'])} recording(s)", head]
    for name, m in models.items():
        by = m.get("accuracy_by_variant", {})
        cells = "".join(f" {100 * by[v]:9.1f}%" if v in by else f" {'-':>10}" for v in variants)
        label = MODEL_NAMES.get(name, name)
        lines.append(f"{label:<42} {100 * m['accuracy']:6.1f}% {m['macro_f1']:6.3f}{cells}")
    return "\n".join(lines)


def register_action(actions: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = actions.add_parser(
        "ablations",
        help="every head of a training run (single, LSTM, attention, full, +graph) on recordings (torch)",
        description="Scores each model of the training run's checkpoint on labelled recordings, per "
        "scene variant: the report's ablations on recordings that took no part in training or epoch "
        "selection. Needs the training extra (torch).",
    )
    p.add_argument("map", type=Path)
    p.add_argument("recordings", type=Path, nargs="+")
    p.add_argument("--run", type=Path, default=None, help="training run folder (default MAP/roomnet/train)")
    p.add_argument("--threads", type=int, default=2, help="torch threads")
    p.add_argument("--out", type=Path, default=None, help="write ablations.json here")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(func=_cmd_ablations)


def _cmd_ablations(args: argparse.Namespace) -> int:
    from app.log import setup_logging

    setup_logging("warning")
    try:
        from models.dataset import DatasetError
        from models.train import TrainError
    except ModuleNotFoundError as exc:
        raise CliError(f"{exc.name} is not installed: ablations need `pip install roomnav[train]`") from None
    try:
        result = evaluate_run(args.map, args.recordings, args.run, args.threads)
    except (TrainError, DatasetError) as exc:
        raise CliError(str(exc)) from exc
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "ablations.json").write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")
    sys.stdout.write((json.dumps(result, indent=2) if args.json else ablation_text(result)) + "\n")
    return 0
