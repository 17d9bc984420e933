"""The sparse room graph G_r(V, E) and the map directory that stores it (docs/map-format.md).

Rooms are the vertices V; each directed edge a->b in E carries a *transit set*: the images the
robot saw while approaching and crossing from a into b, in approach order, and a cost. A map is a
directory::

    MAP/map.json        schema version, camera model, rooms, edges, images (sha256 of each file)
    MAP/images/*.png    exemplar and transit images (RGB, the recording's resolution)
    MAP/roomnet/        RoomNet's ONNX files and meta.json (written by the exporter, not here)

``load_map`` validates all of it and raises ``MapError`` naming the file and the problem;
``save_map`` writes a complete directory beside the target and renames it into place. Plans are
Dijkstra over the edge costs (networkx). Edits (rename, merge, split, remove) are pure functions
RoomGraph -> RoomGraph that refuse to leave the map invalid. No pickle anywhere: JSON and PNG.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import os
import re
import shutil
import statistics
import tempfile
from collections.abc import Collection, Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Final, Literal, TypeGuard

import cv2
import networkx as nx
import numpy as np
import numpy.typing as npt

from app.log import get_logger
from hal.types import Intrinsics, UInt8Image

log = get_logger(__name__)

MAP_FORMAT: Final = "roomnav-map"
SCHEMA_VERSION: Final = 1
MAP_FILE: Final = "map.json"
IMAGES_DIR: Final = "images"
ROOMNET_DIR: Final = "roomnet"
ROOMNET_FILES: Final = ("backbone.onnx", "head.onnx", "meta.json")
TRANSIT_CLASS: Final = "transit"  # RoomNet's (m+1)-th class: no room may take this name

_ROOM_NAME = re.compile(r"[^\W_][\w.\-]*")  # the label rule (app.labels.check_room_name)
_IMAGE_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9._\-]*")  # an id is also a file name

Weight = Literal["auto", "time", "distance"]


class MapError(ValueError):
    """A map directory is missing, malformed or inconsistent; the message names the file."""


class NoPath(MapError):  # the planner's word for it; a MapError
    """No sequence of edges leads from ``src`` to ``dst``; ``reachable`` is what can be reached."""

    def __init__(self, src: str, dst: str, reachable: Sequence[str]) -> None:
        self.src, self.dst, self.reachable = src, dst, list(reachable)
        super().__init__(
            f"no path from room {src!r} to room {dst!r}: from {src!r} the map reaches only "
            + (", ".join(self.reachable) if self.reachable else "itself")
        )


class MapEditError(MapError):
    """An edit was refused because it would leave the map invalid; nothing was written."""


# ------------------------------------------------------------------------------------ the graph


@dataclass(frozen=True, slots=True)
class CameraModel:
    """Pinhole intrinsics of the stored images (librealsense terms, as hal.types.Intrinsics)."""

    width: int
    height: int
    fx: float
    fy: float
    ppx: float
    ppy: float
    model: str = "none"
    coeffs: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)

    @classmethod
    def from_intrinsics(cls, intr: Intrinsics) -> CameraModel:
        return cls(intr.width, intr.height, intr.fx, intr.fy, intr.ppx, intr.ppy, intr.model, intr.coeffs)

    def to_intrinsics(self) -> Intrinsics:
        return Intrinsics(
            self.width, self.height, self.fx, self.fy, self.ppx, self.ppy, self.model, self.coeffs
        )

    def scaled(self, width: int, height: int) -> CameraModel:
        """The same camera with its images resized to ``width`` x ``height``."""
        kx, ky = width / self.width, height / self.height
        return replace(
            self,
            width=width,
            height=height,
            fx=self.fx * kx,
            fy=self.fy * ky,
            ppx=self.ppx * kx,
            ppy=self.ppy * ky,
        )

    @property
    def calibrated(self) -> bool:
        return self.fx > 0.0 and self.fy > 0.0


@dataclass(frozen=True, slots=True)
class MapImage:
    """One stored image: where it came from and how distinctive it is.

    ``approach_s`` / ``approach_m`` are set on transit images: time and odometry path length
    relative to the crossing (negative while approaching, positive once in the next room).
    """

    id: str
    file: str  # relative to the map directory: images/<id>.png
    sha256: str  # of the PNG file's bytes ("" until saved)
    room: str  # the room the robot was in when it saw this
    timestamp: float  # HAL clock, s, in its recording
    recording: str  # file name of the recording
    width: int
    height: int
    keypoints: int  # ORB keypoints detected in the stored image
    sharpness: float  # variance of the Laplacian of the stored image (gray, 0-255)
    approach_s: float | None = None
    approach_m: float | None = None


@dataclass(frozen=True, slots=True)
class RoomStats:
    """What the mapping drives saw of a room."""

    seconds: float = 0.0  # labelled time in the room, all recordings
    visits: int = 0  # separate stays (runs of labels) in the room
    recordings: tuple[str, ...] = ()
    centroid: tuple[float, float] | None = None  # mean odometry (x, y), in centroid_recording's frame
    centroid_recording: str | None = None


@dataclass(frozen=True, slots=True)
class Room:
    """A vertex of G_r: a room (any region between two visual transitions) and its exemplars."""

    name: str
    exemplars: tuple[str, ...]  # image ids: diverse, sharp views spread over the room
    stats: RoomStats = field(default_factory=RoomStats)


@dataclass(frozen=True, slots=True)
class TransitEdge:
    """A directed edge a->b of G_r: the transit set I_r seen crossing from ``src`` into ``dst``.

    ``cost_s`` is the median over crossings of the time from entering ``src`` to entering
    ``dst``; ``cost_m`` the same in odometry path length (None without odometry).
    """

    src: str
    dst: str
    transit: tuple[str, ...]  # image ids in approach order
    cost_s: float
    cost_m: float | None = None
    crossings: int = 1
    recordings: tuple[str, ...] = ()
    crossing_costs_s: tuple[float, ...] = ()
    crossing_costs_m: tuple[float, ...] = ()

    @property
    def key(self) -> tuple[str, str]:
        return self.src, self.dst

    def __str__(self) -> str:
        return f"{self.src}->{self.dst}"


@dataclass(frozen=True, slots=True)
class RecordingRef:
    """A recording the map was built from."""

    name: str
    path: str
    duration_s: float
    labelled_s: float


@dataclass(frozen=True, slots=True)
class RoomGraph:
    """G_r(V, E) with its images and camera: everything map.json holds."""

    camera: CameraModel
    rooms: tuple[Room, ...]
    edges: tuple[TransitEdge, ...]
    images: Mapping[str, MapImage]
    recordings: tuple[RecordingRef, ...] = ()
    mapping: Mapping[str, Any] = field(default_factory=dict)  # the MappingConfig that built it
    created: str = ""
    history: tuple[str, ...] = ()  # edits applied since the build, oldest first

    @property
    def room_names(self) -> list[str]:
        return [r.name for r in self.rooms]

    def room(self, name: str) -> Room:
        for r in self.rooms:
            if r.name == name:
                return r
        raise MapError(f"unknown room {name!r}; the map has {', '.join(self.room_names) or 'no rooms'}")

    def edge(self, src: str, dst: str) -> TransitEdge:
        for e in self.edges:
            if e.key == (src, dst):
                return e
        raise MapError(f"no edge {src}->{dst} in the map; edges: {', '.join(map(str, self.edges)) or 'none'}")


# ---------------------------------------------------------------------------------- the map


class TopoMap:
    """A room graph with its images: plans, neighbours, adjacency, connectivity, pixels.

    ``root`` is the map directory it was loaded from (None for a map built in memory, whose
    pixels are held in ``pixels`` until ``save_map`` writes them).
    """

    def __init__(
        self, graph: RoomGraph, root: Path | None = None, pixels: Mapping[str, UInt8Image] | None = None
    ) -> None:
        self.graph = graph
        self.root = root
        self._pixels: dict[str, UInt8Image] = dict(pixels or {})
        self._cache: dict[str, UInt8Image] = {}
        self._nx: nx.DiGraph[str] = nx.DiGraph()
        for room in graph.rooms:
            self._nx.add_node(room.name)
        for e in graph.edges:
            self._nx.add_edge(e.src, e.dst, edge=e)

    def __repr__(self) -> str:
        where = str(self.root) if self.root else "in memory"
        return f"TopoMap({where}: {len(self.graph.rooms)} rooms, {len(self.graph.edges)} edges)"

    # -- the graph

    @property
    def rooms(self) -> list[str]:
        """Room names in map order."""
        return self.graph.room_names

    @property
    def edges(self) -> tuple[TransitEdge, ...]:
        return self.graph.edges

    def room(self, name: str) -> Room:
        return self.graph.room(name)

    def edge(self, src: str, dst: str) -> TransitEdge:
        return self.graph.edge(src, dst)

    def neighbours(self, room: str) -> list[str]:
        """Rooms one crossing away from ``room`` (edges out of it), in map order."""
        self.room(room)
        out = set(self._nx.successors(room))
        return [r for r in self.rooms if r in out]

    def plan(
        self, src_room: str, dst_room: str, weight: Weight = "auto", avoid: Collection[tuple[str, str]] = ()
    ) -> list[TransitEdge]:
        """The edges to cross, in order, on the cheapest path (Dijkstra) from one room to another.

        ``weight``: ``time`` (cost_s), ``distance`` (cost_m), or ``auto``: distance when every
        edge has it, else time. ``avoid``: (src, dst) edges left out (a doorway found blocked).
        ``[]`` when already there; ``NoPath`` when it cannot be reached.
        """
        self.room(src_room)
        self.room(dst_room)
        if src_room == dst_room:
            return []
        key = self._weight_key(weight)
        try:
            # a weight of None hides the edge from Dijkstra
            rooms = nx.dijkstra_path(
                self._nx, src_room, dst_room,
                weight=lambda u, v, d: None if (u, v) in avoid else _cost(d["edge"], key),
            )
        except nx.NetworkXNoPath:
            raise NoPath(src_room, dst_room, self.reachable_from(src_room)) from None
        return [self._nx.edges[u, v]["edge"] for u, v in itertools.pairwise(rooms)]

    def plan_cost(self, edges: Sequence[TransitEdge], weight: Weight = "auto") -> float:
        key = self._weight_key(weight)
        return sum(_cost(e, key) for e in edges)

    def _weight_key(self, weight: Weight) -> Literal["time", "distance"]:
        has_distance = all(e.cost_m is not None for e in self.graph.edges)
        if weight == "auto":
            return "distance" if has_distance and self.graph.edges else "time"
        if weight == "distance" and not has_distance:
            raise MapError("plan by distance: some edges have no odometry cost (cost_m); use time")
        if weight not in ("time", "distance"):
            raise MapError(f"plan weight must be auto, time or distance, not {weight!r}")
        return weight

    def reachable_from(self, room: str) -> list[str]:
        """Rooms reachable from ``room`` (not counting itself), in map order."""
        seen = nx.descendants(self._nx, room)
        return [r for r in self.rooms if r in seen]

    def adjacency(
        self,
        classes: Sequence[str] | None = None,
        *,
        undirected: bool = False,
        transit_class: str = TRANSIT_CLASS,
    ) -> npt.NDArray[np.float64]:
        """G_r as a 0/1 matrix in ``classes`` order (default: map order), with self-loops.

        ``A[i, j] = 1`` when the robot can be in class j one step after class i: i == j, or an
        edge i->j (either direction when ``undirected``). The ``transit`` class, if listed, is
        adjacent to every class both ways (a transit lies between any two rooms). This is the
        graph constraint on RoomNet's output (the HMM's transition support).
        """
        order = list(self.rooms if classes is None else classes)
        unknown = [c for c in order if c != transit_class and c not in self._nx]
        if unknown:
            raise MapError(f"adjacency: classes {unknown} are not rooms of the map ({', '.join(self.rooms)})")
        index = {c: i for i, c in enumerate(order)}
        a = np.eye(len(order), dtype=np.float64)
        for e in self.graph.edges:
            if e.src in index and e.dst in index:
                a[index[e.src], index[e.dst]] = 1.0
                if undirected:
                    a[index[e.dst], index[e.src]] = 1.0
        if transit_class in index:
            t = index[transit_class]
            a[t, :] = 1.0
            a[:, t] = 1.0
        return a

    def unreachable_rooms(self) -> list[str]:
        """Rooms outside the main strongly connected component: the robot cannot get there and
        back. Empty when G_r is strongly connected (every room reachable from every room)."""
        main = self._main_component()
        return [r for r in self.rooms if r not in main]

    def connectivity(self) -> list[str]:
        """One line per unreachable room saying why (no way in, no way out, or neither)."""
        main = self._main_component()
        if not main:
            return []
        anchor = next(r for r in self.rooms if r in main)
        lines = []
        for r in self.unreachable_rooms():
            way_in = nx.has_path(self._nx, anchor, r)
            way_out = nx.has_path(self._nx, r, anchor)
            if way_in and not way_out:
                why = f"can be entered but no edge leads back to {anchor}"
            elif way_out and not way_in:
                why = f"can be left but no edge leads into it from {anchor}"
            else:
                why = f"not connected to {anchor} in either direction"
            lines.append(f"{r}: {why}")
        return lines

    def _main_component(self) -> set[str]:
        components = [set(c) for c in nx.strongly_connected_components(self._nx)]
        if not components:
            return set()
        order = {r: i for i, r in enumerate(self.rooms)}
        # The largest component; among equals, the one holding the earliest room in map order.
        return max(components, key=lambda c: (len(c), -min(order[r] for r in c)))

    # -- images

    def transit_set(self, src: str, dst: str) -> list[MapImage]:
        """The transit images of edge src->dst in approach order."""
        return [self.graph.images[i] for i in self.edge(src, dst).transit]

    def exemplars(self, room: str) -> list[MapImage]:
        return [self.graph.images[i] for i in self.room(room).exemplars]

    def room_images(self, room: str) -> list[MapImage]:
        """Every stored image seen in ``room`` (exemplars and transit images), by recording and time."""
        self.room(room)
        found = [img for img in self.graph.images.values() if img.room == room]
        return sorted(found, key=lambda img: (img.recording, img.timestamp))

    def image(self, image_id: str) -> UInt8Image:
        """The image's pixels, HxWx3 uint8 RGB (decoded once, then cached)."""
        if image_id in self._cache:
            return self._cache[image_id]
        if image_id in self._pixels:
            return self._pixels[image_id]
        meta = self.graph.images.get(image_id)
        if meta is None:
            raise MapError(f"unknown image {image_id!r}")
        if self.root is None:
            raise MapError(f"image {image_id}: not saved and no pixels held")
        rgb = _decode_png((self.root / meta.file).read_bytes(), self.root / meta.file)
        self._cache[image_id] = rgb
        return rgb

    def png_bytes(self, image_id: str) -> bytes:
        """The PNG file of an image: as stored, or encoded from the pixels held in memory."""
        if image_id in self._pixels:
            return encode_png(self._pixels[image_id])
        if self.root is None:
            raise MapError(f"image {image_id}: not saved and no pixels held")
        return (self.root / self.graph.images[image_id].file).read_bytes()

    @property
    def roomnet_dir(self) -> Path | None:
        """``roomnet/`` of the map directory, if it has one."""
        if self.root is None or not (self.root / ROOMNET_DIR).is_dir():
            return None
        return self.root / ROOMNET_DIR

    # -- goal resolution (paper: goal image I_g -> its room r, the Dijkstra target) -------------
    # Lives in app/goal.py (``resolve_goal``, ``goal_from_map_image``): RoomNet on I_g ranks the
    # rooms, matching I_g against ``room_images(r)`` confirms one; then ``plan(current_room, r)``.
    # It needs only ``rooms``, ``room_images``, ``image`` and ``graph.images`` from here.


def _cost(e: TransitEdge, key: Literal["time", "distance"]) -> float:
    return e.cost_m if key == "distance" and e.cost_m is not None else e.cost_s


# -------------------------------------------------------------------------------- PNG and hashes


def encode_png(rgb: UInt8Image) -> bytes:
    """RGB -> PNG bytes (deterministic: the same pixels give the same file and hash)."""
    ok, buf = cv2.imencode(".png", cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR))
    if not ok:
        raise MapError("PNG encoding failed")
    return bytes(buf.tobytes())


def _decode_png(data: bytes, where: Path | str) -> UInt8Image:
    if not data.startswith(b"\x89PNG\r\n\x1a\n"):
        raise MapError(f"{where}: not a PNG file")
    bgr = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise MapError(f"{where}: unreadable PNG (corrupt or cut short)")
    return np.asarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), dtype=np.uint8)


def sha256_hex(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


# ------------------------------------------------------------------------------- map.json parse


def read_map_json(root: Path) -> dict[str, Any]:
    """map.json as a dict, with its format and schema version checked."""
    path = root / MAP_FILE
    if not root.exists():
        raise MapError(f"{root}: no such map directory")
    if not root.is_dir():
        raise MapError(
            f"{root}: not a map directory (a map is a folder holding {MAP_FILE} and {IMAGES_DIR}/)"
        )
    if not path.is_file():
        raise MapError(f"{path}: missing (is {root} a map directory? build one with roomnav map build)")
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError as exc:
        raise MapError(f"{path}: not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    except json.JSONDecodeError as exc:
        raise MapError(f"{path}: bad JSON at line {exc.lineno} column {exc.colno}: {exc.msg}") from None
    except ValueError as exc:  # json lets int()'s own error through: a number of more than 4300 digits
        raise MapError(f"{path}: bad JSON: {str(exc).split(';')[0]}") from None
    except RecursionError:  # ... and Python's, for arrays or objects nested past its limit
        raise MapError(f"{path}: bad JSON: arrays or objects nested too deeply") from None
    if not isinstance(doc, dict):
        raise MapError(f"{path}: expected a JSON object, got {type(doc).__name__}")
    if doc.get("format") != MAP_FORMAT:
        raise MapError(f"{path}: format is {doc.get('format')!r}, expected {MAP_FORMAT!r}")
    version = doc.get("schema_version")
    if version != SCHEMA_VERSION:
        raise MapError(
            f"{path}: schema_version {version!r} is not supported (this roomnav reads {SCHEMA_VERSION})"
        )
    return doc


def _finite(v: Any) -> TypeGuard[int | float]:
    """A JSON number that is a finite float: not a bool, not NaN or Infinity (json reads both)."""
    if isinstance(v, bool) or not isinstance(v, int | float):
        return False
    try:
        return math.isfinite(v)
    except OverflowError:  # an int past a float's range (isfinite converts it first)
        return False


class _Reader:
    """Typed access to JSON values; every error names map.json and the key path."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def fail(self, where: str, what: str) -> MapError:
        return MapError(f"{self.path}: {where}: {what}")

    def get(self, obj: Mapping[str, Any], key: str, where: str) -> Any:
        if key not in obj:
            raise self.fail(where, f"missing key {key!r}")
        return obj[key]

    def str_(self, obj: Mapping[str, Any], key: str, where: str) -> str:
        v = self.get(obj, key, where)
        if not isinstance(v, str):
            raise self.fail(f"{where}.{key}", f"expected a string, got {v!r}")
        return v

    def num(self, obj: Mapping[str, Any], key: str, where: str, *, optional: bool = False) -> float | None:
        v = obj.get(key) if optional else self.get(obj, key, where)
        if v is None and optional:
            return None
        if not _finite(v):
            raise self.fail(f"{where}.{key}", f"expected a finite number, got {v!r}")
        return float(v)

    def int_(self, obj: Mapping[str, Any], key: str, where: str) -> int:
        v = self.get(obj, key, where)
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.fail(f"{where}.{key}", f"expected an integer, got {v!r}")
        return v

    def list_(
        self, obj: Mapping[str, Any], key: str, where: str, *, default: list[Any] | None = None
    ) -> list[Any]:
        v = obj.get(key, default) if default is not None else self.get(obj, key, where)
        if not isinstance(v, list):
            raise self.fail(f"{where}.{key}", f"expected a list, got {v!r}")
        return v

    def obj(self, v: Any, where: str) -> Mapping[str, Any]:
        if not isinstance(v, dict):
            raise self.fail(where, f"expected an object, got {v!r}")
        return v

    def strs(
        self, obj: Mapping[str, Any], key: str, where: str, *, default: list[Any] | None = None
    ) -> tuple[str, ...]:
        items = self.list_(obj, key, where, default=default)
        for i, s in enumerate(items):
            if not isinstance(s, str):
                raise self.fail(f"{where}.{key}[{i}]", f"expected a string, got {s!r}")
        return tuple(items)

    def nums(self, obj: Mapping[str, Any], key: str, where: str) -> tuple[float, ...]:
        items = self.list_(obj, key, where, default=[])
        out = []
        for i, v in enumerate(items):
            if not _finite(v):
                raise self.fail(f"{where}.{key}[{i}]", f"expected a finite number, got {v!r}")
            out.append(float(v))
        return tuple(out)


def parse_graph(doc: Mapping[str, Any], path: Path) -> RoomGraph:
    """map.json's object -> RoomGraph; a missing key or a wrong type raises MapError naming it."""
    rd = _Reader(path)
    cam = rd.obj(rd.get(doc, "camera", "map"), "camera")
    camera = CameraModel(
        width=rd.int_(cam, "width", "camera"),
        height=rd.int_(cam, "height", "camera"),
        fx=_f(rd.num(cam, "fx", "camera")),
        fy=_f(rd.num(cam, "fy", "camera")),
        ppx=_f(rd.num(cam, "ppx", "camera")),
        ppy=_f(rd.num(cam, "ppy", "camera")),
        model=rd.str_(cam, "model", "camera"),
        coeffs=rd.nums(cam, "coeffs", "camera"),
    )
    images: dict[str, MapImage] = {}
    for i, raw in enumerate(rd.list_(doc, "images", "map")):
        where = f"images[{i}]"
        o = rd.obj(raw, where)
        img = MapImage(
            id=rd.str_(o, "id", where),
            file=rd.str_(o, "file", where),
            sha256=rd.str_(o, "sha256", where),
            room=rd.str_(o, "room", where),
            timestamp=_f(rd.num(o, "timestamp", where)),
            recording=rd.str_(o, "recording", where),
            width=rd.int_(o, "width", where),
            height=rd.int_(o, "height", where),
            keypoints=rd.int_(o, "keypoints", where),
            sharpness=_f(rd.num(o, "sharpness", where)),
            approach_s=rd.num(o, "approach_s", where, optional=True),
            approach_m=rd.num(o, "approach_m", where, optional=True),
        )
        if img.id in images:
            raise rd.fail(where, f"duplicate image id {img.id!r}")
        images[img.id] = img
    rooms = []
    for i, raw in enumerate(rd.list_(doc, "rooms", "map")):
        where = f"rooms[{i}]"
        o = rd.obj(raw, where)
        st = rd.obj(o.get("stats", {}), f"{where}.stats")
        centroid = st.get("centroid")
        if centroid is not None and not (
            isinstance(centroid, list) and len(centroid) == 2 and all(_finite(c) for c in centroid)
        ):
            raise rd.fail(f"{where}.stats.centroid", f"expected [x, y] or null, got {centroid!r}")
        stats = RoomStats(
            seconds=_f(rd.num(st, "seconds", f"{where}.stats", optional=True) or 0.0),
            visits=int(st.get("visits", 0)) if isinstance(st.get("visits", 0), int) else 0,
            recordings=rd.strs(st, "recordings", f"{where}.stats", default=[]),
            centroid=None if centroid is None else (float(centroid[0]), float(centroid[1])),
            centroid_recording=st.get("centroid_recording")
            if isinstance(st.get("centroid_recording"), str)
            else None,
        )
        rooms.append(Room(rd.str_(o, "name", where), rd.strs(o, "exemplars", where), stats))
    edges = []
    for i, raw in enumerate(rd.list_(doc, "edges", "map")):
        where = f"edges[{i}]"
        o = rd.obj(raw, where)
        edges.append(
            TransitEdge(
                src=rd.str_(o, "src", where),
                dst=rd.str_(o, "dst", where),
                transit=rd.strs(o, "transit", where),
                cost_s=_f(rd.num(o, "cost_s", where)),
                cost_m=rd.num(o, "cost_m", where, optional=True),
                crossings=rd.int_(o, "crossings", where),
                recordings=rd.strs(o, "recordings", where, default=[]),
                crossing_costs_s=rd.nums(o, "crossing_costs_s", where),
                crossing_costs_m=rd.nums(o, "crossing_costs_m", where),
            )
        )
    recordings = []
    for i, raw in enumerate(rd.list_(doc, "recordings", "map", default=[])):
        where = f"recordings[{i}]"
        o = rd.obj(raw, where)
        recordings.append(
            RecordingRef(
                rd.str_(o, "name", where),
                rd.str_(o, "path", where),
                _f(rd.num(o, "duration_s", where)),
                _f(rd.num(o, "labelled_s", where)),
            )
        )
    mapping = doc.get("mapping", {})
    return RoomGraph(
        camera=camera,
        rooms=tuple(rooms),
        edges=tuple(edges),
        images=images,
        recordings=tuple(recordings),
        mapping=mapping if isinstance(mapping, dict) else {},
        created=str(doc.get("created", "")),
        history=rd.strs(doc, "history", "map", default=[]),
    )


def _f(v: float | None) -> float:
    assert v is not None  # only called on required numbers
    return v


def graph_to_json(graph: RoomGraph) -> dict[str, Any]:
    """RoomGraph -> the map.json object (keys in a fixed, readable order)."""
    return {
        "format": MAP_FORMAT,
        "schema_version": SCHEMA_VERSION,
        "created": graph.created,
        "camera": {
            "width": graph.camera.width,
            "height": graph.camera.height,
            "fx": graph.camera.fx,
            "fy": graph.camera.fy,
            "ppx": graph.camera.ppx,
            "ppy": graph.camera.ppy,
            "model": graph.camera.model,
            "coeffs": list(graph.camera.coeffs),
        },
        "rooms": [
            {
                "name": r.name,
                "exemplars": list(r.exemplars),
                "stats": {
                    "seconds": round(r.stats.seconds, 3),
                    "visits": r.stats.visits,
                    "recordings": list(r.stats.recordings),
                    "centroid": None if r.stats.centroid is None else [round(c, 3) for c in r.stats.centroid],
                    "centroid_recording": r.stats.centroid_recording,
                },
            }
            for r in graph.rooms
        ],
        "edges": [
            {
                "src": e.src,
                "dst": e.dst,
                "transit": list(e.transit),
                "cost_s": round(e.cost_s, 3),
                "cost_m": None if e.cost_m is None else round(e.cost_m, 3),
                "crossings": e.crossings,
                "recordings": list(e.recordings),
                "crossing_costs_s": [round(c, 3) for c in e.crossing_costs_s],
                "crossing_costs_m": [round(c, 3) for c in e.crossing_costs_m],
            }
            for e in graph.edges
        ],
        "images": [
            {
                "id": img.id,
                "file": img.file,
                "sha256": img.sha256,
                "room": img.room,
                "timestamp": img.timestamp,
                "recording": img.recording,
                "width": img.width,
                "height": img.height,
                "keypoints": img.keypoints,
                "sharpness": round(img.sharpness, 2),
                "approach_s": None if img.approach_s is None else round(img.approach_s, 4),
                "approach_m": None if img.approach_m is None else round(img.approach_m, 4),
            }
            for img in graph.images.values()
        ],
        "recordings": [
            {
                "name": r.name,
                "path": r.path,
                "duration_s": round(r.duration_s, 3),
                "labelled_s": round(r.labelled_s, 3),
            }
            for r in graph.recordings
        ],
        "mapping": dict(graph.mapping),
        "history": list(graph.history),
    }


# ----------------------------------------------------------------------------------- validation


def check_room_name(name: str) -> str:
    """A room name is a label word (letters, digits, _ . -) and not the reserved transit class."""
    if not _ROOM_NAME.fullmatch(name):
        raise MapError(
            f"bad room name {name!r}: use letters, digits, '_', '.', '-', starting with a letter or digit"
        )
    if name == TRANSIT_CLASS:
        raise MapError(f"bad room name {name!r}: reserved for RoomNet's transit class")
    return name


def graph_problems(graph: RoomGraph) -> list[str]:
    """Everything inconsistent inside map.json: names, references, empty sets. [] when sound."""
    problems: list[str] = []
    rooms: set[str] = set()
    for i, r in enumerate(graph.rooms):
        try:
            check_room_name(r.name)
        except MapError as exc:
            problems.append(f"rooms[{i}]: {exc}")
        if r.name in rooms:
            problems.append(f"rooms[{i}]: duplicate room {r.name!r}")
        rooms.add(r.name)
        if not r.exemplars:
            problems.append(f"room {r.name}: no exemplar images")
        for image_id in r.exemplars:
            if image_id not in graph.images:
                problems.append(f"room {r.name}: exemplar {image_id!r} is not in images")
    seen_edges: set[tuple[str, str]] = set()
    for i, e in enumerate(graph.edges):
        where = f"edges[{i}] ({e})"
        for end in (e.src, e.dst):
            if end not in rooms:
                problems.append(f"{where}: unknown room {end!r}")
        if e.src == e.dst:
            problems.append(f"{where}: an edge must join two different rooms")
        if e.key in seen_edges:
            problems.append(f"{where}: duplicate edge")
        seen_edges.add(e.key)
        if not e.transit:
            problems.append(f"{where}: empty transit set")
        for image_id in e.transit:
            if image_id not in graph.images:
                problems.append(f"{where}: transit image {image_id!r} is not in images")
        if e.cost_s < 0.0 or (e.cost_m is not None and e.cost_m < 0.0):
            problems.append(f"{where}: negative cost")
        if e.crossings < 1:
            problems.append(f"{where}: crossings must be >= 1")
    for image_id, img in graph.images.items():
        if not _IMAGE_ID.fullmatch(image_id):
            problems.append(f"image {image_id!r}: bad id (letters, digits, '.', '_', '-')")
        if img.file != f"{IMAGES_DIR}/{image_id}.png":
            problems.append(f"image {image_id}: file must be {IMAGES_DIR}/{image_id}.png, not {img.file!r}")
        if img.room not in rooms:
            problems.append(f"image {image_id}: unknown room {img.room!r}")
    if graph.camera.width <= 0 or graph.camera.height <= 0:
        problems.append(f"camera: bad size {graph.camera.width}x{graph.camera.height}")
    return problems


@dataclass(frozen=True, slots=True)
class ImageCheck:
    """The image files of a map: missing or unreadable ones, and hash mismatches."""

    checked: int
    unreadable: list[str]  # missing, not PNG, corrupt, wrong size
    hash_mismatch: list[str]


def check_image_files(root: Path, graph: RoomGraph, *, decode: bool = True) -> ImageCheck:
    """Every image file present, a readable PNG of the recorded size, with its stored sha256."""
    unreadable: list[str] = []
    mismatch: list[str] = []
    for image_id, img in graph.images.items():
        path = root / img.file
        try:
            data = path.read_bytes() if path.is_file() else None
        except OSError as exc:  # a name too long for the file system (a 300-character id), no permission
            unreadable.append(f"{path}: cannot read: {exc.strerror or exc} (image {image_id})")
            continue
        if data is None:
            unreadable.append(f"{path}: missing (image {image_id}{_used_by(graph, image_id)})")
            continue
        if decode:
            try:
                rgb = _decode_png(data, path)
            except MapError as exc:
                unreadable.append(f"{exc} (image {image_id}{_used_by(graph, image_id)})")
                continue
            if rgb.shape[:2] != (img.height, img.width):
                unreadable.append(
                    f"{path}: {rgb.shape[1]}x{rgb.shape[0]} pixels, map.json says {img.width}x{img.height}"
                )
                continue
        digest = sha256_hex(data)
        if digest != img.sha256:
            mismatch.append(
                f"{path}: sha256 {digest[:12]}... does not match map.json ({img.sha256[:12] or 'none'}...)"
            )
    return ImageCheck(len(graph.images), unreadable, mismatch)


def _used_by(graph: RoomGraph, image_id: str) -> str:
    uses = [f"exemplar of {r.name}" for r in graph.rooms if image_id in r.exemplars]
    uses += [f"transit {e}" for e in graph.edges if image_id in e.transit]
    return ", " + ", ".join(uses) if uses else ""


def load_map(path: str | os.PathLike[str], *, decode_images: bool = True) -> TopoMap:
    """Load and validate a map directory. Any problem raises MapError naming the file.

    Checks: map.json present, JSON, format and schema version, every key and type, room and
    image references, every image file present, a readable PNG of its size, and its sha256.
    ``roomnet/`` is not read here (perception loads it); ``map check`` reports on it.
    """
    root = Path(path)
    doc = read_map_json(root)
    graph = parse_graph(doc, root / MAP_FILE)
    problems = [f"{root / MAP_FILE}: {p}" for p in graph_problems(graph)]
    if not problems:
        images = check_image_files(root, graph, decode=decode_images)
        problems = images.unreadable + images.hash_mismatch
    if problems:
        more = f" (and {len(problems) - 1} more; see roomnav map check {root})" if len(problems) > 1 else ""
        raise MapError(problems[0] + more)
    return TopoMap(graph, root)


# ---------------------------------------------------------------------------------------- save


def save_map(
    m: TopoMap, out: str | os.PathLike[str], *, overwrite: bool = False, keep_roomnet: bool = True
) -> TopoMap:
    """Write ``m`` as a map directory at ``out``, atomically; returns the map loaded from there.

    Everything is written into a temporary folder beside ``out`` (images, map.json with the
    sha256 of every image, and ``roomnet/`` carried over from ``m.root`` when ``keep_roomnet``),
    validated by loading it back, then renamed into place. Replacing an existing map (``overwrite``)
    renames the old one aside first and deletes it last: a crash leaves the old map, the new one,
    or both (``.NAME.*.old``), never a half-written map under the name. Only unreferenced images
    are dropped.
    """
    out = Path(out)
    # A file name follows from its id; an in-memory map need not have set it.
    files = {k: replace(v, file=f"{IMAGES_DIR}/{k}.png") for k, v in m.graph.images.items()}
    problems = graph_problems(replace(m.graph, images=files))
    if problems:
        raise MapError(f"{out}: refusing to write an invalid map: {problems[0]}")
    if out.exists():
        if not overwrite:
            raise MapError(f"{out}: already exists (use --force to replace it)")
        if not out.is_dir() or (any(out.iterdir()) and not (out / MAP_FILE).is_file()):
            raise MapError(f"{out}: exists and is not a map directory; not replacing it")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent))
    try:
        (tmp / IMAGES_DIR).mkdir()
        images: dict[str, MapImage] = {}
        for image_id in sorted(_referenced(m.graph)):
            data = m.png_bytes(image_id)
            file = f"{IMAGES_DIR}/{image_id}.png"
            _write_file(tmp / file, data)
            images[image_id] = replace(m.graph.images[image_id], file=file, sha256=sha256_hex(data))
        graph = replace(m.graph, images=images)
        if keep_roomnet and m.roomnet_dir is not None:
            shutil.copytree(m.roomnet_dir, tmp / ROOMNET_DIR)
        text = json.dumps(graph_to_json(graph), indent=2) + "\n"
        _write_file(tmp / MAP_FILE, text.encode())
        _fsync_dir(tmp / IMAGES_DIR)
        _fsync_dir(tmp)
        load_map(tmp)  # what we wrote must load
        _swap_into_place(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    log.info("map_saved", path=str(out), rooms=len(graph.rooms), edges=len(graph.edges), images=len(images))
    return load_map(out)


def _referenced(graph: RoomGraph) -> set[str]:
    ids = {i for r in graph.rooms for i in r.exemplars}
    return ids | {i for e in graph.edges for i in e.transit}


def _write_file(path: Path, data: bytes) -> None:
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def _fsync_dir(folder: Path) -> None:
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _swap_into_place(tmp: Path, out: Path) -> None:
    # rename(2) cannot replace a non-empty directory: move the old map aside, then the new one in.
    old: Path | None = None
    if out.exists():
        old = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".old", dir=out.parent))
        old.rmdir()
        os.rename(out, old)
    os.rename(tmp, out)
    _fsync_dir(out.parent)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


# ----------------------------------------------------------------------------------------- edits


def rename_room(graph: RoomGraph, old: str, new: str) -> RoomGraph:
    """Room ``old`` is called ``new`` from now on (edges and images follow)."""
    graph.room(old)
    check_room_name(new)
    if new in graph.room_names:
        raise MapEditError(f"rename: a room {new!r} already exists (use merge to join two rooms)")

    def n(r: str) -> str:
        return new if r == old else r

    return _edited(
        graph,
        f"rename {old} {new}",
        rooms=tuple(replace(r, name=n(r.name)) for r in graph.rooms),
        edges=tuple(replace(e, src=n(e.src), dst=n(e.dst)) for e in graph.edges),
        images={k: replace(v, room=n(v.room)) for k, v in graph.images.items()},
    )


def merge_rooms(graph: RoomGraph, a: str, b: str, into: str | None = None) -> RoomGraph:
    """Rooms ``a`` and ``b`` become one room ``into`` (default ``a``), at ``a``'s place.

    Edges between a and b disappear (they are inside the room now); edges X->a and X->b become
    one edge X->into whose transit set is the union in approach order, crossings summed and
    cost the median over all their crossings (likewise a->Y and b->Y).
    """
    ra, rb = graph.room(a), graph.room(b)
    if a == b:
        raise MapEditError(f"merge: {a!r} and {b!r} are the same room")
    name = into or a
    check_room_name(name)
    if name not in (a, b) and name in graph.room_names:
        raise MapEditError(f"merge: a room {name!r} already exists")

    def n(r: str) -> str:
        return name if r in (a, b) else r

    merged = Room(name, _unique(ra.exemplars + rb.exemplars), _merge_stats(ra.stats, rb.stats))
    rooms = tuple(merged if r.name == a else r for r in graph.rooms if r.name != b)
    groups: dict[tuple[str, str], list[TransitEdge]] = {}
    for e in graph.edges:
        if {e.src, e.dst} == {a, b}:
            continue
        groups.setdefault((n(e.src), n(e.dst)), []).append(replace(e, src=n(e.src), dst=n(e.dst)))
    edges = tuple(_merge_edges(group, graph.images) for group in groups.values())
    images = {k: replace(v, room=n(v.room)) for k, v in graph.images.items()}
    return _edited(graph, f"merge {a} {b} into {name}", rooms=rooms, edges=edges, images=images)


def split_room(graph: RoomGraph, room: str, at_image: str, new: str) -> RoomGraph:
    """The images of ``room`` seen after ``at_image`` (same recording, by timestamp) go to a new
    room ``new``; edges follow the room most of their transit images on that side belong to.

    An edge ``room->new`` is added whose transit set is the images around the split point (up to
    three at or before ``at_image``, two after), so the robot can still get from one part to the
    other; the reverse direction has no images and is left for a later recording.
    """
    r = graph.room(room)
    check_room_name(new)
    if new in graph.room_names:
        raise MapEditError(f"split: a room {new!r} already exists")
    at = graph.images.get(at_image)
    if at is None:
        raise MapEditError(f"split: unknown image {at_image!r}")
    if at.room != room:
        raise MapEditError(f"split: image {at_image} was seen in {at.room!r}, not in {room!r}")
    mine = sorted(
        (img for img in graph.images.values() if img.room == room and img.recording == at.recording),
        key=lambda img: img.timestamp,
    )
    moved = {img.id for img in mine if img.timestamp > at.timestamp}
    if not moved:
        raise MapEditError(
            f"split: no image of {room} comes after {at_image} in {at.recording}; pick an earlier one"
        )
    keep_ex = tuple(i for i in r.exemplars if i not in moved)
    new_ex = tuple(i for i in r.exemplars if i in moved)
    if not new_ex or not keep_ex:
        side = room if not keep_ex else new
        raise MapEditError(
            f"split at {at_image}: {side} would have no exemplar image (exemplars of {room}: "
            f"{', '.join(r.exemplars)}); pick an image between two exemplars"
        )
    rooms: list[Room] = []
    for x in graph.rooms:
        if x.name == room:
            rooms += [replace(x, exemplars=keep_ex), Room(new, new_ex, RoomStats(recordings=(at.recording,)))]
        else:
            rooms.append(x)
    images = {k: replace(v, room=new) if k in moved else v for k, v in graph.images.items()}
    edges = [_reattach(e, room, new, moved) for e in graph.edges]
    # Images already in a transit set keep their own approach times: use only the others.
    in_transit = {i for e in graph.edges for i in e.transit}
    before = [img for img in mine if img.id not in moved and img.id not in in_transit][-3:]
    after = [img for img in mine if img.id in moved and img.id not in in_transit][:2]
    if not before or not after:
        raise MapEditError(
            f"split at {at_image}: no free image of {room} in {at.recording} "
            f"{'before' if not before else 'after'} it to make the transit set {room}->{new}"
        )
    t_cross = (before[-1].timestamp + after[0].timestamp) / 2.0
    for img in before + after:
        images[img.id] = replace(images[img.id], approach_s=img.timestamp - t_cross, approach_m=None)
    cost = max(after[0].timestamp - mine[0].timestamp, 0.0)
    edges.append(
        TransitEdge(
            room, new, tuple(img.id for img in before + after), cost, None, 1, (at.recording,), (cost,), ()
        )
    )
    return _edited(
        graph, f"split {room} at {at_image} into {new}", rooms=tuple(rooms), edges=tuple(edges), images=images
    )


def remove_image(graph: RoomGraph, image_id: str) -> RoomGraph:
    """Drop one image from every exemplar list and transit set (and from the map)."""
    if image_id not in graph.images:
        raise MapEditError(f"remove-image: unknown image {image_id!r}")
    for r in graph.rooms:
        if r.exemplars == (image_id,):
            raise MapEditError(
                f"remove-image: {image_id} is the last exemplar of room {r.name}; a room needs one"
            )
    for e in graph.edges:
        if e.transit == (image_id,):
            raise MapEditError(
                f"remove-image: {image_id} is the last transit image of edge {e}; remove the edge instead "
                f"(remove-edge {e.src} {e.dst})"
            )
    rooms = tuple(replace(r, exemplars=tuple(i for i in r.exemplars if i != image_id)) for r in graph.rooms)
    edges = tuple(replace(e, transit=tuple(i for i in e.transit if i != image_id)) for e in graph.edges)
    images = {k: v for k, v in graph.images.items() if k != image_id}
    return _edited(graph, f"remove-image {image_id}", rooms=rooms, edges=edges, images=images)


def remove_edge(graph: RoomGraph, src: str, dst: str) -> RoomGraph:
    """Drop edge src->dst (images no other room or edge uses go with it)."""
    graph.edge(src, dst)
    edges = tuple(e for e in graph.edges if e.key != (src, dst))
    return _edited(graph, f"remove-edge {src} {dst}", edges=edges)


def _edited(graph: RoomGraph, what: str, **changes: Any) -> RoomGraph:
    out = replace(graph, **changes, history=(*graph.history, f"{_now()} {what}"))
    keep = _referenced(out)
    out = replace(out, images={k: v for k, v in out.images.items() if k in keep})
    problems = graph_problems(out)
    if problems:
        raise MapEditError(f"{what}: refused, the map would be invalid: {problems[0]}")
    return out


def _now() -> str:
    return datetime.now(UTC).replace(microsecond=0).isoformat()


def _unique(items: Iterable[str]) -> tuple[str, ...]:
    return tuple(dict.fromkeys(items))


def _merge_stats(a: RoomStats, b: RoomStats) -> RoomStats:
    centroid, frame = a.centroid, a.centroid_recording
    if a.centroid is not None and b.centroid is not None and a.centroid_recording == b.centroid_recording:
        wa, wb = max(a.seconds, 1e-9), max(b.seconds, 1e-9)
        centroid = (
            (a.centroid[0] * wa + b.centroid[0] * wb) / (wa + wb),
            (a.centroid[1] * wa + b.centroid[1] * wb) / (wa + wb),
        )
    elif a.centroid is None:
        centroid, frame = b.centroid, b.centroid_recording
    return RoomStats(
        seconds=a.seconds + b.seconds,
        visits=a.visits + b.visits,
        recordings=_unique(a.recordings + b.recordings),
        centroid=centroid,
        centroid_recording=frame,
    )


def approach_key(images: Mapping[str, MapImage], ids: Sequence[str]) -> Any:
    """Sort key for transit images: odometry distance to the crossing when all have it, else time."""
    use_m = all(images[i].approach_m is not None for i in ids)

    def key(image_id: str) -> tuple[float, str, float]:
        img = images[image_id]
        value = img.approach_m if use_m else img.approach_s
        return (0.0 if value is None else value, img.recording, img.timestamp)

    return key


def _merge_edges(group: Sequence[TransitEdge], images: Mapping[str, MapImage]) -> TransitEdge:
    if len(group) == 1:
        return group[0]
    ids = list(_unique(i for e in group for i in e.transit))
    costs_s = tuple(c for e in group for c in (e.crossing_costs_s or (e.cost_s,)))
    have_m = all(e.cost_m is not None for e in group)
    costs_m = tuple(c for e in group for c in e.crossing_costs_m) if have_m else ()
    return TransitEdge(
        src=group[0].src,
        dst=group[0].dst,
        transit=tuple(sorted(ids, key=approach_key(images, ids))),
        cost_s=statistics.median(costs_s),
        cost_m=statistics.median(costs_m) if costs_m else None,
        crossings=sum(e.crossings for e in group),
        recordings=_unique(r for e in group for r in e.recordings),
        crossing_costs_s=costs_s,
        crossing_costs_m=costs_m,
    )


def _reattach(e: TransitEdge, room: str, new: str, moved: set[str]) -> TransitEdge:
    # An end at the split room goes where most of that side's transit images went (ties stay).
    if room not in (e.src, e.dst):
        return e
    n_moved = sum(1 for i in e.transit if i in moved)
    n_kept = sum(1 for i in e.transit if i not in moved)
    if n_moved <= n_kept:
        return e
    return replace(e, src=new if e.src == room else e.src, dst=new if e.dst == room else e.dst)


# --------------------------------------------------------------------------------------- roomnet


@dataclass(frozen=True, slots=True)
class RoomNetCheck:
    """What ``roomnet/`` holds and whether it fits the map (for ``map check``)."""

    present: bool
    missing_files: list[str]
    classes: list[str] | None  # meta.json's class list, None if unreadable
    problems: list[str]  # unreadable meta.json, class list not the map's rooms, hash mismatches

    @property
    def ok(self) -> bool:
        return self.present and not self.missing_files and not self.problems


def check_roomnet(root: Path, rooms: Sequence[str]) -> RoomNetCheck:
    """``roomnet/`` present, its files there, meta.json's ``classes`` = the map's rooms (plus the
    ``transit`` class), and, when meta.json lists ``hashes`` {file: sha256}, those files match."""
    folder = root / ROOMNET_DIR
    if not folder.is_dir():
        return RoomNetCheck(False, [], None, [])
    missing = [f"{ROOMNET_DIR}/{f}" for f in ROOMNET_FILES if not (folder / f).is_file()]
    meta_path = folder / "meta.json"
    if not meta_path.is_file():
        return RoomNetCheck(True, missing, None, [])
    try:
        meta = json.loads(meta_path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        return RoomNetCheck(True, missing, None, [f"{meta_path}: unreadable JSON ({exc})"])
    if not isinstance(meta, dict):
        return RoomNetCheck(True, missing, None, [f"{meta_path}: expected a JSON object"])
    problems: list[str] = []
    raw = meta.get("classes")
    classes = [str(c) for c in raw] if isinstance(raw, list) else None
    if classes is None:
        problems.append(f"{meta_path}: no 'classes' list")
    else:
        extra = [c for c in classes if c not in rooms and c != TRANSIT_CLASS]
        absent = [r for r in rooms if r not in classes]
        if extra or absent:
            problems.append(
                f"{meta_path}: classes do not match the map's rooms"
                + (f"; not in the map: {', '.join(extra)}" if extra else "")
                + (f"; rooms RoomNet does not know: {', '.join(absent)}" if absent else "")
                + " (retrain RoomNet on this map)"
            )
    hashes = meta.get("hashes")
    if isinstance(hashes, dict):
        for name, digest in sorted(hashes.items()):
            path = folder / str(name)
            if not path.is_file():
                problems.append(f"{path}: listed in meta.json hashes but missing")
            elif sha256_hex(path.read_bytes()) != digest:
                problems.append(f"{path}: sha256 does not match meta.json")
    return RoomNetCheck(True, missing, classes, problems)


__all__ = [
    "IMAGES_DIR",
    "MAP_FILE",
    "MAP_FORMAT",
    "ROOMNET_DIR",
    "SCHEMA_VERSION",
    "TRANSIT_CLASS",
    "CameraModel",
    "ImageCheck",
    "MapEditError",
    "MapError",
    "MapImage",
    "NoPath",
    "RecordingRef",
    "Room",
    "RoomGraph",
    "RoomNetCheck",
    "RoomStats",
    "TopoMap",
    "TransitEdge",
    "approach_key",
    "check_image_files",
    "check_room_name",
    "check_roomnet",
    "encode_png",
    "graph_problems",
    "graph_to_json",
    "load_map",
    "merge_rooms",
    "parse_graph",
    "read_map_json",
    "remove_edge",
    "remove_image",
    "rename_room",
    "save_map",
    "sha256_hex",
    "split_room",
]
