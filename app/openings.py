"""Doorway candidates from the laser scan: where the exits of the current room may be.

A transit set is the robot's view while approaching a doorway from within ~2 m of it; from
across a room, or from the side, it matches too weakly to be identified. The exits of a room,
though, are easy for the scanner: a gap in the wall with the room behind it seen through. The
seek behaviour drives to each candidate's approach point, faces it, and lets matching decide
whether it is the planned transit (vision decides, the laser only proposes). Candidates live in
the odometry frame and are forgotten when the robot leaves the room: no map is kept.

An opening is a run of beams that see at least ``see_through_m`` beyond both of its jambs (the
nearest points on either side), with the jambs ``min_width_m`` .. ``max_width_m`` apart. Two rules
keep furniture out: a jamb is no free-standing post (a pillar seen through a doorway), and the
gap lies in a wall (the wall beside one jamb, fitted as a line, passes the other jamb).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
import numpy.typing as npt

from app.odometry import OdomPose
from hal.types import Scan

__all__ = ["Opening", "OpeningConfig", "OpeningMemory", "find_openings", "in_passage", "through"]


@dataclass(frozen=True, slots=True)
class OpeningConfig:
    min_width_m: float = 0.7  # narrower gaps are not doorways the robot fits through
    max_width_m: float = 2.6  # wider ones are open floor between obstacles, not doors
    see_through_m: float = 0.8  # the beams in the gap reach at least this far past both jambs
    max_range_m: float = 12.0  # jambs farther than this are too uncertain to drive to
    merge_m: float = 0.6  # candidates whose centres are this close are the same opening
    approach_m: float = 1.5  # the approach point: this far in front of the opening, room side
    min_sightings: int = 2  # seen in this many scans before it is a candidate
    wall_check_m: float = 0.6  # the wall beside each jamb is looked at this far from it ...
    jamb_face_m: float = 0.2  # ... leaving out this much next to the jamb (its end face)
    wall_offset_m: float = 0.3  # ... and the other jamb's side this close to its line (median)
    wall_straight_m: float = 0.06  # ... a wall only if its points lie this close to that line (max)


@dataclass(frozen=True, slots=True)
class Opening:
    """A doorway candidate in the odometry frame; ``normal`` points out of the room, through it."""

    x: float
    y: float
    nx: float
    ny: float
    width: float
    sightings: int = 1
    rejected: bool = False
    excluded: bool = False  # passed once without leaving the room: no exit, not even by bearing
    looked_before: int = 0  # crossed off in this many earlier legs seeking the same exit
    id: int = 0
    range_m: float = 1.0  # distance from the scanner when seen (a nearer sighting weighs more)
    weight: float = 0.0  # sum of the sightings' weights

    def approach_point(self, distance: float) -> tuple[float, float]:
        return self.x - distance * self.nx, self.y - distance * self.ny

    @property
    def facing_yaw(self) -> float:
        """The heading that looks straight through the opening."""
        return math.atan2(self.ny, self.nx)


def find_openings(
    scan: Scan, pose: OdomPose, scanner_x_m: float, cfg: OpeningConfig | None = None
) -> list[Opening]:
    """Openings in one scan, in the odometry frame (``pose`` is the axle's at the scan)."""
    cfg = cfg or OpeningConfig()
    r = np.asarray(scan.ranges, dtype=np.float64)
    a = np.asarray(scan.angles, dtype=np.float64)
    far = ~np.isfinite(r) | (r <= 0.05)  # no return: nothing within the scanner's range
    r = np.where(far, 30.0, r)
    xs = scanner_x_m + r * np.cos(a)
    ys = r * np.sin(a)
    out: list[tuple[float, float, Opening]] = []  # jamb bearings, opening (scanner frame)
    n = r.shape[0]
    i = 0
    while i < n - 2:
        # a rising edge: beam i is a jamb, beam i+1 sees far beyond it
        # (not the far side of a post or pillar seen through another gap: see _free_standing)
        if (r[i] <= cfg.max_range_m and r[i + 1] - r[i] >= cfg.see_through_m
                and not _free_standing(r, xs, ys, i, -1, cfg)):
            found = _far_jamb(r, xs, ys, i, cfg)
            if found is not None:
                j, opening = found
                out.append((a[i], a[j], opening))
                i = j
                continue
        i += 1
    return [_to_odom(o, pose) for _, _, o in _not_behind(out, scanner_x_m)]


Sighting = tuple[float, float, Opening]  # the jambs' bearings and the opening, scanner frame


def _not_behind(found: list[Sighting], scanner_x_m: float) -> list[Sighting]:
    """Drop openings seen through a nearer one: they belong to the next room."""

    def dist(o: Opening) -> float:
        return math.hypot(o.x - scanner_x_m, o.y)

    keep = []
    for lo, hi, o in found:
        bearing = math.atan2(o.y, o.x - scanner_x_m)
        behind = any(
            min(lo2, hi2) <= bearing <= max(lo2, hi2) and dist(o2) < dist(o)
            for lo2, hi2, o2 in found
            if o2 is not o
        )
        if not behind:
            keep.append((lo, hi, o))
    return keep


def _far_jamb(
    r: npt.NDArray[np.float64],
    xs: npt.NDArray[np.float64],
    ys: npt.NDArray[np.float64],
    i: int,
    cfg: OpeningConfig,
) -> tuple[int, Opening] | None:
    """The first falling edge j after jamb i that closes a doorway-sized gap seen through."""
    p = np.array([xs[i], ys[i]])
    for j in range(i + 2, r.shape[0]):
        if r[j - 1] - r[j] < 0.5 * cfg.see_through_m or r[j] > r[i] + cfg.max_width_m:
            continue  # not a falling edge back onto this wall: still looking through the gap
        if _free_standing(r, xs, ys, j, +1, cfg):
            # a post or a pillar in the next room, seen through the gap with the floor behind it
            # visible on its far side: not a jamb (the demo's storage->packing doorway paired its
            # near jamb with packing's pillar and the real doorway was never proposed)
            continue
        q = np.array([xs[j], ys[j]])
        width = float(np.hypot(*(q - p)))
        if width > cfg.max_width_m:
            return None
        if width < cfg.min_width_m:
            continue  # something seen through the gap, not its far jamb
        t = (q - p) / width
        nrm = np.array([t[1], -t[0]])
        c = 0.5 * (p + q)
        if float(np.dot(nrm, c)) < 0:  # point away from the robot: out of the room
            nrm = -nrm
        # every beam between the jambs passes the jamb line; most of them by see_through_m
        depth = (xs[i + 1 : j] - p[0]) * nrm[0] + (ys[i + 1 : j] - p[1]) * nrm[1]
        if depth.min() < -0.1 or float(np.median(depth)) < cfg.see_through_m:
            return None
        near, far = _beside(xs, ys, i, -1, cfg), _beside(xs, ys, j, +1, cfg)
        # (the other side is judged with its jamb point: furniture or a person may hide its wall)
        if not (_in_line(near, np.vstack([q, far]), cfg) or _in_line(far, np.vstack([p, near]), cfg)):
            continue  # a gap between furniture (its sides not in one line): not a doorway
        return j, Opening(float(c[0]), float(c[1]), float(nrm[0]), float(nrm[1]), width,
                          range_m=float(np.hypot(*c)))
    return None


def _beside(
    xs: npt.NDArray[np.float64], ys: npt.NDArray[np.float64], j: int, step: int, cfg: OpeningConfig
) -> npt.NDArray[np.float64]:
    """The scan points beside jamb j, followed away from the gap for ``wall_check_m`` (leaving
    out the first ``jamb_face_m``: a jamb's end face runs across the wall)."""
    pts = []
    k = j
    while 0 <= k < xs.shape[0]:
        d = math.hypot(xs[k] - xs[j], ys[k] - ys[j])
        if d > cfg.wall_check_m:
            break
        if d >= cfg.jamb_face_m:
            pts.append((xs[k], ys[k]))
        k += step
    return np.asarray(pts, dtype=np.float64).reshape(-1, 2)


def _in_line(wall: npt.NDArray[np.float64], other: npt.NDArray[np.float64], cfg: OpeningConfig) -> bool:
    """A doorway is a gap in a wall: the line fitted to the wall beside one jamb passes the
    surface beside the other within ``wall_offset_m`` (median; a jamb's end face is a wall
    thickness deep, a box standing in the doorway a box's depth). Two pieces of furniture seen
    across a room rarely line up (a table's corner and a rack's proposed a packing "exit" the robot
    passed)."""
    if wall.shape[0] < 3:
        return False
    c = wall.mean(axis=0)
    _, _, vt = np.linalg.svd(wall - c)
    normal = vt[-1]  # of the best-fit line through the wall's points
    if float(np.abs((wall - c) @ normal).max()) > cfg.wall_straight_m:
        # a box's corner, not a wall: the line fitted across its two faces runs diagonally and
        # can pass anything (warehouse-8 obstacles episode 12: a box's corner and the aisle's far
        # wall, 2 m apart, proposed an "exit" whose approach point lay against that wall, and the
        # robot stood there 20 s in each of two legs)
        return False
    return float(np.median(np.abs((other - c) @ normal))) <= cfg.wall_offset_m


def _free_standing(
    r: npt.NDArray[np.float64],
    xs: npt.NDArray[np.float64],
    ys: npt.NDArray[np.float64],
    j: int,
    step: int,
    cfg: OpeningConfig,
) -> bool:
    """The surface at beam j, followed away from the gap (``step`` +1 or -1 beams), ends in a jump
    to far (something seen past it) within ``min_width_m``: an object standing free in the room
    behind, where a jamb's wall would go on."""
    k = j + step
    while 0 <= k < r.shape[0]:
        if r[k] - r[k - step] >= cfg.see_through_m:
            return True
        if math.hypot(xs[k] - xs[j], ys[k] - ys[j]) >= cfg.min_width_m:
            return False
        k += step
    return False


def _to_odom(o: Opening, pose: OdomPose) -> Opening:
    cx, cy = pose.to_odom(o.x, o.y)
    ch, sh = math.cos(pose.yaw), math.sin(pose.yaw)
    return replace(o, x=cx, y=cy, nx=ch * o.nx - sh * o.ny, ny=sh * o.nx + ch * o.ny)


@dataclass
class OpeningMemory:
    """The openings of the current room, merged over scans; cleared when the room changes."""

    cfg: OpeningConfig = field(default_factory=OpeningConfig)
    openings: list[Opening] = field(default_factory=list)
    _next_id: int = 1

    def clear(self) -> None:
        self.openings.clear()

    def add(self, found: list[Opening], pose: OdomPose | None = None) -> None:
        """Merge one scan's openings (seen from ``pose``): an opening seen through a known nearer
        one belongs to the next room and is dropped, now or when the nearer one turns up."""
        if pose is not None:
            known = [k for k in self.openings if k.sightings >= self.cfg.min_sightings and not k.excluded]
            known += found
            found = [o for o in found if not any(through(pose, o, k) for k in known if k is not o)]
            # (a crossed-off opening stays, seen through something or not: dropped, its next
            # sighting would be a new, unvisited opening; in warehouse-8's aisle the robot visited
            # the same doorway twice in one leg, as openings 11 and 14)
            self.openings = [
                m for m in self.openings
                if m.excluded or m.rejected or not any(through(pose, m, k) for k in found if k is not m)
            ]
        for o in found:
            k = self._nearest(o.x, o.y)
            wo = 1.0 / max(o.range_m, 0.5) ** 2  # range error grows with range: near sightings count most
            if k is None:
                self.openings.append(replace(o, id=self._next_id, weight=wo))
                self._next_id += 1
                continue
            m = self.openings[k]
            w = m.weight
            t = w + wo
            nx, ny = (m.nx * w + o.nx * wo) / t, (m.ny * w + o.ny * wo) / t
            norm = math.hypot(nx, ny) or 1.0
            self.openings[k] = replace(
                m,
                x=(m.x * w + o.x * wo) / t,
                y=(m.y * w + o.y * wo) / t,
                nx=nx / norm,
                ny=ny / norm,
                width=(m.width * w + o.width * wo) / t,
                sightings=min(m.sightings + 1, 1000),
                weight=t,
                range_m=min(m.range_m, o.range_m),
            )

    def carry_over(self) -> None:
        """The same exit sought again from the same room (its leg timed out, or the search ran
        dry): the openings stay, and those crossed off become candidates again, after the ones not
        yet looked at (warehouse-8 obstacles episode 8 searched the 24 m aisle from its east end,
        visited the near doorways, timed out; the retry, from a cleared memory, visited them again,
        and it reached the office doorway at the far end as the second leg timed out)."""
        self.openings = [
            replace(o, rejected=False, looked_before=o.looked_before + 1)
            if o.rejected and not o.excluded else o
            for o in self.openings
        ]

    def reject(self, opening_id: int) -> None:
        self.openings = [replace(o, rejected=True) if o.id == opening_id else o for o in self.openings]

    def exclude_near(self, x: float, y: float, radius: float) -> None:
        """An opening once passed without leaving the room: never a candidate, never committed to,
        and no filter for what is seen through it (the real doorway may lie behind it)."""
        self.openings = [
            replace(o, rejected=True, excluded=True) if math.hypot(o.x - x, o.y - y) <= radius else o
            for o in self.openings
        ]

    def reject_near(self, x: float, y: float, radius: float) -> None:
        """The doorway the robot just came through is not an exit to look for."""
        self.openings = [
            replace(o, rejected=True) if math.hypot(o.x - x, o.y - y) <= radius else o for o in self.openings
        ]

    def candidates(self, pose: OdomPose) -> list[Opening]:
        """Unrejected openings seen often enough: those not looked at in an earlier leg first, then
        the nearest approach point first."""
        ok = [o for o in self.openings if not o.rejected and o.sightings >= self.cfg.min_sightings]

        def dist(o: Opening) -> float:
            ax, ay = o.approach_point(self.cfg.approach_m)
            return math.hypot(ax - pose.x, ay - pose.y)

        return sorted(ok, key=lambda o: (o.looked_before, dist(o)))

    def get(self, opening_id: int) -> Opening | None:
        return next((o for o in self.openings if o.id == opening_id), None)

    def _nearest(self, x: float, y: float) -> int | None:
        best, best_d = None, self.cfg.merge_m
        for k, o in enumerate(self.openings):
            d = math.hypot(o.x - x, o.y - y)
            if d <= best_d:
                best, best_d = k, d
        return best


def through(pose: OdomPose, o: Opening, k: Opening) -> bool:
    """True when the line of sight from ``pose`` to ``o``'s centre passes through opening ``k``
    (nearer than ``o``): ``o`` was seen through ``k``."""
    dx, dy = o.x - pose.x, o.y - pose.y
    # k's span: centre +- width/2 along its tangent (-ny, nx)
    tx, ty = -k.ny, k.nx
    den = dx * ty - dy * tx
    if abs(den) < 1e-9:
        return False
    # pose + s * d = k + u * t  ->  solve for s (along the sight line) and u (along k)
    rx, ry = k.x - pose.x, k.y - pose.y
    s = (rx * ty - ry * tx) / den
    u = (rx * dy - ry * dx) / den
    return 0.05 < s < 0.95 and abs(u) <= 0.5 * k.width


PASSAGE_BAND_M = 0.4  # echoes this far ahead of or behind the axle count as beside the robot


def in_passage(points: npt.NDArray[np.float64], max_width_m: float, band_m: float = PASSAGE_BAND_M) -> bool:
    """The robot stands in a passage no wider than ``max_width_m`` (a doorway, or a gap between
    boxes): echoes on both sides within ``band_m`` of the axle, the nearest left and the nearest
    right no farther apart than that. ``points`` are scan echoes in the axle frame (x ahead, y
    left). The navigator takes it for a doorway passed (a room can change only through one)."""
    span = free_span(points, band_m)
    return span is not None and span[1] - span[0] <= max_width_m


def free_span(points: npt.NDArray[np.float64], band_m: float) -> tuple[float, float] | None:
    """(right, left): the nearest echoes right (y < 0) and left (y > 0) of the origin within
    ``band_m`` of it along x, as y; None where either side shows none."""
    beside = points[np.abs(points[:, 0]) <= band_m]
    left = beside[beside[:, 1] > 0.0, 1]
    right = beside[beside[:, 1] < 0.0, 1]
    if left.size == 0 or right.size == 0:
        return None
    return float(right.max()), float(left.min())


def across_centre(
    points: npt.NDArray[np.float64], x: float, y: float, heading: float, band_m: float, max_width_m: float
) -> tuple[float, float]:
    """(x, y) moved across ``heading`` to the middle of the free span there (``free_span`` in the
    frame of (x, y) facing ``heading``; points and (x, y) in one frame). Unchanged where either
    side shows no echo or the span is wider than ``max_width_m``."""
    span = span_across(points, x, y, heading, band_m)
    if span is None or span[1] - span[0] > max_width_m:
        return x, y
    mid = 0.5 * (span[0] + span[1])
    return x - math.sin(heading) * mid, y + math.cos(heading) * mid


def span_across(
    points: npt.NDArray[np.float64], x: float, y: float, heading: float, band_m: float
) -> tuple[float, float] | None:
    """``free_span`` at (x, y) facing ``heading`` (points and (x, y) in one frame)."""
    c, s = math.cos(heading), math.sin(heading)
    rx, ry = points[:, 0] - x, points[:, 1] - y
    return free_span(np.column_stack((c * rx + s * ry, -s * rx + c * ry)), band_m)
