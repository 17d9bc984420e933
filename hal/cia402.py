"""CiA-402 wheel drives over CANopen: a non-blocking ``DriveBase`` for a left and a right drive.

Start-up (``open_cia402``) blocks, run time never does:

* open: NMT reset communication, wait for each boot-up, SDO configuration (profile velocity mode,
  ramps, heartbeat, PDO mapping, written with canopen's PDO API and read back), NMT start.
* run: each ``update(now)`` sends ONE RPDO1 per drive (controlword + target velocity in one frame)
  and reads what arrived: TPDO1 (statusword + velocity actual), heartbeats, EMCY. The power state
  machine is ``hal.cia402_state``: one controlword per cycle toward the requested state.

No thread sends velocity commands: if the process hangs, the drives' own RPDO time-out (0x1400
sub 5, written here when the dictionary has it) stops the wheels. Receiving runs on python-can's
Notifier (the robot), or inside ``update`` with ``poll=True`` (lock-step simulation, deterministic).

See docs/protocols/cia402.md for the frame layout, the sequence and the time-outs.
"""

from __future__ import annotations

import math
import struct
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import can
import canopen
import structlog
from canopen import objectdictionary as odt
from canopen.network import MessageListener
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from hal.cia402_state import (
    CW_DISABLE_VOLTAGE,
    CW_QUICK_STOP,
    NMT_CMD_PRE_OPERATIONAL,
    NMT_CMD_RESET_COMMUNICATION,
    NMT_CMD_START,
    NMT_OPERATIONAL,
    PowerTarget,
    decode_statusword,
    emcy_text,
    next_controlword,
    nmt_state_name,
    voltage_enabled,
)
from hal.config import DriveConfig
from hal.diffdrive import clamp_wheel_speeds
from hal.types import (
    DeviceStats,
    DrivePowerState,
    DriveStatus,
    HalConfigError,
    HalIOError,
    HalOpenError,
    WheelState,
)

log = structlog.get_logger(__name__)

TWO_PI = 2.0 * math.pi
PROFILE_VELOCITY_MODE = 3  # 0x6060 value for profile velocity (pv)
BOOT_TIMEOUT_SDO_FACTOR = 4.0  # boot-up after NMT reset communication: within 4 SDO time-outs
TPDO_INHIBIT_100US = 100  # 10 ms: at most 100 feedback frames/s per drive on a 500 kbit/s bus
# where a quick stop sent by another station (DriveConfig.external_quick_stop) leaves a drive
_EXTERNAL_STOP_STATES = (DrivePowerState.QUICK_STOP_ACTIVE, DrivePowerState.SWITCH_ON_DISABLED)
RPDO_FRAME = struct.Struct("<Hi")  # controlword u16, target velocity i32
TPDO_FRAME = struct.Struct("<Hi")  # statusword u16, velocity actual i32
I32_MIN, I32_MAX = -(2**31), 2**31 - 1
U32_MAX = 2**32 - 1
_FAULT_STATES = (DrivePowerState.FAULT, DrivePowerState.FAULT_REACTION_ACTIVE)

# ---------------------------------------------------------------------------------- profiles


@dataclass(frozen=True, slots=True)
class DriveProfile:
    """One drive model's units and quirks; everything else in this module is in wheel radians.

    The factors include gear ratio and encoder resolution, so ``units = rad_s * factor`` maps a
    *wheel* speed to the drive's own velocity units. Conversions are in the drive's own frame;
    ``polarity`` (firmware direction) and the mounting inversion from ``DriveConfig`` are applied
    by the client on top.
    """

    name: str
    velocity_units_per_rad_s: float  # 0x60FF / 0x606C units per wheel rad/s
    acceleration_units_per_rad_s2: float  # 0x6083 / 0x6084 / 0x6085 units per wheel rad/s^2
    position_units_per_rad: float  # 0x6064 units per wheel rad
    polarity: int = 1  # -1 for a drive whose positive velocity turns the motor backward
    axis_offset: int = 0  # 0x800 for the second axis of a dual-axis drive (0x6840, 0x68FF, ...)
    description: str = ""

    def __post_init__(self) -> None:
        if self.polarity not in (1, -1):
            raise HalConfigError(f"drive profile {self.name!r}: polarity must be 1 or -1")
        for what in ("velocity_units_per_rad_s", "acceleration_units_per_rad_s2", "position_units_per_rad"):
            if not getattr(self, what) > 0:
                raise HalConfigError(f"drive profile {self.name!r}: {what} must be greater than 0")

    def index(self, base: int) -> int:
        """The object index on this drive: CiA-402 axis n's objects live at base + 0x800 * n."""
        return base + self.axis_offset if 0x6000 <= base <= 0x67FF else base

    def velocity_to_drive(self, rad_s: float) -> int:
        return max(I32_MIN, min(I32_MAX, round(rad_s * self.velocity_units_per_rad_s)))

    def velocity_from_drive(self, units: int) -> float:
        return units / self.velocity_units_per_rad_s

    def acceleration_to_drive(self, rad_s2: float) -> int:
        # 0 would mean "no ramp" or be rejected, depending on the drive: never send it.
        return max(1, min(U32_MAX, round(rad_s2 * self.acceleration_units_per_rad_s2)))

    def acceleration_from_drive(self, units: int) -> float:
        return units / self.acceleration_units_per_rad_s2

    def position_from_drive(self, units: int) -> float:
        return units / self.position_units_per_rad

    def position_to_drive(self, rad: float) -> int:
        # Drives wrap their 32-bit position counter; so does this.
        raw = round(rad * self.position_units_per_rad) & U32_MAX
        return raw - 2**32 if raw > I32_MAX else raw


def rotary_profile(
    name: str,
    *,
    counts_per_motor_rev: float,
    gear_ratio: float,
    time_base_s: float,
    fixed_point: float = 1.0,
    description: str = "",
) -> DriveProfile:
    """A drive whose velocity unit is encoder counts per ``time_base_s``, times ``fixed_point``.

    ``gear_ratio`` is motor turns per wheel turn. Acceleration is counts per time base squared
    (times ``fixed_point``), position is plain counts: the usual "internal units" of servo drives.
    """
    counts_per_rad = counts_per_motor_rev * gear_ratio / TWO_PI
    return DriveProfile(
        name=name,
        velocity_units_per_rad_s=counts_per_rad * time_base_s * fixed_point,
        acceleration_units_per_rad_s2=counts_per_rad * time_base_s**2 * fixed_point,
        position_units_per_rad=counts_per_rad,
        description=description,
    )


_MILLI_RPM_PER_RAD_S = 1000.0 * 60.0 / TWO_PI

PROFILES: dict[str, DriveProfile] = {
    "generic": DriveProfile(
        name="generic",
        velocity_units_per_rad_s=_MILLI_RPM_PER_RAD_S,
        acceleration_units_per_rad_s2=_MILLI_RPM_PER_RAD_S,
        position_units_per_rad=1000.0 / TWO_PI,
        description="CiA-402 drive scaled to the wheel (gear inside the drive's factor group): "
        "velocity 0.001 rev/min, acceleration 0.001 rev/min per s, position 0.001 rev",
    ),
    "technosoft-ipos": replace(
        rotary_profile(
            "technosoft-ipos",
            counts_per_motor_rev=4 * 2048,
            gear_ratio=1.0,
            time_base_s=0.001,
            fixed_point=65536.0,
        ),
        description="Technosoft iPOS internal units: velocity = encoder counts per slow-loop period "
        "(1 ms) as 16.16 fixed point, acceleration = counts per period^2 as 16.16, position = "
        "counts; assumes a 2048-line quadrature encoder (8192 counts/rev) on a direct-drive wheel",
    ),
}


def drive_profile(name: str) -> DriveProfile:
    """The profile named ``name``; unknown names list the valid ones."""
    try:
        return PROFILES[name]
    except KeyError:
        valid = ", ".join(sorted(PROFILES))
        raise HalConfigError(f"drive.profile = {name!r} is not a drive profile (valid: {valid})") from None


# ------------------------------------------------------------------------ object dictionaries

# Objects the client needs, with their CiA-402 data types (checked against any EDS).
REQUIRED_OBJECTS: dict[int, tuple[int, str]] = {
    0x1017: (odt.UNSIGNED16, "producer heartbeat time"),
    0x6040: (odt.UNSIGNED16, "controlword"),
    0x6041: (odt.UNSIGNED16, "statusword"),
    0x6060: (odt.INTEGER8, "modes of operation"),
    0x6061: (odt.INTEGER8, "modes of operation display"),
    0x606C: (odt.INTEGER32, "velocity actual value"),
    0x6083: (odt.UNSIGNED32, "profile acceleration"),
    0x60FF: (odt.INTEGER32, "target velocity"),
}
REQUIRED_RECORDS: dict[int, str] = {
    0x1400: "RPDO1 communication parameter",
    0x1600: "RPDO1 mapping parameter",
    0x1800: "TPDO1 communication parameter",
    0x1A00: "TPDO1 mapping parameter",
}
_TYPE_NAMES = {
    odt.INTEGER8: "INTEGER8",
    odt.INTEGER16: "INTEGER16",
    odt.INTEGER32: "INTEGER32",
    odt.UNSIGNED8: "UNSIGNED8",
    odt.UNSIGNED16: "UNSIGNED16",
    odt.UNSIGNED32: "UNSIGNED32",
}


def _od_var(
    index: int, subindex: int, name: str, data_type: int, access: str, default: int | None, pdo: bool = False
) -> odt.ODVariable:
    var = odt.ODVariable(name, index, subindex)
    var.data_type = data_type
    var.access_type = access
    var.default = default
    var.pdo_mappable = pdo
    return var


def _od_record(index: int, name: str, members: list[odt.ODVariable]) -> odt.ODRecord:
    record = odt.ODRecord(name, index)
    for member in members:
        record.add_member(member)
    return record


def builtin_dictionary(node_id: int) -> canopen.ObjectDictionary:
    """A minimal CiA-402 profile-velocity drive: what the client uses, and what the emulator serves.

    Four RPDOs and TPDOs; RPDO communication records have sub 5 (CiA-301 4.2 RPDO deadline
    monitoring); PDO1 defaults map the controlword / statusword like most drives ship.
    """
    od = canopen.ObjectDictionary()
    od.node_id = node_id
    u8, u16, u32 = odt.UNSIGNED8, odt.UNSIGNED16, odt.UNSIGNED32
    i8, i16, i32 = odt.INTEGER8, odt.INTEGER16, odt.INTEGER32
    for var in (
        _od_var(0x1000, 0, "Device type", u32, "ro", 0x00020192),  # CiA-402, servo drive
        _od_var(0x1001, 0, "Error register", u8, "ro", 0),
        _od_var(0x1017, 0, "Producer heartbeat time", u16, "rw", 0),
        _od_var(0x603F, 0, "Error code", u16, "ro", 0, pdo=True),
        _od_var(0x6040, 0, "Controlword", u16, "rw", 0, pdo=True),
        _od_var(0x6041, 0, "Statusword", u16, "ro", 0, pdo=True),
        _od_var(0x605A, 0, "Quick stop option code", i16, "rw", 2),
        _od_var(0x6060, 0, "Modes of operation", i8, "rw", 0, pdo=True),
        _od_var(0x6061, 0, "Modes of operation display", i8, "ro", 0, pdo=True),
        _od_var(0x6064, 0, "Position actual value", i32, "ro", 0, pdo=True),
        _od_var(0x606C, 0, "Velocity actual value", i32, "ro", 0, pdo=True),
        _od_var(0x6083, 0, "Profile acceleration", u32, "rw", 100000, pdo=True),
        _od_var(0x6084, 0, "Profile deceleration", u32, "rw", 100000, pdo=True),
        _od_var(0x6085, 0, "Quick stop deceleration", u32, "rw", 300000, pdo=True),
        _od_var(0x60FF, 0, "Target velocity", i32, "rw", 0, pdo=True),
        _od_var(0x6502, 0, "Supported drive modes", u32, "ro", 0x00000104),  # pv, csv
    ):
        od.add_object(var)
    invalid = 0x80000000
    for n in range(4):
        rx_cob = 0x200 + 0x100 * n + node_id
        tx_cob = 0x180 + 0x100 * n + node_id
        od.add_object(
            _od_record(
                0x1400 + n,
                f"RPDO{n + 1} communication parameter",
                [
                    _od_var(0x1400 + n, 0, "Highest sub-index supported", u8, "ro", 5),
                    _od_var(0x1400 + n, 1, "COB-ID", u32, "rw", rx_cob | (invalid if n else 0)),
                    _od_var(0x1400 + n, 2, "Transmission type", u8, "rw", 255),
                    _od_var(0x1400 + n, 5, "Event timer (deadline)", u16, "rw", 0),
                ],
            )
        )
        od.add_object(
            _od_record(
                0x1800 + n,
                f"TPDO{n + 1} communication parameter",
                [
                    _od_var(0x1800 + n, 0, "Highest sub-index supported", u8, "ro", 5),
                    _od_var(0x1800 + n, 1, "COB-ID", u32, "rw", tx_cob | (invalid if n else 0)),
                    _od_var(0x1800 + n, 2, "Transmission type", u8, "rw", 255),
                    _od_var(0x1800 + n, 3, "Inhibit time", u16, "rw", 0),
                    _od_var(0x1800 + n, 5, "Event timer", u16, "rw", 0),
                ],
            )
        )
        for base, first in ((0x1600, 0x60400010), (0x1A00, 0x60410010)):
            members = [_od_var(base + n, 0, "Number of mapped objects", u8, "rw", 0 if n else 1)]
            members += [
                _od_var(base + n, s, f"Mapped object {s}", u32, "rw", first if (s == 1 and n == 0) else 0)
                for s in range(1, 9)
            ]
            kind = "RPDO" if base == 0x1600 else "TPDO"
            od.add_object(_od_record(base + n, f"{kind}{n + 1} mapping parameter", members))
    return od


def check_dictionary(od: canopen.ObjectDictionary, source: str, profile: DriveProfile) -> None:
    """Raise HalOpenError naming ``source`` when an object the client needs is missing or mistyped."""
    for base, (data_type, what) in REQUIRED_OBJECTS.items():
        index = profile.index(base)
        obj = od.get(index)
        if obj is None:
            raise HalOpenError(f"{source}: object 0x{index:04X} ({what}) is missing")
        if not isinstance(obj, odt.ODVariable):
            raise HalOpenError(f"{source}: object 0x{index:04X} ({what}) is not a variable")
        if obj.data_type != data_type:
            got = _TYPE_NAMES.get(obj.data_type or -1, str(obj.data_type))
            raise HalOpenError(
                f"{source}: object 0x{index:04X} ({what}) has data type {got}, "
                f"expected {_TYPE_NAMES[data_type]}"
            )
    for index, what in REQUIRED_RECORDS.items():
        record = od.get(index)
        if not isinstance(record, odt.ODRecord | odt.ODArray) or 1 not in record:
            raise HalOpenError(f"{source}: object 0x{index:04X} ({what}) is missing or has no sub-index 1")


def load_dictionary(eds: str, node_id: int, profile: DriveProfile) -> canopen.ObjectDictionary:
    """The object dictionary of node ``node_id``: from ``eds``, or the built-in one when empty."""
    if not eds:
        od = builtin_dictionary(node_id)
        check_dictionary(od, "built-in CiA-402 dictionary", profile)
        return od
    path = Path(eds)
    if not path.is_file():
        raise HalOpenError(f"drive EDS file {path}: no such file")
    try:
        od = canopen.import_od(str(path), node_id)
    # The EDS parser (configparser + int()) raises whatever the bad line provokes; each is the
    # same fact for the user: this file is not a usable EDS.
    except Exception as exc:
        detail = " ".join(str(exc).split())  # configparser's messages span lines; ours is one
        raise HalOpenError(f"drive EDS file {path} is corrupt: {type(exc).__name__}: {detail}") from exc
    check_dictionary(od, f"drive EDS file {path}", profile)
    return od


# ------------------------------------------------------------------------------------ bus


def open_bus(cfg: DriveConfig) -> can.BusABC:
    """``can.Bus(interface, channel)``; any failure is one HalOpenError naming the channel."""
    try:
        return can.Bus(interface=cfg.interface, channel=cfg.channel)
    except (can.CanError, OSError, ValueError, ImportError) as exc:
        raise HalOpenError(
            f"CAN bus {cfg.interface}:{cfg.channel} cannot be opened: {exc} "
            f"(is the interface up? `ip link show {cfg.channel}`)"
        ) from exc


# ------------------------------------------------------------------------------------ drives


@dataclass(frozen=True, slots=True)
class DriveDiagnostics:
    """What ``roomnav diag drives`` reports per drive, as of the last ``update``."""

    side: str
    node_id: int
    nmt_state: str
    power_state: DrivePowerState
    statusword: int
    heartbeat_age_s: float | None
    feedback_age_s: float | None
    tpdo_count: int
    heartbeat_count: int
    emcy_count: int
    bad_frames: int
    last_controlword: int
    emcy_history: tuple[tuple[int, str], ...]


@dataclass(slots=True)
class _Received:
    """What the receive path (Notifier thread or ``update`` in poll mode) last stored for a drive."""

    statusword: int = 0
    velocity_units: int = 0
    tpdo_count: int = 0
    heartbeat_count: int = 0
    nmt_state: int | None = None
    emcy_code: int = 0
    emcy_count: int = 0
    bad_frames: int = 0
    emcy_history: deque[tuple[int, str]] = field(default_factory=lambda: deque(maxlen=8))
    booted: threading.Event = field(default_factory=threading.Event)


class _Drive:
    """One wheel drive: its canopen node, what it sent last, and our side of its state machine.

    Fields below ``rx`` belong to the control thread (``update``); ``rx`` is written by the
    receive path. Both under the owning base's lock.
    """

    def __init__(self, side: str, node: canopen.RemoteNode, profile: DriveProfile, inverted: bool) -> None:
        self.side = side
        self.node = node
        self.node_id: int = node.id or 0
        self.profile = profile
        self.sign = profile.polarity * (-1 if inverted else 1)
        self.rx = _Received()
        self.seen_tpdo = 0
        self.seen_heartbeat = 0
        self.first_update: float | None = None
        self.last_feedback: float | None = None
        self.last_heartbeat: float | None = None
        self.nmt_state: int | None = None
        self.seen_operational = False
        self.velocity = 0.0
        self.position = 0.0
        self.power_state = DrivePowerState.UNKNOWN
        self.last_controlword = CW_DISABLE_VOLTAGE
        self.reset_pending = False
        self.latched = ""  # a fault that stays until fault_reset() / enable()
        self.reason = ""  # this cycle's fault reason, "" when healthy

    @property
    def name(self) -> str:
        return f"{self.side} drive (node {self.node_id})"

    # -- receive path (Notifier thread, or update() in poll mode) --------------------------

    def on_tpdo1(self, data: bytes) -> None:
        if len(data) < TPDO_FRAME.size:
            self.rx.bad_frames += 1
            return
        self.rx.statusword, self.rx.velocity_units = TPDO_FRAME.unpack_from(data)
        self.rx.tpdo_count += 1

    def on_heartbeat(self, data: bytes) -> None:
        if len(data) < 1:
            self.rx.bad_frames += 1
            return
        state = data[0] & 0x7F  # bit 7 is the node-guarding toggle bit
        if state == 0:
            self.rx.booted.set()
        self.rx.nmt_state = state
        self.rx.heartbeat_count += 1

    def on_emcy(self, data: bytes) -> None:
        if len(data) < 2:
            self.rx.bad_frames += 1
            return
        code = int.from_bytes(data[0:2], "little")
        register = data[2] if len(data) > 2 else 0
        self.rx.emcy_count += 1
        text = emcy_text(code)
        self.rx.emcy_history.append((code, text))
        if code & 0xFF00 == 0:
            self.rx.emcy_code = 0  # "error reset / no error": the drive cleared its errors
            log.info("drive_emcy_reset", side=self.side, node=self.node_id)
            return
        self.rx.emcy_code = code
        log.warning(
            "drive_emcy",
            side=self.side,
            node=self.node_id,
            code=f"0x{code:04X}",
            text=text,
            error_register=f"0x{register:02X}",
            data=bytes(data[3:8]).hex(),
        )

    # -- control thread ------------------------------------------------------------------

    def observe(self, now: float, cfg: DriveConfig, target: PowerTarget) -> None:
        """Take in what arrived since the last cycle; set ``power_state`` and ``reason``."""
        rx = self.rx
        if self.first_update is None:
            self.first_update = now
        if rx.tpdo_count != self.seen_tpdo:
            velocity = self.sign * self.profile.velocity_from_drive(rx.velocity_units)
            if self.last_feedback is not None:
                self.position += 0.5 * (velocity + self.velocity) * (now - self.last_feedback)
            self.velocity = velocity
            self.last_feedback = now
            self.seen_tpdo = rx.tpdo_count
        if rx.heartbeat_count != self.seen_heartbeat:
            self.last_heartbeat = now
            self.nmt_state = rx.nmt_state
            self.seen_heartbeat = rx.heartbeat_count
            self.seen_operational |= self.nmt_state == NMT_OPERATIONAL

        silent = self._silence(now, cfg)
        previous = self.power_state
        if silent:
            state = DrivePowerState.SILENT
        elif self.last_feedback is None:
            state = DrivePowerState.UNKNOWN
        else:
            state = decode_statusword(rx.statusword)
        self.power_state = state
        if self.reset_pending and state not in (*_FAULT_STATES, DrivePowerState.SILENT):
            self.reset_pending = False
            rx.emcy_code = 0  # the fault it reported is gone with the reset
        if (
            target is PowerTarget.ENABLED
            and previous is DrivePowerState.OPERATION_ENABLED
            and state not in (DrivePowerState.OPERATION_ENABLED, *_FAULT_STATES, DrivePowerState.SILENT)
            and not self.latched
            and not (cfg.external_quick_stop and state in _EXTERNAL_STOP_STATES)
        ):
            because = f" after EMCY 0x{rx.emcy_code:04X} {emcy_text(rx.emcy_code)}" if rx.emcy_code else ""
            self.latched = f"dropped out of operation enabled on its own ({state.value}){because}"
        # A pre-operational heartbeat sent just before our NMT start may arrive after it: the NMT
        # state counts once the drive was seen operational, or when it never starts.
        nmt_settled = self.seen_operational or now - self.first_update > cfg.heartbeat_timeout_s
        self.reason = self._reason(silent, nmt_settled)

    def _silence(self, now: float, cfg: DriveConfig) -> str:
        start = self.first_update if self.first_update is not None else now
        heartbeat_age = now - (self.last_heartbeat if self.last_heartbeat is not None else start)
        feedback_age = now - (self.last_feedback if self.last_feedback is not None else start)
        if heartbeat_age > cfg.heartbeat_timeout_s:
            return f"silent: no heartbeat for {heartbeat_age:.2f} s (limit {cfg.heartbeat_timeout_s:.2f} s)"
        if feedback_age > cfg.feedback_timeout_s:
            return f"silent: no feedback PDO for {feedback_age:.2f} s (limit {cfg.feedback_timeout_s:.2f} s)"
        return ""

    def _reason(self, silent: str, nmt_settled: bool) -> str:
        parts: list[str] = []
        code = self.rx.emcy_code
        if silent:
            parts.append(silent)
        else:
            if self.power_state in _FAULT_STATES:
                cause = f"0x{code:04X} {emcy_text(code)}" if code else "no EMCY received"
                parts.append(f"{self.power_state.value}: {cause}")
            if nmt_settled and self.nmt_state is not None and self.nmt_state != NMT_OPERATIONAL:
                parts.append(f"NMT {nmt_state_name(self.nmt_state)}")
            if self.last_feedback is not None and not voltage_enabled(self.rx.statusword):
                parts.append("no DC-link voltage (statusword bit 4 clear)")
        if self.latched:
            parts.append(self.latched)
        return f"{self.name}: {', '.join(parts)}" if parts else ""

    def controlword(self, target: PowerTarget) -> int:
        state = self.power_state
        if self.reset_pending and state in _FAULT_STATES:
            return next_controlword(state, PowerTarget.FAULT_RESET, self.last_controlword)
        return next_controlword(state, target, self.last_controlword)

    def status(self) -> DriveStatus:
        code = self.rx.emcy_code
        return DriveStatus(
            node_id=self.node_id,
            power_state=self.power_state,
            statusword=self.rx.statusword,
            velocity=self.velocity,
            position=self.position,
            fault_code=code,
            fault_text=emcy_text(code) if code else "",
            voltage_enabled=self.last_feedback is not None and voltage_enabled(self.rx.statusword),
            last_feedback=self.last_feedback,
        )

    def diagnostics(self, now: float | None) -> DriveDiagnostics:
        def age(t: float | None) -> float | None:
            return None if t is None or now is None else now - t

        return DriveDiagnostics(
            side=self.side,
            node_id=self.node_id,
            nmt_state=nmt_state_name(self.nmt_state),
            power_state=self.power_state,
            statusword=self.rx.statusword,
            heartbeat_age_s=age(self.last_heartbeat),
            feedback_age_s=age(self.last_feedback),
            tpdo_count=self.rx.tpdo_count,
            heartbeat_count=self.rx.heartbeat_count,
            emcy_count=self.rx.emcy_count,
            bad_frames=self.rx.bad_frames,
            last_controlword=self.last_controlword,
            emcy_history=tuple(self.rx.emcy_history),
        )


class Cia402DriveBase:
    """Left and right CiA-402 drives on one CAN bus, commanded in wheel rad/s (``hal.types.DriveBase``).

    Build it with ``open_cia402``. ``update(now)`` must be called every control cycle; it is the
    only place that sends a power-state transition. ``stop()`` and ``quick_stop()`` also put
    their frame on the bus at once, so a safety thread never waits for the next cycle.
    After any fault the base drops to "disabled" with zero commands; recover with
    ``fault_reset()`` and then ``enable()``.
    """

    def __init__(
        self,
        cfg: DriveConfig,
        bus: can.BusABC,
        dictionaries: tuple[canopen.ObjectDictionary, canopen.ObjectDictionary],
        profile: DriveProfile,
        *,
        owns_bus: bool,
        poll: bool,
    ) -> None:
        self.cfg = cfg
        self.profile = profile
        self._bus = bus
        self._owns_bus = owns_bus
        self._poll = poll
        self._lock = threading.RLock()
        self._network = canopen.Network(bus)
        self._listener = MessageListener(self._network)
        self._notifier: can.Notifier | None = None
        self._closed = False
        self._target = PowerTarget.DISABLED
        self._command = (0.0, 0.0)
        self._fault = ""
        self._now: float | None = None
        self._stats = DeviceStats()
        self._tx_error = ""
        nodes = (
            canopen.RemoteNode(cfg.left_node, dictionaries[0]),
            canopen.RemoteNode(cfg.right_node, dictionaries[1]),
        )
        self._drives = (
            _Drive("left", nodes[0], profile, cfg.left_inverted),
            _Drive("right", nodes[1], profile, cfg.right_inverted),
        )
        for drive in self._drives:
            self._network.add_node(drive.node)
            drive.node.sdo.RESPONSE_TIMEOUT = cfg.sdo_timeout_s
            # Our own tolerant handlers: a short frame is counted, never an exception in the
            # receive thread (canopen's EMCY consumer would also keep every EMCY forever).
            self._network.unsubscribe(0x80 + drive.node_id, drive.node.emcy.on_emcy)
            self._network.unsubscribe(0x700 + drive.node_id, drive.node.nmt.on_heartbeat)
            self._subscribe(0x80 + drive.node_id, drive.on_emcy)
            self._subscribe(0x700 + drive.node_id, drive.on_heartbeat)
        self._last_state = self._wheel_state(0.0)

    def _subscribe(self, cob_id: int, handler: Callable[[bytes], None]) -> None:
        """Run ``handler(data)`` for frames with ``cob_id``, under the base's lock."""

        def locked(can_id: int, data: bytearray, timestamp: float) -> None:
            with self._lock:
                handler(bytes(data))

        self._network.subscribe(cob_id, locked)

    # -- start-up (blocking) -------------------------------------------------------------

    def start(self) -> None:
        """NMT reset, SDO configuration, NMT start; HalOpenError naming the drive on any failure."""
        try:
            self._start()
        except (can.CanError, OSError) as exc:
            raise HalOpenError(f"CAN bus {self._where}: sending failed during start-up: {exc}") from exc

    def _start(self) -> None:
        self._notifier = can.Notifier(self._bus, [self._listener], timeout=0.05)
        for drive in self._drives:
            drive.rx.booted.clear()
            self._nmt(drive, NMT_CMD_RESET_COMMUNICATION)
        boot_timeout = BOOT_TIMEOUT_SDO_FACTOR * self.cfg.sdo_timeout_s
        for drive in self._drives:
            if not drive.rx.booted.wait(boot_timeout):
                raise HalOpenError(
                    f"{drive.name} on {self._where}: no boot-up within {boot_timeout:.1f} s of NMT "
                    "reset communication (powered? node id? bitrate?)"
                )
        for drive in self._drives:
            # Already pre-operational after boot-up, unless the drive starts itself (0x1F80 bit 3).
            self._nmt(drive, NMT_CMD_PRE_OPERATIONAL)
            _Configurator(drive, self.cfg, self._where, self._network, self._subscribe).run()
        for drive in self._drives:
            drive.rx.nmt_state = None  # the boot-up said pre-operational; wait for a fresh heartbeat
            self._nmt(drive, NMT_CMD_START)
        if self._poll:
            # From here on frames are read inside update(): deterministic in lock-step runs.
            self._notifier.stop(timeout=1.0)
            self._notifier = None
        log.info(
            "drives_open",
            where=self._where,
            nodes=[d.node_id for d in self._drives],
            profile=self.profile.name,
            receive="poll" if self._poll else "notifier",
        )

    @property
    def _where(self) -> str:
        return f"{self.cfg.interface}:{self.cfg.channel}"

    def _nmt(self, drive: _Drive, command: int) -> None:
        self._network.send_message(0, bytes([command, drive.node_id]))

    # -- DriveBase -----------------------------------------------------------------------

    @property
    def stats(self) -> DeviceStats:
        with self._lock:
            extra = {
                "tpdo_rx": float(sum(d.rx.tpdo_count for d in self._drives)),
                "heartbeat_rx": float(sum(d.rx.heartbeat_count for d in self._drives)),
                "emcy_rx": float(sum(d.rx.emcy_count for d in self._drives)),
                "bad_frames": float(sum(d.rx.bad_frames for d in self._drives)),
            }
            self._stats.samples = int(extra["tpdo_rx"])
            self._stats.extra.update(extra)
            return replace(self._stats, extra=dict(self._stats.extra))

    def enable(self) -> None:
        with self._lock:
            self._target = PowerTarget.ENABLED
            for drive in self._drives:
                drive.latched = ""

    def disable(self) -> None:
        with self._lock:
            self._target = PowerTarget.DISABLED
            self._command = (0.0, 0.0)
            for drive in self._drives:
                drive.latched = ""

    def command(self, left: float, right: float) -> None:
        """Wheel speeds in rad/s (forward positive), clamped to ``max_wheel_speed`` keeping their ratio."""
        if not (math.isfinite(left) and math.isfinite(right)):
            log.error("drive_command_not_finite", left=left, right=right)
            with self._lock:
                self._stats.errors += 1
                self._command = (0.0, 0.0)
            return
        with self._lock:
            self._command = clamp_wheel_speeds(left, right, self.cfg.max_wheel_speed)

    def stop(self) -> None:
        """Zero velocity now (one frame per drive, same controlword), staying enabled."""
        with self._lock:
            self._command = (0.0, 0.0)
            if self._now is not None and not self._closed:
                for drive in self._drives:
                    self._send_rpdo(drive, drive.last_controlword, 0)

    def quick_stop(self) -> None:
        """Quick stop now (controlword 0x02 on the drive's quick-stop ramp); ``enable()`` resumes."""
        with self._lock:
            self._command = (0.0, 0.0)
            self._target = PowerTarget.QUICK_STOP
            if self._now is not None and not self._closed:
                for drive in self._drives:
                    self._send_rpdo(drive, CW_QUICK_STOP, 0)

    def fault_reset(self) -> None:
        """Send the fault-reset edge to drives in fault, and clear latched faults. Then ``enable()``."""
        with self._lock:
            for drive in self._drives:
                drive.reset_pending = True
                drive.latched = ""

    def update(self, now: float) -> WheelState:
        if self._closed:
            raise HalIOError(f"drives on {self._where} are closed")
        if self._poll:
            self._drain()
        with self._lock:
            self._now = now
            self._tx_error = ""
            for drive in self._drives:
                drive.observe(now, self.cfg, self._target)
            fault = self._fault_line()
            if fault and not self._fault:
                self._on_fault(fault)
            self._fault = fault
            for drive, wheel in zip(self._drives, self._command, strict=True):
                cw = drive.controlword(self._target)
                moving = not fault and self._target is PowerTarget.ENABLED
                moving = moving and drive.power_state is DrivePowerState.OPERATION_ENABLED
                units = drive.profile.velocity_to_drive(drive.sign * wheel) if moving else 0
                self._send_rpdo(drive, cw, units)
            if self._tx_error and not fault:
                self._fault = f"CAN transmit failed: {self._tx_error}"
            self._last_state = self._wheel_state(now)
            return self._last_state

    def state(self) -> WheelState:
        with self._lock:
            return self._last_state

    def diagnostics(self) -> tuple[DriveDiagnostics, DriveDiagnostics]:
        """Per-drive NMT state, ages and counters as of the last ``update``."""
        with self._lock:
            left, right = (d.diagnostics(self._now) for d in self._drives)
            return left, right

    def close(self) -> None:
        """Quick-stop both drives, put them pre-operational, stop receiving. Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                for drive in self._drives:
                    self._send_rpdo(drive, CW_QUICK_STOP, 0)
                    self._nmt(drive, NMT_CMD_PRE_OPERATIONAL)
            except (can.CanError, OSError, RuntimeError) as exc:
                log.warning("drives_close_send_failed", where=self._where, error=str(exc))
        if self._notifier is not None:
            self._notifier.stop(timeout=1.0)
            self._notifier = None
        if self._owns_bus:
            self._bus.shutdown()
        log.info("drives_closed", where=self._where)

    def __enter__(self) -> Cia402DriveBase:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- internals -----------------------------------------------------------------------

    def _drain(self, limit: int = 1000) -> None:
        """Poll mode: hand every frame waiting on the bus to canopen, without blocking."""
        for _ in range(limit):
            msg = self._bus.recv(timeout=0.0)
            if msg is None:
                return
            self._listener.on_message_received(msg)

    def _fault_line(self) -> str:
        reasons = [d.reason for d in self._drives if d.reason]
        if self._notifier is not None and self._notifier.exception is not None:
            reasons.append(f"CAN receive thread stopped: {self._notifier.exception}")
        return "; ".join(reasons)

    def _on_fault(self, fault: str) -> None:
        """A fault appeared: zero the commands and drop to disabled until the application says so."""
        self._command = (0.0, 0.0)
        if self._target is PowerTarget.ENABLED:
            self._target = PowerTarget.DISABLED
        self._stats.errors += 1
        if "silent" in fault:
            self._stats.timeouts += 1
        log.error("drive_fault", where=self._where, fault=fault)

    def _send_rpdo(self, drive: _Drive, controlword: int, velocity_units: int) -> None:
        cob_id = 0x200 + drive.node_id
        try:
            self._network.send_message(cob_id, RPDO_FRAME.pack(controlword, velocity_units))
        except (can.CanError, OSError) as exc:
            self._stats.errors += 1
            self._tx_error = f"{drive.name}: {exc}"
            log.error("drive_rpdo_send_failed", side=drive.side, node=drive.node_id, error=str(exc))
            return
        drive.last_controlword = controlword

    def _wheel_state(self, now: float) -> WheelState:
        left, right = (d.status() for d in self._drives)
        return WheelState(timestamp=now, left=left, right=right, fault=self._fault)


# ----------------------------------------------------------------------------- configuration


class _Configurator:
    """The SDO configuration of one drive in pre-operational state, each write checked."""

    def __init__(
        self,
        drive: _Drive,
        cfg: DriveConfig,
        where: str,
        network: canopen.Network,
        subscribe: Callable[[int, Callable[[bytes], None]], None],
    ) -> None:
        self.drive = drive
        self.subscribe = subscribe
        self.node = drive.node
        self.od = drive.node.object_dictionary
        self.cfg = cfg
        self.where = where
        self.network = network
        self.profile = drive.profile

    def fail(self, what: str, exc: BaseException | str) -> HalOpenError:
        return HalOpenError(f"{self.drive.name} on {self.where}: {what}: {exc}")

    def has(self, index: int, subindex: int = 0) -> bool:
        return self.od.get_variable(index, subindex) is not None

    def write(self, index: int, subindex: int, value: int) -> None:
        var = self.od.get_variable(index, subindex)
        if var is None:
            raise self.fail(f"SDO write 0x{index:04X}:{subindex:02X}", "not in the object dictionary")
        try:
            self.node.sdo.download(index, subindex, var.encode_raw(value))
        except (SdoAbortedError, SdoCommunicationError, can.CanError) as exc:
            raise self.fail(f"SDO write 0x{index:04X}:{subindex:02X} = {value}", exc) from exc

    def read(self, index: int, subindex: int = 0) -> int:
        var = self.od.get_variable(index, subindex)
        if var is None:
            raise self.fail(f"SDO read 0x{index:04X}:{subindex:02X}", "not in the object dictionary")
        try:
            value = var.decode_raw(self.node.sdo.upload(index, subindex))
        except (SdoAbortedError, SdoCommunicationError, can.CanError, odt.ObjectDictionaryError) as exc:
            raise self.fail(f"SDO read 0x{index:04X}:{subindex:02X}", exc) from exc
        if not isinstance(value, int):
            raise self.fail(f"SDO read 0x{index:04X}:{subindex:02X}", f"not an integer: {value!r}")
        return value

    def run(self) -> None:
        self.mode()
        self.ramps()
        self.write(0x1017, 0, round(self.cfg.heartbeat_period_s * 1000))
        self.pdos()
        self.verify()

    def mode(self) -> None:
        p = self.profile
        self.write(p.index(0x6060), 0, PROFILE_VELOCITY_MODE)
        # Drives switch mode in their own cycle: poll the display for up to one SDO time-out.
        deadline = time.monotonic() + self.cfg.sdo_timeout_s
        while True:
            shown = self.read(p.index(0x6061))
            if shown == PROFILE_VELOCITY_MODE:
                return
            if time.monotonic() > deadline:
                raise self.fail(
                    "modes of operation",
                    f"0x6061 shows {shown} after writing 0x6060 = {PROFILE_VELOCITY_MODE} (profile velocity)",
                )
            time.sleep(0.01)  # start-up only: the drive needs a few of its cycles

    def ramps(self) -> None:
        p = self.profile
        accel = p.acceleration_to_drive(self.cfg.profile_acceleration)
        self.write(p.index(0x6083), 0, accel)
        if self.has(p.index(0x6084)):
            self.write(p.index(0x6084), 0, accel)
        if self.has(p.index(0x6085)):
            # Quick stop brakes twice as hard as the profile ramp (the safety stop).
            self.write(p.index(0x6085), 0, p.acceleration_to_drive(2.0 * self.cfg.profile_acceleration))

    @property
    def rpdo_deadline_ms(self) -> int:
        # A stale command never outlives the heartbeat time-out.
        return round(self.cfg.heartbeat_timeout_s * 1000)

    @property
    def tpdo_event_ms(self) -> int:
        # Five feedback frames per feedback time-out even when nothing changes.
        return max(10, round(self.cfg.feedback_timeout_s * 1000 / 5))

    def pdos(self) -> None:
        p = self.profile
        node_id = self.drive.node_id
        rpdo = self.node.rpdo[1]
        rpdo.clear()
        self._add(rpdo, p.index(0x6040))
        self._add(rpdo, p.index(0x60FF))
        rpdo.cob_id = 0x200 + node_id
        rpdo.trans_type = 255
        rpdo.event_timer = self.rpdo_deadline_ms if self.has(0x1400, 5) else None
        rpdo.enabled = True
        tpdo = self.node.tpdo[1]
        tpdo.clear()
        self._add(tpdo, p.index(0x6041))
        self._add(tpdo, p.index(0x606C))
        tpdo.cob_id = 0x180 + node_id
        tpdo.trans_type = 255  # event-driven (manufacturer event = change), plus the event timer
        tpdo.inhibit_time = TPDO_INHIBIT_100US if self.has(0x1800, 3) else None
        tpdo.event_timer = self.tpdo_event_ms if self.has(0x1800, 5) else None
        tpdo.enabled = True
        try:
            for pdo_map in (rpdo, tpdo):
                pdo_map.save()
            self._disable_unused()
        except (SdoAbortedError, SdoCommunicationError, can.CanError) as exc:
            raise self.fail("PDO configuration", exc) from exc
        # We decode TPDO1 ourselves (tolerant of short frames); canopen's map needn't see it.
        self.network.unsubscribe(tpdo.cob_id, tpdo.on_message)
        self.network.unsubscribe(rpdo.cob_id, rpdo.on_message)
        self.subscribe(0x180 + node_id, self.drive.on_tpdo1)
        if not self.has(0x1400, 5):
            log.warning(
                "drive_no_rpdo_deadline",
                side=self.drive.side,
                node=node_id,
                detail="no 0x1400 sub 5: the drive's own settings must stop it when commands stop",
            )

    def _add(self, pdo_map: Any, index: int) -> None:
        if pdo_map.add_variable(index) is None:
            raise self.fail("PDO mapping", f"object 0x{index:04X} cannot be mapped")

    def _disable_unused(self) -> None:
        """PDOs 2-4 off: the drive's defaults would otherwise fill the bus with frames nobody reads."""
        for maps in (self.node.rpdo, self.node.tpdo):
            for number, pdo_map in (maps.map or {}).items():
                if number == 1 or pdo_map.predefined_cob_id is None:
                    continue
                pdo_map.clear()
                pdo_map.cob_id = pdo_map.predefined_cob_id
                pdo_map.enabled = False
                pdo_map.trans_type = None
                pdo_map.save()

    def verify(self) -> None:
        """Read the configuration back: a drive that silently ignored a write fails here, at open."""
        p = self.profile
        node_id = self.drive.node_id
        expected: list[tuple[int, int, int]] = [
            (0x1600, 0, 2),
            (0x1600, 1, p.index(0x6040) << 16 | 0x10),
            (0x1600, 2, p.index(0x60FF) << 16 | 0x20),
            (0x1400, 1, 0x200 + node_id),
            (0x1A00, 0, 2),
            (0x1A00, 1, p.index(0x6041) << 16 | 0x10),
            (0x1A00, 2, p.index(0x606C) << 16 | 0x20),
            (0x1800, 1, 0x180 + node_id),
            (0x1800, 2, 255),
            (0x1017, 0, round(self.cfg.heartbeat_period_s * 1000)),
        ]
        if self.has(0x1400, 5):
            expected.append((0x1400, 5, self.rpdo_deadline_ms))
        if self.has(0x1800, 3):
            expected.append((0x1800, 3, TPDO_INHIBIT_100US))
        if self.has(0x1800, 5):
            expected.append((0x1800, 5, self.tpdo_event_ms))
        for index, subindex, value in expected:
            got = self.read(index, subindex)
            # COB-IDs: compare the 29-bit id and the valid bit, not the RTR / frame bits (30, 29).
            mask = 0x9FFFFFFF if index in (0x1400, 0x1800) and subindex == 1 else U32_MAX
            if got & mask != value & mask:
                raise self.fail(
                    "configuration check",
                    f"0x{index:04X}:{subindex:02X} reads 0x{got:X}, wrote 0x{value:X}",
                )


# ------------------------------------------------------------------------------------ factory

_CONTEXT_KEYS = ("bus", "poll")


def open_cia402(cfg: DriveConfig, **context: Any) -> Cia402DriveBase:
    """Open and configure both drives (blocks for the start-up only).

    ``context``: ``bus`` an open ``can.BusABC`` to use (not closed by us: tests, the simulator);
    ``poll=True`` reads frames inside ``update`` instead of a Notifier thread (lock-step runs).
    Errors: HalOpenError naming the channel, the EDS file or the drive; HalConfigError for a bad
    profile name or context key.
    """
    unknown = sorted(set(context) - set(_CONTEXT_KEYS))
    if unknown:
        valid = ", ".join(_CONTEXT_KEYS)
        raise HalConfigError(f"open_cia402: unknown argument {unknown[0]!r} (valid: {valid})")
    profile = drive_profile(cfg.profile)
    dictionaries = (
        load_dictionary(cfg.eds, cfg.left_node, profile),
        load_dictionary(cfg.eds, cfg.right_node, profile),
    )
    bus: can.BusABC | None = context.get("bus")
    owns_bus = bus is None
    if bus is None:
        bus = open_bus(cfg)
    base = Cia402DriveBase(cfg, bus, dictionaries, profile, owns_bus=owns_bus, poll=bool(context.get("poll")))
    try:
        base.start()
    except BaseException:
        base.close()
        raise
    return base
