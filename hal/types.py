"""The hardware layer's vocabulary: samples, device protocols and errors.

Everything above the HAL (perception, policy, safety, the service) speaks only these types, so a
real device, a recording and a simulated double are interchangeable behind the same Protocol.
Timestamps are seconds on one monotonic clock (``time.monotonic()`` on the robot, the simulated
clock in lock-step runs); devices stamp samples when they arrive, never with wall time.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
UInt8Image = npt.NDArray[np.uint8]


# --------------------------------------------------------------------------------------- errors


class HalError(Exception):
    """Base of every hardware-layer error. ``str(err)`` is one line a technician can act on."""


class HalConfigError(HalError):
    """The configuration asks for something the HAL cannot do (unknown backend, bad value)."""


class HalOpenError(HalError):
    """A device could not be opened: missing port, CAN channel, camera or vendor library."""


class HalIOError(HalError):
    """A device that was open stopped working: read/write failure, disconnect, bad data."""


class HalTimeout(HalIOError, TimeoutError):
    """No data within the time-out: a stale sensor is a fault, never a silent zero."""


class DriveFault(HalIOError):
    """A wheel drive is in fault, silent, or has no DC-link voltage."""


# -------------------------------------------------------------------------------------- samples


@dataclass(frozen=True, slots=True)
class Intrinsics:
    """Pinhole intrinsics of a colour or depth stream (librealsense's ``rs.intrinsics`` fields)."""

    width: int
    height: int
    fx: float
    fy: float
    ppx: float
    ppy: float
    model: str = "none"  # distortion model name as librealsense reports it
    coeffs: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)

    @property
    def hfov_deg(self) -> float:
        return float(np.degrees(2.0 * np.arctan2(self.width / 2.0, self.fx)))

    @property
    def vfov_deg(self) -> float:
        return float(np.degrees(2.0 * np.arctan2(self.height / 2.0, self.fy)))


@dataclass(frozen=True, slots=True)
class Frame:
    """One colour image, optionally with depth aligned to it.

    ``color`` is HxWx3 uint8 in RGB order. ``depth`` is HxW float32 metres (0 = no data), or None.
    """

    timestamp: float
    frame_number: int
    color: UInt8Image
    intrinsics: Intrinsics
    depth: npt.NDArray[np.float32] | None = None
    device_timestamp_ms: float | None = None  # the sensor's own clock, for drop/jitter checks

    @property
    def size(self) -> tuple[int, int]:
        """(width, height)."""
        return int(self.color.shape[1]), int(self.color.shape[0])


@dataclass(frozen=True, slots=True)
class Scan:
    """One laser scan. Beam i is at ``angles[i]`` radians, 0 = straight ahead, counter-clockwise.

    ``ranges`` are metres; beams flagged ``protective`` / ``warning`` are inside the scanner's
    configured protective / warning field. The scanner computes those fields itself (its OSSDs
    act on them); we only report what it says.
    """

    scan_number: int
    timestamp: float
    angles: FloatArray
    ranges: FloatArray
    protective: npt.NDArray[np.bool_]
    warning: npt.NDArray[np.bool_]
    reflector: npt.NDArray[np.bool_]
    status: int = 0
    telegram_number: int = 0
    protocol_version: int = 0

    @property
    def protective_field(self) -> bool:
        """True when anything is inside the protective field."""
        return bool(self.protective.any())

    @property
    def warning_field(self) -> bool:
        """True when anything is inside the warning field."""
        return bool(self.warning.any())

    @property
    def status_ok(self) -> bool:
        return self.status == 0


@dataclass(frozen=True, slots=True)
class Twist:
    """A body velocity: forward m/s and counter-clockwise rad/s."""

    linear: float = 0.0
    angular: float = 0.0


class DrivePowerState(enum.Enum):
    """CiA-402 power states as decoded from the statusword (plus our own 'unknown' and 'silent')."""

    NOT_READY = "not_ready_to_switch_on"
    SWITCH_ON_DISABLED = "switch_on_disabled"
    READY_TO_SWITCH_ON = "ready_to_switch_on"
    SWITCHED_ON = "switched_on"
    OPERATION_ENABLED = "operation_enabled"
    QUICK_STOP_ACTIVE = "quick_stop_active"
    FAULT_REACTION_ACTIVE = "fault_reaction_active"
    FAULT = "fault"
    UNKNOWN = "unknown"  # no statusword received yet
    SILENT = "silent"  # heartbeat or feedback timed out


@dataclass(frozen=True, slots=True)
class DriveStatus:
    """What one wheel drive reported last."""

    node_id: int
    power_state: DrivePowerState = DrivePowerState.UNKNOWN
    statusword: int = 0
    velocity: float = 0.0  # wheel rad/s, converted from drive units by the drive profile
    position: float = 0.0  # wheel rad, integrated from velocity feedback when no encoder PDO
    fault_code: int = 0  # last EMCY error code (0 = none)
    fault_text: str = ""
    voltage_enabled: bool = False
    last_feedback: float | None = None  # timestamp of the last velocity/statusword PDO

    @property
    def faulted(self) -> bool:
        return self.power_state in (
            DrivePowerState.FAULT,
            DrivePowerState.FAULT_REACTION_ACTIVE,
            DrivePowerState.SILENT,
        )


@dataclass(frozen=True, slots=True)
class WheelState:
    """Both wheels at one instant; ``fault`` is set when either drive cannot move the robot."""

    timestamp: float
    left: DriveStatus
    right: DriveStatus
    fault: str = ""  # empty when healthy, else a one-line reason

    @property
    def enabled(self) -> bool:
        return (
            self.left.power_state is DrivePowerState.OPERATION_ENABLED
            and self.right.power_state is DrivePowerState.OPERATION_ENABLED
        )


@dataclass(slots=True)
class DeviceStats:
    """Counters a device keeps for diagnostics; backends add their own keys to ``extra``."""

    samples: int = 0
    errors: int = 0
    timeouts: int = 0
    reconnects: int = 0
    extra: dict[str, float] = field(default_factory=dict)


# ------------------------------------------------------------------------------------ protocols


@runtime_checkable
class Camera(Protocol):
    """A colour camera. ``read`` blocks at most ``timeout`` s and raises HalTimeout on none."""

    @property
    def intrinsics(self) -> Intrinsics: ...

    @property
    def stats(self) -> DeviceStats: ...

    def read(self, timeout: float | None = None) -> Frame: ...

    def close(self) -> None: ...


@runtime_checkable
class Lidar(Protocol):
    """A laser scanner read on its own thread. ``read`` returns the next scan not yet returned."""

    @property
    def stats(self) -> DeviceStats: ...

    def read(self, timeout: float | None = None) -> Scan: ...

    def latest(self) -> Scan | None: ...

    def close(self) -> None: ...


@runtime_checkable
class DriveBase(Protocol):
    """Two wheel drives (left, right) commanded in wheel rad/s.

    Non-blocking: ``update(now)`` is called once per control cycle; it sends at most one
    controlword per drive toward the requested power state, sends the wheel command, and checks
    feedback and heartbeat time-outs. Nothing keeps sending a command on its own: if the caller
    stops calling ``update``, the drives' own RPDO/heartbeat supervision stops the wheels.
    """

    @property
    def stats(self) -> DeviceStats: ...

    def enable(self) -> None: ...

    def disable(self) -> None: ...

    def command(self, left: float, right: float) -> None: ...

    def stop(self) -> None: ...

    def quick_stop(self) -> None: ...

    def fault_reset(self) -> None: ...

    def update(self, now: float) -> WheelState: ...

    def state(self) -> WheelState: ...

    def close(self) -> None: ...
