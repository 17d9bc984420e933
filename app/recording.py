"""Recordings: one MCAP file per mapping drive (docs/recording-format.md is the specification).

Colour frames (JPEG), optional depth, laser scans, wheel odometry, wheel states and room labels
lie on separate channels in schemas Foxglove Studio displays (``foxglove.CompressedImage``,
``foxglove.LaserScan``, ...). Every message's log time is the sample's own timestamp on the HAL's
one clock, in nanoseconds; the wall-clock time at the start is kept in the file's metadata.

Crash safety: the writer ends a chunk at least every ``chunk_duration_s`` (of sample time and of
wall time, whichever comes first), writes it out and fsyncs the file, so a process killed
mid-drive loses at most the chunk in progress. ``RecordingReader`` opens complete files through
the summary and truncated ones with a linear scan that stops at the first unreadable byte.
"""

from __future__ import annotations

import functools
import json
import math
import os
import struct
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime
from pathlib import Path
from types import TracebackType
from typing import IO, Any, Final, TypeVar, cast

import cv2
import numpy as np
import numpy.typing as npt
import zstandard
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.LaserScan_pb2 import LaserScan
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from google.protobuf.message import DecodeError
from google.protobuf.timestamp_pb2 import Timestamp
from mcap.exceptions import McapError
from mcap.reader import SeekingReader
from mcap.records import Attachment, Channel, Chunk, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.summary import Summary
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer
from mcap_protobuf.schema import build_file_descriptor_set

from app.log import get_logger
from hal.types import DrivePowerState, DriveStatus, Frame, Intrinsics, Scan, UInt8Image, WheelState

log = get_logger(__name__)

FORMAT_VERSION: Final = "1"
MCAP_MAGIC: Final = b"\x89MCAP0\r\n"

TOPIC_COLOR: Final = "/camera/color/compressed"
TOPIC_CALIBRATION: Final = "/camera/color/calibration"
TOPIC_DEPTH: Final = "/camera/depth"
TOPIC_SCAN: Final = "/scan"
TOPIC_SCAN_STATUS: Final = "/scan/status"
TOPIC_ODOM: Final = "/odom"
TOPIC_ODOM_VELOCITY: Final = "/odom/velocity"
TOPIC_WHEELS: Final = "/wheels"
TOPIC_ROOM_LABEL: Final = "/room_label"

METADATA_RECORDING: Final = "roomnav.recording"
METADATA_LABELS: Final = "roomnav.labels"

CAMERA_FRAME_ID: Final = "camera_color_optical_frame"
LASER_FRAME_ID: Final = "laser"
ODOM_FRAME_ID: Final = "odom"

# LaserScan.intensities carries the scanner's per-beam field bits (S300 bits 13, 14, 15).
INTENSITY_REFLECTOR: Final = 1
INTENSITY_PROTECTIVE: Final = 2
INTENSITY_WARNING: Final = 4

# librealsense distortion model -> the name Foxglove's panels understand (OpenCV conventions).
_FOXGLOVE_DISTORTION = {
    "none": "plumb_bob",
    "brown_conrady": "plumb_bob",
    "modified_brown_conrady": "plumb_bob",
    "inverse_brown_conrady": "plumb_bob",
    "kannala_brandt4": "kannala_brandt",
}

_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
_MCAP_NO_SIZE_LIMIT = 1 << 50  # we end chunks ourselves (by time and size), never the mcap writer
_SEQUENCE_MOD = 1 << 32  # the MCAP message sequence field is a u32

# Every way a cut or damaged record shows itself while decoding: it ends the readable part.
_UNREADABLE = (McapError, struct.error, ValueError, EOFError, zstandard.ZstdError, RuntimeError, DecodeError)


class RecordingError(ValueError):
    """A recording cannot be written or read; the message names the file."""


# ---------------------------------------------------------------------------------- JSON schemas


def _json_schema(title: str, description: str, properties: dict[str, Any]) -> bytes:
    schema = {
        "title": title,
        "description": description,
        "type": "object",
        "properties": properties,
        "required": sorted(properties),
    }
    return json.dumps(schema, sort_keys=True).encode()


_DRIVE_PROPERTIES = {
    "node_id": {"type": "integer"},
    "power_state": {"type": "string", "enum": [s.value for s in DrivePowerState]},
    "statusword": {"type": "integer"},
    "velocity": {"type": "number", "description": "wheel rad/s"},
    "position": {"type": "number", "description": "wheel rad"},
    "fault_code": {"type": "integer"},
    "fault_text": {"type": "string"},
    "voltage_enabled": {"type": "boolean"},
    "last_feedback": {"type": ["number", "null"], "description": "s, HAL clock"},
}

WHEELS_SCHEMA: Final = _json_schema(
    "roomnav.WheelState",
    "Both wheel drives at one instant (hal.types.WheelState); fault is empty when healthy.",
    {
        "left": {"type": "object", "properties": _DRIVE_PROPERTIES},
        "right": {"type": "object", "properties": _DRIVE_PROPERTIES},
        "fault": {"type": "string"},
    },
)
ROOM_LABEL_SCHEMA: Final = _json_schema(
    "roomnav.RoomLabel",
    "The room the robot is in from this message's log time until the next /room_label message. "
    "An empty room means unlabelled from here on.",
    {
        "room": {"type": "string"},
        "source": {"type": "string", "description": "manual | proposed | sim | live"},
    },
)
ODOM_VELOCITY_SCHEMA: Final = _json_schema(
    "roomnav.BodyVelocity",
    "Body velocity estimated by wheel odometry, at the same log time as the /odom pose.",
    {
        "v": {"type": "number", "description": "forward m/s"},
        "w": {"type": "number", "description": "ccw rad/s"},
    },
)
SCAN_STATUS_SCHEMA: Final = _json_schema(
    "roomnav.ScanStatus",
    "Scanner status word and protocol version; written on change, valid until the next one.",
    {"status": {"type": "integer"}, "protocol_version": {"type": "integer"}},
)


@dataclass(frozen=True, slots=True)
class ChannelSpec:
    """What a channel is: topic, message encoding and schema (name, encoding, bytes)."""

    topic: str
    message_encoding: str
    schema_name: str
    schema_encoding: str
    schema_data: bytes
    metadata: Mapping[str, str] = field(default_factory=dict)


def _protobuf_spec(topic: str, message_class: Any, metadata: Mapping[str, str] | None = None) -> ChannelSpec:
    fds = build_file_descriptor_set(message_class).SerializeToString()
    return ChannelSpec(
        topic,
        MessageEncoding.Protobuf,
        message_class.DESCRIPTOR.full_name,
        SchemaEncoding.Protobuf,
        fds,
        dict(metadata or {}),
    )


def _json_spec(topic: str, schema: bytes) -> ChannelSpec:
    title = str(json.loads(schema)["title"])
    return ChannelSpec(topic, MessageEncoding.JSON, title, SchemaEncoding.JSONSchema, schema)


ROOM_LABEL_SPEC: Final = _json_spec(TOPIC_ROOM_LABEL, ROOM_LABEL_SCHEMA)


# ----------------------------------------------------------------------------------------- time


def to_ns(t: float) -> int:
    """Seconds on the HAL clock -> integer nanoseconds (an MCAP log time is a u64)."""
    if not math.isfinite(t) or t < 0.0:
        raise RecordingError(f"timestamp {t!r} s cannot be a log time (must be finite and >= 0)")
    return round(t * 1e9)


def _proto_time(ns: int) -> Timestamp:
    return Timestamp(seconds=ns // 1_000_000_000, nanos=ns % 1_000_000_000)


# --------------------------------------------------------------------------------------- writing


@dataclass(frozen=True, slots=True)
class DurableState:
    """What is safely in closed, fsynced chunks: it survives a SIGKILL (and a power cut)."""

    chunks: int
    counts: Mapping[str, int]
    end_ns: int | None  # latest log time on disk


_F = TypeVar("_F", bound=Callable[..., Any])


def _locked(method: _F) -> _F:
    @functools.wraps(method)
    def wrapper(self: ChunkedMcapWriter, *args: Any, **kwargs: Any) -> Any:
        with self._lock:
            return method(self, *args, **kwargs)

    return cast(_F, wrapper)


class ChunkedMcapWriter:
    """An MCAP writer that ends chunks by time and fsyncs each one: the crash-safe core.

    The mcap ``Writer`` ends a chunk only when it reaches ``chunk_size`` bytes, so a slow channel
    could sit in memory for minutes. Here every ``add`` checks the open chunk's age, both in log
    time and on ``wall_clock``, and ends it (``Writer.flush`` + ``os.fsync``) once either reaches
    ``chunk_duration_s``, or once it holds ``max_chunk_bytes``. There is no thread: if no message
    comes, the open chunk waits for the next call; call ``flush()`` when a drive pauses.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        chunk_duration_s: float = 1.0,
        max_chunk_bytes: int = 8 << 20,
        compression: str = "zstd",
        wall_clock: Callable[[], float] | None = time.monotonic,
        library: str = "",
    ) -> None:
        if not chunk_duration_s > 0.0:
            raise RecordingError(f"{path}: chunk_duration_s must be > 0, got {chunk_duration_s}")
        if compression not in _COMPRESSION:
            raise RecordingError(
                f"{path}: compression must be one of {sorted(_COMPRESSION)}, got {compression!r}"
            )
        self.path = Path(path)
        self._chunk_ns = round(chunk_duration_s * 1e9)
        self._chunk_duration_s = chunk_duration_s
        self._max_chunk_bytes = max_chunk_bytes
        self._wall_clock = wall_clock
        try:
            self._file: IO[bytes] = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        except OSError as exc:
            raise RecordingError(f"{self.path}: cannot create recording: {exc.strerror or exc}") from exc
        self._mcap = Writer(
            self._file,
            chunk_size=_MCAP_NO_SIZE_LIMIT,
            compression=_COMPRESSION[compression],
            enable_crcs=True,
        )
        self._mcap.start(profile="", library=library or f"roomnav {LIBRARY_IDENTIFIER}")
        self._schema_ids: dict[tuple[str, str, bytes], int] = {}
        self._channel_ids: dict[str, int] = {}
        self._specs: dict[str, ChannelSpec] = {}
        self._closed = False
        # One lock for the whole writer: camera and scanner threads may both write (RLock: add flushes).
        self._lock = threading.RLock()
        # The chunk in progress.
        self._open_first_ns: int | None = None
        self._open_wall = 0.0
        self._open_bytes = 0
        self._open_counts: Counter[str] = Counter()
        self._open_end_ns: int | None = None
        # What is on disk.
        self._durable_counts: Counter[str] = Counter()
        self._durable_chunks = 0
        self._durable_end_ns: int | None = None
        self._sync()

    # -- lifecycle

    def __enter__(self) -> ChunkedMcapWriter:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    @property
    def closed(self) -> bool:
        return self._closed

    @_locked
    def close(self) -> None:
        """End the last chunk, write the summary and footer, fsync. Safe to call again."""
        if self._closed:
            return
        self._closed = True
        try:
            self._mcap.finish()
            self._file.flush()
            os.fsync(self._file.fileno())
        finally:
            self._file.close()
        self._note_chunk_closed()

    # -- records

    @_locked
    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """A metadata record; written straight to the file, outside chunks."""
        self._check_open()
        self._mcap.add_metadata(name, {str(k): str(v) for k, v in data.items()})

    @_locked
    def add_attachment(self, attachment: Attachment) -> None:
        self._check_open()
        self._mcap.add_attachment(
            attachment.create_time,
            attachment.log_time,
            attachment.name,
            attachment.media_type,
            attachment.data,
        )

    @_locked
    def channel(self, spec: ChannelSpec) -> int:
        """The channel id of ``spec.topic``, registering schema and channel the first time."""
        known = self._channel_ids.get(spec.topic)
        if known is not None:
            if self._specs[spec.topic].schema_name != spec.schema_name:
                raise RecordingError(
                    f"{self.path}: topic {spec.topic} has schema {self._specs[spec.topic].schema_name}, "
                    f"cannot write {spec.schema_name}"
                )
            return known
        self._check_open()
        schema_key = (spec.schema_name, spec.schema_encoding, spec.schema_data)
        schema_id = self._schema_ids.get(schema_key)
        if schema_id is None:
            schema_id = self._mcap.register_schema(spec.schema_name, spec.schema_encoding, spec.schema_data)
            self._schema_ids[schema_key] = schema_id
        channel_id: int = self._mcap.register_channel(
            spec.topic, spec.message_encoding, schema_id, dict(spec.metadata)
        )
        self._channel_ids[spec.topic] = channel_id
        self._specs[spec.topic] = spec
        return channel_id

    @_locked
    def add(
        self,
        spec: ChannelSpec,
        log_time_ns: int,
        data: bytes,
        *,
        publish_time_ns: int | None = None,
        sequence: int = 0,
    ) -> None:
        """One message. A message that would make the open chunk span ``chunk_duration_s`` of log
        time (or ``max_chunk_bytes``) ends that chunk first, so samples sharing one timestamp stay
        in one chunk; a chunk open that long on the wall clock ends right after the message."""
        self._check_open()
        channel_id = self.channel(spec)
        if self._open_first_ns is not None and (
            log_time_ns - self._open_first_ns >= self._chunk_ns or self._open_bytes >= self._max_chunk_bytes
        ):
            self.flush()
        self._mcap.add_message(
            channel_id=channel_id,
            log_time=log_time_ns,
            data=data,
            publish_time=log_time_ns if publish_time_ns is None else publish_time_ns,
            sequence=sequence % _SEQUENCE_MOD,
        )
        if self._open_first_ns is None:
            self._open_first_ns = log_time_ns
            self._open_wall = self._wall_clock() if self._wall_clock is not None else 0.0
        self._open_bytes += len(data)
        self._open_counts[spec.topic] += 1
        self._open_end_ns = log_time_ns if self._open_end_ns is None else max(self._open_end_ns, log_time_ns)
        if self._wall_clock is not None and self._wall_clock() - self._open_wall >= self._chunk_duration_s:
            self.flush()  # samples arrive slower than their clock (or the sim runs slow): bound the loss

    @_locked
    def flush(self) -> None:
        """End the chunk in progress, write it out and fsync: it now survives a crash."""
        self._check_open()
        self._mcap.flush()
        self._sync()
        self._note_chunk_closed()

    # -- state

    @property
    @_locked
    def durable(self) -> DurableState:
        return DurableState(self._durable_chunks, dict(self._durable_counts), self._durable_end_ns)

    # -- internals

    def _note_chunk_closed(self) -> None:
        if self._open_first_ns is None:
            return
        self._durable_chunks += 1
        self._durable_counts.update(self._open_counts)
        if self._open_end_ns is not None:
            end = self._open_end_ns
            self._durable_end_ns = end if self._durable_end_ns is None else max(self._durable_end_ns, end)
        self._open_first_ns = None
        self._open_bytes = 0
        self._open_counts.clear()
        self._open_end_ns = None

    def _sync(self) -> None:
        # flush() hands the bytes to the kernel (enough for SIGKILL); fsync survives a power cut.
        self._file.flush()
        os.fsync(self._file.fileno())

    def _check_open(self) -> None:
        if self._closed:
            raise RecordingError(f"{self.path}: recording is closed")


def _calibration_spec(model: str) -> ChannelSpec:
    # Foxglove knows OpenCV model names only; the librealsense name is kept here for the reader.
    return _protobuf_spec(TOPIC_CALIBRATION, CameraCalibration, {"realsense_model": model})


_SCAN_SPEC: Final = _protobuf_spec(
    TOPIC_SCAN, LaserScan, {"intensity_bits": "1=reflector 2=protective 4=warning"}
)
_SCAN_STATUS_SPEC: Final = _json_spec(TOPIC_SCAN_STATUS, SCAN_STATUS_SCHEMA)
_DEPTH_SPEC: Final = _protobuf_spec(TOPIC_DEPTH, RawImage, {"unit": "mm", "aligned_to": TOPIC_COLOR})
_ODOM_SPEC: Final = _protobuf_spec(TOPIC_ODOM, PoseInFrame)
_ODOM_VELOCITY_SPEC: Final = _json_spec(TOPIC_ODOM_VELOCITY, ODOM_VELOCITY_SCHEMA)
_WHEELS_SPEC: Final = _json_spec(TOPIC_WHEELS, WHEELS_SCHEMA)
_COLOR_SPEC: Final = _protobuf_spec(TOPIC_COLOR, CompressedImage)


def _calibration_message(intr: Intrinsics, ns: int) -> CameraCalibration:
    fx, fy, cx, cy = intr.fx, intr.fy, intr.ppx, intr.ppy
    return CameraCalibration(
        timestamp=_proto_time(ns),
        frame_id=CAMERA_FRAME_ID,
        width=intr.width,
        height=intr.height,
        distortion_model=_FOXGLOVE_DISTORTION.get(intr.model, intr.model),
        D=list(intr.coeffs),
        K=[fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0],
        R=[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        P=[fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0],
    )


def _drive_json(d: DriveStatus) -> dict[str, Any]:
    return {
        "node_id": d.node_id,
        "power_state": d.power_state.value,
        "statusword": d.statusword,
        "velocity": d.velocity,
        "position": d.position,
        "fault_code": d.fault_code,
        "fault_text": d.fault_text,
        "voltage_enabled": d.voltage_enabled,
        "last_feedback": d.last_feedback,
    }


class RecordingWriter:
    """Writes one mapping drive. A context manager; ``close()`` is idempotent.

    ``metadata`` adds string keys to the ``roomnav.recording`` metadata record (which already
    holds the format version, the wall-clock start and the HAL clock reading at that moment).
    Pass ``{"clock": "sim"}`` when timestamps come from a simulated clock.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        chunk_duration_s: float = 1.0,
        metadata: Mapping[str, object] | None = None,
        compression: str = "zstd",
        max_chunk_bytes: int = 8 << 20,
        wall_clock: Callable[[], float] | None = time.monotonic,
    ) -> None:
        self._sink = ChunkedMcapWriter(
            path,
            chunk_duration_s=chunk_duration_s,
            max_chunk_bytes=max_chunk_bytes,
            compression=compression,
            wall_clock=wall_clock,
        )
        self.path = self._sink.path
        wall_ns = time.time_ns()
        info: dict[str, str] = {
            "format_version": FORMAT_VERSION,
            "wall_clock_start": datetime.fromtimestamp(wall_ns / 1e9, UTC).isoformat(),
            "wall_clock_start_ns": str(wall_ns),
            "clock": "monotonic",
            "clock_at_start_ns": str(time.monotonic_ns()),
            "chunk_duration_s": repr(chunk_duration_s),
        }
        info.update({str(k): str(v) for k, v in (metadata or {}).items()})
        self._sink.add_metadata(METADATA_RECORDING, info)
        self._sink.flush()  # the header and metadata are on disk before the first sample
        self._intrinsics: Intrinsics | None = None
        self._scan_status: tuple[int, int] | None = None
        log.info("recording_started", path=str(self.path), chunk_duration_s=chunk_duration_s)

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    @property
    def closed(self) -> bool:
        return self._sink.closed

    @property
    def durable(self) -> DurableState:
        """What already survives a crash (closed, fsynced chunks)."""
        return self._sink.durable

    def close(self) -> None:
        if self._sink.closed:
            return
        self._sink.close()
        d = self._sink.durable
        log.info("recording_closed", path=str(self.path), chunks=d.chunks, messages=sum(d.counts.values()))

    def flush(self) -> None:
        """End the chunk in progress now (e.g. when the drive pauses): it survives a crash."""
        self._sink.flush()

    # -- samples

    def write_frame(self, frame: Frame, jpeg_quality: int = 90) -> None:
        """The colour image as JPEG; the calibration first, whenever it changes."""
        ns = to_ns(frame.timestamp)
        if frame.intrinsics != self._intrinsics:
            spec = _calibration_spec(frame.intrinsics.model)
            msg = _calibration_message(frame.intrinsics, ns)
            self._sink.add(spec, ns, msg.SerializeToString())
            self._intrinsics = frame.intrinsics
        bgr = cv2.cvtColor(np.ascontiguousarray(frame.color), cv2.COLOR_RGB2BGR)
        ok, jpeg = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
        if not ok:
            raise RecordingError(f"{self.path}: JPEG encoding failed for frame {frame.frame_number}")
        image = CompressedImage(
            timestamp=_proto_time(ns), frame_id=CAMERA_FRAME_ID, data=jpeg.tobytes(), format="jpeg"
        )
        self._sink.add(_COLOR_SPEC, ns, image.SerializeToString(), sequence=frame.frame_number)

    def write_depth(self, frame: Frame) -> None:
        """The frame's depth (aligned to colour) as 16UC1 millimetres, at the colour's log time."""
        if frame.depth is None:
            raise RecordingError(f"{self.path}: frame {frame.frame_number} has no depth")
        ns = to_ns(frame.timestamp)
        metres = np.nan_to_num(np.asarray(frame.depth, dtype=np.float64), nan=0.0, posinf=0.0, neginf=0.0)
        mm = np.clip(np.rint(metres * 1000.0), 0, 65535).astype("<u2")
        height, width = mm.shape
        image = RawImage(
            timestamp=_proto_time(ns),
            frame_id=CAMERA_FRAME_ID,
            width=width,
            height=height,
            encoding="16UC1",
            step=2 * width,
            data=mm.tobytes(),
        )
        self._sink.add(_DEPTH_SPEC, ns, image.SerializeToString(), sequence=frame.frame_number)

    def write_scan(self, scan: Scan) -> None:
        """A laser scan: ranges in metres, field bits in the intensities (see INTENSITY_*)."""
        ns = to_ns(scan.timestamp)
        angles = np.asarray(scan.angles, dtype=np.float64)
        _check_even_spacing(self.path, angles)
        bits = (
            scan.reflector.astype(np.int64) * INTENSITY_REFLECTOR
            + scan.protective.astype(np.int64) * INTENSITY_PROTECTIVE
            + scan.warning.astype(np.int64) * INTENSITY_WARNING
        )
        status = (int(scan.status), int(scan.protocol_version))
        if status != self._scan_status:
            payload = json.dumps({"status": status[0], "protocol_version": status[1]}).encode()
            self._sink.add(_SCAN_STATUS_SPEC, ns, payload, sequence=scan.scan_number)
            self._scan_status = status
        msg = LaserScan(
            timestamp=_proto_time(ns),
            frame_id=LASER_FRAME_ID,
            start_angle=float(angles[0]) if angles.size else 0.0,
            end_angle=float(angles[-1]) if angles.size else 0.0,
            ranges=np.asarray(scan.ranges, dtype=np.float64).tolist(),
            intensities=bits.astype(np.float64).tolist(),
        )
        msg.pose.orientation.w = 1.0
        self._sink.add(_SCAN_SPEC, ns, msg.SerializeToString(), sequence=scan.scan_number)

    def write_odometry(self, t: float, x: float, y: float, yaw: float, v: float, w: float) -> None:
        """Wheel odometry: the pose on /odom (frame "odom"), the body velocity on /odom/velocity."""
        ns = to_ns(t)
        pose = PoseInFrame(timestamp=_proto_time(ns), frame_id=ODOM_FRAME_ID)
        pose.pose.position.x = float(x)
        pose.pose.position.y = float(y)
        pose.pose.orientation.z = math.sin(yaw / 2.0)
        pose.pose.orientation.w = math.cos(yaw / 2.0)
        self._sink.add(_ODOM_SPEC, ns, pose.SerializeToString())
        self._sink.add(_ODOM_VELOCITY_SPEC, ns, json.dumps({"v": float(v), "w": float(w)}).encode())

    def write_wheels(self, state: WheelState) -> None:
        payload = {"left": _drive_json(state.left), "right": _drive_json(state.right), "fault": state.fault}
        self._sink.add(_WHEELS_SPEC, to_ns(state.timestamp), json.dumps(payload).encode())

    def write_label(self, t: float, room: str, source: str) -> None:
        """From ``t`` on the robot is in ``room`` ("" = unlabelled). Write per frame or on change."""
        self._sink.add(ROOM_LABEL_SPEC, to_ns(t), label_payload(room, source))


def label_payload(room: str, source: str) -> bytes:
    """The JSON body of one /room_label message."""
    return json.dumps({"room": str(room), "source": str(source)}).encode()


def _check_even_spacing(path: Path, angles: npt.NDArray[np.float64]) -> None:
    # foxglove.LaserScan stores only the first and last bearing: beams must be equally spaced.
    if angles.size < 3:
        return
    steps = np.diff(angles)
    if not np.allclose(steps, steps[0], rtol=0.0, atol=1e-9):
        raise RecordingError(
            f"{path}: scan beams are not equally spaced; foxglove.LaserScan cannot store them"
        )


# --------------------------------------------------------------------------------------- reading


@dataclass(frozen=True, slots=True)
class OdometrySample:
    timestamp: float
    x: float
    y: float
    yaw: float
    v: float
    w: float


@dataclass(frozen=True, slots=True)
class RoomLabel:
    """One /room_label message: from ``timestamp`` on, the robot is in ``room`` ("" = none)."""

    timestamp: float
    room: str
    source: str


@dataclass(frozen=True, slots=True)
class ChannelInfo:
    topic: str
    schema_name: str
    message_encoding: str
    count: int


@dataclass(frozen=True, slots=True)
class RecordingInfo:
    """What a recording holds. Times are HAL-clock seconds; ``duration_s`` spans all messages."""

    path: Path
    file_bytes: int
    channels: Mapping[str, ChannelInfo]
    start_s: float | None
    end_s: float | None
    chunks: int
    truncated: bool
    unreadable_bytes: int
    metadata: Mapping[str, Mapping[str, str]]
    library: str

    @property
    def duration_s(self) -> float:
        if self.start_s is None or self.end_s is None:
            return 0.0
        return self.end_s - self.start_s

    @property
    def message_count(self) -> int:
        return sum(c.count for c in self.channels.values())

    def count(self, topic: str) -> int:
        channel = self.channels.get(topic)
        return channel.count if channel is not None else 0


@dataclass(frozen=True, slots=True)
class RawMessage:
    """One message as stored, with its channel: what relabelling copies byte for byte."""

    spec: ChannelSpec
    log_time_ns: int
    publish_time_ns: int
    sequence: int
    data: bytes


class _Bounded:
    """Reads a file only up to ``end``, and never asks for more than is there.

    A cut or garbled record can claim gigabytes; clamping each read keeps a corrupt file from
    allocating them, and the bound lets a second pass stop exactly where the first found the cut.
    """

    def __init__(self, f: IO[bytes], end: int) -> None:
        self._f = f
        self._end = end

    def read(self, n: int = -1) -> bytes:
        left = max(0, self._end - self._f.tell())
        return self._f.read(left if n is None or n < 0 else min(n, left))

    def tell(self) -> int:
        return self._f.tell()

    def seekable(self) -> bool:
        return False


@dataclass(slots=True)
class _Scan:
    """The result of reading a file linearly (the truncated or summary-less case)."""

    header: Header | None = None
    valid_end: int = 0
    complete: bool = False  # the footer and the closing magic were read
    chunks: int = 0
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    counts: Counter[int] = field(default_factory=Counter)
    start_ns: int | None = None
    end_ns: int | None = None
    metadata: list[Metadata] = field(default_factory=list)
    attachments: int = 0


class RecordingReader:
    """Reads a recording, complete or cut short.

    A complete file is read through its summary (statistics, chunk indexes) with the mcap
    package's ``SeekingReader``. A file without a footer (the writer was killed) is read
    linearly; the scan stops cleanly at the first record that is cut or damaged, and ``info()``
    reports ``truncated=True`` and how many bytes after that point were unreadable. Messages
    come in file order, which is the order they were written.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        try:
            self._size = self.path.stat().st_size
        except OSError as exc:
            raise RecordingError(f"{self.path}: cannot open recording: {exc.strerror or exc}") from exc
        if self.path.is_dir():
            raise RecordingError(f"{self.path}: is a folder, not a recording")
        self._summary: Summary | None = None
        self._scan: _Scan | None = None
        self._info: RecordingInfo | None = None
        with self._open() as f:
            self._check_header(f)
            self._summary = self._read_summary(f)
            if self._summary is None:
                self._scan = self._scan_file(f)
        if self._scan is not None and not self._scan.complete:
            log.warning(
                "recording_truncated",
                path=str(self.path),
                readable_bytes=self._scan.valid_end,
                unreadable_bytes=self._size - self._scan.valid_end,
            )

    def __enter__(self) -> RecordingReader:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def close(self) -> None:
        """Nothing stays open between calls (each iteration opens its own handle)."""

    # -- opening

    def _open(self) -> IO[bytes]:
        try:
            return open(self.path, "rb")
        except OSError as exc:
            raise RecordingError(f"{self.path}: cannot open recording: {exc.strerror or exc}") from exc

    def _check_header(self, f: IO[bytes]) -> None:
        magic = f.read(len(MCAP_MAGIC))
        if magic != MCAP_MAGIC:
            what = "empty file" if not magic else "no MCAP magic at the start"
            raise RecordingError(f"{self.path}: not an MCAP recording ({what})")
        f.seek(0)
        try:
            header = next(StreamReader(_Bounded(f, self._size), record_size_limit=self._size).records)  # type: ignore[arg-type]
        except _UNREADABLE as exc:
            raise RecordingError(f"{self.path}: MCAP header is cut or damaged ({_why(exc)})") from exc
        if not isinstance(header, Header):
            raise RecordingError(f"{self.path}: MCAP file does not start with a header record")

    def _read_summary(self, f: IO[bytes]) -> Summary | None:
        """The summary of a properly closed file, or None (then the file is scanned)."""
        if self._size < 2 * len(MCAP_MAGIC) + 30:
            return None
        try:
            f.seek(0)
            summary = SeekingReader(f, record_size_limit=self._size).get_summary()
        except _UNREADABLE:
            return None  # no valid footer: the writer never closed the file
        if summary is None or summary.statistics is None:
            return None
        return summary

    def _scan_file(self, f: IO[bytes]) -> _Scan:
        scan = _Scan()
        f.seek(0)
        reader = StreamReader(_Bounded(f, self._size), emit_chunks=True, record_size_limit=self._size)  # type: ignore[arg-type]
        records = reader.records
        while True:
            start = f.tell()
            try:
                record = next(records)
                inner = breakup_chunk(record, validate_crc=True) if isinstance(record, Chunk) else [record]
            except StopIteration:
                break  # the footer and the closing magic were read: the file is complete
            except _UNREADABLE:
                scan.valid_end = start
                return scan
            self._note(scan, record, inner)
            scan.valid_end = f.tell()
        scan.complete = True
        scan.valid_end = self._size
        return scan

    @staticmethod
    def _note(scan: _Scan, record: Any, inner: Sequence[Any]) -> None:
        if isinstance(record, Header):
            scan.header = record
        elif isinstance(record, Chunk):
            scan.chunks += 1
        elif isinstance(record, Metadata):
            scan.metadata.append(record)
        elif isinstance(record, Attachment):
            scan.attachments += 1
        for r in inner:
            if isinstance(r, Schema):
                scan.schemas[r.id] = r
            elif isinstance(r, Channel):
                scan.channels[r.id] = r
            elif isinstance(r, Message):
                scan.counts[r.channel_id] += 1
                scan.start_ns = r.log_time if scan.start_ns is None else min(scan.start_ns, r.log_time)
                scan.end_ns = r.log_time if scan.end_ns is None else max(scan.end_ns, r.log_time)

    # -- what it holds

    @property
    def truncated(self) -> bool:
        return self._scan is not None and not self._scan.complete

    def info(self) -> RecordingInfo:
        """What the file held when it was opened (computed once)."""
        if self._info is None:
            self._info = (
                self._info_from_summary(self._summary)
                if self._summary is not None
                else self._info_from_scan()
            )
        return self._info

    def _info_from_scan(self) -> RecordingInfo:
        assert self._scan is not None
        s = self._scan
        channels = {
            c.topic: ChannelInfo(
                c.topic, _schema_name(s.schemas, c), c.message_encoding, s.counts.get(cid, 0)
            )
            for cid, c in sorted(s.channels.items())
        }
        return RecordingInfo(
            path=self.path,
            file_bytes=self._size,
            channels=channels,
            start_s=_s(s.start_ns),
            end_s=_s(s.end_ns),
            chunks=s.chunks,
            truncated=not s.complete,
            unreadable_bytes=self._size - s.valid_end,
            metadata={m.name: dict(m.metadata) for m in s.metadata},
            library=s.header.library if s.header is not None else "",
        )

    def _info_from_summary(self, summary: Summary) -> RecordingInfo:
        stats = summary.statistics
        assert stats is not None
        channels = {
            c.topic: ChannelInfo(
                c.topic,
                _schema_name(summary.schemas, c),
                c.message_encoding,
                stats.channel_message_counts.get(cid, 0),
            )
            for cid, c in sorted(summary.channels.items())
        }
        empty = stats.message_count == 0
        with self._open() as f:
            mcap = SeekingReader(f, record_size_limit=self._size)
            library = mcap.get_header().library
            metadata = {m.name: dict(m.metadata) for m in mcap.iter_metadata()}
        return RecordingInfo(
            path=self.path,
            file_bytes=self._size,
            channels=channels,
            start_s=None if empty else stats.message_start_time / 1e9,
            end_s=None if empty else stats.message_end_time / 1e9,
            chunks=stats.chunk_count,
            truncated=False,
            unreadable_bytes=0,
            metadata=metadata,
            library=library,
        )

    @property
    def start_s(self) -> float:
        """Log time of the first message (0.0 for an empty recording): labels count from here."""
        start = self.info().start_s
        return 0.0 if start is None else start

    # -- messages

    def iter_raw(
        self, topics: Sequence[str] | None = None, *, exclude: Sequence[str] = ()
    ) -> Iterator[RawMessage]:
        """Every message (of ``topics``, minus ``exclude``) in file order, as stored."""
        wanted = None if topics is None else set(topics)
        skip = set(exclude)
        specs: dict[int, ChannelSpec] = {}
        for schema, channel, message in self._iter_mcap(None if wanted is None else sorted(wanted)):
            if channel.topic in skip or (wanted is not None and channel.topic not in wanted):
                continue
            spec = specs.get(channel.id)
            if spec is None:
                spec = ChannelSpec(
                    channel.topic,
                    channel.message_encoding,
                    schema.name if schema else "",
                    schema.encoding if schema else "",
                    schema.data if schema else b"",
                    dict(channel.metadata),
                )
                specs[channel.id] = spec
            yield RawMessage(spec, message.log_time, message.publish_time, message.sequence, message.data)

    def _iter_mcap(self, topics: Sequence[str] | None) -> Iterator[tuple[Schema | None, Channel, Message]]:
        with self._open() as f:
            try:
                if self._summary is not None:
                    reader = SeekingReader(f, validate_crcs=True, record_size_limit=self._size)
                    yield from reader.iter_messages(topics, log_time_order=False)
                else:
                    assert self._scan is not None
                    yield from self._iter_scanned(f, self._scan.valid_end)
            except _UNREADABLE as exc:
                raise RecordingError(f"{self.path}: damaged recording: {_why(exc)}") from exc

    def _iter_scanned(self, f: IO[bytes], end: int) -> Iterator[tuple[Schema | None, Channel, Message]]:
        schemas: dict[int, Schema] = {}
        channels: dict[int, Channel] = {}
        f.seek(0)
        # Only the part the first scan proved readable: the stream simply ends at the cut.
        for record in StreamReader(_Bounded(f, end), emit_chunks=True, record_size_limit=self._size).records:  # type: ignore[arg-type]
            inner = breakup_chunk(record, validate_crc=True) if isinstance(record, Chunk) else [record]
            for r in inner:
                if isinstance(r, Schema):
                    schemas[r.id] = r
                elif isinstance(r, Channel):
                    channels[r.id] = r
                elif isinstance(r, Message):
                    channel = channels[r.channel_id]
                    yield schemas.get(channel.schema_id), channel, r
            if f.tell() >= end:
                return

    def attachments(self) -> list[Attachment]:
        """Attachments (roomnav writes none; kept so relabelling preserves other tools' files)."""
        with self._open() as f:
            try:
                if self._summary is not None:
                    return list(SeekingReader(f, record_size_limit=self._size).iter_attachments())
                assert self._scan is not None
                f.seek(0)
                out = []
                bounded = _Bounded(f, self._scan.valid_end)
                for record in StreamReader(bounded, emit_chunks=True, record_size_limit=self._size).records:  # type: ignore[arg-type]
                    if isinstance(record, Attachment):
                        out.append(record)
                    if f.tell() >= self._scan.valid_end:
                        break
                return out
            except _UNREADABLE as exc:
                raise RecordingError(f"{self.path}: damaged recording: {_why(exc)}") from exc

    def metadata_records(self) -> list[tuple[str, dict[str, str]]]:
        """Metadata records in file order (name, key-value pairs)."""
        return [(name, dict(data)) for name, data in self.info().metadata.items()]

    def verify(self) -> int:
        """Read every readable message, checking chunk CRCs; returns how many were read."""
        return sum(1 for _ in self._iter_mcap(None))

    def frames(
        self, *, reduce: int = 1, with_depth: bool = True, min_interval_s: float = 0.0
    ) -> Iterator[Frame]:
        """Colour frames decoded to RGB ``Frame``s, with depth (metres) where it was recorded.

        ``reduce`` (1, 2, 4 or 8) decodes the JPEG at that fraction of its size (much faster) and
        scales the intrinsics; ``min_interval_s`` skips frames closer than that to the last one
        returned, without decoding them. Reduced frames carry no depth.
        """
        if reduce not in (1, 2, 4, 8):
            raise RecordingError(f"{self.path}: reduce must be 1, 2, 4 or 8, got {reduce}")
        topics = [TOPIC_CALIBRATION, TOPIC_COLOR]
        if with_depth and reduce == 1:
            topics.append(TOPIC_DEPTH)
        intrinsics: Intrinsics | None = None
        model_hint = ""
        pending: tuple[int, Frame] | None = None  # a colour frame waiting for its depth
        early_depth: dict[int, npt.NDArray[np.float32]] = {}
        last_ns: int | None = None
        min_gap = round(min_interval_s * 1e9)
        for m in self.iter_raw(topics):
            topic = m.spec.topic
            if topic == TOPIC_CALIBRATION:
                model_hint = m.spec.metadata.get("realsense_model", "")
                intrinsics = _intrinsics_from(CameraCalibration.FromString(m.data), model_hint)
            elif topic == TOPIC_COLOR:
                if last_ns is not None and m.log_time_ns - last_ns < min_gap:
                    continue
                last_ns = m.log_time_ns
                if pending is not None:
                    yield pending[1]
                    pending = None
                frame = self._decode_color(m, intrinsics, reduce)
                depth = early_depth.pop(m.log_time_ns, None)
                if depth is not None:
                    yield replace(frame, depth=depth)
                else:
                    pending = (m.log_time_ns, frame)
            elif topic == TOPIC_DEPTH:
                depth = _depth_from(RawImage.FromString(m.data))
                if pending is not None and pending[0] == m.log_time_ns:
                    yield replace(pending[1], depth=depth)
                    pending = None
                else:
                    early_depth[m.log_time_ns] = depth
                    while len(early_depth) > 4:  # a depth with no colour at its time is dropped
                        early_depth.pop(next(iter(early_depth)))
        if pending is not None:
            yield pending[1]

    def _decode_color(self, m: RawMessage, intrinsics: Intrinsics | None, reduce: int) -> Frame:
        image = CompressedImage.FromString(m.data)
        flag = {
            1: cv2.IMREAD_COLOR,
            2: cv2.IMREAD_REDUCED_COLOR_2,
            4: cv2.IMREAD_REDUCED_COLOR_4,
            8: cv2.IMREAD_REDUCED_COLOR_8,
        }[reduce]
        bgr = cv2.imdecode(np.frombuffer(image.data, dtype=np.uint8), flag)
        if bgr is None:
            raise RecordingError(
                f"{self.path}: frame {m.sequence} at {m.log_time_ns / 1e9:.3f} s is not a valid JPEG"
            )
        rgb: UInt8Image = np.asarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), dtype=np.uint8)
        height, width = rgb.shape[:2]
        if intrinsics is None:
            intr = Intrinsics(width, height, 0.0, 0.0, width / 2.0, height / 2.0)  # no calibration recorded
        elif reduce == 1:
            intr = intrinsics
        else:
            k = 1.0 / reduce
            intr = replace(
                intrinsics,
                width=width,
                height=height,
                fx=intrinsics.fx * k,
                fy=intrinsics.fy * k,
                ppx=intrinsics.ppx * k,
                ppy=intrinsics.ppy * k,
            )
        return Frame(timestamp=m.log_time_ns / 1e9, frame_number=m.sequence, color=rgb, intrinsics=intr)

    def scans(self) -> Iterator[Scan]:
        status, version = 0, 0
        for m in self.iter_raw([TOPIC_SCAN_STATUS, TOPIC_SCAN]):
            if m.spec.topic == TOPIC_SCAN_STATUS:
                body = _json(self.path, m)
                status, version = int(body["status"]), int(body["protocol_version"])
                continue
            msg = LaserScan.FromString(m.data)
            ranges = np.asarray(msg.ranges, dtype=np.float64)
            n = ranges.size
            bits = (
                np.asarray(msg.intensities, dtype=np.float64).astype(np.int64)
                if len(msg.intensities) == n
                else np.zeros(n, dtype=np.int64)
            )
            yield Scan(
                scan_number=m.sequence,
                timestamp=m.log_time_ns / 1e9,
                angles=np.linspace(msg.start_angle, msg.end_angle, n)
                if n > 1
                else np.full(n, msg.start_angle),
                ranges=ranges,
                protective=(bits & INTENSITY_PROTECTIVE) != 0,
                warning=(bits & INTENSITY_WARNING) != 0,
                reflector=(bits & INTENSITY_REFLECTOR) != 0,
                status=status,
                protocol_version=version,
            )

    def odometry(self) -> Iterator[OdometrySample]:
        poses: dict[int, PoseInFrame] = {}
        velocities: dict[int, dict[str, Any]] = {}
        for m in self.iter_raw([TOPIC_ODOM, TOPIC_ODOM_VELOCITY]):
            if m.spec.topic == TOPIC_ODOM:
                poses[m.log_time_ns] = PoseInFrame.FromString(m.data)
            else:
                velocities[m.log_time_ns] = _json(self.path, m)
            # Pose and velocity are written back to back; emit each pair once both are in.
            for ns in [k for k in poses if k in velocities]:
                pose, vel = poses.pop(ns), velocities.pop(ns)
                q = pose.pose.orientation
                yield OdometrySample(
                    timestamp=ns / 1e9,
                    x=pose.pose.position.x,
                    y=pose.pose.position.y,
                    yaw=math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z)),
                    v=float(vel["v"]),
                    w=float(vel["w"]),
                )

    def wheels(self) -> Iterator[WheelState]:
        for m in self.iter_raw([TOPIC_WHEELS]):
            body = _json(self.path, m)
            yield WheelState(
                timestamp=m.log_time_ns / 1e9,
                left=_drive_from(body["left"]),
                right=_drive_from(body["right"]),
                fault=str(body.get("fault", "")),
            )

    def labels(self) -> list[RoomLabel]:
        """The /room_label messages in log-time order."""
        out = []
        for m in self.iter_raw([TOPIC_ROOM_LABEL]):
            body = _json(self.path, m)
            out.append(RoomLabel(m.log_time_ns / 1e9, str(body.get("room", "")), str(body.get("source", ""))))
        out.sort(key=lambda label: label.timestamp)
        return out


def _why(exc: BaseException) -> str:
    text = str(exc).strip()
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def _s(ns: int | None) -> float | None:
    return None if ns is None else ns / 1e9


def _schema_name(schemas: Mapping[int, Schema], channel: Channel) -> str:
    schema = schemas.get(channel.schema_id)
    return schema.name if schema is not None else ""


def _json(path: Path, m: RawMessage) -> dict[str, Any]:
    try:
        body = json.loads(m.data)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise RecordingError(
            f"{path}: {m.spec.topic} message at {m.log_time_ns / 1e9:.3f} s is not JSON"
        ) from exc
    if not isinstance(body, dict):
        raise RecordingError(
            f"{path}: {m.spec.topic} message at {m.log_time_ns / 1e9:.3f} s is not a JSON object"
        )
    return body


def _intrinsics_from(cal: CameraCalibration, model_hint: str) -> Intrinsics:
    """Back to librealsense terms. ``model_hint`` is the channel's first model: exact while the
    model does not change; after a change the Foxglove name and the coefficients decide."""
    k = list(cal.K) if len(cal.K) == 9 else [0.0] * 9
    coeffs = tuple(float(c) for c in cal.D)
    hint_fits = model_hint and _FOXGLOVE_DISTORTION.get(model_hint, model_hint) == cal.distortion_model
    if hint_fits and not (model_hint == "none" and any(coeffs)):
        model = model_hint
    elif cal.distortion_model == "plumb_bob":
        model = "brown_conrady" if any(coeffs) else "none"
    elif cal.distortion_model == "kannala_brandt":
        model = "kannala_brandt4"
    else:
        model = cal.distortion_model
    return Intrinsics(int(cal.width), int(cal.height), k[0], k[4], k[2], k[5], model, coeffs)


def _depth_from(image: RawImage) -> npt.NDArray[np.float32]:
    mm = np.frombuffer(image.data, dtype="<u2").reshape(image.height, image.step // 2)[:, : image.width]
    return (mm.astype(np.float32) / np.float32(1000.0)).astype(np.float32)


def _drive_from(d: Mapping[str, Any]) -> DriveStatus:
    last = d.get("last_feedback")
    return DriveStatus(
        node_id=int(d["node_id"]),
        power_state=DrivePowerState(d["power_state"]),
        statusword=int(d["statusword"]),
        velocity=float(d["velocity"]),
        position=float(d["position"]),
        fault_code=int(d["fault_code"]),
        fault_text=str(d["fault_text"]),
        voltage_enabled=bool(d["voltage_enabled"]),
        last_feedback=None if last is None else float(last),
    )


__all__ = [
    "ROOM_LABEL_SPEC",
    "TOPIC_CALIBRATION",
    "TOPIC_COLOR",
    "TOPIC_DEPTH",
    "TOPIC_ODOM",
    "TOPIC_ODOM_VELOCITY",
    "TOPIC_ROOM_LABEL",
    "TOPIC_SCAN",
    "TOPIC_SCAN_STATUS",
    "TOPIC_WHEELS",
    "ChannelInfo",
    "ChannelSpec",
    "ChunkedMcapWriter",
    "DurableState",
    "OdometrySample",
    "RawMessage",
    "RecordingError",
    "RecordingInfo",
    "RecordingReader",
    "RecordingWriter",
    "RoomLabel",
    "label_payload",
    "to_ns",
]
