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


def widest_finger_change(counterfactuals, sources, fingers: np.ndarray):
    """(difference, counterfactual, step) where a counterfactual's finger opening (state columns
    `fingers`) differs most from its source's: the step a gripper-factorisation picture shows."""
    best = (0.0, None, 0)
    for cf in counterfactuals:
        src = np.asarray(sources[cf.provenance.source_demo].states)
        diff = np.abs(np.asarray(cf.states)[:, fingers] - src[:, fingers]).sum(axis=1)
        t = int(diff.argmax())
        if diff[t] > best[0]:
            best = (float(diff[t]), cf, t)
    return best
