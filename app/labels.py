"""Room labels of a recording: spans, their text form, automatic boundary proposals, relabelling.

A mapping drive is cut into *rooms* (paper: any region between two visual transitions). A person
labels a real recording with spans such as ``00:00-00:41=dock`` (times from the recording's first
message); ``propose_boundaries`` suggests where the rooms change from the frames alone, and
``write_labels`` writes the spans into the recording's ``/room_label`` channel, replacing the old
labels and copying every other message byte for byte.
"""

from __future__ import annotations

import math
import os
import re
import shutil
import tempfile
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Final

import cv2
import numpy as np
import numpy.typing as npt

from app.log import get_logger
from app.recording import (
    METADATA_LABELS,
    ROOM_LABEL_SPEC,
    TOPIC_ODOM,
    TOPIC_ROOM_LABEL,
    TOPIC_SCAN,
    ChunkedMcapWriter,
    RawMessage,
    RecordingError,
    RecordingReader,
    RoomLabel,
    label_payload,
    to_ns,
)
from hal.types import Frame, Scan

log = get_logger(__name__)

UNLABELLED: Final = ""  # a /room_label message with this room ends the span before it
END_TOLERANCE_S: Final = 1.0  # a span may end this much past the recording (MM:SS rounds up)
_ROOM_NAME = re.compile(r"[^\W_][\w.\-]*")  # a word: letters, digits, _ . - ; no spaces
_TIME = re.compile(r"(?:(?:(?P<h>\d+):)?(?P<m>\d+):)?(?P<s>\d+(?:\.\d*)?)")
_SPAN = re.compile(r"\s*(?P<start>[\d:.]+)\s*-\s*(?P<end>[\d:.]+)\s*=\s*(?P<room>.*?)\s*")


class LabelError(ValueError):
    """A span or a set of spans is malformed or does not fit the recording."""


# ----------------------------------------------------------------------------------------- spans


@dataclass(frozen=True, slots=True)
class LabelSpan:
    """The robot is in ``room`` from ``start_s`` to ``end_s``, seconds from the recording's start."""

    start_s: float
    end_s: float
    room: str

    def __str__(self) -> str:
        return format_span(self)


def parse_time(text: str) -> float:
    """``[[HH:]MM:]SS[.f]`` -> seconds (``00:41``, ``1:02:03``, ``41.5``)."""
    m = _TIME.fullmatch(text.strip())
    if m is None:
        raise LabelError(f"bad time {text!r}: expected SS, SS.s, MM:SS or HH:MM:SS")
    seconds = float(m["s"])
    if m["m"] is not None and seconds >= 60.0:
        raise LabelError(f"bad time {text!r}: seconds must be below 60 after minutes")
    if m["h"] is not None and int(m["m"]) >= 60:
        raise LabelError(f"bad time {text!r}: minutes must be below 60 after hours")
    return int(m["h"] or 0) * 3600.0 + int(m["m"] or 0) * 60.0 + seconds


def format_time(seconds: float) -> str:
    """Seconds -> ``MM:SS`` (``MM:SS.s`` when not a whole second); hours fold into the minutes."""
    tenths = round(seconds * 10.0)
    minutes, rest = divmod(tenths, 600)
    whole, frac = divmod(rest, 10)
    return f"{minutes:02d}:{whole:02d}" + (f".{frac}" if frac else "")


def check_room_name(room: str) -> str:
    if not _ROOM_NAME.fullmatch(room):
        raise LabelError(
            f"bad room name {room!r}: use letters, digits, '_', '.', '-', starting with a letter or digit"
        )
    return room


def parse_span(text: str) -> LabelSpan:
    """``"00:00-00:41=dock"`` or ``"12.5-30=aisle"`` -> LabelSpan."""
    m = _SPAN.fullmatch(text)
    if m is None:
        raise LabelError(f"bad span {text!r}: expected START-END=ROOM, e.g. 00:00-00:41=dock or 12.5-30=dock")
    try:
        start, end = parse_time(m["start"]), parse_time(m["end"])
    except LabelError as exc:
        raise LabelError(f"bad span {text!r}: {exc}") from None
    if end <= start:
        raise LabelError(f"bad span {text!r}: the end ({m['end']}) must come after the start ({m['start']})")
    return LabelSpan(start, end, check_room_name(m["room"]))


def format_span(span: LabelSpan) -> str:
    return f"{format_time(span.start_s)}-{format_time(span.end_s)}={span.room}"


def validate_spans(spans: Iterable[LabelSpan], duration_s: float) -> list[LabelSpan]:
    """Sorted spans that do not overlap and lie within ``[0, duration_s]``.

    An end up to END_TOLERANCE_S past the recording is clipped to its end (``MM:SS`` rounds).
    """
    out: list[LabelSpan] = []
    for span in sorted(spans, key=lambda s: (s.start_s, s.end_s)):
        check_room_name(span.room)
        if span.start_s < 0.0 or span.end_s <= span.start_s:
            raise LabelError(f"span {format_span(span)} is empty or starts before the recording")
        if span.start_s >= duration_s:
            raise LabelError(
                f"span {format_span(span)} starts after the recording ends ({format_time(duration_s)})"
            )
        if span.end_s > duration_s + END_TOLERANCE_S:
            raise LabelError(f"span {format_span(span)} ends after the recording ({format_time(duration_s)})")
        if out and span.start_s < out[-1].end_s - 1e-9:
            raise LabelError(f"spans {format_span(out[-1])} and {format_span(span)} overlap")
        out.append(LabelSpan(span.start_s, min(span.end_s, duration_s), span.room))
    return out


def spans_from_labels(labels: Sequence[RoomLabel], start_s: float, end_s: float) -> list[LabelSpan]:
    """/room_label messages (each: this room from here on) -> spans relative to ``start_s``.

    Consecutive messages naming one room (the per-frame style) merge into one span; an
    unlabelled message ends the span before it; the last span runs to ``end_s``.
    """
    spans: list[LabelSpan] = []
    ordered = sorted(labels, key=lambda label: label.timestamp)
    for i, label in enumerate(ordered):
        until = ordered[i + 1].timestamp if i + 1 < len(ordered) else end_s
        # Microseconds are plenty for a room boundary and keep 2.9 from reading as 2.9000000000000057.
        a, b = round(label.timestamp - start_s, 6), round(until - start_s, 6)
        if label.room == UNLABELLED or b <= a:
            continue
        if spans and spans[-1].room == label.room and abs(spans[-1].end_s - a) < 1e-9:
            spans[-1] = LabelSpan(spans[-1].start_s, b, label.room)
        else:
            spans.append(LabelSpan(a, b, label.room))
    return spans


def read_spans(recording: RecordingReader | str | os.PathLike[str]) -> list[LabelSpan]:
    """The room spans stored in a recording."""
    reader = recording if isinstance(recording, RecordingReader) else RecordingReader(recording)
    info = reader.info()
    start = info.start_s or 0.0
    return spans_from_labels(reader.labels(), start, info.end_s or start)


def spans_from_boundaries(
    boundaries: Sequence[float], duration_s: float, names: Sequence[str] = ()
) -> list[LabelSpan]:
    """Boundaries (s from the start) -> spans covering the drive, named ``names`` or room-1, room-2..."""
    if duration_s <= 0.0:
        return []  # an empty drive has no rooms
    cuts = [0.0, *sorted(b for b in boundaries if 0.0 < b < duration_s), duration_s]
    count = len(cuts) - 1
    if names and len(names) != count:
        raise LabelError(f"{count} spans from {count - 1} boundaries, but {len(names)} names were given")
    rooms = list(names) if names else [f"room-{i + 1}" for i in range(count)]
    return [LabelSpan(cuts[i], cuts[i + 1], check_room_name(rooms[i])) for i in range(count)]


# ---------------------------------------------------------------------------------- relabelling


def write_labels(
    path: str | os.PathLike[str], spans: Sequence[LabelSpan], source: str = "manual"
) -> list[LabelSpan]:
    """Replace the recording's room labels with ``spans``; returns the spans as written.

    The file is rewritten into a temporary file in the same folder: every message of every other
    channel is copied byte for byte (same data, log time, publish time, sequence), the new
    /room_label messages are placed among them by time, the result is fsynced and renamed over
    the original (atomic: a crash leaves the old file or the new one, never a mix). A truncated
    recording comes out complete, holding what was readable.
    """
    path = Path(path)
    reader = RecordingReader(path)
    info = reader.info()
    start_s = info.start_s or 0.0
    checked = validate_spans(spans, info.duration_s)
    labels = _label_messages(checked, start_s, info.duration_s)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".relabel", dir=path.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        _rewrite(reader, tmp, labels, source, len(checked))
        shutil.copymode(path, tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)
    log.info(
        "labels_written", path=str(path), spans=len(checked), source=source, truncated_input=info.truncated
    )
    return checked


def _label_messages(spans: Sequence[LabelSpan], start_s: float, duration_s: float) -> list[tuple[int, str]]:
    """(log time ns, room) for each change: a span's start, and its end where a gap follows."""
    out: list[tuple[int, str]] = []
    for i, span in enumerate(spans):
        out.append((to_ns(start_s + span.start_s), span.room))
        next_start = spans[i + 1].start_s if i + 1 < len(spans) else duration_s
        if next_start > span.end_s + 1e-9:
            out.append((to_ns(start_s + span.end_s), UNLABELLED))
    return out


def _rewrite(
    reader: RecordingReader, tmp: Path, labels: list[tuple[int, str]], source: str, spans: int
) -> None:
    # No wall-clock chunking: the copy's chunk layout follows log time only, so it is reproducible.
    with ChunkedMcapWriter(tmp, wall_clock=None, library=reader.info().library or "roomnav") as out:
        for name, data in reader.metadata_records():
            if name != METADATA_LABELS:
                out.add_metadata(name, data)
        out.add_metadata(
            METADATA_LABELS,
            {"source": source, "spans": str(spans), "written_at": datetime.now(UTC).isoformat()},
        )
        for attachment in reader.attachments():
            out.add_attachment(attachment)
        pending = iter(labels)
        label = next(pending, None)
        for message in reader.iter_raw(exclude=[TOPIC_ROOM_LABEL]):
            while label is not None and label[0] <= message.log_time_ns:
                out.add(ROOM_LABEL_SPEC, label[0], label_payload(label[1], source))
                label = next(pending, None)
            _copy(out, message)
        while label is not None:
            out.add(ROOM_LABEL_SPEC, label[0], label_payload(label[1], source))
            label = next(pending, None)


def _copy(out: ChunkedMcapWriter, m: RawMessage) -> None:
    out.add(m.spec, m.log_time_ns, m.data, publish_time_ns=m.publish_time_ns, sequence=m.sequence)


def _fsync_dir(folder: Path) -> None:
    # The rename is durable only once the folder's entry is on disk.
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


# ----------------------------------------------------------------------------- boundary proposals


@dataclass(frozen=True, slots=True)
class ProposalConfig:
    """How boundaries are proposed from frame appearance (defaults suit a robot at ~0.5 m/s).

    window_s:       frames on each side of a candidate time that are averaged and compared
    min_segment_s:  no two boundaries (nor a boundary and either end) closer than this
    sample_period_s: frames closer than this to the previous one are skipped (decoding costs)
    threshold_ratio: a boundary scores at least this many times the median score (rooms fill
                    most of a drive, so the median is the within-room level)
    min_score:      ... and at least this much in absolute terms (a still robot has no peaks)

    Door passages (recordings with /scan and /odom; see ``door_passages``):
    door_passages:    use them: a boundary is moved from the appearance change to the door
    max_door_width_m: the scanner's free width across the robot at a door is at most this
    max_door_depth_m: ... over at most this much travel (a wall's depth, not a corridor)
    door_widening_m:  ... and it widens by at least this within 1.5 m of travel on both sides
    side_sector_deg:  beams from lo to hi degrees off the heading, each side, measure that width
    scanner_ahead_m:  the scanner is this far ahead of the point a label places (the axle)
    camera_lead_m:    the camera sees the next room change from up to this far before the door
    door_after_m:     ... and the view still changes this far after it (the robot turns to its
                      next goal): appearance peaks in between belong to the door
    passage_ratio:    a passage counts when the appearance changed around it (that window) by
                      at least this many times the median score
    """

    window_s: float = 2.0
    min_segment_s: float = 4.0
    sample_period_s: float = 0.1
    threshold_ratio: float = 2.0
    min_score: float = 0.5
    reduce: int = 4
    door_passages: bool = True
    max_door_width_m: float = 2.0
    max_door_depth_m: float = 1.0
    door_widening_m: float = 0.8
    side_sector_deg: tuple[float, float] = (80.0, 100.0)
    scanner_ahead_m: float = 0.25
    camera_lead_m: float = 4.0
    door_after_m: float = 1.5
    passage_ratio: float = 1.25

    def __post_init__(self) -> None:
        if self.window_s <= 0 or self.min_segment_s <= 0 or self.sample_period_s < 0:
            raise LabelError("window_s and min_segment_s must be > 0, sample_period_s >= 0")
        lo, hi = self.side_sector_deg
        if not 0.0 < lo < hi < 180.0 or self.max_door_width_m <= 0 or self.max_door_depth_m <= 0:
            raise LabelError("side_sector_deg must be 0 < lo < hi < 180, door sizes > 0")


@dataclass(frozen=True, slots=True)
class Boundary:
    """A proposed room change at ``t_s`` (from the recording's start).

    ``score`` is the appearance distance between the windows before and after; ``confidence``
    is ``1 - threshold / score`` in [0, 1): 0 just at the detection threshold, near 1 far above.
    ``evidence`` says where ``t_s`` comes from: the appearance peak, or the door passage the
    laser scanner saw (the camera sees a room seconds before the robot is through its door).
    """

    t_s: float
    score: float
    confidence: float
    evidence: str = "appearance"  # "appearance" (frames alone) or "door" (placed at a door passage)


_HSV_BINS: Final = (18, 4)  # hue x saturation: colour identity, little light dependence
_VALUE_BINS: Final = 8
_ORIENTATION_BINS: Final = 12  # gradient orientation (mod pi): the structure of a texture
_THUMB: Final = (8, 6)  # coarse layout of brightness


def frame_descriptor(rgb: npt.NDArray[np.uint8]) -> dict[str, npt.NDArray[np.float64]]:
    """Appearance descriptor of one frame, in blocks whose Euclidean distances are comparable.

    Histograms are L1-normalised and square-rooted (Hellinger embedding: Euclidean distance
    between two of them is the Hellinger distance, in [0, sqrt 2]); the gray thumbnail is
    standardised and scaled to unit norm.
    """
    hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)
    hs = cv2.calcHist([hsv], [0, 1], None, list(_HSV_BINS), [0, 180, 0, 256]).ravel()
    val = cv2.calcHist([hsv], [2], None, [_VALUE_BINS], [0, 256]).ravel()
    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32)
    gx = cv2.Sobel(gray, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(gray, cv2.CV_32F, 0, 1, ksize=3)
    magnitude = np.hypot(gx, gy)
    orientation = np.mod(np.arctan2(gy, gx), np.pi)
    edges = np.histogram(orientation, bins=_ORIENTATION_BINS, range=(0.0, np.pi), weights=magnitude)[0]
    # One extra bin for flat pixels, so a flat wall and a textured one differ.
    flat = float(np.count_nonzero(magnitude < 8.0)) / magnitude.size * float(edges.sum() + 1.0)
    thumb = cv2.resize(gray, _THUMB, interpolation=cv2.INTER_AREA).ravel().astype(np.float64)
    thumb = (thumb - thumb.mean()) / (thumb.std() + 1e-6) / math.sqrt(thumb.size)
    return {
        "colour": _hellinger(hs),
        "value": _hellinger(val),
        "structure": _hellinger(np.append(edges, flat)),
        "layout": thumb,
    }


_WEIGHTS: Final = {"colour": 1.0, "value": 0.5, "structure": 1.0, "layout": 0.5}


def _hellinger(hist: npt.ArrayLike) -> npt.NDArray[np.float64]:
    h = np.asarray(hist, dtype=np.float64)
    return np.sqrt(h / max(float(h.sum()), 1e-12))


def change_scores(
    times: npt.NDArray[np.float64], blocks: dict[str, npt.NDArray[np.float64]], window_s: float
) -> npt.NDArray[np.float64]:
    """Two-window change score at each sample: distance between the mean descriptors of the
    frames in ``[t - window_s, t)`` and in ``[t, t + window_s)``, a weighted sum over blocks.

    Averaging over a window keeps a passing shelf or a turn of the head from scoring like a
    doorway; the score of a clean change rises linearly to its peak at the change.
    """
    n = times.size
    scores = np.zeros(n)
    lo = np.searchsorted(times, times - window_s, side="left")
    hi = np.searchsorted(times, times + window_s, side="left")
    cums = {k: np.vstack([np.zeros((1, v.shape[1])), np.cumsum(v, axis=0)]) for k, v in blocks.items()}
    for i in range(n):
        before, after = i - lo[i], hi[i] - i
        if before < 2 or after < 2:
            continue  # too few frames on one side to compare
        total = 0.0
        for key, cum in cums.items():
            mean_before = (cum[i] - cum[lo[i]]) / before
            mean_after = (cum[hi[i]] - cum[i]) / after
            total += _WEIGHTS[key] * float(np.linalg.norm(mean_after - mean_before))
        scores[i] = total
    return scores


def pick_boundaries(
    times: npt.NDArray[np.float64], scores: npt.NDArray[np.float64], cfg: ProposalConfig
) -> list[Boundary]:
    """Peaks of ``scores`` above a robust threshold, greedily, strongest first, at least
    ``min_segment_s`` apart and from either end of the drive."""
    if times.size == 0:
        return []
    valid = scores[scores > 0]
    if valid.size == 0:
        return []
    threshold = max(cfg.min_score, cfg.threshold_ratio * float(np.median(valid)))
    t0, t1 = float(times[0]), float(times[-1])
    chosen: list[Boundary] = []
    for i in np.argsort(-scores, kind="stable"):
        score, t = float(scores[i]), float(times[i])
        if score < threshold:
            break
        if t - t0 < cfg.min_segment_s or t1 - t < cfg.min_segment_s:
            continue
        if any(abs(t - b.t_s) < cfg.min_segment_s for b in chosen):
            continue
        chosen.append(Boundary(t, score, 1.0 - threshold / score))
    return sorted(chosen, key=lambda b: b.t_s)


def frame_change_scores(
    frames: Iterable[Frame], cfg: ProposalConfig
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """(times, two-window change scores) of frames, in time order."""
    times: list[float] = []
    rows: dict[str, list[npt.NDArray[np.float64]]] = {}
    for frame in frames:
        times.append(frame.timestamp)
        for key, value in frame_descriptor(frame.color).items():
            rows.setdefault(key, []).append(value)
    t = np.asarray(times, dtype=np.float64)
    if t.size < 4:
        return t, np.zeros(t.size)
    order = np.argsort(t, kind="stable")
    blocks = {k: np.asarray(v)[order] for k, v in rows.items()}
    t = t[order]
    return t, change_scores(t, blocks, cfg.window_s)


def propose_from_frames(frames: Iterable[Frame], cfg: ProposalConfig | None = None) -> list[Boundary]:
    """Proposals from frames in time order; times in the result are the frames' own timestamps."""
    cfg = cfg or ProposalConfig()
    t, scores = frame_change_scores(frames, cfg)
    if t.size < 4:
        return []
    return pick_boundaries(t, scores, cfg)


# --------------------------------------------------------------------------- door passages


@dataclass(frozen=True, slots=True)
class DoorPassage:
    """The laser scanner saw the robot pass through a narrow opening: at ``t`` (HAL clock, s, when
    the axle is in it), ``width_m`` wide, its narrowest stretch ``depth_m`` of travel long."""

    t: float
    width_m: float
    depth_m: float


def side_widths(
    scans: Iterable[Scan], sector_deg: tuple[float, float]
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """(times, free width across the robot) per scan: the nearest return to the left plus the
    nearest to the right, each measured square to the heading, over beams ``sector_deg`` off it."""
    lo, hi = (math.radians(a) for a in sector_deg)
    times, widths = [], []
    for scan in scans:
        a = np.asarray(scan.angles)
        r = np.asarray(scan.ranges)
        left, right = (a > lo) & (a < hi), (a < -lo) & (a > -hi)
        if not left.any() or not right.any():
            continue
        times.append(scan.timestamp)
        widths.append(float((r[left] * np.sin(a[left])).min() + (r[right] * -np.sin(a[right])).min()))
    return np.asarray(times, dtype=np.float64), np.asarray(widths, dtype=np.float64)


def find_door_passages(
    scan_t: npt.NDArray[np.float64],
    widths: npt.NDArray[np.float64],
    odom_t: npt.NDArray[np.float64],
    odom_s: npt.NDArray[np.float64],
    cfg: ProposalConfig,
    bin_m: float = 0.05,
) -> list[DoorPassage]:
    """Door passages in a drive: along the travelled distance (``odom_s`` at ``odom_t``), stretches
    where the free width across the robot is at most ``max_door_width_m``, short (at most
    ``max_door_depth_m``: a door is a hole in a wall, a gap between racks is a corridor) and
    wider by ``door_widening_m`` within 1.5 m before and after. Distance, not time: turning in
    place or stopping in a doorway must not make the door longer."""
    if scan_t.size < 3 or odom_t.size < 2 or odom_s[-1] - odom_s[0] < 3 * bin_m:
        return []
    s = np.interp(scan_t, odom_t, odom_s)
    bins = np.floor((s - odom_s[0]) / bin_m).astype(int)
    width = np.full(int(bins.max()) + 1, np.inf)
    np.minimum.at(width, bins, widths)
    seen = np.isfinite(width)
    idx = np.arange(width.size)
    width = np.interp(idx, idx[seen], width[seen])  # bins the robot crossed between two scans
    reach = round(1.5 / bin_m)
    out: list[DoorPassage] = []
    k = 1
    while k < width.size - 1:
        if not (width[k] <= cfg.max_door_width_m and width[k] <= width[k - 1]):
            k += 1
            continue
        a, b, least = k, k, float(width[k])
        while a > 0 and width[a - 1] <= least + 0.1:
            a -= 1
            least = min(least, float(width[a]))
        while b < width.size - 1 and width[b + 1] <= least + 0.1:
            b += 1
            least = min(least, float(width[b]))
        before, after = width[max(0, a - reach) : a], width[b + 1 : b + 1 + reach]
        depth = (b - a + 1) * bin_m
        widens = before.size > 0 and after.size > 0
        widens = widens and min(float(before.max()), float(after.max())) >= least + cfg.door_widening_m
        if depth <= cfg.max_door_depth_m and least <= cfg.max_door_width_m and widens:
            # The narrowest stretch is centred on the scanner; the axle gets there a bit later.
            middle = odom_s[0] + (a + b + 1) / 2 * bin_m + cfg.scanner_ahead_m
            out.append(DoorPassage(float(np.interp(middle, odom_s, odom_t)), least, depth))
        k = b + 1
    return out


def _odometry_distance(reader: RecordingReader) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    samples = sorted((o.timestamp, o.x, o.y) for o in reader.odometry())
    t = np.asarray([p[0] for p in samples], dtype=np.float64)
    if t.size < 2:
        return t, np.zeros(t.size)
    xy = np.asarray([(p[1], p[2]) for p in samples], dtype=np.float64)
    return t, np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])


def place_at_doors(
    found: list[Boundary],
    passages: Sequence[DoorPassage],
    times: npt.NDArray[np.float64],
    scores: npt.NDArray[np.float64],
    odom: tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]],
    cfg: ProposalConfig,
) -> list[Boundary]:
    """Boundaries at the door passages around which the appearance changed, plus the appearance
    boundaries that no such passage explains (a room change without a door keeps its peak).

    The camera looks ahead: the next room fills the view while the robot lines up with the door,
    seconds before it is through, and turns to its next goal just after. So an appearance peak from
    ``camera_lead_m`` before a passage to ``door_after_m`` after it is that passage's, and the
    passage's time is the boundary's."""
    valid = scores[scores > 0]
    if valid.size == 0 or not passages:
        return found
    threshold = max(cfg.min_score, cfg.passage_ratio * float(np.median(valid)))
    odom_t, odom_s = odom

    def window(t: float) -> tuple[float, float]:
        # from camera_lead_m of travel before t to door_after_m after it, as times
        s = float(np.interp(t, odom_t, odom_s))
        ends = np.interp([s - cfg.camera_lead_m, s + cfg.door_after_m], odom_s, odom_t)
        return float(ends[0]), max(float(ends[1]), t + 1.0)

    doors: list[tuple[Boundary, tuple[float, float]]] = []
    for p in passages:
        if doors and p.t - doors[-1][0].t_s < 1.0:
            continue  # the same doorway seen twice (backing up, dithering)
        lo, hi = window(p.t)
        around = scores[(times >= lo) & (times <= hi)]
        evidence = float(around.max()) if around.size else 0.0
        if evidence >= threshold:
            doors.append((Boundary(p.t, evidence, 1.0 - threshold / evidence, "door"), (lo, hi)))
    kept = [b for b in found if not any(lo <= b.t_s <= hi for _, (lo, hi) in doors)]
    return sorted([d for d, _ in doors] + kept, key=lambda b: b.t_s)


def propose_boundaries_scored(
    recording: RecordingReader | str | os.PathLike[str], cfg: ProposalConfig | None = None
) -> list[Boundary]:
    """Proposed room changes of a recording, with scores; times from the recording's start.

    From the frames' appearance; where the recording has laser scans and odometry (and
    ``cfg.door_passages``), each change that happened at a door is placed where the robot
    passed the door (``place_at_doors``), not seconds earlier where the camera saw it.
    """
    cfg = cfg or ProposalConfig()
    reader = recording if isinstance(recording, RecordingReader) else RecordingReader(recording)
    start = reader.start_s
    frames = reader.frames(reduce=cfg.reduce, with_depth=False, min_interval_s=cfg.sample_period_s)
    times, scores = frame_change_scores(frames, cfg)
    found = pick_boundaries(times, scores, cfg) if times.size >= 4 else []
    info = reader.info()
    if cfg.door_passages and info.count(TOPIC_SCAN) and info.count(TOPIC_ODOM) and times.size >= 4:
        odom = _odometry_distance(reader)
        scan_t, widths = side_widths(reader.scans(), cfg.side_sector_deg)
        passages = find_door_passages(scan_t, widths, *odom, cfg)
        found = place_at_doors(found, passages, times, scores, odom, cfg)
    return [Boundary(b.t_s - start, b.score, b.confidence, b.evidence) for b in found]


def propose_boundaries(
    recording: RecordingReader | str | os.PathLike[str], cfg: ProposalConfig | None = None
) -> list[float]:
    """Proposed room-change times (s from the recording's start), from frame appearance alone.

    Deterministic: no randomness anywhere, same recording -> same proposals.
    """
    return [b.t_s for b in propose_boundaries_scored(recording, cfg)]


__all__ = [
    "Boundary",
    "DoorPassage",
    "LabelError",
    "LabelSpan",
    "ProposalConfig",
    "RecordingError",
    "find_door_passages",
    "format_span",
    "format_time",
    "parse_span",
    "parse_time",
    "place_at_doors",
    "propose_boundaries",
    "propose_boundaries_scored",
    "propose_from_frames",
    "read_spans",
    "side_widths",
    "spans_from_boundaries",
    "spans_from_labels",
    "validate_spans",
    "write_labels",
]
