"""The training report: report.json (everything), report.md (for people), confusion PNGs.

Per model of the run (single-frame, LSTM only, attention only, full RoomNet, and full RoomNet
after the graph constraint when the map has edges): per-frame accuracy and macro-F1 on the
held-out recordings, accuracy per scene variant, the confusion matrix.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Final

from app.perception import render_confusion_png

REPORT_JSON: Final = "report.json"
REPORT_MD: Final = "report.md"
_TITLES: Final = {
    "single": "single-frame (backbone + linear)",
    "lstm": "LSTM only (short queue)",
    "attention": "attention only (long bank)",
    "full": "RoomNet (LSTM + attention)",
    "full+graph": "RoomNet + graph constraint",
}


def write_report(out_dir: str | Path, report: Mapping[str, Any]) -> Path:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / REPORT_JSON).write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    classes = list(report["classes"])
    models: Mapping[str, Any] = report["models"]
    pngs = {}
    for name in ("full", "single"):
        if name in models:
            png = out / ("confusion.png" if name == "full" else f"confusion_{name}.png")
            render_confusion_png(
                models[name]["confusion"], classes, png, f"{_TITLES[name]}: truth x prediction"
            )
            pngs[name] = png.name
    (out / REPORT_MD).write_text(render_markdown(report, pngs), encoding="utf-8")
    return out / REPORT_MD


def render_markdown(report: Mapping[str, Any], pngs: Mapping[str, str]) -> str:
    models: Mapping[str, Any] = report["models"]
    variants = sorted({v for m in models.values() for v in m.get("accuracy_by_variant", {})})
    bb = report["backbone"]
    t = report["timing"]
    lines = [
        "# RoomNet training report",
        "",
        f"Backbone `{bb['name']}` at {bb['input_size'][0]}x{bb['input_size'][1]} (H x W), "
        f"feature {bb['feature_dim']}, {bb['parameters']:,} parameters, "
        f"{_backbone_origin(bb)}.",
        f"Memories: n1 = {t['n1']} every t1 = {t['t1']} s (LSTM), n2 = {t['n2']} every t2 = {t['t2']} s "
        f"(attention); transit = +-{report['transit_window_s']} s around a room change.",
        f"Held-out: {', '.join(report['data']['val']['recordings'])} "
        f"({report['data']['val']['labelled']} labelled frames); trained on "
        f"{', '.join(report['data']['train']['recordings'])}. Run took {report['seconds']} s.",
        "",
        "| model | accuracy | macro-F1 | " + " | ".join(f"acc. {v}" for v in variants) + " |",
        "|---|---|---|" + "---|" * len(variants),
    ]
    for name, m in models.items():
        per = m.get("accuracy_by_variant", {})
        cells = " | ".join(f"{100 * per[v]:.1f} %" if v in per else "-" for v in variants)
        lines.append(
            f"| {_TITLES.get(name, name)} | {100 * m['accuracy']:.1f} % | {m['macro_f1']:.3f} | {cells} |"
        )
    if "full+graph" in models:
        lines += ["", "The graph-constrained row scores room frames only (the belief has no transit state)."]
    lines += ["", "Frames per class (train / held-out):", ""]
    train_c, val_c = report["data"]["train"]["frames_per_class"], report["data"]["val"]["frames_per_class"]
    lines += [f"- {c}: {train_c[c]} / {val_c[c]}" for c in report["classes"]]
    for name, png in pngs.items():
        lines += ["", f"![{_TITLES[name]}]({png})"]
    return "\n".join(lines) + "\n"


def _backbone_origin(bb: dict[str, Any]) -> str:
    stage1 = bb.get("stage1") or {}
    if "from" in stage1:
        return f"trained in {stage1['from']} (reused, frozen here)"
    return "trained here" if bb["trained"] else "frozen"
