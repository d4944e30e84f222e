"""A small character plot of a calibration curve: the fitted curve and the measured means."""

from __future__ import annotations

import math

CURVE, POINT, BOTH = "·", "o", "@"


def curve_plot(xs: list[float], measured: list[float], curve, *, width: int = 40, height: int = 8,
               y_label=lambda y: f"{y:.3f}") -> list[str]:
    """Rows of text: ``curve(x)`` drawn across ``width`` columns, ``measured[i]`` at ``xs[i]``.

    The y axis spans the data and the curve; labels of its top and bottom are on the left.
    One measured x gives a flat line at its value.
    """
    if not xs:
        return []
    lo_x, hi_x = min(xs), max(xs)
    span_x = hi_x - lo_x
    columns = [lo_x + span_x * i / max(width - 1, 1) for i in range(width)] if span_x > 0 else [lo_x] * width
    fitted = [float(curve(x)) for x in columns]
    values = [v for v in (*fitted, *measured) if math.isfinite(v)]
    lo_y, hi_y = min(values), max(values)
    if hi_y - lo_y < 1e-12:
        lo_y, hi_y = lo_y - 0.5 * abs(lo_y or 1) * 0.01, hi_y + 0.5 * abs(hi_y or 1) * 0.01
    grid = [[" "] * width for _ in range(height)]

    def row_of(y: float) -> int:
        return round((hi_y - y) / (hi_y - lo_y) * (height - 1))

    for col, y in enumerate(fitted):
        grid[row_of(y)][col] = CURVE
    for x, y in zip(xs, measured):
        col = round((x - lo_x) / span_x * (width - 1)) if span_x > 0 else width // 2
        row = row_of(y)
        grid[row][col] = BOTH if grid[row][col] == CURVE else POINT
    top, bottom = y_label(hi_y), y_label(lo_y)
    pad = max(len(top), len(bottom))
    lines = []
    for i, cells in enumerate(grid):
        label = top if i == 0 else bottom if i == height - 1 else ""
        lines.append(f"{label:>{pad}} |{''.join(cells)}")
    lines.append(f"{'':>{pad}} +{'-' * width}")
    return lines


BARS = " ▁▂▃▄▅▆▇█"


def spark_rows(values, *, low: float, high: float, width: int, height: int = 2) -> list[str]:
    """A history strip: ``values`` (oldest first) in ``width`` columns on a FIXED ``low``-``high`` scale.

    A fixed scale is the point: a temperature holding at its target stays a full bar instead of
    dropping to the floor (an auto-scaled strip of equal values), and +-0.2 C of sensor noise
    stays invisible instead of swinging the strip from floor to ceiling. Longer histories keep
    each column's highest value; shorter ones are drawn at the right, as they arrive.
    """
    values = [float(v) for v in values if v is not None and math.isfinite(v)]
    width, height = max(int(width), 1), max(int(height), 1)
    if len(values) > width:
        edges = [round(i * len(values) / width) for i in range(width + 1)]
        values = [max(values[a:b]) for a, b in zip(edges, edges[1:])]
    span = (high - low) or 1.0
    steps = 8 * height
    levels = [min(max(round((v - low) / span * steps), 0), steps) for v in values]
    levels = [0] * (width - len(levels)) + levels
    rows = []
    for row in reversed(range(height)):
        rows.append("".join(BARS[min(max(level - 8 * row, 0), 8)] for level in levels))
    return rows
