"""`roomnav bench perception`: per-frame cost of RoomNet in onnxruntime, 2 threads, batch 1.

Rows, all measured in this one process: the default backbone (small, at its default input size)
in fp32 and int8; the head; the whole perception step (resize + normalise + backbone + memory
windows + head + graph constraint + C_t) on a 640x480 frame; and the paper's configuration,
VGG-16 at 224x224 fp32, as the baseline, with the ratios baseline / default.

The models come from ``python -m models.export bench-set`` run in a child process (randomly
initialised weights: the time of a graph does not depend on its weights; this process never
imports torch). ``ROOMNAV_BENCH_MAP=MAP`` benchmarks that map's trained roomnet/ as the default
instead (its int8 row only if its export kept int8).
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Final

import numpy as np

from app.bench import BenchRow, render, row_ms, time_calls
from app.cli import CliError
from app.config import Config
from app.perception import Perception, PerceptionError
from hal.types import Frame, Intrinsics

THREADS: Final = 2  # the robot's Celeron has two cores
FRAME_SIZE: Final = (640, 480)  # the D435i colour stream (width, height)
BENCH_MAP_ENV: Final = "ROOMNAV_BENCH_MAP"


def _bench_set(folder: Path) -> dict[str, Path]:
    cmd = [sys.executable, "-m", "models.export", "bench-set", str(folder)]
    try:
        # From the folder holding the app and models packages (the checkout, or site-packages).
        root = Path(__file__).resolve().parents[2]
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=600, check=False, cwd=root)
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise CliError(f"bench perception: cannot build the bench models: {exc}") from None
    if done.returncode != 0:
        last = (done.stderr.strip().splitlines() or ["no output"])[-1]
        raise CliError(f"bench perception: building the bench models needs roomnav[train] (torch): {last}")
    return {"default": folder / "default", "paper": folder / "paper"}


class _Camera:
    """Frames with advancing timestamps (30 fps) so the memories fill and prune as on the robot."""

    def __init__(self, seed: int = 0) -> None:
        w, h = FRAME_SIZE
        rng = np.random.default_rng(seed)
        self.images = [rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for _ in range(4)]
        self.intrinsics = Intrinsics(w, h, 600.0, 600.0, w / 2.0, h / 2.0)
        self.n = 0

    def frame(self) -> Frame:
        self.n += 1
        return Frame(self.n / 30.0, self.n, self.images[self.n % 4], self.intrinsics)


def _step(p: Perception) -> Callable[[], object]:
    camera = _Camera()
    # Full memories, the steady state, without running the backbone on 16 s of frames first.
    feature = p.feature(camera.images[0])
    for _ in range(int(p.meta.timing.horizon_s * 30) + 2):
        p.memory.add(camera.frame().timestamp, feature)
    return lambda: p.step(camera.frame())


def _backbone(p: Perception) -> Callable[[], object]:
    h, w = p.meta.input_size
    x = np.random.default_rng(1).normal(size=(1, 3, h, w)).astype(np.float32)
    return lambda: p.model.features(x)


def _head(p: Perception) -> Callable[[], object]:
    t, d = p.meta.timing, p.meta.feature_dim
    rng = np.random.default_rng(2)
    cur = rng.normal(size=(1, d)).astype(np.float32)
    short = rng.normal(size=(1, t.n1, d)).astype(np.float32)
    long = rng.normal(size=(1, t.n2, d)).astype(np.float32)
    mask = np.ones((1, t.n2), dtype=np.float32)
    return lambda: p.model.head(cur, short, long, mask)


def _ratio(name: str, base: BenchRow, ours: BenchRow) -> BenchRow:
    return BenchRow(name, base.median / ours.median, base.p95 / ours.p95, "x", "median/median, p95/p95")


def rows(quick: bool = False) -> list[BenchRow]:
    fast, slow = (30, 5) if quick else (300, 30)  # repetitions: small graphs, VGG-16
    with tempfile.TemporaryDirectory(prefix="roomnav-bench-") as tmp:
        maps = _bench_set(Path(tmp))
        trained = os.environ.get(BENCH_MAP_ENV)
        default_map = Path(trained) if trained else maps["default"]
        source = f"map {default_map}" if trained else "random weights"
        try:
            fp32 = Perception.load(default_map, threads=THREADS, precision="fp32")
            int8_map = default_map if fp32.meta.int8_kept else maps["default"]
            int8 = Perception.load(int8_map, threads=THREADS, precision="int8")
            paper = Perception.load(maps["paper"], threads=THREADS, precision="fp32")
        except PerceptionError as exc:
            raise CliError(f"bench perception: {exc}") from exc
        h, w = fp32.meta.input_size
        name = f"{fp32.meta.backbone} {h}x{w}"
        int8_note = "random weights" if int8_map != default_map else source
        out = [
            row_ms(f"backbone {name} fp32", time_calls(_backbone(fp32), fast), source),
            row_ms(f"backbone {name} int8", time_calls(_backbone(int8), fast), int8_note),
            row_ms(
                f"head (n1={fp32.meta.timing.n1}, n2={fp32.meta.timing.n2})", time_calls(_head(fp32), fast)
            ),
        ]
        step32 = row_ms(f"perception step {name} fp32", time_calls(_step(fp32), fast), "640x480 frame in")
        step8 = row_ms(f"perception step {name} int8", time_calls(_step(int8), fast), "640x480 frame in")
        ph, pw = paper.meta.input_size
        paper_bb = row_ms(
            f"baseline: VGG-16 {ph}x{pw} fp32 backbone", time_calls(_backbone(paper), slow, warmup=1), "paper"
        )
        paper_step = row_ms(
            f"baseline: VGG-16 {ph}x{pw} fp32 perception step",
            time_calls(_step(paper), slow, warmup=1),
            "paper configuration",
        )
        default_bb = out[0]
        out += [
            step32,
            step8,
            paper_bb,
            paper_step,
            _ratio("ratio baseline/default backbone fp32", paper_bb, default_bb),
            _ratio("ratio baseline/default step fp32", paper_step, step32),
            _ratio("ratio baseline/default step int8", paper_step, step8),
        ]
    return out


def main(cfg: Config, quick: bool = False) -> str:
    return render(f"roomnav bench perception (onnxruntime, {THREADS} threads, batch 1)", rows(quick))
