"""Bar charts for the benchmark pages, drawn with Pillow (a dependency already), written next to them."""

from __future__ import annotations

import itertools
import math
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
    return _save(img, name)


def line_chart(
    name: str,
    title: str,
    xs: Sequence[float],
    series: Sequence[tuple[str, Sequence[float | None], int, str]],
    unit: str,
    note: str = "",
) -> Path:
    """Lines over a logarithmic x axis, one point per x (None leaves it out); each series is (label, values,
    colour index, style), style "solid", "thin" or "dashed" (e.g. the paper's numbers). Writes
    docs/images/<name>.png atomically."""
    if not xs or min(xs) <= 0:
        raise ValueError(f"line_chart {name}: x values must be positive, got {list(xs)}")
    font, small = ImageFont.load_default(size=15), ImageFont.load_default(size=13)
    width, height = 960, 460
    left, right, top, bottom = 70, 300, 48, 70 if note else 50
    values = [v for _, ys, _, _ in series for v in ys if v is not None]
    y_top = max(values, default=0.0) or 1.0
    if unit == "%":
        y_top = 100.0 if y_top > 50 else 10 * math.ceil(y_top / 10)
    lx = [math.log10(x) for x in xs]
    x_lo, x_hi = min(lx), max(lx)
    x_span = (x_hi - x_lo) or 1.0

    def px(i: int) -> float:
        return left + (lx[i] - x_lo) / x_span * (width - left - right)

    def py(v: float) -> float:
        return top + (1 - v / y_top) * (height - top - bottom)

    img = Image.new("RGB", (width, height), "white")
    draw = ImageDraw.Draw(img)
    draw.text((12, 12), title, fill="black", font=font)
    for k in range(6):  # horizontal grid and y labels
        v = y_top * k / 5
        draw.line((left, py(v), width - right, py(v)), fill=(225, 225, 225))
        draw.text((12, py(v) - 7), f"{v:.3g} {unit}", fill=(90, 90, 90), font=small)
    for i, x in enumerate(xs):
        draw.line((px(i), top, px(i), height - bottom), fill=(235, 235, 235))
        draw.text((px(i) - 10, height - bottom + 6), f"{x:g}", fill=(60, 60, 60), font=small)
    for n, (label, ys, colour_index, style) in enumerate(series):
        if style not in ("solid", "thin", "dashed"):
            raise ValueError(f"line_chart {name}: series {label!r} has style {style!r}")
        colour = PALETTE[colour_index % len(PALETTE)]
        dashed, line_width = style == "dashed", 3 if style == "solid" else 1
        points = [(px(i), py(v)) for i, v in enumerate(ys) if v is not None]
        for (x0, y0), (x1, y1) in itertools.pairwise(points):
            if dashed:  # eight dashes a segment
                for k in range(0, 16, 2):
                    a, b = k / 16, (k + 1) / 16
                    draw.line(
                        (x0 + a * (x1 - x0), y0 + a * (y1 - y0), x0 + b * (x1 - x0), y0 + b * (y1 - y0)),
                        fill=colour,
                        width=2,
                    )
            else:
                draw.line((x0, y0, x1, y1), fill=colour, width=line_width)
        for x, y in points:
            draw.ellipse((x - 4, y - 4, x + 4, y + 4), fill=colour)
        ly = top + 8 + n * 22
        x_key = width - right + 16
        for a, b in [(0, 6), (11, 17), (22, 28)] if dashed else [(0, 28)]:  # the key, dashed as its line
            draw.line((x_key + a, ly + 7, x_key + b, ly + 7), fill=colour, width=2 if dashed else line_width)
        draw.text((width - right + 52, ly), label, fill="black", font=small)
    if note:
        draw.text((12, height - 24), note, fill=(90, 90, 90), font=small)
    return _save(img, name)


GREY = (170, 170, 170)


def scatter_panels(
    name: str,
    title: str,
    panels: Sequence[tuple[str, Sequence[tuple[float, float, int | None]]]],
    span: float,
    axes: tuple[str, str],
    note: str = "",
    ring: float | None = None,
    square: float | None = None,
) -> Path:
    """Side-by-side square panels of points (x, y, colour index; None draws grey), each axis from -span
    to +span, a cross at the origin and, given `ring` (`square`), a circle of that radius (a square of that
    half width) around it; one row of up to four panels per line. Writes docs/images/<name>.png
    atomically."""
    font, small = ImageFont.load_default(size=15), ImageFont.load_default(size=13)
    size, pad, top = 230, 34, 56
    cols = min(4, max(1, len(panels)))
    lines = math.ceil(len(panels) / cols)
    texts = [font.getlength(title), small.getlength(note), small.getlength(f"x: {axes[0]}; y: {axes[1]}")]
    width = max(12 + cols * (size + pad + 12), 24 + int(max(texts)))
    height = top + lines * (size + 60) + (24 if note else 4)
    img = Image.new("RGB", (width, height), "white")
    draw = ImageDraw.Draw(img)
    draw.text((12, 12), title, fill="black", font=font)
    draw.text((12, 30), f"x: {axes[0]}; y: {axes[1]}", fill=(60, 60, 60), font=small)
    for i, (label, points) in enumerate(panels):
        x0 = 12 + pad + (i % cols) * (size + pad + 12)
        y0 = top + 20 + (i // cols) * (size + 60)

        def at(x: float, y: float, x0=x0, y0=y0) -> tuple[float, float]:
            clip = lambda v: max(-span, min(span, v))
            return x0 + (clip(x) + span) / (2 * span) * size, y0 + (span - clip(y)) / (2 * span) * size

        draw.text((x0, y0 - 18), label, fill="black", font=small)
        draw.rectangle((x0, y0, x0 + size, y0 + size), outline=(120, 120, 120))
        cx, cy = at(0.0, 0.0)
        draw.line((x0, cy, x0 + size, cy), fill=(225, 225, 225))
        draw.line((cx, y0, cx, y0 + size), fill=(225, 225, 225))
        if ring:
            r = ring / (2 * span) * size
            draw.ellipse((cx - r, cy - r, cx + r, cy + r), outline=(120, 120, 120))
        if square:
            h = square / (2 * span) * size
            draw.rectangle((cx - h, cy - h, cx + h, cy + h), outline=(120, 120, 120))
        for x, y, colour_index in points:
            colour = GREY if colour_index is None else PALETTE[colour_index % len(PALETTE)]
            px, py = at(x, y)
            draw.ellipse((px - 3, py - 3, px + 3, py + 3), fill=colour)
        draw.text((x0, y0 + size + 4), f"{-span:g}", fill=(90, 90, 90), font=small)
        draw.text((x0 + size - 20, y0 + size + 4), f"{span:g}", fill=(90, 90, 90), font=small)
        draw.text((x0 - pad + 2, y0 + 2), f"{span:g}", fill=(90, 90, 90), font=small)
        draw.text((x0 - pad + 2, y0 + size - 14), f"{-span:g}", fill=(90, 90, 90), font=small)
    if note:
        draw.text((12, height - 22), note, fill=(90, 90, 90), font=small)
    return _save(img, name)


def _save(img: Image.Image, name: str) -> Path:
    """docs/images/<name>.png, written whole or not at all."""
    IMAGES.mkdir(parents=True, exist_ok=True)
    path = IMAGES / f"{name}.png"
    tmp = path.with_name(f".{path.name}.partial")
    img.save(tmp, format="PNG")
    os.replace(tmp, path)
    return path
