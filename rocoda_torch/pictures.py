"""Labelled image tiles for previews and docs pictures."""

from __future__ import annotations

import numpy as np
from PIL import Image, ImageDraw


def label(img: np.ndarray, text: str) -> np.ndarray:
    """`img` (H, W, 3) uint8 with `text` in white on a black strip in its top-left corner."""
    pil = Image.fromarray(np.ascontiguousarray(img))
    draw = ImageDraw.Draw(pil)
    draw.rectangle((0, 0, 8 + 6 * len(text), 14), fill=(0, 0, 0))
    draw.text((4, 2), text, fill=(255, 255, 255))
    return np.asarray(pil)
