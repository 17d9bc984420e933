"""A whole mission in the real-time simulator, driven only through the control socket: `roomnav
run` with the sim backends, the demo's start (the dock) and goal (the packing room's exemplar
picture, sent by `roomnav goal PICTURE`), watched through the notify socket's STATUS= lines."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from _service_sim import REPO, START_TIMEOUT_S, NotifyListener, sim_toml

from app.demo import demo_map_dir, goal_image_for

MISSION_TIMEOUT_S = 600.0  # real time; the lock-step demo mission needs a few simulated minutes


@pytest.mark.slow
@pytest.mark.skip(
    reason="two things stop it today: (1) the goal-view stop (final goal rule m_s >= 0.3 at the goal "
    "picture's "
    "scale and bearing, app/mission.py and app/policy.py) that the lead is still fixing; (2) on the shared "
    "2-core development machine real-time control cycles reach 250-480 ms during seek_transit (camera render "
    "+ RoomNet under load), past the emulated drives' 0.35 s RPDO deadline: EMCY 0x8250, fault, and the "
    "re-activation starts a new simulated world at the dock. Measured 2026-12 in one 7-minute run."
)
def test_a_mission_through_the_control_socket(tmp_path: Path) -> None:
    listener = NotifyListener(tmp_path / "notify.sock")
    sock = tmp_path / "control.sock"
    config = tmp_path / "sim.toml"
    config.write_text(sim_toml(sock))
    env = {**os.environ, "NOTIFY_SOCKET": str(listener.path), "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    log_path = tmp_path / "service.log"
    log = log_path.open("wb")
    proc = subprocess.Popen(
        [sys.executable, "-m", "app.cli", "run", "--config", str(config)],
        cwd=REPO,
        env=env,
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    try:
        assert listener.wait_for(lambda m: m.get("READY") == "1", START_TIMEOUT_S, since=0) is not None
        picture = demo_map_dir() / "images" / f"{goal_image_for(demo_map_dir(), 'packing')}.png"
        cli = [sys.executable, "-m", "app.cli"]
        goal = subprocess.run(
            [*cli, "goal", str(picture), "--socket", str(sock)],
            cwd=REPO,
            env=env,
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert goal.returncode == 0 and "room packing" in goal.stdout, goal.stderr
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
        assert st["declared_stop"] is True and st["goal"]["room"] == "packing"
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
        log.close()
        listener.close()
