"""Joins between pieces: half beams along a cut, and their lengths after triggering.

The paper splits "the connection elements by the center line" (shrinkage: joined after
triggering, the conformal pieces share their interface lengths; bending: joined before).
So a beam on a cut is printed twice, once in each piece, each time only the half of its
width on that piece's side of the centre line; glued side by side the two halves make the
whole beam again. Joints at the cut's vertices are cut the same way.

Both halves carry the join's number (:mod:`fourdmesh.pieces.labels`).
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from ..pattern.model import Block, BlockKind, Pattern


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
