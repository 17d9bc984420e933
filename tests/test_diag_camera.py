"""`roomnav diag camera`: the real D435 recording passes with its numbers; missing cameras are one line."""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import app.diag.camera as diag_camera
from app.cli import main
from app.config import Config, config_from_dict
from app.diag import Verdict, failed
from hal.types import DeviceStats, Frame, HalOpenError, HalTimeout, Intrinsics

BAG_NAME = "single_depth_color_640x480.bag"


@pytest.fixture
def bag(tmp_path: Path, shared_data: Path) -> Path:
    path = tmp_path / BAG_NAME
    shutil.copyfile(shared_data / "realsense" / BAG_NAME, path)
    return path


def by_name(checks: list[Any]) -> dict[str, Any]:
    return {c.name: c for c in checks}


def test_real_recording_passes_with_its_numbers(bag: Path) -> None:
    checks = diag_camera.run(Config(), simulate=False, playback=str(bag), duration_s=2.0)
    named = by_name(checks)
    assert not failed(checks), [c.as_dict() for c in checks if c.verdict is Verdict.FAIL]
    assert all(c.device == "camera" for c in checks)
    assert "usb" not in named and "frame age" not in named  # live-only checks
    assert named["opens"].value == "Intel RealSense D435 S/N 728612070259"
    assert "firmware 05.09.14.00" in named["opens"].detail and str(bag) in named["opens"].detail
    assert named["intrinsics"].value == "fx 613.20 fy 613.42 ppx 319.94 ppy 239.18"
    assert named["intrinsics"].verdict is Verdict.PASS and "brown_conrady" in named["intrinsics"].detail
    assert (
        named["field of view"].value == "55.1 x 42.7 deg" and named["field of view"].verdict is Verdict.PASS
    )
    assert named["frame size"].value == "640x480x3 uint8"
    assert named["frames"].value == "1" and "end of recording" in named["frames"].detail
    assert named["fps"].value == "6.0" and "device clock" in named["fps"].detail
    assert named["drops"].value == "0" and named["time-outs"].value == "0 (reconnects 0)"
    assert named["frame numbers"].value == (
        "color #162..162 at 360713.523..360713.523 ms; depth #169..170 at 360815.089..360981.765 ms"
    )
    assert named["depth scale"].value == "0.001000 m/unit"
    assert named["depth valid"].verdict is Verdict.PASS
    assert float(named["depth valid"].value.rstrip("%")) > 90
    # Recorded at 6 fps, configured at 30: a recording plays at its own mode, a warning only.
    assert named["stream profile"].verdict is Verdict.WARN
    assert named["stream profile"].value == "color 640x480 rgb8 @ 6 fps; depth 640x480 z16 @ 6 fps"


def test_profile_passes_when_the_config_matches_the_recording(bag: Path) -> None:
    cfg = config_from_dict({"camera": {"fps": 6}})
    named = by_name(diag_camera.run(cfg, simulate=False, playback=str(bag), duration_s=1.0))
    assert named["stream profile"].verdict is Verdict.PASS


def test_cli_prints_the_intrinsics_and_exits_0(bag: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["diag", "camera", "--playback", str(bag)]) == 0
    out = capsys.readouterr().out
    assert "fx 613.20 fy 613.42 ppx 319.94 ppy 239.18" in out and "0 fail" in out


def test_missing_recording_raises_naming_it(tmp_path: Path) -> None:
    missing = tmp_path / "gone.bag"
    with pytest.raises(HalOpenError, match=r"gone\.bag"):
        diag_camera.run(Config(), simulate=False, playback=str(missing), duration_s=0.5)


def test_cli_missing_recording_is_one_line_exit_1(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["diag", "camera", "--playback", str(tmp_path / "gone.bag")]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "HalOpenError" in err and "gone.bag" in err


def test_corrupt_recording_raises(tmp_path: Path) -> None:
    broken = tmp_path / "broken.bag"
    broken.write_bytes(b"#ROSBAG V2.0\n" + bytes(100))
    with pytest.raises(HalOpenError, match=r"broken\.bag"):
        diag_camera.run(Config(), simulate=False, playback=str(broken), duration_s=0.5)


def test_live_without_a_camera_raises() -> None:
    rs = pytest.importorskip("pyrealsense2")
    if len(rs.context().query_devices()) > 0:
        pytest.skip("a RealSense camera is connected to this machine")
    with pytest.raises(HalOpenError, match="no RealSense camera found"):
        diag_camera.run(Config(), simulate=False, playback=None, duration_s=0.5)


def test_simulate_without_a_sim_camera_asks_for_a_recording(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(diag_camera, "_sim_backend", lambda: None)
    with pytest.raises(HalOpenError, match="pass --playback FILE"):
        diag_camera.run(Config(), simulate=True, playback=None, duration_s=0.5)


def test_simulate_without_a_sim_camera_uses_the_configured_recording(
    monkeypatch: pytest.MonkeyPatch, bag: Path
) -> None:
    monkeypatch.setattr(diag_camera, "_sim_backend", lambda: None)
    cfg = config_from_dict({"camera": {"playback_file": str(bag)}})
    checks = diag_camera.run(cfg, simulate=True, playback=None, duration_s=0.5)
    assert not failed(checks) and by_name(checks)["frames"].value == "1"


class FakeSimCamera:
    """A camera with only the Camera protocol (what the simulator provides), 320x240 at 4:3."""

    def __init__(self, cfg: Any) -> None:
        self.cfg = cfg
        fx = 320 / 2 / np.tan(np.radians(55.0 / 2))
        self.intrinsics = Intrinsics(320, 240, fx, fx, 160.0, 120.0)
        self.stats = DeviceStats()
        self.n = 0
        self.closed = False

    def read(self, timeout: float | None = None) -> Frame:
        self.n += 1
        if self.n == 3:
            self.stats.timeouts += 1
            raise HalTimeout("render late")
        self.stats.samples += 1
        color = np.zeros((240, 320, 3), np.uint8)
        return Frame(timestamp=float(self.n), frame_number=self.n, color=color, intrinsics=self.intrinsics)

    def close(self) -> None:
        self.closed = True


def test_simulated_camera_through_the_protocol_only(monkeypatch: pytest.MonkeyPatch) -> None:
    made: list[FakeSimCamera] = []

    def open_sim_camera(cfg: Any) -> FakeSimCamera:
        made.append(FakeSimCamera(cfg))
        return made[-1]

    monkeypatch.setattr(diag_camera, "_sim_backend", lambda: open_sim_camera)
    cfg = config_from_dict({"camera": {"width": 320, "height": 240}})
    checks = diag_camera.run(cfg, simulate=True, playback=None, duration_s=0.2)
    named = by_name(checks)
    assert made[0].cfg.backend == "sim" and made[0].closed
    assert named["opens"].value == "FakeSimCamera"
    assert named["stream profile"].verdict is Verdict.PASS and named["frame size"].verdict is Verdict.PASS
    assert named["time-outs"].verdict is Verdict.WARN  # one late render, frames after it
    assert named["drops"].value == "1"  # frame number 3 never came
    assert named["field of view"].verdict is Verdict.PASS
    assert "depth scale" not in named and "depth valid" not in named
