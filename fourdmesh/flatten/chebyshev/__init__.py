"""Bending method geometry: a Chebyshev net on the surface, laid flat with arc lengths.

The paper's method two ("METHOD TWO: BENDING-BASED FLATTENING", Steps 1-2; issue 6 stages
1-5), on a triangle mesh instead of a NURBS surface:

1. :func:`extend_surface` -- continue the surface past its outline so the net can land there.
2. :func:`chebyshev_net` -- grow a quad net of equal edges by the compass method from two
   geodesic seed curves through a central point.
3. :func:`trim_net` -- cut the net back to the outline (keep / move to the outline / delete).
4. :func:`edge_arcs` -- each edge becomes the arc through its ends and the surface above its
   midpoint: arc length and signed bending angle.
5. :func:`flat_net` -- the same net on the plane by the compass method with each edge's own
   length, so the flat edges have exactly the arc lengths.

:func:`flatten_bending` runs them and returns a :class:`~fourdmesh.pattern.model.FlatMesh` whose
``info`` is a :class:`~.stats.BendingStats` (each stage's typed figures, :mod:`.stats`).

Net indexing: grid node ``(i, j)`` lives at ``points[i, j]``; the centre is ``centre_index``.
An "i-edge" joins ``(i, j)`` and ``(i + 1, j)``, a "j-edge" ``(i, j)`` and ``(i, j + 1)``.
Every node off the seed curves is placed from its two neighbours nearer the centre, so
every edge is a constructing edge of exactly one node: its end farther from the centre.

The stages live in sibling modules -- :mod:`.query` (closest points, fitted normals),
:mod:`.extend`, :mod:`.net`, :mod:`.trim`, :mod:`.arcs`, :mod:`.planar` -- and their figures in
:mod:`.stats`; every public name is importable from here.
"""

from __future__ import annotations

import math
import numbers
import time
from dataclasses import replace

import numpy as np

from fourdmesh.defaults import MAX_BENDING_CURVATURE_PER_MM
from fourdmesh.errors import SurfaceError, UserError
from fourdmesh.pattern.model import FlatMesh
from fourdmesh.mesh.surface import Surface

from .query import (
    ExtendedSurface, FIT_NEIGHBOURS, MAX_GRID_NODES, MIN_FIT_POINTS, MeshQuery, ON_SURFACE_REL_TOL, STRAIGHT_RAD,
    row_dot, size_mm, unit_rows, fitted_vertex_frames, quadric_fit,
)
from .extend import boundary_fit, extend_surface
from .net import (
    ChebyshevNet, anti_diagonal, chebyshev_net, circle_surface_root, compass_step, grid_edges, net_frame,
    seed_curves,
)
from .trim import TrimmedNet, inside_outline, outline_distance, outline_crossing, trim_net
from .arcs import EdgeArcs, arcs_between, edge_arcs
from .planar import circle_circle, flat_net, grid_lengths
from .stats import ArcStats, BendingStats, ExtendStats, FlatStats, NetStats, StageTimings, TrimStats


def max_principal_curvature_per_mm(query: MeshQuery, vertices: np.ndarray | None = None) -> float:
    """Largest |principal curvature| (1/mm) over ``vertices`` (default all) from the query's
    quadric fits; on the extended surface the outline's vertices get two-sided fits."""
    k = query.vertex_curvature if vertices is None else query.vertex_curvature[vertices]
    k = k[np.isfinite(k)]
    return float(k.max()) if len(k) else float("nan")


def _check_inputs(surface: Surface, spacing_mm: float, extension_cells: int) -> None:
    name = surface.source or "surface"
    if isinstance(spacing_mm, bool) or not isinstance(spacing_mm, numbers.Real) \
            or not math.isfinite(spacing_mm) or spacing_mm <= 0:
        raise UserError(f"net spacing must be a positive number of mm, got {spacing_mm!r}")
    if isinstance(extension_cells, bool) or not isinstance(extension_cells, numbers.Integral) \
            or extension_cells < 1:
        raise UserError(f"extension_cells must be a whole number >= 1, got {extension_cells!r}")
    if len(surface.faces) == 0 or not np.isfinite(surface.vertices).all():
        raise SurfaceError(f"{name}: no faces or non-finite vertex coordinates; export the mesh again")


def _check_spacing_fits(surface: Surface, centre, d1, d2, spacing_mm: float) -> None:
    rel = surface.vertices - centre
    width = min(np.ptp(rel @ d1), np.ptp(rel @ d2))
    if spacing_mm > 0.5 * width:
        raise UserError(f"net spacing {spacing_mm:g} mm is too large for {surface.source or 'the surface'} "
                        f"({width:.1f} mm across); use at most {0.5 * width:.1f} mm")


def spacing_range_mm(surface: Surface, *, theta_max: float, beam_width_mm: float, profile) -> tuple[float, float]:
    """(finest, widest) net spacing worth trying for the bending method's density search.

    Widest: what :func:`_check_spacing_fits` accepts. Finest: where a square cell's beam still
    has the room its bend needs -- a beam of spacing s bends k s and holds theta (s - lost)
    (lost: the mitred ends at two 90-degree crossings, fourdmesh.pattern.joints), so
    s >= lost / (1 - k / theta) -- with a tenth to spare for the cut beams at the outline, and
    never under two beam widths (the holes of the net at least a beam wide).
    """
    from ...pattern.actuate import passive_end_mm
    from ...pattern.joints import joint_core_mm

    centre, d1, d2 = net_frame(surface, MeshQuery(surface.vertices, surface.faces, fit_normals=False))
    rel = surface.vertices - centre
    widest = 0.5 * min(np.ptp(rel @ d1), np.ptp(rel @ d2)) * (1 - 1e-6)  # as flatten_bending checks it
    k = max_principal_curvature_per_mm(MeshQuery(surface.vertices, surface.faces))
    h, t = beam_width_mm / 2, min(joint_core_mm(profile), beam_width_mm / 2)
    lost = 2 * (t * t + (h * h - t * t) / 2) / h + 2 * passive_end_mm(profile)
    ratio = k / theta_max if math.isfinite(k) and theta_max > 0 else 1.0
    finest = widest if ratio >= 0.95 else 1.1 * lost / (1 - ratio)
    return float(min(max(finest, 2 * beam_width_mm), widest)), float(widest)


def flatten_bending(surface: Surface, *, spacing_mm: float, extension_cells: int = 3,
                    curvature_limit_per_mm: float = MAX_BENDING_CURVATURE_PER_MM) -> FlatMesh:
    """Chebyshev net on the surface, trimmed to its outline, laid flat with arc lengths.

    Returns a FlatMesh (method "bending") whose edges' flat lengths equal their arc lengths;
    ``info`` is its :class:`BendingStats` (node and edge counts, trimmed / unplaced, curvature
    against the bending method's limit, timings).
    """
    _check_inputs(surface, spacing_mm, extension_cells)
    timings = {}  # seconds by StageTimings field
    t = time.perf_counter()
    original = MeshQuery(surface.vertices, surface.faces, fit_normals=False)  # frames only; fits below
    centre, d1, d2 = net_frame(surface, original)
    _check_spacing_fits(surface, centre, d1, d2, spacing_mm)
    ext = extend_surface(surface, extension_cells * spacing_mm, query=original)
    query = MeshQuery.of(ext)
    timings["extend_s"] = time.perf_counter() - t

    t = time.perf_counter()
    net = chebyshev_net(ext, spacing_mm, centre, (d1, d2), query=query)
    timings["net_s"] = time.perf_counter() - t
    t = time.perf_counter()
    trimmed = trim_net(net, ext, query)
    timings["trim_s"] = time.perf_counter() - t

    t = time.perf_counter()
    grid_e = net.edges
    grid_arcs = arcs_between(query, net.nodes[grid_e[:, 0]], net.nodes[grid_e[:, 1]])
    arcs = _trimmed_net_arcs(trimmed, grid_arcs, query)
    timings["arcs_s"] = time.perf_counter() - t

    t = time.perf_counter()
    # The whole grid is laid out, outside nodes included: a node inside a concave outline can
    # be built from neighbours outside it. Only the trimmed net's edges are kept.
    li, lj = grid_lengths(net.placed.shape, grid_e, grid_arcs.length_mm)
    xy_grid, _ = flat_net(li, lj, net.centre_index, net.seed_angle_rad)
    xy = _trimmed_flat_positions(trimmed, xy_grid.reshape(-1, 2), arcs.length_mm)
    timings["flat_s"] = time.perf_counter() - t
    flat, ok_edge, flat_stats = _assemble(trimmed, arcs, xy)
    arc_stats = arcs.stats(ok_edge)
    k_surface = max_principal_curvature_per_mm(query, np.arange(len(surface.vertices)))
    # The limit is the printer + material's (profile); the paper measured 0.022/mm.
    exceeds = bool(arc_stats.max_arc_curvature_per_mm > curvature_limit_per_mm or k_surface > curvature_limit_per_mm)
    stats = BendingStats(spacing_mm=float(spacing_mm), extend=ext.stats, net=net.stats, trim=trimmed.stats,
                         arcs=arc_stats, flat=flat_stats, mesh_edge_mm=_median_edge_mm(surface),
                         max_principal_curvature_per_mm=k_surface, curvature_limit_per_mm=curvature_limit_per_mm,
                         exceeds_curvature_limit=exceeds, notes=(), timings=StageTimings(**timings),
                         arc_midpoints_3d=arcs.midpoint[ok_edge])  # with vertices_3d: each beam's arc (fidelity)
    flat.info = replace(stats, notes=_notes(stats))
    return flat


def _trimmed_net_arcs(trimmed: TrimmedNet, grid_arcs: EdgeArcs, query: MeshQuery) -> EdgeArcs:
    """Kept edges are grid edges (same arcs); only the edges cut at the outline get new ones."""
    src = trimmed.source_edge
    out = EdgeArcs(grid_arcs.length_mm[src].copy(), grid_arcs.bend_angle_rad[src].copy(),
                   grid_arcs.chord_mm[src].copy(), grid_arcs.midpoint[src].copy(), grid_arcs.ray_hit[src].copy())
    cut = np.flatnonzero(trimmed.cut)
    new = arcs_between(query, trimmed.nodes[trimmed.edges[cut, 0]], trimmed.nodes[trimmed.edges[cut, 1]])
    for name in ("length_mm", "bend_angle_rad", "chord_mm", "midpoint", "ray_hit"):
        getattr(out, name)[cut] = getattr(new, name)
    return out


def _trimmed_flat_positions(trimmed: TrimmedNet, xy_grid: np.ndarray, arc_length: np.ndarray) -> np.ndarray:
    """Flat positions of the trimmed net's nodes: grid nodes as laid out; a node moved to the
    outline goes along its flat edge direction, at its own arc length from the inner end."""
    xy = np.full((len(trimmed.nodes), 2), np.nan)
    grid = trimmed.grid_id >= 0
    xy[grid] = xy_grid[trimmed.grid_id[grid]]
    moved = np.flatnonzero(trimmed.cut)
    inner = xy[trimmed.edges[moved, 0]]
    outer_grid = xy_grid[trimmed.edge_grid[moved, 1]]
    xy[trimmed.edges[moved, 1]] = inner + arc_length[moved, None] * unit_rows(outer_grid - inner)
    return xy


def _assemble(trimmed: TrimmedNet, arcs: EdgeArcs, xy: np.ndarray) -> tuple[FlatMesh, np.ndarray, FlatStats]:
    """The FlatMesh of the trimmed net's nodes that were laid flat, which edges it kept, and its figures."""
    ok_node = np.isfinite(xy).all(axis=1)
    new_of = np.full(len(xy), -1, dtype=np.int64)
    new_of[ok_node] = np.arange(ok_node.sum())
    ok_edge = ok_node[trimmed.edges].all(axis=1)
    ok_face = ok_node[trimmed.faces].all(axis=1) if len(trimmed.faces) else np.zeros(0, dtype=bool)
    edges = new_of[trimmed.edges[ok_edge]]
    theta = arcs.bend_angle_rad[ok_edge]
    length = arcs.length_mm[ok_edge]
    flat = FlatMesh("bending", xy[ok_node], edges, length, theta, vertices_3d=trimmed.nodes[ok_node],
                    faces=new_of[trimmed.faces[ok_face]] if len(trimmed.faces) else np.zeros((0, 4), np.int64))
    stats = FlatStats(nodes=int(ok_node.sum()), outline_nodes=int(trimmed.on_outline[ok_node].sum()),
                      unplaced_nodes=int((~ok_node).sum()), unplaced_edges=int((~ok_edge).sum()),
                      flat_length_max_rel_error=_max_rel_error(flat))
    return flat, ok_edge, stats


def _notes(s: BendingStats) -> tuple[str, ...]:
    """One-line warnings for the report."""
    notes = []
    if s.exceeds_curvature_limit:
        notes.append(f"the surface curves up to {s.max_curvature_per_mm:.4f}/mm, beyond the bending method's "
                     f"{s.curvature_limit_per_mm:g}/mm (profile): those beams cannot bend far enough")
    if s.flat.unplaced_nodes:
        notes.append(f"{s.flat.unplaced_nodes} net nodes could not be laid flat (their edge circles do "
                     "not meet); their beams are left out")
    if s.trim.open_edges:
        notes.append(f"the net stopped short of the outline in {s.trim.open_edges} places: a Chebyshev "
                     "net grows from one centre and cannot cross a gap in the surface (a C or U outline) "
                     "or shear flat; split the part or raise the extension")
    if s.mesh_edge_mm > s.spacing_mm:
        notes.append(f"mesh edges ({s.mesh_edge_mm:.1f} mm) are long for a {s.spacing_mm:g} mm net: "
                     "bend angles come from fitted normals; a finer export measures them better")
    return tuple(notes)


def _max_rel_error(flat: FlatMesh) -> float:
    if len(flat.edges) == 0:
        return 0.0
    return float(np.max(np.abs(flat.flat_length_mm - flat.target_length_mm) / flat.target_length_mm))


def _median_edge_mm(surface: Surface) -> float:
    tri = surface.vertices[surface.faces]
    return float(np.median(np.linalg.norm(tri[:, 1] - tri[:, 0], axis=1)))
