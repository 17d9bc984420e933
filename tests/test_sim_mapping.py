"""The mapping issue's acceptance on simulator data: coverage drives recorded through the real
drivers with `roomnav record sim`, read by any MCAP reader, turned into room graphs with exactly
the true rooms and door adjacencies, and room boundaries proposed where the robot crossed.

warehouse-4 runs by default (one coverage drive, ~200 s simulated); warehouse-8 (~570 s
simulated) is marked slow. Each drive is recorded once per module and shared by the tests.
"""

from __future__ import annotations

import contextlib
import io
import json
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from app import cli
from app.labels import propose_boundaries_scored, read_spans
from app.log import setup_logging
from app.mapping import build_map
from app.recording import (
    TOPIC_CALIBRATION,
    TOPIC_COLOR,
    TOPIC_ODOM,
    TOPIC_ROOM_LABEL,
    TOPIC_SCAN,
    TOPIC_WHEELS,
    RecordingReader,
)
from app.topomap import TopoMap
from hal.sim.world import World, load_world

WORLDS = ["warehouse-4", pytest.param("warehouse-8", marks=pytest.mark.slow)]


def _cli(argv: list[str]) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            code = cli.main(argv)
    finally:
        setup_logging("warning", stream=sys.__stderr__)  # the CLI bound its logs to our stderr
    return code, out.getvalue(), err.getvalue()


@dataclass
class SimDrive:
    world: World
    path: Path
    code: int
    summary: dict[str, Any]
    trajectory: dict[str, Any]


@dataclass
class SimMap:
    drive: SimDrive
    topo: TopoMap
    root: Path


@pytest.fixture(scope="module", params=WORLDS)
def drive(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> SimDrive:
    name = request.param
    folder = tmp_path_factory.mktemp(name)
    path, traj = folder / f"{name}-s0.mcap", folder / "trajectory.json"
    code, out, err = _cli(
        ["record", "sim", "--world", name, "--out", str(path), "--trajectory", str(traj), "--json"]
    )
    assert err == "", err
    return SimDrive(load_world(name), path, code, json.loads(out), json.loads(traj.read_text()))


@pytest.fixture(scope="module")
def sim_map(drive: SimDrive) -> SimMap:
    root = drive.path.with_suffix(".map")
    return SimMap(drive, build_map([drive.path], root), root)


def _directions(world: World) -> set[tuple[str, str, str]]:
    return {(d.name, a, b) for d in world.doorways for a, b in (d.rooms, d.rooms[::-1])}


# --------------------------------------------------------------------------------- the drive


def test_record_sim_drives_the_coverage_route_without_collision_or_fault(drive: SimDrive) -> None:
    s = drive.summary
    assert drive.code == 0 and s["ok"] and s["completed"] and s["stopped"] == ""
    assert s["collisions"] == 0 and s["contacts"] == [] and s["faults"] == []
    assert s["not_crossed"] == []
    crossed = {(c["door"], c["src"], c["dst"]) for c in s["crossings"]}
    assert crossed == _directions(drive.world) and len(s["crossings"]) == len(crossed)
    assert set(s["rooms"]) == {r.name for r in drive.world.rooms}
    assert s["frames"] == pytest.approx(s["duration_s"] * 10, abs=2)
    # dead reckoning from the drives' feedback drifts from the truth by the 1 % wheel slip
    assert s["odometry_distance_m"] == pytest.approx(s["distance_m"] / 0.99, rel=0.01)
    assert 0.0 < s["odometry_error_m"] < 0.05 * s["distance_m"]
    poses = drive.trajectory["poses"]
    assert len(poses) == len(drive.trajectory["trajectory"]) > 1000
    start = drive.world.start()
    assert poses[0][1:3] == pytest.approx([start.x, start.y], abs=1e-6)


def test_the_recording_opens_with_the_mcap_reader_and_the_foxglove_decoders(drive: SimDrive) -> None:
    counts: dict[str, int] = {}
    with open(drive.path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        expected = {
            summary.channels[cid].topic: n for cid, n in summary.statistics.channel_message_counts.items()
        }
        protobuf = [TOPIC_COLOR, TOPIC_CALIBRATION, TOPIC_SCAN, TOPIC_ODOM]
        for schema, channel, message, decoded in reader.iter_decoded_messages(topics=protobuf):
            assert schema is not None and schema.name.startswith("foxglove.")
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            stamp = decoded.timestamp.seconds * 10**9 + decoded.timestamp.nanos
            assert stamp == message.log_time  # one clock inside and outside the messages
            if channel.topic == TOPIC_COLOR and counts[channel.topic] % 500 == 1:
                image = cv2.imdecode(np.frombuffer(decoded.data, np.uint8), cv2.IMREAD_COLOR)
                assert decoded.format == "jpeg" and image is not None and image.shape == (240, 320, 3)
            elif channel.topic == TOPIC_SCAN:
                assert len(decoded.ranges) == 541 and len(decoded.intensities) == 541
            elif channel.topic == TOPIC_CALIBRATION:
                assert decoded.width == 320 and decoded.K[0] > 0
        for _, channel, message in reader.iter_messages(topics=[TOPIC_ROOM_LABEL, TOPIC_WHEELS]):
            body = json.loads(message.data)
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            if channel.topic == TOPIC_ROOM_LABEL:
                assert body["source"] == "sim" and body["room"]
            else:
                assert body["fault"] == "" and body["left"]["power_state"] == "operation_enabled"
    for topic in (*protobuf, TOPIC_ROOM_LABEL, TOPIC_WHEELS):
        assert counts[topic] == expected[topic] > 0


def test_labels_are_the_true_rooms_changing_where_the_robot_crossed(drive: SimDrive) -> None:
    reader = RecordingReader(drive.path)
    labels = reader.labels()
    assert [label.room for label in labels] == drive.summary["rooms"]
    assert [round(label.timestamp, 6) for label in labels[1:]] == [
        round(c["t"], 6) for c in drive.summary["crossings"]
    ]
    assert reader.info().metadata["roomnav.recording"]["world"] == drive.world.name


# --------------------------------------------------------------------------------- the map


def test_the_map_has_the_true_rooms_and_exactly_the_true_door_adjacencies(sim_map: SimMap) -> None:
    world, topo = sim_map.drive.world, sim_map.topo
    assert set(topo.rooms) == {r.name for r in world.rooms}
    edges = {(e.src, e.dst) for e in topo.graph.edges}
    truth = {(a, b) for a, others in world.adjacency().items() for b in others}
    assert edges == truth  # both directions of every door, nothing else
    assert topo.unreachable_rooms() == []
    for e in topo.graph.edges:
        assert e.crossings == 1 and 3 <= len(e.transit) <= 8
        assert e.cost_m is not None and e.cost_m > 0


def test_transit_sets_are_in_approach_order_and_seen_on_both_sides(sim_map: SimMap) -> None:
    for e in sim_map.topo.graph.edges:
        images = sim_map.topo.transit_set(e.src, e.dst)
        times = [img.timestamp for img in images]
        approach_s = [img.approach_s for img in images]
        approach_m = [img.approach_m for img in images]
        assert times == sorted(times) and len(set(times)) == len(times)
        assert all(a is not None for a in approach_s + approach_m)
        assert approach_s == sorted(approach_s)  # type: ignore[type-var]
        assert approach_m == sorted(approach_m)  # type: ignore[type-var]
        assert approach_s[0] < 0 < approach_s[-1]  # type: ignore[operator]
        for img in images:
            assert img.room == (e.src if img.approach_s < 0 else e.dst)  # type: ignore[operator]


def test_map_check_passes_and_map_show_draws_it(sim_map: SimMap, tmp_path: Path) -> None:
    code, out, _ = _cli(["map", "check", str(sim_map.root)])
    assert code == 0, out
    assert "FAIL" not in out and "result: PASS" in out
    png = tmp_path / "map.png"
    code, out, _ = _cli(["map", "show", str(sim_map.root), "--out", str(png)])
    assert code == 0 and png.stat().st_size > 100_000
    picture = cv2.imread(str(png))
    assert picture is not None and picture.shape[1] == 1600


# ------------------------------------------------------------------------ boundary proposals


def test_proposed_boundaries_fall_within_a_second_of_the_true_room_changes(drive: SimDrive) -> None:
    truth = [s.start_s for s in read_spans(drive.path)[1:]]
    proposed = propose_boundaries_scored(drive.path)
    times = [b.t_s for b in proposed]
    found = [t for t in truth if any(abs(p - t) <= 1.0 for p in times)]
    false = [p for p in times if not any(abs(p - t) <= 1.0 for t in truth)]
    assert len(found) >= 0.9 * len(truth), (truth, times)
    assert len(false) <= max(1, len(truth) // 5), (truth, times)
    at_doors = [b for b in proposed if b.evidence == "door"]
    assert len(at_doors) >= 0.9 * len(truth)
    assert all(min(abs(b.t_s - t) for t in truth) <= 0.3 for b in at_doors)


# ---------------------------------------------------------------------------- the CLI, text


@pytest.fixture()
def short_route(tmp_path: Path) -> Path:
    path = tmp_path / "route.toml"
    path.write_text("name = 'dock to office'\nwaypoints = [[3.0, 5.2], [3.0, 8.2]]\n")
    return path


def test_record_sim_prints_progress_and_a_summary(tmp_path: Path, short_route: Path) -> None:
    out_file = tmp_path / "short.mcap"
    saved = tmp_path / "saved.toml"
    argv = ["record", "sim", "--world", "warehouse-4", "--route", str(short_route), "--out", str(out_file)]
    argv += ["--frame-period", "0.5"]  # the frames are not what this test is about
    code, out, err = _cli([*argv, "--save-route", str(saved)])
    assert code == 0, err
    lines = out.splitlines()
    assert lines[0] == f"recording dock to office -> {out_file}"
    assert "dock -> office (dock-office)   rooms 2/4, door directions 1/8" in lines[1]
    assert lines[2] == f"OK: {out_file}"
    assert any(line.startswith("  rooms: 2/4 visited, in order: dock office") for line in lines)
    assert "  doors: 1/8 door directions crossed, 1 crossings" in lines
    assert "  collisions: 0" in lines and "  drive faults: 0" in lines
    assert "not crossed: dock-office: office -> dock" in out
    assert saved.read_text().count("[[legs]]") == 2
    assert RecordingReader(out_file).info().count(TOPIC_COLOR) > 10
    code, _, err = _cli(argv)
    assert code == 2 and "already exists" in err


def test_record_sim_exits_non_zero_on_a_collision(tmp_path: Path) -> None:
    route = tmp_path / "wall.json"
    route.write_text(json.dumps({"waypoints": [[9.0, 4.5]]}))  # into the dock pillar
    out_file = tmp_path / "hit.mcap"
    argv = ["record", "sim", "--world", "warehouse-4", "--route", str(route), "--out", str(out_file)]
    code, out, _ = _cli([*argv, "--quiet", "--frame-period", "1"])
    assert code == 1
    assert f"FAILED: {out_file}" in out and "collisions: 1 (pillar 'dock-pillar'" in out
    assert "stopped early: collision with pillar 'dock-pillar'" in out
    assert out_file.exists()  # what happened is kept


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--world", "nowhere"], "nowhere"),
        (["--variant", "flooded"], "no variant 'flooded'"),
        (["--start", "roof"], "no start pose 'roof'"),
        (["--size", "big"], "expected WxH"),
    ],
)
def test_record_sim_errors_are_one_line(tmp_path: Path, extra: list[str], message: str) -> None:
    code, _, err = _cli(["record", "sim", "--out", str(tmp_path / "x.mcap"), *extra])
    assert code == 2 and message in err and err.count("\n") == 1
    assert not (tmp_path / "x.mcap").exists()


@pytest.fixture(autouse=True)
def _quiet_logs() -> Iterator[None]:
    yield
    setup_logging("warning", stream=sys.__stderr__)
