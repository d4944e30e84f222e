"""Where a part goes on the bed: its orientation, its extent, whether it fits, and the move there.

One home for what the design (before toolpaths, to refuse early) and the G-code stage (after
toolpaths, exactly) both need:

* :func:`orient_for_bed` -- the turn of a flat mesh that leaves the most room on the bed;
* :func:`part_extent` -- the printed material's box (bead edges, not centres);
* :func:`refuse_oversize` (from the pattern's blocks, a lower bound) and :func:`check_fits`
  (from the exact extent) -- one wording for "too large for this printer";
* :func:`check_on_bed` -- placed toolpaths must lie on the bed;
* :func:`translate` and :func:`place_on_bed` -- the move that centres the part.

Packing several parts on one bed (issue 10) belongs here too, next to these.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from ..errors import UserError
from ..pattern.model import FlatMesh, Layer, Pattern, ToolPath, Toolpaths

Extent = tuple[float, float, float, float, float]  # xmin, ymin, xmax, ymax, top z (mm)


def orient_for_bed(flat: FlatMesh, profile, margin_mm: float) -> tuple[FlatMesh, float]:
    """Turn the flat mesh in its plane so that it fits the bed best (the flattening's
    orientation is arbitrary): the rotation whose bounding box, grown by ``margin_mm``, leaves
    the most room on the printable area -- the long side along the bed's long side.

    Candidates are the convex hull's edge directions (the minimum-area box has a side along
    one) and their quarter turns. Returns the turned mesh and the angle in radians.
    """
    from scipy.spatial import ConvexHull, QhullError

    v = flat.vertices
    if len(v) < 3:
        return flat, 0.0
    try:
        hull = v[ConvexHull(v).vertices]
    except QhullError:  # all points on a line: any direction of that line will do
        hull = v
    d = np.roll(hull, -1, axis=0) - hull
    base = np.arctan2(d[:, 1], d[:, 0])
    angles = np.r_[0.0, base, base + math.pi / 2]
    x0, y0, x1, y1 = profile.printable_xy_mm
    room = np.empty(len(angles))
    for i, a in enumerate(angles):
        c, s_ = math.cos(-a), math.sin(-a)
        px = hull[:, 0] * c - hull[:, 1] * s_
        py = hull[:, 0] * s_ + hull[:, 1] * c
        w, h = np.ptp(px) + 2 * margin_mm, np.ptp(py) + 2 * margin_mm
        room[i] = min((x1 - x0) - w, (y1 - y0) - h)  # > 0: fits, with that much to spare
    best = float(angles[int(np.argmax(room + 1e-9 * (angles == 0)))])
    if abs(best) < 1e-12:
        return flat, 0.0
    c, s_ = math.cos(-best), math.sin(-best)
    rot = np.array([[c, -s_], [s_, c]])
    return replace(flat, vertices=v @ rot.T), -best


def _distinct_paths(toolpaths: Toolpaths) -> tuple[dict[int, ToolPath], float]:
    """The distinct printed paths (layers share ToolPath objects) and the top printed layer's z."""
    unique: dict[int, ToolPath] = {}
    top = -math.inf
    seen: dict[tuple, bool] = {}  # layers with the same paths print (or not) alike
    for layer in toolpaths.layers:
        key = tuple(map(id, layer.paths))
        printed = seen.get(key)
        if printed is None:
            printed = False
            for path in layer.paths:
                if path.extrude and len(path.points):
                    unique.setdefault(id(path), path)
                    printed = True
            seen[key] = printed
        if printed:
            top = max(top, layer.z_mm)
    return unique, top


def part_extent(toolpaths: Toolpaths) -> Extent:
    """(xmin, ymin, xmax, ymax, top z) of the printed material (bead edges, not centres).

    Each distinct path is measured once. Refuses (UserError) a pattern with nothing to print
    or with a point that is not a finite number.
    """
    return _extent_of(*_distinct_paths(toolpaths))


def _extent_of(unique: dict[int, ToolPath], top: float) -> Extent:
    if not unique:
        raise UserError("the pattern has nothing to print (no extrusion paths)")
    paths = list(unique.values())
    pts = np.concatenate([np.asarray(p.points, dtype=float).reshape(-1, 2) for p in paths])
    if not np.isfinite(pts).all():
        raise UserError("the toolpaths have a point that is not a finite number; the pattern is broken (rebuild it)")
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    half = max(0.0, max(p.width_mm for p in paths) / 2)
    return lo[0] - half, lo[1] - half, hi[0] + half, hi[1] + half, max(top, 0.0)


def bed_extent(toolpaths: Toolpaths) -> list[float]:
    """[xmin, ymin, xmax, ymax] of :func:`part_extent` as plain floats; zeros for nothing printed."""
    unique, top = _distinct_paths(toolpaths)
    if not unique:
        return [0.0, 0.0, 0.0, 0.0]
    return [float(v) for v in _extent_of(unique, top)[:4]]


def _too_large(size_x: float, size_y: float, profile, *, about: bool) -> UserError:
    px0, py0, px1, py1 = profile.printable_xy_mm
    if about:
        return UserError(
            f"the pattern is about {size_x:.0f} x {size_y:.0f} mm but {profile.name} prints at most "
            f"{px1 - px0:g} x {py1 - py0:g} mm (bed less a {profile.bed_margin_mm:g} mm margin); let `design` cut it "
            "into pieces (drop --pieces 1; --max-piece WxH sets their size), design a smaller surface (check --units) "
            "or use a larger printer")
    return UserError(
        f"the pattern is {size_x:.1f} x {size_y:.1f} mm but {profile.name} prints at most "
        f"{px1 - px0:g} x {py1 - py0:g} mm (bed {profile.build_volume.x_mm:g} x {profile.build_volume.y_mm:g} mm "
        f"less a {profile.bed_margin_mm:g} mm margin); let `design` cut it into pieces (drop --pieces 1; "
        f"--max-piece WxH sets their size), design a smaller surface or use a larger printer")


def fits(size_x: float, size_y: float, profile, *, tolerance_mm: float = 0.0) -> bool:
    """Whether a part of this size fits the printable area as it lies (no turning)."""
    px0, py0, px1, py1 = profile.printable_xy_mm
    return size_x <= px1 - px0 + tolerance_mm and size_y <= py1 - py0 + tolerance_mm


def refuse_oversize(pattern: Pattern, profile) -> None:
    """Refuse a pattern that cannot fit the bed before its toolpaths are planned (the slow part).

    Beads lie inside their blocks, so the blocks' extent less a line width per side bounds
    the part from below; :func:`check_fits` checks the exact bead extent afterwards.
    """
    if not pattern.blocks:
        return
    pts = np.vstack([b.outline for b in pattern.blocks])
    slack_mm = 2 * profile.process.line_width_mm
    size_x, size_y = np.ptp(pts[:, 0]) - slack_mm, np.ptp(pts[:, 1]) - slack_mm
    if not fits(size_x, size_y, profile):
        raise _too_large(size_x, size_y, profile, about=True)


def check_fits(extent: Extent, profile) -> None:
    """Refuse a part (by its exact extent) larger than the printable area or too high."""
    x0, y0, x1, y1, top = extent
    if not fits(x1 - x0, y1 - y0, profile, tolerance_mm=1e-9):
        raise _too_large(x1 - x0, y1 - y0, profile, about=False)
    if top + profile.process.z_hop_mm > profile.build_volume.z_mm:
        raise UserError(
            f"the pattern is {top:.2f} mm high but {profile.name} reaches only {profile.build_volume.z_mm:g} mm"
        )


def check_on_bed(extent: Extent, profile) -> None:
    """Refuse toolpaths that do not lie on the bed (not placed, or placed for another printer)."""
    v = profile.build_volume
    if extent[0] < 0 or extent[1] < 0 or extent[2] > v.x_mm or extent[3] > v.y_mm:
        raise UserError(
            f"the toolpaths lie at x {extent[0]:.1f}..{extent[2]:.1f}, y {extent[1]:.1f}..{extent[3]:.1f} mm, "
            f"not on the {v.x_mm:g} x {v.y_mm:g} mm bed; place them with placement.place_on_bed first"
        )


def centre_shift(extent: Extent, profile) -> np.ndarray:
    """The (dx, dy) that centres a part of this extent on the printable area."""
    x0, y0, x1, y1, _ = extent
    px0, py0, px1, py1 = profile.printable_xy_mm
    return np.array([(px0 + px1) / 2 - (x0 + x1) / 2, (py0 + py1) / 2 - (y0 + y1) / 2])


def translate(toolpaths: Toolpaths, shift) -> Toolpaths:
    """The toolpaths moved by ``shift`` (dx, dy), keeping their sharing: layers that shared
    ToolPath objects (often all of them) share the moved ones, each path moved once."""
    shift = np.asarray(shift, dtype=float)
    keys = [tuple(map(id, layer.paths)) for layer in toolpaths.layers]
    first = {}
    for key, layer in zip(keys, toolpaths.layers):
        first.setdefault(key, layer)
    unique = {id(p): p for layer in first.values() for p in layer.paths}
    olds = list(unique.values())
    sizes = np.fromiter((len(p.points) for p in olds), np.int64, len(olds))
    flat = np.concatenate([np.asarray(p.points, dtype=float).reshape(-1, 2) for p in olds] or [np.zeros((0, 2))])
    moved_points = flat + shift  # one addition for all paths
    ends = np.cumsum(sizes).tolist()
    pieces = [moved_points[a:b] for a, b in zip([0] + ends[:-1], ends)]  # np.split's views, without its overhead
    moved = {i: ToolPath(pts, p.kind, p.width_mm, p.extrude) for i, p, pts in zip(unique, olds, pieces)}
    lists = {key: [moved[i] for i in key] for key in first}
    return Toolpaths([Layer(l.index, l.z_mm, l.height_mm, list(lists[key])) for key, l in zip(keys, toolpaths.layers)])


def place_on_bed(toolpaths: Toolpaths, profile) -> Toolpaths:
    """Centre the part inside the bed margin; refuse a part larger than the printable area."""
    extent = part_extent(toolpaths)
    check_fits(extent, profile)
    return translate(toolpaths, centre_shift(extent, profile))


def pack_on_beds(sizes, profile, *, gap_mm: float) -> list[tuple[int, float, float]]:
    """Parts of extent (w, h) on as few beds as a shelf packing finds: per part (bed index from 0,
    x, y) of its extent's lower-left corner on the printable area, ``gap_mm`` apart.

    First fit, tallest first: each bed is filled in shelves along x; a part goes on the first
    shelf (of any bed) with room, else on a new shelf, else on a new bed. Parts are not turned
    (they come turned for the bed). A part larger than the printable area is refused.
    """
    px0, py0, px1, py1 = profile.printable_xy_mm
    W, H = px1 - px0, py1 - py0
    order = sorted(range(len(sizes)), key=lambda i: (-sizes[i][1], -sizes[i][0], i))
    beds: list[list[list[float]]] = []  # per bed: shelves [y, height, x used]
    out: list[tuple[int, float, float] | None] = [None] * len(sizes)
    for i in order:
        w, h = (float(v) for v in sizes[i])
        if w > W + 1e-9 or h > H + 1e-9:
            raise _too_large(w, h, profile, about=False)
        placed = False
        for b, shelves in enumerate(beds):
            for shelf in shelves:
                if h <= shelf[1] + 1e-9 and shelf[2] + w <= W + 1e-9:
                    out[i] = (b, px0 + shelf[2], py0 + shelf[0])
                    shelf[2] += w + gap_mm
                    placed = True
                    break
            if not placed:
                top = shelves[-1][0] + shelves[-1][1] + gap_mm
                if top + h <= H + 1e-9:
                    shelves.append([top, h, w + gap_mm])
                    out[i] = (b, px0, py0 + top)
                    placed = True
            if placed:
                break
        if not placed:
            beds.append([[0.0, h, w + gap_mm]])
            out[i] = (len(beds) - 1, px0, py0)
    return out  # type: ignore[return-value]
