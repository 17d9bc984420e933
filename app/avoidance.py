"""Obstacle avoidance from the laser scan: an open direction, then a dynamic window over (v, w).

``avoid(scan, desired, current, cfg, footprint)`` is a pure function of its inputs.

1. Direction (a vector-field-histogram idea on corridors): the visual twist points the robot at
   ``theta_d = w_d * heading_lookahead_s``. For headings every ``heading_step_deg`` in
   +-``max_heading_deg`` the free length of a corridor as wide as the robot plus ``clearance_m``
   on each side is measured from the scan. If theta_d's corridor is free for ``open_m`` beyond
   the bumper the visual twist is the reference; else the open heading nearest theta_d is
   (ties: the way the robot is already turning, then left), or the most open one when none is.
2. Dynamic window: the twists reachable within one control step (``step_s``) from ``current``
   are rolled out over ``horizon_s``; a twist is admissible when the footprint grown by
   ``clearance_m`` stays off every scan point for as long as braking from it takes (a turn in
   place: the whole rollout), and, where any forward twist does, when the field guard lets it
   through at full or half speed. The cheapest admissible twist wins:

       heading_weight * |w - w_ref| / max_turn  +  speed_weight * short / max_speed
       + clearance_weight * max(0, 1 - clearance / clearance_good_m)

   where ``short`` is |v - v_reach|, v_reach being v_ref clipped into the window (standing: all
   of v_ref; from standing the window reaches only 0.05 m/s, and against v_ref itself a creep
   saved too little over standing), and ``clearance`` is the least, over the curve's first
   ``open_m``, of the gap to the nearest scan point plus ``clearance_credit_per_m`` for each metre
   from here it lies on the curve: the robot steers again every step, so a point far down the
   curve matters less than one beside it. Without the credit a point 1.5 m ahead rated every way
   forward dearer than standing still, and the robot stood in front of an open doorway
   (warehouse-4 base episode 19: 20 s at a time).

So with nothing near, the visual twist is returned unchanged; a box ahead is passed on the side
that costs least heading, and the visual heading takes over again once its corridor is open.
No reversing: the scanner cannot see behind the robot. Nothing admissible -> zero twist with
``blocked`` set (the search behaviour or the navigator decides what next).

Geometry: points are taken into the axle frame (x ahead, y left; the scanner sits
``footprint.scanner_x_m`` ahead of the axle); the footprint is the rectangle
``[-rear, front] x [-half_width, half_width]`` around the axle.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import numpy.typing as npt

from app.config import AvoidanceConfig, FootprintConfig
from hal.types import FloatArray, Scan, Twist

__all__ = [
    "AvoidanceResult",
    "avoid",
    "corridor_free",
    "field_guard",
    "rect_distance",
    "rollout_poses",
    "scan_points",
]

NO_ECHO_M = 0.01  # ranges at or below this are no echo (S300: 0 = no measurement)
MAX_ECHO_M = 81.0  # the S300's "no echo" code is 8191 cm
_THIN_BEAMS = 2  # avoidance looks at the nearest echo per 1 deg: half the work, same obstacles
_PATH_SAMPLES = 11  # poses along each candidate's curve for its clearance rating
_FIELD_REACH_M = 2.0  # echoes farther than this cannot reach the field within one guard horizon
_TURNING_RAD_S = 0.05  # |w| above this counts as turning one way (for the side hysteresis)


@dataclass(frozen=True, slots=True)
class AvoidanceResult:
    twist: Twist
    clearance_m: float  # nearest scan point to the footprint along the chosen rollout (inf if none)
    blocked: bool  # nothing admissible: the twist is zero
    deviated: bool  # the twist differs from the desired one
    admissible: int  # candidates that passed
    heading_rad: float  # the direction steered for (theta_d when its corridor is open)


def thinned_beams(scan: Scan, thin: int = 1) -> tuple[FloatArray, FloatArray]:
    """(angles, ranges) of the scan's beams, no echo as inf; ``thin`` > 1 keeps only the nearest
    of each ``thin`` neighbouring beams (at its own angle)."""
    r = np.where(np.isfinite(scan.ranges) & (scan.ranges > NO_ECHO_M), scan.ranges, np.inf)
    a = scan.angles
    if thin > 1:
        n = (r.shape[0] // thin) * thin
        groups = r[:n].reshape(-1, thin)
        pick = np.arange(0, n, thin) + groups.argmin(axis=1)
        pick = np.concatenate((pick, np.arange(n, r.shape[0])))
        r, a = r[pick], a[pick]
    return a, r


def scan_points(
    scan: Scan, footprint: FootprintConfig, range_m: float = math.inf, thin: int = 1
) -> FloatArray:
    """(n, 2) echo points in the axle frame, within ``range_m`` of the scanner.

    ``thin`` > 1 keeps only the nearest echo of each ``thin`` neighbouring beams: the obstacle
    nearest in each sector survives, so thinning never opens a gap a 0.5 m robot could use.
    """
    a, r = thinned_beams(scan, thin)
    ok = r < min(range_m, MAX_ECHO_M)
    a, rr = a[ok], r[ok]
    return np.column_stack((footprint.scanner_x_m + rr * np.cos(a), rr * np.sin(a)))


def rect_distance(x: FloatArray, y: FloatArray, footprint: FootprintConfig) -> FloatArray:
    """Distance from points (axle frame) to the footprint rectangle; 0 inside."""
    cx = 0.5 * (footprint.front_m - footprint.rear_m)
    hx = 0.5 * (footprint.front_m + footprint.rear_m)
    dx = np.maximum(np.abs(x - cx) - hx, 0.0)
    dy = np.maximum(np.abs(y) - footprint.half_width_m, 0.0)
    out: FloatArray = np.hypot(dx, dy)
    return out


def rollout_poses(
    v: FloatArray, w: FloatArray, times: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """(x, y, yaw) of constant-twist arcs from the origin, arrays (candidates, steps); ``times`` is
    (steps,) shared by every candidate or (candidates, steps)."""
    vv, ww = v[:, None], w[:, None]
    t = times if times.ndim == 2 else times[None, :]
    yaw = ww * t
    straight = np.abs(ww) < 1e-9
    safe_w = np.where(straight, 1.0, ww)
    x = np.where(straight, vv * t, vv / safe_w * np.sin(yaw))
    y = np.where(straight, 0.0, vv / safe_w * (1.0 - np.cos(yaw)))
    return x, y, yaw


def corridor_free(points: FloatArray, headings: FloatArray, half_width: float, front: float) -> FloatArray:
    """Free length beyond the bumper of a straight corridor from the axle along each heading."""
    if points.shape[0] == 0:
        return np.full(headings.shape[0], np.inf)
    c, s = np.cos(headings)[:, None], np.sin(headings)[:, None]
    along = c * points[:, 0] + s * points[:, 1]
    across = -s * points[:, 0] + c * points[:, 1]
    inside = (along > 0) & (np.abs(across) <= half_width)
    out: FloatArray = np.where(inside, along, np.inf).min(axis=1) - front
    return np.maximum(out, 0.0)


def _theta_d(desired: Twist, cfg: AvoidanceConfig) -> float:
    limit = math.radians(cfg.max_heading_deg)
    return float(np.clip(desired.angular * cfg.heading_lookahead_s, -limit, limit))


def _direction(
    points: FloatArray, theta_d: float, current: Twist, cfg: AvoidanceConfig, fp: FootprintConfig
) -> float:
    """The heading (rad, left positive) to steer for: theta_d if open, else the nearest open one."""
    half = fp.half_width_m + cfg.clearance_m
    if corridor_free(points, np.array([theta_d]), half, fp.front_m)[0] >= cfg.open_m:
        return theta_d
    step = math.radians(cfg.heading_step_deg)
    n = int(math.radians(cfg.max_heading_deg) // step)
    headings = step * np.arange(-n, n + 1, dtype=np.float64)
    free = corridor_free(points, headings, half, fp.front_m)
    open_ = free >= cfg.open_m
    if not open_.any():
        return float(headings[int(np.argmax(free))])
    # Nearest to theta_d, but keep to the side the robot already turns to (no left-right dithering
    # around a box dead ahead); on an exact tie, left.
    key = np.abs(headings - theta_d) - 1e-9 * headings
    if abs(current.angular) > _TURNING_RAD_S:
        key = key + math.radians(cfg.side_hysteresis_deg) * (np.sign(headings) == -np.sign(current.angular))
    key = np.where(open_, key, np.inf)
    return float(headings[int(np.argmin(key))])


def _window(lo: float, hi: float, n: int, extra: tuple[float, ...]) -> FloatArray:
    base = np.linspace(lo, hi, max(n, 2)) if hi > lo else np.array([lo])
    picks = [e for e in extra if lo - 1e-12 <= e <= hi + 1e-12]
    return np.unique(np.concatenate((base, np.asarray(picks, dtype=np.float64))))


def _candidates(
    ref: Twist, current: Twist, max_v: float, cfg: AvoidanceConfig
) -> tuple[FloatArray, FloatArray]:
    """The dynamic window around ``current``, sampled, with ref (clipped into it) and 0 included."""
    dv = cfg.max_accel_m_s2 * cfg.step_s
    dw = cfg.max_angular_accel_rad_s2 * cfg.step_s
    max_w = cfg.max_turn_rad_s
    v_lo = max(0.0, min(current.linear, max_v) - dv)
    v_hi = min(max_v, max(current.linear, 0.0) + dv)
    w_lo = max(-max_w, min(current.angular, max_w) - dw)
    w_hi = min(max_w, max(current.angular, -max_w) + dw)
    vs = _window(v_lo, v_hi, cfg.v_samples, (0.0, min(max(ref.linear, v_lo), v_hi)))
    ws = _window(w_lo, w_hi, cfg.w_samples, (0.0, float(np.clip(ref.angular, w_lo, w_hi))))
    v, w = np.meshgrid(vs, ws, indexing="ij")
    return v.ravel(), w.ravel()


def avoid(
    scan: Scan,
    desired: Twist,
    current: Twist,
    cfg: AvoidanceConfig,
    footprint: FootprintConfig,
) -> AvoidanceResult:
    """The admissible twist closest to ``desired``; see the module docstring."""
    max_v = max(desired.linear, 0.0)
    max_w = cfg.max_turn_rad_s
    corner = math.hypot(max(footprint.front_m, footprint.rear_m), footprint.half_width_m)
    reach = max(max_v * cfg.horizon_s, cfg.open_m + footprint.front_m) + corner
    points = scan_points(scan, footprint, min(cfg.range_m, reach), thin=_THIN_BEAMS)
    theta_d = _theta_d(desired, cfg)
    heading = _direction(points, theta_d, current, cfg, footprint)
    if heading == theta_d:
        ref = desired  # the visual heading is open: the visual twist is the reference
    else:
        ref = Twist(
            max_v * max(0.0, math.cos(heading)),
            float(np.clip(heading / cfg.heading_lookahead_s, -max_w, max_w)),
        )
    v, w = _candidates(ref, current, max_v, cfg)

    ok, now_clear = _admissible(points, v, w, cfg, footprint)
    # Only twists the field guard lets through, at full or half speed, where there are any: a twist
    # it cuts to nothing left the robot standing while an admissible one turned away (warehouse-4
    # base episode 19); where none of them drives on, the guard decides as before. One the guard
    # would halve stays (dropping those too kept the robot standing where it had moved, 2026-12-21).
    fresh = _fresh_points(scan, footprint)
    in_field = ok & (
        _field_clear(fresh, v, w, cfg, footprint) | _field_clear(fresh, 0.5 * v, 0.5 * w, cfg, footprint)
    )
    if (in_field & (v > 1e-9)).any():
        ok = in_field
    if not ok.any():
        return AvoidanceResult(Twist(0.0, 0.0), now_clear, True, True, 0, heading)
    clear, credited = _path_clearance(points, v, w, cfg, footprint)
    # Speed short of the reference as far as the window reaches: from standing the window ends at
    # 0.05 m/s, and measured against the reference itself a creep saved too little over standing
    # for any curve that passes near something (the robot stood before an open doorway).
    v_reach = float(np.clip(ref.linear, v.min(), v.max()))
    short = np.where(v > 1e-9, np.abs(v - v_reach), max(ref.linear, 0.0))  # standing gives up all of it
    cost = (
        cfg.heading_weight * np.abs(w - ref.angular) / max(max_w, 1e-6)
        + cfg.speed_weight * short / max(max_v, 1e-6)
        + cfg.clearance_weight * np.maximum(0.0, 1.0 - credited / cfg.clearance_good_m)
    )
    best = int(np.argmin(np.where(ok, cost, np.inf)))
    twist = Twist(float(v[best]), float(w[best]))
    deviated = not (
        math.isclose(twist.linear, desired.linear, abs_tol=1e-9)
        and math.isclose(twist.angular, desired.angular, abs_tol=1e-9)
    )
    return AvoidanceResult(twist, float(clear[best]), False, deviated, int(ok.sum()), heading)


def _admissible(
    points: FloatArray, v: FloatArray, w: FloatArray, cfg: AvoidanceConfig, fp: FootprintConfig
) -> tuple[npt.NDArray[np.bool_], float]:
    """Which candidates keep clear for as long as braking takes; and the clearance where the robot is."""
    steps = max(1, round(cfg.horizon_s / cfg.step_s))
    # Braking from v takes v / a, plus one step of reaction; a turn in place must clear the whole rollout.
    brake_steps = np.ceil((v / cfg.max_accel_m_s2 + cfg.step_s) / cfg.step_s - 1e-9).astype(int)
    need = np.minimum(np.where(v > 1e-9, brake_steps, np.where(np.abs(w) > 1e-9, steps, 0)), steps)
    times = cfg.step_s * np.arange(0, int(need.max()) + 1, dtype=np.float64)  # t = 0: where the robot is
    clearance = _clearance(points, v, w, times, fp)
    # Contact: closer than clearance_m, or, where the robot already is that close, any closer than
    # now (so it can still back off: turn away, or drive out along an arc that opens the gap).
    limit = np.minimum(cfg.clearance_m, clearance[:, 0] - 1e-4)[:, None]
    hit = clearance[:, 1:] <= limit
    first_hit = np.where(hit.any(axis=1), hit.argmax(axis=1) + 1, steps + 1)
    return first_hit > need, float(clearance[0, 0])


def _path_clearance(
    points: FloatArray, v: FloatArray, w: FloatArray, cfg: AvoidanceConfig, fp: FootprintConfig
) -> tuple[FloatArray, FloatArray]:
    """Nearest point along each candidate's curve over one path length (open_m), whatever its speed
    (a slow twist is not rated clearer than a fast one on the same curve; turns in place over the
    horizon): the raw gap, and the gap credited with clearance_credit_per_m per metre down the curve."""
    u = np.linspace(0.0, 1.0, _PATH_SAMPLES)
    times = np.where(v > 1e-9, cfg.open_m / np.maximum(v, 1e-9), cfg.horizon_s)[:, None] * u[None, :]
    gap = _clearance(points, v, w, times, fp)
    # Credit by the distance from here, not the arc length: a tight spiral stays where it is.
    x, y, _ = rollout_poses(v, w, times)
    credited = gap + cfg.clearance_credit_per_m * np.hypot(x, y)
    return gap.min(axis=1), credited.min(axis=1)


def _clearance(
    points: FloatArray, v: FloatArray, w: FloatArray, times: FloatArray, footprint: FootprintConfig
) -> FloatArray:
    """Distance from the nearest point to the footprint at each rollout pose: (candidates, steps)."""
    steps = times.shape[-1]
    if points.shape[0] == 0:
        return np.full((v.shape[0], steps), np.inf)
    x, y, yaw = rollout_poses(v, w, times)
    c, s = np.cos(yaw)[..., None], np.sin(yaw)[..., None]
    px = points[:, 0][None, None, :] - x[..., None]
    py = points[:, 1][None, None, :] - y[..., None]
    # The points in each rollout pose's frame: rotate by -yaw.
    lx = c * px + s * py
    ly = -s * px + c * py
    # Squared distance to the rectangle, square root after the min: the min is what is needed.
    cx = 0.5 * (footprint.front_m - footprint.rear_m)
    hx = 0.5 * (footprint.front_m + footprint.rear_m)
    dx = np.maximum(np.abs(lx - cx) - hx, 0.0)
    dy = np.maximum(np.abs(ly) - footprint.half_width_m, 0.0)
    dist: FloatArray = np.sqrt((dx * dx + dy * dy).min(axis=2))
    return dist


def field_sweep_radius(cfg: AvoidanceConfig, footprint: FootprintConfig) -> float:
    """How far from the axle a full turn in place sweeps the protective field (grown by
    ``field_margin_m``): its far corners. An echo nearer than this cuts such a turn (field_guard)."""
    x1 = footprint.scanner_x_m + cfg.field_front_m + cfg.field_margin_m
    return math.hypot(x1, cfg.field_half_width_m + cfg.field_margin_m)


def field_guard(scan: Scan, twist: Twist, cfg: AvoidanceConfig, footprint: FootprintConfig) -> Twist:
    """``twist``, or a slower one (half, then none), whose next ``guard_horizon_s`` brings no echo
    into the scanner's protective field grown by ``field_margin_m``.

    Turning in place sweeps the field sideways (avoidance only rates forward motion), and a pillar
    the field is turned onto would hold the drives stopped. Echoes already inside the field are
    the interlock's business and are not counted: backing away from them stays possible.
    """
    if twist.linear == 0.0 and twist.angular == 0.0:
        return twist
    reach = field_sweep_radius(cfg, footprint) + abs(twist.linear) * cfg.guard_horizon_s + 0.1
    pts = _fresh_points(scan, footprint, reach)
    scales = np.array([1.0, 0.5])
    clear = _field_clear(pts, twist.linear * scales, twist.angular * scales, cfg, footprint)
    for scale, ok in zip(scales, clear, strict=True):
        if ok:
            return Twist(twist.linear * float(scale), twist.angular * float(scale))
    return Twist(0.0, 0.0)


_NUDGES_RAD_S = (0.05, 0.1, 0.2, 0.3)  # nudge_through: the extra turns tried, least first


def nudge_through(scan: Scan, twist: Twist, cfg: AvoidanceConfig, footprint: FootprintConfig) -> Twist:
    """``field_guard(twist)``; where that leaves a forward ``twist`` standing, the least extra turn
    either way (``_NUDGES_RAD_S``), at its speed or half of it, that the guard lets through and
    that keeps the footprint off every echo while braking.

    Turning swings what lies ahead sideways by its distance times the change of heading, so a few
    hundredths of a radian take an echo on the field's edge out of its way where driving straight
    on cannot (warehouse-8's wash rack ends 0.41 m beside the wash-yard doorway's axis, inside
    field_margin_m of the 0.4 m field: lined up on the axis, every straight twist was refused and
    episodes 7 and 10 stood before that doorway until the leg's time-out).
    """
    guarded = field_guard(scan, twist, cfg, footprint)
    if guarded != Twist(0.0, 0.0) or twist.linear <= 0.0:
        return guarded
    x1 = footprint.scanner_x_m + cfg.field_front_m + cfg.field_margin_m
    half = cfg.field_half_width_m + cfg.field_margin_m
    reach = math.hypot(x1, half) + twist.linear * cfg.guard_horizon_s + 0.1
    fresh = _fresh_points(scan, footprint, reach)
    near = scan_points(scan, footprint, reach + twist.linear * cfg.horizon_s, thin=_THIN_BEAMS)
    # the same turn first on the side the twist already turns to
    side = 1.0 if twist.angular >= 0.0 else -1.0
    dw = np.array([d * s for d in _NUDGES_RAD_S for s in (side, -side)])
    for scale in (1.0, 0.5):
        v = np.full(dw.shape, twist.linear * scale)
        w = twist.angular * scale + dw
        ok = _field_clear(fresh, v, w, cfg, footprint) & _admissible(near, v, w, cfg, footprint)[0]
        if ok.any():
            i = int(np.argmax(ok))
            return Twist(float(v[i]), float(w[i]))
    return Twist(0.0, 0.0)


def _fresh_points(scan: Scan, fp: FootprintConfig, reach: float = _FIELD_REACH_M) -> FloatArray:
    """Echoes the scanner does not flag as inside its protective field, within ``reach``: those
    flagged are the interlock's business (backing away from them stays possible), every other one
    must stay out of the field. The scanner's own flags decide, not our geometry: an echo on the
    field's edge, rounded to the centimetre, reads inside here while the scanner counts it out."""
    unflagged = replace(scan, ranges=np.where(scan.protective, np.inf, scan.ranges))
    return scan_points(unflagged, fp, reach, thin=_THIN_BEAMS)


def _field_clear(
    points: FloatArray, v: FloatArray, w: FloatArray, cfg: AvoidanceConfig, fp: FootprintConfig
) -> npt.NDArray[np.bool_]:
    """Which twists keep the echoes ``points`` (none of them flagged inside the protective field)
    out of it over the next guard_horizon_s: an echo outside the field grown by field_margin_m
    stays out of the grown field, and one in the margin band stays out of the field itself.
    (Leaving the band to the interlock let the robot creep a corner 2 cm past the margin into the
    field: warehouse-4 base episode 9 stood 270 s on a protective stop.)"""
    x0 = fp.scanner_x_m
    m = cfg.field_margin_m

    def inside(px: FloatArray, py: FloatArray, margin: float) -> npt.NDArray[np.bool_]:
        x1 = x0 + cfg.field_front_m + margin
        return (px >= x0) & (px <= x1) & (np.abs(py) <= cfg.field_half_width_m + margin)

    if points.shape[0] == 0:
        return np.ones(v.shape[0], dtype=bool)
    grown = inside(points[:, 0], points[:, 1], m)
    clear = np.ones(v.shape[0], dtype=bool)
    steps = max(1, round(cfg.guard_horizon_s / cfg.step_s))
    times = np.linspace(cfg.step_s, cfg.guard_horizon_s, steps)
    x, y, yaw = rollout_poses(v, w, times)
    c, s = np.cos(yaw)[..., None], np.sin(yaw)[..., None]
    for pts, margin in ((points[~grown], m), (points[grown], 0.0)):
        if pts.shape[0] == 0:
            continue
        dx = pts[:, 0][None, None, :] - x[..., None]
        dy = pts[:, 1][None, None, :] - y[..., None]
        hit = np.asarray(inside(c * dx + s * dy, -s * dx + c * dy, margin).any(axis=(1, 2)), dtype=bool)
        clear &= ~hit
    return clear
