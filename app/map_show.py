"""A picture of a map for the people who build and check it (``roomnav map show``).

Top: the room graph G_r. Each room is a box in its own colour with its name, one exemplar image
and what the drives saw of it; each directed edge a->b is an arrow with a numbered badge (E1,
E2, ...), drawn on the right-hand side of its direction, so a->b and b->a are two arrows.
Below: one row per edge, under the same badge: the transit set in approach order, each image
framed in the colour of the room it was seen in, a door mark where the crossing happened, the
time (or distance) to the door under each image, and the edge's cost and crossings.

Rooms are placed by their odometry centroids when one drive saw them all and they spread in
two dimensions; otherwise around a circle in the order a drive meets them.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

import numpy as np

from app.topomap import MapError, MapImage, TopoMap, TransitEdge

if TYPE_CHECKING:
    from PIL import Image, ImageDraw

Colour = tuple[int, int, int]

# Colour-blind-friendly palette (Okabe-Ito, then Tol's muted), distinct on white.
_ROOM_COLOURS: Final[tuple[Colour, ...]] = (
    (0, 114, 178),
    (213, 94, 0),
    (0, 158, 115),
    (204, 121, 167),
    (230, 159, 0),
    (86, 180, 233),
    (136, 34, 85),
    (68, 170, 153),
    (153, 153, 51),
    (51, 34, 136),
    (170, 68, 153),
    (102, 102, 102),
)
_INK: Final = (30, 30, 30)
_GREY: Final = (110, 110, 110)
_PAPER: Final = (255, 255, 255)
_PANEL: Final = (245, 246, 248)
_BAD: Final = (200, 30, 30)

_WIDTH: Final = 1600
_MARGIN: Final = 24
_BOX_W, _BOX_H = 232, 232  # room box: title, exemplar, stats
_EX_W, _EX_H = 208, 156  # exemplar thumbnail (4:3)
_TH_W, _TH_H = 136, 102  # transit thumbnail (4:3)
_TH_GAP: Final = 10
_ROW_LABEL_W: Final = 290
_ROW_H: Final = _TH_H + 58


@dataclass(frozen=True, slots=True)
class _Fonts:
    title: Any
    bold: Any
    text: Any
    small: Any


def _pil() -> tuple[Any, Any, Any]:
    try:
        from PIL import Image, ImageDraw, ImageFont
    except ImportError as exc:  # Pillow is needed for pictures only, not on the robot
        raise MapError("roomnav map show needs Pillow (pip install Pillow)") from exc
    return Image, ImageDraw, ImageFont


def _fonts(image_font: Any) -> _Fonts:
    def font(names: Sequence[str], size: int) -> Any:
        for name in names:
            try:
                return image_font.truetype(name, size)
            except OSError:
                continue
        return image_font.load_default(size)  # Pillow's own font: always there

    regular, bold = ["DejaVuSans.ttf"], ["DejaVuSans-Bold.ttf", "DejaVuSans.ttf"]
    return _Fonts(font(bold, 26), font(bold, 17), font(regular, 15), font(regular, 12))


def render_map(m: TopoMap, out_png: str | Path, *, title: str | None = None) -> Path:
    """Draw the map ``m`` as one PNG at ``out_png``; returns the path."""
    image_mod, draw_mod, font_mod = _pil()
    fonts = _fonts(font_mod)
    rooms = m.rooms
    colours = {r: _ROOM_COLOURS[i % len(_ROOM_COLOURS)] for i, r in enumerate(rooms)}
    header_h = 118
    centres, graph_h = _layout(m)
    edges = list(m.edges)
    table_h = 44 + len(edges) * _ROW_H if edges else 60
    height = header_h + graph_h + table_h + _MARGIN
    canvas = image_mod.new("RGB", (_WIDTH, height), _PAPER)
    draw = draw_mod.Draw(canvas)
    _header(draw, m, fonts, title or (m.root.name if m.root else "map"))
    top = header_h
    draw.rectangle((_MARGIN, top, _WIDTH - _MARGIN, top + graph_h - 12), fill=_PANEL)
    boxes = {r: _box_at(centres[r], top) for r in rooms}
    badges = {e.key: f"E{i + 1}" for i, e in enumerate(edges)}
    _arrows(draw, edges, boxes, colours, badges, fonts)
    for r in rooms:
        _room_box(canvas, draw, m, r, boxes[r], colours[r], fonts, image_mod)
    _edge_table(canvas, draw, m, edges, top + graph_h, colours, badges, fonts, image_mod)
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    canvas.save(out, format="PNG", optimize=True)
    return out


# ------------------------------------------------------------------------------------ header


def _header(draw: ImageDraw.ImageDraw, m: TopoMap, fonts: _Fonts, name: str) -> None:
    g = m.graph
    n_images = len(g.images)
    draw.text(
        (_MARGIN, 16),
        f"Room graph '{name}': {len(g.rooms)} rooms, {len(g.edges)} edges, {n_images} images",
        font=fonts.title,
        fill=_INK,
    )
    recs = ", ".join(r.name for r in g.recordings) or "?"
    cam = g.camera
    draw.text(
        (_MARGIN, 52),
        f"built {g.created or '?'} from {recs}; camera {cam.width}x{cam.height}"
        + (f", fx {cam.fx:.0f}" if cam.calibrated else ", NOT CALIBRATED")
        + (f"; {len(g.history)} edits since" if g.history else ""),
        font=fonts.text,
        fill=_GREY,
    )
    unreachable = m.unreachable_rooms()
    if unreachable:
        line = "NOT STRONGLY CONNECTED: " + "; ".join(m.connectivity())
        draw.text((_MARGIN, 78), line, font=fonts.bold, fill=_BAD)
    else:
        draw.text(
            (_MARGIN, 78),
            "Arrow a \u2192 b: the robot was driven from room a into room b. "
            "Every room can reach every other.",
            font=fonts.text,
            fill=_INK,
        )


# ------------------------------------------------------------------------------------ layout


def _layout(m: TopoMap) -> tuple[dict[str, tuple[float, float]], int]:
    """Room centres in the graph panel (x from the left, y from the panel's top) and its height."""
    rooms = m.rooms
    if not rooms:
        return {}, 120
    odo = _odometry_layout(m)
    if odo is not None:
        return odo
    n = len(rooms)
    if n == 1:
        return {rooms[0]: (_WIDTH / 2, 24 + _BOX_H / 2)}, _BOX_H + 60
    # A circle wide enough that neighbouring boxes do not touch; an ellipse to use the width.
    radius = max(_BOX_H * 0.8, (max(_BOX_W, _BOX_H) + 70) / (2 * math.sin(math.pi / n)))
    ry = radius
    rx = min(max(radius, radius * 1.6), _WIDTH / 2 - _MARGIN - _BOX_W / 2 - 10)
    cy = 24 + ry + _BOX_H / 2
    centres = {}
    for i, r in enumerate(rooms):
        a = -math.pi / 2 + 2 * math.pi * i / n
        centres[r] = (_WIDTH / 2 + rx * math.cos(a), cy + ry * math.sin(a))
    return centres, int(2 * ry + _BOX_H + 60)


def _odometry_layout(m: TopoMap) -> tuple[dict[str, tuple[float, float]], int] | None:
    rooms = [m.room(r) for r in m.rooms]
    frames = {r.stats.centroid_recording for r in rooms}
    if len(rooms) < 3 or len(frames) != 1 or any(r.stats.centroid is None for r in rooms):
        return None
    xy = np.array([r.stats.centroid for r in rooms], dtype=np.float64)
    span = xy.max(axis=0) - xy.min(axis=0)
    if span.min() < 0.2 * span.max() or span.max() <= 0:
        return None  # a line of rooms: a circle reads better
    width = _WIDTH - 2 * _MARGIN - _BOX_W - 40
    scale = width / span[0]
    height = span[1] * scale
    if height > 900:
        scale *= 900 / height
        height = 900
    # Odometry y points up (REP 103); image y points down.
    pts = {
        r.name: (
            _MARGIN + 20 + _BOX_W / 2 + (p[0] - xy[:, 0].min()) * scale,
            24 + _BOX_H / 2 + (xy[:, 1].max() - p[1]) * scale,
        )
        for r, p in zip(rooms, xy, strict=True)
    }
    names = list(pts)
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            if abs(pts[a][0] - pts[b][0]) < _BOX_W + 30 and abs(pts[a][1] - pts[b][1]) < _BOX_H + 30:
                return None  # boxes would overlap
    return pts, int(height + _BOX_H + 60)


def _box_at(centre: tuple[float, float], top: int) -> tuple[int, int, int, int]:
    x, y = centre
    return (int(x - _BOX_W / 2), int(top + y - _BOX_H / 2), int(x + _BOX_W / 2), int(top + y + _BOX_H / 2))


# ----------------------------------------------------------------------------------- drawing


def _thumb(image_mod: Any, rgb: np.ndarray, size: tuple[int, int]) -> Image.Image:
    img = image_mod.fromarray(np.ascontiguousarray(rgb))
    img.thumbnail(size)  # keep the aspect ratio
    return img


def _room_box(
    canvas: Image.Image,
    draw: ImageDraw.ImageDraw,
    m: TopoMap,
    room: str,
    box: tuple[int, int, int, int],
    colour: Colour,
    fonts: _Fonts,
    image_mod: Any,
) -> None:
    x0, y0, x1, y1 = box
    draw.rectangle(box, fill=_PAPER, outline=colour, width=3)
    draw.rectangle((x0, y0, x1, y0 + 30), fill=colour)
    draw.text(((x0 + x1) / 2, y0 + 15), room, font=fonts.bold, fill=_PAPER, anchor="mm")
    r = m.room(room)
    if r.exemplars:
        thumb = _thumb(image_mod, m.image(r.exemplars[0]), (_EX_W, _EX_H))
        canvas.paste(thumb, (x0 + (_BOX_W - thumb.width) // 2, y0 + 36))
    stats = f"{len(r.exemplars)} exemplars, {r.stats.seconds:.0f} s seen"
    draw.text(((x0 + x1) / 2, y1 - 22), stats, font=fonts.small, fill=_INK, anchor="mm")
    outs = len(m.neighbours(room))
    ins = sum(1 for e in m.edges if e.dst == room)
    draw.text(((x0 + x1) / 2, y1 - 8), f"{ins} in, {outs} out", font=fonts.small, fill=_GREY, anchor="mm")


def _arrows(
    draw: ImageDraw.ImageDraw,
    edges: Sequence[TransitEdge],
    boxes: dict[str, tuple[int, int, int, int]],
    colours: dict[str, Colour],
    badges: dict[tuple[str, str], str],
    fonts: _Fonts,
) -> None:
    for e in edges:
        a, b = _centre(boxes[e.src]), _centre(boxes[e.dst])
        dx, dy = b[0] - a[0], b[1] - a[1]
        length = math.hypot(dx, dy) or 1.0
        ux, uy = dx / length, dy / length
        nx_, ny_ = -uy, ux  # offset to the right of travel (image y is down)
        off = 14.0
        p0 = _exit_point(boxes[e.src], a, (ux, uy))
        p1 = _exit_point(boxes[e.dst], b, (-ux, -uy))
        p0 = (p0[0] - nx_ * off, p0[1] - ny_ * off)
        p1 = (p1[0] - nx_ * off, p1[1] - ny_ * off)
        colour = colours[e.src]
        draw.line((p0, p1), fill=colour, width=4)
        _arrow_head(draw, p1, (ux, uy), colour)
        t = 0.35
        bx, by = p0[0] + (p1[0] - p0[0]) * t, p0[1] + (p1[1] - p0[1]) * t
        label = badges[e.key]
        draw.ellipse((bx - 17, by - 17, bx + 17, by + 17), fill=_PAPER, outline=colour, width=3)
        draw.text((bx, by), label, font=fonts.bold, fill=_INK, anchor="mm")


def _centre(box: tuple[int, int, int, int]) -> tuple[float, float]:
    return (box[0] + box[2]) / 2, (box[1] + box[3]) / 2


def _exit_point(
    box: tuple[int, int, int, int], c: tuple[float, float], u: tuple[float, float]
) -> tuple[float, float]:
    """Where a ray from the box centre along ``u`` leaves the box (plus a small gap)."""
    hw, hh = (box[2] - box[0]) / 2 + 6, (box[3] - box[1]) / 2 + 6
    tx = hw / abs(u[0]) if abs(u[0]) > 1e-9 else math.inf
    ty = hh / abs(u[1]) if abs(u[1]) > 1e-9 else math.inf
    t = min(tx, ty)
    return c[0] + u[0] * t, c[1] + u[1] * t


def _arrow_head(
    draw: ImageDraw.ImageDraw, tip: tuple[float, float], u: tuple[float, float], colour: Colour
) -> None:
    size, half = 18.0, 9.0
    bx, by = tip[0] - u[0] * size, tip[1] - u[1] * size
    left = (bx - u[1] * half, by + u[0] * half)
    right = (bx + u[1] * half, by - u[0] * half)
    draw.polygon([tip, left, right], fill=colour)


def _edge_table(
    canvas: Image.Image,
    draw: ImageDraw.ImageDraw,
    m: TopoMap,
    edges: Sequence[TransitEdge],
    top: int,
    colours: dict[str, Colour],
    badges: dict[tuple[str, str], str],
    fonts: _Fonts,
    image_mod: Any,
) -> None:
    if not edges:
        draw.text(
            (_MARGIN, top + 14),
            "No edges: the drives never crossed between rooms.",
            font=fonts.bold,
            fill=_BAD,
        )
        return
    unit = "distance (m)" if all(e.cost_m is not None for e in edges) else "time (s)"
    draw.text(
        (_MARGIN, top + 6),
        "Transit sets (E1, E2... as on the arrows): the images the robot looks for to cross each edge, in "
        "the order it sees them. Frame colour = the room it was seen in; | = the door; under each image: "
        f"its id and {unit} to the door.",
        font=fonts.text,
        fill=_INK,
    )
    y = top + 40
    for e in edges:
        _edge_row(canvas, draw, m, e, y, colours, badges[e.key], fonts, image_mod)
        y += _ROW_H


def _edge_row(
    canvas: Image.Image,
    draw: ImageDraw.ImageDraw,
    m: TopoMap,
    e: TransitEdge,
    y: int,
    colours: dict[str, Colour],
    badge: str,
    fonts: _Fonts,
    image_mod: Any,
) -> None:
    x = _MARGIN
    draw.line((x, y - 4, _WIDTH - _MARGIN, y - 4), fill=(220, 220, 220), width=1)
    colour = colours[e.src]
    draw.ellipse((x, y + 6, x + 34, y + 40), fill=_PAPER, outline=colour, width=3)
    draw.text((x + 17, y + 23), badge, font=fonts.bold, fill=_INK, anchor="mm")
    draw.text((x + 44, y + 8), e.src, font=fonts.bold, fill=colours[e.src])
    src_w = draw.textlength(e.src, font=fonts.bold)
    draw.text((x + 50 + src_w, y + 8), "\u2192", font=fonts.bold, fill=_INK)
    draw.text((x + 74 + src_w, y + 8), e.dst, font=fonts.bold, fill=colours[e.dst])
    cost = f"cost {e.cost_s:.1f} s" + (f", {e.cost_m:.1f} m" if e.cost_m is not None else "")
    draw.text((x + 44, y + 34), cost, font=fonts.text, fill=_INK)
    crossings = f"{e.crossings} crossing{'s' if e.crossings != 1 else ''}, {len(e.transit)} images"
    draw.text((x + 44, y + 56), crossings, font=fonts.text, fill=_GREY)
    draw.text((x + 44, y + 76), ", ".join(e.recordings), font=fonts.small, fill=_GREY)
    images = [m.graph.images[i] for i in e.transit]
    use_m = all(img.approach_m is not None for img in images)
    tx = _MARGIN + _ROW_LABEL_W
    door_drawn = False
    for img in images:
        where = img.approach_m if use_m else img.approach_s
        if not door_drawn and where is not None and where >= 0.0:
            _door(draw, tx - _TH_GAP / 2 - 1, y, fonts)
            door_drawn = True
        _transit_thumb(
            canvas, draw, m, img, tx, y, colours.get(img.room, _GREY), where, use_m, fonts, image_mod
        )
        tx += _TH_W + _TH_GAP
        if tx + _TH_W > _WIDTH - _MARGIN:
            break  # more than fit (a hand-merged edge): never draw off the page
    if not door_drawn and images:
        _door(draw, tx - _TH_GAP / 2 - 1, y, fonts)  # every image was seen before the door


def _door(draw: ImageDraw.ImageDraw, x: float, y: int, fonts: _Fonts) -> None:
    draw.line((x, y, x, y + _TH_H + 8), fill=_INK, width=3)
    draw.text((x, y + _TH_H + 22), "door", font=fonts.small, fill=_INK, anchor="mm")


def _transit_thumb(
    canvas: Image.Image,
    draw: ImageDraw.ImageDraw,
    m: TopoMap,
    img: MapImage,
    x: int,
    y: int,
    colour: Colour,
    where: float | None,
    use_m: bool,
    fonts: _Fonts,
    image_mod: Any,
) -> None:
    thumb = _thumb(image_mod, m.image(img.id), (_TH_W - 6, _TH_H - 6))
    draw.rectangle((x, y, x + _TH_W - 1, y + _TH_H - 1), fill=colour)
    canvas.paste(thumb, (x + (_TH_W - thumb.width) // 2, y + (_TH_H - thumb.height) // 2))
    unit = "m" if use_m else "s"
    when = "" if where is None else f"{where:+.1f} {unit}"
    draw.text((x + _TH_W / 2, y + _TH_H + 10), img.id, font=fonts.small, fill=_INK, anchor="mm")
    draw.text((x + _TH_W / 2, y + _TH_H + 25), when, font=fonts.small, fill=_GREY, anchor="mm")


__all__ = ["render_map"]
