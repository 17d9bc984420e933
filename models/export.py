"""`roomnav export MAP`: a training run -> ``MAP/roomnet/`` (backbone.onnx, head.onnx, meta.json).

* ``backbone.onnx``: image [N,3,H,W] (normalised RGB) -> feature [N,D]; BatchNorm folded.
* ``head.onnx``: current [N,D], short [N,n1,D], long [N,n2,D], long_mask [N,n2] -> probs [N,m+1].
* ``backbone_int8.onnx``: static int8 (QDQ, per-channel weights) quantization of the backbone,
  calibrated on the site's frames; kept only if onnxruntime runs it faster than fp32 here *and*
  the held-out per-frame accuracy stays within 1 point of fp32's. Both numbers and the decision
  are in meta.json either way.
* ``meta.json``: class list, input size, normalisation, n1/t1/n2/t2, feature size, tensor
  names and shapes, sha256 of every file, training metrics, torch-vs-onnxruntime parity.

The files are written beside their final names and renamed into place, meta.json last, so a
failed export never leaves a meta.json that describes files it did not write.

``python -m models.export bench-set DIR`` writes randomly initialised models at the default and
the paper's configurations for ``roomnav bench perception`` (timing does not depend on weights).
"""

from __future__ import annotations

import argparse
import contextlib
import itertools
import json
import os
import shutil
import sys
import tempfile
import time
import warnings
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Final

import numpy as np
import numpy.typing as npt
import torch

from app.log import get_logger
from app.perception import (
    BACKBONE_FILE,
    BACKBONE_INPUT,
    BACKBONE_INT8_FILE,
    BACKBONE_OUTPUT,
    HEAD_FILE,
    HEAD_INPUTS,
    HEAD_OUTPUT,
    META_FILE,
    META_SCHEMA_VERSION,
    ROOMNET_DIR,
    TRANSIT,
    MemoryTiming,
    PerceptionError,
    RoomNetModel,
    open_session,
    read_map_graph,
    sha256_file,
)
from models.backbones import DEFAULT_INPUT_SIZE, IMAGENET_MEAN, IMAGENET_STD, Backbone, build_backbone
from models.dataset import DataConfig, Drive, load_drive, sample_windows, to_tensor
from models.roomnet import RoomNetHead, RoomNetProbs
from models.train import Checkpoint, load_checkpoint

log = get_logger(__name__)

OPSET: Final = 17
PARITY_TOLERANCE: Final = 1e-3  # max abs difference, probabilities and scale-relative features
INT8_MAX_DROP_POINTS: Final = 1.0  # keep int8 only within 1 accuracy point of fp32


class ExportError(ValueError):
    """The export cannot proceed; the message names the file or option."""


# ------------------------------------------------------------------------------------ graphs


def export_backbone(backbone: Backbone, path: str | Path, input_size: tuple[int, int]) -> None:
    backbone.eval()
    dummy = torch.zeros(1, 3, *input_size)
    with _quiet_exporter():
        torch.onnx.export(
            backbone,
            (dummy,),
            str(path),
            input_names=[BACKBONE_INPUT],
            output_names=[BACKBONE_OUTPUT],
            dynamic_axes={BACKBONE_INPUT: {0: "N"}, BACKBONE_OUTPUT: {0: "N"}},
            opset_version=OPSET,
            dynamo=False,  # the new exporter needs onnxscript (DESIGN: measured facts)
        )


@contextlib.contextmanager
def _quiet_exporter() -> Iterator[None]:
    """The TorchScript exporter's deprecation and tracer warnings say nothing about our graphs;
    the parity check is what tells whether an export is right."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", category=DeprecationWarning)
        warnings.filterwarnings("ignore", category=torch.jit.TracerWarning)
        # About variable-length sequences, which the head never has (parity runs batch 16).
        warnings.filterwarnings("ignore", message="Exporting a model to ONNX with a batch_size other than 1")
        yield


def export_head(head: RoomNetHead, path: str | Path, timing: MemoryTiming) -> None:
    if head.mode != "full":
        raise ExportError(f"only the full RoomNet head is exported, not {head.mode!r}")
    head.eval()
    d = head.feature_dim
    dummy = (
        torch.zeros(1, d),
        torch.zeros(1, timing.n1, d),
        torch.zeros(1, timing.n2, d),
        torch.ones(1, timing.n2),
    )
    # The exporter restores the training flag of the module it is given onto every submodule:
    # an eval-mode wrapper keeps the head in eval (dropout off) after the export.
    with _quiet_exporter():
        torch.onnx.export(
            RoomNetProbs(head).eval(),
            dummy,
            str(path),
            input_names=list(HEAD_INPUTS),
            output_names=[HEAD_OUTPUT],
            dynamic_axes={name: {0: "N"} for name in (*HEAD_INPUTS, HEAD_OUTPUT)},
            opset_version=OPSET,
            dynamo=False,
        )


def _session(path: Path, threads: int) -> Any:
    return open_session(path, threads=threads)  # the runtime's own settings, so timings match the robot's


@torch.no_grad()
def parity(
    backbone: Backbone,
    head: RoomNetHead,
    backbone_path: Path,
    head_path: Path,
    images: npt.NDArray[np.float32],
    timing: MemoryTiming,
    seed: int = 0,
) -> dict[str, float]:
    """Max abs differences torch vs onnxruntime: features (relative to their scale) and probabilities."""
    b_sess, h_sess = _session(backbone_path, 2), _session(head_path, 2)
    f_torch = backbone(torch.from_numpy(images)).numpy()
    f_ort = b_sess.run([BACKBONE_OUTPUT], {BACKBONE_INPUT: images})[0]
    scale = float(np.abs(f_torch).max()) or 1.0
    rng = np.random.default_rng(seed)
    n = 16
    feats = f_torch[rng.integers(0, len(f_torch), size=(n, 1 + timing.n1 + timing.n2))]
    feats = feats + rng.normal(0, 0.1 * scale, size=feats.shape).astype(np.float32)
    cur, short, long = feats[:, 0], feats[:, 1 : 1 + timing.n1], feats[:, 1 + timing.n1 :]
    mask = (rng.random((n, timing.n2)) < 0.7).astype(np.float32)
    p_torch = torch.softmax(head(*(torch.from_numpy(a) for a in (cur, short, long, mask))), -1).numpy()
    p_ort = h_sess.run([HEAD_OUTPUT], dict(zip(HEAD_INPUTS, (cur, short, long, mask), strict=True)))[0]
    return {
        "backbone_max_abs": float(np.abs(f_torch - f_ort).max()),
        "backbone_max_rel": float(np.abs(f_torch - f_ort).max() / scale),
        "head_max_abs": float(np.abs(p_torch - p_ort).max()),
    }


# ------------------------------------------------------------------------------ quantization


class FrameCalibration:
    """onnxruntime's CalibrationDataReader over preprocessed site frames, one per call."""

    def __init__(self, images: npt.NDArray[np.float32]) -> None:
        self._images = images
        self._iter: Iterator[npt.NDArray[np.float32]] = iter(())
        self.rewind()

    def get_next(self) -> dict[str, npt.NDArray[np.float32]] | None:
        image = next(self._iter, None)
        return None if image is None else {BACKBONE_INPUT: image[None]}

    def rewind(self) -> None:
        self._iter = iter(list(self._images))


def quantize_backbone(fp32_path: Path, int8_path: Path, calibration: npt.NDArray[np.float32]) -> None:
    """Static int8, QDQ, per-channel weights, MinMax ranges over the calibration frames.
    (Dynamic quantization makes CNNs 5-12x slower here: DESIGN, measured facts.)"""
    from onnxruntime.quantization import (
        CalibrationDataReader,
        CalibrationMethod,
        QuantFormat,
        QuantType,
        quantize_static,
    )
    from onnxruntime.quantization.shape_inference import quant_pre_process

    class _Reader(FrameCalibration, CalibrationDataReader):
        pass

    with tempfile.TemporaryDirectory(prefix="roomnet-quant-") as tmp:
        prepared = Path(tmp) / "prepared.onnx"
        try:
            quant_pre_process(str(fp32_path), str(prepared), skip_symbolic_shape=False)
        except Exception as exc:  # the optimiser is best effort; quantizing the plain graph also works
            log.warning("quant_pre_process_failed", error=str(exc).splitlines()[0] if str(exc) else repr(exc))
            shutil.copyfile(fp32_path, prepared)
        quantize_static(
            str(prepared),
            str(int8_path),
            _Reader(calibration),
            quant_format=QuantFormat.QDQ,
            per_channel=True,
            activation_type=QuantType.QUInt8,
            weight_type=QuantType.QInt8,
            calibrate_method=CalibrationMethod.MinMax,
        )


def median_ms(path: Path, input_size: tuple[int, int], threads: int, repeats: int) -> float:
    """Median ms of one batch-1 backbone call in onnxruntime (after warm-up)."""
    sess = _session(path, threads)
    x = np.random.default_rng(0).normal(size=(1, 3, *input_size)).astype(np.float32)
    for _ in range(5):
        sess.run([BACKBONE_OUTPUT], {BACKBONE_INPUT: x})
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        sess.run([BACKBONE_OUTPUT], {BACKBONE_INPUT: x})
        times.append(time.perf_counter() - t0)
    return float(np.median(times) * 1e3)


def onnx_accuracy(
    backbone_path: Path,
    head_path: Path,
    drives: Sequence[Drive],
    timing: MemoryTiming,
    threads: int = 2,
) -> float:
    """Per-frame accuracy of the exported pair on labelled frames, with full memories (the robot's view)."""
    b_sess, h_sess = _session(backbone_path, threads), _session(head_path, threads)
    feats = []
    for d in drives:
        for a in range(0, len(d), 64):
            x = to_tensor(d.images[a : a + 64], IMAGENET_MEAN, IMAGENET_STD).numpy()
            feats.append(b_sess.run([BACKBONE_OUTPUT], {BACKBONE_INPUT: x})[0])
    f = np.concatenate(feats)
    w = sample_windows(drives, timing)
    correct = 0
    for a in range(0, len(w), 256):
        r = slice(a, a + 256)
        feeds = {
            "current": f[w.current[r]],
            "short": f[w.short[r]],
            "long": f[w.long[r]],
            "long_mask": w.long_valid[r].astype(np.float32),
        }
        correct += int((h_sess.run([HEAD_OUTPUT], feeds)[0].argmax(1) == w.labels[r]).sum())
    return correct / max(1, len(w))


def int8_decision(
    fp32_ms: float, int8_ms: float, fp32_acc: float | None, int8_acc: float | None
) -> dict[str, Any]:
    """Keep int8 only if it is faster and loses at most INT8_MAX_DROP_POINTS accuracy points."""
    faster = int8_ms < fp32_ms
    if fp32_acc is None or int8_acc is None:
        kept, reason = False, "no held-out labelled frames to measure accuracy on"
    else:
        drop = 100.0 * (fp32_acc - int8_acc)
        close = drop <= INT8_MAX_DROP_POINTS
        kept = faster and close
        reason = (
            f"{'faster' if faster else 'not faster'} ({int8_ms:.2f} vs {fp32_ms:.2f} ms), "
            f"accuracy {100 * int8_acc:.2f} vs {100 * fp32_acc:.2f} % "
            f"({'within' if close else 'more than'} {INT8_MAX_DROP_POINTS:g} point)"
        )
    return {
        "kept": kept,
        "reason": reason,
        "format": "QDQ static, per-channel int8 weights, uint8 activations, MinMax calibration",
        "fp32_ms": round(fp32_ms, 4),
        "int8_ms": round(int8_ms, 4),
        "fp32_accuracy": fp32_acc,
        "int8_accuracy": int8_acc,
        "max_drop_points": INT8_MAX_DROP_POINTS,
    }


# ----------------------------------------------------------------------------------- meta.json


def build_meta(
    *,
    classes: Sequence[str],
    backbone: str,
    input_size: tuple[int, int],
    feature_dim: int,
    timing: MemoryTiming,
    transit_window_s: float,
    files: Mapping[str, Path],
    quantization: Mapping[str, Any],
    parity_result: Mapping[str, float] | None = None,
    training: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    h, w = input_size
    d = feature_dim
    return {
        "schema_version": META_SCHEMA_VERSION,
        "classes": list(classes),
        "transit_class": TRANSIT,
        "backbone": {
            "name": backbone,
            "input_size": [h, w],
            "feature_dim": d,
            "layout": "NCHW float32 RGB, x = (pixel / 255 - mean) / std, area-resized to input_size",
            "mean": list(IMAGENET_MEAN),
            "std": list(IMAGENET_STD),
        },
        "timing": timing.as_dict(),
        "transit_window_s": transit_window_s,
        "head": {
            "mode": "full",
            "inputs": {
                "current": ["N", d],
                "short": ["N", timing.n1, d],
                "long": ["N", timing.n2, d],
                "long_mask": ["N", timing.n2],
            },
            "output": {HEAD_OUTPUT: ["N", len(classes)]},
        },
        "tensors": {"backbone": {BACKBONE_INPUT: ["N", 3, h, w], BACKBONE_OUTPUT: ["N", d]}},
        "hashes": {name: sha256_file(p) for name, p in files.items()},  # what load and `map check` verify
        "bytes": {name: p.stat().st_size for name, p in files.items()},
        "quantization": dict(quantization),
        "parity": dict(parity_result or {}),
        "training": dict(training or {}),
        "created": datetime.now(UTC).isoformat(timespec="seconds"),
        "exporter": {"torch": torch.__version__, "opset": OPSET},
    }


def _write_json(path: Path, doc: Mapping[str, Any]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
    os.replace(tmp, path)


# --------------------------------------------------------------------------------- the export


@dataclass(frozen=True, slots=True)
class ExportResult:
    roomnet_dir: Path
    meta: Mapping[str, Any]


def _drives_from_split(
    entries: Sequence[Mapping[str, Any]], classes: Sequence[str], cfg: DataConfig, what: str
) -> list[Drive]:
    drives = []
    for e in entries:
        path = Path(e["path"])
        if not path.is_file():
            raise ExportError(f"{path}: the {what} recording of the training run is gone (pass --recordings)")
        d = load_drive(path, classes, cfg)
        if "frames" in e:
            a, b = e["frames"]
            d = d.segment(int(a), int(b), f"[{what}]")
        drives.append(d)
    return drives


def export(
    map_dir: str | Path,
    run_dir: str | Path | None = None,
    *,
    recordings: Sequence[str | Path] = (),
    quantize: bool = True,
    calibration_frames: int = 64,
    threads: int = 2,
) -> ExportResult:
    """Export the run in ``run_dir`` (default ``MAP/roomnet/train``) into ``MAP/roomnet/``.

    Calibration frames come from the run's training recordings and the int8 accuracy check from
    its held-out ones, or both from ``recordings`` when given.
    """
    map_dir = Path(map_dir)
    out = map_dir / ROOMNET_DIR
    run = Path(run_dir) if run_dir is not None else out / "train"
    ckpt: Checkpoint = load_checkpoint(run)
    torch.set_num_threads(threads)
    try:
        graph = read_map_graph(map_dir)
    except PerceptionError as exc:
        raise ExportError(str(exc)) from None
    if [*graph.rooms, TRANSIT] != list(ckpt.classes):
        raise ExportError(
            f"{graph.path}: rooms {list(graph.rooms)} differ from the classes the run in {run} was "
            f"trained on {list(ckpt.classes[:-1])}: train again for this map"
        )
    if "full" not in ckpt.heads:
        raise ExportError(f"{run}: the checkpoint has no full RoomNet head")
    cfg = ckpt.config
    size, timing = cfg.size, cfg.timing
    data_cfg = cfg.data()
    if recordings:
        calib_drives = val_drives = [load_drive(p, ckpt.classes, data_cfg) for p in recordings]
    else:
        split = ckpt.meta.get("split", {})
        calib_drives = _drives_from_split(split.get("train", []), ckpt.classes, data_cfg, "train")
        val_drives = _drives_from_split(split.get("val", []), ckpt.classes, data_cfg, "val")
    calib_images = _calibration_images(calib_drives, calibration_frames)
    backbone, head = ckpt.backbone, ckpt.heads["full"]

    out.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=".export-", dir=out))
    try:
        b_path, h_path, q_path = staging / BACKBONE_FILE, staging / HEAD_FILE, staging / BACKBONE_INT8_FILE
        export_backbone(backbone, b_path, size)
        export_head(head, h_path, timing)
        par = parity(backbone, head, b_path, h_path, calib_images[:8], timing)
        log.info("export_parity", **{k: f"{v:.2e}" for k, v in par.items()})
        if par["backbone_max_rel"] > PARITY_TOLERANCE or par["head_max_abs"] > PARITY_TOLERANCE:
            raise ExportError(f"{run}: onnxruntime and torch disagree after export: {par}")
        files = {BACKBONE_FILE: b_path, HEAD_FILE: h_path}
        if quantize:
            quantize_backbone(b_path, q_path, calib_images)
            fp32_ms = median_ms(b_path, size, threads, 50)
            int8_ms = median_ms(q_path, size, threads, 50)
            has_val = any(d.labelled.size for d in val_drives)
            fp32_acc = onnx_accuracy(b_path, h_path, val_drives, timing, threads) if has_val else None
            int8_acc = onnx_accuracy(q_path, h_path, val_drives, timing, threads) if has_val else None
            quant = int8_decision(fp32_ms, int8_ms, fp32_acc, int8_acc)
            quant["calibration_frames"] = len(calib_images)
            if quant["kept"]:
                files[BACKBONE_INT8_FILE] = q_path
            log.info("export_int8", **{k: v for k, v in quant.items() if k != "format"})
        else:
            quant = {"kept": False, "reason": "not quantized (--no-quantize)"}
        training = {
            "run": str(run),
            "metrics": ckpt.meta.get("metrics", {}),
            "split": ckpt.meta.get("split", {}),
            "config": ckpt.meta.get("config", {}),
        }
        meta = build_meta(
            classes=ckpt.classes,
            backbone=cfg.backbone,
            input_size=size,
            feature_dim=backbone.feature_dim,
            timing=timing,
            transit_window_s=cfg.transit_window_s,
            files={name: p for name, p in files.items()},
            quantization=quant,
            parity_result=par,
            training=training,
        )
        for name, p in files.items():
            os.replace(p, out / name)
        if BACKBONE_INT8_FILE not in files:
            (out / BACKBONE_INT8_FILE).unlink(missing_ok=True)  # an old int8 file must not outlive its meta
        _write_json(out / META_FILE, meta)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    RoomNetModel(out, threads=threads)  # the robot's own checks, before anyone relies on the files
    log.info("export_done", out=str(out), int8_kept=quant["kept"])
    return ExportResult(out, meta)


def _calibration_images(drives: Sequence[Drive], count: int) -> npt.NDArray[np.float32]:
    """``count`` frames spread evenly over the drives, preprocessed as on the robot."""
    images = np.concatenate([d.images for d in drives]) if drives else np.zeros((0, 1, 1, 3), np.uint8)
    if len(images) == 0:
        raise ExportError("no site frames to calibrate the int8 backbone on (pass --recordings)")
    pick = np.unique(np.linspace(0, len(images) - 1, num=min(count, len(images))).round().astype(int))
    return to_tensor(images[pick], IMAGENET_MEAN, IMAGENET_STD).numpy()


# ---------------------------------------------------------------------------------- bench set


def write_map(
    map_dir: str | Path,
    rooms: Sequence[str],
    edges: Sequence[tuple[str, str]] | None = None,
    image_size: tuple[int, int] = (48, 64),
) -> Path:
    """A valid map directory (app.topomap's format) with random images: for tests and benchmarks.

    ``edges`` default to a corridor: each room joined both ways to the next one."""
    from app.topomap import CameraModel, MapImage, Room, RoomGraph, TopoMap, TransitEdge, save_map

    h, w = image_size
    rng = np.random.default_rng(0)
    images: dict[str, MapImage] = {}
    pixels: dict[str, npt.NDArray[np.uint8]] = {}

    def image(room: str, t: float) -> str:
        image_id = f"img-{len(images) + 1:04d}"
        pixels[image_id] = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
        images[image_id] = MapImage(
            image_id, f"images/{image_id}.png", "", room, t, "synthetic", w, h, 0, 0.0
        )
        return image_id

    if edges is None:
        edges = [e for a, b in itertools.pairwise(rooms) for e in ((a, b), (b, a))]
    graph = RoomGraph(
        CameraModel(w, h, 0.8 * w, 0.8 * w, w / 2.0, h / 2.0),
        tuple(Room(r, (image(r, float(i)),)) for i, r in enumerate(rooms)),
        tuple(TransitEdge(a, b, (image(a, 0.0), image(b, 1.0)), 1.0) for a, b in edges),
        images,
        created="synthetic",
    )
    save_map(TopoMap(graph, None, pixels), map_dir, overwrite=True)
    return Path(map_dir)


def write_site_models(
    map_dir: Path,
    backbone: Backbone,
    head: RoomNetHead,
    rooms: Sequence[str],
    input_size: tuple[int, int],
    timing: MemoryTiming,
    *,
    int8_calibration: npt.NDArray[np.float32] | None = None,
    quantization: Mapping[str, Any] | None = None,
) -> Path:
    """A map folder (chain graph over ``rooms``) with models exported from given torch modules.

    For benchmarks and tests: no training, no recordings. With ``int8_calibration`` the int8
    backbone is written and marked kept (``quantization`` overrides the record)."""
    write_map(map_dir, rooms)
    out = map_dir / ROOMNET_DIR
    out.mkdir(exist_ok=True)
    files = {BACKBONE_FILE: out / BACKBONE_FILE, HEAD_FILE: out / HEAD_FILE}
    export_backbone(backbone, files[BACKBONE_FILE], input_size)
    export_head(head, files[HEAD_FILE], timing)
    quant: dict[str, Any] = {"kept": False, "reason": "not quantized"}
    if int8_calibration is not None:
        files[BACKBONE_INT8_FILE] = out / BACKBONE_INT8_FILE
        quantize_backbone(files[BACKBONE_FILE], files[BACKBONE_INT8_FILE], int8_calibration)
        quant = {"kept": True, "reason": "written without measuring (bench or test set)"}
    if quantization is not None:
        quant = dict(quantization)
    meta = build_meta(
        classes=[*rooms, TRANSIT],
        backbone=backbone.name,
        input_size=input_size,
        feature_dim=backbone.feature_dim,
        timing=timing,
        transit_window_s=0.5,
        files=files,
        quantization=quant,
    )
    _write_json(out / META_FILE, meta)
    return map_dir


BENCH_ROOMS: Final = tuple(f"room-{i}" for i in range(1, 9))  # warehouse-8 has eight rooms


def write_bench_set(out_dir: str | Path, seed: int = 0) -> dict[str, Path]:
    """Random-weight maps: ``default`` (small backbone at its default size, fp32 + int8) and
    ``paper`` (VGG-16 at 224x224, fp32), both with the full head and the default timing."""
    torch.manual_seed(seed)
    torch.set_num_threads(2)
    out = Path(out_dir)
    timing = MemoryTiming()
    maps = {}
    for name, backbone_name, int8 in (("default", "small", True), ("paper", "vgg16", False)):
        backbone = build_backbone(backbone_name).eval()
        size = DEFAULT_INPUT_SIZE[backbone_name]
        head = RoomNetHead(backbone.feature_dim, len(BENCH_ROOMS) + 1).eval()
        calib = np.random.default_rng(seed).normal(size=(8, 3, *size)).astype(np.float32) if int8 else None
        maps[name] = write_site_models(
            out / name, backbone, head, BENCH_ROOMS, size, timing, int8_calibration=calib
        )
    return maps


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m models.export")
    sub = p.add_subparsers(dest="action", required=True)
    b = sub.add_parser("bench-set", help="random-weight models for `roomnav bench perception`")
    b.add_argument("out", type=Path)
    args = p.parse_args(argv)
    maps = write_bench_set(args.out)
    sys.stdout.write(json.dumps({k: str(v) for k, v in maps.items()}) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
