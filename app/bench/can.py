"""CAN benchmarks: the drive client against two emulated CiA-402 drives on a python-can virtual bus.

What is timed, exactly:

* ``can velocity round trip``: wire time from the RPDO1 frame that carries a new target velocity
  (0 -> 0.5 rad/s, from standstill) to the first TPDO1 frame whose velocity actual is no longer 0,
  i.e. the emulated drive's ramp has started. Both instants are the frames' bus timestamps, read
  by a third handle on the channel. It contains: the client's send, the virtual bus, the emulator
  thread's wake-up, its next 1 ms control step and its TPDO. Each sample starts from standstill,
  15 ms after a TPDO (longer than the 10 ms TPDO inhibit time, and 35 ms before the next
  event-timer TPDO), so the inhibit time never holds the measured TPDO back; in service a
  feedback frame sent just before a command can delay its echo by up to that 10 ms.
* ``drive client update()``: one ``Cia402DriveBase.update`` call (read feedback, state machine,
  two RPDO frames sent), with the drives enabled and idle.

The emulator runs in real-time mode (thread, 1 ms step), the client with python-can's Notifier,
as on the robot. Numbers are for this machine's virtual bus; a real 500 kbit/s bus adds about
0.25 ms per frame of wire time.
"""

from __future__ import annotations

import os
import time

import can

from app.bench import BenchRow, row_ms, time_calls
from hal.cia402 import Cia402DriveBase, open_bus
from hal.config import DriveConfig
from hal.sim.drive_emulator import DriveEmulatorPair

STEP_RAD_S = 0.5
SETTLE_S = 0.015  # > TPDO inhibit time, so the measured TPDO is never held back


def _enable(base: Cia402DriveBase, timeout_s: float = 2.0) -> None:
    base.enable()
    deadline = time.monotonic() + timeout_s
    while not base.update(time.monotonic()).enabled:
        if time.monotonic() > deadline:
            raise RuntimeError(f"emulated drives not enabled: {base.state().fault or 'timed out'}")
        time.sleep(0.005)


def _wait_tpdo(reader: can.BufferedReader, cob_id: int, moving: bool, timeout_s: float = 1.0) -> can.Message:
    """The next TPDO from ``cob_id`` whose velocity is non-zero (``moving``) or zero."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        msg = reader.get_message(timeout=0.05)
        if msg is None or msg.arbitration_id != cob_id or len(msg.data) < 6:
            continue
        velocity = int.from_bytes(msg.data[2:6], "little", signed=True)
        if (velocity != 0) == moving:
            return msg
    raise RuntimeError(f"no TPDO 0x{cob_id:03X} with {'moving' if moving else 'zero'} velocity")


def _flush(reader: can.BufferedReader) -> None:
    while reader.get_message(timeout=0.0) is not None:
        pass


def _wait_rpdo(reader: can.BufferedReader, cob_id: int, timeout_s: float = 0.5) -> can.Message:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        msg = reader.get_message(timeout=0.05)
        if msg is not None and msg.arbitration_id == cob_id and int.from_bytes(msg.data[2:6], "little") != 0:
            return msg
    raise RuntimeError(f"RPDO 0x{cob_id:03X} with a target velocity not seen")


def _round_trips(
    base: Cia402DriveBase, reader: can.BufferedReader, cfg: DriveConfig, samples: int
) -> list[float]:
    rpdo, tpdo = 0x200 + cfg.left_node, 0x180 + cfg.left_node
    out: list[float] = []
    for _ in range(samples):
        _flush(reader)
        _wait_tpdo(reader, tpdo, moving=False)  # a fresh event-timer TPDO: the next is 50 ms away
        time.sleep(SETTLE_S)
        _flush(reader)
        base.command(STEP_RAD_S, STEP_RAD_S)
        base.update(time.monotonic())  # the one RPDO with the new target
        sent = _wait_rpdo(reader, rpdo)
        echo = _wait_tpdo(reader, tpdo, moving=True)
        out.append(echo.timestamp - sent.timestamp)
        base.command(0.0, 0.0)
        stop_by = time.monotonic() + 0.5
        while abs(base.update(time.monotonic()).left.velocity) > 0.0 and time.monotonic() < stop_by:
            time.sleep(0.002)
    return out


def rows(quick: bool) -> list[BenchRow]:
    samples = 20 if quick else 200
    cfg = DriveConfig(interface="virtual", channel=f"roomnav-bench-can-{os.getpid()}")
    with DriveEmulatorPair.from_config(cfg) as emulators:
        emulators.start_realtime(period_s=0.001)
        sniffer = open_bus(cfg)
        reader = can.BufferedReader()
        notifier = can.Notifier(sniffer, [reader], timeout=0.05)
        try:
            with emulators.open_client(cfg, poll=False) as base:
                _enable(base)
                trips = _round_trips(base, reader, cfg, samples)
                updates = time_calls(lambda: base.update(time.monotonic()), repeats=samples * 10)
        finally:
            notifier.stop(timeout=1.0)
            sniffer.shutdown()
    return [
        row_ms(
            "can velocity round trip",
            trips,
            f"RPDO new target -> first TPDO with ramp started, virtual bus, emulator 1 ms step, n={samples}",
        ),
        row_ms("drive client update()", updates, "feedback in, state machine, 2 RPDOs out"),
    ]


def main(cfg: object, quick: bool = False) -> str:
    """`roomnav bench can` when the CLI offers it; ``roomnav bench hal`` includes these rows."""
    from app.bench import render

    return render("roomnav bench can", rows(quick))
