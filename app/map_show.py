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

import networkx as nx
import numpy as np
import numpy.typing as npt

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
    table_h = 52 + len(edges) * _ROW_H if edges else 60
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
        + (
            f"; edited since ({len(g.history)}x, last: {g.history[-1].split(' ', 1)[-1]})"
            if g.history
            else ""
        ),
        font=fonts.text,
        fill=_GREY,
    )
    unreachable = m.unreachable_rooms()
    if unreachable:
        line = "NOT STRONGLY CONNECTED: " + "; ".join(m.connectivity())
        _wrapped(draw, (_MARGIN, 78), line, fonts.bold, _BAD)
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
    if len(rooms) <= 3:
        step = (_WIDTH - 2 * _MARGIN) / len(rooms)
        row = {r: (_MARGIN + step * (i + 0.5), 24 + _BOX_H / 2) for i, r in enumerate(rooms)}
        return row, _BOX_H + 60
    # A force-directed layout (fixed seed: the same map, the same picture), then boxes pushed apart.
    g: nx.Graph[str] = nx.Graph()
    g.add_nodes_from(rooms)
    g.add_edges_from(e.key for e in m.edges)
    pos = nx.spring_layout(g, seed=7, iterations=300)
    xy = np.array([pos[r] for r in rooms], dtype=np.float64)
    height = float(np.clip(170 * len(rooms), 560, 1100))
    return _fit_boxes(rooms, xy, height), int(height + _BOX_H + 60)


def _fit_boxes(
    rooms: Sequence[str], xy: npt.NDArray[np.float64], height: float
) -> dict[str, tuple[float, float]]:
    """Scale points into the panel and push overlapping boxes apart (with room for arrows)."""
    lo, hi = xy.min(axis=0), xy.max(axis=0)
    span = np.where(hi - lo > 1e-9, hi - lo, 1.0)
    width = _WIDTH - 2 * _MARGIN - _BOX_W - 40
    pts = (xy - lo) / span * np.array([width, height])
    gap_x, gap_y = _BOX_W + 120, _BOX_H + 90  # free space between boxes for arrows and badges
    for _ in range(200):
        moved = False
        for i in range(len(pts)):
            for j in range(i + 1, len(pts)):
                d = pts[j] - pts[i]
                ox, oy = gap_x - abs(d[0]), gap_y - abs(d[1])
                if ox <= 0 or oy <= 0:
                    continue
                moved = True
                if ox / gap_x < oy / gap_y:  # separate along the axis that needs less
                    push = np.array([ox / 2 * (1 if d[0] >= 0 else -1), 0.0])
                else:
                    push = np.array([0.0, oy / 2 * (1 if d[1] >= 0 else -1)])
                pts[i] -= push
                pts[j] += push
        np.clip(pts, [0.0, 0.0], [width, height], out=pts)
        if not moved:
            break
    x0, y0 = _MARGIN + 20 + _BOX_W / 2, 24 + _BOX_H / 2
    return {r: (x0 + float(p[0]), y0 + float(p[1])) for r, p in zip(rooms, pts, strict=True)}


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
    """The image scaled (up or down) to fit ``size``, aspect ratio kept."""
    img = image_mod.fromarray(np.ascontiguousarray(rgb))
    k = min(size[0] / img.width, size[1] / img.height)
    return img.resize(
        (max(1, round(img.width * k)), max(1, round(img.height * k))), image_mod.Resampling.LANCZOS
    )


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
    if room in m.unreachable_rooms():
        draw.rectangle((x0 - 5, y0 - 5, x1 + 5, y1 + 5), outline=_BAD, width=3)
        line, ink = f"{ins} in, {outs} out: UNREACHABLE", _BAD
    else:
        line, ink = f"{ins} in, {outs} out", _GREY
    draw.text(((x0 + x1) / 2, y1 - 8), line, font=fonts.small, fill=ink, anchor="mm")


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
        # The badge sits beside the middle of its arrow, on the arrow's own side: a->b and b->a
        # badges never overlap, however short the arrows.
        mx, my = (p0[0] + p1[0]) / 2, (p0[1] + p1[1]) / 2
        bx, by = mx - nx_ * 22, my - ny_ * 22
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
    _wrapped(
        draw,
        (_MARGIN, top + 4),
        "Transit sets (E1, E2... as on the arrows): the images the robot looks for to cross each edge, in "
        "the order it sees them. Frame colour = the room it was seen in; | = the door; under each image: "
        "its id and how far before (-) or after (+) the door it was seen (m by odometry, else s). Cost: "
        "time (and odometry path) from entering the first room to entering the second, median of the "
        "crossings.",
        fonts.text,
        _INK,
    )
    y = top + 48
    for e in edges:
        _edge_row(canvas, draw, m, e, y, colours, badges[e.key], fonts, image_mod)
        y += _ROW_H


def _wrapped(
    draw: ImageDraw.ImageDraw, xy: tuple[int, int], text: str, font: Any, fill: Colour, line_h: int = 20
) -> int:
    """Draw ``text`` wrapped at the page's right margin; returns the height used."""
    lines: list[str] = []
    for word in text.split():
        if lines and draw.textlength(f"{lines[-1]} {word}", font=font) <= _WIDTH - _MARGIN - xy[0]:
            lines[-1] = f"{lines[-1]} {word}"
        else:
            lines.append(word)
    for i, line in enumerate(lines):
        draw.text((xy[0], xy[1] + i * line_h), line, font=font, fill=fill)
    return len(lines) * line_h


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
