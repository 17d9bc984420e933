"""Image files read for tests, typed: cv2's stubs type every image as MatLike (any dtype, or None)."""

from __future__ import annotations

from pathlib import Path
from typing import cast

import cv2

from hal.types import UInt8Image


def read_rgb(path: Path) -> UInt8Image:
    """An 8-bit image file (PNG, JPEG) as RGB: cv2 reads BGR, uint8 for 8-bit files."""
    bgr = cv2.imread(str(path))
    assert bgr is not None, f"cannot read {path}"
    return cast(UInt8Image, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
