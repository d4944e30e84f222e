"""A decimated mesh's outline fitted back to its input's (:func:`fit_outline`), and the angle it keeps."""

from __future__ import annotations

import numpy as np

from fourdmesh.mesh.surface import Surface
from fourdmesh.mesh.topology import Topology

# From an intermediate mesh the final collapse and its tidy pass see only a coarse outline: which
# outline vertices survive, and where the remeshing slides them along their chords, shifts with
# the intermediate (the lampshade's wavy outline strayed 1.9 or 3.8 mm from one intermediate to
# the next, 0.03 mm apart). Each outline vertex is then slid along the input's own outline, between
# its neighbours, to where the two chords through it follow that outline best: never turning a
# triangle over, never below the mesh's smallest angle, never a worse local deviation.
_FIT_SWEEPS = 3
_FIT_POINTS_PER_CHORD = 16


def fit_outline(surface: Surface, ring: np.ndarray) -> tuple[Surface, int]:
    """``surface`` with its outline vertices slid onto the input outline ``ring`` (k, 3, in loop
    order, running as the faces do) where that brings the chords closer to it; and how many moved."""
    v, f = surface.vertices.copy(), surface.faces
    loop = Topology(f, len(v)).boundary_loops()[0]
    # A dense input's outline has a hundred points per chord; every few of them (16 per chord)
    # are fine enough to place a vertex on, and each vertex costs the square of that count.
    ring = ring[::max(1, len(ring) // (_FIT_POINTS_PER_CHORD * len(loop)))]
    k, m = len(ring), len(loop)
    at = np.empty(m, dtype=np.int64)  # the ring point each outline vertex stands on (or nearest)
    for s in range(0, m, 256):
        d = v[loop[s:s + 256], None, :] - ring[None]
        at[s:s + 256] = (d * d).sum(axis=2).argmin(axis=1)
    floor = min_angle_rad(v, f)
    around = [np.flatnonzero((f == x).any(axis=1)) for x in loop.tolist()]
    # What a vertex's move depends on: its two neighbours along the outline and the outline
    # vertices of its triangles. A vertex none of whose depends moved since it was last looked at
    # would decide as it did then, so it is not looked at again (the same result, fewer steps).
    position = np.full(len(v), -1, dtype=np.int64)
    position[loop] = np.arange(m)
    depends = [{(i - 1) % m, (i + 1) % m} | {int(q) for q in position[f[around[i]]].ravel() if q >= 0} - {i}
               for i in range(m)]
    looked, last_move, step = [-1] * m, [-1] * m, 0
    moved: set[int] = set()
    for _ in range(_FIT_SWEEPS):
        changed = False
        for i in range(m):
            if looked[i] >= 0 and all(last_move[q] < looked[i] for q in depends[i]):
                continue
            step += 1
            looked[i] = step
            a, here, c = int(at[i - 1]), int(at[i]), int(at[(i + 1) % m])
            span = (c - a) % k
            if span < 2 or span > k // 2 or not 0 < (here - a) % k < span:
                continue  # neighbours adjacent on the ring, or out of order: leave it
            pts = ring[(a + np.arange(span + 1)) % k]  # ring points from the one before to the one after
            dev = chord_deviations(pts, v[loop[i - 1]], v[loop[(i + 1) % m]])
            j = int(np.argmin(dev[1:-1])) + 1
            if not dev[j] < dev[(here - a) % k] - 1e-9:
                continue
            faces = f[around[i]]
            old = v[loop[i]].copy()
            n0 = np.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]])
            before = min_angle_rad(v, faces)
            v[loop[i]] = pts[j]
            n1 = np.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]])
            if (n0 * n1).sum(axis=1).min() > 0 and min_angle_rad(v, faces) >= min(before, floor):
                at[i] = (a + j) % k
                moved.add(i)
                last_move[i] = step
                changed = True
            else:
                v[loop[i]] = old
        if not changed:
            break
    return (Surface(v, f, surface.source) if moved else surface), len(moved)


def chord_deviations(pts: np.ndarray, start: np.ndarray, end: np.ndarray) -> np.ndarray:
    """For each j, the farthest of ``pts`` from the two chords start-pts[j] (pts[:j+1]) and
    pts[j]-end (pts[j:])."""
    n = len(pts)
    j = np.arange(n)[:, None]
    p = np.arange(n)[None, :]

    def far(a, b, use):  # a, b: (n, 3) chord ends per j; use: (n, n) which points count
        ab = b - a
        t = np.clip(np.einsum("jpd,jd->jp", pts[None] - a[:, None], ab) / np.maximum((ab * ab).sum(axis=1), 1e-300)[:, None],
                    0.0, 1.0)
        d = pts[None] - (a[:, None] + t[..., None] * ab[:, None])
        return np.where(use, np.sqrt((d * d).sum(axis=2)), 0.0).max(axis=1)

    first = far(np.broadcast_to(start, (n, 3)), pts, p <= j)
    second = far(pts, np.broadcast_to(end, (n, 3)), p >= j)
    return np.maximum(first, second)


def min_angle_rad(v, f) -> float:
    """The smallest angle (radians) of the triangles ``f`` over vertices ``v``."""
    tri = v[f]
    worst = np.pi
    for k in range(3):
        p, q = tri[:, (k + 1) % 3] - tri[:, k], tri[:, (k + 2) % 3] - tri[:, k]
        cos = (p * q).sum(axis=1) / np.maximum(np.linalg.norm(p, axis=1) * np.linalg.norm(q, axis=1), 1e-300)
        worst = min(worst, float(np.arccos(np.clip(cos, -1.0, 1.0)).min()))
    return worst
