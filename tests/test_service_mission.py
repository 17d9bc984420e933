"""A whole mission in the real-time simulator, driven only through the control socket: `roomnav
run` with the sim backends, a start in storage and the demo's goal picture (the packing room,
seeded, confirmed by the map), sent by `roomnav goal PICTURE`, watched through the notify socket's
STATUS= lines. The configuration is the demo map's site tuning (its roomnav.toml) with the
service's sections.

This test is about the service path (socket, notify, real-time drivers and threads); the
navigation itself is tested lock-step, where it is deterministic (the demo's whole dock -> storage
-> packing mission: tests/test_mission.py). storage -> packing: one doorway, 45.1 s lock-step.
(Until 2026-12-24 it started at the dock, 93.7 s lock-step, the longest test in CI's real-time
pass; until 2026-12-21 the goal was the office: the storage -> packing doorway was paired with
packing's pillar and called passed short of the door, and in real time the search ran past 600 s;
app/openings.py's free-standing rule fixed that.)
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
from _service_sim import REPO, START_TIMEOUT_S, NotifyListener, sim_table, start_service, toml_text
from PIL import Image

from app.config import load_config
from app.demo import DEMO_GOAL_ROOM, DEMO_GOAL_SEED, DEMO_WORLD, demo_map_dir
from app.sim_goals import confirmed_goal_view

pytestmark = pytest.mark.realtime  # wall-clock timing: CI runs it alone (pyproject.toml)

MISSION_TIMEOUT_S = 300.0  # real time; the same mission lock-step takes 45.1 simulated seconds
START = "storage"
GOAL_ROOM = DEMO_GOAL_ROOM
GOAL_SEED = DEMO_GOAL_SEED


@pytest.mark.slow
def test_a_mission_through_the_control_socket(tmp_path: Path) -> None:
    listener = NotifyListener(tmp_path / "notify.sock")
    sock = tmp_path / "control.sock"
    config = tmp_path / "sim.toml"
    table = sim_table(sock)
    table["sim"]["start"] = START
    site = tomllib.loads((demo_map_dir() / "roomnav.toml").read_text())
    table["policy"] = site["policy"]
    table["navigator"] = site["navigator"]
    table["camera"]["depth"] = True  # goal homing solves the goal pose from depth
    config.write_text(toml_text(table))
    log = (tmp_path / "service.log").open("wb")
    proc, env = start_service(config, listener.path, log)
    try:
        assert listener.wait_for(lambda m: m.get("READY") == "1", START_TIMEOUT_S, since=0) is not None
        site_cfg = load_config(demo_map_dir() / "roomnav.toml")
        image = confirmed_goal_view(DEMO_WORLD, None, GOAL_ROOM, GOAL_SEED, demo_map_dir(), site_cfg).image
        picture = tmp_path / "goal.png"
        Image.fromarray(image).save(picture)
        cli = [sys.executable, "-m", "app.cli"]
        goal = subprocess.run(
            [*cli, "goal", str(picture), "--socket", str(sock)],
            cwd=REPO,
            env=env,
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert goal.returncode == 0 and f"room {GOAL_ROOM}" in goal.stdout, goal.stderr
        done = listener.wait_for(
            lambda m: m.get("STATUS", "").startswith(("goal_reached", "stopped")), MISSION_TIMEOUT_S
        )
        states = [m["STATUS"] for m in listener.messages if "STATUS" in m]
        assert done is not None and done["STATUS"].startswith("goal_reached"), states[-30:]
        status = subprocess.run(
            [*cli, "status", "--json", "--socket", str(sock)],
            cwd=REPO,
            env=env,
            capture_output=True,
            text=True,
            timeout=60,
        )
        st = json.loads(status.stdout)
        assert st["declared_stop"] is True and st["goal"]["room"] == GOAL_ROOM
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
        log.close()
        listener.close()

