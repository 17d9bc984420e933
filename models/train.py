"""`roomnav train MAP RECORDINGS...`: train RoomNet on the site's labelled recordings.

Two stages, so each frame's backbone runs once per pass, as on the robot:

1. *Backbone* (the small one always; VGG-16 only with ``finetune``): backbone + linear trained end
   to end as a single-frame classifier on augmented frames (brightness, contrast, blur, small
   crops, occluding patches). VGG-16 frozen, as in the paper, skips this stage.
2. *Heads*: the backbone is frozen and its features cached once per frame: the clean frame and
   ``feature_copies`` augmented copies. The four heads of the report (single-frame, LSTM only,
   attention only, full RoomNet) train on (current, short, long) windows with the paper's
   timing, drawn from timestamps, a share of them with partly empty queues (start-up).

Every model keeps its best epoch on the held-out recordings. The run writes ``checkpoint.npz``
(arrays only: no pickle), ``train.json`` and the report (models/report.py). Same data, same
seed, same thread count -> the same weights.
"""

from __future__ import annotations

import json
import platform
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Final

import numpy as np
import numpy.typing as npt
import torch
from torch import nn

from app.log import get_logger
from app.perception import (
    TRANSIT,
    MemoryTiming,
    PerceptionError,
    RoomBelief,
    classification_metrics,
    read_map_graph,
)
from models.backbones import (
    DEFAULT_INPUT_SIZE,
    IMAGENET_MEAN,
    IMAGENET_STD,
    Backbone,
    build_backbone,
    count_parameters,
)
from models.dataset import (
    AugmentConfig,
    DataConfig,
    Drive,
    Windows,
    augment,
    class_counts,
    describe,
    load_classes,
    load_drives,
    sample_windows,
    split_drives,
    to_tensor,
)
from models.roomnet import HEAD_MODES, RoomNetHead

log = get_logger(__name__)

CHECKPOINT_FILE: Final = "checkpoint.npz"
TRAIN_FILE: Final = "train.json"


class TrainError(ValueError):
    """Training cannot run with these inputs; the message says which file or option."""


@dataclass(frozen=True, slots=True)
class TrainConfig:
    backbone: str = "small"  # small | vgg16
    backbone_weights: str | None = None  # vgg16: torchvision-format state dict (vgg16-397923af.pth)
    finetune: bool = False  # vgg16: train the backbone too (the paper keeps it frozen)
    backbone_from: str | None = None  # a training run whose backbone is reused as is (no stage 1)
    input_size: tuple[int, int] | None = None  # (H, W); None = the backbone's default
    timing: MemoryTiming = field(default_factory=MemoryTiming)  # n1, t1, n2, t2
    frame_interval_s: float = 0.1
    transit_window_s: float = 0.5
    val_fraction: float = 0.2
    seed: int = 0
    threads: int = 2
    backbone_epochs: int = 12
    head_epochs: int = 15
    batch_size: int = 64
    lr_backbone: float = 3e-3
    lr_head: float = 2e-3
    weight_decay: float = 1e-4
    feature_copies: int = 2  # augmented feature copies per frame for the heads, besides the clean one
    partial_p: float = 0.25  # share of head windows with a start-up (cut) history
    hidden: int = 128  # head width
    augment: AugmentConfig = field(default_factory=AugmentConfig)

    @property
    def size(self) -> tuple[int, int]:
        return self.input_size or DEFAULT_INPUT_SIZE[self.backbone]

    def data(self) -> DataConfig:
        return DataConfig(self.size, self.frame_interval_s, self.transit_window_s, self.timing)

    @property
    def trains_backbone(self) -> bool:
        return (self.backbone == "small" or self.finetune) and self.backbone_from is None


@dataclass(frozen=True, slots=True)
class TrainResult:
    out_dir: Path
    checkpoint: Path
    report: Mapping[str, Any]


# ------------------------------------------------------------------------------------ progress


class Progress:
    """A progress bar on a terminal's stderr; elsewhere (journald, CI) a log line every quarter."""

    def __init__(self, what: str, total: int) -> None:
        self.what, self.total, self.done = what, max(1, total), 0
        self._tty = sys.stderr.isatty()
        self._next_log = 0.25
        self._t0 = time.perf_counter()

    def update(self, n: int = 1, **fields: float) -> None:
        self.done += n
        frac = min(1.0, self.done / self.total)
        text = " ".join(f"{k}={v:.3f}" for k, v in fields.items())
        if self._tty:
            bar = "#" * int(frac * 30)
            sys.stderr.write(f"\r{self.what:<24} [{bar:<30}] {frac:4.0%} {text}")
            if self.done >= self.total:
                sys.stderr.write("\n")
            sys.stderr.flush()
        elif frac >= self._next_log or self.done >= self.total:
            log.debug("progress", what=self.what, done=self.done, total=self.total, **fields)
            self._next_log = (int(frac * 4) + 1) / 4.0


# ------------------------------------------------------------------------------------ helpers


def seed_everything(seed: int, threads: int) -> None:
    torch.manual_seed(seed)
    torch.set_num_threads(threads)
    torch.use_deterministic_algorithms(True)


def class_weights(counts: npt.NDArray[np.int64]) -> torch.Tensor:
    """1/sqrt(frequency), mean 1 over present classes: the short transit spans still count."""
    w = np.where(counts > 0, 1.0 / np.sqrt(np.maximum(counts, 1)), 0.0)
    present = counts > 0
    w = w / w[present].mean() if present.any() else w
    return torch.tensor(w, dtype=torch.float32)


def _state(module: nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


@torch.no_grad()
def backbone_features(
    backbone: Backbone,
    drives: Sequence[Drive],
    copies: int,
    rng: np.random.Generator,
    aug: AugmentConfig,
    batch: int = 128,
    what: str = "features",
) -> npt.NDArray[np.float32]:
    """[frames, 1 + copies, D]: copy 0 of the clean frame, then augmented copies."""
    backbone.eval()
    images = np.concatenate([d.images for d in drives])
    out = np.zeros((len(images), 1 + copies, backbone.feature_dim), dtype=np.float32)
    progress = Progress(what, (1 + copies) * ((len(images) + batch - 1) // batch))
    for c in range(1 + copies):
        for a in range(0, len(images), batch):
            chunk = images[a : a + batch]
            if c > 0:
                chunk = np.stack([augment(im, rng, aug) for im in chunk])
            out[a : a + len(chunk), c] = backbone(to_tensor(chunk, IMAGENET_MEAN, IMAGENET_STD)).numpy()
            progress.update()
    return out


# ------------------------------------------------------------------------------- stage 1


def train_backbone(
    backbone: Backbone,
    train: Sequence[Drive],
    val: Sequence[Drive],
    num_classes: int,
    cfg: TrainConfig,
    rng: np.random.Generator,
) -> dict[str, Any]:
    """Backbone + linear as a single-frame classifier, end to end; keeps the best epoch's backbone."""
    torch.manual_seed(cfg.seed)
    linear = nn.Linear(backbone.feature_dim, num_classes)
    model = nn.Sequential(backbone, linear)
    backbone.set_trainable(True)
    images = np.concatenate([d.images for d in train])
    labels = np.concatenate([d.labels for d in train])
    idx = np.flatnonzero(labels >= 0)
    steps = max(1, cfg.backbone_epochs * ((idx.size + cfg.batch_size - 1) // cfg.batch_size))
    # VGG-16 starts from ImageNet weights: fine-tune it gently.
    lr = cfg.lr_backbone * (0.03 if backbone.name == "vgg16" else 1.0)
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=steps)
    loss_fn = nn.CrossEntropyLoss(weight=class_weights(class_counts(train, num_classes)))
    val_images = np.concatenate([d.images for d in val])
    val_labels = np.concatenate([d.labels for d in val])
    val_idx = np.flatnonzero(val_labels >= 0)
    best = (-1.0, -1, _state(backbone), _state(linear))
    history = []
    progress = Progress(f"backbone {backbone.name}", steps)
    for epoch in range(cfg.backbone_epochs):
        model.train()
        order = idx[rng.permutation(idx.size)]
        losses = []
        for a in range(0, order.size, cfg.batch_size):
            b = order[a : a + cfg.batch_size]
            x = to_tensor(
                np.stack([augment(images[i], rng, cfg.augment) for i in b]), IMAGENET_MEAN, IMAGENET_STD
            )
            loss = loss_fn(model(x), torch.from_numpy(labels[b]))
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            losses.append(loss.item())
            progress.update(loss=losses[-1])
        _precise_batchnorm(backbone, images[idx])
        acc = _frame_accuracy(model, val_images[val_idx], val_labels[val_idx])
        history.append({"epoch": epoch + 1, "loss": float(np.mean(losses)), "val_accuracy": acc})
        log.info("backbone_epoch", epoch=epoch + 1, loss=round(float(np.mean(losses)), 4), val_accuracy=acc)
        if acc > best[0]:
            best = (acc, epoch + 1, _state(backbone), _state(linear))
    backbone.load_state_dict(best[2])
    backbone.set_trainable(False)
    backbone.eval()
    return {"best_epoch": best[1], "val_accuracy": best[0], "history": history}


@torch.no_grad()
def _precise_batchnorm(backbone: Backbone, images: npt.NDArray[np.uint8], batch: int = 128) -> None:
    """BatchNorm statistics as the plain average over the clean training frames.

    The running averages lag the weights by ~1/momentum batches; a site has few batches per
    epoch, so without this the held-out score of the first epochs measures stale statistics.
    """
    norms = [m for m in backbone.modules() if isinstance(m, nn.BatchNorm2d)]
    if not norms:
        return
    momenta = [m.momentum for m in norms]
    for m in norms:
        m.reset_running_stats()
        m.momentum = None  # cumulative average over the pass
    backbone.train()
    for a in range(0, len(images), batch):
        backbone(to_tensor(images[a : a + batch], IMAGENET_MEAN, IMAGENET_STD))
    for m, momentum in zip(norms, momenta, strict=True):
        m.momentum = momentum
    backbone.eval()


@torch.no_grad()
def _frame_accuracy(model: nn.Module, images: npt.NDArray[np.uint8], labels: npt.NDArray[np.int64]) -> float:
    model.eval()
    correct = 0
    for a in range(0, len(images), 256):
        x = to_tensor(images[a : a + 256], IMAGENET_MEAN, IMAGENET_STD)
        correct += int((model(x).argmax(1).numpy() == labels[a : a + 256]).sum())
    return correct / max(1, len(images))


# ------------------------------------------------------------------------------- stage 2


def gather(
    features: npt.NDArray[np.float32],
    w: Windows,
    rows: npt.NDArray[np.int64],
    rng: np.random.Generator | None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Feature tensors of windows ``rows``. With ``rng``, each frame of a window takes one of its
    cached copies; a frame appearing twice in a window (the current frame, padding) takes the same one."""
    cur, short, long = w.current[rows], w.short[rows], w.long[rows]
    copies = features.shape[1]
    if rng is None or copies == 1:
        pick_c, pick_s, pick_l = (np.zeros_like(a) for a in (cur, short, long))
    else:
        r = rng.integers(0, 1 << 30, size=rows.size)

        def pick(frames: npt.NDArray[np.int64]) -> npt.NDArray[np.int64]:
            salt = r.reshape((-1,) + (1,) * (frames.ndim - 1))
            return ((frames * 40503 + salt) >> 4) % copies

        pick_c, pick_s, pick_l = pick(cur), pick(short), pick(long)
    return (
        torch.from_numpy(features[cur, pick_c]),
        torch.from_numpy(features[short, pick_s]),
        torch.from_numpy(features[long, pick_l]),
        torch.from_numpy(w.long_valid[rows].astype(np.float32)),
    )


@torch.no_grad()
def head_probs(head: RoomNetHead, features: npt.NDArray[np.float32], w: Windows) -> npt.NDArray[np.float32]:
    head.eval()
    out = []
    for a in range(0, len(w), 512):
        rows = np.arange(a, min(a + 512, len(w)))
        out.append(torch.softmax(head(*gather(features, w, rows, None)), dim=-1).numpy())
    return np.concatenate(out) if out else np.zeros((0, head.num_classes), np.float32)


def train_head(
    mode: str,
    train_features: npt.NDArray[np.float32],
    train: Sequence[Drive],
    val_features: npt.NDArray[np.float32],
    val_windows: Windows,
    num_classes: int,
    cfg: TrainConfig,
) -> tuple[RoomNetHead, dict[str, Any]]:
    """One head (ablation ``mode``) on cached features; keeps its best epoch on the held-out windows."""
    index = HEAD_MODES.index(mode)
    torch.manual_seed(cfg.seed * 1009 + index)  # each head its own stream: results do not depend on order
    rng = np.random.default_rng([cfg.seed, 2, index])
    head = RoomNetHead(train_features.shape[2], num_classes, mode=mode, hidden=cfg.hidden)
    per_epoch = sample_windows(train, cfg.timing)
    steps = max(1, cfg.head_epochs * ((len(per_epoch) + cfg.batch_size - 1) // cfg.batch_size))
    opt = torch.optim.AdamW(head.parameters(), lr=cfg.lr_head, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=cfg.lr_head, total_steps=steps)
    loss_fn = nn.CrossEntropyLoss(weight=class_weights(class_counts(train, num_classes)))
    best = (-1.0, -1, _state(head))
    history = []
    progress = Progress(f"head {mode}", steps)
    done = 0
    for epoch in range(cfg.head_epochs):
        head.train()
        w = sample_windows(train, cfg.timing, rng, cfg.partial_p)
        order = rng.permutation(len(w))
        losses = []
        for a in range(0, order.size, cfg.batch_size):
            if done >= steps:
                break
            rows = order[a : a + cfg.batch_size]
            loss = loss_fn(head(*gather(train_features, w, rows, rng)), torch.from_numpy(w.labels[rows]))
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            done += 1
            losses.append(loss.item())
            progress.update(loss=losses[-1])
        probs = head_probs(head, val_features, val_windows)
        acc = float((probs.argmax(1) == val_windows.labels).mean()) if len(val_windows) else 0.0
        history.append(
            {"epoch": epoch + 1, "loss": float(np.mean(losses)) if losses else 0.0, "val_accuracy": acc}
        )
        if acc > best[0]:
            best = (acc, epoch + 1, _state(head))
    head.load_state_dict(best[2])
    head.eval()
    log.info("head_trained", mode=mode, best_epoch=best[1], val_accuracy=round(best[0], 4))
    return head, {"best_epoch": best[1], "val_accuracy": best[0], "history": history}


def belief_predictions(
    probs: npt.NDArray[np.float32], w: Windows, adjacency: npt.NDArray[np.bool_]
) -> npt.NDArray[np.int64]:
    """Belief argmax per window with the runtime's graph constraint, each drive run from a uniform belief."""
    out = np.zeros(len(w), dtype=np.int64)
    for k in np.unique(w.drive):
        rows = np.flatnonzero(w.drive == k)
        rows = rows[np.argsort(w.current[rows], kind="stable")]
        belief = RoomBelief(adjacency)
        for r in rows:
            out[r] = int(np.argmax(belief.update(probs[r])))
    return out


# ------------------------------------------------------------------------------ the whole run


def train(
    map_dir: str | Path,
    recordings: Sequence[str | Path],
    cfg: TrainConfig = TrainConfig(),
    *,
    out_dir: str | Path | None = None,
    val_recordings: Sequence[str | Path] = (),
) -> TrainResult:
    """Train everything, keep the best checkpoints, write checkpoint, train.json and the report."""
    from models.report import write_report  # cv2 drawing only; imported here to keep import light

    t_start = time.perf_counter()
    map_dir = Path(map_dir)
    out = Path(out_dir) if out_dir is not None else map_dir / "roomnet" / "train"
    if cfg.backbone not in DEFAULT_INPUT_SIZE:
        raise TrainError(f"unknown backbone {cfg.backbone!r}: choose one of {', '.join(DEFAULT_INPUT_SIZE)}")
    if not recordings:
        raise TrainError("no recordings given")
    seed_everything(cfg.seed, cfg.threads)
    classes = load_classes(map_dir)
    data_cfg = cfg.data()
    drives = load_drives(list(recordings), classes, data_cfg)
    if val_recordings:
        train_drives, val_drives = drives, load_drives(list(val_recordings), classes, data_cfg)
    else:
        train_drives, val_drives = split_drives(drives, cfg.val_fraction, cfg.seed)
    log.info(
        "train_start",
        classes=classes,
        train=[d.name for d in train_drives],
        val=[d.name for d in val_drives],
        backbone=cfg.backbone,
        input_size=list(cfg.size),
        **cfg.timing.as_dict(),
    )
    rng = np.random.default_rng([cfg.seed, 1])
    stage1: dict[str, Any] | None = None
    if cfg.backbone_from is not None:
        backbone, stage1 = _reused_backbone(Path(cfg.backbone_from), cfg, classes)
    else:
        backbone = build_backbone(cfg.backbone, cfg.backbone_weights)
    backbone.set_trainable(False)
    backbone.eval()
    if cfg.trains_backbone:
        stage1 = train_backbone(backbone, train_drives, val_drives, len(classes), cfg, rng)

    train_feats = backbone_features(
        backbone, train_drives, cfg.feature_copies, rng, cfg.augment, what="train features"
    )
    val_feats = backbone_features(backbone, val_drives, 0, rng, cfg.augment, what="held-out features")
    val_windows = sample_windows(val_drives, cfg.timing)
    heads: dict[str, RoomNetHead] = {}
    head_logs: dict[str, Any] = {}
    results: dict[str, Any] = {}
    variants = [val_drives[k].variant for k in val_windows.drive]
    graph = None
    try:
        graph = read_map_graph(map_dir)
    except PerceptionError:
        graph = None
    for mode in HEAD_MODES:
        head, info = train_head(mode, train_feats, train_drives, val_feats, val_windows, len(classes), cfg)
        heads[mode], head_logs[mode] = head, info
        probs = head_probs(head, val_feats, val_windows)
        results[mode] = classification_metrics(val_windows.labels, probs.argmax(1), classes, variants)
        if mode == "full" and graph is not None and graph.has_edges:
            rooms = val_windows.labels < len(classes) - 1  # the belief names rooms only: score room frames
            pred = belief_predictions(probs, val_windows, graph.adjacency)
            results["full+graph"] = classification_metrics(
                val_windows.labels[rooms],
                pred[rooms],
                classes,
                [v for v, r in zip(variants, rooms, strict=True) if r],
            )
            results["full+graph"]["note"] = "belief argmax after the graph constraint, room frames only"

    out.mkdir(parents=True, exist_ok=True)
    checkpoint = out / CHECKPOINT_FILE
    save_checkpoint(checkpoint, backbone, heads)
    split = {
        "train": _split_entries(train_drives, drives),
        "val": _split_entries(val_drives, drives),
    }
    report: dict[str, Any] = {
        "classes": classes,
        "transit_class": TRANSIT,
        "backbone": {
            "name": cfg.backbone,
            "input_size": list(cfg.size),
            "feature_dim": backbone.feature_dim,
            "parameters": count_parameters(backbone),
            "trained": cfg.trains_backbone,
            "weights": cfg.backbone_weights,
            "stage1": stage1,
        },
        "head_parameters": {m: count_parameters(h) for m, h in heads.items()},
        "timing": cfg.timing.as_dict(),
        "transit_window_s": cfg.transit_window_s,
        "data": {"train": describe(train_drives, classes), "val": describe(val_drives, classes)},
        "models": results,
        "training": head_logs,
        "seconds": round(time.perf_counter() - t_start, 1),
    }
    meta = {
        "config": _config_json(cfg),
        "classes": classes,
        "feature_dim": backbone.feature_dim,
        "input_size": list(cfg.size),
        "mean": list(IMAGENET_MEAN),
        "std": list(IMAGENET_STD),
        "split": split,
        "metrics": {m: {"accuracy": r["accuracy"], "macro_f1": r["macro_f1"]} for m, r in results.items()},
        "versions": {"torch": torch.__version__, "python": platform.python_version()},
    }
    (out / TRAIN_FILE).write_text(json.dumps(meta, indent=2) + "\n", encoding="utf-8")
    write_report(out, report)
    log.info(
        "train_done",
        out=str(out),
        seconds=report["seconds"],
        **{f"{m}_accuracy": round(r["accuracy"], 4) for m, r in results.items()},
    )
    return TrainResult(out, checkpoint, report)


def _reused_backbone(run: Path, cfg: TrainConfig, classes: Sequence[str]) -> tuple[Backbone, dict[str, Any]]:
    """The trained backbone of another run (``backbone_from``): same backbone, input size and
    classes, else a TrainError naming the run. Its stage-1 record is kept, with where it came from."""
    prev = load_checkpoint(run)
    if prev.config.backbone != cfg.backbone or prev.config.size != cfg.size:
        raise TrainError(
            f"{run}: its backbone is {prev.config.backbone} at {prev.config.size}, "
            f"this run wants {cfg.backbone} at {cfg.size}"
        )
    if list(prev.classes) != list(classes):
        raise TrainError(f"{run}: trained for classes {list(prev.classes)}, this map has {list(classes)}")
    try:
        report = json.loads((run / "report.json").read_text(encoding="utf-8"))
        previous = report["backbone"]["stage1"]
    except (OSError, ValueError, KeyError, TypeError):
        previous = None
    return prev.backbone, {"from": str(run), "stage1": previous}


def _split_entries(part: Sequence[Drive], loaded: Sequence[Drive]) -> list[dict[str, Any]]:
    """Where each drive of a split comes from: a file, or a stretch of frames of one (single recording)."""
    entries = []
    for d in part:
        whole = next((x for x in loaded if x.path == d.path), None)
        entry: dict[str, Any] = {"path": str(d.path), "variant": d.variant}
        if whole is not None and len(whole) != len(d):
            start = int(np.searchsorted(whole.timestamps, d.timestamps[0]))
            entry["frames"] = [start, start + len(d)]
        entries.append(entry)
    return entries


def _config_json(cfg: TrainConfig) -> dict[str, Any]:
    doc = asdict(cfg)
    doc["input_size"] = list(cfg.size)
    return doc


def config_from_json(doc: Mapping[str, Any]) -> TrainConfig:
    d = dict(doc)
    d["timing"] = MemoryTiming(**d["timing"])
    d["augment"] = AugmentConfig(**d["augment"])
    d["input_size"] = tuple(d["input_size"]) if d.get("input_size") else None
    return TrainConfig(**d)


# --------------------------------------------------------------------------------- checkpoints


def save_checkpoint(path: Path, backbone: Backbone, heads: Mapping[str, RoomNetHead]) -> None:
    """State dicts as plain arrays in an .npz (``backbone/...``, ``head/<mode>/...``): no pickle."""
    arrays: dict[str, npt.NDArray[Any]] = {}
    for k, v in backbone.state_dict().items():
        arrays[f"backbone/{k}"] = v.detach().cpu().numpy()
    for mode, head in heads.items():
        for k, v in head.state_dict().items():
            arrays[f"head/{mode}/{k}"] = v.detach().cpu().numpy()
    tmp = path.with_suffix(".tmp.npz")
    np.savez(tmp, **arrays)  # type: ignore[arg-type]
    tmp.replace(path)


@dataclass(frozen=True, slots=True)
class Checkpoint:
    folder: Path
    config: TrainConfig
    meta: Mapping[str, Any]
    classes: tuple[str, ...]
    backbone: Backbone
    heads: Mapping[str, RoomNetHead]


def load_checkpoint(folder: str | Path) -> Checkpoint:
    """A training run's folder (checkpoint.npz + train.json) -> models in eval mode."""
    folder = Path(folder)
    meta_path, npz_path = folder / TRAIN_FILE, folder / CHECKPOINT_FILE
    try:
        meta = json.loads(meta_path.read_text(encoding="utf-8"))
        cfg = config_from_json(meta["config"])
        arrays = dict(np.load(npz_path, allow_pickle=False))
    except FileNotFoundError as exc:
        raise TrainError(f"{exc.filename}: missing (run `roomnav train` first)") from None
    except (OSError, ValueError, KeyError, TypeError, json.JSONDecodeError) as exc:
        raise TrainError(f"{folder}: not a readable training run: {exc}") from None
    backbone = build_backbone(cfg.backbone)
    _load_prefix(backbone, arrays, "backbone/", npz_path)
    backbone.eval()
    heads: dict[str, RoomNetHead] = {}
    classes = tuple(meta["classes"])
    for mode in HEAD_MODES:
        prefix = f"head/{mode}/"
        if not any(k.startswith(prefix) for k in arrays):
            continue
        head = RoomNetHead(backbone.feature_dim, len(classes), mode=mode, hidden=cfg.hidden)
        _load_prefix(head, arrays, prefix, npz_path)
        heads[mode] = head.eval()
    return Checkpoint(folder, cfg, meta, classes, backbone, heads)


def _load_prefix(module: nn.Module, arrays: Mapping[str, npt.NDArray[Any]], prefix: str, path: Path) -> None:
    state = {
        k[len(prefix) :]: torch.from_numpy(np.array(v)) for k, v in arrays.items() if k.startswith(prefix)
    }
    try:
        module.load_state_dict(state)
    except RuntimeError as exc:
        raise TrainError(f"{path}: {prefix} does not fit the model: {str(exc).splitlines()[0]}") from None


def with_overrides(cfg: TrainConfig, **changes: Any) -> TrainConfig:
    """``cfg`` with the given (non-None) fields replaced; the CLI's way to build a config."""
    return replace(cfg, **{k: v for k, v in changes.items() if v is not None})
