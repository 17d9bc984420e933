"""CiA-402 client: the pure state machine tables, profiles, open errors, and the real client
against emulated drives in lock-step simulated time (no sleeps, no waiting on threads)."""

from __future__ import annotations

import math
import uuid
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import can
import pytest
from canopen.sdo import SdoVariable
from structlog.testing import capture_logs

from hal import open_drive
from hal.cia402 import PROFILES, Cia402DriveBase, drive_profile, open_cia402
from hal.cia402_state import (
    CW_DISABLE_VOLTAGE,
    CW_ENABLE_OPERATION,
    CW_FAULT_RESET,
    CW_QUICK_STOP,
    CW_SHUTDOWN,
    CW_SWITCH_ON,
    STATUSWORD_STATES,
    DeviceCommand,
    PowerTarget,
    decode_controlword,
    decode_statusword,
    emcy_text,
    encode_statusword,
    error_register_for,
    next_controlword,
    voltage_enabled,
)
from hal.config import DriveConfig
from hal.sim.drive_emulator import DriveEmulatorPair
from hal.types import DriveBase, DrivePowerState, HalConfigError, HalIOError, HalOpenError, WheelState

S = DrivePowerState
DT = 0.01  # the lock-step control cycle

# ------------------------------------------------------------------------------ statusword


@pytest.mark.parametrize(("mask", "value", "state"), STATUSWORD_STATES)
def test_every_statusword_decodes_to_its_state_whatever_the_free_bits(
    mask: int, value: int, state: DrivePowerState
) -> None:
    free = ~mask & 0xFFFF
    for noise in (0, free, free & 0xAAAA, free & 0x5555, 0x0610 & free):
        assert decode_statusword(value | noise) is state, hex(value | noise)


def test_the_standard_table_values() -> None:
    table = {(m, v): s for m, v, s in STATUSWORD_STATES}
    assert table == {
        (0x4F, 0x00): S.NOT_READY,
        (0x4F, 0x40): S.SWITCH_ON_DISABLED,
        (0x6F, 0x21): S.READY_TO_SWITCH_ON,
        (0x6F, 0x23): S.SWITCHED_ON,
        (0x6F, 0x27): S.OPERATION_ENABLED,
        (0x6F, 0x07): S.QUICK_STOP_ACTIVE,
        (0x4F, 0x0F): S.FAULT_REACTION_ACTIVE,
        (0x4F, 0x08): S.FAULT,
    }


@pytest.mark.parametrize("word", [0x01, 0x03, 0x61, 0x63, 0x05])
def test_patterns_no_state_matches_are_unknown(word: int) -> None:
    assert decode_statusword(word) is S.UNKNOWN


def test_voltage_enabled_is_bit_4() -> None:
    assert voltage_enabled(0x0237)
    assert not voltage_enabled(0x0227)


@pytest.mark.parametrize("state", [s for _, _, s in STATUSWORD_STATES])
@pytest.mark.parametrize("voltage", [True, False])
def test_emulator_statusword_round_trips(state: DrivePowerState, voltage: bool) -> None:
    word = encode_statusword(state, voltage=voltage)
    assert decode_statusword(word) is state
    assert voltage_enabled(word) is voltage


# ----------------------------------------------------------------------------- controlword

ENABLE_TABLE = {
    S.NOT_READY: CW_DISABLE_VOLTAGE,
    S.SWITCH_ON_DISABLED: CW_SHUTDOWN,
    S.READY_TO_SWITCH_ON: CW_SWITCH_ON,
    S.SWITCHED_ON: CW_ENABLE_OPERATION,
    S.OPERATION_ENABLED: CW_ENABLE_OPERATION,
    S.QUICK_STOP_ACTIVE: CW_ENABLE_OPERATION,
    S.FAULT_REACTION_ACTIVE: CW_DISABLE_VOLTAGE,
    S.FAULT: CW_DISABLE_VOLTAGE,
    S.UNKNOWN: CW_QUICK_STOP,
    S.SILENT: CW_QUICK_STOP,
}
DISABLE_TABLE = {
    S.NOT_READY: CW_DISABLE_VOLTAGE,
    S.SWITCH_ON_DISABLED: CW_DISABLE_VOLTAGE,
    S.READY_TO_SWITCH_ON: CW_DISABLE_VOLTAGE,
    S.SWITCHED_ON: CW_SHUTDOWN,
    S.OPERATION_ENABLED: CW_SHUTDOWN,
    S.QUICK_STOP_ACTIVE: CW_QUICK_STOP,
    S.FAULT_REACTION_ACTIVE: CW_DISABLE_VOLTAGE,
    S.FAULT: CW_DISABLE_VOLTAGE,
    S.UNKNOWN: CW_QUICK_STOP,
    S.SILENT: CW_QUICK_STOP,
}


@pytest.mark.parametrize("state", list(S))
def test_one_controlword_per_state_and_target(state: DrivePowerState) -> None:
    for last in (0x00, 0x06, 0x0F, 0x80):
        assert next_controlword(state, PowerTarget.ENABLED, last) == ENABLE_TABLE[state]
        assert next_controlword(state, PowerTarget.DISABLED, last) == DISABLE_TABLE[state]
        assert next_controlword(state, PowerTarget.QUICK_STOP, last) == CW_QUICK_STOP


def test_fault_reset_is_a_rising_edge_over_two_cycles() -> None:
    for state in (S.FAULT, S.FAULT_REACTION_ACTIVE):
        first = next_controlword(state, PowerTarget.FAULT_RESET, CW_ENABLE_OPERATION)
        second = next_controlword(state, PowerTarget.FAULT_RESET, first)
        third = next_controlword(state, PowerTarget.FAULT_RESET, second)  # still in fault: again
        assert (first, second, third) == (CW_DISABLE_VOLTAGE, CW_FAULT_RESET, CW_DISABLE_VOLTAGE)
    assert (
        next_controlword(S.SWITCH_ON_DISABLED, PowerTarget.FAULT_RESET, CW_FAULT_RESET) == CW_DISABLE_VOLTAGE
    )


def test_enable_walk_from_switch_on_disabled() -> None:
    walk = [S.SWITCH_ON_DISABLED, S.READY_TO_SWITCH_ON, S.SWITCHED_ON, S.OPERATION_ENABLED]
    words = [next_controlword(s, PowerTarget.ENABLED, 0) for s in walk]
    assert words == [0x06, 0x07, 0x0F, 0x0F]


@pytest.mark.parametrize(
    ("word", "previous", "command"),
    [
        (0x00, 0x00, DeviceCommand.DISABLE_VOLTAGE),
        (0x02, 0x00, DeviceCommand.QUICK_STOP),
        (0x06, 0x00, DeviceCommand.SHUTDOWN),
        (0x07, 0x00, DeviceCommand.SWITCH_ON),
        (0x0F, 0x00, DeviceCommand.ENABLE_OPERATION),
        (0x80, 0x00, DeviceCommand.FAULT_RESET),
        (0x80, 0x80, DeviceCommand.DISABLE_VOLTAGE),  # no edge: bits 0-3 say disable voltage
        (0x8F, 0x0F, DeviceCommand.FAULT_RESET),
        (0x0B, 0x00, DeviceCommand.QUICK_STOP),
        (0x0E, 0x00, DeviceCommand.SHUTDOWN),
    ],
)
def test_device_side_controlword_coding(word: int, previous: int, command: DeviceCommand) -> None:
    assert decode_controlword(word, previous) is command


# ------------------------------------------------------------------------------------ EMCY


@pytest.mark.parametrize(
    ("code", "words"),
    [
        (0x2310, "over-current"),
        (0x3210, "over-voltage"),
        (0x3220, "under-voltage"),
        (0x4310, "over-temperature"),
        (0x8130, "heartbeat"),
        (0x8110, "overrun"),
        (0x8120, "error passive"),
        (0x8140, "bus-off"),
        (0x7500, "communication"),
        (0x5441, "enable input"),
        (0x8250, "RPDO timeout"),
        (0x0000, "no error"),
        (0x0042, "no error"),  # class 0x00: error reset
        (0x2399, "current, device output side"),  # unknown code: class by high byte
        (0x8199, "communication"),
        (0x3999, "voltage"),  # unknown high byte: class by high nibble
        (0xFF42, "device specific"),
        (0xA123, "unknown"),
    ],
)
def test_emcy_text(code: int, words: str) -> None:
    assert words in emcy_text(code)


def test_error_register_follows_the_error_class() -> None:
    assert error_register_for(0x0000) == 0
    assert error_register_for(0x2310) == 0x03
    assert error_register_for(0x3220) == 0x05
    assert error_register_for(0x4310) == 0x09
    assert error_register_for(0x8130) == 0x11
    assert error_register_for(0x6100) == 0x01


# ---------------------------------------------------------------------------------- profiles


def test_generic_profile_units() -> None:
    p = PROFILES["generic"]
    assert p.velocity_to_drive(1.0) == round(60_000 / (2 * math.pi))  # 0.001 rev/min
    assert p.velocity_from_drive(p.velocity_to_drive(3.0)) == pytest.approx(3.0, abs=1e-3)
    assert p.acceleration_to_drive(20.0) == round(20 * 60_000 / (2 * math.pi))
    assert p.acceleration_to_drive(0.0) == 1  # never 0: that disables the ramp on some drives


def test_technosoft_profile_units() -> None:
    p = PROFILES["technosoft-ipos"]
    counts_per_rad = 8192 / (2 * math.pi)
    assert p.velocity_units_per_rad_s == pytest.approx(counts_per_rad * 0.001 * 65536)
    assert p.velocity_to_drive(1.0) == 85446
    assert p.acceleration_units_per_rad_s2 == pytest.approx(counts_per_rad * 1e-6 * 65536)
    assert p.position_units_per_rad == pytest.approx(counts_per_rad)


def test_unknown_profile_lists_the_valid_ones() -> None:
    with pytest.raises(HalConfigError, match="generic, technosoft-ipos"):
        drive_profile("maxon")


def test_axis_offset_moves_only_the_drive_profile_objects() -> None:
    p = replace(PROFILES["generic"], axis_offset=0x800)
    assert p.index(0x6040) == 0x6840
    assert p.index(0x60FF) == 0x68FF
    assert p.index(0x1600) == 0x1600


# ------------------------------------------------------------------------------ open errors


def test_unopenable_bus_names_the_channel() -> None:
    cfg = DriveConfig(interface="socketcan", channel="can9")
    with pytest.raises(HalOpenError, match="can9"):
        open_cia402(cfg)


def test_unknown_interface_is_an_open_error() -> None:
    with pytest.raises(HalOpenError, match="nosuchcan:can0"):
        open_cia402(DriveConfig(interface="nosuchcan"))


def test_no_drive_on_the_bus_names_the_drive_and_channel() -> None:
    cfg = DriveConfig(interface="virtual", channel=f"empty-{uuid.uuid4().hex}", sdo_timeout_s=0.05)
    with pytest.raises(HalOpenError, match=r"left drive \(node 1\) on virtual:empty-.*no boot-up"):
        open_cia402(cfg)


def test_unknown_context_key_is_a_config_error() -> None:
    with pytest.raises(HalConfigError, match="valid: bus, poll"):
        open_cia402(DriveConfig(interface="virtual", channel="x"), world=object())


# --------------------------------------------------------------------------- lock-step rig


@dataclass
class Rig:
    """The real client and two emulated drives, stepped together in simulated time."""

    cfg: DriveConfig
    pair: DriveEmulatorPair
    drive: Cia402DriveBase
    t: float = 0.0

    def cycle(self) -> WheelState:
        state = self.drive.update(self.t)
        self.t += DT
        self.pair.step(self.t, DT)
        return state

    def run(self, seconds: float) -> WheelState:
        state = self.drive.state()
        for _ in range(round(seconds / DT)):
            state = self.cycle()
        return state

    def until(self, predicate: object, seconds: float = 2.0) -> WheelState:
        assert callable(predicate)
        for _ in range(round(seconds / DT)):
            state = self.cycle()
            if predicate(state):
                return state
        raise AssertionError(f"not reached in {seconds} s of simulated time: {self.drive.state()}")

    def enable(self) -> WheelState:
        self.drive.enable()
        return self.until(lambda s: s.enabled)


def make_rig(**overrides: Any) -> tuple[DriveEmulatorPair, DriveConfig]:
    cfg = replace(DriveConfig(interface="virtual", channel=f"cia402-{uuid.uuid4().hex}"), **overrides)
    return DriveEmulatorPair.from_config(cfg), cfg


@pytest.fixture
def rig() -> Iterator[Rig]:
    pair, cfg = make_rig()
    try:
        with pair.open_client(cfg) as drive:
            yield Rig(cfg, pair, drive)
    finally:
        pair.close()


def test_the_client_is_a_drive_base(rig: Rig) -> None:
    assert isinstance(rig.drive, DriveBase)


def test_registry_opens_the_cia402_backend() -> None:
    pair, cfg = make_rig()
    with pair:
        with pair.serving():
            drive = open_drive(cfg, poll=True)
        try:
            assert isinstance(drive, Cia402DriveBase)
        finally:
            drive.close()


def test_a_bus_passed_in_is_used_and_left_open() -> None:
    pair, cfg = make_rig()
    with pair, can.Bus(interface="virtual", channel=cfg.channel) as bus:
        with pair.serving():
            drive = open_cia402(replace(cfg, channel="ignored-when-a-bus-is-given"), bus=bus, poll=True)
        r = Rig(cfg, pair, drive)
        assert r.enable().enabled
        drive.close()
        bus.send(can.Message(arbitration_id=0x7FF, data=b"", is_extended_id=False))  # still open


def test_enables_both_drives(rig: Rig) -> None:
    state = rig.enable()
    assert state.fault == ""
    assert state.left.voltage_enabled and state.right.voltage_enabled
    assert rig.pair.left.power_state is S.OPERATION_ENABLED
    assert rig.pair.right.power_state is S.OPERATION_ENABLED
    rig.run(0.3)  # heartbeats every 100 ms
    left, right = rig.drive.diagnostics()
    assert left.nmt_state == right.nmt_state == "operational"
    assert left.heartbeat_age_s is not None and left.heartbeat_age_s < rig.cfg.heartbeat_timeout_s


def test_one_rpdo_per_drive_per_update(rig: Rig) -> None:
    rig.enable()
    with can.Bus(interface="virtual", channel=rig.cfg.channel) as sniffer:
        rig.drive.update(rig.t)
        ids = []
        while (msg := sniffer.recv(timeout=0.0)) is not None:
            ids.append(msg.arbitration_id)
    assert sorted(ids) == [0x201, 0x202]


def test_follows_velocity_commands_on_the_acceleration_ramp(rig: Rig) -> None:
    rig.enable()
    rig.drive.command(5.0, -3.0)
    accel = rig.cfg.profile_acceleration
    previous = rig.pair.left.velocity_rad_s
    for _ in range(10):
        rig.cycle()
        now = rig.pair.left.velocity_rad_s
        assert now - previous <= accel * DT + 1e-3  # never faster than 0x6083 allows
        previous = now
    assert 0.5 < previous < 5.0  # still ramping after 0.1 s: 5 rad/s takes 0.25 s at 20 rad/s^2
    state = rig.run(0.5)
    assert state.left.velocity == pytest.approx(5.0, abs=1e-3)
    assert state.right.velocity == pytest.approx(-3.0, abs=1e-3)
    # The right drive is mounted mirrored: its own frame turns the other way.
    assert rig.pair.right.velocity_rad_s == pytest.approx(3.0, abs=1e-3)
    assert rig.pair.wheel_speeds() == pytest.approx((5.0, -3.0), abs=1e-3)
    assert state.left.position > 0 > state.right.position


def test_commands_are_clamped_keeping_their_ratio(rig: Rig) -> None:
    rig.enable()
    rig.drive.command(30.0, 15.0)
    rig.run(1.5)
    assert rig.pair.wheel_speeds() == pytest.approx((15.0, 7.5), abs=1e-3)


def test_non_finite_command_stops_and_counts(rig: Rig) -> None:
    rig.enable()
    rig.drive.command(2.0, 2.0)
    rig.run(0.3)
    rig.drive.command(math.nan, 1.0)
    rig.run(0.3)
    assert rig.pair.wheel_speeds() == (0.0, 0.0)
    assert rig.drive.stats.errors == 1


def test_over_current_is_a_fault_with_its_code_and_a_reset_recovers(rig: Rig) -> None:
    rig.enable()
    rig.drive.command(4.0, 4.0)
    rig.run(0.4)
    with capture_logs() as logs:
        rig.pair.left.inject_overcurrent()
        state = rig.until(lambda s: s.left.power_state is S.FAULT)
    assert state.left.fault_code == 0x2310
    assert "over-current" in state.left.fault_text
    assert state.fault.startswith("left drive (node 1): fault: 0x2310")
    assert any(e["event"] == "drive_emcy" and e["code"] == "0x2310" for e in logs)
    # Faulted: commands move nothing, the healthy drive is stopped too.
    rig.drive.command(4.0, 4.0)
    rig.run(0.5)
    assert rig.pair.wheel_speeds() == (0.0, 0.0)
    assert rig.pair.right.target_units == 0
    rig.drive.fault_reset()
    rig.drive.enable()
    state = rig.until(lambda s: s.enabled)
    assert state.fault == "" and state.left.fault_code == 0
    rig.drive.command(1.0, 1.0)
    rig.run(0.3)
    assert rig.pair.wheel_speeds() == pytest.approx((1.0, 1.0), abs=1e-3)


def test_fault_reset_without_enable_leaves_the_drives_disabled(rig: Rig) -> None:
    rig.enable()
    rig.pair.left.inject_overcurrent()
    rig.until(lambda s: s.left.power_state is S.FAULT)
    rig.drive.fault_reset()
    state = rig.run(0.3)
    assert state.fault == ""
    assert state.left.power_state is S.SWITCH_ON_DISABLED
    assert not state.enabled


def test_quick_stop_brakes_on_the_quick_stop_ramp(rig: Rig) -> None:
    rig.enable()
    rig.drive.command(5.0, 5.0)
    rig.run(0.5)
    rig.drive.quick_stop()  # on the bus at once, not at the next update
    rig.pair.step(rig.t, 0.0)
    assert rig.pair.left.power_state is S.QUICK_STOP_ACTIVE
    quick = 2 * rig.cfg.profile_acceleration  # 0x6085 as configured by the client
    before = rig.pair.left.velocity_rad_s
    rig.cycle()
    assert before - rig.pair.left.velocity_rad_s == pytest.approx(quick * DT, abs=1e-3)
    state = rig.run(0.3)
    assert rig.pair.wheel_speeds() == (0.0, 0.0)
    assert state.left.power_state is S.SWITCH_ON_DISABLED  # quick stop option code 2
    assert state.fault == ""  # asked for: not a fault
    assert rig.enable().enabled


def test_stop_zeroes_velocity_and_stays_enabled(rig: Rig) -> None:
    rig.enable()
    rig.drive.command(3.0, 3.0)
    rig.run(0.4)
    rig.drive.stop()
    state = rig.run(0.4)
    assert state.enabled
    assert rig.pair.wheel_speeds() == (0.0, 0.0)


def test_under_voltage_is_a_fault(rig: Rig) -> None:
    rig.enable()
    rig.pair.right.inject_undervoltage()
    state = rig.until(lambda s: s.fault != "")
    state = rig.run(0.05)
    assert not state.right.voltage_enabled
    assert state.right.fault_code == 0x3220
    assert "right drive (node 2)" in state.fault and "DC-link voltage" in state.fault
    rig.drive.fault_reset()  # the cause is still there: still faulted
    state = rig.run(0.2)
    assert state.right.power_state is S.FAULT
    rig.pair.right.restore_voltage()
    rig.drive.fault_reset()
    rig.drive.enable()
    assert rig.until(lambda s: s.enabled).fault == ""


def test_a_silent_drive_is_reported_within_its_heartbeat_timeout(rig: Rig) -> None:
    rig.enable()
    rig.drive.command(2.0, 2.0)
    rig.run(0.3)
    rig.pair.right.inject_comm_loss()
    lost_at = rig.t
    state = rig.until(lambda s: s.right.power_state is S.SILENT)
    assert rig.t - lost_at <= rig.cfg.heartbeat_timeout_s + DT
    assert "right drive (node 2): silent" in state.fault
    rig.run(0.5)
    assert rig.pair.left.velocity_rad_s == 0.0  # the healthy wheel is stopped too
    assert rig.drive.stats.timeouts == 1


def test_a_drive_that_stops_on_its_own_is_latched_until_enable(rig: Rig) -> None:
    rig.enable()
    # Someone else's NMT pre-operational + start: the drive aborts the connection and quick-stops.
    with can.Bus(interface="virtual", channel=rig.cfg.channel) as other_master:
        other_master.send(can.Message(arbitration_id=0, data=[0x80, 1], is_extended_id=False))
        other_master.send(can.Message(arbitration_id=0, data=[0x01, 1], is_extended_id=False))
        state = rig.until(lambda s: s.fault != "")
    assert "dropped out of operation enabled on its own" in state.fault
    state = rig.run(0.3)
    assert "on its own" in state.fault  # latched: it does not clear by itself
    assert rig.enable().fault == ""


def test_a_drive_put_pre_operational_is_a_fault(rig: Rig) -> None:
    rig.enable()
    with can.Bus(interface="virtual", channel=rig.cfg.channel) as other_master:
        other_master.send(can.Message(arbitration_id=0, data=[0x80, 2], is_extended_id=False))
        state = rig.until(lambda s: "NMT pre-operational" in s.fault, seconds=0.5)
    assert state.fault.startswith("right drive (node 2): ")


def test_malformed_frames_are_counted_not_fatal(rig: Rig) -> None:
    rig.enable()
    with can.Bus(interface="virtual", channel=rig.cfg.channel) as noise:
        for cob_id, data in ((0x181, b"\x01"), (0x81, b""), (0x701, b""), (0x182, b"\x00\x01\x02")):
            noise.send(can.Message(arbitration_id=cob_id, data=data, is_extended_id=False))
        state = rig.run(0.05)
    assert state.enabled and state.fault == ""
    assert rig.drive.stats.extra["bad_frames"] == 4


def test_close_is_idempotent_and_update_after_close_raises(rig: Rig) -> None:
    rig.enable()
    rig.drive.close()
    rig.drive.close()
    rig.drive.stop()
    rig.drive.quick_stop()
    with pytest.raises(HalIOError, match="closed"):
        rig.drive.update(rig.t)
    rig.pair.step(rig.t + DT, DT)
    # close() quick-stopped the drives (at standstill that ends at once) and left them pre-operational.
    assert rig.pair.left.power_state is S.SWITCH_ON_DISABLED
    assert rig.pair.left.nmt_state == rig.pair.right.nmt_state == 0x7F


def test_the_client_works_with_the_real_technosoft_eds(shared_data: Path) -> None:
    eds = str(shared_data / "canopen-eds" / "technosoft-ipos.eds")
    pair, cfg = make_rig(eds=eds, profile="technosoft-ipos")
    with pair, capture_logs() as logs:
        pair.left.rpdo_timeout_s = pair.right.rpdo_timeout_s = 0.3
        with pair.open_client(cfg) as drive:
            r = Rig(cfg, pair, drive)
            r.enable()
            drive.command(2.0, 2.0)
            state = r.run(0.5)
            assert state.fault == ""
            assert state.left.velocity == pytest.approx(2.0, abs=1e-4)
            assert pair.left.velocity_units == PROFILES["technosoft-ipos"].velocity_to_drive(2.0)
            acceleration = pair.left.node.sdo[0x6083]  # canopen types it variable, array or record
            assert isinstance(acceleration, SdoVariable)
            assert acceleration.raw == PROFILES["technosoft-ipos"].acceleration_to_drive(20.0)
    assert sum(e["event"] == "drive_no_rpdo_deadline" for e in logs) == 2
