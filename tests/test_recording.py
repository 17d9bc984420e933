"""The recording format: round trips, independent readers, chunking by time, crash safety, corruption."""

from __future__ import annotations

import json
import os
import selectors
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import TypedDict

import cv2
import numpy as np
import pytest
from _images import read_rgb
from mcap.reader import NonSeekingReader, make_reader
from mcap_protobuf.decoder import DecoderFactory

from app import cli
from app.log import setup_logging
from app.recording import (
    TOPIC_CALIBRATION,
    TOPIC_COLOR,
    TOPIC_DEPTH,
    TOPIC_ODOM,
    TOPIC_ROOM_LABEL,
    TOPIC_SCAN,
    TOPIC_WHEELS,
    RecordingError,
    RecordingReader,
    RecordingWriter,
)
from hal.types import DrivePowerState, DriveStatus, Frame, Intrinsics, Scan, WheelState

REPO = Path(__file__).resolve().parent.parent
CHILD = REPO / "tests" / "_record_child.py"
INTRINSICS = Intrinsics(
    640, 480, 615.3, 615.9, 322.4, 240.1, "inverse_brown_conrady", (0.01, -0.02, 0.0, 0.001, 0.0)
)


@pytest.fixture(scope="module")
def tum_rgb(shared_data: Path) -> list[np.ndarray]:
    """Four real 640x480 frames, RGB."""
    files = sorted((shared_data / "tum-fr3-long-office").glob("*.png"))[:4]
    assert len(files) == 4
    return [read_rgb(f) for f in files]


@pytest.fixture
def cli_logs() -> Iterator[None]:
    """The CLI points the log handler at the captured stderr; point it back when the test ends."""
    yield
    setup_logging("warning", stream=sys.__stderr__)


def make_scan(i: int, t: float) -> Scan:
    rng = np.random.default_rng(i)
    n = 541
    angles = np.linspace(np.radians(-135.0), np.radians(135.0), n)
    ranges = np.round(rng.uniform(0.05, 30.0, n), 2)  # cm resolution like the S300
    return Scan(
        scan_number=1000 + i,
        timestamp=t,
        angles=angles,
        ranges=ranges,
        protective=rng.random(n) < 0.1,
        warning=rng.random(n) < 0.2,
        reflector=rng.random(n) < 0.05,
        status=0 if i < 2 else 4,
        protocol_version=0x0103,
    )


def make_wheels(t: float) -> WheelState:
    left = DriveStatus(1, DrivePowerState.OPERATION_ENABLED, 0x0627, 2.5, 10.25, 0, "", True, t - 0.01)
    right = DriveStatus(2, DrivePowerState.FAULT, 0x0608, -0.0, 3.0, 0x8110, "CAN overrun", False, None)
    return WheelState(t, left, right, fault="right drive in fault")


class Written(TypedDict):
    """What write_sample_recording wrote, by kind."""

    frames: list[Frame]
    scans: list[Scan]
    odom: list[tuple[float, float, float, float, float, float]]  # t, x, y, yaw, v, w
    wheels: list[WheelState]
    labels: list[tuple[float, str]]  # t, room


def write_sample_recording(path: Path, tum_rgb: list[np.ndarray]) -> Written:
    """Frames with depth, scans, odometry, wheels and labels at 10 Hz from t = 100 s."""
    written: Written = {"frames": [], "scans": [], "odom": [], "wheels": [], "labels": []}
    with RecordingWriter(path, chunk_duration_s=0.25, metadata={"site": "test hall", "drive": 7}) as w:
        for i, rgb in enumerate(tum_rgb):
            t = 100.0 + 0.1 * i
            depth = np.full((480, 640), 1.5 + 0.001 * i, dtype=np.float32)
            depth[:10] = 0.0  # no data
            frame = Frame(t, 40 + i, rgb, INTRINSICS, depth=depth)
            w.write_frame(frame)
            w.write_depth(frame)
            scan = make_scan(i, t + 0.02)
            w.write_scan(scan)
            w.write_odometry(t + 0.03, 0.1 * i, -0.05 * i, 0.2 * i - 0.3, 0.4, -0.1)
            wheels = make_wheels(t + 0.04)
            w.write_wheels(wheels)
            room = "dock" if i < 2 else "aisle"
            w.write_label(t, room, "sim")
            written["frames"].append(frame)
            written["scans"].append(scan)
            written["odom"].append((t + 0.03, 0.1 * i, -0.05 * i, 0.2 * i - 0.3, 0.4, -0.1))
            written["wheels"].append(wheels)
            written["labels"].append((t, room))
    return written


@pytest.fixture
def sample(tmp_path: Path, tum_rgb: list[np.ndarray]) -> tuple[Path, Written]:
    path = tmp_path / "drive.mcap"
    return path, write_sample_recording(path, tum_rgb)


# ------------------------------------------------------------------------------------ round trip


def test_round_trip_frames_depth_scans_odometry_wheels_labels(
    sample: tuple[Path, Written],
) -> None:
    path, written = sample
    reader = RecordingReader(path)
    frames = list(reader.frames())
    assert len(frames) == len(written["frames"])
    for got, want in zip(frames, written["frames"], strict=True):
        assert isinstance(want, Frame) and want.depth is not None and got.depth is not None
        assert got.timestamp == pytest.approx(want.timestamp, abs=1e-9)
        assert got.frame_number == want.frame_number
        assert got.intrinsics == want.intrinsics
        assert got.color.shape == want.color.shape and got.color.dtype == np.uint8
        error = np.abs(got.color.astype(np.int16) - want.color.astype(np.int16))
        assert error.mean() < 3.0  # JPEG quality 90
        np.testing.assert_allclose(got.depth, want.depth, atol=0.0005)  # millimetres
    scans = list(reader.scans())
    for got_scan, want_scan in zip(scans, written["scans"], strict=True):
        assert isinstance(want_scan, Scan)
        assert got_scan.scan_number == want_scan.scan_number and got_scan.timestamp == pytest.approx(
            want_scan.timestamp
        )
        np.testing.assert_array_equal(got_scan.ranges, want_scan.ranges)
        np.testing.assert_allclose(got_scan.angles, want_scan.angles, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(got_scan.protective, want_scan.protective)
        np.testing.assert_array_equal(got_scan.warning, want_scan.warning)
        np.testing.assert_array_equal(got_scan.reflector, want_scan.reflector)
        assert (got_scan.status, got_scan.protocol_version) == (want_scan.status, want_scan.protocol_version)
    odom = list(reader.odometry())
    assert len(odom) == len(written["odom"])
    for o, (t, x, y, yaw, v, w) in zip(odom, written["odom"], strict=True):
        assert (o.timestamp, o.x, o.y, o.yaw, o.v, o.w) == pytest.approx((t, x, y, yaw, v, w), abs=1e-9)
    wheels = list(reader.wheels())
    assert [w.timestamp for w in wheels] == pytest.approx([w.timestamp for w in written["wheels"]], abs=1e-9)
    assert [replace(w, timestamp=0.0) for w in wheels] == [
        replace(w, timestamp=0.0) for w in written["wheels"]
    ]
    labels = reader.labels()
    assert [(lab.timestamp, lab.room, lab.source) for lab in labels] == [
        (pytest.approx(t), room, "sim") for t, room in written["labels"]
    ]
    info = reader.info()
    assert not info.truncated and info.unreadable_bytes == 0
    assert (
        info.count(TOPIC_COLOR) == 4 and info.count(TOPIC_CALIBRATION) == 1 and info.count(TOPIC_DEPTH) == 4
    )
    assert info.start_s == pytest.approx(100.0) and info.end_s == pytest.approx(100.34)
    meta = info.metadata["roomnav.recording"]
    assert meta["site"] == "test hall" and meta["drive"] == "7" and meta["format_version"] == "1"
    assert int(meta["wall_clock_start_ns"]) > 1_600_000_000 * 10**9 and meta["clock"] == "monotonic"
    assert reader.verify() == info.message_count


def test_reduced_decoding_and_frame_skipping(sample: tuple[Path, Written]) -> None:
    path, _ = sample
    frames = list(RecordingReader(path).frames(reduce=4, min_interval_s=0.15))
    assert [f.frame_number for f in frames] == [40, 42]
    assert frames[0].color.shape == (120, 160, 3) and frames[0].depth is None
    assert frames[0].intrinsics.fx == pytest.approx(INTRINSICS.fx / 4) and frames[0].intrinsics.width == 160


def test_calibration_written_once_and_on_change(tmp_path: Path) -> None:
    path = tmp_path / "cal.mcap"
    rgb = np.zeros((48, 64, 3), np.uint8)
    a = Intrinsics(64, 48, 50.0, 50.0, 32.0, 24.0)
    b = Intrinsics(64, 48, 55.0, 55.0, 32.0, 24.0, "brown_conrady", (0.1, 0.0, 0.0, 0.0, 0.0))
    with RecordingWriter(path) as w:
        for i, intr in enumerate([a, a, b, b, a]):
            w.write_frame(Frame(float(i), i, rgb, intr))
    reader = RecordingReader(path)
    assert reader.info().count(TOPIC_CALIBRATION) == 3
    assert [f.intrinsics for f in reader.frames()] == [a, a, b, b, a]


# ----------------------------------------------------------------------- any MCAP reader can read it


def test_opens_with_the_mcap_reader_and_foxglove_decoders(
    sample: tuple[Path, Written],
) -> None:
    path, _ = sample
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        schemas = {c.topic: summary.schemas[c.schema_id] for c in summary.channels.values()}
        assert schemas[TOPIC_COLOR].name == "foxglove.CompressedImage"
        assert schemas[TOPIC_CALIBRATION].name == "foxglove.CameraCalibration"
        assert schemas[TOPIC_SCAN].name == "foxglove.LaserScan"
        assert schemas[TOPIC_ODOM].name == "foxglove.PoseInFrame"
        assert schemas[TOPIC_DEPTH].name == "foxglove.RawImage"
        assert schemas[TOPIC_ROOM_LABEL].encoding == "jsonschema"
        assert json.loads(schemas[TOPIC_ROOM_LABEL].data)["properties"]["room"]["type"] == "string"
        seen: dict[str, int] = {}
        for schema, channel, message, decoded in reader.iter_decoded_messages(
            topics=[TOPIC_COLOR, TOPIC_CALIBRATION, TOPIC_SCAN, TOPIC_ODOM, TOPIC_DEPTH]
        ):
            assert schema is not None and channel.message_encoding == "protobuf"
            seen[channel.topic] = seen.get(channel.topic, 0) + 1
            if channel.topic == TOPIC_COLOR:
                assert decoded.format == "jpeg" and decoded.frame_id
                image = cv2.imdecode(np.frombuffer(decoded.data, np.uint8), cv2.IMREAD_COLOR)
                assert image is not None and image.shape == (480, 640, 3)
                # The message's own timestamp and the log time are one clock.
                assert decoded.timestamp.seconds * 10**9 + decoded.timestamp.nanos == message.log_time
            elif channel.topic == TOPIC_CALIBRATION:
                assert list(decoded.K) == [615.3, 0.0, 322.4, 0.0, 615.9, 240.1, 0.0, 0.0, 1.0]
                assert decoded.distortion_model == "plumb_bob" and decoded.width == 640
            elif channel.topic == TOPIC_SCAN:
                assert len(decoded.ranges) == 541 and decoded.start_angle == pytest.approx(np.radians(-135))
            elif channel.topic == TOPIC_DEPTH:
                assert decoded.encoding == "16UC1" and decoded.step == 1280
                mm = np.frombuffer(decoded.data, "<u2").reshape(480, 640)
                assert mm[0, 0] == 0 and 1500 <= mm[100, 100] <= 1504
            elif channel.topic == TOPIC_ODOM:
                assert decoded.frame_id == "odom"
        assert seen == {TOPIC_COLOR: 4, TOPIC_CALIBRATION: 1, TOPIC_SCAN: 4, TOPIC_ODOM: 4, TOPIC_DEPTH: 4}
    with open(path, "rb") as f:
        json_topics = [TOPIC_ROOM_LABEL, TOPIC_WHEELS]
        bodies = [
            (c.topic, json.loads(m.data)) for _, c, m in make_reader(f).iter_messages(topics=json_topics)
        ]
    assert [b["room"] for t, b in bodies if t == TOPIC_ROOM_LABEL] == ["dock", "dock", "aisle", "aisle"]
    assert {b["right"]["power_state"] for t, b in bodies if t == TOPIC_WHEELS} == {"fault"}


# ---------------------------------------------------------------------------------------- chunking


def _chunk_spans(path: Path) -> list[tuple[int, int]]:
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    return [(c.message_start_time, c.message_end_time) for c in summary.chunk_indexes]


def test_chunks_end_by_log_time(tmp_path: Path) -> None:
    path = tmp_path / "chunks.mcap"
    rgb = np.zeros((48, 64, 3), np.uint8)
    with RecordingWriter(path, chunk_duration_s=0.5, wall_clock=None) as w:
        for i in range(30):  # 3 s at 10 Hz
            w.write_frame(Frame(5.0 + 0.1 * i, i, rgb, Intrinsics(64, 48, 50.0, 50.0, 32.0, 24.0)))
            assert w.durable.counts.get(TOPIC_COLOR, 0) >= i - 5  # never more than 0.5 s in memory
    spans = _chunk_spans(path)
    assert len(spans) == 6
    assert all(end - start < 500_000_000 for start, end in spans)


def test_chunks_end_by_wall_clock_when_samples_are_slow(tmp_path: Path) -> None:
    now = [0.0]
    rgb = np.zeros((48, 64, 3), np.uint8)
    intr = Intrinsics(64, 48, 50.0, 50.0, 32.0, 24.0)
    with RecordingWriter(tmp_path / "slow.mcap", chunk_duration_s=1.0, wall_clock=lambda: now[0]) as w:
        w.write_frame(Frame(1.0, 0, rgb, intr))
        assert w.durable.chunks == 0
        now[0] = 1.2  # the next sample comes late on the wall clock, though only 0.1 s later in log time
        w.write_frame(Frame(1.1, 1, rgb, intr))
        assert w.durable.chunks == 1 and w.durable.counts[TOPIC_COLOR] == 2
        w.write_frame(Frame(1.2, 2, rgb, intr))
        w.flush()  # e.g. the drive pauses
        assert w.durable.counts[TOPIC_COLOR] == 3


def test_close_is_idempotent_and_writing_after_close_fails(tmp_path: Path) -> None:
    w = RecordingWriter(tmp_path / "x.mcap")
    w.write_label(1.0, "dock", "manual")
    w.close()
    w.close()
    assert w.closed
    with pytest.raises(RecordingError, match="closed"):
        w.write_label(2.0, "dock", "manual")
    assert RecordingReader(tmp_path / "x.mcap").info().count(TOPIC_ROOM_LABEL) == 1


def test_bad_samples_are_rejected(tmp_path: Path) -> None:
    with RecordingWriter(tmp_path / "bad.mcap") as w:
        with pytest.raises(RecordingError, match="timestamp"):
            w.write_label(-1.0, "dock", "manual")
        scan = make_scan(0, 1.0)
        uneven = np.sort(np.random.default_rng(1).uniform(-2.0, 2.0, 541))
        with pytest.raises(RecordingError, match="equally spaced"):
            w.write_scan(Scan(0, 1.0, uneven, scan.ranges, scan.protective, scan.warning, scan.reflector))
        with pytest.raises(RecordingError, match="no depth"):
            w.write_depth(Frame(1.0, 0, np.zeros((4, 4, 3), np.uint8), INTRINSICS))


# ------------------------------------------------------------------------------------ crash safety


def _read_lines(proc: subprocess.Popen[bytes], until_chunks: int, timeout_s: float) -> tuple[int, int]:
    """Read the child's ``durable <chunks> <frames>`` lines until ``until_chunks`` chunks are on disk."""
    assert proc.stdout is not None
    fd = proc.stdout.fileno()
    sel = selectors.DefaultSelector()
    sel.register(fd, selectors.EVENT_READ)
    deadline = time.monotonic() + timeout_s
    buffer = b""
    try:
        while True:
            left = deadline - time.monotonic()
            if left <= 0 or not sel.select(timeout=left):
                raise AssertionError(f"child reported no {until_chunks} chunks within {timeout_s} s")
            data = os.read(fd, 4096)
            if not data:
                raise AssertionError(f"child exited early: rc={proc.wait()}")
            buffer += data
            *lines, buffer = buffer.split(b"\n")
            for line in lines:
                words = line.decode().split()
                if len(words) != 3 or words[0] != "durable":
                    continue
                chunks, frames = int(words[1]), int(words[2])
                if chunks >= until_chunks:
                    return chunks, frames
    finally:
        sel.close()


def test_sigkill_mid_write_keeps_every_flushed_chunk(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], cli_logs: None
) -> None:
    path = tmp_path / "killed.mcap"
    proc = subprocess.Popen(
        [sys.executable, str(CHILD), str(path), "0.25"],
        stdout=subprocess.PIPE,
        stdin=subprocess.PIPE,
        cwd=REPO,
    )
    try:
        chunks, frames_on_disk = _read_lines(proc, until_chunks=4, timeout_s=60.0)
        proc.send_signal(signal.SIGKILL)
        assert proc.wait(timeout=10) == -signal.SIGKILL
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        for stream in (proc.stdout, proc.stdin):
            if stream is not None:
                stream.close()
    assert chunks >= 4 and frames_on_disk >= 4 * 5 - 1

    reader = RecordingReader(path)
    info = reader.info()
    assert info.truncated and info.metadata["roomnav.recording"]["clock"] == "test"
    frames = list(reader.frames())
    assert len(frames) >= frames_on_disk
    assert [f.frame_number for f in frames] == list(range(len(frames)))  # a clean prefix, nothing skipped
    for f in frames[:: max(1, len(frames) // 10)]:
        want = ((f.frame_number * 37) % 256, (f.frame_number * 11) % 256, 128)
        assert np.abs(f.color[24, 32].astype(int) - want).max() <= 3
    assert info.count(TOPIC_COLOR) == len(frames)

    # The mcap package's own linear reader gets the same frames before it meets the cut.
    independent = 0
    with open(path, "rb") as stream, pytest.raises(Exception):  # noqa: B017 - whatever it raises at the cut
        for _, channel, _ in NonSeekingReader(stream).iter_messages(log_time_order=False):
            independent += channel.topic == TOPIC_COLOR
        raise RuntimeError("no cut")  # a file that reads to the end would be a test failure
    assert independent >= frames_on_disk

    assert cli.main(["record", "check", str(path)]) == cli.EXIT_FAIL
    out = capsys.readouterr().out
    assert "CUT SHORT" in out and "/camera/color/compressed" in out


# -------------------------------------------------------------------------------------- corruption


@pytest.mark.parametrize(
    "content",
    [
        b"",
        os.urandom(4096),
        b"\x89MCAP0\r\n",  # magic only
        b"\x89MCAP0\r\n\x01\x30\x00\x00\x00\x00\x00\x00\x00\x00\x00",  # header record cut
        b"PK\x03\x04" + bytes(200),  # some other format
    ],
    ids=["empty", "random", "magic-only", "header-cut", "zip"],
)
def test_not_a_recording_raises_an_error_naming_the_file(tmp_path: Path, content: bytes) -> None:
    path = tmp_path / "broken.mcap"
    path.write_bytes(content)
    with pytest.raises(RecordingError, match=r"broken\.mcap") as err:
        RecordingReader(path)
    assert isinstance(err.value, ValueError)


def test_missing_file_and_folder(tmp_path: Path) -> None:
    with pytest.raises(RecordingError, match=r"nothing\.mcap"):
        RecordingReader(tmp_path / "nothing.mcap")
    with pytest.raises(RecordingError, match="folder"):
        RecordingReader(tmp_path)


def test_check_command_on_a_corrupt_file_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], cli_logs: None
) -> None:
    path = tmp_path / "noise.mcap"
    path.write_bytes(os.urandom(1000))
    assert cli.main(["record", "check", str(path)]) == cli.EXIT_USAGE
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "noise.mcap" in err[0] and "not an MCAP recording" in err[0]


def test_garbage_after_the_header_reads_as_cut_short(tmp_path: Path, sample: tuple[Path, Written]) -> None:
    path, _ = sample
    data = path.read_bytes()
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and len(summary.chunk_indexes) == 2
    cut = data[: summary.chunk_indexes[1].chunk_start_offset + 100] + os.urandom(5000)
    broken = tmp_path / "garbled.mcap"
    broken.write_bytes(cut)
    info = RecordingReader(broken).info()
    assert info.truncated and info.unreadable_bytes >= 5000
    assert 0 < info.count(TOPIC_COLOR) < 4


def test_damaged_chunk_in_a_complete_file_fails_verification(
    tmp_path: Path, sample: tuple[Path, Written]
) -> None:
    path, _ = sample
    data = bytearray(path.read_bytes())
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    chunk = summary.chunk_indexes[1]
    middle = chunk.chunk_start_offset + chunk.chunk_length // 2
    data[middle : middle + 64] = bytes(64)
    damaged = tmp_path / "damaged.mcap"
    damaged.write_bytes(bytes(data))
    reader = RecordingReader(damaged)  # the summary is intact: it opens
    with pytest.raises(RecordingError, match=r"damaged\.mcap"):
        reader.verify()


def _cuts(size: int, count: int) -> Iterator[int]:
    yield from sorted({*np.linspace(0, size, count, dtype=int).tolist(), size - 1, size - 8, size - 9})


def test_every_cut_opens_or_fails_cleanly(tmp_path: Path, sample: tuple[Path, Written]) -> None:
    path, _ = sample
    data = path.read_bytes()
    previous = -1
    cut_path = tmp_path / "cut.mcap"
    for cut in _cuts(len(data), 60):
        cut_path.write_bytes(data[:cut])
        try:
            reader = RecordingReader(cut_path)
        except RecordingError as exc:
            assert cut < 200, f"cut at {cut} of {len(data)}: {exc}"  # only a cut in the header may fail
            continue
        info = reader.info()
        assert info.truncated == (cut < len(data)), f"cut at {cut} of {len(data)}"
        frames = sum(1 for _ in reader.frames(with_depth=False))
        assert frames == info.count(TOPIC_COLOR) and frames >= previous
        previous = frames
    assert previous == 4
