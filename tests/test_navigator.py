"""The mission state machine from scripted observations: no simulator, no threads, no sleeps.

Every row of the transition table (for every source state) has a scenario here that reaches the
source state and then fires exactly that row; a new row without a scenario fails
``test_every_transition``. The other tests walk whole missions: the plan and its targets, a
kidnapping into a room off the plan, faults and recovery, stop / resume / cancel, lost and
retries, and what the history and the log say.

The test site: dock - aisle - office, storage off the aisle, and a vault that can be entered
from the aisle but not left (for "no path")::

    dock <-> aisle <-> office
               ^
    storage <--+--> vault (one way in)
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import structlog

from app.config import NavigatorConfig
from app.goal import Goal
from app.navigator import (
    STATES,
    TRANSIENT_STATES,
    TRANSITIONS,
    Mode,
    NavCommand,
    Navigator,
    NavigatorError,
    Observation,
    TargetReport,
    render_states_markdown,
    render_table_markdown,
)
from app.perception import RoomEstimate
from app.topomap import CameraModel, MapImage, Room, RoomGraph, TopoMap, TransitEdge
from hal.types import Twist

REPO = Path(__file__).resolve().parent.parent
ROOMS = ("dock", "aisle", "office", "storage", "vault")
EDGES = [
    ("dock", "aisle", 10.0),
    ("aisle", "dock", 10.0),
    ("aisle", "office", 8.0),
    ("office", "aisle", 8.0),
    ("aisle", "storage", 6.0),
    ("storage", "aisle", 6.0),
    ("aisle", "vault", 5.0),  # no way back: from the vault nothing is reachable
    ("dock", "storage", 20.0),  # the long way round (a blocked dock->aisle doorway)
]
CFG = NavigatorConfig(
    init_rotate_deg=360.0,
    init_rotate_s=5.0,
    rotate_rad_s=0.5,
    classify_cycles=3,
    classify_timeout_s=3.0,
    replan_cycles=4,
    leg_timeout_s=30.0,
    lost_retries=2,
    fault_hold_s=1.0,
    fault_timeout_s=5.0,
    history=64,
)
DT = 0.1


def _image(image_id: str, room: str) -> MapImage:
    return MapImage(image_id, f"images/{image_id}.png", "", room, 0.0, "drive.mcap", 320, 240, 400, 100.0)


def _site() -> TopoMap:
    images = {f"ex_{r}": _image(f"ex_{r}", r) for r in ROOMS}
    edges = []
    for src, dst, cost in EDGES:
        ids = (f"t_{src}_{dst}_0", f"t_{src}_{dst}_1")
        images.update({i: _image(i, src) for i in ids})
        edges.append(TransitEdge(src, dst, ids, cost))
    graph = RoomGraph(
        camera=CameraModel(320, 240, 267.7, 269.6, 160.0, 120.0),
        rooms=tuple(Room(r, (f"ex_{r}",)) for r in ROOMS),
        edges=tuple(edges),
        images=images,
    )
    return TopoMap(graph)


SITE = _site()


def goal(room: str = "office") -> Goal:
    return Goal(room, f"ex_{room}", 0.42, "map image")


def estimate(room: str, p: float = 0.95, transit: float = 0.02) -> RoomEstimate:
    """RoomNet saying ``room`` with belief ``p`` (the rest spread over the other rooms)."""
    i = ROOMS.index(room)
    belief = np.full(len(ROOMS), (1.0 - p) / (len(ROOMS) - 1))
    belief[i] = p
    probs = np.append(belief * (1.0 - transit), transit).astype(np.float32)
    return RoomEstimate(0.0, probs, belief, i, room, 8.0, transit, {})


class Sim:
    """A navigator fed scripted observations at 10 Hz."""

    def __init__(self, cfg: NavigatorConfig = CFG, site: TopoMap = SITE) -> None:
        self.nav = Navigator(site, cfg)
        self.t = 0.0
        self.yaw = 0.0
        self.cmd: NavCommand | None = None

    @property
    def state(self) -> str:
        return self.nav.state

    def tick(self, dt: float = DT, **obs: Any) -> NavCommand:
        self.t += dt
        self.cmd = self.nav.tick(Observation(**obs), self.t)
        return self.cmd

    def report(self, **kw: Any) -> TargetReport:
        target = self.nav.status.target
        assert target is not None, f"no target in state {self.state}"
        return TargetReport(target.id, **kw)

    # -- reaching states

    def to_init_rotate(self, g: Goal | None = None) -> None:
        self.tick(goal=g or goal())
        assert self.state == "init_rotate"

    def to_classify(self, g: Goal | None = None) -> None:
        self.to_init_rotate(g)
        self.tick(yaw=self.yaw)  # the first heading: turns count from here
        for _ in range(4):  # 4 x 100 deg
            self.yaw += math.radians(100.0)
            self.tick(yaw=self.yaw)
        assert self.state == "classify"

    def to_seek(self, room: str = "dock", g: Goal | None = None) -> None:
        self.to_classify(g)
        for _ in range(CFG.classify_cycles):
            self.tick(estimate=estimate(room))
        assert self.state == "seek_transit", self.nav.status

    def reach(self, room: str) -> None:
        """The policy says the current transit is reached; RoomNet still says the room left."""
        self.tick(estimate=estimate(room), target=self.report(m_s=0.05, identified=True, reached=True))

    def to_approach(self) -> None:
        self.to_seek("dock")
        self.reach("dock")
        self.reach("aisle")
        assert self.state == "approach_goal"

    def to_goal_reached(self) -> None:
        self.to_approach()
        self.tick(estimate=estimate("office"), target=self.report(m_s=0.4, identified=True, reached=True))
        assert self.state == "goal_reached"

    def to_fault(self) -> None:
        self.to_seek()
        self.tick(drive_fault="left wheel: overcurrent")
        assert self.state == "fault"

    def to_stopped(self) -> None:
        self.to_seek()
        self.tick(stop=True)
        assert self.state == "stopped"

    def kidnap(self, room: str) -> None:
        for _ in range(CFG.replan_cycles):
            self.tick(estimate=estimate(room))


REACH: dict[str, Callable[[Sim], None]] = {
    "idle": lambda s: None,
    "init_rotate": Sim.to_init_rotate,
    "classify": Sim.to_classify,
    "seek_transit": Sim.to_seek,
    "approach_goal": Sim.to_approach,
    "goal_reached": Sim.to_goal_reached,
    "fault": Sim.to_fault,
    "stopped": Sim.to_stopped,
}


def _lose(s: Sim) -> None:
    s.tick(target=s.report(searching=True, exhausted=True))


def _give_up(s: Sim) -> None:
    s.to_seek()
    for _ in range(CFG.lost_retries):  # each loss rotates again and comes back to seek_transit
        _lose(s)
        assert s.state == "init_rotate"
        for _ in range(4):
            s.yaw += math.radians(100.0)
            s.tick(yaw=s.yaw)
        for _ in range(CFG.classify_cycles):
            s.tick(estimate=estimate("dock"))
        assert s.state == "seek_transit"


def _to_last_edge(s: Sim) -> None:
    s.to_seek()
    s.reach("dock")


# (trigger, source, dest) -> (reach the source, fire the row). dest None: an internal transition.
# What the two callables return (a command, a list of them) is ignored.
Scenario = tuple[Callable[[Sim], object], Callable[[Sim], object]]
SCENARIOS: dict[tuple[str, str, str | None], Scenario] = {}
for _state, _reach in REACH.items():
    if _state != "stopped":
        SCENARIOS["stop", _state, "stopped"] = (_reach, lambda s: s.tick(stop=True))
    if _state != "idle":
        SCENARIOS["cancel", _state, "idle"] = (_reach, lambda s: s.tick(cancel=True))
for _state in ("init_rotate", "classify", "seek_transit", "approach_goal"):
    SCENARIOS["fault", _state, "fault"] = (REACH[_state], lambda s: s.tick(stale=("camera",)))
for _state in ("idle", "stopped"):
    SCENARIOS["new_goal", _state, "init_rotate"] = (REACH[_state], lambda s: s.tick(goal=goal("storage")))
for _state in ("seek_transit", "approach_goal", "goal_reached"):
    SCENARIOS["new_goal", _state, "replan"] = (REACH[_state], lambda s: s.tick(goal=goal("storage")))
for _state in ("init_rotate", "classify", "fault"):
    SCENARIOS["new_goal", _state, None] = (REACH[_state], lambda s: s.tick(goal=goal("storage")))
for _state in ("seek_transit", "approach_goal"):
    SCENARIOS["off_plan", _state, "replan"] = (REACH[_state], lambda s: s.kidnap("storage"))
    SCENARIOS["target_lost", _state, "lost"] = (REACH[_state], _lose)
SCENARIOS.update(
    {
        ("recover", "fault", "init_rotate"): (Sim.to_fault, lambda s: [s.tick() for _ in range(12)]),
        ("fault_timeout", "fault", "stopped"): (
            Sim.to_fault,
            lambda s: [s.tick(drive_fault="left wheel: overcurrent") for _ in range(50)],
        ),
        ("resume", "stopped", "init_rotate"): (Sim.to_stopped, lambda s: s.tick(resume=True)),
        ("rotated", "init_rotate", "classify"): (
            Sim.to_init_rotate,
            lambda s: [s.tick(yaw=math.radians(a)) for a in (0, 120, 240, 360)],
        ),
        ("classified", "classify", "seek_transit"): (
            Sim.to_classify,
            lambda s: [s.tick(estimate=estimate("dock")) for _ in range(3)],
        ),
        ("classified", "classify", "approach_goal"): (
            Sim.to_classify,
            lambda s: [s.tick(estimate=estimate("office")) for _ in range(3)],
        ),
        ("classified", "classify", "stopped"): (
            Sim.to_classify,
            lambda s: [s.tick(estimate=estimate("vault")) for _ in range(3)],
        ),
        ("classify_timeout", "classify", "lost"): (Sim.to_classify, lambda s: [s.tick() for _ in range(31)]),
        ("transit_reached", "seek_transit", "reached"): (Sim.to_seek, lambda s: s.reach("dock")),
        ("next_edge", "reached", "seek_transit"): (Sim.to_seek, lambda s: s.reach("dock")),
        ("last_edge", "reached", "approach_goal"): (_to_last_edge, lambda s: s.reach("aisle")),
        ("planned", "replan", "seek_transit"): (Sim.to_seek, lambda s: s.kidnap("storage")),
        ("planned", "replan", "approach_goal"): (Sim.to_seek, lambda s: s.kidnap("office")),
        ("planned", "replan", "stopped"): (Sim.to_seek, lambda s: s.kidnap("vault")),
        ("goal_view_reached", "approach_goal", "goal_reached"): (
            Sim.to_approach,
            lambda s: s.tick(target=s.report(m_s=0.4, identified=True, reached=True)),
        ),
        ("route_around", "seek_transit", "replan"): (
            Sim.to_seek,
            lambda s: s.tick(target=s.report(blocked="2 passes abandoned")),
        ),
        ("retry", "lost", "init_rotate"): (Sim.to_seek, _lose),
        ("give_up", "lost", "stopped"): (_give_up, _lose),
    }
)


def _rows() -> list[tuple[str, str, str | None]]:
    out: list[tuple[str, str, str | None]] = []
    for row in TRANSITIONS:
        sources = [row["source"]] if isinstance(row["source"], str) else row["source"]
        out.extend((row["trigger"], src, row["dest"]) for src in sources)
    return out


@pytest.mark.parametrize("key", _rows(), ids=lambda k: f"{k[0]}:{k[1]}->{k[2] or 'same'}")
def test_every_transition(key: tuple[str, str, str | None]) -> None:
    trigger, source, dest = key
    assert key in SCENARIOS, f"transition {trigger}: {source} -> {dest} has no scenario in this test"
    reach, fire = SCENARIOS[key]
    sim = Sim()
    reach(sim)
    if source not in TRANSIENT_STATES:
        assert sim.state == source
    before = len(sim.nav.history)
    fire(sim)
    new = list(sim.nav.history)[before:]
    hits = [r for r in new if (r.trigger, r.source, r.dest) == (trigger, source, dest or source)]
    assert hits, f"expected {trigger}: {source} -> {dest}; got {[(r.trigger, r.source, r.dest) for r in new]}"
    assert all(r.reason for r in new)
    assert sim.state not in TRANSIENT_STATES


def test_scenarios_cover_only_real_rows() -> None:
    assert set(SCENARIOS) == set(_rows())


def test_the_table_is_data_built_into_a_queued_machine() -> None:
    nav = Navigator(SITE, CFG)
    machine = nav._machine
    assert machine.has_queue
    assert set(machine.states) == set(STATES)
    for row in TRANSITIONS:
        assert set(row) <= {"trigger", "source", "dest", "conditions", "before", "doc"}
        assert row["conditions"], f"row {row['trigger']} has no guard: every transition must say why"
        for name in row["conditions"] + row.get("before", []):
            assert callable(getattr(nav, name)), name
    # The momentary states can always be left: their rows' guards are complementary.
    assert {r["trigger"] for r in TRANSITIONS if "reached" in r["source"]} == {"next_edge", "last_edge"}


# ------------------------------------------------------------------------------- whole missions


def test_a_mission_from_start_up_to_the_declared_stop() -> None:
    sim = Sim()
    cmd: NavCommand | None  # also holds sim.cmd below, which is None before the first tick
    cmd = sim.tick()
    assert (sim.state, cmd.mode, cmd.twist) == ("idle", Mode.STOP, Twist(0.0, 0.0))
    sim.to_init_rotate()
    cmd = sim.tick(yaw=0.0)
    assert cmd.mode is Mode.ROTATE and cmd.twist == Twist(0.0, CFG.rotate_rad_s)
    for a in (100, 200, 300):
        sim.tick(yaw=math.radians(a))
    assert sim.state == "init_rotate"
    cmd = sim.tick(yaw=math.radians(365), estimate=estimate("dock"))
    assert sim.state == "classify" and cmd.mode is Mode.ROTATE
    sim.tick(estimate=estimate("dock"))
    cmd = sim.tick(estimate=estimate("dock"))  # the third consecutive one: classify_cycles
    assert sim.state == "seek_transit"
    st = cmd.status
    assert [str(e) for e in st.plan] == ["dock->aisle", "aisle->office"]
    assert st.room == "dock" and st.leg == 0
    assert cmd.mode is Mode.SEEK and cmd.twist is None  # the policy steers
    assert cmd.target is not None and cmd.target.edge == SITE.edge("dock", "aisle")
    assert cmd.target.images == SITE.edge("dock", "aisle").transit and cmd.target.kind == "transit"
    first = cmd.target.id

    sim.tick(estimate=estimate("dock"), target=sim.report(m_s=0.3, identified=True))
    assert sim.state == "seek_transit"
    cmd = sim.tick(estimate=estimate("dock"), target=sim.report(m_s=0.05, identified=True, reached=True))
    assert sim.state == "seek_transit" and cmd.status.room == "aisle" and cmd.status.leg == 1
    assert cmd.target is not None and str(cmd.target.edge) == "aisle->office" and cmd.target.id != first

    sim.reach("aisle")
    cmd = sim.cmd
    assert cmd is not None and sim.state == "approach_goal" and cmd.mode is Mode.SEEK
    assert cmd.target is not None and cmd.target.kind == "goal" and cmd.target.images == ("ex_office",)
    assert cmd.status.room == "office" and cmd.status.leg == 2

    cmd = sim.tick(estimate=estimate("office"), target=sim.report(m_s=0.4, identified=True, reached=True))
    assert sim.state == "goal_reached"
    assert cmd.status.declared_stop and cmd.mode is Mode.STOP and cmd.twist == Twist(0.0, 0.0)
    assert cmd.target is None
    states = [r.dest for r in sim.nav.history]
    assert states == [
        "init_rotate", "classify", "seek_transit", "reached", "seek_transit", "reached",
        "approach_goal", "goal_reached",
    ]  # fmt: skip
    # Stays stopped whatever the policy says next.
    sim.tick(estimate=estimate("office"), target=TargetReport(999, reached=True, exhausted=True))
    assert sim.state == "goal_reached" and sim.cmd is not None and sim.cmd.status.declared_stop


def test_a_robot_starting_in_the_goal_room_approaches_the_goal_view_at_once() -> None:
    sim = Sim()
    sim.to_classify(goal("dock"))
    for _ in range(3):
        cmd = sim.tick(estimate=estimate("dock"))
    assert sim.state == "approach_goal" and cmd.status.plan == ()
    assert cmd.target is not None and cmd.target.kind == "goal"


def test_kidnapped_into_a_room_off_the_plan_replans_from_that_room() -> None:
    sim = Sim()
    sim.to_seek("dock")
    old = sim.nav.status
    assert [str(e) for e in old.plan] == ["dock->aisle", "aisle->office"]
    # Carried away: RoomNet's belief moves to the storage room and stays there.
    for i in range(CFG.replan_cycles - 1):
        sim.tick(estimate=estimate("storage"))
        assert sim.state == "seek_transit", f"replanned after {i + 1} cycles, before replan_cycles"
    cmd = sim.tick(estimate=estimate("storage"))
    assert sim.state == "seek_transit"
    assert [str(e) for e in cmd.status.plan] == ["storage->aisle", "aisle->office"]
    assert cmd.status.room == "storage" and cmd.status.leg == 0
    assert cmd.target is not None and str(cmd.target.edge) == "storage->aisle"
    assert old.target is not None and cmd.target.id != old.target.id
    replan = [r for r in sim.nav.history if r.dest == "replan"][-1]
    assert replan.trigger == "off_plan" and "storage" in replan.reason and "off dock->aisle" in replan.reason
    planned = sim.nav.history[-1]
    assert planned.trigger == "planned" and "storage->aisle, aisle->office" in planned.reason
    # The new plan is followed to the goal.
    sim.reach("storage")
    sim.reach("aisle")
    sim.tick(target=sim.report(m_s=0.4, identified=True, reached=True))
    assert sim.state == "goal_reached"


def test_with_the_goal_view_in_sight_another_room_is_a_misread_until_a_long_run() -> None:
    # warehouse-4 base episode 19: closing in on the office's goal view into the packing doorway,
    # RoomNet read packing, the robot replanned from there and never found the doorway again (in
    # its replay the view was lost first; this is the case with the view still in sight).
    cfg = replace(CFG, goal_sight_s=2.0, room_change_cycles=60)
    sim = Sim(cfg)
    sim.to_approach()
    sim.tick(estimate=estimate("office"), target=sim.report(m_s=0.3, identified=True))
    for _ in range(cfg.room_change_cycles - 1):  # the goal view in sight all along: RoomNet misreads
        sim.tick(estimate=estimate("dock"), target=sim.report(m_s=0.3, identified=True))
    assert sim.state == "approach_goal" and not [r for r in sim.nav.history if r.dest == "replan"]
    sim.tick(estimate=estimate("dock"), target=sim.report(m_s=0.3, identified=True))
    assert [r for r in sim.nav.history if r.dest == "replan"]  # a run that long: believe RoomNet
    # a view scoring under goal_m_s_min is no such word: replan_cycles once goal_sight_s has passed
    sim = Sim(cfg)
    sim.to_approach()
    sim.tick(estimate=estimate("office"), target=sim.report(m_s=0.3, identified=True))
    steps = 0
    while not [r for r in sim.nav.history if r.dest == "replan"] and steps < cfg.room_change_cycles:
        sim.tick(estimate=estimate("dock"), target=sim.report(m_s=cfg.goal_m_s_min / 2, identified=True))
        steps += 1
    assert cfg.goal_sight_s <= steps * DT + 1e-9 and steps < cfg.room_change_cycles


def test_a_retreat_from_the_goal_view_counts_as_the_view_in_sight() -> None:
    # warehouse-8 obstacles seed 1 episode 3: turned away from the goal view to look again from
    # behind, the robot faced dock-a's doorway and RoomNet read dock-a: replanned, it lost its goal
    cfg = replace(CFG, goal_sight_s=2.0, room_change_cycles=60)
    sim = Sim(cfg)
    sim.to_approach()
    sim.tick(estimate=estimate("office"), target=sim.report(m_s=0.3, identified=True))
    for _ in range(cfg.room_change_cycles - 1):  # the view out of sight, the retreat under way
        sim.tick(estimate=estimate("dock"), target=sim.report(m_s=0.0, retreating=True))
    assert sim.state == "approach_goal" and not [r for r in sim.nav.history if r.dest == "replan"]
    sim.tick(estimate=estimate("dock"), target=sim.report(m_s=0.0, retreating=True))
    assert [r for r in sim.nav.history if r.dest == "replan"]  # a run that long: believe RoomNet


def test_a_room_changes_through_a_doorway_else_only_a_long_run_replans() -> None:
    """With the scanner's doorway report (Observation.doorway): in a room entered through a
    transit, a run off the plan with no doorway passed since doorway_grace_s before it began is a
    misread until room_change_cycles (a carried robot after that); with a doorway just passed,
    replan_cycles suffice as before, and so they do for a room known from classify alone."""
    cfg = replace(CFG, room_change_cycles=12, doorway_grace_s=1.0)

    def in_the_aisle(doorway_at: int | None) -> Sim:
        """Through dock->aisle (entered the aisle), then 3 s in it; a doorway scanned at that tick."""
        sim = Sim(cfg)
        sim.to_seek("dock")
        sim.reach("dock")
        for i in range(30):
            sim.tick(estimate=estimate("aisle"), doorway=i == doorway_at)
        assert sim.state == "seek_transit" and str(sim.nav.status.plan[sim.nav.status.leg]) == "aisle->office"
        return sim

    sim = in_the_aisle(None)
    for i in range(cfg.room_change_cycles - 1):
        sim.tick(estimate=estimate("storage"), doorway=False)
        assert str(sim.nav.status.plan[sim.nav.status.leg]) == "aisle->office", f"replanned after {i + 1}"
    sim.tick(estimate=estimate("storage"), doorway=False)
    assert str(sim.nav.status.plan[0]) == "storage->aisle"
    replan = [r for r in sim.nav.history if r.dest == "replan"][-1]
    assert "for 12 cycles" in replan.reason and "no doorway passed" in replan.reason

    through = in_the_aisle(25)  # a doorway passed 0.5 s before the run
    for _ in range(cfg.replan_cycles):
        through.tick(estimate=estimate("storage"), doorway=False)
    assert str(through.nav.status.plan[0]) == "storage->aisle"
    replan = [r for r in through.nav.history if r.dest == "replan"][-1]
    assert "no doorway passed" not in replan.reason

    stale = in_the_aisle(5)  # 2.5 s before the run: more than the grace
    for _ in range(cfg.replan_cycles):
        stale.tick(estimate=estimate("storage"), doorway=False)
    assert str(stale.nav.status.plan[stale.nav.status.leg]) == "aisle->office"

    classified = Sim(cfg)  # the start room is RoomNet's word only: corrected as fast as before
    classified.to_seek("dock")
    for _ in range(cfg.replan_cycles):
        classified.tick(estimate=estimate("storage"), doorway=False)
    assert str(classified.nav.status.plan[0]) == "storage->aisle"


def test_replan_needs_consistent_confident_evidence() -> None:
    sim = Sim()
    sim.to_seek("dock")
    noisy = [
        estimate("storage"), estimate("storage"), estimate("storage"), estimate("dock"),  # broken run
        estimate("storage"), estimate("storage"), estimate("storage", p=0.4),  # not confident
        estimate("storage"), estimate("storage"), estimate("storage", transit=0.8),  # in a doorway
        estimate("storage"), estimate("storage"), None,  # no estimate
        estimate("storage"), estimate("storage"), estimate("storage"),
    ]  # fmt: skip
    for est in noisy:
        sim.tick(estimate=est)
    assert sim.state == "seek_transit" and str(sim.nav.status.plan[0]) == "dock->aisle"
    sim.tick(estimate=estimate("storage"))  # the fourth consecutive one
    assert str(sim.nav.status.plan[0]) == "storage->aisle"


def test_the_current_next_and_just_left_rooms_are_on_the_plan() -> None:
    sim = Sim()
    sim.to_seek("dock")
    for _ in range(10):  # RoomNet says the next room before the policy's reached rule fires
        sim.tick(estimate=estimate("aisle"))
    assert sim.state == "seek_transit" and sim.nav.status.leg == 0
    sim.reach("dock")
    for _ in range(10):  # and lags behind it after the crossing
        sim.tick(estimate=estimate("dock"))
    assert sim.state == "seek_transit" and str(sim.nav.status.plan[sim.nav.status.leg]) == "aisle->office"


def test_in_the_room_the_leg_leads_to_for_a_long_run_replans_from_there() -> None:
    """warehouse-8 obstacles episode 8 sought dock-b -> aisle for 180 s while RoomNet read the aisle
    for 58 s of it: the room the transit leads to, named for room_change_cycles, is where the robot
    is, and the plan goes on from there; a shorter run (a look through the doorway) is not."""
    cfg = replace(CFG, room_change_cycles=40)
    sim = Sim(cfg)
    sim.to_seek("dock")
    for i in range(cfg.room_change_cycles - 1):
        sim.tick(estimate=estimate("aisle"))
        assert sim.state == "seek_transit" and sim.nav.status.leg == 0, f"replanned after {i + 1} cycles"
    assert str(sim.nav.status.plan[0]) == "dock->aisle"
    cmd = sim.tick(estimate=estimate("aisle"))
    assert [str(e) for e in cmd.status.plan] == ["aisle->office"] and cmd.status.room == "aisle"
    replan = [r for r in sim.nav.history if r.dest == "replan"][-1]
    assert replan.trigger == "off_plan" and "ahead of dock->aisle" in replan.reason
    sim.reach("aisle")  # and on to the goal from there
    sim.tick(target=sim.report(m_s=0.4, identified=True, reached=True))
    assert sim.state == "goal_reached"


def test_the_next_room_read_through_a_doorway_being_passed_does_not_replan_from_there() -> None:
    """Threading a half-blocked doorway the robot stands in it facing the next room, RoomNet reads
    that room for longer than room_change_cycles, and the pass (``passing``) decides when it is
    through; once the pass is over, the same long run replans from the next room as before."""
    cfg = replace(CFG, room_change_cycles=40)
    sim = Sim(cfg)
    sim.to_seek("dock")
    for _ in range(3 * cfg.room_change_cycles):
        sim.tick(estimate=estimate("aisle"), target=sim.report(passing=True))
    assert sim.state == "seek_transit" and str(sim.nav.status.plan[0]) == "dock->aisle"
    sim.tick(estimate=estimate("aisle"), target=sim.report())
    assert [str(e) for e in sim.nav.status.plan] == ["aisle->office"]


def test_still_in_the_room_just_left_after_the_grace_is_a_false_reached_and_replans() -> None:
    cfg = replace(CFG, left_room_grace_s=3.0, left_room_cycles=8)
    sim = Sim(cfg)
    sim.to_seek("dock")
    sim.reach("dock")  # a gap between furniture called passed: the robot is still in the dock
    steps = 0
    while not [r for r in sim.nav.history if r.dest == "replan"] and steps < 100:
        sim.tick(estimate=estimate("dock"))
        steps += 1
    # not within the grace (RoomNet lags a real crossing), then after left_room_cycles of it
    assert cfg.left_room_grace_s <= steps * DT < 100 * DT
    replan = [r for r in sim.nav.history if r.dest == "replan"][-1]
    assert replan.trigger == "off_plan" and "belief: dock" in replan.reason
    assert sim.state == "seek_transit" and str(sim.nav.status.plan[0]).startswith("dock->")
    # a look back through the door after the grace, shorter than left_room_cycles, changes nothing
    sim = Sim(cfg)
    sim.to_seek("dock")
    sim.reach("dock")
    for _ in range(40):
        sim.tick(estimate=estimate("aisle"))
    for _ in range(cfg.left_room_cycles - 1):
        sim.tick(estimate=estimate("dock"))
    assert not [r for r in sim.nav.history if r.dest == "replan"]



def test_once_the_room_entered_is_confirmed_the_room_left_is_a_misread_until_a_long_run() -> None:
    # warehouse-8 base episode 18: 66 s and 12 m into storage, RoomNet read archive (the room just
    # left) for 3 s; the left-room rule replanned from archive, and the robot sought an archive ->
    # storage transit in storage until the time-out.
    cfg = replace(
        CFG, left_room_grace_s=3.0, left_room_cycles=8, entry_confirm_cycles=20, room_change_cycles=40
    )
    sim = Sim(cfg)
    sim.to_seek("dock")
    sim.reach("dock")
    for _ in range(cfg.entry_confirm_cycles):  # RoomNet confirms the crossing: the aisle
        sim.tick(estimate=estimate("aisle"))
    for _ in range(cfg.room_change_cycles - 1):  # the dock misread, far longer than left_room_cycles
        sim.tick(estimate=estimate("dock"))
    assert not [r for r in sim.nav.history if r.dest == "replan"]
    sim.tick(estimate=estimate("dock"))  # a run that long: the robot did go back
    replan = [r for r in sim.nav.history if r.dest == "replan"][-1]
    assert "belief: dock" in replan.reason and str(sim.nav.status.plan[0]).startswith("dock->")
    # not confirmed (the aisle seen for less than entry_confirm_cycles): the false-reached rule
    sim = Sim(cfg)
    sim.to_seek("dock")
    sim.reach("dock")
    for _ in range(cfg.entry_confirm_cycles - 1):
        sim.tick(estimate=estimate("aisle"))
    steps = 0
    while not [r for r in sim.nav.history if r.dest == "replan"] and steps < cfg.room_change_cycles:
        sim.tick(estimate=estimate("dock"))
        steps += 1
    assert steps < cfg.room_change_cycles  # (after the grace, left_room_cycles of it)

def test_a_look_back_through_the_doorway_after_the_grace_is_no_false_reached() -> None:
    cfg = replace(CFG, left_room_grace_s=3.0, left_room_cycles=8)
    sim = Sim(cfg)
    sim.to_seek("dock")
    sim.reach("dock")
    for _ in range(100):  # a search turn facing back into the dock, long after the grace
        sim.tick(estimate=estimate("dock"), looking_back=True)
    assert not [r for r in sim.nav.history if r.dest == "replan"]
    for _ in range(cfg.left_room_cycles):  # facing elsewhere, it still sees the dock: it never left
        sim.tick(estimate=estimate("dock"))
    assert [r for r in sim.nav.history if r.dest == "replan"]


def test_a_doorway_the_policy_cannot_pass_is_routed_around_while_another_way_exists() -> None:
    sim = Sim()
    sim.to_seek("dock")  # goal office: dock->aisle, aisle->office
    assert [str(e) for e in sim.nav.status.plan] == ["dock->aisle", "aisle->office"]
    sim.tick(estimate=estimate("dock"), target=sim.report(blocked="2 passes abandoned"))
    row = [r for r in sim.nav.history if r.trigger == "route_around"][-1]
    assert "dock->aisle not passable (2 passes abandoned)" in row.reason
    assert "around it: dock->storage, storage->aisle, aisle->office" in row.reason
    assert sim.state == "seek_transit"
    assert [str(e) for e in sim.nav.status.plan] == ["dock->storage", "storage->aisle", "aisle->office"]
    # lost and classified in the dock again: the blocked doorway stays out of the plan ...
    _lose(sim)
    for _ in range(4):
        sim.yaw += math.radians(100.0)
        sim.tick(yaw=sim.yaw)
    for _ in range(CFG.classify_cycles):
        sim.tick(estimate=estimate("dock"))
    assert [str(e) for e in sim.nav.status.plan] == ["dock->storage", "storage->aisle", "aisle->office"]
    # ... until a new goal, which tries every doorway again
    sim.tick(goal=goal("office"))
    assert [str(e) for e in sim.nav.status.plan] == ["dock->aisle", "aisle->office"]


def test_a_blocked_doorway_with_no_other_way_is_kept_trying() -> None:
    sim = Sim()
    sim.to_seek("aisle", goal("vault"))  # aisle->vault is the only way into the vault
    sim.tick(estimate=estimate("aisle"), target=sim.report(blocked="2 passes abandoned"))
    assert sim.state == "seek_transit"
    assert not [r for r in sim.nav.history if r.trigger == "route_around"]
    assert [str(e) for e in sim.nav.status.plan] == ["aisle->vault"]


def test_kidnapped_into_the_goal_room_or_a_dead_end() -> None:
    sim = Sim()
    sim.to_seek("dock")
    sim.kidnap("office")
    assert sim.state == "approach_goal" and sim.nav.status.room == "office"
    sim = Sim()
    sim.to_seek("dock")
    sim.kidnap("vault")
    assert sim.state == "stopped"
    assert "no path from room 'vault' to room 'office'" in sim.nav.status.reason


def test_fault_stops_and_recovers_to_init_rotate_after_the_hold_time() -> None:
    sim = Sim()
    sim.to_seek("dock")
    cmd = sim.tick(drive_fault="right wheel: EMCY 0x2310 overcurrent")
    assert sim.state == "fault" and cmd.mode is Mode.STOP and cmd.twist == Twist(0.0, 0.0)
    assert cmd.target is None and "drive fault: right wheel" in cmd.status.reason
    for _ in range(5):
        sim.tick()  # clear for 0.5 s ...
    cmd = sim.tick(stale=("lidar",))  # ... then stale again: the hold starts over
    assert sim.state == "fault"
    for _ in range(10):  # clear since the first of these: 0.9 s at the last
        sim.tick()
    assert sim.state == "fault"
    cmd = sim.tick()
    assert sim.state == "init_rotate" and cmd.mode is Mode.ROTATE
    assert cmd.status.goal == goal() and "faults clear for 1.0 s" in cmd.status.reason
    # The interlock's own fault is a fault too.
    sim.tick(safety_fault="scanner status 0x04")
    assert sim.state == "fault" and "interlock fault: scanner status 0x04" in sim.nav.status.reason


def test_a_start_with_the_field_blocked_is_a_fault_that_says_so_and_clears_with_the_field() -> None:
    sim = Sim()
    sim.to_init_rotate()
    n = round(CFG.blocked_start_s / DT)
    for _ in range(n):  # the interlock holds its stop, from the first of these: the turn cannot begin
        sim.tick(yaw=0.0, safety_stop=True)
    assert sim.state == "init_rotate"
    cmd = sim.tick(yaw=0.0, safety_stop=True)
    assert sim.state == "fault" and cmd.mode is Mode.STOP
    assert "inside the protective field" in cmd.status.reason, cmd.status.reason
    for _ in range(20):  # still held: still the fault
        sim.tick(yaw=0.0, safety_stop=True)
    assert sim.state == "fault"
    for _ in range(round(CFG.fault_hold_s / DT) + 1):  # the box taken away
        sim.tick(yaw=0.0)
    assert sim.state == "init_rotate" and sim.nav.status.goal == goal()
    # a brief stop in another state is the interlock's alone
    sim.to_seek("dock")
    for _ in range(n + 5):
        sim.tick(safety_stop=True)
    assert sim.state == "seek_transit"


def test_a_fault_that_never_clears_stops_the_mission_naming_it() -> None:
    sim = Sim()
    sim.to_seek("dock")
    sim.tick(drive_fault="left drive (node 1): fault: 0x2310 over-current")
    for _ in range(20):  # clear now and then, never for the hold time: the timer is not restarted
        sim.tick(drive_fault="left drive (node 1): fault: 0x2310 over-current", safety_stop=True)
        sim.tick()
        assert sim.state == "fault"
    for _ in range(round(CFG.fault_timeout_s / DT) - 40 - 1):
        sim.tick(drive_fault="left drive (node 1): fault: 0x2310 over-current")
    assert sim.state == "fault"
    cmd = sim.tick(drive_fault="left drive (node 1): fault: 0x2310 over-current")
    assert sim.state == "stopped" and cmd.mode is Mode.STOP and cmd.twist == Twist(0.0, 0.0)
    assert cmd.status.reason == (
        "fault not cleared in 5 s (drive fault: left drive (node 1): fault: 0x2310 over-current): giving up"
    )
    assert cmd.status.goal == goal()  # kept: a resume after the repair goes on with it


def test_faults_in_idle_or_at_the_goal_change_nothing() -> None:
    sim = Sim()
    sim.tick(drive_fault="no DC link")
    assert sim.state == "idle"
    sim = Sim()
    sim.to_goal_reached()
    sim.tick(stale=("camera", "drive"))
    assert sim.state == "goal_reached"


def test_stop_keeps_the_goal_resume_rotates_first_cancel_drops_it() -> None:
    sim = Sim()
    sim.to_seek("dock")
    cmd = sim.tick(stop=True)
    assert sim.state == "stopped" and cmd.mode is Mode.STOP and cmd.status.goal == goal()
    cmd = sim.tick(resume=True)
    assert sim.state == "init_rotate" and cmd.status.goal == goal() and cmd.status.plan == ()
    cmd = sim.tick(cancel=True)
    assert sim.state == "idle" and cmd.status.goal is None and cmd.mode is Mode.STOP
    cmd = sim.tick(stop=True)
    assert sim.state == "stopped"
    cmd = sim.tick(resume=True)
    assert sim.state == "stopped" and cmd.status.notice == "resume refused: no goal to resume"


def test_stop_outranks_a_goal_in_the_same_cycle() -> None:
    sim = Sim()
    cmd = sim.tick(goal=goal(), stop=True)
    assert sim.state == "stopped" and "goal request dropped" in cmd.status.notice
    cmd = sim.tick(cancel=True)
    assert sim.state == "idle"
    cmd = sim.tick(cancel=True)
    assert sim.state == "idle" and cmd.status.notice == "cancel request ignored in state idle"


def test_a_goal_for_another_map_is_refused() -> None:
    sim = Sim()
    cmd = sim.tick(goal=Goal("kitchen", "x", 0.5, "image"))
    assert sim.state == "idle" and "goal refused: room 'kitchen' is not in the map" in cmd.status.notice


def test_a_new_goal_mid_mission_replans_without_rotating() -> None:
    sim = Sim()
    sim.to_seek("dock")
    cmd = sim.tick(goal=goal("storage"))
    assert sim.state == "seek_transit"
    assert [str(e) for e in cmd.status.plan] == ["dock->aisle", "aisle->storage"]
    assert cmd.status.goal == goal("storage")
    sim = Sim()
    sim.to_goal_reached()
    cmd = sim.tick(goal=goal("dock"))
    assert sim.state == "seek_transit"
    assert [str(e) for e in cmd.status.plan] == ["office->aisle", "aisle->dock"]
    sim = Sim()
    sim.to_classify()
    sim.tick(goal=goal("storage"))  # before the room is known: kept for the plan
    for _ in range(3):
        cmd = sim.tick(estimate=estimate("dock"))
    assert [str(e) for e in cmd.status.plan] == ["dock->aisle", "aisle->storage"]


def test_lost_rotates_again_and_gives_up_after_the_retries() -> None:
    sim = Sim()
    sim.to_seek("dock")
    cmd = sim.tick(target=sim.report(searching=True))
    assert cmd.mode is Mode.SEARCH and sim.state == "seek_transit"
    cmd = sim.tick(target=sim.report(searching=True, exhausted=True))
    assert sim.state == "init_rotate" and cmd.status.lost_count == 1
    lost = [r for r in sim.nav.history if r.dest == "lost"][-1]
    assert lost.reason == "policy: search found no dock->aisle"
    assert sim.nav.history[-1].reason == "retry 1 of 2"
    sim = Sim()
    _give_up(sim)
    _lose(sim)
    assert sim.state == "stopped" and "lost 3 times, no target reached: giving up" in sim.nav.status.reason


def test_reaching_a_target_resets_the_lost_count() -> None:
    sim = Sim()
    sim.to_seek("dock")
    _lose(sim)
    sim.tick(yaw=0.0)
    sim.tick(dt=5.0)  # init_rotate_s passes
    for _ in range(3):
        sim.tick(estimate=estimate("dock"))
    assert sim.state == "seek_transit" and sim.nav.status.lost_count == 1
    sim.reach("dock")
    assert sim.nav.status.lost_count == 0


def test_the_leg_time_out_pauses_while_the_interlock_holds_the_robot() -> None:
    sim = Sim()
    sim.to_seek("dock")
    for _ in range(10):
        sim.tick(dt=5.0, safety_stop=True)  # 50 s held by a person in the protective field
    assert sim.state == "seek_transit"
    for _ in range(5):
        sim.tick(dt=5.0)
    assert sim.state == "seek_transit"
    sim.tick(dt=5.0)  # 30 s of own time on the leg
    assert sim.state == "init_rotate"
    assert [r for r in sim.nav.history if r.dest == "lost"][-1].reason == "dock->aisle not reached in 30 s"


def test_the_leg_time_out_waits_for_a_doorway_pass_under_way() -> None:
    """A leg that runs out mid-pass is not lost in the doorway (a look round there turns the robot
    against the jambs): the time-out fires once the pass is over."""
    sim = Sim()
    sim.to_seek("dock")
    for _ in range(6):
        sim.tick(dt=5.0, estimate=estimate("dock"))  # 30 s on the leg, seeking
    assert sim.state == "init_rotate"
    sim = Sim()
    sim.to_seek("dock")
    for _ in range(8):  # 40 s on the leg, passing a doorway (a slow pass, or one begun late)
        sim.tick(dt=5.0, estimate=estimate("dock"), target=sim.report(m_s=0.3, identified=True, passing=True))
    assert sim.state == "seek_transit"
    sim.tick(estimate=estimate("dock"), target=sim.report(m_s=0.3, identified=True))  # the pass abandoned
    assert sim.state == "init_rotate"
    assert [r for r in sim.nav.history if r.dest == "lost"][-1].reason == "dock->aisle not reached in 40 s"


def test_init_rotate_ends_on_time_without_odometry_and_counts_turns_across_the_wrap() -> None:
    sim = Sim()
    sim.to_init_rotate()
    for _ in range(49):
        sim.tick()
    assert sim.state == "init_rotate"
    sim.tick()
    assert sim.state == "classify" and "in 5.0 s" in sim.nav.history[-1].reason
    sim = Sim()
    sim.to_init_rotate()
    yaw = 3.0
    for _ in range(9):  # 9 x 40 deg through +-pi, reported wrapped
        sim.tick(yaw=math.remainder(yaw, math.tau))
        yaw += math.radians(40.0)
    assert sim.state == "init_rotate"
    sim.tick(yaw=math.remainder(yaw, math.tau))
    assert sim.state == "classify" and "turned 360 deg" in sim.nav.history[-1].reason


def test_classify_waits_for_consecutive_confident_estimates() -> None:
    sim = Sim()
    sim.to_classify()
    for est in (estimate("dock"), estimate("dock"), estimate("aisle"), estimate("aisle"), None):
        sim.tick(estimate=est)
    assert sim.state == "classify"
    for _ in range(3):
        sim.tick(estimate=estimate("aisle"))
    assert sim.state == "seek_transit" and str(sim.nav.status.plan[0]) == "aisle->office"
    assert sim.nav.history[-1].reason.startswith("belief: aisle (p=0.95) for 3 cycles; plan aisle->office")


def test_a_report_about_another_target_is_ignored() -> None:
    sim = Sim()
    sim.to_seek("dock")
    target = sim.nav.status.target
    assert target is not None
    sim.tick(target=TargetReport(target.id - 1, m_s=0.05, identified=True, reached=True, exhausted=True))
    assert sim.state == "seek_transit" and sim.nav.status.leg == 0


def test_time_must_not_go_backwards() -> None:
    nav = Navigator(SITE, CFG)
    nav.tick(Observation(), 10.0)
    nav.tick(Observation(), 10.0)  # the same time is fine (two reads of one clock tick)
    with pytest.raises(NavigatorError, match="before the previous tick"):
        nav.tick(Observation(), 9.9)
    with pytest.raises(NavigatorError):
        nav.tick(Observation(), math.nan)


# ------------------------------------------------------------------------------ history, logs, doc


def test_history_is_bounded_and_carries_time_states_trigger_and_reason() -> None:
    sim = Sim(replace(CFG, history=5))
    sim.to_goal_reached()
    h = list(sim.nav.history)
    assert len(h) == 5
    assert (h[-1].source, h[-1].dest, h[-1].trigger) == ("approach_goal", "goal_reached", "goal_view_reached")
    assert h[-1].time == pytest.approx(sim.t)
    assert "policy: goal view ex_office in office reached" in h[-1].reason
    assert [r.time for r in h] == sorted(r.time for r in h)


def test_every_transition_is_logged_with_its_reason() -> None:
    with structlog.testing.capture_logs() as logs:
        sim = Sim()
        sim.to_seek("dock")
        sim.kidnap("storage")
    moves = [e for e in logs if e["event"] == "nav_transition"]
    assert len(moves) == len(sim.nav.history)
    assert [(e["source"], e["dest"], e["trigger"]) for e in moves] == [
        (r.source, r.dest, r.trigger) for r in sim.nav.history
    ]
    assert all(e["reason"] and e["log_level"] == "info" for e in moves)
    off = next(e for e in moves if e["trigger"] == "off_plan")
    assert off["reason"].startswith("belief: storage (p=0.95) for 4 cycles, off dock->aisle")
    assert off["goal_room"] == "office"


def test_status_as_dict_is_json_ready() -> None:
    import json

    sim = Sim()
    assert sim.nav.status.as_dict()["time"] is None  # before the first tick
    sim.to_seek("dock")
    d = sim.nav.status.as_dict()
    assert json.loads(json.dumps(d)) == d
    assert d["state"] == "seek_transit" and d["plan"] == ["dock->aisle", "aisle->office"]
    assert d["target"]["name"] == "dock->aisle" and d["goal"]["room"] == "office"


def test_docs_state_machine_holds_the_current_table() -> None:
    doc = (REPO / "docs" / "state-machine.md").read_text(encoding="utf-8")
    assert render_table_markdown() in doc, "docs/state-machine.md is stale: paste render_table_markdown()"
    assert render_states_markdown() in doc, "docs/state-machine.md is stale: paste render_states_markdown()"
    for state in STATES:
        assert f"`{state}`" in doc
