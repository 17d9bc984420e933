"""`roomnav diag all`: the map and its RoomNet, as the service would load them (onnxruntime only).

model loads (both ONNX graphs, their sha256 against meta.json, their input/output shapes against
meta.json), input size, parity (torch cannot run on the robot: the export-time torch-vs-ONNX
difference from meta.json, and the files are the exported ones), inference time (backbone + head,
median of a few runs on one thread, as the control loop runs it); map valid (map.json, images,
graph) and its rooms equal to the model's classes.
"""

from __future__ import annotations

import statistics
import time
from pathlib import Path

import numpy as np

from app.config import Config
from app.diag import Check, Verdict, judge

DEVICE = "model"
INFERENCE_PASS_MS = 50.0  # half the 100 ms control period
INFERENCE_WARN_MS = 90.0
PARITY_LIMIT = 1e-3  # max |torch - ONNX| of the backbone features at export
RUNS = 10


def map_dir_for(cfg: Config, simulate: bool) -> tuple[Path, str]:
    """The configured map; with --simulate the shipped demo map when none is installed here."""
    from app.demo import demo_map_dir
    from app.service import resolve_map_dir

    configured = resolve_map_dir(cfg.service.map_dir)
    if simulate and not (configured / "map.json").is_file():
        return demo_map_dir(), f"the shipped demo map ({cfg.service.map_dir} is not installed here)"
    return configured, "service.map_dir"


def run(cfg: Config, *, simulate: bool) -> list[Check]:
    from app.perception import Perception, PerceptionError
    from app.topomap import MapError, load_map

    map_dir, which = map_dir_for(cfg, simulate)
    checks: list[Check] = []
    try:
        topomap = load_map(map_dir)
        g = topomap.graph
        checks.append(
            Check(
                "map",
                "valid",
                Verdict.PASS,
                f"{len(topomap.rooms)} rooms, {len(g.images)} images",
                detail=f"{map_dir} ({which})",
            )
        )
    except (MapError, OSError) as exc:
        checks.append(Check("map", "valid", Verdict.FAIL, "invalid", detail=str(exc)))
        topomap = None
    t0 = time.perf_counter()
    try:
        perception = Perception.load(map_dir, threads=1)
    except (PerceptionError, MapError, OSError) as exc:
        # Perception also refuses a model whose classes are not the map's rooms: say which check failed.
        name = "classes match" if "differ from the model's classes" in str(exc) else "loads"
        checks.append(Check(DEVICE, name, Verdict.FAIL, "failed", detail=str(exc)))
        return checks
    load_ms = (time.perf_counter() - t0) * 1e3
    meta = perception.meta
    checks.append(
        Check(
            DEVICE,
            "loads",
            Verdict.PASS,
            f"{load_ms:.0f} ms",
            detail=f"{meta.backbone} backbone; sha256 and tensor shapes match meta.json",
        )
    )
    h, w = meta.input_size
    checks.append(
        Check(DEVICE, "input size", Verdict.PASS, f"{w}x{h}", "meta.json input_size = the ONNX input")
    )
    parity = meta.raw.get("parity", {})
    worst = parity.get("backbone_max_abs")
    if isinstance(worst, int | float):
        checks.append(
            Check(
                DEVICE,
                "parity",
                judge(worst <= PARITY_LIMIT),
                f"{worst:.1e}",
                f"<= {PARITY_LIMIT:g}",
                "max |torch - ONNX| at export (torch is not on the robot); files are the exported ones",
            )
        )
    else:
        checks.append(
            Check(DEVICE, "parity", Verdict.WARN, "unknown", detail="meta.json has no parity record")
        )
    rng = np.random.default_rng(0)
    image = rng.integers(0, 255, (240, 320, 3), dtype=np.uint8)
    times = []
    for _ in range(RUNS):
        t = time.perf_counter()
        perception.classify_image(image)
        times.append((time.perf_counter() - t) * 1e3)
    median = statistics.median(times[1:])  # the first run allocates
    verdict = Verdict.PASS if median <= INFERENCE_PASS_MS else judge(False, warn=median <= INFERENCE_WARN_MS)
    checks.append(
        Check(
            DEVICE,
            "inference time",
            verdict,
            f"{median:.1f} ms",
            f"<= {INFERENCE_PASS_MS:g} ms",
            f"backbone + head, 1 thread, median of {RUNS - 1}",
        )
    )
    if topomap is not None:
        ok = tuple(meta.rooms) == tuple(topomap.rooms)
        checks.append(
            Check(
                "map",
                "classes match",
                judge(ok),
                ", ".join(meta.rooms),
                ", ".join(topomap.rooms),
                "RoomNet classes = map rooms, in order",
            )
        )
    return checks
