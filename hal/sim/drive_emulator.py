"""A CiA-402 drive emulator: a ``canopen.LocalNode`` on a python-can bus that behaves like a drive.

What it does, as a profile-velocity servo drive would: NMT (boot-up, start/stop/pre-operational,
reset node / communication), SDO server (canopen's), RPDOs written into the object dictionary
(canopen does not do that for a LocalNode: ``_on_rpdo`` does), the CiA-402 power state machine
driven by the controlword, a velocity ramp limited by 0x6083 / 0x6084 / 0x6085, event-driven
TPDOs with inhibit time and event timer, a heartbeat producer, EMCY, RPDO time-out supervision
(no RPDO for a while -> quick stop or fault, as real drives do when the master hangs) and
injectable faults: over-current (optionally with a cause that outlasts fault resets), under-voltage,
communication loss, and a bad link (``DriveEmulatorBus.impair``: frames lost or late both ways).

Time is the caller's: ``DriveEmulatorBus.step(now, dt)`` reads the frames that arrived, advances
every drive to ``now`` and sends what is due then (lock-step, deterministic: the MuJoCo simulator
calls it every physics step). ``start_realtime()`` runs the same step on a thread with
``time.monotonic()`` for demos and ``roomnav diag drives --simulate``. ``serving()`` answers SDO and
NMT on a thread without advancing time, for the drive client's blocking start-up in lock-step runs.

Works with the built-in dictionary (``hal.cia402.builtin_dictionary``) or a real drive's EDS.
"""

from __future__ import annotations

import contextlib
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace
from typing import Any, Self

import can
import canopen
import numpy as np
import structlog
from canopen import objectdictionary as odt
from canopen.pdo import PdoMap
from canopen.sdo import SdoAbortedError

from hal.cia402 import (
    PROFILE_VELOCITY_MODE,
    Cia402DriveBase,
    DriveProfile,
    builtin_dictionary,
    drive_profile,
    open_cia402,
)
from hal.cia402_state import (
    NMT_BOOTUP,
    NMT_CMD_PRE_OPERATIONAL,
    NMT_CMD_RESET_COMMUNICATION,
    NMT_CMD_RESET_NODE,
    NMT_CMD_START,
    NMT_CMD_STOP,
    NMT_OPERATIONAL,
    NMT_PRE_OPERATIONAL,
    NMT_STOPPED,
    DeviceCommand,
    decode_controlword,
    encode_statusword,
    error_register_for,
)
from hal.config import DriveConfig
from hal.types import DrivePowerState, HalOpenError

log = structlog.get_logger(__name__)

S = DrivePowerState
SUPPORTED_MODES = frozenset({PROFILE_VELOCITY_MODE})
EMCY_RPDO_TIMEOUT = 0x8250
EMCY_PDO_LENGTH = 0x8210
EMCY_OVER_CURRENT = 0x2310
EMCY_UNDER_VOLTAGE = 0x3220
SDO_ABORT_VALUE_RANGE = 0x06090030
_PDO_FUNCTIONS = frozenset({0x200, 0x300, 0x400, 0x500, 0x600})  # RPDO1-4 and SDO requests
_QUICK_STOP_STAYS = frozenset({5, 6, 7, 8})  # 0x605A codes that stay in quick stop active
DEFAULT_ACCELERATION_RAD_S2 = 20.0  # used until the client writes 0x6083
_TIME_EPS = 1e-9  # simulated times are sums of float steps: 0.1 may arrive as 0.09999999


class _EmulatedNode(canopen.LocalNode):
    """A LocalNode whose heartbeat is sent by ``step()`` rather than by canopen's own timer thread.

    canopen's NMT slave starts a thread-side periodic heartbeat when 0x1017 is written; that would
    outlive a hung emulator and ignore lock-step time, so its write hook is not registered.
    """

    def add_write_callback(self, callback: Callable[..., Any]) -> None:
        nmt = getattr(self, "nmt", None)
        if nmt is not None and callback == nmt.on_write:
            return
        super().add_write_callback(callback)


@dataclass(frozen=True, slots=True)
class LinkImpairment:
    """A bad CAN link at the drives (fault injection): frames lost or late, in both directions.

    On a real bus a frame is lost to a receive overrun or to a node gone error-passive or bus-off,
    and late from bus load and error-frame retransmissions; CAN keeps each node's frames in order,
    and so does this (a frame never overtakes an earlier one).
    """

    drop_rate: float = 0.0  # probability that a frame is lost
    delay_s: float = 0.0  # every frame arrives this much later ...
    jitter_s: float = 0.0  # ... plus a uniform 0..jitter_s

    def __post_init__(self) -> None:
        if not 0.0 <= self.drop_rate <= 1.0:
            raise ValueError(f"drop_rate must be in [0, 1], not {self.drop_rate}")
        if not (self.delay_s >= 0.0 and self.jitter_s >= 0.0):
            raise ValueError(f"delay_s and jitter_s must be >= 0, not {self.delay_s}, {self.jitter_s}")


class _Link(canopen.Network):
    """The emulators' side of the bus: what they send and receive passes an optional impairment.

    Time is the bus's (``now``, set by each step), so lock-step runs stay deterministic; the
    random draws are seeded by ``impair``.
    """

    def __init__(self, bus: can.BusABC) -> None:
        super().__init__(bus)
        self.impairment: LinkImpairment | None = None
        self.now = 0.0
        self.dropped = 0
        self.delayed = 0
        self._rng = np.random.default_rng(0)
        self._tx: deque[tuple[float, int, bytes, bool]] = deque()  # due, COB-ID, data, remote
        self._rx: deque[tuple[float, can.Message]] = deque()

    def impair(self, impairment: LinkImpairment | None, seed: int) -> None:
        self.impairment = impairment
        self._rng = np.random.default_rng(seed)

    def _arrival(self, last_due: float | None) -> float | None:
        """When a frame sent now arrives (None: lost), never before the frame sent before it."""
        imp = self.impairment
        due = self.now
        if imp is not None:
            if imp.drop_rate > 0 and self._rng.random() < imp.drop_rate:
                self.dropped += 1
                return None
            due += imp.delay_s + (float(self._rng.uniform(0.0, imp.jitter_s)) if imp.jitter_s > 0 else 0.0)
        if last_due is not None:
            due = max(due, last_due)
        if due > self.now + _TIME_EPS:
            self.delayed += 1
        return due

    def send_message(self, can_id: int, data: bytes, remote: bool = False) -> None:
        if self.impairment is None and not self._tx:
            super().send_message(can_id, data, remote)
            return
        due = self._arrival(self._tx[-1][0] if self._tx else None)
        if due is not None:
            self._tx.append((due, can_id, bytes(data), remote))
        self.release()

    def release(self) -> None:
        """Put the delayed frames that are due now on the bus."""
        while self._tx and self._tx[0][0] <= self.now + _TIME_EPS:
            _, can_id, data, remote = self._tx.popleft()
            super().send_message(can_id, data, remote)

    def arrived(self, msg: can.Message | None) -> list[can.Message]:
        """The received frames to hand to the drives now: ``msg`` (None: none new) and any due."""
        if msg is not None:
            if self.impairment is None and not self._rx:
                return [msg]
            due = self._arrival(self._rx[-1][0] if self._rx else None)
            if due is not None:
                self._rx.append((due, msg))
        out = []
        while self._rx and self._rx[0][0] <= self.now + _TIME_EPS:
            out.append(self._rx.popleft()[1])
        return out


@dataclass(slots=True)
class _TpdoState:
    last_tx: float | None = None
    last_data: bytes = b""


class DriveEmulator:
    """One emulated drive. Create it with ``DriveEmulatorBus.add_drive``; all state under the bus lock.

    Velocities here are in the drive's own frame (positive = the drive's positive direction);
    ``DriveEmulatorPair.wheel_speeds`` applies the mounting inversion.
    """

    def __init__(
        self,
        node_id: int,
        network: canopen.Network,
        lock: threading.RLock,
        *,
        od: canopen.ObjectDictionary | str | None = None,
        profile: DriveProfile | str = "generic",
        rpdo_timeout_s: float | None = 0.5,
        rpdo_timeout_reaction: str = "quick_stop",
    ) -> None:
        if rpdo_timeout_reaction not in ("quick_stop", "fault"):
            raise ValueError(
                f"rpdo_timeout_reaction must be 'quick_stop' or 'fault', not {rpdo_timeout_reaction!r}"
            )
        self.node_id = node_id
        self.profile = drive_profile(profile) if isinstance(profile, str) else profile
        self.rpdo_timeout_s = rpdo_timeout_s  # used when the dictionary has no 0x1400 sub 5 deadline
        self.rpdo_timeout_reaction = rpdo_timeout_reaction
        self._lock = lock
        self._network = network
        self.node = _EmulatedNode(node_id, self._dictionary(od, node_id))
        network.add_node(self.node)
        network.subscribe(0, self._on_nmt)
        for pdo_map in (self.node.rpdo.map or {}).values():
            pdo_map.add_callback(self._on_rpdo)
        self.node.add_read_callback(self._on_read)
        self.node.add_write_callback(self._on_write)

        self.nmt_state = NMT_BOOTUP
        self.power_state = S.NOT_READY
        self.controlword = 0
        self._reset_edge = False
        self.target_units = 0
        self.mode = 0
        self.velocity_rad_s = 0.0
        self.position_rad = 0.0
        self.voltage_ok = True
        self.isolated = False  # communication loss: nothing in, nothing out
        self.error_code = 0
        self.fault_cause = 0  # EMCY code of a fault whose cause is still there: resets are refused
        self._now: float | None = None
        self._rpdo_count = 0
        self._rpdo_seen = 0
        self._last_rpdo: float | None = None
        self._rpdo_timed_out = False
        self._abort_connection = False
        self._next_heartbeat: float | None = None
        self._tpdo: dict[int, _TpdoState] = {}
        self.frames_sent = 0
        self.bad_frames = 0
        self._boot()

    @staticmethod
    def _dictionary(od: canopen.ObjectDictionary | str | None, node_id: int) -> canopen.ObjectDictionary:
        if od is None:
            return builtin_dictionary(node_id)
        if isinstance(od, str):
            try:
                return canopen.import_od(od, node_id)
            except Exception as exc:  # the EDS parser raises whatever the bad line provokes
                raise HalOpenError(f"drive emulator: EDS file {od} is corrupt: {exc}") from exc
        return od

    # -- what the simulator reads ------------------------------------------------------------

    @property
    def velocity_units(self) -> int:
        return self.profile.velocity_to_drive(self.velocity_rad_s)

    @property
    def position_units(self) -> int:
        return self.profile.position_to_drive(self.position_rad)

    @property
    def target_velocity_rad_s(self) -> float:
        return self.profile.velocity_from_drive(self.target_units)

    @property
    def statusword(self) -> int:
        state = self.power_state
        reached = state is S.OPERATION_ENABLED and abs(self.velocity_rad_s - self._target_rad_s()) < 1e-6
        return encode_statusword(state, voltage=self.voltage_ok, target_reached=reached)

    @property
    def error_register(self) -> int:
        return (
            error_register_for(self.error_code)
            if self.power_state in (S.FAULT, S.FAULT_REACTION_ACTIVE)
            else 0
        )

    # -- fault injection (call from any thread) ------------------------------------------

    def inject_fault(self, code: int, *, persistent: bool = False) -> None:
        """A drive fault with EMCY ``code``: fault reaction, then FAULT until a fault reset.

        ``persistent``: the cause stays (a shorted motor phase) until ``clear_fault_cause()``; a
        fault reset before then is refused, as a real drive refuses it.
        """
        with self._lock:
            if persistent:
                self.fault_cause = code
            self._enter_fault(code)

    def clear_fault_cause(self) -> None:
        """The cause of a persistent fault is gone: the next fault reset clears the fault."""
        with self._lock:
            self.fault_cause = 0

    def inject_overcurrent(self, *, persistent: bool = False) -> None:
        self.inject_fault(EMCY_OVER_CURRENT, persistent=persistent)

    def inject_undervoltage(self) -> None:
        """DC-link under-voltage: bit 4 cleared, EMCY 0x3220; a powered stage faults, as drives do."""
        with self._lock:
            self.voltage_ok = False
            if self.power_state in (S.SWITCHED_ON, S.OPERATION_ENABLED, S.QUICK_STOP_ACTIVE):
                self._enter_fault(EMCY_UNDER_VOLTAGE)
            else:
                self.error_code = EMCY_UNDER_VOLTAGE
                self._emcy(EMCY_UNDER_VOLTAGE)

    def restore_voltage(self) -> None:
        with self._lock:
            self.voltage_ok = True

    def inject_comm_loss(self) -> None:
        """Cable cut: no heartbeat, TPDO, EMCY or SDO reply, and no frame reaches the drive."""
        with self._lock:
            self.isolated = True

    def restore_comm(self) -> None:
        with self._lock:
            self.isolated = False

    # -- receive path ----------------------------------------------------------------------

    def _on_nmt(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if self.isolated or len(data) < 2 or data[1] not in (0, self.node_id):
            return
        command = data[0]
        was_operational = self.nmt_state == NMT_OPERATIONAL
        if command == NMT_CMD_START:
            self._load_pdo_config()
            self.nmt_state = NMT_OPERATIONAL
            self._last_rpdo = None  # supervision starts with the first step in operational
        elif command == NMT_CMD_STOP:
            self.nmt_state = NMT_STOPPED
        elif command == NMT_CMD_PRE_OPERATIONAL:
            self.nmt_state = NMT_PRE_OPERATIONAL
        elif command == NMT_CMD_RESET_NODE:
            self.node.data_store.clear()
            self._reset_application()
            self._boot()
        elif command == NMT_CMD_RESET_COMMUNICATION:
            for index in [i for i in self.node.data_store if 0x1000 <= i <= 0x1FFF]:
                del self.node.data_store[index]
            self._boot()
        if was_operational and self.nmt_state != NMT_OPERATIONAL:
            self._abort_connection = True  # CiA-402 "abort connection": the drive stops

    def _on_rpdo(self, pdo_map: PdoMap) -> None:
        if self.isolated or self.nmt_state != NMT_OPERATIONAL:
            return
        if len(pdo_map.data) * 8 < pdo_map.length:
            self.bad_frames += 1
            self._emcy(EMCY_PDO_LENGTH)
            return
        for var in pdo_map.map:
            if var.length:
                self.node.set_data(var.index, var.subindex, var.get_data())
        self._rpdo_count += 1

    def _on_write(self, index: int, subindex: int, od: odt.ODVariable, data: bytes) -> None:
        base = index - self.profile.axis_offset if 0x6000 <= index <= 0x6FFF else index
        if base == 0x6040:
            word = int.from_bytes(data[:2], "little")
            if word & 0x80 and not self.controlword & 0x80:
                self._reset_edge = True  # the edge is kept until the next step sees it
            self.controlword = word
        elif base == 0x60FF:
            self.target_units = int.from_bytes(data[:4], "little", signed=True)
        elif base == 0x6060:
            mode = int.from_bytes(data[:1], "little", signed=True)
            if mode not in SUPPORTED_MODES:
                raise SdoAbortedError(SDO_ABORT_VALUE_RANGE)
            self.mode = mode

    def _on_read(self, index: int, subindex: int, od: odt.ODVariable) -> int | None:
        base = index - self.profile.axis_offset if 0x6000 <= index <= 0x6FFF else index
        live: dict[int, Callable[[], int]] = {
            0x1001: lambda: self.error_register,
            0x603F: lambda: self.error_code,
            0x6041: lambda: self.statusword,
            0x6061: lambda: self.mode,
            0x6064: lambda: self.position_units,
            0x606C: lambda: self.velocity_units,
        }
        getter = live.get(base)
        return getter() if getter is not None else None

    # -- time ------------------------------------------------------------------------------

    def step(self, now: float, dt: float | None = None) -> None:
        """Advance to ``now`` (``dt`` defaults to the time since the last step); send what is due."""
        if dt is None:
            dt = 0.0 if self._now is None or now < self._now else now - self._now
        dt = max(0.0, dt)
        self._now = now
        if self.power_state is S.NOT_READY:
            self.power_state = S.SWITCH_ON_DISABLED  # self-test done
        self._supervise(now)
        self._apply_controlword()
        self._ramp(dt)
        if not self.isolated:
            self._send_heartbeat(now)
            if self.nmt_state == NMT_OPERATIONAL:
                self._send_tpdos(now)

    def _supervise(self, now: float) -> None:
        if self._rpdo_count != self._rpdo_seen or self._last_rpdo is None:
            self._rpdo_seen = self._rpdo_count
            self._last_rpdo = now
            self._rpdo_timed_out = False
        deadline = self._rpdo_deadline_s()
        timed_out = deadline is not None and now - self._last_rpdo > deadline
        if self._abort_connection or (timed_out and not self._rpdo_timed_out):
            if timed_out:
                self._rpdo_timed_out = True
                log.info("emulator_rpdo_timeout", node=self.node_id, deadline_s=deadline)
            self._abort_connection = False
            self._lost_master(emcy=timed_out)

    def _lost_master(self, emcy: bool) -> None:
        if self.power_state is not S.OPERATION_ENABLED:
            return
        if self.rpdo_timeout_reaction == "fault":
            self._enter_fault(EMCY_RPDO_TIMEOUT)
            return
        self.power_state = S.QUICK_STOP_ACTIVE
        if emcy:
            self._emcy(EMCY_RPDO_TIMEOUT)

    def _rpdo_deadline_s(self) -> float | None:
        deadline_ms = self._od_int(0x1400, 5, 0)
        if deadline_ms > 0:
            return deadline_ms / 1000.0
        return self.rpdo_timeout_s

    def _apply_controlword(self) -> None:
        """One CiA-402 transition per step, from the latest controlword (the edge for fault reset)."""
        state = self.power_state
        if self._reset_edge:
            self._reset_edge = False
            if state is S.FAULT:
                self._fault_reset()
            return
        command = decode_controlword(self.controlword, self.controlword | 0x80)  # edges handled above
        if state is S.FAULT_REACTION_ACTIVE:
            self.power_state = S.FAULT  # reaction done: the stage is off
            return
        if state in (S.FAULT, S.NOT_READY):
            return
        self.power_state = self._transition(state, command)

    def _transition(self, state: DrivePowerState, command: DeviceCommand) -> DrivePowerState:
        powered = (S.READY_TO_SWITCH_ON, S.SWITCHED_ON, S.OPERATION_ENABLED, S.QUICK_STOP_ACTIVE)
        if command is DeviceCommand.DISABLE_VOLTAGE:
            return S.SWITCH_ON_DISABLED if state in powered else state
        if command is DeviceCommand.QUICK_STOP:
            if state is S.OPERATION_ENABLED:
                return S.QUICK_STOP_ACTIVE
            return S.SWITCH_ON_DISABLED if state in (S.READY_TO_SWITCH_ON, S.SWITCHED_ON) else state
        if command is DeviceCommand.SHUTDOWN:
            if state in (S.SWITCH_ON_DISABLED, S.SWITCHED_ON, S.OPERATION_ENABLED):
                return S.READY_TO_SWITCH_ON
            return state
        if command is DeviceCommand.SWITCH_ON:  # also "disable operation" from operation enabled
            if state is S.READY_TO_SWITCH_ON and self.voltage_ok:
                return S.SWITCHED_ON
            return S.SWITCHED_ON if state is S.OPERATION_ENABLED else state
        if command is DeviceCommand.ENABLE_OPERATION:
            if state is S.READY_TO_SWITCH_ON and self.voltage_ok:
                return S.SWITCHED_ON  # transitions 3 + 4, one per cycle
            if state is S.SWITCHED_ON and self.mode in SUPPORTED_MODES:
                return S.OPERATION_ENABLED
            if state is S.QUICK_STOP_ACTIVE and self._quick_stop_option() in _QUICK_STOP_STAYS:
                return S.OPERATION_ENABLED  # transition 16
        return state

    def _ramp(self, dt: float) -> None:
        state = self.power_state
        v = self.velocity_rad_s
        accel, decel, quick = self._ramps()
        if state is S.OPERATION_ENABLED:
            target = self._target_rad_s()
        else:
            target = 0.0
            # Quick stop brakes on its ramp; with the stage off the wheel coasts (friction: decel).
            decel = quick if state is S.QUICK_STOP_ACTIVE else decel
        same_direction = v == 0.0 or math.copysign(1.0, target) == math.copysign(1.0, v)
        speeding_up = abs(target) > abs(v) and same_direction
        limit = (accel if speeding_up else decel) * dt
        new_v = v + max(-limit, min(limit, target - v))
        self.position_rad += 0.5 * (v + new_v) * dt
        self.velocity_rad_s = new_v
        stopped = state is S.QUICK_STOP_ACTIVE and new_v == 0.0
        if stopped and self._quick_stop_option() not in _QUICK_STOP_STAYS:
            self.power_state = S.SWITCH_ON_DISABLED  # transition 12: quick stop completed

    def _target_rad_s(self) -> float:
        return self.profile.velocity_from_drive(self.target_units) if self.mode in SUPPORTED_MODES else 0.0

    def _ramps(self) -> tuple[float, float, float]:
        p = self.profile
        default = p.acceleration_to_drive(DEFAULT_ACCELERATION_RAD_S2)
        accel_units = self._od_int(p.index(0x6083), 0, default) or default
        decel_units = self._od_int(p.index(0x6084), 0, accel_units) or accel_units
        quick_units = self._od_int(p.index(0x6085), 0, 2 * decel_units) or 2 * decel_units
        return (
            p.acceleration_from_drive(accel_units),
            p.acceleration_from_drive(decel_units),
            p.acceleration_from_drive(quick_units),
        )

    def _quick_stop_option(self) -> int:
        return self._od_int(self.profile.index(0x605A), 0, 2)

    # -- transmit --------------------------------------------------------------------------

    def _send(self, cob_id: int, data: bytes) -> None:
        if self.isolated:
            return
        self._network.send_message(cob_id, data)
        self.frames_sent += 1

    def _emcy(self, code: int) -> None:
        register = error_register_for(code)
        self._send(0x80 + self.node_id, code.to_bytes(2, "little") + bytes([register]) + bytes(5))

    def _send_heartbeat(self, now: float) -> None:
        period_ms = self._od_int(0x1017, 0, 0)
        if period_ms <= 0:
            self._next_heartbeat = None
            return
        period_s = period_ms / 1000.0
        due = self._next_heartbeat
        if due is not None and due - now > period_s:
            due = None  # the caller's clock went back: start over
        if due is None or now >= due - _TIME_EPS:
            self._send(0x700 + self.node_id, bytes([self.nmt_state]))
            # Keep the cadence of the due times (steps need not divide the period), unless far behind.
            on_time = due is not None and now - due < period_s
            self._next_heartbeat = due + period_s if due is not None and on_time else now + period_s

    def _send_tpdos(self, now: float) -> None:
        for number, pdo_map in (self.node.tpdo.map or {}).items():
            if not pdo_map.enabled or pdo_map.cob_id is None or not pdo_map.map:
                continue
            if pdo_map.trans_type is not None and pdo_map.trans_type < 254:
                continue  # SYNC-driven PDOs are not emulated
            data = self._tpdo_data(pdo_map)
            state = self._tpdo.setdefault(number, _TpdoState())
            since = None if state.last_tx is None else now - state.last_tx
            inhibit_s = (pdo_map.inhibit_time or 0) / 10000.0
            event_s = (pdo_map.event_timer or 0) / 1000.0
            changed = data != state.last_data
            timer_due = event_s > 0 and (since is None or since >= event_s - _TIME_EPS)
            if (changed or timer_due) and (since is None or since >= inhibit_s - _TIME_EPS):
                self._send(pdo_map.cob_id, data)
                state.last_tx = now
                state.last_data = data

    def _tpdo_data(self, pdo_map: PdoMap) -> bytes:
        for var in pdo_map.map:
            if var.length:
                raw = self.node.get_data(var.index, var.subindex)
                var.set_data(raw[: var.length // 8] if var.length % 8 == 0 else raw)
        return bytes(pdo_map.data)

    # -- helpers ---------------------------------------------------------------------------

    def _od_int(self, index: int, subindex: int, default: int) -> int:
        """An integer from the dictionary, or ``default`` when it is absent or has no value yet."""
        var = self.node.object_dictionary.get_variable(index, subindex)
        if var is None:
            return default
        try:
            decoded = var.decode_raw(self.node.get_data(index, subindex))
        except SdoAbortedError:
            return default
        return decoded if isinstance(decoded, int) else default

    def _load_pdo_config(self) -> None:
        """Read the PDO configuration the master wrote (a drive applies it on NMT start)."""
        self.node.rpdo.read()
        self.node.tpdo.read()
        self._tpdo.clear()

    def _boot(self) -> None:
        self.nmt_state = NMT_BOOTUP
        self._next_heartbeat = None
        self._send(0x700 + self.node_id, bytes([NMT_BOOTUP]))
        self.nmt_state = NMT_PRE_OPERATIONAL
        if self.power_state is S.NOT_READY:
            self.power_state = S.SWITCH_ON_DISABLED

    def _reset_application(self) -> None:
        self.power_state = S.SWITCH_ON_DISABLED
        self.controlword = 0
        self.target_units = 0
        self.mode = 0
        self.velocity_rad_s = 0.0
        self.error_code = 0

    def _enter_fault(self, code: int) -> None:
        self.error_code = code
        if self.power_state not in (S.FAULT, S.FAULT_REACTION_ACTIVE):
            self.power_state = S.FAULT_REACTION_ACTIVE
        self._emcy(code)

    def _fault_reset(self) -> None:
        """Transition 15. Over-current and RPDO time-out are gone once reset; missing voltage, or a
        persistent cause, is not."""
        if not self.voltage_ok:
            self._emcy(EMCY_UNDER_VOLTAGE)  # the cause is still there: stay in fault
            return
        if self.fault_cause:
            return  # the cause is still there: stay in fault; the error is unchanged, so no new EMCY
        self.error_code = 0
        self.power_state = S.SWITCH_ON_DISABLED  # transition 15
        self._emcy(0x0000)


class DriveEmulatorBus:
    """Emulated drives on one CAN channel (python-can ``virtual`` by default), and how time moves.

    Lock-step: call ``step(now, dt)``; nothing runs in between. ``serving()``: a thread answers
    SDO/NMT while the client configures (time stands still). ``start_realtime()``: a thread steps
    with ``time.monotonic()`` every ``period_s``.
    """

    def __init__(self, channel: str, *, interface: str = "virtual") -> None:
        self.channel = channel
        self.interface = interface
        try:
            self._bus = can.Bus(interface=interface, channel=channel)
        except (can.CanError, OSError, ValueError) as exc:
            raise HalOpenError(
                f"drive emulator: CAN bus {interface}:{channel} cannot be opened: {exc}"
            ) from exc
        self._network = _Link(self._bus)
        self._lock = threading.RLock()
        self.drives: dict[int, DriveEmulator] = {}
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._closed = False
        self.dispatch_errors = 0

    def add_drive(self, node_id: int, **kwargs: Any) -> DriveEmulator:
        """A drive at ``node_id``; ``kwargs`` go to ``DriveEmulator`` (od, profile, rpdo_timeout_s, ...)."""
        with self._lock:
            drive = DriveEmulator(node_id, self._network, self._lock, **kwargs)
            self.drives[node_id] = drive
            return drive

    # -- fault injection -------------------------------------------------------------------

    def impair(self, impairment: LinkImpairment | None, *, seed: int = 0) -> None:
        """A bad link from now on (None: a good one again; frames already late still arrive late)."""
        with self._lock:
            self._network.impair(impairment, seed)
        log.info("emulator_link", impairment=None if impairment is None else str(impairment))

    @property
    def link_counts(self) -> tuple[int, int]:
        """(frames lost, frames delayed) by the link impairment so far."""
        with self._lock:
            return self._network.dropped, self._network.delayed

    # -- lock-step -------------------------------------------------------------------------

    def step(self, now: float, dt: float | None = None) -> None:
        """Read every frame sent so far, then advance each drive to simulated time ``now``."""
        if self._thread is not None:
            raise RuntimeError("step() while the emulator thread runs: stop() it first")
        with self._lock:
            self._network.now = now
            self._network.release()
            self._drain()
            for drive in self.drives.values():
                drive.step(now, dt)

    # -- threads ---------------------------------------------------------------------------

    @contextlib.contextmanager
    def serving(self) -> Iterator[None]:
        """Answer SDO / NMT on a thread inside the block (no time passes). No-op when already threaded."""
        if self._thread is not None:
            yield
            return
        self._start_thread(realtime=False, period_s=0.0)
        try:
            yield
        finally:
            self.stop()

    def start_realtime(self, period_s: float = 0.001) -> None:
        """Step with ``time.monotonic()`` every ``period_s`` on a thread, answering frames at once."""
        if self._thread is not None:
            raise RuntimeError("drive emulator thread already running")
        self._start_thread(realtime=True, period_s=period_s)

    def stop(self) -> None:
        """Stop the thread (if any); the drives keep their state and can be stepped again."""
        thread, self._thread = self._thread, None
        if thread is not None:
            self._stop.set()
            thread.join(timeout=2.0)
            self._stop.clear()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self.stop()
        self._bus.shutdown()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _start_thread(self, *, realtime: bool, period_s: float) -> None:
        self._stop.clear()
        self._thread = threading.Thread(
            target=self._run,
            args=(realtime, period_s),
            name=f"drive-emulator {self.channel}",
            daemon=True,
        )
        self._thread.start()

    def _run(self, realtime: bool, period_s: float) -> None:
        next_step = time.monotonic()
        while not self._stop.is_set():
            wait = max(0.0, next_step - time.monotonic()) if realtime else 0.05
            msg = self._bus.recv(timeout=wait)
            with self._lock:
                if realtime:  # serving() answers start-up requests with time standing still
                    self._network.now = time.monotonic()
                    self._network.release()
                for m in self._network.arrived(msg):
                    self._dispatch(m)
            if realtime and time.monotonic() >= next_step:
                now = time.monotonic()
                with self._lock:
                    for drive in self.drives.values():
                        drive.step(now)
                next_step = max(next_step + period_s, now)

    def _drain(self, limit: int = 10000) -> None:
        for _ in range(limit):
            msg = self._bus.recv(timeout=0.0)
            for m in self._network.arrived(msg):
                self._dispatch(m)
            if msg is None:
                return

    def _dispatch(self, msg: can.Message) -> None:
        if msg.is_error_frame or msg.is_remote_frame:
            return
        cob_id = msg.arbitration_id
        target = self.drives.get(cob_id & 0x7F)
        if target is not None and target.isolated and cob_id & 0x780 in _PDO_FUNCTIONS:
            return  # the cable is cut: the request never arrives, so nothing answers
        try:
            self._network.notify(cob_id, msg.data, msg.timestamp)
        # A malformed frame must never stop the emulated drives; it is counted and logged.
        except Exception as exc:
            self.dispatch_errors += 1
            log.warning(
                "emulator_bad_frame", cob_id=f"0x{cob_id:03X}", data=bytes(msg.data).hex(), error=str(exc)
            )


class DriveEmulatorPair(DriveEmulatorBus):
    """A left and a right drive on one channel, as ``DriveConfig`` describes them.

    The simulator's loop, lock-step::

        pair = DriveEmulatorPair.from_config(cfg.drive, channel="sim-0")
        drive = pair.open_client(cfg.drive)        # the real Cia402DriveBase, poll mode
        while running:
            drive.update(t)                        # control side: RPDOs out, TPDOs in
            pair.step(t, dt)                       # drive side: ramp, TPDO/heartbeat at t
            left, right = pair.wheel_speeds()      # forward-positive wheel rad/s -> the body
    """

    def __init__(
        self,
        channel: str,
        *,
        left_node: int = 1,
        right_node: int = 2,
        left_inverted: bool = False,
        right_inverted: bool = True,
        od: canopen.ObjectDictionary | str | None = None,
        profile: DriveProfile | str = "generic",
        interface: str = "virtual",
        **drive_kwargs: Any,
    ) -> None:
        super().__init__(channel, interface=interface)
        try:
            self.left = self.add_drive(left_node, od=od, profile=profile, **drive_kwargs)
            self.right = self.add_drive(right_node, od=od, profile=profile, **drive_kwargs)
        except BaseException:
            self.close()
            raise
        polarity = self.left.profile.polarity
        self._signs = (polarity * (-1 if left_inverted else 1), polarity * (-1 if right_inverted else 1))

    @classmethod
    def from_config(
        cls, cfg: DriveConfig, *, channel: str | None = None, **drive_kwargs: Any
    ) -> DriveEmulatorPair:
        """Drives matching ``cfg`` (nodes, inversions, profile, EDS) on ``channel`` (default cfg.channel)."""
        return cls(
            channel or cfg.channel,
            left_node=cfg.left_node,
            right_node=cfg.right_node,
            left_inverted=cfg.left_inverted,
            right_inverted=cfg.right_inverted,
            od=cfg.eds or None,
            profile=cfg.profile,
            **drive_kwargs,
        )

    def wheel_speeds(self) -> tuple[float, float]:
        """(left, right) wheel rad/s, positive when the wheel drives the robot forward."""
        with self._lock:
            return self._signs[0] * self.left.velocity_rad_s, self._signs[1] * self.right.velocity_rad_s

    def wheel_positions(self) -> tuple[float, float]:
        """(left, right) wheel angle in rad, forward positive, since the drives started."""
        with self._lock:
            return self._signs[0] * self.left.position_rad, self._signs[1] * self.right.position_rad

    def open_client(self, cfg: DriveConfig, *, poll: bool = True) -> Cia402DriveBase:
        """The real drive client on this channel, opened while the emulators answer its SDOs.

        ``poll=True`` (lock-step) reads frames inside ``update``; ``poll=False`` uses a Notifier.
        """
        client_cfg = replace(cfg, interface=self.interface, channel=self.channel)
        with self.serving():
            return open_cia402(client_cfg, poll=poll)
