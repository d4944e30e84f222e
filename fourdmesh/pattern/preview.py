"""``preview.svg``: the flat pattern as the paper's Figure 6e and 6f, in plain SVG text.

Left panel: every beam coloured by what it must do -- the length distortion l0/l1
(shrinkage) or the signed bending angle (bending, convex warm, concave cool). Right
panel: the blocks coloured by kind. Infeasible edges are drawn over both panels in
magenta. A legend and a scale bar sit underneath. The y axis points up, as on the bed.
"""

from __future__ import annotations

import math
from xml.sax.saxutils import escape

import numpy as np

from .model import BlockKind, Pattern

PANEL_PX = 520.0
MARGIN_PX = 24.0
LEGEND_PX = 110.0
INFEASIBLE = "#e7298a"

KIND_COLOUR = {
    BlockKind.PASSIVE: "#a6a6a6",
    BlockKind.ACTUATOR: "#e6550d",
    BlockKind.CONSTRAINT: "#3182bd",
    BlockKind.JOINT: "#31a354",
    BlockKind.POROUS: "#c7e9c0",
}
# Bending actuators are drawn by the side their constraint is on (the outline is shared).
CONVEX_COLOUR = "#d7301f"  # constraint on top
CONCAVE_COLOUR = "#2b8cbe"  # constraint at the bottom

# Sequential ramp for l0/l1 (light to dark) and a diverging one for bend angles.
_SEQUENTIAL = [(0.0, (255, 247, 188)), (0.5, (254, 153, 41)), (1.0, (153, 52, 4))]
_DIVERGING = [(0.0, (33, 102, 172)), (0.5, (220, 220, 220)), (1.0, (178, 24, 43))]


def _ramp(stops, t: float) -> str:
    t = min(max(t, 0.0), 1.0)
    for (t0, c0), (t1, c1) in zip(stops[:-1], stops[1:]):
        if t <= t1:
            f = (t - t0) / (t1 - t0) if t1 > t0 else 0.0
            rgb = [round(a + f * (b - a)) for a, b in zip(c0, c1)]
            return "#%02x%02x%02x" % tuple(rgb)
    return "#%02x%02x%02x" % stops[-1][1]


def nice_length_mm(target_mm: float) -> float:
    """The 1-2-5 round length nearest below ``target_mm`` (for the scale bar)."""
    if target_mm <= 0:
        return 1.0
    exp = math.floor(math.log10(target_mm))
    for m in (5, 2, 1):
        if m * 10**exp <= target_mm:
            return float(m * 10**exp)
    return float(10**exp)


class _Frame:
    """Pattern millimetres -> SVG pixels for one panel (y flipped)."""

    def __init__(self, lo: np.ndarray, hi: np.ndarray, x0_px: float):
        size = np.maximum(hi - lo, 1e-6)
        self.scale = PANEL_PX / float(max(size))
        self.lo, self.hi, self.x0 = lo, hi, x0_px
        self.height_px = float(size[1]) * self.scale

    def pts(self, xy: np.ndarray) -> str:
        x = self.x0 + (xy[:, 0] - self.lo[0]) * self.scale
        y = MARGIN_PX + (self.hi[1] - xy[:, 1]) * self.scale
        return " ".join(f"{a:.2f},{b:.2f}" for a, b in zip(x.tolist(), y.tolist()))  # floats format faster


def edge_values(pattern: Pattern) -> tuple[np.ndarray, str, bool]:
    """What the left panel shows per edge: (values, label, diverging)."""
    flat = pattern.flat
    if flat.method == "bending":
        return np.degrees(flat.bend_angle_rad), "bend angle (deg; + convex, - concave)", True
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = flat.flat_length_mm / np.asarray(flat.target_length_mm, dtype=float)
    return np.nan_to_num(ratio, nan=1.0, posinf=1.0), "length distortion l0/l1", False


def svg_text(pattern: Pattern, *, title: str = "fourdmesh pattern") -> str:
    flat = pattern.flat
    pad = pattern.beam_width_mm
    lo = flat.vertices.min(axis=0) - pad if len(flat.vertices) else np.zeros(2)
    hi = flat.vertices.max(axis=0) + pad if len(flat.vertices) else np.ones(2)
    left = _Frame(lo, hi, MARGIN_PX)
    right = _Frame(lo, hi, 2 * MARGIN_PX + PANEL_PX)
    width = 3 * MARGIN_PX + 2 * PANEL_PX
    height = 2 * MARGIN_PX + left.height_px + LEGEND_PX
    out = [
        f'<svg xmlns="http://www.w3.org/2000/svg" width="{width:.0f}" height="{height:.0f}" '
        f'viewBox="0 0 {width:.2f} {height:.2f}" font-family="sans-serif" font-size="12">',
        f"<title>{escape(title)}</title>",
        f'<rect width="{width:.2f}" height="{height:.2f}" fill="white"/>',
    ]
    values, label, diverging = edge_values(pattern)
    vmin, vmax = _value_range(values, diverging)
    out += _distortion_panel(pattern, left, values, vmin, vmax, diverging)
    out += _blocks_panel(pattern, right)
    out += _infeasible_overlay(pattern, (left, right))
    y_legend = MARGIN_PX + left.height_px + 18
    out += _colour_legend(label, vmin, vmax, diverging, MARGIN_PX, y_legend)
    out += _kind_legend(pattern, right.x0, y_legend)
    out += _scale_bar(left, y_legend + 60)
    out.append("</svg>")
    return "\n".join(out) + "\n"


def _value_range(values: np.ndarray, diverging: bool) -> tuple[float, float]:
    if not len(values):
        return (0.0, 1.0)
    if diverging:
        m = float(np.max(np.abs(values))) or 1.0
        return -m, m
    vmin, vmax = float(values.min()), float(values.max())
    return (vmin, vmax if vmax > vmin else vmin + 1e-3)


def _distortion_panel(pattern, frame, values, vmin, vmax, diverging) -> list[str]:
    flat = pattern.flat
    stops = _DIVERGING if diverging else _SEQUENTIAL
    stroke = max(pattern.beam_width_mm * frame.scale, 1.0)
    out = [f'<g id="distortion" stroke-width="{stroke:.2f}" stroke-linecap="round">']
    for e, (a, b) in enumerate(flat.edges):
        colour = _ramp(stops, (values[e] - vmin) / (vmax - vmin))
        out.append(f'<polyline points="{frame.pts(flat.vertices[[a, b]])}" stroke="{colour}"/>')
    out.append("</g>")
    return out


def _block_colour(block, n_layers: int) -> str | None:
    if block.kind is BlockKind.CONSTRAINT:
        return None  # drawn through its actuator's colour
    if block.kind is BlockKind.ACTUATOR and block.layers != (0, n_layers):
        return CONVEX_COLOUR if block.layers[0] == 0 else CONCAVE_COLOUR
    return KIND_COLOUR[block.kind]


def _blocks_panel(pattern, frame) -> list[str]:
    out = ['<g id="blocks" stroke="#333333" stroke-width="0.3">']
    # Joints first so that beam ends draw over their edges.
    ordered = sorted(pattern.blocks, key=lambda b: b.kind is not BlockKind.JOINT)
    for block in ordered:
        colour = _block_colour(block, pattern.n_layers)
        if colour is not None:
            out.append(f'<polygon points="{frame.pts(block.outline)}" fill="{colour}"/>')
    out.append("</g>")
    return out


def _infeasible_overlay(pattern, frames) -> list[str]:
    bad = pattern.infeasible_edges
    if not len(bad):
        return []
    flat = pattern.flat
    out = [f'<g id="infeasible" stroke="{INFEASIBLE}" fill="none" stroke-dasharray="6,3" stroke-width="2.5">']
    for frame in frames:
        for e in bad:
            a, b = flat.edges[e]
            out.append(f'<polyline points="{frame.pts(flat.vertices[[a, b]])}"><title>edge {int(e)}: '
                       f'needs {pattern.required_mm[e]:.3g}, has {pattern.available_mm[e]:.3g}</title></polyline>')
    out.append("</g>")
    return out


def _colour_legend(label, vmin, vmax, diverging, x, y) -> list[str]:
    stops = _DIVERGING if diverging else _SEQUENTIAL
    out = ['<g id="legend-values">', '<defs><linearGradient id="ramp">']
    for t, rgb in stops:
        out.append(f'<stop offset="{t:.2f}" stop-color="#%02x%02x%02x"/>' % rgb)
    out.append("</linearGradient></defs>")
    out.append(f'<text x="{x:.1f}" y="{y:.1f}">{escape(label)}</text>')
    out.append(f'<rect x="{x:.1f}" y="{y + 6:.1f}" width="240" height="12" fill="url(#ramp)" stroke="#333"/>')
    out.append(f'<text x="{x:.1f}" y="{y + 32:.1f}">{vmin:.3f}</text>')
    out.append(f'<text x="{x + 240:.1f}" y="{y + 32:.1f}" text-anchor="end">{vmax:.3f}</text>')
    out.append("</g>")
    return out


def _kind_legend(pattern, x, y) -> list[str]:
    items = [("passive", KIND_COLOUR[BlockKind.PASSIVE]), ("joint (porous)", KIND_COLOUR[BlockKind.JOINT])]
    if pattern.flat.method == "bending":
        items += [("actuator, constraint on top (convex)", CONVEX_COLOUR),
                  ("actuator, constraint at bottom (concave)", CONCAVE_COLOUR),
                  ("porous passive beam", KIND_COLOUR[BlockKind.POROUS])]
    else:
        items.insert(1, ("actuator", KIND_COLOUR[BlockKind.ACTUATOR]))
    n_bad = len(pattern.infeasible_edges)
    items.append((f"infeasible edge ({n_bad})", INFEASIBLE))
    out = ['<g id="legend-kinds">']
    for i, (name, colour) in enumerate(items):
        cx, cy = x + (i // 4) * 260, y + (i % 4) * 18
        out.append(f'<rect x="{cx:.1f}" y="{cy - 10:.1f}" width="14" height="12" fill="{colour}" stroke="#333"/>')
        out.append(f'<text x="{cx + 20:.1f}" y="{cy:.1f}">{escape(name)}</text>')
    out.append("</g>")
    return out


def _scale_bar(frame, y) -> list[str]:
    length_mm = nice_length_mm(0.25 * PANEL_PX / frame.scale)
    px = length_mm * frame.scale
    x = MARGIN_PX
    label = f"{length_mm / 10:g} cm" if length_mm >= 10 else f"{length_mm:g} mm"
    return [
        '<g id="scale-bar" stroke="black" stroke-width="2">',
        f'<line x1="{x:.1f}" y1="{y:.1f}" x2="{x + px:.2f}" y2="{y:.1f}"/>',
        f'<line x1="{x:.1f}" y1="{y - 5:.1f}" x2="{x:.1f}" y2="{y + 5:.1f}"/>',
        f'<line x1="{x + px:.2f}" y1="{y - 5:.1f}" x2="{x + px:.2f}" y2="{y + 5:.1f}"/>',
        f'<text x="{x + px + 8:.2f}" y="{y + 4:.1f}" stroke="none">{label}</text>',
        "</g>",
    ]
