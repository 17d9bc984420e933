"""Training data: labelled recordings -> frames, class labels, (current, short, long) windows.

Each recording becomes a ``Drive``: frames kept at least ``frame_interval_s`` apart (10 fps by
default, finer than t1 = 0.25 s), resized once to the backbone's input size with the runtime's own
``resize_to``, their timestamps, and a class per frame from the /room_label channel by
``app.perception.frame_labels`` (the room; "transit" within ``transit_window_s`` of a room change;
-1 unlabelled). Windows are built by ``app.perception.window_indices`` from timestamps, the
function the robot uses, and include start-up windows with partial queues.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Final

import cv2
import numpy as np
import numpy.typing as npt
import torch

from app.log import get_logger
from app.perception import (
    TRANSIT,
    MemoryTiming,
    PerceptionError,
    frame_labels,
    read_map_graph,
    resize_to,
    scene_variant,
    window_indices,
)
from app.recording import METADATA_RECORDING, RecordingError, RecordingReader

log = get_logger(__name__)


UInt8Images = npt.NDArray[np.uint8]
SINGLE_FRAME_SHARE: Final = 0.2  # of the start-up (cut) windows: no history at all


class DatasetError(ValueError):
    """A map or recording cannot be used for training; the message names the file."""


@dataclass(frozen=True, slots=True)
class DataConfig:
    input_size: tuple[int, int] = (120, 160)  # (H, W) of the backbone input
    frame_interval_s: float = 0.1  # keep frames at least this far apart (10 fps; t1 = 0.25 s is coarser)
    transit_window_s: float = 0.5  # +-s around a labelled room change -> "transit"
    timing: MemoryTiming = field(default_factory=MemoryTiming)


@dataclass(frozen=True, slots=True)
class Drive:
    """One recording (or a time segment of one), ready for training."""

    path: Path
    name: str
    variant: str
    timestamps: npt.NDArray[np.float64]  # [N] s, sorted
    images: UInt8Images  # [N, H, W, 3] RGB at the input size
    labels: npt.NDArray[np.int64]  # [N] class index, -1 unlabelled

    def __len__(self) -> int:
        return int(self.timestamps.size)

    @property
    def labelled(self) -> npt.NDArray[np.int64]:
        return np.flatnonzero(self.labels >= 0)

    def segment(self, start: int, stop: int, suffix: str) -> Drive:
        """Frames [start, stop) as a drive of their own: its history starts at its first frame."""
        return replace(
            self,
            name=f"{self.name}{suffix}",
            timestamps=self.timestamps[start:stop],
            images=self.images[start:stop],
            labels=self.labels[start:stop],
        )


def load_classes(map_dir: str | Path) -> list[str]:
    """The map's rooms in map order, then "transit" (the head's m + 1 classes)."""
    try:
        graph = read_map_graph(map_dir)
    except PerceptionError as exc:
        raise DatasetError(str(exc)) from None
    return [*graph.rooms, TRANSIT]


def _variant(reader: RecordingReader) -> str:
    return scene_variant(reader.info().metadata.get(METADATA_RECORDING, {}))


def _reduce_for(size_wh: tuple[int, int], input_hw: tuple[int, int]) -> int:
    """The largest JPEG decode reduction that still gives at least the input size (decodes much faster)."""
    w, h = size_wh
    for r in (8, 4, 2):
        if w // r >= input_hw[1] and h // r >= input_hw[0]:
            return r
    return 1


def load_drive(path: str | Path, classes: Sequence[str], cfg: DataConfig) -> Drive:
    path = Path(path)
    try:
        reader = RecordingReader(path)
        first = next(iter(reader.frames(reduce=8, with_depth=False)), None)
        if first is None:
            raise DatasetError(f"{path}: has no camera frames")
        reduce = _reduce_for((first.size[0] * 8, first.size[1] * 8), cfg.input_size)
        times: list[float] = []
        images: list[UInt8Images] = []
        for frame in reader.frames(reduce=reduce, with_depth=False, min_interval_s=cfg.frame_interval_s):
            times.append(frame.timestamp)
            images.append(resize_to(frame.color, cfg.input_size))
        labels = [(label.timestamp, label.room) for label in reader.labels()]
        variant = _variant(reader)
    except RecordingError as exc:
        raise DatasetError(str(exc)) from None
    if not labels:
        raise DatasetError(f"{path}: has no room labels (label it with `roomnav label`)")
    ts = np.asarray(times, dtype=np.float64)
    order = np.argsort(ts, kind="stable")
    try:
        y = frame_labels(ts[order], labels, classes, cfg.transit_window_s)
    except ValueError as exc:
        raise DatasetError(f"{path}: {exc}") from None
    drive = Drive(path, path.stem, variant, ts[order], np.stack(images)[order], y)
    log.info(
        "drive_loaded",
        path=str(path),
        frames=len(drive),
        labelled=int(drive.labelled.size),
        variant=variant,
        decode_reduce=reduce,
    )
    return drive


def load_drives(paths: Sequence[str | Path], classes: Sequence[str], cfg: DataConfig) -> list[Drive]:
    return [load_drive(p, classes, cfg) for p in paths]


def split_drives(drives: Sequence[Drive], val_fraction: float, seed: int) -> tuple[list[Drive], list[Drive]]:
    """Hold out whole recordings (``val_fraction`` of them, at least one); with a single
    recording, hold out its last ``val_fraction`` of frames instead (a later stretch of the drive)."""
    if not drives:
        raise DatasetError("no recordings to train on")
    if len(drives) == 1:
        d = drives[0]
        cut = round(len(d) * (1.0 - val_fraction))
        if cut < 1 or cut >= len(d):
            raise DatasetError(f"{d.path}: too few frames ({len(d)}) to hold out {val_fraction:.0%} of them")
        return [d.segment(0, cut, "[train]")], [d.segment(cut, len(d), "[val]")]
    k = min(len(drives) - 1, max(1, round(len(drives) * val_fraction)))
    order = np.random.default_rng(seed).permutation(len(drives))
    held = set(order[:k].tolist())
    return [d for i, d in enumerate(drives) if i not in held], [d for i, d in enumerate(drives) if i in held]


# ------------------------------------------------------------------------------ augmentation


@dataclass(frozen=True, slots=True)
class AugmentConfig:
    """Site changes the model must survive: lighting, focus/motion blur, small shifts, occluders."""

    exposure: tuple[float, float] = (0.4, 1.3)  # multiplicative light level (log-uniform): dim halls
    brightness: float = 0.15  # +- fraction of full scale added
    contrast: float = 0.3  # +- gain change around the mean
    colour: float = 0.06  # +- per-channel gain: the colour of the lights
    blur_p: float = 0.3
    blur_sigma: float = 1.5  # max Gaussian sigma, px at the input size
    crop_scale: float = 0.85  # smallest crop side as a fraction of the image (then resized back)
    occlude_p: float = 0.5
    occlude_max: float = 0.35  # largest patch side as a fraction of the image side
    max_patches: int = 2


def augment(
    image: UInt8Images, rng: np.random.Generator, cfg: AugmentConfig = AugmentConfig()
) -> UInt8Images:
    """One augmented copy of an HxWx3 uint8 image (deterministic for a given generator state)."""
    h, w = image.shape[:2]
    out: npt.NDArray[Any] = image
    s = rng.uniform(cfg.crop_scale, 1.0)
    ch, cw = max(1, round(h * s)), max(1, round(w * s))
    y0, x0 = int(rng.integers(0, h - ch + 1)), int(rng.integers(0, w - cw + 1))
    if ch != h or cw != w:
        out = cv2.resize(out[y0 : y0 + ch, x0 : x0 + cw], (w, h), interpolation=cv2.INTER_LINEAR)
    lo, hi = np.log(cfg.exposure[0]), np.log(cfg.exposure[1])
    light = np.exp(rng.uniform(lo, hi)) * (1.0 + rng.uniform(-cfg.colour, cfg.colour, size=3))
    f = out.astype(np.float32) * light.astype(np.float32)
    gain = 1.0 + rng.uniform(-cfg.contrast, cfg.contrast)
    offset = rng.uniform(-cfg.brightness, cfg.brightness) * 255.0
    mean = f.mean()
    f = (f - mean) * gain + mean + offset
    if rng.random() < cfg.blur_p:
        f = cv2.GaussianBlur(f, (0, 0), sigmaX=float(rng.uniform(0.4, cfg.blur_sigma)))
    if rng.random() < cfg.occlude_p:
        for _ in range(int(rng.integers(1, cfg.max_patches + 1))):
            ph = int(rng.integers(2, max(3, int(h * cfg.occlude_max)) + 1))
            pw = int(rng.integers(2, max(3, int(w * cfg.occlude_max)) + 1))
            py, px = int(rng.integers(0, h - ph + 1)), int(rng.integers(0, w - pw + 1))
            f[py : py + ph, px : px + pw] = rng.uniform(0, 255, size=3)
    return np.clip(f, 0, 255).astype(np.uint8)


def to_tensor(images: UInt8Images, mean: Sequence[float], std: Sequence[float]) -> torch.Tensor:
    """[B, H, W, 3] uint8 RGB -> [B, 3, H, W] float32, (x/255 - mean) / std (as app.perception.normalise)."""
    x = torch.from_numpy(np.ascontiguousarray(images)).permute(0, 3, 1, 2).float().mul_(1.0 / 255.0)
    m = torch.tensor(mean, dtype=torch.float32).view(1, 3, 1, 1)
    s = torch.tensor(std, dtype=torch.float32).view(1, 3, 1, 1)
    return (x - m) / s


# ------------------------------------------------------------------------------------ windows


@dataclass(frozen=True, slots=True)
class Windows:
    """Training or evaluation samples over drives concatenated in order (global frame indices)."""

    current: npt.NDArray[np.int64]  # [S]
    short: npt.NDArray[np.int64]  # [S, n1]
    long: npt.NDArray[np.int64]  # [S, n2]
    long_valid: npt.NDArray[np.bool_]  # [S, n2]
    labels: npt.NDArray[np.int64]  # [S]
    drive: npt.NDArray[np.int64]  # [S] index of the drive

    def __len__(self) -> int:
        return int(self.current.size)


def drive_offsets(drives: Sequence[Drive]) -> npt.NDArray[np.int64]:
    return np.cumsum([0, *(len(d) for d in drives)]).astype(np.int64)


def sample_windows(
    drives: Sequence[Drive],
    timing: MemoryTiming,
    rng: np.random.Generator | None = None,
    partial_p: float = 0.0,
) -> Windows:
    """One window per labelled frame. With probability ``partial_p`` a window's history is cut at a
    random time within the horizon (the robot just started: partly empty queues, padded)."""
    offsets = drive_offsets(drives)
    parts: list[tuple[npt.NDArray[Any], ...]] = []
    for k, d in enumerate(drives):
        now = d.labelled
        if now.size == 0:
            continue
        first = np.zeros_like(now)
        if rng is not None and partial_p > 0.0:
            cut = rng.random(now.size) < partial_p
            back = rng.uniform(0.0, timing.horizon_s, size=now.size)
            # A fifth of the cut windows hold the current frame alone: the first frame after
            # start-up, and a goal image (Perception.classify_image) look exactly like that.
            back[rng.random(now.size) < SINGLE_FRAME_SHARE] = 0.0
            start_t = d.timestamps[now] - back
            first = np.where(cut, np.searchsorted(d.timestamps, start_t, side="left"), 0)
            first = np.minimum(first, now).astype(np.int64)
        w = window_indices(d.timestamps, now, timing, first)
        off = offsets[k]
        parts.append(
            (now + off, w.short + off, w.long + off, w.long_valid, d.labels[now], np.full(now.size, k))
        )
    if not parts:
        raise DatasetError("no labelled frames in " + ", ".join(str(d.path) for d in drives))
    cols = list(zip(*parts, strict=True))
    return Windows(*(np.concatenate(c) for c in cols))


def class_counts(drives: Sequence[Drive], n: int) -> npt.NDArray[np.int64]:
    y = np.concatenate([d.labels[d.labels >= 0] for d in drives]) if drives else np.zeros(0, np.int64)
    return np.bincount(y, minlength=n).astype(np.int64)


def describe(drives: Sequence[Drive], classes: Sequence[str]) -> dict[str, object]:
    counts = class_counts(drives, len(classes))
    seconds = sum(float(d.timestamps[-1] - d.timestamps[0]) for d in drives if len(d) > 1)
    return {
        "recordings": [d.name for d in drives],
        "frames": int(sum(len(d) for d in drives)),
        "labelled": int(counts.sum()),
        "minutes": round(seconds / 60.0, 2),
        "frames_per_class": {c: int(counts[i]) for i, c in enumerate(classes)},
        "variants": sorted({d.variant for d in drives}),
    }
