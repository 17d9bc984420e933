"""`roomnav bench safety`: protective intrusion in a telegram -> stop frame on the CAN bus.

The real drivers, as on the robot, threads and all:

* the scanner side: S300 telegram bytes written into a pty (``hal.sim.s300_emulator.open_pty``),
  read by the real threaded ``S300Reader``;
* the drive side: the real CiA-402 client (python-can Notifier) on a ``virtual`` channel against
  two emulated drives stepping every 1 ms on their own thread;
* ``SafetyInterlock`` on its own thread between them, and a control loop thread commanding
  0.2 m/s every ``cycle_s`` through the interlock;
* load (``load=True``): one process per core spinning numpy matmuls, plus in this process a
  "perception" thread doing what the control loop does per frame: ORB describe + match (OpenCV
  releases the GIL), a 256x256 matmul (BLAS releases it) and ~2 ms of pure Python (holds it).

Per event, with the robot moving (the last RPDO of both drives carries a non-zero velocity), one
telegram with a protective-field intrusion is written: all but its last 16 bytes, 1 ms later the
rest. Latency = bus timestamp of the first RPDO1 after that with target velocity 0 or controlword
quick stop (0x02), read by a second bus handle, minus ``time.time()`` just before the last byte
is written (after it, a stop relay at a higher priority may already have answered). Both
clocks are ``time.time()`` (python-can's virtual bus stamps frames at send).
Then clear telegrams every 40 ms until the interlock releases (``hold_s``) and the wheels turn
again. The pty carries bytes at once: the 22 ms a telegram takes on the 500 kBd wire come before
the last byte on the robot, and are not part of this number.
"""

from __future__ import annotations

import itertools
import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, replace
from typing import Any

import can
import numpy as np
import numpy.typing as npt

from app.bench import render, row_ms
from app.config import Config, SafetyConfig
from app.safety import SafetyInterlock, SafetyState
from hal.cia402 import open_cia402
from hal.cia402_state import CW_QUICK_STOP
from hal.config import DriveConfig
from hal.diffdrive import DiffDrive
from hal.sick_s300 import SCAN_PERIOD_S, S300Reader
from hal.sim.drive_emulator import DriveEmulatorPair
from hal.sim.s300_emulator import open_pty
from hal.types import Twist

SPEED_M_S = 0.2
STOP_WINDOW_S = 0.25  # a stop frame later than this after the telegram counts as missed
TAIL_BYTES = 16
SETTLE_S = 0.02
_channels = itertools.count()

_HOG = """
import numpy as np, sys
a = np.random.default_rng(0).random((192, 192))
while True:
    a = np.tanh(a @ a)
"""


@dataclass(frozen=True, slots=True)
class LatencyResult:
    latencies_ms: list[float]
    missed: int
    events: int
    load: str

    @property
    def p50(self) -> float:
        return float(np.percentile(self.latencies_ms, 50)) if self.latencies_ms else float("nan")

    @property
    def p99(self) -> float:
        return float(np.percentile(self.latencies_ms, 99)) if self.latencies_ms else float("nan")


class _Frames(can.Listener):
    """Every RPDO1 with its bus timestamp, and whether each drive's last one commanded motion."""

    def __init__(self, nodes: tuple[int, int]) -> None:
        self._cob = {0x200 + n for n in nodes}
        self.lock = threading.Lock()
        self.rpdos: list[tuple[float, int, int, int]] = []  # (timestamp, cob, controlword, velocity)
        self.moving: dict[int, bool] = dict.fromkeys(self._cob, False)

    def on_message_received(self, msg: can.Message) -> None:
        if msg.arbitration_id not in self._cob or len(msg.data) < 6:
            return
        cw = int.from_bytes(msg.data[0:2], "little")
        vel = int.from_bytes(msg.data[2:6], "little", signed=True)
        with self.lock:
            self.rpdos.append((msg.timestamp, msg.arbitration_id, cw, vel))
            self.moving[msg.arbitration_id] = vel != 0 and cw == 0x0F

    def all_moving(self) -> bool:
        with self.lock:
            return all(self.moving.values())

    def first_stop_after(self, t: float) -> float | None:
        """The earliest stamp, not the first to arrive: frames from two senders (the stop relay and
        the control process) reach this listener over two connections, in either order."""
        with self.lock:
            stamps = [s for s, _, cw, vel in self.rpdos if s >= t and (vel == 0 or cw == CW_QUICK_STOP)]
        return min(stamps, default=None)

    def forget_before(self, t: float) -> None:
        with self.lock:
            self.rpdos = [r for r in self.rpdos if r[0] >= t]


# The scanner is a device outside the robot's process: a process of its own writes the telegrams
# (every 40 ms, and a protective one on request), at SCHED_FIFO where allowed so that its
# "last byte written" stamps are not delayed by the load it is measured under.
_SCANNER = r"""
import os, select, sys, time
import numpy as np
from hal.sick_s300 import BEAMS, SCAN_PERIOD_S, encode_telegram
master, tail = int(sys.argv[1]), int(sys.argv[2])
try:
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
except OSError:
    pass
clear = np.full(BEAMS, 5.0)
ahead = np.zeros(BEAMS, dtype=bool)
ahead[260:281] = True
near = clear.copy()
near[ahead] = 0.35
scan, paused, last, dropped = 0, False, 0.0, 0
def write(data):
    global dropped
    view = memoryview(data)
    while view:
        try:
            view = view[os.write(master, view):]
        except BlockingIOError:  # the reader is behind and the pty is full: the wire would lose it too
            dropped += 1
            return
next_t = time.monotonic()
while True:
    ready, _, _ = select.select([sys.stdin], [], [], max(0.0, next_t - time.monotonic()))
    if ready:
        cmd = sys.stdin.readline().strip()
        if cmd in ("", "q"):
            break
        if cmd == "p":
            scan += 1
            data = encode_telegram(near, protective=ahead, scan_number=scan)
            write(data[:-tail])
            time.sleep(0.001)  # the reader holds a partial telegram, as it would off the wire
            # stamped just before the last byte goes out: a reader at a higher priority (the stop
            # relay) wakes on that write and may send its stop before this process runs again
            last = time.time()
            write(data[-tail:])
        elif cmd == "s":
            paused = True
        elif cmd == "r":
            paused = False
            next_t = time.monotonic()
        print(f"{last!r} {dropped}", flush=True)
        continue
    if not paused:
        scan += 1
        write(encode_telegram(clear, scan_number=scan))
        last = time.time()
    next_t += SCAN_PERIOD_S
"""


class _Scanner:
    """The scanner process: ``protective()`` and ``pause()`` return time.time() of the last byte."""

    def __init__(self, master: int) -> None:
        self._proc = subprocess.Popen(
            [sys.executable, "-c", _SCANNER, str(master), str(TAIL_BYTES)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            pass_fds=(master,),
        )
        self.dropped = 0

    def _ask(self, cmd: str) -> float:
        assert self._proc.stdin is not None and self._proc.stdout is not None
        self._proc.stdin.write(cmd + "\n")
        self._proc.stdin.flush()
        last, dropped = self._proc.stdout.readline().split()
        self.dropped = int(dropped)
        return float(last)

    def protective(self) -> float:
        return self._ask("p")

    def pause(self) -> float:
        return self._ask("s")

    def resume(self) -> None:
        self._ask("r")

    def close(self) -> None:
        if self._proc.poll() is None:
            assert self._proc.stdin is not None
            self._proc.stdin.close()
            try:
                self._proc.wait(timeout=2.0)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()


def _conv_model() -> bytes | None:
    """A small conv net as ONNX bytes (~25 ms on 2 threads here), or None without the onnx package."""
    try:
        from onnx import TensorProto, helper, numpy_helper
    except ImportError:
        return None
    rng = np.random.default_rng(0)
    c, hw, nodes, weights, prev = 32, 96, [], [], "x"
    for i in range(12):
        weights.append(
            numpy_helper.from_array((rng.standard_normal((c, c, 3, 3)) * 0.05).astype(np.float32), f"w{i}")
        )
        nodes.append(helper.make_node("Conv", [prev, f"w{i}"], [f"c{i}"], pads=[1, 1, 1, 1]))
        nodes.append(helper.make_node("Relu", [f"c{i}"], [f"r{i}"]))
        prev = f"r{i}"
    shape = [1, c, hw, hw]
    graph = helper.make_graph(
        nodes,
        "bench-load",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, shape)],
        [helper.make_tensor_value_info(prev, TensorProto.FLOAT, shape)],
        weights,
    )
    model: bytes = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)]).SerializeToString()
    return model


class _Perception:
    """One control tick's CPU work, in a loop on a thread: an onnxruntime conv net on 2 threads without
    spinning (as app.perception runs RoomNet), ORB describe + match at 320x240, 2 ms of Python."""

    def __init__(self) -> None:
        import cv2
        import onnxruntime as ort

        from app.matching import FeatureMatcher

        rng = np.random.default_rng(1)
        noise = rng.integers(0, 255, (480, 640, 3), dtype=np.uint8)
        self.image: npt.NDArray[np.uint8] = np.asarray(cv2.GaussianBlur(noise, (5, 5), 0), dtype=np.uint8)
        self.matcher = FeatureMatcher()
        self.ref = self.matcher.describe(self.image)
        self.session: Any = None
        model = _conv_model()
        if model is not None:
            opts = ort.SessionOptions()
            opts.intra_op_num_threads = 2
            opts.inter_op_num_threads = 1
            opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
            self.session = ort.InferenceSession(model, opts, providers=["CPUExecutionProvider"])
            self.x = rng.standard_normal((1, 32, 96, 96)).astype(np.float32)
        self.a = rng.random((256, 256))
        self.ticks = 0

    def tick(self) -> None:
        if self.session is not None:
            self.session.run(None, {"x": self.x})  # GIL released, both cores
        else:
            np.tanh(self.a @ self.a)
        self.matcher.match(self.matcher.describe(self.image), self.ref)  # GIL released in OpenCV
        t_end = time.perf_counter() + 0.002
        while time.perf_counter() < t_end:  # Python glue: holds the GIL
            pass
        self.ticks += 1


@contextmanager
def _load(perception: bool, hogs: int = 0) -> Iterator[str]:
    """CPU load for the duration: the perception loop on a thread here, and ``hogs`` numpy processes."""
    if not perception and not hogs:
        yield "none"
        return
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    procs = [subprocess.Popen([sys.executable, "-c", _HOG], env=env) for _ in range(hogs)]
    stop = threading.Event()
    work = _Perception() if perception else None

    def loop() -> None:
        while work is not None and not stop.is_set():
            work.tick()

    thread = threading.Thread(target=loop, name="bench-perception-load", daemon=True)
    thread.start()
    parts = []
    if work is not None:
        net = "onnxruntime conv net (2 threads, no spinning)" if work.session is not None else "numpy matmul"
        parts.append(f"perception thread: {net} + ORB 320x240 + 2 ms Python")
    if hogs:
        parts.append(f"{hogs} numpy processes")
    try:
        yield "; ".join(parts)
    finally:
        stop.set()
        thread.join(timeout=5.0)
        for proc in procs:
            proc.terminate()
        for proc in procs:
            proc.wait(timeout=5.0)


def _wait(predicate: Callable[[], bool], timeout_s: float, period_s: float = 0.002) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(period_s)
    return predicate()


class SafetyBench:
    """The drivers, interlock, control loop and scanner of the module docstring, running.

    ``intrusion()`` measures one protective-intrusion stop, ``silence()`` one scanner-silence
    stop; both return milliseconds from the last byte written to the stop frame, or None when
    no stop frame came within ``STOP_WINDOW_S`` (resp. the silence time-out + that).
    """

    def __init__(
        self,
        safety: SafetyConfig | None = None,
        *,
        cycle_s: float = 0.02,
        seed: int = 0,
        relay: bool = False,
    ) -> None:
        self.safety = safety or replace(SafetyConfig(), hold_s=0.06)
        # With the stop relay (app.stop_relay) the bus must reach another process: the
        # roomnav_unix double of a SocketCAN bus (hal/unixcan.py) instead of python-can's virtual.
        self.relay = relay
        self.drive_cfg = DriveConfig(
            interface="roomnav_unix" if relay else "virtual",
            channel=f"roomnav-bench-safety-{os.getpid()}-{next(_channels)}",
            external_quick_stop=relay,
        )
        kin = DiffDrive.from_config(self.drive_cfg)
        self._wheels = kin.to_wheels(Twist(SPEED_M_S, 0.0))
        self._cycle_s = cycle_s
        self._rng = np.random.default_rng(seed)
        self._stack = ExitStack()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        try:
            self._open(kin)
        except BaseException:
            self.close()
            raise

    def _open(self, kin: DiffDrive) -> None:
        stack = self._stack
        emulators = stack.enter_context(
            DriveEmulatorPair.from_config(self.drive_cfg, interface=self.drive_cfg.interface)
        )
        emulators.start_realtime(period_s=0.001)
        self.frames = _Frames((self.drive_cfg.left_node, self.drive_cfg.right_node))
        sniffer = can.Bus(interface=self.drive_cfg.interface, channel=self.drive_cfg.channel)
        stack.callback(sniffer.shutdown)
        notifier = can.Notifier(sniffer, [self.frames], timeout=0.05)
        stack.callback(notifier.stop, 1.0)
        master, path = open_pty()
        stack.callback(os.close, master)
        self.scanner = _Scanner(master)
        stack.callback(self.scanner.close)  # after the interlock: no silence stop at the end
        if self.relay:
            from app.stop_relay import StopRelay

            stop_relay = StopRelay(
                path,
                interface=self.drive_cfg.interface,
                channel=self.drive_cfg.channel,
                nodes=(self.drive_cfg.left_node, self.drive_cfg.right_node),
                silence_s=self.safety.silence_timeout_s,
            )
            stack.callback(stop_relay.close)  # runs after the interlock's close: no stop at the end
            path = stop_relay.reader_path
        drive = open_cia402(self.drive_cfg)
        try:
            reader = S300Reader(path, timeout_s=self.safety.silence_timeout_s)
        except BaseException:
            drive.close()
            raise
        self.interlock = SafetyInterlock(drive, reader, self.safety, kinematics=kin)
        stack.callback(self.interlock.close)
        stack.callback(self._stop_threads, "bench-control")  # first: nothing commands a closed drive
        self.interlock.start()
        self.interlock.enable()
        thread = threading.Thread(target=self._control, name="bench-control", daemon=True)
        thread.start()
        self._threads.append(thread)

    def _control(self) -> None:
        while not self._stop.is_set() and self._alive("bench-control"):
            self.interlock.command(*self._wheels)
            self.interlock.update(time.monotonic())
            self._stop.wait(self._cycle_s)

    _stopped: frozenset[str] = frozenset()

    def _alive(self, name: str) -> bool:
        return name not in self._stopped

    def _stop_threads(self, name: str) -> None:
        self._stopped = self._stopped | {name}
        for thread in self._threads:
            if thread.name == name:
                thread.join(timeout=2.0)

    def _moving(self) -> bool:
        return self.interlock.status().state is SafetyState.CLEAR and self.frames.all_moving()

    def wait_moving(self, timeout_s: float = 3.0) -> None:
        if not _wait(self._moving, timeout_s):
            raise RuntimeError(f"the robot did not move again: {self.interlock.status()}")

    def intrusion(self) -> float | None:
        """With the robot moving, one telegram with a protective intrusion; ms to the stop frame."""
        self.wait_moving()
        time.sleep(float(self._rng.uniform(0.0, SCAN_PERIOD_S)))  # any phase of the control and scan cycles
        self.frames.forget_before(time.time() - 1.0)
        return self._stop_after(self.scanner.protective(), STOP_WINDOW_S)

    def silence(self) -> float | None:
        """With the robot moving, the scanner stops sending; ms from its last byte to the stop frame."""
        self.wait_moving()
        try:
            return self._stop_after(self.scanner.pause(), self.safety.silence_timeout_s + STOP_WINDOW_S)
        finally:
            self.scanner.resume()

    def _stop_after(self, t_end: float, window_s: float) -> float | None:
        _wait(lambda: self.frames.first_stop_after(t_end) is not None, window_s, 0.001)
        time.sleep(SETTLE_S)  # an earlier-stamped frame from the other sender may still be on its way
        stamp = self.frames.first_stop_after(t_end)
        return None if stamp is None else (stamp - t_end) * 1e3

    def close(self) -> None:
        """Control loop first, then the interlock (quick stop), then the scanner: no silence stop."""
        self._stack.close()
        self._stop.set()

    def __enter__(self) -> SafetyBench:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def run_latency(
    events: int,
    *,
    load: bool = True,
    hogs: int = 0,
    cycle_s: float = 0.02,
    safety: SafetyConfig | None = None,
    seed: int = 0,
    relay: bool = False,
    switch_interval_s: float | None = None,
) -> LatencyResult:
    """Stop latency over ``events`` protective intrusions; see the module docstring.
    ``switch_interval_s``: the GIL switch interval to measure under (the service sets
    ``service.gil_switch_interval_s``); None keeps this process's."""
    latencies: list[float] = []
    missed = 0
    before = sys.getswitchinterval()
    if switch_interval_s is not None:
        sys.setswitchinterval(switch_interval_s)
    try:
        bench_ = SafetyBench(safety, cycle_s=cycle_s, seed=seed, relay=relay)
        with bench_ as bench, _load(load, hogs) as load_name:
            for _ in range(events):
                ms = bench.intrusion()
                if ms is None:
                    missed += 1
                else:
                    latencies.append(ms)
    finally:
        sys.setswitchinterval(before)
    return LatencyResult(latencies, missed, events, load_name)


def main(cfg: Config, quick: bool = False) -> str:
    """``roomnav bench safety``: stop latency idle, with the perception loop, and oversubscribed."""
    events = 30 if quick else 200
    safety = replace(cfg.safety, hold_s=0.06)  # a short hold: more events per second, same stop path
    cores = os.cpu_count() or 2
    rows = []
    service = cfg.service.gil_switch_interval_s  # what `roomnav run` sets
    default = 0.005  # Python's own: the baseline row, same process
    for name, load, hogs, relay, switch in (
        ("idle", False, 0, False, service),
        ("perception loop, Python's 5 ms GIL switch (baseline)", True, 0, False, default),
        (f"perception loop, the service's {service * 1e3:g} ms GIL switch", True, 0, False, service),
        ("perception loop, stop relay", True, 0, True, service),
        ("perception + hogs", True, cores, False, service),
        ("perception + hogs, stop relay", True, cores, True, service),
    ):
        result = run_latency(
            events, load=load, hogs=hogs, safety=safety, relay=relay, switch_interval_s=switch
        )
        seconds = [ms / 1e3 for ms in result.latencies_ms]
        worst = max(result.latencies_ms, default=float("nan"))
        note = f"n={len(seconds)} missed={result.missed} p99={result.p99:.2f} max={worst:.2f} ms"
        note += f"; {result.load}"
        rows.append(row_ms(f"interlock stop latency, {name}", seconds, note))
    title = "roomnav bench safety: telegram last byte -> first stop RPDO on the bus (p99 in the note)"
    return render(title, rows)
