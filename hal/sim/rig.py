"""The simulated robot behind the real drivers: what the "sim" HAL backends talk to.

A ``SimRig`` puts the device emulators between the real drivers and the MuJoCo world:

    drive client (hal.cia402) --CAN frames, virtual bus--> DriveEmulatorPair --wheel rad/s--> robot
    S300Reader (hal.sick_s300) <--S300 telegram bytes-- S300Emulator <--ray-cast ranges-- world
    SimCamera (hal.types.Camera) <--MuJoCo render of the robot's camera-- world

Lock-step (the default): nothing runs on its own. ``step()`` advances one physics dt: the drive
emulators read the RPDOs the client sent, ramp and answer with TPDOs stamped at that simulated
time; the robot moves with the emulated wheel speeds; every 40 ms of simulated time the scanner
emulator writes one telegram into an in-process serial pipe that an unthreaded reader
polls. Same seed and commands -> the same bytes on the bus and the serial line, the same
trajectory and bit-identical frames.

Real time (``realtime=True``, the service and demonstrations): a thread steps the same way at
wall-clock pace, and the scanner is a process of its own (``hal.sim.scanner_process``), as the
S300 is a device of its own: every 40 ms of wall time it reads the robot's pose, which the
stepping thread publishes after each step, casts the rays and writes the telegram onto a pty that
a threaded reader reads, as on the robot. In this process it shared the GIL with the control loop
and the renderer, and on a busy 2-core machine two late telegrams in a row were an 80 ms
"scanner silent" stop that the real scanner never causes. Scanner faults are injected into a
lock-step rig (``scanner``); the real-time one has no emulator in this process to inject into.
"""

from __future__ import annotations

import itertools
import os
import threading
from dataclasses import replace
from pathlib import Path
from typing import Any

from hal.cia402 import Cia402DriveBase
from hal.config import CameraConfig, DriveConfig, LidarConfig
from hal.sick_s300 import SCAN_PERIOD_S, S300Reader
from hal.sim.clock import LockStepClock, RealTimeClock
from hal.sim.drive_emulator import DriveEmulatorPair
from hal.sim.geometry import Pose2D
from hal.sim.robot import RobotParams
from hal.sim.s300_emulator import S300Emulator, open_pty
from hal.sim.scanner_process import ScannerProcess
from hal.sim.serial_pipe import SerialPipe
from hal.sim.simulator import DEFAULT_DT, Simulator
from hal.sim.world import World
from hal.types import DeviceStats, Frame, HalIOError, HalOpenError, Intrinsics

_channels = itertools.count()


def _no_sleep(_seconds: float) -> None:
    """The real-time rig's clock does not pace: its thread does, outside the lock."""


class SimCamera:
    """``hal.types.Camera`` over the simulator: each ``read`` renders the robot's view now."""

    def __init__(self, rig: SimRig, cfg: CameraConfig) -> None:
        self._rig = rig
        self._size = (cfg.width, cfg.height)
        self._depth = cfg.depth
        self._view = rig.sim.new_view_data()
        self._stats = DeviceStats()
        self._closed = False
        self.dropout = False  # fault injection: no frames while set (a camera that stopped sending)
        self.frozen: Frame | None = None  # fault injection: the same image over and over

    @property
    def intrinsics(self) -> Intrinsics:
        return self._rig.sim.intrinsics(self._size)

    @property
    def stats(self) -> DeviceStats:
        return self._stats

    def read(self, timeout: float | None = None) -> Frame:
        from hal.types import HalTimeout

        if self._closed:
            raise HalIOError("sim camera is closed")
        if self.dropout:
            self._stats.timeouts += 1
            raise HalTimeout(f"sim camera: no frame within {timeout or 1.0:.2f} s (dropout injected)")
        if self.frozen is not None:
            self._stats.samples += 1
            return self.frozen
        sim = self._rig.sim
        with self._rig.lock:  # microseconds: the render below runs beside the stepping thread
            shot = sim.exposure()
        frame = sim.render_exposure(shot, self._view, self._size, depth=self._depth)
        self._stats.samples += 1
        return frame

    def close(self) -> None:
        self._closed = True


class SimRig:
    """The MuJoCo world with the drive and scanner emulators in front of it; see module docstring."""

    def __init__(
        self,
        world: World | str | Path = "warehouse-4",
        *,
        variant: str | None = None,
        start: str | Pose2D | None = None,
        drive: DriveConfig | None = None,
        lidar: LidarConfig | None = None,
        realtime: bool = False,
        dt: float = DEFAULT_DT,
        robot: RobotParams | None = None,
        seed: int = 0,
    ) -> None:
        drive_cfg = drive or DriveConfig()
        self.lidar_cfg = lidar or LidarConfig()
        self.realtime = realtime
        self.lock = threading.RLock()  # one physics step (or teleport, or camera exposure) at a time
        channel = f"roomnav-sim-{os.getpid()}-{next(_channels)}"
        self.drive_cfg = replace(drive_cfg, backend="cia402", interface="virtual", channel=channel)
        # The real-time thread paces itself *outside* the rig lock (see _run): a clock that slept
        # inside tick() would hold the lock ~19 ms of every 20 ms step, and a camera read waiting
        # for it lost the race to the stepping thread for 0.35-1 s at a time.
        clock = RealTimeClock(dt, sleep_fn=_no_sleep) if realtime else LockStepClock(dt)
        params = robot or RobotParams.from_drive_config(self.drive_cfg, seed=seed)
        self.sim = Simulator(world, variant=variant, start=start, robot=params, clock=clock)
        self._closers: list[Any] = [self.sim]
        try:
            self.drives = DriveEmulatorPair.from_config(self.drive_cfg)
            self._closers.append(self.drives)
            self._pty_master: int | None = None
            self._scanner_port: Any
            if realtime:
                self._pty_master, self.scanner_path = open_pty()
                self._scanner_port = self._pty_master
            else:
                self._loop = SerialPipe(name="sim-s300")
                self._scanner_port = self._loop
                self.scanner_path = "sim-s300 (in-process serial pipe)"
            # real time: owns the pty master (closes it); the scanner process writes to its copy
            self._emulator = S300Emulator(
                self._scanner_port, fields=self.lidar_cfg.fields, seed=seed, clock=self.sim.now
            )
            self._closers.append(self._emulator)
        except BaseException:
            self.close()
            raise
        self._next_scan_t = self.sim.now() + SCAN_PERIOD_S
        self.steps = 0
        self.cameras: list[SimCamera] = []  # fault injection reaches them here (dropout, frozen)
        # Fault injection: the robot's computer stalls this long inside the control loop's next
        # perception step (app.mission consumes it): simulated time passes, nothing is commanded.
        self.compute_stall_s = 0.0
        self._thread: threading.Thread | None = None
        self._scanner_proc: ScannerProcess | None = None
        self._seed = seed
        self._stop = threading.Event()
        self._error: BaseException | None = None
        self._closed = False

    # ------------------------------------------------------------------ devices (the backends)

    def open_drive(self) -> Cia402DriveBase:
        """The real CiA-402 client on the rig's virtual channel (polling in lock-step)."""
        client = self.drives.open_client(self.drive_cfg, poll=True)
        self._closers.insert(0, client)
        return client

    def open_lidar(self) -> S300Reader:
        """The real S300 reader on the rig's scanner port (unthreaded in lock-step)."""
        if self.realtime:
            reader = S300Reader(self.scanner_path, timeout_s=self.lidar_cfg.timeout_s)
        else:
            reader = S300Reader(
                self._loop, threaded=False, clock=self.sim.now, timeout_s=self.lidar_cfg.timeout_s
            )
        self._closers.insert(0, reader)
        return reader

    def open_camera(self, cfg: CameraConfig) -> SimCamera:
        camera = SimCamera(self, cfg)
        self._closers.insert(0, camera)
        self.cameras.append(camera)
        return camera

    # ----------------------------------------------------------------------------- stepping

    def now(self) -> float:
        return self.sim.now()

    def step(self, *, scan: bool = False) -> float:
        """One physics dt: emulators read the bus and ramp, the robot moves, the scanner sends.

        The scanner sends every 40 ms of simulated time; ``scan=True`` makes it send this step too
        (benchmarks measure the whole chain every step).
        """
        with self.lock:
            t = self.sim.now()
            self.drives.step(t, self.sim.dt)
            left, right = self.drives.wheel_speeds()
            now = self.sim.step(left, right)
            if self._scanner_proc is not None:
                self._scanner_proc.publish(self.sim.pose)  # the scanner process casts from it
            elif scan:
                self._emulator.emit(self.sim.scan())
            elif now + 1e-9 >= self._next_scan_t:
                self._emulator.emit(self.sim.scan())
                self._next_scan_t += SCAN_PERIOD_S
            self.steps += 1
            return now

    def advance(self, seconds: float) -> float:
        """Step until ``seconds`` of simulated time have passed (lock-step)."""
        end = self.sim.now() + seconds - 1e-9
        now = self.sim.now()
        while now < end:
            now = self.step()
        return now

    def start(self) -> None:
        """Real-time mode: step on a thread at wall-clock pace until ``close``."""
        if not self.realtime:
            raise RuntimeError("start() is for a real-time rig; step() a lock-step one")
        self._scanner_proc = ScannerProcess(
            self.sim.scene, self._scanner_port, self.lidar_cfg.fields, self._seed
        )
        self._closers.insert(0, self._scanner_proc)  # before the emulator closes the pty master
        self._scanner_proc.publish(self.sim.pose)
        self._scanner_proc.wait_running()  # scanning before the caller's interlock starts
        self._thread = threading.Thread(target=self._run, name="sim-rig", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        clock = self.sim.clock
        assert isinstance(clock, RealTimeClock)
        clock.rebase()  # the seconds spent building the rig are not stepped through in a rush
        try:
            while not self._stop.is_set():
                self.step()
                wait = clock.until_deadline()
                if wait > 0:
                    self._stop.wait(wait)  # lock released: renders and teleports get their turn
        except BaseException as exc:  # surfaced by check(); the drives then go silent -> fault
            self._error = exc

    def check(self) -> None:
        """Raise what stopped the real-time thread, if anything did."""
        if self._error is not None:
            raise HalIOError(f"simulator stopped: {self._error}") from self._error
        if self._scanner_proc is not None:
            self._scanner_proc.check()

    @property
    def pose(self) -> Pose2D:
        return self.sim.pose

    def room(self) -> str | None:
        return self.sim.room()

    def teleport(self, pose: Pose2D) -> None:
        with self.lock:
            self.sim.teleport(pose)
            if self._scanner_proc is not None:
                self._scanner_proc.publish(self.sim.pose)

    @property
    def scanner(self) -> S300Emulator:
        """The scanner emulator, for fault injection: a lock-step rig's (see the module docstring)."""
        if self.realtime:
            raise RuntimeError(
                "the real-time rig's scanner is a process of its own (hal.sim.scanner_process): "
                "inject scanner faults into a lock-step rig"
            )
        return self._emulator

    # ---------------------------------------------------------------------------- lifecycle

    def close(self) -> None:
        if getattr(self, "_closed", False):
            return
        self._closed = True
        stop = getattr(self, "_stop", None)
        if stop is not None:
            stop.set()
        thread = getattr(self, "_thread", None)
        if thread is not None:
            thread.join(timeout=2.0)
        for closer in getattr(self, "_closers", []):
            try:
                closer.close()
            except Exception:  # closing the rest matters more than one failed close
                continue
        loop = getattr(self, "_loop", None)
        if loop is not None:
            loop.close()

    def __enter__(self) -> SimRig:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def require_rig(context: dict[str, Any], what: str) -> SimRig:
    rig = context.get("rig")
    if not isinstance(rig, SimRig):
        raise HalOpenError(
            f"{what}.backend = 'sim' needs a running simulator (roomnav sim ..., roomnav demo); "
            "none was given"
        )
    return rig


def wait_until(rig: SimRig, predicate: Any, timeout_s: float) -> bool:
    """Lock-step helper: step until ``predicate()`` holds or ``timeout_s`` simulated seconds pass."""
    end = rig.now() + timeout_s
    while rig.now() < end:
        if predicate():
            return True
        rig.step()
    return bool(predicate())


__all__ = ["SimCamera", "SimRig", "require_rig", "wait_until"]
