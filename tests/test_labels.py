"""Room labels: span text, validation, relabelling byte for byte, boundary proposals, the CLI."""

from __future__ import annotations

import json
import sys
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest
from _images import read_rgb
from _synthetic import wall_texture
from mcap.reader import NonSeekingReader, make_reader

from app import cli
from app.labels import (
    LabelError,
    LabelSpan,
    ProposalConfig,
    format_span,
    format_time,
    parse_span,
    parse_time,
    propose_boundaries,
    propose_boundaries_scored,
    read_spans,
    spans_from_boundaries,
    spans_from_labels,
    validate_spans,
    write_labels,
)
from app.log import setup_logging
from app.recording import (
    TOPIC_ROOM_LABEL,
    RecordingError,
    RecordingReader,
    RecordingWriter,
    RoomLabel,
)
from hal.types import Frame, Intrinsics, Scan

W, H = 320, 240
INTR = Intrinsics(W, H, 267.7, 269.6, 160.0, 123.8)


@pytest.fixture
def cli_logs() -> Iterator[None]:
    yield
    setup_logging("warning", stream=sys.__stderr__)


# ------------------------------------------------------------------------------------- span text


@pytest.mark.parametrize(
    ("text", "want"),
    [
        ("00:00-00:41=dock", LabelSpan(0.0, 41.0, "dock")),
        ("12.5-30=aisle", LabelSpan(12.5, 30.0, "aisle")),
        ("01:02.5-2:00=office_2", LabelSpan(62.5, 120.0, "office_2")),
        (" 1:00:00 - 1:00:10.25 = hall-B ", LabelSpan(3600.0, 3610.25, "hall-B")),
    ],
)
def test_parse_span(text: str, want: LabelSpan) -> None:
    assert parse_span(text) == want


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("00:00-00:41dock", "expected START-END=ROOM"),
        ("00:41-00:10=dock", "must come after the start"),
        ("00:00-00:75=dock", "seconds must be below 60"),
        ("0-5=", "bad room name"),
        ("0-5=two words", "bad room name"),
        ("0-5=_x", "bad room name"),
        ("a-5=x", "expected START-END=ROOM"),
        ("1.2.3-5=x", "bad time"),
    ],
)
def test_span_errors_are_clear(text: str, message: str) -> None:
    with pytest.raises(LabelError, match=message) as err:
        parse_span(text)
    assert repr(text) in str(err.value) or "room name" in str(err.value)  # names the span it rejects


def test_times_format_and_parse_back() -> None:
    assert format_time(0.0) == "00:00" and format_time(41.0) == "00:41" and format_time(61.25) == "01:01.2"
    assert format_time(3725.0) == "62:05"
    for t in (0.0, 9.9, 41.0, 75.5, 3599.9):
        assert parse_time(format_time(t)) == pytest.approx(t, abs=0.05)
    span = LabelSpan(12.5, 41.0, "dock")
    assert format_span(span) == "00:12.5-00:41=dock" and parse_span(format_span(span)) == span


def test_validate_spans() -> None:
    spans = [LabelSpan(10.0, 20.0, "b"), LabelSpan(0.0, 10.0, "a")]
    assert validate_spans(spans, 30.0) == [LabelSpan(0.0, 10.0, "a"), LabelSpan(10.0, 20.0, "b")]
    assert validate_spans([LabelSpan(0.0, 30.6, "a")], 30.0) == [LabelSpan(0.0, 30.0, "a")]  # MM:SS rounding
    with pytest.raises(LabelError, match="overlap"):
        validate_spans([LabelSpan(0.0, 10.0, "a"), LabelSpan(9.0, 20.0, "b")], 30.0)
    with pytest.raises(LabelError, match="ends after the recording"):
        validate_spans([LabelSpan(0.0, 35.0, "a")], 30.0)
    with pytest.raises(LabelError, match="starts after the recording"):
        validate_spans([LabelSpan(31.0, 32.0, "a")], 30.0)


def test_spans_from_labels_merge_per_frame_messages_and_keep_gaps() -> None:
    labels = [RoomLabel(100.0 + 0.5 * i, "dock" if i < 4 else "aisle", "sim") for i in range(8)]
    labels.insert(6, RoomLabel(102.9, "", "manual"))  # unlabelled from 102.9 to the next message
    spans = spans_from_labels(labels, 100.0, 105.0)
    assert spans == [LabelSpan(0.0, 2.0, "dock"), LabelSpan(2.0, 2.9, "aisle"), LabelSpan(3.0, 5.0, "aisle")]


def test_spans_from_boundaries() -> None:
    assert spans_from_boundaries([10.0, 25.0], 40.0) == [
        LabelSpan(0.0, 10.0, "room-1"),
        LabelSpan(10.0, 25.0, "room-2"),
        LabelSpan(25.0, 40.0, "room-3"),
    ]
    assert [s.room for s in spans_from_boundaries([10.0], 40.0, ["dock", "aisle"])] == ["dock", "aisle"]
    with pytest.raises(LabelError, match="2 spans from 1 boundaries, but 3 names"):
        spans_from_boundaries([10.0], 40.0, ["a", "b", "c"])


# ---------------------------------------------------------------------------------- relabelling


def _small_recording(path: Path, seconds: float = 10.0, labels: bool = True) -> None:
    """10 Hz frames and scans from t = 50 s with per-frame sim labels."""
    rng = np.random.default_rng(3)
    angles = np.linspace(-2.0, 2.0, 100)
    with RecordingWriter(path, chunk_duration_s=1.0, metadata={"site": "x"}, wall_clock=None) as w:
        for i in range(int(seconds * 10)):
            t = 50.0 + 0.1 * i
            image = rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)
            w.write_frame(Frame(t, i, image, Intrinsics(64, 48, 50.0, 50.0, 32.0, 24.0)))
            ranges = rng.uniform(0.1, 5.0, 100)
            flags = rng.random(100) < 0.1
            w.write_scan(Scan(i, t + 0.01, angles, ranges, flags, flags, ~flags))
            if labels:
                w.write_label(t, "dock" if i < 40 else "aisle", "sim")


def _messages(path: Path, *, labels: bool) -> list[tuple[str, int, int, int, bytes]]:
    """Every message as the mcap package reads it, in file order."""
    with open(path, "rb") as f:
        return [
            (c.topic, m.log_time, m.publish_time, m.sequence, m.data)
            for _, c, m in make_reader(f).iter_messages(log_time_order=False)
            if (c.topic == TOPIC_ROOM_LABEL) == labels
        ]


def test_relabelling_replaces_labels_and_keeps_every_other_message_byte_for_byte(tmp_path: Path) -> None:
    path = tmp_path / "drive.mcap"
    _small_recording(path)
    before = _messages(path, labels=False)
    assert len(before) == 202  # 100 frames, 100 scans, a calibration, a scanner status

    spans = [LabelSpan(0.0, 3.0, "dock"), LabelSpan(3.0, 7.5, "aisle"), LabelSpan(8.0, 9.9, "office")]
    write_labels(path, spans, source="manual")
    assert _messages(path, labels=False) == before  # frames and scans: same bytes, times, order
    new_labels = [(t, json.loads(d)) for _, t, _, _, d in _messages(path, labels=True)]
    assert new_labels == [
        (50_000_000_000, {"room": "dock", "source": "manual"}),
        (53_000_000_000, {"room": "aisle", "source": "manual"}),
        (57_500_000_000, {"room": "", "source": "manual"}),  # a gap: unlabelled
        (58_000_000_000, {"room": "office", "source": "manual"}),
        (59_900_000_000, {"room": "", "source": "manual"}),  # the drive goes on to 59.91 s (the last scan)
    ]
    assert read_spans(path) == spans

    write_labels(path, [LabelSpan(0.0, 9.9, "hall")], source="manual")  # replaced, not appended
    assert read_spans(path) == [LabelSpan(0.0, 9.9, "hall")]
    assert _messages(path, labels=False) == before
    info = RecordingReader(path).info()
    assert info.metadata["roomnav.recording"]["site"] == "x"
    assert info.metadata["roomnav.labels"]["source"] == "manual" and not info.truncated
    assert sorted(p.name for p in tmp_path.iterdir()) == ["drive.mcap"]  # no temporary file left


def test_a_rejected_relabel_leaves_the_file_untouched(tmp_path: Path) -> None:
    path = tmp_path / "drive.mcap"
    _small_recording(path)
    original = path.read_bytes()
    with pytest.raises(LabelError, match="overlap"):
        write_labels(path, [LabelSpan(0.0, 5.0, "a"), LabelSpan(4.0, 6.0, "b")])
    with pytest.raises(LabelError, match="ends after"):
        write_labels(path, [LabelSpan(0.0, 50.0, "a")])
    assert path.read_bytes() == original and sorted(p.name for p in tmp_path.iterdir()) == ["drive.mcap"]


def test_relabelling_a_cut_recording_makes_it_complete(tmp_path: Path) -> None:
    path = tmp_path / "cut.mcap"
    _small_recording(path, labels=False)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) * 2 // 3])
    before = _messages_until_cut(path)
    cut = RecordingReader(path).info()
    assert cut.truncated
    write_labels(path, [LabelSpan(0.0, 2.0, "dock")])
    after = RecordingReader(path).info()
    assert not after.truncated and after.message_count == cut.message_count + 2
    assert _messages(path, labels=False) == before


def _messages_until_cut(path: Path) -> list[tuple[str, int, int, int, bytes]]:
    out = []
    with open(path, "rb") as f:
        try:  # the mcap package's linear reader: the seeking one needs the summary
            for _, c, m in NonSeekingReader(f).iter_messages(log_time_order=False):
                out.append((c.topic, m.log_time, m.publish_time, m.sequence, m.data))
        except Exception:  # the mcap reader stops with some error at the cut
            pass
    return out


# -------------------------------------------------------------------------- boundary proposals


def _texture(kind: str, rng: np.random.Generator) -> np.ndarray:
    """A wide wall of one style (colour family + structure), with unique decals."""
    return wall_texture(kind, rng, width=1280, decals=40)


def _room_frames(
    kind: str, n: int, fps: float, rng: np.random.Generator, tum: list[np.ndarray]
) -> list[np.ndarray]:
    """n frames of one room: the real TUM office with small camera shake, or a panned synthetic wall."""
    if kind == "tum":
        out = []
        for i in range(n):
            dx, dy = rng.normal(0.0, 4.0, 2)
            shift = np.array([[1, 0, dx], [0, 1, dy]], np.float32)
            src = tum[min(int(i / fps), len(tum) - 1)]  # the TUM frames are ~1 s apart
            out.append(cv2.warpAffine(src, shift, (W, H), borderMode=cv2.BORDER_REFLECT))
        return out
    wall = _texture(kind, rng)
    x = float(rng.integers(0, 100))
    frames = []
    for _ in range(n):
        x += 6.0 + rng.normal(0.0, 1.0)  # the robot drives along the wall
        xi, y = int(x) % (wall.shape[1] - 400), int(20 + rng.normal(0.0, 3.0))
        frames.append(cv2.resize(wall[y : y + 260, xi : xi + 350], (W, H)))
    return frames


def _multi_room_recording(
    path: Path, tum: list[np.ndarray], segments: list[tuple[str, float, float]], fps: float, seed: int
) -> list[float]:
    """A drive through ``segments`` (room kind, seconds, cross-fade seconds into it); returns the
    true change times. A cross-fade stands for a doorway seen while approaching it."""
    rng = np.random.default_rng(seed)
    pad = int(fps)  # each room gets 1 s of extra frames either side for the cross-fades
    rooms = [_room_frames(kind, int(d * fps) + 2 * pad, fps, rng, tum) for kind, d, _ in segments]
    frames: list[np.ndarray] = []
    changes: list[float] = []
    for si, (_, seconds, fade) in enumerate(segments):
        start = len(frames)
        frames.extend(rooms[si][pad : pad + int(seconds * fps)])
        if si == 0:
            continue
        changes.append(start / fps)
        half = round(fade * fps / 2)
        previous_len = int(segments[si - 1][1] * fps)
        for j in range(-half, half):
            alpha = (j + half + 0.5) / (2 * half)
            a = rooms[si - 1][pad + previous_len + j] if j >= 0 else frames[start + j]
            b = rooms[si][pad + j]
            frames[start + j] = (a * (1.0 - alpha) + b * alpha).astype(np.uint8)
    noise = [rng.normal(0.0, 4.0, (H, W, 3)).astype(np.int16) for _ in range(5)]
    with RecordingWriter(path, metadata={"clock": "sim"}, wall_clock=None) as w:
        for i, image in enumerate(frames):
            noisy = np.clip(image.astype(np.int16) + noise[i % 5], 0, 255).astype(np.uint8)
            w.write_frame(Frame(20.0 + i / fps, i, noisy, INTR), jpeg_quality=85)
    return changes


@pytest.fixture(scope="module")
def tum_small(shared_data: Path) -> list[np.ndarray]:
    files = sorted((shared_data / "tum-fr3-long-office").glob("*.png"))
    assert len(files) == 17
    return [cv2.resize(read_rgb(f), (W, H)) for f in files]


SEGMENTS = [
    ("stripes", 10.0, 0.0),
    ("tum", 17.0, 0.8),
    ("checker", 9.0, 0.0),
    ("blobs", 12.0, 1.0),
    ("tum", 14.0, 0.0),
    ("bricks", 10.0, 0.6),
    ("panels", 11.0, 0.0),
    ("stripes", 9.0, 1.0),
    ("blobs", 8.0, 0.0),
    ("tum", 10.0, 0.8),
]


@pytest.fixture(scope="module")
def multi_room(
    tmp_path_factory: pytest.TempPathFactory, tum_small: list[np.ndarray]
) -> tuple[Path, list[float]]:
    path = tmp_path_factory.mktemp("rooms") / "rooms.mcap"
    return path, _multi_room_recording(path, tum_small, SEGMENTS, fps=8.0, seed=11)


def _score(proposed: list[float], truth: list[float], tolerance_s: float = 1.0) -> tuple[float, int]:
    hits = sum(any(abs(p - t) <= tolerance_s for p in proposed) for t in truth)
    false = sum(not any(abs(p - t) <= tolerance_s for t in truth) for p in proposed)
    return hits / len(truth), false


def test_proposals_fall_within_1s_of_the_true_room_changes(multi_room: tuple[Path, list[float]]) -> None:
    path, truth = multi_room
    proposed = propose_boundaries(path)
    recall, false = _score(proposed, truth)
    assert len(truth) == 9
    assert recall >= 0.9, f"proposed {proposed}, truth {truth}"
    assert false <= 1, f"proposed {proposed}, truth {truth}"
    scored = propose_boundaries_scored(RecordingReader(path))
    assert [b.t_s for b in scored] == proposed  # deterministic
    assert all(0.0 <= b.confidence < 1.0 and b.score > 0 for b in scored)


def test_no_proposals_inside_one_room(tmp_path: Path, tum_small: list[np.ndarray]) -> None:
    path = tmp_path / "office.mcap"
    _multi_room_recording(path, tum_small, [("tum", 17.0, 0.0)], fps=8.0, seed=5)
    assert propose_boundaries(path) == []


def test_a_still_camera_proposes_nothing(tmp_path: Path, tum_small: list[np.ndarray]) -> None:
    path = tmp_path / "still.mcap"
    with RecordingWriter(path, wall_clock=None) as w:
        for i in range(100):
            w.write_frame(Frame(i * 0.1, i, tum_small[0], INTR))
    assert propose_boundaries(path, ProposalConfig(min_segment_s=2.0)) == []


# ------------------------------------------------------------------------------------------- CLI


def test_label_command_sets_and_shows_spans(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], cli_logs: None
) -> None:
    path = tmp_path / "drive.mcap"
    _small_recording(path)
    assert cli.main(["label", str(path), "--span", "00:00-00:04=dock", "--span", "4-9.9=aisle"]) == 0
    assert "00:00-00:04=dock 00:04-00:09.9=aisle" in capsys.readouterr().out
    assert cli.main(["label", str(path), "--json"]) == 0
    shown = json.loads(capsys.readouterr().out)
    assert [s["room"] for s in shown["spans"]] == ["dock", "aisle"]
    assert cli.main(["record", "check", str(path)]) == 0
    out = capsys.readouterr().out
    assert "status: complete" in out and "labels: 2 spans, 2 rooms" in out


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--span", "00:00-00:05=a", "--span", "00:04-00:06=b"], "overlap"),
        (["--span", "00:00-01:00=a"], "ends after the recording"),
        (["--span", "nonsense"], "expected START-END=ROOM"),
        (["--span", "0-5=a", "--propose"], "not both"),
        (["--write-proposed"], "needs --propose"),
    ],
)
def test_label_command_errors_are_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], cli_logs: None, args: list[str], message: str
) -> None:
    path = tmp_path / "drive.mcap"
    _small_recording(path)
    original = path.read_bytes()
    assert cli.main(["label", str(path), *args]) == cli.EXIT_USAGE
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0]
    assert path.read_bytes() == original


def test_label_propose_then_write_proposed(
    multi_room: tuple[Path, list[float]], tmp_path: Path, capsys: pytest.CaptureFixture[str], cli_logs: None
) -> None:
    source, _ = multi_room
    path = tmp_path / "copy.mcap"
    path.write_bytes(source.read_bytes())
    assert cli.main(["label", str(path), "--propose", "--json"]) == 0
    proposal = json.loads(capsys.readouterr().out)
    assert len(proposal["boundaries"]) >= 8 and all(0 < b["confidence"] < 1 for b in proposal["boundaries"])
    assert read_spans(path) == []  # proposing alone writes nothing
    assert cli.main(["label", str(path), "--propose", "--write-proposed"]) == 0
    out = capsys.readouterr().out
    assert "confidence" in out and "room-1" in out
    spans = read_spans(path)
    assert [s.room for s in spans] == [f"room-{i + 1}" for i in range(len(spans))]
    assert RecordingReader(path).labels()[0].source == "proposed"


def test_label_on_a_corrupt_file(tmp_path: Path, capsys: pytest.CaptureFixture[str], cli_logs: None) -> None:
    path = tmp_path / "junk.mcap"
    path.write_bytes(b"not a recording at all")
    assert cli.main(["label", str(path)]) == cli.EXIT_USAGE
    assert "junk.mcap: not an MCAP recording" in capsys.readouterr().err
    with pytest.raises(RecordingError):
        write_labels(path, [LabelSpan(0.0, 1.0, "a")])
