"""ONNX export: torch vs onnxruntime parity for both graphs, meta.json, the int8 keep/drop
decision recorded with its numbers, refusal of a map whose rooms differ; and (slow) the whole
train -> export -> eval rooms path on the synthetic site through the CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest
import torch
from test_models import ROOMS, make_site, tiny_config

from app import cli
from app.perception import BACKBONE_INT8_FILE, TRANSIT, MemoryTiming, Perception, sha256_file
from models.backbones import SmallBackbone, VGG16Backbone
from models.export import (
    ExportError,
    export,
    export_backbone,
    export_head,
    int8_decision,
    parity,
    write_map,
)
from models.roomnet import RoomNetHead

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[Path], Path]:
    from models.train import train

    root = tmp_path_factory.mktemp("site")
    site, recs = make_site(root, drives=2, seconds=4.0)
    result = train(site, recs, tiny_config(), out_dir=root / "run")
    return site, recs, result.out_dir


def _session(path: Path) -> ort.InferenceSession:
    return ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])


@pytest.mark.parametrize("backbone", [SmallBackbone, VGG16Backbone])
def test_backbone_and_head_parity_torch_vs_onnxruntime(tmp_path: Path, backbone: type) -> None:
    torch.manual_seed(0)
    net = backbone().eval()
    size = (48, 64)
    timing = MemoryTiming()
    head = RoomNetHead(net.feature_dim, 4).eval()
    export_backbone(net, tmp_path / "b.onnx", size)
    export_head(head, tmp_path / "h.onnx", timing)
    assert not head.training  # the exporter must not leave dropout on

    x = np.random.default_rng(0).normal(size=(3, 3, *size)).astype(np.float32)  # batch 3: dynamic axis
    with torch.no_grad():
        want = net(torch.from_numpy(x)).numpy()
    got = _session(tmp_path / "b.onnx").run(["feature"], {"image": x})[0]
    assert got.shape == (3, net.feature_dim)
    assert np.abs(got - want).max() <= 1e-4 * max(1.0, float(np.abs(want).max()))

    result = parity(net, head, tmp_path / "b.onnx", tmp_path / "h.onnx", x, timing)
    assert result["backbone_max_rel"] < 1e-4 and result["head_max_abs"] < 1e-5
    sess = _session(tmp_path / "h.onnx")
    assert [i.name for i in sess.get_inputs()] == ["current", "short", "long", "long_mask"]
    assert sess.get_inputs()[1].shape[1:] == [timing.n1, net.feature_dim]


def test_int8_decision_rule() -> None:
    assert int8_decision(2.0, 1.0, 0.95, 0.945)["kept"]  # faster, 0.5 point lower
    assert not int8_decision(2.0, 1.0, 0.95, 0.935)["kept"]  # 1.5 points lower
    assert not int8_decision(1.0, 2.0, 0.95, 0.95)["kept"]  # slower
    assert not int8_decision(2.0, 1.0, None, None)["kept"]  # nothing to measure accuracy on


def test_export_writes_meta_and_records_the_int8_decision(trained: tuple[Path, list[Path], Path]) -> None:
    site, _, run = trained
    result = export(site, run, calibration_frames=16, threads=1)
    folder = site / "roomnet"
    meta = json.loads((folder / "meta.json").read_text())
    assert meta == json.loads(json.dumps(result.meta))
    assert meta["classes"] == [*ROOMS, TRANSIT]
    assert meta["backbone"]["input_size"] == [48, 64] and meta["backbone"]["feature_dim"] == 256
    assert meta["timing"] == {"n1": 8, "t1": 0.25, "n2": 8, "t2": 2.0}
    assert meta["parity"]["head_max_abs"] < 1e-4
    q = meta["quantization"]
    for key in ("kept", "reason", "fp32_ms", "int8_ms", "fp32_accuracy", "int8_accuracy"):
        assert key in q
    assert q["fp32_ms"] > 0 and q["int8_ms"] > 0 and 0 <= q["int8_accuracy"] <= 1
    assert q["kept"] == (BACKBONE_INT8_FILE in meta["hashes"]) == (folder / BACKBONE_INT8_FILE).is_file()
    for name, digest in meta["hashes"].items():
        assert sha256_file(folder / name) == digest
    assert not list(folder.glob(".export-*"))  # the staging folder is gone

    p = Perception.load(site, threads=1)
    assert p.classes == (*ROOMS, TRANSIT)
    if q["kept"]:
        assert Perception.load(site, threads=1, precision="int8").model.precision == "int8"


def test_export_refuses_a_map_with_other_rooms(
    trained: tuple[Path, list[Path], Path], tmp_path: Path
) -> None:
    _, recs, run = trained
    other = write_map(tmp_path / "other", ["dock", "office", "aisle"])
    with pytest.raises(ExportError, match=r"other/map\.json: rooms \['dock', 'office', 'aisle'\] differ"):
        export(other, run, recordings=recs, quantize=False)


@pytest.mark.slow
def test_train_export_eval_end_to_end_through_the_cli(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    site, recs = make_site(tmp_path, drives=3, seconds=8.0)
    args = ["train", str(site), *map(str, recs), "--input-size", "48x64", "--epochs", "6"]
    assert cli.main([*args, "--head-epochs", "6", "--feature-copies", "1", "--threads", "2"]) == 0
    out = capsys.readouterr().out
    assert "full" in out and "single" in out and "report:" in out
    report = json.loads((site / "roomnet" / "train" / "report.json").read_text())
    assert report["models"]["full"]["accuracy"] >= report["models"]["single"]["accuracy"] - 0.02

    assert cli.main(["export", str(site), "--calibration-frames", "16"]) == 0
    assert "int8 backbone:" in capsys.readouterr().out
    held_out = report["data"]["val"]["recordings"]
    val = [r for r in recs if r.stem in held_out]
    assert (
        cli.main(["eval", "rooms", str(site), *map(str, val), "--json", "--out", str(tmp_path / "ev")]) == 0
    )
    result = json.loads(capsys.readouterr().out)
    assert result["head"]["accuracy"] > 0.8
    assert result["belief"]["accuracy"] > 0.9
    assert abs(result["head"]["accuracy"] - report["models"]["full"]["accuracy"]) < 0.05
    assert (tmp_path / "ev" / "confusion.png").is_file()
