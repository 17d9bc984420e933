"""The CiA-402 drive emulator on its own: NMT, SDO, heartbeat, PDOs, the device-side state machine,
RPDO time-out supervision, injected faults, lock-step determinism and the real-time thread.

Frames are sent and read with a raw python-can bus on the same virtual channel; time is stepped
by the test (lock-step), except in the one real-time test, which waits on an Event."""

from __future__ import annotations

import threading
import uuid
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import can
import canopen
import pytest
from canopen.sdo import SdoVariable

from hal.cia402 import PROFILES, Cia402DriveBase
from hal.config import DriveConfig
from hal.sim.drive_emulator import DriveEmulatorBus, DriveEmulatorPair, LinkImpairment
from hal.types import DrivePowerState, HalOpenError

S = DrivePowerState
DT = 0.01


def _channel() -> str:
    return f"emu-{uuid.uuid4().hex}"


@pytest.fixture
def host() -> Iterator[tuple[DriveEmulatorBus, can.BusABC]]:
    """One emulated drive (node 1, built-in dictionary) and a raw bus on its channel."""
    channel = _channel()
    with DriveEmulatorBus(channel) as emulators, can.Bus(interface="virtual", channel=channel) as raw:
        emulators.add_drive(1)
        frames(raw)  # its power-on boot-up
        yield emulators, raw


def sdo_var(node: canopen.LocalNode, index: int) -> SdoVariable:
    """The emulated drive's own ``sdo[index]``, known to be a variable (canopen types it as
    variable, array or record)."""
    var = node.sdo[index]
    assert isinstance(var, SdoVariable), hex(index)
    return var


def frames(raw: can.BusABC) -> list[can.Message]:
    out = []
    while (msg := raw.recv(timeout=0.0)) is not None:
        out.append(msg)
    return out


def send(raw: can.BusABC, cob_id: int, data: bytes) -> None:
    raw.send(can.Message(arbitration_id=cob_id, data=data, is_extended_id=False))


def run(emulators: DriveEmulatorBus, t0: float, seconds: float) -> float:
    t = t0
    for _ in range(round(seconds / DT)):
        t += DT
        emulators.step(t, DT)
    return t


def test_boot_up_on_power_on_and_on_reset_communication(host: tuple[DriveEmulatorBus, can.BusABC]) -> None:
    emulators, raw = host
    drive = emulators.drives[1]
    assert drive.nmt_state == 0x7F  # booted into pre-operational
    send(raw, 0x000, bytes([0x82, 1]))
    emulators.step(0.0)
    assert [(m.arbitration_id, bytes(m.data)) for m in frames(raw)] == [(0x701, b"\x00")]
    send(raw, 0x000, bytes([0x82, 7]))  # another node's reset: not ours
    emulators.step(0.01)
    assert frames(raw) == []


def test_heartbeat_at_the_configured_period_in_simulated_time(
    host: tuple[DriveEmulatorBus, can.BusABC],
) -> None:
    emulators, raw = host
    sdo_var(emulators.drives[1].node, 0x1017).raw = 100  # local write, as an SDO download would do
    run(emulators, 0.0, 1.0)
    beats = [m for m in frames(raw) if m.arbitration_id == 0x701]
    assert len(beats) == 10
    assert {bytes(m.data) for m in beats} == {b"\x7f"}


def test_sdo_server_on_the_real_technosoft_dictionary(shared_data: Path) -> None:
    channel = _channel()
    eds = str(shared_data / "canopen-eds" / "technosoft-ipos.eds")
    with DriveEmulatorBus(channel) as emulators, can.Bus(interface="virtual", channel=channel) as raw:
        emulators.add_drive(5, od=eds, profile="technosoft-ipos")
        network = canopen.Network(raw)
        node = network.add_node(5, canopen.import_od(eds, 5))
        notifier = can.Notifier(raw, network.listeners, timeout=0.05)
        try:
            with emulators.serving():
                node.sdo[0x6060].raw = 3
                assert node.sdo[0x6061].raw == 3
                with pytest.raises(canopen.SdoAbortedError):
                    node.sdo[0x6060].raw = 1  # profile position: not emulated, refused like a drive would
                assert node.sdo[0x6041].raw & 0x4F == 0x40  # switch on disabled
                assert node.sdo[0x1400][1].raw == 0x205  # $NODEID + 0x200 resolved
                node.sdo[0x6083].raw = 1000
                assert sdo_var(emulators.drives[5].node, 0x6083).raw == 1000
        finally:
            notifier.stop(timeout=1.0)


def _operational(emulators: DriveEmulatorBus, raw: can.BusABC) -> None:
    send(raw, 0x000, bytes([0x01, 0]))  # start all: the built-in RPDO1 maps the controlword alone
    emulators.step(0.0)
    frames(raw)


@pytest.mark.parametrize(
    ("words", "state"),
    [
        ([0x06], S.READY_TO_SWITCH_ON),
        ([0x06, 0x07], S.SWITCHED_ON),
        ([0x06, 0x0F, 0x0F], S.SWITCHED_ON),  # 0x0F in ready: switch on first; no mode set yet
        ([0x06, 0x07, 0x00], S.SWITCH_ON_DISABLED),
        ([0x06, 0x07, 0x02], S.SWITCH_ON_DISABLED),
        ([0x0F], S.SWITCH_ON_DISABLED),  # no transition from switch on disabled with 0x0F
        ([0x07], S.SWITCH_ON_DISABLED),
    ],
)
def test_device_side_state_machine(
    host: tuple[DriveEmulatorBus, can.BusABC], words: list[int], state: S
) -> None:
    emulators, raw = host
    _operational(emulators, raw)
    t = 0.0
    for word in words:
        send(raw, 0x201, word.to_bytes(2, "little"))
        t += DT
        emulators.step(t, DT)
    assert emulators.drives[1].power_state is state


def test_short_rpdo_is_dropped_with_a_pdo_length_emcy(host: tuple[DriveEmulatorBus, can.BusABC]) -> None:
    emulators, raw = host
    _operational(emulators, raw)
    send(raw, 0x201, b"\x06")
    emulators.step(0.01, DT)
    emcy = [bytes(m.data) for m in frames(raw) if m.arbitration_id == 0x81]
    assert emcy == [b"\x10\x82\x11\x00\x00\x00\x00\x00"]  # 0x8210, error register generic + comm
    assert emulators.drives[1].bad_frames == 1
    assert emulators.drives[1].power_state is S.SWITCH_ON_DISABLED


def test_under_voltage_when_disabled_clears_bit_4_without_a_fault(
    host: tuple[DriveEmulatorBus, can.BusABC],
) -> None:
    emulators, raw = host
    drive = emulators.drives[1]
    drive.inject_undervoltage()
    emulators.step(0.01, DT)
    assert drive.power_state is S.SWITCH_ON_DISABLED
    assert not drive.statusword & 0x10
    assert [bytes(m.data)[:2] for m in frames(raw) if m.arbitration_id == 0x81] == [b"\x20\x32"]
    drive.restore_voltage()
    assert drive.statusword & 0x10


def test_communication_loss_silences_everything(host: tuple[DriveEmulatorBus, can.BusABC]) -> None:
    emulators, raw = host
    drive = emulators.drives[1]
    sdo_var(drive.node, 0x1017).raw = 50
    drive.inject_comm_loss()
    t = run(emulators, 0.0, 0.5)
    drive.inject_overcurrent()  # its EMCY is lost too
    send(raw, 0x000, bytes([0x82, 1]))  # and it hears nothing
    t = run(emulators, t, 0.2)
    assert frames(raw) == []
    drive.restore_comm()
    run(emulators, t, 0.2)
    assert any(m.arbitration_id == 0x701 for m in frames(raw))


# ------------------------------------------------------------------ with the real drive client


def _pair(**cfg_overrides: Any) -> tuple[DriveEmulatorPair, DriveConfig]:
    cfg = replace(DriveConfig(interface="virtual", channel=_channel()), **cfg_overrides)
    return DriveEmulatorPair.from_config(cfg), cfg


def _moving(pair: DriveEmulatorPair, cfg: DriveConfig, speed: float = 5.0) -> tuple[Cia402DriveBase, float]:
    """Open the client, enable, reach ``speed``; (client, simulated time)."""
    drive = pair.open_client(cfg)
    t = 0.0
    drive.enable()
    drive.command(speed, speed)
    for _ in range(100):
        drive.update(t)
        t += DT
        pair.step(t, DT)
    assert pair.wheel_speeds() == pytest.approx((speed, speed), abs=1e-3)
    return drive, t


def test_wheels_stop_when_rpdos_stop_the_process_hang_case() -> None:
    pair, cfg = _pair()
    with pair:
        drive, t = _moving(pair, cfg)
        try:
            hung_at = t
            stopped_at = None
            for _ in range(200):  # the client stops calling update(); the drives keep running
                t += DT
                pair.step(t, DT)
                if stopped_at is None and pair.wheel_speeds() == (0.0, 0.0):
                    stopped_at = t
            assert stopped_at is not None
            deadline = cfg.heartbeat_timeout_s  # written to 0x1400 sub 5 by the client
            braking = 5.0 / (2 * cfg.profile_acceleration)  # quick-stop ramp
            assert stopped_at - hung_at <= deadline + braking + 2 * DT
            assert pair.left.power_state is S.SWITCH_ON_DISABLED
            state = drive.update(t)  # the process wakes up: the client says what happened
            assert "left drive (node 1): dropped out of operation enabled on its own" in state.fault
            assert "0x8250 RPDO timeout" in state.fault
            assert state.left.fault_code == 0x8250
        finally:
            drive.close()


def test_rpdo_timeout_reaction_fault() -> None:
    pair, cfg = _pair()
    with pair:
        pair.left.rpdo_timeout_reaction = "fault"
        drive, t = _moving(pair, cfg)
        try:
            for _ in range(60):
                t += DT
                pair.step(t, DT)
            assert pair.left.power_state is S.FAULT
            assert pair.left.error_code == 0x8250
            assert pair.right.power_state is S.SWITCH_ON_DISABLED  # quick stop, the default
        finally:
            drive.close()


def test_rpdo_timeout_without_0x1400_sub5_uses_the_emulator_setting(shared_data: Path) -> None:
    eds = str(shared_data / "canopen-eds" / "technosoft-ipos.eds")
    pair, cfg = _pair(eds=eds, profile="technosoft-ipos")
    with pair:
        pair.left.rpdo_timeout_s = pair.right.rpdo_timeout_s = 0.2
        drive, t = _moving(pair, cfg, speed=2.0)
        try:
            hung_at = t
            while pair.wheel_speeds() != (0.0, 0.0):
                t += DT
                pair.step(t, DT)
                assert t - hung_at < 1.0
            assert t - hung_at <= 0.2 + 2.0 / 40.0 + 2 * DT
        finally:
            drive.close()


def test_a_persistent_fault_refuses_resets_until_its_cause_is_gone() -> None:
    pair, cfg = _pair()
    with pair:
        drive, t = _moving(pair, cfg)
        try:
            pair.left.inject_overcurrent(persistent=True)
            for k in range(50):
                if k == 5:  # the client has seen the fault: reset; it keeps sending the edge while in fault
                    assert "0x2310 over-current" in drive.state().fault
                    drive.fault_reset()
                drive.update(t)
                t += DT
                pair.step(t, DT)
            assert pair.left.power_state is S.FAULT and pair.wheel_speeds() == (0.0, 0.0)
            assert "0x2310 over-current" in drive.state().fault
            pair.left.clear_fault_cause()
            for _ in range(5):
                drive.update(t)
                t += DT
                pair.step(t, DT)
            assert pair.left.power_state is S.SWITCH_ON_DISABLED  # the next reset edge took
            assert drive.update(t).fault == ""
        finally:
            drive.close()


def _lossy_run(seed: int) -> tuple[list[int], tuple[int, int]]:
    """Heartbeats at 10 ms through a link losing half the frames: which ones came, and the counts."""
    channel = _channel()
    with DriveEmulatorBus(channel) as emulators, can.Bus(interface="virtual", channel=channel) as raw:
        sdo_var(emulators.add_drive(1).node, 0x1017).raw = 10
        frames(raw)
        emulators.impair(LinkImpairment(drop_rate=0.5), seed=seed)
        came = []
        for k in range(1, 201):
            emulators.step(k * DT, DT)
            came += [k for m in frames(raw) if m.arbitration_id == 0x701]
        return came, emulators.link_counts


def test_a_lossy_link_drops_frames_both_ways_seeded() -> None:
    came, (dropped, delayed) = _lossy_run(seed=3)
    assert 70 <= len(came) <= 130 and dropped == 200 - len(came) and delayed == 0
    assert _lossy_run(seed=3)[0] == came  # the same seed loses the same frames
    assert _lossy_run(seed=4)[0] != came
    # and on the way in: RPDOs lost at the drive (here all of them) trip its RPDO deadline
    pair, cfg = _pair()
    with pair:
        drive, t = _moving(pair, cfg)
        try:
            pair.impair(LinkImpairment(drop_rate=1.0))
            for _ in range(60):
                drive.update(t)
                t += DT
                pair.step(t, DT)
            assert pair.left.power_state is S.SWITCH_ON_DISABLED and pair.wheel_speeds() == (0.0, 0.0)
        finally:
            drive.close()


def test_a_late_link_delays_frames_in_order_and_recovers(host: tuple[DriveEmulatorBus, can.BusABC]) -> None:
    emulators, raw = host
    drive = emulators.drives[1]
    sdo_var(drive.node, 0x1017).raw = 10
    emulators.impair(LinkImpairment(delay_s=0.05, jitter_s=0.03), seed=1)
    seen: list[tuple[int, float]] = []
    t = 0.0
    for _ in range(100):
        t += DT
        emulators.step(t, DT)
        seen += [(bytes(m.data)[0], t) for m in frames(raw) if m.arbitration_id == 0x701]
    first = seen[0][1]
    assert 0.05 <= first <= 0.09 + DT  # nothing before the delay
    assert len(seen) >= 85  # late, not lost
    # incoming: an NMT stop reaches the drive only after the delay
    send(raw, 0x000, bytes([0x02, 1]))
    emulators.step(t + DT, DT)
    assert drive.nmt_state != 0x04
    t = run(emulators, t + DT, 0.1)
    assert drive.nmt_state == 0x04
    emulators.impair(None)
    frames(raw)
    run(emulators, t, 0.1)
    assert len([m for m in frames(raw) if m.arbitration_id == 0x701]) >= 9  # on time again


def _trace(channel_cfg: DriveConfig) -> list[tuple[float, float]]:
    pair = DriveEmulatorPair.from_config(channel_cfg)
    with pair, pair.open_client(channel_cfg) as drive:
        t, out = 0.0, []
        drive.enable()
        for k in range(120):
            drive.command(3.0 if k < 60 else -1.0, 1.0)
            drive.update(t)
            t += DT
            pair.step(t, DT)
            out.append(pair.wheel_speeds())
        return out


def test_lock_step_runs_are_identical() -> None:
    first = _trace(DriveConfig(interface="virtual", channel=_channel()))
    second = _trace(DriveConfig(interface="virtual", channel=_channel()))
    assert first == second
    assert first[-1] == pytest.approx((-1.0, 1.0), abs=1e-3)


def test_wheel_positions_follow_the_mounting() -> None:
    pair, cfg = _pair()
    with pair:
        drive, _ = _moving(pair, cfg, speed=2.0)
        drive.close()
        left, right = pair.wheel_positions()
        assert left > 0 and right > 0  # both wheels drove forward
        assert pair.right.position_rad < 0  # the mirrored drive turned backward in its own frame
        assert pair.left.position_units == PROFILES["generic"].position_to_drive(pair.left.position_rad)


def test_emulator_rejects_a_corrupt_eds(tmp_path: Path) -> None:
    bad = tmp_path / "bad.eds"
    bad.write_text("[6040\nParameterName=Controlword\n")
    with DriveEmulatorBus(_channel()) as emulators, pytest.raises(HalOpenError, match=r"bad\.eds"):
        emulators.add_drive(1, od=str(bad))


@pytest.mark.realtime
def test_step_while_the_real_time_thread_runs_is_refused(host: tuple[DriveEmulatorBus, can.BusABC]) -> None:
    emulators, _ = host
    emulators.start_realtime()
    try:
        with pytest.raises(RuntimeError, match="thread"):
            emulators.step(1.0)
    finally:
        emulators.stop()


@pytest.mark.realtime
def test_real_time_mode_sends_heartbeats_on_its_own(host: tuple[DriveEmulatorBus, can.BusABC]) -> None:
    emulators, raw = host
    sdo_var(emulators.drives[1].node, 0x1017).raw = 10
    beat = threading.Event()

    def on_frame(msg: can.Message) -> None:
        if msg.arbitration_id == 0x701:
            beat.set()

    notifier = can.Notifier(raw, [on_frame], timeout=0.05)
    emulators.start_realtime(period_s=0.002)
    try:
        assert beat.wait(timeout=2.0)
    finally:
        emulators.stop()
        notifier.stop(timeout=1.0)
