"""Named faults for the simulated robot (`roomnav demo --faults`, tests, mission evaluations).

A fault is data: a name, when it starts (simulated seconds after the mission started), how long
it lasts, and the rig actions that start and end it. The actions use the injection hooks of the
lowest layer that has the failure: the CiA-402 drive emulators (EMCY fault, a drive gone silent)
and their side of the CAN bus (frames lost or late), the S300 emulator's telegram bytes (CRC
storm, cut-off telegrams, garbage, silence), the simulated camera (no frame, the same frame
again), the robot's computer stalling inside the perception step, and the robot carried into
another room.

    faults = parse_faults("drive_fault@30:5,camera_dropout@60")   # FaultSpecError names a bad one
    events = fault_events(faults, seed=0)                          # [(t, action(rig)), ...]
    run_sim_mission(..., events=events)

``FaultWatch`` follows such a mission (``run_sim_mission(probe=watch.probe)``) and says for each
fault when it was reported, when the wheels stood, when they turned again.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Protocol

from hal.sim.drive_emulator import LinkImpairment
from hal.sim.geometry import Pose2D

if TYPE_CHECKING:
    from app.mission import MissionResult
    from hal.sim.rig import SimRig

__all__ = [
    "FAULTS",
    "Fault",
    "FaultKind",
    "FaultRecord",
    "FaultSpecError",
    "FaultWatch",
    "fault_events",
    "parse_faults",
]

Action = Callable[["SimRig"], None]
Event = tuple[float, Action]
STOPPED_RAD_S = 0.01  # both emulated wheels slower than this: the robot stands
MOVING_RAD_S = 0.05  # a wheel faster than this: it moves (again)


class Cycle(Protocol):
    """What ``FaultWatch.probe`` reads of a cycle: its time. roomnav's ``CycleReport`` and the
    baseline's ``BaselineCycle`` both have it, so one watch follows either method's missions."""

    @property
    def now(self) -> float: ...


class FaultSpecError(ValueError):
    """A ``--faults`` spec that names no known fault or has a bad time; the message says which."""


@dataclass(frozen=True, slots=True)
class Fault:
    """One fault of a spec: which, when (s after the mission start), how long (inf: for good)."""

    name: str
    at_s: float
    duration_s: float

    @property
    def end_s(self) -> float:
        return self.at_s + self.duration_s

    def __str__(self) -> str:
        return f"{self.name}@{self.at_s:g}:{self.duration_s:g}"


@dataclass(frozen=True, slots=True)
class FaultKind:
    """A named fault: what is injected, its default time and duration, the rig actions."""

    name: str
    what: str  # how it is injected, one line
    start: Callable[[SimRig, Fault, int], None]  # rig, the fault, a seed for its random draws
    end: Action | None  # None: nothing to undo (a kidnapping; a stall ends by itself)
    at_s: float = 30.0  # the demo is seeking its first doorway then
    duration_s: float = 3.0
    noticed_within_s: float = 3.0  # a report this long after the fault ended is still about it


# ------------------------------------------------------------------------------- the actions


def _drive_fault(rig: SimRig, fault: Fault, seed: int) -> None:
    # the cause outlasts the fault resets for the duration (a trip that a reset clears: duration 0)
    rig.drives.left.inject_overcurrent(persistent=fault.duration_s > 0)


def _drive_fault_end(rig: SimRig) -> None:
    rig.drives.left.clear_fault_cause()


def _drive_silent(rig: SimRig, fault: Fault, seed: int) -> None:
    rig.drives.left.inject_comm_loss()


def _drive_silent_end(rig: SimRig) -> None:
    rig.drives.left.restore_comm()


def _link(impairment: LinkImpairment) -> Callable[[SimRig, Fault, int], None]:
    def start(rig: SimRig, fault: Fault, seed: int) -> None:
        rig.drives.impair(impairment, seed=seed)

    return start


def _link_end(rig: SimRig) -> None:
    rig.drives.impair(None)


Start = Callable[["SimRig", Fault, int], None]


def _corrupt(bits: float = 0.0, truncate: float = 0.0, garbage: float = 0.0) -> Start:
    def start(rig: SimRig, fault: Fault, seed: int) -> None:
        c = rig.scanner.corruption
        rig.scanner.corruption = replace(c, bit_error_rate=bits, truncate_rate=truncate, garbage_rate=garbage)

    return start


def _corrupt_end(rig: SimRig) -> None:
    c = rig.scanner.corruption
    rig.scanner.corruption = replace(c, bit_error_rate=0.0, truncate_rate=0.0, garbage_rate=0.0)


def _scanner_silent(rig: SimRig, fault: Fault, seed: int) -> None:
    rig.scanner.silence(None)


def _scanner_silent_end(rig: SimRig) -> None:
    rig.scanner.clear_silence()


def _camera_dropout(rig: SimRig, fault: Fault, seed: int) -> None:
    for camera in rig.cameras:
        camera.dropout = True


def _camera_dropout_end(rig: SimRig) -> None:
    for camera in rig.cameras:
        camera.dropout = False


def _camera_frozen(rig: SimRig, fault: Fault, seed: int) -> None:
    for camera in rig.cameras:
        camera.frozen = camera.read()  # the view now, handed out again and again


def _camera_frozen_end(rig: SimRig) -> None:
    for camera in rig.cameras:
        camera.frozen = None


def _perception_stall(rig: SimRig, fault: Fault, seed: int) -> None:
    rig.compute_stall_s = fault.duration_s  # the control loop's next perception step takes this long


def _kidnap(rig: SimRig, fault: Fault, seed: int) -> None:
    """Carried into a neighbouring room (the first by name), set down near its middle."""
    world = rig.sim.world
    here = rig.room()
    rooms = sorted(world.adjacency().get(here, set())) if here is not None else []
    rooms = rooms or sorted(r.name for r in world.rooms if r.name != here)
    x, y = world.probe_point(rooms[0])
    rig.teleport(Pose2D(x, y, -math.pi / 2))


FAULTS: dict[str, FaultKind] = {
    k.name: k
    for k in (
        FaultKind("drive_fault", "left drive: EMCY 0x2310 over-current, fault bit set; the cause stays for "
                  "the duration (fault resets refused), 0: a trip the first reset clears",
                  _drive_fault, _drive_fault_end),
        FaultKind("drive_silent", "left drive loses the bus (cable cut): no heartbeat, TPDO or EMCY out, "
                  "no RPDO in", _drive_silent, _drive_silent_end),
        FaultKind("can_drop", "the drives' side of the CAN bus loses half the frames, both ways (seeded)",
                  _link(LinkImpairment(drop_rate=0.5)), _link_end, duration_s=5.0),
        FaultKind("can_delay", "every CAN frame to and from the drives 0.5-0.55 s late (longer than the "
                  "0.35 s heartbeat time-out and RPDO deadline)",
                  _link(LinkImpairment(delay_s=0.5, jitter_s=0.05)), _link_end, duration_s=5.0),
        FaultKind("can_lag", "every CAN frame 20-60 ms late (bus load: within every time-out)",
                  _link(LinkImpairment(delay_s=0.02, jitter_s=0.04)), _link_end, duration_s=10.0),
        FaultKind("scanner_crc", "S300 CRC storm: bit error rate 5e-4 (4 flipped bits per telegram on "
                  "average: nearly every one fails its CRC)", _corrupt(bits=5e-4), _corrupt_end),
        FaultKind("scanner_truncated", "half the S300 telegrams cut off at a random byte",
                  _corrupt(truncate=0.5), _corrupt_end),
        FaultKind("scanner_garbage", "1-64 random bytes before every S300 telegram (line noise)",
                  _corrupt(garbage=1.0), _corrupt_end, duration_s=10.0),
        FaultKind("scanner_silent", "the S300 sends nothing", _scanner_silent, _scanner_silent_end),
        FaultKind("camera_dropout", "the camera delivers no frame (read times out)",
                  _camera_dropout, _camera_dropout_end),
        FaultKind("camera_frozen", "the camera hands out the same frame again and again",
                  _camera_frozen, _camera_frozen_end),
        FaultKind("perception_stall", "the perception step does not return for the duration (the "
                  "simulator runs on, nothing is commanded)", _perception_stall, None, duration_s=2.0),
        FaultKind("kidnap", "the robot is carried into a neighbouring room (the office from the dock)",
                  _kidnap, None, duration_s=0.0, noticed_within_s=20.0),  # RoomNet's memories must turn over
    )
}  # fmt: skip

_SPEC = re.compile(r"(?P<name>[A-Za-z0-9_-]+)(?:@(?P<at>[^:@]*))?(?::(?P<duration>[^:@]*))?")


def _seconds(text: str, what: str, item: str, *, infinite: bool) -> float:
    try:
        value = float(text)
    except ValueError:
        raise FaultSpecError(f"fault {item!r}: {what} {text!r} is not a number of seconds") from None
    if math.isnan(value) or value < 0 or (math.isinf(value) and not infinite):
        allowed = "a number >= 0 or inf" if infinite else "a finite number >= 0"
        raise FaultSpecError(f"fault {item!r}: {what} {text!r} must be {allowed}")
    return value


def parse_faults(spec: str) -> list[Fault]:
    """``name[@t][:duration],...`` -> faults in the order given (t, duration in simulated seconds;
    duration ``inf``: the fault never ends). Unknown names and bad numbers: ``FaultSpecError``."""
    faults = []
    for item in (part.strip() for part in spec.split(",")):
        if not item:
            continue
        m = _SPEC.fullmatch(item)
        if m is None:
            raise FaultSpecError(f"fault {item!r}: expected name[@t][:duration], e.g. drive_fault@30:5")
        kind = FAULTS.get(m["name"])
        if kind is None:
            raise FaultSpecError(f"unknown fault {m['name']!r} (valid: {', '.join(FAULTS)})")
        at = kind.at_s if m["at"] is None else _seconds(m["at"], "time", item, infinite=False)
        duration = kind.duration_s
        if m["duration"] is not None:
            duration = _seconds(m["duration"], "duration", item, infinite=True)
        faults.append(Fault(kind.name, at, duration))
    if not faults:
        raise FaultSpecError(f"no fault named in {spec!r} (valid: {', '.join(FAULTS)})")
    return faults


def _faults(spec: str | Sequence[Fault]) -> list[Fault]:
    return parse_faults(spec) if isinstance(spec, str) else list(spec)


def fault_events(
    spec: str | Sequence[Fault], seed: int = 0, *, watch: FaultWatch | None = None
) -> list[Event]:
    """The ``(t, action(rig))`` events of ``run_sim_mission`` that start and end each fault (t in s
    after the mission start). ``seed`` seeds the faults' random draws (which CAN frames are lost);
    a ``watch`` is told when each fault starts and ends."""
    events: list[Event] = []
    for i, fault in enumerate(_faults(spec)):
        kind = FAULTS[fault.name]

        def start(rig: SimRig, kind: FaultKind = kind, fault: Fault = fault, i: int = i) -> None:
            kind.start(rig, fault, seed * 1000 + i)
            if watch is not None:
                watch.started(i, rig.now())
                if kind.end is None:  # over as it happens (a stall is over when its step returns)
                    watch.ended(i, rig.now() + fault.duration_s)

        events.append((fault.at_s, start))
        end = kind.end
        if end is not None and math.isfinite(fault.end_s):

            def stop(rig: SimRig, end: Action = end, i: int = i) -> None:
                end(rig)
                if watch is not None:
                    watch.ended(i, rig.now())

            events.append((fault.end_s, stop))
    return sorted(events, key=lambda e: e[0])


# ------------------------------------------------------------------------------ what happened


@dataclass(slots=True)
class FaultRecord:
    """What the robot did about one fault (simulated times of the rig clock; None: it did not)."""

    fault: Fault
    started: float | None = None
    ended: float | None = None
    reported: float | None = None
    report: str = ""  # the navigator's reason: the fault it entered, or the replan
    faulted: bool = False  # the report is the navigator entering fault (not a replan)
    stopped: float | None = None  # both wheels standing, at or after the start
    moving: float | None = None  # a wheel turning again after the end

    def line(self) -> str:
        f = self.fault
        if self.started is None:
            return f"{f.name}: not injected (the mission ended at {f.at_s:g} s or before)"

        def at(t: float | None) -> str:
            return "-" if t is None or self.started is None else f"{t:.1f} s (+{t - self.started:.1f})"

        parts = [f"{f.name} at {self.started:.1f} s"]
        parts.append(f"reported {at(self.reported)}: {self.report}" if self.reported is not None
                     else "not reported as a fault")
        if self.faulted and self.stopped is not None:  # else a stand is the policy's, not the fault's
            parts.append(f"wheels stopped {at(self.stopped)}")
        if FAULTS[f.name].end is not None:
            parts.append(f"cleared {at(self.ended)}" if self.ended is not None else "never cleared")
        if self.faulted and self.moving is not None:
            parts.append(f"moving again {at(self.moving)}")
        return ", ".join(parts)


class FaultWatch:
    """Follows a mission with faults: ``fault_events(..., watch=w)`` and ``run_sim_mission(probe=
    w.probe)``, then ``w.finish(result)``. ``say`` gets a line as each fault starts and ends."""

    def __init__(self, spec: str | Sequence[Fault], say: Callable[[str], None] | None = None) -> None:
        self.records = [FaultRecord(f) for f in _faults(spec)]
        self._say = say

    def events(self, seed: int = 0) -> list[Event]:
        return fault_events([r.fault for r in self.records], seed, watch=self)

    def started(self, i: int, now: float) -> None:
        rec = self.records[i]
        rec.started = now
        if self._say is not None:
            f = rec.fault
            lasting = "for good" if math.isinf(f.duration_s) else f"for {f.duration_s:g} s"
            self._say(f"[{now:6.1f} s] FAULT {f.name} {lasting}: {FAULTS[f.name].what}")

    def ended(self, i: int, now: float) -> None:
        rec = self.records[i]
        rec.ended = now
        if self._say is not None and FAULTS[rec.fault.name].end is not None:
            self._say(f"[{now:6.1f} s] FAULT {rec.fault.name} cleared")

    def probe(self, rig: SimRig, report: Cycle) -> None:
        """Each cycle: the emulated wheels (ground truth, not what the client believes)."""
        left, right = rig.drives.wheel_speeds()
        speed = max(abs(left), abs(right))
        now = report.now
        for rec in self.records:
            if rec.started is None or now < rec.started:
                continue
            if rec.stopped is None and speed < STOPPED_RAD_S:
                rec.stopped = now
            over = rec.ended is not None and now >= rec.ended
            stood = rec.stopped is not None and now > rec.stopped
            if over and stood and rec.moving is None and speed > MOVING_RAD_S:
                rec.moving = now

    def finish(self, result: MissionResult) -> list[FaultRecord]:
        """Reports from the navigator's transitions: the first fault (or replan, or giving up on a
        fault) from the fault's start until a little after its end."""
        for rec in self.records:
            if rec.started is None:
                continue
            ended = rec.ended if rec.ended is not None else math.inf
            until = ended + FAULTS[rec.fault.name].noticed_within_s
            for t, _src, dst, trigger, reason in result.transitions:
                noticed = dst in ("fault", "replan") or trigger == "fault_timeout"
                if noticed and rec.started - 1e-6 <= t <= until:
                    rec.reported, rec.report, rec.faulted = t, reason, dst != "replan"
                    break
        return sorted(self.records, key=lambda r: math.inf if r.started is None else r.started)
