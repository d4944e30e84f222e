"""The target surface: load a CAD mesh, check it is one open disk, decimate it.

The shrinkage method flattens the surface with a conformal map, which needs a topological
disk: one boundary loop, no enclosure, no holes, no periodic frame (a band), one piece,
manifold. Everything here works in millimetres.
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
        self.vertices = np.ascontiguousarray(self.vertices, dtype=np.float64).reshape(-1, 3)
        self.faces = np.ascontiguousarray(self.faces, dtype=np.int64).reshape(-1, 3)
