"""Synthetic room walls for tests that need images ORB can find keypoints in (labels, mapping)."""

from __future__ import annotations

import cv2
import numpy as np


def wall_texture(
    kind: str, rng: np.random.Generator, width: int, decals: int, height: int = 300
) -> np.ndarray:
    """A wall of one style (colour family + structure) with ``decals`` random dots, so no two views
    of it are alike. Kinds: stripes, checker, blobs, bricks, panels."""
    cw, ch = width, height
    img = np.zeros((ch, cw, 3), np.uint8)
    yy, xx = np.mgrid[0:ch, 0:cw]
    if kind == "stripes":
        band = (((xx + yy * 0.6) // 24) % 2).astype(bool)
        img[band], img[~band] = (30, 70, 170), (230, 230, 240)
    elif kind == "checker":
        cell = ((xx // 40 + yy // 40) % 2).astype(bool)
        img[cell], img[~cell] = (40, 150, 60), (235, 215, 50)
    elif kind == "blobs":
        n = cv2.resize(rng.normal(size=(ch // 20 + 1, cw // 20 + 1)).astype(np.float32), (cw, ch))
        n = (n - n.min()) / (n.max() - n.min())
        img[..., 0], img[..., 1], img[..., 2] = 90 + 120 * n, 30 + 60 * n, 110 + 100 * n
    elif kind == "bricks":
        img[:] = (150, 55, 35)
        for r in range(0, ch, 30):
            cv2.line(img, (0, r), (cw, r), (210, 200, 185), 3)
            for c in range(0 if (r // 30) % 2 == 0 else 35, cw, 70):
                cv2.line(img, (c, r), (c, r + 30), (210, 200, 185), 3)
    elif kind == "panels":
        img[:] = (120, 135, 150)
        for _ in range(60):
            x, y, w, h = (int(v) for v in rng.integers((0, 0, 20, 20), (cw, ch, 90, 90)))
            cv2.rectangle(img, (x, y), (x + w, y + h), tuple(int(v) for v in rng.integers(40, 200, 3)), -1)
    for _ in range(decals):
        x, y = int(rng.integers(0, cw)), int(rng.integers(0, ch))
        colour = tuple(int(v) for v in rng.integers(0, 255, 3))
        cv2.circle(img, (x, y), int(rng.integers(3, 12)), colour, -1)
    return img
