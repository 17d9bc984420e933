"""The shipped demo maps (app/demo_maps/WORLD) load through the robot's runtime and know their rooms.

For every start pose of each shipped world (one per room) the simulator renders a turn in place
(the mission's init_rotate: 10 fps, 9 deg a frame); the frames go through ``Perception.step`` from
a fresh start. The belief at the end of the turn must name the start room, and the head must call
most frames of the turn that room. The start view alone (``classify_image``, the goal-image path)
must be classified as its room too. These are views the model was not trained on (rendered at
the start poses, not frames of the training drives).
"""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from app.perception import Perception
from app.topomap import load_map
from hal.sim.geometry import Pose2D
from hal.sim.simulator import Simulator

DEMO_MAPS = Path(__file__).resolve().parent.parent / "app" / "demo_maps"
WORLDS = ("warehouse-4", "warehouse-8")
SIZE = (320, 240)
TURN_FRAMES = 40  # 360 deg at 9 deg a frame
FPS = 10.0
MIN_HEAD_SHARE = 0.8  # of a turn's frames called the start room by the head


@pytest.fixture(scope="module", params=WORLDS)
def shipped(request: pytest.FixtureRequest) -> tuple[str, Perception]:
    world: str = request.param
    map_dir = DEMO_MAPS / world
    if not (map_dir / "roomnet" / "meta.json").is_file():
        pytest.fail(f"{map_dir}: no shipped RoomNet (app/demo_maps/rebuild.sh --world {world})")
    return world, Perception.load(map_dir, threads=1)


def test_the_shipped_map_matches_its_world(shipped: tuple[str, Perception]) -> None:
    world, perception = shipped
    topo = load_map(DEMO_MAPS / world)
    with Simulator(world) as sim:
        assert sorted(r.name for r in sim.world.rooms) == sorted(topo.rooms)
        assert sorted(s.name for s in sim.world.starts) == sorted(topo.rooms)
    assert list(perception.rooms) == list(topo.rooms)


def test_a_turn_in_place_at_every_start_names_its_room(shipped: tuple[str, Perception]) -> None:
    world, perception = shipped
    rooms = list(perception.rooms)
    failures = []
    with Simulator(world) as sim:
        for start in sim.world.starts:
            pose = start.pose
            perception.reset()
            head_hits = 0
            est = None
            for k in range(TURN_FRAMES):
                view = Pose2D(pose.x, pose.y, pose.yaw + math.radians(9.0) * k)
                frame = replace(sim.render_at(view, SIZE), timestamp=k / FPS, frame_number=k)
                est = perception.step(frame)
                head_hits += int(np.argmax(est.probs)) == rooms.index(start.name)
            assert est is not None
            single = int(np.argmax(perception.classify_image(sim.render_at(pose, SIZE).color)))
            alone = rooms[single] if single < len(rooms) else "transit"
            share = head_hits / TURN_FRAMES
            if est.room_name != start.name or share < MIN_HEAD_SHARE or alone != start.name:
                failures.append(
                    f"{start.name}: belief {est.room_name}, head {share:.0%} of the turn, view alone: {alone}"
                )
    assert not failures, f"{world}: " + "; ".join(failures)
