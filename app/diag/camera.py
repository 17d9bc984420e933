"""`roomnav diag camera`: the RealSense camera (or a recording, or the simulated camera), with numbers.

Which camera: ``--playback FILE`` checks that recording through the playback backend (with depth
whenever the recording has it); ``--simulate`` uses the simulator's camera when the build has one
(``RigCamera``: a lock-step SimRig of its own), else ``camera.playback_file``; otherwise the camera the
configuration names (the live D435i by default). Frames are read for ``duration_s`` or to the end
of a recording. A camera that cannot be opened raises HalOpenError (the CLI prints one line).
"""

from __future__ import annotations

import importlib
import itertools
import math
import time
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from app.config import Config
from app.diag import Check, Verdict, judge
from hal import open_camera
from hal.config import CameraConfig
from hal.realsense import DeviceInfo, EndOfRecording, StreamSample, open_playback
from hal.types import Camera, Frame, HalIOError, HalOpenError, HalTimeout, Intrinsics

DEVICE = "camera"
D435_VFOV_DEG = 42.0  # D435 colour: 69 x 42 deg at 16:9; 4:3 modes crop the width (about 55 x 42)
FOV_TOLERANCE_DEG = 5.0
PRINCIPAL_POINT_TOLERANCE = 0.05  # of the image size: factory calibrations sit within a few pixels
SQUARE_PIXEL_TOLERANCE = 0.02  # |fx - fy| / fx
FPS_PASS, FPS_WARN = 0.9, 0.5  # of the profile's rate
DROPS_WARN = 0.01  # of the frames seen
DEPTH_SCALE_RANGE = (1e-4, 1e-2)  # metres per unit; D400 default 0.001
DEPTH_VALID_PASS, DEPTH_VALID_WARN = 0.5, 0.1
FRAME_AGE_PASS_S = 0.1


@dataclass(slots=True)
class _Measurement:
    """What the read loop saw; frames are summarised, never kept."""

    frames: int = 0
    first: Frame | None = None
    read_times: list[float] = field(default_factory=list)  # our monotonic clock when read returned
    numbers: list[int] = field(default_factory=list)
    device_ms: list[float] = field(default_factory=list)
    depth_frames: int = 0
    depth_valid: list[float] = field(default_factory=list)
    depth_values: list[float] = field(default_factory=list)  # min / median / max per frame
    ages_s: list[float] = field(default_factory=list)
    timeouts: int = 0
    ended: str = ""  # the end-of-recording message
    error: str = ""  # the camera gave up


INJECTIONS = ("dropout",)  # --simulate only: the simulated camera stops sending frames


def run(
    cfg: Config, *, simulate: bool, playback: str | None, duration_s: float, inject: str | None = None
) -> list[Check]:
    """Open the camera (see the module docstring), read for ``duration_s``, judge what came."""
    if inject is not None and (not simulate or inject not in INJECTIONS):
        raise ValueError(f"inject={inject!r}: needs simulate=True and one of {', '.join(INJECTIONS)}")
    camera = _open(cfg.camera, simulate=simulate, playback=playback)
    if inject == "dropout":
        camera.dropout = True  # type: ignore[attr-defined]  # the simulated camera's fault switch
    try:
        measured = _measure(camera, duration_s)
        return _checks(camera, cfg.camera, measured, duration_s)
    finally:
        camera.close()


# ------------------------------------------------------------------------------------- opening


def _open(cam: CameraConfig, *, simulate: bool, playback: str | None) -> Camera:
    if playback:
        return _open_recording(cam, playback)
    if simulate:
        sim = _sim_backend()
        if sim is not None:
            camera: Camera = sim(replace(cam, backend="sim"))
            return camera
        if cam.playback_file:
            return _open_recording(cam, cam.playback_file)
        raise HalOpenError(
            "camera --simulate: this build has no simulator (hal.sim) "
            "and camera.playback_file is empty; pass --playback FILE (a .bag or .db3 recording)"
        )
    return open_camera(cam)


def _open_recording(cam: CameraConfig, path: str) -> Camera:
    # Check everything the recording holds: depth too, whatever camera.depth says.
    return open_playback(replace(cam, backend="playback", playback_file=path, depth=True))


def _sim_backend() -> Any | None:
    try:  # another part of the build; absent in a robot-only install
        importlib.import_module("hal.sim.rig")
    except ImportError:
        return None
    return RigCamera


SIM_WORLD = "warehouse-4"


class RigCamera:
    """The simulator's camera on a lock-step rig of its own (``--simulate``: no simulator is running).

    Closing it closes the rig. With ``dropout`` set each read waits the camera time-out and raises
    HalTimeout, as a camera that stopped sending does (the simulated one would raise at once).
    """

    def __init__(self, cfg: CameraConfig) -> None:
        from hal.sim.rig import SimRig

        self._rig = SimRig(SIM_WORLD)
        try:
            self._camera = self._rig.open_camera(cfg)
            # The first render builds the GL context and uploads the scene (0.5-1.3 s on a loaded
            # 2-core machine): done here, so --duration measures the stream, not that start-up
            # (a 0.6 s window saw "fewer than 2 frames" and failed fps).
            self._camera.read()
        except BaseException:
            self._rig.close()
            raise
        self._timeout_s = cfg.timeout_s
        self.dropout = False

    @property
    def intrinsics(self) -> Intrinsics:
        return self._camera.intrinsics

    @property
    def stats(self) -> Any:
        return self._camera.stats

    def read(self, timeout: float | None = None) -> Frame:
        self._camera.dropout = self.dropout
        try:
            return self._camera.read(timeout)
        except HalTimeout:
            time.sleep(timeout if timeout is not None else self._timeout_s)  # the time-out a camera takes
            raise

    def close(self) -> None:
        self._camera.close()
        self._rig.close()


# ------------------------------------------------------------------------------------ measuring


def _measure(camera: Camera, duration_s: float) -> _Measurement:
    m = _Measurement()
    end = time.monotonic() + duration_s
    while time.monotonic() < end:
        try:
            frame = camera.read()
        except EndOfRecording as exc:
            m.ended = str(exc)
            break
        except HalTimeout:
            m.timeouts += 1
            continue
        except HalIOError as exc:
            m.error = str(exc)
            break
        _summarise(m, frame, getattr(camera, "last_frame_age_s", None))
    return m


def _summarise(m: _Measurement, frame: Frame, age_s: float | None) -> None:
    m.frames += 1
    m.read_times.append(time.monotonic())
    m.numbers.append(frame.frame_number)
    if frame.device_timestamp_ms is not None:
        m.device_ms.append(frame.device_timestamp_ms)
    if m.first is None:
        m.first = frame
    if age_s is not None:
        m.ages_s.append(age_s)
    if frame.depth is not None:
        m.depth_frames += 1
        valid = frame.depth[frame.depth > 0]
        m.depth_valid.append(valid.size / frame.depth.size)
        if valid.size:
            m.depth_values += [float(valid.min()), float(np.median(valid)), float(valid.max())]


# ------------------------------------------------------------------------------------- judging


def _check(name: str, verdict: Verdict, value: str = "", limit: str = "", detail: str = "") -> Check:
    return Check(DEVICE, name, verdict, value, limit, detail)


def _checks(camera: Camera, cam: CameraConfig, m: _Measurement, duration_s: float) -> list[Check]:
    info: DeviceInfo | None = getattr(camera, "device_info", None)
    checks = [_opens(camera, info)]
    if info is not None and not info.is_recording:
        checks.append(_usb(info))
    checks += [
        _profile(camera, cam, info),
        _frame_size(camera, m),
        _frames(m, duration_s),
        _fps(camera, info, m),
        _drops(camera, m),
        _frame_numbers(camera, m),
        _timeouts(camera, m),
        _intrinsics(camera.intrinsics),
        _field_of_view(camera.intrinsics),
    ]
    if info is not None and info.depth is not None:
        checks.append(_depth_scale(info))
    if (info is not None and info.depth is not None) or m.depth_frames or (info is None and cam.depth):
        checks.append(_depth_valid(m))
    if m.ages_s:
        checks.append(_frame_age(m, cam))
    return checks


def _opens(camera: Camera, info: DeviceInfo | None) -> Check:
    if info is None:
        return _check("opens", Verdict.PASS, type(camera).__name__, detail="simulated camera")
    value = f"{info.name or 'RealSense'} S/N {info.serial or '?'}"
    parts = [f"firmware {info.firmware or '?'}"]
    if info.product_line:
        parts.append(f"product line {info.product_line}")
    if info.usb_type:
        parts.append(f"USB {info.usb_type}")
    if info.is_recording:
        parts.insert(0, f"recording {info.source}")
    return _check("opens", Verdict.PASS, value, detail=", ".join(parts))


def _usb(info: DeviceInfo) -> Check:
    ok = info.usb_type.startswith("3")
    detail = "" if ok else "USB 2 limits resolution and rate; use a USB 3 port and cable"
    return _check("usb", judge(ok, warn=True), info.usb_type or "unknown", "USB 3.x", detail)


def _profile(camera: Camera, cam: CameraConfig, info: DeviceInfo | None) -> Check:
    limit = f"{cam.width}x{cam.height} @ {cam.fps} fps (camera.width/height/fps)"
    if info is None:
        intr = camera.intrinsics
        ok = (intr.width, intr.height) == (cam.width, cam.height)
        return _check("stream profile", judge(ok), f"{intr.width}x{intr.height}", limit)
    c = info.color
    ok = (c.width, c.height, c.fps) == (cam.width, cam.height, cam.fps)
    value = str(c) + (f"; {info.depth}" if info.depth else "")
    if info.is_recording:
        detail = "" if ok else "a recording plays at the mode it was made with"
        return _check("stream profile", judge(ok, warn=True), value, limit, detail)
    return _check("stream profile", judge(ok), value, limit)


def _frame_size(camera: Camera, m: _Measurement) -> Check:
    intr = camera.intrinsics
    limit = f"{intr.width}x{intr.height}x3 uint8 (the stream profile)"
    if m.first is None:
        return _check("frame size", Verdict.FAIL, "no frame", limit)
    c = m.first.color
    ok = c.shape == (intr.height, intr.width, 3) and c.dtype == np.uint8
    return _check("frame size", judge(ok), f"{c.shape[1]}x{c.shape[0]}x{c.shape[2]} {c.dtype}", limit)


def _frames(m: _Measurement, duration_s: float) -> Check:
    detail = m.ended or m.error or f"in {duration_s:g} s"
    return _check("frames", judge(m.frames > 0), str(m.frames), "> 0", detail)


def _history(camera: Camera) -> tuple[StreamSample, ...]:
    history: tuple[StreamSample, ...] = getattr(camera, "stream_history", ())
    return history


def _recorded_rate(history: tuple[StreamSample, ...]) -> tuple[float, str] | None:
    """Frames per second on the device clock, from the stream with the most frames in one pass."""
    best: tuple[float, str] | None = None
    for stream in ("color", "depth"):
        ms = [s.device_timestamp_ms for s in history if s.stream == stream and s.sequence == 0]
        if len(ms) >= 2 and ms[-1] > ms[0]:
            rate = (len(ms) - 1) * 1000.0 / (ms[-1] - ms[0])
            if best is None or stream == "color":
                best = (rate, f"{stream} stream, device clock, {len(ms)} frames")
    return best


def _fps(camera: Camera, info: DeviceInfo | None, m: _Measurement) -> Check:
    expected = info.color.fps if info is not None else 0
    limit = f">= {FPS_PASS:.0%} of {expected} fps" if expected else "> 0"
    if info is not None and info.is_recording:
        measured = _recorded_rate(_history(camera))  # playback runs faster than real time
        if measured is None:
            return _check("fps", Verdict.WARN, "n/a", limit, "needs 2 frames of one stream")
        rate, how = measured
    else:
        t = m.read_times
        if len(t) < 2 or t[-1] <= t[0]:
            return _check("fps", Verdict.FAIL, "n/a", limit, "fewer than 2 frames")
        rate, how = (len(t) - 1) / (t[-1] - t[0]), "frames returned by read()"
    if not expected:
        return _check("fps", judge(rate > 0), f"{rate:.1f}", limit, how)
    ratio = rate / expected
    verdict = Verdict.PASS if ratio >= FPS_PASS else judge(False, warn=ratio >= FPS_WARN)
    return _check("fps", verdict, f"{rate:.1f}", limit, how)


def _drops(camera: Camera, m: _Measurement) -> Check:
    extra = camera.stats.extra
    if "drops" in extra:
        drops = int(extra["drops"])
        seen = int(sum(v for k, v in extra.items() if k.endswith("_frames") and k != "depth_unpaired"))
        how = "frame-number gaps, all streams"
    else:
        drops = sum(max(b - a - 1, 0) for a, b in itertools.pairwise(m.numbers))
        seen, how = m.frames, "frame-number gaps"
    ratio = drops / max(seen + drops, 1)
    verdict = Verdict.PASS if drops == 0 else judge(False, warn=ratio <= DROPS_WARN)
    return _check(
        "drops", verdict, str(drops), f"0 (WARN up to {DROPS_WARN:.0%})", f"{how}, {seen} frames seen"
    )


def _frame_numbers(camera: Camera, m: _Measurement) -> Check:
    """Frame numbers and device timestamps must increase within each stream (and each pass)."""
    history = _history(camera)
    streams: dict[tuple[str, int], list[StreamSample]] = {}
    for s in history:
        streams.setdefault((s.stream, s.sequence), []).append(s)
    if not streams and m.numbers:
        streams[("color", 0)] = [
            StreamSample("color", n, t)
            for n, t in zip(m.numbers, m.device_ms or [0.0] * len(m.numbers), strict=False)
        ]
    ok = all(
        b.frame_number > a.frame_number and b.device_timestamp_ms >= a.device_timestamp_ms
        for samples in streams.values()
        for a, b in itertools.pairwise(samples)
    )
    parts = []
    for (stream, sequence), samples in streams.items():
        if sequence == 0:
            first, last = samples[0], samples[-1]
            parts.append(
                f"{stream} #{first.frame_number}..{last.frame_number} "
                f"at {first.device_timestamp_ms:.3f}..{last.device_timestamp_ms:.3f} ms"
            )
    value = "; ".join(parts) if parts else "none"
    return _check("frame numbers", judge(ok and bool(parts)), value, "increasing per stream")


def _timeouts(camera: Camera, m: _Measurement) -> Check:
    stats = camera.stats
    value = f"{stats.timeouts} (reconnects {stats.reconnects})"
    if m.error:
        return _check("time-outs", Verdict.FAIL, value, "0", m.error)
    ok = stats.timeouts == 0 and m.timeouts == 0
    detail = "" if ok else "recovered: frames came after the time-outs" if m.frames else "no frame at all"
    return _check("time-outs", judge(ok, warn=m.frames > 0), value, "0", detail)


def _intrinsics(intr: Intrinsics) -> Check:
    centred = (
        abs(intr.ppx - intr.width / 2) <= PRINCIPAL_POINT_TOLERANCE * intr.width
        and abs(intr.ppy - intr.height / 2) <= PRINCIPAL_POINT_TOLERANCE * intr.height
    )
    square = intr.fx > 0 and abs(intr.fx - intr.fy) / intr.fx <= SQUARE_PIXEL_TOLERANCE
    value = f"fx {intr.fx:.2f} fy {intr.fy:.2f} ppx {intr.ppx:.2f} ppy {intr.ppy:.2f}"
    coeffs = ", ".join(f"{c:g}" for c in intr.coeffs)
    limit = (
        f"fx ~ fy within {SQUARE_PIXEL_TOLERANCE:.0%}, principal point within {PRINCIPAL_POINT_TOLERANCE:.0%}"
    )
    detail = f"{intr.width}x{intr.height}, {intr.model} [{coeffs}]"
    return _check("intrinsics", judge(centred and square, warn=intr.fx > 0), value, limit, detail)


def _expected_fov(intr: Intrinsics) -> tuple[float, float]:
    """D435 colour: the vertical FOV is fixed, the horizontal one follows the aspect ratio."""
    half_v = math.radians(D435_VFOV_DEG / 2)
    return math.degrees(2 * math.atan(math.tan(half_v) * intr.width / intr.height)), D435_VFOV_DEG


def _field_of_view(intr: Intrinsics) -> Check:
    h_exp, v_exp = _expected_fov(intr)
    h, v = intr.hfov_deg, intr.vfov_deg
    ok = abs(h - h_exp) <= FOV_TOLERANCE_DEG and abs(v - v_exp) <= FOV_TOLERANCE_DEG
    limit = f"{h_exp:.1f} x {v_exp:.1f} deg +-{FOV_TOLERANCE_DEG:g}"
    return _check(
        "field of view",
        judge(ok, warn=True),
        f"{h:.1f} x {v:.1f} deg",
        limit,
        "D435 colour: 69 x 42 deg at 16:9",
    )


def _depth_scale(info: DeviceInfo) -> Check:
    scale = info.depth_scale
    lo, hi = DEPTH_SCALE_RANGE
    ok = scale is not None and lo <= scale <= hi
    value = f"{scale:.6f} m/unit" if scale is not None else "none"
    return _check(
        "depth scale", judge(ok), value, f"{lo:g}..{hi:g} (D400 default 0.001)", str(info.depth or "")
    )


def _depth_valid(m: _Measurement) -> Check:
    limit = f">= {DEPTH_VALID_PASS:.0%} of pixels > 0 (WARN >= {DEPTH_VALID_WARN:.0%})"
    if not m.depth_valid:
        return _check("depth valid", Verdict.WARN, "no depth", limit, "no depth frame was paired with colour")
    fraction = float(np.mean(m.depth_valid))
    verdict = (
        Verdict.PASS if fraction >= DEPTH_VALID_PASS else judge(False, warn=fraction >= DEPTH_VALID_WARN)
    )
    detail = f"{m.depth_frames} frames aligned to colour"
    if m.depth_values:
        v = m.depth_values
        detail += f", {min(v[0::3]):.2f}..{max(v[2::3]):.2f} m, median {float(np.median(v[1::3])):.2f} m"
    return _check("depth valid", verdict, f"{fraction:.1%}", limit, detail)


def _frame_age(m: _Measurement, cam: CameraConfig) -> Check:
    worst = max(m.ages_s)
    verdict = Verdict.PASS if worst <= FRAME_AGE_PASS_S else judge(False, warn=worst <= cam.timeout_s)
    limit = f"<= {FRAME_AGE_PASS_S * 1000:.0f} ms (FAIL over camera.timeout_s)"
    detail = f"median {float(np.median(m.ages_s)) * 1000:.1f} ms, host arrival to read()"
    return _check("frame age", verdict, f"{worst * 1000:.1f} ms", limit, detail)
