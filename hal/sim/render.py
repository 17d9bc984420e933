"""Camera rendering and LiDAR ray casting of a built scene.

Rendering uses MuJoCo's OpenGL renderer on a software context (Mesa llvmpipe through EGL, or
OSMesa): no GPU needed, bit-identical frames for the same state. One GL context and one
offscreen buffer (640x480) serve every image size: a smaller image is a smaller viewport.
Colour and depth come from the same render pass.

The scanner is ``mj_multiRay`` from the LiDAR origin in the scan plane, restricted to geom
group 0 and excluding the robot's body, so the robot never sees itself.
"""

from __future__ import annotations

import atexit
import ctypes.util
import math
import os
import threading
import weakref
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

if "MUJOCO_GL" not in os.environ:  # before mujoco picks its GL backend: Mesa EGL, else OSMesa
    os.environ["MUJOCO_GL"] = "egl" if ctypes.util.find_library("EGL") else "osmesa"

from dataclasses import dataclass
from types import TracebackType

import mujoco
import numpy as np
import numpy.typing as npt

from hal.sim.geometry import Pose2D
from hal.sim.scene import GROUP_RAY, GROUP_ROBOT, GROUP_WORLD, SimScene
from hal.types import HalOpenError, Intrinsics, UInt8Image

SIZES: tuple[tuple[int, int], ...] = ((320, 240), (640, 480))

# GL contexts must be freed before the interpreter tears the GL library down: close any renderer
# its owner forgot, at exit
_LIVE: weakref.WeakSet[SceneRenderer] = weakref.WeakSet()


@atexit.register
def _close_all() -> None:
    for renderer in list(_LIVE):
        renderer.close()


def intrinsics_for(width: int, height: int, fovy_deg: float) -> Intrinsics:
    """Pinhole intrinsics of MuJoCo's camera: square pixels, principal point at the centre.

    Pixel centres are at integer coordinates (OpenCV / librealsense), so the centre of a W-wide
    image is (W - 1) / 2.
    """
    f = (height / 2) / math.tan(math.radians(fovy_deg) / 2)
    return Intrinsics(width, height, f, f, (width - 1) / 2, (height - 1) / 2)


@dataclass(frozen=True, slots=True)
class RenderedImage:
    color: UInt8Image
    depth: npt.NDArray[np.float32] | None  # z-depth in metres, 0 where nothing was hit


def _gl_context(width: int, height: int) -> Any:
    backend = os.environ.get("MUJOCO_GL", "egl")
    gl_cls = getattr(mujoco, "GLContext", None)
    if gl_cls is None:
        raise HalOpenError(f"MuJoCo has no offscreen GL backend for MUJOCO_GL={backend!r}; use egl or osmesa")
    try:
        ctx = gl_cls(width, height)
        with ctx.as_current():
            pass
    except Exception as exc:  # the GL stacks raise anything from ImportError to their own errors
        hint = "libegl1 + libegl-mesa0" if backend == "egl" else "libosmesa6"
        other = "osmesa" if backend == "egl" else "egl"
        raise HalOpenError(
            f"cannot create a MuJoCo {backend} GL context ({type(exc).__name__}: {exc}); install {hint} "
            f"(./setup.sh does) or run with MUJOCO_GL={other}"
        ) from exc
    return ctx


class SceneRenderer:
    """Renders the robot's camera view of a scene. Use as a context manager, or call close().

    Any thread may render, one at a time: the GL context is made current for each call and
    released after it (an EGL context current in one thread cannot be used by another).
    """

    def __init__(self, scene: SimScene, max_size: tuple[int, int] = (640, 480)) -> None:
        self.scene = scene
        model = scene.model
        if max_size[0] > model.vis.global_.offwidth or max_size[1] > model.vis.global_.offheight:
            raise HalOpenError(f"render size {max_size} exceeds the model's offscreen buffer")
        self._lock = threading.Lock()
        self._ctx: Any = _gl_context(*max_size)
        self._mjr: mujoco.MjrContext | None = None
        try:
            with self._ctx.as_current():
                self._mjr = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_100)
                mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._mjr)
                self._mjr.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
        except mujoco.FatalError as exc:
            self._ctx.free()
            self._ctx = None
            raise HalOpenError(
                f"MuJoCo could not render with MUJOCO_GL={os.environ.get('MUJOCO_GL')!r} ({exc}); "
                "import hal.sim modules before mujoco, or set MUJOCO_GL=egl (or osmesa) yourself"
            ) from exc
        self._scn = mujoco.MjvScene(model, maxgeom=max(1000, 2 * model.ngeom))
        for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION,
                     mujoco.mjtRndFlag.mjRND_SKYBOX, mujoco.mjtRndFlag.mjRND_HAZE):
            self._scn.flags[flag] = 0  # none of these exist in the world: skip their passes
        self._opt = mujoco.MjvOption()
        self._opt.geomgroup[GROUP_ROBOT] = 0  # the robot's own body is never in its camera
        self._opt.geomgroup[GROUP_RAY] = 0  # ray-cast proxies hidden inside visual meshes
        self._cam = mujoco.MjvCamera()
        self._cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._cam.fixedcamid = scene.camera_id
        near = model.vis.map.znear * model.stat.extent
        far = model.vis.map.zfar * model.stat.extent
        self._near, self._far = float(near), float(far)
        _LIVE.add(self)

    def __enter__(self) -> SceneRenderer:
        return self

    def __exit__(
        self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def close(self) -> None:
        """Free the GL resources (idempotent). MuJoCo needs this before the process exits."""
        with self._lock:
            if self._mjr is not None and self._ctx is not None:
                with self._ctx.as_current():
                    self._mjr.free()
            self._mjr = None
            if self._ctx is not None:
                self._ctx.free()
                self._ctx = None

    @contextmanager
    def _current(self) -> Iterator[mujoco.MjrContext]:
        """The render context, current in this thread for the duration (and then released)."""
        with self._lock:
            if self._ctx is None or self._mjr is None:
                raise HalOpenError("renderer is closed")
            with self._ctx.as_current():
                yield self._mjr

    def _update(self, data: mujoco.MjData) -> None:
        mujoco.mjv_updateScene(
            self.scene.model, data, self._opt, None, self._cam, mujoco.mjtCatBit.mjCAT_ALL, self._scn
        )

    def render(self, data: mujoco.MjData, size: tuple[int, int], depth: bool = False) -> RenderedImage:
        """Colour (HxWx3 uint8 RGB) and optionally z-depth (HxW float32 m) of the camera view."""
        w, h = size
        rect = mujoco.MjrRect(0, 0, w, h)
        rgb = np.empty((h, w, 3), np.uint8)
        zbuf = np.empty((h, w), np.float32) if depth else None
        with self._current() as mjr:
            self._update(data)
            mujoco.mjr_render(rect, self._scn, mjr)
            mujoco.mjr_readPixels(rgb, zbuf, rect, mjr)
        color = np.ascontiguousarray(np.flipud(rgb))  # GL rows run bottom-up
        return RenderedImage(color, None if zbuf is None else self._metric_depth(np.flipud(zbuf)))

    def _metric_depth(self, zbuf: np.ndarray) -> npt.NDArray[np.float32]:
        # MuJoCo renders reversed-Z (far = 0, near = 1); undo its projection in float64, as
        # mujoco.Renderer does, then mark far-plane pixels (nothing hit) as 0 = no data.
        zfar, znear = np.float32(self._far), np.float32(self._near)
        c = -(zfar + znear) / (zfar - znear)
        d = -(np.float32(2) * zfar * znear) / (zfar - znear)
        c = np.float32(-0.5) * c - np.float32(0.5)
        d = np.float32(-0.5) * d
        z = d / (zbuf.astype(np.float64) + c)
        z[z >= 0.999 * self._far] = 0.0
        return np.ascontiguousarray(z.astype(np.float32))

    def render_segmentation(self, data: mujoco.MjData, size: tuple[int, int]) -> npt.NDArray[np.int32]:
        """Geom id seen at every pixel (-1 = nothing): which room's surfaces are in view."""
        w, h = size
        rect = mujoco.MjrRect(0, 0, w, h)
        rgb = np.empty((h, w, 3), np.uint8)
        with self._current() as mjr:
            self._update(data)
            flags = self._scn.flags.copy()
            self._scn.flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = 1
            self._scn.flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = 1
            try:
                mujoco.mjr_render(rect, self._scn, mjr)
            finally:
                np.copyto(self._scn.flags, flags)
            mujoco.mjr_readPixels(rgb, None, rect, mjr)
        rgb = np.flipud(rgb).astype(np.int64)
        segid = rgb[..., 0] + rgb[..., 1] * 256 + rgb[..., 2] * 65536  # segid + 1, 0 = background
        lut = np.full(self._scn.ngeom + 1, -1, np.int32)
        for i in range(self._scn.ngeom):
            g = self._scn.geoms[i]
            if g.segid >= 0 and g.objtype == mujoco.mjtObj.mjOBJ_GEOM:
                lut[g.segid + 1] = g.objid
        return lut[np.clip(segid, 0, self._scn.ngeom)]


class LidarCaster:
    """Ray-casts the 541-beam scan; ``scan(data, pose)`` returns ranges in metres (float64).

    Beam i is at ``angles[i]`` (index 0 = -135 deg, right; 270 = straight ahead; 540 = +135 deg,
    left). A beam that hits nothing within ``max_range_m`` reads ``max_range_m``.
    """

    def __init__(self, scene: SimScene) -> None:
        self.scene = scene
        self.spec = scene.lidar
        self.angles = scene.lidar.angles()
        self._cos, self._sin = np.cos(self.angles), np.sin(self.angles)
        n = len(self.angles)
        self._vec = np.zeros((n, 3), np.float64)
        self._geomid = np.zeros(n, np.int32)
        self._dist = np.zeros(n, np.float64)
        self._groups = np.zeros(6, np.uint8)
        self._groups[GROUP_WORLD] = 1
        self._groups[GROUP_RAY] = 1

    def scan(self, data: mujoco.MjData, pose: Pose2D) -> np.ndarray:
        c, s = math.cos(pose.yaw), math.sin(pose.yaw)
        ox, oy = pose.transform(self.spec.forward_m, 0.0)
        self._vec[:, 0] = c * self._cos - s * self._sin
        self._vec[:, 1] = s * self._cos + c * self._sin
        origin = np.array([ox, oy, self.spec.height_m])
        mujoco.mj_multiRay(
            self.scene.model, data, origin, self._vec.ravel(), self._groups, 1, self.scene.robot_body_id,
            self._geomid, self._dist, None, len(self.angles), self.spec.max_range_m,
        )
        ranges = self._dist.copy()
        ranges[(self._geomid < 0) | (ranges < 0) | (ranges > self.spec.max_range_m)] = self.spec.max_range_m
        return ranges
