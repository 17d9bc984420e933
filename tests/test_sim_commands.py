"""`roomnav sim view` and `roomnav sim teleop` as a person uses them."""

from __future__ import annotations

import json
import os
import select
import subprocess
import sys
import time
from pathlib import Path

from PIL import Image

REPO = Path(__file__).resolve().parent.parent


def test_sim_view_writes_plan_and_views(tmp_path: Path) -> None:
    traj = tmp_path / "traj.json"
    traj.write_text(json.dumps({"trajectory": [[2.5, 4.5], [7.8, 3.5], [10.2, 3.5]]}))
    proc = subprocess.run(
        [sys.executable, "-m", "app.cli", "sim", "view", "--world", "warehouse-4", "--variant", "obstacles",
         "--trajectory", str(traj), "--out", str(tmp_path)],
        cwd=REPO, capture_output=True, text=True, timeout=180,
    )
    assert proc.returncode == 0, proc.stderr
    plan = Image.open(tmp_path / "warehouse-4-obstacles-plan.png")
    views = Image.open(tmp_path / "warehouse-4-obstacles-views.png")
    assert plan.width >= 800 and views.width >= 800


def test_sim_view_rejects_a_bad_trajectory_in_one_line(tmp_path: Path) -> None:
    bad = tmp_path / "bad.json"
    bad.write_text('{"trajectory": [[1]]}')
    proc = subprocess.run(
        [sys.executable, "-m", "app.cli", "sim", "view", "--trajectory", str(bad), "--no-views",
         "--out", str(tmp_path)],
        cwd=REPO, capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 2 and "Traceback" not in proc.stderr and "bad.json" in proc.stderr


def read_until(fd: int, needle: bytes, seen: bytearray, timeout_s: float) -> bool:
    """Read the child's terminal until ``needle`` shows up (select with a deadline, no sleeps)."""
    deadline = time.monotonic() + timeout_s
    while needle not in seen:
        left = deadline - time.monotonic()
        if left <= 0:
            return False
        ready, _, _ = select.select([fd], [], [], left)
        if ready:
            try:
                chunk = os.read(fd, 4096)
            except OSError:
                return needle in seen
            if not chunk:
                return needle in seen
            seen += chunk
    return True


def test_teleop_drives_from_the_keyboard() -> None:
    master, slave = os.openpty()
    proc = subprocess.Popen(
        [sys.executable, "-m", "app.cli", "sim", "teleop", "--max-time", "60"],
        cwd=REPO, stdin=slave, stdout=slave, stderr=subprocess.DEVNULL,
    )
    os.close(slave)
    seen = bytearray()
    try:
        assert read_until(master, b"room dock", seen, 120), seen.decode(errors="replace")
        os.write(master, b"ww")
        assert read_until(master, b"v +0.20", seen, 30), seen.decode(errors="replace")[-500:]
        os.write(master, b"q")
        assert read_until(master, b"teleop ended", seen, 30)
        assert proc.wait(timeout=30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        os.close(master)


def test_sim_drive_writes_the_recording_plan_and_frames(tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "app.cli", "sim", "drive", "--world", "warehouse-4",
         "--route", str(REPO / "docs" / "examples" / "route-warehouse-4.toml"), "--out", str(tmp_path)],
        cwd=REPO, capture_output=True, text=True, timeout=300,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "rooms dock -> storage -> dock, collisions 0" in proc.stdout
    for name in ("drive.mcap", "plan.png", "frames.png", "trajectory.json"):
        assert (tmp_path / name).stat().st_size > 0
    check = subprocess.run([sys.executable, "-m", "app.cli", "record", "check", str(tmp_path / "drive.mcap")],
                           cwd=REPO, capture_output=True, text=True, timeout=120)
    assert check.returncode == 0, check.stdout + check.stderr


def test_sim_drive_rejects_a_bad_route_in_one_line(tmp_path: Path) -> None:
    bad = tmp_path / "route.toml"
    bad.write_text("wayponts = [[1, 2]]\n")
    proc = subprocess.run(
        [sys.executable, "-m", "app.cli", "sim", "drive", "--route", str(bad), "--out", str(tmp_path)],
        cwd=REPO, capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 2 and "Traceback" not in proc.stderr and "wayponts" in proc.stderr
