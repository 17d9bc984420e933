"""Intel RealSense D435i: live colour (+ depth aligned to colour), and playback of .bag / .db3 files.

Both backends are one class, ``RealSenseCamera``, over a small *source* that only delivers
librealsense frames: ``_LiveSource`` (a ``pipeline`` on the device chosen by serial) or
``_PlaybackSource`` (a recording). Frame conversion (RGB, depth in metres, alignment with
``rs.align``), intrinsics, drop counting and the time-out / reconnect policy live in the camera, so
a recording exercises exactly the code the robot runs.

Playback, as measured with pyrealsense2 2.59 (see docs/protocols/realsense.md):

* ``pipeline`` playback drops the first frame in about half the runs, and so does one playback
  device with several sensors started: the file reader begins with the first sensor's ``start``
  and drops frames of sensors not started yet (we saw 1 % of runs of the real D435 bag lose its
  colour frame, a third of runs of a 20-frame .db3 lose frames, some duplicate them).
  So each recorded stream gets **its own playback device** (its own ``rs.context``: one context
  refuses to load a file twice), started alone: no start race, every frame, every run.
* ``set_real_time(False)`` makes the reader wait for our callback: back-pressure, no drops. An
  ``rs.frame_queue`` given to ``sensor.start`` deadlocks once the recording is longer than the
  queue (its enqueue blocks holding the GIL), so frames go through a Python callback into a
  bounded ``queue.Queue`` whose blocking ``put`` releases the GIL.
* The reader flushes our callback before it reports ``playback_status.stopped`` at end of file, so
  "stopped and queue empty" is a deterministic end of recording: ``read`` raises
  ``EndOfRecording`` (a ``HalIOError``, never a ``HalTimeout``: nothing will ever come), or, with
  ``loop=True``, starts the recording again.

Error semantics of ``read``: ``HalTimeout`` is transient (no frame within the time-out; the live
camera is being reset and reopened in the background); a plain ``HalIOError`` is final (the camera
gave up after ``max_reconnects`` resets, or the recording ended or is unreadable).

pyrealsense2 is imported inside ``open_live`` / ``open_playback``: importing this module never
fails, a missing library is a one-line ``HalOpenError`` at open.
"""

from __future__ import annotations

import contextlib
import queue
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt
import structlog

from hal.config import CameraConfig
from hal.types import DeviceStats, Frame, HalIOError, HalOpenError, HalTimeout, Intrinsics, UInt8Image

log = structlog.get_logger(__name__)

QUEUE_DEPTH = 4  # frames buffered per recorded stream; the reader waits when it is full
POLL_S = 0.02  # how often a waiting read looks at the end-of-file flag
RECONNECT_WAIT_S = 10.0  # a D435 re-enumerates within a few seconds after hardware_reset
HISTORY = 512  # raw stream samples kept for diagnostics
RECORDING_SUFFIXES = (".bag", ".db3")


class EndOfRecording(HalIOError):
    """The recording has no more frames (playback without ``loop``)."""


class _SourceLost(Exception):
    """The source stopped delivering: USB disconnect, pipeline error (internal, never escapes)."""


class _StreamEnded(Exception):
    """One recorded stream reached end of file (internal)."""


# ---------------------------------------------------------------------------------- descriptions


@dataclass(frozen=True, slots=True)
class StreamProfile:
    """One stream as librealsense describes it, e.g. colour 640x480 rgb8 @ 6 fps."""

    stream: str  # "color" | "depth"
    width: int
    height: int
    fps: int
    format: str  # librealsense's name: "rgb8", "z16", ...

    def __str__(self) -> str:
        return f"{self.stream} {self.width}x{self.height} {self.format} @ {self.fps} fps"


@dataclass(frozen=True, slots=True)
class DeviceInfo:
    """What the device (or the device that made the recording) says about itself."""

    name: str
    serial: str
    firmware: str
    product_line: str  # "" when not reported (old firmware, old recordings)
    usb_type: str  # USB type descriptor, "3.2"; "" when not reported
    source: str  # "live", or the recording's path
    color: StreamProfile
    depth: StreamProfile | None = None
    depth_scale: float | None = None  # metres per depth unit
    depth_intrinsics: Intrinsics | None = None  # of the raw depth stream, before alignment

    @property
    def is_recording(self) -> bool:
        return self.source != "live"


@dataclass(frozen=True, slots=True)
class StreamSample:
    """One raw frame as it came from librealsense: the basis of drop counts and recorded rates."""

    stream: str
    frame_number: int
    device_timestamp_ms: float
    sequence: int = 0  # playback loop index: frame numbers restart with each pass


@dataclass(slots=True)
class _RawFrames:
    """What a source delivers: a colour frame, maybe a depth frame, maybe their frameset."""

    color: Any
    depth: Any | None = None
    frameset: Any | None = None  # the pipeline's frameset; playback composes one for rs.align


class _Source(Protocol):
    info: DeviceInfo
    intrinsics: Intrinsics
    recoverable: bool

    def next_frames(self, timeout_s: float) -> _RawFrames | None: ...  # None: time-out

    def take_samples(self) -> list[StreamSample]: ...

    def recover(self, cancel: threading.Event) -> None: ...

    def close(self) -> None: ...


# ------------------------------------------------------------------------------------- helpers


def _import_rs() -> Any:
    try:
        import pyrealsense2 as rs
    except (ImportError, OSError) as exc:  # OSError: the wheel is there but libusb is not
        raise HalOpenError(f"pyrealsense2 is not installed / libusb-1.0.so.0 missing ({exc})") from None
    return rs


def _enum_name(value: Any) -> str:
    """pybind11 enums print as 'format.rgb8'; we keep 'rgb8'."""
    name = getattr(value, "name", None)
    return str(name) if name else str(value).rsplit(".", 1)[-1]


def _to_intrinsics(intr: Any) -> Intrinsics:
    return Intrinsics(
        width=int(intr.width),
        height=int(intr.height),
        fx=float(intr.fx),
        fy=float(intr.fy),
        ppx=float(intr.ppx),
        ppy=float(intr.ppy),
        model=_enum_name(intr.model),
        coeffs=tuple(float(c) for c in intr.coeffs),
    )


def _describe(profile: Any) -> StreamProfile:
    video = profile.as_video_stream_profile()
    return StreamProfile(
        stream=_enum_name(profile.stream_type()),
        width=int(video.width()),
        height=int(video.height()),
        fps=int(profile.fps()),
        format=_enum_name(profile.format()),
    )


def _info(rs: Any, device: Any, key: str) -> str:
    camera_info = getattr(rs.camera_info, key)
    return str(device.get_info(camera_info)) if device.supports(camera_info) else ""


def _sample(frame: Any, sequence: int) -> StreamSample:
    return StreamSample(
        stream=_enum_name(frame.get_profile().stream_type()),
        frame_number=int(frame.get_frame_number()),
        device_timestamp_ms=float(frame.get_timestamp()),
        sequence=sequence,
    )


def _rgb(rs: Any, frame: Any) -> UInt8Image:
    """A copy of the colour frame as HxWx3 RGB (the frame's buffer goes back to librealsense)."""
    data = np.asanyarray(frame.get_data())
    fmt = frame.get_profile().format()
    if fmt == rs.format.rgb8:
        return np.array(data, dtype=np.uint8, copy=True)
    if fmt == rs.format.bgr8:
        return np.ascontiguousarray(data[..., ::-1])
    if fmt == rs.format.rgba8:
        return np.ascontiguousarray(data[..., :3])
    if fmt == rs.format.bgra8:
        return np.ascontiguousarray(data[..., 2::-1])
    if fmt == rs.format.yuyv:
        import cv2  # only for YUYV recordings; live colour is asked for in RGB8

        pairs = np.ascontiguousarray(data).reshape(frame.get_height(), frame.get_width(), 2)
        return np.asarray(cv2.cvtColor(pairs, cv2.COLOR_YUV2RGB_YUYV), dtype=np.uint8)
    raise HalIOError(f"colour format {_enum_name(fmt)} is not supported (rgb8, bgr8, rgba8, bgra8, yuyv)")


class _Composer:
    """Builds a frameset from a colour and a depth frame: ``rs.align`` only takes framesets."""

    def __init__(self, rs: Any) -> None:
        self._out = rs.frame_queue(2)
        self._parts: list[Any] = []
        self._block = rs.processing_block(self._compose)
        self._block.start(self._out)

    def _compose(self, frame: Any, source: Any) -> None:
        del frame  # the parts were set by __call__; invoke() only triggers us
        source.frame_ready(source.allocate_composite_frame(self._parts))

    def __call__(self, color: Any, depth: Any) -> Any:
        self._parts = [depth, color]
        try:
            self._block.invoke(color)  # synchronous: the frameset is queued when this returns
            ok, frameset = self._out.try_wait_for_frame(1000)
        finally:
            self._parts = []
        if not ok:
            raise HalIOError("librealsense did not compose the depth and colour frames")
        return frameset.as_frameset()


# --------------------------------------------------------------------------------------- camera


class RealSenseCamera:
    """A RealSense camera or recording behind the ``hal.types.Camera`` protocol.

    ``read`` returns one ``Frame``: colour RGB, depth (when asked) in metres aligned to colour,
    stamped with ``clock()`` when roomnav got it, carrying the device's timestamp and frame number.
    Use ``open_live`` / ``open_playback``; the constructor takes an already opened source.
    """

    def __init__(self, source: _Source, cfg: CameraConfig, *, clock: Callable[[], float] = time.monotonic):
        self._rs = _import_rs()
        self._source = source
        self._cfg = cfg
        self._clock = clock
        self._stats = DeviceStats()
        self._history: deque[StreamSample] = deque(maxlen=HISTORY)
        self._last_number: dict[tuple[str, int], int] = {}
        self._align: Any | None = None
        self._composer: _Composer | None = None
        self._last_age_s: float | None = None
        self._attempts = 0  # resets since the last good frame
        self._recovery: threading.Thread | None = None
        self._recovery_error: Exception | None = None
        self._cancel = threading.Event()
        self._fatal: HalIOError | None = None
        self._closed = False
        for key in ("drops", "color_frames", "depth_frames", "depth_unpaired", "loops", "reset_attempts"):
            self._stats.extra[key] = 0.0

    # ---- protocol

    @property
    def intrinsics(self) -> Intrinsics:
        """Colour intrinsics; aligned depth shares them."""
        return self._source.intrinsics

    @property
    def stats(self) -> DeviceStats:
        """samples = frames returned; extra: drops (frame-number gaps), per-stream counts, loops."""
        return self._stats

    @property
    def device_info(self) -> DeviceInfo:
        return self._source.info

    @property
    def stream_history(self) -> tuple[StreamSample, ...]:
        """The last raw frames of every stream, oldest first (depth frames not paired included)."""
        return tuple(self._history)

    @property
    def last_frame_age_s(self) -> float | None:
        """Host arrival (librealsense metadata) to ``read`` returning it; None for recordings."""
        return self._last_age_s

    def read(self, timeout: float | None = None) -> Frame:
        """The next frame within ``timeout`` s (default ``camera.timeout_s``).

        Raises HalTimeout when none came (the live camera is then reset in the background),
        EndOfRecording at the end of a recording, HalIOError when the camera gave up.
        """
        if self._closed:
            raise HalIOError("RealSense camera is closed")
        if self._fatal is not None:
            raise HalIOError(str(self._fatal))
        limit = self._cfg.timeout_s if timeout is None else timeout
        deadline = time.monotonic() + max(limit, 0.0)
        if not self._wait_recovery(deadline):
            self._stats.timeouts += 1
            raise HalTimeout(
                f"{self._name()}: resetting the camera (attempt {self._attempts} of "
                f"{self._cfg.max_reconnects}), no frame within {limit:.3g} s"
            )
        try:
            raw = self._source.next_frames(max(deadline - time.monotonic(), 0.0))
        except _SourceLost as exc:
            self._stats.errors += 1
            log.warning("realsense_lost", device=self._name(), error=str(exc))
            self._start_recovery(str(exc))
            raise HalTimeout(
                f"{self._name()}: {exc}; resetting the camera (attempt {self._attempts} "
                f"of {self._cfg.max_reconnects})"
            ) from None
        finally:
            self._count(self._source.take_samples())
        if raw is None:
            self._stats.timeouts += 1
            self._start_recovery(f"no frame within {limit:.3g} s")
            raise HalTimeout(f"{self._name()}: no frame within {limit:.3g} s")
        frame = self._convert(raw)
        self._attempts = 0
        self._stats.samples += 1
        return frame

    def close(self) -> None:
        """Stop streaming and any reset in progress; safe to call twice."""
        if self._closed:
            return
        self._closed = True
        self._cancel.set()
        if self._recovery is not None:
            self._recovery.join(timeout=RECONNECT_WAIT_S + 5.0)
            self._recovery = None
        self._source.close()
        self._align = None
        self._composer = None

    def __enter__(self) -> RealSenseCamera:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---- conversion: the one path for live and recorded frames

    def _convert(self, raw: _RawFrames) -> Frame:
        arrival = self._clock()
        color = _rgb(self._rs, raw.color)
        depth_m: npt.NDArray[np.float32] | None = None
        if raw.depth is not None:
            depth_m = self._aligned_depth(raw)
        elif self._cfg.depth:
            self._stats.extra["depth_unpaired"] += 1
        self._last_age_s = self._age_s(raw.color)
        return Frame(
            timestamp=arrival,
            frame_number=int(raw.color.get_frame_number()),
            color=color,
            intrinsics=self.intrinsics,
            depth=depth_m,
            device_timestamp_ms=float(raw.color.get_timestamp()),
        )

    def _aligned_depth(self, raw: _RawFrames) -> npt.NDArray[np.float32]:
        rs = self._rs
        if self._align is None:
            self._align = rs.align(rs.stream.color)
        frameset = raw.frameset
        if frameset is None:
            if self._composer is None:
                self._composer = _Composer(rs)
            frameset = self._composer(raw.color, raw.depth)
        depth = self._align.process(frameset).get_depth_frame()
        if not depth:
            raise HalIOError(f"{self._name()}: rs.align returned no depth frame")
        scale = self._source.info.depth_scale or float(depth.get_units())
        units = np.asanyarray(depth.get_data())
        return units.astype(np.float32) * np.float32(scale)

    def _age_s(self, color: Any) -> float | None:
        if self._source.info.is_recording:
            return None
        toa = self._rs.frame_metadata_value.time_of_arrival
        if not color.supports_frame_metadata(toa):
            return None
        return max(time.time() - color.get_frame_metadata(toa) / 1000.0, 0.0)  # both system clock

    # ---- counting

    def _count(self, samples: list[StreamSample]) -> None:
        for s in samples:
            self._history.append(s)
            key = f"{s.stream}_frames"
            self._stats.extra[key] = self._stats.extra.get(key, 0.0) + 1
            self._stats.extra["loops"] = float(max(self._stats.extra["loops"], s.sequence))
            last = self._last_number.get((s.stream, s.sequence))
            if last is not None and s.frame_number > last + 1:
                gap = float(s.frame_number - last - 1)  # frames the device numbered but we never saw
                self._stats.extra["drops"] += gap
                self._stats.extra[f"drops_{s.stream}"] = self._stats.extra.get(f"drops_{s.stream}", 0.0) + gap
            self._last_number[(s.stream, s.sequence)] = s.frame_number

    # ---- recovery: stop, hardware reset, reopen, on a thread so read() keeps its time-out

    def _start_recovery(self, reason: str) -> None:
        if not self._source.recoverable:
            return
        if self._recovery is not None and self._recovery.is_alive():
            return
        if self._attempts >= self._cfg.max_reconnects:
            detail = f"; last reset failed: {self._recovery_error}" if self._recovery_error else ""
            self._fatal = HalIOError(
                f"{self._name()}: no frames after {self._attempts} resets ({reason}){detail}"
            )
            log.error("realsense_gave_up", device=self._name(), reason=reason, resets=self._attempts)
            raise self._fatal
        self._attempts += 1
        self._stats.extra["reset_attempts"] += 1
        self._recovery_error = None
        log.warning("realsense_reset", device=self._name(), reason=reason, attempt=self._attempts)
        self._recovery = threading.Thread(target=self._recover, name="realsense-recover", daemon=True)
        self._recovery.start()

    def _recover(self) -> None:
        try:
            self._source.recover(self._cancel)
        except Exception as exc:  # surfaced by the next read, which starts the next attempt or gives up
            self._recovery_error = exc
            log.warning("realsense_reset_failed", device=self._name(), error=str(exc), attempt=self._attempts)
        else:
            self._stats.reconnects += 1

    def _wait_recovery(self, deadline: float) -> bool:
        """True when no reset is running (any more) by ``deadline``."""
        thread = self._recovery
        if thread is None:
            return True
        thread.join(timeout=max(deadline - time.monotonic(), 0.0))
        if thread.is_alive():
            return False
        self._recovery = None
        return True

    def _name(self) -> str:
        info = self._source.info
        return f"RealSense {info.serial}" if not info.is_recording else f"recording {info.source}"


# ----------------------------------------------------------------------------------------- live


class _LiveSource:
    """A ``pipeline`` on one device: colour RGB8 and optionally depth Z16 at the configured mode."""

    recoverable = True

    def __init__(self, rs: Any, cfg: CameraConfig) -> None:
        self._rs = rs
        self._cfg = cfg
        self._ctx = rs.context()
        self._serial = self._find_serial()
        self._pipeline: Any | None = None
        self._samples: list[StreamSample] = []
        self._start()

    def _devices(self) -> dict[str, Any]:
        return {str(d.get_info(self._rs.camera_info.serial_number)): d for d in self._ctx.query_devices()}

    def _find_serial(self) -> str:
        devices = self._devices()
        wanted = self._cfg.serial
        if not devices:
            suffix = f" with serial {wanted}" if wanted else ""
            raise HalOpenError(f"no RealSense camera found{suffix} (is it plugged in, on USB 3, udev rules?)")
        if not wanted:
            return next(iter(devices))
        if wanted not in devices:
            raise HalOpenError(
                f"no RealSense camera found with serial {wanted} (connected: {', '.join(devices)})"
            )
        return wanted

    def _start(self) -> None:
        rs, cfg = self._rs, self._cfg
        config = rs.config()
        config.enable_device(self._serial)
        config.enable_stream(rs.stream.color, cfg.width, cfg.height, rs.format.rgb8, cfg.fps)
        if cfg.depth:
            config.enable_stream(rs.stream.depth, cfg.width, cfg.height, rs.format.z16, cfg.fps)
        pipeline = rs.pipeline(self._ctx)
        mode = f"colour {cfg.width}x{cfg.height} @ {cfg.fps} fps" + (" + depth" if cfg.depth else "")
        try:
            profile = pipeline.start(config)
        except RuntimeError as exc:
            raise HalOpenError(f"RealSense {self._serial}: cannot stream {mode}: {exc}") from None
        self._pipeline = pipeline
        device = profile.get_device()
        color = profile.get_stream(rs.stream.color)
        self.intrinsics = _to_intrinsics(color.as_video_stream_profile().get_intrinsics())
        depth = profile.get_stream(rs.stream.depth) if cfg.depth else None
        depth_intrinsics = depth.as_video_stream_profile().get_intrinsics() if depth else None
        self.info = DeviceInfo(
            name=_info(rs, device, "name"),
            serial=self._serial,
            firmware=_info(rs, device, "firmware_version"),
            product_line=_info(rs, device, "product_line"),
            usb_type=_info(rs, device, "usb_type_descriptor"),
            source="live",
            color=_describe(color),
            depth=_describe(depth) if depth else None,
            depth_scale=float(device.first_depth_sensor().get_depth_scale()) if depth else None,
            depth_intrinsics=_to_intrinsics(depth_intrinsics) if depth_intrinsics else None,
        )

    def next_frames(self, timeout_s: float) -> _RawFrames | None:
        if self._pipeline is None:
            raise _SourceLost("not streaming")
        deadline = time.monotonic() + timeout_s
        while True:
            wait_ms = max(int((deadline - time.monotonic()) * 1000), 1)
            try:
                ok, frameset = self._pipeline.try_wait_for_frames(wait_ms)
            except RuntimeError as exc:  # device gone, pipeline stopped under us
                raise _SourceLost(str(exc)) from None
            if not ok:
                return None
            color = frameset.get_color_frame()
            depth = frameset.get_depth_frame() if self._cfg.depth else None
            self._samples += [_sample(f, 0) for f in (color, depth) if f]
            if color:  # the syncer can emit a depth-only set while colour starts up
                return _RawFrames(color=color, depth=depth or None, frameset=frameset if depth else None)
            if time.monotonic() >= deadline:
                return None

    def take_samples(self) -> list[StreamSample]:
        samples, self._samples = self._samples, []
        return samples

    def recover(self, cancel: threading.Event) -> None:
        """Stop, hardware reset, wait for the device to come back, start again."""
        self._stop()
        device = self._devices().get(self._serial)
        if device is not None:
            try:
                device.hardware_reset()
            except RuntimeError as exc:
                log.warning("realsense_reset_failed", serial=self._serial, error=str(exc))
            cancel.wait(1.0)  # the device drops off the bus before it re-enumerates
        deadline = time.monotonic() + RECONNECT_WAIT_S
        while self._serial not in self._devices():
            if cancel.is_set() or time.monotonic() >= deadline:
                raise HalOpenError(
                    f"RealSense {self._serial} did not come back within {RECONNECT_WAIT_S:.0f} s"
                )
            cancel.wait(0.25)
        if not cancel.is_set():
            self._start()

    def _stop(self) -> None:
        pipeline, self._pipeline = self._pipeline, None
        if pipeline is not None:
            with contextlib.suppress(RuntimeError):  # already stopped, or the device is gone
                pipeline.stop()

    def close(self) -> None:
        self._stop()


# ------------------------------------------------------------------------------------- playback


class _PlaybackStream:
    """One recorded stream on a playback device of its own, feeding a bounded queue.

    Started alone, so the reader cannot run ahead of a sensor that is not started yet.
    """

    def __init__(self, rs: Any, path: Path, stream: Any, sequence: int) -> None:
        self._rs = rs
        self._sequence = sequence
        self._queue: queue.Queue[Any] = queue.Queue(maxsize=QUEUE_DEPTH)
        self._closing = threading.Event()
        self._playing = threading.Event()
        self._ended = threading.Event()
        self._head: Any | None = None
        self._sensor: Any | None = None
        self.samples: list[StreamSample] = []
        self.profile: Any | None = None
        self.profiles: list[Any] = []
        self._ctx = rs.context()  # one context per stream: a context loads a file only once
        try:
            self.device = self._ctx.load_device(str(path))
        except RuntimeError as exc:
            raise HalOpenError(f"{path}: not a readable RealSense recording: {exc}") from None
        try:
            self._start(stream)
        except RuntimeError as exc:  # a file whose header loads but whose streams do not
            self.close()
            raise HalOpenError(f"{path}: cannot play the recording: {exc}") from None

    def _start(self, stream: Any) -> None:
        playback = self.device.as_playback()
        playback.set_real_time(False)  # every frame, as fast as we read
        playback.set_status_changed_callback(self._on_status)
        self.profiles = [p for s in self.device.query_sensors() for p in s.get_stream_profiles()]
        found = _find_stream(self.device, stream)
        if found is not None:
            sensor, self.profile = found
            sensor.open(self.profile)
            self._sensor = sensor
            sensor.start(self._on_frame)

    # Both callbacks run on librealsense's reader thread: no logging there (it would register a
    # dummy Python thread), only queue and event operations, which release the GIL while waiting.
    def _on_frame(self, frame: Any) -> None:
        while not self._closing.is_set():
            try:
                self._queue.put(frame, timeout=0.05)
                return
            except queue.Full:
                continue

    def _on_status(self, status: Any) -> None:
        if status == self._rs.playback_status.playing:
            self._playing.set()
        elif status == self._rs.playback_status.stopped and self._playing.is_set():
            self._ended.set()  # the reader flushed our callback before saying so

    def peek(self, deadline: float) -> Any | None:
        """The next frame without taking it; None on time-out; _StreamEnded at end of file."""
        if self._head is not None:
            return self._head
        while True:
            wait = min(POLL_S, deadline - time.monotonic())
            try:
                frame = self._queue.get(timeout=wait) if wait > 0 else self._queue.get_nowait()
            except queue.Empty:
                if self._ended.is_set() and self._queue.empty():
                    raise _StreamEnded from None
                if time.monotonic() >= deadline:
                    return None
                continue
            self._head = frame
            self.samples.append(_sample(frame, self._sequence))
            return frame

    def pop(self) -> Any | None:
        frame, self._head = self._head, None
        return frame

    def drain(self) -> None:
        """Read to the end of file so every remaining frame is counted."""
        deadline = time.monotonic() + 5.0
        try:
            while self.peek(deadline) is not None:
                self.pop()
        except _StreamEnded:
            pass

    def close(self) -> None:
        self._closing.set()  # a callback blocked on a full queue returns within 50 ms
        self._head = None
        while True:
            try:
                self._queue.get_nowait()
            except queue.Empty:
                break
        if self._sensor is not None:
            for step in (self._sensor.stop, self._sensor.close):
                with contextlib.suppress(RuntimeError):  # the reader stopped it at end of file
                    step()
            self._sensor = None
        # Drop every librealsense object now, while Python is alive: a playback device destroyed
        # during interpreter shutdown calls our status callback into a dying interpreter (segfault
        # at exit in about half the runs of a process that opened a recording and closed it early).
        self.profile = None
        self.profiles = []
        self.device = None
        self._ctx = None


def _find_stream(device: Any, stream: Any) -> tuple[Any, Any] | None:
    for sensor in device.query_sensors():
        for profile in sensor.get_stream_profiles():
            if profile.stream_type() == stream and profile.is_video_stream_profile():
                return sensor, profile
    return None


class _PlaybackSource:
    """A recording: colour, and depth paired with it by the device timestamp."""

    recoverable = False

    def __init__(self, rs: Any, cfg: CameraConfig, path: Path, loop: bool) -> None:
        self._rs = rs
        self._path = path
        self._want_depth = cfg.depth
        self._loop = loop
        self._sequence = 0
        self._colors = 0
        self._samples: list[StreamSample] = []
        self._color, self._depth = self._open_streams()
        self._depth_prev: Any | None = None
        try:
            self.info = self._describe()
            color_profile = self._color.profile
            assert color_profile is not None  # _open_streams checked it
            self.intrinsics = _to_intrinsics(color_profile.as_video_stream_profile().get_intrinsics())
        except RuntimeError as exc:
            self.close()
            raise HalOpenError(f"{path}: the recording has no usable stream description: {exc}") from None

    def _open_streams(self) -> tuple[_PlaybackStream, _PlaybackStream | None]:
        rs = self._rs
        color = _PlaybackStream(rs, self._path, rs.stream.color, self._sequence)
        if color.profile is None:
            streams = ", ".join(str(_describe(p)) for p in color.profiles if p.is_video_stream_profile())
            color.close()
            raise HalOpenError(
                f"{self._path}: the recording has no colour stream (it has: {streams or 'none'})"
            )
        has_depth = any(p.stream_type() == rs.stream.depth for p in color.profiles)
        depth = None
        if self._want_depth and has_depth:
            try:
                depth = _PlaybackStream(rs, self._path, rs.stream.depth, self._sequence)
            except HalOpenError:
                color.close()
                raise
        return color, depth

    def _describe(self) -> DeviceInfo:
        rs, device = self._rs, self._color.device
        assert self._color.profile is not None
        depth_profile = self._depth.profile if self._depth is not None else None
        scale = None
        if depth_profile is not None:
            assert self._depth is not None
            scale = float(self._depth.device.first_depth_sensor().get_depth_scale())
        return DeviceInfo(
            name=_info(rs, device, "name"),
            serial=_info(rs, device, "serial_number"),
            firmware=_info(rs, device, "firmware_version"),
            product_line=_info(rs, device, "product_line"),
            usb_type=_info(rs, device, "usb_type_descriptor"),
            source=str(self._path),
            color=_describe(self._color.profile),
            depth=_describe(depth_profile) if depth_profile is not None else None,
            depth_scale=scale,
            depth_intrinsics=(
                _to_intrinsics(depth_profile.as_video_stream_profile().get_intrinsics())
                if depth_profile is not None
                else None
            ),
        )

    def next_frames(self, timeout_s: float) -> _RawFrames | None:
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                color = self._color.peek(deadline)
            except _StreamEnded:
                self._end_of_pass()  # raises EndOfRecording unless looping
                continue
            if color is None:
                return None
            depth = None
            if self._depth is not None:
                depth = self._match_depth(float(color.get_timestamp()), deadline)
                if depth is _TIMED_OUT:
                    return None  # the colour frame stays at the head for the next read
            self._color.pop()
            self._colors += 1
            return _RawFrames(color=color, depth=depth)

    def _match_depth(self, color_ms: float, deadline: float) -> Any | None:
        """The depth frame nearest in device time, within one depth frame period; else None."""
        assert self._depth is not None and self.info.depth is not None
        head = None
        while True:
            try:
                head = self._depth.peek(deadline)
            except _StreamEnded:
                head = None
                break
            if head is None:
                return _TIMED_OUT
            if float(head.get_timestamp()) >= color_ms:
                break  # kept at the head: the next colour frame may pair with it too
            self._depth_prev = self._depth.pop()
        candidates = [f for f in (self._depth_prev, head) if f is not None]
        if not candidates:
            return None
        best = min(candidates, key=lambda f: abs(float(f.get_timestamp()) - color_ms))
        period_ms = 1000.0 / max(self.info.depth.fps, 1)
        return best if abs(float(best.get_timestamp()) - color_ms) <= period_ms else None

    def _end_of_pass(self) -> None:
        if self._depth is not None:
            self._depth.drain()
        if not self._loop or self._colors == 0:
            raise EndOfRecording(f"{self._path}: end of recording (colour frames played: {self._colors})")
        self._close_streams()
        self._sequence += 1
        self._colors = 0
        self._color, self._depth = self._open_streams()
        self._depth_prev = None

    def take_samples(self) -> list[StreamSample]:
        samples, self._samples = self._samples, []
        for stream in (self._color, self._depth):
            if stream is not None:
                samples += stream.samples
                stream.samples = []
        return samples

    def recover(self, cancel: threading.Event) -> None:
        raise HalIOError(f"{self._path}: a recording cannot be reset")

    def _close_streams(self) -> None:
        for stream in (self._color, self._depth):
            if stream is not None:
                self._samples += stream.samples  # still to be counted by the camera
                stream.samples = []
                stream.close()
        self._depth_prev = None

    def close(self) -> None:
        self._close_streams()


_TIMED_OUT: Any = object()  # _match_depth: the depth stream did not answer in time


# ---------------------------------------------------------------------------------- open_* APIs


def open_live(
    cfg: CameraConfig, *, clock: Callable[[], float] = time.monotonic, **context: Any
) -> RealSenseCamera:
    """The camera with serial ``cfg.serial`` (empty: the first found); other ``context`` is ignored.

    Raises HalOpenError when pyrealsense2 is missing, no camera is connected, or the mode is refused.
    """
    del context  # sim-only arguments of hal.open_camera
    rs = _import_rs()
    source = _LiveSource(rs, cfg)
    log.info("realsense_open", serial=source.info.serial, name=source.info.name, color=str(source.info.color))
    return RealSenseCamera(source, cfg, clock=clock)


def open_playback(
    cfg: CameraConfig,
    *,
    clock: Callable[[], float] = time.monotonic,
    loop: bool = False,
    **context: Any,
) -> RealSenseCamera:
    """Play ``cfg.playback_file`` (.bag or .db3) frame by frame, not in real time.

    Depth is paired with colour when ``cfg.depth`` and the recording has it. ``loop`` starts the
    recording again at its end instead of raising EndOfRecording. A missing, unreadable or corrupt
    file raises HalOpenError naming it.
    """
    del context
    path = Path(cfg.playback_file)
    if not cfg.playback_file:
        raise HalOpenError("camera.playback_file is empty: name a .bag or .db3 recording")
    if not path.is_file():
        raise HalOpenError(f"{path}: no such recording")
    if path.suffix.lower() not in RECORDING_SUFFIXES:
        raise HalOpenError(f"{path}: not a RealSense recording (expected {' or '.join(RECORDING_SUFFIXES)})")
    rs = _import_rs()
    source = _PlaybackSource(rs, cfg, path, loop)
    log.info("realsense_playback", file=str(path), color=str(source.info.color), depth=str(source.info.depth))
    return RealSenseCamera(source, cfg, clock=clock)


__all__ = [
    "DeviceInfo",
    "EndOfRecording",
    "RealSenseCamera",
    "StreamProfile",
    "StreamSample",
    "open_live",
    "open_playback",
]
