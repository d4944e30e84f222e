"""The target surface: load a CAD mesh, check it is one open disk, decimate it.

The shrinkage method flattens the surface with a conformal map, which needs a topological
disk: one boundary loop, no enclosure, no holes, no periodic frame (a band), one piece,
manifold. Everything here works in millimetres.

The work is split by concept: reading files (:mod:`fourdmesh.mesh.io`, CAD files in
:mod:`fourdmesh.mesh.cad`), the open-disk check (:mod:`fourdmesh.mesh.topology`) and decimation
(:mod:`fourdmesh.mesh.decimation`); this module holds only :class:`Surface`, the data they share.
Import each name from the module that defines it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Surface:
    """A triangle mesh in millimetres; ``source`` names where it came from (for messages)."""

    vertices: np.ndarray  # (n, 3) float64, mm
    faces: np.ndarray  # (f, 3) int64
    source: str = ""

    def __post_init__(self):
        self.vertices = _as_rows(self.vertices, np.float64, "vertices")
        self.faces = _as_rows(self.faces, np.int64, "faces")


def _as_rows(a, dtype, name: str) -> np.ndarray:
    a = np.ascontiguousarray(a, dtype=dtype)
    if a.size == 0:
        return a.reshape(0, 3)
    if a.ndim != 2 or a.shape[1] != 3:
        # A quad mesh or a flat list must not be silently reshaped into other triangles.
        raise ValueError(f"Surface.{name} must be an (n, 3) array, got shape {a.shape}")
    return a
