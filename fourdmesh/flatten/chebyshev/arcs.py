"""Bending method, stage 4: each net edge becomes the arc through its ends and the surface above
its midpoint (arc length and signed bending angle)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .query import STRAIGHT_RAD, MeshQuery, row_dot, unit_rows
from .stats import ArcStats


@dataclass
class EdgeArcs:
    """Per edge: the arc through its ends and the surface point above its midpoint."""

    length_mm: np.ndarray  # (m,) arc length
    bend_angle_rad: np.ndarray  # (m,) central angle; + convex (centre below), - concave
    chord_mm: np.ndarray  # (m,)
    midpoint: np.ndarray  # (m, 3) the surface point the arc passes through
    ray_hit: np.ndarray | None = None  # (m,) False where the normal ray missed (closest point used)

    @property
    def curvature_per_mm(self) -> np.ndarray:
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(self.length_mm > 0, np.abs(self.bend_angle_rad) / self.length_mm, 0.0)

    def stats(self, keep: np.ndarray | None = None) -> ArcStats:
        """The figures of the arcs ``keep`` selects (default all); bends under STRAIGHT_RAD count as straight."""
        sel = slice(None) if keep is None else keep
        hit = np.ones(len(self.length_mm), dtype=bool) if self.ray_hit is None else self.ray_hit
        return ArcStats.of(self.bend_angle_rad[sel], self.curvature_per_mm[sel], hit[sel], STRAIGHT_RAD)


def edge_arcs(net, surface) -> EdgeArcs:
    """Arcs for every edge of ``net`` (anything with ``nodes`` and ``edges``) on ``surface``
    (a Surface, ExtendedSurface or MeshQuery)."""
    query = MeshQuery.of(surface)
    return arcs_between(query, net.nodes[net.edges[:, 0]], net.nodes[net.edges[:, 1]])


def arcs_between(query: MeshQuery, a: np.ndarray, b: np.ndarray, *, smooth: bool = True) -> EdgeArcs:
    """The arc through a, b and the surface point hit from their midpoint along the averaged
    normal; its central angle is the angle between the end tangents (paper, Figure 13)."""
    if len(a) == 0:
        z = np.zeros(0)
        return EdgeArcs(z, z, z, np.zeros((0, 3)), np.zeros(0, dtype=bool))
    _, fa, na, _ = query.project(a)
    _, fb, nb, _ = query.project(b)
    axis = unit_rows(na + nb)
    mid = 0.5 * (a + b)
    chord = np.linalg.norm(b - a, axis=1)
    p, hit = query.ray_nearest(mid, axis, reach_mm=np.maximum(chord, 1e-9))
    if not hit.all():
        p[~hit] = query.closest(mid[~hit])[2]
    _, fp, p = query.closest(p)
    # The circle goes through the smooth surface's points, not the facets' (see smooth_points).
    if smooth:
        sa, sb, sp = query.smooth_points(a, fa), query.smooth_points(b, fb), query.smooth_points(p, fp)
    else:
        sa, sb, sp = a, b, p
    u, v = sa - sp, sb - sp
    # Inscribed angle at p; the arc a -> p -> b subtends 2 (pi - gamma) at the centre.
    gamma = np.arctan2(np.linalg.norm(np.cross(u, v), axis=1), row_dot(u, v))
    theta = 2.0 * (np.pi - gamma)
    length = chord / np.sinc(theta / (2 * np.pi))  # R theta with chord = 2 R sin(theta / 2)
    sign = np.sign(row_dot(sp - 0.5 * (sa + sb), axis))  # midpoint above the chord: centre below, convex
    return EdgeArcs(length, sign * theta, chord, sp, hit)
