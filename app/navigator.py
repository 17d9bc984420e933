"""The mission state machine (docs/state-machine.md): what the robot is doing and why.

``Navigator(topomap, cfg).tick(obs, now) -> NavCommand`` once per control cycle. The navigator is
a pure function of its inputs and the timestamps passed in: no threads, no clock, no I/O but the
log. It only *sequences*: RoomNet's estimate says where the robot is, the policy (app.policy)
says whether the current target is identified, reached or lost, and the navigator picks the next
target, replans, or stops. The rules of the paper live where they are computed (m_s, v, C_t in
app.matching / app.policy / app.perception); here they are inputs.

The transitions are one table of data (``TRANSITIONS``) built into a ``transitions.Machine``
(``queued=True``, the navigator is the model). Each tick tries, in table order, the triggers that
leave the current state; a row fires when its guards (predicate methods) pass, and every guard
that passes adds a phrase to the transition's *reason*. Momentary states (``reached``,
``replan``, ``lost``) are left within the same tick, so the control loop only ever sees a steady
state. Every transition is logged with its reason and kept in a bounded history.
"""

from __future__ import annotations

import enum
import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Final, Literal

from transitions import Machine

from app.config import NavigatorConfig
from app.goal import Goal
from app.log import get_logger
from app.perception import RoomEstimate
from app.topomap import NoPath, TopoMap, TransitEdge
from hal.types import Twist

log = get_logger(__name__)

__all__ = [
    "STATES",
    "STATE_COMMANDS",
    "TRANSIENT_STATES",
    "TRANSITIONS",
    "Mode",
    "NavCommand",
    "NavStatus",
    "Navigator",
    "NavigatorError",
    "Observation",
    "Target",
    "TargetReport",
    "TransitionRecord",
    "render_states_markdown",
    "render_table_markdown",
]


class NavigatorError(RuntimeError):
    """A misuse of the navigator (time going backwards) or a bug in the transition table."""


# ------------------------------------------------------------------------------ inputs, outputs


class Mode(enum.StrEnum):
    """What the control loop does with the drives this cycle."""

    STOP = "stop"  # zero velocity (the twist says so)
    ROTATE = "rotate"  # turn in place at the navigator's rate (the twist says so)
    SEEK = "seek"  # the policy steers toward the target (visual twist + avoidance)
    SEARCH = "search"  # the policy's search turn for a target it does not see


@dataclass(frozen=True, slots=True)
class TargetReport:
    """The policy's verdict on one target this cycle (app.policy computes it, the navigator obeys).

    ``target_id`` must be the ``Target.id`` the navigator issued: a verdict about an older target
    is ignored. Transit target: ``identified`` / ``reached`` from ``ScoreTracker`` (identified:
    m_s > m_s0; reached: v < 0 and m_s * C_t < C_o). Goal target: ``reached`` from ``GoalRule``
    (at the goal view). ``searching`` while ``SearchBehaviour`` turns; ``exhausted`` once its full
    scan found nothing (SearchAction.INIT_ROTATE).
    """

    target_id: int
    m_s: float = 0.0
    identified: bool = False
    reached: bool = False
    searching: bool = False
    exhausted: bool = False
    reached_by: str = ""  # which rule said reached (logged with the transition)
    blocked: str = ""  # transit: why its doorway cannot be passed (the navigator routes around it)
    passing: bool = False  # transit: a doorway pass is under way (the leg time-out waits for its end)
    retreating: bool = False  # goal: turned away from its view on purpose, to look again from behind


@dataclass(frozen=True, slots=True)
class Observation:
    """What the control loop measured this cycle, and what the user asked for.

    ``estimate`` is RoomNet's (None until perception has one). ``yaw`` is the odometry heading in
    radians (any wrap; init_rotate counts how far it turned). Faults: ``drive_fault`` (text),
    ``stale`` (names of sensors with no fresh data), ``safety_fault`` (the interlock's own fault,
    e.g. a scanner error). ``safety_stop``: the interlock holds the robot (protective field);
    the navigator's time-outs pause meanwhile, since the robot could not move. Requests: a new
    ``goal``, ``stop`` (pause, goal kept), ``resume`` (after a stop), ``cancel`` (drop the goal).
    """

    estimate: RoomEstimate | None = None
    target: TargetReport | None = None
    yaw: float | None = None
    drive_fault: str | None = None
    stale: tuple[str, ...] = ()
    safety_fault: str | None = None
    safety_stop: bool = False
    looking_back: bool = False  # the camera faces the doorway the robot came in by (it sees the room left)
    # The scanner sees a doorway-wide passage around the robot (``app.openings.in_passage``); None:
    # not known (no scan), and a room off the plan needs only navigator.replan_cycles.
    doorway: bool | None = None
    goal: Goal | None = None
    stop: bool = False
    resume: bool = False
    cancel: bool = False


@dataclass(frozen=True, slots=True)
class Target:
    """What the policy should look for now: an edge's transit set I_r, or the goal view.

    ``id`` is new for every target the navigator issues (even the same edge again), so the
    control loop resets the policy's trackers when it changes. ``images`` are map image ids in
    approach order; for the goal, the map view that confirmed the goal image (the policy may match
    ``Goal.image``, the user's picture, instead).
    """

    id: int
    kind: Literal["transit", "goal"]
    room: str  # the room the robot seeks it from
    images: tuple[str, ...]
    edge: TransitEdge | None = None

    @property
    def name(self) -> str:
        return str(self.edge) if self.edge is not None else f"goal view {self.images[0]} in {self.room}"


@dataclass(frozen=True, slots=True)
class TransitionRecord:
    """One entry of the history: (time, from, to, trigger, reason)."""

    time: float
    source: str
    dest: str
    trigger: str
    reason: str


@dataclass(frozen=True, slots=True)
class NavStatus:
    """The mission as the service reports it."""

    time: float | None  # the last tick's time (None before the first tick)
    state: str
    reason: str  # why the navigator is in this state (the last transition's reason)
    since: float  # when it entered it
    goal: Goal | None
    plan: tuple[TransitEdge, ...]
    leg: int  # index in ``plan`` of the edge being sought; len(plan) on the final approach
    room: str | None  # where the navigator has placed the robot (None before classify)
    target: Target | None
    lost_count: int
    notice: str  # the last request that was refused or ignored, and why ("" if none)

    @property
    def declared_stop(self) -> bool:
        """True once the robot stopped at the goal view on purpose (the mission's success)."""
        return self.state == "goal_reached"

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready form for the service's status socket."""
        return {
            "time": self.time,
            "state": self.state,
            "reason": self.reason,
            "since": self.since,
            "goal": None
            if self.goal is None
            else {"room": self.goal.room, "view": self.goal.view, "score": self.goal.score},
            "plan": [str(e) for e in self.plan],
            "leg": self.leg,
            "room": self.room,
            "target": None
            if self.target is None
            else {"id": self.target.id, "kind": self.target.kind, "name": self.target.name},
            "lost_count": self.lost_count,
            "declared_stop": self.declared_stop,
            "notice": self.notice,
        }


@dataclass(frozen=True, slots=True)
class NavCommand:
    """The navigator's intent for this cycle.

    ``twist`` is set where the navigator decides the motion itself (STOP: zero; ROTATE: turn in
    place); None for SEEK / SEARCH, where the policy steers toward ``target``.
    """

    mode: Mode
    twist: Twist | None
    target: Target | None
    status: NavStatus = field(repr=False)


# ---------------------------------------------------------------------------- the table (data)

STATES: Final = (
    "idle",
    "init_rotate",
    "classify",
    "seek_transit",
    "reached",
    "replan",
    "approach_goal",
    "goal_reached",
    "lost",
    "fault",
    "stopped",
)
TRANSIENT_STATES: Final = ("reached", "replan", "lost")  # left within the tick that enters them
_MOVING: Final = ["init_rotate", "classify", "seek_transit", "approach_goal"]
_STEADY: Final = [s for s in STATES if s not in TRANSIENT_STATES]

# What each steady state commands (docs/state-machine.md renders this).
STATE_COMMANDS: Final[dict[str, tuple[Mode, str]]] = {
    "idle": (Mode.STOP, "no goal; wait for one"),
    "init_rotate": (Mode.ROTATE, "turn in place to fill RoomNet's short and long memories"),
    "classify": (Mode.ROTATE, "keep turning until the belief names one room consistently"),
    "seek_transit": (Mode.SEEK, "the policy steers to the next edge's transit set (SEARCH while it scans)"),
    "reached": (Mode.SEEK, "momentary: the transit is crossed; take the next edge"),
    "replan": (Mode.SEEK, "momentary: Dijkstra from the room the robot is in"),
    "approach_goal": (Mode.SEEK, "in the goal room: the policy steers to the goal view (GoalRule)"),
    "goal_reached": (Mode.STOP, "declared stop at the goal view"),
    "lost": (Mode.ROTATE, "momentary: the target was not found; start again with init_rotate"),
    "fault": (Mode.STOP, "drive fault, stale sensor, interlock fault or a field blocked at init_rotate; "
                         "wait until clear for the hold time"),
    "stopped": (Mode.STOP, "stopped by the user (resume, new goal or cancel) or the mission gave up"),
}

# One row per (trigger, source set, dest). Rows are tried in this order: it is the priority.
# ``dest`` None is an internal transition (the state stays, ``before`` runs, it is logged).
TRANSITIONS: Final[list[dict[str, Any]]] = [
    {"trigger": "stop", "source": [s for s in _STEADY if s != "stopped"], "dest": "stopped",
     "conditions": ["stop_requested"], "before": ["_drop_requests"],
     "doc": "user stop: zero velocity, the goal is kept for resume"},
    {"trigger": "cancel", "source": [s for s in _STEADY if s != "idle"], "dest": "idle",
     "conditions": ["cancel_requested"], "before": ["_drop_requests"],
     "doc": "user cancel: the goal is dropped"},
    {"trigger": "fault", "source": _MOVING, "dest": "fault", "conditions": ["faulted"],
     "doc": "drive fault, stale sensor, interlock fault, or init_rotate held by the interlock's stop "
            "for navigator.blocked_start_s"},
    {"trigger": "recover", "source": "fault", "dest": "init_rotate", "conditions": ["faults_clear"],
     "doc": "every fault clear for navigator.fault_hold_s: start over (the robot may have moved)"},
    {"trigger": "fault_timeout", "source": "fault", "dest": "stopped", "conditions": ["fault_persists"],
     "doc": "a fault not cleared within navigator.fault_timeout_s (a drive that never comes back): give up"},
    {"trigger": "new_goal", "source": ["idle", "stopped"], "dest": "init_rotate",
     "conditions": ["goal_requested"], "before": ["_adopt_goal"],
     "doc": "a goal: rotate first to know the room"},
    {"trigger": "new_goal", "source": ["seek_transit", "approach_goal", "goal_reached"], "dest": "replan",
     "conditions": ["goal_requested"], "before": ["_adopt_goal"],
     "doc": "a new goal while the room is known: plan from it"},
    {"trigger": "new_goal", "source": ["init_rotate", "classify", "fault"], "dest": None,
     "conditions": ["goal_requested"], "before": ["_adopt_goal"],
     "doc": "a new goal before the room is known (or in fault): keep going, plan for it later"},
    {"trigger": "resume", "source": "stopped", "dest": "init_rotate", "conditions": ["resume_requested"],
     "doc": "user resume of the held goal (the robot may have been moved: rotate first)"},
    {"trigger": "rotated", "source": "init_rotate", "dest": "classify", "conditions": ["turn_done"],
     "doc": "turned navigator.init_rotate_deg, or navigator.init_rotate_s passed"},
    {"trigger": "classified", "source": "classify", "dest": "seek_transit",
     "conditions": ["room_known", "path_found"], "before": ["_place_at_evidence", "_adopt_plan"],
     "doc": "the belief names one room for navigator.classify_cycles; Dijkstra to the goal room"},
    {"trigger": "classified", "source": "classify", "dest": "approach_goal",
     "conditions": ["room_known", "in_goal_room"], "before": ["_place_at_evidence", "_adopt_plan"],
     "doc": "the robot is already in the goal room"},
    {"trigger": "classified", "source": "classify", "dest": "stopped",
     "conditions": ["room_known", "no_path"], "before": ["_place_at_evidence"],
     "doc": "no path from that room to the goal room: give up"},
    {"trigger": "classify_timeout", "source": "classify", "dest": "lost",
     "conditions": ["classify_timed_out"],
     "doc": "no consistent room within navigator.classify_timeout_s"},
    {"trigger": "transit_reached", "source": "seek_transit", "dest": "reached",
     "conditions": ["target_reached"],
     "doc": "the policy's reached rule for the transit (v < 0 and m_s * C_t < C_o)"},
    {"trigger": "off_plan", "source": ["seek_transit", "approach_goal"], "dest": "replan",
     "conditions": ["off_the_plan"], "before": ["_place_at_evidence"],
     "doc": "the belief names a room off the plan for navigator.replan_cycles (kidnapped, wrong door); "
            "room_change_cycles with no doorway passed; the room the leg leads to for room_change_cycles"},
    {"trigger": "route_around", "source": "seek_transit", "dest": "replan",
     "conditions": ["doorway_blocked"], "before": ["_block_edge"],
     "doc": "the policy cannot pass the edge's doorway, and another way exists: Dijkstra without that edge"},
    {"trigger": "target_lost", "source": ["seek_transit", "approach_goal"], "dest": "lost",
     "conditions": ["target_missing"],
     "doc": "the policy's search found nothing, or navigator.leg_timeout_s passed (and no doorway pass "
            "is under way)"},
    {"trigger": "next_edge", "source": "reached", "dest": "seek_transit", "conditions": ["edges_left"],
     "doc": "the next edge of the plan"},
    {"trigger": "last_edge", "source": "reached", "dest": "approach_goal", "conditions": ["plan_done"],
     "doc": "the plan is done: the robot is in the goal room"},
    {"trigger": "planned", "source": "replan", "dest": "seek_transit", "conditions": ["path_found"],
     "before": ["_adopt_plan"], "doc": "Dijkstra from the robot's room"},
    {"trigger": "planned", "source": "replan", "dest": "approach_goal", "conditions": ["in_goal_room"],
     "before": ["_adopt_plan"], "doc": "the robot's room is the goal room"},
    {"trigger": "planned", "source": "replan", "dest": "stopped", "conditions": ["no_path"],
     "doc": "no path from the robot's room to the goal room: give up"},
    {"trigger": "goal_view_reached", "source": "approach_goal", "dest": "goal_reached",
     "conditions": ["target_reached"], "doc": "the policy's goal rule holds: declared stop"},
    {"trigger": "retry", "source": "lost", "dest": "init_rotate", "conditions": ["retries_left"],
     "doc": "re-run init_rotate (at most navigator.lost_retries times in a row)"},
    {"trigger": "give_up", "source": "lost", "dest": "stopped", "conditions": ["retries_spent"],
     "doc": "lost too often without reaching a target: stop and say so"},
]  # fmt: skip

_REQUEST_OF: Final = {"stop": "stop", "cancel": "cancel", "new_goal": "goal", "resume": "resume"}
_MACHINE_KEYS: Final = ("trigger", "source", "dest", "conditions", "unless", "before", "after", "prepare")
_EPS: Final = 1e-6  # time sums of 0.1 s ticks fall short by rounding: a limit this close counts as met
_MAX_CHAIN: Final = 8  # transitions in one tick; the longest real chain is 4 (e.g. lost -> init_rotate ...)


def _sources(row: dict[str, Any]) -> list[str]:
    src = row["source"]
    return [src] if isinstance(src, str) else list(src)


def render_table_markdown() -> str:
    """The transition table as Markdown (docs/state-machine.md holds this; a test checks it)."""
    lines = ["| # | trigger | from | to | guards | before | meaning |", "|---|---|---|---|---|---|---|"]
    for i, row in enumerate(TRANSITIONS, 1):
        sources = _sources(row)
        src = "any steady state" if sources == _STEADY else ", ".join(sources)
        if len(sources) == len(_STEADY) - 1:
            (missing,) = set(_STEADY) - set(sources)
            src = f"any steady state but {missing}"
        dest = row["dest"] or "(same: internal)"
        guards = ", ".join(f"`{g}`" for g in row.get("conditions", []))
        before = ", ".join(f"`{b}`" for b in row.get("before", []))
        lines.append(f"| {i} | `{row['trigger']}` | {src} | {dest} | {guards} | {before} | {row['doc']} |")
    return "\n".join(lines)


def render_states_markdown() -> str:
    """What each state commands, as Markdown (docs/state-machine.md holds this; a test checks it)."""
    lines = ["| state | command | what the robot does |", "|---|---|---|"]
    for state in STATES:
        mode, what = STATE_COMMANDS[state]
        command = "(momentary)" if state in TRANSIENT_STATES else mode.value
        lines.append(f"| `{state}` | {command} | {what} |")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------- the machine


class Navigator:
    """The mission state machine over one map. One control loop owns it; not thread-safe.

    transitions.Machine binds a method per trigger (``stop()``, ``cancel()``, ...) and
    ``is_<state>()`` onto its model: drive the navigator through ``tick`` only, which sets up the
    observation the guards read and names the trigger in the history.
    """

    state: str  # set by transitions.Machine (the navigator is its model)

    def __init__(self, topomap: TopoMap, cfg: NavigatorConfig | None = None) -> None:
        self.topomap = topomap
        self._rooms = frozenset(topomap.rooms)
        self.cfg = cfg or NavigatorConfig()
        self.history: deque[TransitionRecord] = deque(maxlen=self.cfg.history)
        self._now = -math.inf
        self._dt = 0.0  # seconds this tick counts for time-outs (0 while the interlock holds the robot)
        self._obs = Observation()
        self._pending: set[str] = set()  # requests of this tick not yet acted on
        self._why: list[str] = []
        self._firing = ""
        self._source = ""
        self._fired = 0
        self._reason = "start"
        self._since = 0.0
        self._notice = ""
        # Mission
        self._goal: Goal | None = None
        self._plan: tuple[TransitEdge, ...] = ()
        self._leg = 0
        self._room: str | None = None
        self._target: Target | None = None
        self._target_seq = 0
        self._lost_count = 0
        self._blocked: set[tuple[str, str]] = set()  # edges whose doorway the policy could not pass
        # Evidence and timers
        self._run_room: str | None = None  # consecutive confident estimates of one room
        self._run_len = 0
        self._run_p = 0.0
        self._run_t0 = -math.inf  # when the current run began
        self._doorway_t = -math.inf  # when the scanner last saw one around the robot
        self._goal_seen_t = -math.inf  # when the goal view last scored goal_m_s_min (approach_goal)
        self._entered = False  # the robot's room was entered through a transit reached (not classify)
        self._entry_confirmed = False  # ... and RoomNet has since named it entry_confirm_cycles in a row
        self._yaw: float | None = None
        self._turned = 0.0  # rad turned since init_rotate began
        self._state_s = 0.0  # active seconds in the current state
        self._leg_s = 0.0  # active seconds on the current target
        self._clear_since: float | None = None  # faults clear since
        self._stop_since: float | None = None  # the interlock's stop held since
        self._machine = Machine(
            model=self,
            states=list(STATES),
            transitions=[
                {**{k: v for k, v in row.items() if k in _MACHINE_KEYS}, "prepare": ["_begin_row"]}
                for row in TRANSITIONS
            ],
            initial="idle",
            queued=True,  # a trigger fired inside a callback runs after the current transition
            auto_transitions=False,
            ignore_invalid_triggers=False,  # tick() fires only triggers valid from the state
            after_state_change=["_record"],
        )
        self._triggers: dict[str, list[str]] = {s: [] for s in STATES}
        for row in TRANSITIONS:
            for s in _sources(row):
                if row["trigger"] not in self._triggers[s]:
                    self._triggers[s].append(row["trigger"])

    # -- the cycle

    def tick(self, obs: Observation, now: float) -> NavCommand:
        """One control cycle: take the observation, make at most a few transitions, say what to do."""
        if not math.isfinite(now) or now < self._now:
            raise NavigatorError(f"tick time {now!r} is before the previous tick ({self._now!r})")
        first = not math.isfinite(self._now)
        self._dt = 0.0 if first or obs.safety_stop else now - self._now
        self._now, self._obs = now, obs
        if first:
            self._since = now
        self._update_evidence(obs)
        self._pending = {name for name in ("goal", "stop", "resume", "cancel") if _requested(obs, name)}
        for _ in range(_MAX_CHAIN):
            if not self._step():
                break
        else:
            log.error("nav_chain_limit", state=self.state, t=now, last=list(self.history)[-_MAX_CHAIN:])
        if self.state in TRANSIENT_STATES:
            raise NavigatorError(f"tick ended in the momentary state {self.state}: no exit row passed")
        for name in sorted(self._pending):
            self._notify(f"{name} request ignored in state {self.state}")
        return self._command()

    def _step(self) -> bool:
        """Fire the first row (in table order) whose guards pass; False when none does."""
        for trigger in self._triggers[self.state]:
            before = self._fired
            self._firing, self._source = trigger, self.state
            self._machine.events[trigger].trigger(self)
            if self._fired > before:
                return True
        return False

    def _update_evidence(self, obs: Observation) -> None:
        est = obs.estimate
        room = self._evidence_room(est)
        if obs.looking_back and room is not None and room == self._left_room():
            room = None  # a look back through the doorway is no evidence of still being in that room
        if room is None:
            self._run_room, self._run_len, self._run_p = None, 0, 0.0
        elif room == self._run_room:
            self._run_len += 1
        else:
            self._run_room, self._run_len, self._run_t0 = room, 1, self._now
        if obs.doorway:
            self._doorway_t = self._now
        report = self._report()
        if (self.state == "approach_goal" and report is not None
                and (report.m_s >= self.cfg.goal_m_s_min or report.retreating)):
            # A retreat from a goal view seen too large turns the camera away from it, and RoomNet
            # reads the room seen from there (warehouse-8 obstacles seed 1 episode 3, in the aisle
            # facing dock-a's doorway: replanned into dock-a and lost its goal, 0.4 m off at 600 s).
            self._goal_seen_t = self._now
        if self._entered and room is not None and room == self._room:
            self._entry_confirmed |= self._run_len >= self.cfg.entry_confirm_cycles
        if est is not None and room is not None:
            self._run_p = float(est.belief[est.room])
        if obs.yaw is not None and math.isfinite(obs.yaw):
            if self._yaw is not None:
                self._turned += abs(math.remainder(obs.yaw - self._yaw, math.tau))  # wrap to (-pi, pi]
            self._yaw = obs.yaw
        self._state_s += self._dt
        self._leg_s += self._dt
        if not obs.safety_stop:
            self._stop_since = None
        elif self._stop_since is None:
            self._stop_since = self._now
        if self._fault_text(obs):
            self._clear_since = None
        elif self._clear_since is None:
            self._clear_since = self._now

    def _evidence_room(self, est: RoomEstimate | None) -> str | None:
        """The room this estimate is evidence of: confident, not in a doorway, a room of the map."""
        if est is None or est.transit_p >= self.cfg.transit_max:
            return None
        if float(est.belief[est.room]) < self.cfg.belief_min:
            return None
        return est.room_name if est.room_name in self._rooms else None

    # -- callbacks

    def _begin_row(self) -> None:
        self._why = []  # each row's guards explain themselves afresh

    def _record(self) -> None:
        self._fired += 1
        self._pending.discard(_REQUEST_OF.get(self._firing, ""))  # a request is acted on once
        reason = "; ".join(self._why) or self._firing
        dest = self.state
        self._reason = reason
        if dest != self._source:
            self._since = self._now
            self._state_s = 0.0
        self.history.append(TransitionRecord(self._now, self._source, dest, self._firing, reason))
        log.info(
            "nav_transition",
            source=self._source,
            dest=dest,
            trigger=self._firing,
            reason=reason,
            t=self._now,
            goal_room=self._goal.room if self._goal else None,
            room=self._room,
        )

    def _drop_requests(self) -> None:
        # A stop or cancel outranks whatever else came in the same cycle.
        dropped = sorted(self._pending - {"stop", "cancel"})
        if dropped:
            self._notify(f"{', '.join(dropped)} request dropped: {self._firing} came in the same cycle")
        self._pending.clear()

    @property
    def goal(self) -> Goal | None:
        """The goal being pursued (None when idle or cancelled)."""
        return self._goal

    def _adopt_goal(self) -> None:
        self._goal = self._obs.goal
        self._lost_count = 0
        self._blocked = set()  # a new mission tries every doorway again

    def _block_edge(self) -> None:
        assert self._target is not None and self._target.edge is not None
        self._blocked.add((self._target.edge.src, self._target.edge.dst))

    def _place_at_evidence(self) -> None:
        self._room = self._run_room
        self._entered = False  # RoomNet's word for where the robot is, no doorway passed into it
        self._entry_confirmed = False

    def _adopt_plan(self) -> None:
        plan = self._plan_for(self._plan_from())
        assert not isinstance(plan, NoPath)  # the guard that let this row fire checked it
        self._plan, self._leg = tuple(plan), 0

    def on_enter_idle(self) -> None:
        self._goal, self._plan, self._target, self._leg = None, (), None, 0

    def on_enter_init_rotate(self) -> None:
        self._turned = 0.0
        self._entered = False
        self._entry_confirmed = False
        self._plan, self._target, self._leg = (), None, 0

    def on_enter_seek_transit(self) -> None:
        edge = self._plan[self._leg]
        self._new_target(Target(self._next_id(), "transit", edge.src, edge.transit, edge))

    def on_enter_reached(self) -> None:
        self._room = self._plan[self._leg].dst
        self._entered = True  # through the transit's doorway, by the policy's reached rule
        self._entry_confirmed = False
        self._leg += 1
        self._lost_count = 0

    def on_enter_approach_goal(self) -> None:
        assert self._goal is not None
        self._room = self._goal.room
        self._new_target(Target(self._next_id(), "goal", self._goal.room, (self._goal.view,)))

    def on_enter_goal_reached(self) -> None:
        self._target = None
        self._lost_count = 0
        assert self._goal is not None
        log.info("goal_reached", room=self._goal.room, view=self._goal.view, t=self._now)

    def on_enter_lost(self) -> None:
        self._lost_count += 1
        self._target = None

    def on_enter_fault(self) -> None:
        self._target = None

    def on_enter_stopped(self) -> None:
        self._target = None

    def _new_target(self, target: Target) -> None:
        self._target = target
        self._leg_s = 0.0

    def _next_id(self) -> int:
        self._target_seq += 1
        return self._target_seq

    def _notify(self, text: str) -> None:
        self._notice = text
        log.warning("nav_request", notice=text, state=self.state, t=self._now)

    # -- guards (predicates; a passing guard says why)

    def _because(self, text: str) -> bool:
        self._why.append(text)
        return True

    def stop_requested(self) -> bool:
        return "stop" in self._pending and self._because("user stop")

    def cancel_requested(self) -> bool:
        return "cancel" in self._pending and self._because("user cancel")

    def resume_requested(self) -> bool:
        if "resume" not in self._pending:
            return False
        if self._goal is None:
            self._pending.discard("resume")
            self._notify("resume refused: no goal to resume")
            return False
        return self._because(f"user resume (goal room {self._goal.room})")

    def goal_requested(self) -> bool:
        goal = self._obs.goal
        if "goal" not in self._pending or goal is None:
            return False
        if goal.room not in self._rooms:
            self._pending.discard("goal")
            rooms = ", ".join(self.topomap.rooms)
            self._notify(f"goal refused: room {goal.room!r} is not in the map ({rooms})")
            return False
        return self._because(f"new goal: room {goal.room}, view {goal.view} (m_s {goal.score:.2f})")

    def faulted(self) -> bool:
        text = self._fault_text(self._obs)
        return bool(text) and self._because(text)

    def faults_clear(self) -> bool:
        if self._clear_since is None or self._now - self._clear_since < self.cfg.fault_hold_s - _EPS:
            return False
        return self._because(f"faults clear for {self._now - self._clear_since:.1f} s")

    def fault_persists(self) -> bool:
        held = self._now - self._since  # wall time in fault: the interlock's stop does not pause it
        if held < self.cfg.fault_timeout_s - _EPS:
            return False
        text = self._fault_text(self._obs) or "faults not clear for the hold time"
        return self._because(f"fault not cleared in {held:.0f} s ({text}): giving up")

    def turn_done(self) -> bool:
        deg = math.degrees(self._turned)
        if deg >= self.cfg.init_rotate_deg - _EPS or self._state_s >= self.cfg.init_rotate_s - _EPS:
            return self._because(f"turned {deg:.0f} deg in {self._state_s:.1f} s")
        return False

    def room_known(self) -> bool:
        if self._run_room is None or self._run_len < self.cfg.classify_cycles:
            return False
        return self._because(self._run_text())

    def path_found(self) -> bool:
        plan = self._plan_for(self._plan_from())
        if isinstance(plan, NoPath) or not plan:
            return False
        return self._because("plan " + ", ".join(map(str, plan)))

    def in_goal_room(self) -> bool:
        room = self._plan_from()
        in_it = self._goal is not None and room == self._goal.room
        return in_it and self._because(f"in the goal room {room}")

    def no_path(self) -> bool:
        plan = self._plan_for(self._plan_from())
        return isinstance(plan, NoPath) and self._because(str(plan))

    def classify_timed_out(self) -> bool:
        if self._state_s < self.cfg.classify_timeout_s - _EPS:
            return False
        return self._because(f"no consistent room after {self._state_s:.1f} s of classify")

    def target_reached(self) -> bool:
        report = self._report()
        if report is None or not report.reached or self._target is None:
            return False
        by = f"{report.reached_by}, " if report.reached_by else ""
        return self._because(f"policy: {self._target.name} reached ({by}m_s {report.m_s:.3f})")

    def off_the_plan(self) -> bool:
        room = self._run_room
        if room is None or self._run_len < self.cfg.replan_cycles:
            return False
        if room in self._on_plan_rooms():
            return self._ahead_of_the_plan(room)
        left = room == self._left_room()
        if left and self._entry_confirmed and self._run_len < self.cfg.room_change_cycles:
            # RoomNet named the room entered steadily after the crossing: the crossing was real, and
            # the room left, named again, is a misread like any other (warehouse-8 base episode 18
            # read archive for 3 s, 66 s and 12 m into storage, replanned, and sought an archive ->
            # storage transit in storage until the time-out) or a long way back through the door.
            return False
        if left and self._run_len < self.cfg.left_room_cycles:
            return False  # after the grace, longer than a look back through the door: still in it
        goal_seen = self.state == "approach_goal" and self._now - self._goal_seen_t <= self.cfg.goal_sight_s
        if goal_seen and self._run_len < self.cfg.room_change_cycles:
            # The goal room's own view scores goal_m_s_min against the goal picture: matching says the
            # robot is in the goal room, whatever RoomNet reads from there (warehouse-4 base episode
            # 19, closing in on a goal view seen too large, stood in the doorway it came in by,
            # RoomNet read the room behind, and the robot replanned and never found that doorway
            # again; in its replay the view had been lost, m_s 0.03, before the replan: a guard
            # for the case with the view still in sight, not the fix of that episode, GOAL_BACK_M).
            return False
        through_door = self._doorway_t >= self._run_t0 - self.cfg.doorway_grace_s
        reported = self._obs.doorway is not None  # the control loop reports doorways
        gated = reported and self._entered and not left and not through_door
        if gated and self._run_len < self.cfg.room_change_cycles:
            # In a room the robot entered through a doorway, and no doorway passed since before the
            # belief turned: RoomNet misreads the room (a box new to the scene filling the view:
            # warehouse-4 obstacles episode 6 read storage for 9.7 s in packing and replanned off
            # its goal), or the robot was carried; only a long run says which. (A room known from
            # classify alone is RoomNet's word against RoomNet's: corrected at replan_cycles.)
            return False
        where = f"{self._target.name}" if self._target is not None else "the plan"
        door = ", no doorway passed" if gated else ""
        return self._because(f"{self._run_text()}, off {where}{door}")

    def _ahead_of_the_plan(self, room: str) -> bool:
        """The belief names the room the transit sought leads to, for room_change_cycles: the robot
        is in it already (the room the leg began in was a misread, or the doorway was crossed
        unseen), and seeking the way into it from there goes nowhere. RoomNet sees that room
        through its doorway before the crossing, but not for that long. (Warehouse-8 obstacles
        episode 8: in the aisle, a 3 s read of dock-b replanned from there; RoomNet then read the
        aisle for 58 s while the robot sought dock-b -> aisle, until the leg's 180 s time-out.)
        Not while a doorway pass is under way: its own rules say when it is through. Threading a
        half-blocked doorway, the robot stands in it facing the next room for longer than that
        (warehouse-4 obstacles seed 1 episode 8: 15 s, 0.9 m short of the dock doorway's plane,
        replanned from the dock and sought the dock's exit from storage)."""
        target = self._target
        if (target is None or target.kind != "transit" or room == target.room
                or self._run_len < self.cfg.room_change_cycles):
            return False
        report = self._report()
        if report is not None and report.passing:
            return False
        return self._because(f"{self._run_text()}, ahead of {target.name}")

    def _run_text(self) -> str:
        return f"belief: {self._run_room} (p={self._run_p:.2f}) for {self._run_len} cycles"

    def doorway_blocked(self) -> bool:
        report = self._report()
        target = self._target
        if report is None or not report.blocked or target is None or target.edge is None:
            return False
        key = (target.edge.src, target.edge.dst)
        around = self._plan_avoiding(self._room, self._blocked | {key})
        if isinstance(around, NoPath):
            return False  # no other way: keep trying this doorway (the leg time-out still applies)
        route = ", ".join(str(e) for e in around)
        return self._because(f"policy: {target.name} not passable ({report.blocked}); around it: {route}")

    def target_missing(self) -> bool:
        report = self._report()
        name = self._target.name if self._target is not None else "target"
        if report is not None and report.exhausted:
            return self._because(f"policy: search found no {name}")
        # Not in the middle of a doorway pass (it has its own time-out, and it ends in the next room
        # or is abandoned): warehouse-4 obstacles 14's leg ran out 0.3 m before the end of its pass
        # through the dock-storage doorway, and the look round that followed turned the robot in
        # the doorway until it stood wedged against the jamb and the box beside it, to 400 s.
        passing = report is not None and report.passing
        if self._leg_s >= self.cfg.leg_timeout_s - _EPS and not passing:
            return self._because(f"{name} not reached in {self._leg_s:.0f} s")
        return False

    def edges_left(self) -> bool:
        return self._leg < len(self._plan) and self._because(f"next {self._plan[self._leg]}")

    def plan_done(self) -> bool:
        return self._leg >= len(self._plan) and self._because(f"plan done: in the goal room {self._room}")

    def retries_left(self) -> bool:
        n, limit = self._lost_count, self.cfg.lost_retries
        return n <= limit and self._because(f"retry {n} of {limit}")

    def retries_spent(self) -> bool:
        n = self._lost_count
        return n > self.cfg.lost_retries and self._because(f"lost {n} times, no target reached: giving up")

    # -- helpers of the guards

    def _fault_text(self, obs: Observation) -> str:
        parts = []
        if obs.drive_fault:
            parts.append(f"drive fault: {obs.drive_fault}")
        if obs.stale:
            parts.append(f"stale: {', '.join(obs.stale)}")
        if obs.safety_fault:
            parts.append(f"interlock fault: {obs.safety_fault}")
        # A robot set down with something inside its protective field cannot turn: the interlock
        # holds its stop and init_rotate would wait for ever with nothing said (warehouse-4
        # obstacles seed 1 episode 17 stood 400 s 0.74 m before a box). Said as a fault, with
        # what to do; in fault the stop still held keeps it (the other states' stops are brief).
        held = self._now - self._stop_since if self._stop_since is not None else 0.0
        if self.state in ("init_rotate", "fault") and held >= self.cfg.blocked_start_s - _EPS:
            parts.append(f"the interlock has held its stop {held:.0f} s turning in place: something is "
                         "inside the protective field; clear it or move the robot")
        return "; ".join(parts)

    def _report(self) -> TargetReport | None:
        """The policy's verdict, if it is about the current target."""
        report = self._obs.target
        if report is None or self._target is None or report.target_id != self._target.id:
            return None
        return report

    def _plan_from(self) -> str | None:
        # classify plans from the room the evidence names; replan from where the robot was placed.
        return self._run_room if self.state == "classify" else self._room

    def _plan_for(self, room: str | None) -> list[TransitEdge] | NoPath:
        """Dijkstra without the blocked edges; with them when there is no other way (a doorway
        blocked a while ago may be clear again: better to try it than to give up)."""
        plan = self._plan_avoiding(room, self._blocked)
        return self._plan_avoiding(room, set()) if isinstance(plan, NoPath) and self._blocked else plan

    def _plan_avoiding(self, room: str | None, blocked: set[tuple[str, str]]) -> list[TransitEdge] | NoPath:
        if room is None or self._goal is None:
            return NoPath(str(room), self._goal.room if self._goal else "?", [])
        try:
            return self.topomap.plan(room, self._goal.room, avoid=blocked)
        except NoPath as exc:
            return exc

    def _on_plan_rooms(self) -> set[str]:
        """Rooms the belief may name without a replan: where the robot seeks from, where the
        target leads, and for ``left_room_grace_s`` into the leg the room just left (RoomNet lags
        the policy's reached rule). Seen steadily after that, the room just left means the
        "reached" was false (a doorway-like gap called passed): replan from where the robot is."""
        rooms: set[str] = set()
        if self._target is not None:
            rooms.add(self._target.room)
        if self._leg < len(self._plan):
            rooms.add(self._plan[self._leg].dst)
        left = self._left_room()
        if left is not None and self._leg_s < self.cfg.left_room_grace_s - _EPS:
            rooms.add(left)
        return rooms

    def _left_room(self) -> str | None:
        """The room the last reached transit led out of (None on the first leg)."""
        return self._plan[self._leg - 1].src if 0 < self._leg <= len(self._plan) else None

    # -- outputs

    def _command(self) -> NavCommand:
        mode, _ = STATE_COMMANDS[self.state]
        twist: Twist | None = None
        if mode is Mode.STOP:
            twist = Twist(0.0, 0.0)
        elif mode is Mode.ROTATE:
            twist = Twist(0.0, self.cfg.rotate_rad_s)
        else:
            report = self._report()
            if report is not None and report.searching:
                mode = Mode.SEARCH
        return NavCommand(mode, twist, self._target, self.status)

    @property
    def status(self) -> NavStatus:
        return NavStatus(
            time=self._now if math.isfinite(self._now) else None,
            state=self.state,
            reason=self._reason,
            since=self._since,
            goal=self._goal,
            plan=self._plan,
            leg=self._leg,
            room=self._room,
            target=self._target,
            lost_count=self._lost_count,
            notice=self._notice,
        )

    @property
    def mission_goal(self) -> Goal | None:
        return self._goal

    @property
    def plan(self) -> Sequence[TransitEdge]:
        return self._plan


def _requested(obs: Observation, name: str) -> bool:
    return obs.goal is not None if name == "goal" else bool(getattr(obs, name))
