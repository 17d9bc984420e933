"""The robot service (`roomnav run`): lifecycle, threads, watchdog, control requests.

Lifecycle (DESIGN.md), the same code on the robot and in the simulator:

    configure  map + RoomNet loaded, control socket open           (errors: exit 2, no retry)
    activate   devices opened, interlock thread started, drives enabled; READY=1 once a frame,
               a scan and feedback of both drives came in
    run        the control loop thread ticks ``ControlLoop`` every ``service.control_period_s``
    on error   drives stopped, devices closed, the error reported (log, STATUS=, `roomnav
               status`), activation retried after a back-off; ``service.retries`` failures in a
               row -> exit 1 (systemd's Restart=on-failure takes over)
    SIGTERM    STOPPING=1, the loop ends, drives stopped and closed, exit 0 (well within 2 s)

Threads: the *control loop* owns the ``ControlLoop`` (perception, navigator, policy) and is the
only one that sends ``WATCHDOG=1``, after each cycle that finished in time with its helpers
alive: a stalled loop stops the pings and systemd kills the process. The *supervisor* (the
thread that called ``run``, the main thread under systemd) starts and stops the rest, notices a
stall and reports it. The *safety thread* (app.safety) reads the scanner and stops the drives on
its own. The *control server* threads (app.control) parse requests and resolve goal pictures;
a request reaches the loop through a queue taken at the start of the next cycle, and its reply
is sent after that cycle, saying what the navigator made of it.

With camera, lidar and drive backends "sim", activation builds a real-time ``SimRig`` (the
``[sim]`` section) and opens the real drivers against its emulators.
"""

from __future__ import annotations

import math
import queue
import sys
import threading
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from app.config import Config
from app.control import ControlError, ControlServer, ProtocolError, Request, decode_image
from app.gc_pauses import GcPauseLog, freeze_start_up_objects
from app.goal import Goal, GoalError, goal_from_map_image, resolve_goal
from app.log import get_logger
from app.mission import ControlLoop, CycleReport
from app.notify import Notifier
from app.perception import Perception
from app.safety import SafetyInterlock
from app.topomap import TopoMap
from hal import open_camera, open_drive, open_lidar
from hal.diffdrive import DiffDrive
from hal.types import Camera, DrivePowerState, HalError, Lidar

log = get_logger(__name__)

DEMO_MAP_PREFIX = "demo:"  # service.map_dir = "demo:warehouse-4" -> the shipped demo map
EXIT_OK, EXIT_FAILED, EXIT_CONFIG = 0, 1, 2
REQUEST_WAIT_S = 2.0  # a request not taken by the loop within this is answered "timeout"
STOP_JOIN_S = 1.0  # the loop gets this long to finish its cycle at shutdown (SIGTERM: exit < 2 s)
HEALTHY_RUN_S = 30.0  # a run this long resets the count of failures in a row
FAULT_RESTART_S = 5.0  # the navigator held in fault this long: re-activate (a latched drive fault
# is cleared by the drives' NMT reset and configuration, a lost device by reopening it)
SUPERVISE_S = 0.1


class ServiceError(Exception):
    """Activation or the control loop failed; the message says what, for STATUS= and the log."""


def resolve_map_dir(value: str) -> Path:
    if value.startswith(DEMO_MAP_PREFIX):
        from app.demo import demo_map_dir

        return demo_map_dir(value[len(DEMO_MAP_PREFIX) :] or "warehouse-4")
    return Path(value)


@dataclass
class Hardware:
    """What activation opened; ``close`` stops the drives first, then closes everything."""

    interlock: SafetyInterlock
    camera: Camera
    lidar: Lidar
    kinematics: DiffDrive
    rig: Any = None  # hal.sim.rig.SimRig in the simulator
    relay: Any = None  # app.stop_relay.StopRelay where safety.stop_relay is on

    def stop_drives(self) -> None:
        try:
            self.interlock.command(0.0, 0.0)
            self.interlock.stop()
            self.interlock.update(time.monotonic())
            self.interlock.disable()
            self.interlock.update(time.monotonic())
        except HalError as exc:  # a dead bus cannot be stopped through; the drives' own time-outs do
            log.error("drive_stop_failed", error=str(exc))

    def close(self) -> None:
        self.stop_drives()
        if self.rig is not None:
            drives = self.rig.drives
            log.info(
                "sim_drives_stopped",
                left=drives.left.power_state.name,
                right=drives.right.power_state.name,
                left_rad_s=round(drives.left.velocity_rad_s, 4),
                right_rad_s=round(drives.right.velocity_rad_s, 4),
            )
        for closer in (self.interlock.close, self.camera.close):
            try:
                closer()
            except Exception as exc:  # closing the rest matters more than one failed close
                log.error("close_failed", error=f"{type(exc).__name__}: {exc}")
        if self.rig is not None:
            self.rig.close()
        if self.relay is not None:
            self.relay.close()  # after the drives are stopped and closed: its stop would be a fault


def open_hardware(cfg: Config) -> Hardware:
    """The configured devices (or a real-time SimRig's), the interlock started and enabling."""
    context: dict[str, Any] = {}
    rig: Any = None
    relay: Any = None
    opened: list[Any] = []
    try:
        if cfg.camera.backend == "sim":
            from hal.sim.rig import SimRig

            rig = SimRig(
                cfg.sim.world,
                variant=cfg.sim.variant or None,
                start=cfg.sim.start or None,
                drive=cfg.drive,
                lidar=cfg.lidar,
                realtime=True,
                seed=cfg.sim.seed,
            )
            context["rig"] = rig  # started below, after the drives are open: the emulators answer
            # the client's SDOs on a thread of their own until then
        camera = open_camera(cfg.camera, **context)
        opened.append(camera)
        # The first frame first: a camera (or the simulator's renderer) can take a second to start,
        # and the drives' heartbeat supervision must not see that as silence.
        camera.read(timeout=max(cfg.camera.timeout_s, 2.0))
        drive_cfg, lidar_cfg = cfg.drive, cfg.lidar
        if cfg.safety.stop_relay and lidar_cfg.backend == "s300" and drive_cfg.backend == "cia402":
            # The stop path out of this process's GIL (app/stop_relay.py): the relay owns the
            # scanner port and forwards its bytes to the reader here.
            from app.stop_relay import StopRelay

            relay = StopRelay(
                lidar_cfg.port,
                interface=drive_cfg.interface,
                channel=drive_cfg.channel,
                nodes=(drive_cfg.left_node, drive_cfg.right_node),
                silence_s=cfg.safety.silence_timeout_s,
                baudrate=lidar_cfg.baudrate,
            )
            log.info("stop_relay_started", scanner=lidar_cfg.port, priority=relay.priority)
            lidar_cfg = replace(lidar_cfg, port=relay.reader_path)
            drive_cfg = replace(drive_cfg, external_quick_stop=True)
        drive = open_drive(drive_cfg, **context)
        opened.append(drive)
        lidar = open_lidar(lidar_cfg, **context)
        opened.append(lidar)
        if rig is not None:
            rig.start()
        kin = DiffDrive.from_config(cfg.drive)
        interlock = SafetyInterlock(drive, lidar, cfg.safety, kinematics=kin)
    except BaseException:
        for dev in reversed(opened):
            dev.close()
        if rig is not None:
            rig.close()
        if relay is not None:
            relay.close()
        raise
    hw = Hardware(interlock, camera, lidar, kin, rig, relay)
    interlock.start()
    interlock.enable()
    return hw


def wait_ready(hw: Hardware, timeout_s: float, stop: threading.Event) -> None:
    """A scan and feedback of both drives (the frame came at open), else ``ServiceError`` saying which."""
    deadline = time.monotonic() + timeout_s
    frame_ok = True  # open_hardware read the first frame
    missing = "nothing tried"
    while not stop.is_set():
        now = time.monotonic()
        wheels = hw.interlock.update(now)
        scan_ok = hw.interlock.status(now).last_scan_age_s is not None
        quiet = (DrivePowerState.UNKNOWN, DrivePowerState.SILENT)
        drives_ok = wheels.left.power_state not in quiet and wheels.right.power_state not in quiet
        missing = ", ".join(
            what
            for what, ok in (("camera frame", frame_ok), ("scan", scan_ok), ("drive feedback", drives_ok))
            if not ok
        )
        if wheels.fault:
            raise ServiceError(f"drive fault at start: {wheels.fault}")
        if not missing:
            return
        if now > deadline:
            raise ServiceError(f"hardware not ready after {timeout_s:g} s: no {missing}")
        stop.wait(0.02)


@dataclass
class _Command:
    """A control request on its way to the loop; ``result`` is filled after the cycle that took it."""

    op: str
    goal: Goal | None = None
    done: threading.Event = field(default_factory=threading.Event)
    result: dict[str, Any] = field(default_factory=dict)


class Service:
    """See the module docstring. ``run()`` blocks until ``shutdown()`` (or the retries are spent)."""

    def __init__(self, cfg: Config, *, notifier: Notifier | None = None) -> None:
        self.cfg = cfg
        self.notifier = notifier or Notifier()
        self.started = time.monotonic()
        self.phase = "configuring"
        self.ready = threading.Event()  # READY=1 was sent (tests and the status wait on it)
        self.running = threading.Event()  # a control loop is ticking now
        self._shutdown = threading.Event()
        self._halt = threading.Event()  # ends the current run (shutdown or a loop error)
        self._requests: queue.Queue[_Command] = queue.Queue(maxsize=8)
        self._lock = threading.Lock()
        self._snapshot: dict[str, Any] = {}
        self._last_tick: float | None = None
        self._loop_error: str = ""
        self.last_error = ""
        self.failures = 0
        self.activations = 0
        self.hw: Hardware | None = None
        self.loop: ControlLoop | None = None
        self.topomap: TopoMap | None = None
        self.perception: Perception | None = None
        self._goal_matcher: Any = None
        self._goal_lock = threading.Lock()

    @property
    def rig(self) -> Any:
        """The simulator behind the devices (None on the robot)."""
        return self.hw.rig if self.hw is not None else None

    # ------------------------------------------------------------------------- lifecycle

    def shutdown(self, why: str = "shutdown requested") -> None:
        """From any thread or a signal handler: end the run, stop the drives, return from ``run``."""
        if not self._shutdown.is_set():
            log.info("service_shutdown", why=why)
        self._shutdown.set()
        self._halt.set()

    def _set_phase(self, phase: str, detail: str = "") -> None:
        self.phase = phase
        self.notifier.status(f"{phase}: {detail}" if detail else phase)

    def run(self) -> int:
        from app.matching import FeatureMatcher
        from app.perception import PerceptionError
        from app.topomap import MapError, load_map

        sys.setswitchinterval(self.cfg.service.gil_switch_interval_s)  # see ServiceConfig
        map_dir = resolve_map_dir(self.cfg.service.map_dir)
        try:
            self.topomap = load_map(map_dir)
            self.perception = Perception.load(map_dir, threads=1)
        except (MapError, PerceptionError, OSError) as exc:
            self.last_error = f"map {map_dir}: {exc}"
            log.error("service_configure_failed", error=self.last_error)
            self.notifier.send(STATUS=f"failed: {self.last_error}"[:400])
            return EXIT_CONFIG
        self._goal_matcher = FeatureMatcher(self.cfg.matching)
        freeze_start_up_objects()  # the map and RoomNet; collected now, before any thread runs
        s = self.cfg.service
        try:
            server = ControlServer(
                s.control_socket,
                self.handle,
                mode=int(s.socket_mode, 8),
                max_bytes=s.max_request_bytes,
                timeout_s=s.request_timeout_s,
            )
        except ControlError as exc:
            self.last_error = str(exc)
            log.error("service_configure_failed", error=self.last_error)
            return EXIT_CONFIG
        log.info(
            "service_configured", map=str(map_dir), socket=s.control_socket, rooms=list(self.topomap.rooms)
        )
        self.gc_pauses = GcPauseLog().install()  # a long collection holds every thread (app.gc_pauses)
        try:
            return self._attempts()
        finally:
            self._set_phase("stopping")
            self.notifier.stopping("stopping")
            server.close()
            self.notifier.close()
            self.phase = "stopped"
            self.gc_pauses.remove()
            log.info(
                "service_stopped",
                failures=self.failures,
                last_error=self.last_error,
                gc_longest_ms=round(self.gc_pauses.longest_ms, 1),
                gc_pauses=self.gc_pauses.pauses,
            )

    def _attempts(self) -> int:
        s = self.cfg.service
        while not self._shutdown.is_set():
            self._halt.clear()
            started = time.monotonic()
            error = self._activate_and_run()
            if self._shutdown.is_set():
                return EXIT_OK
            self.failures = 1 if time.monotonic() - started >= HEALTHY_RUN_S else self.failures + 1
            self.last_error = error
            if self.failures > s.retries:
                self._set_phase("failed", f"{error} ({self.failures} failures in a row)")
                log.error("service_gave_up", error=error, failures=self.failures)
                return EXIT_FAILED
            backoff = min(s.retry_backoff_s * 2 ** (self.failures - 1), s.retry_backoff_max_s)
            self._set_phase("retrying", f"in {backoff:g} s after: {error}")
            log.warning("service_retry", error=error, failure=self.failures, backoff_s=backoff)
            self._shutdown.wait(backoff)
        return EXIT_OK

    def _activate_and_run(self) -> str:
        """One activation and run; returns why it ended ("" when shut down)."""
        assert self.topomap is not None and self.perception is not None
        with self._lock:
            self._snapshot = {}  # nothing of the last run's robot state is shown as current
        self._set_phase("activating")
        try:
            self.hw = open_hardware(self.cfg)
        except HalError as exc:
            log.error("activate_failed", error=str(exc))
            return f"{type(exc).__name__}: {exc}"
        hw = self.hw
        try:
            wait_ready(hw, self.cfg.service.ready_timeout_s, self._halt)
            if self._halt.is_set():
                return ""
            self.activations += 1
            self.perception.reset()
            previous = self.loop.navigator.status.goal if self.loop is not None else None
            self.loop = ControlLoop(
                self.cfg,
                self.topomap,
                self.perception,
                hw.camera,
                hw.lidar,
                hw.interlock,
                hw.kinematics,
                lockstep=False,  # heading: the loop's own wheel odometry (app.odometry)
            )
            if previous is not None:  # the mission goes on after a recovery (from init_rotate)
                self.loop.request_goal(previous)
                log.info("goal_restored", room=previous.room, view=previous.view)
            # Map features, RoomNet, world and drivers out of the collector's walk: a full
            # collection over them held the GIL 80 ms, and the interlock stopped for "scanner
            # silent" (app.gc_pauses). A previous activation's cycles frozen here are never freed:
            # activations are rare, and reference counting still frees everything else.
            log.info("gc_frozen", objects=freeze_start_up_objects(collect=False))
            return self._supervise(hw, self.loop)
        except (HalError, ServiceError) as exc:
            log.error("service_error", error=str(exc))
            return f"{type(exc).__name__}: {exc}"
        finally:
            self.running.clear()
            self._fail_pending("the control loop stopped")
            hw.close()
            self.hw = None

    def _supervise(self, hw: Hardware, loop: ControlLoop) -> str:
        self._loop_error = ""
        self._last_tick = time.monotonic()
        thread = threading.Thread(target=self._control, args=(hw, loop), name="control-loop", daemon=True)
        thread.start()
        self.running.set()
        if not self.ready.is_set():  # READY=1 once: the hardware is up and the loop ticks
            self.ready.set()
            self.notifier.ready("running: idle, waiting for a goal")
        self._set_phase("running", "idle")
        log.info("service_ready", activation=self.activations, sim=hw.rig is not None)
        stalled = False
        try:
            while not self._halt.wait(SUPERVISE_S):
                if hw.rig is not None:
                    hw.rig.check()  # the simulator thread died: HalIOError, handled as a device error
                age = time.monotonic() - (self._last_tick or 0.0)
                if age > self.cfg.service.stall_s and not stalled:
                    stalled = True
                    log.error("control_loop_stalled", seconds=round(age, 2))
                    self.notifier.status(f"stalled: no control cycle for {age:.1f} s")
                elif stalled and age <= self.cfg.service.stall_s:
                    stalled = False
                    log.warning("control_loop_resumed")
                held = self._fault_held()
                if held:
                    return held
        finally:
            self._halt.set()
            thread.join(timeout=STOP_JOIN_S)
            if thread.is_alive():  # stuck inside a device call: stop the wheels from here
                log.error("control_loop_did_not_stop", waited_s=STOP_JOIN_S)
                hw.interlock.quick_stop()
        return self._loop_error

    def _fault_held(self) -> str:
        with self._lock:
            state, since, reason = (self._snapshot.get(k) for k in ("state", "since", "reason"))
        if state == "fault" and isinstance(since, float) and time.monotonic() - since > FAULT_RESTART_S:
            return f"fault for {time.monotonic() - since:.0f} s: {reason}"
        return ""

    # ---------------------------------------------------------------------- control loop

    def _control(self, hw: Hardware, loop: ControlLoop) -> None:
        period = self.cfg.service.control_period_s
        next_t = time.monotonic()
        try:
            while not self._halt.is_set():
                start = time.monotonic()
                taken = self._take_requests(loop)
                report = loop.tick(start)
                end = time.monotonic()
                self._last_tick = end
                if end - start > 2 * period:  # the drives' RPDO deadline is a few periods away
                    ms = round((end - start) * 1e3, 1)
                    log.warning("control_cycle_overrun", ms=ms, **report.timings_ms)
                self._publish(hw, loop, report, end - start)
                for cmd in taken:
                    cmd.result = self._outcome(cmd, loop)
                    cmd.done.set()
                if self._healthy(hw, end - start):
                    self.notifier.watchdog(end)
                self.notifier.status(f"{report.state}: {report.reason}"[:200])
                next_t = max(next_t + period, time.monotonic())
                self._halt.wait(next_t - time.monotonic())
        except Exception as exc:  # stop the robot, say what, let the supervisor retry
            log.exception("control_loop_failed")
            self._loop_error = f"control loop: {type(exc).__name__}: {exc}"
            hw.interlock.quick_stop()
            self._halt.set()

    def _healthy(self, hw: Hardware, cycle_s: float) -> bool:
        """WATCHDOG=1 only for a cycle that finished in time with the safety thread alive."""
        if cycle_s > self.cfg.service.stall_s:
            return False
        return not hw.interlock.status().reason.startswith("safety thread")

    def _take_requests(self, loop: ControlLoop) -> list[_Command]:
        taken: list[_Command] = []
        while True:
            try:
                cmd = self._requests.get_nowait()
            except queue.Empty:
                return taken
            if cmd.op == "goal" and cmd.goal is not None:
                loop.request_goal(cmd.goal)
            else:
                loop.request(cmd.op)
            taken.append(cmd)

    def _outcome(self, cmd: _Command, loop: ControlLoop) -> dict[str, Any]:
        st = loop.navigator.status
        accepted = st.goal is cmd.goal if cmd.op == "goal" else st.goal is None
        out: dict[str, Any] = {"accepted": accepted, "state": st.state, "reason": st.reason}
        if not accepted:
            out["notice"] = st.notice
        if cmd.goal is not None:
            g = cmd.goal
            out["goal"] = {"room": g.room, "view": g.view, "score": round(g.score, 4), "source": g.source}
        return out

    def _fail_pending(self, why: str) -> None:
        while True:
            try:
                cmd = self._requests.get_nowait()
            except queue.Empty:
                return
            cmd.result = {"accepted": False, "state": self.phase, "notice": why}
            cmd.done.set()

    def _publish(self, hw: Hardware, loop: ControlLoop, report: CycleReport, cycle_s: float) -> None:
        """The status snapshot, built by the loop thread from what it owns."""
        nav = loop.navigator.status.as_dict()
        safety = hw.interlock.status()
        wheels = hw.interlock.state()
        belief = loop.perception.room_belief.belief
        faults = [f for f in (wheels.fault,) if f]
        if safety.reason and safety.state.value == "stopped":
            faults.append(f"interlock: {safety.reason}")
        snapshot = {
            **nav,
            "room_belief": {
                r: round(float(p), 4) for r, p in zip(loop.perception.rooms, belief, strict=True)
            },
            "roomnet_room": report.room,
            "m_s": None if math.isnan(report.m_s) else round(report.m_s, 4),
            "twist": {"linear": round(report.twist.linear, 3), "angular": round(report.twist.angular, 3)},
            "interlock": {
                "state": safety.state.value,
                "reason": safety.reason,
                "stops": safety.stops,
                "last_scan_age_s": safety.last_scan_age_s,
                "speed_limit_m_s": None if math.isinf(safety.speed_limit_m_s) else safety.speed_limit_m_s,
            },
            "drives": {
                side: {
                    "state": d.power_state.value,
                    "fault_code": f"0x{d.fault_code:04X}",
                    "rad_s": d.velocity,
                }
                for side, d in (("left", wheels.left), ("right", wheels.right))
            },
            "faults": faults,
            "cycle_ms": round(cycle_s * 1e3, 1),
            "timings_ms": {k: round(v, 1) for k, v in report.timings_ms.items()},
        }
        with self._lock:
            self._snapshot = snapshot

    # ------------------------------------------------------------------------- requests

    def status(self) -> dict[str, Any]:
        with self._lock:
            snap = dict(self._snapshot)
        hw = self.hw
        if hw is not None and "interlock" in snap:
            # the reader's own counters, read when asked rather than copied every control cycle
            scanner = hw.lidar.stats.extra
            snap["interlock"] = {
                **snap["interlock"],
                "scan_max_gap_ms": scanner.get("max_gap_ms"),
                "late_scans": scanner.get("late_scans"),
            }
        now = time.monotonic()
        age = None if self._last_tick is None else now - self._last_tick
        running = self.running.is_set()
        snap.update(
            phase=self.phase,
            uptime_s=round(now - self.started, 1),
            activations=self.activations,
            failures=self.failures,
            last_error=self.last_error,
            last_cycle_age_s=None if age is None or not running else round(age, 3),
            stalled=bool(running and age is not None and age > self.cfg.service.stall_s),
            sim=self.rig is not None,
        )
        return snap

    def handle(self, request: Request) -> dict[str, Any]:
        """The control server's handler (runs on a connection thread)."""
        if request.op == "status":
            return self.status()
        if not self.running.is_set():
            raise ProtocolError(
                "unavailable", f"the service is {self.phase}, not running; try again", request.request_id
            )
        goal = self._goal(request) if request.op == "goal" else None
        cmd = _Command(request.op, goal)
        try:
            self._requests.put_nowait(cmd)
        except queue.Full:
            raise ProtocolError(
                "busy", "too many requests waiting for the control loop", request.request_id
            ) from None
        if not cmd.done.wait(REQUEST_WAIT_S):
            raise ProtocolError(
                "timeout",
                f"the control loop did not take the request within {REQUEST_WAIT_S:g} s",
                request.request_id,
            )
        log.info("control_request", op=request.op, **{k: v for k, v in cmd.result.items() if k != "goal"})
        return cmd.result

    def _goal(self, request: Request) -> Goal:
        """Resolve the goal here, on the connection thread: a bad goal is refused before the loop sees it."""
        assert self.topomap is not None
        try:
            if request.image_id is not None:
                return goal_from_map_image(self.topomap, request.image_id)
            assert request.image is not None
            image = decode_image(request.image)
            with self._goal_lock:  # one matcher for the connection threads
                return resolve_goal(
                    image,
                    self.topomap,
                    self.perception,
                    self._goal_matcher,
                    m_s_min=self.cfg.navigator.goal_m_s_min,
                )
        except GoalError as exc:
            raise ProtocolError("bad_goal", str(exc), request.request_id) from None
        except ProtocolError as exc:
            raise ProtocolError(exc.code, str(exc), request.request_id) from None


def run_service(cfg: Config, *, install_signals: bool = True) -> int:
    """`roomnav run`: the service in this process; SIGTERM/SIGINT shut it down cleanly."""
    import signal

    service = Service(cfg)
    if install_signals:
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda signum, _frame: service.shutdown(signal.Signals(signum).name))
    return service.run()


__all__ = [
    "DEMO_MAP_PREFIX",
    "Hardware",
    "Service",
    "ServiceError",
    "open_hardware",
    "resolve_map_dir",
    "run_service",
    "wait_ready",
]
