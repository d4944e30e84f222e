"""Bending method, stage 3: cut the net back to the outline (keep / move to the outline / delete)."""

from __future__ import annotations

from dataclasses import dataclass

import igl
import numpy as np

from .net import ChebyshevNet
from .query import ExtendedSurface, MeshQuery, ON_SURFACE_REL_TOL
from .stats import TrimStats


@dataclass
class TrimmedNet:
    """The net cut back to the outline: equal edges inside, shorter ones at the outline."""

    nodes: np.ndarray  # (n, 3) on the surface
    edges: np.ndarray  # (m, 2)
    faces: np.ndarray  # (f, 4) full quads, counter-clockwise seen from above
    grid_id: np.ndarray  # (n,) flat grid id of the net node, -1 for nodes moved to the outline
    edge_grid: np.ndarray  # (m, 2) grid ids of the untrimmed edge (inner end first for trimmed edges)
    on_outline: np.ndarray  # (n,) bool
    source_edge: np.ndarray  # (m,) index of the untrimmed edge in ``ChebyshevNet.edges``
    stats: TrimStats

    @property
    def cut(self) -> np.ndarray:
        """(m,) True for the edges that were shortened to end on the outline."""
        return self.grid_id[self.edges[:, 1]] < 0


def inside_outline(ext: ExtendedSurface, query: MeshQuery, points: np.ndarray) -> np.ndarray:
    """True where a point on the extended surface lies on the original surface (outline included)."""
    _, face, _ = query.closest(points)
    on_line = outline_distance(ext, points)[0] <= ON_SURFACE_REL_TOL * 100 * query.size_mm
    return ext.is_original_face(face) | on_line


def outline_distance(ext: ExtendedSurface, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    sq, _, cp = igl.point_mesh_squared_distance(np.ascontiguousarray(points, dtype=np.float64),
                                                np.ascontiguousarray(ext.outline), ext.outline_segments)
    return np.sqrt(np.maximum(sq, 0)), cp


def outline_crossing(ext: ExtendedSurface, query: MeshQuery, p_in: np.ndarray, p_out: np.ndarray,
                     *, iterations: int = 48) -> np.ndarray:
    """Where each edge, projected on the surface, crosses the outline (bisection on the
    projected edge, then snapped onto the outline polyline, which lies on the surface)."""
    lo = np.zeros(len(p_in))
    hi = np.ones(len(p_in))
    for _ in range(iterations):
        t = 0.5 * (lo + hi)
        # Faces only, no outline tolerance: the tolerance band would stop the bisection short
        # of the crossing and the snap below would then slide the node sideways off the edge.
        inside = ext.is_original_face(query.closest(p_in + t[:, None] * (p_out - p_in))[1])
        lo = np.where(inside, t, lo)
        hi = np.where(inside, hi, t)
    _, _, q = query.closest(p_in + (0.5 * (lo + hi))[:, None] * (p_out - p_in))
    return outline_distance(ext, q)[1]


def trim_net(net: ChebyshevNet, ext: ExtendedSurface, query: MeshQuery | None = None) -> TrimmedNet:
    """The paper's trimming rules, per edge: both ends on the surface -> keep; one end
    outside -> move that end along the edge to the outline; both outside -> delete."""
    query = query or MeshQuery.of(ext)
    flat_pts = net.nodes
    placed = net.placed.ravel()
    inside = np.zeros(len(flat_pts), dtype=bool)
    inside[placed] = inside_outline(ext, query, flat_pts[placed])
    edges = net.edges
    n_in = inside[edges].sum(axis=1)
    keep_at = np.flatnonzero(n_in == 2)
    cross_at = np.flatnonzero(n_in == 1)
    keep = edges[keep_at]
    cross = edges[cross_at]
    cross = np.where(inside[cross[:, :1]], cross, cross[:, ::-1])  # inner end first
    q = outline_crossing(ext, query, flat_pts[cross[:, 0]], flat_pts[cross[:, 1]])
    length = np.linalg.norm(q - flat_pts[cross[:, 0]], axis=1)
    # An inner end already on the outline gives a zero-length stub: no beam there.
    stub = length <= 1e-6 * net.spacing_mm
    cross, q, cross_at = cross[~stub], q[~stub], cross_at[~stub]

    used = np.unique(np.concatenate([keep.ravel(), cross[:, 0]]))
    new_of = np.full(len(flat_pts), -1, dtype=np.int64)
    new_of[used] = np.arange(len(used))
    n_kept = len(used)
    nodes = np.vstack([flat_pts[used], q])
    grid_id = np.concatenate([used, np.full(len(q), -1)])
    e_keep = new_of[keep]
    e_cross = np.column_stack([new_of[cross[:, 0]], n_kept + np.arange(len(q))])
    on_outline = np.zeros(len(nodes), dtype=bool)
    on_outline[n_kept:] = True
    on_outline[:n_kept] = outline_distance(ext, nodes[:n_kept])[0] <= 1e-7 * query.size_mm
    stats = TrimStats(kept_edges=len(keep), trimmed_edges=len(cross), deleted_edges=int((n_in == 0).sum()),
                      stub_edges=int(stub.sum()),
                      open_edges=_open_edges(net.placed, inside.reshape(net.placed.shape)),
                      inside_nodes=int(inside.sum()))
    faces = _full_quads(net.placed.shape, inside, new_of)
    return TrimmedNet(nodes, np.vstack([e_keep, e_cross]).astype(np.int64), faces, grid_id,
                      np.vstack([keep, cross]).astype(np.int64), on_outline,
                      np.concatenate([keep_at, cross_at]).astype(np.int64), stats)


def _open_edges(placed: np.ndarray, inside: np.ndarray) -> int:
    """Edges from an inside node to a neighbour the net never reached: a hole in the cover."""
    count = 0
    for axis in (0, 1):
        a = [slice(None), slice(None)]
        b = [slice(None), slice(None)]
        a[axis], b[axis] = slice(None, -1), slice(1, None)
        pa, pb, ia, ib = placed[tuple(a)], placed[tuple(b)], inside[tuple(a)], inside[tuple(b)]
        count += int(((ia & pa & ~pb) | (ib & pb & ~pa)).sum())
    return count


def _full_quads(shape: tuple[int, int], inside: np.ndarray, new_of: np.ndarray) -> np.ndarray:
    n_i, n_j = shape
    ids = np.arange(n_i * n_j).reshape(n_i, n_j)
    quad = np.stack([ids[:-1, :-1], ids[1:, :-1], ids[1:, 1:], ids[:-1, 1:]], axis=-1).reshape(-1, 4)
    full = inside[quad].all(axis=1) & (new_of[quad] >= 0).all(axis=1)
    return new_of[quad[full]].astype(np.int64)
