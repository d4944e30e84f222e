"""Joins between pieces: half beams along a cut, their labels, and reading labels back.

The paper splits "the connection elements by the center line" (shrinkage: joined after
triggering, the conformal pieces share their interface lengths; bending: joined before).
So a beam on a cut is printed twice, once in each piece, each time only the half of its
width on that piece's side of the centre line; glued side by side the two halves make the
whole beam again. Joints at the cut's vertices are cut the same way.

Both halves carry the join's number as marks on an extra top layer, read like tally marks:
a bar (two dots long) is five, a dot is one -- the coupons' dots (calibration_coupons) with
bars so that numbers into the tens still fit. Marks go on the passive ends first, a line
width clear of the actuator (the toolpath stage overlaps blocks there); a shrinkage beam's
marks that do not fit there go on its actuator, rastered along the beam like it (a top
layer that shrinks with the layers under it bends nothing). A bending actuator's curve
depends on its layers, so its marks stay on the passive ends. A number that does not fit
whole is not printed (half a number reads as another one); pieces.json and assembly.svg
still have it.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from ..pattern.model import Block, BlockKind, Pattern

BAR_VALUE = 5


def mark_geometry(profile) -> dict[str, float]:
    line = profile.process.line_width_mm
    dot = 2 * line  # as the coupons' dots
    return {"dot": dot, "bar": 2 * dot + line, "gap": line, "margin": line / 2, "clear": line}


def tally(label: int) -> list[str]:
    """A label as marks: bars of five, then dots (13 -> bar bar dot dot dot)."""
    if label < 1:
        raise ValueError("join labels start at 1")
    return ["bar"] * (label // BAR_VALUE) + ["dot"] * (label % BAR_VALUE)


def read_tally(kinds: list[str]) -> int:
    return BAR_VALUE * kinds.count("bar") + kinds.count("dot")


# -- clipping ----------------------------------------------------------------------------------

def clip_half_plane(poly: np.ndarray, p0: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """The part of a polygon where (x - p0) . normal >= 0 (Sutherland-Hodgman, one edge)."""
    d = (poly - p0) @ normal
    out = []
    k = len(poly)
    for i in range(k):
        a, b, da, db = poly[i], poly[(i + 1) % k], d[i], d[(i + 1) % k]
        if da >= 0:
            out.append(a)
        if (da >= 0) != (db >= 0):
            t = da / (da - db)
            out.append(a + t * (b - a))
    return np.asarray(out, dtype=float).reshape(-1, 2)


def _area(poly: np.ndarray) -> float:
    if len(poly) < 3:
        return 0.0
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def inner_normals(flat, cut: np.ndarray) -> np.ndarray:
    """(m, 2): for each cut edge, the unit normal of its centre line pointing into the piece."""
    out = np.zeros((len(flat.edges), 2))
    if not cut.any():
        return out
    from .split import face_edges

    edges_of_faces, side = face_edges(flat.faces)
    # face_edges numbers the faces' own edges; match them to flat.edges by vertex pair.
    n = len(flat.vertices)
    key_flat = {int(min(a, b)) * n + int(max(a, b)): e for e, (a, b) in enumerate(flat.edges)}
    centroid = flat.vertices[flat.faces].mean(axis=1)
    for f, row in enumerate(side):
        for s in row:
            a, b = edges_of_faces[s]
            e = key_flat.get(int(a) * n + int(b))
            if e is None or not cut[e]:
                continue
            p, q = flat.vertices[flat.edges[e, 0]], flat.vertices[flat.edges[e, 1]]
            u = (q - p) / max(np.hypot(*(q - p)), 1e-300)
            nrm = np.array([-u[1], u[0]])
            out[e] = nrm if np.dot(centroid[f] - p, nrm) >= 0 else -nrm
    return out


def halve_cut_beams(pattern: Pattern, cut: np.ndarray, profile) -> Pattern:
    """Keep, of every beam on the cut and of the vertex blocks at its ends, the piece's own half.

    Shrinkage: the half beam is cut into passive | actuator | passive again, by area, as the
    actuate stage cuts a whole beam (actuate.segment_beam), so that its actuator's mean line
    length is the edge's actuator length l: the half shrinks by (1 - alpha) l like a whole
    beam would. Its feasibility is that of the half (its mitres differ from the whole's).
    Bending: the halves are glued before triggering, so each keeps its half of the blocks.
    """
    import shapely
    from shapely.geometry import Polygon

    flat = pattern.flat
    normals = inner_normals(flat, cut)
    W = pattern.beam_width_mm
    shrink = flat.method == "shrinkage"
    cut_vertices = set(np.unique(flat.edges[cut]).tolist()) if cut.any() else set()
    region = {}
    if cut_vertices:
        # Around a cut vertex the piece is its faces there plus the full width of its other beams.
        faces_at: dict[int, list] = {}
        for f in flat.faces:
            for v in f:
                if int(v) in cut_vertices:
                    faces_at.setdefault(int(v), []).append(Polygon(flat.vertices[f]).buffer(0))
        for e, (a, b) in enumerate(flat.edges):
            if cut[e]:
                continue
            for v in (int(a), int(b)):
                if v in cut_vertices:
                    p, q = flat.vertices[a], flat.vertices[b]
                    u = (q - p) / max(np.hypot(*(q - p)), 1e-300)
                    nrm = np.array([-u[1], u[0]]) * (W / 2)
                    faces_at.setdefault(v, []).append(Polygon([p - nrm, q - nrm, q + nrm, p + nrm]))
        region = {v: shapely.union_all(polys) for v, polys in faces_at.items()}
    blocks = []
    for blk in pattern.blocks:
        if blk.edge >= 0 and cut[blk.edge]:
            if shrink:
                continue  # cut again below
            p0 = flat.vertices[flat.edges[blk.edge, 0]]
            poly = clip_half_plane(np.asarray(blk.outline, float), p0, normals[blk.edge])
            if abs(_area(poly)) > 1e-6:
                blocks.append(replace(blk, outline=poly))
        elif blk.vertex >= 0 and blk.vertex in region:
            ring = _clip_to(blk.outline, region[blk.vertex])
            if ring is not None:
                blocks.append(replace(blk, outline=ring))
        else:
            blocks.append(blk)
    feasible, available = pattern.feasible.copy(), pattern.available_mm.copy()
    if shrink and cut.any():
        blocks += _half_shrinkage_beams(pattern, cut, normals, profile, feasible, available)
    return replace(pattern, blocks=blocks, feasible=feasible, available_mm=available)


def _half_shrinkage_beams(pattern, cut, normals, profile, feasible, available) -> list[Block]:
    from ..pattern.actuate import beam_room, passive_end_mm, segment_beam
    from ..pattern.joints import clip_convex, polygon_area

    flat, W, n = pattern.flat, pattern.beam_width_mm, pattern.n_layers
    alpha = float(pattern.params["alpha"])
    geo, _ = beam_room(flat, W, profile)
    p_end = passive_end_mm(profile)
    out = []
    for e in np.flatnonzero(cut):
        p0 = flat.vertices[flat.edges[e, 0]]
        d = flat.vertices[flat.edges[e, 1]] - p0
        u = d / max(np.hypot(*d), 1e-300)
        side = 1.0 if np.dot(normals[e], [-u[1], u[0]]) >= 0 else -1.0
        half = clip_convex(np.asarray(geo.regions[e], float), 0.0, -side, 0.0)  # side * y >= 0
        if polygon_area(half) <= 1e-9:
            continue
        room = max(polygon_area(half) / (W / 2) - 2 * p_end, 0.0)
        available[e] = (1.0 - alpha) * room
        feasible[e] = bool(pattern.required_mm[e] <= available[e] + 1e-9)
        beam, act_poly = segment_beam(int(e), p0, u, half, float(pattern.actuator_length_mm[e]), W / 2, (0, n), p_end)
        if act_poly is not None:
            beam.append(Block(BlockKind.ACTUATOR, act_poly, (0, n), math.atan2(u[1], u[0]), 1.0, int(e)))
        out.extend(beam)
    return out


def _clip_to(outline, region) -> np.ndarray | None:
    import shapely
    from shapely.geometry import Polygon

    clipped = Polygon(outline).buffer(0).intersection(region)
    if clipped.is_empty:
        return None
    if clipped.geom_type != "Polygon":
        parts = [g for g in getattr(clipped, "geoms", []) if g.geom_type == "Polygon"]
        if not parts:
            return None
        clipped = max(parts, key=lambda g: g.area)
    clipped = shapely.simplify(clipped, 1e-9)
    ring = np.asarray(clipped.exterior.coords)[:-1]
    if len(ring) < 3 or clipped.area <= 1e-6:
        return None
    return ring if _area(ring) > 0 else ring[::-1]


# -- labels ------------------------------------------------------------------------------------

def add_labels(pattern: Pattern, labels: dict[int, int], profile) -> tuple[Pattern, dict[int, bool]]:
    """Marks for each cut edge e -> label on one extra top layer; returns the pattern and, per
    edge, whether its marks found room (passive ends first; shrinkage: then the actuator). A
    label that does not fit whole is not printed at all."""
    if not labels:
        return pattern, {}
    flat = pattern.flat
    g = mark_geometry(profile)
    n = pattern.n_layers
    normals = inner_normals(flat, np.isin(np.arange(len(flat.edges)), list(labels)))
    extra, fitted = [], {}
    for e, label in labels.items():
        p0 = flat.vertices[flat.edges[e, 0]]
        p1 = flat.vertices[flat.edges[e, 1]]
        u = (p1 - p0) / max(np.hypot(*(p1 - p0)), 1e-300)
        inward = normals[e]
        across = pattern.beam_width_mm / 4  # the middle of the half beam
        spans = [(s0, s1, near, BlockKind.PASSIVE) for s0, s1, near in _passive_spans(pattern, e, p0, u)]
        if flat.method == "shrinkage":
            # Marks that do not fit the passive ends go on the actuator, rastered along the beam like
            # it: a top layer that shrinks as the layers under it do bends nothing (a bending
            # actuator's curvature depends on its layers, so there the passive ends only).
            spans += [(s0, s1, True, BlockKind.ACTUATOR) for s0, s1 in _actuator_spans(pattern, e, p0, u)]
        marks = tally(label)
        placed = _place_marks(marks, spans, g)
        fitted[e] = len(placed) == len(marks)
        if not fitted[e]:
            placed = []  # a part of a number reads as another number: none rather than that
        for _kind, s0, s1, _under in placed:
            c0, c1 = across - g["dot"] / 2, across + g["dot"] / 2
            a, b = p0 + s0 * u, p0 + s1 * u
            poly = np.array([a + c0 * inward, b + c0 * inward, b + c1 * inward, a + c1 * inward])
            if _area(poly) < 0:
                poly = poly[::-1]
            # Rastered along the beam wherever it lies (over an actuator it shrinks with it); a
            # PASSIVE block of the label layer whatever is under it, so no count of actuators changes.
            extra.append(Block(BlockKind.PASSIVE, poly, (n, n + 1), math.atan2(u[1], u[0]), 1.0, e))
    if not extra:
        return pattern, fitted
    params = dict(pattern.params, label_layer=n)
    return replace(pattern, blocks=list(pattern.blocks) + extra, n_layers=n + 1, params=params), fitted


def _passive_spans(pattern: Pattern, e: int, p0, u) -> list[tuple[float, float, bool]]:
    """(start, stop, actuator_after) along the beam of each full-height passive part of edge e."""
    n = pattern.n_layers
    spans, act = [], []
    for blk in pattern.blocks:
        if blk.edge != e:
            continue
        s = (np.asarray(blk.outline) - p0) @ u
        if blk.kind in (BlockKind.ACTUATOR, BlockKind.CONSTRAINT):
            act.append((float(s.min()), float(s.max())))
        elif blk.kind in (BlockKind.PASSIVE, BlockKind.POROUS) and blk.layers == (0, n):
            spans.append((float(s.min()), float(s.max())))
    out = []
    for s0, s1 in sorted(spans):
        near_act = [a for a in act if abs(a[0] - s1) < 1e-6 or abs(a[1] - s0) < 1e-6]
        out.append((s0, s1, bool(near_act)))
    return out


def _actuator_spans(pattern: Pattern, e: int, p0, u) -> list[tuple[float, float]]:
    n = pattern.n_layers
    out = []
    for blk in pattern.blocks:
        if blk.edge == e and blk.kind == BlockKind.ACTUATOR and blk.layers == (0, n):
            s = (np.asarray(blk.outline) - p0) @ u
            out.append((float(s.min()), float(s.max())))
    return out


def _place_marks(marks: list[str], spans, g) -> list[tuple[str, float, float, BlockKind]]:
    """Marks in order along the spans (passive ends first); each span keeps a margin at its ends
    and a line width more where it meets another kind of block."""
    placed = []
    i = 0
    for s0, s1, near_act, under in spans:
        lo, hi = s0 + g["margin"] + (g["clear"] if near_act else 0.0), s1 - g["margin"] - (g["clear"] if near_act else 0.0)
        pos = lo
        while i < len(marks):
            size = g[marks[i]]
            if pos + size > hi + 1e-9:
                break
            placed.append((marks[i], pos, pos + size, under))
            pos += size + g["gap"]
            i += 1
    return placed


def length_after_mm(pattern: Pattern, e: int, alpha: float | None, width_mm: float) -> float:
    """Beam length after triggering from what is printed: l0 - (1 - alpha) * l, with l the mean
    lengthwise line length of the printed actuator (its area / the beam's width, as the actuate
    stage measures it) for shrinkage; the flat (= arc) length for bending, which bends but
    does not shrink."""
    from ..pattern.joints import polygon_area

    flat = pattern.flat
    l0 = float(flat.flat_length_mm[e])
    if alpha is None:
        return l0
    marks = pattern.params.get("label_layer", pattern.n_layers)  # the label layer is not the beam
    area = sum(abs(polygon_area(np.asarray(b.outline, float))) for b in pattern.blocks
               if b.edge == e and b.kind == BlockKind.ACTUATOR and b.layers[0] < marks)
    return l0 - (1.0 - alpha) * area / width_mm


# -- reading labels back from G-code -------------------------------------------------------------

def top_layer_marks(lines: list[str], z_mm: float, tol_mm: float = 1e-3) -> list[np.ndarray]:
    """Extruded segments printed at height z, grouped into marks (touching segments): each an (k, 2)
    array of segment end points in bed coordinates."""
    from ..fabrication.machine import Machine, parse_line

    machine = Machine()  # the one model of G90/G91, M82/M83, G92, G20/G21 (issue 13)
    pos = machine.pos
    segs = []
    for raw in lines:
        cmd = parse_line(raw)  # every line: a move off the layer still sets where the next one starts
        if cmd is None or machine.apply(cmd.code, cmd.params) or cmd.code not in ("G0", "G1"):
            continue
        x, y = pos["X"], pos["Y"]
        _, _, _, de = machine.move(cmd.params)
        if de > 0 and abs(pos["Z"] - z_mm) < tol_mm and (pos["X"], pos["Y"]) != (x, y):
            segs.append(((x, y), (pos["X"], pos["Y"])))
    return _group(segs)


def _group(segs, join_mm: float = 1.0) -> list[np.ndarray]:
    if not segs:
        return []
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    pts = np.asarray(segs, dtype=float)  # (s, 2, 2)
    ends = pts.reshape(-1, 2)
    tree = cKDTree(ends)
    pairs = tree.query_pairs(join_mm, output_type="ndarray")
    rows = np.r_[pairs[:, 0] // 2, np.arange(len(segs))] if len(pairs) else np.arange(len(segs))
    cols = np.r_[pairs[:, 1] // 2, np.arange(len(segs))] if len(pairs) else np.arange(len(segs))
    g = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(len(segs),) * 2)
    _, lab = connected_components(g, directed=False)
    return [pts[lab == k].reshape(-1, 2) for k in range(int(lab.max()) + 1)]


def read_label(marks: list[np.ndarray], p0: np.ndarray, p1: np.ndarray, profile, half_width_mm: float) -> int:
    """The tally read from the marks lying along the beam p0 -> p1 (bed coordinates): a mark
    longer along the beam than 1.5 dots is a bar."""
    g = mark_geometry(profile)
    d = p1 - p0
    L = float(np.hypot(*d))
    u = d / max(L, 1e-300)
    nrm = np.array([-u[1], u[0]])
    kinds = []
    for m in marks:
        s, t = (m - p0) @ u, (m - p0) @ nrm
        if s.min() >= -1e-6 and s.max() <= L + 1e-6 and np.abs(t).max() <= half_width_mm + 1e-6:
            span = float(s.max() - s.min()) + profile.process.line_width_mm  # bead edges, not centres
            kinds.append("bar" if span > 1.5 * g["dot"] else "dot")
    return read_tally(kinds)
