"""Pictures of a world for people: a top-down plan and a contact sheet of camera views.

The plan shows rooms (tinted by wall style, named), walls, doorways, posters, props, start
poses, and optionally a route and the robot's footprint. The contact sheet shows what the
camera sees from each room's probe point in four headings. Both are palette-quantised PNGs,
small enough for the README.

    .venv/bin/python -m hal.sim.plan_view docs/img      # regenerate the README pictures
"""

from __future__ import annotations

import itertools
import math
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from hal.sim.geometry import Circle, Pose2D, Rect, footprint
from hal.sim.textures import style_color
from hal.sim.world import World, box_rect, load_world, poster_rect, shelf_rect
from hal.types import UInt8Image

RGB = tuple[int, int, int]
_WALL: RGB = (55, 55, 60)
_DOOR: RGB = (20, 150, 60)
_POSTER: RGB = (200, 30, 150)
_COVERED: RGB = (150, 150, 150)
_SHELF: RGB = (215, 120, 30)
_BOX: RGB = (165, 125, 80)
_PILLAR: RGB = (70, 70, 75)
_START: RGB = (30, 90, 200)
_PATH: RGB = (220, 30, 30)
_ROBOT: RGB = (240, 130, 0)
HEADINGS = (("E", 0.0), ("N", 90.0), ("W", 180.0), ("S", 270.0))
ViewRows = list[tuple[str, list[tuple[str, UInt8Image]]]]


def _font(size: int) -> ImageFont.FreeTypeFont | ImageFont.ImageFont:
    return ImageFont.load_default(size=size)


def _tint(rgb: RGB, f: float = 0.3) -> RGB:
    r, g, b = rgb
    return (int(255 - (255 - r) * f), int(255 - (255 - g) * f), int(255 - (255 - b) * f))


class _Canvas:
    def __init__(self, world: World, max_width_px: int, margin_px: int = 40, legend_px: int = 34) -> None:
        x0, y0, x1, y1 = world.bounds
        self.scale = min(60.0, (max_width_px - 2 * margin_px) / (x1 - x0))
        self.x0, self.y1 = x0, y1
        self.margin = margin_px
        self.height_px = int((y1 - y0) * self.scale) + 2 * margin_px
        w = int((x1 - x0) * self.scale) + 2 * margin_px
        self.image = Image.new("RGB", (w, self.height_px + legend_px), (255, 255, 255))
        self.draw = ImageDraw.Draw(self.image)

    def px(self, x: float, y: float) -> tuple[float, float]:
        """World metres -> image pixels (y up in the world, down in the image)."""
        return self.margin + (x - self.x0) * self.scale, self.margin + (self.y1 - y) * self.scale

    def polygon(
        self, pts: Sequence[tuple[float, float]], fill: RGB | None, outline: RGB | None = None
    ) -> None:
        self.draw.polygon([self.px(*p) for p in pts], fill=fill, outline=outline)

    def shape(self, shape: Rect | Circle, fill: RGB, outline: RGB | None = None) -> None:
        if isinstance(shape, Circle):
            cx, cy = self.px(shape.cx, shape.cy)
            r = shape.r * self.scale
            self.draw.ellipse([cx - r, cy - r, cx + r, cy + r], fill=fill, outline=outline)
        else:
            self.polygon(shape.corners(), fill, outline)

    def label(self, x: float, y: float, s: str, size: int, fill: RGB = (20, 20, 20), anchor: str = "mm",
              box: RGB | None = None) -> None:
        """Text at a world point, on a plain box when ``box`` is given (legible over props)."""
        font = _font(size)
        at = self.px(x, y)
        if box is not None:
            x0, y0, x1, y1 = self.draw.textbbox(at, s, font=font, anchor=anchor)
            self.draw.rectangle([x0 - 3, y0 - 2, x1 + 3, y1 + 2], fill=box)
        self.draw.text(at, s, fill=fill, font=font, anchor=anchor)

    def arrow(self, pose: Pose2D, length: float, colour: RGB, width: int = 3, head: float = 0.3) -> None:
        c, s = math.cos(pose.yaw), math.sin(pose.yaw)
        tip = (pose.x + length * c, pose.y + length * s)
        self.draw.line([self.px(pose.x, pose.y), self.px(*tip)], fill=colour, width=width)
        head *= length
        left = (tip[0] - head * math.cos(pose.yaw - 0.5), tip[1] - head * math.sin(pose.yaw - 0.5))
        right = (tip[0] - head * math.cos(pose.yaw + 0.5), tip[1] - head * math.sin(pose.yaw + 0.5))
        self.polygon([tip, left, right], colour)


def world_to_pixels(world: World, max_width_px: int = 1200) -> Callable[[float, float], tuple[float, float]]:
    """The world -> pixel mapping ``plan_image`` uses at this width, to draw on top of a plan."""
    return _Canvas(world, max_width_px).px


def plan_image(
    world: World,
    route: Sequence[tuple[float, float]] | None = None,
    robot: Pose2D | None = None,
    max_width_px: int = 1200,
    title: str | None = None,
) -> Image.Image:
    """The top-down plan; ``route`` is drawn as a red polyline (a tour, or a driven trajectory)."""
    c = _Canvas(world, max_width_px)
    big = max(12, int(c.scale * 0.42))
    small = max(10, int(c.scale * 0.27))
    for r in world.rooms:
        x0, y0, x1, y1 = r.rect
        c.polygon([(x0, y0), (x1, y0), (x1, y1), (x0, y1)], _tint(style_color(r.style)))
    for m in world.markings:
        c.draw.line([c.px(*m.start), c.px(*m.end)], fill=m.color, width=max(2, int(m.width * c.scale)))
    for wp in world.walls:
        if wp.z0 < 0.5:
            c.shape(wp.rect, _WALL)
    for d in world.doorways:
        tx, ty = -d.normal[1], d.normal[0]
        end_a = (d.center[0] - tx * d.width / 2, d.center[1] - ty * d.width / 2)
        end_b = (d.center[0] + tx * d.width / 2, d.center[1] + ty * d.width / 2)
        c.draw.line([c.px(*end_a), c.px(*end_b)], fill=_DOOR, width=max(3, int(0.12 * c.scale)))
    for p in world.posters:
        board = poster_rect(world, p)  # 2 cm thick: drawn 16 cm thick so it shows
        c.shape(Rect(board.cx, board.cy, max(board.hx, 0.08), max(board.hy, 0.08)),
                _COVERED if p.covered else _POSTER)
    for s in world.shelves:
        c.shape(shelf_rect(s), _SHELF, (120, 60, 10))
    for bx in world.boxes:
        c.shape(box_rect(bx), _BOX, (90, 60, 30))
    for pi in world.pillars:
        c.shape(Circle(pi.at[0], pi.at[1], pi.radius), _PILLAR)
    if route is not None and len(route) > 1:
        c.draw.line([c.px(x, y) for x, y in route], fill=_PATH, width=3, joint="curve")
        travelled, next_arrow = 0.0, 1.5
        for (xa, ya), (xb, yb) in itertools.pairwise(route):  # direction of travel every 3.5 m
            seg = math.hypot(xb - xa, yb - ya)
            while seg > 0 and travelled + seg >= next_arrow:
                f = (next_arrow - travelled) / seg
                yaw = math.atan2(yb - ya, xb - xa)
                c.arrow(Pose2D(xa + f * (xb - xa), ya + f * (yb - ya), yaw), 0.5, _PATH, 3, head=0.6)
                next_arrow += 3.5
            travelled += seg
        ex, ey = c.px(*route[-1])
        c.draw.ellipse([ex - 7, ey - 7, ex + 7, ey + 7], outline=_PATH, width=3)
    for st in world.starts:
        c.arrow(st.pose, 0.6, _START, 2)
        x, y = c.px(*st.at)
        c.draw.ellipse([x - 3, y - 3, x + 3, y + 3], fill=_START)
        c.label(st.at[0], st.at[1] - 0.3, st.name, max(9, small - 2), _START, "ma")
    inset = world.wall_thickness / 2 + 0.2
    for room in world.rooms:
        left, top = room.rect[0] + inset, room.rect[3] - inset
        tint = _tint(style_color(room.style))
        c.label(left, top, room.label or room.name, big, anchor="la", box=tint)
        sub = f"{room.name} / {room.style}"
        c.label(left, top - 1.25 * big / c.scale, sub, small, (70, 70, 70), "la", tint)
    for d in world.doorways:
        # door names sit on the wall, beside the gap
        tx, ty = -d.normal[1], d.normal[0]
        at = (d.center[0] + tx * (d.width / 2 + 0.15), d.center[1] + ty * (d.width / 2 + 0.15))
        c.label(*at, d.name, max(9, small - 3), (255, 255, 255), "lm" if abs(tx) > 0.5 else "mm", box=_DOOR)
    if robot is not None:
        c.polygon(footprint(robot).corners(), _ROBOT, (0, 0, 0))
        c.arrow(robot, 0.7, (0, 0, 0), 3)
    _legend(c, world, route is not None, small, big, title)
    return c.image


def _legend(c: _Canvas, world: World, with_route: bool, small: int, big: int, title: str | None) -> None:
    bar_y = c.height_px - c.margin / 2
    c.draw.line([(c.margin, bar_y), (c.margin + 5 * c.scale, bar_y)], fill=(0, 0, 0), width=3)
    c.draw.text((c.margin + 5 * c.scale + 6, bar_y), "5 m", fill=(0, 0, 0), font=_font(small), anchor="lm")
    legend = [("wall", _WALL), ("doorway", _DOOR), ("poster", _POSTER), ("covered", _COVERED),
              ("rack", _SHELF), ("box", _BOX), ("pillar", _PILLAR), ("start pose", _START)]
    if with_route:
        legend.append(("route", _PATH))
    lx, ly = c.margin, c.height_px + 4
    for name, colour in legend:
        c.draw.rectangle([lx, ly, lx + 16, ly + 16], fill=colour)
        c.draw.text((lx + 22, ly + 8), name, fill=(0, 0, 0), font=_font(small), anchor="lm")
        lx += 40 + int(c.draw.textlength(name, font=_font(small)))
    head = title or world.name + (f"  (variant '{world.variant}')" if world.variant else "")
    c.draw.text((c.margin, c.margin / 2), head, fill=(0, 0, 0), font=_font(big), anchor="lm")


def save_png(image: Image.Image, path: str | Path, colours: int = 128) -> None:
    """Palette-quantised PNG: plans and camera sheets stay well under 300 KB."""
    q = image.quantize(colors=colours, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE)
    q.save(path, optimize=True)


def contact_sheet(rows: ViewRows, thumb: tuple[int, int] = (240, 180)) -> Image.Image:
    """Rows of labelled thumbnails: ``rows`` = [(row label, [(view label, image), ...]), ...]."""
    cols = max(len(v) for _, v in rows)
    label_w, pad, cap = 120, 4, 18
    tw, th = thumb
    width = label_w + cols * (tw + pad) + pad
    sheet = Image.new("RGB", (width, len(rows) * (th + cap + pad) + pad), "white")
    draw = ImageDraw.Draw(sheet)
    font, small = _font(16), _font(12)
    for i, (row, views) in enumerate(rows):
        y = pad + i * (th + cap + pad)
        draw.text((8, y + th // 2), row, fill=(0, 0, 0), font=font, anchor="lm")
        for j, (label, img) in enumerate(views):
            x = label_w + j * (tw + pad)
            sheet.paste(Image.fromarray(np.asarray(img)).resize(thumb, Image.Resampling.BILINEAR), (x, y))
            draw.text((x + 2, y + th + 2), label, fill=(40, 40, 40), font=small)
    return sheet


def room_views(world: World, size: tuple[int, int] = (320, 240)) -> ViewRows:
    """For each room: the camera view from its probe point facing E, N, W and S."""
    from hal.sim.simulator import Simulator  # lazy: a plan needs no renderer

    rows: ViewRows = []
    with Simulator(world) as sim:
        for r in world.rooms:
            x, y = world.probe_point(r.name)
            views = []
            for name, deg in HEADINGS:
                frame = sim.render_at(Pose2D(x, y, math.radians(deg)), size)
                views.append((f"{r.name} facing {name}", frame.color))
            rows.append((r.label or r.name, views))
    return rows


def tour_route(world: World, name: str | None = None) -> list[tuple[float, float]]:
    """A tour's polyline from its start pose (the first tour when ``name`` is None)."""
    tour = world.tour(name) if name else world.tours[0]
    start = world.start(tour.start)
    return [(start.x, start.y), *tour.points]


def driven_tour(world: World, name: str | None = None, dt: float = 0.05) -> list[tuple[float, float]]:
    """The true trajectory of the simulated robot driving a tour with the waypoint follower."""
    from hal.sim.robot import SimRobot, WaypointFollower  # lazy: keeps plan drawing import-light

    tour = world.tour(name) if name else world.tours[0]
    robot = SimRobot(world, world.start(tour.start))
    follower = WaypointFollower(tour.points, robot.params)
    path = [(robot.pose.x, robot.pose.y)]
    for _ in range(100_000):
        if follower.done:
            break
        robot.step(dt, *follower.wheels(robot.pose))
        path.append((robot.pose.x, robot.pose.y))
    return path


def main(argv: list[str] | None = None) -> int:
    """Write <world>-plan.png and <world>-views.png for the shipped worlds into a folder."""
    args = sys.argv[1:] if argv is None else argv
    out = Path(args[0] if args else "docs/img")
    out.mkdir(parents=True, exist_ok=True)
    for name in ("warehouse-4", "warehouse-8"):
        world = load_world(name)
        route = driven_tour(world) if world.tours else None
        title = f"{name}: simulated robot driving tour '{world.tours[0].name}'" if route else None
        save_png(plan_image(world, route=route, title=title), out / f"{name}-plan.png")
        thumb = (240, 180) if len(world.rooms) <= 4 else (200, 150)
        save_png(contact_sheet(room_views(world), thumb), out / f"{name}-views.png", colours=192)
    variant = load_world("warehouse-8", variant="obstacles")
    save_png(plan_image(variant), out / "warehouse-8-obstacles-plan.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
