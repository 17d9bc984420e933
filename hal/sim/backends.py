"""The "sim" HAL backends: the real drivers, talking to the emulators of a running ``SimRig``.

``hal.open_drive(cfg.drive, rig=rig)`` with ``drive.backend = "sim"`` returns the real CiA-402
client on the rig's virtual CAN channel; ``open_lidar`` the real S300 reader on the rig's scanner
port; ``open_camera`` a camera rendering the rig's world. The rig is passed as context because
the three devices share one simulated robot.
"""

from __future__ import annotations

from typing import Any

from hal.cia402 import Cia402DriveBase
from hal.config import CameraConfig, DriveConfig, LidarConfig
from hal.sick_s300 import S300Reader
from hal.sim.rig import SimCamera, require_rig


def open_sim_drive(cfg: DriveConfig, **context: Any) -> Cia402DriveBase:
    rig = require_rig(context, "drive")
    return rig.open_drive()


def open_sim_lidar(cfg: LidarConfig, **context: Any) -> S300Reader:
    rig = require_rig(context, "lidar")
    return rig.open_lidar()


def open_sim_camera(cfg: CameraConfig, **context: Any) -> SimCamera:
    rig = require_rig(context, "camera")
    return rig.open_camera(cfg)
