"""Actuator segmentation: a FlatMesh becomes a Pattern of blocks (paper, Step 3 of both methods).

Every edge of the flat mesh is a beam of width W, mitred where it meets its neighbours
(:mod:`fourdmesh.pattern.joints`: each beam keeps its side of the bisectors, a small porous joint
is left where more than two beams meet). A beam is cut along its axis into
``passive | actuator | passive`` with the actuator centred between the beam's two ends.

* Shrinkage (paper, "Shrinkage Actuator Segmentation"): the actuator's printed length is
  ``l = (l0 - l1) / (1 - alpha)`` so that after triggering the beam is
  ``l0 - (1 - alpha) * l == l1`` long.
* Bending (paper, "Bending actuator segmentation"): ``l = |theta_b| / theta``; the actuator
  spans the chosen number of actuator layers and a constraint block (perpendicular raster)
  fills the other layers -- on top for a convex bend, at the bottom for a concave one.

Lengths of mitred blocks are mean lengths of their lengthwise raster lines (area / W). An
edge's *room* is its beam's mean length less a passive end (``process.passive_end_mm``) at
each end; an edge whose actuator does not fit in its room is infeasible, and its figures
are recorded so that the report can say by how much.
"""

from __future__ import annotations

import math

import numpy as np

from .joints import (
    BeamGeometry, beam_geometry, cut_positions, joint_core_mm, polygon_area, slab, stub_edges, to_pattern,
)
from .model import Block, BlockKind, FlatMesh, Pattern

__all__ = ["stub_edges", "beam_room", "passive_end_mm", "actuate_shrinkage", "actuate_bending",
           "choose_actuator_layers", "segment_beam"]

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


def passive_end_mm(profile) -> float:
    """The passive block at each beam end (profile ``process.passive_end_mm``; unset: one
    line width, the least that prints as a block of cross lines). Zero lets the actuator
    meet the joint directly, fused to it by the toolpath stage's block overlap."""
    value = profile.process.passive_end_mm
    return float(profile.process.line_width_mm if value is None else value)


min_passive_mm = passive_end_mm  # the name before passive ends came from the profile


def n_layers_for(beam_height_mm: float, layer_height_mm: float) -> int:
    if layer_height_mm <= 0 or beam_height_mm <= 0:
        from ..errors import UserError

        raise UserError(
            f"beam height {beam_height_mm:g} mm / layer height {layer_height_mm:g} mm: both must be positive"
        )
    return max(1, int(round(beam_height_mm / layer_height_mm)))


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


def beam_room(flat: FlatMesh, beam_width_mm: float, profile, *, blocks: bool = True) -> tuple[BeamGeometry, np.ndarray]:
    """The beams' mitred regions and each edge's room: the mean length of its lengthwise
    lines less a passive end at each end (mm; 0 where nothing fits, and for stubs).
    ``blocks`` False skips the vertex blocks (only the room is wanted)."""
    geo = beam_geometry(flat, beam_width_mm, joint_core_mm(profile), blocks=blocks)
    room = np.maximum(geo.mean_length_mm - 2 * passive_end_mm(profile), 0.0)
    return geo, room


def segment_beam(e: int, p0, u, region: np.ndarray, act_mm: float, width_mm: float,
                 layers: tuple[int, int], p_end: float) -> tuple[list[Block], np.ndarray | None]:
    """Passive-actuator-passive along one beam's (mitred) region, cut by area.

    The actuator takes ``act_mm`` x W of area (its mean line length is ``act_mm``), clipped
    to what leaves a passive end of ``p_end`` x W at each end (an infeasible edge still
    prints its best effort), with equal passive areas on both sides. Returns the passive
    blocks and the actuator's outline (pattern frame), None when there is none.
    """
    perp = math.atan2(u[1], u[0]) + math.pi / 2
    total = polygon_area(region)
    if total <= 1e-9:
        return [], None
    act_area = min(max(act_mm, 0.0) * width_mm, max(total - 2 * p_end * width_mm, 0.0))
    if act_area <= 1e-9:
        return [Block(BlockKind.PASSIVE, to_pattern(region, p0, u), layers, perp, 1.0, e)], None
    lo, hi = float(region[:, 0].min()), float(region[:, 0].max())
    want = ((total - act_area) / 2, (total + act_area) / 2)
    cuts = _band_cuts(region, want, width_mm)
    a0, a1 = cuts if cuts is not None else cut_positions(region, want)
    blocks = []
    for x0, x1 in ((lo, a0), (a1, hi)):
        piece = slab(region, x0, x1)
        if polygon_area(piece) > 1e-6 * width_mm ** 2:
            blocks.append(Block(BlockKind.PASSIVE, to_pattern(piece, p0, u), layers, perp, 1.0, e))
    actuator = slab(region, a0, a1) if cuts is None else beam_rect(np.zeros(2), np.array([1.0, 0.0]), a0, a1, width_mm)
    return blocks, to_pattern(actuator, p0, u)


def _band_cuts(region: np.ndarray, areas, width_mm: float) -> tuple[float, float] | None:
    """The cuts at the given areas when both fall where the beam is full width (the usual
    case: the actuator between the mitred ends); None otherwise."""
    half = width_mm / 2
    bot = region[np.abs(region[:, 1] + half) < 1e-9, 0]
    top = region[np.abs(region[:, 1] - half) < 1e-9, 0]
    if len(bot) < 2 or len(top) < 2:
        return None
    band0, band1 = max(bot.min(), top.min()), min(bot.max(), top.max())
    if band1 <= band0:
        return None
    left = polygon_area(slab(region, float(region[:, 0].min()), band0))
    x = [band0 + (a - left) / width_mm for a in areas]
    if not (band0 - 1e-9 <= x[0] and x[1] <= band1 + 1e-9):
        return None
    return float(x[0]), float(x[1])


def vertex_blocks(geo: BeamGeometry, n_layers: int, density: float, flat: FlatMesh) -> list[Block]:
    """Porous JOINTs where more than two beams meet; solid PASSIVE corners where two do
    (the beam runs on through the bend as the paper has it, and no area is printed twice)."""
    blocks = []
    for v, outline, valence in geo.vertex_blocks:
        if valence > 2:
            blocks.append(Block(BlockKind.JOINT, outline, (0, n_layers), JOINT_RASTER_RAD, density, -1, v))
        else:
            d = outline.mean(axis=0) - flat.vertices[v]
            ang = math.atan2(d[1], d[0]) if np.hypot(*d) > 1e-12 else 0.0  # along the bisector
            blocks.append(Block(BlockKind.PASSIVE, outline, (0, n_layers), ang, 1.0, -1, v))
    return blocks


def _order_along(blocks: list[Block], p0, u) -> list[Block]:
    return sorted(blocks, key=lambda b: float(np.dot(b.outline.mean(axis=0) - p0, u)))


# -- shrinkage ----------------------------------------------------------------------

def actuate_shrinkage(flat: FlatMesh, *, alpha: float, layer_height_mm: float, beam_width_mm: float,
                      beam_height_mm: float, profile, blocks: bool = True) -> Pattern:
    """Shrinkage actuators on every edge of a flat mesh (paper, Eq. for l).

    ``blocks`` False leaves ``Pattern.blocks`` empty and gives every other field as with them:
    the per-edge figures (lengths, feasibility) are all a density search needs to judge a try,
    and cutting each beam into blocks is most of this function's time. The same call with
    blocks then gives the same figures.
    """
    if not 0.0 < alpha < 1.0:
        from ..errors import UserError

        raise UserError(f"shrinkage ratio alpha = {alpha:g} is outside (0, 1); check the calibration")
    n = n_layers_for(beam_height_mm, layer_height_mm)
    p0, u, l0 = _edge_frames(flat)
    l1 = np.asarray(flat.target_length_mm, dtype=float)
    act = np.maximum(l0 - l1, 0.0) / (1.0 - alpha)
    geo, room = beam_room(flat, beam_width_mm, profile, blocks=blocks)
    p_end = passive_end_mm(profile)
    required = l0 - l1
    available = (1.0 - alpha) * room
    stub = stub_edges(flat, beam_width_mm)
    feasible = ((required <= available + 1e-9) & (l1 > 0)) | stub
    act[stub] = 0.0  # nothing is printed there
    out: list[Block] = []
    for e in range(len(flat.edges) if blocks else 0):
        beam, act_poly = segment_beam(e, p0[e], u[e], geo.regions[e], act[e], beam_width_mm, (0, n), p_end)
        if act_poly is not None:
            beam.append(Block(BlockKind.ACTUATOR, act_poly, (0, n), math.atan2(u[e, 1], u[e, 0]), 1.0, e))
        out.extend(_order_along(beam, p0[e], u[e]))
    out.extend(vertex_blocks(geo, n, profile.process.joint_density, flat))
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
        flat=flat, blocks=out, beam_width_mm=beam_width_mm, beam_height_mm=beam_height_mm,
        layer_height_mm=layer_height_mm, n_layers=n, actuator_length_mm=act,
        required_mm=required, available_mm=available, feasible=feasible,
        params={"method": "shrinkage", "alpha": alpha, "layer_height_mm": layer_height_mm,
                "actuator_layers": n, "min_passive_mm": p_end, "passive_end_mm": p_end,
                "joint_core_mm": geo.core_mm, "stub_edges": np.flatnonzero(stub).tolist()},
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
        from ..errors import UserError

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
    geo, free = beam_room(flat, beam_width_mm, profile)
    p_min = passive_end_mm(profile)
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
    # What this net could bend at most: the strongest calibrated theta over each beam's room,
    # per mm of arc (the room, not the edge, decides it).
    strongest = max((t for kk, t in curve if 0 < int(kk) < n), default=theta)
    with np.errstate(divide="ignore", invalid="ignore"):
        reach = np.where((arc > 0) & ~stub, strongest * free / np.where(arc > 0, arc, 1.0), np.nan)
    beams = np.isfinite(reach)
    blocks: list[Block] = []
    for e in range(len(flat.edges)):
        blocks.extend(_bending_beam(e, p0[e], u[e], geo.regions[e], act[e], theta_b[e] if bends[e] else 0.0,
                                    beam_width_mm, n, k, profile.process.joint_density, p_min))
    blocks.extend(vertex_blocks(geo, n, profile.process.joint_density, flat))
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
                "passive_end_mm": p_min, "joint_core_mm": geo.core_mm,
                "min_bend_rad": min_bend_rad, "needed_rad_per_mm": float(need.max(initial=0.0)),
                "reachable_curvature_per_mm": {
                    "min": float(np.nanmin(reach)) if beams.any() else 0.0,
                    "median": float(np.nanmedian(reach)) if beams.any() else 0.0,
                    "needed": float(np.nanmax(np.where(bends, curvature, np.nan))) if bends.any() else 0.0},
                "too_curved_edges": np.flatnonzero(too_curved).tolist(),
                "porous_edges": int((~bends & ~stub).sum()), "absorbed_edges": np.flatnonzero(absorbed).tolist(),
                "stub_edges": np.flatnonzero(stub).tolist()},
        notes=notes,
    )


def room_mm(pattern: Pattern) -> np.ndarray:
    """Each edge's room for its actuator (mm), from the available shrink or bend it gives."""
    per_mm = (1.0 - pattern.params["alpha"] if pattern.flat.method == "shrinkage"
              else pattern.params["theta_rad_per_mm"])
    return np.asarray(pattern.available_mm, dtype=float) / per_mm


def _stub_note(stub: np.ndarray, beam_width_mm: float) -> list[str]:
    if not stub.any():
        return []
    return [f"{int(stub.sum())} edges are shorter than the beam width ({beam_width_mm:g} mm): no beam is printed "
            "for them, their ends lie within the joints"]


def _bending_beam(e, p0, u, region, act_mm, theta_b, width_mm, n, k, density, p_end) -> list[Block]:
    ang = math.atan2(u[1], u[0])
    if theta_b == 0.0:
        if polygon_area(region) <= 1e-9:
            return []
        return [Block(BlockKind.POROUS, to_pattern(region, p0, u), (0, n), ang + math.pi / 2, density, e)]
    beam, act_poly = segment_beam(e, p0, u, region, act_mm, width_mm, (0, n), p_end)
    if act_poly is not None:
        # Convex (theta_b > 0): the actuator shrinks underneath a constraint on top.
        act_layers, con_layers = ((0, k), (k, n)) if theta_b > 0 else ((n - k, n), (0, n - k))
        beam.append(Block(BlockKind.ACTUATOR, act_poly, act_layers, ang, 1.0, e))
        beam.append(Block(BlockKind.CONSTRAINT, act_poly, con_layers, ang + math.pi / 2, 1.0, e))
    return _order_along(beam, p0, u)
