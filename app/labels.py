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
    TOPIC_ROOM_LABEL,
    ChunkedMcapWriter,
    RawMessage,
    RecordingError,
    RecordingReader,
    RoomLabel,
    label_payload,
    to_ns,
)
from hal.types import Frame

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
    """

    window_s: float = 2.0
    min_segment_s: float = 4.0
    sample_period_s: float = 0.1
    threshold_ratio: float = 2.0
    min_score: float = 0.5
    reduce: int = 4

    def __post_init__(self) -> None:
        if self.window_s <= 0 or self.min_segment_s <= 0 or self.sample_period_s < 0:
            raise LabelError("window_s and min_segment_s must be > 0, sample_period_s >= 0")


@dataclass(frozen=True, slots=True)
class Boundary:
    """A proposed room change at ``t_s`` (from the recording's start).

    ``score`` is the appearance distance between the windows before and after; ``confidence``
    is ``1 - threshold / score`` in [0, 1): 0 just at the detection threshold, near 1 far above.
    """

    t_s: float
    score: float
    confidence: float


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


def propose_from_frames(frames: Iterable[Frame], cfg: ProposalConfig | None = None) -> list[Boundary]:
    """Proposals from frames in time order; times in the result are the frames' own timestamps."""
    cfg = cfg or ProposalConfig()
    times: list[float] = []
    rows: dict[str, list[npt.NDArray[np.float64]]] = {}
    for frame in frames:
        times.append(frame.timestamp)
        for key, value in frame_descriptor(frame.color).items():
            rows.setdefault(key, []).append(value)
    if len(times) < 4:
        return []
    t = np.asarray(times, dtype=np.float64)
    order = np.argsort(t, kind="stable")
    blocks = {k: np.asarray(v)[order] for k, v in rows.items()}
    t = t[order]
    return pick_boundaries(t, change_scores(t, blocks, cfg.window_s), cfg)


def propose_boundaries_scored(
    recording: RecordingReader | str | os.PathLike[str], cfg: ProposalConfig | None = None
) -> list[Boundary]:
    """Proposed room changes of a recording, with scores; times from the recording's start."""
    cfg = cfg or ProposalConfig()
    reader = recording if isinstance(recording, RecordingReader) else RecordingReader(recording)
    start = reader.start_s
    frames = reader.frames(reduce=cfg.reduce, with_depth=False, min_interval_s=cfg.sample_period_s)
    found = propose_from_frames(frames, cfg)
    return [Boundary(b.t_s - start, b.score, b.confidence) for b in found]


def propose_boundaries(
    recording: RecordingReader | str | os.PathLike[str], cfg: ProposalConfig | None = None
) -> list[float]:
    """Proposed room-change times (s from the recording's start), from frame appearance alone.

    Deterministic: no randomness anywhere, same recording -> same proposals.
    """
    return [b.t_s for b in propose_boundaries_scored(recording, cfg)]


__all__ = [
    "Boundary",
    "LabelError",
    "LabelSpan",
    "ProposalConfig",
    "RecordingError",
    "format_span",
    "format_time",
    "parse_span",
    "parse_time",
    "propose_boundaries",
    "propose_boundaries_scored",
    "propose_from_frames",
    "read_spans",
    "spans_from_boundaries",
    "spans_from_labels",
    "validate_spans",
    "write_labels",
]
