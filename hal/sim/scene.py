"""World -> MuJoCo model, built with ``mujoco.MjSpec`` (textures passed as RGB arrays, no files).

The model is static apart from one mocap body, the robot, which carries the camera and the
LiDAR origin; it is moved kinematically (``mj_kinematics`` + ``mj_camlight``), never simulated,
because collisions are decided in 2D by ``hal.sim.geometry`` (exact and cheap).

Geom groups keep the robot out of its own sensors and keep the ray caster fast:
  0  walls, props: rendered and hit by the LiDAR
  1  floors and floor markings: rendered, not hit (the scan plane is 0.2 m above them)
  2  parts that never cut the scan plane (lintels, posters above it, rack contents behind the
     rack's solid base): rendered, skipped by the rays
  3  the robot's own body: neither rendered by its camera nor hit by its rays
  4  ray proxies (a pillar's plain cylinder inside its textured mesh): hit, not rendered

Software GL pays per draw call, so a rack's frame and its boxes are merged into a few meshes
(boxes share one texture atlas); that keeps a 320x240 frame near 5 ms.

A 2D MuJoCo texture covers the +z face of a box once (``texuniform`` off, ``texrepeat`` 1), so
each wall piece and poster is a box turned to face into its room: local x = the viewer's right,
local y = up, local z = the inward normal. Every wall piece shows its own crop of one texture per
room side, so the pattern runs on unbroken across doorways.
"""

from __future__ import annotations

import ctypes.util
import math
import os

if "MUJOCO_GL" not in os.environ:  # before mujoco picks its GL backend: Mesa EGL, else OSMesa
    os.environ["MUJOCO_GL"] = "egl" if ctypes.util.find_library("EGL") else "osmesa"

from dataclasses import dataclass
from functools import lru_cache

import mujoco
import numpy as np

from hal.sim import textures
from hal.sim.geometry import ROBOT_LENGTH_M, ROBOT_WIDTH_M, Pose2D
from hal.sim.world import COVER_DEPTH_M, POSTER_DEPTH_M, SIDES, World
from hal.types import UInt8Image

GROUP_WORLD = 0
GROUP_FLOOR = 1
GROUP_VISUAL = 2
GROUP_ROBOT = 3
GROUP_RAY = 4

POSTER_PX_PER_M = 220  # posters are the finest landmarks: denser than walls
FLOOR_PX_PER_M = 24
ROBOT_BODY = "robot"
CAMERA = "rgb"


@dataclass(frozen=True, slots=True)
class CameraSpec:
    """The D435i colour camera on the robot: forward-facing, ``height_m`` above the floor.

    MuJoCo renders square pixels from a vertical FOV; fovy 42 deg is the D435i colour vFOV, and
    at 4:3 (640x480, 320x240) that gives a 54 deg hFOV, as the real camera's 4:3 modes crop.
    """

    height_m: float = 0.5
    forward_m: float = 0.25  # ahead of the footprint centre (the wheel axle)
    fovy_deg: float = 42.0


@dataclass(frozen=True, slots=True)
class LidarSpec:
    """A SICK S300: 541 beams over 270 deg (0.5 deg), index 0 at -135 deg (right), CCW positive."""

    height_m: float = 0.2
    forward_m: float = 0.25
    beams: int = 541
    fov_deg: float = 270.0
    max_range_m: float = 30.0

    def angles(self) -> np.ndarray:
        half = math.radians(self.fov_deg / 2)
        return np.linspace(-half, half, self.beams)


@dataclass
class SimScene:
    """A compiled world: the MuJoCo model plus the ids the renderer and ray caster need."""

    world: World
    model: mujoco.MjModel
    camera: CameraSpec
    lidar: LidarSpec
    robot_body_id: int
    mocap_id: int
    camera_id: int
    geom_room: np.ndarray  # room index of every geom (-1 = none), for segmentation masks
    room_names: tuple[str, ...]

    def geom_id(self, name: str) -> int:
        """Geom id by name: ``poster:<name>``, ``pillar:<name>``, ``robot:body``."""
        gid = int(mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, name))
        if gid < 0:
            raise KeyError(f"no geom {name!r} in the scene of {self.world.name!r}")
        return gid

    def set_robot_pose(self, data: mujoco.MjData, pose: Pose2D) -> None:
        """Move the robot body and refresh the camera pose (mj_camlight after mj_kinematics)."""
        data.mocap_pos[self.mocap_id] = (pose.x, pose.y, 0.0)
        data.mocap_quat[self.mocap_id] = (math.cos(pose.yaw / 2), 0.0, 0.0, math.sin(pose.yaw / 2))
        mujoco.mj_kinematics(self.model, data)
        mujoco.mj_camlight(self.model, data)


class _MeshBuilder:
    """Accumulates boxes and cylinder sides into one triangle mesh with texture coordinates."""

    def __init__(self) -> None:
        self.verts: list[float] = []
        self.faces: list[int] = []
        self.texcoords: list[float] = []

    def quad(self, corners: list[np.ndarray], uv: tuple[float, float, float, float] | None) -> None:
        """Corners bottom-left, bottom-right, top-right, top-left seen from outside (CCW)."""
        base = len(self.verts) // 3
        for c in corners:
            self.verts.extend(float(v) for v in c)
        if uv is not None:
            u0, v0, u1, v1 = uv  # v0 = top row of the image
            self.texcoords.extend([u0, v1, u1, v1, u1, v0, u0, v0])
        self.faces.extend([base, base + 1, base + 2, base, base + 2, base + 3])

    def box(self, center: tuple[float, float, float], half: tuple[float, float, float],
            uvs: list[tuple[float, float, float, float]] | None = None) -> None:
        """An axis-aligned box; ``uvs`` gives the atlas cell of faces +x, -x, +y, -y, +z, -z."""
        c, h = np.asarray(center), np.asarray(half)
        axes = np.eye(3)
        up = axes[2]
        normals = (axes[0], -axes[0], axes[1], -axes[1], axes[2], -axes[2])
        for f, n in enumerate(normals):
            if f < 4:
                right, vert = np.cross(-n, up), up
            else:  # top seen from above: x right, y up the image
                right, vert = axes[0] * (1 if f == 4 else -1), axes[1]
            nh, rh, vh = abs(n @ h), abs(right @ h), abs(vert @ h)
            o = c + n * nh
            corners = [o - right * rh - vert * vh, o + right * rh - vert * vh,
                       o + right * rh + vert * vh, o - right * rh + vert * vh]
            self.quad(corners, uvs[f] if uvs is not None else None)

    def cylinder_side(
        self, center: tuple[float, float], radius: float, height: float, segments: int = 32
    ) -> None:
        """The side of a vertical cylinder; u runs once around (counter-clockwise), v from the top."""
        cx, cy = center
        for k in range(segments):
            a0, a1 = 2 * math.pi * k / segments, 2 * math.pi * (k + 1) / segments
            p0 = np.array([cx + radius * math.cos(a0), cy + radius * math.sin(a0), 0.0])
            p1 = np.array([cx + radius * math.cos(a1), cy + radius * math.sin(a1), 0.0])
            top = np.array([0.0, 0.0, height])
            self.quad([p0, p1, p1 + top, p0 + top], (k / segments, 0.0, (k + 1) / segments, 1.0))


def _quat(x_axis: tuple[float, float, float], y_axis: tuple[float, float, float]) -> list[float]:
    x = np.asarray(x_axis, np.float64)
    y = np.asarray(y_axis, np.float64)
    mat = np.stack([x, y, np.cross(x, y)], axis=1).ravel()
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, mat)
    return [float(v) for v in q]


def _yaw_quat(yaw: float) -> list[float]:
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


@lru_cache(maxsize=256)
def _side_texture(style: str, seed: int, width_px: int, height_px: int) -> UInt8Image:
    # cached: tests and tools build several simulators of the same world in one process
    img = textures.wall_texture(style, seed, width_px, height_px)
    img.setflags(write=False)
    return img


class _Builder:
    def __init__(self, world: World, lidar: LidarSpec) -> None:
        self.world = world
        self.scan_z = lidar.height_m
        self.spec = mujoco.MjSpec()
        self.spec.modelname = world.name
        self.n_tex = 0
        self.geom_rooms: dict[str, int] = {}
        self.room_index = {r.name: i for i, r in enumerate(world.rooms)}

    def material(
        self, image: UInt8Image | None, rgba: tuple[float, ...] = (1, 1, 1, 1), cube: bool = False
    ) -> str:
        """A material, textured when ``image`` is given (a cube texture: 6 faces stacked)."""
        name = f"mat{self.n_tex}"
        mat = self.spec.add_material(name=name, rgba=list(rgba), specular=0.05, shininess=0.1)
        if image is not None:
            h, w = image.shape[:2]
            kind = mujoco.mjtTexture.mjTEXTURE_CUBE if cube else mujoco.mjtTexture.mjTEXTURE_2D
            tex = self.spec.add_texture(name=f"tex{self.n_tex}", type=kind, width=w, height=h, nchannel=3)
            tex.data = np.ascontiguousarray(image).tobytes()
            mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = tex.name
            mat.texrepeat = [1, 1]
            mat.texuniform = False
        self.n_tex += 1
        return name

    def group(self, z0: float, z1: float) -> int:
        """GROUP_WORLD for a part that cuts the scan plane, else GROUP_VISUAL."""
        return GROUP_WORLD if z0 <= self.scan_z <= z1 else GROUP_VISUAL

    def geom(
        self, room: str | None, parent: mujoco.MjsBody | None = None, name: str = "", **kw: object
    ) -> None:
        body = parent if parent is not None else self.spec.worldbody
        # named, because the compiler orders geoms by body, not by creation
        name = name or f"g{len(self.geom_rooms)}"
        body.add_geom(name=name, contype=0, conaffinity=0, **kw)
        self.geom_rooms[name] = self.room_index.get(room, -1) if room else -1

    # ------------------------------------------------------------------------------ parts

    def walls(self) -> None:
        w = self.world
        ppm = textures.PX_PER_M
        h = w.wall_thickness / 2
        for room in w.rooms:
            for side in SIDES:
                frame = w.side_frame(room.name, side)
                tex = _side_texture(
                    room.style,
                    textures.derive_seed(room.seed, side),
                    max(8, round(frame.length * ppm)),
                    max(8, round(w.wall_height * ppm)),
                )
                right = (frame.right[0], frame.right[1], 0.0)
                quat = _quat(right, (0.0, 0.0, 1.0))
                for piece in (p for p in w.walls if p.room == room.name and p.side == side):
                    c0, c1 = round(piece.s0 * ppm), max(round(piece.s0 * ppm) + 1, round(piece.s1 * ppm))
                    r0 = round((w.wall_height - piece.z1) * ppm)
                    r1 = max(r0 + 1, round((w.wall_height - piece.z0) * ppm))
                    crop = np.ascontiguousarray(tex[r0:r1, c0:c1])
                    cx, cy = frame.point((piece.s0 + piece.s1) / 2, -h / 2)
                    self.geom(
                        room.name,
                        type=mujoco.mjtGeom.mjGEOM_BOX,
                        size=[(piece.s1 - piece.s0) / 2, (piece.z1 - piece.z0) / 2, h / 2],
                        pos=[cx, cy, (piece.z0 + piece.z1) / 2],
                        quat=quat,
                        material=self.material(crop),
                        group=self.group(piece.z0, piece.z1),
                    )

    def posters(self) -> None:
        w = self.world
        for p in w.posters:
            frame = w.side_frame(p.room, p.wall)
            quat = _quat((frame.right[0], frame.right[1], 0.0), (0.0, 0.0, 1.0))
            pw, ph = p.size
            img = textures.poster_texture(p.seed, round(pw * POSTER_PX_PER_M), round(ph * POSTER_PX_PER_M))
            cx, cy = frame.point(p.along, POSTER_DEPTH_M / 2)
            self.geom(
                p.room,
                name=f"poster:{p.name}",
                type=mujoco.mjtGeom.mjGEOM_BOX,
                size=[pw / 2, ph / 2, POSTER_DEPTH_M / 2],
                pos=[cx, cy, p.z],
                quat=quat,
                material=self.material(img),
                group=self.group(p.z - ph / 2, p.z + ph / 2),
            )
            if p.covered:
                margin = 0.04
                cw, ch = pw + 2 * margin, ph + 2 * margin
                cover = textures.cover_texture(p.seed + 1, round(cw * 64), round(ch * 64))
                cx, cy = frame.point(p.along, POSTER_DEPTH_M + COVER_DEPTH_M / 2)
                self.geom(
                    p.room,
                    type=mujoco.mjtGeom.mjGEOM_BOX,
                    size=[cw / 2, ch / 2, COVER_DEPTH_M / 2],
                    pos=[cx, cy, p.z],
                    quat=quat,
                    material=self.material(cover),
                    group=self.group(p.z - ch / 2, p.z + ch / 2),
                )

    def floors(self) -> None:
        for room in self.world.rooms:
            x0, y0, x1, y1 = room.rect
            img = textures.floor_texture(
                room.style,
                textures.derive_seed(room.seed, "floor"),
                max(8, round((x1 - x0) * FLOOR_PX_PER_M)),
                max(8, round((y1 - y0) * FLOOR_PX_PER_M)),
            )
            self.geom(
                room.name,
                type=mujoco.mjtGeom.mjGEOM_BOX,
                size=[(x1 - x0) / 2, (y1 - y0) / 2, 0.05],
                pos=[(x0 + x1) / 2, (y0 + y1) / 2, -0.05],
                material=self.material(img),
                group=GROUP_FLOOR,
            )
        for m in self.world.markings:
            dx, dy = m.end[0] - m.start[0], m.end[1] - m.start[1]
            length = math.hypot(dx, dy)
            rgba = (m.color[0] / 255, m.color[1] / 255, m.color[2] / 255, 1.0)
            self.geom(
                self.world.room_at(*m.start),
                type=mujoco.mjtGeom.mjGEOM_BOX,
                size=[length / 2 + m.width / 2, m.width / 2, 0.001],
                pos=[(m.start[0] + m.end[0]) / 2, (m.start[1] + m.end[1]) / 2, 0.001],
                quat=_yaw_quat(math.atan2(dy, dx)),
                material=self.material(None, rgba),
                group=GROUP_FLOOR,
            )

    def mesh(self, name: str, mb: _MeshBuilder, room: str | None, body: mujoco.MjsBody | None,
             material: str, group: int) -> None:
        mesh = self.spec.add_mesh(name=name)
        mesh.inertia = mujoco.mjtMeshInertia.mjMESH_INERTIA_SHELL  # visual only: any shape compiles
        mesh.maxhullvert = 4  # never collided with: keep the compiler's convex hull trivial
        mesh.uservert = mb.verts
        mesh.userface = mb.faces
        if mb.texcoords:
            mesh.usertexcoord = mb.texcoords
            mesh.userfacetexcoord = mb.faces
        self.geom(room, body, type=mujoco.mjtGeom.mjGEOM_MESH, meshname=name, material=material, group=group)

    def shelves(self) -> None:
        box = mujoco.mjtGeom.mjGEOM_BOX
        for s in self.world.shelves:
            room = self.world.room_at(*s.at)
            body = self.spec.worldbody.add_body(
                name=f"shelf:{s.name}", pos=[s.at[0], s.at[1], 0.0], quat=_yaw_quat(math.radians(s.yaw_deg))
            )
            length, depth, height = s.size
            rng = np.random.default_rng(s.seed)
            kick = 0.3  # a solid base, so the 0.2 m scan plane sees the rack and not its legs
            self.geom(room, body, type=box, size=[length / 2, depth / 2, kick / 2], pos=[0, 0, kick / 2],
                      material=self.material(None, (0.25, 0.25, 0.27, 1)), group=GROUP_WORLD)
            # textured back panels (one per face): features between the boxes, unique per rack
            panel_h = height - kick
            for side, right in ((1.0, (-1.0, 0.0, 0.0)), (-1.0, (1.0, 0.0, 0.0))):
                img = textures.rack_back_texture(
                    textures.derive_seed(s.seed, "back", side),
                    round(length * textures.PX_PER_M), round(panel_h * textures.PX_PER_M),
                )
                self.geom(room, body, type=box, size=[length / 2, panel_h / 2, 0.005],
                          pos=[0.0, side * 0.006, kick + panel_h / 2], quat=_quat(right, (0.0, 0.0, 1.0)),
                          material=self.material(img), group=GROUP_VISUAL)
            uprights, beams, boxes = _MeshBuilder(), _MeshBuilder(), _MeshBuilder()
            bays = max(1, round(length / 1.3))
            for k in range(bays + 1):
                x = -length / 2 + 0.04 + k * (length - 0.08) / bays
                for y in (-depth / 2 + 0.04, depth / 2 - 0.04):
                    uprights.box((x, y, height / 2), (0.04, 0.04, height / 2))
            level_h = (height - kick) / s.levels
            slots: list[tuple[tuple[float, float, float], tuple[float, float, float]]] = []
            for i in range(s.levels):
                z = kick + i * level_h
                for y in (-depth / 2 + 0.03, depth / 2 - 0.03):
                    beams.box((0.0, y, z + 0.05), (length / 2, 0.03, 0.05))
                x = -length / 2 + 0.1
                while x < length / 2 - 0.3:
                    bw = float(rng.uniform(0.25, 0.7))
                    bh = float(rng.uniform(0.35, 0.9)) * (level_h - 0.12)
                    bd = float(rng.uniform(0.6, 0.95)) * depth
                    if x + bw > length / 2 - 0.1:
                        break
                    if rng.random() < 0.8:  # some slots stay empty
                        slots.append(((x + bw / 2, 0.0, z + 0.1 + bh / 2), (bw / 2 - 0.01, bd / 2, bh / 2)))
                    x += bw
            beams_z = [kick + i * level_h for i in range(s.levels)]
            self._rack_labels(s.name, s.seed, (length, depth, kick), beams_z, room, body)
            self.mesh(f"uprights:{s.name}", uprights, room, body, self.material(None, (0.15, 0.3, 0.7, 1)),
                      GROUP_VISUAL)
            self.mesh(f"beams:{s.name}", beams, room, body, self.material(None, (0.95, 0.45, 0.05, 1)),
                      GROUP_VISUAL)
            if slots:
                # one atlas row of six faces per box
                cell = 64
                atlas = np.concatenate(
                    [textures.box_faces(int(rng.integers(2**31)), cell).reshape(6, cell, cell, 3)
                     .transpose(1, 0, 2, 3).reshape(cell, 6 * cell, 3) for _ in slots], axis=0)
                for n, (c, half) in enumerate(slots):
                    v0, v1 = n / len(slots), (n + 1) / len(slots)
                    boxes.box(c, half, [(f / 6, v0, (f + 1) / 6, v1) for f in range(6)])
                self.mesh(f"boxes:{s.name}", boxes, room, body, self.material(np.ascontiguousarray(atlas)),
                          GROUP_VISUAL)

    def _rack_labels(
        self, name: str, seed: int, dims: tuple[float, float, float], levels: list[float],
        room: str | None, body: mujoco.MjsBody,
    ) -> None:
        """Location labels on every beam face and hazard marks on the base: one atlas per rack,
        because bare orange beams and a grey base give the matcher nothing at close range."""
        length, depth, kick = dims
        ppm = 256  # labels are small print
        width = round(length * ppm)
        rows: list[tuple[UInt8Image, float, float, float]] = []  # strip, side, z0, z1
        for side in (-1.0, 1.0):
            kick_seed = textures.derive_seed(seed, "kick", side)
            strip = textures.rack_label_strip(kick_seed, width, round(kick * ppm), kick=True)
            rows.append((strip, side, 0.0, kick))
            for i, z in enumerate(levels):
                beam_seed = textures.derive_seed(seed, "beam", i, side)
                strip = textures.rack_label_strip(beam_seed, width, round(0.1 * ppm))
                rows.append((strip, side, z, z + 0.1))
        atlas = np.concatenate([r[0] for r in rows], axis=0)
        total = atlas.shape[0]
        mb = _MeshBuilder()
        top = 0
        for strip, side, z0, z1 in rows:
            y = side * (depth / 2 + 0.003)
            right = np.array([-side, 0.0, 0.0])  # the viewer's right, facing the rack from that side
            half = right * length / 2
            low, high = np.array([0.0, y, z0]), np.array([0.0, y, z1])
            corners = [low - half, low + half, high + half, high - half]
            mb.quad(corners, (0.0, top / total, 1.0, (top + strip.shape[0]) / total))
            top += strip.shape[0]
        self.mesh(f"labels:{name}", mb, room, body, self.material(np.ascontiguousarray(atlas)), GROUP_VISUAL)

    def pillars(self) -> None:
        for p in self.world.pillars:
            room = self.world.room_at(*p.at)
            hgt = self.world.wall_height
            # the scanner sees a plain cylinder; the camera a textured one 5 mm proud of it
            self.geom(room, type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[p.radius, hgt / 2, 0],
                      pos=[p.at[0], p.at[1], hgt / 2], group=GROUP_RAY)
            r = p.radius + 0.005
            img = textures.pillar_texture(textures.derive_seed("pillar", p.name), 2 * math.pi * r, hgt)
            mb = _MeshBuilder()
            mb.cylinder_side((p.at[0], p.at[1]), r, hgt)
            self.mesh(f"pillar:{p.name}", mb, room, None, self.material(img), GROUP_WORLD)

    def boxes(self) -> None:
        for b in self.world.boxes:
            faces = textures.box_faces(textures.derive_seed("box", b.seed, b.name))
            sx, sy, sz = b.size
            self.geom(self.world.room_at(*b.at), type=mujoco.mjtGeom.mjGEOM_BOX,
                      size=[sx / 2, sy / 2, sz / 2], pos=[b.at[0], b.at[1], sz / 2],
                      quat=_yaw_quat(math.radians(b.yaw_deg)), material=self.material(faces, cube=True),
                      group=self.group(0.0, b.size[2]))

    def lights(self) -> None:
        lit = self.world.lighting
        hl = self.spec.visual.headlight
        hl.ambient = [lit.ambient] * 3
        hl.diffuse = [lit.headlight] * 3
        hl.specular = [0.0, 0.0, 0.0]
        for light in lit.lights:
            self.spec.worldbody.add_light(
                type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL,
                dir=list(light.direction),
                diffuse=[light.intensity] * 3,
                specular=[0.0, 0.0, 0.0],
                castshadow=0,
            )

    def robot(self, cam: CameraSpec) -> None:
        body = self.spec.worldbody.add_body(name=ROBOT_BODY, mocap=True, pos=[0, 0, 0])
        self.geom(None, body, name="robot:body", type=mujoco.mjtGeom.mjGEOM_BOX,
                  size=[ROBOT_LENGTH_M / 2, ROBOT_WIDTH_M / 2, 0.15], pos=[0, 0, 0.15],
                  material=self.material(None, (0.9, 0.5, 0.1, 1)), group=GROUP_ROBOT)
        # MuJoCo cameras look along their -z with +y up: x = robot right (-y), y = up
        body.add_camera(name=CAMERA, pos=[cam.forward_m, 0.0, cam.height_m],
                        quat=_quat((0.0, -1.0, 0.0), (0.0, 0.0, 1.0)), fovy=cam.fovy_deg)


def build_scene(world: World, camera: CameraSpec | None = None, lidar: LidarSpec | None = None) -> SimScene:
    """Compile ``world`` (with its variant already applied) into a MuJoCo model."""
    camera = camera or CameraSpec()
    lidar = lidar or LidarSpec()
    b = _Builder(world, lidar)
    b.floors()
    b.walls()
    b.posters()
    b.shelves()
    b.pillars()
    b.boxes()
    b.lights()
    b.robot(camera)
    vis = b.spec.visual
    vis.global_.offwidth = 640
    vis.global_.offheight = 480
    # no multisampling: 4x MSAA doubles llvmpipe's frame time and the matcher does not need it
    vis.quality.offsamples = 0
    model = b.spec.compile()
    # near/far planes are fractions of the model extent: 2 cm near, far past the longest view
    x0, y0, x1, y1 = world.bounds
    far = 2.0 * math.hypot(x1 - x0, y1 - y0) + 10.0
    model.vis.map.znear = 0.02 / model.stat.extent
    model.vis.map.zfar = far / model.stat.extent
    robot_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, ROBOT_BODY)
    return SimScene(
        world=world,
        model=model,
        camera=camera,
        lidar=lidar,
        robot_body_id=robot_id,
        mocap_id=int(model.body_mocapid[robot_id]),
        camera_id=mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, CAMERA),
        geom_room=np.array([b.geom_rooms[model.geom(i).name] for i in range(model.ngeom)], np.int32),
        room_names=tuple(r.name for r in world.rooms),
    )
