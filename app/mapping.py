"""Labelled recordings -> the room graph G_r(V, E) with its transit sets (docs/map-format.md).

For each recording: the room labels become *runs* (stays in one room; label flicker shorter than
``min_dwell_s`` that returns to the same room is absorbed); every change between consecutive runs
is a *crossing* a->b. The frames in a window around each crossing (``approach_s`` before leaving
a, ``after_s`` into b) are scored for distinctiveness: ORB keypoints, sharpness (variance of the
Laplacian), and a small thumbnail to reject near-duplicates; a few to a dozen, spread along the
approach, become the crossing's transit set, in approach order. Crossings of the same a->b
(in one recording or several) merge: their sets are pooled, near-duplicates dropped, re-spread
by the time (or odometry distance) to the crossing; the cost is the median over crossings.
Exemplars of each room are sharp, diverse frames spread over all its stays.

Two passes over each recording: the first decodes frames small (JPEG reduced decoding) to score
them, the second decodes only the chosen ones at full size for the map's images.
"""

from __future__ import annotations

import bisect
import dataclasses
import itertools
import math
import statistics
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Final

import cv2
import numpy as np
import numpy.typing as npt

from app.labels import LabelSpan, read_spans
from app.log import get_logger
from app.recording import RecordingError, RecordingReader
from app.topomap import (
    IMAGES_DIR,
    TRANSIT_CLASS,
    CameraModel,
    MapError,
    MapImage,
    RecordingRef,
    Room,
    RoomGraph,
    RoomStats,
    TopoMap,
    TransitEdge,
    check_room_name,
    save_map,
)
from hal.types import Frame, UInt8Image

log = get_logger(__name__)

_THUMB: Final = (32, 24)  # gray thumbnail for near-duplicate tests: layout, not texture detail


class MappingError(ValueError):
    """Recordings cannot be turned into a map (no labels, no frames, mixed cameras...)."""


@dataclass(frozen=True, slots=True)
class MappingConfig:
    """How recordings become a map. Defaults suit a robot at about 0.5 m/s filming at 10-30 fps.

    min_dwell_s:          a stay shorter than this between two stays in one room is label flicker
                          (the robot dithering on a door line): absorbed, no crossings
    max_gap_s:            an unlabelled gap longer than this between two rooms is not a crossing
                          (nobody knows what happened there)
    approach_s:           transit window: seconds before the robot leaves room a ...
    after_s:              ... to seconds after it enters room b
    sample_period_s:      frames closer than this to the previous one are not considered
    min_transit_images:   a transit set gets at least this many images when the window has them
    max_transit_images:   ... and at most this many (the paper's "sparse": a few to a dozen)
    exemplars_per_room:   exemplar images per room, spread over all its stays
    exemplar_period_s:    exemplar candidates are taken at most this often
    orb_features:         ORB keypoint budget (the matcher's setting)
    min_keypoints:        frames with fewer ORB keypoints are not distinctive
    blur_ratio:           a frame less sharp than this fraction of its neighbours' median is blurred
    blur_window_s:        neighbours: same recording and room, within this many seconds
    min_sharpness:        frames need at least this variance of the Laplacian (gray 0-255)
    duplicate_similarity: thumbnails correlating at least this much are near-duplicates
    score_width:          frames are scored decoded to about this width (JPEG reduced decoding)
    door_view_m:          an exemplar candidate facing a door of its room closer than this (by
                          odometry: the pose at the crossing locates the door) looks into the next
                          room; such views are exemplars only when a room has too few others
    max_image_width:      stored images are shrunk to this width (None: the recorded size)
    """

    min_dwell_s: float = 1.0
    max_gap_s: float = 5.0
    approach_s: float = 3.0
    after_s: float = 1.0
    sample_period_s: float = 0.1
    min_transit_images: int = 3
    max_transit_images: int = 8
    exemplars_per_room: int = 5
    exemplar_period_s: float = 0.5
    orb_features: int = 500
    min_keypoints: int = 30
    blur_ratio: float = 0.35
    blur_window_s: float = 1.5
    min_sharpness: float = 10.0
    duplicate_similarity: float = 0.95
    score_width: int = 320
    max_image_width: int | None = None
    door_view_m: float = 8.0

    def __post_init__(self) -> None:
        positive = ("approach_s", "exemplar_period_s", "score_width", "orb_features", "blur_window_s")
        for name in positive:
            if not getattr(self, name) > 0:
                raise MappingError(f"MappingConfig.{name} must be > 0, got {getattr(self, name)!r}")
        for name in (
            "min_dwell_s",
            "max_gap_s",
            "after_s",
            "sample_period_s",
            "min_keypoints",
            "min_sharpness",
            "door_view_m",
        ):
            if getattr(self, name) < 0:
                raise MappingError(f"MappingConfig.{name} must be >= 0, got {getattr(self, name)!r}")
        if not 1 <= self.min_transit_images <= self.max_transit_images:
            raise MappingError("MappingConfig: need 1 <= min_transit_images <= max_transit_images")
        if self.exemplars_per_room < 1:
            raise MappingError("MappingConfig.exemplars_per_room must be >= 1")
        if not 0.0 < self.duplicate_similarity <= 1.0 or not 0.0 <= self.blur_ratio < 1.0:
            raise MappingError("MappingConfig: duplicate_similarity in (0, 1], blur_ratio in [0, 1)")
        if self.max_image_width is not None and self.max_image_width < 16:
            raise MappingError("MappingConfig.max_image_width must be >= 16 or None")


# ----------------------------------------------------------------------------- runs, crossings


@dataclass(frozen=True, slots=True)
class Run:
    """One stay in one room: from the first to the last labelled instant (HAL clock, s)."""

    room: str
    start: float
    end: float
    seconds: float  # labelled time inside (gaps excluded)
    after_gap: bool = False  # the unlabelled gap before it is too long for a crossing

    @property
    def duration(self) -> float:
        return self.end - self.start


@dataclass(frozen=True, slots=True)
class Crossing:
    """The robot crossed from ``src`` into ``dst``: last seen in src at ``t_exit``, first in dst at
    ``t_enter``; it had entered src at ``t_src_entry``. Times on the recording's HAL clock."""

    recording: str
    src: str
    dst: str
    t_exit: float
    t_enter: float
    t_src_entry: float
    window: tuple[float, float]

    @property
    def t_cross(self) -> float:
        return 0.5 * (self.t_exit + self.t_enter)


def room_runs(spans: Sequence[LabelSpan], t0: float, cfg: MappingConfig) -> list[Run]:
    """Label spans (s from the recording start ``t0``) -> runs, flicker absorbed.

    Unlabelled time and spans named ``transit`` are gaps. Same-room spans across a gap of at most
    ``max_gap_s`` join; then a run shorter than ``min_dwell_s`` between two runs of one room
    joins them (repeatedly, so a-b-a-b-a dithering on a door line collapses to a).
    """
    runs: list[Run] = []
    for s in sorted(spans, key=lambda s: s.start_s):
        if not s.room or s.room == TRANSIT_CLASS:
            continue
        start, end = t0 + s.start_s, t0 + s.end_s
        gap = start - runs[-1].end if runs else 0.0
        if runs and runs[-1].room == s.room and gap <= cfg.max_gap_s:
            last = runs[-1]
            runs[-1] = Run(last.room, last.start, end, last.seconds + (end - start), last.after_gap)
        else:
            runs.append(Run(s.room, start, end, end - start, bool(runs) and gap > cfg.max_gap_s))
    changed = True
    while changed:
        changed = False
        for i in range(1, len(runs) - 1):
            a, b, c = runs[i - 1], runs[i], runs[i + 1]
            if a.room == c.room and b.duration < cfg.min_dwell_s and not b.after_gap and not c.after_gap:
                runs[i - 1 : i + 2] = [
                    Run(a.room, a.start, c.end, a.seconds + b.seconds + c.seconds, a.after_gap)
                ]
                changed = True
                break
    return runs


def find_crossings(runs: Sequence[Run], recording: str, cfg: MappingConfig) -> list[Crossing]:
    """Every change between consecutive runs (not across a long gap) is a crossing a->b."""
    out = []
    for prev, run in itertools.pairwise(runs):
        if run.after_gap or prev.room == run.room:
            continue
        window = (max(prev.end - cfg.approach_s, prev.start), min(run.start + cfg.after_s, run.end))
        out.append(Crossing(recording, prev.room, run.room, prev.end, run.start, prev.start, window))
    return out


# ------------------------------------------------------------------------------ frame scoring


@dataclass(frozen=True, slots=True, eq=False)
class FrameScore:
    """How distinctive a frame is: ORB keypoints, sharpness, and its thumbnail (unit vector)."""

    keypoints: int
    sharpness: float
    thumb: npt.NDArray[np.float32]

    def similarity(self, other: FrameScore) -> float:
        """Correlation of the two thumbnails, in [-1, 1]: 1 for the same view."""
        return float(np.dot(self.thumb, other.thumb))


def score_frame(rgb: UInt8Image, orb: cv2.ORB) -> FrameScore:
    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    keypoints = len(orb.detect(gray, None))
    sharpness = float(cv2.Laplacian(gray, cv2.CV_64F).var())  # blur lowers high frequencies
    thumb = cv2.resize(gray, _THUMB, interpolation=cv2.INTER_AREA).astype(np.float32).ravel()
    thumb -= thumb.mean()
    norm = float(np.linalg.norm(thumb))
    thumb = thumb / norm if norm > 1e-3 else np.zeros_like(thumb)
    return FrameScore(keypoints, sharpness, thumb)


def make_orb(cfg: MappingConfig) -> cv2.ORB:
    return cv2.ORB.create(nfeatures=cfg.orb_features)


@dataclass(frozen=True, slots=True, eq=False)
class Candidate:
    """A frame that may become a map image. ``key`` orders it (approach, or time in the room)."""

    recording: str
    ns: int  # log time, ns: the frame's identity in its recording
    room: str
    score: FrameScore
    key: float
    approach_s: float | None = None
    approach_m: float | None = None
    in_window: bool = False  # exemplar candidate seen near a door (used only if nothing else)
    faces_door: bool = False  # exemplar candidate looking at a door of its room (see door_view_m)

    @property
    def timestamp(self) -> float:
        return self.ns / 1e9


def _distinctiveness(c: Candidate, ratio: float) -> float:
    # Keypoints are what the matcher uses; a frame softer than its neighbours is discounted.
    return c.score.keypoints * min(1.0, ratio)


def _is_duplicate(c: Candidate, chosen: Sequence[Candidate], cfg: MappingConfig) -> bool:
    return any(c.score.similarity(x.score) >= cfg.duplicate_similarity for x in chosen)


def sharpness_ratios(candidates: Sequence[Candidate], cfg: MappingConfig) -> dict[int, float]:
    """Each frame's sharpness over the median of its neighbours: same recording, same room, within
    ``blur_window_s``. Local, because rooms differ in texture (a plain wall is not a blurred
    brick wall) while a bump or a fast turn blurs a few frames among sharp ones."""
    groups: dict[tuple[str, str], list[Candidate]] = {}
    for c in candidates:
        groups.setdefault((c.recording, c.room), []).append(c)
    ratios: dict[int, float] = {}
    for members in groups.values():
        members.sort(key=lambda c: c.ns)
        times = [c.timestamp for c in members]
        for c in members:
            lo = bisect.bisect_left(times, c.timestamp - cfg.blur_window_s)
            hi = bisect.bisect_right(times, c.timestamp + cfg.blur_window_s)
            ref = statistics.median(x.score.sharpness for x in members[lo:hi])
            ratios[id(c)] = c.score.sharpness / max(ref, 1e-9)
    return ratios


def select_frames(
    candidates: Sequence[Candidate], n_max: int, n_min: int, cfg: MappingConfig
) -> list[Candidate]:
    """A few distinctive frames spread over the key range, in key order.

    Out: blurred frames (sharpness below ``blur_ratio`` x that of their neighbours, or below
    ``min_sharpness``) and frames with fewer than ``min_keypoints``. The key range is cut into
    ``n_max`` equal bins; each bin gives its most distinctive frame that is no near-duplicate of
    one already taken. When fewer than ``n_min`` come out, the best remaining frames fill up
    (sharp ones first), so a real crossing never ends with an empty transit set.
    """
    if not candidates:
        return []
    ordered = sorted(candidates, key=lambda c: c.key)
    ratio = sharpness_ratios(ordered, cfg)

    def rank(c: Candidate) -> float:
        return -_distinctiveness(c, ratio[id(c)])

    sharp = [c for c in ordered if ratio[id(c)] >= cfg.blur_ratio and c.score.sharpness >= cfg.min_sharpness]
    good = [c for c in sharp if c.score.keypoints >= cfg.min_keypoints]
    chosen = _spread(good, n_max, rank, cfg)
    for tier in (good, sharp, ordered):
        if len(chosen) >= n_min:
            break
        for c in sorted(tier, key=rank):
            if len(chosen) >= n_min:
                break
            if c not in chosen and not _is_duplicate(c, chosen, cfg):
                chosen.append(c)
    if not chosen:
        chosen = [min(ordered, key=rank)]
    return sorted(chosen, key=lambda c: c.key)


def _spread(
    ordered: Sequence[Candidate], n: int, rank: Callable[[Candidate], float], cfg: MappingConfig
) -> list[Candidate]:
    if not ordered:
        return []
    lo, hi = ordered[0].key, ordered[-1].key
    width = (hi - lo) / n if hi > lo else 1.0
    bins: list[list[Candidate]] = [[] for _ in range(n)]
    for c in ordered:
        bins[min(int((c.key - lo) / width), n - 1)].append(c)
    chosen: list[Candidate] = []
    for members in bins:
        for c in sorted(members, key=rank):
            if not _is_duplicate(c, chosen, cfg):
                chosen.append(c)
                break
    return chosen


def _approach(c: Candidate, use_m: bool) -> float:
    value = c.approach_m if use_m else c.approach_s
    return c.key if value is None else value


def merge_selected(sets: Sequence[Sequence[Candidate]], n_max: int, cfg: MappingConfig) -> list[Candidate]:
    """Pool the transit sets of several crossings of one edge: near-duplicates dropped (the one
    with more keypoints kept), re-spread over the approach when more than ``n_max`` remain."""
    if len(sets) == 1:
        return list(sets[0])
    pooled = [c for s in sets for c in s]
    if not pooled:
        return []

    def rank(c: Candidate) -> float:
        return -float(c.score.keypoints)  # every pooled frame already passed the blur test

    kept: list[Candidate] = []
    for c in sorted(pooled, key=rank):
        if not _is_duplicate(c, kept, cfg):
            kept.append(c)
    use_m = all(c.approach_m is not None for c in kept)
    # Re-key on the distance to the crossing when every frame has odometry: speeds differ between drives.
    rekeyed = [dataclasses.replace(c, key=_approach(c, use_m)) for c in kept]
    rekeyed.sort(key=lambda c: c.key)
    if len(rekeyed) > n_max:
        rekeyed = sorted(_spread(rekeyed, n_max, rank, cfg), key=lambda c: c.key)
    return rekeyed


# ------------------------------------------------------------------------------ one recording


@dataclass
class RecordingScan:
    """What the first pass learnt from one recording."""

    path: Path
    name: str
    duration_s: float
    camera: CameraModel  # of the stored images
    runs: list[Run]
    crossings: list[Crossing]
    transit: list[list[Candidate]]  # candidates per crossing, time order
    exemplars: dict[str, list[Candidate]] = field(default_factory=dict)
    odometry: Callable[[float], float] | None = None  # path length at a time, m
    centroids: dict[str, tuple[float, float]] = field(default_factory=dict)
    faces_door: Callable[[float, str], bool] | None = None  # (time, room) -> looking at its door

    def cost_m(self, c: Crossing) -> float | None:
        return None if self.odometry is None else self.odometry(c.t_enter) - self.odometry(c.t_src_entry)


def _odometry_path(
    reader: RecordingReader,
) -> tuple[Callable[[float], float] | None, list[tuple[float, float, float, float]]]:
    samples = sorted(((o.timestamp, o.x, o.y, o.yaw) for o in reader.odometry()), key=lambda s: s[0])
    if len(samples) < 2:
        return None, samples
    t = np.array([s[0] for s in samples])
    xy = np.array([(s[1], s[2]) for s in samples])
    cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
    return (lambda when: float(np.interp(when, t, cum))), samples


def _centroids(
    runs: Sequence[Run], samples: Sequence[tuple[float, float, float, float]]
) -> dict[str, tuple[float, float]]:
    acc: dict[str, list[tuple[float, float]]] = {}
    starts = [r.start for r in runs]
    for t, x, y, _ in samples:
        i = bisect.bisect_right(starts, t) - 1
        if i >= 0 and t <= runs[i].end:
            acc.setdefault(runs[i].room, []).append((x, y))
    return {
        room: (float(np.mean([p[0] for p in pts])), float(np.mean([p[1] for p in pts])))
        for room, pts in acc.items()
    }


def _door_view_test(
    samples: Sequence[tuple[float, float, float, float]],
    crossings: Sequence[Crossing],
    camera: CameraModel,
    cfg: MappingConfig,
) -> Callable[[float, str], bool] | None:
    """(time, room) -> True when the odometry pose then faces, within ``door_view_m``, a door of
    that room: a crossing's pose in the same drive's odometry marks where the door is. Through an
    open door the camera sees the next room: such a frame shows little of its own."""
    if len(samples) < 2 or not crossings:
        return None
    t = np.array([s[0] for s in samples])
    x, y, yaw = (np.array([s[k] for s in samples]) for k in (1, 2, 3))
    doors = [
        (float(np.interp(c.t_cross, t, x)), float(np.interp(c.t_cross, t, y)), (c.src, c.dst))
        for c in crossings
    ]
    half_fov = math.atan2(camera.width / 2, camera.fx) if camera.fx > 0 else math.radians(30.0)

    def faces(when: float, room: str) -> bool:
        k = min(int(np.searchsorted(t, when)), t.size - 1)
        px, py, heading = float(x[k]), float(y[k]), float(yaw[k])
        for dx, dy, rooms in doors:
            d = math.hypot(dx - px, dy - py)
            if room not in rooms or not 1e-3 < d <= cfg.door_view_m:
                continue
            bearing = math.atan2(dy - py, dx - px) - heading
            off = math.atan2(math.sin(bearing), math.cos(bearing))
            if abs(off) <= half_fov + math.atan2(0.6, d):  # a door is about 1.2 m wide
                return True
        return False

    return faces


def _reduce_for(width: int, score_width: int) -> int:
    reduce = 1
    while reduce < 8 and width / (reduce * 2) >= score_width:
        reduce *= 2
    return reduce


def _stored_size(width: int, height: int, cfg: MappingConfig) -> tuple[int, int]:
    if cfg.max_image_width is None or width <= cfg.max_image_width:
        return width, height
    return cfg.max_image_width, max(1, round(height * cfg.max_image_width / width))


def scan_recording(path: Path, cfg: MappingConfig, orb: cv2.ORB | None = None) -> RecordingScan:
    """First pass: runs, crossings, and scored candidate frames of one labelled recording."""
    orb = orb or make_orb(cfg)
    reader = RecordingReader(path)
    info = reader.info()
    spans = read_spans(reader)
    for s in spans:
        if s.room != TRANSIT_CLASS:
            check_room_name(s.room)
    runs = room_runs(spans, reader.start_s, cfg)
    if not runs:
        raise MappingError(f"{path}: no room labels (label the drive with roomnav label {path} --span ...)")
    frames = reader.frames(with_depth=False)
    first = next(frames, None)
    _close(frames)  # only the first frame: its size and intrinsics
    if first is None:
        raise MappingError(f"{path}: no camera frames")
    width, height = _stored_size(first.size[0], first.size[1], cfg)
    camera = CameraModel.from_intrinsics(first.intrinsics).scaled(width, height)
    crossings = find_crossings(runs, path.name, cfg)
    odometry, samples = _odometry_path(reader)
    scan = RecordingScan(path, path.name, info.duration_s, camera, runs, crossings, [[] for _ in crossings])
    scan.odometry = odometry
    scan.centroids = _centroids(runs, samples)
    scan.faces_door = _door_view_test(samples, crossings, camera, cfg)
    _score_frames(reader, scan, cfg, orb, _reduce_for(first.size[0], cfg.score_width))
    log.info(
        "recording_scanned",
        path=str(path),
        rooms=len({r.room for r in runs}),
        crossings=len(crossings),
        transit_candidates=sum(len(t) for t in scan.transit),
        exemplar_candidates=sum(len(e) for e in scan.exemplars.values()),
    )
    return scan


def _score_frames(
    reader: RecordingReader, scan: RecordingScan, cfg: MappingConfig, orb: cv2.ORB, reduce: int
) -> None:
    starts = [r.start for r in scan.runs]
    last_exemplar: dict[str, float] = {}
    for frame in reader.frames(reduce=reduce, with_depth=False, min_interval_s=cfg.sample_period_s):
        t = frame.timestamp
        ns = round(t * 1e9)
        windows = [i for i, c in enumerate(scan.crossings) if c.window[0] <= t <= c.window[1]]
        i = bisect.bisect_right(starts, t) - 1
        run = scan.runs[i] if i >= 0 and t <= scan.runs[i].end else None
        wants_exemplar = (
            run is not None and t - last_exemplar.get(run.room, -math.inf) >= cfg.exemplar_period_s
        )
        if not windows and not wants_exemplar:
            continue
        score = score_frame(frame.color, orb)
        for k in windows:
            c = scan.crossings[k]
            approach_m = None if scan.odometry is None else scan.odometry(t) - scan.odometry(c.t_cross)
            room = c.src if t < c.t_enter else c.dst
            scan.transit[k].append(
                Candidate(scan.name, ns, room, score, t - c.t_cross, t - c.t_cross, approach_m)
            )
        if run is not None and wants_exemplar:
            last_exemplar[run.room] = t
            faces = scan.faces_door is not None and scan.faces_door(t, run.room)
            scan.exemplars.setdefault(run.room, []).append(
                Candidate(scan.name, ns, run.room, score, t, in_window=bool(windows), faces_door=faces)
            )


# ----------------------------------------------------------------------------------- the build


def build_graph(recordings: Sequence[str | Path], cfg: MappingConfig | None = None) -> TopoMap:
    """Labelled recordings -> an in-memory TopoMap (pixels held; ``save_map`` writes it)."""
    cfg = cfg or MappingConfig()
    paths = [Path(p) for p in recordings]
    if not paths:
        raise MappingError("no recordings given")
    names = [p.name for p in paths]
    dupes = sorted({n for n in names if names.count(n) > 1})
    if dupes:
        raise MappingError(
            f"recordings must have different file names (images refer to them): {', '.join(dupes)}"
        )
    orb = make_orb(cfg)
    try:
        scans = [scan_recording(p, cfg, orb) for p in paths]
    except RecordingError as exc:
        raise MappingError(str(exc)) from exc
    camera = _one_camera(scans)
    rooms = list(dict.fromkeys(r.room for s in scans for r in s.runs))
    exemplars = {room: _choose_exemplars(room, scans, cfg) for room in rooms}
    for room, chosen in exemplars.items():
        if not chosen:
            where = ", ".join(s.name for s in scans if any(r.room == room for r in s.runs))
            raise MappingError(f"room {room!r}: no camera frame falls in its labelled time ({where})")
    edges = _choose_transits(scans, cfg)
    return _assemble(scans, camera, rooms, exemplars, edges, cfg, orb)


def build_map(
    recordings: Sequence[str | Path],
    out: str | Path,
    cfg: MappingConfig | None = None,
    *,
    overwrite: bool = False,
) -> TopoMap:
    """Build the map of ``recordings`` and write it as the map directory ``out`` (atomically)."""
    if Path(out).exists() and not overwrite:
        raise MapError(f"{out}: already exists (use --force to replace it)")  # before minutes of work
    topo = build_graph(recordings, cfg)
    return save_map(topo, out, overwrite=overwrite, keep_roomnet=False)


def _one_camera(scans: Sequence[RecordingScan]) -> CameraModel:
    camera = scans[0].camera
    for s in scans[1:]:
        if (s.camera.width, s.camera.height) != (camera.width, camera.height):
            raise MappingError(
                f"{s.path}: images are {s.camera.width}x{s.camera.height}, {scans[0].path} has "
                f"{camera.width}x{camera.height}: one map, one camera (or set max_image_width)"
            )
        if not math.isclose(s.camera.fx, camera.fx, rel_tol=0.02):
            log.warning("camera_differs", recording=str(s.path), fx=s.camera.fx, map_fx=camera.fx)
    return camera


def _choose_exemplars(room: str, scans: Sequence[RecordingScan], cfg: MappingConfig) -> list[Candidate]:
    pool = [c for s in scans for c in s.exemplars.get(room, [])]
    clear = [c for c in pool if not c.in_window]  # views near a door show the next room too
    chosen: list[Candidate] = []
    for recording in dict.fromkeys(c.recording for c in clear or pool):
        # ... and so do views of a door from further in: only from a drive that has no others
        mine = [c for c in clear or pool if c.recording == recording]
        chosen += [c for c in mine if not c.faces_door] or mine
    # Key = rank over all stays, so the bins spread the exemplars over every visit and recording.
    ranked = [dataclasses.replace(c, key=float(i)) for i, c in enumerate(chosen)]
    return select_frames(ranked, cfg.exemplars_per_room, min(cfg.exemplars_per_room, 3), cfg)


@dataclass
class _EdgeBuild:
    src: str
    dst: str
    crossings: list[tuple[RecordingScan, Crossing]] = field(default_factory=list)
    sets: list[list[Candidate]] = field(default_factory=list)


def _choose_transits(
    scans: Sequence[RecordingScan], cfg: MappingConfig
) -> list[tuple[_EdgeBuild, list[Candidate]]]:
    groups: dict[tuple[str, str], _EdgeBuild] = {}
    for s in scans:
        for c, candidates in zip(s.crossings, s.transit, strict=True):
            g = groups.setdefault((c.src, c.dst), _EdgeBuild(c.src, c.dst))
            g.crossings.append((s, c))
            g.sets.append(select_frames(candidates, cfg.max_transit_images, cfg.min_transit_images, cfg))
    out = []
    for g in groups.values():
        chosen = merge_selected([s for s in g.sets if s], cfg.max_transit_images, cfg) if any(g.sets) else []
        if not chosen:
            log.warning("edge_without_frames", edge=f"{g.src}->{g.dst}", crossings=len(g.crossings))
            continue
        out.append((g, chosen))
    return out


def _assemble(
    scans: Sequence[RecordingScan],
    camera: CameraModel,
    rooms: Sequence[str],
    exemplars: dict[str, list[Candidate]],
    edges: Sequence[tuple[_EdgeBuild, list[Candidate]]],
    cfg: MappingConfig,
    orb: cv2.ORB,
) -> TopoMap:
    # Each use of a frame gets its own image id: a frame in two transit sets has two approach times.
    uses: list[tuple[str, Candidate]] = [(f"room:{r}", c) for r in rooms for c in exemplars[r]]
    uses += [(f"edge:{g.src}->{g.dst}", c) for g, chosen in edges for c in chosen]
    ids = {(owner, c.recording, c.ns): f"img-{i + 1:04d}" for i, (owner, c) in enumerate(uses)}
    pixels = _decode_chosen(scans, {(c.recording, c.ns) for _, c in uses}, camera, cfg)
    images: dict[str, MapImage] = {}
    held: dict[str, UInt8Image] = {}
    for owner, c in uses:
        image_id = ids[(owner, c.recording, c.ns)]
        rgb = pixels[(c.recording, c.ns)]
        stored = score_frame(rgb, orb)
        images[image_id] = MapImage(
            id=image_id,
            file=f"{IMAGES_DIR}/{image_id}.png",
            sha256="",
            room=c.room,
            timestamp=c.timestamp,
            recording=c.recording,
            width=int(rgb.shape[1]),
            height=int(rgb.shape[0]),
            keypoints=stored.keypoints,
            sharpness=stored.sharpness,
            approach_s=c.approach_s if owner.startswith("edge:") else None,
            approach_m=c.approach_m if owner.startswith("edge:") else None,
        )
        held[image_id] = rgb
    graph = RoomGraph(
        camera=camera,
        rooms=tuple(
            Room(r, tuple(ids[(f"room:{r}", c.recording, c.ns)] for c in exemplars[r]), _room_stats(r, scans))
            for r in rooms
        ),
        edges=tuple(
            _edge(g, [ids[(f"edge:{g.src}->{g.dst}", c.recording, c.ns)] for c in chosen])
            for g, chosen in edges
        ),
        images=images,
        recordings=tuple(
            RecordingRef(s.name, str(s.path), s.duration_s, sum(r.seconds for r in s.runs)) for s in scans
        ),
        mapping=dataclasses.asdict(cfg),
        created=datetime.now(UTC).replace(microsecond=0).isoformat(),
    )
    log.info("map_built", rooms=len(graph.rooms), edges=len(graph.edges), images=len(images))
    return TopoMap(graph, None, held)


def _edge(g: _EdgeBuild, transit: list[str]) -> TransitEdge:
    costs_s = tuple(c.t_enter - c.t_src_entry for _, c in g.crossings)
    costs_m_opt = [s.cost_m(c) for s, c in g.crossings]
    costs_m = (
        tuple(m for m in costs_m_opt if m is not None) if all(m is not None for m in costs_m_opt) else ()
    )
    return TransitEdge(
        src=g.src,
        dst=g.dst,
        transit=tuple(transit),
        cost_s=statistics.median(costs_s),
        cost_m=statistics.median(costs_m) if costs_m else None,
        crossings=len(g.crossings),
        recordings=tuple(dict.fromkeys(s.name for s, _ in g.crossings)),
        crossing_costs_s=costs_s,
        crossing_costs_m=costs_m,
    )


def _room_stats(room: str, scans: Sequence[RecordingScan]) -> RoomStats:
    runs = [(s, r) for s in scans for r in s.runs if r.room == room]
    # Centroids only from one odometry frame: the recording that saw the most rooms.
    frame = max(scans, key=lambda s: len(s.centroids))
    return RoomStats(
        seconds=sum(r.seconds for _, r in runs),
        visits=len(runs),
        recordings=tuple(dict.fromkeys(s.name for s, _ in runs)),
        centroid=frame.centroids.get(room),
        centroid_recording=frame.name if room in frame.centroids else None,
    )


def _decode_chosen(
    scans: Sequence[RecordingScan], wanted: set[tuple[str, int]], camera: CameraModel, cfg: MappingConfig
) -> dict[tuple[str, int], UInt8Image]:
    """Second pass: the chosen frames at full size (shrunk to the camera model's size)."""
    out: dict[tuple[str, int], UInt8Image] = {}
    for s in scans:
        mine = {ns for name, ns in wanted if name == s.name}
        if not mine:
            continue
        frames = RecordingReader(s.path).frames(with_depth=False, min_interval_s=cfg.sample_period_s)
        try:
            for frame in frames:
                ns = round(frame.timestamp * 1e9)
                if ns not in mine:
                    continue
                rgb = frame.color
                if (rgb.shape[1], rgb.shape[0]) != (camera.width, camera.height):
                    size = (camera.width, camera.height)
                    rgb = np.asarray(cv2.resize(rgb, size, interpolation=cv2.INTER_AREA))
                out[(s.name, ns)] = rgb
                mine.discard(ns)
                if not mine:
                    break
        finally:
            _close(frames)  # stopped early: release the file now, not at garbage collection
        if mine:
            raise MappingError(f"{s.path}: {len(mine)} chosen frames could not be read back (file changed?)")
    return out


def _close(frames: Iterator[Frame]) -> None:
    close = getattr(frames, "close", None)  # a generator holding the recording's file open
    if close is not None:
        close()


__all__ = [
    "Candidate",
    "Crossing",
    "FrameScore",
    "MappingConfig",
    "MappingError",
    "RecordingScan",
    "Run",
    "build_graph",
    "build_map",
    "find_crossings",
    "merge_selected",
    "room_runs",
    "scan_recording",
    "score_frame",
    "select_frames",
]
