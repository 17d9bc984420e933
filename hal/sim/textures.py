"""Procedural textures from a seed: wall styles, posters, covers and floors.

The repository ships no image assets: every surface the camera sees is drawn here from a seed,
so a world file fully determines the pictures. Two rules shape every style:

- ORB works on luminance, so each style mixes strong *brightness* contrast at several scales,
  not just colour; a flat colour wall gives the matcher nothing.
- Nothing may repeat. A periodic pattern makes every corner look like every other one, the
  ratio test then rejects the true matches and a wall of one room matches a wall of another.
  So each style draws its structure with per-element jitter and overlays seeded *decals*
  (stains, strokes, stencilled codes) that make every patch unique.

All functions are pure: same arguments -> bit-identical arrays (numpy Generator + OpenCV drawing).
"""

from __future__ import annotations

import zlib
from collections.abc import Callable

import cv2
import numpy as np

from hal.types import UInt8Image

PX_PER_M = 128  # wall texture density: at 1 m the 640x480 camera sees ~625 px/m, at 5 m ~125 px/m

Color = tuple[int, int, int]

# Base palettes (RGB). Each style has its own hue family *and* its own structure, so two rooms of
# different styles differ in colour for people and in structure for ORB.
PALETTES: dict[str, tuple[Color, ...]] = {
    "brick": ((150, 52, 36), (120, 38, 28), (178, 80, 52), (96, 30, 24), (200, 190, 176)),
    "stripes": ((24, 60, 150), (235, 238, 245), (14, 26, 70), (90, 150, 225), (250, 200, 40)),
    "checker": ((30, 140, 60), (235, 215, 40), (20, 30, 20), (150, 210, 90), (245, 245, 225)),
    "noise": ((95, 40, 120), (170, 120, 200), (40, 16, 56), (225, 200, 235), (130, 70, 90)),
    "panels": ((120, 134, 150), (70, 82, 98), (175, 185, 196), (35, 40, 48), (240, 120, 20)),
    "gradient": ((240, 130, 30), (20, 150, 150), (250, 235, 190), (30, 40, 60), (200, 40, 60)),
    "tiles": ((240, 244, 246), (60, 190, 210), (20, 90, 120), (170, 225, 235), (40, 40, 44)),
    "wood": ((150, 100, 55), (105, 65, 32), (195, 150, 95), (60, 36, 18), (230, 210, 170)),
}
STYLES: tuple[str, ...] = tuple(PALETTES)

_FONTS = (
    cv2.FONT_HERSHEY_SIMPLEX,
    cv2.FONT_HERSHEY_DUPLEX,
    cv2.FONT_HERSHEY_COMPLEX,
    cv2.FONT_HERSHEY_TRIPLEX,
    cv2.FONT_HERSHEY_PLAIN,
)
_GLYPHS = "ABCDEFGHJKLMNPQRSTUVWXYZ0123456789#%&+=<>"


def derive_seed(*parts: object) -> int:
    """A stable 32-bit seed from parts (room seed, wall side, segment...): crc32, not hash()."""
    return zlib.crc32("/".join(str(p) for p in parts).encode()) & 0x7FFFFFFF


def style_color(style: str) -> Color:
    """The style's characteristic colour, for plan views and legends."""
    return PALETTES[style][1 if style == "tiles" else 0]  # tiles are mostly white: use their cyan


# ------------------------------------------------------------------------------------ helpers


def _noise(rng: np.random.Generator, h: int, w: int, cell_px: float) -> np.ndarray:
    """Smooth value noise in [0, 1] with features about ``cell_px`` pixels across."""
    gh = max(2, int(np.ceil(h / cell_px)) + 2)
    gw = max(2, int(np.ceil(w / cell_px)) + 2)
    grid = rng.random((gh, gw), dtype=np.float32)
    big = cv2.resize(grid, (int(gw * cell_px), int(gh * cell_px)), interpolation=cv2.INTER_CUBIC)
    return np.clip(big[:h, :w], 0.0, 1.0)


def _fractal(rng: np.random.Generator, h: int, w: int, cells: tuple[float, ...]) -> np.ndarray:
    out = np.zeros((h, w), np.float32)
    amp, total = 1.0, 0.0
    for cell in cells:
        out += amp * _noise(rng, h, w, cell)
        total += amp
        amp *= 0.5
    return out / total


def _pick(rng: np.random.Generator, palette: tuple[Color, ...]) -> Color:
    c = palette[int(rng.integers(len(palette)))]
    return (int(c[0]), int(c[1]), int(c[2]))


def _shade(c: Color, f: float) -> Color:
    return (int(min(255, c[0] * f)), int(min(255, c[1] * f)), int(min(255, c[2] * f)))


def _random_code(rng: np.random.Generator, n: int) -> str:
    return "".join(_GLYPHS[int(i)] for i in rng.integers(len(_GLYPHS), size=n))


def _text(img: UInt8Image, rng: np.random.Generator, x: int, y: int, px: float, color: Color) -> None:
    """A random stencil code about ``px`` pixels tall at (x, y) (bottom-left)."""
    font = _FONTS[int(rng.integers(len(_FONTS)))]
    scale = px / 22.0
    thick = max(1, round(px / 9))
    code = _random_code(rng, int(rng.integers(2, 6)))
    cv2.putText(img, code, (x, y), font, scale, color, thick, cv2.LINE_AA)


def _decals(
    img: UInt8Image,
    rng: np.random.Generator,
    palette: tuple[Color, ...],
    per_m2: float,
    size_m: tuple[float, float] = (0.06, 0.35),
) -> None:
    """Seeded unique marks (stains, strokes, stencils, stickers) so no patch repeats elsewhere."""
    h, w = img.shape[:2]
    n = max(1, int(per_m2 * (h * w) / PX_PER_M**2))
    for _ in range(n):
        kind = int(rng.integers(6))
        x, y = int(rng.integers(w)), int(rng.integers(h))
        col = _pick(rng, palette)
        size = float(rng.uniform(*size_m)) * PX_PER_M
        if kind == 0:  # stencilled code
            _text(img, rng, x, y, size * 0.8, col)
        elif kind == 1:  # sticker: filled rectangle with a contrasting code
            sw, sh = int(size * rng.uniform(0.8, 1.8)), int(size * rng.uniform(0.5, 1.0))
            cv2.rectangle(img, (x, y), (x + sw, y + sh), col, -1)
            _text(img, rng, x + 2, y + int(sh * 0.8), sh * 0.55, _shade(col, 0.25))
        elif kind == 2:  # stain: dark or light blotch
            axes = (int(size * rng.uniform(0.3, 0.8)), int(size * rng.uniform(0.2, 0.6)))
            cv2.ellipse(img, (x, y), axes, float(rng.uniform(0, 180)), 0, 360, col, -1, cv2.LINE_AA)
        elif kind == 3:  # spray stroke: polyline
            steps = rng.normal(0, size * 0.5, (int(rng.integers(3, 7)), 2))
            pts = np.cumsum(steps, axis=0) + np.array([x, y])
            cv2.polylines(img, [pts.astype(np.int32)], False, col, max(2, int(size / 12)), cv2.LINE_AA)
        elif kind == 4:  # triangle / arrow sign
            pts = (rng.uniform(-size, size, (3, 2)) + np.array([x, y])).astype(np.int32)
            cv2.fillPoly(img, [pts], col, cv2.LINE_AA)
        else:  # ring
            cv2.circle(img, (x, y), int(size * 0.5), col, max(2, int(size / 8)), cv2.LINE_AA)


def _grime(img: UInt8Image, rng: np.random.Generator, strength: float) -> UInt8Image:
    """Multiply by low-frequency noise: uneven paint, dirt, light falloff painted in."""
    h, w = img.shape[:2]
    g = _fractal(rng, h, w, (PX_PER_M * 1.5, PX_PER_M * 0.4, PX_PER_M * 0.1))
    f = 1.0 - strength + 2.0 * strength * g
    return np.clip(img.astype(np.float32) * f[..., None], 0, 255).astype(np.uint8)


# ------------------------------------------------------------------------------ wall styles


def _brick(rng: np.random.Generator, h: int, w: int, pal: tuple[Color, ...]) -> UInt8Image:
    img = np.empty((h, w, 3), np.uint8)
    img[:] = pal[4]  # mortar
    bh, bw = int(0.085 * PX_PER_M), int(0.25 * PX_PER_M)
    for row, y in enumerate(range(0, h, bh)):
        x = -int(rng.integers(bw)) if row % 2 else -bw // 2
        while x < w:
            length = int(bw * rng.uniform(0.7, 1.3))
            c = _shade(_pick(rng, pal[:4]), float(rng.uniform(0.6, 1.4)))
            cv2.rectangle(img, (x + 2, y + 2), (x + length - 2, y + bh - 2), c, -1)
            x += length
    _decals(img, rng, (pal[3], pal[4], (240, 240, 240), (20, 20, 20)), per_m2=5)
    return _grime(img, rng, 0.25)


def _stripes(rng: np.random.Generator, h: int, w: int, pal: tuple[Color, ...]) -> UInt8Image:
    img = np.empty((h, w, 3), np.uint8)
    x = 0
    while x < w:
        sw = int(PX_PER_M * rng.uniform(0.03, 0.3))
        img[:, x : x + sw] = _pick(rng, pal[:4])
        x += sw
    # a few diagonal bands break the vertical symmetry, so stripes do not alias along the wall
    for _ in range(max(1, w // (3 * PX_PER_M))):
        x0 = int(rng.integers(w))
        pts = np.array([[x0, h], [x0 + h // 2, 0], [x0 + h // 2 + 40, 0], [x0 + 40, h]], np.int32)
        cv2.fillPoly(img, [pts], _pick(rng, pal), cv2.LINE_AA)
    _decals(img, rng, pal, per_m2=6)
    return _grime(img, rng, 0.2)


def _checker(rng: np.random.Generator, h: int, w: int, pal: tuple[Color, ...]) -> UInt8Image:
    img = np.empty((h, w, 3), np.uint8)
    y = 0
    while y < h:
        ch = int(PX_PER_M * rng.uniform(0.15, 0.4))
        x = 0
        while x < w:
            cw = int(PX_PER_M * rng.uniform(0.15, 0.4))
            img[y : y + ch, x : x + cw] = _pick(rng, pal)
            x += cw
        y += ch
    _decals(img, rng, pal, per_m2=4)
    return _grime(img, rng, 0.2)


def _noise_style(rng: np.random.Generator, h: int, w: int, pal: tuple[Color, ...]) -> UInt8Image:
    # camouflage: thresholded fractal noise gives blobs with sharp, unique corners at every scale
    f = _fractal(rng, h, w, (PX_PER_M * 0.8, PX_PER_M * 0.25, PX_PER_M * 0.08))
    levels = np.digitize(f, np.quantile(f, [0.25, 0.5, 0.75]))
    lut = np.array([pal[2], pal[0], pal[1], pal[3]], np.uint8)
    img = np.ascontiguousarray(lut[levels])
    _decals(img, rng, pal, per_m2=3)
    return img


def _panels(rng: np.random.Generator, h: int, w: int, pal: tuple[Color, ...]) -> UInt8Image:
    img = np.empty((h, w, 3), np.uint8)
    pw, ph = int(PX_PER_M * 0.9), int(PX_PER_M * 0.8)
    for y in range(0, h, ph):
        for x in range(0, w, pw):
            c = _shade(pal[int(rng.integers(3))], float(rng.uniform(0.75, 1.25)))
            cv2.rectangle(img, (x, y), (x + pw, y + ph), c, -1)
            cv2.rectangle(img, (x, y), (x + pw, y + ph), pal[3], 3)
            for rx in (x + 8, x + pw - 8):
                for ry in (y + 8, y + ph - 8):
                    cv2.circle(img, (rx, ry), 3, pal[3], -1, cv2.LINE_AA)
            if rng.random() < 0.6:  # stencilled panel number, different on every panel
                _text(img, rng, x + int(rng.integers(10, pw // 2)), y + int(rng.integers(30, ph - 10)),
                      PX_PER_M * rng.uniform(0.1, 0.22), pal[3] if rng.random() < 0.7 else pal[4])
            if rng.random() < 0.25:  # hazard strip
                y0 = y + int(rng.integers(ph - 20))
                for k in range(0, pw, 16):
                    pts = np.array([[k, 16], [k + 8, 0], [k + 16, 0], [k + 8, 16]]) + np.array([x, y0])
                    cv2.fillPoly(img, [pts.astype(np.int32)], (250, 200, 0))
    _decals(img, rng, (pal[3], pal[4], (230, 230, 230)), per_m2=3)
    return _grime(img, rng, 0.2)


def _gradient(rng: np.random.Generator, h: int, w: int, pal: tuple[Color, ...]) -> UInt8Image:
    t = (np.arange(w, dtype=np.float32) / max(1, w - 1))[None, :, None]
    t = t + 0.25 * (_noise(rng, h, w, PX_PER_M * 0.7)[..., None] - 0.5)
    a, b = np.array(pal[0], np.float32), np.array(pal[1], np.float32)
    img = np.clip(a * (1 - t) + b * t, 0, 255).astype(np.uint8)
    n = int(10 * h * w / PX_PER_M**2)
    for _ in range(n):  # dots and rings of every size
        x, y = int(rng.integers(w)), int(rng.integers(h))
        r = int(PX_PER_M * rng.uniform(0.02, 0.2))
        thick = -1 if rng.random() < 0.5 else max(2, r // 4)
        cv2.circle(img, (x, y), r, _pick(rng, pal[2:]), thick, cv2.LINE_AA)
    _decals(img, rng, pal[2:], per_m2=2)
    return img


def _tiles(rng: np.random.Generator, h: int, w: int, pal: tuple[Color, ...]) -> UInt8Image:
    img = np.empty((h, w, 3), np.uint8)
    img[:] = pal[4]  # grout
    t = int(PX_PER_M * 0.15)
    weights = np.array([0.45, 0.2, 0.1, 0.2, 0.05])
    for y in range(0, h, t):
        for x in range(0, w, t):
            c = pal[int(rng.choice(5, p=weights))]
            cv2.rectangle(img, (x + 2, y + 2), (x + t - 2, y + t - 2), _shade(c, rng.uniform(0.85, 1.1)), -1)
    _decals(img, rng, pal[1:], per_m2=4)
    return _grime(img, rng, 0.15)


def _wood(rng: np.random.Generator, h: int, w: int, pal: tuple[Color, ...]) -> UInt8Image:
    grain = _fractal(rng, h, w, (PX_PER_M * 0.3, PX_PER_M * 0.05))
    img = np.empty((h, w, 3), np.uint8)
    y = 0
    while y < h:
        ph = int(PX_PER_M * rng.uniform(0.12, 0.22))
        x = -int(rng.integers(PX_PER_M))
        while x < w:
            pl = int(PX_PER_M * rng.uniform(0.6, 1.8))
            base = np.array(_shade(_pick(rng, pal[:3]), rng.uniform(0.7, 1.25)), np.float32)
            x0, x1 = max(0, x), min(w, x + pl)
            if x1 > x0:
                g = grain[y : y + ph, x0:x1, None]
                img[y : y + ph, x0:x1] = np.clip(base * (0.7 + 0.6 * g), 0, 255).astype(np.uint8)
                cv2.line(img, (x0, y), (x0, y + ph), pal[3], 2)
            x += pl
        cv2.line(img, (0, y), (w, y), pal[3], 2)
        y += ph
    for _ in range(int(6 * h * w / PX_PER_M**2)):  # knots
        c = (int(rng.integers(w)), int(rng.integers(h)))
        cv2.ellipse(img, c, (int(rng.integers(6, 20)), int(rng.integers(3, 8))), 0, 0, 360, pal[3], -1)
    _decals(img, rng, (pal[3], pal[4], (30, 30, 30)), per_m2=3)
    return img


_STYLE_FUNCS: dict[str, Callable[[np.random.Generator, int, int, tuple[Color, ...]], UInt8Image]] = {
    "brick": _brick,
    "stripes": _stripes,
    "checker": _checker,
    "noise": _noise_style,
    "panels": _panels,
    "gradient": _gradient,
    "tiles": _tiles,
    "wood": _wood,
}


def wall_texture(style: str, seed: int, width_px: int, height_px: int) -> UInt8Image:
    """A unique wall surface of ``style`` (one of STYLES), HxWx3 RGB uint8, row 0 at the top."""
    if style not in _STYLE_FUNCS:
        raise ValueError(f"unknown texture style {style!r} (valid: {', '.join(STYLES)})")
    pal = PALETTES[style]
    img = np.ascontiguousarray(
        _STYLE_FUNCS[style](np.random.default_rng(seed), max(8, height_px), max(8, width_px), pal)
    )
    # fine marks (3-9 cm): what the camera resolves when it faces a wall from a metre away. Own
    # stream: draws of variable-length records from one stream resynchronise, so the same seed
    # would otherwise give every style the same marks.
    fine = np.random.default_rng([seed, len(style), STYLES.index(style)])
    _decals(img, fine, (*pal, (15, 15, 15), (240, 240, 240)), per_m2=30, size_m=(0.03, 0.09))
    return np.ascontiguousarray(img[:height_px, :width_px])


def poster_texture(seed: int, width_px: int, height_px: int) -> UInt8Image:
    """A poster: bold shapes, a big code, a block pattern: the strongest landmark on a wall."""
    rng = np.random.default_rng(seed)
    h, w = max(8, height_px), max(8, width_px)
    palette = tuple(tuple(int(v) for v in rng.integers(0, 256, 3)) for _ in range(6))
    pal: tuple[Color, ...] = tuple((c[0], c[1], c[2]) for c in palette)
    img = np.empty((h, w, 3), np.uint8)
    img[:] = (245, 245, 240) if rng.random() < 0.5 else (25, 25, 30)
    for _ in range(int(rng.integers(4, 9))):
        c = _pick(rng, pal)
        x, y = int(rng.integers(w)), int(rng.integers(h))
        s = int(min(w, h) * rng.uniform(0.1, 0.45))
        shape = int(rng.integers(3))
        if shape == 0:
            cv2.circle(img, (x, y), s, c, -1, cv2.LINE_AA)
        elif shape == 1:
            cv2.rectangle(img, (x - s, y - s // 2), (x + s, y + s // 2), c, -1)
        else:
            pts = (rng.uniform(-s, s, (int(rng.integers(3, 6)), 2)) + np.array([x, y])).astype(np.int32)
            cv2.fillPoly(img, [pts], c, cv2.LINE_AA)
    # a block code (like a big QR tag): dense, unique corners
    n = int(rng.integers(5, 9))
    cell = max(2, int(min(w, h) * 0.3 / n))
    bx, by = int(rng.integers(0, max(1, w - n * cell))), int(rng.integers(0, max(1, h - n * cell)))
    bits = rng.random((n, n)) < 0.5
    for i in range(n):
        for j in range(n):
            col = (0, 0, 0) if bits[i, j] else (255, 255, 255)
            x0, y0 = bx + j * cell, by + i * cell
            cv2.rectangle(img, (x0, y0), (x0 + cell, y0 + cell), col, -1)
    for _ in range(int(rng.integers(2, 4))):
        _text(img, rng, int(rng.integers(0, w // 2)), int(rng.integers(h // 5, h)),
              h * rng.uniform(0.08, 0.2), _pick(rng, pal))
    cv2.rectangle(img, (0, 0), (w - 1, h - 1), (20, 20, 20), max(2, w // 60))
    return np.ascontiguousarray(img[:height_px, :width_px])


def cover_texture(seed: int, width_px: int, height_px: int) -> UInt8Image:
    """A plain grey sheet over a poster: deliberately almost featureless (the 'covered' variant)."""
    rng = np.random.default_rng(seed)
    h, w = max(8, height_px), max(8, width_px)
    g = 150 + 20 * _noise(rng, h, w, max(8.0, min(h, w) / 2))
    img = np.repeat(g[..., None], 3, axis=2).astype(np.uint8)
    return np.ascontiguousarray(img[:height_px, :width_px])


def floor_texture(style: str, seed: int, width_px: int, height_px: int) -> UInt8Image:
    """Low-contrast concrete tinted by the room's style: few keypoints, a visible colour cue."""
    rng = np.random.default_rng(seed)
    h, w = max(8, height_px), max(8, width_px)
    tint = np.array(PALETTES[style][0], np.float32) * 0.25 + np.array([120, 120, 118], np.float32) * 0.75
    f = _fractal(rng, h, w, (w / 3 + 1, 12.0, 4.0))
    img = np.clip(tint * (0.85 + 0.3 * f[..., None]), 0, 255).astype(np.uint8)
    return np.ascontiguousarray(img[:height_px, :width_px])


def box_faces(seed: int, face_px: int = 96) -> UInt8Image:
    """Six faces (stacked vertically, MuJoCo cube-texture layout) of one cardboard box or bin:
    tape, a printed label with a code and a bar code, arrows. Every box is different."""
    rng = np.random.default_rng(seed)
    n = face_px
    bin_colour = rng.random() < 0.3
    if bin_colour:
        bins = ((30, 70, 170), (170, 30, 30), (30, 120, 50), (210, 210, 200))
        base = np.array(bins[int(rng.integers(4))], np.float32)
    else:
        base = np.array((158, 115, 72), np.float32) * rng.uniform(0.7, 1.25)
    faces = []
    for _ in range(6):
        f = _noise(rng, n, n, n / 4)
        face = np.clip(base * (0.85 + 0.3 * f[..., None]), 0, 255).astype(np.uint8)
        if bin_colour:  # moulded ribs
            for y in range(n // 8, n, n // 6):
                rib = (int(base[0] * 0.6), int(base[1] * 0.6), int(base[2] * 0.6))
                cv2.line(face, (0, y), (n, y), rib, 2)
        else:  # packing tape across the face
            y0 = int(rng.integers(n // 3, 2 * n // 3))
            tape = face[y0 : y0 + n // 8].astype(np.int16) + 45
            face[y0 : y0 + n // 8] = np.clip(tape, 0, 255).astype(np.uint8)
        if rng.random() < 0.8:  # shipping label: code and bar code on white
            lx, ly = int(rng.integers(2, n // 2)), int(rng.integers(2, n // 2))
            lw, lh = int(n * rng.uniform(0.3, 0.45)), int(n * rng.uniform(0.25, 0.4))
            cv2.rectangle(face, (lx, ly), (lx + lw, ly + lh), (245, 245, 240), -1)
            _text(face, rng, lx + 2, ly + lh // 2, lh * 0.35, (15, 15, 15))
            x = lx + 2
            while x < lx + lw - 2:
                bw = int(rng.integers(1, 4))
                if rng.random() < 0.5:
                    cv2.rectangle(face, (x, ly + lh * 3 // 5), (x + bw - 1, ly + lh - 3), (10, 10, 10), -1)
                x += bw
        if rng.random() < 0.5:  # "this way up" arrow
            ax, ay = int(rng.integers(n // 4, 3 * n // 4)), int(rng.integers(n // 2, n - 4))
            cv2.arrowedLine(face, (ax, ay), (ax, ay - n // 4), (20, 20, 20), 2, tipLength=0.4)
        faces.append(face)
    return np.ascontiguousarray(np.concatenate(faces, axis=0))


def rack_back_texture(seed: int, width_px: int, height_px: int) -> UInt8Image:
    """The back panel of a pallet rack: dark mesh with bin-location labels, unlike any wall style."""
    rng = np.random.default_rng(seed)
    h, w = max(8, height_px), max(8, width_px)
    g = 55 + 25 * _fractal(rng, h, w, (PX_PER_M * 0.5, PX_PER_M * 0.1))
    img = np.repeat(g[..., None], 3, axis=2).astype(np.uint8)
    step = max(4, PX_PER_M // 16)
    img[::step, :] = (35, 35, 38)  # mesh
    img[:, ::step] = (35, 35, 38)
    for _ in range(int(14 * h * w / PX_PER_M**2)):
        x, y = int(rng.integers(w)), int(rng.integers(h))
        lw, lh = int(PX_PER_M * rng.uniform(0.15, 0.3)), int(PX_PER_M * rng.uniform(0.06, 0.1))
        colour = ((250, 215, 40), (245, 245, 245), (120, 200, 255))[int(rng.integers(3))]
        cv2.rectangle(img, (x, y), (x + lw, y + lh), colour, -1)
        _text(img, rng, x + 2, y + lh - 3, lh * 0.6, (15, 15, 15))
    return np.ascontiguousarray(img[:height_px, :width_px])


def pillar_texture(seed: int, circumference_m: float, height_m: float) -> UInt8Image:
    """Wrap-around texture of a pillar (u around, v down): concrete, a diagonal hazard band at
    robot height, a stencilled pillar number."""
    rng = np.random.default_rng(seed)
    w, h = max(8, round(circumference_m * PX_PER_M)), max(8, round(height_m * PX_PER_M))
    g = 140 + 40 * _fractal(rng, h, w, (PX_PER_M * 0.5, PX_PER_M * 0.1))
    img = np.repeat(g[..., None], 3, axis=2).astype(np.uint8)
    top, bottom = h - round(1.3 * PX_PER_M), h - round(0.1 * PX_PER_M)
    img[top:bottom] = (250, 200, 20)
    step = PX_PER_M // 6
    for k in range(-h, w + h, 2 * step):  # black diagonal stripes inside the band
        band = bottom - top
        pts = np.array([[k, bottom], [k + step, bottom], [k + step + band, top], [k + band, top]])
        cv2.fillPoly(img, [pts.astype(np.int32)], (20, 20, 20))
    img[:top] = np.repeat(g[:top, :, None], 3, axis=2).astype(np.uint8)
    img[bottom:] = np.repeat(g[bottom:, :, None], 3, axis=2).astype(np.uint8)
    for _ in range(2):  # the pillar's number, twice around
        x = int(rng.integers(w))
        cv2.rectangle(img, (x, top - 70), (x + 90, top - 10), (240, 240, 235), -1)
        _text(img, rng, x + 6, top - 22, 36, (20, 20, 20))
    _decals(img, rng, ((60, 60, 60), (200, 40, 30), (240, 240, 240)), per_m2=3)
    return np.ascontiguousarray(img)


def rack_label_strip(seed: int, width_px: int, height_px: int, kick: bool = False) -> UInt8Image:
    """A rack beam's face with bin-location labels (orange steel, white and yellow labels with
    codes and bar codes), or, with ``kick``, the rack's base plate (grey, hazard chevrons, the
    rack number)."""
    rng = np.random.default_rng(seed)
    h, w = max(8, height_px), max(8, width_px)
    img = np.empty((h, w, 3), np.uint8)
    if kick:
        img[:] = (70, 70, 74)
        step = h
        for k in range(-h, w + h, 2 * step):
            pts = np.array([[k, h], [k + step, h], [k + 2 * step, 0], [k + step, 0]])
            cv2.fillPoly(img, [pts.astype(np.int32)], (235, 190, 20))
        for _ in range(max(1, w // (3 * h))):
            x = int(rng.integers(w))
            cv2.rectangle(img, (x, h // 5), (x + int(2.2 * h), 4 * h // 5), (240, 240, 235), -1)
            _text(img, rng, x + 4, 3 * h // 4 - 2, h * 0.45, (20, 20, 20))
        return np.ascontiguousarray(img[:height_px, :width_px])
    img[:] = (242, 115, 13)
    x = int(rng.integers(0, h))
    while x < w - h:
        lw = int(h * rng.uniform(1.6, 3.0))
        colour = (250, 250, 245) if rng.random() < 0.6 else (250, 220, 40)
        cv2.rectangle(img, (x, 2), (x + lw, h - 3), colour, -1)
        _text(img, rng, x + 2, h // 2 + 1, h * 0.35, (15, 15, 15))
        bx = x + 2
        while bx < x + lw - 2:  # bar code along the label's lower half
            bw = int(rng.integers(1, 3))
            if rng.random() < 0.5:
                cv2.rectangle(img, (bx, h * 3 // 5), (bx + bw - 1, h - 5), (10, 10, 10), -1)
            bx += bw
        x += lw + int(h * rng.uniform(0.3, 2.5))
    return np.ascontiguousarray(img[:height_px, :width_px])
