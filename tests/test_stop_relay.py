"""The safety stop relay (app/stop_relay.py) and the cross-process CAN double it is tested on
(hal/unixcan.py): real S300 telegram bytes on a pty, real quick-stop RPDOs on the bus."""

from __future__ import annotations

import contextlib
import os
import select
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import can
import numpy as np
import pytest

from app.stop_relay import StopRelay
from hal.cia402 import RPDO_FRAME
from hal.cia402_state import CW_QUICK_STOP
from hal.sick_s300 import BEAMS, encode_telegram
from hal.sim.s300_emulator import open_pty
from hal.types import HalOpenError
from hal.unixcan import UnixSocketBus, channel_dir

pytestmark = pytest.mark.realtime  # wall-clock timing: CI runs it alone (pyproject.toml)

QUICK_STOP = RPDO_FRAME.pack(CW_QUICK_STOP, 0)
CLEAR = np.full(BEAMS, 5.0)
AHEAD = np.zeros(BEAMS, dtype=bool)
AHEAD[260:281] = True


def _telegram(n: int, *, protective: bool = False, status: int = 0) -> bytes:
    return encode_telegram(CLEAR, protective=AHEAD if protective else None, scan_number=n, status=status)


@pytest.fixture
def channel(tmp_path: Path) -> str:
    return str(tmp_path / "can")


@pytest.fixture
def sniffer(channel: str) -> Iterator[can.BusABC]:
    bus = can.Bus(interface="roomnav_unix", channel=channel)
    yield bus
    bus.shutdown()


class Rig:
    """Scanner pty (we write its telegrams) -> relay -> forwarded pty (we read it back)."""

    def __init__(self, channel: str, silence_s: float = 30.0) -> None:  # silence: its own test
        self.master, slave = open_pty()
        self.relay = StopRelay(
            slave, interface="roomnav_unix", channel=channel, nodes=(1, 2), silence_s=silence_s
        )
        self.forwarded = os.open(self.relay.reader_path, os.O_RDONLY | os.O_NOCTTY | os.O_NONBLOCK)

    def send(self, data: bytes) -> None:
        os.write(self.master, data)

    def read_forwarded(self, n: int, timeout_s: float = 5.0) -> bytes:
        out = b""
        deadline = time.monotonic() + timeout_s
        while len(out) < n and time.monotonic() < deadline:
            ready, _, _ = select.select([self.forwarded], [], [], max(0.0, deadline - time.monotonic()))
            if ready:
                out += os.read(self.forwarded, n - len(out))
        return out

    def close(self) -> None:
        self.relay.close()
        os.close(self.forwarded)
        os.close(self.master)


@pytest.fixture
def rig(channel: str) -> Iterator[Rig]:
    r = Rig(channel)
    yield r
    r.close()


def _frames(bus: can.BusABC, timeout_s: float, max_s: float = 2.0) -> list[can.Message]:
    """Every frame until the bus has been quiet for ``timeout_s`` (at most ``max_s``: emulated
    drives never fall quiet)."""
    out = []
    end = time.monotonic() + max_s
    while time.monotonic() < end and (msg := bus.recv(timeout_s)) is not None:
        out.append(msg)
    return out


def _stops(frames: list[can.Message]) -> list[int]:
    return [m.arbitration_id for m in frames if bytes(m.data) == QUICK_STOP]


# ------------------------------------------------------------------------------ the bus double


def test_frames_cross_processes_in_order_and_stamped_at_send(channel: str, sniffer: can.BusABC) -> None:
    code = (
        "import can, sys\n"
        f"b = can.Bus(interface='roomnav_unix', channel={channel!r})\n"
        "print('ready', flush=True); sys.stdin.readline()\n"
        "for i in range(200):\n"
        "    b.send(can.Message(arbitration_id=0x181, data=i.to_bytes(2, 'little'), is_extended_id=False))\n"
        "b.shutdown()\n"
    )
    child = subprocess.Popen(
        [sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
    )
    assert child.stdout is not None and child.stdin is not None
    assert child.stdout.readline().strip() == "ready"
    before = time.time()
    child.stdin.write("go\n")
    child.stdin.flush()
    got = _frames(sniffer, 2.0)
    child.wait(timeout=10)
    assert [int.from_bytes(m.data, "little") for m in got] == list(range(200))  # none lost (200 > a
    # datagram queue's 10), in order
    assert all(m.arbitration_id == 0x181 and not m.is_extended_id for m in got)
    assert before <= got[0].timestamp <= got[-1].timestamp <= time.time()


def test_own_frames_only_when_asked_and_a_sender_only_bus_leaves_no_name(channel: str) -> None:
    a = can.Bus(interface="roomnav_unix", channel=channel)
    me = can.Bus(interface="roomnav_unix", channel=channel, receive_own_messages=True)
    tx = can.Bus(interface="roomnav_unix", channel=channel, receive=False)
    try:
        assert len(list(channel_dir(channel).glob("*.sock"))) == 2
        me.send(can.Message(arbitration_id=0x7, data=b"x", is_extended_id=False))
        assert me.recv(1.0) is not None and a.recv(1.0) is not None
        a.send(can.Message(arbitration_id=0x8, data=b"", is_extended_id=False))
        assert a.recv(0.05) is None  # not its own
        tx.send(can.Message(arbitration_id=0x9, data=b"y", is_extended_id=False))
        assert a.recv(1.0) is not None
        with pytest.raises(can.CanOperationError, match="send only"):
            tx.recv(0.0)
    finally:
        for bus in (a, me, tx):
            bus.shutdown()
    assert not list(channel_dir(channel).glob("*.sock"))


def test_a_killed_peers_name_is_removed_and_sending_goes_on(channel: str) -> None:
    stale = channel_dir(channel)
    stale.mkdir(parents=True)
    (stale / "999999-0.sock").touch()  # what a SIGKILLed bus leaves: a name nobody listens on
    a = can.Bus(interface="roomnav_unix", channel=channel)
    b = can.Bus(interface="roomnav_unix", channel=channel)
    try:
        a.send(can.Message(arbitration_id=0x1, data=b"", is_extended_id=False))
        assert b.recv(1.0) is not None
        assert not (stale / "999999-0.sock").exists()
    finally:
        a.shutdown()
        b.shutdown()


def test_more_than_eight_bytes_is_refused(channel: str) -> None:
    bus = UnixSocketBus(channel)
    try:
        msg = can.Message(arbitration_id=0x1, data=bytes(8), is_extended_id=False)
        msg.data = bytearray(9)
        with pytest.raises(can.CanOperationError, match="at most 8"):
            bus.send(msg)
    finally:
        bus.shutdown()


# ---------------------------------------------------------------------------------- the relay


def test_clear_telegrams_pass_through_unchanged_and_stop_nothing(rig: Rig, sniffer: can.BusABC) -> None:
    data = b"".join(_telegram(n) for n in range(1, 6))
    for n in range(5):
        rig.send(data[n * len(data) // 5 : (n + 1) * len(data) // 5])
    assert rig.read_forwarded(len(data)) == data
    assert _stops(_frames(sniffer, 0.03)) == []


def test_a_protective_intrusion_sends_one_quick_stop_to_each_drive(rig: Rig, sniffer: can.BusABC) -> None:
    rig.send(_telegram(1))
    sent = time.time()
    for n in (2, 3, 4):  # held in the field: one stop, not one per telegram
        rig.send(_telegram(n, protective=True))
    frames = _frames(sniffer, 0.3)
    assert _stops(frames) == [0x201, 0x202]
    assert frames[0].timestamp >= sent
    assert rig.read_forwarded(4 * len(_telegram(1)))[-len(_telegram(4, protective=True)) :] == _telegram(
        4, protective=True
    )
    rig.send(_telegram(5))  # clear again: armed
    rig.send(_telegram(6, protective=True))
    assert _stops(_frames(sniffer, 0.3)) == [0x201, 0x202]
    assert rig.relay.stops == 2 or _wait_for(lambda: rig.relay.stops == 2)
    assert [m["reason"] for m in rig.relay.recent] == ["protective field", "protective field"]


def _wait_for(predicate: object, timeout_s: float = 5.0) -> bool:
    """For the relay's report lines, read by a thread of this process."""
    assert callable(predicate)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        select.select([], [], [], 0.005)
    return bool(predicate())


def test_a_scanner_status_error_stops(rig: Rig, sniffer: can.BusABC) -> None:
    rig.send(_telegram(1))
    rig.send(_telegram(2, status=0x0004))
    assert _stops(_frames(sniffer, 0.3)) == [0x201, 0x202]
    assert _wait_for(lambda: rig.relay.stops == 1)
    assert rig.relay.recent[-1]["reason"] == "scanner status 0x0004"


def test_scanner_silence_stops_once(channel: str, sniffer: can.BusABC) -> None:
    rig = Rig(channel, silence_s=0.08)
    try:
        _frames(sniffer, 0.3)  # silent since the start ("no scan yet"): one stop
        assert _wait_for(lambda: rig.relay.stops == 1)
        rig.send(_telegram(1))
        last = time.time()
        frames = _frames(sniffer, 0.5)  # then nothing for 0.5 s: silent after 80 ms, one stop
        assert _stops(frames) == [0x201, 0x202]
        assert frames[0].timestamp - last >= 0.08
        assert _wait_for(lambda: rig.relay.stops == 2)
        assert [m["reason"] for m in rig.relay.recent] == ["scanner silent", "scanner silent"]
    finally:
        rig.close()


def test_garbage_on_the_line_is_forwarded_and_does_not_stop_or_kill_it(rig: Rig, sniffer: can.BusABC) -> None:
    junk = bytes(np.random.default_rng(3).integers(0, 256, 3000, dtype=np.uint8))
    good = _telegram(1)
    rig.send(junk + good)
    assert rig.read_forwarded(len(junk) + len(good)) == junk + good
    rig.send(_telegram(2, protective=True))
    assert _stops(_frames(sniffer, 0.3)) == [0x201, 0x202]
    assert rig.relay.alive()


def test_a_missing_scanner_port_is_a_clear_error(channel: str, tmp_path: Path) -> None:
    with pytest.raises(HalOpenError, match=r"stop relay did not start: scanner port .*no-such-tty"):
        StopRelay(str(tmp_path / "no-such-tty"), interface="roomnav_unix", channel=channel, nodes=(1, 2))


def test_the_reader_sees_the_pty_close_when_the_relay_dies(channel: str) -> None:
    master, slave = open_pty()
    relay = StopRelay(slave, interface="roomnav_unix", channel=channel, nodes=(1,))
    fd = os.open(relay.reader_path, os.O_RDONLY | os.O_NOCTTY | os.O_NONBLOCK)
    try:
        relay._proc.kill()
        relay._proc.wait(timeout=5)
        ready, _, _ = select.select([fd], [], [], 5.0)
        assert ready
        with pytest.raises(OSError):  # EIO: the S300Reader fails and the interlock stops
            if not os.read(fd, 100):
                raise OSError("end of file")
    finally:
        relay.close()
        os.close(fd)
        os.close(master)


# ------------------------------------------------------------------ in the service's hardware


class _Scanner:
    """An S300 on a pty: a clear telegram every 40 ms, protective while ``intrusion`` is set."""

    def __init__(self) -> None:
        import threading

        self.master, self.port = open_pty()
        self.intrusion = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="test-s300", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        n = 0
        while not self._stop.wait(0.04):
            n += 1
            with contextlib.suppress(BlockingIOError):  # nobody reading yet: a wire loses it too
                os.write(self.master, _telegram(n, protective=self.intrusion.is_set()))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        os.close(self.master)


def _until(predicate: object, timeout_s: float, step: object = None) -> bool:
    assert callable(predicate)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if callable(step):
            step()
        if predicate():
            return True
        select.select([], [], [], 0.01)
    return bool(predicate())


def test_the_service_hardware_stops_through_the_relay_and_resumes(
    tmp_path: Path, shared_data: Path, sniffer: can.BusABC, channel: str
) -> None:
    """open_hardware with safety.stop_relay: the real CiA-402 client and emulated drives on the
    cross-process bus, the real S300 reader behind the relay, the real D435 recording as camera."""
    import shutil

    from app.config import config_from_dict
    from app.service import open_hardware
    from hal.sim.drive_emulator import DriveEmulatorPair
    from hal.types import DrivePowerState

    bag = tmp_path / "d435.bag"
    shutil.copyfile(shared_data / "realsense" / "single_depth_color_640x480.bag", bag)
    scanner = _Scanner()
    cfg = config_from_dict({
        "camera": {"backend": "playback", "playback_file": str(bag)},
        "lidar": {"backend": "s300", "port": scanner.port},
        "drive": {"backend": "cia402", "interface": "roomnav_unix", "channel": channel},
        "safety": {"stop_relay": True, "hold_s": 0.2},
    })
    emulators = DriveEmulatorPair.from_config(cfg.drive, interface="roomnav_unix")
    emulators.start_realtime(period_s=0.001)
    hw = None
    try:
        hw = open_hardware(cfg)
        assert hw.relay is not None and hw.relay.alive()
        interlock = hw.interlock

        def drive() -> None:
            interlock.command(2.0, 2.0)
            interlock.update(time.monotonic())

        def moving() -> bool:
            return abs(emulators.left.velocity_rad_s) > 0.5

        assert _until(moving, 10.0, drive), interlock.status()
        scanner.intrusion.set()
        assert _until(lambda: emulators.left.power_state is not DrivePowerState.OPERATION_ENABLED, 2.0)
        frames = _frames(sniffer, 0.2, max_s=0.5)
        assert 0x201 in _stops(frames) and 0x202 in _stops(frames)
        assert _until(lambda: interlock.status().reason == "protective field", 2.0, drive)
        assert interlock.update(time.monotonic()).fault == ""  # stopped by the relay, not "faulted"
        assert hw.relay.recent and hw.relay.recent[0]["reason"] == "protective field"
        scanner.intrusion.clear()
        assert _until(moving, 10.0, drive), interlock.status()  # released after hold_s, re-enabled
    finally:
        if hw is not None:
            hw.close()
        emulators.close()
        scanner.close()
    assert hw is not None and not hw.relay.alive()
