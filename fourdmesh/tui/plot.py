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
