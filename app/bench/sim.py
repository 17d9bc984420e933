"""`roomnav bench sim`: the simulator's closed loop, measured in this process.

One closed-loop step is what a simulated control cycle costs: the drive client's CAN frames out
and in (real CiA-402 client <-> drive emulator on a virtual bus), the kinematics, a 541-beam ray
cast encoded as an S300 telegram and parsed by the real reader, and a 320x240 colour render.
Also the render time at both sizes and the ray cast alone. Aim: >= 100 closed-loop steps/s.
"""

from __future__ import annotations

from functools import partial

from app.bench import BenchRow, render, row_ms, row_rate, time_calls
from app.config import Config
from hal.config import CameraConfig
from hal.diffdrive import DiffDrive
from hal.sim.rig import SimRig, wait_until
from hal.types import Twist


def rows(quick: bool, world: str = "warehouse-8") -> list[BenchRow]:
    n = 60 if quick else 400
    out: list[BenchRow] = []
    with SimRig(world) as rig:
        drive = rig.open_drive()
        lidar = rig.open_lidar()
        camera = rig.open_camera(CameraConfig(backend="sim", width=320, height=240))
        drive.enable()
        if not wait_until(rig, lambda: drive.update(rig.now()).enabled, 2.0):
            raise RuntimeError("bench sim: the emulated drives did not enable")
        left, right = DiffDrive.from_config(rig.drive_cfg).to_wheels(Twist(0.0, 0.3))  # turn in place

        def closed_loop_step() -> None:
            drive.command(left, right)
            drive.update(rig.now())
            rig.step(scan=True)
            lidar.read()
            camera.read()

        steps = time_calls(closed_loop_step, n, warmup=5)
        name = "closed-loop step (CAN + kinematics + scan telegram + render 320)"
        out.append(row_rate(name, steps, "steps/s", f"{world}, n={n}"))
        out.append(row_ms("closed-loop step", steps))
        sim = rig.sim
        for w, h in ((320, 240), (640, 480)):
            seconds = time_calls(partial(sim.render, (w, h)), n)
            out.append(row_ms(f"render {w}x{h} colour", seconds))
        seconds = time_calls(lambda: sim.render((640, 480), True), n)
        out.append(row_ms("render 640x480 colour + depth", seconds))
        out.append(row_ms("ray cast 541 beams", time_calls(sim.scan, n)))
    return out


def main(cfg: Config, quick: bool = False) -> str:
    return render("roomnav bench sim", rows(quick))
