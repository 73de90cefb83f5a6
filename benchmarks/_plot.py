"""Bar charts for the benchmark pages, drawn with Pillow (a dependency already), written next to them."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

from PIL import Image, ImageDraw, ImageFont

IMAGES = Path(__file__).resolve().parent.parent / "docs" / "images"
PALETTE = ((76, 114, 176), (221, 132, 82), (85, 168, 104), (196, 78, 82), (129, 114, 179), (147, 120, 96))


def bar_chart(
    name: str,
    title: str,
    groups: Sequence[tuple[str, Sequence[tuple[str, float]]]],
    unit: str | Sequence[str],
    note: str = "",
) -> Path:
    """Horizontal bars, one block per group (label, [(bar label, value), ...]), bar colours by position
    within a group; writes docs/images/<name>.png atomically and returns its path. One `unit` puts every
    group on one scale; a unit per group gives each group its own scale (for different quantities)."""
    units = [unit] * len(groups) if isinstance(unit, str) else list(unit)
    if len(units) != len(groups):
        raise ValueError(f"{len(units)} units for {len(groups)} groups")
    font, small = ImageFont.load_default(size=15), ImageFont.load_default(size=13)
    bar_h, gap, right, top = 18, 4, 110, 48
    longest = max((small.getlength(label) for _, bars in groups for label, _ in bars), default=0)
    left = max(290, 32 + int(longest) + 12)
    rows = sum(len(bars) for _, bars in groups)
    height = top + rows * (bar_h + gap) + len(groups) * 26 + (40 if note else 20)
    width = 960
    span = width - left - right

    def top_value(bars: Sequence[tuple[str, float]]) -> float:
        return max((v for _, v in bars), default=0.0) or 1.0

    shared = top_value([b for _, bars in groups for b in bars]) if isinstance(unit, str) else None
    img = Image.new("RGB", (width, height), "white")
    draw = ImageDraw.Draw(img)
    draw.text((12, 12), title, fill="black", font=font)
    y = top
    for (group, bars), group_unit in zip(groups, units, strict=True):
        scale = span / (shared or top_value(bars))
        draw.text((12, y), group, fill="black", font=font)
        y += 24
        for i, (label, value) in enumerate(bars):
            draw.text((32, y + 2), label, fill=(60, 60, 60), font=small)
            x1 = left + max(1, round(value * scale))
            draw.rectangle((left, y, x1, y + bar_h), fill=PALETTE[i % len(PALETTE)])
            text = f"{value:,.0f}" if abs(value) >= 100 else f"{value:.3g}"
            draw.text((x1 + 6, y + 2), f"{text} {group_unit}", fill="black", font=small)
            y += bar_h + gap
        y += 2
    draw.line((left, top, left, y), fill=(120, 120, 120))
    if note:
        draw.text((12, y + 10), note, fill=(90, 90, 90), font=small)
    IMAGES.mkdir(parents=True, exist_ok=True)
    path = IMAGES / f"{name}.png"
    tmp = path.with_name(f".{path.name}.partial")
    img.save(tmp, format="PNG")
    os.replace(tmp, path)
    return path
