"""The flat pattern both methods produce, as plain data.

The flow (DESIGN.md)::

    Surface -> FlatMesh -> (actuate) -> Pattern -> (toolpath) -> Toolpaths -> (gcode) -> text

* :class:`FlatMesh` -- flat vertex positions, edges, and for every edge its 3D target:
  the length it must shrink to (shrinkage method) or the arc it must bend into (bending).
* :class:`Pattern` -- beams cut into :class:`Block` prisms plus joints, with the per-edge
  actuation figures that the report, the preview and ``pattern.json`` show.
* :class:`Toolpaths` -- per-layer extrusion paths in bed coordinates.

All lengths are millimetres, angles radians, in the pattern's own frame (x, y on the bed,
z up) unless a name says otherwise.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum

import numpy as np


class BlockKind(str, Enum):
    """What a block does; fixes its raster (DESIGN.md, "The pattern model")."""

    PASSIVE = "passive"  # solid, raster perpendicular to the beam axis: does not shrink
    ACTUATOR = "actuator"  # solid, raster parallel to the beam axis: shrinks along it
    CONSTRAINT = "constraint"  # perpendicular raster on top/bottom layers of a bending actuator
    JOINT = "joint"  # porous (joint_density infill) block where more than two beams meet
    POROUS = "porous"  # porous passive beam (bending method): flexible, absorbs torsion


@dataclass(frozen=True)
class Block:
    """A prism: a 2D outline extruded over a range of layers.

    ``outline`` is a counter-clockwise (k, 2) polygon. ``layers`` is the half-open range
    ``[first, stop)`` of layer indices. ``raster_angle_rad`` is the direction of the raster
    lines in the xy plane (the toolpath stage does not reinterpret kinds); ``density`` is
    the fill fraction (1 solid, ``joint_density`` for joints and porous blocks).
    """

    kind: BlockKind
    outline: np.ndarray
    layers: tuple[int, int]
    raster_angle_rad: float
    density: float = 1.0
    edge: int = -1  # index of the beam (FlatMesh edge) it belongs to, -1 for none
    vertex: int = -1  # index of the vertex of a joint, -1 for none


@dataclass
class FlatMesh:
    """A mesh laid flat, each edge carrying its 3D target.

    ``target_length_mm[i]`` is the length edge i must have on the triggered surface: the
    3D edge length l1 for the shrinkage method; the arc length for the bending method
    (where it equals the flat length). ``bend_angle_rad[i]`` is the signed bending angle
    theta_b (positive: convex seen from above, constraint layers on top; negative:
    concave, constraint at the bottom); zeros for the shrinkage method.
    """

    method: str  # "shrinkage" | "bending"
    vertices: np.ndarray  # (n, 2) flat positions, mm
    edges: np.ndarray  # (m, 2) int vertex indices
    target_length_mm: np.ndarray  # (m,)
    bend_angle_rad: np.ndarray  # (m,)
    vertices_3d: np.ndarray | None = None  # (n, 3) where each flat vertex goes, mm
    faces: np.ndarray | None = None  # (f, 3) triangles or (f, 4) quads, for previews
    scale: float = 1.0  # the scale-up applied after flattening (shrinkage method)
    info: object = field(default_factory=dict)  # stage figures: shrinkage.ShrinkageStats, chebyshev.BendingStats

    @property
    def flat_length_mm(self) -> np.ndarray:
        d = self.vertices[self.edges[:, 1]] - self.vertices[self.edges[:, 0]]
        return np.hypot(d[:, 0], d[:, 1])

    @property
    def valence(self) -> np.ndarray:
        return np.bincount(self.edges.ravel(), minlength=len(self.vertices))


@dataclass
class Pattern:
    """Beams and joints ready to raster, with the per-edge figures behind them."""

    flat: FlatMesh
    blocks: list[Block]
    beam_width_mm: float
    beam_height_mm: float
    layer_height_mm: float
    n_layers: int
    actuator_length_mm: np.ndarray  # (m,) l per edge (0 where none)
    required_mm: np.ndarray  # (m,) shrink needed l0 - l1, or |theta_b| (rad) for bending
    available_mm: np.ndarray  # (m,) the most the edge's free length can give
    feasible: np.ndarray  # (m,) bool
    params: dict = field(default_factory=dict)  # alpha / theta, layer counts, calibration source
    notes: list[str] = field(default_factory=list)  # warnings for the report

    @property
    def infeasible_edges(self) -> np.ndarray:
        return np.flatnonzero(~self.feasible)


@dataclass
class ToolPath:
    """One continuous extrusion (or a travel when ``extrude`` is False)."""

    points: np.ndarray  # (k, 2) xy, mm
    kind: BlockKind
    width_mm: float
    extrude: bool = True


@dataclass
class Layer:
    index: int
    z_mm: float  # nozzle height of this layer (top of the layer)
    height_mm: float
    paths: list[ToolPath]


@dataclass
class Toolpaths:
    layers: list[Layer]

    def bounds(self) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) over every extrusion path."""
        pts = [p.points for layer in self.layers for p in layer.paths if len(p.points)]
        if not pts:
            return (0.0, 0.0, 0.0, 0.0)
        allp = np.vstack(pts)
        lo, hi = allp.min(axis=0), allp.max(axis=0)
        return (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))
