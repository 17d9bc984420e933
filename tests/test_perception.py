"""The onnxruntime runtime: the graph constraint (no jump to a non-adjacent room in one step,
transit holds the belief near its room), C_t as the paper writes it, a drive through the runtime,
every refusal at load naming its file, no torch on the robot, and `roomnav bench perception`."""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from test_models import ROOMS, make_site, tiny_config, write_drive

from app import cli
from app.perception import (
    TRANSIT,
    Consistency,
    MemoryTiming,
    Perception,
    PerceptionError,
    RoomBelief,
    consistency,
    frame_labels,
)
from app.recording import RecordingReader
from hal.types import Frame, Intrinsics
from models.backbones import SmallBackbone
from models.export import export, export_backbone, write_map, write_site_models
from models.roomnet import RoomNetHead

torch.set_num_threads(1)
REPO = Path(__file__).resolve().parent.parent

# a - b - c - d: a corridor of four rooms
CHAIN = np.array([[1, 1, 0, 0], [1, 1, 1, 0], [0, 1, 1, 1], [0, 0, 1, 1]], dtype=bool)


def _probs(room: int | None, p: float = 0.97, transit: float = 0.0, m: int = 4) -> np.ndarray:
    """Head output: ``p`` on ``room``, ``transit`` on the transit class, the rest spread evenly."""
    out = np.zeros(m + 1)
    if room is not None:
        out[room] = p
    out[m] = transit
    rest = 1.0 - out.sum()
    free = [i for i in range(m + 1) if out[i] == 0.0]
    out[free] += rest / len(free)
    return out


# ------------------------------------------------------------------------------ the belief, C_t


def test_a_non_adjacent_room_cannot_take_over_in_one_step() -> None:
    belief = RoomBelief(CHAIN)
    belief.reset([1.0, 0.0, 0.0, 0.0])  # in room a
    b = belief.update(_probs(2))  # the head is sure of c, two rooms away
    assert int(np.argmax(b)) == 0 and b[2] < 0.01
    belief.reset([1.0, 0.0, 0.0, 0.0])
    b = belief.update(_probs(1))  # b is next door: one confident frame moves the belief there
    assert int(np.argmax(b)) == 1
    # Consistent evidence for a far room (kidnapped robot, wrong start) wins, but not at once.
    belief.reset([1.0, 0.0, 0.0, 0.0])
    steps = next(k for k in range(1, 100) if int(np.argmax(belief.update(_probs(3)))) == 3)
    assert steps >= 2


def test_from_a_known_room_one_step_reaches_only_its_neighbours() -> None:
    """Whatever the head says (including 0 for the current room), one step from a certain room
    ends in that room or an adjacent one."""
    rng = np.random.default_rng(0)
    belief = RoomBelief(CHAIN)
    for _ in range(500):
        start = int(rng.integers(0, 4))
        probs = rng.dirichlet(np.full(5, 0.3))
        probs[start] = 0.0 if rng.random() < 0.3 else probs[start]
        belief.reset(np.eye(4)[start])
        assert CHAIN[start, int(np.argmax(belief.update(probs / probs.sum())))]


def test_transit_keeps_the_belief_on_the_room_and_its_neighbours() -> None:
    belief = RoomBelief(CHAIN)
    belief.reset([0.0, 1.0, 0.0, 0.0])  # in b, whose neighbours are a and c
    for _ in range(60):  # two seconds of doorway at 30 fps
        b = belief.update(_probs(None, transit=0.9))
    assert b[3] < 0.01  # d is two steps away: the belief did not diffuse there
    assert b[1] == max(b) and b[0] > 0.01 and b[2] > 0.01
    b = belief.update(_probs(2))  # out of the doorway into c
    assert int(np.argmax(b)) == 2


def test_consistency_is_the_papers_formula() -> None:
    assert consistency([2, 2, 2]) == 3.0
    assert consistency([2, 1, 0]) == pytest.approx(1 + math.exp(-1) + math.exp(-2))
    assert consistency([]) == 0.0
    c = Consistency(l=2)  # l + 1 terms: r_t, r_{t-1}, r_{t-2}
    values = [c.update(r) for r in [0, 1, 1, 1, 3]]
    assert values[0] == 1.0
    assert values[1] == pytest.approx(1 + math.exp(-1))
    assert values[3] == 3.0
    assert values[4] == pytest.approx(1 + 2 * math.exp(-2))
    c.reset()
    assert c.update(1) == 1.0


# ------------------------------------------------------------------------------------- runtime


@pytest.fixture(scope="module")
def trained_site(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from models.train import train

    root = tmp_path_factory.mktemp("trained")
    site, recs = make_site(root, drives=2, seconds=6.0)
    train(site, recs, tiny_config(backbone_epochs=6, head_epochs=6), out_dir=root / "run")
    export(site, root / "run", quantize=False, threads=1)
    return site


def test_perception_over_a_drive(trained_site: Path, tmp_path: Path) -> None:
    drive = write_drive(tmp_path / "new.mcap", [(0, 6.0), (1, 6.0), (2, 6.0)], seed=9)
    p = Perception.load(trained_site, threads=1, l=5)
    reader = RecordingReader(drive)
    ts, names, heads = [], [], []
    prev: int | None = None
    for frame in reader.frames(with_depth=False):
        est = p.step(frame)
        assert est.probs.shape == (4,) and abs(float(est.probs.sum()) - 1.0) < 1e-5
        assert est.belief.shape == (3,) and abs(float(est.belief.sum()) - 1.0) < 1e-9
        assert 0.0 < est.C_t <= 6.0 and 0.0 <= est.transit_p <= 1.0
        assert set(est.timings) == {"preprocess", "backbone", "memory", "head", "belief", "total"}
        if prev is not None:
            assert p.graph.adjacency[prev, est.room]  # never dock <-> office in one step
        prev = est.room
        ts.append(frame.timestamp)
        names.append(est.room_name)
        heads.append(int(np.argmax(est.probs)))
    y = frame_labels(ts, [(lb.timestamp, lb.room) for lb in reader.labels()], p.classes, 0.5)
    rooms = y < 3
    assert np.mean(np.asarray([ROOMS.index(n) for n in names])[rooms] == y[rooms]) > 0.85
    assert names[-1] == "office"

    # A goal image: single-frame path, the robot's memory untouched; a bigger frame is resized.
    held = len(p.memory)
    goal = next(iter(reader.frames(with_depth=False))).color
    probs = p.classify_image(goal)
    assert probs.shape == (4,) and int(np.argmax(probs)) == 0 and len(p.memory) == held
    big = np.ascontiguousarray(np.repeat(np.repeat(goal, 10, axis=0), 10, axis=1))
    est = p.step(Frame(ts[-1] + 0.1, 0, big, Intrinsics(640, 480, 500.0, 500.0, 320.0, 240.0)))
    assert est.room_name == "office"
    with pytest.raises(PerceptionError, match="before the previous one"):
        p.step(Frame(ts[-1] - 1.0, 0, goal, Intrinsics(W_, H_, 50.0, 50.0, 32.0, 24.0)))
    p.reset()
    assert len(p.memory) == 0 and np.allclose(p.room_belief.belief, 1 / 3)


W_, H_ = 64, 48


# ---------------------------------------------------------------------------- load validation


@pytest.fixture(scope="module")
def random_site(tmp_path_factory: pytest.TempPathFactory) -> Path:
    torch.manual_seed(0)
    backbone = SmallBackbone().eval()
    head = RoomNetHead(backbone.feature_dim, len(ROOMS) + 1).eval()
    root = tmp_path_factory.mktemp("random")
    return write_site_models(root / "site", backbone, head, ROOMS, (48, 64), MemoryTiming())


@pytest.fixture
def site(random_site: Path, tmp_path: Path) -> Path:
    return Path(shutil.copytree(random_site, tmp_path / "site"))


def _edit_meta(site: Path, change: dict[str, object]) -> None:
    path = site / "roomnet" / "meta.json"
    meta = json.loads(path.read_text())
    for dotted, value in change.items():
        node = meta
        *parents, last = dotted.split(".")
        for key in parents:
            node = node[key]
        node[last] = value
    path.write_text(json.dumps(meta))


def test_the_random_site_loads(site: Path) -> None:
    p = Perception.load(site, threads=1)
    assert p.rooms == ROOMS and p.classes == (*ROOMS, TRANSIT)


def test_corrupt_onnx_files_are_refused_naming_the_file(site: Path) -> None:
    b = site / "roomnet" / "backbone.onnx"
    b.write_bytes(b.read_bytes()[: b.stat().st_size // 2])
    with pytest.raises(PerceptionError, match=r"roomnet/backbone\.onnx: not a loadable ONNX model"):
        Perception.load(site)
    (site / "roomnet" / "head.onnx").write_bytes(b"\x08\x07garbage")
    shutil.copy(site / "roomnet" / "head.onnx", b)
    with pytest.raises(PerceptionError, match=r"backbone\.onnx: not a loadable ONNX model"):
        Perception.load(site)


def test_replaced_onnx_file_fails_its_hash(site: Path) -> None:
    torch.manual_seed(1)
    export_backbone(
        SmallBackbone().eval(), site / "roomnet" / "backbone.onnx", (48, 64)
    )  # valid, other weights
    with pytest.raises(
        PerceptionError, match=r"backbone\.onnx: content differs from the sha256 in .*meta\.json"
    ):
        Perception.load(site)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (
            {"backbone.feature_dim": 128},
            r"backbone\.onnx: output 'feature' has shape .* but .*meta\.json says",
        ),
        (
            {"backbone.input_size": [96, 128]},
            r"backbone\.onnx: input 'image' has shape .* but .*meta\.json says",
        ),
        (
            {"timing.n1": 6},
            r"head\.onnx: input 'short' has shape \['N', 8, 256\], but .*meta\.json says \['N', 6, 256\]",
        ),
        ({"timing.n2": 4}, r"head\.onnx: input 'long' has shape"),
        ({"timing.t2": 0.1}, r"meta\.json: 'timing': t2 must be longer than t1"),
        ({"classes": ["dock", "aisle", "office", "lab", TRANSIT]}, r"head\.onnx: output 'probs' has shape"),
        ({"schema_version": 9}, r"meta\.json: schema_version 9"),
        ({"hashes": {"head.onnx": "0" * 64}}, r"meta\.json: 'hashes' does not list backbone\.onnx"),
    ],
)
def test_meta_that_disagrees_with_the_models_is_refused(
    site: Path, change: dict[str, object], message: str
) -> None:
    _edit_meta(site, change)
    with pytest.raises(PerceptionError, match=message):
        Perception.load(site)


def test_a_map_whose_rooms_differ_is_refused(site: Path, tmp_path: Path) -> None:
    other = write_map(tmp_path / "other", ["dock", "office", "aisle"])
    shutil.copytree(site / "roomnet", other / "roomnet")
    with pytest.raises(
        PerceptionError, match=r"other/map\.json: rooms \['dock', 'office', 'aisle'\] differ .*meta\.json"
    ):
        Perception.load(other)


def test_other_load_problems_name_the_file(site: Path) -> None:
    with pytest.raises(PerceptionError, match=r"meta\.json: no int8 backbone kept"):
        Perception.load(site, precision="int8")
    with pytest.raises(PerceptionError, match="precision must be one of fp32, int8"):
        Perception.load(site, precision="fp16")
    (site / "roomnet" / "head.onnx").unlink()
    with pytest.raises(PerceptionError, match=r"roomnet/head\.onnx: missing"):
        Perception.load(site)
    (site / "roomnet" / "meta.json").write_text("{not json")
    with pytest.raises(PerceptionError, match=r"meta\.json: not valid JSON"):
        Perception.load(site)
    (site / "map.json").write_text("[]")
    with pytest.raises(PerceptionError, match=r"map\.json: expected a JSON object"):
        Perception.load(site)


def test_the_runtime_modules_do_not_import_torch() -> None:
    code = (
        "import sys; import app.perception, app.commands.roomnet, app.bench.perception; "
        "sys.exit(1 if 'torch' in sys.modules or 'models' in sys.modules else 0)"
    )
    assert subprocess.run([sys.executable, "-c", code], cwd=REPO, check=False).returncode == 0


def test_bench_perception_quick_prints_every_row(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["bench", "perception", "--quick"]) == 0
    out = capsys.readouterr().out
    for row in (
        "backbone small 120x160 fp32",
        "backbone small 120x160 int8",
        "head (n1=8, n2=8)",
        "perception step small 120x160 fp32",
        "perception step small 120x160 int8",
        "baseline: VGG-16 224x224 fp32 backbone",
        "baseline: VGG-16 224x224 fp32 perception step",
        "ratio baseline/default backbone fp32",
        "ratio baseline/default step fp32",
    ):
        assert row in out, row
    ratio = next(line for line in out.splitlines() if line.startswith("ratio baseline/default step fp32"))
    assert float(ratio.split()[4]) > 1.0  # "ratio baseline/default step fp32 MEDIAN P95 x"
