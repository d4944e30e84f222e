"""Actuator segmentation: a FlatMesh becomes a Pattern of blocks (paper, Step 3 of both methods).

Every edge of the flat mesh is a beam of width W. A beam is cut along its axis into
``passive | actuator | passive`` with the actuator centred between the beam's two ends;
a vertex where more than two beams meet carries a porous joint block, and the beam ends
stop where the joint begins.

* Shrinkage (paper, "Shrinkage Actuator Segmentation"): the actuator's printed length is
  ``l = (l0 - l1) / (1 - alpha)`` so that after triggering the beam is
  ``l0 - (1 - alpha) * l == l1`` long.
* Bending (paper, "Bending actuator segmentation"): ``l = |theta_b| / theta``; the actuator
  spans the chosen number of actuator layers and a constraint block (perpendicular raster)
  fills the other layers -- on top for a convex bend, at the bottom for a concave one.

An edge whose actuator does not fit between its ends, keeping a minimum passive length at
each end, is infeasible; its figures are recorded so that the report can say by how much.
"""

from __future__ import annotations

import math

import numpy as np

from .pattern import Block, BlockKind, FlatMesh, Pattern

# A passive end must be at least this long (and at least two raster lines): its lines run
# across the beam, so it is the solid anchor the actuator's lengthwise lines start and end
# in. Thinner than two lines it cannot be rastered as a block of its own at all once the
# toolpath stage's block overlap is taken off, and the actuator would pull on the porous
# joint directly.
MIN_PASSIVE_MM = 2.0

# Bends smaller than this are left to a porous passive beam (bending method): the paper
# lets porous units and the material's plasticity absorb small deviations, and an actuator
# for 0.5 degrees would be shorter than a few raster lines at the weakest calibration point.
MIN_BEND_RAD = math.radians(0.5)

# A beam too short to hold any actuator between its joints (an outline stub of the bending
# net) is in effect part of its joints, which the paper takes to rotate freely: a bend up to
# this much is left to them (a porous beam, reported as absorbed), a larger one is infeasible.
MAX_JOINT_ABSORBED_RAD = math.radians(2.0)

# Joint blocks are rastered at this angle (their porosity, not their direction, matters).
JOINT_RASTER_RAD = math.pi / 4


def min_passive_mm(profile) -> float:
    return max(MIN_PASSIVE_MM, 2.0 * profile.process.line_width_mm)


def n_layers_for(beam_height_mm: float, layer_height_mm: float) -> int:
    if layer_height_mm <= 0 or beam_height_mm <= 0:
        from .errors import UserError

        raise UserError(
            f"beam height {beam_height_mm:g} mm / layer height {layer_height_mm:g} mm: both must be positive"
        )
    return max(1, int(round(beam_height_mm / layer_height_mm)))


# -- joints -------------------------------------------------------------------

def stub_edges(flat: FlatMesh, beam_width_mm: float) -> np.ndarray:
    """Edges shorter than the beam is wide (outline stubs of the bending net): no beam at all.

    They print nothing -- their ends lie within the joint blocks -- so nothing on them can
    fall short of its target: they are neither actuated nor infeasible.
    """
    return flat.flat_length_mm < beam_width_mm


def joint_clearance_mm(flat: FlatMesh, beam_width_mm: float) -> np.ndarray:
    """(m, 2) distance from each edge's end vertex to where its beam may start.

    Where beams meet (valence >= 2), a beam of width W meeting its angular neighbour at
    angle ``a`` overlaps it up to ``(W/2) / tan(a/2)`` from the vertex; a beam stops at the
    larger clearance of its two neighbours, at most half the beam, and the vertex block
    (:func:`joint_blocks`) fills the rest. A free end (valence 1) runs to its vertex.
    An edge shorter than the beam width (a stub the bending net's trimming leaves at the
    outline) is no beam: it prints nothing and does not count at its vertices.
    """
    m = len(flat.edges)
    clear = np.zeros((m, 2))
    if m == 0:
        return clear
    stub = stub_edges(flat, beam_width_mm)
    he_vertex, he_angle, order, count = _stars(flat, stub)
    start = np.r_[0, np.cumsum(count)[:-1]]
    group_start = np.repeat(start, count)
    nxt = group_start + (np.arange(len(order)) - group_start + 1) % np.repeat(count, count)
    a_sorted = he_angle[order]
    gap_next = np.mod(a_sorted[nxt] - a_sorted, 2 * math.pi)  # CCW gap to the next beam
    need = _clearance(gap_next, beam_width_mm)
    # A beam must clear both the next beam (gap after it) and the previous one (gap before it).
    prev = np.empty_like(nxt)
    prev[nxt] = np.arange(len(nxt))
    r = np.maximum(need, need[prev])
    r[np.repeat(count, count) < 2] = 0.0  # a free end runs to its vertex
    out = np.zeros(2 * m)
    out[order] = r
    clear[:, 0] = out[:m]
    clear[:, 1] = out[m:]
    clear[stub] = np.inf
    # Two nearly parallel beams would push the joint past the beam's far end: stop it half way
    # (that edge is then infeasible, and its joint stays local).
    half = 0.5 * flat.flat_length_mm
    return np.minimum(clear, half[:, None])


def _stars(flat: FlatMesh, stub: np.ndarray):
    """Half-edges of real beams grouped by vertex, in CCW order: (vertex, angle, order, count)."""
    he_vertex, he_angle = _half_edges(flat)
    keep = np.flatnonzero(~np.r_[stub, stub])
    order = keep[np.lexsort((he_angle[keep], he_vertex[keep]))]
    _, count = np.unique(he_vertex[order], return_counts=True)
    return he_vertex, he_angle, order, count


def _half_edges(flat: FlatMesh) -> tuple[np.ndarray, np.ndarray]:
    """Half-edge i < m leaves edges[i,0] toward edges[i,1]; i >= m the reverse."""
    a, b = flat.edges[:, 0], flat.edges[:, 1]
    d = flat.vertices[b] - flat.vertices[a]
    ang = np.arctan2(d[:, 1], d[:, 0])
    return np.r_[a, b], np.r_[ang, np.mod(ang + 2 * math.pi, 2 * math.pi) - math.pi]


def _clearance(gap_rad: np.ndarray, width_mm: float) -> np.ndarray:
    out = np.zeros_like(gap_rad)
    acute = gap_rad < math.pi - 1e-9
    with np.errstate(divide="ignore"):
        out[acute] = (width_mm / 2) / np.tan(np.maximum(gap_rad[acute], 1e-9) / 2)
    return out


def joint_blocks(flat: FlatMesh, clearance: np.ndarray, beam_width_mm: float, n_layers: int,
                 density: float) -> list[Block]:
    """The block at each vertex where beams meet: the polygon through their end corners.

    More than two beams: a porous JOINT (the paper's joint block, free to rotate). Two
    beams: a solid PASSIVE corner, so that the beam runs on through the bend as the paper
    has it (no joint) yet no area is printed twice -- overlapping beam ends would put two
    layers of material in the same place on every layer.
    """
    stub = stub_edges(flat, beam_width_mm)
    he_vertex, he_angle, order, count = _stars(flat, stub)
    he_clear = np.r_[clearance[:, 0], clearance[:, 1]]
    blocks = []
    bounds = np.r_[0, np.cumsum(count)]
    for lo, hi in zip(bounds[:-1], bounds[1:]):
        if hi - lo < 2:
            continue
        hes = order[lo:hi]
        v = int(he_vertex[hes[0]])
        outline = _joint_outline(flat.vertices[v], he_angle[hes], he_clear[hes], beam_width_mm)
        if _area(outline) < 1e-6 * beam_width_mm**2:
            continue  # two beams in a straight line: nothing between their ends
        if hi - lo > 2:
            blocks.append(Block(BlockKind.JOINT, outline, (0, n_layers), JOINT_RASTER_RAD, density, -1, v))
        else:
            bisector = math.atan2(float(np.sin(he_angle[hes]).sum()), float(np.cos(he_angle[hes]).sum()))
            blocks.append(Block(BlockKind.PASSIVE, outline, (0, n_layers), bisector, 1.0, -1, v))
    return blocks


def _area(poly: np.ndarray) -> float:
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def _joint_outline(centre: np.ndarray, angles: np.ndarray, clear: np.ndarray, width_mm: float) -> np.ndarray:
    """CCW polygon: each beam's right then left end corner, in the beams' angular order.

    Across a gap of half a turn or more the beams do not touch, and the polygon would miss
    the vertex: there it runs back through the beams' side lines at the vertex itself.
    """
    half = width_mm / 2
    pts = []
    k = len(angles)
    for i in range(k):
        u = np.array([math.cos(angles[i]), math.sin(angles[i])])
        n = np.array([-u[1], u[0]])
        pts.append(centre + clear[i] * u - half * n)
        pts.append(centre + clear[i] * u + half * n)
        gap = (angles[(i + 1) % k] - angles[i]) % (2 * math.pi)
        if gap >= math.pi - 1e-9:
            un = np.array([math.cos(angles[(i + 1) % k]), math.sin(angles[(i + 1) % k])])
            pts.append(centre + half * n)
            pts.append(centre - half * np.array([-un[1], un[0]]))
    poly = _dedupe(np.array(pts))
    if abs(_area(poly)) < 1e-6 * width_mm**2:
        return poly  # beams in a straight line: no joint (the caller skips it)
    if not _simple(poly):
        # A beam stopped at half its length (nearly parallel neighbours) breaks the angular
        # order of the corners; such an edge is infeasible anyway: take their convex hull.
        from scipy.spatial import ConvexHull

        poly = poly[ConvexHull(poly).vertices]  # CCW in 2D
    return poly


def _simple(poly: np.ndarray) -> bool:
    from shapely.geometry import Polygon

    return bool(Polygon(poly).is_valid)


def _dedupe(pts: np.ndarray, tol: float = 1e-9) -> np.ndarray:
    keep = np.linalg.norm(pts - np.roll(pts, 1, axis=0), axis=1) > tol
    return pts[keep] if keep.sum() >= 3 else pts


# -- beams ----------------------------------------------------------------------

def beam_rect(p0: np.ndarray, u: np.ndarray, s_mm: float, t_mm: float, width_mm: float) -> np.ndarray:
    """CCW rectangle of the beam from axial position s to t (mm from p0 along unit u)."""
    n = np.array([-u[1], u[0]]) * (width_mm / 2)
    a, b = p0 + s_mm * u, p0 + t_mm * u
    return np.array([a - n, b - n, b + n, a + n])


def _edge_frames(flat: FlatMesh) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    p0 = flat.vertices[flat.edges[:, 0]]
    d = flat.vertices[flat.edges[:, 1]] - p0
    l0 = np.hypot(d[:, 0], d[:, 1])
    u = d / np.where(l0 > 0, l0, 1.0)[:, None]
    return p0, u, l0


def segment_beam(e: int, p0, u, l0: float, r0: float, r1: float, act_mm: float, width_mm: float,
                 layers: tuple[int, int], p_min: float) -> tuple[list[Block], float, float]:
    """Passive-actuator-passive along one beam between its ends r0 and l0 - r1.

    The actuator is clipped to what fits between passive ends of ``p_min`` (an infeasible
    edge still prints its best effort) and centred in the free span, so both passive ends
    are equally long. Returns the passive blocks (the caller adds the actuator over its own
    layers) and the actuator's span along the beam.
    """
    ang = math.atan2(u[1], u[0])
    perp = ang + math.pi / 2
    lo, hi = r0, l0 - r1
    blocks = []
    if hi - lo <= 1e-9:
        return blocks, lo, lo
    act = min(max(act_mm, 0.0), max(hi - lo - 2 * p_min, 0.0))
    mid = (lo + hi) / 2
    a0, a1 = mid - act / 2, mid + act / 2
    if act <= 1e-9:
        blocks.append(Block(BlockKind.PASSIVE, beam_rect(p0, u, lo, hi, width_mm), layers, perp, 1.0, e))
        return blocks, mid, mid
    if a0 - lo > 1e-9:
        blocks.append(Block(BlockKind.PASSIVE, beam_rect(p0, u, lo, a0, width_mm), layers, perp, 1.0, e))
    if hi - a1 > 1e-9:
        blocks.append(Block(BlockKind.PASSIVE, beam_rect(p0, u, a1, hi, width_mm), layers, perp, 1.0, e))
    return blocks, a0, a1


def _order_along(blocks: list[Block], p0, u) -> list[Block]:
    return sorted(blocks, key=lambda b: float(np.dot(b.outline.mean(axis=0) - p0, u)))


# -- shrinkage ----------------------------------------------------------------------

def actuate_shrinkage(flat: FlatMesh, *, alpha: float, layer_height_mm: float, beam_width_mm: float,
                      beam_height_mm: float, profile) -> Pattern:
    """Shrinkage actuators on every edge of a flat mesh (paper, Eq. for l)."""
    if not 0.0 < alpha < 1.0:
        from .errors import UserError

        raise UserError(f"shrinkage ratio alpha = {alpha:g} is outside (0, 1); check the calibration")
    n = n_layers_for(beam_height_mm, layer_height_mm)
    p0, u, l0 = _edge_frames(flat)
    l1 = np.asarray(flat.target_length_mm, dtype=float)
    act = np.maximum(l0 - l1, 0.0) / (1.0 - alpha)
    clear = joint_clearance_mm(flat, beam_width_mm)
    p_min = min_passive_mm(profile)
    free = np.maximum(l0 - clear.sum(axis=1) - 2 * p_min, 0.0)
    required = l0 - l1
    available = (1.0 - alpha) * free
    stub = stub_edges(flat, beam_width_mm)
    feasible = ((required <= available + 1e-9) & (l1 > 0)) | stub
    act[stub] = 0.0  # nothing is printed there
    blocks: list[Block] = []
    for e in range(len(flat.edges)):
        beam, a0, a1 = segment_beam(e, p0[e], u[e], l0[e], clear[e, 0], clear[e, 1], act[e],
                                    beam_width_mm, (0, n), p_min)
        if a1 - a0 > 1e-9:
            beam.append(Block(BlockKind.ACTUATOR, beam_rect(p0[e], u[e], a0, a1, beam_width_mm), (0, n),
                              math.atan2(u[e, 1], u[e, 0]), 1.0, e))
        blocks.extend(_order_along(beam, p0[e], u[e]))
    blocks.extend(joint_blocks(flat, clear, beam_width_mm, n, profile.process.joint_density))
    notes = []
    with np.errstate(divide="ignore", invalid="ignore"):
        worst = float(np.max(l0 / l1, initial=1.0))
    if worst > 1.0 / alpha:
        notes.append(f"the flattening stretches some edges to l0/l1 = {worst:.3f}, but shrinkage takes back at "
                     f"most 1/alpha = {1 / alpha:.3f} even where a whole beam is actuator: the surface curves "
                     "too much for this method (try --method bending, or a smaller part of it)")
    grow = np.flatnonzero(l0 < l1 * (1 - 1e-9))
    if len(grow):
        notes.append(f"{len(grow)} edges are shorter flat than on the surface: shrinkage cannot lengthen them")
    notes.extend(_stub_note(stub, beam_width_mm))
    return Pattern(
        flat=flat, blocks=blocks, beam_width_mm=beam_width_mm, beam_height_mm=beam_height_mm,
        layer_height_mm=layer_height_mm, n_layers=n, actuator_length_mm=act,
        required_mm=required, available_mm=available, feasible=feasible,
        params={"method": "shrinkage", "alpha": alpha, "layer_height_mm": layer_height_mm,
                "actuator_layers": n, "min_passive_mm": p_min, "stub_edges": np.flatnonzero(stub).tolist()},
        notes=notes,
    )


# -- bending ------------------------------------------------------------------------

def choose_actuator_layers(curve: list[tuple[int, float]], needed_rad_per_mm: float,
                           n_layers: int) -> tuple[int, float, bool]:
    """The paper's rule: the fewest actuator layers whose theta covers the largest need.

    Only counts that leave at least one constraint layer are usable. Returns
    ``(layers, theta_rad_per_mm, covered)``; when no count covers the need, the strongest
    one with ``covered`` False.
    """
    usable = sorted((int(k), float(t)) for k, t in curve if 0 < int(k) < n_layers and t > 0)
    if not usable:
        from .errors import UserError

        raise UserError(
            f"no bending calibration point leaves a constraint layer in a {n_layers}-layer beam "
            f"(points: {', '.join(f'{k} layers' for k, _ in curve) or 'none'}); raise --beam-height or recalibrate"
        )
    for k, theta in usable:
        if theta >= needed_rad_per_mm - 1e-12:
            return k, theta, True
    k, theta = max(usable, key=lambda kt: kt[1])
    return k, theta, False


def actuate_bending(flat: FlatMesh, *, curve: list[tuple[int, float]], layer_height_mm: float,
                    beam_width_mm: float, beam_height_mm: float, profile,
                    min_bend_rad: float = MIN_BEND_RAD) -> Pattern:
    """Bending actuators with constraint layers; porous beams where no bend is needed."""
    n = n_layers_for(beam_height_mm, layer_height_mm)
    p0, u, l0 = _edge_frames(flat)
    arc = np.asarray(flat.target_length_mm, dtype=float)
    theta_b = np.asarray(flat.bend_angle_rad, dtype=float)
    bend = np.abs(theta_b)
    clear = joint_clearance_mm(flat, beam_width_mm)
    p_min = min_passive_mm(profile)
    free = np.maximum(l0 - clear.sum(axis=1) - 2 * p_min, 0.0)
    stub = stub_edges(flat, beam_width_mm)
    absorbed = (bend >= min_bend_rad) & (free <= 0) & (bend <= MAX_JOINT_ABSORBED_RAD) & ~stub
    bends = (bend >= min_bend_rad) & ~absorbed & ~stub
    with np.errstate(divide="ignore", invalid="ignore"):
        need = np.where(bends & (free > 0), bend / np.where(free > 0, free, 1.0), 0.0)
    k, theta, covered = choose_actuator_layers(curve, float(need.max(initial=0.0)), n)
    act = np.where(bends, bend / theta, 0.0)
    available = theta * free
    with np.errstate(divide="ignore", invalid="ignore"):
        curvature = np.where(arc > 0, bend / arc, np.inf)
    too_curved = bends & (curvature > profile.material.max_bending_curvature_per_mm)
    fits = ~bends | (bend <= available + 1e-12)
    feasible = fits & ~too_curved
    blocks: list[Block] = []
    for e in range(len(flat.edges)):
        blocks.extend(_bending_beam(e, p0[e], u[e], l0[e], clear[e], act[e], theta_b[e] if bends[e] else 0.0,
                                    beam_width_mm, n, k, profile.process.joint_density, p_min))
    blocks.extend(joint_blocks(flat, clear, beam_width_mm, n, profile.process.joint_density))
    notes = []
    if not covered:
        notes.append(f"no calibrated layer count covers the largest bend per mm ({need.max():.4f} rad/mm); "
                     f"using the strongest, {k} layers at {theta:.4f} rad/mm")
    if absorbed.any():
        notes.append(f"{int(absorbed.sum())} beams too short for an actuator bend at most "
                     f"{math.degrees(MAX_JOINT_ABSORBED_RAD):g} deg: printed porous, their joints take the bend")
    notes.extend(_stub_note(stub, beam_width_mm))
    if too_curved.any():
        notes.append(f"{int(too_curved.sum())} edges bend more than "
                     f"{profile.material.max_bending_curvature_per_mm:g}/mm, the profile's limit "
                     f"(material.max_bending_curvature_per_mm; the paper's is 0.022/mm)")
    return Pattern(
        flat=flat, blocks=blocks, beam_width_mm=beam_width_mm, beam_height_mm=beam_height_mm,
        layer_height_mm=layer_height_mm, n_layers=n, actuator_length_mm=act,
        required_mm=bend, available_mm=available, feasible=feasible,
        params={"method": "bending", "theta_rad_per_mm": theta, "actuator_layers": k,
                "constraint_layers": n - k, "layer_height_mm": layer_height_mm, "min_passive_mm": p_min,
                "min_bend_rad": min_bend_rad, "needed_rad_per_mm": float(need.max(initial=0.0)),
                "too_curved_edges": np.flatnonzero(too_curved).tolist(),
                "porous_edges": int((~bends & ~stub).sum()), "absorbed_edges": np.flatnonzero(absorbed).tolist(),
                "stub_edges": np.flatnonzero(stub).tolist()},
        notes=notes,
    )


def _stub_note(stub: np.ndarray, beam_width_mm: float) -> list[str]:
    if not stub.any():
        return []
    return [f"{int(stub.sum())} edges are shorter than the beam width ({beam_width_mm:g} mm): no beam is printed "
            "for them, their ends lie within the joints"]


def _bending_beam(e, p0, u, l0, clear, act_mm, theta_b, width_mm, n, k, density, p_min) -> list[Block]:
    ang = math.atan2(u[1], u[0])
    if theta_b == 0.0:
        lo, hi = clear[0], l0 - clear[1]
        if hi - lo <= 1e-9:
            return []
        return [Block(BlockKind.POROUS, beam_rect(p0, u, lo, hi, width_mm), (0, n), ang + math.pi / 2, density, e)]
    beam, a0, a1 = segment_beam(e, p0, u, l0, clear[0], clear[1], act_mm, width_mm, (0, n), p_min)
    if a1 - a0 > 1e-9:
        rect = beam_rect(p0, u, a0, a1, width_mm)
        # Convex (theta_b > 0): the actuator shrinks underneath a constraint on top.
        act_layers, con_layers = ((0, k), (k, n)) if theta_b > 0 else ((n - k, n), (0, n - k))
        beam.append(Block(BlockKind.ACTUATOR, rect, act_layers, ang, 1.0, e))
        beam.append(Block(BlockKind.CONSTRAINT, rect, con_layers, ang + math.pi / 2, 1.0, e))
    return _order_along(beam, p0, u)
