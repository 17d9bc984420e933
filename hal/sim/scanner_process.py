"""The real-time simulator's S300 in a process of its own, as the scanner is a device of its own.

In the same process as the service, the emulated scanner shared the GIL with the control loop
and the renderer: a telegram waited behind them, and on a busy 2-core machine two in a row came
late enough for the interlock's 80 ms silence stop (a stop the real S300, which sends every 40 ms
whatever the robot's computer does, never causes). Here the parent (``SimRig``) compiles nothing
new: it saves its MuJoCo model (MJB), and publishes the robot's pose into a few words of shared
memory (``PoseBoard``) after every physics step. The child loads the model, and every 40 ms of wall time reads
the pose, casts the 541 rays and writes the telegram onto the pty the reader reads.

The pose is a seqlock: the writer makes the sequence odd, writes x, y, yaw, makes it even; the
reader retries a read that saw an odd or changed sequence, so a pose is never torn.

    python -m hal.sim.scanner_process --model M.mjb --fd N --pose FILE --lidar JSON --fields JSON
"""

from __future__ import annotations

import argparse
import json
import mmap
import os
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any, cast

import numpy as np

from hal.child_process import end_child
from hal.config import ScannerFieldConfig
from hal.sick_s300 import SCAN_PERIOD_S
from hal.sim.geometry import Pose2D
from hal.types import HalOpenError

_WORDS = 5  # seq, x, y, yaw, scans sent (float64)
START_TIMEOUT_S = 30.0  # the child's imports and model load, on a loaded machine


class PoseBoard:
    """The shared pose (see the module docstring): a 32-byte file mapped shared by both processes
    (the parent's temporary directory; a shared file mapping is shared memory, and unlike
    ``multiprocessing.shared_memory`` it needs no resource tracker process in the child)."""

    def __init__(self, path: str | Path, *, create: bool = False) -> None:
        self.path = Path(path)
        if create:
            self.path.write_bytes(np.array([0.0, np.nan, np.nan, np.nan, 0.0]).tobytes())
        with self.path.open("r+b") as f:
            self._map = mmap.mmap(f.fileno(), 8 * _WORDS)
        self._words: np.ndarray = np.ndarray((_WORDS,), np.float64, buffer=self._map)

    def publish(self, pose: Pose2D) -> None:
        w = self._words
        w[0] += 1.0  # odd: writing
        w[1:4] = (pose.x, pose.y, pose.yaw)
        w[0] += 1.0  # even: done

    def read(self) -> Pose2D | None:
        """The last published pose (None before the first)."""
        w = self._words
        while True:
            seq = float(w[0])
            x, y, yaw = float(w[1]), float(w[2]), float(w[3])
            if seq == w[0] and int(seq) % 2 == 0:
                return None if seq == 0 else Pose2D(x, y, yaw)

    @property
    def scans_sent(self) -> int:
        """How many telegrams the scanner process has written (it counts, the parent waits on it)."""
        return int(self._words[4])

    def count_scan(self) -> None:
        self._words[4] += 1.0

    def close(self) -> None:
        del self._words  # the map must have no exports left when it closes
        self._map.close()


class ScannerProcess:
    """Start the child for ``scene`` writing to the pty master ``fd``; ``publish`` each step."""

    def __init__(self, scene: Any, fd: int, fields: ScannerFieldConfig | None, seed: int) -> None:
        import mujoco

        self._dir = tempfile.TemporaryDirectory(prefix="roomnav-s300-")
        model = Path(self._dir.name) / "scene.mjb"
        mujoco.mj_saveModel(scene.model, str(model), None)
        self.board = PoseBoard(Path(self._dir.name) / "pose", create=True)
        cmd = [
            sys.executable, "-m", "hal.sim.scanner_process",
            "--model", str(model),
            "--fd", str(fd),
            "--pose", str(self.board.path),
            "--robot-body", str(scene.robot_body_id),
            "--lidar", json.dumps(asdict(scene.lidar)),
            "--fields", json.dumps(None if fields is None else asdict(fields)),
            "--seed", str(seed),
        ]  # fmt: skip
        root = str(Path(__file__).resolve().parents[2])  # importable however the parent found it
        path = os.pathsep.join(p for p in (root, os.environ.get("PYTHONPATH")) if p)
        env = {**os.environ, "PYTHONPATH": path}
        self._proc = subprocess.Popen(cmd, pass_fds=(fd,), env=env, stdin=subprocess.DEVNULL)

    def publish(self, pose: Pose2D) -> None:
        self.board.publish(pose)

    def wait_running(self, timeout_s: float = START_TIMEOUT_S) -> None:
        """Return once the first telegram is out (a reader opened before would see "no scan yet"
        for the child's start-up and the interlock would hold for it); HalOpenError if it is not.
        Polls: the child has no other way to say it is up, and this runs once per rig."""
        deadline = time.monotonic() + timeout_s
        while self.board.scans_sent == 0:
            self.check()
            if time.monotonic() > deadline:
                raise HalOpenError(f"simulated S300 process sent no scan within {timeout_s:g} s")
            time.sleep(0.01)

    def check(self) -> None:
        """Raise if the child died (the reader then goes silent and the interlock stops)."""
        rc = self._proc.poll()
        if rc is not None:
            raise HalOpenError(f"simulated S300 process exited with status {rc}")

    def close(self) -> None:
        end_child(self._proc)
        self.board.close()
        self._dir.cleanup()


def _run(args: argparse.Namespace) -> int:
    import mujoco

    from hal.sim.render import LidarCaster
    from hal.sim.s300_emulator import S300Emulator
    from hal.sim.scene import LidarSpec

    parent = os.getppid()
    model = mujoco.MjModel.from_binary_path(args.model)
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)  # the world is static: its geoms' places once

    class _RayScene:  # what LidarCaster reads of a SimScene
        def __init__(self) -> None:
            self.model = model
            self.lidar = LidarSpec(**json.loads(args.lidar))
            self.robot_body_id = args.robot_body

    caster = LidarCaster(cast(Any, _RayScene()))
    fields_doc = json.loads(args.fields)
    fields = None if fields_doc is None else ScannerFieldConfig(**fields_doc)
    emulator = S300Emulator(args.fd, fields=fields, seed=args.seed)
    board = PoseBoard(args.pose)
    stopping: list[bool] = []
    signal.signal(signal.SIGTERM, lambda *_: stopping.append(True))
    due = time.monotonic() + SCAN_PERIOD_S
    try:
        while not stopping and os.getppid() == parent:  # the rig's process gone: so is its scanner
            time.sleep(max(0.0, due - time.monotonic()))
            pose = board.read()
            if pose is not None:
                emulator.emit(caster.scan(data, pose))
                board.count_scan()
            now = time.monotonic()
            due += SCAN_PERIOD_S
            while due <= now:  # woken a period late: that slot is skipped, not sent twice
                due += SCAN_PERIOD_S
    except KeyboardInterrupt:
        pass
    finally:
        board.close()
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m hal.sim.scanner_process", description=__doc__)
    p.add_argument("--model", required=True)
    p.add_argument("--fd", type=int, required=True)
    p.add_argument("--pose", required=True)
    p.add_argument("--robot-body", type=int, required=True)
    p.add_argument("--lidar", required=True)
    p.add_argument("--fields", required=True)
    p.add_argument("--seed", type=int, default=0)
    return _run(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
