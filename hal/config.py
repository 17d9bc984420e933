"""Device configuration as frozen dataclasses.

The HAL owns these (it must not import ``app``); ``app.config`` nests them in the one TOML file
and validates types, so a misspelt key or a bad value never reaches a driver.
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True, slots=True)
class CameraConfig:
    backend: str = "realsense"  # "realsense" | "playback" | "sim"
    serial: str = ""  # RealSense serial number; empty = the first camera found
    playback_file: str = ""  # .bag / .db3 recording for backend "playback"
    width: int = 640
    height: int = 480
    fps: int = 30
    depth: bool = False  # also stream depth, aligned to colour
    timeout_s: float = 1.0  # no frame within this -> HalTimeout
    max_reconnects: int = 3  # hardware reset + reopen attempts before giving up


@dataclass(frozen=True, slots=True)
class ScannerFieldConfig:
    """Field shapes the simulated scanner evaluates (the real S300 is configured with CDS)."""

    protective_range_m: float = 0.5  # radius of the protective field ahead of the scanner
    protective_half_width_m: float = 0.4  # half width of the rectangular protective field
    warning_range_m: float = 1.2
    warning_half_width_m: float = 0.6


@dataclass(frozen=True, slots=True)
class LidarConfig:
    backend: str = "s300"  # "s300" | "sim"
    port: str = "/dev/ttyUSB0"  # any pyserial URL: device path, pty path, loop://
    baudrate: int = 500000
    address: int = 7  # S300 device address in the telegram (0x07 by default)
    timeout_s: float = 0.08  # 2 scan periods: no scan within this is a stale sensor
    fields: ScannerFieldConfig = field(default_factory=ScannerFieldConfig)


@dataclass(frozen=True, slots=True)
class DriveConfig:
    backend: str = "cia402"  # "cia402" | "sim"
    interface: str = "socketcan"  # python-can interface: "socketcan" on the robot, "virtual" in tests
    channel: str = "can0"
    left_node: int = 1
    right_node: int = 2
    left_inverted: bool = False
    right_inverted: bool = True  # mirrored motor on the right side
    profile: str = "generic"  # drive profile: units and quirks, see hal.cia402.PROFILES
    eds: str = ""  # optional EDS file of the drive; empty = the built-in CiA-402 dictionary
    wheel_radius_m: float = 0.1
    track_width_m: float = 0.45
    max_wheel_speed: float = 15.0  # rad/s, commands are clamped to this
    profile_acceleration: float = 20.0  # rad/s^2 written to 0x6083/0x6084 at configuration
    heartbeat_period_s: float = 0.1  # producer heartbeat time the drives are configured with
    heartbeat_timeout_s: float = 0.35  # a drive silent for this long is a fault
    feedback_timeout_s: float = 0.25  # no velocity TPDO for this long is a fault
    sdo_timeout_s: float = 0.5
    # Another station may quick-stop the drives (the safety stop relay, app/stop_relay.py): a drive
    # found in quick stop (or switched off after one) was stopped, not faulted; the interlock,
    # which sees the same telegram, re-enables it after its hold time.
    external_quick_stop: bool = False
