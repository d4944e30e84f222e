"""What each stage of the bending method measured, as typed frozen records.

One record per stage (:class:`ExtendStats`, :class:`NetStats`, :class:`TrimStats`,
:class:`ArcStats`, :class:`FlatStats`, plus :class:`StageTimings`) and one for the whole run,
:class:`BendingStats`, which :func:`~fourdmesh.flatten.chebyshev.flatten_bending` leaves in
``FlatMesh.info``. Lengths are in mm, angles in radians unless the name says ``_deg``,
curvatures in 1/mm, times in seconds. :meth:`BendingStats.as_report` is the report's
``stage_info.chebyshev`` section, key for key as it was when these were dicts.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np


@dataclass(frozen=True)
class ExtendStats:
    """Stage 1, :func:`extend_surface`: the surface continued past its outline."""

    extension_mm: float  # how far past the outline the surface was continued
    band_faces: int  # triangles added past the outline (folds dropped)


@dataclass(frozen=True)
class NetStats:
    """Stage 2, :func:`chebyshev_net`: the net grown on the extended surface (before trimming)."""

    seed_nodes: int  # nodes on the four seed geodesics, the centre counted once
    interior_nodes: int  # nodes placed off the seeds by compass steps
    grid_shape: tuple[int, int]  # (n_i, n_j) of the node grid, placed or not
    seed_time_s: float
    grow_time_s: float
    nodes: int  # every node placed on the extended surface
    min_net_angle_deg: float  # smallest quad corner angle: how far the net sheared to fit (NaN: no quad)


@dataclass(frozen=True)
class TrimStats:
    """Stage 3, :func:`trim_net`: the net cut back to the outline (edge counts of the grown net)."""

    kept_edges: int  # both ends on the surface
    trimmed_edges: int  # one end outside, moved along the edge onto the outline
    deleted_edges: int  # both ends outside
    stub_edges: int  # would have been trimmed to (almost) zero length: dropped
    open_edges: int  # from an inside node to a neighbour the net never reached: a hole in the cover
    inside_nodes: int  # grown nodes on the original surface


@dataclass(frozen=True)
class ArcStats:
    """Stage 4, :func:`edge_arcs`: the arcs of the edges laid flat."""

    convex_edges: int  # bend > STRAIGHT_RAD, centre below (constraint on top)
    concave_edges: int  # bend < -STRAIGHT_RAD
    straight_edges: int  # |bend| < STRAIGHT_RAD
    max_bend_angle_rad: float  # largest |central angle| of an arc, radians
    max_arc_curvature_per_mm: float  # largest |bend| / arc length, 1/mm
    midpoint_ray_misses: int  # arcs whose midpoint ray missed the surface (closest point used)

    @classmethod
    def of(cls, bend_angle_rad: np.ndarray, curvature_per_mm: np.ndarray, ray_hit: np.ndarray,
           straight_rad: float) -> "ArcStats":
        theta = np.asarray(bend_angle_rad, dtype=float)
        straight = np.abs(theta) < straight_rad
        return cls(convex_edges=int(((theta > 0) & ~straight).sum()),
                   concave_edges=int(((theta < 0) & ~straight).sum()),
                   straight_edges=int(straight.sum()),
                   max_bend_angle_rad=float(np.abs(theta).max()) if len(theta) else 0.0,
                   max_arc_curvature_per_mm=float(np.max(curvature_per_mm)) if len(curvature_per_mm) else 0.0,
                   midpoint_ray_misses=int((~np.asarray(ray_hit, dtype=bool)).sum()))


@dataclass(frozen=True)
class FlatStats:
    """Stage 5, :func:`flat_net`: the trimmed net laid on the plane."""

    nodes: int  # nodes laid flat (the pattern's vertices)
    outline_nodes: int  # of those, on the outline
    unplaced_nodes: int  # whose two edge circles did not meet: left out with their beams
    unplaced_edges: int
    flat_length_max_rel_error: float  # max |flat length - arc length| / arc length


@dataclass(frozen=True)
class StageTimings:
    """Wall time of each stage, seconds."""

    extend_s: float
    net_s: float
    trim_s: float
    arcs_s: float
    flat_s: float


@dataclass(frozen=True)
class BendingStats:
    """The whole bending flattening: each stage's record and the verdict on curvature."""

    spacing_mm: float  # the net's edge length on the surface
    extend: ExtendStats
    net: NetStats
    trim: TrimStats
    arcs: ArcStats
    flat: FlatStats
    mesh_edge_mm: float  # median edge of the input mesh (long edges measure bends coarsely)
    max_principal_curvature_per_mm: float  # of the input surface (quadric fits), 1/mm
    curvature_limit_per_mm: float  # the profile material's bending limit, 1/mm
    exceeds_curvature_limit: bool  # surface or arcs curve beyond the limit
    notes: tuple[str, ...]  # one-line warnings for the report
    timings: StageTimings
    # Each kept edge's arc midpoint on the surface, (m, 3) mm, for the fidelity measure; not a figure.
    arc_midpoints_3d: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)), compare=False, repr=False)

    @property
    def max_curvature_per_mm(self) -> float:
        """The larger of the surface's and the arcs' curvature, 1/mm (a NaN one -- no fit -- left out)."""
        k = [v for v in (self.max_principal_curvature_per_mm, self.arcs.max_arc_curvature_per_mm) if math.isfinite(v)]
        return max(k, default=math.nan)

    def as_report(self) -> dict:
        """The report's ``chebyshev`` section (flat keys, the grown net's figures under "net")."""
        a, f = self.arcs, self.flat
        return {
            "spacing_mm": self.spacing_mm, "extension_mm": self.extend.extension_mm, "net_nodes": self.net.nodes,
            "nodes": f.nodes, "outline_nodes": f.outline_nodes, "unplaced_nodes": f.unplaced_nodes,
            "unplaced_edges": f.unplaced_edges, "convex_edges": a.convex_edges, "concave_edges": a.concave_edges,
            "straight_edges": a.straight_edges, "max_bend_angle_rad": a.max_bend_angle_rad,
            "max_arc_curvature_per_mm": a.max_arc_curvature_per_mm,
            "curvature_limit_per_mm": self.curvature_limit_per_mm,
            "exceeds_curvature_limit": self.exceeds_curvature_limit,
            "flat_length_max_rel_error": f.flat_length_max_rel_error,
            "midpoint_ray_misses": a.midpoint_ray_misses, "mesh_edge_mm": self.mesh_edge_mm,
            **asdict(self.trim),
            "net": asdict(self.net),
            "max_principal_curvature_per_mm": self.max_principal_curvature_per_mm,
            "notes": list(self.notes),
            "timings_s": asdict(self.timings),
        }
