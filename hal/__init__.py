"""Hardware abstraction layer: device protocols, and backends chosen by a string.

Backends are named ``"module:callable"`` and imported only when chosen, so a missing vendor
library (pyrealsense2, mujoco) is a clear ``HalOpenError`` at open, never an ImportError at import.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Any

from hal.config import CameraConfig, DriveConfig, LidarConfig
from hal.types import (
    Camera,
    DriveBase,
    DriveFault,
    HalConfigError,
    HalError,
    HalIOError,
    HalOpenError,
    HalTimeout,
    Lidar,
)

__all__ = [
    "CAMERA_BACKENDS",
    "DRIVE_BACKENDS",
    "LIDAR_BACKENDS",
    "DriveFault",
    "HalConfigError",
    "HalError",
    "HalIOError",
    "HalOpenError",
    "HalTimeout",
    "open_camera",
    "open_drive",
    "open_lidar",
]

CAMERA_BACKENDS: dict[str, str] = {
    "realsense": "hal.realsense:open_live",
    "playback": "hal.realsense:open_playback",
    "sim": "hal.sim.backends:open_sim_camera",
}
LIDAR_BACKENDS: dict[str, str] = {
    "s300": "hal.sick_s300:open_s300",
    "sim": "hal.sim.backends:open_sim_lidar",
}
DRIVE_BACKENDS: dict[str, str] = {
    "cia402": "hal.cia402:open_cia402",
    "sim": "hal.sim.backends:open_sim_drive",
}



def _resolve(kind: str, registry: dict[str, str], backend: str) -> Callable[..., Any]:
    target = registry.get(backend)
    if target is None:
        valid = ", ".join(sorted(registry))
        raise HalConfigError(f"{kind}.backend = {backend!r} is not a backend (valid: {valid})")
    module_name, _, attr = target.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise HalOpenError(f"{kind} backend {backend!r} needs {exc.name or exc}: {exc}") from exc
    factory: Callable[..., Any] = getattr(module, attr)
    return factory


def open_camera(cfg: CameraConfig, **context: Any) -> Camera:
    """Open the camera backend named by ``cfg.backend``; ``context`` goes to sim backends."""
    camera: Camera = _resolve("camera", CAMERA_BACKENDS, cfg.backend)(cfg, **context)
    return camera


def open_lidar(cfg: LidarConfig, **context: Any) -> Lidar:
    lidar: Lidar = _resolve("lidar", LIDAR_BACKENDS, cfg.backend)(cfg, **context)
    return lidar


def open_drive(cfg: DriveConfig, **context: Any) -> DriveBase:
    drive: DriveBase = _resolve("drive", DRIVE_BACKENDS, cfg.backend)(cfg, **context)
    return drive
