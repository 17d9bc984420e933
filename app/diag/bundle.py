"""`roomnav diag record-bundle --out FILE.tar.gz`: one file a technician can send.

It holds: ``config.toml`` (the file as given) and ``config.json`` (every key, as loaded),
``versions.json`` (roomnav, Python, the libraries, the kernel), ``log.txt`` (the service's last
journal lines where journalctl can read them, or the tail of ``--log FILE``), ``status.json``
(the running service's status over its socket, when it answers), ``frames/*.png`` (a few camera
frames), ``scan.json`` (one scan: ranges, fields, status) and ``manifest.json`` (what is in the
bundle and, for what is not, why). A device that is busy (the service holds it) or missing is
noted in the manifest; the bundle is written anyway.
"""

from __future__ import annotations

import dataclasses
import io
import json
import platform
import shutil
import subprocess
import tarfile
import time
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from app.config import Config
from hal.types import HalError, HalTimeout

FRAMES = 3
LOG_LINES = 500
PACKAGES = (
    "roomnav",
    "numpy",
    "onnxruntime",
    "opencv-python-headless",
    "python-can",
    "canopen",
    "pyserial",
    "pyrealsense2",
    "structlog",
    "transitions",
    "mujoco",
)


class _Bundle:
    def __init__(self) -> None:
        self.files: dict[str, bytes] = {}
        self.missing: dict[str, str] = {}

    def add(self, name: str, data: bytes | str) -> None:
        self.files[name] = data.encode() if isinstance(data, str) else data

    def add_json(self, name: str, doc: Any) -> None:
        self.add(name, json.dumps(doc, indent=2, default=str) + "\n")


def versions() -> dict[str, Any]:
    packages: dict[str, str | None] = {}
    for name in PACKAGES:
        try:
            packages[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            packages[name] = None
    return {
        "python": platform.python_version(),
        "platform": platform.platform(),
        "machine": platform.machine(),
        "kernel": platform.release(),
        "packages": packages,
    }


def _log(bundle: _Bundle, log_file: Path | None) -> None:
    if log_file is not None:
        try:
            lines = log_file.read_text(errors="replace").splitlines()[-LOG_LINES:]
            bundle.add("log.txt", "\n".join(lines) + "\n")
            return
        except OSError as exc:
            bundle.missing["log.txt"] = f"{log_file}: {exc.strerror or exc}"
            return
    exe = shutil.which("journalctl")
    if exe is None:
        bundle.missing["log.txt"] = "journalctl is not installed; pass --log FILE"
        return
    proc = subprocess.run(
        [exe, "-u", "roomnav", "-n", str(LOG_LINES), "--no-pager", "-o", "cat"],
        capture_output=True,
        text=True,
        timeout=30,
    )
    if proc.returncode != 0 or not proc.stdout.strip() or proc.stdout.startswith("-- No entries"):
        why = (proc.stderr.strip().splitlines() or ["no entries for roomnav"])[0]
        bundle.missing["log.txt"] = f"journalctl: {why}; pass --log FILE"
        return
    bundle.add("log.txt", proc.stdout)


def _status(bundle: _Bundle, cfg: Config) -> None:
    from app.control import ControlError, call

    try:
        reply = call(cfg.service.control_socket, {"op": "status"}, timeout_s=5.0)
    except ControlError as exc:
        bundle.missing["status.json"] = str(exc)
        return
    bundle.add_json("status.json", reply)


def _png(rgb: np.ndarray) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".png", np.ascontiguousarray(rgb[:, :, ::-1]))
    if not ok:
        raise ValueError("PNG encoding failed")
    return buf.tobytes()


def _scan_doc(scan: Any) -> dict[str, Any]:
    return {
        "scan_number": scan.scan_number,
        "timestamp": scan.timestamp,
        "status": scan.status,
        "protective_field": scan.protective_field,
        "warning_field": scan.warning_field,
        "angles_rad": [round(float(a), 5) for a in scan.angles],
        "ranges_m": [round(float(r), 3) for r in scan.ranges],
        "protective": [bool(b) for b in scan.protective],
        "warning": [bool(b) for b in scan.warning],
    }


def _sensors_sim(bundle: _Bundle, cfg: Config) -> None:
    from hal.config import CameraConfig
    from hal.sim.rig import SimRig

    with SimRig(cfg.sim.world, variant=cfg.sim.variant or None, start=cfg.sim.start or None) as rig:
        camera = rig.open_camera(
            CameraConfig(backend="sim", width=cfg.camera.width, height=cfg.camera.height)
        )
        lidar = rig.open_lidar()
        for i in range(FRAMES):
            bundle.add(f"frames/frame-{i}.png", _png(camera.read().color))
            rig.advance(0.2)
        scan = None
        for _ in range(50):  # lock-step: the unthreaded reader parses what the emulator wrote
            rig.step()
            try:
                scan = lidar.read(timeout=0.0)
                break
            except HalTimeout:
                continue
        if scan is None:
            bundle.missing["scan.json"] = "the simulated scanner sent nothing"
        else:
            bundle.add_json("scan.json", _scan_doc(scan))


def _sensors(bundle: _Bundle, cfg: Config) -> None:
    from hal import open_camera, open_lidar

    try:
        camera = open_camera(cfg.camera)
        try:
            for i in range(FRAMES):
                bundle.add(f"frames/frame-{i}.png", _png(camera.read(timeout=2.0).color))
        finally:
            camera.close()
    except HalError as exc:
        bundle.missing["frames/"] = f"camera: {exc} (is the service running? it holds the camera)"
    try:
        lidar = open_lidar(cfg.lidar)
        try:
            bundle.add_json("scan.json", _scan_doc(lidar.read(timeout=1.0)))
        finally:
            lidar.close()
    except HalError as exc:
        bundle.missing["scan.json"] = f"scanner: {exc}"


def record_bundle(
    cfg: Config, out: Path, *, config_path: Path | None, simulate: bool, log_file: Path | None = None
) -> dict[str, Any]:
    """Write the bundle to ``out``; returns the manifest."""
    bundle = _Bundle()
    if config_path is not None:
        bundle.add("config.toml", config_path.read_bytes())
    else:
        bundle.missing["config.toml"] = "no --config given: the defaults were used"
    bundle.add_json("config.json", dataclasses.asdict(cfg))
    bundle.add_json("versions.json", versions())
    _log(bundle, log_file)
    _status(bundle, cfg)
    if simulate:
        _sensors_sim(bundle, cfg)
    else:
        _sensors(bundle, cfg)
    manifest = {
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "host": platform.node(),
        "simulated": simulate,
        "files": sorted(bundle.files),
        "missing": bundle.missing,
    }
    bundle.add_json("manifest.json", manifest)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".part")
    with tarfile.open(tmp, "w:gz") as tar:
        for name, data in sorted(bundle.files.items()):
            info = tarfile.TarInfo(f"roomnav-bundle/{name}")
            info.size = len(data)
            info.mtime = int(time.time())
            tar.addfile(info, io.BytesIO(data))
    tmp.replace(out)  # a half-written bundle never carries the final name
    return manifest
