"""RoomNet on the robot: frame memory, the two ONNX graphs, the room belief and C_t.

Per frame (``Perception.step``):

1. the backbone (``backbone.onnx``, or ``backbone_int8.onnx``) turns the frame into one feature,
   once; the feature goes into a timestamped memory;
2. the short-term queue (n1 features, one every t1 s, the newest being the current frame) and the
   long-term memory bank (n2 features, one every t2 s before now) are read from that memory by
   ``window_indices`` -- the same function that builds the training windows, so the robot sees
   exactly the timing the head was trained on;
3. the head (``head.onnx``) gives probabilities over the m rooms + "transit";
4. the graph constraint, a forward step of an HMM over the room adjacency, gives the room belief;
5. C_t = sum_{i=0..l} exp(-|r - r_{t-i}|) over the last l belief argmaxes is exposed for the policy.

Everything the files must agree on (class list, input size, normalisation, n1/t1/n2/t2, feature
size, shapes, hashes) is checked at load; a disagreement is a ``PerceptionError`` naming the file.
This module imports numpy, OpenCV and onnxruntime only: the robot has no torch. The label and
metric helpers at the end are shared with training (models/ imports them; never the reverse).
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import cv2
import numpy as np
import numpy.typing as npt

from app.log import get_logger
from hal.types import Frame

log = get_logger(__name__)

FloatArray = npt.NDArray[np.float32]
IntArray = npt.NDArray[np.int64]

TRANSIT: Final = "transit"  # the extra class: frames around a room change (see frame_labels)
META_SCHEMA_VERSION: Final = 1
ROOMNET_DIR: Final = "roomnet"
MAP_FILE: Final = "map.json"
META_FILE: Final = "meta.json"
BACKBONE_FILE: Final = "backbone.onnx"
BACKBONE_INT8_FILE: Final = "backbone_int8.onnx"
HEAD_FILE: Final = "head.onnx"
PRECISIONS: Final = ("fp32", "int8")

# ONNX tensor names, shared with models/export.py (the exporter writes them, this module checks them).
BACKBONE_INPUT: Final = "image"  # [N, 3, H, W] float32, RGB, normalised with meta's mean/std
BACKBONE_OUTPUT: Final = "feature"  # [N, D]
HEAD_INPUTS: Final = ("current", "short", "long", "long_mask")  # [N,D] [N,n1,D] [N,n2,D] [N,n2]
HEAD_OUTPUT: Final = "probs"  # [N, m+1], softmax

_EPS_S: Final = 1e-6  # timestamps go through ns <-> s conversions: a target this close counts as reached


class PerceptionError(Exception):
    """A RoomNet file is missing, corrupt or disagrees with another; the message names the file."""


# ------------------------------------------------------------------------------------ timing


@dataclass(frozen=True, slots=True)
class MemoryTiming:
    """The paper's two memories. Defaults: 2 s of short-term context, 16 s of long-term context."""

    n1: int = 8  # short-term queue length (paper n1), fed to the LSTM
    t1: float = 0.25  # s between short-term samples (paper t1)
    n2: int = 8  # long-term memory bank length (paper n2), read by attention
    t2: float = 2.0  # s between long-term samples (paper t2 >> t1)

    def __post_init__(self) -> None:
        if self.n1 < 1 or self.n2 < 1:
            raise ValueError(f"n1 and n2 must be >= 1, got n1={self.n1}, n2={self.n2}")
        if not (self.t1 > 0.0 and self.t2 > 0.0):
            raise ValueError(f"t1 and t2 must be > 0, got t1={self.t1}, t2={self.t2}")
        if self.t2 <= self.t1:
            raise ValueError(f"t2 must be longer than t1 (paper: t2 >> t1), got t1={self.t1}, t2={self.t2}")

    @property
    def horizon_s(self) -> float:
        """How far back the oldest sample reaches."""
        return max((self.n1 - 1) * self.t1, self.n2 * self.t2)

    def short_offsets(self) -> npt.NDArray[np.float64]:
        """Seconds before now of the short queue's slots, oldest first; the last is 0 (the current frame)."""
        return np.arange(self.n1 - 1, -1, -1, dtype=np.float64) * self.t1

    def long_offsets(self) -> npt.NDArray[np.float64]:
        """Seconds before now of the long bank's slots, oldest first; the newest is t2 ago."""
        return np.arange(self.n2, 0, -1, dtype=np.float64) * self.t2

    def as_dict(self) -> dict[str, float | int]:
        return {"n1": self.n1, "t1": self.t1, "n2": self.n2, "t2": self.t2}


@dataclass(frozen=True, slots=True)
class Window:
    """Which frames fill the two memories, for a batch of "now" frames.

    ``short`` [B, n1] and ``long`` [B, n2] are frame indices, oldest first. A slot whose time lies
    before the first available frame (start-up, or the start of a recording) repeats the oldest
    available frame; ``short_valid`` / ``long_valid`` say which slots are real. The head masks the
    invalid long slots out of the attention; the LSTM sees the repeated oldest feature, as it
    would if the robot had been standing still.
    """

    short: IntArray
    long: IntArray
    short_valid: npt.NDArray[np.bool_]
    long_valid: npt.NDArray[np.bool_]


def window_indices(
    timestamps: npt.ArrayLike,
    now: int | npt.ArrayLike,
    timing: MemoryTiming,
    first: int | npt.ArrayLike = 0,
) -> Window:
    """Pick, for each slot of each memory, the latest frame at or before the slot's time.

    ``timestamps`` are sorted seconds; ``now`` the index (or indices) of the current frame;
    ``first`` the index of the oldest frame available to each "now" (frames before it do not
    exist yet). Windows come from timestamps, never from frame counts, so a dropped frame or a
    different frame rate moves the choice to the nearest earlier frame, not the timing.
    """
    ts = np.asarray(timestamps, dtype=np.float64)
    now_idx = np.atleast_1d(np.asarray(now, dtype=np.int64))
    first_idx = np.broadcast_to(np.asarray(first, dtype=np.int64), now_idx.shape)
    if ts.ndim != 1 or ts.size == 0:
        raise ValueError("window_indices needs a non-empty 1-D array of timestamps")
    if now_idx.size and (now_idx.min() < 0 or now_idx.max() >= ts.size or np.any(first_idx > now_idx)):
        raise ValueError("window_indices: need 0 <= first <= now < len(timestamps)")
    t_now = ts[now_idx]

    def pick(offsets: npt.NDArray[np.float64]) -> tuple[IntArray, npt.NDArray[np.bool_]]:
        target = t_now[:, None] - offsets[None, :]
        idx = np.searchsorted(ts, target + _EPS_S, side="right").astype(np.int64) - 1
        idx = np.minimum(idx, now_idx[:, None])  # frames stamped like "now" but after it are not seen yet
        valid = idx >= first_idx[:, None]
        return np.where(valid, idx, first_idx[:, None]), valid

    short, short_valid = pick(timing.short_offsets())
    long, long_valid = pick(timing.long_offsets())
    return Window(short, long, short_valid, long_valid)


class FeatureMemory:
    """Backbone features by timestamp, kept for the paper's horizon (max((n1-1) t1, n2 t2)).

    The short queue and the long bank are views over this one memory, sampled by
    ``window_indices`` each step; the backbone never runs twice on a frame.
    """

    def __init__(self, timing: MemoryTiming, feature_dim: int) -> None:
        self.timing = timing
        self.feature_dim = feature_dim
        self._t: list[float] = []
        self._f: list[FloatArray] = []

    def __len__(self) -> int:
        return len(self._t)

    def clear(self) -> None:
        self._t.clear()
        self._f.clear()

    @property
    def latest_timestamp(self) -> float | None:
        return self._t[-1] if self._t else None

    def add(self, timestamp: float, feature: FloatArray) -> None:
        if not math.isfinite(timestamp):
            raise PerceptionError(f"frame timestamp {timestamp!r} is not finite")
        if self._t and timestamp < self._t[-1]:
            raise PerceptionError(
                f"frame timestamp {timestamp:.6f} s is before the previous one ({self._t[-1]:.6f} s); "
                "call reset() when a new recording or clock starts"
            )
        vec = np.asarray(feature, dtype=np.float32).reshape(-1)
        if vec.size != self.feature_dim:
            raise PerceptionError(f"feature has {vec.size} values, the memory holds {self.feature_dim}")
        self._t.append(float(timestamp))
        self._f.append(vec)
        # Keep one frame at or before the oldest slot's time: that is the frame the oldest slot picks.
        horizon = timestamp - self.timing.horizon_s + _EPS_S
        drop = 0
        while drop + 1 < len(self._t) and self._t[drop + 1] <= horizon:
            drop += 1
        if drop:
            del self._t[:drop]
            del self._f[:drop]

    def window(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(short [n1, D], long [n2, D], long_mask [n2]) for the newest frame."""
        if not self._t:
            raise PerceptionError("the feature memory is empty: add a frame first")
        w = window_indices(self._t, len(self._t) - 1, self.timing)
        feats = self._f
        short = np.stack([feats[i] for i in w.short[0]])
        long = np.stack([feats[i] for i in w.long[0]])
        return short, long, w.long_valid[0].astype(np.float32)


# -------------------------------------------------------------------------------- belief, C_t


class RoomBelief:
    """The graph constraint: a forward step of an HMM whose transitions come from the room graph.

    ``belief_t = normalise((T^T belief_{t-1}) * L_t)``. T is the adjacency with self-loops, row
    normalised: the robot stays with probability ``stay`` per step, or moves to one of the
    neighbours (equal shares); ``leak`` adds a tiny chance of any room, so a wrong start or a
    kidnapped robot recovers after consistent evidence, but a non-adjacent room cannot take over
    in one step. L_t = max(p_room, floor) + p_transit: a transit frame is compatible with every
    room, so it does not move the belief by itself. While transit is the most likely class, the
    prior is taken from the belief held when the transit began (T^T belief_anchor), so a long
    doorway keeps the belief spread over that room and its neighbours and never diffuses further.
    """

    def __init__(
        self, adjacency: npt.ArrayLike, *, stay: float = 0.9, leak: float = 1e-4, floor: float = 1e-3
    ) -> None:
        a = np.asarray(adjacency, dtype=bool)
        if a.ndim != 2 or a.shape[0] != a.shape[1] or a.shape[0] == 0:
            raise ValueError(f"adjacency must be a non-empty square matrix, got shape {a.shape}")
        if not (0.0 < stay <= 1.0) or not (0.0 <= leak < 1.0):
            raise ValueError(f"need 0 < stay <= 1 and 0 <= leak < 1, got stay={stay}, leak={leak}")
        m = a.shape[0]
        a = a.copy()
        np.fill_diagonal(a, False)
        degree = a.sum(axis=1, keepdims=True)
        move = np.where(degree > 0, (1.0 - stay) / np.maximum(degree, 1), 0.0)
        t = a * move
        t[np.diag_indices(m)] = np.where(degree[:, 0] > 0, stay, 1.0)
        self.transition = (1.0 - leak) * t + leak / m  # rows sum to 1
        self.adjacency = a | np.eye(m, dtype=bool)
        self.floor = floor
        self.m = m
        self.belief = np.full(m, 1.0 / m)
        self._anchor: npt.NDArray[np.float64] | None = None

    def reset(self, belief: npt.ArrayLike | None = None) -> None:
        """Uniform belief (nothing known), or the given one (e.g. after init_rotate)."""
        if belief is None:
            self.belief = np.full(self.m, 1.0 / self.m)
        else:
            b = np.asarray(belief, dtype=np.float64).reshape(-1)
            if b.size != self.m or np.any(b < 0) or b.sum() <= 0:
                raise ValueError(f"belief must be {self.m} non-negative values with a positive sum")
            self.belief = b / b.sum()
        self._anchor = None

    def update(self, probs: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """One step with the head's probabilities over m rooms + transit (the last entry)."""
        p = np.asarray(probs, dtype=np.float64).reshape(-1)
        if p.size != self.m + 1:
            raise ValueError(f"expected {self.m + 1} probabilities (m rooms + transit), got {p.size}")
        p_room, p_transit = p[: self.m], float(p[self.m])
        in_transit = p_transit >= float(p_room.max())
        if in_transit:
            if self._anchor is None:
                self._anchor = self.belief
            prior = self.transition.T @ self._anchor
        else:
            self._anchor = None
            prior = self.transition.T @ self.belief
        likelihood = np.maximum(p_room, self.floor) + p_transit
        post = prior * likelihood
        total = post.sum()
        self.belief = post / total if total > 0 else np.full(self.m, 1.0 / self.m)
        return self.belief


class Consistency:
    """C_t = sum_{i=0..l} exp(-|r - r_{t-i}|), r = the current room index (paper's formula).

    The sum has l+1 terms (i = 0 is the current prediction, worth 1), so C_t <= l + 1. Before
    l predictions exist it sums the ones there are. Room indices are map order; the formula's
    |r - r_{t-i}| is kept as the paper writes it: any disagreement costs at least 1 - e^-1.
    """

    def __init__(self, l: int = 10) -> None:  # noqa: E741 - the paper's symbol
        if l < 0:
            raise ValueError(f"l must be >= 0, got {l}")
        self.l = l
        self._rooms: deque[int] = deque(maxlen=l + 1)

    def reset(self) -> None:
        self._rooms.clear()

    def update(self, room: int) -> float:
        self._rooms.append(int(room))
        return consistency(list(self._rooms)[::-1])


def consistency(rooms_newest_first: Sequence[int]) -> float:
    """C_t for predictions r_t, r_{t-1}, ... (r = r_t, the first)."""
    if not rooms_newest_first:
        return 0.0
    r = rooms_newest_first[0]
    return float(sum(math.exp(-abs(r - ri)) for ri in rooms_newest_first))


# ------------------------------------------------------------------------------- map and meta


@dataclass(frozen=True, slots=True)
class MapGraph:
    """What perception needs from the map: the rooms in map order and their adjacency."""

    path: Path  # map.json
    rooms: tuple[str, ...]
    adjacency: npt.NDArray[np.bool_]  # [m, m], symmetric, with self-loops
    has_edges: bool


def read_map_graph(map_dir: str | Path) -> MapGraph:
    """The map directory, validated by ``app.topomap.load_map``: rooms (map order) and adjacency.

    Doorways are crossed both ways, so an edge a->b makes a and b adjacent for the belief even if
    the mapping drives only crossed it one way.
    """
    from app.topomap import MapError, load_map  # networkx and the map format; no torch

    map_dir = Path(map_dir)
    try:
        m = load_map(map_dir, decode_images=False)
    except MapError as exc:
        raise PerceptionError(str(exc)) from None
    rooms = tuple(m.rooms)
    if TRANSIT in rooms:
        raise PerceptionError(f"{map_dir / MAP_FILE}: a room may not be called {TRANSIT!r} (RoomNet's class)")
    adjacency = np.asarray(m.adjacency(rooms, undirected=True) > 0, dtype=bool)
    return MapGraph(map_dir / MAP_FILE, rooms, adjacency, has_edges=bool(m.edges))


@dataclass(frozen=True, slots=True)
class RoomNetMeta:
    """``roomnet/meta.json``: what the two graphs expect and how they were made."""

    path: Path
    classes: tuple[str, ...]  # m rooms in map order, then "transit"
    backbone: str
    input_size: tuple[int, int]  # (H, W)
    feature_dim: int
    mean: tuple[float, float, float]
    std: tuple[float, float, float]
    timing: MemoryTiming
    transit_window_s: float
    head_mode: str
    files: Mapping[str, str]  # file name -> sha256 ('hashes', as app.topomap.check_roomnet reads it)
    quantization: Mapping[str, Any]
    raw: Mapping[str, Any] = field(repr=False)

    @property
    def rooms(self) -> tuple[str, ...]:
        return self.classes[:-1]

    @property
    def int8_kept(self) -> bool:
        return bool(self.quantization.get("kept", False)) and BACKBONE_INT8_FILE in self.files


def load_meta(path: str | Path) -> RoomNetMeta:
    """Parse and check ``meta.json``; every problem names the file and the key."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise PerceptionError(f"{path}: cannot read: {exc.strerror or exc}") from exc
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise PerceptionError(f"{path}: not valid JSON: {exc}") from exc
    if not isinstance(doc, dict):
        raise PerceptionError(f"{path}: must hold a JSON object")

    def get(key: str, kind: type | tuple[type, ...]) -> Any:
        node: Any = doc
        for part in key.split("."):
            if not isinstance(node, dict) or part not in node:
                raise PerceptionError(f"{path}: missing key '{key}'")
            node = node[part]
        if not isinstance(node, kind) or (isinstance(node, bool) and kind is not bool):
            raise PerceptionError(f"{path}: '{key}' has the wrong type ({type(node).__name__})")
        return node

    version = get("schema_version", int)
    if version != META_SCHEMA_VERSION:
        raise PerceptionError(f"{path}: schema_version {version} is not {META_SCHEMA_VERSION}")
    classes = get("classes", list)
    if len(classes) < 2 or not all(isinstance(c, str) for c in classes) or classes[-1] != TRANSIT:
        raise PerceptionError(f"{path}: 'classes' must be the rooms then {TRANSIT!r}")
    size = get("backbone.input_size", list)
    if len(size) != 2 or not all(isinstance(v, int) and v > 0 for v in size):
        raise PerceptionError(f"{path}: 'backbone.input_size' must be [H, W], got {size}")
    mean, std = get("backbone.mean", list), get("backbone.std", list)
    if len(mean) != 3 or len(std) != 3 or not all(isinstance(v, int | float) for v in mean + std):
        raise PerceptionError(f"{path}: 'backbone.mean' and 'backbone.std' must hold 3 numbers each")
    if any(v <= 0 for v in std):
        raise PerceptionError(f"{path}: 'backbone.std' must be > 0")
    try:
        timing = MemoryTiming(
            n1=get("timing.n1", int), t1=float(get("timing.t1", (int, float))),
            n2=get("timing.n2", int), t2=float(get("timing.t2", (int, float))),
        )  # fmt: skip
    except ValueError as exc:
        raise PerceptionError(f"{path}: 'timing': {exc}") from None
    files: dict[str, str] = {}
    for name, digest in get("hashes", dict).items():
        if not isinstance(digest, str) or len(digest) != 64:
            raise PerceptionError(f"{path}: hashes.{name} must be a 64-hex sha256")
        files[name] = digest
    for name in (BACKBONE_FILE, HEAD_FILE):
        if name not in files:
            raise PerceptionError(f"{path}: 'hashes' does not list {name}")
    feature_dim = get("backbone.feature_dim", int)
    if feature_dim <= 0:
        raise PerceptionError(f"{path}: 'backbone.feature_dim' must be > 0")
    quant = doc.get("quantization", {})
    return RoomNetMeta(
        path=path,
        classes=tuple(classes),
        backbone=get("backbone.name", str),
        input_size=(size[0], size[1]),
        feature_dim=feature_dim,
        mean=(float(mean[0]), float(mean[1]), float(mean[2])),
        std=(float(std[0]), float(std[1]), float(std[2])),
        timing=timing,
        transit_window_s=float(get("transit_window_s", (int, float))),
        head_mode=get("head.mode", str),
        files=files,
        quantization=quant if isinstance(quant, dict) else {},
        raw=doc,
    )


def sha256_file(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


# ------------------------------------------------------------------------------ preprocessing


def resize_to(rgb: npt.NDArray[np.uint8], size_hw: tuple[int, int]) -> npt.NDArray[np.uint8]:
    """The one resize of training and runtime: area interpolation to (H, W)."""
    h, w = size_hw
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise PerceptionError(f"expected an HxWx3 RGB image, got shape {rgb.shape}")
    if rgb.shape[0] == h and rgb.shape[1] == w:
        return rgb
    return np.asarray(cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA), dtype=np.uint8)


def normalise(rgb: npt.NDArray[np.uint8], mean: Sequence[float], std: Sequence[float]) -> FloatArray:
    """HxWx3 uint8 RGB -> 1x3xHxW float32, (x/255 - mean) / std."""
    s = np.asarray(std, dtype=np.float32)
    scale = (1.0 / (255.0 * s)).reshape(3, 1, 1)
    offset = (np.asarray(mean, dtype=np.float32) / s).reshape(3, 1, 1)
    x = rgb.transpose(2, 0, 1).astype(np.float32)  # planar first: one pass of float work after
    x *= scale
    x -= offset
    return x[None]


# ------------------------------------------------------------------------------------ runtime


@dataclass(frozen=True, slots=True)
class RoomEstimate:
    """One perception step. ``room`` indexes ``rooms`` (map order); timings are milliseconds."""

    timestamp: float
    probs: FloatArray  # [m+1] head output: rooms in map order, then transit
    belief: npt.NDArray[np.float64]  # [m] room belief after the graph constraint
    room: int  # argmax of the belief
    room_name: str
    C_t: float  # paper's consistency over the last l room estimates, 0 < C_t <= l + 1
    transit_p: float  # the head's transit probability
    timings: Mapping[str, float]


def open_session(path: Path, providers: Sequence[str] = ("CPUExecutionProvider",), threads: int = 2) -> Any:
    """An onnxruntime session as the robot runs it; a file it cannot load is a PerceptionError naming it."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.log_severity_level = 3  # onnxruntime's own warnings would go around our logger
    # No busy-waiting after a run: with two sessions (backbone, head) on two cores, one session's
    # spinning threads slow the other's next run, and would steal the safety thread's core.
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    try:
        return ort.InferenceSession(str(path), sess_options=opts, providers=list(providers))
    except Exception as exc:  # onnxruntime raises its own exception types (Fail, InvalidProtobuf, ...)
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise PerceptionError(f"{path}: not a loadable ONNX model: {first}") from exc


def _check_shape(path: Path, meta: Path, what: str, got: Sequence[Any], want: Sequence[int | None]) -> None:
    """``None`` in ``want`` is the batch axis; a symbolic axis in the model matches anything."""
    ok = len(got) == len(want) and all(
        w is None or not isinstance(g, int) or g == w for g, w in zip(got, want, strict=True)
    )
    if not ok:
        shown = ["N" if w is None else w for w in want]
        raise PerceptionError(f"{path}: {what} has shape {list(got)}, but {meta} says {shown}")


class RoomNetModel:
    """The two ONNX sessions and their metadata, checked against each other."""

    def __init__(
        self,
        roomnet_dir: str | Path,
        *,
        providers: Sequence[str] = ("CPUExecutionProvider",),
        threads: int = 2,
        precision: str = "fp32",
    ) -> None:
        folder = Path(roomnet_dir)
        if precision not in PRECISIONS:
            raise PerceptionError(f"precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
        self.meta = meta = load_meta(folder / META_FILE)
        self.precision = precision
        backbone_name = BACKBONE_FILE
        if precision == "int8":
            if not meta.int8_kept:
                reason = meta.quantization.get("reason", "no int8 backbone was exported")
                raise PerceptionError(f"{meta.path}: no int8 backbone kept at export ({reason})")
            backbone_name = BACKBONE_INT8_FILE
        self.backbone_path = folder / backbone_name
        self.head_path = folder / HEAD_FILE
        for p in (self.backbone_path, self.head_path):
            if not p.is_file():
                raise PerceptionError(f"{p}: missing (listed in {meta.path})")
        self._backbone = open_session(self.backbone_path, providers, threads)
        self._head = open_session(self.head_path, providers, threads)
        for p in (self.backbone_path, self.head_path):
            if sha256_file(p) != meta.files[p.name]:
                raise PerceptionError(
                    f"{p}: content differs from the sha256 in {meta.path} (replaced or damaged)"
                )
        self._check_io()

    def _check_io(self) -> None:
        meta, d = self.meta, self.meta.feature_dim
        h, w = meta.input_size
        (b_in,), (b_out,) = self._backbone.get_inputs(), self._backbone.get_outputs()
        if b_in.name != BACKBONE_INPUT or b_out.name != BACKBONE_OUTPUT:
            raise PerceptionError(
                f"{self.backbone_path}: expected input {BACKBONE_INPUT!r} and output {BACKBONE_OUTPUT!r}, "
                f"got {b_in.name!r} -> {b_out.name!r}"
            )
        _check_shape(self.backbone_path, meta.path, "input 'image'", b_in.shape, (None, 3, h, w))
        _check_shape(self.backbone_path, meta.path, "output 'feature'", b_out.shape, (None, d))
        inputs = {i.name: i for i in self._head.get_inputs()}
        outputs = [o.name for o in self._head.get_outputs()]
        if sorted(inputs) != sorted(HEAD_INPUTS) or outputs != [HEAD_OUTPUT]:
            raise PerceptionError(
                f"{self.head_path}: expected inputs {list(HEAD_INPUTS)} and output {HEAD_OUTPUT!r}, "
                f"got {sorted(inputs)} -> {outputs}"
            )
        t = meta.timing
        want: dict[str, tuple[int | None, ...]] = {
            "current": (None, d),
            "short": (None, t.n1, d),
            "long": (None, t.n2, d),
            "long_mask": (None, t.n2),
        }
        for name, shape in want.items():
            _check_shape(self.head_path, meta.path, f"input {name!r}", inputs[name].shape, shape)
        out_shape = self._head.get_outputs()[0].shape
        _check_shape(
            self.head_path, meta.path, f"output {HEAD_OUTPUT!r}", out_shape, (None, len(meta.classes))
        )

    def preprocess(self, rgb: npt.NDArray[np.uint8]) -> FloatArray:
        return normalise(resize_to(rgb, self.meta.input_size), self.meta.mean, self.meta.std)

    def features(self, images: FloatArray) -> FloatArray:
        """Backbone on a [N, 3, H, W] batch of preprocessed images."""
        out: FloatArray = self._backbone.run([BACKBONE_OUTPUT], {BACKBONE_INPUT: images})[0]
        return out

    def head(
        self, current: FloatArray, short: FloatArray, long: FloatArray, long_mask: FloatArray
    ) -> FloatArray:
        """Head on a batch: [N,D], [N,n1,D], [N,n2,D], [N,n2] -> [N, m+1] probabilities."""
        feeds = {
            "current": np.ascontiguousarray(current, dtype=np.float32),
            "short": np.ascontiguousarray(short, dtype=np.float32),
            "long": np.ascontiguousarray(long, dtype=np.float32),
            "long_mask": np.ascontiguousarray(long_mask, dtype=np.float32),
        }
        out: FloatArray = self._head.run([HEAD_OUTPUT], feeds)[0]
        return out


class Perception:
    """RoomNet per frame: ``step(frame) -> RoomEstimate``. Not thread-safe: one control loop owns it."""

    def __init__(
        self,
        model: RoomNetModel,
        graph: MapGraph,
        *,
        l: int = 10,  # noqa: E741 - the paper's C_t window
        stay: float = 0.9,
        leak: float = 1e-4,
    ) -> None:
        if tuple(model.meta.rooms) != graph.rooms:
            raise PerceptionError(
                f"{graph.path}: rooms {list(graph.rooms)} differ from the model's classes "
                f"{list(model.meta.rooms)} in {model.meta.path}: export RoomNet again for this map"
            )
        self.model = model
        self.graph = graph
        self.meta = model.meta
        self.rooms = graph.rooms
        self.classes = model.meta.classes
        self.memory = FeatureMemory(model.meta.timing, model.meta.feature_dim)
        self.room_belief = RoomBelief(graph.adjacency, stay=stay, leak=leak)
        self.consistency = Consistency(l)

    @classmethod
    def load(
        cls,
        map_dir: str | Path,
        providers: Sequence[str] = ("CPUExecutionProvider",),
        threads: int = 2,
        precision: str = "fp32",
        *,
        l: int = 10,  # noqa: E741
        stay: float = 0.9,
        leak: float = 1e-4,
    ) -> Perception:
        """Load ``MAP/map.json`` and ``MAP/roomnet/``; refuse anything that does not fit together."""
        map_dir = Path(map_dir)
        graph = read_map_graph(map_dir)
        model = RoomNetModel(map_dir / ROOMNET_DIR, providers=providers, threads=threads, precision=precision)
        perception = cls(model, graph, l=l, stay=stay, leak=leak)
        log.info(
            "perception_loaded",
            map=str(map_dir),
            backbone=model.meta.backbone,
            precision=precision,
            input_size=list(model.meta.input_size),
            rooms=len(graph.rooms),
            **model.meta.timing.as_dict(),
        )
        return perception

    def reset(self, belief: npt.ArrayLike | None = None) -> None:
        """Forget the memories, the belief (uniform, or ``belief``) and the C_t history."""
        self.memory.clear()
        self.room_belief.reset(belief)
        self.consistency.reset()

    def step(self, frame: Frame) -> RoomEstimate:
        """One frame from the camera HAL, the simulator or a recording."""
        t0 = time.perf_counter()
        x = self.model.preprocess(frame.color)
        t1 = time.perf_counter()
        feature = self.model.features(x)[0]
        t2 = time.perf_counter()
        self.memory.add(frame.timestamp, feature)
        short, long, mask = self.memory.window()
        t3 = time.perf_counter()
        probs = self.model.head(feature[None], short[None], long[None], mask[None])[0]
        t4 = time.perf_counter()
        belief = self.room_belief.update(probs)
        room = int(np.argmax(belief))
        c_t = self.consistency.update(room)
        t5 = time.perf_counter()
        timings = {
            "preprocess": (t1 - t0) * 1e3,
            "backbone": (t2 - t1) * 1e3,
            "memory": (t3 - t2) * 1e3,
            "head": (t4 - t3) * 1e3,
            "belief": (t5 - t4) * 1e3,
            "total": (t5 - t0) * 1e3,
        }
        return RoomEstimate(
            timestamp=frame.timestamp,
            probs=probs,
            belief=belief.copy(),
            room=room,
            room_name=self.rooms[room],
            C_t=c_t,
            transit_p=float(probs[-1]),
            timings=timings,
        )

    def feature(self, rgb: npt.NDArray[np.uint8]) -> FloatArray:
        """The backbone feature of one RGB image."""
        out: FloatArray = self.model.features(self.model.preprocess(rgb))[0]
        return out

    def classify_image(self, rgb: npt.NDArray[np.uint8]) -> FloatArray:
        """Probabilities over rooms + transit for a single image (a goal image): no memory.

        Both memories hold only this image, as at the first frame after start-up, which the head
        is trained on (partial queues); the robot's own memory and belief are untouched.
        """
        f = self.feature(rgb)
        t = self.meta.timing
        short = np.repeat(f[None, None], t.n1, axis=1)
        long = np.repeat(f[None, None], t.n2, axis=1)
        mask = np.zeros((1, t.n2), dtype=np.float32)
        return self.model.head(f[None], short, long, mask)[0]


# ------------------------------------------------------------------ labels and metrics (shared)

BASE_VARIANT: Final = "base"  # the unchanged scene
VARIANT_KEYS: Final = ("variant", "scene_variant", "world_variant")  # keys of the roomnav.recording metadata


def scene_variant(recording_metadata: Mapping[str, str]) -> str:
    """The scene variant a recording was made in (its ``roomnav.recording`` metadata), else "base"."""
    for key in VARIANT_KEYS:
        if recording_metadata.get(key):
            return str(recording_metadata[key])
    return BASE_VARIANT


def frame_labels(
    timestamps: npt.ArrayLike,
    labels: Sequence[tuple[float, str]],
    classes: Sequence[str],
    transit_window_s: float,
) -> IntArray:
    """Class index per frame: its room, "transit" near a room change, -1 unlabelled.

    ``labels`` are (timestamp, room) messages, each valid until the next ("" = unlabelled). A
    frame within ``transit_window_s`` of a change between two labelled rooms is "transit": the
    frames that show the doorway belong to neither room. A change to or from unlabelled is not
    a transit. A room that is not in ``classes`` is a ValueError naming it.
    """
    ts = np.asarray(timestamps, dtype=np.float64)
    out = np.full(ts.shape, -1, dtype=np.int64)
    ordered = sorted(labels, key=lambda x: x[0])
    if not ordered or ts.size == 0:
        return out
    rooms = list(classes[:-1]) if classes and classes[-1] == TRANSIT else list(classes)
    lt = np.asarray([t for t, _ in ordered], dtype=np.float64)
    names = [r for _, r in ordered]
    index = []
    for name in names:
        if name and name not in rooms:
            raise ValueError(f"room {name!r} is not in the map's rooms {rooms}")
        index.append(rooms.index(name) if name else -1)
    which = np.searchsorted(lt, ts + _EPS_S, side="right") - 1
    valid = which >= 0
    out[valid] = np.asarray(index, dtype=np.int64)[which[valid]]
    if transit_window_s > 0 and TRANSIT in classes:
        transit = list(classes).index(TRANSIT)
        changes = [
            lt[i]
            for i in range(1, len(index))
            if index[i] >= 0 and index[i - 1] >= 0 and index[i] != index[i - 1]
        ]
        for tc in changes:
            out[(np.abs(ts - tc) <= transit_window_s + _EPS_S) & (out >= 0)] = transit
    return out


def confusion_matrix(y_true: npt.ArrayLike, y_pred: npt.ArrayLike, n: int) -> IntArray:
    """Counts [true, predicted] over ``n`` classes."""
    t, p = np.asarray(y_true, dtype=np.int64), np.asarray(y_pred, dtype=np.int64)
    cm = np.zeros((n, n), dtype=np.int64)
    np.add.at(cm, (t, p), 1)
    return cm


def classification_metrics(
    y_true: npt.ArrayLike, y_pred: npt.ArrayLike, classes: Sequence[str], groups: Sequence[str] | None = None
) -> dict[str, Any]:
    """Per-frame accuracy, macro-F1 (over classes seen in truth or prediction), the confusion matrix,
    per-class F1 and, with ``groups`` (e.g. the scene variant of each frame), accuracy per group."""
    t, p = np.asarray(y_true, dtype=np.int64), np.asarray(y_pred, dtype=np.int64)
    n = len(classes)
    cm = confusion_matrix(t, p, n)
    tp = np.diag(cm).astype(np.float64)
    support, predicted = cm.sum(axis=1), cm.sum(axis=0)
    denom = support + predicted
    f1 = np.where(denom > 0, 2 * tp / np.maximum(denom, 1), 0.0)
    seen = denom > 0
    out: dict[str, Any] = {
        "frames": int(t.size),
        "accuracy": float((t == p).mean()) if t.size else 0.0,
        "macro_f1": float(f1[seen].mean()) if seen.any() else 0.0,
        "f1": {c: float(f1[i]) for i, c in enumerate(classes) if seen[i]},
        "confusion": cm.tolist(),
    }
    if groups is not None:
        g = np.asarray(groups)
        out["accuracy_by_variant"] = {
            str(v): float((t[g == v] == p[g == v]).mean()) for v in sorted(set(g.tolist()))
        }
    return out


def render_confusion_png(
    cm: npt.ArrayLike, classes: Sequence[str], path: str | Path, title: str = ""
) -> Path:
    """A confusion matrix as a PNG (rows: truth, columns: prediction; cells: row share and count)."""
    counts = np.asarray(cm, dtype=np.int64)
    n = len(classes)
    cell, left, top = 64, 12 + 8 * max(len(c) for c in classes), 40 + 8 * max(len(c) for c in classes)
    img = np.full((top + n * cell + 20, left + n * cell + 20, 3), 255, dtype=np.uint8)
    rows = counts.sum(axis=1, keepdims=True)
    share = np.where(rows > 0, counts / np.maximum(rows, 1), 0.0)
    font = cv2.FONT_HERSHEY_SIMPLEX
    for i in range(n):
        for j in range(n):
            x0, y0 = left + j * cell, top + i * cell
            shade = int(255 - 200 * share[i, j])
            cv2.rectangle(img, (x0, y0), (x0 + cell, y0 + cell), (shade, shade, 255), -1)
            cv2.rectangle(img, (x0, y0), (x0 + cell, y0 + cell), (180, 180, 180), 1)
            colour = (255, 255, 255) if share[i, j] > 0.6 else (0, 0, 0)
            cv2.putText(img, f"{share[i, j]:.2f}", (x0 + 8, y0 + 28), font, 0.45, colour, 1, cv2.LINE_AA)
            cv2.putText(img, str(counts[i, j]), (x0 + 8, y0 + 48), font, 0.35, colour, 1, cv2.LINE_AA)
        cv2.putText(img, classes[i], (6, top + i * cell + 36), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    # Column names run upwards: write them across a tall strip, then turn it a quarter left.
    strip = np.full((n * cell, top - 24, 3), 255, dtype=np.uint8)
    for j in range(n):
        cv2.putText(strip, classes[j], (4, j * cell + 36), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    img[24:top, left : left + n * cell] = np.rot90(strip, 1)
    cv2.putText(img, title or "truth (rows) x prediction (columns)", (6, 16), font, 0.45, (0, 0, 0), 1)
    path = Path(path)
    if not cv2.imwrite(str(path), cv2.cvtColor(img, cv2.COLOR_RGB2BGR)):
        raise OSError(f"{path}: cannot write PNG")
    return path
