"""RoomNet in PyTorch: VGG-16 as torchvision's, its state dict from a file, the small backbone at
two sizes, the head's ablations, windows from timestamps, labels with transit, augmentation,
deterministic training and its report. Also the synthetic site the other RoomNet tests use."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pytest
import torch
from torch import nn

from app.perception import TRANSIT, FeatureMemory, MemoryTiming, frame_labels, window_indices
from app.recording import RecordingWriter
from hal.types import Frame, Intrinsics
from models.backbones import (
    VGG16_CONV_INDICES,
    BackboneError,
    SmallBackbone,
    VGG16Backbone,
    build_backbone,
    count_parameters,
)
from models.dataset import AugmentConfig, DataConfig, augment, load_drive, sample_windows, split_drives
from models.roomnet import HEAD_MODES, RoomNet, RoomNetHead

if TYPE_CHECKING:
    from models.train import TrainConfig

torch.set_num_threads(1)  # two shared cores on the build machine

# ------------------------------------------------------------------------- the synthetic site

W, H = 64, 48
ROOMS = ("dock", "aisle", "office")
CORRIDOR = (("dock", "aisle"), ("aisle", "dock"), ("aisle", "office"), ("office", "aisle"))


def panorama(room: int, width: int = 480) -> np.ndarray:
    """A room as a strip of coloured blocks on its own wall colour; the camera pans along it."""
    rng = np.random.default_rng(100 + room)
    pano = np.zeros((H, width, 3), np.uint8)
    pano[:] = rng.integers(40, 215, size=3)
    for _ in range(40):
        x, y = int(rng.integers(0, width - 12)), int(rng.integers(0, H - 12))
        w, h = int(rng.integers(6, 24)), int(rng.integers(6, 24))
        pano[y : y + h, x : x + w] = rng.integers(0, 255, size=3)
    return pano


def write_drive(
    path: Path,
    plan: Sequence[tuple[int, float]],
    *,
    fps: float = 10.0,
    seed: int = 0,
    t0: float = 1.0,
    variant: str = "",
) -> Path:
    """A labelled recording: ``plan`` is (room index, seconds) in driving order."""
    rng = np.random.default_rng(seed)
    intr = Intrinsics(W, H, 50.0, 50.0, W / 2, H / 2)
    meta = {"clock": "sim", **({"variant": variant} if variant else {})}
    t, n = t0, 0
    with RecordingWriter(path, metadata=meta, wall_clock=None) as w:
        for room, secs in plan:
            w.write_label(t, ROOMS[room], "sim")
            pano = panorama(room)
            steps = int(secs * fps)
            for i in range(steps):
                x = int(i / max(1, steps) * (pano.shape[1] - W))
                img = pano[:, x : x + W].astype(np.float64) + rng.integers(-12, 13, size=(H, W, 3))
                if variant == "dim":
                    img *= 0.6
                w.write_frame(Frame(t, n, np.clip(img, 0, 255).astype(np.uint8), intr))
                t += 1.0 / fps
                n += 1
    return path


def make_site(root: Path, drives: int = 3, seconds: float = 8.0) -> tuple[Path, list[Path]]:
    """A map (dock - aisle - office corridor) and labelled drives dock -> aisle -> office -> aisle."""
    from models.export import write_map

    site = write_map(root / "map", ROOMS, CORRIDOR)
    plan = [(0, seconds), (1, seconds), (2, seconds), (1, seconds * 0.75)]
    recs = [write_drive(root / f"drive{i}.mcap", plan, seed=i) for i in range(drives)]
    return site, recs


def tiny_config(**changes: Any) -> TrainConfig:
    from models.train import TrainConfig, with_overrides

    base = TrainConfig(
        input_size=(H, W), backbone_epochs=2, head_epochs=2, feature_copies=1, threads=1, batch_size=32
    )
    return with_overrides(base, **changes)


# ----------------------------------------------------------------------------------- backbones


def test_vgg16_layers_match_torchvision_features() -> None:
    vgg = VGG16Backbone()
    layers = list(vgg.features)
    assert len(layers) == 31
    convs = [i for i, m in enumerate(layers) if isinstance(m, nn.Conv2d)]
    pools = [i for i, m in enumerate(layers) if isinstance(m, nn.MaxPool2d)]
    assert convs == list(VGG16_CONV_INDICES) == [0, 2, 5, 7, 10, 12, 14, 17, 19, 21, 24, 26, 28]
    assert pools == [4, 9, 16, 23, 30]
    assert all(isinstance(layers[i + 1], nn.ReLU) for i in convs)
    widths = [layers[i].out_channels for i in convs]
    assert widths == [64, 64, 128, 128, 256, 256, 256, 512, 512, 512, 512, 512, 512]
    assert all(layers[i].kernel_size == (3, 3) and layers[i].padding == (1, 1) for i in convs)
    assert count_parameters(vgg) == 14_714_688
    assert vgg.feature_dim == 512


def _torchvision_layout(features: nn.Sequential) -> dict[str, torch.Tensor]:
    """A state dict as torchvision's vgg16() saves it: features.N.* plus the classifier's keys
    (tiny stand-ins here: the loader must ignore them whatever their size)."""
    state = {f"features.{k}": v.clone() for k, v in features.state_dict().items()}
    for i in (0, 3, 6):
        state[f"classifier.{i}.weight"] = torch.zeros(4, 4)
        state[f"classifier.{i}.bias"] = torch.zeros(4)
    return state


def test_vgg16_loads_a_torchvision_state_dict_from_a_file(tmp_path: Path) -> None:
    torch.manual_seed(7)
    reference = VGG16Backbone().eval()
    path = tmp_path / "vgg16-397923af.pth"
    torch.save(_torchvision_layout(reference.features), path)
    assert sorted(torch.load(path, weights_only=True))[:3] == [
        "classifier.0.bias",
        "classifier.0.weight",
        "classifier.3.bias",
    ]

    loaded = build_backbone("vgg16", path).eval()
    assert isinstance(loaded, VGG16Backbone)  # build_backbone is typed to return any Backbone
    for (k, a), b in zip(
        reference.features.state_dict().items(), loaded.features.state_dict().values(), strict=True
    ):
        assert torch.equal(a, b), k
    x = torch.randn(1, 3, 32, 32)
    with torch.no_grad():
        assert torch.equal(reference(x), loaded(x))

    bare = tmp_path / "features-only.pth"  # vgg16().features.state_dict(): keys "0.weight", ...
    torch.save(reference.features.state_dict(), bare)
    from_bare = build_backbone("vgg16", bare)
    assert isinstance(from_bare, VGG16Backbone)
    got, want = from_bare.features[28], reference.features[28]
    assert isinstance(got, nn.Conv2d) and isinstance(want, nn.Conv2d)  # nn.Sequential items are Modules
    assert torch.equal(got.weight, want.weight)


def test_vgg16_weights_problems_name_the_file(tmp_path: Path) -> None:
    with pytest.raises(BackboneError, match=r"nope\.pth: no such"):
        build_backbone("vgg16", tmp_path / "nope.pth")
    junk = tmp_path / "junk.pth"
    junk.write_bytes(b"not a torch file")
    with pytest.raises(BackboneError, match=r"junk\.pth: not a torch state dict"):
        build_backbone("vgg16", junk)
    state = _torchvision_layout(VGG16Backbone().features)
    state["features.28.weight"] = torch.zeros(512, 256, 3, 3)
    wrong = tmp_path / "wrong.pth"
    torch.save(state, wrong)
    with pytest.raises(BackboneError, match=r"wrong.pth: features.28.weight has shape \(512, 256, 3, 3\)"):
        build_backbone("vgg16", wrong)
    del state["features.0.bias"]
    torch.save(state, wrong)
    with pytest.raises(BackboneError, match=r"missing features\.0\.bias"):
        build_backbone("vgg16", wrong)
    with pytest.raises(BackboneError, match="unknown backbone 'resnet'"):
        build_backbone("resnet")


@pytest.mark.parametrize("size", [(96, 128), (120, 160)])
def test_small_backbone_runs_at_two_input_sizes(size: tuple[int, int]) -> None:
    net = SmallBackbone().eval()
    with torch.no_grad():
        out = net(torch.randn(2, 3, *size))
    assert out.shape == (2, net.feature_dim) == (2, 256)
    assert count_parameters(net) < 200_000


def test_head_modes_and_the_complete_model_shapes() -> None:
    torch.manual_seed(0)
    d, c, n1, n2, b = 32, 4, 8, 6, 3
    inputs = (torch.randn(b, d), torch.randn(b, n1, d), torch.randn(b, n2, d), torch.ones(b, n2))
    for mode in HEAD_MODES:
        head = RoomNetHead(d, c, mode=mode, hidden=16).eval()
        assert head(*inputs).shape == (b, c)
    # An all-empty long bank (first frame after start-up) gives finite logits, not NaN.
    full = RoomNetHead(d, c, hidden=16).eval()
    assert torch.isfinite(full(*inputs[:3], torch.zeros(b, n2))).all()

    backbone = SmallBackbone().eval()
    net = RoomNet(backbone, RoomNetHead(backbone.feature_dim, c, hidden=16)).eval()
    cur, short, long = torch.randn(b, 3, 32, 40), torch.randn(b, n1, 3, 32, 40), torch.randn(b, n2, 3, 32, 40)
    mask = torch.ones(b, n2)
    with torch.no_grad():
        logits = net(cur, short, long, mask)
        split = net.head(
            backbone(cur),
            backbone(short.flatten(0, 1)).view(b, n1, -1),
            backbone(long.flatten(0, 1)).view(b, n2, -1),
            mask,
        )
    assert logits.shape == (b, c)
    assert torch.allclose(logits, split, atol=1e-5)
    with pytest.raises(ValueError, match="unknown head mode"):
        RoomNetHead(d, c, mode="gru")


# ------------------------------------------------------------------------------------- windows


def test_windows_follow_the_timing_by_timestamps() -> None:
    timing = MemoryTiming(n1=4, t1=0.25, n2=3, t2=2.0)
    rng = np.random.default_rng(0)
    ts = np.cumsum(rng.uniform(0.05, 0.15, size=200)) + 100.0  # ~10 fps with jitter
    ts = np.delete(ts, [50, 51, 52])  # dropped frames
    now = np.array([5, 60, 150])
    w = window_indices(ts, now, timing)
    for row, i in enumerate(now):
        t_now = ts[i]
        assert w.short[row, -1] == i  # the newest short-term slot is the current frame
        targets = [("short", t_now - k * timing.t1) for k in range(timing.n1 - 1, -1, -1)]
        targets += [("long", t_now - k * timing.t2) for k in range(timing.n2, 0, -1)]
        picks = list(w.short[row]) + list(w.long[row])
        valid = list(w.short_valid[row]) + list(w.long_valid[row])
        for (_, target), j, ok in zip(targets, picks, valid, strict=True):
            if ok:  # the latest frame at or before the slot's time
                assert ts[j] <= target + 1e-6 and (j + 1 >= ts.size or ts[j + 1] > target + 1e-6)
            else:  # before the first frame: repeat the oldest available
                assert target < ts[0] and j == 0
    assert not w.long_valid[0].any() and w.long_valid[2].all()  # start-up vs a full bank
    # A history cut at frame 140 (start-up at that time): slots before it repeat frame 140.
    cut = window_indices(ts, 150, timing, first=140)
    assert set(cut.long[0]) == {140} and not cut.long_valid[0].any()
    assert cut.short[0].min() >= 140


def test_feature_memory_gives_the_training_windows() -> None:
    timing = MemoryTiming(n1=4, t1=0.25, n2=3, t2=1.0)
    ts = np.round(np.cumsum(np.full(120, 0.1)) + 0.03 * np.sin(np.arange(120)), 4)
    feats = np.arange(120, dtype=np.float32)[:, None] * np.ones((1, 2), np.float32)
    memory = FeatureMemory(timing, 2)
    for i in range(120):
        memory.add(float(ts[i]), feats[i])
        short, long, mask = memory.window()
        w = window_indices(ts[: i + 1], i, timing)
        assert np.array_equal(short[:, 0], feats[w.short[0], 0])
        assert np.array_equal(long[:, 0], feats[w.long[0], 0])
        assert np.array_equal(mask, w.long_valid[0].astype(np.float32))
    assert len(memory) <= timing.horizon_s / 0.1 + 3  # pruned to the horizon


def test_frame_labels_transit_window_and_unlabelled() -> None:
    classes = ["dock", "aisle", TRANSIT]
    ts = np.arange(0.0, 10.0, 0.1)
    labels = [(0.0, "dock"), (4.0, "aisle"), (7.0, ""), (8.0, "dock")]
    y = frame_labels(ts, labels, classes, transit_window_s=0.5)
    at = {round(t, 1): int(v) for t, v in zip(ts, y, strict=True)}
    assert at[3.4] == 0 and at[3.5] == 2 and at[4.5] == 2 and at[4.6] == 1  # +-0.5 s around 4.0
    assert at[7.0] == -1 and at[7.9] == -1  # unlabelled; no transit from or to "unlabelled"
    assert at[8.0] == 0 and at[8.3] == 0
    with pytest.raises(ValueError, match="'lab' is not in the map's rooms"):
        frame_labels(ts, [(0.0, "lab")], classes, 0.5)


def test_drive_loading_windows_and_split(tmp_path: Path) -> None:
    rec = write_drive(tmp_path / "d.mcap", [(0, 3.0), (1, 3.0)], variant="dim")
    drive = load_drive(rec, [*ROOMS, TRANSIT], DataConfig(input_size=(24, 32)))
    assert drive.images.shape == (60, 24, 32, 3) and drive.variant == "dim"
    assert np.all(np.diff(drive.timestamps) >= 0.1 - 1e-6)
    assert set(drive.labels.tolist()) == {0, 1, 3}  # dock, aisle, transit around 4.0 s
    timing = MemoryTiming(n1=4, t1=0.25, n2=3, t2=1.0)
    full = sample_windows([drive], timing)
    assert len(full) == 60
    cut = sample_windows([drive], timing, np.random.default_rng(0), partial_p=1.0)
    assert (~cut.long_valid).sum() > (~full.long_valid).sum()  # start-up windows with empty slots
    train, val = split_drives([drive], 0.25, seed=0)
    assert len(train[0]) == 45 and len(val[0]) == 15 and val[0].timestamps[0] > train[0].timestamps[-1]


def test_augment_is_deterministic_and_changes_the_image() -> None:
    img = panorama(0)[:, :W].copy()
    a = augment(img, np.random.default_rng(3), AugmentConfig(occlude_p=1.0, blur_p=1.0))
    b = augment(img, np.random.default_rng(3), AugmentConfig(occlude_p=1.0, blur_p=1.0))
    assert a.shape == img.shape and a.dtype == np.uint8
    assert np.array_equal(a, b)
    assert np.abs(a.astype(int) - img.astype(int)).mean() > 3


# ------------------------------------------------------------------------------------ training


def _arrays(run: Path) -> dict[str, np.ndarray]:
    with np.load(run / "checkpoint.npz", allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def test_training_is_deterministic_and_reports_the_ablations(tmp_path: Path) -> None:
    from models.train import load_checkpoint, train

    site, recs = make_site(tmp_path, drives=2, seconds=4.0)
    cfg = tiny_config(backbone_epochs=1, head_epochs=1, seed=5)
    a = train(site, recs, cfg, out_dir=tmp_path / "a")
    b = train(site, recs, cfg, out_dir=tmp_path / "b")
    wa, wb = _arrays(a.out_dir), _arrays(b.out_dir)
    assert sorted(wa) == sorted(wb)
    assert {k.split("/")[1] for k in wa if k.startswith("head/")} == set(HEAD_MODES)
    assert all(np.array_equal(wa[k], wb[k]) for k in wa)
    other = train(site, recs, tiny_config(backbone_epochs=1, head_epochs=1, seed=6), out_dir=tmp_path / "c")
    wc = _arrays(other.out_dir)
    assert not all(np.array_equal(wa[k], wc[k]) for k in wa)

    report = json.loads((a.out_dir / "report.json").read_text())
    assert set(report["models"]) == {*HEAD_MODES, "full+graph"}
    for m in report["models"].values():
        assert 0.0 <= m["accuracy"] <= 1.0 and 0.0 <= m["macro_f1"] <= 1.0
        assert set(m["accuracy_by_variant"]) == {"base"}
    assert np.asarray(report["models"]["full"]["confusion"]).shape == (4, 4)
    assert (a.out_dir / "confusion.png").stat().st_size > 1000
    md = (a.out_dir / "report.md").read_text()
    assert "single-frame (backbone + linear)" in md and "RoomNet (LSTM + attention)" in md

    ckpt = load_checkpoint(a.out_dir)
    assert ckpt.classes == (*ROOMS, TRANSIT) and set(ckpt.heads) == set(HEAD_MODES)
    assert torch.equal(
        ckpt.backbone.state_dict()["features.0.weight"], torch.from_numpy(wa["backbone/features.0.weight"])
    )


def test_frozen_vgg16_trains_the_heads_only(tmp_path: Path) -> None:
    from models.train import load_checkpoint, train

    torch.manual_seed(3)
    weights = tmp_path / "vgg16-397923af.pth"
    torch.save(_torchvision_layout(VGG16Backbone().features), weights)
    site, recs = make_site(tmp_path, drives=2, seconds=3.0)
    cfg = tiny_config(backbone="vgg16", backbone_weights=str(weights), input_size=(32, 48), head_epochs=1)
    result = train(site, recs, cfg, out_dir=tmp_path / "run")
    assert result.report["backbone"]["trained"] is False and result.report["backbone"]["stage1"] is None
    assert result.report["backbone"]["feature_dim"] == 512
    saved = torch.load(weights, weights_only=True)
    ckpt = load_checkpoint(tmp_path / "run")
    for k, v in ckpt.backbone.state_dict().items():  # frozen, as in the paper: the file's weights
        assert torch.equal(v, saved[k]), k


def test_ablations_on_other_recordings_reproduce_the_report(tmp_path: Path) -> None:
    """`roomnav eval ablations` scores a run's heads as the report does: on the run's own held-out
    recording it gives the report's numbers, for every model."""
    from models.ablation import ablation_text, evaluate_run
    from models.train import train

    site, recs = make_site(tmp_path, drives=3, seconds=4.0)
    run = train(site, recs[:2], tiny_config(backbone_epochs=1, head_epochs=1), val_recordings=[recs[2]])
    result = evaluate_run(site, [recs[2]], threads=1)
    assert set(result["models"]) == {*HEAD_MODES, "full+graph"}
    for name, m in run.report["models"].items():
        assert result["models"][name]["accuracy"] == pytest.approx(m["accuracy"]), name
        assert result["models"][name]["confusion"] == m["confusion"], name
    assert set(result["per_recording"]) == {recs[2].stem}
    text = ablation_text(result)
    assert "single-frame (backbone + linear)" in text and "base" in text


def test_heads_retrain_on_the_backbone_of_another_run(tmp_path: Path) -> None:
    from models.train import TrainError, load_checkpoint, train

    site, recs = make_site(tmp_path, drives=2, seconds=4.0)
    first = train(site, recs, tiny_config(backbone_epochs=1, head_epochs=1), out_dir=tmp_path / "a")
    again = train(
        site,
        recs,
        tiny_config(head_epochs=2, backbone_from=str(first.out_dir)),
        out_dir=tmp_path / "b",
    )
    a, b = load_checkpoint(first.out_dir), load_checkpoint(again.out_dir)
    for k, v in a.backbone.state_dict().items():
        assert torch.equal(v, b.backbone.state_dict()[k]), k
    assert again.report["backbone"]["stage1"]["from"] == str(first.out_dir)
    assert "reused, frozen here" in (again.out_dir / "report.md").read_text()
    with pytest.raises(TrainError, match=r"a: its backbone is small at \(48, 64\), this run wants small"):
        train(
            site,
            recs,
            tiny_config(input_size=(32, 48), backbone_from=str(first.out_dir)),
            out_dir=tmp_path / "c",
        )
