"""The RealSense HAL against the real D435 recording, a synthetic .db3, broken files and a scripted source.

The real bag (librealsense's own test resource, recorded on a D435, serial 728612070259) holds one
colour frame and two depth frames; the synthetic .db3 is written here with librealsense's own
recorder and has more frames than the playback queue, a frame-number gap and depth per frame.
"""

from __future__ import annotations

import itertools
import re
import shutil
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import hal
from hal.config import CameraConfig
from hal.realsense import (
    QUEUE_DEPTH,
    DeviceInfo,
    EndOfRecording,
    RealSenseCamera,
    StreamProfile,
    StreamSample,
    _RawFrames,
    _SourceLost,
    open_live,
    open_playback,
)
from hal.types import Camera, HalIOError, HalOpenError, HalTimeout, Intrinsics

rs = pytest.importorskip("pyrealsense2")  # the project depends on it; this names the cause if absent

BAG_NAME = "single_depth_color_640x480.bag"
# As recorded in the bag (read with pyrealsense2 2.59.1).
COLOR = dict(fx=613.2036743164062, fy=613.4193115234375, ppx=319.9388427734375, ppy=239.18299865722656)
DEPTH = dict(fx=390.43145751953125, fy=390.43145751953125, ppx=331.38787841796875, ppy=242.18734741210938)
DEPTH_SCALE = 0.0010000000474974513
COLOR_FRAME = (162, 360713.523)  # frame number, device timestamp (ms, hardware clock)
DEPTH_FRAMES = [(169, 360815.089), (170, 360981.765)]

SYN_FRAMES = 12  # > QUEUE_DEPTH: the reader must wait for us
SYN_GAP_AT = 5  # colour frame numbers jump by 2 here: one frame the "device" never delivered
SYN_SIZE = (32, 24)


@pytest.fixture
def bag(tmp_path: Path, shared_data: Path) -> Path:
    path = tmp_path / BAG_NAME
    shutil.copyfile(shared_data / "realsense" / BAG_NAME, path)
    return path


def playback_cfg(path: Path, depth: bool = False, **kw: Any) -> CameraConfig:
    return CameraConfig(backend="playback", playback_file=str(path), depth=depth, **kw)


def read_all(camera: RealSenseCamera) -> list[Any]:
    frames = []
    with pytest.raises(EndOfRecording):
        for _ in range(1000):
            frames.append(camera.read(timeout=2.0))
    return frames


# ---------------------------------------------------------------------------- the real D435 bag


def test_real_bag_device_profile_and_intrinsics(bag: Path) -> None:
    with open_playback(playback_cfg(bag)) as cam:
        info = cam.device_info
        assert (info.name, info.serial, info.firmware) == (
            "Intel RealSense D435",
            "728612070259",
            "05.09.14.00",
        )
        assert info.usb_type == "3.2" and info.is_recording and info.source == str(bag)
        assert info.color == StreamProfile("color", 640, 480, 6, "rgb8")
        intr = cam.intrinsics
        assert (intr.width, intr.height) == (640, 480)
        assert intr.fx == pytest.approx(COLOR["fx"], abs=1e-4) and intr.fy == pytest.approx(
            COLOR["fy"], abs=1e-4
        )
        assert intr.ppx == pytest.approx(COLOR["ppx"], abs=1e-4)
        assert intr.ppy == pytest.approx(COLOR["ppy"], abs=1e-4)
        assert intr.model == "brown_conrady" and intr.coeffs == (0.0,) * 5
        # Plausible for a D435 colour stream at 640x480 (4:3 crop of the 69 x 42 deg 16:9 sensor).
        assert 500 < intr.fx < 700 and abs(intr.fx - intr.fy) < 1.0
        assert intr.hfov_deg == pytest.approx(55.1, abs=0.1) and intr.vfov_deg == pytest.approx(42.7, abs=0.1)


def test_real_bag_colour_frame_is_rgb_with_device_stamps(bag: Path) -> None:
    clock = itertools.count(100.0, 0.5).__next__
    with open_playback(playback_cfg(bag), clock=clock) as cam:
        frame = cam.read(timeout=2.0)
        assert isinstance(cam, Camera)
    assert frame.color.shape == (480, 640, 3) and frame.color.dtype == np.uint8 and frame.size == (640, 480)
    assert (frame.frame_number, frame.device_timestamp_ms) == COLOR_FRAME
    assert frame.timestamp == 100.0  # the injected clock, at arrival
    assert frame.depth is None and frame.intrinsics == cam.intrinsics
    # The scene's mean colour: red above blue, so the channels are RGB, not BGR.
    mean = frame.color.reshape(-1, 3).mean(axis=0)
    assert mean == pytest.approx([122.10, 114.67, 101.56], abs=0.05)


def test_real_bag_depth_in_metres_aligned_to_colour(bag: Path) -> None:
    with open_playback(playback_cfg(bag, depth=True)) as cam:
        info = cam.device_info
        assert info.depth == StreamProfile("depth", 640, 480, 6, "z16")
        assert info.depth_scale == pytest.approx(DEPTH_SCALE, rel=1e-9)
        assert info.depth_intrinsics is not None
        assert info.depth_intrinsics.fx == pytest.approx(DEPTH["fx"], abs=1e-4)
        assert info.depth_intrinsics.ppx == pytest.approx(DEPTH["ppx"], abs=1e-4)
        frame = cam.read(timeout=2.0)
        assert frame.depth is not None
        assert frame.depth.shape == (480, 640) and frame.depth.dtype == np.float32  # colour's grid
        valid = frame.depth[frame.depth > 0]
        assert valid.size / frame.depth.size > 0.9
        assert valid.min() > 0.3 and valid.max() < 4.0 and 1.0 < np.median(valid) < 2.0
        # Z16 units times 0.001: every depth is a whole millimetre.
        mm = frame.depth[frame.depth > 0] * 1000.0
        assert np.allclose(mm, np.round(mm), atol=1e-2)
        read_all(cam)
        history = cam.stream_history
    depth = [(s.frame_number, s.device_timestamp_ms) for s in history if s.stream == "depth"]
    color = [(s.frame_number, s.device_timestamp_ms) for s in history if s.stream == "color"]
    assert depth == DEPTH_FRAMES and color == [COLOR_FRAME]
    assert cam.stats.extra["depth_frames"] == 2 and cam.stats.extra["drops"] == 0


def test_real_bag_plays_the_same_every_time(bag: Path) -> None:
    """Pipeline playback (and one device with both sensors) loses or repeats frames in some runs."""
    digests = set()
    for _ in range(5):
        with open_playback(playback_cfg(bag, depth=True)) as cam:
            frames = read_all(cam)
            seen = [(s.stream, s.frame_number) for s in cam.stream_history]
        assert seen == [("color", 162), ("depth", 169), ("depth", 170)]
        assert len(frames) == 1 and frames[0].depth is not None
        digests.add((frames[0].color.tobytes(), frames[0].depth.tobytes()))
    assert len(digests) == 1


def test_end_of_recording_is_final_and_names_the_file(bag: Path) -> None:
    with open_playback(playback_cfg(bag)) as cam:
        cam.read(timeout=2.0)
        t0 = time.monotonic()
        with pytest.raises(EndOfRecording, match=re.escape(BAG_NAME)) as err:
            cam.read(timeout=5.0)
        assert time.monotonic() - t0 < 1.0  # known at once, not after the time-out
        assert isinstance(err.value, HalIOError) and not isinstance(err.value, HalTimeout)
        with pytest.raises(EndOfRecording):
            cam.read(timeout=0.5)
        assert cam.stats.samples == 1 and cam.stats.timeouts == 0


def test_loop_starts_the_recording_again(bag: Path) -> None:
    clock = itertools.count(0.0, 1.0).__next__
    with open_playback(playback_cfg(bag, depth=True), clock=clock, loop=True) as cam:
        frames = [cam.read(timeout=2.0) for _ in range(3)]
        extra = cam.stats.extra
    assert [f.frame_number for f in frames] == [162, 162, 162]
    assert [f.timestamp for f in frames] == [0.0, 1.0, 2.0]  # arrival keeps increasing
    assert all(f.depth is not None for f in frames)
    assert extra["loops"] == 2 and extra["drops"] == 0  # a restart is not a frame-number gap


def test_open_camera_registry_chooses_playback(bag: Path) -> None:
    cam = hal.open_camera(playback_cfg(bag))
    try:
        assert isinstance(cam, RealSenseCamera) and isinstance(cam, Camera)
        assert cam.read(timeout=2.0).frame_number == 162
    finally:
        cam.close()


# ---------------------------------------------------------------------- broken or missing files


def test_missing_file_names_it(tmp_path: Path) -> None:
    missing = tmp_path / "nowhere.bag"
    with pytest.raises(HalOpenError, match=r"nowhere\.bag: no such recording"):
        open_playback(playback_cfg(missing))
    with pytest.raises(HalOpenError, match="playback_file is empty"):
        open_playback(CameraConfig(backend="playback"))


@pytest.mark.parametrize(
    ("name", "content"),
    [
        ("truncated.bag", "head"),
        ("random.bag", "random"),
        ("empty.bag", "empty"),
        ("random.db3", "random"),
    ],
)
def test_corrupt_file_names_it(tmp_path: Path, bag: Path, name: str, content: str) -> None:
    data = bag.read_bytes()
    path = tmp_path / name
    payload = {"head": data[: len(data) // 2], "random": np.random.default_rng(7).bytes(20000), "empty": b""}
    path.write_bytes(payload[content])
    with pytest.raises(HalOpenError, match=re.escape(name)) as err:
        open_playback(playback_cfg(path))
    assert "\n" not in str(err.value)


def test_not_a_recording_suffix(tmp_path: Path, bag: Path) -> None:
    other = tmp_path / "frames.txt"
    shutil.copyfile(bag, other)
    with pytest.raises(HalOpenError, match=r"frames\.txt: not a RealSense recording"):
        open_playback(playback_cfg(other))


# ----------------------------------------------------------------------------------------- live


def test_open_live_without_a_camera() -> None:
    if len(rs.context().query_devices()) > 0:
        pytest.skip("a RealSense camera is connected to this machine")
    with pytest.raises(HalOpenError, match="no RealSense camera found"):
        open_live(CameraConfig())
    with pytest.raises(HalOpenError, match="no RealSense camera found with serial 123456789012"):
        hal.open_camera(CameraConfig(serial="123456789012"))


@pytest.mark.parametrize("opener", ["live", "playback"])
def test_missing_library_is_one_line_open_error(
    monkeypatch: pytest.MonkeyPatch, bag: Path, opener: str
) -> None:
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)  # makes `import pyrealsense2` fail
    with pytest.raises(HalOpenError, match=r"pyrealsense2 is not installed / libusb-1.0.so.0 missing") as err:
        open_live(CameraConfig()) if opener == "live" else open_playback(playback_cfg(bag))
    assert "\n" not in str(err.value)


# ------------------------------------------------------------------------------------ lifecycle


def test_close_is_idempotent_and_final(bag: Path) -> None:
    cam = open_playback(playback_cfg(bag, depth=True))
    cam.read(timeout=2.0)  # leaves the reader blocked on a frame we never take
    cam.close()
    cam.close()
    with pytest.raises(HalIOError, match="closed"):
        cam.read(timeout=0.1)
    with open_playback(playback_cfg(bag)) as again:  # the file is free again, nothing left running
        assert again.read(timeout=2.0).frame_number == 162


# --------------------------------------------------------------------- a longer synthetic .db3


def _video_stream(stream: Any, fmt: Any, bpp: int, uid: int) -> Any:
    intr = rs.intrinsics()
    intr.width, intr.height = SYN_SIZE
    intr.fx = intr.fy = 30.0
    intr.ppx, intr.ppy = SYN_SIZE[0] / 2, SYN_SIZE[1] / 2
    intr.model, intr.coeffs = rs.distortion.none, [0.0] * 5
    vs = rs.video_stream()
    vs.type, vs.index, vs.uid, vs.fmt, vs.bpp, vs.fps = stream, 0, uid, fmt, bpp, 30
    vs.width, vs.height, vs.intrinsics = SYN_SIZE[0], SYN_SIZE[1], intr
    return vs


@pytest.fixture(scope="module")
def synthetic_db3(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """SYN_FRAMES colour + depth frames: colour value i, depth (1000 + i) mm, 33.3 ms apart."""
    path = tmp_path_factory.mktemp("db3") / "synthetic.db3"
    device = rs.software_device()
    device.register_info(rs.camera_info.name, "roomnav synthetic")
    device.register_info(rs.camera_info.serial_number, "000000000000")
    depth_sensor, color_sensor = device.add_sensor("Stereo Module"), device.add_sensor("RGB Camera")
    depth_profile = depth_sensor.add_video_stream(_video_stream(rs.stream.depth, rs.format.z16, 2, 0))
    color_profile = color_sensor.add_video_stream(_video_stream(rs.stream.color, rs.format.rgb8, 3, 1))
    depth_sensor.add_read_only_option(rs.option.depth_units, 0.001)
    identity = rs.extrinsics()
    identity.rotation, identity.translation = [1, 0, 0, 0, 1, 0, 0, 0, 1], [0, 0, 0]
    depth_profile.register_extrinsics_to(color_profile, identity)
    recorder = rs.recorder(str(path), device)
    for sensor, profile in ((depth_sensor, depth_profile), (color_sensor, color_profile)):
        sensor.open(profile)
        sensor.start(lambda f: None)
    w, h = SYN_SIZE
    pixels = []  # librealsense reads the buffers after on_video_frame returns
    for i in range(SYN_FRAMES):
        number = 10 + i
        for sensor, profile, bpp, image, n in (
            (depth_sensor, depth_profile, 2, np.full((h, w), 1000 + i, np.uint16), number),
            (color_sensor, color_profile, 3, np.full((h, w, 3), i, np.uint8), number + (i >= SYN_GAP_AT)),
        ):
            pixels.append(image)
            frame = rs.software_video_frame()
            frame.pixels, frame.stride, frame.bpp = image, w * bpp, bpp
            frame.timestamp, frame.domain = 1000.0 + 33.3 * i, rs.timestamp_domain.hardware_clock
            frame.frame_number, frame.profile = n, profile.as_video_stream_profile()
            sensor.on_video_frame(frame)
    time.sleep(0.3)  # the recorder writes asynchronously: frames still queued at close are lost
    for sensor in (depth_sensor, color_sensor):
        sensor.stop()
        sensor.close()
    del recorder
    return path


def test_synthetic_db3_every_frame_in_order_with_its_depth(synthetic_db3: Path) -> None:
    assert SYN_FRAMES > QUEUE_DEPTH
    cfg = playback_cfg(synthetic_db3, depth=True, width=SYN_SIZE[0], height=SYN_SIZE[1])
    with open_playback(cfg) as cam:
        assert cam.device_info.name == "roomnav synthetic"
        frames = read_all(cam)
        stats = cam.stats
    assert len(frames) == SYN_FRAMES
    numbers = [f.frame_number for f in frames]
    stamps = [f.device_timestamp_ms for f in frames]
    assert numbers == sorted(set(numbers)) and stamps == sorted(set(stamps))
    for i, frame in enumerate(frames):
        assert frame.color.shape == (SYN_SIZE[1], SYN_SIZE[0], 3) and int(frame.color[0, 0, 0]) == i
        assert frame.depth is not None  # paired with the depth frame of the same timestamp
        assert float(np.median(frame.depth)) == pytest.approx((1000 + i) * 0.001, abs=1e-6)
    assert stats.extra["drops"] == 1 and stats.extra["drops_color"] == 1  # the gap, nothing else
    assert stats.extra["color_frames"] == SYN_FRAMES and stats.extra["depth_frames"] == SYN_FRAMES


# -------------------------------------------------------------- time-outs and resets, scripted


class FakeColor:
    """Just enough of an rs.video_frame for the conversion path."""

    def __init__(self, number: int) -> None:
        self._number = number

    def get_data(self) -> np.ndarray:
        return np.full((4, 6, 3), self._number, np.uint8)

    def get_frame_number(self) -> int:
        return self._number

    def get_timestamp(self) -> float:
        return 10.0 * self._number

    def get_profile(self) -> Any:
        return self

    def format(self) -> Any:
        return rs.format.rgb8

    def supports_frame_metadata(self, _key: Any) -> bool:
        return False


class ScriptedSource:
    """A live source whose reads follow a script: a frame number, 'timeout' or 'lost'."""

    recoverable = True
    intrinsics = Intrinsics(6, 4, 5.0, 5.0, 3.0, 2.0)
    info = DeviceInfo("fake", "42", "1", "D400", "3.2", "live", StreamProfile("color", 6, 4, 30, "rgb8"))

    def __init__(self, script: list[int | str], fail_recovery: bool = False) -> None:
        self.script = list(script)
        self.recoveries = 0
        self.fail_recovery = fail_recovery
        self.closed = 0

    def next_frames(self, timeout_s: float) -> _RawFrames | None:
        step = self.script.pop(0) if self.script else "timeout"
        if step == "lost":
            raise _SourceLost("usb disconnect")
        if step == "timeout":
            return None
        assert isinstance(step, int)
        return _RawFrames(color=FakeColor(step))

    def take_samples(self) -> list[StreamSample]:
        return []

    def recover(self, cancel: threading.Event) -> None:
        self.recoveries += 1
        if self.fail_recovery:
            raise HalOpenError("did not come back")

    def close(self) -> None:
        self.closed += 1


@pytest.fixture
def scripted() -> Iterator[Any]:
    cams: list[RealSenseCamera] = []

    def make(script: list[int | str], max_reconnects: int = 3, fail: bool = False) -> tuple[Any, Any]:
        source = ScriptedSource(script, fail_recovery=fail)
        cam = RealSenseCamera(source, CameraConfig(width=6, height=4, max_reconnects=max_reconnects))
        cams.append(cam)
        return cam, source

    yield make
    for cam in cams:
        cam.close()


def test_timeout_resets_in_background_then_frames_flow(scripted: Any) -> None:
    cam, source = scripted(["timeout", 7, 8])
    with pytest.raises(HalTimeout, match=r"no frame within 0\.2 s"):
        cam.read(timeout=0.2)
    frame = cam.read(timeout=1.0)  # waits for the reset, then reads
    assert frame.frame_number == 7 and frame.color.shape == (4, 6, 3)
    assert source.recoveries == 1
    stats = cam.stats
    assert (stats.timeouts, stats.reconnects, stats.samples) == (1, 1, 1)
    assert cam.read(timeout=1.0).frame_number == 8


def test_disconnect_is_a_transient_timeout(scripted: Any) -> None:
    cam, _ = scripted(["lost", 3])
    with pytest.raises(HalTimeout, match=r"usb disconnect; resetting the camera \(attempt 1 of 3\)"):
        cam.read(timeout=0.2)
    assert cam.read(timeout=1.0).frame_number == 3
    assert cam.stats.errors == 1 and cam.stats.reconnects == 1


def test_gives_up_after_max_reconnects(scripted: Any) -> None:
    cam, source = scripted([], max_reconnects=2, fail=True)
    for _ in range(2):
        with pytest.raises(HalTimeout):
            cam.read(timeout=0.5)
    with pytest.raises(HalIOError, match=r"no frames after 2 resets.*did not come back") as err:
        cam.read(timeout=0.5)
    assert not isinstance(err.value, HalTimeout)
    with pytest.raises(HalIOError, match="no frames after 2 resets"):
        cam.read(timeout=0.5)  # final: no more resets
    assert source.recoveries == 2 and cam.stats.reconnects == 0


def test_a_good_frame_resets_the_attempt_count(scripted: Any) -> None:
    cam, source = scripted(["timeout", 1, "timeout", 2, "timeout", 3], max_reconnects=1)
    for expected in (1, 2, 3):
        with pytest.raises(HalTimeout):
            cam.read(timeout=0.2)
        assert cam.read(timeout=1.0).frame_number == expected
    assert source.recoveries == 3 and cam.stats.reconnects == 3


def test_scripted_close_is_idempotent(scripted: Any) -> None:
    cam, source = scripted([1])
    cam.close()
    cam.close()
    assert source.closed == 1
