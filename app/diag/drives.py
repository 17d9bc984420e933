"""`roomnav diag drives`: the two CiA-402 wheel drives, checked with numbers.

The real drive client (``hal.cia402``) opens and configures the drives, enables them and holds
them at zero velocity for ``duration_s``; a second bus handle on the same channel records every
frame, so latencies are wire timestamps, not our loop's. With ``simulate=True`` two emulated drives
(``hal.sim.drive_emulator``, real-time mode) answer on a python-can ``virtual`` channel of their own.

The wheels are never commanded to move on real drives; only the simulated run adds a velocity step.
"""

from __future__ import annotations

import itertools
import os
import statistics
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, replace

import can

from app.config import Config
from app.diag import Check, Verdict, judge
from hal.cia402 import Cia402DriveBase, DriveDiagnostics, open_bus, open_cia402
from hal.cia402_state import decode_statusword, nmt_state_name
from hal.config import DriveConfig
from hal.sim.drive_emulator import DriveEmulatorPair
from hal.types import DrivePowerState, HalOpenError, WheelState

DEVICE = "drives"
CYCLE_S = 0.01  # the diagnostic's own control cycle
ENABLE_TIMEOUT_S = 2.0
ENABLE_LIMIT_MS = 1000.0  # a healthy drive is enabled well within a second
LATENCY_LIMIT_MS = 25.0  # one drive cycle + the 10 ms TPDO inhibit time, with margin
SIM_VELOCITY_STEP = 1.0  # rad/s, simulated drives only
ECHO_WINDOW_S = 0.2  # a command not echoed within this is not paired with a later frame
INJECTIONS = ("overcurrent", "undervoltage", "silent")
_channels = itertools.count()


def run(
    cfg: Config,
    *,
    simulate: bool,
    playback: str | None,
    duration_s: float,
    inject: str | None = None,
) -> list[Check]:
    """Checks for both drives. ``inject`` (simulate only: one of INJECTIONS) faults the left drive
    after enabling, to see the checks fail. An unopenable bus raises HalOpenError."""
    del playback  # camera only
    if inject is not None and (not simulate or inject not in INJECTIONS):
        raise ValueError(f"inject={inject!r}: needs simulate=True and one of {', '.join(INJECTIONS)}")
    drive_cfg = cfg.drive
    if not simulate:
        return _Session(drive_cfg, None, duration_s, None).run()
    channel = f"roomnav-diag-drives-{os.getpid()}-{next(_channels)}"
    drive_cfg = replace(drive_cfg, backend="cia402", interface="virtual", channel=channel)
    with DriveEmulatorPair.from_config(drive_cfg) as emulators:
        emulators.start_realtime()
        return _Session(drive_cfg, emulators, duration_s, inject).run()


# ----------------------------------------------------------------------------- frame analysis


@dataclass(frozen=True, slots=True)
class EchoLatencies:
    """Wire latencies of one drive: RPDO with a new controlword / target -> first TPDO showing it."""

    state_ms: list[float]
    velocity_ms: list[float]
    tpdo_times: list[float]


def echo_latencies(frames: list[can.Message], node_id: int) -> EchoLatencies:
    """Pair each RPDO1 that changes the controlword (target velocity) with the first later TPDO1
    whose decoded power state (velocity actual) differs from before it; times from the frames."""
    rpdo, tpdo = 0x200 + node_id, 0x180 + node_id
    state_ms: list[float] = []
    velocity_ms: list[float] = []
    tpdo_times: list[float] = []
    last_cw: int | None = None
    last_target: int | None = None
    state: DrivePowerState | None = None
    velocity: int | None = None
    pending_cw: tuple[float, DrivePowerState | None] | None = None
    pending_target: tuple[float, int | None] | None = None
    for msg in sorted(frames, key=lambda m: m.timestamp):
        if len(msg.data) < 6 or msg.is_remote_frame or msg.is_error_frame:
            continue
        word = int.from_bytes(msg.data[0:2], "little")
        value = int.from_bytes(msg.data[2:6], "little", signed=True)
        t = msg.timestamp
        if msg.arbitration_id == rpdo:
            if last_cw is not None and word != last_cw:
                pending_cw = (t, state)
            if last_target is not None and value != last_target:
                pending_target = (t, velocity)
            last_cw, last_target = word, value
        elif msg.arbitration_id == tpdo:
            tpdo_times.append(t)
            state, velocity = decode_statusword(word), value
            if pending_cw is not None and t - pending_cw[0] <= ECHO_WINDOW_S and state != pending_cw[1]:
                state_ms.append((t - pending_cw[0]) * 1e3)
                pending_cw = None
            if (
                pending_target is not None
                and t - pending_target[0] <= ECHO_WINDOW_S
                and velocity != pending_target[1]
            ):
                velocity_ms.append((t - pending_target[0]) * 1e3)
                pending_target = None
    return EchoLatencies(state_ms, velocity_ms, tpdo_times)


# ------------------------------------------------------------------------------------ session


class _Session:
    """One diagnostic run: open, enable, hold, measure, close; each step adds its checks."""

    def __init__(
        self, cfg: DriveConfig, emulators: DriveEmulatorPair | None, duration_s: float, inject: str | None
    ) -> None:
        self.cfg = cfg
        self.emulators = emulators
        self.duration_s = max(duration_s, 0.1)
        self.inject = inject
        self.checks: list[Check] = []
        self.frames: list[can.Message] = []
        self.hold: tuple[float, float] | None = None  # wall-clock window of the zero-velocity hold
        self.stepped = False  # the simulated velocity step ran

    def check(self, name: str, verdict: Verdict, value: str = "", limit: str = "", detail: str = "") -> None:
        self.checks.append(Check(DEVICE, name, verdict, value, limit, detail))

    def run(self) -> list[Check]:
        with self._recording():
            self.check(
                "bus",
                Verdict.PASS,
                f"{self.cfg.interface}:{self.cfg.channel}",
                detail="emulated drives" if self.emulators else "",
            )
            t0 = time.monotonic()
            try:
                base = open_cia402(self.cfg)
            except HalOpenError as exc:
                self.check("configure", Verdict.FAIL, "failed", detail=str(exc))
                return self.checks
            self.check(
                "configure",
                Verdict.PASS,
                f"{(time.monotonic() - t0) * 1e3:.0f} ms",
                detail=f"NMT reset, SDO configuration, NMT start; profile {self.cfg.profile}",
            )
            with base:
                self._exercise(base)
        self._analyse()
        return self.checks

    @contextmanager
    def _recording(self) -> Iterator[None]:
        """A second handle on the bus that keeps every frame with its timestamp."""
        sniffer = open_bus(self.cfg)
        reader = can.BufferedReader()
        notifier = can.Notifier(sniffer, [reader], timeout=0.05)
        try:
            yield
        finally:
            notifier.stop(timeout=1.0)
            while (msg := reader.get_message(timeout=0.0)) is not None:
                self.frames.append(msg)
            sniffer.shutdown()

    def _cycle(self, base: Cia402DriveBase, seconds: float, until: str = "") -> tuple[WheelState, float]:
        """Run the control cycle for up to ``seconds`` (less when ``until`` is met); (last state, elapsed)."""
        start = time.monotonic()
        while True:
            now = time.monotonic()
            state = base.update(now)
            if until == "enabled" and (state.enabled or state.fault):
                return state, now - start
            if now - start >= seconds:
                return state, now - start
            time.sleep(CYCLE_S)

    def _exercise(self, base: Cia402DriveBase) -> None:
        self._cycle(base, 0.05)  # first heartbeats and feedback
        base.enable()
        state, elapsed = self._cycle(base, ENABLE_TIMEOUT_S, until="enabled")
        if state.enabled:
            self.check("enable", Verdict.PASS, f"{elapsed * 1e3:.0f} ms", f"<= {ENABLE_LIMIT_MS:.0f} ms")
            if elapsed * 1e3 > ENABLE_LIMIT_MS:
                self.checks[-1] = replace(self.checks[-1], verdict=Verdict.WARN)
        else:
            self.check("enable", Verdict.FAIL, "not enabled", detail=state.fault or "timed out")
        for side, status in (("left", state.left), ("right", state.right)):
            ok = status.power_state is DrivePowerState.OPERATION_ENABLED
            self.check(f"{side} cia402 state", judge(ok), status.power_state.value, "operation_enabled")
        self._inject()
        hold_start = time.time()
        state, _ = self._cycle(base, self.duration_s)
        self.hold = (hold_start, time.time())
        if self.emulators is not None and state.enabled:
            base.command(SIM_VELOCITY_STEP, SIM_VELOCITY_STEP)
            self._cycle(base, 0.15)
            base.stop()
            state, _ = self._cycle(base, 0.15)
            self.stepped = True
        self._final(state, base.diagnostics())
        base.disable()
        self._cycle(base, 0.05)

    def _inject(self) -> None:
        if self.inject is None or self.emulators is None:
            return
        left = self.emulators.left
        if self.inject == "overcurrent":
            left.inject_overcurrent()
        elif self.inject == "undervoltage":
            left.inject_undervoltage()
        else:
            left.inject_comm_loss()

    def _final(self, state: WheelState, diags: tuple[DriveDiagnostics, DriveDiagnostics]) -> None:
        for status, diag in zip((state.left, state.right), diags, strict=True):
            side = diag.side
            ok = diag.nmt_state == nmt_state_name(0x05)
            self.check(f"{side} nmt state", judge(ok), diag.nmt_state, "operational")
            mine = [part for part in state.fault.split("; ") if part.startswith(f"{side} drive")]
            code = f"0x{status.fault_code:04X} {status.fault_text}" if status.fault_code else "none"
            healthy = not mine and status.fault_code == 0
            self.check(f"{side} fault", judge(healthy), code, "none", "; ".join(mine))
            self.check(
                f"{side} voltage",
                judge(status.voltage_enabled),
                "enabled" if status.voltage_enabled else "off",
            )
            age = diag.heartbeat_age_s
            limit_ms = self.cfg.heartbeat_timeout_s * 1e3
            value = "never" if age is None else f"{age * 1e3:.0f} ms"
            self.check(
                f"{side} heartbeat age",
                judge(age is not None and age * 1e3 < limit_ms),
                value,
                f"< {limit_ms:.0f} ms",
            )

    def _analyse(self) -> None:
        event_ms = max(10, round(self.cfg.feedback_timeout_s * 1000 / 5))
        expected_hz = 1000.0 / event_ms
        for side, node in (("left", self.cfg.left_node), ("right", self.cfg.right_node)):
            echo = echo_latencies(self.frames, node)
            if self.hold is not None:
                start, end = self.hold
                rate = sum(start <= t <= end for t in echo.tpdo_times) / max(end - start, 1e-3)
                verdict = judge(rate >= 0.8 * expected_hz, warn=rate > 0)
                self.check(
                    f"{side} feedback rate", verdict, f"{rate:.1f} Hz", f">= {0.8 * expected_hz:.0f} Hz"
                )
            self._latency(f"{side} command latency", echo.state_ms, "controlword -> statusword")
            if self.stepped:
                self._latency(
                    f"{side} velocity latency", echo.velocity_ms, "target velocity -> velocity actual"
                )

    def _latency(self, name: str, samples: list[float], what: str) -> None:
        if not samples:
            self.check(
                name, Verdict.WARN, "no echo", f"<= {LATENCY_LIMIT_MS:.0f} ms", f"{what}: nothing to pair"
            )
            return
        median = statistics.median(samples)
        self.check(
            name,
            judge(median <= LATENCY_LIMIT_MS, warn=True),
            f"{median:.1f} ms",
            f"<= {LATENCY_LIMIT_MS:.0f} ms",
            f"{what}, median of {len(samples)}, max {max(samples):.1f} ms",
        )
