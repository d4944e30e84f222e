"""Beam ends and vertex blocks: how much of each beam is left to its actuator.

Every edge of a flat mesh is a beam of width W. Where beams meet, each beam keeps the part
of its rectangle on its own side of the bisectors with its two angular neighbours (a mitre),
so no area belongs to two beams and the ends reach as far into the vertex as the angles
between the beams allow. Around the vertex a small core is left to the vertex block:

* more than two beams: a porous JOINT (the paper's joint block, which lets the beams turn out
  of plane). Each beam's end is cut square at ``core_mm`` from the vertex; the joint is the
  polygon between the cuts (its corners lie on the bisectors), at least two raster lines
  across so that its porous grid prints;
* two beams: a solid PASSIVE corner -- the beams meet on their bisector (a mitre) and the
  corner fills the notch on the outside of the bend (the paper has no joint there);
* one beam (a free end): the beam runs to its vertex.

A mitred end is not rectangular: its raster lines along the beam are longer near the axis
than at the sides. What a beam can shrink (or bend) is set by the mean length of its
lengthwise lines, ``area / W``; the actuate stage cuts beams into blocks by area
(:func:`cut_positions`), so a block's figures are its mean length too.

All beam regions are convex: the rectangle intersected with at most three half-planes at
each end (core cut, two bisectors).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .model import FlatMesh

_REFLEX = math.pi - 1e-9  # a gap this wide or wider has no neighbour to mitre against


@dataclass
class BeamGeometry:
    """Per edge: the beam's printable region and how much of it is the beam's own.

    ``regions[e]`` is the CCW convex polygon of beam e in its local frame (x along the edge
    from its first vertex, y to the left), empty (0, 2) for a stub; ``area_mm2`` its area;
    ``mean_length_mm`` = area / W, the mean length of the beam's lengthwise raster lines.
    ``vertex_blocks`` holds (vertex, CCW outline in the pattern frame, valence) for every
    vertex where two or more beams meet and something is left between their ends.
    """

    regions: list[np.ndarray]
    area_mm2: np.ndarray
    mean_length_mm: np.ndarray
    vertex_blocks: list[tuple[int, np.ndarray, int]]
    core_mm: float


def stub_edges(flat: FlatMesh, beam_width_mm: float) -> np.ndarray:
    """Edges shorter than the beam is wide (outline stubs of the bending net): no beam at all.

    They print nothing -- their ends lie within the vertex blocks -- so nothing on them can
    fall short of its target: they are neither actuated nor infeasible.
    """
    return flat.flat_length_mm < beam_width_mm


def half_edges(flat: FlatMesh) -> tuple[np.ndarray, np.ndarray]:
    """Half-edge i < m leaves edges[i,0] toward edges[i,1]; i >= m the reverse."""
    a, b = flat.edges[:, 0], flat.edges[:, 1]
    d = flat.vertices[b] - flat.vertices[a]
    ang = np.arctan2(d[:, 1], d[:, 0])
    return np.r_[a, b], np.r_[ang, np.mod(ang + 2 * math.pi, 2 * math.pi) - math.pi]


def stars(flat: FlatMesh, stub: np.ndarray):
    """Half-edges of real beams grouped by vertex, in CCW order: (vertex, angle, order, count)."""
    he_vertex, he_angle = half_edges(flat)
    keep = np.flatnonzero(~np.r_[stub, stub])
    order = keep[np.lexsort((he_angle[keep], he_vertex[keep]))]
    _, count = np.unique(he_vertex[order], return_counts=True)
    return he_vertex, he_angle, order, count


def half_edge_gaps(flat: FlatMesh, stub: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(2m,) CCW gap to the left neighbour, CW gap to the right one, and the vertex's valence.

    A lone beam (valence 1) gets gaps of a full turn; stubs get NaN.
    """
    m = len(flat.edges)
    he_vertex, he_angle, order, count = stars(flat, stub)
    gap_l, gap_r, val = np.full(2 * m, np.nan), np.full(2 * m, np.nan), np.zeros(2 * m, dtype=int)
    if not len(order):
        return gap_l, gap_r, val
    start = np.r_[0, np.cumsum(count)[:-1]]
    group_start = np.repeat(start, count)
    size = np.repeat(count, count)
    pos = np.arange(len(order)) - group_start
    nxt = group_start + (pos + 1) % size
    prv = group_start + (pos - 1) % size
    a = he_angle[order]
    gl = np.mod(a[nxt] - a, 2 * math.pi)
    gr = np.mod(a - a[prv], 2 * math.pi)
    gl[size == 1] = gr[size == 1] = 2 * math.pi
    gap_l[order], gap_r[order], val[order] = gl, gr, size
    return gap_l, gap_r, val


def joint_core_mm(profile) -> float:
    """Where a joint cuts its beams: two line widths from the vertex, so that the porous
    joint between the cuts is at least a grid of a line each way (at 50 % infill)."""
    return 2.0 * float(profile.process.line_width_mm)


def _end_planes(l0: float, t: float, gap_l: float, gap_r: float, at_start: bool, half: float):
    """Half-planes (nx, ny, c): nx*x + ny*y <= c for one beam end, in the beam's frame."""
    planes = []
    if at_start:
        planes.append((-1.0, 0.0, -t))  # x >= t
        if gap_l < _REFLEX:  # left neighbour: y <= x tan(gl/2)
            planes.append((-math.sin(gap_l / 2), math.cos(gap_l / 2), 0.0))
        if gap_r < _REFLEX:  # right neighbour: y >= -x tan(gr/2)
            planes.append((-math.sin(gap_r / 2), -math.cos(gap_r / 2), 0.0))
    else:
        # The reversed half-edge: x' = l0 - x, y' = -y; its left is the forward beam's right.
        planes.append((1.0, 0.0, l0 - t))
        if gap_l < _REFLEX:  # -y <= (l0 - x) tan(gl/2)
            s, c = math.sin(gap_l / 2), math.cos(gap_l / 2)
            planes.append((s, -c, s * l0))
        if gap_r < _REFLEX:  # y <= (l0 - x) tan(gr/2)
            s, c = math.sin(gap_r / 2), math.cos(gap_r / 2)
            planes.append((s, c, s * l0))
    return planes


def clip_convex(poly: np.ndarray, nx: float, ny: float, c: float) -> np.ndarray:
    """Sutherland-Hodgman: the part of convex CCW ``poly`` where nx*x + ny*y <= c."""
    if not len(poly):
        return poly
    d = poly @ np.array([nx, ny]) - c
    inside = d <= 1e-12
    if inside.all():
        return poly
    if not inside.any():
        return np.zeros((0, 2))
    out = []
    n = len(poly)
    pts, dl, ins = poly.tolist(), d.tolist(), inside.tolist()  # Python floats: a few vertices, no numpy per step
    for i in range(n):
        j = (i + 1) % n
        if ins[i]:
            out.append(pts[i])
        if ins[i] != ins[j]:
            s = dl[i] / (dl[i] - dl[j])
            (xi, yi), (xj, yj) = pts[i], pts[j]
            out.append([xi + s * (xj - xi), yi + s * (yj - yi)])
    # A vertex closer than 1e-10 to the one before it goes: np.linalg.norm's sqrt(dx*dx + dy*dy)
    # in Python floats (the same numbers; numpy per call cost more than the clip).
    kept, (px, py) = [], out[-1]
    for q in out:
        dx, dy = q[0] - px, q[1] - py
        if math.sqrt(dx * dx + dy * dy) > 1e-10:
            kept.append(q)
        px, py = q
    return np.array(kept) if len(kept) >= 3 else np.zeros((0, 2))


def _next(a: np.ndarray) -> np.ndarray:  # np.roll(a, -1, axis=0) without its overhead (small arrays, hot loop)
    return np.concatenate([a[1:], a[:1]])


def _prev(a: np.ndarray) -> np.ndarray:
    return np.concatenate([a[-1:], a[:-1]])


def polygon_area(poly: np.ndarray) -> float:
    n = len(poly)
    if n < 3:
        return 0.0
    if n >= 8:
        x, y = poly[:, 0], poly[:, 1]
        return 0.5 * float(np.sum(x * _next(y) - _next(x) * y))
    # Fewer than 8 terms: numpy sums them one after the other, as this loop does (the same
    # number; numpy's calls cost more than the sum of a block's few corners).
    pts = poly.tolist()
    (xa, ya), (xb, yb) = pts[0], pts[1]
    total = xa * yb - xb * ya
    for xa, ya in pts[2:] + pts[:1]:
        total += xb * ya - xa * yb
        xb, yb = xa, ya
    return 0.5 * total


def _end_profile(t: float, gap_l: float, gap_r: float, half: float) -> tuple[list, float]:
    """One mitred end in its own frame (x from the vertex, y to the left of the beam leaving it):
    the boundary points from the right side (y = -half) to the left (y = +half), and the area
    between x = 0 and that boundary (what the end takes from the beam's rectangle)."""
    pts, lost = [], 0.0
    for side, gap in ((-1.0, gap_r), (1.0, gap_l)):
        y0 = math.inf if gap >= _REFLEX else t * math.tan(gap / 2)
        if y0 >= half:  # the core cut reaches the side before the bisector does: a square end
            part, lost = [(t, side * half)], lost + t * half
        else:  # along the bisector (x = |y| / tan(gap/2)) out to the side
            k = 1.0 / math.tan(gap / 2)
            part, lost = [(t, side * y0), (half * k, side * half)], lost + t * y0 + k * (half ** 2 - y0 ** 2) / 2
        pts += part[::-1] if side < 0 else part
    return pts, lost


def beam_geometry(flat: FlatMesh, beam_width_mm: float, core_mm: float, *, blocks: bool = True) -> BeamGeometry:
    """Every beam's mitred region and (``blocks``) the blocks left at the vertices (module doc)."""
    m = len(flat.edges)
    stub = stub_edges(flat, beam_width_mm)
    gap_l, gap_r, val = half_edge_gaps(flat, stub)
    l0 = flat.flat_length_mm
    half = beam_width_mm / 2
    core = np.where(val >= 3, core_mm, 0.0)  # valence 2 meets on the bisector; 1 runs to its vertex
    regions, area = [], np.zeros(m)
    for e in range(m):
        if stub[e]:
            regions.append(np.zeros((0, 2)))
            continue
        p0, lost0 = _end_profile(core[e], gap_l[e], gap_r[e], half)
        p1, lost1 = _end_profile(core[m + e], gap_l[m + e], gap_r[m + e], half)
        reach0, reach1 = max(x for x, _ in p0), max(x for x, _ in p1)
        if reach0 + reach1 <= l0[e]:
            # The ends do not meet: end 1 (x' = l0 - x, y' = -y) up the right side, end 0 back down.
            poly = np.array([(l0[e] - x, -y) for x, y in p1[::-1]] + p0[::-1])
            regions.append(_dedupe(poly))
            area[e] = beam_width_mm * l0[e] - lost0 - lost1
            continue
        # A short beam between crowded neighbours: the half-planes of both ends at once.
        poly = np.array([[0.0, -half], [l0[e], -half], [l0[e], half], [0.0, half]])
        planes = (_end_planes(l0[e], core[e], gap_l[e], gap_r[e], True, half)
                  + _end_planes(l0[e], core[m + e], gap_l[m + e], gap_r[m + e], False, half))
        for nx, ny, c in planes:
            poly = clip_convex(poly, nx, ny, c)
        regions.append(poly)
        area[e] = polygon_area(poly)
    vertex = _vertex_blocks(flat, stub, core, gap_l, gap_r, beam_width_mm) if blocks else []
    return BeamGeometry(regions, area, area / beam_width_mm, vertex, float(core_mm))


def _dedupe(poly: np.ndarray) -> np.ndarray:
    keep = np.linalg.norm(poly - _prev(poly), axis=1) > 1e-10
    return poly[keep]


def _vertex_blocks(flat, stub, core, gap_l, gap_r, width_mm) -> list[tuple[int, np.ndarray, int]]:
    he_vertex, he_angle, order, count = stars(flat, stub)
    half = width_mm / 2
    out = []
    bounds = np.r_[0, np.cumsum(count)]
    for lo, hi in zip(bounds[:-1], bounds[1:]):
        if hi - lo < 2:
            continue
        hes = order[lo:hi]
        v = int(he_vertex[hes[0]])
        c = flat.vertices[v]
        pts = []
        k = len(hes)
        for i, h in enumerate(hes):
            u = np.array([math.cos(he_angle[h]), math.sin(he_angle[h])])
            n = np.array([-u[1], u[0]])
            t = core[h]
            yr = -half if gap_r[h] >= _REFLEX else -min(half, t * math.tan(gap_r[h] / 2))
            yl = half if gap_l[h] >= _REFLEX else min(half, t * math.tan(gap_l[h] / 2))
            pts += [c + t * u + yr * n, c + t * u + yl * n]
            if gap_l[h] >= _REFLEX:  # nothing across: run back through the side lines at the vertex
                h2 = hes[(i + 1) % k]
                u2 = np.array([math.cos(he_angle[h2]), math.sin(he_angle[h2])])
                pts += [c + half * n, c - half * np.array([-u2[1], u2[0]])]
        poly = _simple_polygon(np.array(pts))
        if poly is not None and polygon_area(poly) > 1e-6 * width_mm ** 2:
            out.append((v, poly, k))
    return out


def _simple_polygon(pts: np.ndarray) -> np.ndarray | None:
    keep = np.linalg.norm(pts - _prev(pts), axis=1) > 1e-9
    pts = pts[keep]
    if len(pts) < 3:
        return None
    from shapely.geometry import Polygon
    from shapely.validation import make_valid

    poly = Polygon(pts)
    if not poly.is_valid:
        # Beams crowding a vertex (nearly parallel neighbours) can fold the outline: keep the
        # largest simple piece (such edges are infeasible anyway; the block stays local).
        fixed = make_valid(poly)
        parts = [g for g in getattr(fixed, "geoms", [fixed]) if g.geom_type == "Polygon"]
        if not parts:
            return None
        poly = max(parts, key=lambda g: g.area)
    ring = np.asarray(poly.exterior.coords)[:-1]
    return ring if polygon_area(ring) > 0 else ring[::-1].copy()


# -- cutting a beam into blocks ---------------------------------------------------------

def area_profile(poly: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(xs, width at xs, area left of xs) of a convex polygon, xs its vertices' x sorted."""
    xs = np.unique(poly[:, 0])
    p, q = poly, _next(poly)
    lo, hi = np.minimum(p[:, 0], q[:, 0]), np.maximum(p[:, 0], q[:, 0])
    X = xs[:, None]
    on = (lo[None, :] <= X + 1e-12) & (X - 1e-12 <= hi[None, :])
    dx = q[:, 0] - p[:, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(np.abs(dx) > 1e-12, (X - p[:, 0]) / dx, 0.0)
    y = p[:, 1] + np.clip(s, 0, 1) * (q[:, 1] - p[:, 1])
    yq = np.where(np.abs(dx) > 1e-12, y, q[:, 1][None, :].repeat(len(xs), 0))
    top = np.max(np.where(on, np.maximum(y, yq), -np.inf), axis=1)
    bot = np.min(np.where(on, np.minimum(y, yq), np.inf), axis=1)
    w = np.maximum(top - bot, 0.0)
    if len(xs) > 1:  # at the extremes the width is the limit from inside
        w[0], w[-1] = _width_near(poly, xs[0], xs[1]), _width_near(poly, xs[-1], xs[-2])
    cum = np.r_[0.0, np.cumsum(0.5 * (w[1:] + w[:-1]) * np.diff(xs))]
    return xs, w, cum


def _width_near(poly: np.ndarray, x: float, toward: float) -> float:
    """Width of the polygon just inside its extreme x (a vertical side or a point)."""
    eps = 1e-9 * max(1.0, abs(toward - x))
    xi = x + math.copysign(eps, toward - x)
    p, q = poly, _next(poly)
    lo, hi = np.minimum(p[:, 0], q[:, 0]), np.maximum(p[:, 0], q[:, 0])
    on = (lo < xi) & (xi < hi)
    if not on.any():
        return 0.0
    s = (xi - p[on, 0]) / (q[on, 0] - p[on, 0])
    y = p[on, 1] + s * (q[on, 1] - p[on, 1])
    return float(y.max() - y.min())


def cut_positions(poly: np.ndarray, areas) -> np.ndarray:
    """x positions where the area of ``poly`` left of x equals each of ``areas`` (clipped)."""
    xs, w, cum = area_profile(poly)
    areas = np.clip(np.asarray(areas, dtype=float), 0.0, cum[-1])
    k = np.clip(np.searchsorted(cum, areas, side="right") - 1, 0, len(xs) - 2)
    dx = xs[k + 1] - xs[k]
    slope = (w[k + 1] - w[k]) / np.where(dx > 0, dx, 1.0)
    rest = areas - cum[k]
    # rest = w_k s + slope s^2 / 2, s in [0, dx]
    with np.errstate(divide="ignore", invalid="ignore"):
        disc = np.sqrt(np.maximum(w[k] ** 2 + 2 * slope * rest, 0.0))
        s_quad = 2 * rest / (w[k] + disc)  # the stable root
    s = np.where(w[k] + disc > 0, s_quad, 0.0)
    return xs[k] + np.clip(s, 0.0, dx)


def slab(poly: np.ndarray, x0: float, x1: float) -> np.ndarray:
    """The part of convex ``poly`` with x0 <= x <= x1."""
    return clip_convex(clip_convex(poly, -1.0, 0.0, -x0), 1.0, 0.0, x1)


def to_pattern(poly: np.ndarray, p0: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Beam frame -> pattern frame (rotation keeps CCW)."""
    n = np.array([-u[1], u[0]])
    return p0 + poly[:, :1] * u + poly[:, 1:2] * n
